//! Blendshape transfer: the template's expression shapes carried onto a fitted head.
//!
//! A shape is a displacement per template position, made for the template's neutral
//! face. On a fitted head each displacement is turned and scaled the way the fit turned
//! and scaled the skin round that position. The fit's gradient `F` is estimated at each
//! position from its one-ring (least squares, regularised towards the fit's overall
//! scale where the ring is flat), then diffused along the surface by
//! [`SMOOTHING_PASSES`] one-ring averages: one-ring gradients alone are noisy where the
//! surface folds back on itself (lips, eyelids, nostrils) and at the sharp bumps the
//! region-wise fit makes at its finest landmarks, and neighbouring deltas turned by
//! different rotations tear the shape. The smoothed `F` is split by polar decomposition
//! `F = R S`, and the delta becomes `σ R δ` with σ = `∛det F`. Keeping only rotation and
//! isotropic scale (not the full stretch of `F`) is deliberate: a sheared delta can fold
//! an eyelid where a turned one cannot; both are bounded ([`MAX_TURN_DEG`],
//! [`SCALE_RANGE`]).

use nalgebra::{Matrix3, Point3, Vector3};
use rayon::prelude::*;

use crate::mesh::{Mesh, MorphTarget};
use crate::regions::EdgeGraph;
use crate::template::ShapeSet;

/// Per position, the rotation-and-scale `σ R` that carries a template delta onto the
/// fitted head.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalTransforms {
    pub transforms: Vec<Matrix3<f32>>,
}

impl LocalTransforms {
    /// The transforms from the template `mesh` (neutral positions) to `fitted`
    /// (one position per template position).
    ///
    /// # Panics
    /// If `fitted` does not have one position per template position.
    pub fn between(mesh: &Mesh, fitted: &[Point3<f64>]) -> LocalTransforms {
        let rest = &mesh.positions;
        assert_eq!(
            rest.len(),
            fitted.len(),
            "one fitted position per template position"
        );
        let rings = EdgeGraph::new(mesh, |_| true);
        let spread = |ps: &[Point3<f64>]| {
            let c = ps.iter().map(|p| p.coords).sum::<Vector3<f64>>() / ps.len().max(1) as f64;
            ps.iter()
                .map(|p| (p.coords - c).norm_squared())
                .sum::<f64>()
        };
        // The fit's overall scale, which a ring too flat to say is given.
        let scale = (spread(fitted) / spread(rest).max(1e-300)).sqrt();
        let mut gradients: Vec<Matrix3<f64>> = (0..rest.len())
            .into_par_iter()
            .map(|p| gradient(p, rings.neighbours(p), rest, fitted, scale))
            .collect();
        let mut next = gradients.clone();
        for _ in 0..SMOOTHING_PASSES {
            next.par_iter_mut().enumerate().for_each(|(p, out)| {
                let ring = rings.neighbours(p);
                let sum = ring
                    .iter()
                    .fold(gradients[p], |acc, &(q, _)| acc + gradients[q as usize]);
                *out = sum / (ring.len() + 1) as f64;
            });
            std::mem::swap(&mut gradients, &mut next);
        }
        let transforms = gradients
            .par_iter()
            .map(|f| rotation_and_scale(f, scale))
            .collect();
        LocalTransforms { transforms }
    }

    /// Shape `i` of `set`, carried over: one delta per position, zero where the shape
    /// does not move the template.
    pub fn carry(&self, set: &ShapeSet<'_>, i: usize) -> Vec<Vector3<f32>> {
        let mut deltas = set.decode(i);
        for (d, t) in deltas.iter_mut().zip(&self.transforms) {
            if *d != Vector3::zeros() {
                *d = t * *d;
            }
        }
        deltas
    }
}

/// How transferred shapes are named.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ShapeNames {
    /// The template's own names (ICT FaceKit: `jawOpen`, `mouthSmile_L`, `browInnerUp_R`…).
    #[default]
    Template,
    /// Apple ARKit's exact blendshape names (`mouthSmileLeft`, …). ARKit has one
    /// `browInnerUp` and one `cheekPuff` where ICT has a left and a right shape: those
    /// pairs are summed into one target.
    Arkit,
}

impl ShapeNames {
    pub fn from_name(name: &str) -> Option<ShapeNames> {
        match name {
            "template" | "ict" => Some(ShapeNames::Template),
            "arkit" => Some(ShapeNames::Arkit),
            _ => None,
        }
    }
}

/// ARKit's name for a template shape name (`mouthSmile_L` → `mouthSmileLeft`; the two
/// halves of `browInnerUp` and `cheekPuff` both map to the one ARKit shape).
pub fn arkit_name(name: &str) -> String {
    let (stem, side) = match (name.strip_suffix("_L"), name.strip_suffix("_R")) {
        (Some(stem), _) => (stem, "Left"),
        (_, Some(stem)) => (stem, "Right"),
        _ => return name.to_string(),
    };
    if matches!(stem, "browInnerUp" | "cheekPuff") {
        stem.to_string()
    } else {
        format!("{stem}{side}")
    }
}

