//! Deformation of the real default template by the three methods: exactness, zero and
//! linearity, mirror symmetry, the paper's locality, fold-overs and surface error against
//! ICT identity heads, and bad input.

use std::sync::OnceLock;

use facefit_core::deform::{DeformConfig, DeformError, Method, RegionWeights, deform};
use facefit_core::regions::Region;
use facefit_core::template::{self, SurfacePoint, Template};
use nalgebra::{Point3, Vector3};

fn fixture() -> &'static (Template, RegionWeights) {
    static FIXTURE: OnceLock<(Template, RegionWeights)> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let t = template::default_template().unwrap();
        let w = RegionWeights::compute(&t);
        (t, w)
    })
}

fn config(method: Method) -> DeformConfig {
    DeformConfig {
        method,
        ..DeformConfig::default()
    }
}

fn names(t: &Template, scheme: &str) -> Vec<String> {
    t.scheme(scheme)
        .unwrap()
        .scheme
        .landmarks
        .iter()
        .map(|l| l.name.clone())
        .collect()
}

fn vertex(t: &Template, scheme: &str, i: usize) -> usize {
    match t.scheme(scheme).unwrap().bindings[i].point {
        SurfacePoint::Vertex(p) => p as usize,
        other => panic!("{other:?}"),
    }
}

/// A smooth pseudo-random displacement per landmark, a few millimetres.
fn field(n: usize, seed: u64) -> Vec<Vector3<f64>> {
    (0..n)
        .map(|i| {
            let t = (i as f64 + 1.0) * (seed as f64 * 0.37 + 1.3);
            Vector3::new(t.sin(), (1.7 * t).cos(), (0.9 * t).sin()) * 0.004
        })
        .collect()
}

fn run(method: Method, scheme: &str, d: &[Vector3<f64>]) -> Vec<Point3<f64>> {
    let (t, w) = fixture();
    let names = names(t, scheme);
    let disp: Vec<(&str, Vector3<f64>)> = names
        .iter()
        .map(String::as_str)
        .zip(d.iter().copied())
        .collect();
    deform(t, w, scheme, &disp, &config(method))
        .unwrap()
        .positions
}

#[test]
fn every_method_interpolates_the_landmarks_exactly() {
    let (t, w) = fixture();
    let (lo, hi) = t.mesh.bounds().unwrap();
    let size = (hi - lo).norm();
    for scheme in ["facefit48", "ibug68"] {
        let names = names(t, scheme);
        let d = field(names.len(), 3);
        let disp: Vec<(&str, Vector3<f64>)> = names
            .iter()
            .map(String::as_str)
            .zip(d.iter().copied())
            .collect();
        for method in Method::ALL {
            let result = deform(t, w, scheme, &disp, &config(method)).unwrap();
            let worst = result.residuals.iter().cloned().fold(0.0, f64::max);
            eprintln!(
                "{scheme} {}: max landmark residual {worst:.3e} m",
                method.name()
            );
            assert!(worst < 1e-9 * size, "{scheme} {}: {worst}", method.name());
        }
    }
}

#[test]
fn zero_displacements_leave_the_head_at_rest_and_the_map_is_linear() {
    let (t, _) = fixture();
    let n = names(t, "facefit48").len();
    for method in Method::ALL {
        let rest = run(method, "facefit48", &vec![Vector3::zeros(); n]);
        for (a, b) in rest.iter().zip(&t.mesh.positions) {
            assert!((a - b).norm() < 1e-12, "{}", method.name());
        }
        let (d1, d2) = (field(n, 1), field(n, 2));
        let sum: Vec<_> = d1.iter().zip(&d2).map(|(a, b)| a + b * 2.0).collect();
        let (p1, p2, ps) = (
            run(method, "facefit48", &d1),
            run(method, "facefit48", &d2),
            run(method, "facefit48", &sum),
        );
        for k in 0..t.mesh.positions.len() {
            let base = t.mesh.positions[k].coords;
            let expected = (p1[k].coords - base) + (p2[k].coords - base) * 2.0;
            assert!(
                (ps[k].coords - base - expected).norm() < 1e-9,
                "{} at {k}",
                method.name()
            );
        }
    }
}

