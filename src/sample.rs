//! The sample subject: a generated head rendered from five views, written as a ready
//! fit request (photos + `request.json`) with its ground truth (`truth.json`, the known
//! texture), so a fit can be run and checked without one's own photos.

use std::fs;
use std::path::Path;

use anyhow::{Context, Result};
use facefit_core::photo;
use facefit_core::synth::{self, Subject, SubjectSpec};
use serde_json::{Map, Value, json};

/// JPEG quality of the photos.
const JPEG_QUALITY: u8 = 90;
/// File name of the known texture, next to `truth.json`.
const TRUTH_TEXTURE: &str = "truth-texture.png";

/// Generates the subject `spec` describes and writes it into `dir` (created if needed):
/// `<view>.jpg` for the five views (sRGB JPEG, no EXIF), `request.json` (the fit
/// request), `truth.json` (true cameras and 3D landmarks) and `truth-texture.png`.
pub fn write_sample(dir: &Path, spec: &SubjectSpec) -> Result<()> {
    let subject = synth::generate(spec).context("generating the sample subject")?;
    fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    for v in &subject.views {
        let path = dir.join(photo_name(v.view.name()));
        fs::write(
            &path,
            facefit_core::photo::encode_jpeg(&v.photo, JPEG_QUALITY),
        )
        .with_context(|| format!("writing {}", path.display()))?;
    }
    let write_json = |name: &str, value: &Value| -> Result<()> {
        let path = dir.join(name);
        let mut text = serde_json::to_string_pretty(value)?;
        text.push('\n');
        fs::write(&path, text).with_context(|| format!("writing {}", path.display()))
    };
    write_json("request.json", &request(&subject))?;
    write_json("truth.json", &truth(&subject))?;
    let path = dir.join(TRUTH_TEXTURE);
    fs::write(&path, photo::encode_png(&subject.texture))
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn photo_name(view: &str) -> String {
    format!("{view}.jpg")
}

/// Rounds to 0.01 (pixels in the request).
fn centi(x: f64) -> f64 {
    (x * 100.0).round() / 100.0
}

/// The fit request document for the subject's photos and noisy landmarks.
fn request(subject: &Subject) -> Value {
    let spec = &subject.spec;
    let views: Vec<Value> = subject
        .views
        .iter()
        .map(|v| {
            let landmarks: Map<String, Value> = v
                .landmarks
                .iter()
                .map(|(name, p)| (name.clone(), json!([centi(p.x), centi(p.y)])))
                .collect();
            json!({
                "name": v.view.name(),
                "photo": photo_name(v.view.name()),
                "landmarks": landmarks,
            })
        })
        .collect();
    json!({
        "template": facefit_core::template::DEFAULT_TEMPLATE_NAME,
        "scheme": spec.scheme,
        "views": views,
        "options": {},
        "metadata": {
            "generator": "facefit sample-subject",
            "identity": spec.identity,
            "gain": spec.gain,
            "noise_px": spec.noise_px,
            "seed": spec.seed,
        },
    })
}

/// The ground truth: cameras (OpenCV axes, world → camera), the 3D landmarks on the true
/// head (template frame, metres) and the known texture's file name.
fn truth(subject: &Subject) -> Value {
    let cameras: Vec<Value> = subject
        .views
        .iter()
        .map(|v| {
            let r = v.camera.rotation.matrix();
            let rotation: Vec<f64> = (0..3)
                .flat_map(|i| (0..3).map(move |j| r[(i, j)]))
                .collect();
            let t = v.camera.translation;
            json!({
                "view": v.view.name(),
                "focal_px": v.camera.focal_px,
                "rotation": rotation,
                "translation": [t.x, t.y, t.z],
            })
        })
        .collect();
    let landmarks: Map<String, Value> = subject
        .landmarks_3d
        .iter()
        .map(|(name, p)| (name.clone(), json!([p.x, p.y, p.z])))
        .collect();
    json!({
        "cameras": cameras,
        "landmarks_3d": landmarks,
        "texture_png": TRUTH_TEXTURE,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_a_request_with_five_views_and_the_truth() {
        let dir = tempfile::tempdir().unwrap();
        let spec = SubjectSpec {
            width: 400,
            height: 300,
            texture_size: 64,
            ..SubjectSpec::default()
        };
        write_sample(dir.path(), &spec).unwrap();

        let read = |name: &str| -> Value {
            serde_json::from_slice(&fs::read(dir.path().join(name)).unwrap()).unwrap()
        };
        let request = read("request.json");
        assert_eq!(request["template"], "default");
        assert_eq!(request["scheme"], "ibug68");
        assert_eq!(request["options"], json!({}));
        assert_eq!(request["metadata"]["generator"], "facefit sample-subject");
        assert_eq!(request["metadata"]["seed"], 1);
        let views = request["views"].as_array().unwrap();
        let names: Vec<&str> = views.iter().map(|v| v["name"].as_str().unwrap()).collect();
        assert_eq!(
            names,
            [
                "front",
                "left_45",
                "right_45",
                "left_profile",
                "right_profile"
            ]
        );
        for v in views {
            let photo = v["photo"].as_str().unwrap();
            let bytes = fs::read(dir.path().join(photo)).unwrap();
            let decoded = photo::decode(&bytes, &photo::PhotoLimits::default()).unwrap();
            assert_eq!((decoded.image.width(), decoded.image.height()), (400, 300));
            assert_eq!(decoded.metadata, Default::default());
            let landmarks = v["landmarks"].as_object().unwrap();
            assert!(!landmarks.is_empty());
            for xy in landmarks.values() {
                let xy = xy.as_array().unwrap();
                assert_eq!(xy.len(), 2);
                let x = xy[0].as_f64().unwrap();
                assert!((x * 100.0 - (x * 100.0).round()).abs() < 1e-6);
                assert!((0.0..400.0).contains(&x));
            }
        }

        let truth = read("truth.json");
        assert_eq!(truth["cameras"].as_array().unwrap().len(), 5);
        assert_eq!(truth["cameras"][0]["rotation"].as_array().unwrap().len(), 9);
        assert_eq!(truth["landmarks_3d"].as_object().unwrap().len(), 68);
        assert_eq!(truth["texture_png"], TRUTH_TEXTURE);
        let png = fs::read(dir.path().join(TRUTH_TEXTURE)).unwrap();
        let texture = photo::decode(&png, &photo::PhotoLimits::default()).unwrap();
        assert_eq!((texture.image.width(), texture.image.height()), (64, 64));
    }
}
