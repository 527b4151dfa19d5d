//! The whole fit on generated subjects (facefit_core::synth): ICT identity heads rendered
//! with a known skin texture from five known cameras, landmarks with 1 px noise. Measures
//! the 3D landmark error and the surface error of the fitted head against the true head
//! (after the best similarity: the photos fix a head only up to one), and the PSNR of a
//! novel view of the fitted, textured head against the same view of the truth.

use facefit_core::camera::Camera;
use facefit_core::fit::{self, FitOptions, FitView, Stage};
use facefit_core::multiview::Similarity;
use facefit_core::photo::{BitDepth, SrgbImage};
use facefit_core::raster::{Raster, rasterize, sample_bilinear};
use facefit_core::regions::Region;
use facefit_core::synth::{self, Subject, SubjectSpec};
use facefit_core::template::Template;
use facefit_core::texture::{TextureConfig, skin_triangles};
use nalgebra::Point3;

fn options() -> FitOptions {
    FitOptions {
        // Small enough for a debug test run; the benchmark fits at 2048².
        texture: TextureConfig::with_size(512),
        ..FitOptions::default()
    }
}

/// RMS distance (mm) between point sets after the best similarity from `a` onto `b`.
fn aligned_rms_mm(a: &[Point3<f64>], b: &[Point3<f64>]) -> (f64, Similarity) {
    let s = Similarity::fit(a, b).expect("enough points");
    let sum: f64 = a
        .iter()
        .zip(b)
        .map(|(p, q)| (s.apply(p) - q).norm_squared())
        .sum();
    ((sum / a.len() as f64).sqrt() * 1e3, s)
}

/// Renders the skin of a head (`positions`, textured by `texture` on `uvs`) through
/// `camera`; returns the pixels and which of them show skin.
fn render_skin(
    t: &Template,
    positions: &[Point3<f64>],
    texture: &facefit_core::photo::LinearRgb,
    camera: &Camera,
    (w, h): (u32, u32),
) -> (Vec<[f32; 3]>, Vec<bool>) {
    let triangles = t.mesh.position_triangles();
    let uvs = t.mesh.uvs.as_ref().unwrap();
    let skin = skin_triangles(t);
    let raster = rasterize(positions, &triangles, &camera.raster_view(w, h), true).unwrap();
    let pixels = raster.shade([0.0; 3], |tri, b| {
        let corners = t.mesh.triangles[tri as usize];
        let uv = [0, 1].map(|c| {
            (0..3)
                .map(|k| b[k] * uvs[corners[k] as usize][c])
                .sum::<f32>()
        });
        sample_bilinear(&texture.pixels, texture.width, texture.height, uv)
    });
    let mask = raster
        .triangle
        .iter()
        .map(|&tri| tri != Raster::EMPTY && skin(tri as usize))
        .collect();
    (pixels, mask)
}

/// What one fit of a generated subject measured.
struct Measured {
    landmark_mm: f64,
    surface_mean_mm: f64,
    surface_p90_mm: f64,
    novel_psnr_db: f64,
}

/// The generated subject of `identity` with landmarks of `scheme`: 800×600 photos,
/// σ = 1 px, a 512² skin texture.
fn generated(identity: usize, scheme: &str) -> Subject {
    synth::generate(&SubjectSpec {
        identity,
        scheme: scheme.into(),
        width: 800,
        height: 600,
        texture_size: 512,
        ..SubjectSpec::default()
    })
    .unwrap()
}

/// The subject's photos as a camera would save them: 8-bit sRGB.
fn photos_of(subject: &Subject) -> Vec<SrgbImage> {
    subject
        .views
        .iter()
        .map(|v| SrgbImage::from_linear(&v.photo, BitDepth::Eight))
        .collect()
}

/// The fit's views of `subject`, with its `photos`.
fn fit_views<'a>(subject: &'a Subject, photos: &'a [SrgbImage]) -> Vec<FitView<'a>> {
    subject
        .views
        .iter()
        .zip(photos)
        .map(|(v, photo)| FitView {
            view: v.view,
            photo,
            landmarks: &v.landmarks,
            focal_px: Some(v.camera.focal_px),
            yaw_hint_deg: None,
        })
        .collect()
}

