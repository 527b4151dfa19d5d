//! The single-level interpolant of Pighin et al. 1998 (SPEC §2):
//! f(p) = Σ c_i φ(‖p − p_i‖) + M p + t, with Σ c_i = 0 and Σ c_i p_iᵀ = 0.
//!
//! Solver (dense, n ≈ 48): in the normalised frame, the null-space method for the block
//! system — QR of P = [p 1], Cholesky of ±Q2ᵀΦQ2, C = Q2 γ, then R A = Q1ᵀ(D − ΦC) —
//! with LU on the full block system as the fallback. Without the affine term Φ C = D is
//! solved by Cholesky, LU as the fallback. Every solution is checked against the
//! interpolation conditions before it is returned.

use nalgebra::{DMatrix, Matrix3, Point3, Vector3};

use super::eval::{Evaluator, Shape};
use super::{AffineBasis, Frame, Kernel, Polynomial, RbfError, validate, vectors_to_rows};

/// Largest accepted relative violation of the interpolation conditions by a solve.
const SOLVE_TOLERANCE: f64 = 1e-8;

/// A fitted single-level interpolant. Evaluation is O(n) per point (compact kernels
/// skip centres beyond their support).
#[derive(Debug, Clone, PartialEq)]
pub struct Interpolant {
    /// Centres in caller units.
    centres: Vec<Point3<f64>>,
    kernel: Kernel,
    /// The terms in the fit's normalised frame (coefficients multiply φ of normalised
    /// distances) and the affine part in caller units.
    evaluator: Evaluator,
}

/// Fits the interpolant with `f(centres[i]) = values[i]`.
///
/// Errors: `LengthMismatch`, `TooFewPoints` (no centres), `NonFinite`,
/// `DuplicateCentres` (closer than 1e-9 × bounding-box diagonal), `InvalidConfig` (a
/// kernel length that is not finite and positive), `Singular` (no solve met the
/// interpolation conditions, e.g. r³ without the affine term on a degenerate set).
/// With `Polynomial::Affine` and centres that do not span 3-D, the affine term is
/// reduced to their span (see [`Polynomial::Affine`]). Cost O(n³).
pub fn fit(
    centres: &[Point3<f64>],
    values: &[Vector3<f64>],
    kernel: Kernel,
    polynomial: Polynomial,
) -> Result<Interpolant, RbfError> {
    validate(centres, values)?;
    if !kernel.is_valid() {
        return Err(RbfError::InvalidConfig(format!(
            "kernel length must be finite and positive: {kernel:?}"
        )));
    }
    let frame = Frame::of(centres);
    let local: Vec<Vector3<f64>> = centres.iter().map(|p| frame.to_local(p)).collect();
    let local_kernel = kernel.rescaled(frame.inv_scale);
    let n = local.len();
    let phi = DMatrix::from_fn(n, n, |i, j| local_kernel.eval((local[i] - local[j]).norm()));
    let d = vectors_to_rows(values);

    let (c, m, t) = match polynomial {
        Polynomial::None => {
            let c = solve_plain(&phi, &d, local_kernel)?;
            (c, Matrix3::zeros(), Vector3::zeros())
        }
        Polynomial::Affine => {
            let basis = AffineBasis::new(&local);
            let p = basis.matrix(&local);
            let (c, a) = solve_with_affine(&phi, &p, &d, local_kernel)?;
            let (m, t) = basis.to_affine(&a, &frame);
            (c, m, t)
        }
    };
    let (shape, inv_len) = Shape::of(local_kernel);
    let mut evaluator = Evaluator::new(frame, shape, m, t);
    for (i, q) in local.iter().enumerate() {
        evaluator.push(
            i,
            *q,
            Vector3::new(c[(i, 0)], c[(i, 1)], c[(i, 2)]),
            inv_len,
        );
    }
    Ok(Interpolant {
        centres: centres.to_vec(),
        kernel,
        evaluator,
    })
}

/// Φ C = D: Cholesky for positive-definite kernels, LU otherwise or on failure.
fn solve_plain(
    phi: &DMatrix<f64>,
    d: &DMatrix<f64>,
    kernel: Kernel,
) -> Result<DMatrix<f64>, RbfError> {
    if kernel.is_positive_definite()
        && let Some(chol) = phi.clone().cholesky()
    {
        let c = chol.solve(d);
        if satisfies(&(phi * &c), d) {
            return Ok(c);
        }
    }
    let c = phi
        .clone()
        .lu()
        .solve(d)
        .ok_or_else(|| RbfError::Singular("kernel matrix Φ is singular".into()))?;
    if satisfies(&(phi * &c), d) {
        Ok(c)
    } else {
        Err(RbfError::Singular(
            "kernel matrix Φ is numerically singular".into(),
        ))
    }
}

