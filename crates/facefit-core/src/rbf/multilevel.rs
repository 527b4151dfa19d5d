//! Multilevel interpolation (Floater & Iske 1996; paper §4.1; SPEC §3): a residual
//! recursion over nested levels X_1 ⊂ … ⊂ X_L = X with a compactly supported Wendland
//! kernel per level,
//!
//! s = A + s_1 + … + s_L,  s_k|X_k = (f − A − s_1 − … − s_{k−1})|X_k,
//!
//! so s interpolates every centre. By default A is a least-squares affine fit of all
//! pairs ("level 0", SPEC §3.5) and every level is pure CSRBF (SPD, Cholesky, local).
//! `per_level_affine` switches to the paper's form: no level 0, M^k x + t^k on every
//! level (exact, but a residual on a few fine points then drifts the whole head).
//!
//! Support per level: δ_k = α·q(X_k), clamped to [2.5·h_k, bbox_diag] (h_k the fill
//! distance of X_k in X; the upper bound wins if they cross), then made non-increasing
//! across levels (SPEC §3.3).

use nalgebra::{Matrix3, Point3, Vector3};

use super::eval::{Evaluator, Shape};
use super::{
    AffineBasis, Frame, Levels, Polynomial, RbfError, WendlandKind, bbox_diagonal, fill_distance,
    fit, pighin::Interpolant, separation_distance, validate, vectors_to_rows,
};

/// Multilevel parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MultilevelConfig {
    /// The Wendland function of every level (default φ_{3,1}).
    pub kernel: WendlandKind,
    /// δ_k = α·q(X_k) before clamping (default 10).
    pub alpha: f64,
    /// Paper mode: an affine term on every level instead of one level-0 affine fit
    /// (default false).
    pub per_level_affine: bool,
    /// Whether level 0 fits a least-squares affine map first (default true). Off, the
    /// interpolant is pure CSRBF and vanishes beyond the supports: what region-wise
    /// blending needs for locality.
    pub level0_affine: bool,
    /// Upper bound on every level's support, model units (default none).
    pub max_support: Option<f64>,
}

impl Default for MultilevelConfig {
    fn default() -> Self {
        MultilevelConfig {
            kernel: WendlandKind::Phi31,
            alpha: 10.0,
            per_level_affine: false,
            level0_affine: true,
            max_support: None,
        }
    }
}

/// A recoverable problem of a multilevel fit: the interpolant is still exact.
#[derive(Debug, Clone, PartialEq)]
pub enum MultilevelWarning {
    /// Centre `centre` (caller index) has only `others` other centres of its level
    /// inside its support on level `level` (0-based; SPEC §3.3 warns below 3): the
    /// surface is "bumpy" there.
    SparseSupport {
        level: usize,
        centre: usize,
        others: usize,
    },
}

/// A fitted multilevel interpolant.
#[derive(Debug, Clone, PartialEq)]
pub struct Multilevel {
    /// Level-0 affine part (M, t) in caller units; zero when `per_level_affine`.
    affine: (Matrix3<f64>, Vector3<f64>),
    levels: Vec<Interpolant>,
    /// Every level's terms merged into one list (one pass over the points), with the
    /// sum of all affine parts.
    evaluator: Evaluator,
    /// Support radius δ_k of each level, caller units, coarsest first (non-increasing).
    pub supports: Vec<f64>,
    /// Recoverable problems found while fitting.
    pub warnings: Vec<MultilevelWarning>,
}

/// Minimum number of other same-level centres inside a centre's support before a
/// [`MultilevelWarning::SparseSupport`] is reported.
const MIN_OTHERS_IN_SUPPORT: usize = 3;

