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
/// Points per cull: the support test runs once per block of this many points.
const BLOCK: usize = 64;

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
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F, checked just above.
            return unsafe { avx512::add_to(self, points, out) };
        } else if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            return unsafe { self.add_to_avx2(points, out) };
        }
        self.add_to_portable(points, out);
    }

    /// The portable loop compiled for AVX2: the same arithmetic, four lanes per
    /// instruction instead of two.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn add_to_avx2(&self, points: &[Point3<f64>], out: &mut [Vector3<f64>]) {
        self.add_to_portable(points, out);
    }

    #[inline(always)]
    fn add_to_portable(&self, points: &[Point3<f64>], out: &mut [Vector3<f64>]) {
        // One monomorphised loop per shape: the match stays out of the inner loop.
        match self.shape {
            Shape::Wendland31 => self.accumulate(points, out, true, |q, active, groups, terms| {
                // Branch-free: t is clamped to 1, where the polynomial is exactly 0.
                chunk_portable(q, active, groups, terms, |r, il| {
                    kernel::wendland31_clamped((r * il).min(1.0))
                })
            }),
            Shape::Wendland32 => self.accumulate(points, out, true, |q, active, groups, terms| {
                chunk_portable(q, active, groups, terms, |r, il| {
                    kernel::wendland32_clamped((r * il).min(1.0))
                })
            }),
            Shape::Exponential => self.accumulate(points, out, false, |q, a, g, t| {
                chunk_portable(q, a, g, t, |r, il| (-r * il).exp())
            }),
            Shape::Biharmonic => self.accumulate(points, out, false, |q, a, g, t| {
                chunk_portable(q, a, g, t, |r, _| r)
            }),
            Shape::Triharmonic => self.accumulate(points, out, false, |q, a, g, t| {
                chunk_portable(q, a, g, t, |r, _| r * r * r)
            }),
        }
    }

    /// The blocked evaluation loop: local coordinates per block of points, the support
    /// cull once per block, then `chunk(q, active, groups, terms)` gives the radial sum
    /// at each chunk of `LANES` points q = [x, y, z] over the active groups.
    #[inline(always)]
    fn accumulate(
        &self,
        points: &[Point3<f64>],
        out: &mut [Vector3<f64>],
        cull: bool,
        mut chunk: impl FnMut(&Lanes3, &[usize], &[FlatGroup], &[Term]) -> Lanes3,
    ) {
        // Flat copies of the terms, so the inner loop walks two dense arrays.
        let mut terms: Vec<Term> = Vec::new();
        let mut groups: Vec<FlatGroup> = Vec::with_capacity(self.groups.len());
        for g in &self.groups {
            let start = terms.len();
            terms.extend_from_slice(&g.terms);
            groups.push(FlatGroup {
                centre: g.centre,
                reach2: 1.0 / (g.min_inv_len * g.min_inv_len),
                terms: start..terms.len(),
            });
        }
        let has_affine = self.m != Matrix3::zeros() || self.t != Vector3::zeros();
        let mut active: Vec<usize> = Vec::with_capacity(groups.len());
        let mut q = [[[0.0; LANES]; 3]; BLOCK / LANES];
        for (pb, ob) in points.chunks(BLOCK).zip(out.chunks_mut(BLOCK)) {
            // Local coordinates; a short last block repeats its first point.
            for (k, qk) in q.iter_mut().enumerate() {
                #[allow(clippy::needless_range_loop)] // l is a lane, indexing three arrays
                for l in 0..LANES {
                    let i = k * LANES + l;
                    let p = self.frame.to_local(&pb[if i < pb.len() { i } else { 0 }]);
                    (qk[0][l], qk[1][l], qk[2][l]) = (p.x, p.y, p.z);
                }
            }
            // The block's bounding box, lane by lane first: one running minimum would
            // be a chain of dependent comparisons. Coordinates are finite, so plain
            // comparisons do (no NaN handling).
            let (mut lo8, mut hi8) = (q[0], q[0]);
            for qk in &q[1..] {
                for j in 0..3 {
                    for l in 0..LANES {
                        let v = qk[j][l];
                        lo8[j][l] = if v < lo8[j][l] { v } else { lo8[j][l] };
                        hi8[j][l] = if v > hi8[j][l] { v } else { hi8[j][l] };
                    }
                }
            }
            let lo = lo8.map(|c| c.into_iter().fold(f64::INFINITY, f64::min));
            let hi = hi8.map(|c| c.into_iter().fold(f64::NEG_INFINITY, f64::max));
            // The cull runs once per block: groups whose widest support misses the
            // block's bounding box are skipped for all of its points.
            active.clear();
            if cull {
                active.extend((0..groups.len()).filter(|&g| {
                    let [x, y, z] = groups[g].centre;
                    let gx = (lo[0] - x).max(x - hi[0]).max(0.0);
                    let gy = (lo[1] - y).max(y - hi[1]).max(0.0);
                    let gz = (lo[2] - z).max(z - hi[2]).max(0.0);
                    gx * gx + gy * gy + gz * gz < groups[g].reach2
                }));
            } else {
                active.extend(0..groups.len());
            }
            if active.is_empty() && !has_affine {
                continue;
            }
            for (k, (pc, oc)) in pb.chunks(LANES).zip(ob.chunks_mut(LANES)).enumerate() {
                let [ax, ay, az] = chunk(&q[k], &active, &groups, &terms);
                for (l, (p, o)) in pc.iter().zip(oc.iter_mut()).enumerate() {
                    *o += Vector3::new(ax[l], ay[l], az[l]);
                    if has_affine {
                        *o += self.m * p.coords + self.t;
                    }
                }
            }
        }
    }
}

