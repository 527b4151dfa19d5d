//! Camera recovery and 3D landmark reconstruction on generated ground truth: the
//! default template deformed by ICT identity shapes, rendered (z-buffer) from five known
//! cameras at 1600×1200; the visible landmarks are projected, noise is added, and the
//! solve must recover cameras and landmarks.

use std::sync::OnceLock;

use facefit_core::camera::Camera;
use facefit_core::landmarks::View;
use facefit_core::multiview::{
    Reconstruction, ShapeModel, Similarity, SolveConfig, SolveError, SolveWarning,
    ViewObservations, solve, solve_with_model,
};
use facefit_core::raster;
use facefit_core::template::{self, Template};
use nalgebra::{DMatrix, DVector, Point2, Point3, Rotation3, Vector3};

const WIDTH: u32 = 1600;
const HEIGHT: u32 = 1200;

fn template() -> &'static Template {
    static T: OnceLock<Template> = OnceLock::new();
    T.get_or_init(|| template::default_template().unwrap())
}

/// A small deterministic generator (xorshift64*) with Gaussian samples (Box–Muller).
struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
    }
    fn gauss(&mut self) -> f64 {
        let (a, b) = (self.uniform().max(1e-300), self.uniform());
        (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }
}

/// A known subject: the template deformed by identity `k` × `gain`, its landmarks, and
/// five cameras around it.
struct Scene {
    positions: Vec<Point3<f64>>,
    landmarks: Vec<Point3<f64>>,
    cameras: Vec<(View, Camera)>,
}

fn scene(scheme: &str, identity: usize, gain: f64, seed: u64) -> Scene {
    scene_with(scheme, identity, gain, seed, false, 0.0)
}

/// A scene whose cameras share one focal length (`one_camera`) and have radial
/// distortion `k1`.
fn scene_with(
    scheme: &str,
    identity: usize,
    gain: f64,
    seed: u64,
    one_camera: bool,
    k1: f64,
) -> Scene {
    let t = template();
    let lib = template::default_shapes(t).unwrap();
    let delta = lib.set("identities").unwrap().decode(identity);
    let positions: Vec<Point3<f64>> = t
        .mesh
        .positions
        .iter()
        .zip(&delta)
        .map(|(p, d)| p + d.cast::<f64>() * gain)
        .collect();
    let landmarks = t
        .scheme(scheme)
        .unwrap()
        .bindings
        .iter()
        .map(|b| t.surface_point_on(b.point, &positions))
        .collect();
    let mut rng = Rng(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1);
    let shared = 1.2 * f64::from(WIDTH) * Rng(seed ^ 0x5555).range(0.9, 1.1);
    let cameras = View::ALL
        .into_iter()
        .map(|v| {
            let yaw = v.nominal_yaw_deg() + rng.range(-5.0, 5.0);
            let pitch = rng.range(-5.0, 5.0);
            let distance = rng.range(0.5, 0.7);
            let own = 1.2 * f64::from(WIDTH) * rng.range(0.9, 1.1);
            let focal = if one_camera { shared } else { own };
            let mut cam = Camera::orbit(yaw, pitch, distance, focal, [800.0, 600.0]);
            cam.k1 = k1;
            // Aim a little off the head's centre.
            cam.translation += Vector3::new(rng.range(-0.01, 0.01), rng.range(-0.01, 0.01), 0.0);
            (v, cam)
        })
        .collect();
    Scene {
        positions,
        landmarks,
        cameras,
    }
}

/// What the photos say about the focal length.
#[derive(Clone, Copy, PartialEq)]
enum Focal {
    /// EXIF gives each photo's focal length (to 0.3%).
    Exif,
    /// Nothing: estimated.
    Unknown,
}

/// The landmarks each camera sees (z-buffer visibility), with Gaussian noise σ.
fn observe(scene: &Scene, scheme: &str, sigma: f64, seed: u64) -> Vec<ViewObservations> {
    observe_with(scene, scheme, sigma, seed, Focal::Exif)
}

fn observe_with(
    scene: &Scene,
    scheme: &str,
    sigma: f64,
    seed: u64,
    focal: Focal,
) -> Vec<ViewObservations> {
    observe_visible(scene, scheme, &visible(scene), sigma, seed, focal)
}

/// The landmarks (scheme indices) each camera of the scene sees, by z-buffer.
fn visible(scene: &Scene) -> Vec<Vec<usize>> {
    let triangles = template().mesh.position_triangles();
    scene
        .cameras
        .iter()
        .map(|(_, cam)| {
            let rv = cam.raster_view(WIDTH, HEIGHT);
            let image = raster::rasterize(&scene.positions, &triangles, &rv, false).unwrap();
            (0..scene.landmarks.len())
                .filter(|&i| image.is_visible(&rv, &scene.landmarks[i], 0.002))
                .filter(|&i| cam.project(&scene.landmarks[i]).is_some())
                .collect()
        })
        .collect()
}

/// EXIF focal lengths are rounded: off by up to this fraction, uniformly.
const EXIF_ROUNDING: f64 = 0.003;

