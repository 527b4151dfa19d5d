//! The fusion itself (the steps of the module documentation), on validated input.
//!
//! Per-texel data lives only for the island texels, in the row-major order of
//! [`TexelMap`]; the surface point and normal of a texel are affine functions of its
//! texel coordinates within its triangle ([`TexelPlane`]), evaluated in `f32` when needed
//! instead of being stored.

use nalgebra::{Point3, Vector3};
use rayon::prelude::*;

use crate::camera::Camera;
use crate::mesh::Mesh;
use crate::photo::{LinearRgb, Sampler, SrgbImage};
use crate::raster::{self, DepthRaster, Raster, View, VisibilityMap};

use super::atlas::{self, TexelMap, UvAtlas};
use super::gain;
use super::grid::{self, Grid, KERNEL};
use super::{
    DEPTH_TOLERANCE, Fused, HOLE_WEIGHT, NO_CONTRIBUTION_SHARE, PLAUSIBLE_GAIN, Provenance,
    TextureConfig, TextureError, TextureWarning, UNDERSAMPLED_PX, ViewContribution, ViewImage,
};

/// The deformed textured surface: normals per position and the head's size.
#[derive(Clone)]
struct Surface<'a> {
    positions: &'a [Point3<f64>],
    /// Unit normal per position (zero where no textured triangle gives one).
    normals: Vec<Vector3<f64>>,
    /// Position indices of each atlas triangle's corners.
    corners: Vec<[u32; 3]>,
    /// Largest extent of the textured positions' bounding box, and its centre.
    extent: f64,
    centre: Point3<f64>,
}

impl<'a> Surface<'a> {
    fn new(positions: &'a [Point3<f64>], atlas: &UvAtlas) -> Surface<'a> {
        let corners: Vec<[u32; 3]> = (0..atlas.triangles.len())
            .map(|t| atlas.corner_positions(t))
            .collect();
        let mut normals = vec![Vector3::zeros(); positions.len()];
        let (mut lo, mut hi) = (
            Vector3::repeat(f64::INFINITY),
            Vector3::repeat(f64::NEG_INFINITY),
        );
        for c in &corners {
            let [a, b, d] = c.map(|p| positions[p as usize]);
            // Counter-clockwise seen from outside: the cross product points out, with
            // length twice the area (area weighting).
            let n = (b - a).cross(&(d - a));
            for &p in c {
                normals[p as usize] += n;
                lo = lo.inf(&positions[p as usize].coords);
                hi = hi.sup(&positions[p as usize].coords);
            }
        }
        for n in &mut normals {
            *n = n.try_normalize(0.0).unwrap_or_else(Vector3::zeros);
        }
        let extent = (hi - lo).max().max(0.0);
        let centre = if extent > 0.0 {
            Point3::from((lo + hi) / 2.0)
        } else {
            Point3::origin()
        };
        Surface {
            positions,
            normals,
            corners,
            extent,
            centre,
        }
    }

    /// The affine maps from texel coordinates to surface point and normal over one
    /// raster triangle of the atlas (atlas triangle `t`, corners `q` in texel
    /// coordinates).
    fn plane(&self, t: u32, q: [[f64; 2]; 3]) -> TexelPlane {
        let [i, j, k] = self.corners[t as usize].map(|p| p as usize);
        // Barycentrics b0, b1 of sample point s: s = q2 + b0 (q0 − q2) + b1 (q1 − q2).
        let (a, b) = (
            [q[0][0] - q[2][0], q[0][1] - q[2][1]],
            [q[1][0] - q[2][0], q[1][1] - q[2][1]],
        );
        let det = a[0] * b[1] - b[0] * a[1];
        if !(det != 0.0 && det.is_finite()) {
            return TexelPlane::default();
        }
        // Inverse of [a b]: rows give db0/ds and db1/ds.
        let inv = [[b[1] / det, -b[0] / det], [-a[1] / det, a[0] / det]];
        let origin = [q[2][0].floor(), q[2][1].floor()];
        // The sample point of the origin texel is its centre.
        let s = [origin[0] + 0.5 - q[2][0], origin[1] + 0.5 - q[2][1]];
        let b0 = inv[0][0] * s[0] + inv[0][1] * s[1];
        let b1 = inv[1][0] * s[0] + inv[1][1] * s[1];
        let affine = |v0: Vector3<f64>, v1: Vector3<f64>, v2: Vector3<f64>| {
            let (d0, d1) = (v0 - v2, v1 - v2);
            let at = v2 + d0 * b0 + d1 * b1;
            let dx = d0 * inv[0][0] + d1 * inv[1][0];
            let dy = d0 * inv[0][1] + d1 * inv[1][1];
            [at, dx, dy].map(|v| [v.x as f32, v.y as f32, v.z as f32])
        };
        let p = self.positions;
        TexelPlane {
            origin: [origin[0] as f32, origin[1] as f32],
            p: affine(p[i].coords, p[j].coords, p[k].coords),
            n: affine(self.normals[i], self.normals[j], self.normals[k]),
        }
    }
}

/// Surface point and normal over one raster triangle as affine functions of the texel
/// coordinates `(x, y)`: value at `origin` plus derivatives along x and y.
#[derive(Debug, Clone, Copy, Default)]
struct TexelPlane {
    origin: [f32; 2],
    p: [[f32; 3]; 3],
    n: [[f32; 3]; 3],
}

impl TexelPlane {
    /// Point and normal at texel `(x, y)`: the normal interpolated from the corners',
    /// not normalised (the looks divide by its length once, with the distance).
    fn at(&self, x: usize, y: usize) -> ([f32; 3], [f32; 3]) {
        let (dx, dy) = (x as f32 - self.origin[0], y as f32 - self.origin[1]);
        let eval = |m: &[[f32; 3]; 3]| -> [f32; 3] {
            std::array::from_fn(|c| m[0][c] + m[1][c] * dx + m[2][c] * dy)
        };
        (eval(&self.p), eval(&self.n))
    }
}

/// The coarse fusion's feathers are stored in groups of this many views per texel, so
/// the full-size pass interpolates a group's at once.
const FEATHER_LANES: usize = 8;

/// Rows of texels per parallel work item; fixed, so that sums over texels are reduced in
/// the same order whatever the number of threads.
const CHUNK_ROWS: usize = 8;

/// The gains are fitted on the texels of a lattice of this many texels per side (every
/// texel up to this texture size, every `size / GAIN_LATTICE`-th in x and y above).
const GAIN_LATTICE: usize = 512;

/// Rows of texels per parallel work item of the feather's distance transform.
const FEATHER_ROWS: usize = 256;

/// `v` in [0, 1] as `v · 65535`, at least 1.
fn quantise(v: f32) -> u16 {
    ((v * f32::from(u16::MAX) + 0.5) as u16).max(1) // the cast saturates
}

/// The weight `c^β · F` of a texel in a view from its quantised certainty and feather.
fn weight(certainty: u16, feather: u16) -> f32 {
    f32::from(certainty) * f32::from(feather) / (65535.0 * 65535.0)
}

/// A view's share `s` in [0, 1] of a valid texel's weight as `1 + s · 65534`: never 0,
/// which marks texels where the view is not valid.
fn quantise_share(s: f32) -> u16 {
    1 + (s.clamp(0.0, 1.0) * 65534.0 + 0.5) as u16
}

/// The share a [`quantise_share`] code stands for.
fn share_of(q: u16) -> f32 {
    f32::from(q - 1) / 65534.0
}

/// `c^β`, with the common `β = 2` as a product.
fn pow_beta(c: f32, beta: f32) -> f32 {
    if beta == 2.0 { c * c } else { c.powf(beta) }
}

/// One view's camera and photo, as the per-texel tests see them (in `f32`).
#[derive(Clone)]
struct ViewGeometry<'a> {
    camera: Camera,
    image: &'a SrgbImage,
    /// The photo's bilinear lookups, its table and limits resolved once.
    sampler: Sampler<'a>,
    rotation: [[f32; 3]; 3],
    translation: [f32; 3],
    centre: [f32; 3],
    focal: f32,
    principal: [f32; 2],
    k1: f32,
    /// The photo minus its border: `border ≤ x ≤ width − border`, likewise y.
    x_range: [f32; 2],
    y_range: [f32; 2],
    beta: f32,
    min_certainty: f32,
}

