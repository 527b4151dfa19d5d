//! Multi-view camera recovery and joint 3D landmark reconstruction (SPEC §5; paper §4.2
//! steps 1–4, with the paper's manual adjust-until-it-matches loop replaced by a joint
//! least-squares solve).
//!
//! 1. Each view is resected from the template's landmarks (normalised DLT, Gold Standard
//!    affine camera, nominal pose from the view's yaw; each refined, the best kept).
//! 2. Landmarks seen in two or more views are triangulated; others start at the template.
//! 3. Bundle adjustment over every camera (pose, focal length) and every observed 3D
//!    landmark: Huber-robust reprojection error, a prior pulling each landmark toward the
//!    template (σ_g = 5% of face width: it keeps profile-only landmarks well posed and
//!    fixes the gauge), an optional left/right symmetry prior and a focal-length prior;
//!    Levenberg–Marquardt on the normal equations with the landmark blocks eliminated
//!    (Schur complement), so a step costs a 35×35 solve whatever the landmark count.
//! 4. Observations beyond 4σ of the robust noise estimate are reported and dropped, views
//!    with a reprojection RMS above 4 px are rejected, and the solve repeats.
//!
//! The gauge. Photos fix a head only up to a similarity (rotation, translation, scale);
//! the template prior picks the one that puts the landmarks closest to the template's, so
//! the reconstruction lives in the template's frame at the template's scale. The
//! "similarity of the template" of SPEC §5.3 is then not a free unknown (it would be the
//! gauge itself); it is reported afterwards as the least-squares similarity from the
//! template's landmarks to the reconstructed ones (Umeyama), and the deformation uses
//! the residual shape differences.
//!
//! Accuracy. On generated subjects the solve is at the Cramér–Rao bound of its
//! information (the landmarks' noise, the focal-length prior, the shape prior, the jaw as
//! distances across its line outside the front view): over repeated noise draws its
//! camera centres err as much as the bound says any estimator must, view by view (the
//! test `the_solve_attains_the_cramer_rao_bound`). The error that is left is mostly
//! lateral: each view's orbit about the head, which a face's shallow depth pins poorly.
//!
//! Warnings are data: a dropped, doubtful or rejected input is named in
//! [`Reconstruction::warnings`]; only input that leaves nothing to solve is an error.

use std::fmt;

use std::sync::OnceLock;

use nalgebra::{DMatrix, DVector, Matrix3, Point2, Point3, Rotation3, SMatrix, Vector3};

use crate::camera::{
    self, Camera, RefineOptions, apply_increment_k1, huber_cost, huber_weight, observation_jacobian,
};
use crate::landmarks::View;
use crate::template::{SurfacePoint, Template};

/// The landmarks marked on one photo.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewObservations {
    pub view: View,
    /// Image size, pixels (after EXIF orientation).
    pub width: u32,
    pub height: u32,
    /// Focal length in pixels when the photo says (EXIF), else estimated.
    pub focal_px: Option<f64>,
    /// The camera's yaw if the client knows it better than the view name, degrees.
    pub yaw_hint_deg: Option<f64>,
    /// Landmark name → pixel (x right, y down, pixel centres at +0.5).
    pub landmarks: Vec<(String, Point2<f64>)>,
}

/// Parameters of the solve (defaults: SPEC §5.3).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolveConfig {
    /// Expected landmark noise, pixels (σ_px).
    pub sigma_px: f64,
    /// Huber threshold in units of σ_px.
    pub huber: f64,
    /// σ_g of the template prior as a fraction of face width.
    pub prior_sigma: f64,
    /// Weight of the left/right symmetry prior (0: off).
    pub symmetry_weight: f64,
    /// One focal length for every view (the photos come from one camera and zoom).
    pub shared_focal: bool,
    /// σ of ln f around the EXIF focal length (the lens' own value: ±0.5%), and around
    /// the default guess without one. With little perspective in a face, focal length
    /// and distance trade off, so the camera distance is only as good as this.
    pub focal_sigma_exif: f64,
    pub focal_sigma_guess: f64,
    /// A view whose reprojection RMS exceeds this (pixels) is rejected.
    pub reject_rms_px: f64,
    /// Whether each view's radial distortion k1 is estimated (off: k1 = 0), with a
    /// N(0, 0.2²) prior that keeps it small where the landmarks do not pin it. A face in
    /// the middle of the frame pins k1 poorly (focal length and pose absorb most of
    /// it): enable when the face spans much of the image.
    pub estimate_k1: bool,
    /// Observations beyond this many robust σ are outliers.
    pub outlier_sigmas: f64,
    /// Silhouette landmarks (ibug68 jaw contour) are fixed surface points only in views
    /// whose nominal yaw is at most this (degrees); elsewhere they slide over the surface
    /// and are matched to the template's occluding contour for the current pose.
    pub silhouette_max_yaw_deg: f64,
    /// A silhouette landmark farther than this (pixels) from every point of the
    /// predicted occluding contour lies on no contour the template explains (it is on
    /// the face, or the contour is hidden) and is dropped with a warning.
    pub silhouette_gate_px: f64,
    pub max_iterations: usize,
}

impl Default for SolveConfig {
    fn default() -> Self {
        SolveConfig {
            sigma_px: 1.5,
            huber: 3.0,
            prior_sigma: 0.05,
            symmetry_weight: 0.0,
            shared_focal: false,
            focal_sigma_exif: 0.005,
            focal_sigma_guess: 1.0,
            reject_rms_px: 4.0,
            estimate_k1: false,
            outlier_sigmas: 4.0,
            silhouette_max_yaw_deg: 15.0,
            silhouette_gate_px: 8.0,
            max_iterations: 100,
        }
    }
}

/// The recovered camera of one view and how well it explains its landmarks.
#[derive(Debug, Clone, PartialEq)]
pub struct RecoveredView {
    pub view: View,
    pub camera: Camera,
    /// Reprojection RMS over the observations used, pixels.
    pub rms_px: f64,
    /// Per landmark used (scheme index): reprojection error, pixels.
    pub residuals: Vec<(usize, f64)>,
    /// Landmarks dropped as outliers, with their error before dropping (pixels).
    pub outliers: Vec<(usize, f64)>,
    /// Silhouette landmarks matched to the occluding contour (scheme index): signed
    /// distance from the contour across it, pixels. Not part of `rms_px` or
    /// `residuals`, which are about fixed surface points.
    pub contour: Vec<(usize, f64)>,
}

/// A similarity x ↦ s R x + t.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    pub scale: f64,
    pub rotation: Rotation3<f64>,
    pub translation: Vector3<f64>,
}

impl Similarity {
    pub fn apply(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.scale * (self.rotation * p.coords) + self.translation)
    }

    /// The least-squares similarity taking `from` onto `to` (Umeyama 1991).
    pub fn fit(from: &[Point3<f64>], to: &[Point3<f64>]) -> Option<Similarity> {
        let n = from.len();
        if n < 3 || to.len() != n {
            return None;
        }
        let mf = from.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n as f64;
        let mt = to.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n as f64;
        let mut cov = Matrix3::zeros();
        let mut var = 0.0;
        for (a, b) in from.iter().zip(to) {
            cov += (b.coords - mt) * (a.coords - mf).transpose();
            var += (a.coords - mf).norm_squared();
        }
        let svd = cov.svd(true, true);
        let (u, vt) = (svd.u?, svd.v_t?);
        let mut d = Matrix3::identity();
        if (u * vt).determinant() < 0.0 {
            d[(2, 2)] = -1.0;
        }
        let r = u * d * vt;
        let scale = (svd.singular_values.component_mul(&d.diagonal())).sum() / var.max(1e-300);
        let rotation = Rotation3::from_matrix_unchecked(r);
        Some(Similarity {
            scale,
            rotation,
            translation: mt - scale * (rotation * mf),
        })
    }
}

/// A statistical shape prior over a scheme's landmarks: X = X⁰ + B α + e with
/// α ~ N(0, I) (identity coefficients in standard deviations) and e ~ N(0, σ_r² I) (what
/// the model does not explain). Built from the template's identity shapes; with it the
/// landmarks move together as faces do, which pins the structure far better than
/// independent priors when a landmark is seen in one or two views (SPEC §5.3's σ_g prior
/// is the model-free fallback).
#[derive(Debug, Clone, PartialEq)]
pub struct ShapeModel {
    scheme: String,
    /// 3n × K: the principal directions of the identities' displacements of every
    /// landmark (x, y, z per landmark, in scheme order), each scaled by its standard
    /// deviation (see [`principal_basis`]).
    basis: DMatrix<f64>,
    /// σ_r, metres.
    pub residual_sigma: f64,
}

impl ShapeModel {
    /// The model of `scheme` from a set of identity shapes of `template` (one
    /// displacement per template position and shape, one standard deviation each).
    pub fn from_shapes(
        template: &Template,
        scheme: &str,
        shapes: &crate::template::ShapeSet<'_>,
        residual_sigma: f64,
    ) -> Option<ShapeModel> {
        let binding = template.scheme(scheme)?;
        let n = binding.bindings.len();
        let mut basis = DMatrix::<f64>::zeros(3 * n, shapes.len());
        for k in 0..shapes.len() {
            let delta = shapes.decode(k);
            for (i, b) in binding.bindings.iter().enumerate() {
                let d = match b.point {
                    SurfacePoint::Vertex(p) => delta[p as usize].cast::<f64>(),
                    SurfacePoint::Barycentric { triangle, weights } => {
                        let tri = template.mesh.triangles[triangle as usize];
                        tri.iter()
                            .zip(weights)
                            .map(|(&v, w)| {
                                let p = template.mesh.vertex_position[v as usize] as usize;
                                delta[p].cast::<f64>() * f64::from(w)
                            })
                            .sum()
                    }
                };
                for a in 0..3 {
                    basis[(3 * i + a, k)] = d[a];
                }
            }
        }
        Some(ShapeModel {
            scheme: scheme.to_string(),
            basis: principal_basis(basis, residual_sigma / 4.0),
            residual_sigma,
        })
    }

