//! The pinhole camera of a photo and single-view resection (SPEC §5.1–§5.2).
//!
//! Axes as in OpenCV: camera x right, y down, z forward; world → camera is
//! x_c = R X + t and the pixel is (f x_c/z_c + c_x, f y_c/z_c + c_y) after the optional
//! radial distortion (1 + k1 r²) of the normalised coordinates. Square pixels, zero skew,
//! principal point given (the image centre unless the caller knows better). Pixel
//! centres are at integer + 0.5.
//!
//! Resection recovers a camera from 3D points and their pixels: the normalised DLT
//! (Hartley–Zisserman ch. 7) where perspective is visible, the Gold Standard affine
//! camera (H&Z Alg. 7.2) for long lenses, and a nominal pose from the view's yaw; each is
//! refined by Levenberg–Marquardt over pose and focal length, and the caller keeps the
//! best.

use nalgebra::{
    DMatrix, Matrix2x3, Matrix3, Matrix3x4, Point2, Point3, Rotation3, SMatrix, SVector, Vector2,
    Vector3,
};

/// A calibrated pinhole camera (OpenCV axes, world → camera).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Focal length, pixels.
    pub focal_px: f64,
    /// Principal point, pixels.
    pub principal: [f64; 2],
    /// World → camera rotation.
    pub rotation: Rotation3<f64>,
    /// World → camera translation, world units (metres).
    pub translation: Vector3<f64>,
    /// Radial distortion of the normalised coordinates (0: none, the default).
    pub k1: f64,
}

impl Camera {
    /// A camera at `centre` looking at `target`, with `up` (world) pointing up in the
    /// image.
    pub fn look_at(
        centre: Point3<f64>,
        target: Point3<f64>,
        up: Vector3<f64>,
        focal_px: f64,
        principal: [f64; 2],
    ) -> Camera {
        let z = (target - centre).normalize();
        let x = z.cross(&up).normalize();
        let y = z.cross(&x);
        let rotation = Rotation3::from_matrix_unchecked(Matrix3::from_rows(&[
            x.transpose(),
            y.transpose(),
            z.transpose(),
        ]));
        let translation = -(rotation * centre.coords);
        Camera {
            focal_px,
            principal,
            rotation,
            translation,
            k1: 0.0,
        }
    }

    /// A camera `distance` from the origin at yaw `yaw_deg` about +Y (positive toward
    /// +X, the subject's left) and pitch `pitch_deg` (positive: camera above), looking at
    /// the origin, head up.
    pub fn orbit(
        yaw_deg: f64,
        pitch_deg: f64,
        distance: f64,
        focal_px: f64,
        principal: [f64; 2],
    ) -> Camera {
        let (yaw, pitch) = (yaw_deg.to_radians(), pitch_deg.to_radians());
        let centre = Point3::new(
            distance * yaw.sin() * pitch.cos(),
            distance * pitch.sin(),
            distance * yaw.cos() * pitch.cos(),
        );
        Camera::look_at(centre, Point3::origin(), Vector3::y(), focal_px, principal)
    }

    /// The camera centre in world coordinates.
    pub fn centre(&self) -> Point3<f64> {
        Point3::from(-(self.rotation.inverse() * self.translation))
    }

    /// Yaw of the camera centre about +Y, degrees (0 in front, +90 at the subject's
    /// left).
    pub fn yaw_deg(&self) -> f64 {
        let c = self.centre();
        c.x.atan2(c.z).to_degrees()
    }

    /// The point in camera coordinates.
    pub fn to_camera(&self, p: &Point3<f64>) -> Vector3<f64> {
        self.rotation * p.coords + self.translation
    }

    /// The pixel of a world point; `None` behind (or on) the camera plane.
    pub fn project(&self, p: &Point3<f64>) -> Option<Point2<f64>> {
        let q = self.to_camera(p);
        (q.z > 0.0).then(|| self.pixel_of(&q))
    }

    fn pixel_of(&self, q: &Vector3<f64>) -> Point2<f64> {
        let (u, v) = (q.x / q.z, q.y / q.z);
        let d = 1.0 + self.k1 * (u * u + v * v);
        Point2::new(
            self.focal_px * d * u + self.principal[0],
            self.focal_px * d * v + self.principal[1],
        )
    }