/// The block system [Φ P; Pᵀ 0][C; A] = [D; 0] by the null-space method, LU on the
/// block as the fallback. Returns (C, A).
fn solve_with_affine(
    phi: &DMatrix<f64>,
    p: &DMatrix<f64>,
    d: &DMatrix<f64>,
    kernel: Kernel,
) -> Result<(DMatrix<f64>, DMatrix<f64>), RbfError> {
    let (n, k) = p.shape();
    if let Some((c, a)) = null_space_solve(phi, p, d, kernel)
        && block_satisfies(phi, p, d, &c, &a)
    {
        return Ok((c, a));
    }
    let mut block = DMatrix::zeros(n + k, n + k);
    block.view_mut((0, 0), (n, n)).copy_from(phi);
    block.view_mut((0, n), (n, k)).copy_from(p);
    block.view_mut((n, 0), (k, n)).copy_from(&p.transpose());
    let mut rhs = DMatrix::zeros(n + k, 3);
    rhs.view_mut((0, 0), (n, 3)).copy_from(d);
    let x = block
        .lu()
        .solve(&rhs)
        .ok_or_else(|| RbfError::Singular("interpolation block system is singular".into()))?;
    let c = x.rows(0, n).into_owned();
    let a = x.rows(n, k).into_owned();
    if block_satisfies(phi, p, d, &c, &a) {
        Ok((c, a))
    } else {
        Err(RbfError::Singular(
            "interpolation block system is numerically singular".into(),
        ))
    }
}

/// QR of P = [Q1 Q2][R; 0]; (Q2ᵀΦQ2) γ = Q2ᵀD by Cholesky (negated for φ = r, which is
/// conditionally *negative* definite of order 1); C = Q2 γ; R A = Q1ᵀ(D − ΦC).
fn null_space_solve(
    phi: &DMatrix<f64>,
    p: &DMatrix<f64>,
    d: &DMatrix<f64>,
    kernel: Kernel,
) -> Option<(DMatrix<f64>, DMatrix<f64>)> {
    let (n, k) = p.shape();
    if n < k {
        return None;
    }
    let qr = p.clone().qr();
    let r = qr.r();
    // Full Qᵀ (n × n): rows 0..k are Q1ᵀ, rows k..n are Q2ᵀ.
    let mut qt = DMatrix::identity(n, n);
    qr.q_tr_mul(&mut qt);
    let q2t = qt.rows(k, n - k);
    let c = if n > k {
        let sign = if matches!(kernel, Kernel::Biharmonic) {
            -1.0
        } else {
            1.0
        };
        let reduced = (q2t * phi * q2t.transpose()) * sign;
        let reduced = (&reduced + reduced.transpose()) * 0.5;
        let gamma = reduced.cholesky()?.solve(&(q2t * d * sign));
        q2t.transpose() * gamma
    } else {
        DMatrix::zeros(n, 3)
    };
    let rhs = qt.rows(0, k) * (d - phi * &c);
    let a = r.solve_upper_triangular(&rhs)?;
    Some((c, a))
}

fn block_satisfies(
    phi: &DMatrix<f64>,
    p: &DMatrix<f64>,
    d: &DMatrix<f64>,
    c: &DMatrix<f64>,
    a: &DMatrix<f64>,
) -> bool {
    let scale = c.abs().max().max(d.abs().max());
    let side = p.transpose() * c;
    satisfies(&(phi * c + p * a), d)
        && side
            .iter()
            .all(|x| x.abs() <= SOLVE_TOLERANCE * scale.max(f64::MIN_POSITIVE))
}

/// Whether `got` matches `want` to SOLVE_TOLERANCE relative to the data's size.
fn satisfies(got: &DMatrix<f64>, want: &DMatrix<f64>) -> bool {
    let scale = want.abs().max();
    got.iter().all(|x| x.is_finite())
        && got
            .iter()
            .zip(want.iter())
            .all(|(g, w)| (g - w).abs() <= SOLVE_TOLERANCE * scale)
}

impl Interpolant {
    /// f(p), p in caller units.
    pub fn eval(&self, p: &Point3<f64>) -> Vector3<f64> {
        let mut out = [Vector3::zeros()];
        self.add_to(std::slice::from_ref(p), &mut out);
        out[0]
    }

    /// f at every point; O(points × centres). Compact kernels cull by squared distance
    /// before the square root.
    pub fn eval_many(&self, points: &[Point3<f64>]) -> Vec<Vector3<f64>> {
        let mut out = vec![Vector3::zeros(); points.len()];
        self.add_to(points, &mut out);
        out
    }

    /// The centres, in caller units and the order they were given.
    pub fn centres(&self) -> &[Point3<f64>] {
        &self.centres
    }

    /// The kernel as given to [`fit`] (caller units).
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// The affine part (M, t) in caller units: M p + t. Zero for `Polynomial::None`.
    pub fn affine(&self) -> (Matrix3<f64>, Vector3<f64>) {
        self.evaluator.affine()
    }

    /// The coefficients c_i. They multiply φ evaluated on distances in the fit's
    /// normalised frame, so they are only meaningful relative to each other.
    pub fn coefficients(&self) -> Vec<Vector3<f64>> {
        self.evaluator.coefficients()
    }

    /// out[j] += f(points[j]).
    pub(crate) fn add_to(&self, points: &[Point3<f64>], out: &mut [Vector3<f64>]) {
        self.evaluator.add_to(points, out);
    }

    pub(crate) fn evaluator(&self) -> &Evaluator {
        &self.evaluator
    }
}