/// Observations of the `visible` landmarks with Gaussian noise σ.
fn observe_visible(
    scene: &Scene,
    scheme: &str,
    visible: &[Vec<usize>],
    sigma: f64,
    seed: u64,
    focal: Focal,
) -> Vec<ViewObservations> {
    let landmarks = &template().scheme(scheme).unwrap().scheme.landmarks;
    let mut rng = Rng(seed | 1);
    scene
        .cameras
        .iter()
        .zip(visible)
        .map(|((view, cam), seen)| {
            let landmarks = seen
                .iter()
                .map(|&i| {
                    let p = cam.project(&scene.landmarks[i]).unwrap();
                    let noisy = Point2::new(p.x + sigma * rng.gauss(), p.y + sigma * rng.gauss());
                    (landmarks[i].name.clone(), noisy)
                })
                .collect();
            ViewObservations {
                view: *view,
                width: WIDTH,
                height: HEIGHT,
                focal_px: (focal == Focal::Exif)
                    .then(|| cam.focal_px * rng.range(1.0 - EXIF_ROUNDING, 1.0 + EXIF_ROUNDING)),
                yaw_hint_deg: None,
                landmarks,
            }
        })
        .collect()
}

/// Errors after aligning the reconstruction onto the truth by the best similarity:
/// worst camera rotation (degrees), worst centre error relative to the camera's
/// distance, landmark RMS (mm, observed landmarks) and the mean reprojection RMS (px).
struct Errors {
    rotation_deg: f64,
    centre_rel: f64,
    landmarks_mm: f64,
    reprojection_px: f64,
}

/// The similarity that best maps the reconstruction onto the `truth` landmarks, fitted
/// on the landmarks two views or more fix (a landmark seen once has its depth from the
/// prior).
fn alignment(truth: &[Point3<f64>], rec: &Reconstruction) -> Similarity {
    let fixed: Vec<usize> = (0..rec.points.len())
        .filter(|&i| rec.observed[i] > 1)
        .collect();
    Similarity::fit(
        &fixed.iter().map(|&i| rec.points[i]).collect::<Vec<_>>(),
        &fixed.iter().map(|&i| truth[i]).collect::<Vec<_>>(),
    )
    .unwrap()
}

fn errors(scene: &Scene, rec: &Reconstruction) -> Errors {
    let seen: Vec<usize> = (0..rec.points.len())
        .filter(|&i| rec.observed[i] > 0)
        .collect();
    let align = alignment(&scene.landmarks, rec);
    let landmarks_mm = (seen
        .iter()
        .map(|&i| (align.apply(&rec.points[i]) - scene.landmarks[i]).norm_squared())
        .sum::<f64>()
        / seen.len() as f64)
        .sqrt()
        * 1e3;
    let (mut rotation_deg, mut centre_rel, mut reprojection) = (0.0f64, 0.0f64, 0.0);
    for v in &rec.views {
        let truth = scene.cameras.iter().find(|(w, _)| *w == v.view).unwrap().1;
        // World → camera of the aligned reconstruction: R_rec R_alignᵀ.
        let r = v.camera.rotation * align.rotation.inverse();
        let rot =
            facefit_core::camera::rotation_angle(&(r * truth.rotation.inverse())).to_degrees();
        rotation_deg = rotation_deg.max(rot);
        let c = align.apply(&v.camera.centre());
        let distance = truth.centre().coords.norm();
        centre_rel = centre_rel.max((c - truth.centre()).norm() / distance);
        reprojection += v.rms_px / rec.views.len() as f64;
    }
    Errors {
        rotation_deg,
        centre_rel,
        landmarks_mm,
        reprojection_px: reprojection,
    }
}

/// The solve as the pipeline runs it on the built-in template: with its identity model.
fn solve_model(scheme: &str, obs: &[ViewObservations]) -> Reconstruction {
    let model = ShapeModel::default_for(scheme).expect("built-in model");
    solve_with_model(
        template(),
        scheme,
        obs,
        &SolveConfig::default(),
        Some(model),
    )
    .unwrap()
}

