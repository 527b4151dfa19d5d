//! Blendshape transfer: the template's expression shapes carried onto a fitted head,
//! by deformation transfer (Sumner & Popović 2004) in its gradient-domain form.
//!
//! A shape is a displacement per template position, made for the template's neutral
//! face. Template and fitted head share their triangles, so each triangle has an exact
//! deformation gradient `F_j` from the template to the fit. On the fitted head an edge
//! of triangle `j` should change by `F_j` applied to the change the shape makes to the
//! template's edge: the moved fitted triangle is then the fit's map of the moved template
//! triangle, which faces the way the template's moved triangle faces. The carried deltas
//! are the least-squares integral of those edge changes, solved per shape
//! by conjugate gradients, and any triangle that still comes out facing away from its
//! wanted normal is stiffened and solved again.
//!
//! The first guess, and a weak prior of the solve, is each delta turned and scaled the
//! way the fit turned and scaled the skin round its position: the fit's gradient at each
//! position from its one-ring (least squares, regularised towards the fit's overall scale
//! where the ring is flat), diffused along the surface by [`SMOOTHING_PASSES`] one-ring
//! averages, split by polar decomposition `F = R S`; the delta becomes `σ R δ` with
//! σ = `∛det F`, both bounded ([`MAX_TURN_DEG`], [`SCALE_RANGE`]). On its own that guess
//! folds slivers at the mouth corners and in the lip rolls, where neighbouring deltas
//! turned by slightly different rotations disagree; the solve reconciles them.

use nalgebra::{Matrix3, Point3, Vector3};
use rayon::prelude::*;

use crate::mesh::{Mesh, MorphTarget};
use crate::regions::EdgeGraph;
use crate::template::ShapeSet;