#[test]
fn mirror_symmetric_input_gives_mirror_symmetric_output() {
    let (t, _) = fixture();
    let s = t.scheme("facefit48").unwrap();
    let n = s.scheme.landmarks.len();
    let mut d = field(n, 5);
    // Symmetrise: the mirror partner moves by the mirrored vector; midline points stay
    // in the midline plane.
    for i in 0..n {
        match s.scheme.landmarks[i].mirror {
            Some(m) if m > i => d[m] = Vector3::new(-d[i].x, d[i].y, d[i].z),
            None => d[i].x = 0.0,
            _ => {}
        }
    }
    let mirror = t.mesh.mirror_positions(1e-6);
    for method in Method::ALL {
        let out = run(method, "facefit48", &d);
        let mut worst: f64 = 0.0;
        for (p, m) in mirror.iter().enumerate() {
            if let Some(m) = *m {
                let (a, b) = (out[p], out[m]);
                worst = worst.max((Point3::new(-a.x, a.y, a.z) - b).norm());
            }
        }
        eprintln!("{}: worst mirror asymmetry {worst:.2e} m", method.name());
        // ICT's mirror vertices agree to ~6 µm; the deformation adds no more than that.
        assert!(worst < 2e-5, "{}: {worst}", method.name());
    }
}

/// The paper's motivation: moving only the nose must not move the forehead or the neck.
/// Measured over the forehead and the neck and scalp: `Rest` skin 3 cm or more from
/// every nose landmark (the nostrils' inside is `Rest` too, and it should follow the
/// nose).
#[test]
fn moving_the_nose_leaves_forehead_and_rest_in_place() {
    let (t, w) = fixture();
    let s = t.scheme("facefit48").unwrap();
    let nose_points: Vec<Point3<f64>> = (0..s.scheme.landmarks.len())
        .filter(|&i| s.scheme.landmarks[i].region == Region::Nose)
        .map(|i| t.mesh.positions[vertex(t, "facefit48", i)])
        .collect();
    let measured: Vec<usize> = (0..t.mesh.positions.len())
        .filter(|&p| match t.regions[p] {
            Region::Forehead => true,
            Region::Rest => nose_points
                .iter()
                .all(|n| (t.mesh.positions[p] - n).norm() >= 0.03),
            _ => false,
        })
        .collect();
    let nose: Vec<(&str, Vector3<f64>)> = s
        .scheme
        .landmarks
        .iter()
        .filter(|l| l.region == Region::Nose)
        .map(|l| (l.name.as_str(), Vector3::new(0.0, 0.0, 0.005)))
        .collect();
    let mut leak = Vec::new();
    for method in Method::ALL {
        let out = deform(t, w, "facefit48", &nose, &config(method))
            .unwrap()
            .positions;
        let worst = measured
            .iter()
            .map(|&p| (out[p] - t.mesh.positions[p]).norm())
            .fold(0.0, f64::max);
        eprintln!(
            "locality: {} moves forehead/rest by at most {:.3} mm ({:.2}% of 5 mm)",
            method.name(),
            worst * 1e3,
            worst / 0.005 * 100.0
        );
        leak.push(worst);
    }
    let (regionwise, global) = (leak[0], leak[2]);
    assert!(regionwise <= 0.02 * 0.005, "regionwise leaks {regionwise}");
    assert!(
        regionwise <= global / 10.0,
        "regionwise {regionwise} vs global {global}"
    );
}

