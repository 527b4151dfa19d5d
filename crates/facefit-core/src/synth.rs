//! Generated ground truth for the fit: a synthetic subject.
//!
//! A [`Subject`] is the default template deformed by one ICT identity shape (scaled by a
//! gain), a procedural skin texture on the template's UVs, and five photos rendered from
//! known cameras (one per [`View`]) with the landmarks each photo shows, with and without
//! Gaussian pixel noise. Everything is deterministic for a [`SubjectSpec`]; nothing here
//! does I/O (the shell writes the files).
//!
//! Rendering is unlit: a skin pixel is exactly the bilinear texture lookup at its
//! interpolated UV (times [`EXPOSURE`], which is 1), so a fused texture can be compared
//! with [`Subject::texture`] texel by texel. Eyes, teeth and the mouth interior have flat
//! colours; the background is a dark grey.

use nalgebra::{Point2, Point3};
use rayon::prelude::*;

use crate::camera::Camera;
use crate::landmarks::View;
use crate::photo::LinearRgb;
use crate::raster::{RasterError, rasterize, sample_bilinear};
use crate::template::{PackError, PartKind, Template};

/// Photo colour = texture colour × this constant (no shading).
pub const EXPOSURE: f32 = 1.0;
/// Background colour of the photos (linear light).
pub const BACKGROUND: [f32; 3] = [0.02, 0.02, 0.025];
/// Camera distance from the head's origin, metres.
pub const DISTANCE_M: f64 = 0.6;
/// Focal length in pixels for a 1600-pixel-wide photo; scaled with the width otherwise.
pub const FOCAL_PX_AT_1600: f64 = 1900.0;
/// Largest deviation of a camera's yaw from its view's nominal yaw, degrees.
pub const YAW_JITTER_DEG: f64 = 3.0;
/// Largest camera pitch, degrees.
pub const PITCH_JITTER_DEG: f64 = 3.0;
/// Depth tolerance of the landmark visibility test, metres.
const VISIBILITY_TOLERANCE_M: f64 = 0.002;

/// Flat colours (linear light) of the parts that take no texture.
const EYE_COLOUR: [f32; 3] = [0.78, 0.76, 0.72];
const TEETH_COLOUR: [f32; 3] = [0.80, 0.76, 0.62];
const MOUTH_COLOUR: [f32; 3] = [0.35, 0.08, 0.08];

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct SubjectSpec {
    /// Index into the template's `identities` shape set.
    pub identity: usize,
    /// Multiplier of the identity shape (1: the shape as ICT defines it).
    pub gain: f64,
    /// Landmark scheme (`ibug68` or `facefit48`).
    pub scheme: String,
    /// Standard deviation of the landmark noise, pixels (per axis).
    pub noise_px: f64,
    /// Seed of the texture, camera jitter and landmark noise.
    pub seed: u64,
    /// Photo size in pixels.
    pub width: u32,
    pub height: u32,
    /// Side of the square skin texture, texels.
    pub texture_size: u32,
}

impl Default for SubjectSpec {
    fn default() -> Self {
        SubjectSpec {
            identity: 0,
            gain: 1.0,
            scheme: "ibug68".to_string(),
            noise_px: 1.0,
            seed: 1,
            width: 1600,
            height: 1200,
            texture_size: 1024,
        }
    }
}

/// One rendered view of a subject.
#[derive(Debug, Clone)]
pub struct SubjectView {
    pub view: View,
    pub camera: Camera,
    /// The photo, `spec.width × spec.height`, linear light.
    pub photo: LinearRgb,
    /// Landmarks this photo shows (bound to the view on the template and not occluded),
    /// in scheme order, with Gaussian noise of `spec.noise_px`.
    pub landmarks: Vec<(String, Point2<f64>)>,
    /// The same landmarks without noise: exactly `camera.project` of the 3D landmark.
    pub true_landmarks: Vec<(String, Point2<f64>)>,
}

