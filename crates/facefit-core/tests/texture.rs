//! Texture fusion on generated ground truth: a procedural texture on the default
//! template's skin UVs is rendered (z-buffer, unlit albedo) from five known cameras; the
//! five photos are fused back with those cameras and compared with the known texture,
//! texel by texel and re-rendered from a novel view. Further: exposure differences with
//! and without gain compensation, occlusion in the profile views, hole filling and gutter
//! dilation, the cylindrical atlas, and bad input.
//!
//! Artefacts (sRGB PNGs) go to `target/texture-artifacts/` for a person to look at.

use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::Instant;

use facefit_core::camera::Camera;
use facefit_core::photo::{BitDepth, LinearRgb, SrgbImage};
use facefit_core::raster::{Raster, View, rasterize, sample_bilinear};
use facefit_core::template::{self, PartKind, Template};
use facefit_core::texture::{
    Fused, PreparedAtlas, TextureConfig, TextureError, TextureWarning, UvAtlas, UvMode, ViewImage,
    fuse, fuse_prepared, skin_triangles,
};
use nalgebra::{Point3, Vector3};

const SIZE: u32 = 512;
const WIDTH: u32 = 1600;
const HEIGHT: u32 = 1200;
const FOCAL: f64 = 1900.0;
const DISTANCE: f64 = 0.6;
const BACKGROUND: [f32; 3] = [0.02, 0.02, 0.025];

/// The five views: name and yaw (positive toward +X, the subject's left).
const VIEWS: [(&str, f64); 5] = [
    ("front", 0.0),
    ("left_45", 45.0),
    ("right_45", -45.0),
    ("left_90", 90.0),
    ("right_90", -90.0),
];
const LEFT_45: usize = 1;
const LEFT_90: usize = 3;
const RIGHT_90: usize = 4;

fn template() -> &'static Template {
    static T: OnceLock<Template> = OnceLock::new();
    T.get_or_init(|| template::default_template().unwrap())
}

/// Whether each mesh triangle is skin.
fn skin() -> &'static [bool] {
    static S: OnceLock<Vec<bool>> = OnceLock::new();
    S.get_or_init(|| {
        let t = template();
        let f = skin_triangles(t);
        (0..t.mesh.triangles.len()).map(f).collect()
    })
}

fn camera(yaw: f64, pitch: f64) -> Camera {
    Camera::orbit(
        yaw,
        pitch,
        DISTANCE,
        FOCAL,
        [f64::from(WIDTH) / 2.0, f64::from(HEIGHT) / 2.0],
    )
}

fn view_of(camera: &Camera, width: u32, height: u32) -> View {
    View {
        rotation: *camera.rotation.matrix(),
        translation: camera.translation,
        focal_px: camera.focal_px,
        principal: camera.principal,
        width,
        height,
    }
}

/// The known texture at UV `(u, v)`: a soft-edged coloured checker (8 × 8 periods over
/// the atlas, edges a few texels wide at 512²) over smooth gradients, in linear light.
fn known_colour(u: f64, v: f64) -> [f32; 3] {
    let tau = std::f64::consts::TAU;
    let s = (tau * 8.0 * u).sin() * (tau * 8.0 * v).sin();
    let t = 0.5 + 0.5 * (3.0 * s).tanh();
    let a = [0.62, 0.38, 0.26];
    let b = [0.22, 0.42, 0.58];
    let grad = [0.2 * u, 0.2 * v, 0.1 * (u + v)];
    std::array::from_fn(|c| (a[c] * t + b[c] * (1.0 - t) + grad[c]) as f32)
}

fn procedural(size: u32) -> LinearRgb {
    let n = f64::from(size);
    let mut img = LinearRgb::filled(size, size, [0.0; 3]);
    for y in 0..size {
        for x in 0..size {
            let (u, v) = ((f64::from(x) + 0.5) / n, (f64::from(y) + 0.5) / n);
            img.pixels[(y * size + x) as usize] = known_colour(u, v);
        }
    }
    img
}

fn known() -> &'static LinearRgb {
    static K: OnceLock<LinearRgb> = OnceLock::new();
    K.get_or_init(|| procedural(SIZE))
}

/// The template's triangles as position indices (every part).
fn position_triangles() -> &'static [[u32; 3]] {
    static P: OnceLock<Vec<[u32; 3]>> = OnceLock::new();
    P.get_or_init(|| {
        let m = &template().mesh;
        m.triangles
            .iter()
            .map(|t| t.map(|v| m.vertex_position[v as usize]))
            .collect()
    })
}

