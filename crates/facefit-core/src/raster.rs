//! A small, exact, deterministic software z-buffer rasteriser: a triangle mesh seen
//! through a pinhole [`View`] becomes a [`Raster`] holding, per pixel, the camera-space
//! depth, the index of the triangle seen there and its perspective-correct barycentric
//! weights.
//!
//! Tests use it to make ground truth (render a known head from known cameras, decide which
//! landmarks are visible); texture fusion uses it for per-view visibility (depth only,
//! [`rasterize_depth`]) and to rasterise its UV atlas ([`rasterize_rows`]).
//!
//! How it draws:
//! - Every position is transformed to camera space once, and projected once if it lies in
//!   front of the near plane ([`NEAR`]).
//! - Triangles crossing the near plane are clipped against `z = NEAR` and their visible
//!   part is drawn, as one or two sub-triangles; triangles entirely behind it are skipped.
//!   Where an edge crosses the plane, the crossing is computed from the edge's front corner
//!   towards its back corner, so both triangles sharing that edge get the same point.
//! - Coverage is decided at pixel centres (`x + 0.5`, `y + 0.5`) by the three edge
//!   functions of the triangle over its bounding box clamped to the image, with the
//!   top-left fill rule. Edge functions are evaluated in `f64` with a rounding-error bound;
//!   where the bound cannot vouch for the sign (a pixel centre within about 1e-15 of the
//!   edge, relative to the coordinates), the edge function is recomputed exactly. So every
//!   coverage decision is the exact geometric one for the projected vertices, and the
//!   top-left rule settles exact ties the same way for every triangle: a pixel centre
//!   inside the projection of a crack-free mesh is drawn by exactly one of its triangles,
//!   also on shared edges and at shared vertices — no cracks, no double coverage.
//! - Barycentrics and depth are interpolated perspective-correctly (linearly in `1/z`).
//! - The depth test is strictly-less on the stored `f32` depth and triangles are drawn in
//!   index order, so on a tie the lower triangle index wins. The image is drawn in bands
//!   of rows in parallel, each band taking the triangles that reach it in index order, so
//!   every pixel sees the same sequence of triangles as in one sequential pass: the result
//!   depends only on the input, never on timing or the number of threads.

use nalgebra::{Matrix3, Point2, Point3, Vector3};
use rayon::prelude::*;

/// Near-plane distance in metres: points with camera depth `z_c <= NEAR` are not seen.
pub const NEAR: f64 = 1e-3;

/// Largest image [`rasterize`] accepts, in pixels (64 Mpx).
pub const MAX_PIXELS: u64 = 1 << 26;

/// A pinhole view for rendering: OpenCV axes (x right, y down, z forward), world → camera
/// `x_c = R X + t`, pixel = `(f x_c/z_c + cx, f y_c/z_c + cy)`. Pixel centres are at
/// integer + 0.5 (pixel (0,0) covers [0,1)×[0,1)).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// `R`, world → camera rotation (its rows are the camera axes in world coordinates).
    pub rotation: Matrix3<f64>,
    /// `t`, so that the camera centre is `C = −Rᵀ t`.
    pub translation: Vector3<f64>,
    /// Focal length in pixels (square pixels).
    pub focal_px: f64,
    /// Principal point `(cx, cy)` in pixels.
    pub principal: [f64; 2],
    pub width: u32,
    pub height: u32,
}

impl View {
    /// `p` in camera coordinates, `R p + t`.
    pub fn to_camera(&self, p: &Point3<f64>) -> Vector3<f64> {
        self.rotation * p.coords + self.translation
    }

    /// Pixel coordinates and camera depth `z_c` of world point `p`; `None` when `p` is not
    /// in front of the near plane (`z_c <= NEAR`).
    pub fn project(&self, p: &Point3<f64>) -> Option<(Point2<f64>, f64)> {
        let c = self.to_camera(p);
        // Written so that a NaN depth is not in front either.
        if c.z > NEAR {
            let [x, y] = self.pixel(&c);
            Some((Point2::new(x, y), c.z))
        } else {
            None
        }
    }

    /// Pixel coordinates of a camera-space point with `z > 0`. The one formula both
    /// [`View::project`] and the rasteriser use.
    fn pixel(&self, c: &Vector3<f64>) -> [f64; 2] {
        [
            self.focal_px * (c.x / c.z) + self.principal[0],
            self.focal_px * (c.y / c.z) + self.principal[1],
        ]
    }

    fn check(&self) -> Result<(), RasterError> {
        let (w, h) = (self.width, self.height);
        if w == 0 || h == 0 {
            return Err(RasterError::EmptyImage {
                width: w,
                height: h,
            });
        }
        if u64::from(w) * u64::from(h) > MAX_PIXELS {
            return Err(RasterError::ImageTooLarge {
                width: w,
                height: h,
                max: MAX_PIXELS,
            });
        }
        if !(self.focal_px.is_finite() && self.focal_px > 0.0) {
            return Err(RasterError::InvalidView(
                "focal length must be finite and positive",
            ));
        }
        let finite = self.rotation.iter().all(|v| v.is_finite())
            && self.translation.iter().all(|v| v.is_finite())
            && self.principal.iter().all(|v| v.is_finite());
        if !finite {
            return Err(RasterError::InvalidView(
                "rotation, translation and principal point must be finite",
            ));
        }
        Ok(())
    }
}

/// Why a mesh could not be rasterised.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RasterError {
    #[error("image size {width}×{height} is empty")]
    EmptyImage { width: u32, height: u32 },
    #[error("image size {width}×{height} exceeds the limit of {max} pixels")]
    ImageTooLarge { width: u32, height: u32, max: u64 },
    #[error("invalid view: {0}")]
    InvalidView(&'static str),
    #[error("position {index} is not finite")]
    NonFinitePosition { index: usize },
    #[error(
        "triangle {triangle} corner {corner} refers to position {index}, but there are only {positions}"
    )]
    IndexOutOfRange {
        triangle: usize,
        corner: usize,
        index: u32,
        positions: usize,
    },
    #[error("{count} triangles do not fit the u32 triangle index")]
    TooManyTriangles { count: usize },
}

/// The rendered buffers, row-major (`index = y * width + x`, row 0 at the top).
#[derive(Debug, Clone, PartialEq)]
pub struct Raster {
    pub width: u32,
    pub height: u32,
    /// Camera-space depth `z_c` per pixel, `f32::INFINITY` where empty.
    pub depth: Vec<f32>,
    /// Index of the triangle seen at each pixel, [`Raster::EMPTY`] where empty.
    pub triangle: Vec<u32>,
    /// Perspective-correct barycentric weights of the seen triangle's 3 corners per pixel
    /// (summing to 1), `[0, 0, 0]` where empty.
    pub barycentric: Vec<[f32; 3]>,
}

impl Raster {
    /// The `triangle` entry of a pixel no triangle covers.
    pub const EMPTY: u32 = u32::MAX;

    /// How far behind the 3×3-neighbourhood depth a point may lie and still be visible,
    /// in units of the neighbourhood's depth change per pixel (see [`Raster::is_visible`]).
    pub const SLOPE_BIAS_PX: f64 = 1.0;

    fn empty(width: u32, height: u32) -> Raster {
        let n = width as usize * height as usize;
        Raster {
            width,
            height,
            depth: vec![f32::INFINITY; n],
            triangle: vec![Raster::EMPTY; n],
            barycentric: vec![[0.0; 3]; n],
        }
    }

    /// Number of pixels some triangle covers.
    pub fn covered(&self) -> usize {
        self.triangle
            .iter()
            .filter(|&&t| t != Raster::EMPTY)
            .count()
    }

