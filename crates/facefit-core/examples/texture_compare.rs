//! Writes the input and facefit's timing for the side-by-side comparison with eos's
//! `extract_texture` (`benches/compare/eos_texture.py`): the default template's skin
//! (render vertices, UVs, triangles), one 1600×1200 photo of it from the front (the skin
//! shows a procedural texture over its UVs, every other part a flat colour, unlit, as in
//! the criterion benchmark), the pinhole camera, and facefit's best time for fusing that
//! one view into a 512² texture (from scratch, and on the template's atlas prepared once as
//! `facefit fit` fuses), plus the texture itself.
//!
//! Run: `cargo run --release -p facefit-core --example texture_compare [OUT_DIR]`
//! (default `target/texture_compare/`), then `python3 benches/compare/eos_texture.py`.
//! Writes `input.json` (mesh, camera, facefit's timing), `photo.rgba` (8-bit sRGB RGBA,
//! row-major from the top) and `facefit.rgb` (the fused texture, 32-bit float linear RGB).

use std::path::PathBuf;
use std::time::Instant;

use facefit_core::camera::Camera;
use facefit_core::photo::{BitDepth, LinearRgb, SrgbImage};
use facefit_core::raster::{View, rasterize, sample_bilinear};
use facefit_core::texture::{
    PreparedAtlas, TextureConfig, ViewImage, fuse, fuse_prepared, skin_triangles,
};

const WIDTH: u32 = 1600;
const HEIGHT: u32 = 1200;
const SIZE: u32 = 512;

/// Best wall time of `reps` runs, seconds: the machine is shared, the minimum is stable.
fn best_of<T>(reps: u32, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut best = f64::INFINITY;
    let mut out = f();
    for _ in 0..reps {
        let start = Instant::now();
        out = f();
        best = best.min(start.elapsed().as_secs_f64());
    }
    (best, out)
}