#[test]
fn one_pixel_noise_recovers_cameras_and_landmarks() {
    for scheme in ["facefit48", "ibug68"] {
        for (identity, seed) in [(0usize, 1u64), (3, 2), (5, 3)] {
            let s = scene(scheme, identity, 1.0, seed);
            let obs = observe(&s, scheme, 1.0, seed + 100);
            let counts: Vec<usize> = obs.iter().map(|o| o.landmarks.len()).collect();
            let rec = solve_model(scheme, &obs);
            let e = errors(&s, &rec);
            eprintln!(
                "{scheme} identity {identity}: landmarks per view {counts:?}; rotation {:.3}°, \
                 centre {:.3}%, landmarks {:.2} mm RMS, reprojection {:.2} px, {} iterations, \
                 warnings {:?}",
                e.rotation_deg,
                e.centre_rel * 100.0,
                e.landmarks_mm,
                e.reprojection_px,
                rec.iterations,
                rec.warnings
                    .iter()
                    .map(ToString::to_string)
                    .collect::<Vec<_>>()
            );
            assert_eq!(rec.views.len(), 5);
            assert!(e.rotation_deg < 1.0, "{}", e.rotation_deg);
            // The target is 1% of the distance; 5 of these 6 cases meet it, the
            // worst (ibug68, identity 5) is at 1.20%. No estimator can meet it on every
            // draw: with the information these photos hold, the Cramér–Rao bound puts the
            // worst view beyond 1% in about 6% (facefit48) to 22% (ibug68, whose jaw
            // slides outside the front view) of draws, and the solve is at the bound
            // (`the_solve_attains_the_cramer_rao_bound`). The error is mostly lateral, the
            // orbit of a view about the head that a face's shallow depth pins poorly.
            assert!(e.centre_rel < 0.015, "{}", e.centre_rel);
            assert!(e.landmarks_mm < 1.5, "{}", e.landmarks_mm);
            // The 2D residual of σ = 1 px per axis has RMS √2 px less the fitted degrees
            // of freedom.
            assert!(
                (0.7..1.8).contains(&e.reprojection_px),
                "{}",
                e.reprojection_px
            );
            assert!(
                !rec.warnings.iter().any(|w| matches!(
                    w,
                    SolveWarning::ViewSwapped { .. } | SolveWarning::ViewRejected { .. }
                )),
                "{:?}",
                rec.warnings
            );
        }
    }
}

/// The accuracy table of the closing note: errors against the noise level.
#[test]
fn accuracy_against_noise_level() {
    let s = scene("facefit48", 1, 1.0, 7);
    for sigma in [0.0, 0.5, 1.0, 2.0, 3.0] {
        let obs = observe(&s, "facefit48", sigma, 11);
        let rec = solve_model("facefit48", &obs);
        let e = errors(&s, &rec);
        eprintln!(
            "noise {sigma:.1} px: rotation {:.3}°, centre {:.3}%, landmarks {:.2} mm RMS, \
             reprojection {:.2} px",
            e.rotation_deg,
            e.centre_rel * 100.0,
            e.landmarks_mm,
            e.reprojection_px
        );
        assert!(e.rotation_deg < 0.5 + sigma, "{sigma}: {}", e.rotation_deg);
    }
}