    /// The pixel of camera-space point `q` (z > 0) and its derivatives with respect to
    /// q and to ln f.
    fn project_with_jacobian(
        &self,
        q: &Vector3<f64>,
    ) -> (Point2<f64>, Matrix2x3<f64>, Vector2<f64>, Vector2<f64>) {
        let iz = 1.0 / q.z;
        let (u, v) = (q.x * iz, q.y * iz);
        let r2 = u * u + v * v;
        let d = 1.0 + self.k1 * r2;
        let f = self.focal_px;
        // p = f d (u, v) + c; ∂(u, v)/∂q = [[1/z, 0, −u/z], [0, 1/z, −v/z]].
        let duv = Matrix2x3::new(iz, 0.0, -u * iz, 0.0, iz, -v * iz);
        // ∂(d u)/∂(u, v) = d I + 2 k1 (u, v)(u, v)ᵀ.
        let k = 2.0 * self.k1;
        let dd = nalgebra::Matrix2::new(d + k * u * u, k * u * v, k * u * v, d + k * v * v);
        let jq = f * dd * duv;
        let pixel = Point2::new(f * d * u + self.principal[0], f * d * v + self.principal[1]);
        // ∂p/∂ln f = f d (u, v); ∂p/∂k1 = f r² (u, v).
        (
            pixel,
            jq,
            Vector2::new(f * d * u, f * d * v),
            Vector2::new(f * r2 * u, f * r2 * v),
        )
    }

    /// The rasteriser's view of this camera for a `width × height` image (the rasteriser
    /// has no lens distortion: k1 is ignored).
    pub fn raster_view(&self, width: u32, height: u32) -> crate::raster::View {
        crate::raster::View {
            rotation: *self.rotation.matrix(),
            translation: self.translation,
            focal_px: self.focal_px,
            principal: self.principal,
            width,
            height,
        }
    }

    /// The angle (degrees) between this camera's rotation and `other`'s.
    pub fn rotation_error_deg(&self, other: &Camera) -> f64 {
        rotation_angle(&(self.rotation * other.rotation.inverse())).to_degrees()
    }
}

/// The angle of a rotation, radians, accurate near 0 and π alike:
/// atan2(sin θ, cos θ) from the skew part and the trace (a bare acos of the trace loses
/// half the digits near 0 and turns NaN when rounding pushes it past 1).
pub fn rotation_angle(r: &Rotation3<f64>) -> f64 {
    let m = r.matrix();
    let v = Vector3::new(
        m[(2, 1)] - m[(1, 2)],
        m[(0, 2)] - m[(2, 0)],
        m[(1, 0)] - m[(0, 1)],
    );
    (v.norm() / 2.0).atan2((m.trace() - 1.0) / 2.0)
}

/// Focal length in pixels from a 35 mm-equivalent focal length (EXIF
/// `FocalLengthIn35mmFilm`), defined on the diagonal: f_px = f35 · diag_px / 43.27 mm.
pub fn focal_from_35mm(f35_mm: f64, width: u32, height: u32) -> f64 {
    let diagonal = (f64::from(width).powi(2) + f64::from(height).powi(2)).sqrt();
    f35_mm * diagonal / (36.0f64.hypot(24.0))
}

/// Focal length in pixels from the lens focal length and the sensor width (both mm).
pub fn focal_from_sensor(focal_mm: f64, sensor_width_mm: f64, width: u32) -> f64 {
    focal_mm * f64::from(width) / sensor_width_mm
}

/// The focal length to start from when a photo says nothing: 1.2 × image width
/// (a normal lens, SPEC §5.2).
pub fn default_focal(width: u32) -> f64 {
    1.2 * f64::from(width)
}

/// Why a camera could not be resected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ResectError {
    #[error("{needed} point correspondences needed, {got} given")]
    TooFewPoints { needed: usize, got: usize },
    #[error("the points are degenerate for resection ({0})")]
    Degenerate(&'static str),
}

