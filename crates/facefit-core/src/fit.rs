//! The whole fit: five photos with landmarks become a personalised, textured, expressive
//! head. One library call for the command line and the service; the stages are the
//! modules of this crate, joined here:
//!
//! 1. **Cameras** ([`multiview`]): each photo's camera and the 3D landmarks, in the
//!    template's frame at the template's scale, with the built-in identity model as the
//!    shape prior.
//! 2. **Deformation** ([`deform`]): the template deformed so that its landmarks land on
//!    the reconstructed ones. The cameras live in the same frame, so they see the
//!    deformed head where the photos show the person.
//! 3. **Texture** ([`texture`]): the photos fused over the skin atlas of the deformed
//!    head through the solved cameras.
//! 4. **Expressions** ([`expressions`]): the six muscle expressions and the transferred
//!    blendshapes as morph targets. They need the deformed head but not the texture,
//!    so stages 3 and 4 run side by side.
//!
//! The GLB (stage 5) is written by [`Fit::glb`] once the caller has encoded the texture
//! in the format it wants. Nothing here reads files or blocks on anything but the CPU.

use std::sync::{Arc, Mutex, PoisonError};
use std::time::Instant;

use nalgebra::{Point2, Vector3};

use crate::camera::Camera;
use crate::deform::{self, DeformConfig, DeformError, Deformation, Method};
use crate::expressions::{self, ExpressionError, ExpressionOptions};
use crate::gltf::{
    ExportError, GlbOptions, LandmarkSet, TextureImage, write_glb, write_glb_encoding,
};
use crate::landmarks::View;
use crate::multiview::{
    self, Reconstruction, ShapeModel, SolveConfig, SolveError, ViewObservations,
};
use crate::photo::{BitDepth, LinearRgb, SrgbImage};
use crate::template::{self, PackError, Template};
use crate::texture::{self, Fused, PreparedAtlas, TextureConfig, TextureError, UvMode, ViewImage};

/// One photo of the subject with its landmarks.
#[derive(Debug, Clone, Copy)]
pub struct FitView<'a> {
    pub view: View,
    /// The photo, upright.
    pub photo: &'a SrgbImage,
    /// Landmark name → pixel, only those the photo shows.
    pub landmarks: &'a [(String, Point2<f64>)],
    /// Focal length in pixels when known (EXIF or the client).
    pub focal_px: Option<f64>,
    /// The camera's yaw when the client knows it better than the view's name, degrees.
    pub yaw_hint_deg: Option<f64>,
}

/// How to fit.
#[derive(Debug, Clone, PartialEq)]
pub struct FitOptions {
    pub method: Method,
    pub texture: TextureConfig,
    pub expressions: ExpressionOptions,
    /// Add the animation clip that cycles the six expressions (when they are made).
    pub animation: bool,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            method: Method::Regionwise,
            texture: TextureConfig::default(),
            expressions: ExpressionOptions::default(),
            animation: true,
        }
    }
}

/// The stages of a fit, in order, for progress and timings.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Cameras,
    Deformation,
    Texture,
    Expressions,
}

impl Stage {
    pub const ALL: [Stage; 4] = [
        Stage::Cameras,
        Stage::Deformation,
        Stage::Texture,
        Stage::Expressions,
    ];

    /// The stage's name in progress events and reports (a contract).
    pub fn name(self) -> &'static str {
        match self {
            Stage::Cameras => "cameras",
            Stage::Deformation => "deformation",
            Stage::Texture => "texture",
            Stage::Expressions => "expressions",
        }
    }
}

