//! The triangle mesh every importer produces and every algorithm consumes.
//!
//! Two levels of vertex, because formats index position, UV and normal separately:
//! - **positions** are the geometric vertices (what deformation moves; what landmarks and
//!   regions refer to);
//! - **render vertices** are unique (position, UV, normal) combinations, each remembering
//!   its position index in [`Mesh::vertex_position`]. A position that sits on a UV seam
//!   has several render vertices; deforming the positions and re-expanding moves all of
//!   them together, so no crack can open.
//!
//! Conventions: right-handed, Y-up. Units are the source's until a template converts
//! them (glTF output is metres). UVs follow glTF: `u` to the right, `v` downward from the
//! top row of the image (importers of bottom-up formats store `1 − v`).

use std::ops::Range;

use nalgebra::{Point3, Vector3};

/// A triangle mesh with split render vertices, parts and materials.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    /// Geometric vertex positions.
    pub positions: Vec<Point3<f64>>,
    /// For each render vertex, the index of its position.
    pub vertex_position: Vec<u32>,
    /// Per render vertex texture coordinates (glTF convention), if the mesh has UVs.
    pub uvs: Option<Vec<[f32; 2]>>,
    /// Per render vertex unit normals, if known.
    pub normals: Option<Vec<Vector3<f32>>>,
    /// Triangles as render-vertex indices, counter-clockwise seen from outside.
    pub triangles: Vec<[u32; 3]>,
    /// Per triangle smoothing-group bit mask (3ds Max semantics): two triangles that share
    /// a position and a bit are smoothed together; 0 means faceted.
    pub smoothing_groups: Vec<u32>,
    /// Named parts, each a contiguous range of `triangles`, in order, covering all of them.
    pub parts: Vec<Part>,
    /// Materials referred to by parts.
    pub materials: Vec<Material>,
    /// Morph targets as per-*position* displacements.
    pub morph_targets: Vec<MorphTarget>,
}

/// A named group of triangles with one material (an ASE object/sub-material, an OBJ
/// `g`/`usemtl` run, a glTF primitive).
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    pub name: String,
    pub material: Option<usize>,
    pub triangles: Range<usize>,
}

/// A material reduced to what facefit carries into glTF PBR.
#[derive(Debug, Clone, PartialEq)]
pub struct Material {
    pub name: String,
    /// Linear RGBA base colour factor.
    pub base_color: [f32; 4],
    /// Path or name of the base-colour image as written in the source file.
    pub base_color_texture: Option<String>,
    /// UV transform of the base-colour map (ASE `*UVW_*`), if not the identity.
    pub uv_transform: Option<UvTransform>,
}

impl Material {
    pub fn named(name: impl Into<String>) -> Self {
        Self {
            name: name.into(),
            base_color: [0.8, 0.8, 0.8, 1.0],
            base_color_texture: None,
            uv_transform: None,
        }
    }
}

/// Offset, tiling and rotation of a texture map (3ds Max `*UVW_*` semantics).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UvTransform {
    pub offset: [f32; 2],
    pub scale: [f32; 2],
    /// Rotation in radians.
    pub rotation: f32,
}

/// A morph target: a displacement per geometric position, with a name.
#[derive(Debug, Clone, PartialEq)]
pub struct MorphTarget {
    pub name: String,
    pub deltas: Vec<Vector3<f32>>,
}

/// What validation measured on a valid mesh.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MeshStats {
    pub positions: usize,
    pub vertices: usize,
    pub triangles: usize,
    /// Triangles with a repeated position or zero area (kept, but skipped for normals).
    pub degenerate_triangles: usize,
}

/// Why a mesh is not valid.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MeshError {
    #[error("{what} {index} refers to {target} {value}, but there are only {count}")]
    IndexOutOfRange {
        what: &'static str,
        index: usize,
        target: &'static str,
        value: u64,
        count: usize,
    },
    #[error("{what} has {found} entries, expected {expected}")]
    LengthMismatch {
        what: String,
        found: usize,
        expected: usize,
    },
    #[error("{what} {index} is not finite")]
    NonFinite { what: &'static str, index: usize },
    #[error(
        "parts must cover triangles 0..{triangles} in order; part {part} ({name}) covers {range:?}"
    )]
    BadParts {
        part: usize,
        name: String,
        range: Range<usize>,
        triangles: usize,
    },
}

impl Mesh {
    /// Number of render vertices.
    pub fn vertex_count(&self) -> usize {
        self.vertex_position.len()
    }