    /// Whether world point `p` is visible in this raster (rendered with `view`): it
    /// projects inside the image, lies in front of the near plane, and is not hidden by the
    /// z-buffer around it.
    ///
    /// Over the 3×3 block of pixels centred on the pixel `p` falls in (clipped to the
    /// image): if any of them is empty, `p` is at or beyond a silhouette and counts as
    /// visible. Otherwise, with `d_max` and `d_min` the largest and smallest depth in the
    /// block, `p` is visible when its depth is at most
    /// `d_max + tolerance + SLOPE_BIAS_PX · (d_max − d_min) / 2`: the maximum keeps points
    /// on silhouettes and on surfaces sloping away from being lost to pixel aliasing, and
    /// the slope-scaled term (half the block's depth range is about one pixel's worth of
    /// depth change) covers the sub-pixel offset of `p` from the pixel centres, e.g. at the
    /// bottom of a crease. `tolerance` is absolute, in metres (negative or NaN counts as 0).
    pub fn is_visible(&self, view: &View, p: &Point3<f64>, tolerance: f64) -> bool {
        let Some((pixel, z)) = view.project(p) else {
            return false;
        };
        let inside = pixel.x >= 0.0
            && pixel.y >= 0.0
            && pixel.x < f64::from(self.width)
            && pixel.y < f64::from(self.height);
        if !inside {
            return false;
        }
        // In range and non-negative, so the casts floor.
        let (px, py) = (pixel.x as u32, pixel.y as u32);
        let (mut d_min, mut d_max) = (f32::INFINITY, f32::NEG_INFINITY);
        for y in py.saturating_sub(1)..=(py + 1).min(self.height - 1) {
            for x in px.saturating_sub(1)..=(px + 1).min(self.width - 1) {
                let i = y as usize * self.width as usize + x as usize;
                // A pixel missing from a hand-made, inconsistent raster counts as empty.
                let d = self.depth.get(i).copied().unwrap_or(f32::INFINITY);
                if d == f32::INFINITY {
                    return true;
                }
                d_min = d_min.min(d);
                d_max = d_max.max(d);
            }
        }
        let (d_min, d_max) = (f64::from(d_min), f64::from(d_max));
        let bias = Raster::SLOPE_BIAS_PX * (d_max - d_min) / 2.0;
        z <= d_max + tolerance.max(0.0) + bias
    }

    /// A colour per pixel: `f(triangle, barycentric)` where a triangle is seen,
    /// `background` elsewhere. Row-major like the buffers.
    pub fn shade(
        &self,
        background: [f32; 3],
        mut f: impl FnMut(u32, [f32; 3]) -> [f32; 3],
    ) -> Vec<[f32; 3]> {
        self.triangle
            .iter()
            .zip(&self.barycentric)
            .map(|(&t, &b)| {
                if t == Raster::EMPTY {
                    background
                } else {
                    f(t, b)
                }
            })
            .collect()
    }
}

/// Renders `triangles` (indices into `positions`, metres) seen through `view`.
///
/// Parts of triangles behind the near plane ([`NEAR`]) are clipped away; the rest is
/// drawn. Cost: one transform per position, then per triangle its bounding box in pixels
/// (clamped to the image and to its band of rows; bands run in parallel), plus setting
/// up the 20 bytes per pixel of the buffers.
///
/// With `cull_backfaces`, triangles whose corners run clockwise as seen from the camera
/// (their counter-clockwise normal points away from it) are skipped; triangles seen
/// exactly edge-on cover nothing either way. Inputs are checked before anything is
/// allocated: the image must be non-empty and at most [`MAX_PIXELS`], the view finite
/// with a positive focal length, every position finite and every index in range.
pub fn rasterize(
    positions: &[Point3<f64>],
    triangles: &[[u32; 3]],
    view: &View,
    cull_backfaces: bool,
) -> Result<Raster, RasterError> {
    check_input(positions, triangles, view)?;
    let scene = Scene::new(positions, triangles, view, cull_backfaces);
    let rect = Rect {
        x0: 0,
        y0: 0,
        w: view.width as usize,
        h: view.height as usize,
    };
    let mut raster = Raster::empty(view.width, view.height);
    scene.draw_banded(
        rect,
        &mut raster.depth,
        &mut raster.triangle,
        &mut raster.barycentric,
    );
    Ok(raster)
}

/// A depth-only z-buffer over the part of the image the mesh covers (see
/// [`rasterize_depth`]).
#[derive(Debug, Clone, PartialEq)]
pub struct DepthRaster {
    /// The whole image's size.
    pub width: u32,
    pub height: u32,
    /// The stored rectangle: columns `x0..x0 + w`, rows `y0..y0 + h` of the image. Every
    /// pixel outside it is empty.
    pub x0: u32,
    pub y0: u32,
    pub w: u32,
    pub h: u32,
    /// Camera-space depth per pixel of the rectangle (row-major), `f32::INFINITY` where
    /// empty: the same values as [`Raster::depth`].
    pub depth: Vec<f32>,
    /// The front triangle per pixel of the rectangle ([`Raster::EMPTY`] where empty) if
    /// asked for, as in [`Raster::triangle`]; else empty.
    pub triangle: Vec<u32>,
}

impl DepthRaster {
    /// Index of image pixel `(x, y)` in the stored rectangle, if it lies there.
    fn index(&self, x: u32, y: u32) -> Option<usize> {
        let inside = x >= self.x0 && y >= self.y0 && x < self.x0 + self.w && y < self.y0 + self.h;
        inside.then(|| (y - self.y0) as usize * self.w as usize + (x - self.x0) as usize)
    }

    /// Depth of image pixel `(x, y)` (infinite outside the stored rectangle).
    pub fn depth_at(&self, x: u32, y: u32) -> f32 {
        self.index(x, y).map_or(f32::INFINITY, |i| self.depth[i])
    }

    /// Front triangle at image pixel `(x, y)` ([`Raster::EMPTY`] outside the stored
    /// rectangle, or if the triangles were not kept).
    pub fn triangle_at(&self, x: u32, y: u32) -> u32 {
        self.index(x, y)
            .and_then(|i| self.triangle.get(i).copied())
            .unwrap_or(Raster::EMPTY)
    }

