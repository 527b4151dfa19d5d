//! Benchmarks of the foundation's hot paths: decoding the built-in template, importing
//! real meshes (ICT OBJ, a 1.1 MB ASE), writing the template GLB, the camera solve, the
//! z-buffer of one view and texture fusion (from scratch, and on a prepared atlas as
//! `facefit fit` runs it).
//!
//! Run: `cargo bench --bench core` (criterion; reports under target/criterion/).

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use facefit_core::error::ImportLimits;
use facefit_core::gltf::{GlbOptions, write_glb};
use facefit_core::template;

#[path = "../src/allocator.rs"]
mod allocator;

fn read(rel: &str) -> Vec<u8> {
    std::fs::read(concat!(env!("CARGO_MANIFEST_DIR"), "/").to_string() + rel).expect(rel)
}

fn benches(c: &mut Criterion) {
    allocator::configure();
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

    // Expressions on a fitted head: the six muscle expressions plus the 53 ICT shapes
    // carried over (rig, local transforms, transfer), as `facefit expressions` does.
    let fitted = facefit_core::deform::deform(
        &t,
        &weights,
        "facefit48",
        &displacements,
        &facefit_core::deform::DeformConfig::default(),
    )
    .unwrap()
    .positions;
    let shapes = facefit_core::template::default_shapes(&t).unwrap();
    let expression_set = shapes.set("expressions").unwrap();
    c.bench_function("expressions/6_muscle_and_53_transferred_fitted_head", |b| {
        b.iter(|| {
            facefit_core::expressions::morph_targets(
                &t,
                &weights,
                Some(expression_set),
                black_box(&fitted),
                &facefit_core::expressions::ExpressionOptions::default(),
            )
            .unwrap()
        })
    });
    let mut with_targets = t.mesh.clone();
    with_targets.morph_targets = facefit_core::expressions::morph_targets(
        &t,
        &weights,
        Some(expression_set),
        &fitted,
        &facefit_core::expressions::ExpressionOptions::default(),
    )
    .unwrap();

    let regions = t.region_ids();
    let options = GlbOptions {
        regions: Some(&regions),
        ..GlbOptions::default()
    };
    c.bench_function("export/glb_template", |b| {
        b.iter(|| write_glb(black_box(&t.mesh), &options).unwrap())
    });
    c.bench_function("export/glb_template_59_morph_targets", |b| {
        b.iter(|| write_glb(black_box(&with_targets), &options).unwrap())
    });
    let glb = write_glb(&t.mesh, &options).unwrap();
    c.bench_function("import/glb_template", |b| {
        b.iter(|| facefit_core::gltf::import_gltf(black_box(&glb), &limits).unwrap())
    });

    for scheme in ["facefit48", "ibug68"] {
        let views = camera_problem(&t, scheme);
        let config = facefit_core::multiview::SolveConfig::default();
        c.bench_function(&format!("multiview/solve_5_views_{scheme}"), |b| {
            b.iter(|| {
                facefit_core::multiview::solve(&t, scheme, black_box(&views), &config).unwrap()
            })
        });
        let model = facefit_core::multiview::ShapeModel::default_for(scheme).unwrap();
        c.bench_function(
            &format!("multiview/solve_5_views_{scheme}_shape_model"),
            |b| {
                b.iter(|| {
                    facefit_core::multiview::solve_with_model(
                        &t,
                        scheme,
                        black_box(&views),
                        &config,
                        Some(model),
                    )
                    .unwrap()
                })
            },
        );
    }

    // The z-buffer the texture fusion draws per view: the whole template through a
    // 1600×1200 front camera, with the front triangle per pixel (for the margins).
    {
        let camera = facefit_core::camera::Camera::orbit(0.0, 0.0, 0.6, 1900.0, [800.0, 600.0]);
        let view = camera.raster_view(1600, 1200);
        let triangles = t.mesh.position_triangles();
        c.bench_function("raster/depth_template_front_1600x1200", |b| {
            b.iter(|| {
                facefit_core::raster::rasterize_depth(
                    &t.mesh.positions,
                    &triangles,
                    black_box(&view),
                    false,
                    true,
                )
                .unwrap()
            })
        });
    }

    let photos = texture_photos(&t);
    let views: Vec<facefit_core::texture::ViewImage> = photos
        .iter()
        .map(|(name, camera, image)| facefit_core::texture::ViewImage {
            name,
            camera: *camera,
            image,
        })
        .collect();
    // Encoding a 2048² linear texture to 8-bit sRGB, as every texture and preview
    // written goes through it (a smooth ramp over all codes).
    let ramp = facefit_core::photo::LinearRgb {
        width: 2048,
        height: 2048,
        pixels: (0..2048 * 2048)
            .map(|i| {
                let t = (i % 2048) as f32 / 2047.0;
                [t, t * t, 1.0 - t]
            })
            .collect(),
    };
    c.bench_function("photo/to_srgb8_2048", |b| {
        b.iter(|| black_box(&ramp).to_srgb8())
    });

    // The defaults, and the same without the outline and parts margins (what they cost).
    let config = facefit_core::texture::TextureConfig::with_size(2048);
    let no_margins = facefit_core::texture::TextureConfig {
        outline_margin: 0.0,
        parts_margin: 0.0,
        ..config
    };
    for (name, config) in [
        ("texture/fuse_5_views_1600x1200_to_2048", config),
        (
            "texture/fuse_5_views_1600x1200_to_2048_without_margins",
            no_margins,
        ),
    ] {
        c.bench_function(name, |b| {
            b.iter(|| {
                facefit_core::texture::fuse(
                    &t.mesh.positions,
                    &t.mesh,
                    facefit_core::texture::skin_triangles(&t),
                    black_box(&views),
                    &config,
                )
                .unwrap()
            })
        });
    }
    // As `facefit fit` fuses: on the template's atlas rasterised once per process at
    // the texture size (facefit_core::fit keeps it), not per fit.
    let prepared = facefit_core::texture::PreparedAtlas::template(
        &t.mesh,
        facefit_core::texture::skin_triangles(&t),
        config.size,
    )
    .unwrap();
    c.bench_function("texture/fuse_5_views_1600x1200_to_2048_prepared", |b| {
        b.iter(|| {
            facefit_core::texture::fuse_prepared(
                &t.mesh.positions,
                &t.mesh,
                &prepared,
                black_box(&views),
                &config,
            )
            .unwrap()
        })
    });
    c.bench_function("texture/prepare_atlas_2048", |b| {
        b.iter(|| {
            facefit_core::texture::PreparedAtlas::template(
                &t.mesh,
                facefit_core::texture::skin_triangles(&t),
                black_box(config.size),
            )
            .unwrap()
        })
    });
}