    /// Position of render vertex `v`.
    pub fn vertex(&self, v: u32) -> Point3<f64> {
        self.positions[self.vertex_position[v as usize] as usize]
    }

    /// Checks every index, length and number; counts degenerate triangles.
    pub fn validate(&self) -> Result<MeshStats, MeshError> {
        for (i, p) in self.positions.iter().enumerate() {
            if !p.iter().all(|c| c.is_finite()) {
                return Err(MeshError::NonFinite {
                    what: "position",
                    index: i,
                });
            }
        }
        for (v, &p) in self.vertex_position.iter().enumerate() {
            if p as usize >= self.positions.len() {
                return Err(MeshError::IndexOutOfRange {
                    what: "render vertex",
                    index: v,
                    target: "position",
                    value: p.into(),
                    count: self.positions.len(),
                });
            }
        }
        let nv = self.vertex_count();
        if let Some(uvs) = &self.uvs {
            check_len("uvs", uvs.len(), nv)?;
            if let Some(i) = uvs.iter().position(|uv| !uv.iter().all(|c| c.is_finite())) {
                return Err(MeshError::NonFinite {
                    what: "uv",
                    index: i,
                });
            }
        }
        if let Some(normals) = &self.normals {
            check_len("normals", normals.len(), nv)?;
            if let Some(i) = normals
                .iter()
                .position(|n| !n.iter().all(|c| c.is_finite()))
            {
                return Err(MeshError::NonFinite {
                    what: "normal",
                    index: i,
                });
            }
        }
        check_len(
            "smoothing_groups",
            self.smoothing_groups.len(),
            self.triangles.len(),
        )?;
        let mut degenerate = 0;
        for (t, tri) in self.triangles.iter().enumerate() {
            for &v in tri {
                if v as usize >= nv {
                    return Err(MeshError::IndexOutOfRange {
                        what: "triangle",
                        index: t,
                        target: "render vertex",
                        value: v.into(),
                        count: nv,
                    });
                }
            }
            if self.face_normal(t).norm_squared() == 0.0 {
                degenerate += 1;
            }
        }
        let mut next = 0;
        for (i, part) in self.parts.iter().enumerate() {
            if part.triangles.start != next || part.triangles.end < part.triangles.start {
                return Err(self.bad_part(i));
            }
            if let Some(m) = part.material
                && m >= self.materials.len()
            {
                return Err(MeshError::IndexOutOfRange {
                    what: "part",
                    index: i,
                    target: "material",
                    value: m as u64,
                    count: self.materials.len(),
                });
            }
            next = part.triangles.end;
        }
        if next != self.triangles.len() {
            let last = self.parts.len().saturating_sub(1);
            return Err(if self.parts.is_empty() {
                MeshError::BadParts {
                    part: 0,
                    name: String::new(),
                    range: 0..0,
                    triangles: self.triangles.len(),
                }
            } else {
                self.bad_part(last)
            });
        }
        for target in &self.morph_targets {
            check_len(
                &format!("morph target {}", target.name),
                target.deltas.len(),
                self.positions.len(),
            )?;
            if let Some(i) = target
                .deltas
                .iter()
                .position(|d| !d.iter().all(|c| c.is_finite()))
            {
                return Err(MeshError::NonFinite {
                    what: "morph delta",
                    index: i,
                });
            }
        }
        Ok(MeshStats {
            positions: self.positions.len(),
            vertices: nv,
            triangles: self.triangles.len(),
            degenerate_triangles: degenerate,
        })
    }

    fn bad_part(&self, i: usize) -> MeshError {
        MeshError::BadParts {
            part: i,
            name: self.parts[i].name.clone(),
            range: self.parts[i].triangles.clone(),
            triangles: self.triangles.len(),
        }
    }

    /// The triangles as indices into `positions` (what the rasteriser draws), one per
    /// render triangle, in order.
    pub fn position_triangles(&self) -> Vec<[u32; 3]> {
        self.triangles
            .iter()
            .map(|tri| tri.map(|v| self.vertex_position[v as usize]))
            .collect()
    }

    /// Un-normalised face normal of triangle `t`: its length is twice the area, which
    /// gives the area weighting of [`Mesh::recompute_normals`] for free. Zero for a
    /// triangle with a repeated position.
    pub fn face_normal(&self, t: usize) -> Vector3<f64> {
        let [a, b, c] = self.triangles[t].map(|v| self.vertex_position[v as usize]);
        if a == b || b == c || a == c {
            return Vector3::zeros();
        }
        let [a, b, c] = [a, b, c].map(|p| self.positions[p as usize]);
        (b - a).cross(&(c - a))
    }