/// How the skin is textured when rendering: a texture over per-render-vertex UVs, or
/// a texture over an atlas of its own (the cylindrical mode).
enum Skin<'a> {
    Template(&'a LinearRgb),
    Atlas(&'a LinearRgb, &'a UvAtlas, &'a [u32]),
}

/// Renders the template (every part; skin textured, the rest in flat colours, unlit)
/// from `camera`; also returns the raster.
fn render(camera: &Camera, width: u32, height: u32, skin_texture: &Skin) -> (LinearRgb, Raster) {
    let t = template();
    let m = &t.mesh;
    let uvs = m.uvs.as_ref().unwrap();
    let raster = rasterize(
        &m.positions,
        position_triangles(),
        &view_of(camera, width, height),
        false,
    )
    .unwrap();
    let part_colour = |tri: usize| -> [f32; 3] {
        match m.part_of_triangle(tri).map(|p| t.part_kinds[p]) {
            Some(PartKind::Eye) => [0.8, 0.78, 0.75],
            Some(PartKind::Teeth) => [0.85, 0.82, 0.7],
            _ => [0.45, 0.12, 0.12],
        }
    };
    let pixels = raster.shade(BACKGROUND, |tri, b| {
        let tri = tri as usize;
        if !skin()[tri] {
            return part_colour(tri);
        }
        match skin_texture {
            Skin::Template(tex) => {
                let corners = m.triangles[tri];
                let uv = [0, 1].map(|c| {
                    (0..3)
                        .map(|k| b[k] * uvs[corners[k] as usize][c])
                        .sum::<f32>()
                });
                sample_bilinear(&tex.pixels, tex.width, tex.height, uv)
            }
            Skin::Atlas(tex, atlas, of_triangle) => {
                let a = of_triangle[tri] as usize;
                let corners = atlas.triangles[a];
                let uv = [0, 1].map(|c| {
                    (0..3)
                        .map(|k| b[k] * atlas.uvs[corners[k] as usize][c])
                        .sum::<f32>()
                });
                let uv = [uv[0] - uv[0].floor(), uv[1]];
                sample_bilinear(&tex.pixels, tex.width, tex.height, uv)
            }
        }
    });
    (
        LinearRgb {
            width,
            height,
            pixels,
        },
        raster,
    )
}

struct Photo {
    name: &'static str,
    camera: Camera,
    image: SrgbImage,
}

/// A render saved as a 16-bit photo (clipped to [0, 1]; finer than the 8-bit codes of
/// most cameras, so the figures measure the fusion rather than quantisation).
fn as_photo(render: &LinearRgb) -> SrgbImage {
    SrgbImage::from_linear(render, BitDepth::Sixteen)
}

fn photos() -> &'static [Photo] {
    static P: OnceLock<Vec<Photo>> = OnceLock::new();
    P.get_or_init(|| {
        let start = Instant::now();
        let photos: Vec<Photo> = VIEWS
            .iter()
            .map(|&(name, yaw)| {
                let camera = camera(yaw, 0.0);
                let (image, _) = render(&camera, WIDTH, HEIGHT, &Skin::Template(known()));
                Photo {
                    name,
                    camera,
                    image: as_photo(&image),
                }
            })
            .collect();
        println!(
            "rendered {} photos at {WIDTH}×{HEIGHT} in {:.2?}",
            photos.len(),
            start.elapsed()
        );
        photos
    })
}

fn view_images(photos: &[Photo]) -> Vec<ViewImage<'_>> {
    photos
        .iter()
        .map(|p| ViewImage {
            name: p.name,
            camera: p.camera,
            image: &p.image,
        })
        .collect()
}

fn fuse_timed(views: &[ViewImage], config: &TextureConfig, label: &str) -> Fused {
    let t = template();
    let start = Instant::now();
    let fused = fuse(&t.mesh.positions, &t.mesh, skin_triangles(t), views, config).unwrap();
    println!(
        "fuse [{label}]: {} views at {}² in {:.2?}",
        views.len(),
        config.size,
        start.elapsed()
    );
    for w in &fused.warnings {
        println!("  warning: {w}");
    }
    fused
}

/// The configuration for photos rendered from the very surface being textured: the
/// defaults without the margins that guard a fitted surface against misregistration
/// (measured on their own in `margins_keep_the_background_off_a_misregistered_surface`).
fn exact_geometry(size: u32) -> TextureConfig {
    TextureConfig {
        outline_margin: 0.0,
        parts_margin: 0.0,
        ..TextureConfig::with_size(size)
    }
}

/// The fusion of the five equal-exposure photos at the default configuration for exact
/// geometry.
fn baseline() -> &'static Fused {
    static F: OnceLock<Fused> = OnceLock::new();
    F.get_or_init(|| {
        let views = view_images(photos());
        fuse_timed(&views, &exact_geometry(SIZE), "baseline")
    })
}

/// PSNR (linear light, peak 1) of `a` against `b` over the pixels where `mask` holds.
fn psnr(a: &[[f32; 3]], b: &[[f32; 3]], mask: impl Fn(usize) -> bool) -> f64 {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for i in 0..a.len() {
        if mask(i) {
            for c in 0..3 {
                sum += (f64::from(a[i][c]) - f64::from(b[i][c])).powi(2);
            }
            n += 3;
        }
    }
    assert!(n > 0, "empty mask");
    10.0 * (n as f64 / sum).log10()
}