/// Options of the single-view refinement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefineOptions {
    /// Whether the focal length is refined (otherwise kept).
    pub refine_focal: bool,
    /// Huber threshold, pixels (residuals beyond it count linearly).
    pub huber_px: f64,
    pub max_iterations: usize,
}

impl Default for RefineOptions {
    fn default() -> Self {
        RefineOptions {
            refine_focal: true,
            huber_px: 4.5,
            max_iterations: 50,
        }
    }
}

/// A resected camera and its reprojection RMS (pixels) over the given points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Resected {
    pub camera: Camera,
    pub rms_px: f64,
}

/// Hartley normalisation of 2D points: centroid to 0, mean distance √2. Returns the
/// 3×3 similarity T (x̃ = T x).
fn normalise_2d(points: &[Point2<f64>]) -> Matrix3<f64> {
    let n = points.len() as f64;
    let c = points.iter().map(|p| p.coords).sum::<Vector2<f64>>() / n;
    let mean = points.iter().map(|p| (p.coords - c).norm()).sum::<f64>() / n;
    let s = if mean > 0.0 { 2f64.sqrt() / mean } else { 1.0 };
    Matrix3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0)
}

/// Hartley normalisation of 3D points: centroid to 0, mean distance √3 (4×4 T).
fn normalise_3d(points: &[Point3<f64>]) -> nalgebra::Matrix4<f64> {
    let n = points.len() as f64;
    let c = points.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n;
    let mean = points.iter().map(|p| (p.coords - c).norm()).sum::<f64>() / n;
    let s = if mean > 0.0 { 3f64.sqrt() / mean } else { 1.0 };
    let mut t = nalgebra::Matrix4::identity() * s;
    t[(3, 3)] = 1.0;
    t.fixed_view_mut::<3, 1>(0, 3).copy_from(&(-s * c));
    t
}

fn check_counts(
    world: &[Point3<f64>],
    image: &[Point2<f64>],
    needed: usize,
) -> Result<(), ResectError> {
    let got = world.len().min(image.len());
    if world.len() != image.len() || got < needed {
        return Err(ResectError::TooFewPoints { needed, got });
    }
    Ok(())
}

/// The rotation nearest to `m` (SVD), with det +1.
fn nearest_rotation(m: &Matrix3<f64>) -> Rotation3<f64> {
    let svd = m.svd(true, true);
    let (u, vt) = (svd.u.expect("u"), svd.v_t.expect("v_t"));
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        let mut fix = Matrix3::identity();
        fix[(2, 2)] = -1.0;
        r = u * fix * vt;
    }
    Rotation3::from_matrix_unchecked(r)
}

