//! Black-box tests of the `facefit` binary: the template GLB (validated by the Khronos
//! glTF-Validator), `inspect` on real ASE/OBJ/GLB files, and `landmarks`.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use serde_json::Value;

fn facefit(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_facefit"))
        .args(args)
        .output()
        .expect("facefit runs")
}

/// `facefit args`, which must succeed (its stderr is the failure message).
fn facefit_ok(args: &[&str]) -> Output {
    let out = facefit(args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn json(out: &Output) -> Value {
    assert!(
        out.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("stdout is JSON")
}

use common::{files_under, root};

fn data(rel: &str) -> String {
    root().join("tests/data").join(rel).display().to_string()
}

/// Where GLB artefacts go so CI (and a person) can validate and look at them.
fn artifacts() -> PathBuf {
    let dir = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| root().join("target"))
        .join("glb-artifacts");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs the Khronos glTF-Validator (tools/validate-gltf) on `file`; requires it in CI.

#[test]
fn template_export_writes_a_valid_glb_with_regions_and_landmarks() {
    let path = artifacts().join("template-default.glb");
    facefit_ok(&[
        "template",
        "export",
        "default",
        "-o",
        path.to_str().unwrap(),
    ]);
    let bytes = std::fs::read(&path).unwrap();
    let glb = gltf::Gltf::from_slice(&bytes).expect("gltf crate reads it back");
    let doc = &glb.document;
    assert!(
        doc.as_json()
            .asset
            .generator
            .as_deref()
            .is_some_and(|g| g.starts_with("facefit"))
    );
    let mesh = doc.meshes().next().unwrap();
    let template = facefit_core::template::default_template().unwrap();
    for prim in mesh.primitives() {
        let semantics: Vec<String> = prim.attributes().map(|(s, _)| s.to_string()).collect();
        for s in ["POSITION", "NORMAL", "TEXCOORD_0", "_REGION"] {
            assert!(
                semantics.iter().any(|x| x == s),
                "{s} missing: {semantics:?}"
            );
        }
        let count = prim.get(&gltf::Semantic::Positions).unwrap().count();
        // The template's render-vertex order is the GLB's vertex order.
        assert_eq!(count, template.mesh.vertex_count());
    }
    assert_eq!(mesh.primitives().count(), template.mesh.parts.len());
    let extras: Value =
        serde_json::from_str(glb.document.as_json().asset.extras.as_ref().unwrap().get()).unwrap();
    let lm = &extras["facefit"]["landmarks"];
    assert_eq!(lm["facefit48"].as_object().unwrap().len(), 48);
    assert_eq!(lm["ibug68"].as_object().unwrap().len(), 68);
    let tip = lm["facefit48"]["pronasale"].as_array().unwrap();
    assert!(
        tip[2].as_f64().unwrap() > 0.1,
        "metres, +Z forward: {tip:?}"
    );
    common::validate_glb(&path);

    // And the importer reads facefit's own GLB back with the same counts.
    let inspect = json(&facefit(&["inspect", path.to_str().unwrap()]));
    let objects = inspect["objects"].as_array().unwrap();
    let triangles: u64 = objects
        .iter()
        .map(|o| o["triangles"].as_u64().unwrap())
        .sum();
    assert_eq!(triangles as usize, template.mesh.triangles.len());
}

#[test]
fn inspect_counts_match_the_real_ase_files() {
    let rifle = json(&facefit(&[
        "inspect",
        &data("ase/07_assimp_nonbsd_Rifle_AC3D.ase"),
    ]));
    assert_eq!(rifle["format"], "ASE");
    let o = &rifle["objects"][0];
    assert_eq!(
        (
            o["vertices"].as_u64(),
            o["triangles"].as_u64(),
            o["uvs"].as_u64()
        ),
        (Some(236), Some(366), Some(1098))
    );
    let cubes = json(&facefit(&[
        "inspect",
        &data("ase/01_assimp_ThreeCubesGreen.ASE"),
    ]));
    assert_eq!(cubes["objects"].as_array().unwrap().len(), 3);
    let utf16 = json(&facefit(&[
        "inspect",
        &data("ase/02_assimp_ThreeCubesGreen_UTF16LE.ASE"),
    ]));
    assert_eq!(utf16["objects"], cubes["objects"]);
    for entry in std::fs::read_dir(root().join("tests/data/ase")).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        if !name.to_ascii_lowercase().ends_with(".ase") || name.starts_with("06_") {
            continue;
        }
        let v = json(&facefit(&["inspect", path.to_str().unwrap()]));
        assert!(!v["objects"].as_array().unwrap().is_empty(), "{name}");
    }
}

#[test]
fn inspect_rejects_the_invalid_ase_with_its_line() {
    let out = facefit(&["inspect", &data("ase/06_assimp_invalid_InvalidUVIndex.ase")]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line"), "{err}");
    assert!(out.stdout.is_empty());
}

#[test]
fn inspect_reads_obj() {
    let v = json(&facefit(&[
        "inspect",
        &data("obj/makehuman_head_neck_cc0.obj"),
    ]));
    assert_eq!(v["format"], "OBJ");
    let vertices: u64 = v["objects"]
        .as_array()
        .unwrap()
        .iter()
        .map(|o| o["vertices"].as_u64().unwrap())
        .sum();
    assert!(vertices >= 4558, "{v}");
}

#[test]
fn inspect_of_garbage_or_missing_files_fails_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("junk.bin");
    std::fs::write(&junk, b"\x00\x01not a mesh").unwrap();
    let out = facefit(&["inspect", junk.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    let glb = dir.path().join("broken.glb");
    std::fs::write(&glb, b"glTF\x02\x00\x00\x00\xff\xff\xff\xff").unwrap();
    let out = facefit(&["inspect", glb.to_str().unwrap()]);
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = facefit(&["inspect", dir.path().to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a regular file"));
    let out = facefit(&["inspect", dir.path().join("missing.obj").to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("missing.obj"));
}

#[test]
fn landmarks_prints_schemes_with_regions_views_and_positions() {
    let v = json(&facefit(&["landmarks", "facefit48"]));
    let lm = v["landmarks"].as_array().unwrap();
    assert_eq!(lm.len(), 48);
    let tragus = lm.iter().find(|l| l["name"] == "tragus_l").unwrap();
    assert_eq!(tragus["region"], "left_cheek");
    assert_eq!(tragus["region_id"], 4);
    assert_eq!(tragus["mirror"], "tragus_r");
    assert!(
        tragus["views"]
            .as_array()
            .unwrap()
            .contains(&Value::from("left_profile"))
    );
    assert!(tragus["template_position"][0].as_f64().unwrap() > 0.05);
    let ibug = json(&facefit(&["landmarks", "ibug68"]));
    assert_eq!(ibug["landmarks"][0]["name"], "0");
    assert_eq!(ibug["landmarks"][0]["silhouette"], true);
    let out = facefit(&["landmarks", "nope"]);
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn deform_moves_named_landmarks_and_writes_a_valid_glb() {
    let dir = tempfile::tempdir().unwrap();
    let edit = dir.path().join("edit.json");
    std::fs::write(
        &edit,
        r#"{"template": "default", "scheme": "facefit48", "method": "regionwise",
            "displacements": {"pronasale": [0.0, 0.0, 0.004]}}"#,
    )
    .unwrap();
    let path = artifacts().join("deform-pronasale.glb");
    facefit_ok(&[
        "deform",
        edit.to_str().unwrap(),
        "-o",
        path.to_str().unwrap(),
    ]);
    let glb = gltf::Gltf::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    let extras: Value =
        serde_json::from_str(glb.document.as_json().asset.extras.as_ref().unwrap().get()).unwrap();
    let template = facefit_core::template::default_template().unwrap();
    let before = template.landmark_positions("facefit48").unwrap();
    let tip_before = before.iter().find(|(n, _)| *n == "pronasale").unwrap().1;
    let tip = extras["facefit"]["landmarks"]["facefit48"]["pronasale"]
        .as_array()
        .unwrap()
        .clone();
    assert!(
        (tip[2].as_f64().unwrap() - (tip_before.z + 0.004)).abs() < 1e-6,
        "{tip:?}"
    );
    let count = glb
        .document
        .meshes()
        .next()
        .unwrap()
        .primitives()
        .next()
        .unwrap()
        .get(&gltf::Semantic::Positions)
        .unwrap()
        .count();
    assert_eq!(count, template.mesh.vertex_count());
    common::validate_glb(&path);

    std::fs::write(
        &edit,
        r#"{"template": "default", "scheme": "facefit48", "displacements": {}, "extra": 1}"#,
    )
    .unwrap();
    let out = facefit(&[
        "deform",
        edit.to_str().unwrap(),
        "-o",
        path.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("extra"));
    std::fs::write(
        &edit,
        r#"{"template": "default", "scheme": "facefit48", "displacements": {"nose": [0, 0, 0]}}"#,
    )
    .unwrap();
    let out = facefit(&[
        "deform",
        edit.to_str().unwrap(),
        "-o",
        path.to_str().unwrap(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("\"nose\""));
}

/// What three.js's GLTFLoader makes of `file` (tools/validate-gltf/three-load.mjs), or
/// `None` where the tool is not installed (never in CI).
fn three_load(file: &Path) -> Option<Value> {
    let tool = root().join("tools/validate-gltf");
    if !tool.join("node_modules/three").exists() {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must run three.js: npm ci --prefix tools/validate-gltf"
        );
        eprintln!("skipping three.js: run `npm ci --prefix tools/validate-gltf`");
        return None;
    }
    let out = Command::new("node")
        .arg(tool.join("three-load.mjs"))
        .arg(file)
        .output()
        .expect("node runs");
    assert!(
        out.status.success(),
        "three.js could not load {}: {}",
        file.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    Some(serde_json::from_slice(&out.stdout).expect("three-load prints JSON"))
}

#[test]
fn expressions_adds_named_morph_targets_that_validate_and_load_in_three_js() {
    let path = artifacts().join("expressions-default.glb");
    facefit_ok(&["expressions", "default", "-o", path.to_str().unwrap()]);
    common::validate_glb(&path);
    let size = std::fs::metadata(&path).unwrap().len();
    eprintln!("expressions-default.glb: {size} bytes");
    assert!(size < 10_000_000, "{size}");
    if let Some(seen) = three_load(&path) {
        let mesh = &seen["meshes"][0];
        let names: Vec<&str> = mesh["morphTargets"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap())
            .collect();
        assert_eq!(names.len(), 6 + 53, "{names:?}");
        for n in [
            "happiness",
            "sadness",
            "anger",
            "fear",
            "surprise",
            "disgust",
        ] {
            assert!(
                names.contains(&n),
                "{n} not in three's morphTargetDictionary"
            );
        }
        for n in ["jawOpen", "mouthSmile_L", "eyeBlink_R"] {
            assert!(
                names.contains(&n),
                "{n} not in three's morphTargetDictionary"
            );
        }
        let clip = &seen["animations"][0];
        assert_eq!(clip["name"], "expressions");
        assert!(
            (clip["duration"].as_f64().unwrap() - 9.0).abs() < 1e-6,
            "{clip}"
        );
    }

    // On a deformed head, with ARKit's exact names.
    let dir = tempfile::tempdir().unwrap();
    let edit = dir.path().join("edit.json");
    std::fs::write(
        &edit,
        r#"{"template": "default", "scheme": "facefit48", "method": "regionwise",
            "displacements": {"pronasale": [0.0, 0.0, 0.004], "menton": [0.0, -0.005, 0.0]}}"#,
    )
    .unwrap();
    let head = dir.path().join("head.glb");
    facefit_ok(&[
        "deform",
        edit.to_str().unwrap(),
        "-o",
        head.to_str().unwrap(),
    ]);
    let path = artifacts().join("expressions-deformed-arkit.glb");
    facefit_ok(&[
        "expressions",
        head.to_str().unwrap(),
        "-o",
        path.to_str().unwrap(),
        "--names",
        "arkit",
        "--no-animation",
    ]);
    common::validate_glb(&path);
    if let Some(seen) = three_load(&path) {
        let names = seen["meshes"][0]["morphTargets"].as_array().unwrap();
        assert_eq!(names.len(), 6 + 51);
        for n in [
            "mouthSmileLeft",
            "eyeBlinkRight",
            "browInnerUp",
            "cheekPuff",
            "jawOpen",
        ] {
            assert!(names.iter().any(|v| v == n), "{n} missing");
        }
        assert!(seen["animations"].as_array().unwrap().is_empty());
    }
}

#[test]
fn expressions_rejects_heads_that_are_not_on_the_template_mesh() {
    let out = facefit(&[
        "expressions",
        &data("gltf/kitchen_sink.glb"),
        "-o",
        "/dev/null",
    ]);
    assert_eq!(
        out.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("not a head on the default template's mesh"),
        "{err}"
    );
    let out = facefit(&[
        "expressions",
        "default",
        "-o",
        "/dev/null",
        "--names",
        "maya",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--names"));
}

/// The shipped sample subject's request, with photo paths made absolute and a small
/// texture so the fit runs in seconds in a debug build; written into `dir`.
fn sample_request(dir: &Path, edit: impl FnOnce(&mut Value)) -> PathBuf {
    let sample = root().join("api/examples/sample-subject");
    let mut request: Value =
        serde_json::from_slice(&std::fs::read(sample.join("request.json")).unwrap()).unwrap();
    for v in request["views"].as_array_mut().unwrap() {
        let photo = sample.join(v["photo"].as_str().unwrap());
        v["photo"] = Value::from(photo.to_str().unwrap());
    }
    request["options"] = serde_json::json!({ "texture_size": 512, "texture_format": "jpeg" });
    edit(&mut request);
    let path = dir.join("request.json");
    std::fs::write(&path, serde_json::to_vec(&request).unwrap()).unwrap();
    path
}

#[test]
fn fit_of_the_sample_subject_writes_a_valid_head_and_an_accurate_report() {
    let dir = tempfile::tempdir().unwrap();
    let request = sample_request(dir.path(), |_| {});
    let out = dir.path().join("out");
    let run = facefit(&[
        "fit",
        request.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    let report = json(&run);
    for file in ["head.glb", "texture.jpg", "report.json"] {
        assert!(out.join(file).is_file(), "{file} missing");
    }
    // Previews: every photo with the fitted mesh over it, and two renders.
    for view in [
        "front",
        "left_45",
        "right_45",
        "left_profile",
        "right_profile",
    ] {
        let overlay = std::fs::read(out.join(format!("preview/{view}-overlay.jpg"))).unwrap();
        assert!(overlay.starts_with(b"\xff\xd8\xff"), "{view}: not a JPEG");
    }
    for render in ["render-front", "render-side"] {
        assert!(
            out.join(format!("preview/{render}.jpg")).is_file(),
            "{render} missing"
        );
    }
    let written: Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(written, report, "--json prints the report it writes");

    // Cameras: five, OpenCV axes, close to the truth the sample was rendered with.
    let truth: Value = serde_json::from_slice(
        &std::fs::read(root().join("api/examples/sample-subject/truth.json")).unwrap(),
    )
    .unwrap();
    let cameras = report["cameras"].as_array().unwrap();
    assert_eq!(cameras.len(), 5);
    for c in cameras {
        let rms = c["reprojection_rms_px"].as_f64().unwrap();
        assert!(rms < 2.0, "{c}");
        let r: Vec<f64> = c["rotation"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let m = nalgebra::Matrix3::from_row_slice(&r);
        assert!((m * m.transpose() - nalgebra::Matrix3::identity()).norm() < 1e-9);
        assert!(
            c["translation"][2].as_f64().unwrap() > 0.3,
            "the head is in front: {c}"
        );
    }
    // 3D landmarks against the truth, after the best similarity.
    let points = |v: &Value| -> BTreeMap<String, nalgebra::Point3<f64>> {
        v.as_object()
            .unwrap()
            .iter()
            .map(|(k, p)| {
                let p: Vec<f64> = p
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap())
                    .collect();
                (k.clone(), nalgebra::Point3::new(p[0], p[1], p[2]))
            })
            .collect()
    };
    let (got, want) = (
        points(&report["landmarks_3d"]),
        points(&truth["landmarks_3d"]),
    );
    let names: Vec<&String> = want.keys().filter(|k| got.contains_key(*k)).collect();
    assert_eq!(names.len(), 68);
    let a: Vec<_> = names.iter().map(|k| got[*k]).collect();
    let b: Vec<_> = names.iter().map(|k| want[*k]).collect();
    let s = facefit_core::multiview::Similarity::fit(&a, &b).unwrap();
    let rms = (a
        .iter()
        .zip(&b)
        .map(|(p, q)| (s.apply(p) - q).norm_squared())
        .sum::<f64>()
        / a.len() as f64)
        .sqrt();
    eprintln!(
        "sample subject: 3D landmarks {:.2} mm RMS; timings {}",
        rms * 1e3,
        report["timings_s"]
    );
    assert!(rms < 1.5e-3, "{rms}");
    assert_eq!(report["morph_targets"].as_array().unwrap().len(), 6 + 53);
    assert_eq!(report["deformation"]["method"], "regionwise");
    assert!(report["deformation"]["levels"].as_array().unwrap().len() >= 2);
    let shares: f64 = report["texture"]["view_share"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_f64().unwrap())
        .sum();
    assert!((shares - 1.0).abs() < 1e-6);
    assert_eq!(report["metadata"]["generator"], "facefit sample-subject");

    let glb = artifacts().join("fit-sample-subject.glb");
    std::fs::copy(out.join("head.glb"), &glb).unwrap();
    common::validate_glb(&glb);
    if let Some(seen) = three_load(&glb) {
        assert_eq!(
            seen["meshes"][0]["morphTargets"].as_array().unwrap().len(),
            59
        );
    }
}

/// The same request twice, in two processes, writes the same files with the same bytes
/// (the GLB with every morph target, the texture, the previews); the reports differ only
/// in the timings and the peak memory. Caching and idempotent retries rely on it.
#[test]
fn the_same_request_twice_gives_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let request = sample_request(dir.path(), |_| {});
    let fit_into = |name: &str| {
        let out = dir.path().join(name);
        facefit_ok(&[
            "fit",
            request.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        out
    };
    let (first, second) = (fit_into("first"), fit_into("second"));
    let files = files_under(&first);
    assert_eq!(files, files_under(&second));
    for file in ["head.glb", "report.json", "preview/front-overlay.jpg"] {
        assert!(files.iter().any(|f| f == file), "{file} missing");
    }
    let report = |dir: &Path| {
        let mut report: Value =
            serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap();
        let fields = report.as_object_mut().unwrap();
        for measured in ["timings_s", "peak_memory_bytes"] {
            assert!(fields.remove(measured).is_some(), "no {measured}");
        }
        report
    };
    assert!(
        report(&first) == report(&second),
        "the reports differ beyond their timings and peak memory"
    );
    for file in files.iter().filter(|f| *f != "report.json") {
        let same =
            std::fs::read(first.join(file)).unwrap() == std::fs::read(second.join(file)).unwrap();
        assert!(same, "{file} differs between the two fits");
    }
}

#[test]
fn fit_names_the_field_at_fault_and_exits_2() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    type Edit = Box<dyn FnOnce(&mut Value)>;
    let cases: Vec<(Edit, &str)> = vec![
        (
            Box::new(|r: &mut Value| r["bogus"] = Value::from(1)),
            "unknown field `bogus`",
        ),
        (
            Box::new(|r: &mut Value| r["options"]["texture_size"] = Value::from(1000)),
            "options.texture_size",
        ),
        (
            Box::new(|r: &mut Value| r["views"][1]["name"] = Value::from("left_60")),
            "views[1].name",
        ),
        (
            Box::new(|r: &mut Value| r["views"][2]["photo"] = Value::from("/nonexistent.jpg")),
            "views[2].photo",
        ),
        (
            Box::new(|r: &mut Value| r["views"][0]["name"] = Value::from("left_45")),
            "given twice",
        ),
        (
            Box::new(|r: &mut Value| r["scheme"] = Value::from("dlib5")),
            "scheme",
        ),
    ];
    for (edit, needle) in cases {
        let request = sample_request(dir.path(), edit);
        let run = facefit(&[
            "fit",
            request.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&run.stderr);
        assert_eq!(run.status.code(), Some(2), "{needle}: {err}");
        assert!(err.contains(needle), "expected {needle:?} in: {err}");
    }
}

/// `fit` draws a progress bar when stderr is a terminal (here a pseudo-terminal from
/// util-linux `script`) and says nothing on success otherwise.
#[test]
fn fit_shows_progress_on_a_terminal_and_is_quiet_otherwise() {
    let dir = tempfile::tempdir().unwrap();
    let request = sample_request(dir.path(), |r| {
        r["options"]["expressions"] = Value::from(false);
    });
    let out = dir.path().join("piped");
    let run = facefit_ok(&[
        "fit",
        request.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(run.stdout.is_empty() && run.stderr.is_empty(), "{run:?}");
    assert!(out.join("head.glb").is_file());

    let out = dir.path().join("terminal");
    let command = format!(
        "{} fit {} --out {}",
        env!("CARGO_BIN_EXE_facefit"),
        request.display(),
        out.display()
    );
    let run = Command::new("script")
        .args(["--quiet", "--return", "--command", &command, "/dev/null"])
        .output()
        .expect("util-linux script runs");
    let screen = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{screen}");
    // The stages long enough to be drawn whatever the bar's refresh rate.
    for step in ["/5 cameras", "2/5 texture", "4/5 previews"] {
        assert!(screen.contains(step), "{step:?} not drawn in {screen:?}");
    }
    assert!(screen.contains("facefit: wrote"), "{screen:?}");
    assert!(out.join("head.glb").is_file());
}
