//! Texture fusion (SPEC §6): the photos of a person, with their solved cameras, become
//! one texture over the skin atlas of the deformed head.
//!
//! How [`fuse`] works:
//! 1. **Atlas.** The textured triangles are rasterised in UV space over the texture
//!    ([`UvMode::Template`]: the mesh's UVs; [`UvMode::Cylindrical`]: a cylindrical map,
//!    SPEC §6.1a), so every texel centre inside a UV island knows its
//!    triangle and barycentrics, hence its 3D point `p` and normal `n` on the deformed
//!    surface (normals: area-weighted per position over the textured triangles).
//! 2. **Valid texels per view.** A texel is valid in view k when `p` projects inside the
//!    photo minus `border_px`, faces the camera (`n·(C_k − p) > 0`) and passes the
//!    z-buffer test against the whole deformed mesh (every part occludes, eyes and teeth
//!    included) rendered from camera k at the photo's resolution: the rule of
//!    [`raster::Raster::is_visible`] with a tolerance of 0.005 × the head's largest extent
//!    plus its slope-scaled bias, precomputed per pixel ([`raster::VisibilityMap`]) from a
//!    depth-only z-buffer ([`raster::rasterize_depth`]). The z-buffer ignores the camera's
//!    radial distortion (the colour sample does not), and leaves out the triangles facing
//!    away from the camera where the mesh is wound consistently outwards (the default
//!    template is): on a closed surface the first one a line of sight meets faces the
//!    camera, so the depths are the same (`fusion::one_sided`). Surface points and
//!    normals are evaluated in `f32` from per-triangle affine maps of the texel
//!    coordinates.
//!    **Margins.** The surface is a fitted one, off by millimetres where no landmark
//!    holds it, so photo pixels near what is not skin are not trusted: within
//!    `outline_margin` × the head's projected size of the background (the head's
//!    outline) and within `parts_margin` × that size of a triangle that is not
//!    textured (eyes, teeth, mouth), by chamfer distance over the z-buffer's front
//!    triangles, texels are not valid in that view. Texels no view sees elsewhere
//!    become holes (step 6) rather than taking the background's colour.
//! 3. **Weights.** `w_k = c_k^β · F_k`, with the positional certainty
//!    `c_k = n·(C_k − p)/‖C_k − p‖` and the feather `F_k = smoothstep(0, d_f, dist_k)`,
//!    where `dist_k` is the chamfer distance in texels to the nearest island texel that
//!    is *not* valid in view k (silhouette, occlusion edge, image border). Gutter texels
//!    are no boundary: a view's weight does not fade at UV seams. The distance is exact
//!    below `d_f` (beyond it `F = 1` anyway): it is taken over bands of rows with a halo
//!    of `d_f + 1` rows, in parallel.
//! 4. **Gains.** With `gain_compensation`, one gain per view and channel is fitted on
//!    the texels two views see (weight `min(w_k, w_l)`), see `gain.rs`; the median gain
//!    is 1, so the majority of photos keeps its exposure. The overlaps are summed over a
//!    lattice of at most 512 × 512 texels (every texel up to 512², every
//!    `size/512`-th in x and y above), so larger textures sample no more photo pixels
//!    for the gains than a 512² one.
//! 5. **Multiband blend** (Burt & Adelson 1983, SPEC §6.3), in two resolutions. Steps
//!    2–4 and the blend proper run on a smaller, coarse texture: half the size up to
//!    1024², a quarter from 2048² on (so never below 512², the gains' lattice), with the
//!    feather width in texels and the number of bands scaled down alike (one band fewer
//!    per halving); the z-buffers of step 2 are shared, as they are the photos'. There,
//!    per view, the gained samples form a texture `T_k` on its
//!    valid texels (mask `M_k`); its Gaussian pyramid is the normalised convolution
//!    `G_l = reduce^l(M_k T_k) / reduce^l(M_k)`, defined wherever the view's weight
//!    reaches at that level (no filling, no dark halos), and its Laplacian bands
//!    `G_l − expand(G_{l+1})` are blended with the Gaussian pyramid of the normalised
//!    weight `W̃_k = w_k / Σ w`, band by band, and the pyramid collapsed. Views are added
//!    one at a time to running numerator/denominator pyramids; the finest level is kept
//!    on the island texels only. Beside it the plain blend `Σ W̃_k T_k` is summed; the
//!    **correction** `C` is the coarse multiband blend minus that plain blend.
//!    At full size every texel takes the plain blend of the photos,
//!    `Σ w_k T_k / Σ w_k` with `w_k = c_k^β · F̂_k` (the certainty and validity of
//!    step 2 at full resolution, the feather `F̂_k` interpolated bilinearly from the
//!    coarse one), plus `C` interpolated bilinearly. This is the multiband blend:
//!    its finest band is `Σ w_k (T_k − E G_k) / Σ w_k`, so the blend is
//!    `Σ w_k T_k / Σ w_k − Σ w_k E G_k / Σ w_k + E(coarser bands)`, and the last two
//!    terms are what a half-size fusion gives as `C` (with the half-size weights in
//!    place of the full ones, which the feathers make smooth over `d_f` texels). A
//!    quarter-size one takes the same step twice: the two finest bands (wavelengths of
//!    2–8 texels) are blended with the full-size weights, whose feather ramp is already
//!    wider than those bands. With one view everywhere `C = 0` and the texture is the
//!    view's. The full-size pass needs no per-view buffer: all views are sampled per
//!    texel, only where `F̂_k > 0`.
//! 6. **Holes and gutter.** On the coarse texture, the blend and `C` are filled by
//!    push-pull from the seen texels. Full-size island texels with `Σ w < 1e-3`
//!    ([`HOLE_WEIGHT`]) are holes and take the filled coarse blend, interpolated,
//!    as does everything outside the islands (a smooth background); then the islands
//!    are dilated by `dilate` texels into the gutter (each gutter texel repeats the
//!    island texel it grew from), so bilinear and mip-mapped lookups at island edges
//!    stay on the island's colours.
//!
//! Memory (N² texels, a share s of them in the islands, K views). First the views'
//! z-buffers and visibility limits (per pixel of the head's extent in the photo: 8 B,
//! and while the margins are found 4 B more for the front triangle and a few bits for
//! the pixels near an edge), all views at once; the limits (4 B per pixel) are kept to
//! the end.
//! Then the coarse fusion (N²/4 texels, N²/16 from 2048² on): at its peak, adding a
//! view to the blend, per island texel the texel map 6 B, the shares 2K B, the seen
//! flag 1 B, every valid view's colour 12K B (sampled by the visibility pass, kept to
//! the end of the blend), the finest level's running sums 16 B, the view's colour and
//! weight 16 B and the plain blend 12 B, per texel the interleaved feathers
//! 16·⌈K/8⌉ B, and the coarser levels (about 18 B per texel of the coarse grid in
//! all); before that, the certainties and feathers, 4K B per island texel, beside the
//! colours. It hands on, per coarse texel, the feathers, `C`
//! and the filled blend (16·⌈K/8⌉ + 24 B). The full-size pass holds the texel map
//! (6 B per island texel), the texture (12 B per texel) and the provenance (2 B per
//! texel); the dilation adds 2 B per texel. At 2048² with 5 views and s ≈ 0.8 (the
//! default template) that is about 140 MB at the peak, in the full-size pass. The photos
//! come on top as they were decoded, [`SrgbImage`]s of 3 B per pixel (6 B for 16-bit
//! ones; 29 MB for five 1600×1200 photos), read through the sRGB table where a texel
//! samples them.
//!
//! Work runs on the rayon thread pool: the views' z-buffers in parallel (each in
//! parallel bands of rows), and within every step rows (or fixed chunks of rows) of
//! texels. Sums over texels are
//! taken per fixed chunk of rows and reduced in row order, so the result depends only on
//! the input, never on the number of threads.