/// Normalised DLT (≥ 6 non-coplanar points): P = argmin ‖A p‖ over ‖p‖ = 1, then the
/// known principal point and square pixels reduce P ~ K [R | t] to (f, R, t) without an
/// RQ decomposition: with C = [[1, 0, c_x], [0, 1, c_y], [0, 0, 1]], C⁻¹P = λ diag(f, f, 1)
/// [R | t], so |row 3| gives λ, the first two rows' norms f, and the rows R (projected on
/// the rotations). The sign of λ puts the points in front of the camera.
pub fn resect_dlt(
    world: &[Point3<f64>],
    image: &[Point2<f64>],
    principal: [f64; 2],
) -> Result<Camera, ResectError> {
    check_counts(world, image, 6)?;
    let ti = normalise_2d(image);
    let tw = normalise_3d(world);
    let n = world.len();
    let mut a = DMatrix::<f64>::zeros(2 * n, 12);
    for (k, (x, p)) in world.iter().zip(image).enumerate() {
        let xw = tw * x.to_homogeneous();
        let xi = ti * p.to_homogeneous();
        for j in 0..4 {
            a[(2 * k, 4 + j)] = -xi.z * xw[j];
            a[(2 * k, 8 + j)] = xi.y * xw[j];
            a[(2 * k + 1, j)] = xi.z * xw[j];
            a[(2 * k + 1, 8 + j)] = -xi.x * xw[j];
        }
    }
    let svd = a.svd(false, true);
    let vt = svd.v_t.ok_or(ResectError::Degenerate("SVD failed"))?;
    let (min_index, _) = svd
        .singular_values
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .ok_or(ResectError::Degenerate("no singular values"))?;
    // A rank below 11 means the points do not fix a projective camera (coplanar).
    let mut sorted: Vec<f64> = svd.singular_values.iter().copied().collect();
    sorted.sort_by(f64::total_cmp);
    if sorted[1] <= 1e-9 * sorted[11] {
        return Err(ResectError::Degenerate("coplanar or collinear points"));
    }
    let v = vt.row(min_index);
    let p_norm = Matrix3x4::from_fn(|r, c| v[4 * r + c]);
    let ti_inv = ti
        .try_inverse()
        .ok_or(ResectError::Degenerate("normalisation"))?;
    let p = ti_inv * p_norm * tw;
    let c_inv = Matrix3::new(
        1.0,
        0.0,
        -principal[0],
        0.0,
        1.0,
        -principal[1],
        0.0,
        0.0,
        1.0,
    );
    let m = c_inv * p;
    let mut lambda = m.fixed_view::<1, 3>(2, 0).norm();
    if !(lambda.is_finite() && lambda > 0.0) {
        return Err(ResectError::Degenerate("camera at infinity"));
    }
    // Points in front: z_c = (row 3 · X + p34)/λ > 0 for most points.
    let in_front = world
        .iter()
        .filter(|x| (m.fixed_view::<1, 3>(2, 0) * x.coords)[0] + m[(2, 3)] > 0.0)
        .count();
    if 2 * in_front < n {
        lambda = -lambda;
    }
    let f = (m.fixed_view::<1, 3>(0, 0).norm() + m.fixed_view::<1, 3>(1, 0).norm())
        / (2.0 * lambda.abs());
    let scale = Matrix3::new(
        1.0 / (f * lambda),
        0.0,
        0.0,
        0.0,
        1.0 / (f * lambda),
        0.0,
        0.0,
        0.0,
        1.0 / lambda,
    );
    let rt = scale * m;
    let rotation = nearest_rotation(&rt.fixed_view::<3, 3>(0, 0).into_owned());
    let translation = rt.column(3).into_owned();
    if !(f.is_finite() && f > 0.0) {
        return Err(ResectError::Degenerate("non-positive focal length"));
    }
    Ok(Camera {
        focal_px: f,
        principal,
        rotation,
        translation,
        k1: 0.0,
    })
}

/// The Gold Standard affine camera (H&Z Alg. 7.2; ≥ 4 non-coplanar points), turned
/// into a perspective camera of focal length `focal_px` at the depth that gives the
/// same image scale: for long lenses, where the DLT's perspective terms are noise.
pub fn resect_affine(
    world: &[Point3<f64>],
    image: &[Point2<f64>],
    principal: [f64; 2],
    focal_px: f64,
) -> Result<Camera, ResectError> {
    check_counts(world, image, 4)?;
    let n = world.len();
    let cw = world.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n as f64;
    let ci = image.iter().map(|p| p.coords).sum::<Vector2<f64>>() / n as f64;
    // Least squares for the two rows of M (2×3) on centred coordinates.
    let mut x = DMatrix::<f64>::zeros(n, 3);
    let mut b = DMatrix::<f64>::zeros(n, 2);
    for (k, (w, p)) in world.iter().zip(image).enumerate() {
        let d = w.coords - cw;
        x.row_mut(k).copy_from(&d.transpose());
        let q = p.coords - ci;
        b[(k, 0)] = q.x;
        b[(k, 1)] = q.y;
    }
    let svd = x.clone().svd(true, true);
    let s = &svd.singular_values;
    if s.iter().copied().fold(f64::INFINITY, f64::min) <= 1e-9 * s.max() {
        return Err(ResectError::Degenerate("coplanar or collinear points"));
    }
    let m = svd
        .solve(&b, 1e-12)
        .map_err(|_| ResectError::Degenerate("affine least squares"))?
        .transpose();
    let (m1, m2) = (
        Vector3::new(m[(0, 0)], m[(0, 1)], m[(0, 2)]),
        Vector3::new(m[(1, 0)], m[(1, 1)], m[(1, 2)]),
    );
    let k = (m1.norm() + m2.norm()) / 2.0;
    if !(k.is_finite() && k > 0.0) {
        return Err(ResectError::Degenerate("zero image scale"));
    }
    let r1 = m1 / k;
    let r2 = m2 / k;
    let r3 = r1.cross(&r2);
    let rotation = nearest_rotation(&Matrix3::from_rows(&[
        r1.transpose(),
        r2.transpose(),
        r3.transpose(),
    ]));
    // Depth of the centroid so that f / Z = k; the centroid maps to the image centroid.
    let z = focal_px / k;
    let rc = rotation * cw;
    let offset = (ci - Vector2::new(principal[0], principal[1])) / focal_px * z;
    let translation = Vector3::new(offset.x - rc.x, offset.y - rc.y, z - rc.z);
    Ok(Camera {
        focal_px,
        principal,
        rotation,
        translation,
        k1: 0.0,
    })
}