/// Where a texel's point lies in a view.
struct Look {
    /// Pixel in the photo (with radial distortion).
    pixel: [f32; 2],
    /// Positional certainty `n·(C − p)/(‖n‖ ‖C − p‖)`.
    certainty: f32,
    /// Pixel of the rasteriser's undistorted projection, and the camera depth.
    raster_pixel: [f32; 2],
    depth: f32,
}

impl ViewGeometry<'_> {
    /// Where `p` (with normal `n`, of any length) is seen, if it faces the camera and
    /// projects inside the photo minus the border.
    fn look(&self, p: [f32; 3], n: [f32; 3]) -> Option<Look> {
        let d: [f32; 3] = std::array::from_fn(|c| self.centre[c] - p[c]);
        let dn = n[0] * d[0] + n[1] * d[1] + n[2] * d[2];
        // Facing the camera: c > 0 (the sign of c is that of n·d; NaN fails too).
        if dn.is_nan() || dn <= 0.0 {
            return None;
        }
        let r = &self.rotation;
        let q: [f32; 3] = std::array::from_fn(|i| {
            r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2] + self.translation[i]
        });
        if q[2].is_nan() || q[2] <= 0.0 {
            return None;
        }
        let inv_z = 1.0 / q[2];
        let (u, v) = (q[0] * inv_z, q[1] * inv_z);
        let dist = 1.0 + self.k1 * (u * u + v * v);
        let (fu, fv) = (self.focal * u, self.focal * v);
        let x = fu * dist + self.principal[0];
        let y = fv * dist + self.principal[1];
        let ([x0, x1], [y0, y1]) = (self.x_range, self.y_range);
        let inside = x >= x0 && x <= x1 && y >= y0 && y <= y1;
        if !inside {
            return None;
        }
        let nn = n[0] * n[0] + n[1] * n[1] + n[2] * n[2];
        let c = dn / ((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) * nn).sqrt();
        if c.is_nan() || c <= 0.0 {
            return None;
        }
        Some(Look {
            pixel: [x, y],
            certainty: c,
            raster_pixel: [fu + self.principal[0], fv + self.principal[1]],
            depth: q[2],
        })
    }

    /// The photo's colour at pixel coordinates `x` (bilinear, pixel centres at +0.5,
    /// clamped to the edge).
    fn sample(&self, x: [f32; 2]) -> [f32; 3] {
        self.sampler.bilinear(x)
    }

    /// The rasteriser's view of this camera (no radial distortion).
    fn raster_view(&self) -> View {
        self.camera
            .raster_view(self.image.width(), self.image.height())
    }
}

/// What the full-size pass found about one view over one chunk of rows (or all).
#[derive(Debug, Clone, Copy, Default)]
struct ViewStats {
    valid_texels: usize,
    fp_sum: f64,
    fp_weight: f64,
}

/// One chunk of rows of the pass that finds the shares: its first row, its seen flags
/// and each view's feather codes (share codes once done).
type SharesJob<'s> = (usize, &'s mut [bool], Vec<&'s mut [u16]>);

/// Splits `data` (`per` entries per island texel) into consecutive pieces of `rows`
/// texture rows each: `(first row, piece)`.
fn split_rows<'s, T>(
    map: &TexelMap,
    data: &'s mut [T],
    rows: usize,
    per: usize,
) -> Vec<(usize, &'s mut [T])> {
    let mut out = Vec::with_capacity(map.size.div_ceil(rows));
    let mut rest = data;
    for y0 in (0..map.size).step_by(rows) {
        let y1 = (y0 + rows).min(map.size);
        let n = (map.row_start[y1] - map.row_start[y0]) as usize * per;
        let (piece, tail) = std::mem::take(&mut rest).split_at_mut(n);
        out.push((y0, piece));
        rest = tail;
    }
    out
}

/// The smallest side of the coarse fusion's texture where the texture is large enough
/// to allow it (the gains' lattice, [`GAIN_LATTICE`], is as large).
const COARSE_MIN: u32 = 512;

/// The side of the coarse fusion's texture for a texture of side `size` (a power of
/// two): half of it up to 1024², a quarter from 2048² on.
///
/// The coarse texture carries the blend's bands from `log2(size / coarse)` on; at a
/// quarter, the two finest (wavelengths of 2–8 texels) are blended at full size with
/// the feathered weights themselves, whose ramp (`d_f`, 16 texels by default) is already
/// wider than those bands' wavelengths, the width the multiband blend would give them.
/// At 2048² this takes the coarse fusion from 1024² to 512² texels (a quarter of the
/// work) for the same texel PSNR (41.76 dB against 41.77); the mean step of the error
/// across the views' boundaries grows from 0.16 to 0.21 of an 8-bit sRGB step at
/// mid-grey (both measured by the test `fuse_at_2048_in_release`). Below 2048² a
/// quarter would leave the coarse texture, which also fills the holes, under 512², so
/// the texture keeps the half-size one.
pub(super) fn coarse_size(size: u32) -> u32 {
    (size / 4).max((size / 2).min(COARSE_MIN))
}

/// Whether the z-buffers of `triangles` may leave out the triangles facing away from the
/// camera: whether the triangles are wound consistently (each edge two triangles share
/// runs once each way, none is shared by more) and outwards (positive volume about the
/// positions' centroid).
///
/// On a closed surface so wound, the first surface any line of sight from outside meets
/// faces the camera (it enters before it can leave), so the nearest depth of every
/// pixel, and with it every point's visibility, is the same without the back faces; the
/// z-buffers then draw about half the triangles. An open surface is exact as long as no
/// line of sight enters through an opening and meets the surface from behind: the
/// default template's openings are closed off by other parts (the eyes, the mouth's
/// inside) or face down (the neck), and its fused textures are the same bit for bit
/// either way. Anything else (mixed or inward winding, edges shared three ways) is drawn
/// from both sides.
fn one_sided(positions: &[Point3<f64>], triangles: &[[u32; 3]]) -> bool {
    // Each directed edge as (undirected key, direction), sorted so that the uses of one
    // edge are adjacent.
    let mut edges: Vec<(u64, bool)> = triangles
        .iter()
        .flat_map(|t| [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])])
        .map(|(a, b)| ((u64::from(a.min(b)) << 32) | u64::from(a.max(b)), a < b))
        .collect();
    edges.par_sort_unstable();
    let consistent = edges.chunk_by(|a, b| a.0 == b.0).all(|uses| match uses {
        [_] => true,
        [a, b] => a.1 != b.1,
        _ => false,
    });
    if !consistent || positions.is_empty() {
        return false;
    }
    let centroid =
        positions.iter().fold(Vector3::zeros(), |s, p| s + p.coords) / positions.len() as f64;
    // In order, so that the sign of a volume near 0 does not depend on the threads.
    let volume: f64 = triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| positions[i as usize].coords - centroid);
            a.dot(&b.cross(&c))
        })
        .sum();
    volume > 0.0
}

/// The island texels of an atlas at a texture size and at the coarse fusion's
/// ([`coarse_size`]), the two resolutions of the fusion. They depend on the atlas alone,
/// so a template's can be kept and shared by every fit on it
/// ([`super::PreparedAtlas`]).
pub(super) struct TexelMaps {
    pub full: TexelMap,
    pub coarse: TexelMap,
}

impl TexelMaps {
    pub(super) fn new(atlas: &UvAtlas, size: u32) -> Result<TexelMaps, TextureError> {
        let (full, coarse) = rayon::join(
            || atlas::rasterize_atlas(atlas, size),
            || atlas::rasterize_atlas(atlas, coarse_size(size)),
        );
        Ok(TexelMaps {
            full: full?,
            coarse: coarse?,
        })
    }
}

/// The grid of `map`, and the surface's affine maps over each of its raster triangles.
fn texels(map: &TexelMap, atlas: &UvAtlas, surface: &Surface<'_>) -> (Grid, Vec<TexelPlane>) {
    let grid = Grid {
        width: map.size,
        height: map.size,
        wrap_x: atlas.wrap_u,
    };
    let planes = map
        .raster
        .par_iter()
        .map(|&(t, q)| surface.plane(t, q))
        .collect();
    (grid, planes)
}

