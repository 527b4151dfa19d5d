//! The fusion itself (the steps of the module documentation), on validated input.

use nalgebra::{Point2, Point3, Vector3};
use rayon::prelude::*;

use crate::camera::Camera;
use crate::mesh::Mesh;
use crate::photo::LinearRgb;
use crate::raster::{self, View};

use super::atlas::{self, TexelMap, UvAtlas};
use super::gain;
use super::grid::{self, Grid};
use super::{
    DEPTH_TOLERANCE, Fused, HOLE_WEIGHT, NO_CONTRIBUTION_SHARE, PLAUSIBLE_GAIN, Provenance,
    TextureConfig, TextureError, TextureWarning, UNDERSAMPLED_PX, ViewContribution, ViewImage,
};

/// The deformed textured surface: the point and normal behind every texel.
struct Surface<'a> {
    positions: &'a [Point3<f64>],
    /// Unit normal per position (zero where no textured triangle gives one).
    normals: Vec<Vector3<f64>>,
    /// Position indices of each atlas triangle's corners.
    corners: Vec<[u32; 3]>,
    /// Largest extent of the textured positions' bounding box.
    extent: f64,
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
        Surface {
            positions,
            normals,
            corners,
            extent,
        }
    }

    /// Point and unit normal (zero if undefined) at barycentrics `b` of atlas triangle `t`.
    fn at(&self, t: u32, b: [f32; 2]) -> (Point3<f64>, Vector3<f64>) {
        let [i, j, k] = self.corners[t as usize].map(|p| p as usize);
        let (b0, b1) = (f64::from(b[0]), f64::from(b[1]));
        let b2 = 1.0 - b0 - b1;
        let p = self.positions[i].coords * b0
            + self.positions[j].coords * b1
            + self.positions[k].coords * b2;
        let n = self.normals[i] * b0 + self.normals[j] * b1 + self.normals[k] * b2;
        (
            Point3::from(p),
            n.try_normalize(0.0).unwrap_or_else(Vector3::zeros),
        )
    }
}

/// Rows of texels per parallel work item; fixed, so that sums over texels are reduced in
/// the same order whatever the number of threads.
const CHUNK_ROWS: usize = 8;

/// `c^β`, with the common `β = 2` as a product.
fn pow_beta(c: f64, beta: f64) -> f64 {
    if beta == 2.0 { c * c } else { c.powf(beta) }
}

/// One view's camera and photo, as the per-texel tests see them.
struct ViewGeometry<'a> {
    camera: Camera,
    image: &'a LinearRgb,
    centre: Point3<f64>,
    border: f64,
    beta: f32,
}

impl ViewGeometry<'_> {
    /// The pixel where `p` is seen and its positional certainty `c = n·(C − p)/‖C − p‖`,
    /// if `p` faces the camera and projects inside the photo minus the border.
    fn look(&self, p: &Point3<f64>, n: &Vector3<f64>) -> Option<(Point2<f64>, f64)> {
        let d = self.centre - p;
        let c = n.dot(&d) / d.norm();
        if c.is_nan() || c <= 0.0 {
            return None;
        }
        let x = self.camera.project(p)?;
        let (w, h) = (f64::from(self.image.width), f64::from(self.image.height));
        let b = self.border;
        let inside = x.x >= b && x.x <= w - b && x.y >= b && x.y <= h - b;
        inside.then_some((x, c))
    }

    /// The weight `c^β · F` of a texel with certainty `c` and quantised feather `f`.
    fn weight(&self, c: f64, f: u16) -> f32 {
        let c = c as f32;
        let cb = if self.beta == 2.0 {
            c * c
        } else {
            c.powf(self.beta)
        };
        cb * f32::from(f) / f32::from(u16::MAX)
    }

    /// The photo's colour at pixel coordinates `x` (bilinear, pixel centres at +0.5,
    /// clamped to the edge).
    fn sample(&self, x: Point2<f64>) -> [f32; 3] {
        let img = self.image;
        let (w, h) = (img.width as usize, img.height as usize);
        let fx = (x.x - 0.5).clamp(0.0, (w - 1) as f64);
        let fy = (x.y - 0.5).clamp(0.0, (h - 1) as f64);
        let (x0, y0) = (fx as usize, fy as usize); // non-negative: the casts floor
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (tx, ty) = ((fx - x0 as f64) as f32, (fy - y0 as f64) as f32);
        let px = |x: usize, y: usize| img.pixels[y * w + x];
        let (a, b, c, d) = (px(x0, y0), px(x1, y0), px(x0, y1), px(x1, y1));
        std::array::from_fn(|k| {
            let top = a[k] + (b[k] - a[k]) * tx;
            let bottom = c[k] + (d[k] - c[k]) * tx;
            top + (bottom - top) * ty
        })
    }

    /// The rasteriser's view of this camera (no radial distortion).
    fn raster_view(&self) -> View {
        View {
            rotation: *self.camera.rotation.matrix(),
            translation: self.camera.translation,
            focal_px: self.camera.focal_px,
            principal: self.camera.principal,
            width: self.image.width,
            height: self.image.height,
        }
    }
}

