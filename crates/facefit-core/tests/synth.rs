//! The synthetic subject on the real default template, at small sizes (400×300 photos,
//! 128² texture) so the suite runs in seconds in debug builds.

use std::sync::OnceLock;

use facefit_core::landmarks::View;
use facefit_core::photo::{self, PhotoLimits};
use facefit_core::synth::{self, Subject, SubjectSpec, SynthError};

const WIDTH: u32 = 400;
const HEIGHT: u32 = 300;

fn small(identity: usize, scheme: &str, seed: u64) -> SubjectSpec {
    SubjectSpec {
        identity,
        scheme: scheme.to_string(),
        seed,
        width: WIDTH,
        height: HEIGHT,
        texture_size: 128,
        ..SubjectSpec::default()
    }
}

fn subject() -> &'static Subject {
    static S: OnceLock<Subject> = OnceLock::new();
    S.get_or_init(|| synth::generate(&small(0, "ibug68", 1)).unwrap())
}

#[test]
fn default_spec_is_the_documented_one() {
    let s = SubjectSpec::default();
    assert_eq!(
        (s.identity, s.gain, s.scheme.as_str(), s.noise_px, s.seed),
        (0, 1.0, "ibug68", 1.0, 1)
    );
    assert_eq!((s.width, s.height, s.texture_size), (1600, 1200, 1024));
}

#[test]
fn five_views_with_landmarks_inside_the_image() {
    let s = subject();
    assert_eq!(s.views.len(), 5);
    for (v, expected) in s.views.iter().zip(View::ALL) {
        assert_eq!(v.view, expected);
        assert_eq!((v.photo.width, v.photo.height), (WIDTH, HEIGHT));
        assert_eq!(v.photo.pixels.len(), (WIDTH * HEIGHT) as usize);
        assert!(
            !v.landmarks.is_empty(),
            "{} sees no landmark",
            v.view.name()
        );
        assert_eq!(v.landmarks.len(), v.true_landmarks.len());
        for (name, p) in v.landmarks.iter().chain(&v.true_landmarks) {
            assert!(
                p.x >= 0.0 && p.y >= 0.0 && p.x < f64::from(WIDTH) && p.y < f64::from(HEIGHT),
                "{} landmark {name} at {p} is outside the image",
                v.view.name()
            );
        }
        // The camera jitter stays small.
        let yaw = v.camera.yaw_deg() - expected.nominal_yaw_deg();
        assert!(
            yaw.abs() <= synth::YAW_JITTER_DEG + 1e-9,
            "yaw off by {yaw}"
        );
    }
}

#[test]
fn noise_free_landmarks_reproject_exactly_and_noise_has_the_given_size() {
    let s = subject();
    let mut sum_sq = 0.0;
    let mut n = 0usize;
    for v in &s.views {
        for ((name, clean), (noisy_name, noisy)) in v.true_landmarks.iter().zip(&v.landmarks) {
            assert_eq!(name, noisy_name);
            let (_, x) = s.landmarks_3d.iter().find(|(m, _)| m == name).unwrap();
            let q = v.camera.project(x).unwrap();
            assert!((q - clean).norm() < 1e-9, "{name}: {q} vs {clean}");
            sum_sq += (noisy - clean).norm_squared();
            n += 2;
        }
    }
    // σ = 1 px per axis over a couple of hundred samples.
    let sigma = (sum_sq / n as f64).sqrt();
    assert!((0.8..1.2).contains(&sigma), "noise σ {sigma}");
}

#[test]
fn profiles_see_about_half_the_landmarks() {
    let s = subject();
    let count = |view: View| {
        s.views
            .iter()
            .find(|v| v.view == view)
            .unwrap()
            .landmarks
            .len()
    };
    let total = s.landmarks_3d.len();
    let front = count(View::Front);
    assert!(front >= total * 9 / 10, "front sees {front} of {total}");
    for view in [View::LeftProfile, View::RightProfile] {
        let k = count(view);
        assert!(
            (total * 3 / 10..=total * 7 / 10).contains(&k),
            "{} sees {k} of {total}",
            view.name()
        );
    }
    for view in [View::Left45, View::Right45] {
        let k = count(view);
        assert!(k > count(View::LeftProfile).min(count(View::RightProfile)));
        assert!(k <= front);
    }
}

#[test]
fn profile_landmarks_are_on_the_near_side() {
    // Mirror-paired ibug68 landmarks: the left profile shows the subject's left (+X).
    let s = subject();
    let left = s
        .views
        .iter()
        .find(|v| v.view == View::LeftProfile)
        .unwrap();
    let on_far_side = left
        .landmarks
        .iter()
        .filter(|(name, _)| {
            let (_, x) = s.landmarks_3d.iter().find(|(m, _)| m == name).unwrap();
            x.x < -0.02
        })
        .count();
    assert_eq!(on_far_side, 0);
}