mod atlas;
mod fusion;
mod gain;
mod grid;

use std::fmt;

use nalgebra::Point3;

use crate::camera::Camera;
use crate::mesh::{Mesh, MeshError};
use crate::photo::{LinearRgb, SrgbImage};
use crate::raster::{self, RasterError};
use crate::template::{PartKind, Template};

pub use atlas::UvAtlas;

/// Smallest texture size accepted, texels.
pub const MIN_SIZE: u32 = 512;
/// Largest texture size accepted, texels.
pub const MAX_SIZE: u32 = 4096;
/// Most views [`fuse`] takes (the provenance stores a view index per texel in a byte).
pub const MAX_VIEWS: usize = 255;
/// A texel whose summed weight is below this is a hole, filled from its surroundings.
pub const HOLE_WEIGHT: f32 = 1e-3;

/// Largest feather width accepted, texels.
const MAX_FEATHER: f32 = 1024.0;
/// Largest edge margin accepted, a fraction of the head's size.
const MAX_EDGE_MARGIN: f64 = 0.1;
/// A view whose mean texel footprint is below this many pixels is upsampled.
const UNDERSAMPLED_PX: f64 = 0.5;
/// Depth tolerance of the visibility test, as a fraction of the head's largest extent.
const DEPTH_TOLERANCE: f64 = 0.005;
/// A view whose share of the blend weight is below this contributes nothing.
const NO_CONTRIBUTION_SHARE: f64 = 1e-4;
/// Gains outside this range are reported.
const PLAUSIBLE_GAIN: (f32, f32) = (0.5, 2.0);