/// What carries template shapes onto one fitted head: per position the rotation and
/// scale `σ R` of the fit there (the first guess, and the prior of the solve), and per
/// triangle the fit's exact deformation gradient with the screened Poisson system that
/// [`LocalTransforms::carry`] solves.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalTransforms {
    pub transforms: Vec<Matrix3<f32>>,
    poisson: Poisson,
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
        LocalTransforms {
            transforms,
            poisson: Poisson::new(mesh, &rings, fitted),
        }
    }

    /// Shape `i` of `set`, carried over: one delta per position, zero where the shape
    /// does not move the template.
    pub fn carry(&self, set: &ShapeSet<'_>, i: usize) -> Vec<Vector3<f32>> {
        let mut shape = self.poisson.shape(&set.decode(i), &self.transforms);
        self.poisson.solve(&mut shape);
        shape.solution.iter().map(|d| d.cast::<f32>()).collect()
    }

    /// Every shape of `set`, carried over, in the set's order.
    pub fn carry_all(&self, set: &ShapeSet<'_>) -> Vec<Vec<Vector3<f32>>> {
        let all: Vec<usize> = (0..set.len()).collect();
        all.par_iter().map(|&i| self.carry(set, i)).collect()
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
    let carried = transforms.carry_all(set);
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

/// Weight of the pull towards the turned deltas, relative to each position's own
/// stiffness in the gradient term.
pub const PRIOR_WEIGHT: f64 = 0.05;

/// Rings of positions round a shape's solved part that the solve may move too.
pub const HALO_RINGS: usize = 3;

/// Template deltas from which a position is solved for, metres: where the template moves
/// a position less (and outside the halo), the turned delta is kept as it is.
pub const SOLVE_FROM: f32 = 3e-4;

/// The screened Poisson system of deformation transfer on one fitted head.
///
/// Per triangle `j`, the fit's deformation gradient `F_j` maps the template's neutral
/// triangle onto the fitted one exactly (Sumner & Popović's frame: two edges and the
/// normal scaled by the inverse square root of twice the area). A template shape moves
/// the ends of an edge by `δ_a`, `δ_b`; on the fitted head that edge should change by
/// `F_j (δ_b − δ_a)`, so that the deformed fitted triangle is `F_j` applied to the
/// deformed template triangle, which folds only where the template's own shape folds.
/// The carried deltas `d` minimise
///
/// ```text
/// Σ_j w_j Σ_(a,b)∈j |d_b − d_a − F_j (δ_b − δ_a)|²  +  ε Σ_i D_i |d_i − σR_i δ_i|²
/// ```
///
/// with `w_j` the inverse sum of squared edge lengths of the fitted triangle (every
/// triangle counts alike, whatever its size: slivers in the lips and eyelids are where
/// folds start), `D_i` the diagonal of the gradient term and `ε` = [`PRIOR_WEIGHT`]. The
/// prior pins what the gradients leave free (a part that moves as a whole, such as an
/// eyeball, has no still neighbour) and screens the solve, so that a correction dies out
/// within a few rings. Unknowns are the positions the shape moves by at least
/// [`SOLVE_FROM`] and [`HALO_RINGS`] rings round them; every other position keeps its
/// turned delta (zero where the shape does not move it), so the back of the head stays
/// exactly still. A triangle whose solved normal faces away from `F_j` applied to the
/// template's moved triangle has its weight multiplied by [`STIFFENING`] and the shape is
/// solved again, at most [`STIFFENING_ROUNDS`] times.
#[derive(Debug, Clone, PartialEq)]
struct Poisson {
    triangles: Vec<[u32; 3]>,
    rest: Vec<Point3<f64>>,
    fitted: Vec<Point3<f64>>,
    /// Per triangle, `F_j` and `w_j` (zero for a degenerate triangle).
    gradients: Vec<Matrix3<f64>>,
    weights: Vec<f64>,
    /// The gradient term as a symmetric matrix: per position its neighbours and the
    /// (positive) coupling weights, compressed rows; and its diagonal.
    start: Vec<u32>,
    neighbours: Vec<u32>,
    couplings: Vec<f64>,
    diagonal: Vec<f64>,
}

impl Poisson {
    fn new(mesh: &Mesh, rings: &EdgeGraph, fitted: &[Point3<f64>]) -> Poisson {
        let rest = &mesh.positions;
        let n = rest.len();
        let triangles = mesh.position_triangles();
        let frame = |ps: &[Point3<f64>], [a, b, c]: [u32; 3]| {
            let (a, b, c) = (ps[a as usize], ps[b as usize], ps[c as usize]);
            let (e1, e2) = (b - a, c - a);
            let normal = e1.cross(&e2);
            let length = normal.norm();
            (
                Matrix3::from_columns(&[e1, e2, normal / length.sqrt()]),
                length,
            )
        };
        let (gradients, weights): (Vec<Matrix3<f64>>, Vec<f64>) = triangles
            .par_iter()
            .map(|&tri| {
                let (source, source_area) = frame(rest, tri);
                let (target, target_area) = frame(fitted, tri);
                let inverse = source.try_inverse().filter(|_| source_area > 0.0);
                match inverse {
                    Some(inverse) if target_area > 0.0 => {
                        let [a, b, c] = tri.map(|v| fitted[v as usize]);
                        let lengths = (b - a).norm_squared()
                            + (c - b).norm_squared()
                            + (a - c).norm_squared();
                        (target * inverse, 1.0 / lengths)
                    }
                    // Never used: a triangle of weight zero takes no part in a solve.
                    _ => (Matrix3::identity(), 0.0),
                }
            })
            .unzip();
        // The gradient term's rows have the mesh's edge rings as their pattern.
        let mut start = Vec::with_capacity(n + 1);
        start.push(0u32);
        let mut neighbours = Vec::with_capacity(2 * 3 * triangles.len());
        for p in 0..n {
            neighbours.extend(rings.neighbours(p).iter().map(|&(q, _)| q));
            start.push(neighbours.len() as u32);
        }
        let mut couplings = vec![0.0f64; neighbours.len()];
        let mut diagonal = vec![0.0; n];
        let entry = |a: u32, b: u32| {
            let row = &neighbours[start[a as usize] as usize..start[a as usize + 1] as usize];
            row.binary_search(&b)
                .ok()
                .map(|k| start[a as usize] as usize + k)
        };
        for (tri, &w) in triangles.iter().zip(&weights) {
            for (a, b) in [(tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])] {
                if a == b || w == 0.0 {
                    continue;
                }
                for (from, to) in [(a, b), (b, a)] {
                    if let Some(k) = entry(from, to) {
                        couplings[k] += w;
                        diagonal[from as usize] += w;
                    }
                }
            }
        }
        Poisson {
            triangles,
            rest: rest.clone(),
            fitted: fitted.to_vec(),
            gradients,
            weights,
            start,
            neighbours,
            couplings,
            diagonal,
        }
    }

    fn row(&self, i: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let (from, to) = (self.start[i] as usize, self.start[i + 1] as usize);
        self.neighbours[from..to]
            .iter()
            .zip(&self.couplings[from..to])
            .map(|(&j, &w)| (j as usize, w))
    }

    /// The three edges of triangle `j`, as (from, to) positions: 0→1, 1→2, 2→0.
    fn edges(&self, j: usize) -> [(usize, usize); 3] {
        let [a, b, c] = self.triangles[j].map(|v| v as usize);
        [(a, b), (b, c), (c, a)]
    }

    /// One shape's system: template `deltas`, turned per position by `transforms` for
    /// the first guess.
    fn shape(&self, deltas: &[Vector3<f32>], transforms: &[Matrix3<f32>]) -> ShapeSystem {
        let n = deltas.len();
        let delta = |v: usize| deltas[v].cast::<f64>();
        let moving: Vec<bool> = deltas.iter().map(|d| *d != Vector3::zeros()).collect();
        let mut active: Vec<bool> = deltas.iter().map(|d| d.norm() >= SOLVE_FROM).collect();
        let touched: Vec<usize> = (0..self.triangles.len())
            .filter(|&j| {
                self.weights[j] > 0.0 && self.triangles[j].iter().any(|&v| moving[v as usize])
            })
            .collect();
        let wanted = touched
            .iter()
            .map(|&j| {
                self.edges(j)
                    .map(|(a, b)| self.gradients[j] * (delta(b) - delta(a)))
            })
            .collect();
        let ideal = touched
            .iter()
            .map(|&j| {
                let [a, b, c] =
                    self.triangles[j].map(|v| self.rest[v as usize] + delta(v as usize));
                let f = &self.gradients[j];
                (f * (b - a)).cross(&(f * (c - a)))
            })
            .collect();
        // The halo: positions the correction may reach.
        let mut frontier: Vec<usize> = (0..n).filter(|&i| active[i]).collect();
        for _ in 0..HALO_RINGS {
            let mut next = Vec::new();
            for &i in &frontier {
                for (j, _) in self.row(i) {
                    if !active[j] {
                        active[j] = true;
                        next.push(j);
                    }
                }
            }
            frontier = next;
        }
        let guess: Vec<Vector3<f64>> = deltas
            .iter()
            .zip(transforms)
            .map(|(d, t)| (t * d).cast::<f64>())
            .collect();
        let solution = guess.clone();
        ShapeSystem {
            extra: vec![0.0; touched.len()],
            touched,
            wanted,
            ideal,
            active,
            guess,
            solution,
        }
    }

    /// Solves `shape`, stiffening the triangles that come out folded and solving again
    /// until none is or [`STIFFENING_ROUNDS`] pass.
    fn solve(&self, shape: &mut ShapeSystem) {
        let n = self.diagonal.len();
        let rows: Vec<usize> = (0..n).filter(|&i| shape.active[i]).collect();
        let m = rows.len();
        if m == 0 {
            return;
        }
        let mut local = vec![usize::MAX; n];
        for (k, &i) in rows.iter().enumerate() {
            local[i] = k;
        }
        let (mut start, mut neighbour, mut coupling) =
            (Vec::with_capacity(m + 1), Vec::new(), Vec::new());
        start.push(0usize);
        for &i in &rows {
            for (j, w) in self.row(i) {
                if local[j] != usize::MAX {
                    neighbour.push(local[j]);
                    coupling.push(w);
                }
            }
            start.push(neighbour.len());
        }
        let edges = |j: usize| self.edges(j).map(|(a, b)| (local[a], local[b]));
        let mut x: Vec<Vector3<f64>> = rows.iter().map(|&i| shape.solution[i]).collect();
        // The prior, and the pull of the neighbours that keep their turned deltas.
        let fixed: Vec<Vector3<f64>> = rows
            .iter()
            .map(|&i| {
                let held: Vector3<f64> = self
                    .row(i)
                    .filter(|&(j, _)| local[j] == usize::MAX)
                    .map(|(j, w)| shape.guess[j] * w)
                    .sum();
                shape.guess[i] * (PRIOR_WEIGHT * self.diagonal[i]) + held
            })
            .collect();
        for _ in 0..=STIFFENING_ROUNDS {
            let mut diag: Vec<f64> = rows
                .iter()
                .map(|&i| self.diagonal[i] * (1.0 + PRIOR_WEIGHT))
                .collect();
            let mut b = fixed.clone();
            let mut stiff = Vec::new();
            for (t, &j) in shape.touched.iter().enumerate() {
                let (w, extra) = (self.weights[j] + shape.extra[t], shape.extra[t]);
                for (((from, to), g), (a, c)) in edges(j)
                    .into_iter()
                    .zip(&shape.wanted[t])
                    .zip(self.edges(j))
                {
                    // A held end enters the stiffening's coupling as a known value.
                    if to != usize::MAX {
                        b[to] += g * w;
                        diag[to] += extra;
                        if from == usize::MAX {
                            b[to] += shape.guess[a] * extra;
                        }
                    }
                    if from != usize::MAX {
                        b[from] -= g * w;
                        diag[from] += extra;
                        if to == usize::MAX {
                            b[from] += shape.guess[c] * extra;
                        }
                    }
                }
                if extra > 0.0 {
                    stiff.push((j, extra));
                }
            }
            let apply = |x: &[Vector3<f64>], y: &mut [Vector3<f64>]| {
                for k in 0..m {
                    let mut acc = x[k] * diag[k];
                    for e in start[k]..start[k + 1] {
                        acc -= x[neighbour[e]] * coupling[e];
                    }
                    y[k] = acc;
                }
                for &(j, extra) in &stiff {
                    for (from, to) in edges(j) {
                        if from != usize::MAX && to != usize::MAX {
                            y[from] -= x[to] * extra;
                            y[to] -= x[from] * extra;
                        }
                    }
                }
            };
            conjugate_gradient(&apply, &diag, &b, &mut x);
            for (k, &i) in rows.iter().enumerate() {
                shape.solution[i] = x[k];
            }
            if !shape.stiffen_folds(self) {
                break;
            }
        }
    }
}