/// x, y and z (or three components) of `LANES` points.
type Lanes3 = [[f64; LANES]; 3];

/// The radial sum at `LANES` points, portable arithmetic (the compiler vectorises the
/// per-lane loops).
#[inline(always)]
fn chunk_portable(
    q: &Lanes3,
    active: &[usize],
    groups: &[FlatGroup],
    terms: &[Term],
    phi: impl Fn(f64, f64) -> f64,
) -> Lanes3 {
    let mut acc = [[0.0; LANES]; 3];
    let mut r = [0.0; LANES];
    for &g in active {
        let group = &groups[g];
        let [x, y, z] = group.centre;
        for l in 0..LANES {
            let (dx, dy, dz) = (q[0][l] - x, q[1][l] - y, q[2][l] - z);
            r[l] = (dx * dx + dy * dy + dz * dz).sqrt();
        }
        for term in &terms[group.terms.clone()] {
            for l in 0..LANES {
                let w = phi(r[l], term.inv_len);
                for (a, c) in acc.iter_mut().zip(term.c) {
                    a[l] += w * c;
                }
            }
        }
    }
    acc
}

/// The evaluation loop in AVX-512 intrinsics: eight lanes in one register, fused
/// multiply-adds, and distances from the reciprocal square root estimate refined by
/// Newton's method (the square root instruction is what bounds the portable loop).
/// Written out because the compiler's own vectorisation of the portable loop mixes the
/// x, y, z accumulators into half-empty registers.
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    use nalgebra::{Point3, Vector3};

    use super::{Evaluator, FlatGroup, LANES, Lanes3, Shape, Term};

    #[target_feature(enable = "avx512f")]
    pub(super) fn add_to(ev: &Evaluator, points: &[Point3<f64>], out: &mut [Vector3<f64>]) {
        let one = _mm512_set1_pd(1.0);
        let four = _mm512_set1_pd(4.0);
        match ev.shape {
            Shape::Wendland31 => ev.accumulate(points, out, true, |q, a, g, t| {
                chunk(q, a, g, t, |r, il| {
                    // (1 − t)⁴ (4t + 1), t clamped to 1 where it is exactly 0.
                    let t = _mm512_min_pd(_mm512_mul_pd(r, il), one);
                    let u = _mm512_sub_pd(one, t);
                    let u2 = _mm512_mul_pd(u, u);
                    _mm512_mul_pd(_mm512_mul_pd(u2, u2), _mm512_fmadd_pd(four, t, one))
                })
            }),
            Shape::Wendland32 => ev.accumulate(points, out, true, |q, a, g, t| {
                let (c35, c18, c3) = (
                    _mm512_set1_pd(35.0),
                    _mm512_set1_pd(18.0),
                    _mm512_set1_pd(3.0),
                );
                chunk(q, a, g, t, |r, il| {
                    // (1 − t)⁶ (35t² + 18t + 3).
                    let t = _mm512_min_pd(_mm512_mul_pd(r, il), one);
                    let u = _mm512_sub_pd(one, t);
                    let u3 = _mm512_mul_pd(_mm512_mul_pd(u, u), u);
                    let poly = _mm512_fmadd_pd(_mm512_fmadd_pd(c35, t, c18), t, c3);
                    _mm512_mul_pd(_mm512_mul_pd(u3, u3), poly)
                })
            }),
            Shape::Exponential => ev.accumulate(points, out, false, |q, a, g, t| {
                chunk(q, a, g, t, |r, il| {
                    let mut x = [0.0; LANES];
                    // SAFETY: a store and a load of exactly eight f64.
                    unsafe {
                        _mm512_storeu_pd(x.as_mut_ptr(), _mm512_mul_pd(r, il));
                        _mm512_loadu_pd(x.map(|x| (-x).exp()).as_ptr())
                    }
                })
            }),
            Shape::Biharmonic => {
                ev.accumulate(points, out, false, |q, a, g, t| chunk(q, a, g, t, |r, _| r))
            }
            Shape::Triharmonic => ev.accumulate(points, out, false, |q, a, g, t| {
                chunk(q, a, g, t, |r, _| _mm512_mul_pd(_mm512_mul_pd(r, r), r))
            }),
        }
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    fn chunk(
        q: &Lanes3,
        active: &[usize],
        groups: &[FlatGroup],
        terms: &[Term],
        phi: impl Fn(__m512d, __m512d) -> __m512d,
    ) -> Lanes3 {
        // SAFETY: unaligned loads and stores of exactly LANES = 8 f64 from and to
        // arrays of eight.
        unsafe {
            let [qx, qy, qz] = q.map(|c| _mm512_loadu_pd(c.as_ptr()));
            let tiny = _mm512_set1_pd(f64::MIN_POSITIVE);
            let three_halves = _mm512_set1_pd(1.5);
            let half = _mm512_set1_pd(0.5);
            let (mut ax, mut ay, mut az) = (
                _mm512_setzero_pd(),
                _mm512_setzero_pd(),
                _mm512_setzero_pd(),
            );
            for &g in active {
                let group = &groups[g];
                let dx = _mm512_sub_pd(qx, _mm512_set1_pd(group.centre[0]));
                let dy = _mm512_sub_pd(qy, _mm512_set1_pd(group.centre[1]));
                let dz = _mm512_sub_pd(qz, _mm512_set1_pd(group.centre[2]));
                let d2 = _mm512_fmadd_pd(dx, dx, _mm512_fmadd_pd(dy, dy, _mm512_mul_pd(dz, dz)));
                // √d2 = d2 · (1/√d2): the 14-bit estimate and two Newton steps
                // (2⁻¹⁴ → 2⁻²⁸ → below 2⁻⁵³), an ulp or two from the rounded root. d2
                // is raised to the smallest normal first so that 0 gives ~1.5e-154.
                let x = _mm512_max_pd(d2, tiny);
                let half_x = _mm512_mul_pd(x, half);
                let mut y = _mm512_rsqrt14_pd(x);
                for _ in 0..2 {
                    let hxy = _mm512_mul_pd(half_x, y);
                    y = _mm512_mul_pd(y, _mm512_fnmadd_pd(hxy, y, three_halves));
                }
                let r = _mm512_mul_pd(x, y);
                for term in &terms[group.terms.clone()] {
                    let w = phi(r, _mm512_set1_pd(term.inv_len));
                    ax = _mm512_fmadd_pd(w, _mm512_set1_pd(term.c[0]), ax);
                    ay = _mm512_fmadd_pd(w, _mm512_set1_pd(term.c[1]), ay);
                    az = _mm512_fmadd_pd(w, _mm512_set1_pd(term.c[2]), az);
                }
            }
            let mut acc = [[0.0; LANES]; 3];
            _mm512_storeu_pd(acc[0].as_mut_ptr(), ax);
            _mm512_storeu_pd(acc[1].as_mut_ptr(), ay);
            _mm512_storeu_pd(acc[2].as_mut_ptr(), az);
            acc
        }
    }
}