/// Which UV layout the texture is made for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum UvMode {
    /// The mesh's own UVs (the default template's two-tile skin atlas). They must not
    /// overlap; overlapping UVs are reported ([`TextureWarning::UvOverlap`]).
    #[default]
    Template,
    /// A cylindrical map around the head's vertical axis (SPEC §6.1a, the axis through
    /// the centre of the textured surface's bounding box), with its seam at the back of
    /// the head; the new UVs come back in [`Fused::atlas`]. Surfaces that fold over in
    /// angle or height (ears, under the chin, the mouth and eye sockets) overlap in it.
    Cylindrical,
}

/// Parameters of texture fusion (defaults: SPEC §6, §8).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TextureConfig {
    /// Width and height of the square texture, texels: a power of two in
    /// [`MIN_SIZE`]`..=`[`MAX_SIZE`] (default 2048).
    pub size: u32,
    /// Exponent β of the positional certainty `max(0, n·view direction)^β` (default 2).
    pub beta: f32,
    /// Smallest positional certainty `n·view direction` a view may paint with (default
    /// 0.25, about 75° off the surface normal). Grazing samples are foreshortened, and
    /// near a silhouette any error in the fitted surface or the camera moves them onto
    /// the background; texels no view sees better are filled from their neighbours.
    pub min_certainty: f32,
    /// Feather width `d_f`, texels (default 16): a view's weight ramps from 0 at the
    /// boundary of its valid texels to full strength this far inside.
    pub feather_texels: f32,
    /// Margin at the photo borders whose pixels are not used, pixels (default 2).
    pub border_px: f64,
    /// Margin inside the head's outline in each photo whose pixels are not used, as a
    /// fraction of the head's size (default 0.03; 0: off). A fitted surface is off by
    /// millimetres where no landmark holds it (the crown, the neck), so a texel near
    /// the outline would take the background's colour; it is filled from its
    /// neighbours instead when no photo sees it away from the outline.
    pub outline_margin: f64,
    /// Margin around the parts of the head that are not skin in each photo — the eyes,
    /// teeth and mouth — whose pixels are not used, as a fraction of the head's size
    /// (default 0.005; 0: off). Landmarks hold the surface there to about a millimetre.
    pub parts_margin: f64,
    /// Fit one gain per view and channel on the overlaps and apply it before blending
    /// (default on).
    pub gain_compensation: bool,
    /// Levels of the multiband blend, 1 (a plain weighted average) up to log₂ size;
    /// `None`: `clamp(⌊log₂ size⌋ − 5, 3, 6)` ([`default_bands`]).
    pub bands: Option<u32>,
    /// Gutter texels dilated around each UV island, at most `size`; `None`: `2^bands`.
    pub dilate: Option<u32>,
    pub uv: UvMode,
}

impl Default for TextureConfig {
    fn default() -> Self {
        TextureConfig::with_size(2048)
    }
}

impl TextureConfig {
    /// The defaults for a texture of `size × size` texels.
    pub fn with_size(size: u32) -> TextureConfig {
        TextureConfig {
            size,
            beta: 2.0,
            min_certainty: 0.25,
            feather_texels: 16.0,
            border_px: 2.0,
            outline_margin: 0.03,
            parts_margin: 0.005,
            gain_compensation: true,
            bands: None,
            dilate: None,
            uv: UvMode::Template,
        }
    }