    /// The built-in template's model of `scheme` (its ICT identity shapes, σ_r = 1.5 mm),
    /// built once per process and scheme.
    pub fn default_for(scheme: &str) -> Option<&'static ShapeModel> {
        static MODELS: OnceLock<Vec<ShapeModel>> = OnceLock::new();
        MODELS
            .get_or_init(|| {
                let Ok((template, _)) = crate::deform::default_prepared() else {
                    return Vec::new();
                };
                let Ok(lib) = crate::template::default_shapes(template) else {
                    return Vec::new();
                };
                let Some(ids) = lib.set("identities") else {
                    return Vec::new();
                };
                template
                    .schemes
                    .iter()
                    .filter_map(|s| ShapeModel::from_shapes(template, s.scheme.name, ids, 0.0015))
                    .collect()
            })
            .iter()
            .find(|m| m.scheme == scheme)
    }

    /// The prior's precision over the landmarks `set`, in low-rank form.
    fn marginal(&self, set: &[usize]) -> Marginal {
        let basis = self.rows(set);
        let s2 = self.residual_sigma * self.residual_sigma;
        Marginal::new(basis, s2)
    }

    fn rows(&self, set: &[usize]) -> DMatrix<f64> {
        let k = self.basis.ncols();
        DMatrix::from_fn(3 * set.len(), k, |r, c| {
            self.basis[(3 * set[r / 3] + r % 3, c)]
        })
    }

    /// The conditional mean of landmarks `unseen` given the offsets `d_seen` (stacked
    /// x, y, z) of landmarks `seen` from the template: Σ_uo Σ_oo⁻¹ d.
    fn predict(&self, seen: &[usize], d_seen: &DVector<f64>, unseen: &[usize]) -> DVector<f64> {
        let m = self.marginal(seen);
        self.rows(unseen) * (&m.basis_t * m.apply(d_seen))
    }
}

/// The marginal precision of a shape model over a landmark set (Σ_oo⁻¹ with
/// Σ = B Bᵀ + σ_r² I), by the Woodbury identity P = (I − B M⁻¹ Bᵀ) / σ_r² with
/// M = σ_r² I + BᵀB: applied through the K×K factor of M, never formed (3n × 3n).
struct Marginal {
    /// B over the set (3n × K) and Bᵀ.
    basis: DMatrix<f64>,
    basis_t: DMatrix<f64>,
    /// M and its Cholesky factor.
    m: DMatrix<f64>,
    m_chol: nalgebra::linalg::Cholesky<f64, nalgebra::Dyn>,
    s2: f64,
}

impl Marginal {
    fn new(basis: DMatrix<f64>, s2: f64) -> Marginal {
        let k = basis.ncols();
        // Products with Bᵀ as plain matrix products: they run on the blocked kernel.
        let basis_t = basis.transpose();
        let m = DMatrix::<f64>::identity(k, k) * s2 + &basis_t * &basis;
        // M ≥ σ_r² I: its factor exists for any σ_r > 0.
        let m_chol = m.clone().cholesky().unwrap_or_else(|| {
            DMatrix::<f64>::identity(k, k)
                .cholesky()
                .expect("the identity is positive definite")
        });
        Marginal {
            basis,
            basis_t,
            m,
            m_chol,
            s2,
        }
    }

    /// P d.
    fn apply(&self, d: &DVector<f64>) -> DVector<f64> {
        (d - &self.basis * self.m_chol.solve(&(&self.basis_t * d))) / self.s2
    }

    /// The diagonal of P.
    fn diagonal(&self) -> DVector<f64> {
        let x = self.m_chol.solve(&self.basis_t);
        DVector::from_fn(self.basis.nrows(), |r, _| {
            (1.0 - self.basis.row(r).dot(&x.column(r).transpose())) / self.s2
        })
    }
}

/// The prior depends on the basis B only through B Bᵀ, so B may be replaced by U S of
/// its thin SVD B = U S Vᵀ (B V: the same covariance, over every subset of rows too),
/// with its columns in order of variance. Columns whose standard deviation is below
/// `floor` are dropped: beside the residual σ_r in every direction they change the
/// prior's spread by at most 3% when `floor` is σ_r / 4, and the solve's cost is
/// quadratic in the column count (the built-in models keep about 65 of their 100).
fn principal_basis(basis: DMatrix<f64>, floor: f64) -> DMatrix<f64> {
    let svd = basis.clone().svd(true, false);
    let Some(u) = svd.u else {
        return basis;
    };
    let mut order: Vec<usize> = (0..svd.singular_values.len()).collect();
    order.sort_by(|&a, &b| svd.singular_values[b].total_cmp(&svd.singular_values[a]));
    order.retain(|&k| svd.singular_values[k] >= floor);
    DMatrix::from_fn(basis.nrows(), order.len(), |r, c| {
        u[(r, order[c])] * svd.singular_values[order[c]]
    })
}

/// The result of a solve.
#[derive(Debug, Clone, PartialEq)]
pub struct Reconstruction {
    /// The views used, in input order.
    pub views: Vec<RecoveredView>,
    /// Every landmark of the scheme, template frame (see the module notes on the gauge).
    pub points: Vec<Point3<f64>>,
    /// How many used views observed each landmark (0: it is the template's point).
    pub observed: Vec<usize>,
    /// Least-squares similarity from the template's landmarks onto `points` (observed
    /// landmarks only).
    pub similarity: Similarity,
    pub warnings: Vec<SolveWarning>,
    /// Levenberg–Marquardt iterations, all rounds.
    pub iterations: usize,
}

/// Something the solve dropped or doubts; the rest of the result stands.
#[derive(Debug, Clone, PartialEq)]
pub enum SolveWarning {
    LandmarkOutsideImage {
        view: View,
        name: String,
    },
    SilhouetteDropped {
        view: View,
        count: usize,
    },
    Outlier {
        view: View,
        name: String,
        error_px: f64,
    },
    ViewSwapped {
        view: View,
        looks_like: View,
        yaw_deg: f64,
    },
    YawFarFromNominal {
        view: View,
        yaw_deg: f64,
        nominal_deg: f64,
    },
    ViewRejected {
        view: View,
        reason: String,
    },
}

impl fmt::Display for SolveWarning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SolveWarning::LandmarkOutsideImage { view, name } => write!(
                f,
                "view {}: landmark {name} lies outside the image and was ignored",
                view.name()
            ),
            SolveWarning::SilhouetteDropped { view, count } => write!(
                f,
                "view {}: {count} jaw-contour (silhouette) landmarks are not fixed surface \
                 points in this view and lie on no occluding contour of the template: \
                 ignored",
                view.name()
            ),
            SolveWarning::Outlier {
                view,
                name,
                error_px,
            } => write!(
                f,
                "view {}: landmark {name} is {error_px:.1} px from where the other views put \
                 it and was ignored",
                view.name()
            ),
            SolveWarning::ViewSwapped {
                view,
                looks_like,
                yaw_deg,
            } => write!(
                f,
                "view {} looks like {} (camera yaw {yaw_deg:.0}°): are the photos swapped?",
                view.name(),
                looks_like.name()
            ),
            SolveWarning::YawFarFromNominal {
                view,
                yaw_deg,
                nominal_deg,
            } => write!(
                f,
                "view {}: camera yaw {yaw_deg:.0}° is far from the nominal {nominal_deg:.0}°",
                view.name()
            ),
            SolveWarning::ViewRejected { view, reason } => {
                write!(f, "view {} was not used: {reason}", view.name())
            }
        }
    }
}