/// The Cramér–Rao bound of the camera centres, for an estimator that knows what the solve
/// knows: the visible landmarks with Gaussian noise σ px, each view's focal length to the
/// EXIF rounding (as a Gaussian of its spread), the shape model's prior over the
/// landmarks (the identities' covariance plus σ_r² I), and silhouette landmarks outside
/// the front view as distances across the jaw line only. It is the bound's Bayesian
/// (van Trees) form, the priors' information added to the data's, so it bounds the
/// error averaged over the priors and the noise; the test below averages over the noise
/// for one face. Returns the covariance of every view's centre error after the
/// evaluation's alignment (stacked x, y, z per view, as fractions of the camera's
/// distance): the inverse Fisher information, mapped through the alignment's
/// linearisation. Derivatives are central differences.
fn centre_bound(scene: &Scene, scheme: &str, visible: &[Vec<usize>], sigma: f64) -> DMatrix<f64> {
    let t = template();
    let binding = t.scheme(scheme).unwrap();
    let ids = template::default_shapes(t).unwrap();
    let ids = ids.set("identities").unwrap();
    let residual = ShapeModel::default_for(scheme).unwrap().residual_sigma;
    let focal_sd = EXIF_ROUNDING / 3f64.sqrt();
    let nv = scene.cameras.len();
    let mut count = vec![0usize; scene.landmarks.len()];
    for &i in visible.iter().flatten() {
        count[i] += 1;
    }
    let set: Vec<usize> = (0..count.len()).filter(|&i| count[i] > 0).collect();
    let slot = |i: usize| set.binary_search(&i).unwrap();
    // The model's covariance over the seen landmarks' coordinates.
    let rest = &t.mesh.positions;
    let at_rest: Vec<Point3<f64>> = set
        .iter()
        .map(|&i| t.surface_point_on(binding.bindings[i].point, rest))
        .collect();
    let mut basis = DMatrix::<f64>::zeros(3 * set.len(), ids.len());
    for k in 0..ids.len() {
        let moved: Vec<Point3<f64>> = rest
            .iter()
            .zip(ids.decode(k))
            .map(|(p, d)| p + d.cast::<f64>())
            .collect();
        for (j, &i) in set.iter().enumerate() {
            let d = t.surface_point_on(binding.bindings[i].point, &moved) - at_rest[j];
            basis.fixed_view_mut::<3, 1>(3 * j, k).copy_from(&d);
        }
    }
    let m = 3 * set.len();
    let shape_cov = &basis * basis.transpose() + DMatrix::identity(m, m) * residual.powi(2);
    // Parameters: per view a rotation step, a translation step and ln f; then the points.
    let p = 7 * nv + m;
    let unpack = |th: &DVector<f64>| {
        let cams: Vec<Camera> = (0..nv)
            .map(|k| {
                let mut c = scene.cameras[k].1;
                let w = Vector3::new(th[7 * k], th[7 * k + 1], th[7 * k + 2]);
                c.rotation = Rotation3::new(w) * c.rotation;
                c.translation += Vector3::new(th[7 * k + 3], th[7 * k + 4], th[7 * k + 5]);
                c.focal_px *= th[7 * k + 6].exp();
                c
            })
            .collect::<Vec<_>>();
        let points = set
            .iter()
            .enumerate()
            .map(|(j, &i)| scene.landmarks[i] + th.fixed_rows::<3>(7 * nv + 3 * j))
            .collect::<Vec<_>>();
        (cams, points)
    };
    let jacobian = |f: &dyn Fn(&DVector<f64>) -> DVector<f64>| {
        let h = 1e-7;
        let zero = DVector::zeros(p);
        let columns: Vec<DVector<f64>> = (0..p)
            .map(|c| {
                let (mut a, mut b) = (zero.clone(), zero.clone());
                a[c] = h;
                b[c] = -h;
                (f(&a) - f(&b)) / (2.0 * h)
            })
            .collect();
        DMatrix::from_columns(&columns)
    };
    // A silhouette landmark outside the front view pins only its distance across the
    // jaw line (the solve's model of it): its pixel along the line's image normal, the
    // line through its neighbours on the jaw, as the true cameras see it.
    let landmarks = &binding.scheme.landmarks;
    let max_yaw = SolveConfig::default().silhouette_max_yaw_deg;
    let across: Vec<Vec<Option<nalgebra::Vector2<f64>>>> = scene
        .cameras
        .iter()
        .zip(visible)
        .map(|((view, cam), seen)| {
            seen.iter()
                .map(|&i| {
                    if !landmarks[i].silhouette || view.nominal_yaw_deg().abs() <= max_yaw {
                        return None;
                    }
                    let on_jaw = |j: usize| landmarks.get(j).is_some_and(|l| l.silhouette);
                    let prev = if i > 0 && on_jaw(i - 1) { i - 1 } else { i };
                    let next = if on_jaw(i + 1) { i + 1 } else { i };
                    let pixel = |j: usize| cam.project(&scene.landmarks[j]).unwrap();
                    let along = (pixel(next) - pixel(prev)).normalize();
                    Some(nalgebra::Vector2::new(-along.y, along.x))
                })
                .collect()
        })
        .collect();
    // Whitened measurements: the pixels over σ and each ln f over its spread.
    let measurements = |th: &DVector<f64>| {
        let (cams, points) = unpack(th);
        let mut r = Vec::new();
        for (k, seen) in visible.iter().enumerate() {
            for (&i, normal) in seen.iter().zip(&across[k]) {
                let q = cams[k].project(&points[slot(i)]).unwrap();
                match normal {
                    Some(n) => r.push(n.dot(&q.coords) / sigma),
                    None => r.extend([q.x / sigma, q.y / sigma]),
                }
            }
            r.push(th[7 * k + 6] / focal_sd);
        }
        DVector::from_vec(r)
    };
    let j = jacobian(&measurements);
    let mut information = j.transpose() * &j;
    let prior = shape_cov.try_inverse().unwrap();
    let mut block = information.view_mut((7 * nv, 7 * nv), (m, m));
    block += prior;
    let covariance = information.try_inverse().unwrap();
    // The evaluation's alignment, on the landmarks two views or more see.
    let fixed: Vec<usize> = set.iter().copied().filter(|&i| count[i] > 1).collect();
    let aligned_centres = |th: &DVector<f64>| {
        let (cams, points) = unpack(th);
        let align = Similarity::fit(
            &fixed.iter().map(|&i| points[slot(i)]).collect::<Vec<_>>(),
            &fixed
                .iter()
                .map(|&i| scene.landmarks[i])
                .collect::<Vec<_>>(),
        )
        .unwrap();
        let mut out = DVector::zeros(3 * nv);
        for (k, (_, truth)) in scene.cameras.iter().enumerate() {
            let d = align.apply(&cams[k].centre()) - truth.centre();
            out.fixed_rows_mut::<3>(3 * k)
                .copy_from(&(d / truth.centre().coords.norm()));
        }
        out
    };
    let g = jacobian(&aligned_centres);
    &g * covariance * g.transpose()
}