#[test]
fn photos_show_a_skin_toned_face_on_a_dark_background() {
    let s = subject();
    let front = &s.views[0].photo;
    let corner = front.get(0, 0);
    assert_eq!(corner, synth::BACKGROUND);
    let face: Vec<[f32; 3]> = front
        .pixels
        .iter()
        .copied()
        .filter(|p| *p != synth::BACKGROUND)
        .collect();
    // The head fills a good part of the frame.
    assert!(
        face.len() > front.pixels.len() / 10,
        "{} pixels",
        face.len()
    );
    let mean: [f64; 3] = std::array::from_fn(|c| {
        face.iter().map(|p| f64::from(p[c])).sum::<f64>() / face.len() as f64
    });
    assert!(mean[0] > mean[1] && mean[1] > mean[2], "mean {mean:?}");
}

#[test]
fn texture_has_detail_at_several_scales() {
    let size = 256u32;
    let tex = synth::skin_texture(size, 7);
    assert_eq!((tex.width, tex.height), (size, size));
    let lum: Vec<f64> = tex
        .pixels
        .iter()
        .map(|p| 0.2126 * f64::from(p[0]) + 0.7152 * f64::from(p[1]) + 0.0722 * f64::from(p[2]))
        .collect();
    // Mean absolute difference between texels `d` apart, horizontally.
    let contrast = |d: usize| {
        let n = size as usize;
        let mut sum = 0.0;
        for y in 0..n {
            for x in 0..n - d {
                sum += (lum[y * n + x + d] - lum[y * n + x]).abs();
            }
        }
        sum / (n * (n - d)) as f64
    };
    let mean = lum.iter().sum::<f64>() / lum.len() as f64;
    for d in [1, 4, 16, 64] {
        let c = contrast(d) / mean;
        assert!(c > 0.01, "relative contrast {c} at {d} texels");
    }
    // Coarser offsets differ more: the detail is multi-scale, not white noise.
    assert!(contrast(64) > contrast(1));
    // In range and skin-toned everywhere.
    for p in &tex.pixels {
        assert!(p.iter().all(|c| (0.0..=1.0).contains(c)), "{p:?}");
        assert!(p[0] > p[2], "{p:?}");
    }
    assert_ne!(
        synth::skin_texture(64, 7).pixels,
        synth::skin_texture(64, 8).pixels
    );
}

#[test]
fn deterministic_for_a_seed() {
    let a = subject();
    let b = synth::generate(&small(0, "ibug68", 1)).unwrap();
    assert_eq!(a.positions, b.positions);
    assert_eq!(a.texture, b.texture);
    for (va, vb) in a.views.iter().zip(&b.views) {
        assert_eq!(va.camera, vb.camera);
        assert_eq!(va.landmarks, vb.landmarks);
        assert_eq!(va.photo, vb.photo);
    }
    let c = synth::generate(&small(0, "ibug68", 2)).unwrap();
    assert_eq!(a.positions, c.positions);
    assert_ne!(a.views[0].landmarks, c.views[0].landmarks);
    assert_ne!(a.texture, c.texture);
}

#[test]
fn identities_give_different_heads_and_zero_gain_the_template() {
    let a = subject();
    let b = synth::generate(&small(5, "facefit48", 1)).unwrap();
    let max_mm = a
        .positions
        .iter()
        .zip(&b.positions)
        .map(|(p, q)| (p - q).norm() * 1000.0)
        .fold(0.0, f64::max);
    assert!(
        max_mm > 2.0,
        "identities 0 and 5 differ by at most {max_mm} mm"
    );
    assert_eq!(b.landmarks_3d.len(), 48);
    assert!(b.views.iter().all(|v| !v.landmarks.is_empty()));

    let (t, _) = facefit_core::deform::default_prepared().unwrap();
    let flat = synth::generate(&SubjectSpec {
        gain: 0.0,
        ..small(3, "ibug68", 1)
    })
    .unwrap();
    assert_eq!(flat.positions, t.mesh.positions);
}

#[test]
fn bad_specs_are_errors() {
    assert!(matches!(
        synth::generate(&small(0, "dlib5", 1)),
        Err(SynthError::UnknownScheme(_))
    ));
    assert!(matches!(
        synth::generate(&small(100_000, "ibug68", 1)),
        Err(SynthError::UnknownIdentity { index: 100_000, .. })
    ));
    let nan = SubjectSpec {
        noise_px: f64::NAN,
        ..small(0, "ibug68", 1)
    };
    assert!(matches!(
        synth::generate(&nan),
        Err(SynthError::InvalidSpec(_))
    ));
    let empty = SubjectSpec {
        width: 0,
        ..small(0, "ibug68", 1)
    };
    assert!(matches!(
        synth::generate(&empty),
        Err(SynthError::Raster(_))
    ));
}

#[test]
fn jpeg_round_trips_without_metadata() {
    let photo = &subject().views[0].photo;
    let bytes = facefit_core::photo::encode_jpeg(photo, 90);
    assert_eq!(&bytes[..2], &[0xff, 0xd8]);
    let decoded = photo::decode(&bytes, &PhotoLimits::default()).unwrap();
    assert_eq!(
        (decoded.image.width(), decoded.image.height()),
        (WIDTH, HEIGHT)
    );
    assert_eq!(decoded.metadata, Default::default());
    // Mean colour survives the lossy round trip.
    let mean = |img: &photo::LinearRgb| -> f64 {
        img.pixels.iter().map(|p| f64::from(p[0])).sum::<f64>() / img.pixels.len() as f64
    };
    assert!((mean(&decoded.image.to_linear()) - mean(photo)).abs() < 0.01);
}