    /// Recomputes per render vertex normals from the current positions: the area-weighted
    /// sum of the normals of the triangles around the vertex's *position* that share a
    /// smoothing group with it (the triangles that use the render vertex itself always
    /// count). Degenerate triangles contribute nothing; a vertex with no usable
    /// triangle gets +Y so the result is always a unit vector. The mesh must be valid
    /// ([`Mesh::validate`]).
    ///
    /// Cost: at each position the incident triangles are summed per distinct group value,
    /// and each render vertex is resolved against those sums. A position may spend
    /// 64 × its distinct groups + 4096 steps that way; past the allowance (only hostile
    /// input gets there) per-bit sums take over, exact for single-bit masks — what real
    /// files use — and the lowest bit alone for multi-bit ones. Total time is thus
    /// O(n log n) for any input, and linear for real meshes. Returns the number of
    /// vertices smoothed with their lowest bit alone (0 for every real mesh seen so far).
    pub fn recompute_normals(&mut self) -> usize {
        let np = self.positions.len();
        let nv = self.vertex_count();
        let face: Vec<Vector3<f64>> = (0..self.triangles.len())
            .map(|t| self.face_normal(t))
            .collect();

        // Smoothing mask of each render vertex: the union of its triangles' groups; and
        // the faceted (group 0) triangles' own contribution to their corners.
        let mut vertex_mask = vec![0u32; nv];
        let mut own = vec![Vector3::<f64>::zeros(); nv];
        for (t, tri) in self.triangles.iter().enumerate() {
            let group = self.smoothing_groups[t];
            for &v in tri {
                vertex_mask[v as usize] |= group;
                if group == 0 {
                    own[v as usize] += face[t];
                }
            }
        }

        // Per position, its smoothed triangles (each once, however many corners it has
        // there) grouped by smoothing value and summed: bucket by position, then sort
        // each (short) bucket by group.
        let distinct = |tri: &[u32; 3]| {
            let [a, b, c] = tri.map(|v| self.vertex_position[v as usize]);
            [
                Some(a),
                (b != a).then_some(b),
                (c != a && c != b).then_some(c),
            ]
        };
        let mut start = vec![0usize; np + 1];
        for (t, tri) in self.triangles.iter().enumerate() {
            if self.smoothing_groups[t] != 0 {
                for p in distinct(tri).into_iter().flatten() {
                    start[p as usize + 1] += 1;
                }
            }
        }
        for p in 0..np {
            start[p + 1] += start[p];
        }
        let mut fill = start.clone();
        let mut incident = vec![(0u32, 0u32); start[np]];
        for (t, tri) in self.triangles.iter().enumerate() {
            let group = self.smoothing_groups[t];
            if group != 0 {
                for p in distinct(tri).into_iter().flatten() {
                    incident[fill[p as usize]] = (group, t as u32);
                    fill[p as usize] += 1;
                }
            }
        }
        let mut sums: Vec<(u32, Vector3<f64>)> = Vec::with_capacity(incident.len());
        let mut groups_at = vec![0usize; np + 1];
        for p in 0..np {
            let bucket = &mut incident[start[p]..start[p + 1]];
            bucket.sort_unstable_by_key(|&(g, _)| g);
            let first = sums.len();
            for &(group, t) in bucket.iter() {
                let n = face[t as usize];
                let len = sums.len();
                match sums.last_mut() {
                    Some(last) if len > first && last.0 == group => last.1 += n,
                    _ => sums.push((group, n)),
                }
            }
            groups_at[p + 1] = sums.len();
        }

        // Resolve each render vertex against its position's group sums, within the
        // position's work allowance; past it, per-bit sums serve (exact for single-bit
        // masks, lowest bit only for multi-bit ones).
        let mut spent = vec![0usize; np];
        let mut bit_sums: std::collections::HashMap<usize, [Vector3<f64>; 32]> = Default::default();
        let mut approximated = 0;
        let normals = (0..nv)
            .map(|v| {
                let p = self.vertex_position[v] as usize;
                let groups = &sums[groups_at[p]..groups_at[p + 1]];
                let mask = vertex_mask[v];
                let allowance = 64 * groups.len() + 4096;
                let smoothed = if spent[p] + groups.len() <= allowance {
                    spent[p] += groups.len();
                    groups
                        .iter()
                        .filter(|(g, _)| g & mask != 0)
                        .map(|(_, s)| s)
                        .sum::<Vector3<f64>>()
                } else if mask == 0 {
                    Vector3::zeros()
                } else {
                    let bins = bit_sums.entry(p).or_insert_with(|| {
                        let mut bins = [Vector3::zeros(); 32];
                        for (g, s) in groups {
                            for (b, bin) in bins.iter_mut().enumerate() {
                                if g & (1 << b) != 0 {
                                    *bin += s;
                                }
                            }
                        }
                        bins
                    });
                    if mask.count_ones() > 1 {
                        approximated += 1;
                    }
                    bins[mask.trailing_zeros() as usize]
                };
                let n = smoothed + own[v];
                let len = n.norm();
                if len > 0.0 && len.is_finite() {
                    (n / len).cast::<f32>()
                } else {
                    Vector3::y()
                }
            })
            .collect();
        self.normals = Some(normals);
        approximated
    }

