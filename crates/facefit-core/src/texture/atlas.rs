//! The texture atlas (SPEC §6.1): which surface point every texel shows. Either the
//! template's own UVs, or a cylindrical map around the head's vertical axis with its seam
//! at the back; either way the atlas triangles are rasterised in UV space by the exact
//! z-buffer rasteriser of [`crate::raster`] (a flat "camera" whose pixels are texels), so
//! shared UV edges give no cracks and no texel is drawn twice by one UV island.

use std::collections::HashMap;

use nalgebra::{Matrix3, Point3, Vector3};

use crate::mesh::Mesh;
use crate::raster::{self, Raster, RasterError, View};

/// The UV layout a fused texture belongs to: a vertex set of its own (position index and
/// UV per vertex) and one triangle per textured mesh triangle.
#[derive(Debug, Clone, PartialEq)]
pub struct UvAtlas {
    /// Position index (into the mesh positions) of each atlas vertex.
    pub vertex_position: Vec<u32>,
    /// UV of each atlas vertex (glTF: u right, v down from the top-left corner).
    pub uvs: Vec<[f32; 2]>,
    /// Atlas triangles (atlas-vertex indices), counter-clockwise like the mesh's.
    pub triangles: Vec<[u32; 3]>,
    /// The mesh triangle each atlas triangle textures.
    pub source_triangle: Vec<u32>,
    /// Whether u is periodic (the cylindrical atlas: triangles across the seam carry
    /// u > 1 and need a repeating sampler).
    pub wrap_u: bool,
}

impl UvAtlas {
    /// The atlas of the mesh's own UVs for `textured` mesh triangles: atlas vertices are the
    /// mesh's render vertices, so the mesh can be exported as it is.
    pub(super) fn template(mesh: &Mesh, uvs: &[[f32; 2]], textured: &[u32]) -> UvAtlas {
        UvAtlas {
            vertex_position: mesh.vertex_position.clone(),
            uvs: uvs.to_vec(),
            triangles: textured
                .iter()
                .map(|&t| mesh.triangles[t as usize])
                .collect(),
            source_triangle: textured.to_vec(),
            wrap_u: false,
        }
    }

    /// Position indices of the corners of atlas triangle `t`.
    pub(super) fn corner_positions(&self, t: usize) -> [u32; 3] {
        self.triangles[t].map(|v| self.vertex_position[v as usize])
    }
}

