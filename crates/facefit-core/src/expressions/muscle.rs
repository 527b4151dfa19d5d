//! The muscle primitives of SPEC §7: Waters' linear muscle (1987 form), an elliptical
//! sphincter for the orbicularis oris, and a jaw rotation.
//!
//! Every primitive *adds* the displacement field of one contraction, computed from the
//! neutral positions, to an accumulator. Fields of several muscles are summed, so an
//! expression does not depend on the order of its muscles and contraction 0 is exactly
//! neutral (the field is identically zero).

use nalgebra::{Matrix3, Point3, Rotation3, Unit, Vector3};

/// Largest zone angle accepted, degrees: the fall-off `cos(μ/Ω · π/2)` stays well defined
/// for any Ω, but beyond 80° the zone wraps round behind the attachment.
pub const MAX_ZONE_DEG: f64 = 80.0;

/// How far a muscle shortens at contraction 1, as a fraction of its length. Skeletal
/// muscle shortens by up to about 40% of its resting length; the skin at the
/// insertion moves by `R(‖V2 − V1‖)` of this (see [`LinearMuscle::add_field`]).
pub const MAX_SHORTENING: f64 = 0.4;

/// Largest compression of the skin along a muscle's rays (1 − the shortest stretch
/// ratio) that one contraction may cause; see [`LinearMuscle::add_field`].
pub const MAX_COMPRESSION: f64 = 0.5;

/// A Waters linear muscle: a bony attachment `V1` and a skin insertion `V2`; the skin in
/// a cone of half-angle Ω round the axis V1→V2, out to the fall-finish radius `Rf`, is
/// pulled towards `V1`.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearMuscle {
    pub name: String,
    /// `V1`, where the muscle is fixed to bone.
    pub attachment: Point3<f64>,
    /// `V2`, where it inserts into the skin.
    pub insertion: Point3<f64>,
    /// `Rs` (metres from `V1`): the influence rises from 0 at `V1` to 1 at `Rs`…
    pub fall_start: f64,
    /// …and falls back to 0 at `Rf` (metres from `V1`).
    pub fall_finish: f64,
    /// Ω, the zone's half-angle round the muscle axis, degrees (at most [`MAX_ZONE_DEG`]).
    pub zone_deg: f64,
    /// Largest |contraction| accepted (`clampv` of the Parke–Waters muscle files).
    pub clamp: f64,
}

impl LinearMuscle {
    /// ‖V2 − V1‖, metres.
    pub fn length(&self) -> f64 {
        (self.insertion - self.attachment).norm()
    }

    /// Adds to `out` the displacement of contraction `k` (1 = shortening by
    /// [`MAX_SHORTENING`] of the length; clamped to ±`clamp`; negative stretches) at each
    /// of `positions` with `mobility[p] > 0`, scaled by that mobility.
    ///
    /// Waters (1987), with his fall-offs squared: with `D = ‖p − V1‖` and μ the angle
    /// between `p − V1` and the axis, `A = cos²(μ/Ω · π/2)`, `R = cos²((1 − D/Rs) · π/2)`
    /// for `D < Rs` and `cos²((D − Rs)/(Rf − Rs) · π/2)` for `Rs ≤ D ≤ Rf`, and
    /// `p' = p − K·A·R·(p − V1)/D` with `K = k · MAX_SHORTENING · ‖V2 − V1‖`. The squares
    /// make the field C¹ at the zone's edges, so the skin bends instead of creasing.
    pub fn add_field(
        &self,
        positions: &[Point3<f64>],
        mobility: &[f32],
        k: f64,
        out: &mut [Vector3<f64>],
    ) {
        let length = self.length();
        let (rs, rf) = (self.fall_start, self.fall_finish);
        let k = k.clamp(-self.clamp.abs(), self.clamp.abs());
        if k == 0.0 || length <= f64::EPSILON || !(rs > 0.0 && rf > rs) {
            return;
        }
        let axis = (self.insertion - self.attachment) / length;
        let zone = self.zone_deg.clamp(1.0, MAX_ZONE_DEG).to_radians();
        let cos_zone = zone.cos();
        let half_pi = std::f64::consts::FRAC_PI_2;
        // Along a ray from V1 the skin at D goes to D − K·R(D). Where R rises (towards
        // Rs when contracting, past Rs when stretching) the skin compresses by K·R′, at
        // most K·(π/2)/Rs or K·(π/2)/(Rf − Rs); past 1 it folds over itself, and muscles
        // that overlap add up. The pull is capped so one muscle compresses the skin by at
        // most MAX_COMPRESSION.
        let rising = if k > 0.0 { rs } else { rf - rs };
        let pull = (k * MAX_SHORTENING * length).clamp(
            -MAX_COMPRESSION * rising / half_pi,
            MAX_COMPRESSION * rising / half_pi,
        );
        for ((p, &m), o) in positions.iter().zip(mobility).zip(out.iter_mut()) {
            if m <= 0.0 {
                continue;
            }
            let r = p - self.attachment;
            let d = r.norm();
            if d >= rf || d <= f64::EPSILON {
                continue;
            }
            let cos_mu = r.dot(&axis) / d;
            if cos_mu <= cos_zone {
                continue;
            }
            let mu = cos_mu.clamp(-1.0, 1.0).acos();
            // Squared: Waters' cosines meet zero with a slope, which shades as a crease
            // along the zone's edge; their squares meet it flat.
            let angular = (mu / zone * half_pi).cos().powi(2);
            let radial = if d < rs {
                ((1.0 - d / rs) * half_pi).cos().powi(2)
            } else {
                ((d - rs) / (rf - rs) * half_pi).cos().powi(2)
            };
            *o -= r * (pull * angular * radial * f64::from(m) / d);
        }
    }
}