/// Mean absolute change of the error (fused − known) between neighbouring seen texels,
/// across the boundaries between dominant-view regions and elsewhere.
fn seam_metric(fused: &Fused, known: &LinearRgb) -> (f64, f64) {
    let n = fused.texture.width as usize;
    assert_eq!(known.width, fused.texture.width);
    let d = &fused.provenance.dominant;
    let err = |i: usize| -> [f64; 3] {
        std::array::from_fn(|c| {
            f64::from(fused.texture.pixels[i][c]) - f64::from(known.pixels[i][c])
        })
    };
    let (mut across, mut n_across, mut within, mut n_within) = (0.0, 0usize, 0.0, 0usize);
    for y in 0..n {
        for x in 0..n {
            let i = y * n + x;
            let Some(a) = d[i] else { continue };
            for j in [(x + 1 < n).then(|| i + 1), (y + 1 < n).then(|| i + n)]
                .into_iter()
                .flatten()
            {
                let Some(b) = d[j] else { continue };
                let (ea, eb) = (err(i), err(j));
                let g = (0..3).map(|c| (ea[c] - eb[c]).abs()).sum::<f64>() / 3.0;
                if a == b {
                    within += g;
                    n_within += 1;
                } else {
                    across += g;
                    n_across += 1;
                }
            }
        }
    }
    (
        across / n_across.max(1) as f64,
        within / n_within.max(1) as f64,
    )
}

/// For every texel, the skin point it shows (by the test's own UV rasterisation), or
/// `None` outside the UV islands.
fn texel_points() -> &'static [Option<Point3<f64>>] {
    static P: OnceLock<Vec<Option<Point3<f64>>>> = OnceLock::new();
    P.get_or_init(|| {
        let m = &template().mesh;
        let uvs = m.uvs.as_ref().unwrap();
        let n = f64::from(SIZE);
        let points: Vec<Point3<f64>> = uvs
            .iter()
            .map(|uv| Point3::new(f64::from(uv[0]) * n, f64::from(uv[1]) * n, 1.0))
            .collect();
        let tris: Vec<usize> = (0..m.triangles.len()).filter(|&t| skin()[t]).collect();
        let uv_tris: Vec<[u32; 3]> = tris.iter().map(|&t| m.triangles[t]).collect();
        let view = View {
            rotation: nalgebra::Matrix3::identity(),
            translation: Vector3::zeros(),
            focal_px: 1.0,
            principal: [0.0, 0.0],
            width: SIZE,
            height: SIZE,
        };
        let r = rasterize(&points, &uv_tris, &view, false).unwrap();
        r.triangle
            .iter()
            .zip(&r.barycentric)
            .map(|(&t, b)| {
                (t != Raster::EMPTY).then(|| {
                    let corners = m.triangles[tris[t as usize]];
                    let mut p = Vector3::zeros();
                    for k in 0..3 {
                        p += m.vertex(corners[k]).coords * f64::from(b[k]);
                    }
                    Point3::from(p)
                })
            })
            .collect()
    })
}

fn artifact_dir() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../target/texture-artifacts");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Linear light → 8-bit sRGB (IEC 61966-2-1 piecewise transfer function).
fn srgb8(c: f32) -> u8 {
    let c = f64::from(c).clamp(0.0, 1.0);
    let e = if c <= 0.0031308 {
        12.92 * c
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    };
    (e * 255.0).round() as u8
}

fn save_png(name: &str, img: &LinearRgb) {
    let bytes: Vec<u8> = img.pixels.iter().flat_map(|p| p.map(srgb8)).collect();
    let path = artifact_dir().join(name);
    image::save_buffer(
        &path,
        &bytes,
        img.width,
        img.height,
        image::ExtendedColorType::Rgb8,
    )
    .unwrap();
}

/// The dominant view per texel as colours (black: not seen).
fn provenance_image(fused: &Fused) -> LinearRgb {
    const COLOURS: [[f32; 3]; 6] = [
        [0.8, 0.8, 0.8],
        [0.8, 0.1, 0.1],
        [0.1, 0.6, 0.1],
        [0.9, 0.6, 0.05],
        [0.1, 0.2, 0.9],
        [0.7, 0.1, 0.7],
    ];
    LinearRgb {
        width: SIZE,
        height: SIZE,
        pixels: fused
            .provenance
            .dominant
            .iter()
            .map(|d| d.map_or([0.0; 3], |k| COLOURS[usize::from(k) % COLOURS.len()]))
            .collect(),
    }
}