/// Fits the multilevel interpolant of `values` at `centres` over `levels` (from
/// [`super::thin`] or [`Levels::single`]).
///
/// Errors: those of [`fit`], plus `InvalidConfig` when the levels are empty, not nested,
/// out of range, or the last is not every index, or α is not finite and positive.
/// Cost O(Σ_k |X_k|³ + L·n·|X_k|).
pub fn fit_multilevel(
    centres: &[Point3<f64>],
    values: &[Vector3<f64>],
    levels: &Levels,
    config: &MultilevelConfig,
) -> Result<Multilevel, RbfError> {
    validate(centres, values)?;
    check_levels(levels, centres.len())?;
    if !(config.alpha.is_finite() && config.alpha > 0.0) {
        return Err(RbfError::InvalidConfig(format!(
            "alpha must be finite and positive: {}",
            config.alpha
        )));
    }
    let affine = if config.per_level_affine || !config.level0_affine {
        (Matrix3::zeros(), Vector3::zeros())
    } else {
        least_squares_affine(centres, values)?
    };
    let mut residual: Vec<Vector3<f64>> = centres
        .iter()
        .zip(values)
        .map(|(p, v)| v - (affine.0 * p.coords + affine.1))
        .collect();

    let diag = bbox_diagonal(centres);
    let diag = if diag > 0.0 { diag } else { 1.0 };
    let polynomial = if config.per_level_affine {
        Polynomial::Affine
    } else {
        Polynomial::None
    };
    let mut fitted = Vec::with_capacity(levels.levels.len());
    let mut supports = Vec::with_capacity(levels.levels.len());
    let mut warnings = Vec::new();
    for (k, level) in levels.levels.iter().enumerate() {
        let pts: Vec<Point3<f64>> = level.iter().map(|&i| centres[i]).collect();
        let q = separation_distance(&pts);
        let h = fill_distance(&pts, centres);
        let mut delta = if q.is_finite() {
            config.alpha * q
        } else {
            diag
        };
        delta = delta.max(2.5 * h).min(diag);
        if let Some(cap) = config.max_support {
            delta = delta.min(cap);
        }
        if let Some(&previous) = supports.last() {
            delta = delta.min(previous);
        }
        supports.push(delta);
        for (a, &i) in level.iter().enumerate() {
            let others = pts
                .iter()
                .enumerate()
                .filter(|&(b, p)| b != a && (p - centres[i]).norm() < delta)
                .count();
            if others < MIN_OTHERS_IN_SUPPORT && level.len() > MIN_OTHERS_IN_SUPPORT {
                warnings.push(MultilevelWarning::SparseSupport {
                    level: k,
                    centre: i,
                    others,
                });
            }
        }
        let targets: Vec<Vector3<f64>> = level.iter().map(|&i| residual[i]).collect();
        let s = fit(
            &pts,
            &targets,
            config.kernel.with_support(delta),
            polynomial,
        )?;
        let mut update = vec![Vector3::zeros(); centres.len()];
        s.add_to(centres, &mut update);
        for (r, u) in residual.iter_mut().zip(&update) {
            *r -= u;
        }
        // At X_k the residual is now zero up to rounding; keep it exactly zero so that
        // rounding does not feed the finer levels.
        for &i in level {
            residual[i] = Vector3::zeros();
        }
        fitted.push(s);
    }
    let shape = Shape::of(config.kernel.with_support(1.0)).0;
    let frame = Frame::of(centres);
    let local: Vec<Vector3<f64>> = centres.iter().map(|p| frame.to_local(p)).collect();
    let mut evaluator = Evaluator::new(frame, shape, affine.0, affine.1);
    for (level, keys) in fitted.iter().zip(&levels.levels) {
        evaluator.absorb(level.evaluator(), keys, &local);
    }
    Ok(Multilevel {
        affine,
        levels: fitted,
        evaluator,
        supports,
        warnings,
    })
}

fn check_levels(levels: &Levels, n: usize) -> Result<(), RbfError> {
    let bad = |why: &str| Err(RbfError::InvalidConfig(format!("levels: {why}")));
    let Some(last) = levels.levels.last() else {
        return bad("no level");
    };
    if last.len() != n || last.iter().enumerate().any(|(a, &i)| a != i) {
        return bad("the last level must be every index 0..n");
    }
    let mut member = vec![false; n];
    for level in &levels.levels {
        if level.is_empty()
            || level.windows(2).any(|w| w[0] >= w[1])
            || level.iter().any(|&i| i >= n)
        {
            return bad("each level must be non-empty, strictly ascending and in range");
        }
        if member
            .iter()
            .enumerate()
            .any(|(i, &m)| m && level.binary_search(&i).is_err())
        {
            return bad("levels must be nested, coarsest first");
        }
        for &i in level {
            member[i] = true;
        }
    }
    Ok(())
}

/// min Σ ‖M p_i + t − d_i‖² over affine maps on the centres' span (reduced like
/// [`Polynomial::Affine`] when they do not span 3-D), by QR.
fn least_squares_affine(
    centres: &[Point3<f64>],
    values: &[Vector3<f64>],
) -> Result<(Matrix3<f64>, Vector3<f64>), RbfError> {
    let frame = Frame::of(centres);
    let local: Vec<Vector3<f64>> = centres.iter().map(|p| frame.to_local(p)).collect();
    let basis = AffineBasis::new(&local);
    let p = basis.matrix(&local);
    let k = basis.len();
    let qr = p.qr();
    let mut rhs = vectors_to_rows(values);
    qr.q_tr_mul(&mut rhs);
    let a = qr
        .r()
        .solve_upper_triangular(&rhs.rows(0, k).into_owned())
        .ok_or_else(|| RbfError::Singular("level-0 affine least squares".into()))?;
    Ok(basis.to_affine(&a, &frame))
}

impl Multilevel {
    /// s(p), p in caller units.
    pub fn eval(&self, p: &Point3<f64>) -> Vector3<f64> {
        self.eval_many(std::slice::from_ref(p))[0]
    }

    /// s at every point: O(points × Σ_k |X_k|).
    pub fn eval_many(&self, points: &[Point3<f64>]) -> Vec<Vector3<f64>> {
        let mut out = vec![Vector3::zeros(); points.len()];
        self.evaluator.add_to(points, &mut out);
        out
    }

    /// `out[j] += s(points[j])`, without allocating.
    pub fn add_to(&self, points: &[Point3<f64>], out: &mut [Vector3<f64>]) {
        self.evaluator.add_to(points, out);
    }

    /// The level-0 affine part (M, t), caller units; zero in paper mode.
    pub fn affine(&self) -> (Matrix3<f64>, Vector3<f64>) {
        self.affine
    }

    /// The per-level interpolants, coarsest first.
    pub fn levels(&self) -> &[Interpolant] {
        &self.levels
    }
}