/// An elliptical sphincter (orbicularis oris): skin inside the ellipse is drawn towards
/// its centre in the ellipse's plane and pushed forward, most strongly at the centre.
#[derive(Debug, Clone, PartialEq)]
pub struct Sphincter {
    pub name: String,
    pub centre: Point3<f64>,
    /// Rows: the ellipse's x axis (along the mouth), y axis (up) and forward normal.
    pub axes: Matrix3<f64>,
    /// Semi-axes `l_x`, `l_y`, metres.
    pub semi_x: f64,
    pub semi_y: f64,
    /// Only skin within this distance of the ellipse's plane moves (metres), so the
    /// surfaces behind the lips stay where they are.
    pub depth: f64,
    /// Forward push at the centre per unit contraction, as a fraction of `l_x`.
    pub push: f64,
    pub clamp: f64,
}

impl Sphincter {
    /// Adds the field of contraction `k`: with local coordinates `(x, y, z)` and
    /// `f = 1 − √(l_y² x² + l_x² y²)/(l_x l_y)` clamped to [0, 1],
    /// `p' = p + k f (c − p)_in-plane + k f β l_x n̂`.
    pub fn add_field(
        &self,
        positions: &[Point3<f64>],
        mobility: &[f32],
        k: f64,
        out: &mut [Vector3<f64>],
    ) {
        let k = k.clamp(-self.clamp.abs(), self.clamp.abs());
        let (lx, ly) = (self.semi_x, self.semi_y);
        if k == 0.0 || !(lx > 0.0 && ly > 0.0) {
            return;
        }
        let (ex, ey, ez) = (
            self.axes.row(0).transpose(),
            self.axes.row(1).transpose(),
            self.axes.row(2).transpose(),
        );
        for ((p, &m), o) in positions.iter().zip(mobility).zip(out.iter_mut()) {
            if m <= 0.0 {
                continue;
            }
            let r = p - self.centre;
            let (x, y, z) = (r.dot(&ex), r.dot(&ey), r.dot(&ez));
            if z.abs() > self.depth {
                continue;
            }
            let f = 1.0 - ((ly * x).powi(2) + (lx * y).powi(2)).sqrt() / (lx * ly);
            if f <= 0.0 {
                continue;
            }
            let f = f.min(1.0) * k * f64::from(m);
            *o += (ex * -x + ey * -y) * f + ez * (f * self.push * lx);
        }
    }
}

/// The lower jaw's rotation about the axis through both jaw joints, blended by a weight
/// per position (1 on the lower teeth and chin, fading to 0 across the cheeks).
#[derive(Debug, Clone, PartialEq)]
pub struct Jaw {
    /// A point on the hinge axis (between the two joints).
    pub pivot: Point3<f64>,
    /// The hinge axis, towards the subject's left: a positive angle opens the mouth.
    pub axis: Unit<Vector3<f64>>,
    /// Weight of the rotation per position, in [0, 1].
    pub weights: Vec<f32>,
    /// Largest |angle| accepted, degrees.
    pub clamp_deg: f64,
}