/// PSNR of a novel view (yaw 20°, pitch 15°) rendered with `skin` against the known
/// texture, over the skin pixels.
fn novel_view_psnr(skin_texture: &Skin, label: &str) -> f64 {
    let cam = camera(20.0, 15.0);
    let (truth, raster) = render(&cam, WIDTH, HEIGHT, &Skin::Template(known()));
    let (ours, _) = render(&cam, WIDTH, HEIGHT, skin_texture);
    save_png(&format!("novel_{label}.png"), &ours);
    save_png("novel_truth.png", &truth);
    psnr(&ours.pixels, &truth.pixels, |i| {
        raster.triangle[i] != Raster::EMPTY && skin()[raster.triangle[i] as usize]
    })
}

#[test]
fn five_views_fuse_back_into_the_known_texture() {
    let fused = baseline();
    let p = &fused.provenance;
    assert_eq!((fused.texture.width, fused.texture.height), (SIZE, SIZE));
    let seen = |i: usize| p.dominant[i].is_some();
    let texel_psnr = psnr(&fused.texture.pixels, &known().pixels, seen);
    println!(
        "islands {:.1}% of the texture, seen {:.1}%, filled {:.1}%",
        100.0 * p.island_share,
        100.0 * p.seen_share,
        100.0 * p.filled_share
    );
    for v in &p.views {
        println!(
            "  {:9} valid {:6} dominant {:6} share {:.3} gain {:?} footprint {:.2} px",
            v.name, v.valid_texels, v.dominant_texels, v.share, v.gain, v.texel_footprint_px
        );
    }
    println!("texel PSNR over seen texels: {texel_psnr:.2} dB");
    let novel = novel_view_psnr(&Skin::Template(&fused.texture), "fused");
    println!("novel view (yaw 20°, pitch 15°) PSNR: {novel:.2} dB");
    save_png("known.png", known());
    save_png("fused.png", &fused.texture);
    save_png("provenance.png", &provenance_image(fused));
    for (i, photo) in photos().iter().enumerate() {
        save_png(
            &format!("photo_{i}_{}.png", photo.name),
            &photo.image.to_linear(),
        );
    }

    assert!(fused.warnings.is_empty(), "{:?}", fused.warnings);
    assert!(p.seen_share > 0.8, "{}", p.seen_share);
    assert!((p.seen_share + p.filled_share - 1.0).abs() < 1e-12);
    let shares: f64 = p.views.iter().map(|v| v.share).sum();
    assert!((shares - 1.0).abs() < 1e-6, "{shares}");
    for v in &p.views {
        assert!(v.dominant_texels > 1000, "{v:?}");
        for g in v.gain {
            assert!((g - 1.0).abs() < 0.02, "{v:?}");
        }
    }
    assert!(texel_psnr >= 30.0, "texel PSNR {texel_psnr:.2} dB");
    assert!(novel >= 28.0, "novel-view PSNR {novel:.2} dB");
}

#[test]
fn gain_compensation_removes_exposure_differences() {
    let exposure: [[f32; 3]; 5] = [[1.0; 3], [1.4; 3], [1.0; 3], [1.0; 3], [0.9, 0.95, 1.2]];
    let exposed: Vec<Photo> = photos()
        .iter()
        .zip(exposure)
        .map(|(p, e)| {
            let mut image = p.image.to_linear();
            for c in &mut image.pixels {
                *c = std::array::from_fn(|k| c[k] * e[k]);
            }
            Photo {
                name: p.name,
                camera: p.camera,
                image: as_photo(&image),
            }
        })
        .collect();
    let views = view_images(&exposed);
    let on = fuse_timed(&views, &exact_geometry(SIZE), "exposures, gains on");
    let off = fuse_timed(
        &views,
        &TextureConfig {
            gain_compensation: false,
            ..exact_geometry(SIZE)
        },
        "exposures, gains off",
    );
    let base = baseline();
    let seen = |i: usize| base.provenance.dominant[i].is_some();
    let k = &known().pixels;
    let (p_base, p_on, p_off) = (
        psnr(&base.texture.pixels, k, seen),
        psnr(&on.texture.pixels, k, seen),
        psnr(&off.texture.pixels, k, seen),
    );
    let (s_base, s_on, s_off) = (
        seam_metric(base, known()),
        seam_metric(&on, known()),
        seam_metric(&off, known()),
    );
    println!("PSNR equal {p_base:.2} dB, gains on {p_on:.2} dB, gains off {p_off:.2} dB");
    println!(
        "seam metric (across / within dominant regions): equal {:.5}/{:.5}, on {:.5}/{:.5}, \
         off {:.5}/{:.5}",
        s_base.0, s_base.1, s_on.0, s_on.1, s_off.0, s_off.1
    );
    for v in &on.provenance.views {
        println!("  gain {:9} {:?}", v.name, v.gain);
    }
    save_png("exposures_gains_on.png", &on.texture);
    save_png("exposures_gains_off.png", &off.texture);

    for (v, e) in on.provenance.views.iter().zip(&exposure) {
        for (g, e) in v.gain.iter().zip(e) {
            assert!((g * e - 1.0).abs() < 0.02, "{v:?}");
        }
    }
    assert!(p_on >= p_base - 1.0, "{p_on:.2} vs {p_base:.2}");
    assert!(p_off < p_on - 6.0, "{p_off:.2} vs {p_on:.2}");
    // With gains the seams are no worse than with equal exposures; without, the error
    // jumps across the boundaries between the views' regions.
    assert!(s_on.0 < 1.25 * s_base.0 + 1e-4, "{s_on:?} vs {s_base:?}");
    assert!(s_off.0 > 1.5 * s_on.0, "{s_off:?} vs {s_on:?}");
}