    /// Per pixel of the stored rectangle, the largest depth at which a point falling in
    /// that pixel is visible by the rule of [`Raster::is_visible`] with `tolerance`
    /// (infinite where the 3×3 block holds an empty pixel), for [`VisibilityMap`].
    pub fn visibility(&self, tolerance: f64) -> VisibilityMap {
        let (w, h) = (self.w as usize, self.h as usize);
        let tolerance = if tolerance > 0.0 { tolerance } else { 0.0 };
        // The rectangle is the covered pixels grown by one (or reaches the image edge),
        // so clipping the 3×3 block to it is clipping it to the image: pixels outside
        // it are empty, and so is every rectangle pixel next to them that is not at the
        // image edge. An empty pixel has infinite depth, so the block's maximum is
        // infinite exactly when it holds one.
        // Horizontal 3-tap minimum and maximum, then vertical, over bands of rows in
        // parallel: each band takes the horizontal pass of its rows and the one above and
        // below it into a scratch buffer of its thread.
        let mut limit = vec![f32::INFINITY; w * h];
        let bands = limit.par_chunks_mut((w * VISIBILITY_ROWS).max(1));
        bands.enumerate().for_each_init(
            || (Vec::new(), Vec::new()),
            |(lo, hi): &mut (Vec<f32>, Vec<f32>), (b, band)| {
                let y0 = b * VISIBILITY_ROWS;
                let y1 = y0 + band.len() / w;
                let (r0, r1) = (y0.saturating_sub(1), (y1 + 1).min(h));
                lo.resize((r1 - r0) * w, 0.0);
                hi.resize((r1 - r0) * w, 0.0);
                for y in r0..r1 {
                    let d = &self.depth[y * w..(y + 1) * w];
                    let (lo, hi) = (&mut lo[(y - r0) * w..][..w], &mut hi[(y - r0) * w..][..w]);
                    // The first and last columns repeat themselves as the missing
                    // neighbour; the columns between take plain slices, which vectorise.
                    let ends = [(0, d[0], d[0], d[1.min(w - 1)])];
                    let last = [(w - 1, d[(w - 1).saturating_sub(1)], d[w - 1], d[w - 1])];
                    for (x, l, m, r) in ends.into_iter().chain(last) {
                        lo[x] = l.min(m).min(r);
                        hi[x] = l.max(m).max(r);
                    }
                    if w > 2 {
                        let (left, mid, right) = (&d[..w - 2], &d[1..w - 1], &d[2..]);
                        let out = lo[1..w - 1].iter_mut().zip(&mut hi[1..w - 1]);
                        for ((lo, hi), ((&l, &m), &r)) in out.zip(left.iter().zip(mid).zip(right)) {
                            *lo = l.min(m).min(r);
                            *hi = l.max(m).max(r);
                        }
                    }
                }
                for (y, out) in (y0..y1).zip(band.chunks_mut(w)) {
                    let (a, b) = (y.saturating_sub(1) - r0, (y + 1).min(h - 1) - r0);
                    let m = y - r0;
                    let (la, lm, lb) = (&lo[a * w..][..w], &lo[m * w..][..w], &lo[b * w..][..w]);
                    let (ha, hm, hb) = (&hi[a * w..][..w], &hi[m * w..][..w], &hi[b * w..][..w]);
                    for x in 0..w {
                        let d_max = ha[x].max(hm[x]).max(hb[x]);
                        let d_min = la[x].min(lm[x]).min(lb[x]);
                        let (d_min, d_max) = (f64::from(d_min), f64::from(d_max));
                        let bias = Raster::SLOPE_BIAS_PX * (d_max - d_min) / 2.0;
                        // Selected rather than branched on, so the loop vectorises (the
                        // limit is NaN or infinite where the maximum is).
                        let limit = (d_max + tolerance + bias) as f32;
                        out[x] = if d_max == f64::INFINITY {
                            f32::INFINITY
                        } else {
                            limit
                        };
                    }
                }
            },
        );
        VisibilityMap {
            width: self.width,
            height: self.height,
            x0: self.x0,
            y0: self.y0,
            w: self.w,
            h: self.h,
            limit,
            outside_visible: true,
        }
    }
}

/// Rows per parallel work item of [`DepthRaster::visibility`].
const VISIBILITY_ROWS: usize = 32;

/// The visibility rule of [`Raster::is_visible`] precomputed per pixel: a point at pixel
/// `(x, y)` with camera depth `z` is visible when it lies in the image, in front of the
/// near plane and `z` is at most the pixel's limit ([`DepthRaster::visibility`]).
#[derive(Debug, Clone, PartialEq)]
pub struct VisibilityMap {
    pub width: u32,
    pub height: u32,
    pub x0: u32,
    pub y0: u32,
    pub w: u32,
    pub h: u32,
    /// Largest visible depth per pixel of the rectangle (infinite: always visible; 0:
    /// never, as every visible point lies beyond the near plane).
    pub limit: Vec<f32>,
    /// Whether points falling in the image outside the rectangle (where nothing was
    /// drawn) are visible.
    pub outside_visible: bool,
}

impl VisibilityMap {
    /// Whether a point at pixel coordinates `(x, y)` and camera depth `z` is visible.
    pub fn is_visible(&self, x: f32, y: f32, z: f32) -> bool {
        if z.is_nan() || z <= NEAR as f32 {
            return false;
        }
        if !(x >= 0.0 && y >= 0.0) {
            return false; // NaN too
        }
        // Non-negative, so the casts floor (saturating): `px < width` exactly when
        // `x < width`.
        let (px, py) = (x as u32, y as u32);
        if px >= self.width || py >= self.height {
            return false;
        }
        // Left of or above the rectangle, the differences wrap around past its size.
        let (dx, dy) = (px.wrapping_sub(self.x0), py.wrapping_sub(self.y0));
        if dx >= self.w || dy >= self.h {
            return self.outside_visible;
        }
        z <= self.limit[dy as usize * self.w as usize + dx as usize]
    }
}

/// Renders the depth of `triangles` seen through `view` like [`rasterize`] (the same
/// coverage and depths), but keeps only the depth, and with `keep_triangles` the front
/// triangle, and only over the bounding rectangle of the covered pixels grown by one
/// pixel (clamped to the image): 4 (or 8) bytes per pixel of the head's extent in the
/// image instead of 20 per image pixel.
pub fn rasterize_depth(
    positions: &[Point3<f64>],
    triangles: &[[u32; 3]],
    view: &View,
    cull_backfaces: bool,
    keep_triangles: bool,
) -> Result<DepthRaster, RasterError> {
    check_input(positions, triangles, view)?;
    let scene = Scene::new(positions, triangles, view, cull_backfaces);
    let (iw, ih) = (view.width as usize, view.height as usize);
    // The union of the triangles' pixel ranges.
    let (mut xl, mut xh, mut yl, mut yh) = (usize::MAX, 0usize, usize::MAX, 0usize);
    for t in 0..triangles.len() {
        if let Some((xs, ys)) = scene.pixel_extent(t) {
            xl = xl.min(xs.0);
            xh = xh.max(xs.1);
            yl = yl.min(ys.0);
            yh = yh.max(ys.1);
        }
    }
    let rect = if xl > xh || yl > yh {
        Rect {
            x0: 0,
            y0: 0,
            w: 0,
            h: 0,
        }
    } else {
        let (x0, y0) = (xl.saturating_sub(1), yl.saturating_sub(1));
        let (x1, y1) = ((xh + 1).min(iw - 1), (yh + 1).min(ih - 1));
        Rect {
            x0,
            y0,
            w: x1 + 1 - x0,
            h: y1 + 1 - y0,
        }
    };
    let mut depth = vec![f32::INFINITY; rect.w * rect.h];
    let mut triangle = if keep_triangles {
        vec![Raster::EMPTY; depth.len()]
    } else {
        Vec::new()
    };
    if rect.w > 0 {
        scene.draw_banded(rect, &mut depth, &mut triangle, &mut []);
    }
    Ok(DepthRaster {
        width: view.width,
        height: view.height,
        x0: rect.x0 as u32,
        y0: rect.y0 as u32,
        w: rect.w as u32,
        h: rect.h as u32,
        depth,
        triangle,
    })
}

/// Renders the coverage of `triangles` seen through `view` (as [`rasterize`] does: the
/// same front triangle per pixel) and returns `row(y, triangles)` for every image row
/// `y`, in row order, where `triangles` holds the front triangle of each pixel of that
/// row ([`Raster::EMPTY`] where none). Bands of rows are drawn in parallel; only one
/// band's buffers per thread exist at a time.
pub fn rasterize_rows<T, F>(
    positions: &[Point3<f64>],
    triangles: &[[u32; 3]],
    view: &View,
    cull_backfaces: bool,
    row: F,
) -> Result<Vec<T>, RasterError>
where
    T: Send,
    F: Fn(usize, &[u32]) -> T + Sync,
{
    check_input(positions, triangles, view)?;
    let scene = Scene::new(positions, triangles, view, cull_backfaces);
    let (iw, ih) = (view.width as usize, view.height as usize);
    let bins = scene.bins(0, ih);
    let bands: Vec<Vec<T>> = bins
        .par_iter()
        .enumerate()
        .map_init(
            || (Vec::new(), Vec::new()),
            |(depth, tri), (b, bin)| {
                let y0 = b * BAND_ROWS;
                let h = BAND_ROWS.min(ih - y0);
                depth.clear();
                depth.resize(iw * h, f32::INFINITY);
                tri.clear();
                tri.resize(iw * h, Raster::EMPTY);
                let mut target = Target {
                    rect: Rect {
                        x0: 0,
                        y0,
                        w: iw,
                        h,
                    },
                    depth,
                    triangle: tri,
                    barycentric: &mut [],
                };
                for &t in bin {
                    scene.draw_triangle(&mut target, t as usize);
                }
                (0..h)
                    .map(|y| row(y0 + y, &tri[y * iw..(y + 1) * iw]))
                    .collect()
            },
        )
        .collect();
    Ok(bands.into_iter().flatten().collect())
}