    /// Axis-aligned bounds of the positions, or `None` for an empty mesh.
    pub fn bounds(&self) -> Option<(Point3<f64>, Point3<f64>)> {
        let first = *self.positions.first()?;
        Some(
            self.positions
                .iter()
                .fold((first, first), |(lo, hi), p| (lo.inf(p), hi.sup(p))),
        )
    }

    /// For each position, the position at its mirror image across the x = 0 plane
    /// (x → −x), matched after rounding coordinates to `resolution` (model units); of
    /// coincident positions the first counts. `None` where there is no mirror vertex.
    pub fn mirror_positions(&self, resolution: f64) -> Vec<Option<usize>> {
        let key = |x: f64, y: f64, z: f64| [x, y, z].map(|c| (c / resolution).round() as i64);
        let mut index = std::collections::HashMap::<[i64; 3], usize>::new();
        for (i, p) in self.positions.iter().enumerate() {
            index.entry(key(p.x, p.y, p.z)).or_insert(i);
        }
        self.positions
            .iter()
            .map(|p| index.get(&key(-p.x, p.y, p.z)).copied())
            .collect()
    }

    /// The part whose range holds triangle `t`.
    pub fn part_of_triangle(&self, t: usize) -> Option<usize> {
        self.parts.iter().position(|p| p.triangles.contains(&t))
    }
}

/// What a source file said about one of its mesh objects, as counted in the file itself
/// (before vertex splitting): the basis of `facefit inspect`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SourceObject {
    pub name: String,
    /// Geometric vertices declared/listed (ASE `*MESH_VERTEX`, OBJ `v`, glTF POSITION count).
    pub vertices: usize,
    /// Faces as written (ASE `*MESH_FACE`) or triangles after triangulation (OBJ, glTF).
    pub triangles: usize,
    /// Texture vertices (ASE `*MESH_TVERT`, OBJ `vt`, glTF TEXCOORD_0 count).
    pub uvs: usize,
    /// Whether the file carries normals for this object.
    pub normals: bool,
    /// Name of the object's material, if any.
    pub material: Option<String>,
}

/// The result of importing a mesh file: one merged mesh (one part per object/material),
/// what the file said about each object, and recoverable problems found on the way.
#[derive(Debug, Clone, PartialEq)]
pub struct Imported {
    pub mesh: Mesh,
    pub objects: Vec<SourceObject>,
    pub warnings: Vec<String>,
}