/// The solve is statistically efficient: over repeated noise draws its camera centres
/// err as much as the Cramér–Rao bound allows any estimator with the same information,
/// and no less (which would mean the bound is wrong). Both schemes, on the scene of the
/// one-pixel test whose centre error is the largest (ibug68, identity 5) and on another.
/// The bound also says how often any estimator must miss a per-draw target: printed for
/// the closing note.
#[test]
fn the_solve_attains_the_cramer_rao_bound() {
    const DRAWS: u64 = 60;
    for (scheme, identity, seed) in [("facefit48", 0, 1), ("ibug68", 5, 3)] {
        let s = scene(scheme, identity, 1.0, seed);
        let seen = visible(&s);
        let bound = centre_bound(&s, scheme, &seen, 1.0);
        let nv = s.cameras.len();
        let bound_ms: Vec<f64> = (0..nv)
            .map(|k| bound.view((3 * k, 3 * k), (3, 3)).trace())
            .collect();
        let mut squared = vec![0.0; nv];
        let (mut solve_worst, mut solve_over) = (0.0, 0);
        for d in 0..DRAWS {
            let obs = observe_visible(&s, scheme, &seen, 1.0, 1000 + d, Focal::Exif);
            let rec = solve_model(scheme, &obs);
            let align = alignment(&s.landmarks, &rec);
            assert_eq!(rec.views.len(), nv);
            let mut worst = 0.0f64;
            for (k, v) in rec.views.iter().enumerate() {
                let truth = s.cameras[k].1.centre();
                let e = (align.apply(&v.camera.centre()) - truth).norm() / truth.coords.norm();
                squared[k] += e * e / DRAWS as f64;
                worst = worst.max(e);
            }
            solve_worst += worst / DRAWS as f64;
            solve_over += u32::from(worst > 0.01);
        }
        // How often the worst view is off by more than 1% of its distance, for an
        // estimator at the bound (sampled from it).
        let factor = bound.clone().cholesky().unwrap().l();
        let mut rng = Rng(77);
        let trials = 20_000;
        let mut over = 0u32;
        let mut worst_sum = 0.0;
        for _ in 0..trials {
            let e = &factor * DVector::from_fn(3 * nv, |_, _| rng.gauss());
            let worst = (0..nv)
                .map(|k| e.fixed_rows::<3>(3 * k).norm())
                .fold(0.0, f64::max);
            worst_sum += worst;
            over += u32::from(worst > 0.01);
        }
        let pct = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{:.2}%", x.sqrt() * 100.0))
                .collect::<Vec<_>>()
        };
        eprintln!(
            "{scheme} identity {identity}: centre error RMS per view ({}): solve {:?} over \
             {DRAWS} draws, bound {:?}; the solve's worst view errs {:.2}% on average and \
             more than 1% in {solve_over} draws; at the bound the worst view errs {:.2}% on \
             average and more than 1% in {:.1}% of draws",
            View::ALL.map(View::name).join(", "),
            pct(&squared),
            pct(&bound_ms),
            solve_worst * 100.0,
            worst_sum / f64::from(trials) * 100.0,
            f64::from(over) / f64::from(trials) * 100.0
        );
        let ratio = (squared.iter().sum::<f64>() / bound_ms.iter().sum::<f64>()).sqrt();
        assert!(
            (0.85..1.2).contains(&ratio),
            "{scheme}: solve / bound = {ratio:.3}"
        );
        for k in 0..nv {
            let r = (squared[k] / bound_ms[k]).sqrt();
            assert!(
                (0.7..1.4).contains(&r),
                "{scheme} {}: solve / bound = {r:.3}",
                View::ALL[k].name()
            );
        }
    }
}

#[test]
fn four_views_still_converge() {
    let s = scene("facefit48", 2, 1.0, 21);
    let mut obs = observe(&s, "facefit48", 1.0, 22);
    obs.retain(|o| o.view != View::Right45);
    let rec = solve(template(), "facefit48", &obs, &SolveConfig::default()).unwrap();
    let e = errors(&s, &rec);
    assert_eq!(rec.views.len(), 4);
    assert!(e.rotation_deg < 1.0 && e.centre_rel < 0.01 && e.landmarks_mm < 1.5);
}

#[test]
fn swapped_views_are_detected_and_still_solved() {
    let s = scene("facefit48", 4, 1.0, 31);
    let mut obs = observe(&s, "facefit48", 1.0, 32);
    // The client labelled the two 45° photos the wrong way round.
    for o in &mut obs {
        o.view = match o.view {
            View::Left45 => View::Right45,
            View::Right45 => View::Left45,
            v => v,
        };
    }
    let rec = solve(template(), "facefit48", &obs, &SolveConfig::default()).unwrap();
    for (view, looks_like) in [(View::Left45, View::Right45), (View::Right45, View::Left45)] {
        assert!(
            rec.warnings.iter().any(|w| matches!(w,
                SolveWarning::ViewSwapped { view: v, looks_like: l, .. } if *v == view && *l == looks_like)),
            "{view:?}: {:?}",
            rec.warnings
        );
    }
    // The cameras are still right (compare each with the truth of the photo it is).
    let rec_fixed = Reconstruction {
        views: rec
            .views
            .iter()
            .map(|v| {
                let mut v = v.clone();
                v.view = match v.view {
                    View::Left45 => View::Right45,
                    View::Right45 => View::Left45,
                    w => w,
                };
                v
            })
            .collect(),
        ..rec
    };
    let e = errors(&s, &rec_fixed);
    assert!(
        e.rotation_deg < 1.0 && e.centre_rel < 0.01,
        "{} {}",
        e.rotation_deg,
        e.centre_rel
    );
}