/// The state of one fusion.
pub(super) struct Fusion<'a> {
    atlas: &'a UvAtlas,
    map: &'a TexelMap,
    grid: Grid,
    surface: Surface<'a>,
    planes: Vec<TexelPlane>,
    views: Vec<ViewGeometry<'a>>,
    names: Vec<&'a str>,
    /// The whole mesh as position-index triangles (the occluders).
    occluders: Vec<[u32; 3]>,
    /// Whether the z-buffers may skip the occluders' back faces ([`one_sided`]).
    one_sided: bool,
    /// Per mesh triangle: whether it is textured (skin).
    textured: Vec<bool>,
    positions: &'a [Point3<f64>],
    config: TextureConfig,
}

impl<'a> Fusion<'a> {
    /// The fusion at `config.size` of the texels `map` of `atlas`.
    pub(super) fn new(
        positions: &'a [Point3<f64>],
        mesh: &Mesh,
        atlas: &'a UvAtlas,
        map: &'a TexelMap,
        views: &[ViewImage<'a>],
        config: &TextureConfig,
    ) -> Result<Fusion<'a>, TextureError> {
        debug_assert_eq!(map.size, config.size as usize);
        let surface = Surface::new(positions, atlas);
        let occluders = mesh.position_triangles();
        let ((grid, planes), one_sided) = rayon::join(
            || texels(map, atlas, &surface),
            || one_sided(positions, &occluders),
        );
        let mut textured = vec![false; occluders.len()];
        for &t in &atlas.source_triangle {
            textured[t as usize] = true;
        }
        let f32s = |v: &Vector3<f64>| [v.x as f32, v.y as f32, v.z as f32];
        let geometry = views
            .iter()
            .map(|v| {
                let r = v.camera.rotation.matrix();
                let border = config.border_px as f32;
                ViewGeometry {
                    camera: v.camera,
                    image: v.image,
                    sampler: v.image.sampler(),
                    rotation: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)] as f32)),
                    translation: f32s(&v.camera.translation),
                    centre: f32s(&v.camera.centre().coords),
                    focal: v.camera.focal_px as f32,
                    principal: v.camera.principal.map(|c| c as f32),
                    k1: v.camera.k1 as f32,
                    x_range: [border, v.image.width() as f32 - border],
                    y_range: [border, v.image.height() as f32 - border],
                    beta: config.beta,
                    min_certainty: config.min_certainty,
                }
            })
            .collect();
        Ok(Fusion {
            atlas,
            map,
            grid,
            surface,
            planes,
            views: geometry,
            names: views.iter().map(|v| v.name).collect(),
            occluders,
            one_sided,
            textured,
            positions,
            config: *config,
        })
    }

    /// Surface point and normal (not normalised: [`TexelPlane::at`]) behind island
    /// texel `j` of row `y`.
    fn texel(&self, y: usize, j: usize) -> ([f32; 3], [f32; 3]) {
        let plane = &self.planes[self.map.triangle[j] as usize];
        plane.at(usize::from(self.map.col[j]), y)
    }

    /// Per atlas triangle, the size of one texel in the photo of `view`, pixels: the
    /// square root of projected area over UV area in texels (0 if not projectable).
    fn footprints(&self, view: &View) -> Vec<f32> {
        let n2 = f64::from(self.config.size).powi(2);
        let area = |a: [f64; 2], b: [f64; 2], c: [f64; 2]| {
            ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])).abs() / 2.0
        };
        (0..self.atlas.triangles.len())
            .map(|t| {
                let uv = self.atlas.triangles[t].map(|v| {
                    let [u, w] = self.atlas.uvs[v as usize];
                    [f64::from(u), f64::from(w)]
                });
                let uv_area = area(uv[0], uv[1], uv[2]) * n2;
                let corners = self.surface.corners[t];
                let projected: Option<Vec<[f64; 2]>> = corners
                    .iter()
                    .map(|&p| {
                        view.project(&self.positions[p as usize])
                            .map(|(x, _)| [x.x, x.y])
                    })
                    .collect();
                match projected {
                    Some(s) if uv_area > 0.0 => (area(s[0], s[1], s[2]) / uv_area).sqrt() as f32,
                    _ => 0.0,
                }
            })
            .collect()
    }

    /// The head's size in the photo of `geo`, pixels: its extent as projected at the
    /// depth of its centre (0 if the centre is not in front of the camera).
    fn size_px(&self, geo: &ViewGeometry<'_>) -> f64 {
        let depth = geo.camera.to_camera(&self.surface.centre).z;
        if depth > 0.0 {
            self.surface.extent * geo.camera.focal_px / depth
        } else {
            0.0
        }
    }

    /// Makes the pixels of `visibility` that lie within `outline` pixels of a pixel
    /// showing nothing (the background), or within `parts` pixels of one showing a
    /// triangle that is not textured (eyes, teeth), never visible; and so everything
    /// outside the drawn rectangle, which shows nothing.
    fn distrust_edges(
        &self,
        visibility: &mut VisibilityMap,
        depth: &DepthRaster,
        outline: f32,
        parts: f32,
    ) {
        let (w, h) = (depth.w as usize, depth.h as usize);
        // The pixels within `margin` of an edge pixel (None without a margin, or with
        // nothing drawn, where the rectangle is empty): the outline's edge pixels show
        // nothing, the parts' show a triangle that is not skin. The two are
        // independent, so they are taken side by side.
        let near = |margin: f32, background: bool| -> Option<Vec<u64>> {
            if margin <= 0.0 || w == 0 {
                return None;
            }
            let edge = |i: usize| match depth.triangle[i] {
                Raster::EMPTY => background,
                t => !background && self.textured.get(t as usize) != Some(&true),
            };
            Some(grid::near_sources(w, h, edge, margin))
        };
        let (to_outline, to_parts) = rayon::join(|| near(outline, true), || near(parts, false));
        // The map covers the z-buffer's rectangle, pixel for pixel; the masks' rows are
        // whole words.
        let words = w.div_ceil(64);
        for near in [to_outline, to_parts].into_iter().flatten() {
            for (row, bits) in visibility.limit.chunks_mut(w).zip(near.chunks(words)) {
                for (k, &word) in bits.iter().enumerate() {
                    let mut word = word;
                    while word != 0 {
                        row[64 * k + word.trailing_zeros() as usize] = 0.0;
                        word &= word - 1;
                    }
                }
            }
        }
        if outline > 0.0 {
            visibility.outside_visible = false;
        }
    }

    /// Per view: the visibility limits of its z-buffer (with the margins), at the
    /// photo's resolution; shared by both resolutions of the fusion.
    fn depth_maps(&self) -> Result<Vec<VisibilityMap>, TextureError> {
        let tolerance = DEPTH_TOLERANCE * self.surface.extent;
        self.views
            .par_iter()
            .map(|geo| {
                let view = geo.raster_view();
                let size = self.size_px(geo);
                let outline = (self.config.outline_margin * size) as f32;
                let parts = (self.config.parts_margin * size) as f32;
                let margins = outline > 0.0 || parts > 0.0;
                let depth = raster::rasterize_depth(
                    self.positions,
                    &self.occluders,
                    &view,
                    self.one_sided,
                    margins,
                )?;
                let mut visibility = depth.visibility(tolerance);
                if margins {
                    self.distrust_edges(&mut visibility, &depth, outline, parts);
                }
                Ok(visibility)
            })
            .collect()
    }

    /// Per raster triangle and view (`K` entries per triangle): whether the triangle
    /// faces away from the camera everywhere. Over the triangle, n·(C − p) with n and p
    /// interpolated from the corners is Σᵢⱼ bᵢ bⱼ Nᵢ·(C − Pⱼ) (barycentrics b ≥ 0): not
    /// positive anywhere if no term is positive.
    fn back_faces(&self) -> Vec<bool> {
        self.map
            .raster
            .par_iter()
            .flat_map_iter(|&(t, _)| {
                let corners = self.surface.corners[t as usize].map(|p| p as usize);
                self.views.iter().map(move |geo| {
                    let centre = geo.camera.centre();
                    corners.iter().all(|&i| {
                        corners.iter().all(|&j| {
                            self.surface.normals[i].dot(&(centre - self.positions[j])) <= 0.0
                        })
                    })
                })
            })
            .collect()
    }

    /// Where island texel `j` of row `y` (point `p`, normal `n`) is valid in view `k`:
    /// its look, if it faces the camera closely enough, projects inside the photo and
    /// passes the z-buffer test of `map`.
    // Inlined into both of its loops: left to itself the compiler calls it out of line
    // (about 1.5% more instructions per fusion, counted with cachegrind).
    #[inline(always)]
    fn valid_look(&self, k: usize, p: [f32; 3], n: [f32; 3], map: &VisibilityMap) -> Option<Look> {
        let geo = &self.views[k];
        let look = geo.look(p, n)?;
        let [rx, ry] = look.raster_pixel;
        (look.certainty >= geo.min_certainty && map.is_visible(rx, ry, look.depth)).then_some(look)
    }

    /// Per island texel and view (`K` entries per texel), the quantised `c^β` of the
    /// positional certainty (`c^β · 65535`, at least 1 where the view is valid; 0: not
    /// valid) and the view's colour there (0 where not valid), and each view's valid
    /// count.
    fn visibility(&self, maps: &[VisibilityMap]) -> Visibility {
        let k_views = self.views.len();
        let back = self.back_faces();
        let mut valid = vec![0u16; self.map.len() * k_views];
        let mut colours = vec![[0.0f32; 3]; self.map.len() * k_views];
        let partial: Vec<Vec<usize>> = split_rows(self.map, &mut valid, CHUNK_ROWS, k_views)
            .into_par_iter()
            .zip(split_rows(self.map, &mut colours, CHUNK_ROWS, k_views))
            .map(|((y0, valid), (_, colours))| {
                let mut counts = vec![0usize; k_views];
                let base = self.map.row_start[y0] as usize;
                let y1 = (y0 + CHUNK_ROWS).min(self.map.size);
                for y in y0..y1 {
                    for j in self.map.row(y) {
                        let (p, n) = self.texel(y, j);
                        let flags = &mut valid[(j - base) * k_views..][..k_views];
                        let colours = &mut colours[(j - base) * k_views..][..k_views];
                        let back = &back[self.map.triangle[j] as usize * k_views..][..k_views];
                        for k in 0..k_views {
                            if back[k] {
                                continue;
                            }
                            if let Some(look) = self.valid_look(k, p, n, &maps[k]) {
                                let geo = &self.views[k];
                                flags[k] = quantise(pow_beta(look.certainty.min(1.0), geo.beta));
                                colours[k] = geo.sample(look.pixel);
                                counts[k] += 1;
                            }
                        }
                    }
                }
                counts
            })
            .collect();
        let mut counts = vec![0usize; k_views];
        for p in partial {
            for (c, q) in counts.iter_mut().zip(p) {
                *c += q;
            }
        }
        Visibility {
            certainty: valid,
            colours,
            valid_texels: counts,
        }
    }

    /// The quantised feather of every view (`F · 65535`, at least 1 where valid; 0: not
    /// valid), per island texel. The chamfer distance is taken over bands of rows, each
    /// with the rows within the feather width above and below it: a distance below the
    /// feather width is reached within them, and larger ones all give `F = 1`.
    fn feathers(&self, valid: &[u16]) -> Vec<Vec<u16>> {
        let k_views = self.views.len();
        let len = self.map.len();
        let d_f = self.config.feather_texels;
        let mut feathers = vec![vec![0u16; len]; k_views];
        let halo = d_f.ceil() as usize + 1;
        let n = self.map.size;
        let jobs: Vec<(usize, usize, &mut [u16])> = feathers
            .iter_mut()
            .enumerate()
            .flat_map(|(k, f)| {
                split_rows(self.map, f, FEATHER_ROWS, 1)
                    .into_iter()
                    .map(move |(y0, piece)| (k, y0, piece))
            })
            .collect();
        jobs.into_par_iter().for_each_init(
            || (Vec::new(), Vec::new()),
            |(d, scratch), (k, y0, out)| {
                let y1 = (y0 + FEATHER_ROWS).min(n);
                let base = self.map.row_start[y0] as usize;
                let end = self.map.row_start[y1] as usize;
                let is_valid = |j: usize| valid[j * k_views + k] != 0;
                if !(base..end).any(is_valid) {
                    return;
                }
                if d_f <= 0.0 {
                    for j in base..end {
                        if is_valid(j) {
                            out[j - base] = u16::MAX;
                        }
                    }
                    return;
                }
                let (w0, w1) = (y0.saturating_sub(halo), (y1 + halo).min(n));
                // Columns: all with wrapping; else those within the halo of the band's valid
                // texels (a nearer source lies within them).
                let (x0, x1) = if self.grid.wrap_x {
                    (0, n)
                } else {
                    let cols = (base..end)
                        .filter(|&j| is_valid(j))
                        .map(|j| self.map.col[j]);
                    let (lo, hi) = cols.fold((u16::MAX, 0), |(lo, hi), x| (lo.min(x), hi.max(x)));
                    let (lo, hi) = (usize::from(lo), usize::from(hi));
                    (lo.saturating_sub(halo), (hi + halo + 1).min(n))
                };
                let ww = x1 - x0;
                d.clear();
                d.resize((w1 - w0) * ww, f32::INFINITY);
                for y in w0..w1 {
                    let row = &mut d[(y - w0) * ww..][..ww];
                    for j in self.map.row(y) {
                        let x = usize::from(self.map.col[j]);
                        if (x0..x1).contains(&x) && !is_valid(j) {
                            row[x - x0] = 0.0;
                        }
                    }
                }
                let window = Grid {
                    width: ww,
                    height: w1 - w0,
                    wrap_x: self.grid.wrap_x,
                };
                grid::chamfer_in_place(window, d, halo, scratch);
                for y in y0..y1 {
                    let row = &d[(y - w0) * ww..][..ww];
                    for j in self.map.row(y) {
                        if !is_valid(j) {
                            continue;
                        }
                        let x = usize::from(self.map.col[j]) - x0;
                        let t = (row[x] / d_f).clamp(0.0, 1.0);
                        let f = t * t * (3.0 - 2.0 * t);
                        out[j - base] = quantise(f);
                    }
                }
            },
        );
        feathers
    }

    /// The same fusion on the texels `map` of the smaller texture of [`coarse_size`], on
    /// the same surface, views and cameras: the feather width in texels and the number
    /// of bands scaled down with the size (by 2: one band fewer; by 4: two).
    fn coarse_fusion(&self, map: &'a TexelMap) -> Fusion<'a> {
        let size = coarse_size(self.config.size);
        let factor = self.config.size / size;
        let config = TextureConfig {
            size,
            feather_texels: self.config.feather_texels / factor as f32,
            bands: Some(self.config.bands().saturating_sub(factor.ilog2()).max(1)),
            ..self.config
        };
        debug_assert_eq!(map.size, size as usize);
        let (grid, planes) = texels(map, self.atlas, &self.surface);
        Fusion {
            atlas: self.atlas,
            map,
            grid,
            surface: self.surface.clone(),
            planes,
            views: self.views.clone(),
            names: self.names.clone(),
            occluders: Vec::new(), // the z-buffers are the full fusion's
            one_sided: self.one_sided,
            textured: Vec::new(),
            positions: self.positions,
            config,
        }
    }

    /// The fusion in two resolutions. The multiband blend runs on a smaller texture
    /// ([`coarse_size`], [`Fusion::coarse`]); the full-size texture is the plain weighted
    /// blend of the photos at full resolution plus the coarse blend's difference to its
    /// own plain blend, upsampled ([`Fusion::fine`]).
    /// `coarse` holds the texels of the smaller texture.
    pub(super) fn run(self, coarse: &'a TexelMap) -> Result<Fused, TextureError> {
        let maps = self.depth_maps()?;
        let coarse = self.coarse_fusion(coarse).coarse(&maps)?;
        self.fine(&maps, coarse)
    }

    /// Steps 2–6 of the module documentation on this fusion's texture: valid texels,
    /// feathers, gains, the multiband blend and its plain counterpart, and push-pull.
    fn coarse(self, maps: &[VisibilityMap]) -> Result<Coarse, TextureError> {
        let k_views = self.views.len();
        let len = self.grid.len();
        let n = self.map.size;

        let Visibility {
            certainty,
            colours,
            valid_texels,
        } = self.visibility(maps);
        let feathers = self.feathers(&certainty);
        // The feathers, dense and interleaved, for the full-size pass to interpolate.
        let groups = k_views.div_ceil(FEATHER_LANES);
        let mut dense = vec![[0u16; FEATHER_LANES]; len * groups];
        dense
            .par_chunks_mut(n * groups)
            .enumerate()
            .for_each(|(y, row)| {
                for j in self.map.row(y) {
                    let x = usize::from(self.map.col[j]);
                    for (k, f) in feathers.iter().enumerate() {
                        row[x * groups + k / FEATHER_LANES][k % FEATHER_LANES] = f[j];
                    }
                }
            });

        // Per texel, all views at once: whether it is seen, each view's share of its
        // summed weight (the blend needs only that: the share replaces the feather in
        // each view's buffer, still 0 exactly where the view is not valid, so the
        // certainties can go before the blend's buffers come) and, from the colours the
        // visibility pass sampled, the overlaps for the gains. Chunks of rows in
        // parallel, their sums reduced in row order.
        let mut shares = feathers;
        let mut seen = vec![false; self.map.len()];
        let gain_compensation = self.config.gain_compensation;
        // The overlaps for the gains are taken on a lattice of at most 512² texels.
        let lattice = (n / GAIN_LATTICE).max(1);
        let mut view_pieces: Vec<_> = shares
            .iter_mut()
            .map(|s| split_rows(self.map, s, CHUNK_ROWS, 1).into_iter())
            .collect();
        let jobs: Vec<SharesJob<'_>> = split_rows(self.map, &mut seen, CHUNK_ROWS, 1)
            .into_iter()
            .map(|(y0, seen)| {
                let views = view_pieces
                    .iter_mut()
                    .filter_map(|pieces| pieces.next().map(|(_, piece)| piece))
                    .collect();
                (y0, seen, views)
            })
            .collect();
        let partial: Vec<(usize, Option<gain::Overlaps>)> = jobs
            .into_par_iter()
            .map(|(y0, seen, mut codes)| {
                let base = self.map.row_start[y0] as usize;
                let mut seen_texels = 0;
                let mut overlaps = gain_compensation.then(|| gain::Overlaps::new(k_views));
                let mut samples: Vec<(usize, f32, [f32; 3])> = Vec::with_capacity(k_views);
                for y in y0..(y0 + CHUNK_ROWS).min(n) {
                    let lattice_row = gain_compensation && y % lattice == 0;
                    for j in self.map.row(y) {
                        samples.clear();
                        let local = j - base;
                        let x = usize::from(self.map.col[j]);
                        let on_lattice = lattice_row && x % lattice == 0;
                        for k in 0..k_views {
                            let f = codes[k][local];
                            if f == 0 {
                                continue;
                            }
                            let colour = colours[j * k_views + k];
                            samples.push((k, weight(certainty[j * k_views + k], f), colour));
                        }
                        let total: f32 = samples.iter().map(|s| s.1).sum();
                        if total < HOLE_WEIGHT {
                            for s in &samples {
                                codes[s.0][local] = quantise_share(0.0);
                            }
                            continue;
                        }
                        seen[local] = true;
                        seen_texels += 1;
                        for s in &samples {
                            codes[s.0][local] = quantise_share(s.1 / total);
                        }
                        if let (true, Some(overlaps)) = (on_lattice, &mut overlaps) {
                            for (a, sa) in samples.iter().enumerate() {
                                for sb in &samples[a + 1..] {
                                    let w = f64::from(sa.1.min(sb.1));
                                    overlaps.add(sa.0, sb.0, w, sa.2, sb.2);
                                }
                            }
                        }
                    }
                }
                (seen_texels, overlaps)
            })
            .collect();
        drop(certainty);
        let mut overlaps = gain::Overlaps::new(k_views);
        let mut seen_texels = 0usize;
        for (s, o) in &partial {
            seen_texels += s;
            if let Some(o) = o {
                overlaps.merge(o);
            }
        }
        drop(partial);
        let gains = if self.config.gain_compensation && seen_texels > 0 {
            overlaps.gains()
        } else {
            vec![[1.0; 3]; k_views]
        };

        // Multiband blend, one view at a time (each view's texels in parallel), and the
        // plain weighted blend beside it.
        let mut blend = Blend::new(self.grid, self.map.len(), self.config.bands());
        let mut plain = vec![[0.0f32; 3]; self.map.len()];
        for k in 0..k_views {
            if valid_texels[k] == 0 {
                continue;
            }
            let (gain, share) = (gains[k], &shares[k]);
            blend
                .view
                .par_iter_mut()
                .zip(plain.par_iter_mut())
                .zip(share.par_iter().zip(colours.par_chunks(k_views)))
                .for_each(|((cur, plain), (&q, s))| {
                    if q == 0 {
                        return;
                    }
                    let colour: [f32; 3] = std::array::from_fn(|c| s[k][c] * gain[c]);
                    let weight = share_of(q);
                    *cur = [colour[0], colour[1], colour[2], weight];
                    for c in 0..3 {
                        plain[c] += weight * colour[c];
                    }
                });
            blend.add(self.map, share);
        }
        drop((shares, colours));
        let mut texture = blend.collapse(self.map, &seen);

        // The correction, multiband minus plain, and both filled by push-pull.
        let mut correction = vec![[0.0f32; 3]; len];
        let mut known = vec![false; len];
        for y in 0..n {
            for j in self.map.row(y) {
                if seen[j] {
                    let i = self.map.index(y, j);
                    known[i] = true;
                    // The shares of a seen texel sum to 1 up to their quantisation.
                    correction[i] = std::array::from_fn(|c| texture[i][c] - plain[j][c]);
                }
            }
        }
        drop((plain, seen));
        grid::push_pull(self.grid, &mut correction, &known);
        grid::push_pull(self.grid, &mut texture, &known);
        Ok(Coarse {
            grid: self.grid,
            feathers: dense,
            correction,
            texture,
            gains,
        })
    }

    /// The full-size texture (steps 2, 3, 6 at full resolution): per texel the plain
    /// blend `Σ w_k T_k / Σ w_k` of the valid views, with `w_k = c_k^β · F̂_k` where the
    /// feather `F̂_k` is interpolated from the coarse fusion's, plus that fusion's
    /// correction (multiband minus plain), interpolated; holes and everything outside the
    /// islands take the coarse texture, interpolated; then the gutter is dilated.
    ///
    /// Why this is the multiband blend: its finest band is `Σ w_k (T_k − E G_k) / Σ w_k`
    /// with `G_k` the view's next Gaussian level and `E` the expansion, so the blend is
    /// `Σ w_k T_k / Σ w_k − Σ w_k E G_k / Σ w_k + E(coarser bands)`; a half-size fusion
    /// gives the last two terms as its blend minus its own plain blend of the `G_k`
    /// (with the shares interpolated in place of the full ones: the feathers make them
    /// smooth over `d_f` texels). A quarter-size one is the same step taken twice: the
    /// half-size blend is its plain blend plus the quarter-size correction, so the two
    /// finest bands are blended with the full-size weights. With one view everywhere the
    /// correction is 0 and the texture is the view's.
    fn fine(self, maps: &[VisibilityMap], coarse: Coarse) -> Result<Fused, TextureError> {
        let k_views = self.views.len();
        let len = self.grid.len();
        let n = self.map.size;
        let footprints: Vec<Vec<f32>> = self
            .views
            .par_iter()
            .map(|geo| self.footprints(&geo.raster_view()))
            .collect();
        let gains = &coarse.gains;
        let mut texture = vec![[0.0f32; 3]; len];
        let mut dominant: Vec<Option<u8>> = vec![None; len];
        // Whether each texel lies in a UV island, for the gutter.
        let mut in_island = vec![false; len];
        let rows = n * CHUNK_ROWS;
        let groups = k_views.div_ceil(FEATHER_LANES);
        // The coarse grid's taps at each full-size texel centre, per column and row.
        let col_taps = grid::Taps::upsampling(coarse.grid, n, true);
        let row_taps = grid::Taps::upsampling(coarse.grid, n, false);
        let partial: Vec<FineSums> = texture
            .par_chunks_mut(rows)
            .zip(dominant.par_chunks_mut(rows))
            .zip(in_island.par_chunks_mut(rows))
            .enumerate()
            .map(|(c, ((texture, dominant), in_island))| {
                let mut sums = FineSums::new(k_views);
                let mut samples: Vec<(usize, f32, [f32; 3])> = Vec::with_capacity(k_views);
                // The coarse grids' rows above and below this row, mixed for it.
                let (mut feathers_row, mut correction_row, mut texture_row) =
                    (Vec::new(), Vec::new(), Vec::new());
                let cw = coarse.grid.width;
                let y0 = c * CHUNK_ROWS;
                for (dy, ((row, dominant), in_island)) in texture
                    .chunks_mut(n)
                    .zip(dominant.chunks_mut(n))
                    .zip(in_island.chunks_mut(n))
                    .enumerate()
                {
                    let y = y0 + dy;
                    let ty = row_taps[y];
                    grid::mix_rows(cw, &coarse.feathers, groups, ty, &mut feathers_row);
                    grid::mix_rows(cw, &coarse.correction, 1, ty, &mut correction_row);
                    grid::mix_rows(cw, &coarse.texture, 1, ty, &mut texture_row);
                    let mut island = self.map.row(y).peekable();
                    for (x, out) in row.iter_mut().enumerate() {
                        let tx = col_taps[x];
                        let j = match island.peek() {
                            Some(&j) if usize::from(self.map.col[j]) == x => j,
                            _ => {
                                *out = tx.mix(&texture_row, 1, 0);
                                continue;
                            }
                        };
                        island.next();
                        in_island[x] = true;
                        let mut texel = None;
                        let t = self.map.atlas_triangle(j) as usize;
                        samples.clear();
                        for g in 0..groups {
                            // The views' interpolated feathers first: where a view's is
                            // 0, it has no weight, and its look is not needed.
                            let feathers = tx.mix(&feathers_row, groups, g);
                            // One bit per view with weight (a lane past the last view
                            // has none), without a branch per lane.
                            let present = (k_views - g * FEATHER_LANES).min(FEATHER_LANES);
                            let mut weighted = feathers
                                .iter()
                                .enumerate()
                                .fold(0u32, |m, (l, &f)| m | (u32::from(f > 0.0) << l))
                                & ((1 << present) - 1);
                            while weighted != 0 {
                                let l = weighted.trailing_zeros() as usize;
                                weighted &= weighted - 1;
                                let (k, feather) = (g * FEATHER_LANES + l, feathers[l]);
                                let (p, nrm) = *texel.get_or_insert_with(|| self.texel(y, j));
                                let Some(look) = self.valid_look(k, p, nrm, &maps[k]) else {
                                    continue;
                                };
                                let geo = &self.views[k];
                                let cb = pow_beta(look.certainty.min(1.0), geo.beta);
                                let w = cb * feather / 65535.0;
                                if w > 0.0 {
                                    let s = &mut sums.views[k];
                                    s.valid_texels += 1;
                                    s.fp_sum += f64::from(cb) * f64::from(footprints[k][t]);
                                    s.fp_weight += f64::from(cb);
                                    let c = geo.sample(look.pixel);
                                    samples.push((
                                        k,
                                        w,
                                        std::array::from_fn(|i| c[i] * gains[k][i]),
                                    ));
                                }
                            }
                        }
                        let total: f32 = samples.iter().map(|s| s.1).sum();
                        if total < HOLE_WEIGHT {
                            *out = tx.mix(&texture_row, 1, 0);
                            continue;
                        }
                        sums.seen_texels += 1;
                        let correction = tx.mix(&correction_row, 1, 0);
                        let mut colour = [0.0f32; 3];
                        let mut best = 0;
                        for (b, s) in samples.iter().enumerate() {
                            let share = s.1 / total;
                            sums.share[s.0] += f64::from(share);
                            for (o, v) in colour.iter_mut().zip(s.2) {
                                *o += share * v;
                            }
                            if s.1 > samples[best].1 {
                                best = b;
                            }
                        }
                        let k_best = samples[best].0;
                        dominant[x] = Some(k_best as u8); // k < MAX_VIEWS = 255
                        sums.dominant_texels[k_best] += 1;
                        *out = std::array::from_fn(|c| (colour[c] + correction[c]).max(0.0));
                    }
                }
                sums
            })
            .collect();
        drop(coarse.feathers);
        drop(coarse.correction);
        let mut sums = FineSums::new(k_views);
        for p in &partial {
            sums.seen_texels += p.seen_texels;
            for k in 0..k_views {
                sums.share[k] += p.share[k];
                sums.dominant_texels[k] += p.dominant_texels[k];
                let (s, q) = (&mut sums.views[k], &p.views[k]);
                s.valid_texels += q.valid_texels;
                s.fp_sum += q.fp_sum;
                s.fp_weight += q.fp_weight;
            }
        }
        drop(partial);
        if sums.seen_texels == 0 {
            return Err(TextureError::NothingSeen);
        }

        // The gutter.
        grid::dilate(self.grid, &mut texture, &in_island, self.config.dilate());
        drop(in_island);

        // Provenance and warnings.
        let island_texels = self.map.len();
        let seen_texels = sums.seen_texels;
        let mut warnings = Vec::new();
        let overlap = self.map.uv_area_texels - island_texels as f64;
        if overlap > (0.01 * self.map.uv_area_texels).max(64.0) {
            warnings.push(TextureWarning::UvOverlap {
                texels: overlap.round() as usize,
            });
        }
        let mut contributions = Vec::with_capacity(k_views);
        for (k, (v, g)) in sums.views.iter().zip(gains).enumerate() {
            let name = self.names[k].to_string();
            let share = sums.share[k] / seen_texels as f64;
            let footprint_px = if v.fp_weight > 0.0 {
                v.fp_sum / v.fp_weight
            } else {
                0.0
            };
            if v.valid_texels == 0 || share < NO_CONTRIBUTION_SHARE {
                warnings.push(TextureWarning::NoContribution {
                    view: k,
                    name: name.clone(),
                });
            } else if footprint_px < UNDERSAMPLED_PX {
                warnings.push(TextureWarning::Undersampled {
                    view: k,
                    name: name.clone(),
                    footprint_px,
                });
            }
            let g = *g;
            if g.iter()
                .any(|&g| !(PLAUSIBLE_GAIN.0..=PLAUSIBLE_GAIN.1).contains(&g))
            {
                warnings.push(TextureWarning::ExtremeGain {
                    view: k,
                    name: name.clone(),
                    gain: g,
                });
            }
            contributions.push(ViewContribution {
                name,
                valid_texels: v.valid_texels,
                dominant_texels: sums.dominant_texels[k],
                share,
                gain: g,
                texel_footprint_px: footprint_px,
            });
        }
        let island_share = island_texels as f64 / len as f64;
        let seen_share = seen_texels as f64 / island_texels.max(1) as f64;
        let size = self.config.size;
        Ok(Fused {
            texture: LinearRgb {
                width: size,
                height: size,
                pixels: texture,
            },
            atlas: self.atlas.clone(),
            provenance: Provenance {
                views: contributions,
                island_share,
                seen_share,
                filled_share: 1.0 - seen_share,
                dominant,
            },
            warnings,
        })
    }
}