    /// The number of blend levels used.
    pub fn bands(&self) -> u32 {
        self.bands.unwrap_or_else(|| default_bands(self.size))
    }

    /// The gutter width used, texels.
    pub fn dilate(&self) -> u32 {
        self.dilate
            .unwrap_or_else(|| 1u32.checked_shl(self.bands()).unwrap_or(u32::MAX))
    }

    /// Checks the size, bands, dilation and weights, naming what is wrong.
    pub fn check(&self) -> Result<(), TextureError> {
        if !(self.size.is_power_of_two() && (MIN_SIZE..=MAX_SIZE).contains(&self.size)) {
            return Err(TextureError::BadSize { size: self.size });
        }
        let bad = |what: &'static str| Err(TextureError::BadConfig(what));
        if !(self.min_certainty.is_finite() && (0.0..1.0).contains(&self.min_certainty)) {
            return bad("min_certainty must be in 0..1");
        }
        if !(self.beta.is_finite() && (0.0..=64.0).contains(&self.beta)) {
            return bad("beta must be finite and in 0..=64");
        }
        if !(self.feather_texels.is_finite() && (0.0..=MAX_FEATHER).contains(&self.feather_texels))
        {
            return bad("feather_texels must be finite and in 0..=1024");
        }
        if !(self.border_px.is_finite() && self.border_px >= 0.0) {
            return bad("border_px must be finite and not negative");
        }
        let margin = |m: f64| m.is_finite() && (0.0..=MAX_EDGE_MARGIN).contains(&m);
        if !margin(self.outline_margin) {
            return bad("outline_margin must be finite and in 0..=0.1");
        }
        if !margin(self.parts_margin) {
            return bad("parts_margin must be finite and in 0..=0.1");
        }
        let bands = self.bands();
        if bands == 0 || bands > self.size.trailing_zeros() {
            return bad("bands must be at least 1 and at most log2(size)");
        }
        if self.dilate() > self.size {
            return bad("dilate must be at most size");
        }
        Ok(())
    }
}

/// The default number of multiband levels for a texture of `size` texels:
/// `clamp(⌊log₂ size⌋ − 5, 3, 6)` (SPEC §6.3; 5 at 1024²).
pub fn default_bands(size: u32) -> u32 {
    let log2 = size.max(1).ilog2();
    log2.saturating_sub(5).clamp(3, 6)
}

/// One photo with its solved camera.
#[derive(Debug, Clone, Copy)]
pub struct ViewImage<'a> {
    /// Name for provenance and warnings ("front", "left_45", …).
    pub name: &'a str,
    pub camera: Camera,
    /// The photo; the camera's pixel coordinates refer to it.
    pub image: &'a SrgbImage,
}

/// What one view gave the texture.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewContribution {
    pub name: String,
    /// Island texels this view paints: valid in it (inside the photo, facing it,
    /// unoccluded) with a weight above 0 (its feather is 0 at the boundary of its valid
    /// texels).
    pub valid_texels: usize,
    /// Seen texels where this view has the largest weight.
    pub dominant_texels: usize,
    /// This view's share of the blend: its normalised weight summed over the seen texels,
    /// divided by their number (the shares of all views sum to 1).
    pub share: f64,
    /// The gain applied per channel (1 without gain compensation).
    pub gain: [f32; 3],
    /// Mean size of a texel in the photo, pixels (certainty-weighted over the texels
    /// counted in `valid_texels`; the square root of the projected area of a texel). Below 0.5 the texture
    /// has more detail than the photo gives.
    pub texel_footprint_px: f64,
}

/// Where the texture's colours came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Provenance {
    /// Per view, in input order.
    pub views: Vec<ViewContribution>,
    /// Texels inside some UV island, as a share of all texels.
    pub island_share: f64,
    /// Island texels seen by at least one view (summed weight ≥ [`HOLE_WEIGHT`]), as a
    /// share of the island texels.
    pub seen_share: f64,
    /// Island texels no view sees, filled from their surroundings: `1 − seen_share`.
    pub filled_share: f64,
    /// Per texel (row-major), the view with the largest weight; `None` for holes and
    /// texels outside the islands.
    pub dominant: Vec<Option<u8>>,
}