/// One shape's part of the transfer solve.
struct ShapeSystem {
    /// The triangles the shape moves (those of positive weight), per edge (0→1, 1→2,
    /// 2→0) the change it asks of the fitted edge, the normal the moved triangle should
    /// have, and the extra weight of a triangle stiffened for having folded.
    touched: Vec<usize>,
    wanted: Vec<[Vector3<f64>; 3]>,
    ideal: Vec<Vector3<f64>>,
    extra: Vec<f64>,
    /// Per position: whether it may move (the moving part and its halo), the turned
    /// delta (the prior), and the current solution (zero where it may not move).
    active: Vec<bool>,
    guess: Vec<Vector3<f64>>,
    solution: Vec<Vector3<f64>>,
}

impl ShapeSystem {
    /// Stiffens every triangle the current solution folds (its normal facing away from
    /// the one the shape gives it); whether there was one.
    fn stiffen_folds(&mut self, poisson: &Poisson) -> bool {
        let moved = |v: u32| poisson.fitted[v as usize] + self.solution[v as usize];
        let mut folded = false;
        for (t, &j) in self.touched.iter().enumerate() {
            let [a, b, c] = poisson.triangles[j].map(moved);
            if (b - a).cross(&(c - a)).dot(&self.ideal[t]) <= 0.0 {
                folded = true;
                let w = poisson.weights[j];
                self.extra[t] = (w + self.extra[t]) * STIFFENING - w;
            }
        }
        folded
    }
}