/// Fits the generated subject of `identity` with landmarks of `scheme`, measures it
/// against the truth and saves the novel views and textures under
/// `target/fit-artifacts/`; also checks what every fit must give.
fn fit_subject(t: &Template, face: &[usize], identity: usize, scheme: &str) -> Measured {
    let subject = generated(identity, scheme);
    let photos = photos_of(&subject);
    let views = fit_views(&subject, &photos);
    let mut stages = Vec::new();
    let fitted = fit::fit(scheme, &views, &options(), |stage, fraction| {
        stages.push((stage, fraction));
        true
    })
    .unwrap()
    .expect("not cancelled");
    assert_eq!(
        stages.iter().map(|s| s.0).collect::<Vec<_>>(),
        Stage::ALL.to_vec(),
        "one progress event per stage, in order"
    );

    // 3D landmarks.
    let truth: Vec<Point3<f64>> = subject.landmarks_3d.iter().map(|(_, p)| *p).collect();
    let (landmark_mm, _) = aligned_rms_mm(&fitted.reconstruction.points, &truth);
    // Surface over the face.
    let fitted_face: Vec<Point3<f64>> = face
        .iter()
        .map(|&p| fitted.deformation.positions[p])
        .collect();
    let true_face: Vec<Point3<f64>> = face.iter().map(|&p| subject.positions[p]).collect();
    let s = Similarity::fit(&fitted_face, &true_face).unwrap();
    let mut err: Vec<f64> = fitted_face
        .iter()
        .zip(&true_face)
        .map(|(p, q)| (s.apply(p) - q).norm() * 1e3)
        .collect();
    err.sort_by(f64::total_cmp);
    let surface_mean_mm = err.iter().sum::<f64>() / err.len() as f64;
    let surface_p90_mm = err[err.len() * 9 / 10];
    // A novel view (yaw 20°, pitch 15°) of the fitted head with its fused texture,
    // against the true head with the true texture (as photographed).
    let camera = Camera::orbit(20.0, 15.0, 0.6, 950.0, [400.0, 300.0]);
    let exposed = facefit_core::photo::LinearRgb {
        width: subject.texture.width,
        height: subject.texture.height,
        pixels: subject
            .texture
            .pixels
            .iter()
            .map(|p| p.map(|c| c * synth::EXPOSURE))
            .collect(),
    };
    let (want, seen) = render_skin(t, &subject.positions, &exposed, &camera, (800, 600));
    let moved: Vec<Point3<f64>> = fitted
        .deformation
        .positions
        .iter()
        .map(|p| s.apply(p))
        .collect();
    let (got, seen_fit) = render_skin(t, &moved, &fitted.texture.texture, &camera, (800, 600));
    let both = |i: usize| seen[i] && seen_fit[i];
    let (mut sum, mut n) = (0.0f64, 0usize);
    for i in (0..want.len()).filter(|&i| both(i)) {
        for c in 0..3 {
            sum += f64::from(want[i][c] - got[i][c]).powi(2);
        }
        n += 3;
    }
    let novel_psnr_db = 10.0 * (n as f64 / sum).log10();
    let dir =
        std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../target/fit-artifacts");
    std::fs::create_dir_all(&dir).unwrap();
    for (name, px) in [("truth", &want), ("fitted", &got)] {
        let img = facefit_core::photo::LinearRgb {
            width: 800,
            height: 600,
            pixels: px.clone(),
        };
        std::fs::write(
            dir.join(format!("{scheme}-{identity}-novel-{name}.png")),
            facefit_core::photo::encode_png(&img),
        )
        .unwrap();
    }
    std::fs::write(
        dir.join(format!("{scheme}-{identity}-texture.png")),
        facefit_core::photo::encode_png(&fitted.texture.texture),
    )
    .unwrap();
    std::fs::write(
        dir.join(format!("{scheme}-{identity}-truth-texture.png")),
        facefit_core::photo::encode_png(&exposed),
    )
    .unwrap();
    eprintln!(
        "{scheme}, identity {identity}: landmarks {landmark_mm:.2} mm RMS, face surface mean \
         {surface_mean_mm:.2} mm (p90 {surface_p90_mm:.2}), novel view {novel_psnr_db:.2} dB, \
         stages {:?}",
        fitted.timings
    );
    // The GLB carries the texture, the six expressions and the transferred shapes.
    let png = facefit_core::photo::encode_png(&fitted.texture.texture);
    let glb = fitted
        .glb(
            facefit_core::gltf::TextureImage {
                mime_type: "image/png",
                bytes: &png,
            },
            true,
        )
        .unwrap();
    assert!(glb.len() > png.len());
    assert_eq!(fitted.head.mesh.morph_targets.len(), 6 + 53);
    Measured {
        landmark_mm,
        surface_mean_mm,
        surface_p90_mm,
        novel_psnr_db,
    }
}