/// What the per-view pass found about one view.
struct ViewPass {
    /// Quantised feather per texel (`F · 65535`, at least 1 where valid; 0: not valid).
    feather: Vec<u16>,
    valid_texels: usize,
    footprint_px: f64,
}

/// What the texel pass sums over one chunk of rows.
struct TexelSums {
    share: Vec<f64>,
    dominant_texels: Vec<usize>,
    overlaps: Option<gain::Overlaps>,
    seen_texels: usize,
}

impl TexelSums {
    fn new(views: usize, gain_compensation: bool) -> TexelSums {
        TexelSums {
            share: vec![0.0; views],
            dominant_texels: vec![0; views],
            overlaps: gain_compensation.then(|| gain::Overlaps::new(views)),
            seen_texels: 0,
        }
    }
}

/// The state of one fusion.
pub(super) struct Fusion<'a> {
    atlas: UvAtlas,
    map: TexelMap,
    grid: Grid,
    surface: Surface<'a>,
    /// Surface point and normal behind every texel (computed once; zero outside the
    /// islands).
    points: Vec<(Point3<f64>, Vector3<f64>)>,
    views: Vec<ViewGeometry<'a>>,
    names: Vec<&'a str>,
    /// The whole mesh as position-index triangles (the occluders).
    occluders: Vec<[u32; 3]>,
    positions: &'a [Point3<f64>],
    config: TextureConfig,
}

impl<'a> Fusion<'a> {
    pub(super) fn new(
        positions: &'a [Point3<f64>],
        mesh: &Mesh,
        atlas: UvAtlas,
        views: &[ViewImage<'a>],
        config: &TextureConfig,
    ) -> Result<Fusion<'a>, TextureError> {
        let map = atlas::rasterize_atlas(&atlas, config.size)?;
        let n = config.size as usize;
        let grid = Grid {
            width: n,
            height: n,
            wrap_x: atlas.wrap_u,
        };
        let surface = Surface::new(positions, &atlas);
        let points = (0..grid.len())
            .into_par_iter()
            .map(|i| {
                if map.is_island(i) {
                    surface.at(map.triangle[i], map.barycentric[i])
                } else {
                    (Point3::origin(), Vector3::zeros())
                }
            })
            .collect();
        let occluders = mesh
            .triangles
            .iter()
            .map(|t| t.map(|v| mesh.vertex_position[v as usize]))
            .collect();
        let geometry = views
            .iter()
            .map(|v| ViewGeometry {
                camera: v.camera,
                image: v.image,
                centre: v.camera.centre(),
                border: config.border_px,
                beta: config.beta,
            })
            .collect();
        Ok(Fusion {
            atlas,
            map,
            grid,
            surface,
            points,
            views: geometry,
            names: views.iter().map(|v| v.name).collect(),
            occluders,
            positions,
            config: *config,
        })
    }

    /// Surface point and normal behind island texel `i`.
    fn texel(&self, i: usize) -> (Point3<f64>, Vector3<f64>) {
        self.points[i]
    }