/// A group's centre, squared widest support and term range, for the evaluation loop.
struct FlatGroup {
    centre: [f64; 3],
    reach2: f64,
    terms: std::ops::Range<usize>,
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An evaluator with terms on scattered centres (two supports per centre) and an
    /// affine part, in the frame of those centres.
    fn evaluator(shape: Shape) -> (Evaluator, Vec<Point3<f64>>) {
        let centres: Vec<Point3<f64>> = (0..40)
            .map(|i| {
                let a = i as f64 * 0.61;
                Point3::new(a.sin(), (1.7 * a).cos(), (0.3 * a).sin()) * 0.1
            })
            .collect();
        let frame = super::super::Frame::of(&centres);
        let m = Matrix3::new(0.1, 0.2, 0.0, -0.1, 0.05, 0.3, 0.0, 0.0, 0.2);
        let mut ev = Evaluator::new(frame, shape, m, Vector3::new(0.01, -0.02, 0.03));
        for (i, c) in centres.iter().enumerate() {
            let coef = Vector3::new((i as f64).cos(), 0.5, (i as f64 * 0.3).sin());
            ev.push(i, frame.to_local(c), coef, 2.5);
            ev.push(i, frame.to_local(c), -0.5 * coef, 4.0);
        }
        // Points on, near and far from the centres; a length that is no multiple of
        // the block or lane width.
        let mut points = centres.clone();
        points.extend((0..1003).map(|i| {
            let a = i as f64 * 0.173;
            Point3::new(
                a.cos() * 0.15,
                (0.37 * a).sin() * 0.12,
                (2.1 * a).cos() * 0.1,
            )
        }));
        (ev, points)
    }

    /// The vectorised paths this CPU takes agree with the portable loop, for every
    /// shape, to rounding (the AVX-512 square root is within an ulp or two).
    #[test]
    fn dispatched_paths_agree_with_the_portable_loop() {
        for shape in [
            Shape::Wendland31,
            Shape::Wendland32,
            Shape::Exponential,
            Shape::Biharmonic,
            Shape::Triharmonic,
        ] {
            let (ev, points) = evaluator(shape);
            let mut fast = vec![Vector3::zeros(); points.len()];
            let mut portable = fast.clone();
            ev.add_to(&points, &mut fast);
            ev.add_to_portable(&points, &mut portable);
            let scale = portable.iter().map(|v| v.amax()).fold(0.0, f64::max);
            let worst = fast
                .iter()
                .zip(&portable)
                .map(|(a, b)| (a - b).amax())
                .fold(0.0, f64::max);
            assert!(scale > 0.0, "{shape:?}: degenerate test");
            assert!(worst <= 1e-13 * scale, "{shape:?}: {worst:e} of {scale:e}");
        }
    }
}