/// Input that leaves nothing to solve.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SolveError {
    #[error("the template has no landmark scheme {0:?}")]
    UnknownScheme(String),
    #[error("view {view}: landmark {name:?} is not in scheme {scheme}")]
    UnknownLandmark {
        view: &'static str,
        scheme: String,
        name: String,
    },
    #[error("view {view}: landmark {name} is given twice")]
    DuplicateLandmark { view: &'static str, name: String },
    #[error("view {view}: landmark {name} has a non-finite coordinate")]
    NonFinite { view: &'static str, name: String },
    #[error("view {0} is given twice")]
    DuplicateView(&'static str),
    #[error("view {view}: image size {width}×{height} is not usable")]
    BadImageSize {
        view: &'static str,
        width: u32,
        height: u32,
    },
    #[error("no usable view: {0}")]
    NoUsableViews(String),
}

/// Minimum landmarks for a view to be resected.
const MIN_LANDMARKS: usize = 6;

/// One view during the solve.
#[derive(Debug, Clone)]
struct WorkView {
    view: View,
    index: usize,
    camera: Camera,
    focal0: f64,
    focal_sigma: f64,
    /// (landmark, pixel).
    obs: Vec<(usize, Point2<f64>)>,
    outliers: Vec<(usize, f64)>,
    /// Silhouette landmarks of a non-frontal view: (landmark, pixel), matched to the
    /// occluding contour into `contour` each round.
    silhouette: Vec<(usize, Point2<f64>)>,
    contour: Vec<ContourObs>,
}

/// A silhouette landmark of a non-frontal view as a constraint across a curve: an
/// observation of the point `offset` from the landmark's 3D point that constrains only
/// the image direction across the curve (`normal`); along it the landmark slides freely.
///
/// On the side of the jaw turned toward the camera the contour landmarks still follow
/// the jaw line (the curve through the jaw landmarks; offset zero), but where along it
/// an annotator puts them depends on the view: the curve's tangent is free (eos slides
/// them over its model contour the same way). On the side turned away they follow the
/// occluding contour, which moves over the cheek with the pose: there the curve is the
/// template's occluding contour for the current camera, `offset` is the contour point's
/// offset from the landmark on the template (so the contour moves with the subject's
/// estimated jaw).
#[derive(Debug, Clone, Copy)]
struct ContourObs {
    landmark: usize,
    pixel: Point2<f64>,
    offset: Vector3<f64>,
    normal: nalgebra::Vector2<f64>,
    /// The band edge the occluding-contour point lies on; `None` on the jaw line (to
    /// tell when a match changes).
    edge: Option<u32>,
}

/// Recovers the cameras of `views` and the 3D landmarks of `scheme` on `template`, with
/// independent per-landmark priors toward the template (σ_g).
pub fn solve(
    template: &Template,
    scheme: &str,
    views: &[ViewObservations],
    config: &SolveConfig,
) -> Result<Reconstruction, SolveError> {
    solve_with_model(template, scheme, views, config, None)
}

/// [`solve`] with a statistical shape prior (for the built-in template:
/// [`ShapeModel::default_for`]); landmarks no view sees are then predicted from those
/// seen, instead of staying at the template's.
pub fn solve_with_model(
    template: &Template,
    scheme: &str,
    views: &[ViewObservations],
    config: &SolveConfig,
    model: Option<&ShapeModel>,
) -> Result<Reconstruction, SolveError> {
    let model = model.filter(|m| {
        m.scheme == scheme
            && template
                .scheme(scheme)
                .is_some_and(|b| 3 * b.bindings.len() == m.basis.nrows())
    });
    let binding = template
        .scheme(scheme)
        .ok_or_else(|| SolveError::UnknownScheme(scheme.to_string()))?;
    let landmarks = &binding.scheme.landmarks;
    let prior: Vec<Point3<f64>> = binding
        .bindings
        .iter()
        .map(|b| template.surface_point(b.point))
        .collect();
    let face_width = face_width(&prior, landmarks);
    let mut warnings = Vec::new();
    let mut rejected = Vec::new();

    let mut work: Vec<WorkView> = Vec::new();
    for (index, v) in views.iter().enumerate() {
        let name = v.view.name();
        if views[..index].iter().any(|w| w.view == v.view) {
            return Err(SolveError::DuplicateView(name));
        }
        if v.width == 0 || v.height == 0 || v.width > 100_000 || v.height > 100_000 {
            return Err(SolveError::BadImageSize {
                view: name,
                width: v.width,
                height: v.height,
            });
        }
        let mut obs: Vec<(usize, Point2<f64>)> = Vec::with_capacity(v.landmarks.len());
        let mut silhouette = Vec::new();
        let nominal = v.yaw_hint_deg.unwrap_or(v.view.nominal_yaw_deg());
        for (lname, p) in &v.landmarks {
            let i = binding
                .scheme
                .index_of(lname)
                .ok_or_else(|| SolveError::UnknownLandmark {
                    view: name,
                    scheme: scheme.to_string(),
                    name: lname.clone(),
                })?;
            if !(p.x.is_finite() && p.y.is_finite()) {
                return Err(SolveError::NonFinite {
                    view: name,
                    name: lname.clone(),
                });
            }
            if obs.iter().any(|&(j, _)| j == i) {
                return Err(SolveError::DuplicateLandmark {
                    view: name,
                    name: lname.clone(),
                });
            }
            if p.x < 0.0 || p.y < 0.0 || p.x > f64::from(v.width) || p.y > f64::from(v.height) {
                warnings.push(SolveWarning::LandmarkOutsideImage {
                    view: v.view,
                    name: lname.clone(),
                });
                continue;
            }
            if landmarks[i].silhouette && nominal.abs() > config.silhouette_max_yaw_deg {
                silhouette.push((i, *p));
                continue;
            }
            obs.push((i, *p));
        }
        if obs.len() < MIN_LANDMARKS {
            rejected.push(format!(
                "{}: {} usable landmarks, at least {MIN_LANDMARKS} needed",
                name,
                obs.len()
            ));
            warnings.push(SolveWarning::ViewRejected {
                view: v.view,
                reason: format!(
                    "{} usable landmarks, at least {MIN_LANDMARKS} needed",
                    obs.len()
                ),
            });
            continue;
        }
        let principal = [f64::from(v.width) / 2.0, f64::from(v.height) / 2.0];
        let (focal0, focal_sigma) = match v.focal_px {
            Some(f) if f.is_finite() && f > 0.0 => (f, config.focal_sigma_exif),
            _ => (camera::default_focal(v.width), config.focal_sigma_guess),
        };
        match initial_camera(&prior, &obs, principal, focal0, nominal) {
            Some(cam) => work.push(WorkView {
                view: v.view,
                index,
                camera: cam,
                focal0,
                focal_sigma,
                obs,
                outliers: Vec::new(),
                silhouette,
                contour: Vec::new(),
            }),
            None => {
                rejected.push(format!("{name}: no camera explains its landmarks"));
                warnings.push(SolveWarning::ViewRejected {
                    view: v.view,
                    reason: "no camera explains its landmarks".into(),
                });
            }
        }
    }
    if work.is_empty() {
        return Err(SolveError::NoUsableViews(if rejected.is_empty() {
            "no views given".into()
        } else {
            rejected.join("; ")
        }));
    }
    for w in &work {
        check_yaw(w, views[w.index].yaw_hint_deg, &mut warnings);
    }

    let n = prior.len();
    let sigma_g = config.prior_sigma * face_width;
    let mut points = triangulate(&work, &prior, n);
    // The jaw line, for silhouette landmarks outside the frontal view, and the skin
    // around it for those on the side turned away (built only when one is).
    let jaw = work
        .iter()
        .any(|w| !w.silhouette.is_empty())
        .then(|| jaw_lines(template, binding));
    let band_cell = std::cell::OnceCell::new();
    let band = || {
        band_cell
            .get_or_init(|| {
                ContourBand::new(template, landmarks, &prior, CONTOUR_RADIUS * face_width)
            })
            .as_ref()
    };
    let mut iterations = 0;
    let mut rematches = 0;
    let mut model_cache = None;
    // Rounds: solve, then drop outliers and reject bad views, until nothing changes.
    for _round in 0..16 {
        // Before the silhouettes are first matched the cameras need only be close enough
        // to match them against; the solve after matching converges fully.
        let coarse = jaw.is_some() && rematches == 0;
        iterations += bundle_adjust(
            &mut work,
            &mut points,
            &prior,
            landmarks,
            sigma_g,
            config,
            model,
            &mut model_cache,
            if coarse { 1e-2 } else { 1e-9 },
        );
        // The occluding contour depends on the pose: once the cameras are known from the
        // fixed landmarks, match the silhouette landmarks to the contour of the current
        // cameras and solve again, until the matches settle (as eos does per fitting
        // iteration).
        if let Some(jaw) = &jaw
            && rematches < MAX_CONTOUR_MATCHES
        {
            rematches += 1;
            let gate = config.silhouette_gate_px;
            if match_contours(&mut work, &points, &prior, jaw, &band, gate) || coarse {
                continue;
            }
        }
        let mut changed = false;
        // Outliers against the robust noise level of all observations.
        let errors: Vec<f64> = work
            .iter()
            .flat_map(|w| {
                w.obs
                    .iter()
                    .map(|&(i, p)| pixel_error(&w.camera, &points[i], &p))
            })
            .collect();
        let sigma = robust_sigma(&errors);
        let threshold = (config.outlier_sigmas * sigma).max(config.sigma_px);
        // A view far beyond the bound explains its landmarks with no camera (scrambled
        // or another person's): reject it before blaming single landmarks.
        if let Some(w) = remove_worst_view(&mut work, &points, 3.0 * config.reject_rms_px) {
            warnings.push(SolveWarning::ViewRejected {
                view: w.0,
                reason: format!(
                    "reprojection RMS {:.1} px: no camera explains its landmarks",
                    w.1
                ),
            });
            continue;
        }
        // One observation at a time, the worst first: a grossly wrong landmark drags
        // its neighbours in other views past the threshold until it is gone.
        let pts = &points;
        let worst = work
            .iter()
            .enumerate()
            .filter(|(_, w)| w.obs.len() > MIN_LANDMARKS)
            .flat_map(|(k, w)| {
                w.obs
                    .iter()
                    .enumerate()
                    .map(move |(o, &(i, p))| (k, o, i, pixel_error(&w.camera, &pts[i], &p)))
            })
            .filter(|&(.., e)| e > threshold)
            .max_by(|a, b| a.3.total_cmp(&b.3));
        if let Some((k, o, i, e)) = worst {
            let w = &mut work[k];
            w.obs.remove(o);
            w.outliers.push((i, e));
            warnings.push(SolveWarning::Outlier {
                view: w.view,
                name: landmarks[i].name.clone(),
                error_px: e,
            });
            changed = true;
        }
        // Views that still do not fit.
        if !changed
            && let Some((view, rms)) = remove_worst_view(&mut work, &points, config.reject_rms_px)
        {
            warnings.push(SolveWarning::ViewRejected {
                view,
                reason: format!(
                    "reprojection RMS {rms:.1} px exceeds {:.1} px",
                    config.reject_rms_px
                ),
            });
            changed = true;
        }
        if !changed {
            break;
        }
    }

    let mut observed = vec![0usize; n];
    let mut on_contour = vec![false; n];
    for w in &work {
        for &(i, _) in &w.obs {
            observed[i] += 1;
        }
        for c in &w.contour {
            on_contour[c.landmark] = true;
        }
        let dropped = w.silhouette.len() - w.contour.len();
        if dropped > 0 {
            warnings.push(SolveWarning::SilhouetteDropped {
                view: w.view,
                count: dropped,
            });
        }
    }
    // A landmark seen only as a silhouette is still estimated (across its contours).
    let seen: Vec<usize> = (0..n)
        .filter(|&i| observed[i] > 0 || on_contour[i])
        .collect();
    let unseen: Vec<usize> = (0..n)
        .filter(|&i| observed[i] == 0 && !on_contour[i])
        .collect();
    for &i in &unseen {
        points[i] = prior[i];
    }
    if let Some(m) = model
        && !seen.is_empty()
        && !unseen.is_empty()
    {
        let d = DVector::from_fn(3 * seen.len(), |r, _| {
            let i = seen[r / 3];
            points[i][r % 3] - prior[i][r % 3]
        });
        let predicted = m.predict(&seen, &d, &unseen);
        for (k, &i) in unseen.iter().enumerate() {
            points[i] += Vector3::new(predicted[3 * k], predicted[3 * k + 1], predicted[3 * k + 2]);
        }
    }
    let similarity = Similarity::fit(
        &seen.iter().map(|&i| prior[i]).collect::<Vec<_>>(),
        &seen.iter().map(|&i| points[i]).collect::<Vec<_>>(),
    )
    .unwrap_or(Similarity {
        scale: 1.0,
        rotation: Rotation3::identity(),
        translation: Vector3::zeros(),
    });
    let views_out = work
        .iter()
        .map(|w| RecoveredView {
            view: w.view,
            camera: w.camera,
            rms_px: view_rms(w, &points),
            residuals: w
                .obs
                .iter()
                .map(|&(i, p)| (i, pixel_error(&w.camera, &points[i], &p)))
                .collect(),
            outliers: w.outliers.clone(),
            contour: w
                .contour
                .iter()
                .map(|c| {
                    let d = contour_distance(&w.camera, &points[c.landmark], c);
                    (c.landmark, d.unwrap_or(f64::INFINITY))
                })
                .collect(),
        })
        .collect();
    Ok(Reconstruction {
        views: views_out,
        points,
        observed,
        similarity,
        warnings,
        iterations,
    })
}

/// Face width for σ_g: the tragus distance when the scheme has tragi, else the
/// landmarks' x-extent.
fn face_width(prior: &[Point3<f64>], landmarks: &[crate::landmarks::LandmarkDef]) -> f64 {
    let find = |n: &str| landmarks.iter().position(|l| l.name == n);
    if let (Some(a), Some(b)) = (find("tragus_l"), find("tragus_r")) {
        return (prior[a] - prior[b]).norm();
    }
    let (lo, hi) = prior
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p.x), hi.max(p.x))
        });
    (hi - lo).max(1e-3)
}