#[test]
fn a_grossly_wrong_landmark_is_named_and_ignored() {
    let s = scene("facefit48", 0, 1.0, 41);
    let mut obs = observe(&s, "facefit48", 1.0, 42);
    let front = obs.iter_mut().find(|o| o.view == View::Front).unwrap();
    let (name, p) = front
        .landmarks
        .iter_mut()
        .find(|(n, _)| n == "pronasale")
        .unwrap();
    p.x += 30.0;
    let name = name.clone();
    let rec = solve(template(), "facefit48", &obs, &SolveConfig::default()).unwrap();
    let flagged: Vec<&SolveWarning> = rec
        .warnings
        .iter()
        .filter(|w| matches!(w, SolveWarning::Outlier { .. }))
        .collect();
    assert!(
        flagged.iter().any(|w| matches!(w,
            SolveWarning::Outlier { view: View::Front, name: n, error_px } if *n == name && *error_px > 10.0)),
        "{:?}",
        rec.warnings
    );
    assert!(flagged.len() <= 2, "{flagged:?}");
    let e = errors(&s, &rec);
    assert!(e.rotation_deg < 1.0 && e.landmarks_mm < 1.5);
}

/// ibug68's jaw contour (0–16) is a fixed surface point only in the front view: in the
/// others it constrains the solve only across the jaw line (or the occluding contour)
/// it slides along, and a jaw landmark far from both is dropped with a warning.
#[test]
fn jaw_contour_slides_outside_the_front_view() {
    let s = scene("ibug68", 0, 1.0, 51);
    let obs = observe(&s, "ibug68", 1.0, 52);
    let rec = solve(template(), "ibug68", &obs, &SolveConfig::default()).unwrap();
    let front = rec.views.iter().find(|v| v.view == View::Front).unwrap();
    assert!(front.residuals.iter().any(|&(i, _)| i <= 16));
    assert!(front.contour.is_empty());
    for v in rec.views.iter().filter(|v| v.view != View::Front) {
        assert!(v.residuals.iter().all(|&(i, _)| i > 16), "{:?}", v.view);
        assert!(!v.contour.is_empty(), "{:?}", v.view);
        assert!(
            v.contour.iter().all(|&(i, d)| i <= 16 && d.abs() < 4.0),
            "{:?}: {:?}",
            v.view,
            v.contour
        );
    }
    assert!(
        !rec.warnings
            .iter()
            .any(|w| matches!(w, SolveWarning::SilhouetteDropped { .. })),
        "{:?}",
        rec.warnings
    );

    // A jaw landmark 40 px off in both axes lies on no contour the template explains.
    let mut off = obs.clone();
    let profile = off
        .iter_mut()
        .find(|o| o.view == View::LeftProfile)
        .unwrap();
    let (_, p) = profile
        .landmarks
        .iter_mut()
        .find(|(n, _)| n.parse::<usize>().is_ok_and(|i| i <= 16))
        .unwrap();
    p.x += 40.0;
    p.y += 40.0;
    let rec = solve(template(), "ibug68", &off, &SolveConfig::default()).unwrap();
    assert!(
        rec.warnings.iter().any(|w| matches!(
            w,
            SolveWarning::SilhouetteDropped {
                view: View::LeftProfile,
                count: 1
            }
        )),
        "{:?}",
        rec.warnings
    );
}

#[test]
fn bad_input_is_a_typed_error_or_a_warning() {
    let s = scene("facefit48", 0, 1.0, 61);
    let obs = observe(&s, "facefit48", 1.0, 62);
    let c = SolveConfig::default();
    let t = template();

    let mut nan = obs.clone();
    nan[0].landmarks[0].1.x = f64::NAN;
    assert!(matches!(
        solve(t, "facefit48", &nan, &c),
        Err(SolveError::NonFinite { view: "front", .. })
    ));

    let mut unknown = obs.clone();
    unknown[1].landmarks[0].0 = "nose_tipp".into();
    let e = solve(t, "facefit48", &unknown, &c).unwrap_err();
    assert!(e.to_string().contains("nose_tipp"), "{e}");

    let mut twice = obs.clone();
    twice[2].view = View::Front;
    assert!(matches!(
        solve(t, "facefit48", &twice, &c),
        Err(SolveError::DuplicateView("front"))
    ));

    assert!(matches!(
        solve(t, "facefit48", &[], &c),
        Err(SolveError::NoUsableViews(_))
    ));

    // A view with five landmarks is rejected with a warning; the others still solve.
    let mut sparse = obs.clone();
    sparse[3].landmarks.truncate(5);
    let rec = solve(t, "facefit48", &sparse, &c).unwrap();
    assert_eq!(rec.views.len(), 4);
    assert!(
        rec.warnings
            .iter()
            .any(|w| matches!(w, SolveWarning::ViewRejected { .. }))
    );

    // Landmarks outside the image are named and ignored.
    let mut outside = obs.clone();
    outside[0].landmarks[0].1 = Point2::new(-40.0, 10.0);
    let name = outside[0].landmarks[0].0.clone();
    let rec = solve(t, "facefit48", &outside, &c).unwrap();
    assert!(rec.warnings.iter().any(|w| matches!(w,
        SolveWarning::LandmarkOutsideImage { view: View::Front, name: n } if *n == name)));

    // Every view too sparse: an error listing why.
    let mut none = obs.clone();
    for o in &mut none {
        o.landmarks.truncate(3);
    }
    let e = solve(t, "facefit48", &none, &c).unwrap_err();
    assert!(e.to_string().contains("left_profile"), "{e}");

    let e = solve(t, "nope", &obs, &c).unwrap_err();
    assert!(matches!(e, SolveError::UnknownScheme(_)));
}