/// Huber weight for a residual of norm `r` with threshold `delta`: 1 inside, δ/r beyond
/// (iteratively reweighted least squares).
pub(crate) fn huber_weight(r: f64, delta: f64) -> f64 {
    if r <= delta { 1.0 } else { delta / r }
}

/// Huber cost ρ(r) for threshold δ: r²/2 inside, δ(r − δ/2) beyond.
pub(crate) fn huber_cost(r: f64, delta: f64) -> f64 {
    if r <= delta {
        0.5 * r * r
    } else {
        delta * (r - 0.5 * delta)
    }
}

/// Applies the pose increment (ω, δt) and the ln f increment: R ← exp(ω) R, t ← t + δt,
/// f ← f e^{δ}.
pub(crate) fn apply_increment(
    camera: &Camera,
    omega: Vector3<f64>,
    dt: Vector3<f64>,
    dlnf: f64,
) -> Camera {
    apply_increment_k1(camera, omega, dt, dlnf, 0.0)
}

/// [`apply_increment`] and k1 ← k1 + δk1.
pub(crate) fn apply_increment_k1(
    camera: &Camera,
    omega: Vector3<f64>,
    dt: Vector3<f64>,
    dlnf: f64,
    dk1: f64,
) -> Camera {
    Camera {
        k1: camera.k1 + dk1,
        rotation: Rotation3::new(omega) * camera.rotation,
        translation: Rotation3::new(omega) * camera.translation + dt,
        focal_px: camera.focal_px * dlnf.exp(),
        ..*camera
    }
}

/// Per-observation derivatives of the pixel with respect to the camera's 8 parameters
/// (ω, t, ln f, k1) and to the world point, for the increment of [`apply_increment_k1`]:
/// q' = exp(ω)(R X + t) + δt, so ∂q/∂ω = −[q]×, ∂q/∂t = I, ∂q/∂X = R.
pub(crate) fn observation_jacobian(
    camera: &Camera,
    point: &Point3<f64>,
) -> Option<(Point2<f64>, SMatrix<f64, 2, 8>, Matrix2x3<f64>)> {
    let q = camera.to_camera(point);
    if q.z <= 1e-9 {
        return None;
    }
    let (pixel, jq, jf, jk) = camera.project_with_jacobian(&q);
    let skew = Matrix3::new(0.0, -q.z, q.y, q.z, 0.0, -q.x, -q.y, q.x, 0.0);
    let j_omega = jq * (-skew);
    let mut jc = SMatrix::<f64, 2, 8>::zeros();
    jc.fixed_view_mut::<2, 3>(0, 0).copy_from(&j_omega);
    jc.fixed_view_mut::<2, 3>(0, 3).copy_from(&jq);
    jc.fixed_view_mut::<2, 1>(0, 6).copy_from(&jf);
    jc.fixed_view_mut::<2, 1>(0, 7).copy_from(&jk);
    let jx = jq * camera.rotation.matrix();
    Some((pixel, jc, jx))
}