#[test]
fn profile_views_give_no_colour_to_the_far_cheek() {
    let d = &baseline().provenance.dominant;
    let points = texel_points();
    let (mut far_left, mut far_right) = (0usize, 0usize);
    for (i, p) in points.iter().enumerate() {
        let Some(p) = p else { continue };
        if p.x < -0.03 {
            far_left += 1;
            assert_ne!(d[i], Some(LEFT_90 as u8), "texel {i} at {p:?}");
        }
        if p.x > 0.03 {
            far_right += 1;
            assert_ne!(d[i], Some(RIGHT_90 as u8), "texel {i} at {p:?}");
        }
    }
    println!("far-side texels checked: {far_left} (left profile), {far_right} (right profile)");
    assert!(far_left > 10_000 && far_right > 10_000);
}

/// A fitted surface is never exactly the photographed one. Fusing the photos onto the
/// template grown by 2% about its centre (its outline up to about 3 mm outside the
/// photographed one): without margins the texels along the outline take the background's
/// colour; with the default margins they are filled from their neighbours instead.
#[test]
fn margins_keep_the_background_off_a_misregistered_surface() {
    let t = template();
    let views = view_images(photos());
    let (lo, hi) = t.mesh.positions.iter().fold(
        (
            Vector3::repeat(f64::INFINITY),
            Vector3::repeat(f64::NEG_INFINITY),
        ),
        |(lo, hi), p| (lo.inf(&p.coords), hi.sup(&p.coords)),
    );
    let centre = Point3::from((lo + hi) / 2.0);
    let grown: Vec<Point3<f64>> = t
        .mesh
        .positions
        .iter()
        .map(|p| centre + (p - centre) * 1.02)
        .collect();
    let island = |i: usize| texel_points()[i].is_some();
    // Every known colour has a channel above 0.4; the background is below 0.03.
    let dark = |fused: &Fused| {
        (0..fused.texture.pixels.len())
            .filter(|&i| island(i) && fused.texture.pixels[i].iter().all(|&c| c < 0.3))
            .count()
    };
    let fuse_grown = |config: &TextureConfig, label: &str| {
        let start = Instant::now();
        let fused = fuse(&grown, &t.mesh, skin_triangles(t), &views, config).unwrap();
        println!("fuse [{label}]: {:.2?}", start.elapsed());
        fused
    };
    let off = fuse_grown(&exact_geometry(SIZE), "grown, margins off");
    let on = fuse_grown(&TextureConfig::with_size(SIZE), "grown, default margins");
    let (dark_off, dark_on) = (dark(&off), dark(&on));
    let psnr_off = psnr(&off.texture.pixels, &known().pixels, island);
    let psnr_on = psnr(&on.texture.pixels, &known().pixels, island);
    println!(
        "grown 2%: dark island texels {dark_off} without margins, {dark_on} with; island \
         PSNR {psnr_off:.2} dB without, {psnr_on:.2} dB with; seen {:.1}% without, {:.1}% with",
        100.0 * off.provenance.seen_share,
        100.0 * on.provenance.seen_share
    );
    save_png("grown_margins_off.png", &off.texture);
    save_png("grown_margins_on.png", &on.texture);
    assert!(dark_off > 500, "{dark_off}");
    assert!(dark_on * 20 < dark_off, "{dark_on} vs {dark_off}");
    assert!(psnr_on > psnr_off + 1.0, "{psnr_on} vs {psnr_off}");
}