/// Without EXIF the focal length is estimated per view; with little perspective in a face
/// it trades off against distance, so the camera distance is the weak part.
#[test]
fn unknown_focal_lengths_are_estimated() {
    let s = scene("facefit48", 3, 1.0, 71);
    let obs = observe_with(&s, "facefit48", 1.0, 72, Focal::Unknown);
    let rec = solve_model("facefit48", &obs);
    let e = errors(&s, &rec);
    let focal_err = rec
        .views
        .iter()
        .map(|v| {
            let t = s.cameras.iter().find(|(w, _)| *w == v.view).unwrap().1;
            (v.camera.focal_px / t.focal_px - 1.0).abs()
        })
        .fold(0.0, f64::max);
    eprintln!(
        "unknown focal: rotation {:.3}°, centre {:.3}%, landmarks {:.2} mm RMS, \
         reprojection {:.2} px, worst focal error {:.1}%",
        e.rotation_deg,
        e.centre_rel * 100.0,
        e.landmarks_mm,
        e.reprojection_px,
        focal_err * 100.0
    );
    assert_eq!(rec.views.len(), 5);
    assert!(e.rotation_deg < 1.5 && e.landmarks_mm < 1.5);
    assert!(e.centre_rel < 0.2 && focal_err < 0.2);
}

/// The model-free solve (independent σ_g priors) on the same data as the pipeline's.
#[test]
fn the_model_free_solve_also_recovers_the_cameras() {
    let s = scene("ibug68", 2, 1.0, 81);
    let obs = observe(&s, "ibug68", 1.0, 82);
    let rec = solve(template(), "ibug68", &obs, &SolveConfig::default()).unwrap();
    let e = errors(&s, &rec);
    eprintln!(
        "model-free: rotation {:.3}°, centre {:.3}%, landmarks {:.2} mm RMS",
        e.rotation_deg,
        e.centre_rel * 100.0,
        e.landmarks_mm
    );
    assert!(e.rotation_deg < 1.0 && e.centre_rel < 0.015 && e.landmarks_mm < 1.5);
}

/// One camera for all photos, no EXIF: the shared focal length is estimated from all
/// views together.
#[test]
fn a_shared_unknown_focal_length_is_estimated_from_all_views() {
    let s = scene_with("facefit48", 1, 1.0, 91, true, 0.0);
    let obs = observe_with(&s, "facefit48", 1.0, 92, Focal::Unknown);
    let config = SolveConfig {
        shared_focal: true,
        ..SolveConfig::default()
    };
    let model = ShapeModel::default_for("facefit48");
    let rec = solve_with_model(template(), "facefit48", &obs, &config, model).unwrap();
    let e = errors(&s, &rec);
    let truth = s.cameras[0].1.focal_px;
    let f = rec.views[0].camera.focal_px;
    assert!(rec.views.iter().all(|v| v.camera.focal_px == f));
    eprintln!(
        "shared unknown focal: {f:.0} px vs {truth:.0} px ({:+.1}%), rotation {:.3}°, \
         centre {:.3}%, landmarks {:.2} mm",
        (f / truth - 1.0) * 100.0,
        e.rotation_deg,
        e.centre_rel * 100.0,
        e.landmarks_mm
    );
    assert!(e.rotation_deg < 1.0 && e.landmarks_mm < 1.5);
    assert!((f / truth - 1.0).abs() < 0.1);
}

/// Lens distortion k1 = −0.25 (a strong wide-angle lens), estimated: the solve stays
/// accurate. k1 itself is poorly pinned by a face in the middle of the frame (the focal
/// length and pose absorb most of it), so the test bounds the cameras, not k1.
#[test]
fn radial_distortion_can_be_estimated() {
    let s = scene_with("ibug68", 4, 1.0, 101, false, -0.25);
    let obs = observe(&s, "ibug68", 1.0, 102);
    let model = ShapeModel::default_for("ibug68");
    let with = SolveConfig {
        estimate_k1: true,
        ..SolveConfig::default()
    };
    let rec = solve_with_model(template(), "ibug68", &obs, &with, model).unwrap();
    let e = errors(&s, &rec);
    let k1: Vec<f64> = rec.views.iter().map(|v| v.camera.k1).collect();
    eprintln!(
        "k1 −0.25 estimated as {k1:.3?}: rotation {:.3}°, centre {:.3}%, reprojection {:.2} px",
        e.rotation_deg,
        e.centre_rel * 100.0,
        e.reprojection_px
    );
    assert_eq!(rec.views.len(), 5);
    assert!(e.rotation_deg < 1.5 && e.landmarks_mm < 1.5 && e.reprojection_px < 1.8);
    assert!(k1.iter().all(|k| k.abs() < 0.5));
    let rec0 =
        solve_with_model(template(), "ibug68", &obs, &SolveConfig::default(), model).unwrap();
    assert!(rec0.views.iter().all(|v| v.camera.k1 == 0.0));
}