/// Five 1600×1200 photos of the template (yaw 0, ±45°, ±90°): the skin shows a
/// procedural 512² texture over its UVs, every other part a flat colour, unlit, on a
/// dark background, saved as 8-bit sRGB; the texture fusion's input at full size.
fn texture_photos(
    t: &template::Template,
) -> Vec<(
    &'static str,
    facefit_core::camera::Camera,
    facefit_core::photo::SrgbImage,
)> {
    use facefit_core::camera::Camera;
    use facefit_core::photo::{BitDepth, LinearRgb, SrgbImage};
    use facefit_core::raster::{rasterize, sample_bilinear};
    let (width, height) = (1600u32, 1200u32);
    let size = 512u32;
    let n = f64::from(size);
    let texture: Vec<[f32; 3]> = (0..size * size)
        .map(|i| {
            let (u, v) = (
                (f64::from(i % size) + 0.5) / n,
                (f64::from(i / size) + 0.5) / n,
            );
            let tau = std::f64::consts::TAU;
            let s = (tau * 8.0 * u).sin() * (tau * 8.0 * v).sin();
            let k = 0.5 + 0.5 * (3.0 * s).tanh();
            let (a, b) = ([0.62, 0.38, 0.26], [0.22, 0.42, 0.58]);
            let grad = [0.2 * u, 0.2 * v, 0.1 * (u + v)];
            std::array::from_fn(|c| (a[c] * k + b[c] * (1.0 - k) + grad[c]) as f32)
        })
        .collect();
    let m = &t.mesh;
    let uvs = m.uvs.as_ref().unwrap();
    let skin = facefit_core::texture::skin_triangles(t);
    let skin: Vec<bool> = (0..m.triangles.len()).map(skin).collect();
    let triangles: Vec<[u32; 3]> = m.position_triangles();
    [
        ("front", 0.0),
        ("left_45", 45.0),
        ("right_45", -45.0),
        ("left_90", 90.0),
        ("right_90", -90.0),
    ]
    .into_iter()
    .map(|(name, yaw)| {
        let camera = Camera::orbit(
            yaw,
            0.0,
            0.6,
            1900.0,
            [f64::from(width) / 2.0, f64::from(height) / 2.0],
        );
        let view = camera.raster_view(width, height);
        let raster = rasterize(&m.positions, &triangles, &view, false).unwrap();
        let pixels = raster.shade([0.02, 0.02, 0.025], |tri, b| {
            let tri = tri as usize;
            if !skin[tri] {
                return [0.45, 0.12, 0.12];
            }
            let corners = m.triangles[tri];
            let uv = [0, 1].map(|c| {
                (0..3)
                    .map(|k| b[k] * uvs[corners[k] as usize][c])
                    .sum::<f32>()
            });
            sample_bilinear(&texture, size, size, uv)
        });
        let image = LinearRgb {
            width,
            height,
            pixels,
        };
        (
            name,
            camera,
            SrgbImage::from_linear(&image, BitDepth::Eight),
        )
    })
    .collect()
}

/// Five views of the template's landmarks (those facing each camera), with a fixed
/// pseudo-random 1 px perturbation: the camera solve's input at full size.
fn camera_problem(
    t: &template::Template,
    scheme: &str,
) -> Vec<facefit_core::multiview::ViewObservations> {
    use facefit_core::camera::Camera;
    use facefit_core::landmarks::View;
    let landmarks = t.landmark_positions(scheme).unwrap();
    View::ALL
        .into_iter()
        .enumerate()
        .map(|(k, view)| {
            let cam = Camera::orbit(
                view.nominal_yaw_deg() + 2.0,
                3.0,
                0.6,
                1900.0,
                [800.0, 600.0],
            );
            let landmarks = landmarks
                .iter()
                .enumerate()
                .filter(|(_, (_, p))| (cam.centre() - p).dot(&p.coords) > 0.0)
                .map(|(i, (name, p))| {
                    let q = cam.project(p).unwrap();
                    let a = (i * 7 + k * 13) as f64;
                    (
                        name.to_string(),
                        nalgebra::Point2::new(q.x + a.sin(), q.y + a.cos()),
                    )
                })
                .collect();
            facefit_core::multiview::ViewObservations {
                view,
                width: 1600,
                height: 1200,
                focal_px: Some(1900.0),
                yaw_hint_deg: None,
                landmarks,
            }
        })
        .collect()
}

criterion_group! {
    name = core;
    config = Criterion::default().sample_size(20);
    targets = benches
}
criterion_main!(core);
