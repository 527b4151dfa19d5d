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
//!    blendshapes as morph targets.
//!
//! The GLB (stage 5) is written by [`Fit::glb`] once the caller has encoded the texture
//! in the format it wants. Nothing here reads files or blocks on anything but the CPU.

use std::time::Instant;

use nalgebra::{Point2, Vector3};

use crate::camera::Camera;
use crate::deform::{self, DeformConfig, DeformError, Deformation, Method};
use crate::expressions::{self, ExpressionError, ExpressionOptions};
use crate::gltf::{ExportError, GlbOptions, LandmarkSet, TextureImage, write_glb};
use crate::landmarks::View;
use crate::multiview::{
    self, Reconstruction, ShapeModel, SolveConfig, SolveError, ViewObservations,
};
use crate::photo::LinearRgb;
use crate::template::{self, PackError, Template};
use crate::texture::{self, Fused, TextureConfig, TextureError, UvMode, ViewImage};

/// One photo of the subject with its landmarks.
#[derive(Debug, Clone, Copy)]
pub struct FitView<'a> {
    pub view: View,
    /// The photo in linear light, upright.
    pub photo: &'a LinearRgb,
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

/// Fits the built-in template to `views`. `progress` hears each stage as it starts
/// (fraction 0) and ends (fraction 1); it may be used to report or to cancel between
/// stages by returning `false`, which ends the fit with `Ok(None)`.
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
    let mut stage = |s: Stage, timings: &mut Vec<(Stage, f64)>, start: Instant| {
        timings.push((s, start.elapsed().as_secs_f64()));
        progress(s, 1.0)
    };

    // 1. Cameras and 3D landmarks.
    let start = Instant::now();
    let observations: Vec<ViewObservations> = views
        .iter()
        .map(|v| ViewObservations {
            view: v.view,
            width: v.photo.width,
            height: v.photo.height,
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
    if !stage(Stage::Cameras, &mut timings, start) {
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
    if !stage(Stage::Deformation, &mut timings, start) {
        return Ok(None);
    }

    // 3. Texture through the solved cameras.
    let start = Instant::now();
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
    let fused = texture::fuse(
        &head.mesh.positions,
        &head.mesh,
        texture::skin_triangles(template),
        &images,
        &options.texture,
    )?;
    if options.texture.uv == UvMode::Cylindrical {
        with_atlas(&mut head.mesh, &fused.atlas);
    }
    if !stage(Stage::Texture, &mut timings, start) {
        return Ok(None);
    }

    // 4. Expressions.
    let start = Instant::now();
    let shapes = template::default_shapes(template)?;
    head.mesh.morph_targets = expressions::morph_targets(
        template,
        weights,
        shapes.set("expressions"),
        &deformation.positions,
        &options.expressions,
    )?;
    if !stage(Stage::Expressions, &mut timings, start) {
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
        let skin: Vec<(usize, TextureImage)> = head
            .mesh
            .materials
            .iter()
            .enumerate()
            .filter(|(_, m)| m.name == "skin")
            .map(|(i, _)| (i, texture))
            .collect();
        let clip = (animation && expressions::has_expressions(&head.mesh))
            .then(|| expressions::expression_cycle(&head.mesh));
        let options = GlbOptions {
            regions: (regions.len() == head.mesh.positions.len()).then_some(&regions[..]),
            textures: &skin,
            landmarks: &landmarks,
            node_name: "head",
            animation: clip.as_ref(),
            ..GlbOptions::default()
        };
        write_glb(&head.mesh, &options)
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