/// What the coarse fusion's visibility pass finds ([`Fusion::visibility`]).
struct Visibility {
    /// Per island texel and view, the quantised `c^β` (0: not valid).
    certainty: Vec<u16>,
    /// Per island texel and view, the photo's colour (0 where not valid).
    colours: Vec<[f32; 3]>,
    /// Per view, its valid texels.
    valid_texels: Vec<usize>,
}

/// What the coarse fusion hands to the full-size pass, on dense grids of the coarse
/// texture's size.
struct Coarse {
    grid: Grid,
    /// Per texel, every view's feather code (0 where it is not valid), in groups of
    /// [`FEATHER_LANES`] views: `⌈K / 8⌉` groups per texel.
    feathers: Vec<[u16; FEATHER_LANES]>,
    /// The multiband blend minus the plain weighted blend, push-pull filled.
    correction: Vec<[f32; 3]>,
    /// The multiband blend, push-pull filled.
    texture: Vec<[f32; 3]>,
    /// Per view and channel.
    gains: Vec<[f32; 3]>,
}

/// What the full-size pass sums over one chunk of rows.
struct FineSums {
    views: Vec<ViewStats>,
    share: Vec<f64>,
    dominant_texels: Vec<usize>,
    seen_texels: usize,
}

impl FineSums {
    fn new(views: usize) -> FineSums {
        FineSums {
            views: vec![ViewStats::default(); views],
            share: vec![0.0; views],
            dominant_texels: vec![0; views],
            seen_texels: 0,
        }
    }
}