#[test]
fn holes_are_filled_and_islands_dilated() {
    // Two views leave the back and the right of the head unseen.
    let views: Vec<ViewImage> = view_images(photos())
        .into_iter()
        .enumerate()
        .filter(|(k, _)| *k == 0 || *k == LEFT_45)
        .map(|(_, v)| v)
        .collect();
    let fused = fuse_timed(&views, &exact_geometry(SIZE), "two views");
    save_png("two_views.png", &fused.texture);
    let p = &fused.provenance;
    println!(
        "two views: seen {:.1}%, filled {:.1}%",
        100.0 * p.seen_share,
        100.0 * p.filled_share
    );
    assert!(p.filled_share > 0.2, "{}", p.filled_share);

    let n = SIZE as usize;
    let tex = &fused.texture.pixels;
    let points = texel_points();
    assert!(
        tex.iter()
            .all(|c| c.iter().all(|v| v.is_finite() && *v >= 0.0))
    );
    let (mut holes, mut ring) = (0usize, 0usize);
    for i in 0..n * n {
        let (x, y) = (i % n, i / n);
        if points[i].is_some() {
            if p.dominant[i].is_none() {
                holes += 1;
            }
            // No island texel is left black (the known texture is ≥ 0.22 everywhere).
            assert!(
                tex[i].iter().all(|&c| c > 0.05),
                "texel ({x}, {y}) {:?}",
                tex[i]
            );
            continue;
        }
        // A gutter texel next to an island repeats one of its island neighbours.
        let mut neighbours = Vec::new();
        for dy in -1i64..=1 {
            for dx in -1i64..=1 {
                let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                if (0..n as i64).contains(&nx) && (0..n as i64).contains(&ny) {
                    let j = ny as usize * n + nx as usize;
                    if points[j].is_some() {
                        neighbours.push(tex[j]);
                    }
                }
            }
        }
        if !neighbours.is_empty() {
            ring += 1;
            assert!(
                neighbours.contains(&tex[i]),
                "gutter texel ({x}, {y}) {:?} matches none of {neighbours:?}",
                tex[i]
            );
        }
    }
    println!("holes filled: {holes} texels; first gutter ring: {ring} texels");
    assert!(holes > 10_000 && ring > 1000);
}

#[test]
fn cylindrical_atlas_round_trip() {
    let views = view_images(photos());
    let config = TextureConfig {
        uv: UvMode::Cylindrical,
        ..exact_geometry(SIZE)
    };
    let fused = fuse_timed(&views, &config, "cylindrical");
    let atlas = &fused.atlas;
    assert!(atlas.wrap_u);
    let m = &template().mesh;
    let mut of_triangle = vec![u32::MAX; m.triangles.len()];
    for (a, &t) in atlas.source_triangle.iter().enumerate() {
        of_triangle[t as usize] = a as u32;
    }
    // Atlas triangles span less than half a turn, but for the few around the axis at
    // the crown (which no cylindrical map can lay out).
    let wide = atlas
        .triangles
        .iter()
        .filter(|tri| {
            let us = tri.map(|v| atlas.uvs[v as usize][0]);
            let span = us.iter().cloned().fold(f32::MIN, f32::max)
                - us.iter().cloned().fold(f32::MAX, f32::min);
            span > 0.5
        })
        .count();
    println!(
        "cylindrical: {wide} of {} triangles surround the axis",
        atlas.triangles.len()
    );
    assert!(wide < 20, "{wide}");
    save_png("cylindrical.png", &fused.texture);
    let novel = novel_view_psnr(
        &Skin::Atlas(&fused.texture, atlas, &of_triangle),
        "cylindrical",
    );
    println!(
        "cylindrical: seen {:.1}%, novel view PSNR {novel:.2} dB",
        100.0 * fused.provenance.seen_share
    );
    assert!(novel >= 30.0, "{novel:.2}");
}