/// The face region's positions of the template (what the surface error is taken over).
fn face(t: &Template) -> Vec<usize> {
    (0..t.mesh.positions.len())
        .filter(|&p| t.regions[p] != Region::Rest)
        .collect()
}

/// The targets for one fit.
fn assert_targets(m: &Measured) {
    assert!(m.landmark_mm < 1.5, "{}", m.landmark_mm);
    assert!(m.surface_mean_mm < 2.0, "{}", m.surface_mean_mm);
    // Without the texture's outline and parts margins these fits reached about 24 dB
    // (ibug68) and 30 dB (facefit48): where the fitted surface is off by millimetres
    // (the neck, the crown, the eyelid and lip margins) texels took the background's,
    // the eyeballs' and the teeth's colours.
    assert!(m.novel_psnr_db >= 28.0, "{}", m.novel_psnr_db);
}

/// Six identities, both schemes; `--nocapture` prints the table of the closing note.
#[test]
fn fitting_generated_subjects_recovers_shape_and_texture() {
    let (t, _) = facefit_core::deform::default_prepared().unwrap();
    let face = face(t);
    let mut rows = Vec::new();
    for scheme in ["facefit48", "ibug68"] {
        for identity in 0..6 {
            let m = fit_subject(t, &face, identity, scheme);
            rows.push((scheme, identity, m));
        }
    }
    println!(
        "| scheme | identity | landmarks (mm RMS) | face surface mean (mm) | p90 (mm) | novel view (dB) |"
    );
    println!("|---|---|---|---|---|---|");
    for (scheme, identity, m) in &rows {
        println!(
            "| {scheme} | {identity} | {:.2} | {:.2} | {:.2} | {:.2} |",
            m.landmark_mm, m.surface_mean_mm, m.surface_p90_mm, m.novel_psnr_db
        );
    }
    for (_, _, m) in &rows {
        assert_targets(m);
    }
}

/// Annotators put the inner lip points of a closed mouth on one pixel (ibug68: 61 = 67,
/// 62 = 66, 63 = 65); the fit takes them as they are. (On this subject the solved points
/// 63 and 65 landed 0.1 mm apart, which the deformation used to refuse as a fold.)
#[test]
fn closed_mouth_annotations_fit() {
    let mut subject = generated(5, "ibug68");
    let mut closed = 0;
    for v in &mut subject.views {
        let at = |name: &str, l: &[(String, nalgebra::Point2<f64>)]| {
            l.iter().find(|(n, _)| n == name).map(|(_, p)| *p)
        };
        for (upper, lower) in [("61", "67"), ("62", "66"), ("63", "65")] {
            if let (Some(u), Some(_)) = (at(upper, &v.landmarks), at(lower, &v.landmarks)) {
                for (n, p) in &mut v.landmarks {
                    if n == lower {
                        *p = u;
                        closed += 1;
                    }
                }
            }
        }
    }
    assert!(closed >= 9, "{closed}");
    let photos = photos_of(&subject);
    let views = fit_views(&subject, &photos);
    let fitted = fit::fit("ibug68", &views, &options(), |_, _| true)
        .unwrap()
        .expect("not cancelled");
    let truth: Vec<Point3<f64>> = subject.landmarks_3d.iter().map(|(_, p)| *p).collect();
    let (landmark_mm, _) = aligned_rms_mm(&fitted.reconstruction.points, &truth);
    assert!(landmark_mm < 1.5, "{landmark_mm}");
}

/// The same fit twice in one process, as a service's workers run one job after another
/// (the second finds the template's shape model and atlas already built), gives the same
/// GLB byte for byte.
#[test]
fn a_fit_repeated_in_one_process_gives_the_same_glb() {
    let subject = generated(2, "facefit48");
    let photos = photos_of(&subject);
    let views = fit_views(&subject, &photos);
    let glb = || {
        let fitted = fit::fit("facefit48", &views, &options(), |_, _| true)
            .unwrap()
            .expect("not cancelled");
        let png = facefit_core::photo::encode_png(&fitted.texture.texture);
        let texture = facefit_core::gltf::TextureImage {
            mime_type: "image/png",
            bytes: &png,
        };
        fitted.glb(texture, true).unwrap()
    };
    let first = glb();
    assert!(
        first == glb(),
        "the second fit's GLB differs from the first's"
    );
}
