//! The whole fit job on the shipped sample subject (five 1600×1200 JPEGs, ibug68
//! landmarks), as `facefit fit` runs it: decode the photos, fit (cameras, deformation,
//! a 2048² texture, the six expressions and 53 blendshapes), encode the texture, write the
//! GLB. Beside it, in the same run, the *codec floor*: decoding the same five JPEGs and
//! encoding the same texture with the same codecs, which no fit can beat.
//!
//! Run: `cargo bench --bench job` (criterion; reports under target/criterion/). The
//! stage timings of the first job and of a second one are printed first. Peak memory is
//! not measured here: run the same job under `/usr/bin/time -v target/release/facefit
//! fit api/examples/sample-subject/request.json --out DIR`.

use std::hint::black_box;
use std::path::Path;

use criterion::{Criterion, criterion_group, criterion_main};
use facefit_core::fit::{self, FitOptions, FitView};
use facefit_core::landmarks::View;
use facefit_core::photo::{self, LinearRgb, Photo, PhotoLimits};
use nalgebra::Point2;
use serde_json::Value;

#[path = "../src/allocator.rs"]
mod allocator;

/// One view of the request: its photo's bytes and its landmarks.
struct Shot {
    view: View,
    jpeg: Vec<u8>,
    landmarks: Vec<(String, Point2<f64>)>,
}

fn sample() -> (String, Vec<Shot>) {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("api/examples/sample-subject");
    let request: Value =
        serde_json::from_slice(&std::fs::read(dir.join("request.json")).unwrap()).unwrap();
    let shots = request["views"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| Shot {
            view: View::from_name(v["name"].as_str().unwrap()).unwrap(),
            jpeg: std::fs::read(dir.join(v["photo"].as_str().unwrap())).unwrap(),
            landmarks: v["landmarks"]
                .as_object()
                .unwrap()
                .iter()
                .map(|(name, xy)| {
                    let xy: Vec<f64> = serde_json::from_value(xy.clone()).unwrap();
                    (name.clone(), Point2::new(xy[0], xy[1]))
                })
                .collect(),
        })
        .collect();
    (request["scheme"].as_str().unwrap().to_string(), shots)
}

/// As `facefit fit` decodes them (read one after another, decoded in parallel).
fn decode(shots: &[Shot]) -> Vec<Photo> {
    photo::decode_many(shots.len(), &PhotoLimits::default(), |i| {
        Ok::<_, ()>(shots[i].jpeg.clone())
    })
    .unwrap()
}

fn encode(image: &LinearRgb, format: &str) -> Vec<u8> {
    match format {
        "jpeg" => photo::encode_jpeg(image, 90),
        _ => photo::encode_png(image),
    }
}

/// The job: what `facefit fit` does but the previews and report.
fn job(scheme: &str, shots: &[Shot], format: &str, out: &Path) -> fit::Fit {
    let photos = decode(shots);
    let views: Vec<FitView> = shots
        .iter()
        .zip(&photos)
        .map(|(s, p)| FitView {
            view: s.view,
            photo: &p.image,
            landmarks: &s.landmarks,
            focal_px: p.metadata.focal_px(p.image.width(), p.image.height()),
            yaw_hint_deg: None,
        })
        .collect();
    let fitted = fit::fit(scheme, &views, &FitOptions::default(), |_, _| true)
        .unwrap()
        .unwrap();
    let mime_type = if format == "jpeg" {
        "image/jpeg"
    } else {
        "image/png"
    };
    // As `facefit fit`: the texture encoded while the GLB's geometry is laid out.
    let (glb, texture) = fitted
        .glb_encoding(
            || (mime_type, encode(&fitted.texture.texture, format)),
            true,
        )
        .unwrap();
    std::fs::write(out.join("head.glb"), glb).unwrap();
    std::fs::write(out.join(format!("texture.{format}")), texture).unwrap();
    fitted
}

fn benches(c: &mut Criterion) {
    allocator::configure();
    let (scheme, shots) = sample();
    let out = tempfile::tempdir().unwrap();
    // The first job of a process also loads what later ones reuse (the template's shape
    // model, its atlas rasterised at the texture size); the jobs criterion times are warm.
    let stages = |fitted: &fit::Fit| {
        fitted
            .timings
            .iter()
            .map(|(stage, s)| format!("{} {s:.3}", stage.name()))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let first = job(&scheme, &shots, "png", out.path());
    eprintln!("job stages (first job, s): {}", stages(&first));
    drop(first);
    let second = job(&scheme, &shots, "png", out.path());
    eprintln!("job stages (second job, s): {}", stages(&second));
    let texture = second.texture.texture.clone();
    drop(second);

    let mut group = c.benchmark_group("job");
    group.sample_size(10);
    for format in ["png", "jpeg"] {
        group.bench_function(
            format!("whole_5_jpegs_1600x1200_texture_2048_{format}_all_targets_glb"),
            |b| b.iter(|| job(&scheme, black_box(&shots), format, out.path())),
        );
        group.bench_function(format!("codec_floor_5_jpegs_decoded_2048_{format}"), |b| {
            b.iter(|| {
                black_box(decode(black_box(&shots)));
                black_box(encode(black_box(&texture), format))
            })
        });
    }
    group.finish();
}

criterion_group!(job_benches, benches);
criterion_main!(job_benches);