/// Robust cost of a camera over correspondences: Σ ρ_H(‖π(X) − x‖); points behind the
/// camera cost as much as a residual of 10⁴ px.
fn robust_cost(camera: &Camera, world: &[Point3<f64>], image: &[Point2<f64>], delta: f64) -> f64 {
    world
        .iter()
        .zip(image)
        .map(|(x, p)| match camera.project(x) {
            Some(q) => huber_cost((q - p).norm(), delta),
            None => huber_cost(1e4, delta),
        })
        .sum()
}

/// Reprojection RMS (pixels); infinite if any point is behind the camera.
pub fn reprojection_rms(camera: &Camera, world: &[Point3<f64>], image: &[Point2<f64>]) -> f64 {
    let mut sum = 0.0;
    for (x, p) in world.iter().zip(image) {
        match camera.project(x) {
            Some(q) => sum += (q - p).norm_squared(),
            None => return f64::INFINITY,
        }
    }
    (sum / world.len().max(1) as f64).sqrt()
}

/// Levenberg–Marquardt over the camera's pose (and focal length) with the points fixed,
/// Huber-weighted. Returns the refined camera and its RMS.
pub fn refine(
    camera: &Camera,
    world: &[Point3<f64>],
    image: &[Point2<f64>],
    options: &RefineOptions,
) -> Resected {
    let params = if options.refine_focal { 7 } else { 6 };
    let mut cam = *camera;
    let mut cost = robust_cost(&cam, world, image, options.huber_px);
    let mut mu = 1e-3;
    for _ in 0..options.max_iterations {
        let mut h = SMatrix::<f64, 7, 7>::zeros();
        let mut g = SVector::<f64, 7>::zeros();
        for (x, p) in world.iter().zip(image) {
            let Some((pixel, jc, _)) = observation_jacobian(&cam, x) else {
                continue;
            };
            let jc = jc.fixed_columns::<7>(0).into_owned();
            let r = pixel - p;
            let w = huber_weight(r.norm(), options.huber_px);
            h += w * jc.transpose() * jc;
            g += w * jc.transpose() * r;
        }
        if !options.refine_focal {
            for k in 0..7 {
                h[(6, k)] = 0.0;
                h[(k, 6)] = 0.0;
            }
            h[(6, 6)] = 1.0;
            g[6] = 0.0;
        }
        let mut improved = false;
        for _ in 0..10 {
            let mut damped = h;
            for k in 0..params {
                damped[(k, k)] += mu * h[(k, k)].max(1e-12);
            }
            let Some(step) = damped.cholesky().map(|c| c.solve(&-g)) else {
                mu *= 10.0;
                continue;
            };
            let candidate = apply_increment(
                &cam,
                step.fixed_rows::<3>(0).into_owned(),
                step.fixed_rows::<3>(3).into_owned(),
                step[6],
            );
            let c = robust_cost(&candidate, world, image, options.huber_px);
            if c < cost {
                let gain = (cost - c) / cost.max(1e-300);
                cam = candidate;
                cost = c;
                mu = (mu * 0.3).max(1e-12);
                improved = gain > 1e-10;
                break;
            }
            mu *= 10.0;
        }
        if !improved {
            break;
        }
    }
    Resected {
        camera: cam,
        rms_px: reprojection_rms(&cam, world, image),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> (Vec<Point3<f64>>, Camera) {
        let world: Vec<Point3<f64>> = (0..20)
            .map(|i| {
                let a = i as f64 * 1.3;
                Point3::new(
                    a.sin() * 0.07,
                    (0.7 * a).cos() * 0.09,
                    (1.9 * a).sin() * 0.05,
                )
            })
            .collect();
        let cam = Camera::orbit(30.0, 8.0, 0.8, 1900.0, [800.0, 600.0]);
        (world, cam)
    }

    #[test]
    fn orbit_camera_looks_at_the_origin_with_opencv_axes() {
        let front = Camera::orbit(0.0, 0.0, 1.0, 1000.0, [500.0, 400.0]);
        let p = front.project(&Point3::origin()).unwrap();
        assert!((p - Point2::new(500.0, 400.0)).norm() < 1e-9);
        // +X (the subject's left) appears on the image's right, +Y up appears up.
        let right = front.project(&Point3::new(0.1, 0.0, 0.0)).unwrap();
        let up = front.project(&Point3::new(0.0, 0.1, 0.0)).unwrap();
        assert!(right.x > 500.0 && up.y < 400.0);
        let left = Camera::orbit(90.0, 0.0, 1.0, 1000.0, [500.0, 400.0]);
        assert!((left.centre() - Point3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
        assert!((left.yaw_deg() - 90.0).abs() < 1e-9);
    }

    #[test]
    fn the_analytic_jacobian_matches_finite_differences() {
        let (world, mut cam) = scene();
        cam.k1 = -0.05;
        for x in &world[..5] {
            let (p0, jc, jx) = observation_jacobian(&cam, x).unwrap();
            let h = 1e-7;
            for k in 0..8 {
                let mut d = SVector::<f64, 8>::zeros();
                d[k] = h;
                let c = apply_increment_k1(
                    &cam,
                    d.fixed_rows::<3>(0).into_owned(),
                    d.fixed_rows::<3>(3).into_owned(),
                    d[6],
                    d[7],
                );
                let num = (c.project(x).unwrap() - p0) / h;
                assert!(
                    (num - jc.column(k)).norm() < 1e-4 * (1.0 + num.norm()),
                    "param {k}"
                );
            }
            for k in 0..3 {
                let mut y = *x;
                y[k] += h;
                let num = (cam.project(&y).unwrap() - p0) / h;
                assert!(
                    (num - jx.column(k)).norm() < 1e-3 * (1.0 + num.norm()),
                    "point {k}"
                );
            }
        }
    }

    #[test]
    fn dlt_recovers_a_noise_free_camera() {
        let (world, cam) = scene();
        let image: Vec<Point2<f64>> = world.iter().map(|x| cam.project(x).unwrap()).collect();
        let got = resect_dlt(&world, &image, cam.principal).unwrap();
        assert!(got.rotation_error_deg(&cam) < 1e-6);
        assert!((got.focal_px - cam.focal_px).abs() < 1e-6 * cam.focal_px);
        assert!((got.centre() - cam.centre()).norm() < 1e-8);
    }

    #[test]
    fn affine_start_and_refinement_recover_a_long_lens_camera() {
        let (world, _) = scene();
        let cam = Camera::orbit(-50.0, 5.0, 6.0, 15000.0, [800.0, 600.0]);
        let image: Vec<Point2<f64>> = world.iter().map(|x| cam.project(x).unwrap()).collect();
        let start = resect_affine(&world, &image, cam.principal, 12000.0).unwrap();
        assert!(
            start.rotation_error_deg(&cam) < 3.0,
            "{}",
            start.rotation_error_deg(&cam)
        );
        let refined = refine(&start, &world, &image, &RefineOptions::default());
        assert!(refined.rms_px < 1e-4, "{}", refined.rms_px);
        assert!(refined.camera.rotation_error_deg(&cam) < 0.01);
    }

    #[test]
    fn too_few_or_coplanar_points_are_errors() {
        let (world, cam) = scene();
        let image: Vec<Point2<f64>> = world.iter().map(|x| cam.project(x).unwrap()).collect();
        assert!(matches!(
            resect_dlt(&world[..5], &image[..5], cam.principal),
            Err(ResectError::TooFewPoints { needed: 6, got: 5 })
        ));
        let flat: Vec<Point3<f64>> = world.iter().map(|p| Point3::new(p.x, p.y, 0.0)).collect();
        let image: Vec<Point2<f64>> = flat.iter().map(|x| cam.project(x).unwrap()).collect();
        assert!(matches!(
            resect_dlt(&flat, &image, cam.principal),
            Err(ResectError::Degenerate(_))
        ));
    }

    #[test]
    fn focal_conversions() {
        // A 3:2 frame: the 35 mm equivalent of the full frame's own focal length.
        assert!((focal_from_35mm(36.0, 3600, 2400) - 3600.0).abs() < 1e-9);
        assert!((focal_from_sensor(4.0, 6.4, 4000) - 2500.0).abs() < 1e-9);
    }
}