/// [`grid::reduce_line`] for the coarse texels `c0..=c1` only, whose taps read fine
/// texels `f0..f1` (clamped columns, no wrapping).
fn reduce_span(
    grid: Grid,
    line: &[[f32; 5]],
    out: &mut [[f32; 5]],
    c0: usize,
    c1: usize,
    f0: usize,
    f1: usize,
) {
    for (x, o) in out.iter_mut().enumerate().take(c1 + 1).skip(c0) {
        let mut acc = [0.0f32; 5];
        for (m, k) in KERNEL.iter().enumerate() {
            let i = grid.col(2 * x as isize + m as isize - 2);
            debug_assert!((f0..f1).contains(&i));
            let s = line[i];
            for c in 0..5 {
                acc[c] += k * s[c];
            }
        }
        *o = acc;
    }
}

/// The multiband blend in progress (Burt & Adelson 1983): per level, the weighted sum of
/// the views' Laplacian bands and the sum of their weights, accumulated one view at a
/// time, so only one view's pyramid exists at once.
///
/// A view's Gaussian pyramid is taken of its colour premultiplied by its valid mask
/// together with the mask (normalised convolution): level `l`'s colour is
/// `G_l = reduce^l(M·T) / reduce^l(M)`, defined wherever the view's weight pyramid is
/// non-zero, so the view needs no filling where it is not valid. The finest level lives
/// on the island texels only; the coarser levels are dense grids.
struct Blend {
    /// Level grids, finest first.
    grids: Vec<Grid>,
    /// Finest level, per island texel: weighted band sum (RGB) and weight sum.
    fine: Vec<[f32; 4]>,
    /// Coarser levels 1..: weighted band sum and weight sum per texel.
    coarse: Vec<Vec<[f32; 4]>>,
    /// The view being added, per island texel: gained colour and normalised weight
    /// (meaningful where the view is valid).
    view: Vec<[f32; 4]>,
    /// The view's coarser levels: premultiplied colour, mask and weight.
    levels: Vec<Vec<[f32; 5]>>,
    /// The view's coarser levels' colours `G_l`.
    colours: Vec<Vec<[f32; 3]>>,
    /// Scratch rows of the reduce.
    rows: Vec<[f32; 5]>,
}