fn pixel_error(camera: &Camera, point: &Point3<f64>, pixel: &Point2<f64>) -> f64 {
    camera
        .project(point)
        .map_or(f64::INFINITY, |q| (q - pixel).norm())
}

fn view_rms(w: &WorkView, points: &[Point3<f64>]) -> f64 {
    let sum: f64 = w
        .obs
        .iter()
        .map(|&(i, p)| pixel_error(&w.camera, &points[i], &p).powi(2))
        .sum();
    (sum / w.obs.len().max(1) as f64).sqrt()
}

/// Radius of the skin searched for a silhouette landmark's contour point, as a fraction
/// of face width, around the landmark's template point: at 45° the cheek's contour lies
/// a few centimetres medial to the frontal one the landmark is bound to.
const CONTOUR_RADIUS: f64 = 0.25;

/// A silhouette landmark whose surface normal is within acos(this) of the direction to
/// the camera is on the side of the jaw turned toward it (the jaw line), else on the
/// side turned away (the occluding contour).
const NEAR_SIDE_COS: f64 = 0.0;

/// How many times the silhouette landmarks are re-matched to the contour of the
/// current cameras (each followed by a solve; the matches normally settle in two).
const MAX_CONTOUR_MATCHES: usize = 1;

/// The template's skin around its silhouette landmarks, with area-weighted vertex
/// normals and its edges, to find the occluding contour for a camera: the curve where
/// n · (X − C) changes sign, found with sub-edge precision on every edge whose ends face
/// opposite ways (eos matches to the nearest contour vertex; an edge crossing is the same
/// without the mesh's spacing in it).
struct ContourBand {
    positions: Vec<Point3<f64>>,
    normals: Vec<Vector3<f64>>,
    edges: Vec<[u32; 2]>,
    /// Per scheme landmark: the edges within the radius of its template point (empty
    /// unless it is a silhouette landmark).
    near: Vec<Vec<u32>>,
}

/// A silhouette landmark's place on the jaw line: the template's surface normal there
/// and its neighbours along the line (the adjacent silhouette landmarks of the scheme,
/// itself at an end).
#[derive(Debug, Clone, Copy)]
struct JawLine {
    normal: Vector3<f64>,
    prev: usize,
    next: usize,
}

/// The jaw line of each silhouette landmark of `binding` (`None` for the others).
fn jaw_lines(
    template: &Template,
    binding: &crate::template::SchemeBinding,
) -> Vec<Option<JawLine>> {
    let landmarks = &binding.scheme.landmarks;
    let mesh = &template.mesh;
    let is_sil = |k: usize| landmarks.get(k).is_some_and(|l| l.silhouette);
    // Normals of landmarks bound to a vertex: the area-weighted sum around it.
    let mut at_vertex: Vec<(u32, Vector3<f64>)> = binding
        .bindings
        .iter()
        .enumerate()
        .filter_map(|(i, b)| match b.point {
            SurfacePoint::Vertex(p) if is_sil(i) => Some((p, Vector3::zeros())),
            _ => None,
        })
        .collect();
    if !at_vertex.is_empty() {
        // Position → its entry in `at_vertex`, so one pass over the triangles does.
        let mut slot = vec![usize::MAX; mesh.positions.len()];
        for (k, &(p, _)) in at_vertex.iter().enumerate() {
            if let Some(s) = slot.get_mut(p as usize) {
                *s = k;
            }
        }
        for t in 0..mesh.triangles.len() {
            for v in mesh.triangles[t] {
                let k = mesh
                    .vertex_position
                    .get(v as usize)
                    .and_then(|&p| slot.get(p as usize).copied())
                    .unwrap_or(usize::MAX);
                if k != usize::MAX {
                    at_vertex[k].1 += mesh.face_normal(t);
                }
            }
        }
    }
    (0..landmarks.len())
        .map(|i| {
            if !is_sil(i) {
                return None;
            }
            let normal = match binding.bindings[i].point {
                SurfacePoint::Vertex(p) => at_vertex.iter().find(|(q, _)| *q == p)?.1,
                SurfacePoint::Barycentric { triangle, .. } => ((triangle as usize)
                    < mesh.triangles.len())
                .then(|| mesh.face_normal(triangle as usize))?,
            };
            let prev = if i > 0 && is_sil(i - 1) { i - 1 } else { i };
            let next = if is_sil(i + 1) { i + 1 } else { i };
            (prev != next && normal.norm() > 0.0).then(|| JawLine {
                normal: normal.normalize(),
                prev,
                next,
            })
        })
        .collect()
}

impl ContourBand {
    fn new(
        template: &Template,
        landmarks: &[crate::landmarks::LandmarkDef],
        prior: &[Point3<f64>],
        radius: f64,
    ) -> Option<ContourBand> {
        let anchors: Vec<usize> = (0..landmarks.len())
            .filter(|&i| landmarks[i].silhouette)
            .collect();
        if anchors.is_empty() {
            return None;
        }
        let mesh = &template.mesh;
        let r2 = radius * radius;
        let mut local = vec![u32::MAX; mesh.positions.len()];
        let mut positions = Vec::new();
        // The anchors' box grown by the radius rejects most of the head at once.
        let (mut lo, mut hi) = (prior[anchors[0]], prior[anchors[0]]);
        for &i in &anchors {
            lo = lo.inf(&prior[i]);
            hi = hi.sup(&prior[i]);
        }
        let pad = Vector3::repeat(radius);
        let (lo, hi) = (lo - pad, hi + pad);
        for (p, x) in mesh.positions.iter().enumerate() {
            let inside = (0..3).all(|a| x[a] >= lo[a] && x[a] <= hi[a]);
            if inside && anchors.iter().any(|&i| (x - prior[i]).norm_squared() <= r2) {
                local[p] = positions.len() as u32;
                positions.push(*x);
            }
        }
        let mut normals = vec![Vector3::zeros(); positions.len()];
        let mut edges = Vec::new();
        for (part, kind) in mesh.parts.iter().zip(&template.part_kinds) {
            if *kind != crate::template::PartKind::Skin {
                continue;
            }
            for t in part.triangles.clone() {
                let Some(tri) = mesh.triangles.get(t) else {
                    continue;
                };
                let v = tri.map(|r| {
                    mesh.vertex_position.get(r as usize).map_or(u32::MAX, |&p| {
                        local.get(p as usize).copied().unwrap_or(u32::MAX)
                    })
                });
                if v.contains(&u32::MAX) {
                    continue;
                }
                let [a, b, c] = v.map(|k| positions[k as usize]);
                // Twice the area times the unit normal.
                let normal = (b - a).cross(&(c - a));
                for k in 0..3 {
                    normals[v[k] as usize] += normal;
                    let (e0, e1) = (v[k], v[(k + 1) % 3]);
                    if e0 != e1 {
                        edges.push([e0.min(e1), e0.max(e1)]);
                    }
                }
            }
        }
        // An inner edge is listed once from each of its triangles: once is enough.
        edges.sort_unstable();
        edges.dedup();
        for n in &mut normals {
            let len = n.norm();
            if len > 0.0 {
                *n /= len;
            }
        }
        // Each edge to the silhouette landmarks whose radius holds its midpoint.
        let mut near = vec![Vec::new(); landmarks.len()];
        for (e, &[a, b]) in edges.iter().enumerate() {
            let mid =
                Point3::from((positions[a as usize].coords + positions[b as usize].coords) / 2.0);
            for &i in &anchors {
                if (mid - prior[i]).norm_squared() <= r2 {
                    near[i].push(e as u32);
                }
            }
        }
        Some(ContourBand {
            positions,
            normals,
            edges,
            near,
        })
    }

