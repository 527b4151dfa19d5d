//! Radial-basis-function interpolation of feature displacements (SPEC §2–§3).
//!
//! - [`kernel`]: the radial kernels φ (Wendland φ_{3,1}/φ_{3,2}, exponential, r, r³).
//! - [`pighin`]: one global interpolant `Σ c_i φ(‖p − p_i‖) + M p + t` (SPEC §2).
//! - [`thinning`]: nested subsets X_1 ⊂ … ⊂ X_L = X by region-wise thinning (SPEC §3.4).
//! - [`multilevel`]: the Floater–Iske residual recursion with compactly supported
//!   kernels on those subsets (SPEC §3).
//!
//! Every interpolant is linear in the data values (the paper's "elastic mesh" property):
//! the solves depend only on the centres, the values enter as right-hand sides.
//!
//! Units and frames: points, values and kernel lengths are in the caller's units. Fits
//! work internally in a normalised frame (the centres' bounding box centred at the origin
//! and scaled to unit size); that frame never leaks out of this module.

mod eval;
pub mod kernel;
pub mod multilevel;
pub mod pighin;
pub mod thinning;

use nalgebra::{DMatrix, Matrix3, Point3, SymmetricEigen, Vector3};

pub use kernel::{Kernel, WendlandKind};
pub use multilevel::{Multilevel, MultilevelConfig, MultilevelWarning, fit_multilevel};
pub use pighin::{Interpolant, fit};
pub use thinning::{Levels, ThinningConfig, thin, thin_mirrored};

/// Why an interpolant could not be built. Index fields are indices into the caller's
/// centre list.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RbfError {
    #[error("too few points: {needed} needed, {found} given")]
    TooFewPoints { needed: usize, found: usize },
    #[error("centres {a} and {b} coincide")]
    DuplicateCentres { a: usize, b: usize },
    #[error("centre or value {index} is not finite")]
    NonFinite { index: usize },
    #[error("interpolation system is singular: {0}")]
    Singular(String),
    #[error("{centres} centres but {values} values")]
    LengthMismatch { centres: usize, values: usize },
    /// A parameter (kernel length, thinning targets, levels) is unusable.
    #[error("invalid configuration: {0}")]
    InvalidConfig(String),
}

/// The polynomial part of an interpolant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Polynomial {
    /// No polynomial: f(p) = Σ c_i φ(‖p − p_i‖). Needs a positive-definite kernel for a
    /// guaranteed solvable system (it is tried with LU for the others).
    None,
    /// An affine term M p + t with the side conditions Σ c_i = 0, Σ c_i p_iᵀ = 0.
    ///
    /// When the centres do not span 3-D (fewer than 4 points, or all coplanar or
    /// collinear) the affine term is reduced to the directions they do span: constant
    /// plus linear in-plane (coplanar), along the line (collinear), or translation only
    /// (one point). This generalises SPEC §2's "drop M, keep t, Σ c_i = 0 only"; the
    /// reduced term still reproduces every affine function *on the centres' span*, and
    /// M is zero across it.
    Affine,
}

/// Relative distance below which two centres count as the same point (× bounding-box
/// diagonal).
const DUPLICATE_TOLERANCE: f64 = 1e-9;

/// Checks lengths, finiteness and distinctness of centres and values.
pub(crate) fn validate(centres: &[Point3<f64>], values: &[Vector3<f64>]) -> Result<(), RbfError> {
    if centres.len() != values.len() {
        return Err(RbfError::LengthMismatch {
            centres: centres.len(),
            values: values.len(),
        });
    }
    validate_centres(centres)?;
    if let Some(index) = values.iter().position(|v| !v.iter().all(|x| x.is_finite())) {
        return Err(RbfError::NonFinite { index });
    }
    Ok(())
}

/// Checks that there is at least one centre, all finite and pairwise distinct.
pub(crate) fn validate_centres(centres: &[Point3<f64>]) -> Result<(), RbfError> {
    if centres.is_empty() {
        return Err(RbfError::TooFewPoints {
            needed: 1,
            found: 0,
        });
    }
    if let Some(index) = centres
        .iter()
        .position(|p| !p.iter().all(|x| x.is_finite()))
    {
        return Err(RbfError::NonFinite { index });
    }
    let tol = DUPLICATE_TOLERANCE * bbox_diagonal(centres);
    let tol2 = tol * tol;
    for a in 0..centres.len() {
        for b in a + 1..centres.len() {
            // `<=` so that an all-coincident set (diagonal 0) is reported too.
            if (centres[a] - centres[b]).norm_squared() <= tol2 {
                return Err(RbfError::DuplicateCentres { a, b });
            }
        }
    }
    Ok(())
}

/// Diagonal of the axis-aligned bounding box (0 for fewer than two distinct points).
pub fn bbox_diagonal(points: &[Point3<f64>]) -> f64 {
    let (lo, hi) = bbox(points);
    if points.is_empty() {
        0.0
    } else {
        (hi - lo).norm()
    }
}