/// One band of [`Scene::draw_banded`]: its index and its rows of the three buffers.
type BandJob<'a> = (usize, &'a mut [f32], &'a mut [u32], &'a mut [[f32; 3]]);

/// Rows per band of the parallel rasterisation.
const BAND_ROWS: usize = 16;

/// A rectangle of image pixels: columns `x0..x0 + w`, rows `y0..y0 + h`.
#[derive(Debug, Clone, Copy)]
struct Rect {
    x0: usize,
    y0: usize,
    w: usize,
    h: usize,
}

/// Buffers over a rectangle of the image being drawn into; `triangle` and `barycentric`
/// are each either as long as `depth` or empty (not kept).
struct Target<'a> {
    rect: Rect,
    depth: &'a mut [f32],
    triangle: &'a mut [u32],
    barycentric: &'a mut [[f32; 3]],
}

fn check_input(
    positions: &[Point3<f64>],
    triangles: &[[u32; 3]],
    view: &View,
) -> Result<(), RasterError> {
    view.check()?;
    if let Some(index) = positions
        .iter()
        .position(|p| !p.iter().all(|c| c.is_finite()))
    {
        return Err(RasterError::NonFinitePosition { index });
    }
    // u32::MAX is the empty marker, so triangle indices must stay below it.
    if triangles.len() >= Raster::EMPTY as usize {
        return Err(RasterError::TooManyTriangles {
            count: triangles.len(),
        });
    }
    for (triangle, tri) in triangles.iter().enumerate() {
        if let Some(corner) = tri.iter().position(|&v| v as usize >= positions.len()) {
            return Err(RasterError::IndexOutOfRange {
                triangle,
                corner,
                index: tri[corner],
                positions: positions.len(),
            });
        }
    }
    Ok(())
}

/// The mesh transformed into a view, ready to draw.
struct Scene<'a> {
    triangles: &'a [[u32; 3]],
    view: &'a View,
    cull_backfaces: bool,
    camera: Vec<Vector3<f64>>,
    /// Screen position and 1/z of every position in front of the near plane (unused,
    /// and NaN, for the others).
    screen: Vec<[f64; 3]>,
}

impl<'a> Scene<'a> {
    fn new(
        positions: &[Point3<f64>],
        triangles: &'a [[u32; 3]],
        view: &'a View,
        cull_backfaces: bool,
    ) -> Scene<'a> {
        let camera: Vec<Vector3<f64>> = positions.iter().map(|p| view.to_camera(p)).collect();
        let screen: Vec<[f64; 3]> = camera
            .iter()
            .map(|c| {
                if c.z > NEAR {
                    let [x, y] = view.pixel(c);
                    [x, y, 1.0 / c.z]
                } else {
                    [f64::NAN; 3]
                }
            })
            .collect();
        Scene {
            triangles,
            view,
            cull_backfaces,
            camera,
            screen,
        }
    }

    /// The pixel columns and rows triangle `t` may cover (inclusive ranges), `None` if
    /// it covers nothing; the whole image for triangles crossing the near plane.
    fn pixel_extent(&self, t: usize) -> Option<((usize, usize), (usize, usize))> {
        let tri = self.triangles[t];
        let z = tri.map(|v| self.camera[v as usize].z);
        if z.iter().all(|&z| z.is_nan() || z <= NEAR) {
            return None;
        }
        let (w, h) = (self.view.width, self.view.height);
        if z.iter().any(|&z| z.is_nan() || z <= NEAR) {
            return Some(((0, w as usize - 1), (0, h as usize - 1)));
        }
        let s = tri.map(|v| self.screen[v as usize]);
        let xs = pixel_range([s[0][0], s[1][0], s[2][0]], 0, w as usize - 1);
        let ys = pixel_range([s[0][1], s[1][1], s[2][1]], 0, h as usize - 1);
        (xs.0 <= xs.1 && ys.0 <= ys.1).then_some((xs, ys))
    }

    /// Per band of [`BAND_ROWS`] rows from `y0` (of `h` rows), the triangles that may
    /// cover it, in index order.
    fn bins(&self, y0: usize, h: usize) -> Vec<Vec<u32>> {
        let bands = h.div_ceil(BAND_ROWS);
        let mut bins = vec![Vec::new(); bands];
        for t in 0..self.triangles.len() {
            if let Some((_, (lo, hi))) = self.pixel_extent(t) {
                if hi < y0 || lo >= y0 + h {
                    continue;
                }
                let first = (lo.max(y0) - y0) / BAND_ROWS;
                let last = (hi.min(y0 + h - 1) - y0) / BAND_ROWS;
                for bin in &mut bins[first..=last] {
                    bin.push(t as u32);
                }
            }
        }
        bins
    }

    /// Draws every triangle into the rectangle `rect` of the image, bands of rows in
    /// parallel (each band takes its triangles in index order, so the result is that of
    /// one sequential pass).
    fn draw_banded(
        &self,
        rect: Rect,
        depth: &mut [f32],
        triangle: &mut [u32],
        barycentric: &mut [[f32; 3]],
    ) {
        let bins = self.bins(rect.y0, rect.h);
        let stride = rect.w * BAND_ROWS;
        // Either buffer may be empty (not kept): its bands are empty slices then.
        let mut tri_chunks = triangle.chunks_mut(stride);
        let mut bary_chunks = barycentric.chunks_mut(stride);
        let jobs: Vec<BandJob<'_>> = depth
            .chunks_mut(stride)
            .enumerate()
            .map(|(b, d)| {
                let t = tri_chunks.next().unwrap_or_default();
                let ba = bary_chunks.next().unwrap_or_default();
                (b, d, t, ba)
            })
            .collect();
        jobs.into_par_iter()
            .for_each(|(b, depth, triangle, barycentric)| {
                let rows = depth.len() / rect.w;
                let mut target = Target {
                    rect: Rect {
                        x0: rect.x0,
                        y0: rect.y0 + b * BAND_ROWS,
                        w: rect.w,
                        h: rows,
                    },
                    depth,
                    triangle,
                    barycentric,
                };
                for &t in &bins[b] {
                    self.draw_triangle(&mut target, t as usize);
                }
            });
    }

    /// Draws triangle `t` into `target` (clipped against the near plane).
    fn draw_triangle(&self, target: &mut Target<'_>, t: usize) {
        let tri = self.triangles[t];
        let index = t as u32; // < u32::MAX, checked by the caller
        let [a, b, c] = [0, 1, 2].map(|k| self.camera[tri[k] as usize]);
        // The sign of det[a b c] = a · ((b − a) × (c − a)) is the orientation of the
        // projected triangle (negative: counter-clockwise on screen, i.e. front-facing).
        let facing = a.dot(&(b - a).cross(&(c - a)));
        if facing == 0.0 || (self.cull_backfaces && facing > 0.0) {
            return;
        }
        let front = [a.z > NEAR, b.z > NEAR, c.z > NEAR];
        if front == [true; 3] {
            let corner = |k: usize| {
                let [x, y, inv_z] = self.screen[tri[k] as usize];
                Corner {
                    xy: [x, y],
                    inv_z,
                    weights: UNIT[k],
                }
            };
            target.draw(index, [corner(0), corner(1), corner(2)]);
        } else if front != [false; 3] {
            let (polygon, n) = clip_near(self.view, [a, b, c], front, |k| {
                let [x, y, _] = self.screen[tri[k] as usize];
                [x, y]
            });
            target.draw(index, [polygon[0], polygon[1], polygon[2]]);
            if n == 4 {
                target.draw(index, [polygon[0], polygon[2], polygon[3]]);
            }
        }
    }
}