/// Every shape of `set` carried onto the fitted head, as morph targets named per `names`
/// (targets whose ARKit names coincide are summed, in the set's order of first
/// appearance).
pub fn transfer_shapes(
    set: &ShapeSet<'_>,
    transforms: &LocalTransforms,
    names: ShapeNames,
) -> Vec<MorphTarget> {
    let carried: Vec<Vec<Vector3<f32>>> = (0..set.len())
        .into_par_iter()
        .map(|i| transforms.carry(set, i))
        .collect();
    let mut targets: Vec<MorphTarget> = Vec::with_capacity(set.len());
    for (name, deltas) in set.names().zip(carried) {
        let name = match names {
            ShapeNames::Template => name.to_string(),
            ShapeNames::Arkit => arkit_name(name),
        };
        match targets.iter_mut().find(|t| t.name == name) {
            Some(t) => t.deltas.iter_mut().zip(deltas).for_each(|(a, b)| *a += b),
            None => targets.push(MorphTarget { name, deltas }),
        }
    }
    targets
}

/// One-ring averaging passes over the gradient field: a diffusion over some six rings
/// (about a centimetre of the face).
pub const SMOOTHING_PASSES: usize = 40;

/// Largest rotation applied to a delta, degrees.
pub const MAX_TURN_DEG: f64 = 20.0;

/// Range of the isotropic scale applied to a delta.
pub const SCALE_RANGE: (f64, f64) = (0.75, 1.33);

/// The fit's gradient at template position `p` from its one-ring `ring`, regularised
/// towards the global `scale` so that a flat ring stays well posed.
fn gradient(
    p: usize,
    ring: &[(u32, f64)],
    rest: &[Point3<f64>],
    fitted: &[Point3<f64>],
    scale: f64,
) -> Matrix3<f64> {
    let (mut a, mut b) = (Matrix3::zeros(), Matrix3::zeros());
    for &(q, _) in ring {
        let e = rest[q as usize] - rest[p];
        let f = fitted[q as usize] - fitted[p];
        a += e * e.transpose();
        b += f * e.transpose();
    }
    let lambda = 1e-3 * a.trace().max(1e-300);
    a += Matrix3::identity() * lambda;
    b += Matrix3::identity() * (lambda * scale);
    match a.try_inverse() {
        Some(inverse) => b * inverse,
        None => Matrix3::identity() * scale,
    }
}

/// `σ R` from a gradient `f`: its polar rotation and isotropic scale, bounded by
/// [`MAX_TURN_DEG`] and [`SCALE_RANGE`] (times the fit's global `scale`). The identity
/// where `f` says nothing.
fn rotation_and_scale(f: &Matrix3<f64>, scale: f64) -> Matrix3<f32> {
    // A patch the fit turned inside out says nothing about how to turn a delta.
    if f.determinant().is_nan() || f.determinant() <= 0.0 {
        return Matrix3::identity();
    }
    let Some(rotation) = polar_rotation(f) else {
        return Matrix3::identity();
    };
    let rotation = nalgebra::Rotation3::from_matrix_unchecked(rotation);
    let rotation = match rotation.axis_angle() {
        Some((axis, angle)) => {
            nalgebra::Rotation3::from_axis_angle(&axis, angle.min(MAX_TURN_DEG.to_radians()))
        }
        None => rotation,
    };
    let sigma = f
        .determinant()
        .abs()
        .cbrt()
        .clamp(SCALE_RANGE.0 * scale, SCALE_RANGE.1 * scale);
    let t = rotation.matrix() * sigma;
    if t.iter().all(|x| x.is_finite()) {
        t.cast::<f32>()
    } else {
        Matrix3::identity()
    }
}

/// The rotation of the polar decomposition `F = R S` of an `F` with positive
/// determinant, by Higham's iteration `R ← (R + R⁻ᵀ)/2` (quadratic convergence; exact
/// for a rotation, and free of the sign ambiguities an SVD has at repeated singular
/// values).
fn polar_rotation(f: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    let mut r = *f;
    for _ in 0..30 {
        let next = (r + r.try_inverse()?.transpose()) * 0.5;
        let change = (next - r).norm();
        r = next;
        if change < 1e-12 {
            return Some(r);
        }
    }
    Some(r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polar_rotation_recovers_the_rotation_of_a_stretched_rotation() {
        let r = nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 0.5);
        let s = Matrix3::new(1.3, 0.1, 0.0, 0.1, 0.8, 0.05, 0.0, 0.05, 1.1);
        let found = polar_rotation(&(r.matrix() * s)).unwrap();
        assert!((found - r.matrix()).norm() < 1e-10);
        assert_eq!(
            polar_rotation(&Matrix3::identity()),
            Some(Matrix3::identity())
        );
    }

    #[test]
    fn arkit_names_are_exact() {
        assert_eq!(arkit_name("mouthSmile_L"), "mouthSmileLeft");
        assert_eq!(arkit_name("eyeBlink_R"), "eyeBlinkRight");
        assert_eq!(arkit_name("browInnerUp_L"), "browInnerUp");
        assert_eq!(arkit_name("cheekPuff_R"), "cheekPuff");
        assert_eq!(arkit_name("jawOpen"), "jawOpen");
    }
}