/// A generated subject: the true head, its texture and five photos.
#[derive(Debug, Clone)]
pub struct Subject {
    pub spec: SubjectSpec,
    /// The true head, one per template position (template frame, metres).
    pub positions: Vec<Point3<f64>>,
    /// Every landmark of the scheme on the true head, in scheme order.
    pub landmarks_3d: Vec<(String, Point3<f64>)>,
    /// The skin texture on the template UVs (linear light, `texture_size²`).
    pub texture: LinearRgb,
    /// One per [`View::ALL`], in that order.
    pub views: Vec<SubjectView>,
}

/// Why a subject could not be generated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SynthError {
    #[error("default template: {0}")]
    Template(#[from] PackError),
    #[error("the template has no identity shape set")]
    NoIdentities,
    #[error("identity {index} out of range: the template has {count} identity shapes")]
    UnknownIdentity { index: usize, count: usize },
    #[error("unknown landmark scheme {0:?}")]
    UnknownScheme(String),
    #[error("the template mesh has no UVs")]
    NoUvs,
    #[error("invalid spec: {0}")]
    InvalidSpec(&'static str),
    #[error("rendering: {0}")]
    Raster(#[from] RasterError),
}

/// Generates the subject `spec` describes on the default template.
pub fn generate(spec: &SubjectSpec) -> Result<Subject, SynthError> {
    if !spec.gain.is_finite() {
        return Err(SynthError::InvalidSpec("gain must be finite"));
    }
    if !(spec.noise_px.is_finite() && spec.noise_px >= 0.0) {
        return Err(SynthError::InvalidSpec(
            "noise_px must be finite and non-negative",
        ));
    }
    if spec.texture_size == 0 || spec.texture_size > 8192 {
        return Err(SynthError::InvalidSpec("texture_size must be in 1..=8192"));
    }
    let (t, _) = crate::deform::default_prepared()?;
    let binding = t
        .scheme(&spec.scheme)
        .ok_or_else(|| SynthError::UnknownScheme(spec.scheme.clone()))?;
    let uvs = t.mesh.uvs.as_ref().ok_or(SynthError::NoUvs)?;

    let shapes = crate::template::default_shapes(t)?;
    let identities = shapes.set("identities").ok_or(SynthError::NoIdentities)?;
    if spec.identity >= identities.len() {
        return Err(SynthError::UnknownIdentity {
            index: spec.identity,
            count: identities.len(),
        });
    }
    let delta = identities.decode(spec.identity);
    let positions: Vec<Point3<f64>> = t
        .mesh
        .positions
        .iter()
        .zip(&delta)
        .map(|(p, d)| p + d.cast::<f64>() * spec.gain)
        .collect();
    let landmarks_3d: Vec<(String, Point3<f64>)> = binding
        .scheme
        .landmarks
        .iter()
        .zip(&binding.bindings)
        .map(|(l, b)| (l.name.clone(), t.surface_point_on(b.point, &positions)))
        .collect();

    let texture = skin_texture(spec.texture_size, spec.seed);
    let triangles = t.mesh.position_triangles();
    let colour_of: Vec<Option<[f32; 3]>> = (0..t.mesh.triangles.len())
        .map(|tri| flat_colour(t, tri))
        .collect();

    let mut camera_rng = SplitMix64::new(spec.seed ^ 0xc2b2_ae3d_27d4_eb4f);
    let mut noise_rng = SplitMix64::new(spec.seed ^ 0x1656_67b1_9e37_79f9);
    let scale = f64::from(spec.width) / 1600.0;
    let principal = [f64::from(spec.width) / 2.0, f64::from(spec.height) / 2.0];
    let mut views = Vec::with_capacity(View::ALL.len());
    for view in View::ALL {
        let yaw = view.nominal_yaw_deg() + camera_rng.range(-YAW_JITTER_DEG, YAW_JITTER_DEG);
        let pitch = camera_rng.range(-PITCH_JITTER_DEG, PITCH_JITTER_DEG);
        let camera = Camera::orbit(yaw, pitch, DISTANCE_M, FOCAL_PX_AT_1600 * scale, principal);
        let rv = camera.raster_view(spec.width, spec.height);
        let raster = rasterize(&positions, &triangles, &rv, false)?;
        let pixels = raster.shade(BACKGROUND, |tri, b| {
            let tri = tri as usize;
            if let Some(c) = colour_of[tri] {
                return c;
            }
            let corners = t.mesh.triangles[tri];
            let uv = [0, 1].map(|c| {
                (0..3)
                    .map(|k| b[k] * uvs[corners[k] as usize][c])
                    .sum::<f32>()
            });
            sample_bilinear(&texture.pixels, texture.width, texture.height, uv)
                .map(|v| v * EXPOSURE)
        });
        let photo = LinearRgb {
            width: spec.width,
            height: spec.height,
            pixels,
        };
        let mut landmarks = Vec::new();
        let mut true_landmarks = Vec::new();
        for ((name, p), b) in landmarks_3d.iter().zip(&binding.bindings) {
            if !b.views.contains(view) || !raster.is_visible(&rv, p, VISIBILITY_TOLERANCE_M) {
                continue;
            }
            let Some(q) = camera.project(p) else {
                continue;
            };
            let noisy = Point2::new(
                q.x + spec.noise_px * noise_rng.gauss(),
                q.y + spec.noise_px * noise_rng.gauss(),
            );
            let inside = |r: &Point2<f64>| {
                r.x >= 0.0
                    && r.y >= 0.0
                    && r.x < f64::from(spec.width)
                    && r.y < f64::from(spec.height)
            };
            if !(inside(&q) && inside(&noisy)) {
                continue;
            }
            true_landmarks.push((name.clone(), q));
            landmarks.push((name.clone(), noisy));
        }
        views.push(SubjectView {
            view,
            camera,
            photo,
            landmarks,
            true_landmarks,
        });
    }
    Ok(Subject {
        spec: spec.clone(),
        positions,
        landmarks_3d,
        texture,
        views,
    })
}

/// The flat colour of a non-skin triangle; `None` for skin (textured).
fn flat_colour(t: &Template, tri: usize) -> Option<[f32; 3]> {
    match t
        .mesh
        .part_of_triangle(tri)
        .and_then(|p| t.part_kinds.get(p))
    {
        Some(PartKind::Skin) => None,
        Some(PartKind::Eye) => Some(EYE_COLOUR),
        Some(PartKind::Teeth) => Some(TEETH_COLOUR),
        Some(PartKind::MouthInterior) | None => Some(MOUTH_COLOUR),
    }
}

/// The procedural skin texture, `size²` texels in linear light, deterministic from
/// `seed`: a skin tone modulated by fractal value noise (six octaves, from blotches a
/// quarter of the atlas wide down to pores of a few texels at 1024²), a slowly varying
/// redness, and freckle-like spots of a few texels.
pub fn skin_texture(size: u32, seed: u64) -> LinearRgb {
    let n = f64::from(size);
    let mut pixels = vec![[0.0f32; 3]; size as usize * size as usize];
    pixels
        .par_chunks_mut(size as usize)
        .enumerate()
        .for_each(|(y, row)| {
            for (x, texel) in row.iter_mut().enumerate() {
                let (u, v) = ((x as f64 + 0.5) / n, (y as f64 + 0.5) / n);
                *texel = skin_colour(u, v, seed);
            }
        });
    LinearRgb {
        width: size,
        height: size,
        pixels,
    }
}

/// The skin colour at UV `(u, v)` (linear light).
fn skin_colour(u: f64, v: f64, seed: u64) -> [f32; 3] {
    // Base tone: sRGB about (205, 150, 120).
    let base = [0.61, 0.30, 0.19];
    // Fractal brightness, zero mean, roughly ±0.5.
    let mut detail = 0.0;
    let mut amplitude = 0.5;
    let mut frequency = 4.0;
    for octave in 0..6u64 {
        detail += amplitude * (value_noise(u * frequency, v * frequency, seed, octave) - 0.5);
        amplitude *= 0.6;
        frequency *= 2.2;
    }
    let brightness = 1.0 + 0.45 * detail;
    // Redness varies slowly (cheeks, nose): a shift from green/blue toward red.
    let redness = value_noise(u * 3.0, v * 3.0, seed, 100) - 0.5;
    let tint = [
        1.0 + 0.12 * redness,
        1.0 - 0.10 * redness,
        1.0 - 0.08 * redness,
    ];
    let spot = freckle(u, v, seed);
    let freckle_tint = [0.62, 0.52, 0.45];
    std::array::from_fn(|c| {
        let f = 1.0 - spot * (1.0 - freckle_tint[c]);
        (base[c] * brightness * tint[c] * f) as f32
    })
}

/// Value noise in [0, 1]: hashed lattice values, smoothstep-interpolated.
fn value_noise(x: f64, y: f64, seed: u64, octave: u64) -> f64 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i64, fy as i64);
    let (tx, ty) = (smoothstep(x - fx), smoothstep(y - fy));
    let h = |dx: i64, dy: i64| lattice(seed, octave, ix + dx, iy + dy);
    let top = h(0, 0) * (1.0 - tx) + h(1, 0) * tx;
    let bottom = h(0, 1) * (1.0 - tx) + h(1, 1) * tx;
    top * (1.0 - ty) + bottom * ty
}