/// Why a fit failed. `Input` errors are the client's (bad landmarks, unusable views);
/// the others are facefit's.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error("the template has no landmark scheme {0:?}")]
    UnknownScheme(String),
    #[error("cameras: {0}")]
    Cameras(#[from] SolveError),
    #[error("deformation: {0}")]
    Deformation(#[from] DeformError),
    #[error("texture: {0}")]
    Texture(#[from] TextureError),
    #[error("expressions: {0}")]
    Expressions(#[from] ExpressionError),
    #[error("the built-in template: {0}")]
    Template(#[from] PackError),
}

impl FitError {
    /// Whether the client's input is at fault (as opposed to facefit).
    pub fn is_input_error(&self) -> bool {
        matches!(
            self,
            FitError::UnknownScheme(_) | FitError::Cameras(_) | FitError::Deformation(_)
        ) || matches!(
            self,
            FitError::Texture(
                TextureError::BadSize { .. }
                    | TextureError::BadConfig(_)
                    | TextureError::NoViews
                    | TextureError::TooManyViews { .. }
                    | TextureError::BadView { .. }
                    | TextureError::NothingSeen
            )
        )
    }
}

/// The built-in template's skin atlas prepared at `size` (`template` is the built-in
/// one, from [`deform::default_prepared`]). The last size asked for is kept, so a process
/// that fits at one texture size rasterises the template's UVs once, not per fit.
fn default_atlas(template: &Template, size: u32) -> Result<Arc<PreparedAtlas>, TextureError> {
    static LAST: Mutex<Option<Arc<PreparedAtlas>>> = Mutex::new(None);
    let mut last = LAST.lock().unwrap_or_else(PoisonError::into_inner);
    if let Some(prepared) = last.as_ref().filter(|p| p.size() == size) {
        return Ok(Arc::clone(prepared));
    }
    let prepared = Arc::new(PreparedAtlas::template(
        &template.mesh,
        texture::skin_triangles(template),
        size,
    )?);
    *last = Some(Arc::clone(&prepared));
    Ok(prepared)
}

/// A finished fit.
#[derive(Debug)]
pub struct Fit {
    /// The landmark scheme of the input.
    pub scheme: String,
    pub reconstruction: Reconstruction,
    pub deformation: Deformation,
    /// The fitted head: the template's mesh at the fitted positions with its normals
    /// recomputed and its morph targets.
    pub head: Template,
    pub texture: Fused,
    /// Seconds per stage, in [`Stage::ALL`] order.
    pub timings: Vec<(Stage, f64)>,
}

/// Fits the built-in template to `views`. `progress` hears each stage as it ends
/// (fraction 1), in [`Stage::ALL`] order; it may be used to report or to cancel by
/// returning `false`, which ends the fit with `Ok(None)` at the next stage boundary.
/// The texture and the expressions run side by side, so both are reported once both
/// are done, and their timings overlap.
pub fn fit(
    scheme: &str,
    views: &[FitView<'_>],
    options: &FitOptions,
    mut progress: impl FnMut(Stage, f64) -> bool,
) -> Result<Option<Fit>, FitError> {
    let (template, weights) = deform::default_prepared()?;
    if template.scheme(scheme).is_none() {
        return Err(FitError::UnknownScheme(scheme.to_string()));
    }
    let mut timings = Vec::with_capacity(Stage::ALL.len());
    // Records a stage's time and reports its end; false: cancelled.
    let mut stage = |s: Stage, timings: &mut Vec<(Stage, f64)>, seconds: f64| {
        timings.push((s, seconds));
        progress(s, 1.0)
    };
    let since = |start: Instant| start.elapsed().as_secs_f64();

    // 1. Cameras and 3D landmarks.
    let start = Instant::now();
    let observations: Vec<ViewObservations> = views
        .iter()
        .map(|v| ViewObservations {
            view: v.view,
            width: v.photo.width(),
            height: v.photo.height(),
            focal_px: v.focal_px,
            yaw_hint_deg: v.yaw_hint_deg,
            landmarks: v.landmarks.to_vec(),
        })
        .collect();
    let model = ShapeModel::default_for(scheme);
    let reconstruction = multiview::solve_with_model(
        template,
        scheme,
        &observations,
        &SolveConfig::default(),
        model,
    )?;
    if !stage(Stage::Cameras, &mut timings, since(start)) {
        return Ok(None);
    }

    // 2. The template deformed onto the reconstructed landmarks (same frame).
    let start = Instant::now();
    let binding = template.scheme(scheme).expect("checked above");
    let displacements: Vec<(&str, Vector3<f64>)> = binding
        .scheme
        .landmarks
        .iter()
        .zip(&binding.bindings)
        .zip(&reconstruction.points)
        .map(|((l, b), p)| (l.name.as_str(), p - template.surface_point(b.point)))
        .collect();
    let config = DeformConfig {
        method: options.method,
        ..DeformConfig::default()
    };
    let deformation = deform::deform(template, weights, scheme, &displacements, &config)?;
    let mut head = template.clone();
    head.mesh.positions = deformation.positions.clone();
    head.mesh.recompute_normals();
    if !stage(Stage::Deformation, &mut timings, since(start)) {
        return Ok(None);
    }

    // 3 and 4. The texture through the solved cameras, and the expressions. Neither
    // needs the other, so they run side by side, each in parallel itself: while one
    // is in a serial step (the fusion's gutter, say), the other can use the idle core.
    let used: Vec<(View, Camera)> = reconstruction
        .views
        .iter()
        .map(|v| (v.view, v.camera))
        .collect();
    let images: Vec<ViewImage> = used
        .iter()
        .filter_map(|&(view, camera)| {
            let photo = views.iter().find(|v| v.view == view)?.photo;
            Some(ViewImage {
                name: view.name(),
                camera,
                image: photo,
            })
        })
        .collect();
    let texture = || -> Result<(Fused, f64), FitError> {
        let start = Instant::now();
        let fused = match options.texture.uv {
            UvMode::Template => texture::fuse_prepared(
                &head.mesh.positions,
                &head.mesh,
                &*default_atlas(template, options.texture.size)?,
                &images,
                &options.texture,
            )?,
            UvMode::Cylindrical => texture::fuse(
                &head.mesh.positions,
                &head.mesh,
                texture::skin_triangles(template),
                &images,
                &options.texture,
            )?,
        };
        Ok((fused, since(start)))
    };
    let expressions = || -> Result<_, FitError> {
        let start = Instant::now();
        let shapes = template::default_shapes(template)?;
        let targets = expressions::morph_targets(
            template,
            weights,
            shapes.set("expressions"),
            &deformation.positions,
            &options.expressions,
        )?;
        Ok((targets, since(start)))
    };
    let (fused, targets) = rayon::join(texture, expressions);
    // The texture's error first, as if the stages had run in order.
    let (fused, texture_s) = fused?;
    let (targets, expressions_s) = targets?;
    if options.texture.uv == UvMode::Cylindrical {
        with_atlas(&mut head.mesh, &fused.atlas);
    }
    head.mesh.morph_targets = targets;
    if !(stage(Stage::Texture, &mut timings, texture_s)
        && stage(Stage::Expressions, &mut timings, expressions_s))
    {
        return Ok(None);
    }

    Ok(Some(Fit {
        scheme: scheme.to_string(),
        reconstruction,
        deformation,
        head,
        texture: fused,
        timings,
    }))
}

impl Fit {
    /// The head as GLB: mesh, `_REGION`, landmarks (the input scheme's, fitted), morph
    /// targets, the clip that cycles the six expressions (if asked for and made), and
    /// `texture` (already encoded) on the skin material.
    pub fn glb(&self, texture: TextureImage<'_>, animation: bool) -> Result<Vec<u8>, ExportError> {
        let skin: Vec<(usize, TextureImage)> =
            self.skin_materials().map(|i| (i, texture)).collect();
        self.with_glb_options(&skin, animation, write_glb)
    }

    /// [`Fit::glb`] with the texture encoded by `encode` (its MIME type and bytes) while
    /// the GLB's vertex data and morph targets are laid out, side by side: the same GLB,
    /// and the encoded texture.
    pub fn glb_encoding(
        &self,
        encode: impl FnOnce() -> (&'static str, Vec<u8>) + Send,
        animation: bool,
    ) -> Result<(Vec<u8>, Vec<u8>), ExportError> {
        let skin: Vec<usize> = self.skin_materials().collect();
        self.with_glb_options(&[], animation, |mesh, options| {
            write_glb_encoding(mesh, options, &skin, encode)
        })
    }

    /// The indices of the materials the texture goes on.
    fn skin_materials(&self) -> impl Iterator<Item = usize> + '_ {
        self.head
            .mesh
            .materials
            .iter()
            .enumerate()
            .filter(|(_, m)| m.name == "skin")
            .map(|(i, _)| i)
    }

    /// `write(mesh, options)` with the head's GLB options: `_REGION`, the input scheme's
    /// fitted landmarks, `textures`, and the expression clip if asked for and made.
    fn with_glb_options<T>(
        &self,
        textures: &[(usize, TextureImage)],
        animation: bool,
        write: impl FnOnce(&crate::mesh::Mesh, &GlbOptions) -> T,
    ) -> T {
        let head = &self.head;
        let regions = head.region_ids();
        let points = head
            .landmark_positions(&self.scheme)
            .unwrap_or_default()
            .into_iter()
            .map(|(n, p)| (n, [p.x, p.y, p.z]))
            .collect();
        let landmarks = [LandmarkSet {
            scheme: &self.scheme,
            points,
        }];
        let clip = (animation && expressions::has_expressions(&head.mesh))
            .then(|| expressions::expression_cycle(&head.mesh));
        let options = GlbOptions {
            regions: (regions.len() == head.mesh.positions.len()).then_some(&regions[..]),
            textures,
            landmarks: &landmarks,
            node_name: "head",
            animation: clip.as_ref(),
            ..GlbOptions::default()
        };
        write(&head.mesh, &options)
    }
}

/// Re-threads the textured triangles through the atlas's own vertices (a cylindrical
/// atlas has new UVs, and new vertices where its seam splits the surface); the other
/// triangles keep theirs. Morph targets are per position, so they carry over.
fn with_atlas(mesh: &mut crate::mesh::Mesh, atlas: &texture::UvAtlas) {
    let first = mesh.vertex_position.len() as u32;
    let mut uvs = mesh
        .uvs
        .take()
        .unwrap_or_else(|| vec![[0.0; 2]; mesh.vertex_position.len()]);
    mesh.vertex_position.extend(&atlas.vertex_position);
    uvs.extend(&atlas.uvs);
    mesh.uvs = Some(uvs);
    for (tri, &source) in atlas.triangles.iter().zip(&atlas.source_triangle) {
        mesh.triangles[source as usize] = tri.map(|v| v + first);
    }
    mesh.normals = None;
    mesh.recompute_normals();
}

/// Preview images of a fit, for a person to judge it at a glance: each photo with the
/// fitted mesh's visible edges (faint white) and its landmarks (green: as marked, red:
/// where the fitted head puts them) drawn over it, named `<view>-overlay`; and the
/// textured, lit head from the front and from 60° to its left (`render-front`,
/// `render-side`, 800×800). The images are made in parallel and each is handed to
/// `finish` (an encoder, say) as soon as it is drawn, so that only the ones in flight
/// are held. They come as sRGB codes: an overlay is drawn on a copy of its photo's
/// codes (blended in linear light where it draws), the photo untouched elsewhere.
pub fn previews<T: Send>(
    fit: &Fit,
    views: &[FitView<'_>],
    finish: impl Fn(SrgbImage) -> T + Sync,
) -> Vec<(String, T)> {
    use crate::raster::{rasterize, rasterize_depth, sample_bilinear};
    use rayon::prelude::*;
    let head = &fit.head;
    let mesh = &head.mesh;
    let positions = &fit.deformation.positions;
    let triangles: Vec<[u32; 3]> = mesh.position_triangles();
    let skin = texture::skin_triangles(head);
    let binding = head
        .scheme(&fit.scheme)
        .expect("the fit checked the scheme");

    let overlay = |recovered: &crate::multiview::RecoveredView, input: &FitView<'_>| {
        let mut image = input.photo.clone();
        let camera = &recovered.camera;
        let view = camera.raster_view(image.width(), image.height());
        // The z-buffer's visibility rule as a map (the texture fusion's): a depth-only
        // raster of the head's extent, without the full raster's barycentrics.
        let tolerance = 0.002;
        let Ok(depth) = rasterize_depth(positions, &triangles, &view, true, false) else {
            return None;
        };
        let visible = depth.visibility(tolerance);
        drop(depth);
        // Edges of skin triangles whose midpoint the camera sees.
        for (_, tri) in triangles.iter().enumerate().filter(|&(t, _)| skin(t)) {
            for (a, b) in [(tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])] {
                // Each inner edge once: its two triangles list it in opposite directions.
                if a > b {
                    continue;
                }
                let (pa, pb) = (positions[a as usize], positions[b as usize]);
                let seen = view
                    .project(&nalgebra::center(&pa, &pb))
                    .is_some_and(|(q, z)| visible.is_visible(q.x as f32, q.y as f32, z as f32));
                if !seen {
                    continue;
                }
                if let (Some(qa), Some(qb)) = (camera.project(&pa), camera.project(&pb)) {
                    draw_line(&mut image, qa, qb, [1.0, 1.0, 1.0], 0.25);
                }
            }
        }
        for (name, marked) in input.landmarks {
            let Some(i) = binding.scheme.index_of(name) else {
                continue;
            };
            draw_dot(&mut image, *marked, [0.1, 0.9, 0.1]);
            let fitted = head.surface_point_on(binding.bindings[i].point, positions);
            if let Some(q) = camera.project(&fitted) {
                draw_dot(&mut image, q, [0.95, 0.1, 0.1]);
            }
        }
        Some(image)
    };

    // The textured head, lit from above the camera. The render's frame is the fit's
    // (template axes), so a camera on +Z looks at the face.
    let centre = {
        let (lo, hi) = mesh.bounds().unwrap_or_default();
        nalgebra::center(&lo, &hi)
    };
    let uvs = mesh.uvs.as_deref();
    let tex = &fit.texture.texture;
    let render = |yaw: f64| {
        let (w, h) = (800u32, 800u32);
        let (s, c) = yaw.to_radians().sin_cos();
        let eye = centre + Vector3::new(0.7 * s, 0.05, 0.7 * c);
        let camera = Camera::look_at(eye, centre, Vector3::y(), 1500.0, [400.0, 400.0]);
        let Ok(raster) = rasterize(positions, &triangles, &camera.raster_view(w, h), true) else {
            return None;
        };
        let light = (eye - centre + Vector3::new(0.0, 0.3, 0.0)).normalize();
        let pixels = raster.shade([0.05, 0.05, 0.06], |t, b| {
            let [p, q, r] = triangles[t as usize].map(|i| positions[i as usize]);
            let n = (q - p).cross(&(r - p)).normalize();
            let lit = (0.35 + 0.65 * n.dot(&light).max(0.0)) as f32;
            let albedo = match uvs {
                Some(uvs) if skin(t as usize) => {
                    let corners = mesh.triangles[t as usize];
                    let uv = [0, 1].map(|k| {
                        (0..3)
                            .map(|j| b[j] * uvs[corners[j] as usize][k])
                            .sum::<f32>()
                    });
                    sample_bilinear(&tex.pixels, tex.width, tex.height, uv)
                }
                _ => [0.6, 0.6, 0.6],
            };
            albedo.map(|a| a * lit)
        });
        let image = LinearRgb {
            width: w,
            height: h,
            pixels,
        };
        Some(SrgbImage::from_linear(&image, BitDepth::Eight))
    };

    enum Job<'a, 'v> {
        Overlay(&'a crate::multiview::RecoveredView, &'a FitView<'v>),
        Render(f64),
    }
    let mut jobs: Vec<(String, Job<'_, '_>)> = fit
        .reconstruction
        .views
        .iter()
        .filter_map(|recovered| {
            let input = views.iter().find(|v| v.view == recovered.view)?;
            Some((
                format!("{}-overlay", recovered.view.name()),
                Job::Overlay(recovered, input),
            ))
        })
        .collect();
    jobs.push(("render-front".to_string(), Job::Render(0.0)));
    jobs.push(("render-side".to_string(), Job::Render(60.0)));
    jobs.into_par_iter()
        .filter_map(|(name, job)| {
            let image = match job {
                Job::Overlay(recovered, input) => overlay(recovered, input),
                Job::Render(yaw) => render(yaw),
            }?;
            Some((name, finish(image)))
        })
        .collect()
}

/// Blends `colour` at `alpha` along the segment `a`–`b` (one sample per pixel step).
fn draw_line(image: &mut SrgbImage, a: Point2<f64>, b: Point2<f64>, colour: [f32; 3], alpha: f32) {
    let steps = (b - a).abs().max().ceil().clamp(1.0, 4096.0) as usize;
    for k in 0..=steps {
        let p = a + (b - a) * (k as f64 / steps as f64);
        blend(image, p.x, p.y, colour, alpha);
    }
}

/// A 5 × 5 dot of `colour` centred on `p`.
fn draw_dot(image: &mut SrgbImage, p: Point2<f64>, colour: [f32; 3]) {
    for dy in -2..=2 {
        for dx in -2..=2 {
            blend(image, p.x + f64::from(dx), p.y + f64::from(dy), colour, 1.0);
        }
    }
}

fn blend(image: &mut SrgbImage, x: f64, y: f64, colour: [f32; 3], alpha: f32) {
    if !(x >= 0.0 && y >= 0.0 && x < f64::from(image.width()) && y < f64::from(image.height())) {
        return;
    }
    // In range and non-negative, so the casts floor.
    image.blend(x as u32, y as u32, colour, alpha);
}
