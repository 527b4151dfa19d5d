//! The evaluation loop shared by the single-level and multilevel interpolants:
//! s(p) = Σ_i c_i φ(‖p − p_i‖ / ℓ_i) + M p + t over a flat list of centres.
//!
//! Points are processed in chunks of `LANES` so that the per-lane arithmetic has no
//! cross-lane reduction (the compiler vectorises it), and compact kernels skip a centre
//! for the whole chunk when its support misses the chunk's bounding box. Mesh vertex
//! order is spatially coherent, so chunks are small boxes and the cull is effective
//! without a spatial index.

use nalgebra::{Matrix3, Point3, Vector3};

use super::{Frame, Kernel, kernel};

const LANES: usize = 8;

/// The kernel's shape with its length factored out: φ(r) = shape(r · inv_len).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Shape {
    Wendland31,
    Wendland32,
    Exponential,
    Biharmonic,
    Triharmonic,
}

impl Shape {
    /// The shape and 1/length of a kernel whose lengths are already in the local frame.
    pub fn of(kernel: Kernel) -> (Shape, f64) {
        match kernel {
            Kernel::Wendland31 { support } => (Shape::Wendland31, 1.0 / support),
            Kernel::Wendland32 { support } => (Shape::Wendland32, 1.0 / support),
            Kernel::Exponential { scale } => (Shape::Exponential, 1.0 / scale),
            Kernel::Biharmonic => (Shape::Biharmonic, 1.0),
            Kernel::Triharmonic => (Shape::Triharmonic, 1.0),
        }
    }

    fn is_compact(self) -> bool {
        matches!(self, Shape::Wendland31 | Shape::Wendland32)
    }
}

/// A sum of radial terms plus an affine part, in a normalised frame. Terms are grouped
/// by centre, so a centre that carries a term on several levels costs one distance and
/// one square root per point.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Evaluator {
    frame: Frame,
    shape: Shape,
    groups: Vec<Group>,
    /// Group of each caller key (`usize::MAX` if none).
    slot: Vec<usize>,
    /// Affine part in caller units.
    m: Matrix3<f64>,
    t: Vector3<f64>,
}

/// The terms c_j φ(‖q − centre‖ · inv_len_j) of one centre (local frame).
#[derive(Debug, Clone, PartialEq)]
struct Group {
    centre: [f64; 3],
    /// Smallest 1/ℓ of the group: its widest support, for the cull.
    min_inv_len: f64,
    terms: Vec<Term>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Term {
    inv_len: f64,
    c: [f64; 3],
}

impl Evaluator {
    /// An evaluator with no terms (s ≡ M p + t) in `frame`.
    pub fn new(frame: Frame, shape: Shape, m: Matrix3<f64>, t: Vector3<f64>) -> Evaluator {
        Evaluator {
            frame,
            shape,
            groups: Vec::new(),
            slot: Vec::new(),
            m,
            t,
        }
    }

    /// Adds the term c φ(‖q − centre‖ · inv_len), all in this frame's units, for the
    /// centre with caller index `key` (the same key must always have the same centre).
    pub fn push(&mut self, key: usize, centre_local: Vector3<f64>, c: Vector3<f64>, inv_len: f64) {
        if key >= self.slot.len() {
            self.slot.resize(key + 1, usize::MAX);
        }
        if self.slot[key] == usize::MAX {
            self.slot[key] = self.groups.len();
            self.groups.push(Group {
                centre: [centre_local.x, centre_local.y, centre_local.z],
                min_inv_len: inv_len,
                terms: Vec::new(),
            });
        }
        let group = &mut self.groups[self.slot[key]];
        group.min_inv_len = group.min_inv_len.min(inv_len);
        let c = [c.x, c.y, c.z];
        match group.terms.iter_mut().find(|term| term.inv_len == inv_len) {
            Some(term) => (0..3).for_each(|j| term.c[j] += c[j]),
            None => group.terms.push(Term { inv_len, c }),
        }
    }

    /// Adds every term of `other` and its affine part. `keys[k]` is the caller index of
    /// `other`'s centre k and `centres_local[keys[k]]` its position in *this* frame.
    /// Only for Wendland shapes, whose φ(r/δ) is scale-free, so coefficients carry over
    /// between frames unchanged.
    pub fn absorb(&mut self, other: &Evaluator, keys: &[usize], centres_local: &[Vector3<f64>]) {
        assert_eq!(self.shape, other.shape);
        assert!(self.shape.is_compact());
        // ℓ_self = ℓ_other · s_self / s_other.
        let ratio = self.frame.inv_scale / other.frame.inv_scale;
        for (k, &other_group) in other.slot.iter().enumerate() {
            if other_group == usize::MAX {
                continue;
            }
            for term in &other.groups[other_group].terms {
                let c = Vector3::from(term.c);
                self.push(keys[k], centres_local[keys[k]], c, term.inv_len / ratio);
            }
        }
        self.m += other.m;
        self.t += other.t;
    }