/// The fused texture with its atlas, provenance and warnings.
#[derive(Debug, Clone, PartialEq)]
pub struct Fused {
    /// `size × size`, linear light.
    pub texture: LinearRgb,
    /// The UV layout the texture is made for: the mesh's own render vertices and UVs
    /// in [`UvMode::Template`], new vertices and UVs in [`UvMode::Cylindrical`].
    pub atlas: UvAtlas,
    pub provenance: Provenance,
    pub warnings: Vec<TextureWarning>,
}

/// Something about the input that makes the texture worse than it could be.
#[derive(Debug, Clone, PartialEq)]
pub enum TextureWarning {
    /// The view sees none of the textured surface (or next to none): wrong camera, or a
    /// photo of something else.
    NoContribution { view: usize, name: String },
    /// The photo is too small for the texture: a texel covers `footprint_px` < 0.5
    /// photo pixels on average, so the texture is upsampled from it.
    Undersampled {
        view: usize,
        name: String,
        footprint_px: f64,
    },
    /// Gain compensation had to change the view's exposure by more than a factor 2 in
    /// some channel (clamped to 0.2–5).
    ExtremeGain {
        view: usize,
        name: String,
        gain: [f32; 3],
    },
    /// The UV triangles overlap (about `texels` texels are claimed twice; the first
    /// triangle wins): the atlas cannot hold one colour per surface point.
    UvOverlap { texels: usize },
}

impl fmt::Display for TextureWarning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TextureWarning::NoContribution { name, .. } => write!(
                f,
                "view {name} contributes nothing to the texture: it sees none of the textured \
                 surface"
            ),
            TextureWarning::Undersampled {
                name, footprint_px, ..
            } => write!(
                f,
                "view {name}: a texel covers only {footprint_px:.2} photo pixels on average; \
                 the texture is larger than this photo supports"
            ),
            TextureWarning::ExtremeGain { name, gain, .. } => write!(
                f,
                "view {name}: its exposure was corrected by gains {:.2}/{:.2}/{:.2} (R/G/B)",
                gain[0], gain[1], gain[2]
            ),
            TextureWarning::UvOverlap { texels } => write!(
                f,
                "the UV triangles overlap over about {texels} texels; overlapping parts share \
                 one colour"
            ),
        }
    }
}