impl Blend {
    fn new(grid: Grid, island: usize, bands: u32) -> Blend {
        let mut grids = vec![grid];
        for _ in 1..bands.max(1) {
            let g = grids.last().copied().unwrap_or(grid).half();
            grids.push(g);
        }
        let coarse = grids[1..].iter().map(|g| vec![[0.0; 4]; g.len()]).collect();
        Blend {
            fine: vec![[0.0; 4]; island],
            coarse,
            view: vec![[0.0; 4]; island],
            levels: vec![Vec::new(); grids.len() - 1],
            colours: vec![Vec::new(); grids.len() - 1],
            rows: Vec::new(),
            grids,
        }
    }

    /// Adds the view held in `self.view`, valid where `feather` is non-zero.
    fn add(&mut self, map: &TexelMap, feather: &[u16]) {
        let top = self.grids.len() - 1;
        let view = &self.view;
        if top == 0 {
            self.fine
                .par_iter_mut()
                .zip(view.par_iter().zip(feather.par_iter()))
                .for_each(|(acc, (v, &f))| {
                    if f != 0 && v[3] != 0.0 {
                        for c in 0..3 {
                            acc[c] += v[3] * v[c];
                        }
                        acc[3] += v[3];
                    }
                });
            return;
        }
        // Level 1 straight from the island texels: the vertical filter first (scattering
        // the valid texels of the five rows), then the horizontal one.
        let fine_grid = self.grids[0];
        let g1 = self.grids[1];
        let n = fine_grid.width;
        let level1 = &mut self.levels[0];
        level1.resize(g1.len(), [0.0; 5]);
        level1.par_chunks_mut(g1.width).enumerate().for_each_init(
            Vec::new,
            |line: &mut Vec<[f32; 5]>, (cy, out)| {
                // `line` is all zero between calls.
                line.resize(n, [0.0; 5]);
                let (mut lo, mut hi) = (usize::MAX, 0usize);
                for (m, km) in KERNEL.iter().enumerate() {
                    let y = fine_grid.row(2 * cy as isize + m as isize - 2);
                    for j in map.row(y) {
                        if feather[j] == 0 {
                            continue;
                        }
                        let v = view[j];
                        let x = usize::from(map.col[j]);
                        let o = &mut line[x];
                        for c in 0..3 {
                            o[c] += km * v[c];
                        }
                        o[3] += km;
                        o[4] += km * v[3];
                        lo = lo.min(x);
                        hi = hi.max(x);
                    }
                }
                if lo > hi {
                    out.fill([0.0; 5]);
                    return;
                }
                if fine_grid.wrap_x {
                    grid::reduce_line(fine_grid, line, out);
                } else {
                    // Coarse texels whose taps (2x − 2 ..= 2x + 2, clamped) reach the
                    // touched texels lo..=hi; the others are zero.
                    let (c0, c1) = (lo.saturating_sub(2) / 2, ((hi + 2) / 2).min(out.len() - 1));
                    out.fill([0.0; 5]);
                    let f0 = (2 * c0).saturating_sub(2);
                    let f1 = (2 * c1 + 3).min(n);
                    reduce_span(fine_grid, line, out, c0, c1, f0, f1);
                }
                line[lo..=hi].fill([0.0; 5]);
            },
        );
        for l in 1..top {
            let (done, rest) = self.levels.split_at_mut(l);
            grid::reduce_into(self.grids[l], &done[l - 1], &mut self.rows, &mut rest[0]);
        }
        for (colours, level) in self.colours.iter_mut().zip(&self.levels) {
            colours.resize(level.len(), [0.0; 3]);
            colours
                .par_iter_mut()
                .zip(level.par_iter())
                .for_each(|(g, v)| {
                    *g = if v[3] > 0.0 {
                        let s = 1.0 / v[3];
                        [v[0] * s, v[1] * s, v[2] * s]
                    } else {
                        [0.0; 3]
                    };
                });
        }
        // The finest band, T − expand(G_1), on the valid texels.
        let g1_colours = &self.colours[0];
        split_rows(map, &mut self.fine, CHUNK_ROWS, 1)
            .into_par_iter()
            .for_each(|(y0, acc)| {
                let base = map.row_start[y0] as usize;
                for y in y0..(y0 + CHUNK_ROWS).min(map.size) {
                    for j in map.row(y) {
                        let v = view[j];
                        if feather[j] == 0 || v[3] == 0.0 {
                            continue;
                        }
                        let up = grid::expand_at(g1, g1_colours, usize::from(map.col[j]), y);
                        let a = &mut acc[j - base];
                        for c in 0..3 {
                            a[c] += v[3] * (v[c] - up[c]);
                        }
                        a[3] += v[3];
                    }
                }
            });
        // The coarser bands, G_l − expand(G_{l+1}), and the residual.
        for l in 1..=top {
            let g = self.grids[l];
            let fw = g.width;
            let level = &self.levels[l - 1];
            let colours = &self.colours[l - 1];
            let acc = &mut self.coarse[l - 1];
            if l < top {
                grid::expand_rows(
                    self.grids[l + 1],
                    &self.colours[l],
                    g,
                    acc.par_chunks_mut(fw),
                    |y, up, acc| {
                        let (lv, gc) = (&level[y * fw..], &colours[y * fw..]);
                        for x in 0..fw {
                            let a = lv[x][4];
                            if a != 0.0 {
                                for c in 0..3 {
                                    acc[x][c] += a * (gc[x][c] - up[x][c]);
                                }
                                acc[x][3] += a;
                            }
                        }
                    },
                );
            } else {
                acc.par_iter_mut()
                    .zip(level.par_iter().zip(colours.par_iter()))
                    .for_each(|(acc, (lv, gc))| {
                        let a = lv[4];
                        if a != 0.0 {
                            for c in 0..3 {
                                acc[c] += a * gc[c];
                            }
                            acc[3] += a;
                        }
                    });
            }
        }
    }

