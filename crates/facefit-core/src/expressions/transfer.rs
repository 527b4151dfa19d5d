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
        // Two independent halves each time, so that one's serial part overlaps the
        // other's parallel work.
        let (rings, frames) = rayon::join(
            || EdgeGraph::new(mesh, |_| true),
            || TriangleGradients::new(mesh, fitted),
        );
        let (transforms, poisson) = rayon::join(
            || turns(&rings, rest, fitted),
            || Poisson::new(mesh, &rings, frames, fitted),
        );
        LocalTransforms {
            transforms,
            poisson,
        }
    }

    /// Shape `i` of `set`, carried over: one delta per position, zero where the shape
    /// does not move the template.
    pub fn carry(&self, set: &ShapeSet<'_>, i: usize) -> Vec<Vector3<f32>> {
        self.poisson.carry(&set.decode(i), &self.transforms)
    }

    /// Every shape of `set`, carried over, in the set's order.
    pub fn carry_all(&self, set: &ShapeSet<'_>) -> Vec<Vec<Vector3<f32>>> {
        // The largest shapes first, so that the cores finish together.
        let mut order: Vec<usize> = (0..set.len()).collect();
        order.sort_by_key(|&i| std::cmp::Reverse(set.stored_positions(i)));
        let mut carried: Vec<(usize, Vec<Vector3<f32>>)> = order
            .into_par_iter()
            .map(|i| (i, self.carry(set, i)))
            .collect();
        carried.sort_by_key(|&(i, _)| i);
        carried.into_iter().map(|(_, d)| d).collect()
    }
}

/// Per position, the rotation and scale `σ R` the fit applies round it: the fit's
/// gradient from each one-ring, diffused by [`SMOOTHING_PASSES`] one-ring averages and
/// split by polar decomposition.
fn turns(rings: &EdgeGraph, rest: &[Point3<f64>], fitted: &[Point3<f64>]) -> Vec<Matrix3<f32>> {
    let spread = |ps: &[Point3<f64>]| {
        let c = ps.iter().map(|p| p.coords).sum::<Vector3<f64>>() / ps.len().max(1) as f64;
        ps.iter()
            .map(|p| (p.coords - c).norm_squared())
            .sum::<f64>()
    };
    // The fit's overall scale, which a ring too flat to say is given.
    let scale = (spread(fitted) / spread(rest).max(1e-300)).sqrt();
    // The field is diffused in single precision, as nine numbers per position: it only
    // turns deltas, and half the memory traffic makes the passes cheaper.
    let mut field: Vec<[f32; 9]> = (0..rest.len())
        .into_par_iter()
        .map(|p| {
            let f = gradient(p, rings.neighbours(p), rest, fitted, scale).cast::<f32>();
            std::array::from_fn(|k| f[k])
        })
        .collect();
    let mut next = field.clone();
    for _ in 0..SMOOTHING_PASSES {
        next.par_iter_mut().enumerate().for_each(|(p, out)| {
            let ring = rings.neighbours(p);
            let mut sum = field[p];
            for &(q, _) in ring {
                let g = &field[q as usize];
                for k in 0..9 {
                    sum[k] += g[k];
                }
            }
            let share = 1.0 / (ring.len() + 1) as f32;
            *out = sum.map(|x| x * share);
        });
        std::mem::swap(&mut field, &mut next);
    }
    field
        .par_iter()
        .map(|f| rotation_and_scale(&Matrix3::from_column_slice(f).cast::<f64>(), scale))
        .collect()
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
/// a position less (and outside the halo), the turned delta is kept as it is. Such a
/// delta is off by the fit's strain times the delta, a few hundredths of a millimetre: on
/// a fitted head the 53 ICT shapes come out within 0.12 mm of a solve from 0.3 mm (0.1% of
/// their summed motion) with 31% fewer unknowns.
pub const SOLVE_FROM: f32 = 1e-3;

/// Per triangle (by position), the fit's deformation gradient `F_j` and the weight `w_j`
/// of [`Poisson`].
struct TriangleGradients {
    triangles: Vec<[u32; 3]>,
    gradients: Vec<Matrix3<f64>>,
    weights: Vec<f64>,
}

impl TriangleGradients {
    fn new(mesh: &Mesh, fitted: &[Point3<f64>]) -> TriangleGradients {
        let rest = &mesh.positions;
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
        TriangleGradients {
            triangles,
            gradients,
            weights,
        }
    }
}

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
    /// Per position the triangles of positive weight round it, compressed rows.
    around_start: Vec<u32>,
    around: Vec<u32>,
}