/// ICT identity heads (1σ and 3σ) as ground truth: their landmarks (after removing the best
/// translation and scale) drive the deformation; count inverted triangles and measure the surface
/// error on the face.
#[test]
fn identity_heads_deform_without_fold_overs() {
    let (t, w) = fixture();
    let lib = template::default_shapes(t).unwrap();
    let ids = lib.set("identities").unwrap();
    let s = t.scheme("facefit48").unwrap();
    let n = s.scheme.landmarks.len();
    let face: Vec<usize> = (0..t.mesh.positions.len())
        .filter(|&p| t.regions[p] != Region::Rest)
        .collect();
    let mut regionwise_inverted = Vec::new();
    // Six identities at one and at three standard deviations: a realistic spread of
    // heads and its extremes.
    for (k, gain) in (0..6usize).flat_map(|k| [(k, 1.0), (k, 3.0)]) {
        let delta = ids.decode(k);
        let truth: Vec<Point3<f64>> = t
            .mesh
            .positions
            .iter()
            .zip(&delta)
            .map(|(p, d)| p + d.cast::<f64>() * gain)
            .collect();
        let src: Vec<Point3<f64>> = (0..n)
            .map(|i| t.mesh.positions[vertex(t, "facefit48", i)])
            .collect();
        let dst: Vec<Point3<f64>> = (0..n).map(|i| truth[vertex(t, "facefit48", i)]).collect();
        // Remove the best translation and uniform scale (the pose the cameras would
        // have solved), so the field is the shape difference: S(x + d) = target.
        let centroid = |pts: &[Point3<f64>]| {
            pts.iter().map(|p| p.coords).sum::<Vector3<f64>>() / pts.len() as f64
        };
        let (cs, cd) = (centroid(&src), centroid(&dst));
        let scale = src
            .iter()
            .zip(&dst)
            .map(|(a, b)| (a.coords - cs).dot(&(b.coords - cd)))
            .sum::<f64>()
            / src
                .iter()
                .map(|a| (a.coords - cs).norm_squared())
                .sum::<f64>();
        let pose = |p: &Point3<f64>| Point3::from((p.coords - cs) * scale + cd);
        let names = names(t, "facefit48");
        let disp: Vec<(&str, Vector3<f64>)> = names
            .iter()
            .map(String::as_str)
            .zip(
                src.iter()
                    .zip(&dst)
                    .map(|(a, b)| (b.coords - cd) / scale + cs - a.coords),
            )
            .collect();
        for method in Method::ALL {
            let out = deform(t, w, "facefit48", &disp, &config(method))
                .unwrap()
                .positions;
            let inverted = t
                .mesh
                .triangles
                .iter()
                .filter(|tri| {
                    let [a, b, c] = tri.map(|v| t.mesh.vertex_position[v as usize] as usize);
                    let before = (t.mesh.positions[b] - t.mesh.positions[a])
                        .cross(&(t.mesh.positions[c] - t.mesh.positions[a]));
                    let after = (out[b] - out[a]).cross(&(out[c] - out[a]));
                    before.norm() > 0.0 && before.dot(&after) < 0.0
                })
                .count();
            let mut err: Vec<f64> = face
                .iter()
                .map(|&p| (pose(&out[p]) - truth[p]).norm() * 1e3)
                .collect();
            err.sort_by(f64::total_cmp);
            let mean = err.iter().sum::<f64>() / err.len() as f64;
            let p90 = err[err.len() * 9 / 10];
            eprintln!(
                "identity {k} ×{gain}, {}: {inverted} inverted triangles, face error mean {mean:.2} mm, p90 {p90:.2} mm",
                method.name()
            );
            if method == Method::Regionwise {
                regionwise_inverted.push(inverted);
            }
        }
    }
    assert!(
        regionwise_inverted.iter().all(|&n| n == 0),
        "{regionwise_inverted:?}"
    );
}

#[test]
fn bad_edits_are_typed_errors_naming_the_landmark() {
    let (t, w) = fixture();
    let c = DeformConfig::default();
    let e = deform(t, w, "facefit48", &[("nose_tipp", Vector3::zeros())], &c).unwrap_err();
    assert!(
        matches!(&e, DeformError::UnknownLandmark { name, .. } if name == "nose_tipp"),
        "{e}"
    );
    let e = deform(
        t,
        w,
        "facefit48",
        &[("pronasale", Vector3::new(f64::NAN, 0.0, 0.0))],
        &c,
    )
    .unwrap_err();
    assert!(
        matches!(&e, DeformError::NonFinite { name } if name == "pronasale"),
        "{e}"
    );
    let e = deform(
        t,
        w,
        "facefit48",
        &[("pronasale", Vector3::new(0.0, 0.0, 10.0))],
        &c,
    )
    .unwrap_err();
    assert!(
        matches!(&e, DeformError::TooFar { name, .. } if name == "pronasale"),
        "{e}"
    );
    // Move the nose tip onto the subnasale.
    let pts = t.landmark_positions("facefit48").unwrap();
    let get = |n: &str| pts.iter().find(|(m, _)| *m == n).unwrap().1;
    let onto = get("subnasale") - get("pronasale");
    let e = deform(t, w, "facefit48", &[("pronasale", onto)], &c).unwrap_err();
    assert!(matches!(e, DeformError::DuplicateTargets { .. }), "{e}");
    // Closing the mouth is no fold: ibug68's inner lip points 62 and 66 lie 0.8 mm apart
    // on the template, and a closed mouth puts them on one point.
    let pts = t.landmark_positions("ibug68").unwrap();
    let get = |n: &str| pts.iter().find(|(m, _)| *m == n).unwrap().1;
    let gap = get("62") - get("66");
    assert!(gap.norm() < 2e-3, "{}", gap.norm());
    let closed = deform(t, w, "ibug68", &[("66", gap)], &c).unwrap();
    let lip = t.scheme("ibug68").unwrap().bindings[66].point;
    let landed = t.surface_point_on(lip, &closed.positions);
    assert!(
        (landed - get("62")).norm() < 1e-6,
        "{}",
        (landed - get("62")).norm()
    );
    let e = deform(t, w, "nope", &[], &c).unwrap_err();
    assert!(matches!(e, DeformError::UnknownScheme(_)));
}