fn smoothstep(t: f64) -> f64 {
    t * t * (3.0 - 2.0 * t)
}

/// A uniform value in [0, 1) for a lattice point.
fn lattice(seed: u64, octave: u64, ix: i64, iy: i64) -> f64 {
    let mut h = seed ^ octave.wrapping_mul(0x9e37_79b9_7f4a_7c15);
    h = mix(h ^ (ix as u64).wrapping_mul(0xbf58_476d_1ce4_e5b9));
    h = mix(h ^ (iy as u64).wrapping_mul(0x94d0_49bb_1331_11eb));
    unit(h)
}

/// Freckle darkening in [0, 1] at UV `(u, v)`: a grid of 96 × 96 cells, a third of
/// them holding one round spot (radius 0.12–0.35 of a cell) with a soft edge.
fn freckle(u: f64, v: f64, seed: u64) -> f64 {
    const CELLS: f64 = 96.0;
    let (x, y) = (u * CELLS, v * CELLS);
    let (cx, cy) = (x.floor() as i64, y.floor() as i64);
    let mut darkest: f64 = 0.0;
    // Spots near a cell edge reach into the neighbours.
    for dy in -1..=1 {
        for dx in -1..=1 {
            let (gx, gy) = (cx + dx, cy + dy);
            if lattice(seed, 200, gx, gy) > 0.33 {
                continue;
            }
            let sx = gx as f64 + 0.2 + 0.6 * lattice(seed, 201, gx, gy);
            let sy = gy as f64 + 0.2 + 0.6 * lattice(seed, 202, gx, gy);
            let radius = 0.12 + 0.23 * lattice(seed, 203, gx, gy);
            let strength = 0.4 + 0.6 * lattice(seed, 204, gx, gy);
            let d = ((x - sx).powi(2) + (y - sy).powi(2)).sqrt() / radius;
            let s = strength * (1.0 - smoothstep(((d - 0.6) / 0.4).clamp(0.0, 1.0)));
            darkest = darkest.max(s);
        }
    }
    darkest
}

/// The splitmix64 finaliser.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The top 53 bits of `h` as a uniform value in [0, 1).
fn unit(h: u64) -> f64 {
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// A small deterministic generator: splitmix64, with Box–Muller Gaussians.
#[derive(Debug, Clone)]
struct SplitMix64(u64);

impl SplitMix64 {
    fn new(seed: u64) -> Self {
        SplitMix64(seed)
    }

    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        mix(self.0)
    }

    fn uniform(&mut self) -> f64 {
        unit(self.next_u64())
    }

    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// A standard normal value (one of the Box–Muller pair; the other is dropped so
    /// every call consumes exactly two uniforms).
    fn gauss(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // (0, 1]: ln is finite
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}