/// A cylindrical atlas (SPEC §6.1a) for the `textured` triangles of `mesh`, with the
/// given (deformed) positions: the axis is vertical through the centre `c` of the
/// textured positions' bounding box, `θ = atan2(x − c_x, z − c_z)` (0 at the nose),
/// `u = 0.5 + θ/2π`,
/// and `v = (y_max − y)/(y_max − y_min)` — measured down from the crown, because facefit
/// UVs run downward from the top of the image (SPEC's `v` is upward). A triangle whose u
/// span exceeds 0.5 crosses the seam at the back of the head: its corners with u < 0.5
/// get duplicated vertices with u + 1, so its UVs stay contiguous (`wrap_u`).
///
/// SPEC puts the axis through the centroid; on the default head the densely meshed face
/// pulls the centroid so far forward that the front of the neck lies behind the axis
/// and lands at the back of the map, hence the bounding-box centre. Near the top of the
/// axis (the crown) the map is strongly distorted, and surfaces that fold over in θ or y
/// (ears, under the chin, the mouth and eye sockets) overlap in the atlas, as in every
/// cylindrical map ([`super::TextureWarning::UvOverlap`]).
pub(super) fn cylindrical_atlas(
    positions: &[Point3<f64>],
    mesh: &Mesh,
    textured: &[u32],
) -> UvAtlas {
    let corner_positions =
        |t: u32| mesh.triangles[t as usize].map(|v| mesh.vertex_position[v as usize]);
    let mut used = vec![false; positions.len()];
    for &t in textured {
        for p in corner_positions(t) {
            used[p as usize] = true;
        }
    }
    let (mut lo, mut hi) = (
        Vector3::repeat(f64::INFINITY),
        Vector3::repeat(f64::NEG_INFINITY),
    );
    for (p, _) in positions.iter().zip(&used).filter(|(_, u)| **u) {
        lo = lo.inf(&p.coords);
        hi = hi.sup(&p.coords);
    }
    let centre = (lo + hi) / 2.0;
    let (y_min, y_max) = (lo.y, hi.y);
    let height = if y_max > y_min { y_max - y_min } else { 1.0 };
    let uv_of = |p: u32| {
        let q = positions[p as usize];
        let theta = (q.x - centre.x).atan2(q.z - centre.z);
        [
            (0.5 + theta / std::f64::consts::TAU) as f32,
            ((y_max - q.y) / height) as f32,
        ]
    };

    let mut atlas = UvAtlas {
        vertex_position: Vec::new(),
        uvs: Vec::new(),
        triangles: Vec::with_capacity(textured.len()),
        source_triangle: textured.to_vec(),
        wrap_u: true,
    };
    // (position, shifted by +1 in u) → atlas vertex
    let mut vertices: HashMap<(u32, bool), u32> = HashMap::new();
    for &t in textured {
        let corners = corner_positions(t);
        let uv = corners.map(uv_of);
        let shift = seam_shift(uv.map(|c| c[0]));
        let mut tri = [0u32; 3];
        for k in 0..3 {
            let shifted = shift[k];
            let next = atlas.vertex_position.len() as u32;
            let id = *vertices.entry((corners[k], shifted)).or_insert(next);
            if id == next {
                atlas.vertex_position.push(corners[k]);
                let u = if shifted { uv[k][0] + 1.0 } else { uv[k][0] };
                atlas.uvs.push([u, uv[k][1]]);
            }
            tri[k] = id;
        }
        atlas.triangles.push(tri);
    }
    atlas
}

/// Which corners of a triangle with these u values get u + 1: none if its u span is at
/// most 0.5; otherwise those below 0.5 (it crosses the seam), unless shifting only the
/// lowest corner gives a smaller span (a triangle around the axis, at the crown, spans
/// more than half a turn either way: it gets the smallest span there is).
fn seam_shift(u: [f32; 3]) -> [bool; 3] {
    let span = |s: [bool; 3]| {
        let v: [f32; 3] = std::array::from_fn(|k| if s[k] { u[k] + 1.0 } else { u[k] });
        v.iter().cloned().fold(f32::NEG_INFINITY, f32::max)
            - v.iter().cloned().fold(f32::INFINITY, f32::min)
    };
    let none = [false; 3];
    if span(none) <= 0.5 {
        return none;
    }
    let mut order = [0, 1, 2];
    order.sort_by(|&a, &b| u[a].total_cmp(&u[b]));
    let mut lowest = none;
    lowest[order[0]] = true;
    let mut lowest_two = lowest;
    lowest_two[order[1]] = true;
    let below_half = u.map(|x| x < 0.5);
    [below_half, lowest, lowest_two, none]
        .into_iter()
        .min_by(|a, b| span(*a).total_cmp(&span(*b)))
        .unwrap_or(none)
}

/// The texels inside the UV islands, row by row: texel `j` (its island index) lies at
/// column `col[j]` of the row `y` with `row_start[y] <= j < row_start[y + 1]`, inside
/// raster triangle `triangle[j]` (see [`TexelMap::raster`]).
pub(super) struct TexelMap {
    /// Texture width and height, texels.
    pub size: usize,
    /// `size + 1` offsets into the island texels, per row.
    pub row_start: Vec<u32>,
    pub col: Vec<u16>,
    /// The triangle of [`TexelMap::raster`] drawn at each island texel.
    pub triangle: Vec<u32>,
    /// The triangles drawn: per raster triangle its atlas triangle and its corners in
    /// texel coordinates (the atlas triangles, plus, with `wrap_u`, copies shifted by one
    /// texture width for triangles reaching past u = 1).
    pub raster: Vec<(u32, [[f64; 2]; 3])>,
    /// Sum of the atlas triangles' UV areas, in texels (exceeds the island texels where
    /// triangles overlap).
    pub uv_area_texels: f64,
}