#[test]
fn bad_input_is_an_error_and_a_useless_view_a_warning() {
    let t = template();
    let m = &t.mesh;
    let photos = photos();
    let views = view_images(&photos[..1]);
    let run = |positions: &[Point3<f64>], views: &[ViewImage], config: &TextureConfig| {
        fuse(positions, m, skin_triangles(t), views, config)
    };
    for size in [0, 256, 500, 1000, 8192] {
        assert_eq!(
            run(&m.positions, &views, &TextureConfig::with_size(size)).unwrap_err(),
            TextureError::BadSize { size },
        );
    }
    let config = TextureConfig::with_size(SIZE);
    assert_eq!(
        run(&m.positions, &[], &config).unwrap_err(),
        TextureError::NoViews
    );
    let mut nan = m.positions.clone();
    nan[1234].y = f64::NAN;
    assert_eq!(
        run(&nan, &views, &config).unwrap_err(),
        TextureError::NonFinitePosition { index: 1234 }
    );
    assert!(matches!(
        run(&m.positions[1..], &views, &config),
        Err(TextureError::PositionCount { .. })
    ));
    let bad_config = TextureConfig {
        beta: f32::NAN,
        ..config
    };
    assert!(matches!(
        run(&m.positions, &views, &bad_config),
        Err(TextureError::BadConfig(_))
    ));
    for bad_margin in [
        TextureConfig {
            outline_margin: f64::NAN,
            ..config
        },
        TextureConfig {
            parts_margin: 0.5,
            ..config
        },
    ] {
        assert!(matches!(
            run(&m.positions, &views, &bad_margin),
            Err(TextureError::BadConfig(_))
        ));
    }
    let too_many_bands = TextureConfig {
        bands: Some(10),
        ..config
    };
    assert!(matches!(
        run(&m.positions, &views, &too_many_bands),
        Err(TextureError::BadConfig(_))
    ));
    // An image that does not match its camera.
    let small = as_photo(&LinearRgb::filled(400, 300, [0.5; 3]));
    let mismatched = [ViewImage {
        image: &small,
        ..views[0]
    }];
    assert!(matches!(
        run(&m.positions, &mismatched, &config),
        Err(TextureError::BadView { view: 0, .. })
    ));
    // Nothing selected, and no mesh UVs.
    assert_eq!(
        fuse(&m.positions, m, |_| false, &views, &config).unwrap_err(),
        TextureError::NothingToTexture
    );
    let mut no_uvs = m.clone();
    no_uvs.uvs = None;
    assert_eq!(
        fuse(&m.positions, &no_uvs, skin_triangles(t), &views, &config).unwrap_err(),
        TextureError::NoUvs
    );

    // A view of the first photo through a camera at `eye` looking at `target`.
    let looking = |name: &'static str, eye: Point3<f64>, target: Point3<f64>| ViewImage {
        name,
        camera: Camera::look_at(
            eye,
            target,
            Vector3::y(),
            FOCAL,
            [f64::from(WIDTH) / 2.0, f64::from(HEIGHT) / 2.0],
        ),
        image: &photos[0].image,
    };
    // A camera looking away from the head: nothing seen on its own, a warning beside a
    // good view.
    let away_view = looking(
        "away",
        Point3::new(0.0, 0.0, DISTANCE),
        Point3::new(0.0, 0.0, 2.0 * DISTANCE),
    );
    assert_eq!(
        run(&m.positions, &[away_view], &config).unwrap_err(),
        TextureError::NothingSeen
    );
    let fused = run(&m.positions, &[views[0], away_view], &config).unwrap();
    assert!(
        fused.warnings.contains(&TextureWarning::NoContribution {
            view: 1,
            name: "away".to_string()
        }),
        "{:?}",
        fused.warnings
    );
    assert_eq!(fused.provenance.views[1].valid_texels, 0);
    assert_eq!(fused.provenance.views[1].share, 0.0);

    // A camera with the head in front of it but outside its photo (45° off its axis,
    // from ten times as far): its z-buffer draws nothing, and the margins have nothing
    // to cover.
    let aside_view = looking(
        "aside",
        Point3::new(0.0, 0.0, 10.0 * DISTANCE),
        Point3::new(10.0 * DISTANCE, 0.0, 0.0),
    );
    let fused = run(&m.positions, &[views[0], aside_view], &config).unwrap();
    assert_eq!(fused.provenance.views[1].valid_texels, 0);

    // Tiny photos (200×150) upsample the texture; a view 4× brighter than the other is
    // corrected beyond the plausible range (the median of two gains is their mean: 1.6
    // and 0.4). Both are reported. The front is the one dimmed to a quarter, so that
    // no pixel of the brighter view clips at white.
    let tiny: Vec<Photo> = [0.0, 45.0]
        .iter()
        .zip([0.25f32, 1.0])
        .map(|(&yaw, exposure)| {
            let camera = Camera::orbit(yaw, 0.0, DISTANCE, FOCAL / 8.0, [100.0, 75.0]);
            let (mut image, _) = render(&camera, 200, 150, &Skin::Template(known()));
            for p in &mut image.pixels {
                *p = p.map(|c| c * exposure);
            }
            Photo {
                name: if yaw == 0.0 {
                    "tiny_front"
                } else {
                    "tiny_left_45"
                },
                camera,
                image: as_photo(&image),
            }
        })
        .collect();
    let fused = run(&m.positions, &view_images(&tiny), &config).unwrap();
    for w in &fused.warnings {
        println!("tiny photos: {w}");
    }
    let undersampled = |k: usize| {
        fused.warnings.iter().any(|w| {
            matches!(w, TextureWarning::Undersampled { view, footprint_px, .. }
                if *view == k && *footprint_px < 0.5)
        })
    };
    assert!(undersampled(0) && undersampled(1), "{:?}", fused.warnings);
    assert!(
        fused
            .warnings
            .iter()
            .any(|w| matches!(w, TextureWarning::ExtremeGain { view: 1, .. })),
        "{:?}",
        fused.warnings
    );
}

/// Resident and peak resident memory of this process, KiB (Linux only).
fn memory_kib() -> Option<(u64, u64)> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let field = |name: &str| -> Option<u64> {
        let line = status.lines().find(|l| l.starts_with(name))?;
        line.split_whitespace().nth(1)?.parse().ok()
    };
    Some((field("VmRSS:")?, field("VmHWM:")?))
}