impl Jaw {
    /// Adds the field of opening the jaw by `degrees`: `w (Rot(p − pivot) + pivot − p)`.
    pub fn add_field(&self, positions: &[Point3<f64>], degrees: f64, out: &mut [Vector3<f64>]) {
        let degrees = degrees.clamp(-self.clamp_deg.abs(), self.clamp_deg.abs());
        if degrees == 0.0 {
            return;
        }
        let rotation = Rotation3::from_axis_angle(&self.axis, degrees.to_radians());
        for ((p, &w), o) in positions.iter().zip(&self.weights).zip(out.iter_mut()) {
            if w > 0.0 {
                let r = p - self.pivot;
                *o += (rotation * r - r) * f64::from(w);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    fn muscle() -> LinearMuscle {
        LinearMuscle {
            name: "m".into(),
            attachment: Point3::origin(),
            insertion: Point3::new(0.0, 0.05, 0.0),
            fall_start: 0.04,
            fall_finish: 0.07,
            zone_deg: 40.0,
            clamp: 1.0,
        }
    }

    #[test]
    fn linear_muscle_pulls_towards_the_attachment_inside_its_zone_only() {
        let m = muscle();
        let ps = [
            Point3::new(0.0, 0.05, 0.0),  // the insertion
            Point3::new(0.0, 0.08, 0.0),  // beyond Rf
            Point3::new(0.05, 0.01, 0.0), // outside the zone
            Point3::new(0.0, -0.03, 0.0), // behind the attachment
        ];
        let mut out = vec![Vector3::zeros(); ps.len()];
        m.add_field(&ps, &[1.0; 4], 1.0, &mut out);
        // At D = 0.05: R = cos²((0.05 − 0.04)/0.03 · 90°) = cos²(30°) = 0.75, A = 1. The
        // pull K = MAX_SHORTENING · 0.05 = 0.02 would compress the skin by up to
        // K·(π/2)/Rs = 0.79, so it is capped at MAX_COMPRESSION · Rs/(π/2).
        let pull = (MAX_SHORTENING * 0.05).min(MAX_COMPRESSION * 0.04 / FRAC_PI_2);
        assert!(pull < MAX_SHORTENING * 0.05);
        let expected = pull * 0.75;
        assert!((out[0] - Vector3::new(0.0, -expected, 0.0)).norm() < 1e-12);
        assert!(out[1..].iter().all(|d| d.norm() == 0.0), "{out:?}");
    }

    #[test]
    fn skin_along_a_muscle_compresses_by_at_most_max_compression() {
        let m = muscle();
        // Points along the axis, out past Rf; contracting and stretching.
        let ps: Vec<Point3<f64>> = (1..800)
            .map(|i| Point3::new(0.0, 1e-4 * f64::from(i), 0.0))
            .collect();
        for k in [1.0, -1.0] {
            let mut out = vec![Vector3::zeros(); ps.len()];
            m.add_field(&ps, &vec![1.0; ps.len()], k, &mut out);
            let moved: Vec<f64> = ps.iter().zip(&out).map(|(p, d)| p.y + d.y).collect();
            let least = moved
                .windows(2)
                .map(|w| (w[1] - w[0]) / 1e-4)
                .fold(f64::INFINITY, f64::min);
            assert!(
                least >= 1.0 - MAX_COMPRESSION - 1e-3,
                "k {k}: stretch {least}"
            );
            assert!(
                least < 1.0 - MAX_COMPRESSION + 0.05,
                "k {k}: the cap bites, {least}"
            );
        }
    }

    #[test]
    fn fields_are_linear_in_contraction_and_zero_at_rest() {
        let m = muscle();
        let ps: Vec<Point3<f64>> = (0..50)
            .map(|i| Point3::new(0.001 * i as f64 - 0.02, 0.0015 * i as f64, 0.0))
            .collect();
        let field = |k: f64| {
            let mut out = vec![Vector3::zeros(); ps.len()];
            m.add_field(&ps, &vec![1.0; ps.len()], k, &mut out);
            out
        };
        assert!(field(0.0).iter().all(|d| d.norm() == 0.0));
        for (a, b) in field(0.25).iter().zip(field(0.5)) {
            assert!((a * 2.0 - b).norm() < 1e-15);
        }
        // Clamped at ±clamp.
        assert_eq!(field(3.0), field(1.0));
    }

    #[test]
    fn sphincter_draws_in_and_pushes_forward() {
        let s = Sphincter {
            name: "s".into(),
            centre: Point3::origin(),
            axes: Matrix3::identity(),
            semi_x: 0.03,
            semi_y: 0.015,
            depth: 0.01,
            push: 0.3,
            clamp: 1.0,
        };
        let ps = [
            Point3::new(0.015, 0.0, 0.0),
            Point3::new(0.0, 0.02, 0.0),  // outside the ellipse
            Point3::new(0.01, 0.0, 0.02), // too far in front
        ];
        let mut out = vec![Vector3::zeros(); 3];
        s.add_field(&ps, &[1.0; 3], 1.0, &mut out);
        // f = 1 − 0.015·0.015/(0.03·0.015) = 0.5.
        let expected = Vector3::new(-0.5 * 0.015, 0.0, 0.5 * 0.3 * 0.03);
        assert!((out[0] - expected).norm() < 1e-12, "{:?}", out[0]);
        assert_eq!(out[1].norm() + out[2].norm(), 0.0);
    }

    #[test]
    fn jaw_opening_moves_the_chin_down_and_back() {
        let jaw = Jaw {
            pivot: Point3::origin(),
            axis: Vector3::x_axis(),
            weights: vec![1.0, 0.5],
            clamp_deg: 30.0,
        };
        let chin = Point3::new(0.0, -0.08, 0.07);
        let mut out = vec![Vector3::zeros(); 2];
        jaw.add_field(&[chin, chin], 10.0, &mut out);
        assert!(out[0].y < 0.0 && out[0].z < 0.0, "{:?}", out[0]);
        assert!((out[0] * 0.5 - out[1]).norm() < 1e-15);
        // Rigid where the weight is 1: the distance to the pivot is kept.
        assert!(((chin + out[0]).coords.norm() - chin.coords.norm()).abs() < 1e-12);
    }
}