    /// The point of the occluding contour for `camera` nearest in the image to `pixel`,
    /// among the edges near landmark `i`, with the band moved by `shift` (the landmark's
    /// current offset from the template): the match and its image distance.
    fn nearest(
        &self,
        camera: &Camera,
        i: usize,
        anchor: &Point3<f64>,
        shift: Vector3<f64>,
        pixel: &Point2<f64>,
    ) -> Option<(ContourObs, f64)> {
        let centre = camera.centre();
        let mut best: Option<(ContourObs, f64)> = None;
        for &e in &self.near[i] {
            let [a, b] = self.edges[e as usize].map(|k| k as usize);
            let (xa, xb) = (self.positions[a] + shift, self.positions[b] + shift);
            let sa = self.normals[a].dot(&(xa - centre));
            let sb = self.normals[b].dot(&(xb - centre));
            if sa * sb >= 0.0 {
                continue;
            }
            let t = sa / (sa - sb);
            let x = xa + (xb - xa) * t;
            let Some(q) = camera.project(&x) else {
                continue;
            };
            let d = (q - pixel).norm();
            if best.as_ref().is_some_and(|(_, bd)| *bd <= d) {
                continue;
            }
            let n = (self.normals[a] * (1.0 - t) + self.normals[b] * t).normalize();
            let Some(normal) = image_direction(camera, &x, &n) else {
                continue;
            };
            best = Some((
                ContourObs {
                    landmark: i,
                    pixel: *pixel,
                    offset: x - shift - anchor,
                    normal,
                    edge: Some(e),
                },
                d,
            ));
        }
        best
    }
}

/// The unit image direction in which a small step along `dir` at world point `x` moves
/// its pixel (pinhole; distortion neglected).
fn image_direction(
    camera: &Camera,
    x: &Point3<f64>,
    dir: &Vector3<f64>,
) -> Option<nalgebra::Vector2<f64>> {
    let q = camera.to_camera(x);
    let d = camera.rotation * dir;
    if q.z <= 1e-9 {
        return None;
    }
    let v = nalgebra::Vector2::new(d.x * q.z - q.x * d.z, d.y * q.z - q.y * d.z);
    let len = v.norm();
    (len > 1e-12).then(|| v / len)
}

/// Signed distance (pixels) of a silhouette landmark from its contour point's image,
/// across the contour; `None` behind the camera.
fn contour_distance(camera: &Camera, point: &Point3<f64>, c: &ContourObs) -> Option<f64> {
    camera
        .project(&(point + c.offset))
        .map(|q| c.normal.dot(&(q - c.pixel)))
}

/// Matches every view's silhouette landmarks to the nearest point of the occluding
/// contour of its current camera, dropping those farther than `gate_px`; returns whether
/// any match changed (another landmark, or another edge of the contour).
fn match_contours<'a>(
    work: &mut [WorkView],
    points: &[Point3<f64>],
    prior: &[Point3<f64>],
    jaw: &[Option<JawLine>],
    band: &dyn Fn() -> Option<&'a ContourBand>,
    gate_px: f64,
) -> bool {
    let mut changed = false;
    for w in work.iter_mut() {
        let centre = w.camera.centre();
        let matched: Vec<ContourObs> = w
            .silhouette
            .iter()
            .filter_map(|&(i, pixel)| {
                let line = jaw.get(i).copied().flatten()?;
                let toward = (centre - points[i]).normalize();
                if line.normal.dot(&toward) > NEAR_SIDE_COS {
                    // The jaw line, turned toward the camera.
                    let tangent = points[line.next] - points[line.prev];
                    let along = image_direction(&w.camera, &points[i], &tangent)?;
                    let c = ContourObs {
                        landmark: i,
                        pixel,
                        offset: Vector3::zeros(),
                        normal: nalgebra::Vector2::new(-along.y, along.x),
                        edge: None,
                    };
                    contour_distance(&w.camera, &points[i], &c)
                        .filter(|d| d.abs() <= gate_px)
                        .map(|_| c)
                } else {
                    let shift = points[i] - prior[i];
                    band()?
                        .nearest(&w.camera, i, &prior[i], shift, &pixel)
                        .filter(|&(_, d)| d <= gate_px)
                        .map(|(c, _)| c)
                }
            })
            .collect();
        let same = matched.len() == w.contour.len()
            && matched
                .iter()
                .zip(&w.contour)
                .all(|(a, b)| a.landmark == b.landmark && a.edge == b.edge);
        changed |= !same;
        w.contour = matched;
    }
    changed
}

/// Removes the view with the largest reprojection RMS above `bound` (never the last
/// view), returning it and its RMS.
fn remove_worst_view(
    work: &mut Vec<WorkView>,
    points: &[Point3<f64>],
    bound: f64,
) -> Option<(View, f64)> {
    if work.len() < 2 {
        return None;
    }
    let (k, rms) = work
        .iter()
        .enumerate()
        .map(|(k, w)| (k, view_rms(w, points)))
        .filter(|&(_, rms)| rms > bound)
        .max_by(|a, b| a.1.total_cmp(&b.1))?;
    Some((work.remove(k).view, rms))
}

/// σ of 2D Gaussian noise from residual norms: their median is σ√(2 ln 2).
fn robust_sigma(errors: &[f64]) -> f64 {
    if errors.is_empty() {
        return 0.0;
    }
    let mut e: Vec<f64> = errors.iter().copied().filter(|x| x.is_finite()).collect();
    if e.is_empty() {
        return f64::INFINITY;
    }
    e.sort_by(f64::total_cmp);
    e[e.len() / 2] / (2.0 * std::f64::consts::LN_2).sqrt()
}

/// The best of the DLT, affine and nominal-pose starts, each refined against the
/// template's landmarks (which differ from the subject's by millimetres: a wide Huber
/// threshold), by robust cost; the camera must see most points in front.
fn initial_camera(
    prior: &[Point3<f64>],
    obs: &[(usize, Point2<f64>)],
    principal: [f64; 2],
    focal0: f64,
    nominal_yaw: f64,
) -> Option<Camera> {
    let world: Vec<Point3<f64>> = obs.iter().map(|&(i, _)| prior[i]).collect();
    let image: Vec<Point2<f64>> = obs.iter().map(|&(_, p)| p).collect();
    let mut starts: Vec<Camera> = Vec::new();
    if let Ok(c) = camera::resect_dlt(&world, &image, principal) {
        // The DLT's focal length is poorly conditioned on a face; keep its pose.
        starts.push(Camera {
            focal_px: focal0,
            ..c
        });
        if c.focal_px.is_finite() && c.focal_px > 0.2 * focal0 && c.focal_px < 5.0 * focal0 {
            starts.push(c);
        }
    }
    if let Ok(c) = camera::resect_affine(&world, &image, principal, focal0) {
        starts.push(c);
    }
    for yaw in [nominal_yaw, -nominal_yaw] {
        starts.push(nominal_camera(&world, &image, principal, focal0, yaw));
    }
    let options = RefineOptions {
        refine_focal: false,
        huber_px: 20.0,
        max_iterations: 30,
    };
    let cost_of = |camera: &Camera| -> f64 {
        world
            .iter()
            .zip(&image)
            .map(|(x, p)| huber_cost(pixel_error(camera, x, p).min(1e4), 20.0))
            .sum()
    };
    // Each start refined with the focal length held, the best of them then with it free.
    let mut best: Option<(f64, Camera)> = None;
    for start in starts {
        let first = camera::refine(&start, &world, &image, &options).camera;
        let cost = cost_of(&first);
        if cost.is_finite() && best.as_ref().is_none_or(|(b, _)| cost < *b) {
            best = Some((cost, first));
        }
    }
    let (_, first) = best?;
    let refined = camera::refine(
        &first,
        &world,
        &image,
        &RefineOptions {
            refine_focal: true,
            ..options
        },
    )
    .camera;
    // A focal length far from the start means the template could not pin it: keep the
    // fixed-focal solution then.
    let pick = (refined.focal_px / focal0).ln().abs() < 0.7 && cost_of(&refined).is_finite();
    Some(if pick { refined } else { first })
}