fn check_len(what: &str, found: usize, expected: usize) -> Result<(), MeshError> {
    if found == expected {
        Ok(())
    } else {
        Err(MeshError::LengthMismatch {
            what: what.to_string(),
            found,
            expected,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A unit cube with 8 positions and 24 render vertices (one per face corner), all
    /// triangles faceted by giving each face its own smoothing group.
    fn cube(smooth: bool) -> Mesh {
        let positions: Vec<Point3<f64>> = (0..8)
            .map(|i| Point3::new((i & 1) as f64, ((i >> 1) & 1) as f64, ((i >> 2) & 1) as f64))
            .collect();
        // Faces as position quads, counter-clockwise from outside.
        let quads = [
            [0, 2, 3, 1], // z = 0
            [4, 5, 7, 6], // z = 1
            [0, 1, 5, 4], // y = 0
            [2, 6, 7, 3], // y = 1
            [0, 4, 6, 2], // x = 0
            [1, 3, 7, 5], // x = 1
        ];
        let mut mesh = Mesh {
            positions,
            ..Mesh::default()
        };
        for (f, q) in quads.iter().enumerate() {
            let base = mesh.vertex_position.len() as u32;
            mesh.vertex_position.extend(q.iter().map(|&p| p as u32));
            mesh.triangles.push([base, base + 1, base + 2]);
            mesh.triangles.push([base, base + 2, base + 3]);
            let g = if smooth { 1 } else { 1 << f };
            mesh.smoothing_groups.extend([g, g]);
        }
        mesh.parts.push(Part {
            name: "cube".into(),
            material: None,
            triangles: 0..12,
        });
        mesh
    }

    #[test]
    fn faceted_cube_normals_are_axis_aligned_and_outward() {
        let mut m = cube(false);
        m.validate().unwrap();
        m.recompute_normals();
        let normals = m.normals.as_ref().unwrap();
        let centre = Point3::new(0.5, 0.5, 0.5);
        for (v, n) in normals.iter().enumerate() {
            let n = n.cast::<f64>();
            assert!((n.norm() - 1.0).abs() < 1e-6);
            // Exactly one axis component, pointing away from the centre.
            assert_eq!(n.iter().filter(|c| c.abs() > 1e-6).count(), 1, "{n:?}");
            assert!(n.dot(&(m.vertex(v as u32) - centre)) > 0.0);
        }
    }

    #[test]
    fn smooth_cube_normals_point_along_the_diagonals() {
        let mut m = cube(true);
        m.recompute_normals();
        let centre = Point3::new(0.5, 0.5, 0.5);
        for (v, n) in m.normals.as_ref().unwrap().iter().enumerate() {
            // Area weighting counts a face once per triangle touching the corner, so the
            // normal leans toward faces split across that corner but stays in its octant
            // and is shared by all render vertices of the position.
            let diag = (m.vertex(v as u32) - centre).normalize();
            let n = n.cast::<f64>();
            assert!(n.dot(&diag) > 0.9, "{n:?} vs {diag:?}");
            for k in 0..3 {
                assert!(n[k] * diag[k] > 0.0);
            }
            for (w, other) in m.normals.as_ref().unwrap().iter().enumerate() {
                if m.vertex_position[w] == m.vertex_position[v] {
                    assert!((other.cast::<f64>() - n).norm() < 1e-6);
                }
            }
        }
    }

    #[test]
    fn validation_names_the_fault() {
        let mut m = cube(false);
        m.triangles[3][1] = 99;
        let err = m.validate().unwrap_err();
        assert!(err.to_string().contains("triangle 3"), "{err}");

        let mut m = cube(false);
        m.positions[2].y = f64::NAN;
        assert_eq!(
            m.validate().unwrap_err(),
            MeshError::NonFinite {
                what: "position",
                index: 2
            }
        );

        let mut m = cube(false);
        m.parts[0].triangles = 0..11;
        assert!(matches!(m.validate(), Err(MeshError::BadParts { .. })));
    }

    #[test]
    fn degenerate_triangles_are_counted() {
        let mut m = cube(false);
        m.vertex_position.push(0);
        m.vertex_position.push(0);
        let n = m.vertex_count() as u32;
        m.triangles.push([0, n - 2, n - 1]);
        m.smoothing_groups.push(1);
        m.parts[0].triangles = 0..13;
        assert_eq!(m.validate().unwrap().degenerate_triangles, 1);
        m.recompute_normals(); // must not produce NaN
        assert!(m.validate().is_ok());
    }

    /// A hub shared by many faceted triangles (the shape of a hostile ASE file that made
    /// the old per-vertex scan quadratic): each corner on the hub gets its own face's
    /// normal.
    #[test]
    fn faceted_fan_corners_keep_their_own_face_normals() {
        let n = 20_000;
        let mut m = Mesh::default();
        m.positions.push(Point3::origin());
        for i in 0..=n {
            let a = i as f64 * 0.001;
            m.positions
                .push(Point3::new(a.cos(), a.sin(), (i % 3) as f64 * 0.1));
        }
        for i in 0..n as u32 {
            let base = m.vertex_position.len() as u32;
            m.vertex_position.extend([0, i + 1, i + 2]);
            m.triangles.push([base, base + 1, base + 2]);
            m.smoothing_groups.push(0);
        }
        m.parts.push(Part {
            name: "fan".into(),
            material: None,
            triangles: 0..n,
        });
        m.recompute_normals();
        let normals = m.normals.as_ref().unwrap();
        for t in (0..n).step_by(997) {
            let expected = m.face_normal(t).normalize();
            let hub = m.triangles[t][0] as usize;
            assert!((normals[hub].cast::<f64>() - expected).norm() < 1e-5);
        }
    }

    /// A hub whose faces each carry a different multi-bit smoothing mask (hostile ASE
    /// input) is bounded by the work allowance: the call returns quickly and reports the
    /// vertices it smoothed with their lowest group alone.
    #[test]
    fn overlapping_distinct_masks_are_bounded_and_reported() {
        let n = 20_000u32;
        let mut m = Mesh::default();
        m.positions.push(Point3::origin());
        for i in 0..=n {
            let a = f64::from(i) * 0.001;
            m.positions.push(Point3::new(a.cos(), a.sin(), 0.1));
        }
        for i in 0..n {
            let base = m.vertex_position.len() as u32;
            m.vertex_position.extend([0, i + 1, i + 2]);
            m.triangles.push([base, base + 1, base + 2]);
            // Distinct masks with at least two bits each.
            m.smoothing_groups.push((i + 1) | 0x8000_0000);
        }
        m.parts.push(Part {
            name: "fan".into(),
            material: None,
            triangles: 0..n as usize,
        });
        let approximated = m.recompute_normals();
        assert!(
            approximated > 0 && approximated < n as usize,
            "{approximated}"
        );
        for normal in m.normals.as_ref().unwrap() {
            assert!((normal.norm() - 1.0).abs() < 1e-5);
        }
        // A real mesh is never approximated.
        let mut cube = cube(true);
        assert_eq!(cube.recompute_normals(), 0);
    }

    mod properties {
        use super::*;
        use nalgebra::{Rotation3, Vector3};
        use proptest::prelude::*;

        /// A random triangle soup over a few shared positions, with random groups.
        fn soup() -> impl Strategy<Value = Mesh> {
            (3usize..12)
                .prop_flat_map(|n| {
                    (
                        proptest::collection::vec((-1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0), n),
                        proptest::collection::vec(
                            (0..n as u32, 0..n as u32, 0..n as u32, 0u32..4),
                            1..20,
                        ),
                    )
                })
                .prop_map(|(points, tris)| {
                    let mut m = Mesh {
                        positions: points
                            .into_iter()
                            .map(|(x, y, z)| Point3::new(x, y, z))
                            .collect(),
                        ..Mesh::default()
                    };
                    m.vertex_position = (0..m.positions.len() as u32).collect();
                    for (a, b, c, g) in tris {
                        m.triangles.push([a, b, c]);
                        m.smoothing_groups.push(g);
                    }
                    m.parts.push(Part {
                        name: "soup".into(),
                        material: None,
                        triangles: 0..m.triangles.len(),
                    });
                    m
                })
        }

        proptest! {
            #[test]
            fn normals_are_finite_unit_vectors(mut m in soup()) {
                m.validate().unwrap();
                m.recompute_normals();
                for n in m.normals.as_ref().unwrap() {
                    prop_assert!(n.iter().all(|c| c.is_finite()));
                    prop_assert!((n.norm() - 1.0).abs() < 1e-5);
                }
            }

            #[test]
            fn cube_normals_rotate_with_the_mesh(smooth in any::<bool>(), axis in (-1.0f64..1.0, -1.0f64..1.0, 0.1f64..1.0), angle in -3.0f64..3.0) {
                let r = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(Vector3::new(axis.0, axis.1, axis.2)), angle);
                let mut m = cube(smooth);
                let mut rotated = m.clone();
                for p in &mut rotated.positions {
                    *p = r * *p;
                }
                m.recompute_normals();
                rotated.recompute_normals();
                for (a, b) in m.normals.unwrap().iter().zip(rotated.normals.unwrap().iter()) {
                    prop_assert!((r * a.cast::<f64>() - b.cast::<f64>()).norm() < 1e-5);
                }
            }

            #[test]
            fn validation_accepts_exactly_in_range_indices(m in soup(), extra in 0u32..5) {
                let mut bad = m.clone();
                let n = bad.vertex_count() as u32;
                bad.triangles[0][0] = n + extra;
                prop_assert!(m.validate().is_ok());
                let is_index_error = matches!(bad.validate(), Err(MeshError::IndexOutOfRange { .. }));
                prop_assert!(is_index_error);
            }
        }
    }
}