fn bbox(points: &[Point3<f64>]) -> (Point3<f64>, Point3<f64>) {
    let mut lo = Point3::from(Vector3::repeat(f64::INFINITY));
    let mut hi = Point3::from(Vector3::repeat(f64::NEG_INFINITY));
    for p in points {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    (lo, hi)
}

/// Separation distance q(X) = min_{l<m} ‖x_l − x_m‖ / 2 (SPEC §3.3); +∞ for fewer
/// than two points. O(n²).
pub fn separation_distance(points: &[Point3<f64>]) -> f64 {
    let mut best = f64::INFINITY;
    for a in 0..points.len() {
        for b in a + 1..points.len() {
            best = best.min((points[a] - points[b]).norm_squared());
        }
    }
    best.sqrt() / 2.0
}

/// Fill distance h = max_{x ∈ all} min_{y ∈ subset} ‖x − y‖ of `subset` in `all`
/// (SPEC §3.3); +∞ if `subset` is empty and `all` is not. O(|subset|·|all|).
pub fn fill_distance(subset: &[Point3<f64>], all: &[Point3<f64>]) -> f64 {
    all.iter()
        .map(|x| {
            subset
                .iter()
                .map(|y| (x - y).norm_squared())
                .fold(f64::INFINITY, f64::min)
        })
        .fold(0.0, f64::max)
        .sqrt()
}

/// The normalised frame of a fit: q = (p − origin) · inv_scale puts the centres'
/// bounding box at the origin with its longest side 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Frame {
    pub origin: Vector3<f64>,
    pub inv_scale: f64,
}

impl Frame {
    pub fn of(points: &[Point3<f64>]) -> Frame {
        let (lo, hi) = bbox(points);
        let extent = (hi - lo).max();
        let inv_scale = if extent > 0.0 && extent.is_finite() {
            1.0 / extent
        } else {
            1.0
        };
        Frame {
            origin: (lo.coords + hi.coords) / 2.0,
            inv_scale,
        }
    }

    pub fn to_local(self, p: &Point3<f64>) -> Vector3<f64> {
        (p.coords - self.origin) * self.inv_scale
    }
}

/// Relative singular-value threshold below which the centres are treated as not
/// spanning a direction (coplanar, collinear).
const SPAN_TOLERANCE: f64 = 1e-7;

/// A basis of the affine functions on the span of a point set, in a fit's normalised
/// frame: 1 and `e_j · (q − mean)` for each principal direction `e_j` the points span.
#[derive(Debug, Clone)]
pub(crate) struct AffineBasis {
    mean: Vector3<f64>,
    directions: Vec<Vector3<f64>>,
}

impl AffineBasis {
    /// The basis for normalised points `local`.
    pub fn new(local: &[Vector3<f64>]) -> AffineBasis {
        let n = local.len() as f64;
        let mean = local.iter().sum::<Vector3<f64>>() / n;
        let mut cov = Matrix3::zeros();
        for q in local {
            let d = q - mean;
            cov += d * d.transpose();
        }
        let eig = SymmetricEigen::new(cov);
        let sigma_max = eig.eigenvalues.max().max(0.0).sqrt();
        let mut order: Vec<usize> = (0..3).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
        let directions = order
            .into_iter()
            .filter(|&j| {
                sigma_max > 0.0 && eig.eigenvalues[j].max(0.0).sqrt() > SPAN_TOLERANCE * sigma_max
            })
            .map(|j| eig.eigenvectors.column(j).into_owned())
            .collect();
        AffineBasis { mean, directions }
    }

    /// Number of basis functions (1 to 4).
    pub fn len(&self) -> usize {
        1 + self.directions.len()
    }

    /// The n × len() matrix P of basis functions at the points.
    pub fn matrix(&self, local: &[Vector3<f64>]) -> DMatrix<f64> {
        DMatrix::from_fn(local.len(), self.len(), |i, j| {
            if j == 0 {
                1.0
            } else {
                self.directions[j - 1].dot(&(local[i] - self.mean))
            }
        })
    }

    /// Converts coefficients `a` (len() × 3, one row per basis function) to M, t in
    /// caller units: value(p) = M p + t.
    pub fn to_affine(&self, a: &DMatrix<f64>, frame: &Frame) -> (Matrix3<f64>, Vector3<f64>) {
        // value = a_0 + Σ_j a_j (e_j · (q − mean)), q = (p − origin)·s.
        let mut m_local = Matrix3::zeros();
        for (j, e) in self.directions.iter().enumerate() {
            let a_j = Vector3::new(a[(j + 1, 0)], a[(j + 1, 1)], a[(j + 1, 2)]);
            m_local += a_j * e.transpose();
        }
        let a_0 = Vector3::new(a[(0, 0)], a[(0, 1)], a[(0, 2)]);
        let m = m_local * frame.inv_scale;
        let t = a_0 - m_local * self.mean - m * frame.origin;
        (m, t)
    }
}

/// Vectors as the rows of an n × 3 matrix.
pub(crate) fn vectors_to_rows(v: &[Vector3<f64>]) -> DMatrix<f64> {
    DMatrix::from_fn(v.len(), 3, |i, j| v[i][j])
}