const UNIT: [[f64; 3]; 3] = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// A corner of a (sub-)triangle to draw: screen position, 1/z, and its barycentric
/// weights with respect to the original triangle.
#[derive(Debug, Clone, Copy, Default)]
struct Corner {
    xy: [f64; 2],
    inv_z: f64,
    weights: [f64; 3],
}

/// Clips a triangle that crosses the near plane (`front[k]`: corner `k` is in front of
/// it) against `z = NEAR`, keeping the corner order: returns the polygon and its size, 3
/// or 4. `screen(k)` is the precomputed screen position of corner `k`.
fn clip_near(
    view: &View,
    cam: [Vector3<f64>; 3],
    front: [bool; 3],
    screen: impl Fn(usize) -> [f64; 2],
) -> ([Corner; 4], usize) {
    let mut polygon = [Corner::default(); 4];
    let mut n = 0;
    for i in 0..3 {
        let j = (i + 1) % 3;
        if front[i] {
            polygon[n] = Corner {
                xy: screen(i),
                inv_z: 1.0 / cam[i].z,
                weights: UNIT[i],
            };
            n += 1;
        }
        if front[i] != front[j] {
            // Always from the corner in front to the one behind, so the triangle on the
            // other side of this edge computes the very same point.
            let (f, b) = if front[i] { (i, j) } else { (j, i) };
            let (pf, pb) = (cam[f], cam[b]);
            let s = (NEAR - pf.z) / (pb.z - pf.z);
            let p = Vector3::new(pf.x + (pb.x - pf.x) * s, pf.y + (pb.y - pf.y) * s, NEAR);
            let weights = [0, 1, 2].map(|k| UNIT[f][k] + (UNIT[b][k] - UNIT[f][k]) * s);
            polygon[n] = Corner {
                xy: view.pixel(&p),
                inv_z: 1.0 / NEAR,
                weights,
            };
            n += 1;
        }
    }
    (polygon, n)
}

/// The edge function of a directed screen edge `a → b`,
/// `E(p) = (b − a) × (p − a)`: positive on the left of the edge in y-down pixel
/// coordinates, i.e. inside a triangle of positive signed area. [`Edge::inside`] decides
/// its sign exactly, so the edge `b → a` has exactly the opposite sign everywhere.
#[derive(Debug, Clone, Copy)]
struct Edge {
    a: [f64; 2],
    b: [f64; 2],
    dir: [f64; 2],
    /// Whether points exactly on the edge belong to the triangle (top-left rule: a top
    /// edge, horizontal with the inside below, or a left edge, going up). This is the sign
    /// `E` takes at a sample point moved by an infinitesimal `(ε, ε²)`, so ties are decided
    /// as if no pixel centre were ever exactly on an edge.
    inclusive: bool,
    /// Bound on the rounding error of `E` evaluated in `f64` at the pixel centres the
    /// triangle is tested at: beyond it the computed sign is certain.
    bound: f64,
}

impl Edge {
    /// The edge `a → b`, to be evaluated at points with `x` in `[x_lo, x_hi]` and `y` in
    /// `[y_lo, y_hi]` (`extent`).
    fn new(a: [f64; 2], b: [f64; 2], extent: [f64; 4]) -> Edge {
        let dir = [b[0] - a[0], b[1] - a[1]];
        let [x_lo, x_hi, y_lo, y_hi] = extent;
        let dx = (x_lo - a[0]).abs().max((x_hi - a[0]).abs());
        let dy = (y_lo - a[1]).abs().max((y_hi - a[1]).abs());
        // The largest |row| + |col| over the extent, with a margin for the rounding of the
        // products and of this bound itself.
        let reach = (dir[0].abs() * dy + dir[1].abs() * dx) * (1.0 + 1e-12);
        Edge {
            a,
            b,
            dir,
            inclusive: dir[1] < 0.0 || (dir[1] == 0.0 && dir[0] > 0.0),
            bound: ORIENT_ERROR_BOUND * reach,
        }
    }

    /// The part of `E` that is constant along the pixel row at `y`.
    fn row(&self, y: f64) -> f64 {
        self.dir[0] * (y - self.a[1])
    }

    /// `E` at `(x, y)` given `row(y)`, rounded.
    fn at(&self, row: f64, x: f64) -> f64 {
        row - self.dir[1] * (x - self.a[0])
    }

    /// Whether the triangle covers `(x, y)` as far as this edge goes, given the rounded
    /// `e = at(row(y), x)`: exact, with the top-left rule for points on the edge.
    fn inside(&self, e: f64, x: f64, y: f64) -> bool {
        if e > self.bound {
            true
        } else if e < -self.bound {
            false
        } else {
            self.inside_exact(x, y)
        }
    }

    #[cold]
    #[inline(never)]
    fn inside_exact(&self, x: f64, y: f64) -> bool {
        let e = exact::orient(self.a, self.b, [x, y]);
        e > 0.0 || (e == 0.0 && self.inclusive)
    }
}

/// Bound on the relative rounding error of `(x₁ − x₂)(y₁ − y₂) − (x₃ − x₄)(y₃ − y₄)`
/// evaluated in `f64`, relative to the sum of the magnitudes of the two computed
/// products (Shewchuk's `ccwerrboundA`, `(3 + 16ε)ε` with `ε = 2⁻⁵³`).
const ORIENT_ERROR_BOUND: f64 = (3.0 + 16.0 * f64::EPSILON / 2.0) * f64::EPSILON / 2.0;