/// A photo whose landmarks belong to no consistent camera (scrambled) is rejected and
/// named; the other four still solve.
#[test]
fn a_contradictory_view_is_rejected() {
    let s = scene("facefit48", 0, 1.0, 111);
    let mut obs = observe(&s, "facefit48", 1.0, 112);
    let left = obs.iter_mut().find(|o| o.view == View::Left45).unwrap();
    let n = left.landmarks.len();
    let pixels: Vec<Point2<f64>> = left.landmarks.iter().map(|(_, p)| *p).collect();
    for (k, (_, p)) in left.landmarks.iter_mut().enumerate() {
        *p = pixels[(k * 7 + 3) % n];
    }
    let rec = solve_model("facefit48", &obs);
    assert!(
        rec.warnings.iter().any(|w| matches!(
            w,
            SolveWarning::ViewRejected {
                view: View::Left45,
                ..
            }
        )),
        "{:?}",
        rec.warnings
    );
    assert_eq!(rec.views.len(), 4);
    let e = errors(&s, &rec);
    assert!(
        e.rotation_deg < 1.0 && e.landmarks_mm < 1.5,
        "{} {}",
        e.rotation_deg,
        e.landmarks_mm
    );
}

/// The optional left/right symmetry prior (model-free solve): on a mirror-symmetric
/// subject (the template itself) seen with 2 px noise, it makes the reconstructed
/// landmarks more symmetric without hurting the cameras.
#[test]
fn the_symmetry_prior_symmetrises_the_landmarks() {
    let t = template();
    let s = scene("facefit48", 0, 0.0, 121);
    let obs = observe(&s, "facefit48", 2.0, 122);
    let landmarks = &t.scheme("facefit48").unwrap().scheme.landmarks;
    // Measured in the truth's frame (the template's, symmetric about x = 0) after the
    // best similarity, so the reconstruction's own frame does not count.
    let asymmetry = |rec: &Reconstruction| {
        let align = alignment(&s.landmarks, rec);
        let pairs: Vec<f64> = landmarks
            .iter()
            .enumerate()
            .filter_map(|(i, l)| l.mirror.map(|j| (i, j)))
            .filter(|&(i, j)| rec.observed[i] > 0 && rec.observed[j] > 0)
            .map(|(i, j)| {
                let (a, b) = (align.apply(&rec.points[i]), align.apply(&rec.points[j]));
                (Point3::new(-a.x, a.y, a.z) - b).norm()
            })
            .collect();
        pairs.iter().sum::<f64>() / pairs.len() as f64
    };
    let off = solve(t, "facefit48", &obs, &SolveConfig::default()).unwrap();
    let on = solve(
        t,
        "facefit48",
        &obs,
        &SolveConfig {
            symmetry_weight: 500.0,
            ..SolveConfig::default()
        },
    )
    .unwrap();
    let (a_off, a_on) = (asymmetry(&off), asymmetry(&on));
    eprintln!(
        "mean mirror asymmetry: off {:.2} mm, on {:.2} mm",
        a_off * 1e3,
        a_on * 1e3
    );
    assert!(a_on < 0.8 * a_off, "{a_on} vs {a_off}");
    let e = errors(&s, &on);
    assert!(e.rotation_deg < 2.0 && e.landmarks_mm < 2.0);
}

/// The spread of the σ = 1 px errors over noise draws (the fixed-seed cases above are
/// single draws): per scheme, 16 draws on one subject, the worst camera of each; the
/// issue's 1% is met on average, not by every draw, as no estimator can
/// (`the_solve_attains_the_cramer_rao_bound`; `--nocapture` prints the figures).
#[test]
fn noise_draws_spread() {
    for (scheme, identity, seed) in [("facefit48", 5usize, 3u64), ("ibug68", 5, 3)] {
        let s = scene(scheme, identity, 1.0, seed);
        let seen = visible(&s);
        let (mut centre, mut rotation) = (Vec::new(), Vec::new());
        for draw in 0..16u64 {
            let obs = observe_visible(&s, scheme, &seen, 1.0, 1000 + 17 * draw, Focal::Exif);
            let e = errors(&s, &solve_model(scheme, &obs));
            centre.push(e.centre_rel * 100.0);
            rotation.push(e.rotation_deg);
            assert!(
                e.landmarks_mm < 1.5,
                "{scheme} draw {draw}: {}",
                e.landmarks_mm
            );
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let max = |v: &[f64]| v.iter().copied().fold(0.0, f64::max);
        eprintln!(
            "{scheme} identity {identity}, 16 draws of σ = 1 px: worst camera centre mean \
             {:.2}%, max {:.2}%, over 1% in {}; worst rotation mean {:.2}°, max {:.2}°",
            mean(&centre),
            max(&centre),
            centre.iter().filter(|&&c| c > 1.0).count(),
            mean(&rotation),
            max(&rotation)
        );
        assert!(max(&rotation) < 1.0 && mean(&centre) < 1.0);
    }
}