/// The production size: timing and quality at 2048² (release builds only; the debug
/// profile would take too long).
#[test]
fn fuse_at_2048_in_release() {
    if cfg!(debug_assertions) {
        println!("skipped: run with --release");
        return;
    }
    let views = view_images(photos());
    let before = memory_kib();
    let fused = fuse_timed(&views, &exact_geometry(2048), "2048²");
    if let (Some((rss, _)), Some((_, peak))) = (before, memory_kib()) {
        println!(
            "process memory: {} MB resident before fuse, peak {} MB (≈ {} MB for fuse, \
             if the peak was reached during it)",
            rss / 1024,
            peak / 1024,
            peak.saturating_sub(rss) / 1024
        );
    }
    let truth = procedural(2048);
    let d = &fused.provenance.dominant;
    let texel_psnr = psnr(&fused.texture.pixels, &truth.pixels, |i| d[i].is_some());
    println!(
        "2048²: seen {:.1}%, texel PSNR {texel_psnr:.2} dB",
        100.0 * fused.provenance.seen_share
    );
    for v in &fused.provenance.views {
        println!("  {:9} footprint {:.2} px", v.name, v.texel_footprint_px);
    }
    // At 2048² the coarse fusion runs at a quarter of the size, so the two finest bands
    // are blended with the full-size weights: the error's step across the boundaries
    // between the views' regions stays within a few times its step inside them (2.6×
    // with a half-size coarse fusion, 3.2× with the quarter-size one).
    let (across, within) = seam_metric(&fused, &truth);
    println!("2048² seam metric (across / within dominant regions): {across:.5}/{within:.5}");
    save_png("fused_2048.png", &fused.texture);
    assert!(texel_psnr >= 28.0);
    assert!(across < 4.0 * within, "{across} vs {within}");
}

/// Whether two fused textures hold the same bits texel for texel (over the shorter).
fn same_texture(a: &Fused, b: &Fused) -> bool {
    a.texture
        .pixels
        .iter()
        .zip(&b.texture.pixels)
        .all(|(p, q)| p.map(f32::to_bits) == q.map(f32::to_bits))
}

/// The fusion is the same bit for bit whatever the number of threads: work is split over
/// rows and views in fixed chunks and reduced in a fixed order.
#[test]
fn fuse_is_identical_on_one_and_two_threads() {
    let views = view_images(photos());
    let t = template();
    let config = TextureConfig::with_size(SIZE);
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                fuse(
                    &t.mesh.positions,
                    &t.mesh,
                    skin_triangles(t),
                    &views,
                    &config,
                )
            })
            .unwrap()
    };
    let one = run(1);
    let two = run(2);
    assert_eq!(one.texture.pixels.len(), two.texture.pixels.len());
    assert!(
        same_texture(&one, &two),
        "the texture depends on the number of threads"
    );
    assert_eq!(one.provenance, two.provenance);
    assert_eq!(one.warnings, two.warnings);
}

/// A prepared atlas gives the texture `fuse` gives, bit for bit, and is refused for
/// another texture size or a mesh with other UVs.
#[test]
fn a_prepared_atlas_fuses_as_fuse_does() {
    let views = view_images(photos());
    let t = template();
    let config = TextureConfig::with_size(SIZE);
    let prepared = PreparedAtlas::template(&t.mesh, skin_triangles(t), SIZE).unwrap();
    assert_eq!(prepared.size(), SIZE);
    let direct = fuse(
        &t.mesh.positions,
        &t.mesh,
        skin_triangles(t),
        &views,
        &config,
    )
    .unwrap();
    let from_prepared =
        fuse_prepared(&t.mesh.positions, &t.mesh, &prepared, &views, &config).unwrap();
    assert!(
        same_texture(&direct, &from_prepared),
        "a prepared atlas changes the texture"
    );
    assert_eq!(direct.provenance, from_prepared.provenance);
    assert_eq!(direct.warnings, from_prepared.warnings);
    assert_eq!(direct.atlas, from_prepared.atlas);

    let other_size = TextureConfig::with_size(2 * SIZE);
    let err =
        fuse_prepared(&t.mesh.positions, &t.mesh, &prepared, &views, &other_size).unwrap_err();
    assert!(matches!(err, TextureError::PreparedMismatch(_)), "{err}");
    let mut moved = t.mesh.clone();
    if let Some(uvs) = moved.uvs.as_mut() {
        uvs[7][0] += 0.01;
    }
    let err = fuse_prepared(&t.mesh.positions, &moved, &prepared, &views, &config).unwrap_err();
    assert!(matches!(err, TextureError::PreparedMismatch(_)), "{err}");
    let err = PreparedAtlas::template(&t.mesh, skin_triangles(t), 1000).unwrap_err();
    assert!(matches!(err, TextureError::BadSize { size: 1000 }), "{err}");
}