fn main() {
    let out_dir = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| {
        concat!(env!("CARGO_MANIFEST_DIR"), "/../../target/texture_compare").to_string()
    }));
    std::fs::create_dir_all(&out_dir).expect("output directory");
    let t = facefit_core::template::default_template().expect("built-in template");
    let m = &t.mesh;
    let uvs = m.uvs.as_ref().expect("template UVs");
    let skin_of = skin_triangles(&t);
    let skin: Vec<bool> = (0..m.triangles.len()).map(skin_of).collect();

    // The photo: the bench's procedural skin texture, seen from the front.
    let n = f64::from(SIZE);
    let known: Vec<[f32; 3]> = (0..SIZE * SIZE)
        .map(|i| {
            let (u, v) = (
                (f64::from(i % SIZE) + 0.5) / n,
                (f64::from(i / SIZE) + 0.5) / n,
            );
            let tau = std::f64::consts::TAU;
            let s = (tau * 8.0 * u).sin() * (tau * 8.0 * v).sin();
            let k = 0.5 + 0.5 * (3.0 * s).tanh();
            let (a, b) = ([0.62, 0.38, 0.26], [0.22, 0.42, 0.58]);
            let grad = [0.2 * u, 0.2 * v, 0.1 * (u + v)];
            std::array::from_fn(|c| (a[c] * k + b[c] * (1.0 - k) + grad[c]) as f32)
        })
        .collect();
    let camera = Camera::orbit(
        0.0,
        0.0,
        0.6,
        1900.0,
        [f64::from(WIDTH) / 2.0, f64::from(HEIGHT) / 2.0],
    );
    let view = View {
        rotation: *camera.rotation.matrix(),
        translation: camera.translation,
        focal_px: camera.focal_px,
        principal: camera.principal,
        width: WIDTH,
        height: HEIGHT,
    };
    let occluders: Vec<[u32; 3]> = m.position_triangles();
    let raster = rasterize(&m.positions, &occluders, &view, false).expect("render");
    let pixels = raster.shade([0.02, 0.02, 0.025], |tri, b| {
        let tri = tri as usize;
        if !skin[tri] {
            return [0.45, 0.12, 0.12];
        }
        let corners = m.triangles[tri];
        let uv = [0, 1].map(|c| (0..3).map(|k| b[k] * uvs[corners[k] as usize][c]).sum());
        sample_bilinear(&known, SIZE, SIZE, uv)
    });
    // Saved as a camera would: 8-bit sRGB, the same bytes both sides fuse.
    let photo = SrgbImage::from_linear(
        &LinearRgb {
            width: WIDTH,
            height: HEIGHT,
            pixels,
        },
        BitDepth::Eight,
    );

    // facefit's side: one view into 512².
    let views = [ViewImage {
        name: "front",
        camera,
        image: &photo,
    }];
    let config = TextureConfig::with_size(SIZE);
    let (seconds, fused) = best_of(20, || {
        fuse(&m.positions, m, skin_triangles(&t), &views, &config).expect("fuse")
    });
    eprintln!(
        "facefit: one view at {SIZE}² in {:.2} ms (best of 20), seen {:.1}% of the islands",
        seconds * 1e3,
        100.0 * fused.provenance.seen_share
    );
    // As `facefit fit` runs it: on the template's atlas rasterised once (not timed).
    let prepared = PreparedAtlas::template(m, skin_triangles(&t), SIZE).expect("atlas");
    let (prepared_seconds, _) = best_of(20, || {
        fuse_prepared(&m.positions, m, &prepared, &views, &config).expect("fuse")
    });
    eprintln!(
        "facefit: the same on a prepared atlas in {:.2} ms (best of 20)",
        prepared_seconds * 1e3
    );

    // The skin as its own mesh over the render vertices it uses.
    let mut index = vec![u32::MAX; m.vertex_count()];
    let (mut vertices, mut texcoords, mut triangles) = (Vec::new(), Vec::new(), Vec::new());
    for (tri, _) in m.triangles.iter().zip(&skin).filter(|(_, s)| **s) {
        let corners = tri.map(|v| {
            if index[v as usize] == u32::MAX {
                index[v as usize] = vertices.len() as u32;
                let p = m.vertex(v);
                vertices.push([p.x, p.y, p.z]);
                texcoords.push(uvs[v as usize]);
            }
            index[v as usize]
        });
        triangles.push(corners);
    }
    let rgba: Vec<u8> = photo
        .to_srgb8()
        .chunks_exact(3)
        .flat_map(|p| [p[0], p[1], p[2], 255])
        .collect();
    std::fs::write(out_dir.join("photo.rgba"), rgba).expect("write photo");
    let texture: Vec<u8> = fused
        .texture
        .pixels
        .iter()
        .flat_map(|p| p.iter().flat_map(|c| c.to_le_bytes()))
        .collect();
    std::fs::write(out_dir.join("facefit.rgb"), texture).expect("write texture");
    let seen: Vec<bool> = fused
        .provenance
        .dominant
        .iter()
        .map(Option::is_some)
        .collect();
    let rotation: Vec<[f64; 3]> = (0..3)
        .map(|i| std::array::from_fn(|j| camera.rotation.matrix()[(i, j)]))
        .collect();
    let json = serde_json::json!({
        "width": WIDTH,
        "height": HEIGHT,
        "size": SIZE,
        "vertices": vertices,
        "texcoords": texcoords,
        "triangles": triangles,
        "camera": {
            "rotation": rotation,
            "translation": [camera.translation.x, camera.translation.y, camera.translation.z],
            "focal_px": camera.focal_px,
            "principal": camera.principal,
        },
        "facefit_seconds": seconds,
        "facefit_prepared_seconds": prepared_seconds,
        "facefit_seen": seen,
    });
    std::fs::write(
        out_dir.join("input.json"),
        serde_json::to_vec(&json).expect("json"),
    )
    .expect("write input");
}