impl Poisson {
    fn new(
        mesh: &Mesh,
        rings: &EdgeGraph,
        frames: TriangleGradients,
        fitted: &[Point3<f64>],
    ) -> Poisson {
        let rest = &mesh.positions;
        let n = rest.len();
        let TriangleGradients {
            triangles,
            gradients,
            weights,
        } = frames;
        // The gradient term's rows have the mesh's edge rings as their pattern.
        let mut start = Vec::with_capacity(n + 1);
        start.push(0u32);
        let mut neighbours = Vec::with_capacity(2 * 3 * triangles.len());
        for p in 0..n {
            neighbours.extend(rings.neighbours(p).iter().map(|&(q, _)| q));
            start.push(neighbours.len() as u32);
        }
        let mut around_start = vec![0u32; n + 1];
        for (tri, &w) in triangles.iter().zip(&weights) {
            if w > 0.0 {
                tri.iter().for_each(|&v| around_start[v as usize + 1] += 1);
            }
        }
        for p in 0..n {
            around_start[p + 1] += around_start[p];
        }
        let mut fill = around_start.clone();
        let mut around = vec![0u32; around_start[n] as usize];
        for (j, (tri, &w)) in triangles.iter().zip(&weights).enumerate() {
            if w > 0.0 {
                for &v in tri {
                    around[fill[v as usize] as usize] = j as u32;
                    fill[v as usize] += 1;
                }
            }
        }
        // An edge's coupling is the summed weight of the triangles round both its ends.
        let owner: Vec<u32> = (0..n as u32)
            .flat_map(|p| {
                std::iter::repeat_n(p, (start[p as usize + 1] - start[p as usize]) as usize)
            })
            .collect();
        let list = |p: u32| {
            &around[around_start[p as usize] as usize..around_start[p as usize + 1] as usize]
        };
        let couplings: Vec<f64> = owner
            .par_iter()
            .zip(&neighbours)
            .map(|(&p, &q)| {
                let (mut u, mut v) = (list(p).iter().peekable(), list(q).iter().peekable());
                let mut sum = 0.0;
                while let (Some(&&a), Some(&&b)) = (u.peek(), v.peek()) {
                    match a.cmp(&b) {
                        std::cmp::Ordering::Less => _ = u.next(),
                        std::cmp::Ordering::Greater => _ = v.next(),
                        std::cmp::Ordering::Equal => {
                            sum += weights[a as usize];
                            u.next();
                            v.next();
                        }
                    }
                }
                sum
            })
            .collect();
        let diagonal: Vec<f64> = (0..n)
            .into_par_iter()
            .map(|p| {
                couplings[start[p] as usize..start[p + 1] as usize]
                    .iter()
                    .sum()
            })
            .collect();
        Poisson {
            around_start,
            around,
            triangles,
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

    /// The triangles of positive weight round position `i`.
    fn around(&self, i: usize) -> &[u32] {
        &self.around[self.around_start[i] as usize..self.around_start[i + 1] as usize]
    }

    /// The three edges of triangle `j`, as (from, to) positions: 0→1, 1→2, 2→0.
    fn edges(&self, j: usize) -> [(usize, usize); 3] {
        let [a, b, c] = self.corners(j);
        [(a, b), (b, c), (c, a)]
    }

    /// The three positions of triangle `j`.
    fn corners(&self, j: usize) -> [usize; 3] {
        let [a, b, c] = self.triangles[j];
        [a as usize, b as usize, c as usize]
    }

    /// One shape carried over: template `deltas`, turned per position by `transforms`
    /// for the first guess and the prior, then solved, stiffening the triangles that
    /// come out folded and solving again until none is or [`STIFFENING_ROUNDS`] pass.
    ///
    /// Everything but the first guess is sized by the shape's unknowns and the
    /// triangles round them, not by the mesh.
    fn carry(&self, deltas: &[Vector3<f32>], transforms: &[Matrix3<f32>]) -> Vec<Vector3<f32>> {
        let n = deltas.len();
        let zero = Vector3::zeros();
        // The first guess: zero where the shape does not move the template.
        let mut out: Vec<Vector3<f32>> = deltas
            .iter()
            .zip(transforms)
            .map(|(d, t)| if *d == zero { zero } else { t * d })
            .collect();
        let guess = |v: usize| out[v].cast::<f64>();

        // The unknowns, in position order: the positions moved by at least SOLVE_FROM
        // and HALO_RINGS rings round them; `local` numbers them.
        let mut active: Vec<bool> = deltas.iter().map(|d| d.norm() >= SOLVE_FROM).collect();
        let mut frontier: Vec<usize> = (0..n).filter(|&i| active[i]).collect();
        if frontier.is_empty() {
            return out;
        }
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
        let rows: Vec<usize> = (0..n).filter(|&i| active[i]).collect();
        let m = rows.len();
        let mut local = vec![HELD; n];
        for (k, &i) in rows.iter().enumerate() {
            local[i] = k as u32;
        }

        // The gradient term among the unknowns; the prior, and the pull of the
        // neighbours that keep their turned deltas, go to the right-hand side.
        let (mut start, mut neighbour, mut coupling) =
            (Vec::with_capacity(m + 1), Vec::new(), Vec::new());
        start.push(0usize);
        let mut b: Vec<Vector3<f64>> = Vec::with_capacity(m);
        for &i in &rows {
            let mut held = zero.cast::<f64>();
            for (j, w) in self.row(i) {
                if local[j] == HELD {
                    held += guess(j) * w;
                } else {
                    neighbour.push(local[j]);
                    coupling.push(w);
                }
            }
            b.push(guess(i) * (PRIOR_WEIGHT * self.diagonal[i]) + held);
            start.push(neighbour.len());
        }
        let diag: Vec<f64> = rows
            .iter()
            .map(|&i| self.diagonal[i] * (1.0 + PRIOR_WEIGHT))
            .collect();

        // The triangles the shape moves that touch an unknown (a triangle of held
        // positions only is the first guess whatever the solve does). The change the
        // shape asks of each edge goes to the right-hand side; the normal the moved
        // triangle should have, `F_j` of the template's moved triangle, is the fitted
        // triangle's edges plus those changes (`F_j` maps the template's edges onto them).
        let delta = |v: usize| deltas[v].cast::<f64>();
        let wanted = |j: usize| {
            let [u, v, w] = self.corners(j);
            let f = &self.gradients[j];
            let (uv, vw) = (f * (delta(v) - delta(u)), f * (delta(w) - delta(v)));
            [uv, vw, -(uv + vw)]
        };
        let mut seen = vec![false; self.triangles.len()];
        let mut touched = Vec::new();
        for &i in &rows {
            for &j in self.around(i) {
                let j = j as usize;
                if seen[j] {
                    continue;
                }
                seen[j] = true;
                let [u, v, w] = self.corners(j);
                if deltas[u] == zero && deltas[v] == zero && deltas[w] == zero {
                    continue;
                }
                let change = wanted(j);
                let weight = self.weights[j];
                for ((from, to), g) in self.edges(j).into_iter().zip(&change) {
                    if local[to] != HELD {
                        b[local[to] as usize] += g * weight;
                    }
                    if local[from] != HELD {
                        b[local[from] as usize] -= g * weight;
                    }
                }
                let (fu, fv, fw) = (self.fitted[u], self.fitted[v], self.fitted[w]);
                touched.push(Touched {
                    triangle: j,
                    ideal: (fv - fu + change[0]).cross(&(fw - fu - change[2])),
                    extra: 0.0,
                });
            }
        }

        let mut x: Vec<Vector3<f64>> = rows.iter().map(|&i| guess(i)).collect();
        let mut stiff: Vec<usize> = Vec::new();
        for _ in 0..=STIFFENING_ROUNDS {
            // The stiffened triangles' extra weight on top of the base system; a held
            // end enters their coupling as a known value.
            let (mut diag, mut b) = (diag.clone(), b.clone());
            for &t in &stiff {
                let tri = &touched[t];
                let change = wanted(tri.triangle);
                for ((from, to), g) in self.edges(tri.triangle).into_iter().zip(&change) {
                    let (lf, lt) = (local[from], local[to]);
                    if lt != HELD {
                        let lt = lt as usize;
                        b[lt] += g * tri.extra;
                        diag[lt] += tri.extra;
                        if lf == HELD {
                            b[lt] += guess(from) * tri.extra;
                        }
                    }
                    if lf != HELD {
                        let lf = lf as usize;
                        b[lf] -= g * tri.extra;
                        diag[lf] += tri.extra;
                        if lt == HELD {
                            b[lf] += guess(to) * tri.extra;
                        }
                    }
                }
            }
            let apply = |x: &[Vector3<f64>], y: &mut [Vector3<f64>]| {
                for (k, y) in y.iter_mut().enumerate() {
                    let (from, to) = (start[k], start[k + 1]);
                    let mut acc = x[k] * diag[k];
                    for (&j, &c) in neighbour[from..to].iter().zip(&coupling[from..to]) {
                        acc -= x[j as usize] * c;
                    }
                    *y = acc;
                }
                for &t in &stiff {
                    let tri = &touched[t];
                    for (from, to) in self.edges(tri.triangle) {
                        let (lf, lt) = (local[from], local[to]);
                        if lf != HELD && lt != HELD {
                            y[lf as usize] -= x[lt as usize] * tri.extra;
                            y[lt as usize] -= x[lf as usize] * tri.extra;
                        }
                    }
                }
            };
            conjugate_gradient(&apply, &diag, &b, &mut x);

            // Stiffen every triangle the solution folds: its normal facing away from the
            // one the shape gives it.
            let moved = |v: usize| {
                let d = match local[v] {
                    HELD => guess(v),
                    k => x[k as usize],
                };
                self.fitted[v] + d
            };
            let mut folded = false;
            for (t, tri) in touched.iter_mut().enumerate() {
                let [a, b, c] = self.corners(tri.triangle);
                let (p, q, r) = (moved(a), moved(b), moved(c));
                if (q - p).cross(&(r - p)).dot(&tri.ideal) <= 0.0 {
                    folded = true;
                    if tri.extra == 0.0 {
                        stiff.push(t);
                    }
                    let w = self.weights[tri.triangle];
                    tri.extra = (w + tri.extra) * STIFFENING - w;
                }
            }
            if !folded {
                break;
            }
        }
        for (k, &i) in rows.iter().enumerate() {
            out[i] = x[k].cast::<f32>();
        }
        out
    }
}

/// `local` of a position that keeps its first guess.
const HELD: u32 = u32::MAX;

/// A triangle a shape moves, in that shape's solve: the normal the moved triangle should
/// have, and the extra weight it has for having folded.
struct Touched {
    triangle: usize,
    ideal: Vector3<f64>,
    extra: f64,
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
    let inverse: Vec<f64> = diag.iter().map(|d| 1.0 / d).collect();
    let mut ap = vec![Vector3::zeros(); b.len()];
    apply(x, &mut ap);
    let mut r: Vec<Vector3<f64>> = b.iter().zip(&ap).map(|(b, a)| b - a).collect();
    let mut p: Vec<Vector3<f64>> = r.iter().zip(&inverse).map(|(r, d)| r * *d).collect();
    let mut rz: f64 = r.iter().zip(&p).map(|(r, z)| r.dot(z)).sum();
    let mut rr: f64 = r.iter().map(|r| r.norm_squared()).sum();
    let target = CG_TOLERANCE * CG_TOLERANCE * b.iter().map(|b| b.norm_squared()).sum::<f64>();
    for _ in 0..CG_MAX_ITERATIONS {
        if rr <= target {
            return;
        }
        apply(&p, &mut ap);
        let alpha = rz / p.iter().zip(&ap).map(|(p, a)| p.dot(a)).sum::<f64>();
        if !alpha.is_finite() {
            return;
        }
        let (mut next, mut norm) = (0.0, 0.0);
        for k in 0..b.len() {
            x[k] += p[k] * alpha;
            r[k] -= ap[k] * alpha;
            next += r[k].dot(&r[k]) * inverse[k];
            norm += r[k].norm_squared();
        }
        let beta = next / rz;
        (rz, rr) = (next, norm);
        for k in 0..b.len() {
            p[k] = r[k] * inverse[k] + p[k] * beta;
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