/// Why no texture could be fused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TextureError {
    #[error("texture size {size} is not a power of two between {MIN_SIZE} and {MAX_SIZE}")]
    BadSize { size: u32 },
    #[error("invalid texture configuration: {0}")]
    BadConfig(&'static str),
    #[error("no views given")]
    NoViews,
    #[error("{count} views given; at most {MAX_VIEWS} are supported")]
    TooManyViews { count: usize },
    #[error("view {view} ({name}): {problem}")]
    BadView {
        view: usize,
        name: String,
        problem: String,
    },
    #[error("{found} positions given, but the mesh has {expected}")]
    PositionCount { found: usize, expected: usize },
    #[error("position {index} is not finite")]
    NonFinitePosition { index: usize },
    #[error("the mesh has no UVs (use UvMode::Cylindrical)")]
    NoUvs,
    #[error("invalid mesh: {0}")]
    Mesh(#[from] MeshError),
    #[error("no triangle is selected for texturing")]
    NothingToTexture,
    #[error("no view sees any of the textured surface")]
    NothingSeen,
    #[error(transparent)]
    Raster(#[from] RasterError),
    #[error("prepared atlas: {0}")]
    PreparedMismatch(&'static str),
}

/// The skin triangles of a template ([`PartKind::Skin`] parts), as the `textured`
/// selection of [`fuse`].
pub fn skin_triangles(template: &Template) -> impl Fn(usize) -> bool + '_ {
    move |t| {
        template
            .mesh
            .part_of_triangle(t)
            .and_then(|p| template.part_kinds.get(p))
            .is_some_and(|&k| k == PartKind::Skin)
    }
}

/// Fuses `views` into one texture for the triangles of `mesh` that `textured` selects
/// (by triangle index), on the deformed `positions` (one per mesh position). The whole
/// mesh occludes; only the selected triangles are textured. See the module documentation
/// for the algorithm. Inputs are checked first: bad configuration, views, images or mesh
/// data are errors, never panics.
pub fn fuse(
    positions: &[Point3<f64>],
    mesh: &Mesh,
    textured: impl Fn(usize) -> bool,
    views: &[ViewImage<'_>],
    config: &TextureConfig,
) -> Result<Fused, TextureError> {
    config.check()?;
    check_mesh(positions, mesh, config.uv)?;
    check_views(views)?;
    let selected = selected_triangles(mesh, textured)?;
    let atlas = match config.uv {
        UvMode::Template => {
            let uvs = mesh.uvs.as_deref().ok_or(TextureError::NoUvs)?;
            UvAtlas::template(mesh, uvs, &selected)
        }
        UvMode::Cylindrical => atlas::cylindrical_atlas(positions, mesh, &selected),
    };
    let maps = fusion::TexelMaps::new(&atlas, config.size)?;
    fusion::Fusion::new(positions, mesh, &atlas, &maps.full, views, config)?.run(&maps.coarse)
}

/// The indices of the triangles `textured` selects; at least one.
fn selected_triangles(
    mesh: &Mesh,
    textured: impl Fn(usize) -> bool,
) -> Result<Vec<u32>, TextureError> {
    let selected: Vec<u32> = (0..mesh.triangles.len())
        .filter(|&t| textured(t))
        .map(|t| t as u32) // fewer than u32::MAX triangles, checked by check_mesh
        .collect();
    if selected.is_empty() {
        return Err(TextureError::NothingToTexture);
    }
    Ok(selected)
}

/// A mesh's own UV atlas ([`UvMode::Template`]) rasterised into island texels at one
/// texture size and at the smaller size of the multiband blend, as [`fuse`] does first.
/// It depends on the UVs and the textured triangles alone, not on the positions: a
/// template's is computed once and serves every fit on it at that size
/// ([`fuse_prepared`]).
pub struct PreparedAtlas {
    atlas: UvAtlas,
    size: u32,
    maps: fusion::TexelMaps,
}

impl fmt::Debug for PreparedAtlas {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PreparedAtlas")
            .field("size", &self.size)
            .field("triangles", &self.atlas.triangles.len())
            .field("island_texels", &self.maps.full.len())
            .finish_non_exhaustive()
    }
}

impl PreparedAtlas {
    /// The atlas of `mesh`'s UVs over the triangles `textured` selects, at `size`².
    pub fn template(
        mesh: &Mesh,
        textured: impl Fn(usize) -> bool,
        size: u32,
    ) -> Result<PreparedAtlas, TextureError> {
        TextureConfig {
            size,
            ..TextureConfig::default()
        }
        .check()?;
        check_mesh(&mesh.positions, mesh, UvMode::Template)?;
        let selected = selected_triangles(mesh, textured)?;
        let uvs = mesh.uvs.as_deref().ok_or(TextureError::NoUvs)?;
        let atlas = UvAtlas::template(mesh, uvs, &selected);
        let maps = fusion::TexelMaps::new(&atlas, size)?;
        Ok(PreparedAtlas { atlas, size, maps })
    }

    /// The texture size it was prepared at.
    pub fn size(&self) -> u32 {
        self.size
    }

    /// Whether it was prepared on `mesh`'s UVs and triangles.
    fn fits(&self, mesh: &Mesh) -> bool {
        let a = &self.atlas;
        mesh.uvs.as_deref() == Some(&a.uvs[..])
            && mesh.vertex_position == a.vertex_position
            && a.source_triangle
                .iter()
                .zip(&a.triangles)
                .all(|(&t, tri)| mesh.triangles.get(t as usize) == Some(tri))
    }
}

/// [`fuse`] in [`UvMode::Template`] on an atlas prepared for `mesh` at `config.size`, so
/// that the atlas is not rasterised again: the same result as `fuse` with the textured
/// triangles the atlas was prepared with.
pub fn fuse_prepared(
    positions: &[Point3<f64>],
    mesh: &Mesh,
    prepared: &PreparedAtlas,
    views: &[ViewImage<'_>],
    config: &TextureConfig,
) -> Result<Fused, TextureError> {
    config.check()?;
    if config.uv != UvMode::Template || config.size != prepared.size {
        return Err(TextureError::PreparedMismatch(
            "the atlas was prepared for the template UVs at another texture size",
        ));
    }
    check_mesh(positions, mesh, UvMode::Template)?;
    check_views(views)?;
    if !prepared.fits(mesh) {
        return Err(TextureError::PreparedMismatch(
            "the mesh's UVs or triangles are not those the atlas was prepared on",
        ));
    }
    let maps = &prepared.maps;
    fusion::Fusion::new(positions, mesh, &prepared.atlas, &maps.full, views, config)?
        .run(&maps.coarse)
}

fn check_mesh(positions: &[Point3<f64>], mesh: &Mesh, uv: UvMode) -> Result<(), TextureError> {
    if positions.len() != mesh.positions.len() {
        return Err(TextureError::PositionCount {
            found: positions.len(),
            expected: mesh.positions.len(),
        });
    }
    if let Some(index) = positions
        .iter()
        .position(|p| !p.iter().all(|c| c.is_finite()))
    {
        return Err(TextureError::NonFinitePosition { index });
    }
    for (v, &p) in mesh.vertex_position.iter().enumerate() {
        if p as usize >= positions.len() {
            return Err(MeshError::IndexOutOfRange {
                what: "render vertex",
                index: v,
                target: "position",
                value: p.into(),
                count: positions.len(),
            }
            .into());
        }
    }
    let nv = mesh.vertex_count();
    if mesh.triangles.len() >= u32::MAX as usize {
        return Err(RasterError::TooManyTriangles {
            count: mesh.triangles.len(),
        }
        .into());
    }
    for (t, tri) in mesh.triangles.iter().enumerate() {
        if let Some(&v) = tri.iter().find(|&&v| v as usize >= nv) {
            return Err(MeshError::IndexOutOfRange {
                what: "triangle",
                index: t,
                target: "render vertex",
                value: v.into(),
                count: nv,
            }
            .into());
        }
    }
    if uv == UvMode::Template {
        let uvs = mesh.uvs.as_ref().ok_or(TextureError::NoUvs)?;
        if uvs.len() != nv {
            return Err(MeshError::LengthMismatch {
                what: "uvs".to_string(),
                found: uvs.len(),
                expected: nv,
            }
            .into());
        }
        if let Some(index) = uvs.iter().position(|uv| !uv.iter().all(|c| c.is_finite())) {
            return Err(MeshError::NonFinite { what: "uv", index }.into());
        }
    }
    Ok(())
}

fn check_views(views: &[ViewImage<'_>]) -> Result<(), TextureError> {
    if views.is_empty() {
        return Err(TextureError::NoViews);
    }
    if views.len() > MAX_VIEWS {
        return Err(TextureError::TooManyViews { count: views.len() });
    }
    for (k, v) in views.iter().enumerate() {
        let bad = |problem: String| TextureError::BadView {
            view: k,
            name: v.name.to_string(),
            problem,
        };
        let (w, h) = (v.image.width(), v.image.height());
        if w == 0 || h == 0 {
            return Err(bad(format!("the image is empty ({w}×{h})")));
        }
        let pixels = u64::from(w) * u64::from(h);
        if pixels > raster::MAX_PIXELS {
            return Err(bad(format!(
                "the image ({w}×{h}) exceeds {} pixels",
                raster::MAX_PIXELS
            )));
        }
        let c = &v.camera;
        if !(c.focal_px.is_finite() && c.focal_px > 0.0) {
            return Err(bad(
                "the focal length must be finite and positive".to_string()
            ));
        }
        let finite = c.rotation.matrix().iter().all(|x| x.is_finite())
            && c.translation.iter().all(|x| x.is_finite())
            && c.k1.is_finite();
        if !finite {
            return Err(bad("the camera pose is not finite".to_string()));
        }
        let [cx, cy] = c.principal;
        let inside = (0.0..=f64::from(w)).contains(&cx) && (0.0..=f64::from(h)).contains(&cy);
        if !inside {
            return Err(bad(format!(
                "the principal point ({cx}, {cy}) lies outside the {w}×{h} image: camera and \
                 image do not belong together"
            )));
        }
    }
    Ok(())
}
