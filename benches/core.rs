//! Benchmarks of the foundation's hot paths: decoding the built-in template, importing
//! real meshes (ICT OBJ, a 1.1 MB ASE), and writing the template GLB.
//!
//! Run: `cargo bench --bench core` (criterion; reports under target/criterion/).

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use facefit_core::error::ImportLimits;
use facefit_core::gltf::{GlbOptions, write_glb};
use facefit_core::template;

fn read(rel: &str) -> Vec<u8> {
    std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/").to_string() + rel).expect(rel)
}

fn benches(c: &mut Criterion) {
    c.bench_function("template/decode_default", |b| {
        b.iter(|| template::default_template().unwrap())
    });
    let t = template::default_template().unwrap();
    c.bench_function("template/shapes_index_and_decode_jawOpen", |b| {
        b.iter(|| {
            let lib = template::default_shapes(&t).unwrap();
            let set = lib.set("expressions").unwrap();
            black_box(set.decode(set.index_of("jawOpen").unwrap()))
        })
    });

    let limits = ImportLimits::default();
    let obj = read("assets/ict-facekit/generic_neutral_mesh.obj");
    c.bench_function("import/obj_ict_2.5MB", |b| {
        b.iter(|| facefit_core::obj::import_obj(black_box(&obj), &limits).unwrap())
    });
    let ase = read("tests/data/ase/05_assimp_MotionCaptureROM.ase");
    c.bench_function("import/ase_motioncapture_1.1MB", |b| {
        b.iter(|| facefit_core::ase::import_ase(black_box(&ase), &limits).unwrap())
    });

    let weights = facefit_core::deform::RegionWeights::compute(&t);
    c.bench_function("deform/region_weights", |b| {
        b.iter(|| facefit_core::deform::RegionWeights::compute(black_box(&t)))
    });
    let displacements: Vec<(&str, nalgebra::Vector3<f64>)> = t
        .scheme("facefit48")
        .unwrap()
        .scheme
        .landmarks
        .iter()
        .enumerate()
        .map(|(i, l)| {
            (
                l.name.as_str(),
                nalgebra::Vector3::new((i as f64).sin(), (i as f64).cos(), 0.5) * 0.003,
            )
        })
        .collect();
    for method in facefit_core::deform::Method::ALL {
        let config = facefit_core::deform::DeformConfig {
            method,
            ..Default::default()
        };
        c.bench_function(
            &format!("deform/{}_48_landmarks_whole_template", method.name()),
            |b| {
                b.iter(|| {
                    facefit_core::deform::deform(
                        &t,
                        &weights,
                        "facefit48",
                        black_box(&displacements),
                        &config,
                    )
                    .unwrap()
                })
            },
        );
    }

    let regions = t.region_ids();
    let options = GlbOptions {
        regions: Some(&regions),
        ..GlbOptions::default()
    };
    c.bench_function("export/glb_template", |b| {
        b.iter(|| write_glb(black_box(&t.mesh), &options).unwrap())
    });
    let glb = write_glb(&t.mesh, &options).unwrap();
    c.bench_function("import/glb_template", |b| {
        b.iter(|| facefit_core::gltf::import_gltf(black_box(&glb), &limits).unwrap())
    });
}

criterion_group! {
    name = core;
    config = Criterion::default().sample_size(20);
    targets = benches
}
criterion_main!(core);