/// Rounds of stiffening folded triangles, and the factor each round multiplies their
/// weight by.
pub const STIFFENING_ROUNDS: usize = 6;
pub const STIFFENING: f64 = 8.0;

/// A linear map on one vector per position, writing into its second argument.
type Apply<'a> = &'a dyn Fn(&[Vector3<f64>], &mut [Vector3<f64>]);

/// Jacobi-preconditioned conjugate gradients on `A x = b` (`A` symmetric positive
/// definite, applied by `apply`, with diagonal `diag`; one system per coordinate, solved
/// together), from the `x` given.
fn conjugate_gradient(apply: Apply<'_>, diag: &[f64], b: &[Vector3<f64>], x: &mut [Vector3<f64>]) {
    let dot = |u: &[Vector3<f64>], v: &[Vector3<f64>]| -> f64 {
        u.iter().zip(v).map(|(a, b)| a.dot(b)).sum()
    };
    let mut ap = vec![Vector3::zeros(); b.len()];
    apply(x, &mut ap);
    let mut r: Vec<Vector3<f64>> = b.iter().zip(&ap).map(|(b, a)| b - a).collect();
    let mut z: Vec<Vector3<f64>> = r.iter().zip(diag).map(|(r, d)| r / *d).collect();
    let mut p = z.clone();
    let mut rz = dot(&r, &z);
    let target = CG_TOLERANCE * CG_TOLERANCE * dot(b, b);
    for _ in 0..CG_MAX_ITERATIONS {
        if dot(&r, &r) <= target {
            return;
        }
        apply(&p, &mut ap);
        let alpha = rz / dot(&p, &ap);
        if !alpha.is_finite() {
            return;
        }
        for k in 0..b.len() {
            x[k] += p[k] * alpha;
            r[k] -= ap[k] * alpha;
            z[k] = r[k] / diag[k];
        }
        let next = dot(&r, &z);
        let beta = next / rz;
        rz = next;
        for (p, z) in p.iter_mut().zip(&z) {
            *p = z + *p * beta;
        }
    }
}

/// Residual, relative to the right-hand side, at which a solve stops, and the
/// most iterations a solve takes.
const CG_TOLERANCE: f64 = 1e-3;
const CG_MAX_ITERATIONS: usize = 300;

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