/// `(b − a) × (p − a)` with the exact sign: twice the signed area of the screen triangle
/// `(a, b, p)`, positive when it runs clockwise on screen (y down).
fn orient(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> f64 {
    let left = (b[0] - a[0]) * (p[1] - a[1]);
    let right = (b[1] - a[1]) * (p[0] - a[0]);
    let e = left - right;
    if e.abs() > ORIENT_ERROR_BOUND * (left.abs() + right.abs()) {
        e
    } else {
        exact::orient(a, b, p)
    }
}

/// Exact evaluation of the edge function with floating-point expansions (Dekker, Knuth,
/// Shewchuk): every rounding error is kept as a further term, and the sign of the exact
/// sum is that of its largest term. Exact as long as no product overflows or underflows,
/// which holds for any coordinate a sane image produces.
mod exact {
    /// `a + b = s + e` exactly.
    fn two_sum(a: f64, b: f64) -> (f64, f64) {
        let s = a + b;
        let bv = s - a;
        (s, (a - (s - bv)) + (b - bv))
    }

    /// `a · b = p + e` exactly.
    fn two_product(a: f64, b: f64) -> (f64, f64) {
        let p = a * b;
        (p, a.mul_add(b, -p))
    }

    /// `(b − a) × (p − a)`, approximated by the largest term of its exact expansion: the
    /// sign is exact and the value correct to about one ulp. Rarely needed, so kept out of
    /// the rasteriser's inner loop.
    #[cold]
    #[inline(never)]
    pub(super) fn orient(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> f64 {
        let dx = two_sum(b[0], -a[0]);
        let dy = two_sum(b[1], -a[1]);
        let tx = two_sum(p[0], -a[0]);
        let ty = two_sum(p[1], -a[1]);
        // (dx.0 + dx.1)(ty.0 + ty.1) − (dy.0 + dy.1)(tx.0 + tx.1): 8 products, 16 terms.
        let mut terms = [0.0; 16];
        let factors = [(dx, ty, 1.0), (dy, tx, -1.0)];
        for (k, (u, v, sign)) in factors.into_iter().enumerate() {
            for (j, (x, y)) in [(u.0, v.0), (u.0, v.1), (u.1, v.0), (u.1, v.1)]
                .into_iter()
                .enumerate()
            {
                let (hi, lo) = two_product(x, y);
                terms[8 * k + 2 * j] = sign * hi;
                terms[8 * k + 2 * j + 1] = sign * lo;
            }
        }
        // Grow a non-overlapping expansion, smallest magnitude first, one term at a time.
        let mut expansion = [0.0; 16];
        for (len, &term) in terms.iter().enumerate() {
            let mut q = term;
            for e in &mut expansion[..len] {
                let (s, err) = two_sum(q, *e);
                *e = err;
                q = s;
            }
            expansion[len] = q;
        }
        // The largest non-zero component outweighs all the others together.
        expansion
            .iter()
            .rev()
            .find(|&&c| c != 0.0)
            .copied()
            .unwrap_or(0.0)
    }
}

impl Target<'_> {
    /// Rasterises one triangle that lies entirely in front of the near plane into the
    /// buffers, with triangle index `index`.
    fn draw(&mut self, index: u32, mut v: [Corner; 3]) {
        let area = orient(v[0].xy, v[1].xy, v[2].xy);
        if !(area != 0.0 && area.is_finite()) {
            return;
        }
        if area < 0.0 {
            v.swap(1, 2);
        }
        // Pixels whose centres lie in the bounding box, clamped to the image.
        let xs = [v[0].xy[0], v[1].xy[0], v[2].xy[0]];
        let ys = [v[0].xy[1], v[1].xy[1], v[2].xy[1]];
        let r = self.rect;
        let (x0, x1) = pixel_range(xs, r.x0, r.x0 + r.w - 1);
        let (y0, y1) = pixel_range(ys, r.y0, r.y0 + r.h - 1);
        if x0 > x1 || y0 > y1 {
            return;
        }
        let centre = |i: usize| i as f64 + 0.5;
        let extent = [centre(x0), centre(x1), centre(y0), centre(y1)];
        // Edge k is opposite corner k, so E_k / ΣE is corner k's screen-space weight.
        let edges = [
            Edge::new(v[1].xy, v[2].xy, extent),
            Edge::new(v[2].xy, v[0].xy, extent),
            Edge::new(v[0].xy, v[1].xy, extent),
        ];

        let width = r.w;
        let (keep_triangle, keep_barycentric) =
            (!self.triangle.is_empty(), !self.barycentric.is_empty());
        let inv_z = [v[0].inv_z, v[1].inv_z, v[2].inv_z];
        #[cfg(target_arch = "x86_64")]
        if !keep_barycentric && std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            unsafe { self.cover_avx2(index, &edges, inv_z, [x0, x1, y0, y1]) };
            return;
        }
        let [w0, w1, w2] = [v[0].weights, v[1].weights, v[2].weights];
        for y in y0..=y1 {
            let py = centre(y);
            let rows = [edges[0].row(py), edges[1].row(py), edges[2].row(py)];
            let row = (y - r.y0) * width;
            let span = row + x0 - r.x0..=row + x1 - r.x0;
            let start = *span.start();
            let mut px = centre(x0) - 1.0;
            let mut entered = false;
            for (o, depth) in self.depth[span].iter_mut().enumerate() {
                px += 1.0; // exact: small integers + 0.5
                let e = [
                    edges[0].at(rows[0], px),
                    edges[1].at(rows[1], px),
                    edges[2].at(rows[2], px),
                ];
                let inside = edges[0].inside(e[0], px, py)
                    && edges[1].inside(e[1], px, py)
                    && edges[2].inside(e[2], px, py);
                if !inside {
                    // Each edge function is monotonic along the row, so the covered
                    // pixels of a row are contiguous.
                    if entered {
                        break;
                    }
                    continue;
                }
                entered = true;
                // Perspective-correct: 1/z and w/z are linear in screen space. Inside the
                // triangle ΣE > 0 and every 1/z > 0, so z lies between the corners' depths
                // (the NaN test only guards against overflowing coordinates).
                let p = [e[0] * inv_z[0], e[1] * inv_z[1], e[2] * inv_z[2]];
                let inv_q = 1.0 / (p[0] + p[1] + p[2]);
                let z = ((e[0] + e[1] + e[2]) * inv_q) as f32;
                if z.is_nan() || z >= *depth {
                    continue;
                }
                *depth = z;
                if keep_triangle {
                    self.triangle[start + o] = index;
                }
                if keep_barycentric {
                    let m = [p[0] * inv_q, p[1] * inv_q, p[2] * inv_q];
                    let weight = |k: usize| (m[0] * w0[k] + m[1] * w1[k] + m[2] * w2[k]) as f32;
                    self.barycentric[start + o] = [weight(0), weight(1), weight(2)];
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
impl Target<'_> {
    /// The pixel loop of [`Target::draw`] without barycentrics, four pixels of a row per
    /// step. Every lane does the scalar loop's arithmetic in the same order (edge values,
    /// the rounding-bound test, `z = ΣE / Σ(E/z_k)` rounded to `f32`, the strict depth
    /// test), so the buffers come out bit for bit the same; lanes the bound cannot decide
    /// take the exact test one by one, as there. The scalar loop stops at the end of a
    /// row's span; here the step that leaves it stops, since a row's covered pixels are
    /// contiguous.
    #[target_feature(enable = "avx2")]
    fn cover_avx2(
        &mut self,
        index: u32,
        edges: &[Edge; 3],
        inv_z: [f64; 3],
        [x0, x1, y0, y1]: [usize; 4],
    ) {
        use std::arch::x86_64::*;

        let r = self.rect;
        let keep_triangle = !self.triangle.is_empty();
        let lanes = _mm256_set_pd(3.0, 2.0, 1.0, 0.0);
        let [s0, s1, s2] = [0, 1, 2].map(|k| _mm256_set1_pd(edges[k].dir[1]));
        let [a0, a1, a2] = [0, 1, 2].map(|k| _mm256_set1_pd(edges[k].a[0]));
        let [h0, h1, h2] = [0, 1, 2].map(|k| _mm256_set1_pd(edges[k].bound));
        let [l0, l1, l2] = [0, 1, 2].map(|k| _mm256_set1_pd(-edges[k].bound));
        let [z0, z1, z2] = inv_z.map(|v| _mm256_set1_pd(v));
        let one = _mm256_set1_pd(1.0);
        for y in y0..=y1 {
            let py = y as f64 + 0.5;
            let [r0, r1, r2] = [0, 1, 2].map(|k| _mm256_set1_pd(edges[k].row(py)));
            let row = (y - r.y0) * r.w;
            let mut x = x0;
            let mut entered = false;
            while x <= x1 {
                let n = (x1 + 1 - x).min(4);
                let valid = (1u32 << n) - 1;
                // Exact: small integers and halves.
                let px = _mm256_add_pd(_mm256_set1_pd(x as f64 + 0.5), lanes);
                let e0 = _mm256_sub_pd(r0, _mm256_mul_pd(s0, _mm256_sub_pd(px, a0)));
                let e1 = _mm256_sub_pd(r1, _mm256_mul_pd(s1, _mm256_sub_pd(px, a1)));
                let e2 = _mm256_sub_pd(r2, _mm256_mul_pd(s2, _mm256_sub_pd(px, a2)));
                let sure_in = _mm256_and_pd(
                    _mm256_and_pd(
                        _mm256_cmp_pd::<_CMP_GT_OQ>(e0, h0),
                        _mm256_cmp_pd::<_CMP_GT_OQ>(e1, h1),
                    ),
                    _mm256_cmp_pd::<_CMP_GT_OQ>(e2, h2),
                );
                let sure_out = _mm256_or_pd(
                    _mm256_or_pd(
                        _mm256_cmp_pd::<_CMP_LT_OQ>(e0, l0),
                        _mm256_cmp_pd::<_CMP_LT_OQ>(e1, l1),
                    ),
                    _mm256_cmp_pd::<_CMP_LT_OQ>(e2, l2),
                );
                let (sure_in, sure_out) = (
                    _mm256_movemask_pd(sure_in) as u32,
                    _mm256_movemask_pd(sure_out) as u32,
                );
                let mut inside = sure_in & valid;
                let mut unsure = !(sure_in | sure_out) & valid;
                if unsure != 0 {
                    let mut e = [[0.0f64; 4]; 3];
                    // SAFETY: each row of `e` holds 4 f64.
                    unsafe {
                        _mm256_storeu_pd(e[0].as_mut_ptr(), e0);
                        _mm256_storeu_pd(e[1].as_mut_ptr(), e1);
                        _mm256_storeu_pd(e[2].as_mut_ptr(), e2);
                    }
                    while unsure != 0 {
                        let l = unsure.trailing_zeros() as usize;
                        unsure &= unsure - 1;
                        let qx = (x + l) as f64 + 0.5;
                        if (0..3).all(|k| edges[k].inside(e[k][l], qx, py)) {
                            inside |= 1 << l;
                        }
                    }
                }
                if inside == 0 {
                    if entered {
                        break;
                    }
                    x += 4;
                    continue;
                }
                entered = true;
                let q = _mm256_add_pd(
                    _mm256_add_pd(_mm256_mul_pd(e0, z0), _mm256_mul_pd(e1, z1)),
                    _mm256_mul_pd(e2, z2),
                );
                let inv_q = _mm256_div_pd(one, q);
                let z = _mm256_cvtpd_ps(_mm256_mul_pd(
                    _mm256_add_pd(_mm256_add_pd(e0, e1), e2),
                    inv_q,
                ));
                // The depth test and the writes lane by lane: a row's span is a few
                // pixels, and whole-lane loads would overlap the stores of the
                // neighbouring triangle just drawn.
                let mut depths = [0.0f32; 4];
                // SAFETY: `depths` holds 4 f32.
                unsafe { _mm_storeu_ps(depths.as_mut_ptr(), z) };
                let at = row + x - r.x0;
                while inside != 0 {
                    let l = inside.trailing_zeros() as usize;
                    inside &= inside - 1;
                    let (z, i) = (depths[l], at + l);
                    // Strictly nearer, and never NaN (a comparison with NaN is false).
                    if z < self.depth[i] {
                        self.depth[i] = z;
                        if keep_triangle {
                            self.triangle[i] = index;
                        }
                    }
                }
                x += 4;
            }
        }
    }
}

/// The pixels `lo..=hi` (of `min..=max`) whose centres lie between the smallest and
/// the largest of `c`; empty (`lo > hi`) if none does.
fn pixel_range(c: [f64; 3], min: usize, max: usize) -> (usize, usize) {
    let lo = c[0].min(c[1]).min(c[2]) - 0.5;
    let hi = c[0].max(c[1]).max(c[2]) - 0.5;
    let (first, last) = (min as f64, max as f64);
    if !(lo <= last && hi >= first) {
        return (1, 0); // also for NaN
    }
    // Both clamped into [min, max], where the casts truncate = floor.
    let lo = lo.max(first);
    let floor = lo as usize;
    let first = floor + usize::from((floor as f64) < lo); // ceil
    (first, hi.min(last) as usize)
}

/// Bilinear lookup in an RGB texture of `width × height` texels stored row by row from
/// the top. `uv` follows glTF (`u` to the right, `v` downward from the top-left corner of
/// the image, texel centres at `((i + 0.5) / width, (j + 0.5) / height)`), with
/// clamp-to-edge addressing. An empty texture, or one with fewer than `width × height`
/// texels, reads as black; a NaN coordinate gives NaN.
pub fn sample_bilinear(texture: &[[f32; 3]], width: u32, height: u32, uv: [f32; 2]) -> [f32; 3] {
    let (w, h) = (width as usize, height as usize);
    if w == 0 || h == 0 || w.checked_mul(h).is_none_or(|n| texture.len() < n) {
        return [0.0; 3];
    }
    let axis = |c: f32, n: usize| {
        let t = (f64::from(c) * n as f64 - 0.5).clamp(0.0, (n - 1) as f64);
        let i = t.floor() as usize; // in [0, n) after the clamp; 0 for NaN
        (i, (i + 1).min(n - 1), t - i as f64)
    };
    let (x0, x1, fx) = axis(uv[0], w);
    let (y0, y1, fy) = axis(uv[1], h);
    let texel = |x: usize, y: usize| texture[y * w + x];
    let (t00, t10, t01, t11) = (texel(x0, y0), texel(x1, y0), texel(x0, y1), texel(x1, y1));
    [0, 1, 2].map(|k| {
        let top = f64::from(t00[k]) * (1.0 - fx) + f64::from(t10[k]) * fx;
        let bottom = f64::from(t01[k]) * (1.0 - fx) + f64::from(t11[k]) * fx;
        (top * (1.0 - fy) + bottom * fy) as f32
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic jumble of overlapping triangles in front of a 97×61 camera, one of
    /// them crossing the near plane.
    fn scene() -> (Vec<Point3<f64>>, Vec<[u32; 3]>, View) {
        let mut positions = Vec::new();
        let mut triangles = Vec::new();
        for t in 0..40u32 {
            let a = f64::from(t);
            for k in 0..3 {
                let b = a * 3.7 + f64::from(k) * 2.1;
                positions.push(Point3::new(
                    0.3 * b.sin(),
                    0.2 * (1.3 * b).cos(),
                    1.0 + 0.4 * (0.7 * b).sin(),
                ));
            }
            triangles.push([3 * t, 3 * t + 1, 3 * t + 2]);
        }
        positions.push(Point3::new(0.0, 0.0, -0.5));
        let n = positions.len() as u32 - 1;
        triangles.push([0, 1, n]);
        let view = View {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
            focal_px: 80.0,
            principal: [48.0, 30.0],
            width: 97,
            height: 61,
        };
        (positions, triangles, view)
    }

    #[test]
    fn depth_only_and_row_rasters_match_the_full_raster() {
        let (positions, triangles, view) = scene();
        let full = rasterize(&positions, &triangles, &view, false).unwrap();
        assert!(full.covered() > 500);
        let depth = rasterize_depth(&positions, &triangles, &view, false, true).unwrap();
        let rows =
            rasterize_rows(&positions, &triangles, &view, false, |_, row| row.to_vec()).unwrap();
        for y in 0..view.height {
            for x in 0..view.width {
                let i = (y * view.width + x) as usize;
                assert_eq!(depth.depth_at(x, y).to_bits(), full.depth[i].to_bits());
                assert_eq!(depth.triangle_at(x, y), full.triangle[i]);
            }
            let w = view.width as usize;
            let covered = &full.triangle[y as usize * w..][..w];
            assert_eq!(rows[y as usize], covered);
        }
    }

    proptest::proptest! {
        /// The depth-only rasteriser (four pixels per step where the CPU has AVX2) draws
        /// the same depth bits and front triangles as the full one (one pixel at a time,
        /// as it keeps barycentrics): random triangles over a pool of corners, many on
        /// pixel centres so that edges run exactly through pixel centres and the exact
        /// test decides, some behind the near plane so that clipped parts are drawn.
        #[test]
        fn depth_rasters_match_the_full_raster_bit_for_bit(
            seed in 0u64..u64::MAX,
            pool in 3usize..30,
            count in 1usize..50,
        ) {
            let mut state = seed;
            let mut next = move || {
                state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
                let mut z = state;
                z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
                z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
                z ^ (z >> 31)
            };
            let (w, h) = (37u32, 23u32);
            // Focal length 1 and depths that are powers of two: a corner on a pixel
            // centre projects onto it exactly.
            let positions: Vec<Point3<f64>> = (0..pool)
                .map(|_| {
                    let r = next();
                    let z: f64 = [0.5, 1.0, 2.0, 4.0, -0.5][(r % 5) as usize];
                    let (px, py) = if r & 8 == 0 {
                        (((r >> 8) % 45) as f64 - 3.5, ((r >> 20) % 30) as f64 - 2.5)
                    } else {
                        let u = ((r >> 8) & 0xffff) as f64 / 65536.0;
                        let v = ((r >> 24) & 0xffff) as f64 / 65536.0;
                        (u * 45.0 - 4.0, v * 30.0 - 3.0)
                    };
                    Point3::new(px * z.abs(), py * z.abs(), z)
                })
                .collect();
            let triangles: Vec<[u32; 3]> = (0..count)
                .map(|_| {
                    let r = next();
                    [r, r >> 16, r >> 32].map(|k| (k % pool as u64) as u32)
                })
                .collect();
            let view = View {
                rotation: Matrix3::identity(),
                translation: Vector3::zeros(),
                focal_px: 1.0,
                principal: [0.0, 0.0],
                width: w,
                height: h,
            };
            let full = rasterize(&positions, &triangles, &view, false).unwrap();
            let depth = rasterize_depth(&positions, &triangles, &view, false, true).unwrap();
            let only = rasterize_depth(&positions, &triangles, &view, false, false).unwrap();
            for y in 0..h {
                for x in 0..w {
                    let i = (y * w + x) as usize;
                    proptest::prop_assert_eq!(depth.depth_at(x, y).to_bits(), full.depth[i].to_bits());
                    proptest::prop_assert_eq!(only.depth_at(x, y).to_bits(), full.depth[i].to_bits());
                    proptest::prop_assert_eq!(depth.triangle_at(x, y), full.triangle[i]);
                }
            }
        }

        /// The band-wise limits equal the rule evaluated pixel by pixel: the largest and
        /// smallest depth of the 3×3 block clipped to the rectangle, infinite where it
        /// holds an empty pixel; on rectangles of any shape (one row, one column, band
        /// edges).
        #[test]
        fn visibility_limits_match_the_block_rule(
            w in 1usize..40,
            h in 1usize..80,
            seed in 0u64..1000,
        ) {
            let depth: Vec<f32> = (0..w * h)
                .map(|i| {
                    let r = (i as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ seed;
                    let r = r.wrapping_mul(0xbf58_476d_1ce4_e5b9) >> 40;
                    if r.is_multiple_of(7) { f32::INFINITY } else { 1.0 + (r % 1000) as f32 / 500.0 }
                })
                .collect();
            let raster = DepthRaster {
                width: w as u32 + 5,
                height: h as u32 + 5,
                x0: 2,
                y0: 3,
                w: w as u32,
                h: h as u32,
                depth: depth.clone(),
                triangle: Vec::new(),
            };
            let tolerance = 0.01;
            let map = raster.visibility(tolerance);
            for y in 0..h {
                for x in 0..w {
                    let block = (y.saturating_sub(1)..(y + 2).min(h))
                        .flat_map(|v| (x.saturating_sub(1)..(x + 2).min(w)).map(move |u| (u, v)))
                        .map(|(u, v)| depth[v * w + u]);
                    let (lo, hi) = block.fold((f32::INFINITY, 0.0f32), |(l, m), d| (l.min(d), m.max(d)));
                    let expected = if hi == f32::INFINITY {
                        f32::INFINITY
                    } else {
                        let bias = Raster::SLOPE_BIAS_PX * (f64::from(hi) - f64::from(lo)) / 2.0;
                        (f64::from(hi) + tolerance + bias) as f32
                    };
                    proptest::prop_assert_eq!(map.limit[y * w + x].to_bits(), expected.to_bits(), "({}, {})", x, y);
                }
            }
        }
    }

    #[test]
    fn visibility_map_edges() {
        // A 2×1 rectangle at (3, 2) of a 6×4 image: visible up to depth 2, then 0.
        let mut map = VisibilityMap {
            width: 6,
            height: 4,
            x0: 3,
            y0: 2,
            w: 2,
            h: 1,
            limit: vec![2.0, 0.0],
            outside_visible: true,
        };
        assert!(map.is_visible(3.0, 2.0, 2.0) && map.is_visible(3.999, 2.999, 1.0));
        assert!(!map.is_visible(3.5, 2.5, 2.001) && !map.is_visible(4.5, 2.5, 1.0));
        // In the image, outside the rectangle, on every side of it.
        for (x, y) in [
            (2.999, 2.5),
            (5.0, 2.5),
            (3.5, 1.999),
            (3.5, 3.0),
            (0.0, 0.0),
        ] {
            assert!(map.is_visible(x, y, 1.0), "{x} {y}");
        }
        // Outside the image, or not a point: never.
        for (x, y) in [
            (-0.001, 1.0),
            (6.0, 1.0),
            (5.999, 4.0),
            (1.0, -0.5),
            (f32::NAN, 1.0),
        ] {
            assert!(!map.is_visible(x, y, 1.0), "{x} {y}");
        }
        assert!(map.is_visible(5.999, 3.999, 1.0));
        assert!(!map.is_visible(1.0, 1.0, f32::NAN) && !map.is_visible(1.0, 1.0, 0.0));
        map.outside_visible = false;
        assert!(!map.is_visible(0.0, 0.0, 1.0) && map.is_visible(3.0, 2.0, 1.0));
    }

    #[test]
    fn visibility_map_agrees_with_is_visible() {
        let (positions, triangles, view) = scene();
        let full = rasterize(&positions, &triangles, &view, false).unwrap();
        let map = rasterize_depth(&positions, &triangles, &view, false, false)
            .unwrap()
            .visibility(0.01);
        let (mut checked, mut visible) = (0, 0);
        for i in 0..4000 {
            let a = f64::from(i);
            let p = Point3::new(
                0.45 * (a * 0.37).sin(),
                0.3 * (a * 0.53).cos(),
                1.0 + 0.5 * (a * 0.11).sin(),
            );
            let expected = full.is_visible(&view, &p, 0.01);
            let Some((px, z)) = view.project(&p) else {
                assert!(!expected);
                continue;
            };
            let got = map.is_visible(px.x as f32, px.y as f32, z as f32);
            // f32 rounding of the pixel may move a point across a pixel edge.
            if got != expected {
                let near_edge = (px.x.fract() < 1e-4 || px.x.fract() > 1.0 - 1e-4)
                    || (px.y.fract() < 1e-4 || px.y.fract() > 1.0 - 1e-4);
                assert!(near_edge, "point {p:?}: map {got}, raster {expected}");
            }
            checked += 1;
            visible += usize::from(expected);
        }
        assert!(
            checked > 3000 && visible > 500 && visible < checked,
            "{visible}/{checked}"
        );
    }
}