    /// Divides each band by its weight (0 where no view has weight) and collapses the
    /// pyramid; returns the full texture, set on the `seen` island texels (the others
    /// are 0), clamped to non-negative values.
    fn collapse(self, map: &TexelMap, seen: &[bool]) -> Vec<[f32; 3]> {
        fn band(v: [f32; 4]) -> [f32; 3] {
            if v[3] > 1e-12 {
                let s = 1.0 / v[3];
                [v[0] * s, v[1] * s, v[2] * s]
            } else {
                [0.0; 3]
            }
        }
        let top = self.grids.len() - 1;
        let mut coarse = self.coarse;
        // The collapsed coarser levels, from the residual up to level 1.
        let mut up: Option<Vec<[f32; 3]>> = None;
        for l in (1..=top).rev() {
            let acc = std::mem::take(&mut coarse[l - 1]);
            let g = self.grids[l];
            let mut out: Vec<[f32; 3]> = acc.par_iter().map(|&v| band(v)).collect();
            if let Some(prev) = &up {
                let fw = g.width;
                grid::expand_rows(
                    self.grids[l + 1],
                    prev,
                    g,
                    out.par_chunks_mut(fw),
                    |_, e, out| {
                        for x in 0..fw {
                            for c in 0..3 {
                                out[x][c] += e[x][c];
                            }
                        }
                    },
                );
            }
            up = Some(out);
        }
        let n = map.size;
        let mut texture = vec![[0.0f32; 3]; n * n];
        let fine = &self.fine;
        let g1 = self.grids.get(1).copied();
        texture.par_chunks_mut(n).enumerate().for_each(|(y, row)| {
            for j in map.row(y) {
                if !seen[j] {
                    continue;
                }
                let x = usize::from(map.col[j]);
                let mut v = band(fine[j]);
                if let (Some(g1), Some(up)) = (g1, &up) {
                    let e = grid::expand_at(g1, up, x, y);
                    for c in 0..3 {
                        v[c] += e[c];
                    }
                }
                row[x] = v.map(|c| c.max(0.0));
            }
        });
        texture
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;

    /// A torus about the y axis (radii `big` and `small`, `n × m` quads), wound
    /// outwards: closed, and with lines of sight that leave it and enter it again.
    fn torus(big: f64, small: f64, n: u32, m: u32) -> (Vec<Point3<f64>>, Vec<[u32; 3]>) {
        let tau = std::f64::consts::TAU;
        let mut positions = Vec::new();
        for i in 0..n {
            for j in 0..m {
                let (u, v) = (
                    tau * f64::from(i) / f64::from(n),
                    tau * f64::from(j) / f64::from(m),
                );
                let r = big + small * v.cos();
                positions.push(Point3::new(r * u.cos(), small * v.sin(), r * u.sin()));
            }
        }
        let at = |i: u32, j: u32| (i % n) * m + j % m;
        let mut triangles = Vec::new();
        for i in 0..n {
            for j in 0..m {
                let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1));
                triangles.push([a, d, b]);
                triangles.push([b, d, c]);
            }
        }
        (positions, triangles)
    }

    #[test]
    fn one_sided_needs_consistent_outward_winding() {
        let (p, t) = torus(1.0, 0.4, 24, 12);
        assert!(one_sided(&p, &t));
        let inward: Vec<[u32; 3]> = t.iter().map(|&[a, b, c]| [a, c, b]).collect();
        assert!(!one_sided(&p, &inward), "wound inwards");
        let mut mixed = t.clone();
        mixed[7] = [mixed[7][0], mixed[7][2], mixed[7][1]];
        assert!(!one_sided(&p, &mixed), "one triangle flipped");
        let mut fin = t.clone();
        let [a, b, _] = t[0];
        fin.push([b, a, 5]);
        assert!(!one_sided(&p, &fin), "an edge shared by three triangles");
        // Open but consistent: a band of the torus is cut away.
        assert!(one_sided(&p, &t[24..]));
        assert!(!one_sided(&[], &[]));
    }

    /// On a closed surface wound outwards, the z-buffer without back faces is the
    /// two-sided one, bit for bit, even where a line of sight leaves the surface and
    /// enters it again (through the torus' hole).
    #[test]
    fn a_closed_surface_has_the_same_depth_without_back_faces() {
        let (p, t) = torus(1.0, 0.4, 48, 24);
        for (yaw, pitch) in [(0.0, 8.0), (33.0, 21.0), (71.0, -14.0), (200.0, 48.0)] {
            let camera = Camera::orbit(yaw, pitch, 4.3, 300.0, [160.5, 120.5]);
            let view = camera.raster_view(320, 240);
            let both = raster::rasterize_depth(&p, &t, &view, false, true).unwrap();
            let front = raster::rasterize_depth(&p, &t, &view, true, true).unwrap();
            assert_eq!(
                (both.x0, both.y0, both.w, both.h),
                (front.x0, front.y0, front.w, front.h)
            );
            let drawn = both.depth.iter().filter(|d| d.is_finite()).count();
            assert!(drawn > 10_000, "{drawn}");
            let same =
                |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
            assert!(same(&both.depth, &front.depth), "yaw {yaw}, pitch {pitch}");
            assert_eq!(both.triangle, front.triangle, "yaw {yaw}, pitch {pitch}");
        }
    }

    /// A `size × size` map whose every texel is an island texel.
    fn full_map(size: usize) -> TexelMap {
        TexelMap {
            size,
            row_start: (0..=size).map(|y| (y * size) as u32).collect(),
            col: (0..size * size).map(|i| (i % size) as u16).collect(),
            triangle: vec![0; size * size],
            raster: Vec::new(),
            uv_area_texels: (size * size) as f64,
        }
    }

    #[test]
    fn share_codes_are_never_zero_and_round_trip() {
        assert_eq!(quantise_share(0.0), 1);
        assert_eq!(quantise_share(1.0), u16::MAX);
        assert_eq!(quantise_share(f32::NAN), 1);
        assert_eq!(quantise_share(2.0), u16::MAX);
        for i in 0..=1000 {
            let s = i as f32 / 1000.0;
            assert!(
                (share_of(quantise_share(s)) - s).abs() <= 0.5 / 65534.0 + 1e-7,
                "{s}"
            );
        }
    }

    #[test]
    fn laplacian_collapse_reconstructs_one_view() {
        let n = 16;
        let map = full_map(n);
        let colour: Vec<[f32; 3]> = (0..n * n)
            .map(|i| [(i % 7) as f32, (i % 5) as f32 * 0.5, (i / 16) as f32])
            .collect();
        for wrap_x in [false, true] {
            let grid = Grid {
                width: n,
                height: n,
                wrap_x,
            };
            for bands in [1, 3] {
                let mut blend = Blend::new(grid, n * n, bands);
                for (v, c) in blend.view.iter_mut().zip(&colour) {
                    *v = [c[0], c[1], c[2], 1.0];
                }
                blend.add(&map, &vec![u16::MAX; n * n]);
                let out = blend.collapse(&map, &vec![true; n * n]);
                for (a, b) in out.iter().zip(&colour) {
                    for c in 0..3 {
                        assert!((a[c] - b[c]).abs() < 1e-4, "{a:?} {b:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn a_view_valid_on_part_of_the_grid_keeps_its_colour_there() {
        // Normalised convolution: a flat colour on the valid half stays flat up to the
        // edge of the valid region (no dark halo from the invalid half).
        let n = 32;
        let map = full_map(n);
        let grid = Grid {
            width: n,
            height: n,
            wrap_x: false,
        };
        let mut blend = Blend::new(grid, n * n, 4);
        let feather: Vec<u16> = (0..n * n)
            .map(|i| if i % n < n / 2 { u16::MAX } else { 0 })
            .collect();
        for (v, &f) in blend.view.iter_mut().zip(&feather) {
            *v = if f > 0 {
                [0.6, 0.4, 0.2, 1.0]
            } else {
                [9.0, 9.0, 9.0, 0.0]
            };
        }
        blend.add(&map, &feather);
        let seen: Vec<bool> = feather.iter().map(|&f| f > 0).collect();
        let out = blend.collapse(&map, &seen);
        for (i, a) in out.iter().enumerate() {
            if seen[i] {
                for (c, want) in [0.6, 0.4, 0.2].into_iter().enumerate() {
                    assert!((a[c] - want).abs() < 1e-5, "texel {i}: {a:?}");
                }
            }
        }
    }
}