    pub fn affine(&self) -> (Matrix3<f64>, Vector3<f64>) {
        (self.m, self.t)
    }

    /// Coefficient sums per caller key (keys without terms give zero).
    pub fn coefficients(&self) -> Vec<Vector3<f64>> {
        self.slot
            .iter()
            .map(|&g| match g {
                usize::MAX => Vector3::zeros(),
                g => self.groups[g]
                    .terms
                    .iter()
                    .map(|t| Vector3::from(t.c))
                    .sum(),
            })
            .collect()
    }

    /// out[j] += s(points[j]).
    pub fn add_to(&self, points: &[Point3<f64>], out: &mut [Vector3<f64>]) {
        assert_eq!(points.len(), out.len());
        // One monomorphised loop per shape: the match stays out of the inner loop.
        match self.shape {
            Shape::Wendland31 => self.accumulate(points, out, true, |r, il| {
                // Branch-free: t is clamped to 1, where the polynomial is exactly 0.
                kernel::wendland31_clamped((r * il).min(1.0))
            }),
            Shape::Wendland32 => self.accumulate(points, out, true, |r, il| {
                kernel::wendland32_clamped((r * il).min(1.0))
            }),
            Shape::Exponential => self.accumulate(points, out, false, |r, il| (-r * il).exp()),
            Shape::Biharmonic => self.accumulate(points, out, false, |r, _| r),
            Shape::Triharmonic => self.accumulate(points, out, false, |r, _| r * r * r),
        }
    }

    /// `phi(r, inv_len)` with r the distance in the local frame.
    #[inline(always)]
    fn accumulate(
        &self,
        points: &[Point3<f64>],
        out: &mut [Vector3<f64>],
        cull: bool,
        phi: impl Fn(f64, f64) -> f64,
    ) {
        for (pc, oc) in points.chunks(LANES).zip(out.chunks_mut(LANES)) {
            // Local coordinates; a short last chunk repeats its first point.
            let (mut qx, mut qy, mut qz) = ([0.0; LANES], [0.0; LANES], [0.0; LANES]);
            for l in 0..LANES {
                let q = self.frame.to_local(&pc[if l < pc.len() { l } else { 0 }]);
                (qx[l], qy[l], qz[l]) = (q.x, q.y, q.z);
            }
            let lo = [min8(&qx), min8(&qy), min8(&qz)];
            let hi = [max8(&qx), max8(&qy), max8(&qz)];
            let (mut ax, mut ay, mut az) = ([0.0; LANES], [0.0; LANES], [0.0; LANES]);
            let mut r = [0.0; LANES];
            for group in &self.groups {
                let [x, y, z] = group.centre;
                // Squared distance from the centre to the chunk's box, for the cull.
                let gap2 = if cull {
                    let gx = (lo[0] - x).max(x - hi[0]).max(0.0);
                    let gy = (lo[1] - y).max(y - hi[1]).max(0.0);
                    let gz = (lo[2] - z).max(z - hi[2]).max(0.0);
                    let gap2 = gx * gx + gy * gy + gz * gz;
                    if gap2 * group.min_inv_len * group.min_inv_len >= 1.0 {
                        continue;
                    }
                    gap2
                } else {
                    0.0
                };
                for l in 0..LANES {
                    let (dx, dy, dz) = (qx[l] - x, qy[l] - y, qz[l] - z);
                    r[l] = (dx * dx + dy * dy + dz * dz).sqrt();
                }
                for term in &group.terms {
                    let (inv, [c0, c1, c2]) = (term.inv_len, term.c);
                    if cull && gap2 * inv * inv >= 1.0 {
                        continue;
                    }
                    for l in 0..LANES {
                        let w = phi(r[l], inv);
                        ax[l] += w * c0;
                        ay[l] += w * c1;
                        az[l] += w * c2;
                    }
                }
            }
            for (l, (p, o)) in pc.iter().zip(oc.iter_mut()).enumerate() {
                *o += Vector3::new(ax[l], ay[l], az[l]) + self.m * p.coords + self.t;
            }
        }
    }
}

fn min8(v: &[f64; LANES]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
}

fn max8(v: &[f64; LANES]) -> f64 {
    v.iter().copied().fold(f64::NEG_INFINITY, f64::max)
}