    /// Valid texels of view `k` and their feather, and its texel footprint.
    fn view_pass(&self, k: usize) -> Result<ViewPass, TextureError> {
        let geo = &self.views[k];
        let view = geo.raster_view();
        let raster = raster::rasterize(self.positions, &self.occluders, &view, false)?;
        let tolerance = DEPTH_TOLERANCE * self.surface.extent;
        let footprint = self.footprints(&view);
        let len = self.grid.len();
        let w = self.grid.width;
        let beta = f64::from(self.config.beta);
        let mut valid = vec![false; len];
        // Per chunk of rows: valid texels and the footprint sums, reduced in row order.
        let partial: Vec<(usize, f64, f64)> = valid
            .par_chunks_mut(w * CHUNK_ROWS)
            .enumerate()
            .map(|(chunk, valid)| {
                let base = chunk * w * CHUNK_ROWS;
                let (mut n, mut fp_sum, mut fp_weight) = (0usize, 0.0f64, 0.0f64);
                for (j, ok) in valid.iter_mut().enumerate() {
                    let i = base + j;
                    if !self.map.is_island(i) {
                        continue;
                    }
                    let (p, nrm) = self.texel(i);
                    let Some((_, c)) = geo.look(&p, &nrm) else {
                        continue;
                    };
                    if raster.is_visible(&view, &p, tolerance) {
                        *ok = true;
                        n += 1;
                        let cb = pow_beta(c, beta);
                        fp_sum += cb * f64::from(footprint[self.map.triangle[i] as usize]);
                        fp_weight += cb;
                    }
                }
                (n, fp_sum, fp_weight)
            })
            .collect();
        drop(raster);
        let (mut valid_texels, mut fp_sum, mut fp_weight) = (0usize, 0.0f64, 0.0f64);
        for (n, s, wt) in partial {
            valid_texels += n;
            fp_sum += s;
            fp_weight += wt;
        }
        let source: Vec<bool> = (0..len)
            .into_par_iter()
            .map(|i| self.map.is_island(i) && !valid[i])
            .collect();
        let distance = grid::chamfer_distance(self.grid, &source);
        drop(source);
        let d_f = self.config.feather_texels;
        let feather = valid
            .par_iter()
            .zip(&distance)
            .map(|(&ok, &d)| {
                if !ok {
                    return 0;
                }
                let f = if d_f > 0.0 {
                    let t = (d / d_f).clamp(0.0, 1.0);
                    t * t * (3.0 - 2.0 * t)
                } else {
                    1.0
                };
                ((f * f32::from(u16::MAX)).round() as u16).max(1)
            })
            .collect();
        Ok(ViewPass {
            feather,
            valid_texels,
            footprint_px: if fp_weight > 0.0 {
                fp_sum / fp_weight
            } else {
                0.0
            },
        })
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

    pub(super) fn run(self) -> Result<Fused, TextureError> {
        let k_views = self.views.len();
        let len = self.grid.len();

        // Per view: valid texels and feathers (views in parallel, in input order).
        let passes = (0..k_views)
            .into_par_iter()
            .map(|k| self.view_pass(k))
            .collect::<Result<Vec<_>, _>>()?;
        let summary: Vec<(usize, f64)> = passes
            .iter()
            .map(|p| (p.valid_texels, p.footprint_px))
            .collect();

        // Per texel, all views at once: summed weight, dominant view, blend shares and
        // the overlaps for the gains. Chunks of rows in parallel, their sums reduced in
        // row order.
        let w = self.grid.width;
        let mut weight_sum = vec![0.0f32; len];
        let mut dominant: Vec<Option<u8>> = vec![None; len];
        let gain_compensation = self.config.gain_compensation;
        let partial: Vec<TexelSums> = weight_sum
            .par_chunks_mut(w * CHUNK_ROWS)
            .zip(dominant.par_chunks_mut(w * CHUNK_ROWS))
            .enumerate()
            .map(|(chunk, (weight_sum, dominant))| {
                let base = chunk * w * CHUNK_ROWS;
                let mut sums = TexelSums::new(k_views, gain_compensation);
                let mut samples: Vec<(usize, f32, [f32; 3])> = Vec::with_capacity(k_views);
                for (j, (ws, dom)) in weight_sum.iter_mut().zip(dominant.iter_mut()).enumerate() {
                    let i = base + j;
                    if !self.map.is_island(i) {
                        continue;
                    }
                    samples.clear();
                    let (p, n) = self.texel(i);
                    for (k, (geo, pass)) in self.views.iter().zip(&passes).enumerate() {
                        let f = pass.feather[i];
                        if f == 0 {
                            continue;
                        }
                        if let Some((x, c)) = geo.look(&p, &n) {
                            samples.push((k, geo.weight(c, f), geo.sample(x)));
                        }
                    }
                    let total: f32 = samples.iter().map(|s| s.1).sum();
                    *ws = total;
                    if total < HOLE_WEIGHT {
                        continue;
                    }
                    sums.seen_texels += 1;
                    let mut best = 0;
                    for (j, s) in samples.iter().enumerate() {
                        sums.share[s.0] += f64::from(s.1 / total);
                        if s.1 > samples[best].1 {
                            best = j;
                        }
                    }
                    let k_best = samples[best].0;
                    *dom = Some(k_best as u8); // k < MAX_VIEWS = 255
                    sums.dominant_texels[k_best] += 1;
                    if let Some(overlaps) = &mut sums.overlaps {
                        for (a, sa) in samples.iter().enumerate() {
                            for sb in &samples[a + 1..] {
                                let w = f64::from(sa.1.min(sb.1));
                                overlaps.add(sa.0, sb.0, w, sa.2, sb.2);
                            }
                        }
                    }
                }
                sums
            })
            .collect();
        let mut share = vec![0.0f64; k_views];
        let mut dominant_texels = vec![0usize; k_views];
        let mut overlaps = gain::Overlaps::new(k_views);
        let mut seen_texels = 0usize;
        for p in &partial {
            seen_texels += p.seen_texels;
            for k in 0..k_views {
                share[k] += p.share[k];
                dominant_texels[k] += p.dominant_texels[k];
            }
            if let Some(o) = &p.overlaps {
                overlaps.merge(o);
            }
        }
        drop(partial);
        if seen_texels == 0 {
            return Err(TextureError::NothingSeen);
        }
        let gains = if self.config.gain_compensation {
            overlaps.gains()
        } else {
            vec![[1.0; 3]; k_views]
        };

        // Multiband blend, one view at a time (each view's texels in parallel).
        let mut blend = grid::BlendPyramid::new(self.grid, self.config.bands());
        // One set of buffers for all views, cleared before each.
        let mut colour = vec![[0.0f32; 3]; len];
        let mut known = vec![false; len];
        let mut weight = vec![[0.0f32]; len];
        for (k, (geo, pass)) in self.views.iter().zip(&passes).enumerate() {
            if pass.valid_texels == 0 {
                continue;
            }
            let gain = gains[k];
            colour
                .par_chunks_mut(w)
                .zip(known.par_chunks_mut(w))
                .zip(weight.par_chunks_mut(w))
                .enumerate()
                .for_each(|(y, ((colour, known), weight))| {
                    colour.fill([0.0; 3]);
                    known.fill(false);
                    weight.fill([0.0]);
                    for x in 0..w {
                        let i = y * w + x;
                        let f = pass.feather[i];
                        if f == 0 {
                            continue;
                        }
                        let (p, n) = self.texel(i);
                        let Some((px, c)) = geo.look(&p, &n) else {
                            continue;
                        };
                        let s = geo.sample(px);
                        colour[x] = std::array::from_fn(|ch| s[ch] * gain[ch]);
                        known[x] = true;
                        if weight_sum[i] >= HOLE_WEIGHT {
                            weight[x] = [geo.weight(c, f) / weight_sum[i]];
                        }
                    }
                });
            grid::push_pull(self.grid, &mut colour, &known);
            blend.add(&colour, &weight);
        }
        drop((colour, known, weight));
        drop(passes);
        let mut texture = blend.collapse();

        // Holes, background and gutter.
        let seen: Vec<bool> = weight_sum.par_iter().map(|&w| w >= HOLE_WEIGHT).collect();
        drop(weight_sum);
        texture.par_iter_mut().for_each(|t| {
            for c in t.iter_mut() {
                *c = c.max(0.0);
            }
        });
        grid::push_pull(self.grid, &mut texture, &seen);
        drop(seen);
        let island: Vec<bool> = (0..len)
            .into_par_iter()
            .map(|i| self.map.is_island(i))
            .collect();
        grid::dilate(self.grid, &mut texture, &island, self.config.dilate());

        // Provenance and warnings.
        let island_texels = self.map.island_texels;
        let mut warnings = Vec::new();
        let overlap = self.map.uv_area_texels - island_texels as f64;
        if overlap > (0.01 * self.map.uv_area_texels).max(64.0) {
            warnings.push(TextureWarning::UvOverlap {
                texels: overlap.round() as usize,
            });
        }
        let mut contributions = Vec::with_capacity(k_views);
        for k in 0..k_views {
            let name = self.names[k].to_string();
            let share = share[k] / seen_texels as f64;
            let (valid_texels, footprint_px) = summary[k];
            if valid_texels == 0 || share < NO_CONTRIBUTION_SHARE {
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
            let g = gains[k];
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
                valid_texels,
                dominant_texels: dominant_texels[k],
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
            atlas: self.atlas,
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