impl TexelMap {
    /// Number of island texels.
    pub fn len(&self) -> usize {
        self.col.len()
    }

    /// The island texels of row `y`.
    pub fn row(&self, y: usize) -> std::ops::Range<usize> {
        self.row_start[y] as usize..self.row_start[y + 1] as usize
    }

    /// Texture index (`y · size + x`) of island texel `j` in row `y`.
    pub fn index(&self, y: usize, j: usize) -> usize {
        y * self.size + usize::from(self.col[j])
    }

    /// The atlas triangle of island texel `j`.
    pub fn atlas_triangle(&self, j: usize) -> u32 {
        self.raster[self.triangle[j] as usize].0
    }
}

/// Rasterises the atlas over a `size × size` texture: texel `(x, y)` samples UV
/// `((x + 0.5)/size, (y + 0.5)/size)`. The UV plane is drawn as the plane z = 1 seen by
/// a camera with focal length 1 at the origin, so pixel coordinates are `u·size, v·size`.
/// Where triangles overlap, the lower atlas triangle wins. With `wrap_u`, triangles
/// reaching past u = 1 are drawn a second time shifted by −1.
///
/// Transient memory: one band of the raster per thread; the map keeps 10 bytes per
/// island texel.
pub(super) fn rasterize_atlas(atlas: &UvAtlas, size: u32) -> Result<TexelMap, RasterError> {
    let n = f64::from(size);
    let mut points: Vec<Point3<f64>> = atlas
        .uvs
        .iter()
        .map(|uv| Point3::new(f64::from(uv[0]) * n, f64::from(uv[1]) * n, 1.0))
        .collect();
    let mut triangles = atlas.triangles.clone();
    let mut owner: Vec<u32> = (0..atlas.triangles.len() as u32).collect();
    let mut uv_area = 0.0;
    for (t, tri) in atlas.triangles.iter().enumerate() {
        let [a, b, c] = tri.map(|v| points[v as usize]);
        uv_area += ((b - a).cross(&(c - a))).z.abs() / 2.0;
        if atlas.wrap_u && tri.iter().any(|&v| atlas.uvs[v as usize][0] > 1.0) {
            let base = points.len() as u32;
            for p in [a, b, c] {
                points.push(Point3::new(p.x - n, p.y, 1.0));
            }
            triangles.push([base, base + 1, base + 2]);
            owner.push(t as u32);
        }
    }
    let view = View {
        rotation: Matrix3::identity(),
        translation: Vector3::zeros(),
        focal_px: 1.0,
        principal: [0.0, 0.0],
        width: size,
        height: size,
    };
    let rows: Vec<Vec<(u16, u32)>> =
        raster::rasterize_rows(&points, &triangles, &view, false, |_, row| {
            let covered = row.iter().filter(|&&t| t != Raster::EMPTY).count();
            let mut texels = Vec::with_capacity(covered);
            for (x, &t) in row.iter().enumerate() {
                if t != Raster::EMPTY {
                    texels.push((x as u16, t)); // x < size <= 4096
                }
            }
            texels
        })?;
    let total: usize = rows.iter().map(Vec::len).sum();
    let mut row_start = Vec::with_capacity(rows.len() + 1);
    let mut col = Vec::with_capacity(total);
    let mut triangle = Vec::with_capacity(total);
    row_start.push(0u32);
    for r in rows {
        for (x, t) in r {
            col.push(x);
            triangle.push(t);
        }
        row_start.push(col.len() as u32); // at most 4096² texels
    }
    let raster = triangles
        .iter()
        .zip(&owner)
        .map(|(tri, &o)| (o, tri.map(|v| [points[v as usize].x, points[v as usize].y])))
        .collect();
    Ok(TexelMap {
        size: size as usize,
        row_start,
        col,
        triangle,
        raster,
        uv_area_texels: uv_area,
    })
}