/// A camera at `yaw` looking at the points' centroid from the distance that matches
/// their spread in the image.
fn nominal_camera(
    world: &[Point3<f64>],
    image: &[Point2<f64>],
    principal: [f64; 2],
    focal: f64,
    yaw: f64,
) -> Camera {
    let n = world.len() as f64;
    let cw = world.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n;
    let ci = image
        .iter()
        .map(|p| p.coords)
        .sum::<nalgebra::Vector2<f64>>()
        / n;
    let spread3 = (world
        .iter()
        .map(|p| (p.coords - cw).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt();
    let spread2 = (image
        .iter()
        .map(|p| (p.coords - ci).norm_squared())
        .sum::<f64>()
        / n)
        .sqrt();
    let distance = if spread2 > 0.0 {
        focal * spread3 * 0.8 / spread2
    } else {
        1.0
    };
    let mut cam = Camera::orbit(yaw, 0.0, distance, focal, principal);
    // Centre the centroid on its image position.
    let q = cam.to_camera(&Point3::from(cw));
    let shift = (ci - nalgebra::Vector2::new(principal[0], principal[1])) / focal * q.z;
    cam.translation += Vector3::new(shift.x - q.x, shift.y - q.y, 0.0);
    cam
}

/// Warns when a view's camera is far from its nominal yaw, and when it matches another
/// view's nominal yaw instead (a swapped photo).
fn check_yaw(w: &WorkView, hint: Option<f64>, warnings: &mut Vec<SolveWarning>) {
    let yaw = w.camera.yaw_deg();
    let nominal = hint.unwrap_or(w.view.nominal_yaw_deg());
    let gap = |a: f64, b: f64| ((a - b + 540.0) % 360.0 - 180.0).abs();
    if gap(yaw, nominal) <= 25.0 {
        return;
    }
    let closest = View::ALL
        .into_iter()
        .min_by(|a, b| gap(yaw, a.nominal_yaw_deg()).total_cmp(&gap(yaw, b.nominal_yaw_deg())))
        .expect("views");
    if closest != w.view && gap(yaw, closest.nominal_yaw_deg()) <= 25.0 {
        warnings.push(SolveWarning::ViewSwapped {
            view: w.view,
            looks_like: closest,
            yaw_deg: yaw,
        });
    } else {
        warnings.push(SolveWarning::YawFarFromNominal {
            view: w.view,
            yaw_deg: yaw,
            nominal_deg: nominal,
        });
    }
}

/// Linear (DLT) triangulation of every landmark seen in two views or more whose rays
/// meet at more than 2°; a landmark seen once goes to the point of its ray nearest the
/// template's; unseen ones stay at the template's.
fn triangulate(work: &[WorkView], prior: &[Point3<f64>], n: usize) -> Vec<Point3<f64>> {
    let mut points = prior.to_vec();
    for (i, point) in points.iter_mut().enumerate().take(n) {
        let rays: Vec<(&Camera, Point2<f64>)> = work
            .iter()
            .filter_map(|w| w.obs.iter().find(|o| o.0 == i).map(|o| (&w.camera, o.1)))
            .collect();
        let dir = |c: &Camera, p: &Point2<f64>| {
            let d = Vector3::new(
                (p.x - c.principal[0]) / c.focal_px,
                (p.y - c.principal[1]) / c.focal_px,
                1.0,
            );
            (c.rotation.inverse() * d).normalize()
        };
        match rays.len() {
            0 => {}
            1 => {
                let (c, p) = rays[0];
                let (o, r) = (c.centre(), dir(c, &p));
                *point = o + r * r.dot(&(prior[i] - o)).max(0.0);
            }
            _ => {
                let widest = rays
                    .iter()
                    .flat_map(|a| {
                        rays.iter()
                            .map(move |b| dir(a.0, &a.1).dot(&dir(b.0, &b.1)))
                    })
                    .fold(1.0, f64::min);
                if widest > 2f64.to_radians().cos() {
                    continue;
                }
                let mut a = DMatrix::<f64>::zeros(2 * rays.len(), 4);
                for (k, (c, p)) in rays.iter().enumerate() {
                    let m = c.rotation.matrix();
                    let pm = nalgebra::Matrix3x4::from_fn(|r, col| {
                        let kmat = Matrix3::new(
                            c.focal_px,
                            0.0,
                            c.principal[0],
                            0.0,
                            c.focal_px,
                            c.principal[1],
                            0.0,
                            0.0,
                            1.0,
                        );
                        let rt = nalgebra::Matrix3x4::from_fn(|rr, cc| {
                            if cc < 3 {
                                m[(rr, cc)]
                            } else {
                                c.translation[rr]
                            }
                        });
                        (kmat * rt)[(r, col)]
                    });
                    for col in 0..4 {
                        a[(2 * k, col)] = p.x * pm[(2, col)] - pm[(0, col)];
                        a[(2 * k + 1, col)] = p.y * pm[(2, col)] - pm[(1, col)];
                    }
                }
                let svd = a.svd(false, true);
                if let Some(vt) = svd.v_t {
                    let (k, _) = svd
                        .singular_values
                        .iter()
                        .enumerate()
                        .min_by(|a, b| a.1.total_cmp(b.1))
                        .expect("4 singular values");
                    let h = vt.row(k);
                    if h[3].abs() > 1e-12 {
                        let x = Point3::new(h[0] / h[3], h[1] / h[3], h[2] / h[3]);
                        if rays.iter().all(|(c, _)| c.to_camera(&x).z > 0.0)
                            && (x - prior[i]).norm() < 0.1
                        {
                            *point = x;
                        }
                    }
                }
            }
        }
    }
    points
}

/// The unknowns of the camera side: 6 pose parameters per view, then the focal
/// parameters (one shared, or one per view), then each view's k1 when estimated.
struct Layout {
    views: usize,
    shared_focal: bool,
    k1: bool,
}

impl Layout {
    fn focal_count(&self) -> usize {
        if self.shared_focal { 1 } else { self.views }
    }
    fn len(&self) -> usize {
        6 * self.views + self.focal_count() + if self.k1 { self.views } else { 0 }
    }
    fn focal(&self, k: usize) -> usize {
        6 * self.views + if self.shared_focal { 0 } else { k }
    }
    fn k1(&self, k: usize) -> Option<usize> {
        self.k1.then(|| 6 * self.views + self.focal_count() + k)
    }
}

/// σ of the k1 prior.
const K1_SIGMA: f64 = 0.2;

/// Groups of landmarks solved together: pairs of mirror partners when the symmetry
/// prior couples them, single landmarks otherwise.
fn blocks(
    observed: &[bool],
    landmarks: &[crate::landmarks::LandmarkDef],
    symmetric: bool,
) -> Vec<Vec<usize>> {
    let mut out = Vec::new();
    let mut done = vec![false; observed.len()];
    for i in 0..observed.len() {
        if done[i] || !observed[i] {
            continue;
        }
        done[i] = true;
        match landmarks[i].mirror {
            Some(j) if symmetric && observed[j] && !done[j] => {
                done[j] = true;
                out.push(vec![i, j]);
            }
            _ => out.push(vec![i]),
        }
    }
    out
}

/// Total cost (see the module notes) at the current state, with Huber weights on the
/// reprojection terms.
#[allow(clippy::too_many_arguments)]
fn total_cost(
    work: &[WorkView],
    points: &[Point3<f64>],
    prior: &[Point3<f64>],
    landmarks: &[crate::landmarks::LandmarkDef],
    observed: &[bool],
    sigma_g: f64,
    config: &SolveConfig,
    model_prior: Option<&ModelPrior>,
    mirror: &Mirror,
) -> f64 {
    let mut cost = 0.0;
    for w in work {
        for &(i, p) in &w.obs {
            let e = pixel_error(&w.camera, &points[i], &p).min(1e6) / config.sigma_px;
            cost += 2.0 * huber_cost(e, config.huber);
        }
        for c in &w.contour {
            let e = contour_distance(&w.camera, &points[c.landmark], c)
                .map_or(1e6, |d| d.abs().min(1e6))
                / config.sigma_px;
            cost += 2.0 * huber_cost(e, config.huber);
        }
        let lf = (w.camera.focal_px / w.focal0).ln() / w.focal_sigma;
        cost += lf * lf + (w.camera.k1 / K1_SIGMA).powi(2);
    }
    if let Some(m) = model_prior {
        let d = m.offsets(points, prior);
        cost += d.dot(&m.marginal.apply(&d));
    }
    for i in (0..points.len()).filter(|&i| observed[i]) {
        if model_prior.is_none() {
            cost += (points[i] - prior[i]).norm_squared() / (sigma_g * sigma_g);
        }
        if config.symmetry_weight > 0.0
            && model_prior.is_none()
            && let Some(j) = Some(landmarks[i].mirror.unwrap_or(i)).filter(|&j| observed[j])
        {
            let r = mirror.apply(&points[i]) - points[j];
            // Each pair is counted from both ends; midline points once.
            let half = if j == i { 1.0 } else { 0.5 };
            cost += half * config.symmetry_weight * r.norm_squared() / (sigma_g * sigma_g);
        }
    }
    cost
}

/// The shape model's prior over the observed landmarks of one solve: its precision P
/// (low rank, [`Marginal`]), the diagonal of P, and σ_r² M = σ_r² (σ_r² I + BᵀB) for
/// [`ModelPrior::solver`].
struct ModelPrior {
    set: Vec<usize>,
    marginal: Marginal,
    diagonal: DVector<f64>,
    inner: DMatrix<f64>,
}

impl ModelPrior {
    fn new(model: &ShapeModel, set: Vec<usize>) -> ModelPrior {
        let marginal = model.marginal(&set);
        let diagonal = marginal.diagonal();
        let inner = &marginal.m * marginal.s2;
        ModelPrior {
            set,
            marginal,
            diagonal,
            inner,
        }
    }

    /// The solver of V = Λ + P, with Λ the 3×3-block-diagonal data part `v` (its blocks
    /// stacked, 3n × 3) plus the damping μ diag(V). P is I/σ_r² less rank K, so with
    /// Λ' = Λ + I/σ_r² and C = (σ_r² I + BᵀB)⁻¹/σ_r², Woodbury gives
    /// V⁻¹ = Λ'⁻¹ + Y G⁻¹ Yᵀ with Y = Λ'⁻¹B and G = C⁻¹ − BᵀΛ'⁻¹B = σ_r²(σ_r² I + BᵀB) − BᵀY,
    /// positive definite since Λ'⁻¹ ≤ σ_r² I. A K×K Cholesky (K principal directions)
    /// instead of a 3n×3n one.
    fn solver(&self, v: &DMatrix<f64>, mu: f64) -> Option<LowRankSolver> {
        let blocks = v.nrows() / 3;
        let mut lam_inv = Vec::with_capacity(blocks);
        let (basis, s2) = (&self.marginal.basis, self.marginal.s2);
        let mut y = DMatrix::<f64>::zeros(v.nrows(), basis.ncols());
        for k in 0..blocks {
            let mut l: Matrix3<f64> = v.fixed_view::<3, 3>(3 * k, 0).into_owned();
            for a in 0..3 {
                let r = 3 * k + a;
                l[(a, a)] += mu * (v[(r, a)] + self.diagonal[r]).max(1e-9) + 1.0 / s2;
            }
            let li = l.cholesky()?.inverse();
            y.rows_mut(3 * k, 3).copy_from(&(li * basis.rows(3 * k, 3)));
            lam_inv.push(li);
        }
        let g = (&self.inner - &self.marginal.basis_t * &y).cholesky()?;
        let y_t = y.transpose();
        Some(LowRankSolver { lam_inv, y, y_t, g })
    }

    /// Stacked X − X⁰ over the set.
    fn offsets(&self, points: &[Point3<f64>], prior: &[Point3<f64>]) -> DVector<f64> {
        DVector::from_fn(3 * self.set.len(), |r, _| {
            let i = self.set[r / 3];
            points[i][r % 3] - prior[i][r % 3]
        })
    }
}

/// V⁻¹ in the low-rank form of [`ModelPrior::solver`].
struct LowRankSolver {
    lam_inv: Vec<Matrix3<f64>>,
    y: DMatrix<f64>,
    y_t: DMatrix<f64>,
    g: nalgebra::linalg::Cholesky<f64, nalgebra::Dyn>,
}

impl LowRankSolver {
    /// W V⁻¹ Wᵀ = Σ_k W_k Λ'_k⁻¹ W_kᵀ + (L⁻¹ Yᵀ Wᵀ)ᵀ (L⁻¹ Yᵀ Wᵀ), G = L Lᵀ: one product
    /// with Yᵀ instead of the two a solve of Wᵀ takes.
    fn schur(&self, w: &DMatrix<f64>) -> Option<DMatrix<f64>> {
        let z = self
            .g
            .l_dirty()
            .solve_lower_triangular(&(&self.y_t * w.transpose()))?;
        // W Λ'⁻¹, block by block, then one product with Wᵀ.
        let mut wl = DMatrix::<f64>::zeros(w.nrows(), w.ncols());
        for (k, li) in self.lam_inv.iter().enumerate() {
            for r in 0..w.nrows() {
                for a in 0..3 {
                    wl[(r, 3 * k + a)] = (0..3).map(|q| w[(r, 3 * k + q)] * li[(q, a)]).sum();
                }
            }
        }
        Some(z.transpose() * z + wl * w.transpose())
    }

    fn solve(&self, r: &DMatrix<f64>) -> DMatrix<f64> {
        let mut out = &self.y * self.g.solve(&(&self.y_t * r));
        for (k, li) in self.lam_inv.iter().enumerate() {
            let part = li * r.rows(3 * k, 3);
            let mut rows = out.rows_mut(3 * k, 3);
            rows += part;
        }
        out
    }
}

/// The solve of one landmark block: dense Cholesky, or the shape model's low-rank form.
enum BlockSolver {
    Dense(nalgebra::linalg::Cholesky<f64, nalgebra::Dyn>),
    LowRank(LowRankSolver),
}

impl BlockSolver {
    fn solve(&self, r: &DMatrix<f64>) -> DMatrix<f64> {
        match self {
            BlockSolver::Dense(c) => c.solve(r),
            BlockSolver::LowRank(l) => l.solve(r),
        }
    }

    /// W V⁻¹ Wᵀ.
    fn schur(&self, w: &DMatrix<f64>) -> Option<DMatrix<f64>> {
        match self {
            BlockSolver::Dense(c) => Some(w * c.solve(&w.transpose())),
            BlockSolver::LowRank(l) => l.schur(w),
        }
    }

    fn solve_vector(&self, r: &DVector<f64>) -> DVector<f64> {
        let m = DMatrix::from_column_slice(r.len(), 1, r.as_slice());
        DVector::from_column_slice(self.solve(&m).as_slice())
    }
}

/// The reflection across the mid-sagittal plane fitted to the current landmarks
/// (SPEC §5.3): X ↦ M X + c with M = I − 2nnᵀ, c = 2 d n, n the mean direction from
/// right to left partners and d placing the plane through the pairs' midpoints and the
/// midline landmarks. Held fixed within one LM iteration.
#[derive(Debug, Clone, Copy)]
struct Mirror {
    m: Matrix3<f64>,
    c: Vector3<f64>,
}

impl Mirror {
    fn fit(
        points: &[Point3<f64>],
        landmarks: &[crate::landmarks::LandmarkDef],
        observed: &[bool],
    ) -> Mirror {
        let mut normal = Vector3::zeros();
        let mut centre = Vector3::zeros();
        let mut count = 0.0;
        for (i, l) in landmarks.iter().enumerate().filter(|&(i, _)| observed[i]) {
            match l.mirror {
                Some(j) if j != i && observed[j] => {
                    // Orient every pair the same way (toward +x of the frame).
                    let d = points[i] - points[j];
                    normal += if d.x >= 0.0 { d } else { -d };
                    centre += (points[i].coords + points[j].coords) / 2.0;
                    count += 1.0;
                }
                Some(_) => {}
                None => {
                    centre += points[i].coords;
                    count += 1.0;
                }
            }
        }
        let n = if normal.norm() > 0.0 {
            normal.normalize()
        } else {
            Vector3::x()
        };
        let d = if count > 0.0 {
            n.dot(&(centre / count))
        } else {
            0.0
        };
        Mirror {
            m: Matrix3::identity() - 2.0 * n * n.transpose(),
            c: 2.0 * d * n,
        }
    }

    fn apply(&self, p: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.m * p.coords + self.c)
    }
}

/// Levenberg–Marquardt bundle adjustment with the landmark blocks eliminated. Returns
/// the number of iterations (it stops once an accepted step gains less than `min_gain`
/// of the cost).
#[allow(clippy::too_many_arguments)]
fn bundle_adjust(
    work: &mut [WorkView],
    points: &mut [Point3<f64>],
    prior: &[Point3<f64>],
    landmarks: &[crate::landmarks::LandmarkDef],
    sigma_g: f64,
    config: &SolveConfig,
    model: Option<&ShapeModel>,
    model_cache: &mut Option<ModelPrior>,
    min_gain: f64,
) -> usize {
    let n = points.len();
    let mut observed = vec![false; n];
    for w in work.iter() {
        for &(i, _) in &w.obs {
            observed[i] = true;
        }
        for c in &w.contour {
            observed[c.landmark] = true;
        }
    }
    // With a shape model every observed landmark is one block (the model couples them);
    // its symmetry is the faces', so the symmetry prior applies only without one.
    let symmetric = config.symmetry_weight > 0.0 && model.is_none();
    // The model's marginal precision over the observed set costs more than an
    // iteration; the set rarely changes between rounds, so it is kept.
    if let Some(m) = model {
        let set: Vec<usize> = (0..n).filter(|&i| observed[i]).collect();
        if model_cache.as_ref().is_none_or(|c| c.set != set) {
            *model_cache = Some(ModelPrior::new(m, set));
        }
    }
    let model_prior = model.and(model_cache.as_ref());
    let blocks = match model_prior {
        Some(m) => vec![m.set.clone()],
        None => blocks(&observed, landmarks, symmetric),
    };
    let mut block_of = vec![(usize::MAX, 0usize); n];
    for (b, members) in blocks.iter().enumerate() {
        for (slot, &i) in members.iter().enumerate() {
            block_of[i] = (b, slot);
        }
    }
    let layout = Layout {
        views: work.len(),
        shared_focal: config.shared_focal,
        k1: config.estimate_k1,
    };
    if config.shared_focal && !work.is_empty() {
        // One focal length: start every view from their geometric mean.
        let mean =
            (work.iter().map(|w| w.camera.focal_px.ln()).sum::<f64>() / work.len() as f64).exp();
        for w in work.iter_mut() {
            w.camera.focal_px = mean;
        }
    }
    let c = layout.len();
    let inv_sg2 = 1.0 / (sigma_g * sigma_g);
    let mut mu = 1e-4;
    let mut iterations = 0;
    while iterations < config.max_iterations {
        iterations += 1;
        // The mirror plane follows the landmarks; within an iteration it is fixed.
        let mirror = Mirror::fit(points, landmarks, &observed);
        let cost_of = |work: &[WorkView], points: &[Point3<f64>]| {
            total_cost(
                work,
                points,
                prior,
                landmarks,
                &observed,
                sigma_g,
                config,
                model_prior,
                &mirror,
            )
        };
        let cost = cost_of(work, points);
        // Normal equations: camera block u, landmark blocks v_b, coupling w_b.
        let mut u = DMatrix::<f64>::zeros(c, c);
        let mut gc = DVector::<f64>::zeros(c);
        // With the shape model the data part of its one block is 3×3-block-diagonal
        // (each observation sees one landmark): only the diagonal blocks are kept,
        // stacked (3n × 3).
        let stacked = model_prior.is_some();
        let block_col = |slot: usize| if stacked { 0 } else { 3 * slot };
        let mut v: Vec<DMatrix<f64>> = blocks
            .iter()
            .map(|m| DMatrix::zeros(3 * m.len(), if stacked { 3 } else { 3 * m.len() }))
            .collect();
        let mut wb: Vec<DMatrix<f64>> = blocks
            .iter()
            .map(|m| DMatrix::zeros(c, 3 * m.len()))
            .collect();
        let mut gb: Vec<DVector<f64>> =
            blocks.iter().map(|m| DVector::zeros(3 * m.len())).collect();
        for (k, w) in work.iter().enumerate() {
            // Camera-side parameter of each Jacobian column (k1's last, if estimated).
            let mut idx: Vec<usize> = (6 * k..6 * k + 6).collect();
            idx.push(layout.focal(k));
            idx.extend(layout.k1(k));
            let np = idx.len();
            // Fixed surface points, then contour points (the landmark plus its offset to
            // the contour), whose residual is its component across the contour: with the
            // projector P = n nᵀ, r ↦ P r and J ↦ P J give exactly that term's normal
            // equations (Pᵀ P = P).
            let terms = w
                .obs
                .iter()
                .map(|&(i, p)| (i, p, Vector3::zeros(), None))
                .chain(
                    w.contour
                        .iter()
                        .map(|c| (c.landmark, c.pixel, c.offset, Some(c.normal))),
                );
            for (i, p, offset, normal) in terms {
                let Some((pixel, jc, jx)) = observation_jacobian(&w.camera, &(points[i] + offset))
                else {
                    continue;
                };
                let mut r = (pixel - p) / config.sigma_px;
                let mut jc = jc.columns(0, np).into_owned() / config.sigma_px;
                let mut jx = jx / config.sigma_px;
                if let Some(nrm) = normal {
                    let proj = nrm * nrm.transpose();
                    r = proj * r;
                    jc = proj * jc;
                    jx = proj * jx;
                }
                let weight = huber_weight(r.norm(), config.huber);
                let (b, slot) = block_of[i];
                let h_cc = weight * jc.transpose() * &jc;
                let g_c = weight * jc.transpose() * r;
                for a in 0..np {
                    gc[idx[a]] += g_c[a];
                    for bb in 0..np {
                        u[(idx[a], idx[bb])] += h_cc[(a, bb)];
                    }
                }
                let h_cx = weight * jc.transpose() * jx;
                for a in 0..np {
                    for q in 0..3 {
                        wb[b][(idx[a], 3 * slot + q)] += h_cx[(a, q)];
                    }
                }
                let h_xx = weight * jx.transpose() * jx;
                let g_x = weight * jx.transpose() * r;
                for a in 0..3 {
                    gb[b][3 * slot + a] += g_x[a];
                    for q in 0..3 {
                        v[b][(3 * slot + a, block_col(slot) + q)] += h_xx[(a, q)];
                    }
                }
            }
            // Focal prior.
            let fi = layout.focal(k);
            let lf = (w.camera.focal_px / w.focal0).ln() / w.focal_sigma;
            u[(fi, fi)] += 1.0 / (w.focal_sigma * w.focal_sigma);
            gc[fi] += lf / w.focal_sigma;
            if let Some(ki) = layout.k1(k) {
                u[(ki, ki)] += 1.0 / (K1_SIGMA * K1_SIGMA);
                gc[ki] += w.camera.k1 / (K1_SIGMA * K1_SIGMA);
            }
        }
        for (b, members) in blocks.iter().enumerate() {
            if let Some(m) = model_prior {
                // Shape-model prior: dᵀ P d over the one block (its Hessian P enters
                // the solve in low-rank form, `ModelPrior::solver`; v keeps the data).
                gb[b] += m.marginal.apply(&m.offsets(points, prior));
                continue;
            }
            for (slot, &i) in members.iter().enumerate() {
                // Template prior.
                let r = (points[i] - prior[i]) * inv_sg2;
                for a in 0..3 {
                    v[b][(3 * slot + a, 3 * slot + a)] += inv_sg2;
                    gb[b][3 * slot + a] += r[a];
                }
            }
            if symmetric {
                add_symmetry(
                    &mut v[b],
                    &mut gb[b],
                    members,
                    points,
                    landmarks,
                    config.symmetry_weight * inv_sg2,
                    &mirror,
                );
            }
        }

        let mut accepted = false;
        for _ in 0..12 {
            let mut s = u.clone();
            for a in 0..c {
                s[(a, a)] += mu * u[(a, a)].max(1e-9);
            }
            let mut rhs = -gc.clone();
            let mut v_inv = Vec::with_capacity(blocks.len());
            let mut ok = true;
            for b in 0..blocks.len() {
                // V_b is symmetric positive definite (data, prior, damping): Cholesky,
                // and V_b⁻¹ W_bᵀ by solving rather than inverting.
                let solver = match model_prior {
                    Some(m) => m.solver(&v[b], mu).map(BlockSolver::LowRank),
                    None => {
                        let mut vb = v[b].clone();
                        for a in 0..vb.nrows() {
                            vb[(a, a)] += mu * v[b][(a, a)].max(1e-9);
                        }
                        vb.cholesky().map(BlockSolver::Dense)
                    }
                };
                let Some(solver) = solver else {
                    ok = false;
                    break;
                };
                let Some(schur) = solver.schur(&wb[b]) else {
                    ok = false;
                    break;
                };
                s -= schur;
                rhs += &wb[b] * solver.solve_vector(&gb[b]);
                v_inv.push(solver);
            }
            let step_c = ok
                .then(|| s.clone().cholesky().map(|ch| ch.solve(&rhs)))
                .flatten();
            let Some(step_c) = step_c else {
                mu *= 10.0;
                continue;
            };
            // Candidate state.
            let mut cand_work = work.to_vec();
            for (k, w) in cand_work.iter_mut().enumerate() {
                let d = |a: usize| step_c[6 * k + a];
                w.camera = apply_increment_k1(
                    &w.camera,
                    Vector3::new(d(0), d(1), d(2)),
                    Vector3::new(d(3), d(4), d(5)),
                    step_c[layout.focal(k)],
                    layout.k1(k).map_or(0.0, |i| step_c[i]),
                );
            }
            let mut cand_points = points.to_vec();
            for (b, members) in blocks.iter().enumerate() {
                let step_b = v_inv[b].solve_vector(&(-&gb[b] - wb[b].transpose() * &step_c));
                for (slot, &i) in members.iter().enumerate() {
                    cand_points[i] +=
                        Vector3::new(step_b[3 * slot], step_b[3 * slot + 1], step_b[3 * slot + 2]);
                }
            }
            let cand_cost = cost_of(&cand_work, &cand_points);
            if cand_cost.is_finite() && cand_cost < cost {
                let gain = (cost - cand_cost) / cost.max(1e-300);
                for (w, cw) in work.iter_mut().zip(cand_work) {
                    w.camera = cw.camera;
                }
                points.copy_from_slice(&cand_points);
                mu = (mu * 0.3).max(1e-12);
                accepted = gain > min_gain;
                break;
            }
            mu *= 10.0;
        }
        if !accepted {
            break;
        }
    }
    iterations
}

/// The symmetry prior's terms inside one block: r = S X_i − X_j for a mirror pair, or
/// r = S X_i − X_i (x = 0) for a midline landmark.
fn add_symmetry(
    v: &mut DMatrix<f64>,
    g: &mut DVector<f64>,
    members: &[usize],
    points: &[Point3<f64>],
    landmarks: &[crate::landmarks::LandmarkDef],
    weight: f64,
    mirror: &Mirror,
) {
    let s: SMatrix<f64, 3, 3> = mirror.m;
    match members {
        [i] if landmarks[*i].mirror.is_none_or(|j| j == *i) => {
            // r = S(X) − X = (M − I) X + c; ∂r/∂X = M − I.
            let j = s - Matrix3::identity();
            let r = mirror.apply(&points[*i]) - points[*i];
            let h = j.transpose() * j;
            let gr = j.transpose() * r;
            for a in 0..3 {
                for b in 0..3 {
                    v[(a, b)] += weight * h[(a, b)];
                }
                g[a] += weight * gr[a];
            }
        }
        [i, j] => {
            let r = mirror.apply(&points[*i]) - points[*j];
            // ∂r/∂X_i = S, ∂r/∂X_j = −I.
            for a in 0..3 {
                for b in 0..3 {
                    v[(a, b)] += weight * (s.transpose() * s)[(a, b)];
                    v[(3 + a, 3 + b)] += weight * if a == b { 1.0 } else { 0.0 };
                    v[(a, 3 + b)] -= weight * s[(b, a)];
                    v[(3 + a, b)] -= weight * s[(a, b)];
                }
                g[a] += weight * (s.transpose() * r)[a];
                g[3 + a] -= weight * r[a];
            }
        }
        _ => {}
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A 3n × k matrix of entries in ±1 cm from a seed.
    fn basis(n: usize, k: usize, seed: u64) -> DMatrix<f64> {
        let mut x = seed | 1;
        DMatrix::from_fn(3 * n, k, |_, _| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            ((x >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 0.02
        })
    }

    /// Σ⁻¹ with Σ = B Bᵀ + σ² I, formed and inverted densely.
    fn dense_precision(b: &DMatrix<f64>, s2: f64) -> DMatrix<f64> {
        let n = b.nrows();
        (b * b.transpose() + DMatrix::<f64>::identity(n, n) * s2)
            .try_inverse()
            .unwrap()
    }

    proptest! {
        /// The low-rank marginal applies and has the diagonal of the dense precision.
        #[test]
        fn marginal_matches_the_dense_precision(
            n in 2usize..12, k in 1usize..20, seed in any::<u64>(), sigma in 0.0005f64..0.005,
        ) {
            let b = basis(n, k, seed);
            let s2 = sigma * sigma;
            let dense = dense_precision(&b, s2);
            let m = Marginal::new(b.clone(), s2);
            let d = DVector::from_fn(3 * n, |r, _| ((r * 7919 + 13) % 17) as f64 * 1e-3 - 8e-3);
            let scale = dense.amax();
            prop_assert!((m.apply(&d) - &dense * &d).amax() <= 1e-8 * scale * d.amax() * (3 * n) as f64);
            prop_assert!((m.diagonal() - dense.diagonal()).amax() <= 1e-8 * scale);
        }

        /// The principal basis keeps B Bᵀ (no column under the floor), over any subset
        /// of landmarks too, and drops only columns under the floor.
        #[test]
        fn principal_basis_keeps_the_covariance(
            n in 2usize..12, k in 1usize..20, seed in any::<u64>(),
        ) {
            let b = basis(n, k, seed);
            let p = principal_basis(b.clone(), 0.0);
            let full = &b * b.transpose();
            prop_assert!((&p * p.transpose() - &full).amax() <= 1e-12);
            let rows: Vec<usize> = (0..3 * n).filter(|r| r % 2 == 0).collect();
            let sub = |m: &DMatrix<f64>| DMatrix::from_fn(rows.len(), m.ncols(), |r, c| m[(rows[r], c)]);
            let (bs, ps) = (sub(&b), sub(&p));
            prop_assert!((&ps * ps.transpose() - &bs * bs.transpose()).amax() <= 1e-12);
            // A floor drops exactly the directions of smaller spread.
            let floor = 0.01;
            let t = principal_basis(b.clone(), floor);
            let spreads: Vec<f64> = (0..t.ncols()).map(|c| t.column(c).norm()).collect();
            prop_assert!(spreads.iter().all(|&s| s >= floor * (1.0 - 1e-9)));
            prop_assert!(spreads.windows(2).all(|w| w[0] >= w[1] * (1.0 - 1e-9)));
            let kept = b.clone().svd(false, false).singular_values.iter().filter(|&&s| s >= floor).count();
            prop_assert_eq!(t.ncols(), kept);
        }
    }
}
