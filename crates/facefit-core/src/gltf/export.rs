//! GLB export: one facefit [`Mesh`] as a self-contained glTF 2.0 binary — geometry,
//! materials with embedded base-colour images, functional regions, morph targets and
//! landmarks — that the Khronos validator accepts with no error and no warning.
//!
//! The whole contract (frame, units, layout) is on [`write_glb`].

use std::collections::BTreeMap;
use std::collections::btree_map::Entry;

use gltf_json as json;
use json::accessor::{ComponentType, GenericComponentType, IndexComponentType, Type, sparse};
use json::buffer::{Stride, Target, View};
use json::mesh::{Mode, MorphTarget as TargetAccessors, Primitive, Semantic};
use json::texture::{MagFilter, MinFilter, WrappingMode};
use json::validation::{Checked, USize64};
use json::{Accessor, Index, Value};
use rayon::prelude::*;
use serde_json::json;

use crate::mesh::{Material, Mesh, MeshError};
use crate::regions::Region;

/// Name of the custom vertex attribute that carries each render vertex's region id.
///
/// Representation (a public contract): accessor `componentType` `UNSIGNED_BYTE`
/// (5121), `type` `SCALAR`, not normalised, in a buffer view of its own with
/// `byteStride` 4 — one byte of region id followed by three zero bytes per vertex, which
/// meets glTF's rule that every vertex attribute element starts on a 4-byte boundary.
/// three.js's `GLTFLoader` reads it as the interleaved geometry attribute `_region`
/// (`Uint8Array`, item size 1); the ids are exact small integers in any reader.
///
/// The values are [`Region`] ids ([`Region::id`]): 0 rest, 1 forehead, 2 left eye, 3 right
/// eye, 4 left cheek, 5 right cheek, 6 nose, 7 upper jaw, 8 lower jaw.
pub const REGION_ATTRIBUTE: &str = "_REGION";

/// Roughness of every exported material: skin is a fairly rough dielectric.
const ROUGHNESS: f32 = 0.6;

/// The image bytes of a base-colour texture.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TextureImage<'a> {
    /// `"image/png"` or `"image/jpeg"`; the bytes must start with that format's signature.
    pub mime_type: &'a str,
    /// The encoded image, embedded as is.
    pub bytes: &'a [u8],
}

/// Named landmark points of one landmark scheme, written to
/// `asset.extras.facefit.landmarks.<scheme>.<name>`.
///
/// Names are borrowed from the caller (the template or the fit owns them). Each point is
/// `[x, y, z]` in metres, in the mesh's coordinates. Schemes and names must be unique;
/// they are written in sorted order whatever their order here.
#[derive(Debug, Clone, PartialEq)]
pub struct LandmarkSet<'a> {
    pub scheme: &'a str,
    pub points: Vec<(&'a str, [f64; 3])>,
}

/// What goes into a GLB besides the mesh itself.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GlbOptions<'a> {
    /// `asset.generator`, e.g. `"facefit 0.1.0"`.
    pub generator: &'a str,
    /// Name of the one scene.
    pub scene_name: &'a str,
    /// Name of the one node.
    pub node_name: &'a str,
    /// Name of the one glTF mesh.
    pub mesh_name: &'a str,
    /// [`Region`] id per *position* of the mesh (`Mesh::positions`), written per render
    /// vertex as [`REGION_ATTRIBUTE`].
    pub regions: Option<&'a [u8]>,
    /// Base-colour image per material index; at most one per material. Needs UVs.
    pub textures: &'a [(usize, TextureImage<'a>)],
    /// Landmark sets to record in `asset.extras`; at most one per scheme.
    pub landmarks: &'a [LandmarkSet<'a>],
    /// A clip of the mesh's morph target weights, if any.
    pub animation: Option<&'a MorphAnimation>,
}

/// An animation clip of the morph target weights: at `times[k]` (seconds, strictly
/// increasing) the weights are `weights[k·T .. (k+1)·T]` for the mesh's `T` targets,
/// linearly interpolated in between.
#[derive(Debug, Clone, PartialEq)]
pub struct MorphAnimation {
    pub name: String,
    pub times: Vec<f32>,
    pub weights: Vec<f32>,
}

impl Default for GlbOptions<'_> {
    fn default() -> Self {
        Self {
            generator: concat!("facefit ", env!("CARGO_PKG_VERSION")),
            scene_name: "facefit",
            node_name: "head",
            mesh_name: "head",
            regions: None,
            textures: &[],
            landmarks: &[],
            animation: None,
        }
    }
}

/// Why a mesh and its options cannot be written as GLB. Each variant names the input at
/// fault (`options.textures[i]`, a position, a material, …).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExportError {
    #[error("invalid mesh: {0}")]
    InvalidMesh(#[from] MeshError),
    #[error("the mesh has no triangles; a glTF mesh needs at least one non-empty primitive")]
    NoTriangles,
    #[error("animation {name:?}: {reason}")]
    InvalidAnimation { name: String, reason: String },
    #[error("position {index} does not fit in a 32-bit float")]
    PositionOutOfRange { index: usize },
    #[error("normal of render vertex {vertex} has zero length")]
    ZeroNormal { vertex: usize },
    #[error("material {material} ({name}): base colour {color:?} is not within 0..=1")]
    BaseColorOutOfRange {
        material: usize,
        name: String,
        color: [f32; 4],
    },
    #[error("options.regions has {found} entries, expected one per position ({expected})")]
    RegionsLength { found: usize, expected: usize },
    #[error(
        "options.regions[{position}] is {value}, not a region id (0..={max})",
        max = Region::ALL.len() - 1
    )]
    UnknownRegion { position: usize, value: u8 },
    #[error(
        "options.textures[{index}] is for material {material}, but the mesh has {count} materials"
    )]
    TextureMaterialOutOfRange {
        index: usize,
        material: usize,
        count: usize,
    },
    #[error("options.textures[{index}] is a second texture for material {material}")]
    DuplicateTexture { index: usize, material: usize },
    #[error("options.textures[{index}] has mime type {mime:?}; expected image/png or image/jpeg")]
    UnsupportedMime { index: usize, mime: String },
    #[error("options.textures[{index}] does not start with the {mime} signature")]
    MimeMismatch { index: usize, mime: &'static str },
    #[error("options.textures is not empty but the mesh has no UVs")]
    TextureWithoutUvs,
    #[error("morph target name {name:?} is used more than once")]
    DuplicateTargetName { name: String },
    #[error("landmark scheme {scheme:?} is given more than once")]
    DuplicateLandmarkScheme { scheme: String },
    #[error("landmark {scheme}.{name} is given more than once")]
    DuplicateLandmark { scheme: String, name: String },
    #[error("landmark {scheme}.{name} is not finite")]
    NonFiniteLandmark { scheme: String, name: String },
    #[error("the GLB would be {bytes} bytes, over the format's 4 GiB limit")]
    TooLarge { bytes: u64 },
}

/// Writes `mesh` with `options` as a GLB (glTF 2.0 binary) and returns its bytes.
///
/// The mesh is validated first ([`Mesh::validate`]), then the options; nothing is
/// written on error. Parts without triangles are left out (glTF forbids empty accessors).
/// O(vertices × (1 + morph targets) + triangles + image bytes) time and memory.
///
/// # Frame and units
/// The caller guarantees that the mesh is in glTF's frame: metres, right-handed, +Y up,
/// +Z forward (the face looks down +Z). Nothing is converted here; landmarks are written
/// in the same coordinates.
///
/// # Layout contract
/// - One scene (`scene = 0`) with one node holding one glTF mesh.
/// - The glTF mesh has one primitive (mode `TRIANGLES`) per non-empty [`Part`](crate::Part),
///   in part order. All primitives share the same vertex attribute accessors, so the
///   GLB's vertex order is exactly the mesh's render-vertex order: render vertex `v` is
///   vertex `v` of every attribute, at position `mesh.positions[mesh.vertex_position[v]]`.
///   Every GLB written from one template therefore keeps the template's vertex order.
/// - Attributes: `POSITION` (float VEC3, exact `min`/`max`), `NORMAL` (float VEC3, the
///   mesh's normals renormalised, or [`Mesh::recompute_normals`] when it has none), `TEXCOORD_0`
///   (float VEC2, when the mesh has UVs) and [`REGION_ATTRIBUTE`] (when regions are given).
/// - Indices: `UNSIGNED_SHORT` when the mesh has fewer than 65 536 render vertices (so no
///   index can be the forbidden restart value 65 535), `UNSIGNED_INT` otherwise.
/// - glTF material `i` is mesh material `i` (PBR metallic-roughness: `baseColorFactor`
///   from [`Material::base_color`], metallic 0, roughness 0.6, opaque); one extra
///   `"default"` material is appended when a part has none. A material with an entry in
///   `options.textures` gets it as `baseColorTexture` (the image embedded in a buffer
///   view, one shared sampler: linear / linear-mipmap-linear, REPEAT). The UV transform
///   of a material is not written.
/// - Morph targets: every primitive lists the same targets (shared accessors), `POSITION`
///   deltas only, names in `mesh.extras.targetNames`, `mesh.weights` all zero. A target
///   that moves fewer than half of the render vertices is a sparse accessor (no base
///   view: zeros), otherwise dense; `min`/`max` are over the effective values.
/// - Landmarks: `asset.extras.facefit.landmarks.<scheme>.<name> = [x, y, z]`.
/// - Binary: one buffer (the BIN chunk); every buffer view starts on a 4-byte boundary;
///   vertex attribute views carry `byteStride` and target `ARRAY_BUFFER`, index views
///   target `ELEMENT_ARRAY_BUFFER`, image and sparse views have no target.
/// - The output is deterministic: the same input gives the same bytes.
pub fn write_glb(mesh: &Mesh, options: &GlbOptions) -> Result<Vec<u8>, ExportError> {
    let geometry = Geometry::new(mesh, options)?;
    let textures = check_textures(mesh, options.textures)?;
    geometry.finish(mesh, options, &textures)
}

/// [`write_glb`] with the base-colour image of the materials `materials` (the same image
/// for each) made by `encode` (its MIME type and bytes) while the vertex data and the
/// morph targets are laid out, side by side (rayon::join). `options.textures` is
/// ignored. Returns the GLB, the same bytes [`write_glb`] writes with that image, and the
/// image.
pub fn write_glb_encoding(
    mesh: &Mesh,
    options: &GlbOptions,
    materials: &[usize],
    encode: impl FnOnce() -> (&'static str, Vec<u8>) + Send,
) -> Result<(Vec<u8>, Vec<u8>), ExportError> {
    let ((mime_type, image), geometry) = rayon::join(encode, || Geometry::new(mesh, options));
    let geometry = geometry?;
    let bytes = &image;
    let textures: Vec<(usize, TextureImage)> = materials
        .iter()
        .map(|&m| (m, TextureImage { mime_type, bytes }))
        .collect();
    let checked = check_textures(mesh, &textures)?;
    let glb = geometry.finish(mesh, options, &checked)?;
    Ok((glb, image))
}

/// What a GLB holds before its materials: the checked mesh and options, and the
/// builder with the vertex attributes and the morph targets laid out (these come first
/// in the BIN chunk and need no texture).
struct Geometry<'m> {
    glb: Builder,
    width: IndexWidth,
    attributes: BTreeMap<Checked<Semantic>, Index<Accessor>>,
    targets: Vec<TargetAccessors>,
    target_names: Vec<&'m str>,
    landmarks: Option<Value>,
}

impl<'m> Geometry<'m> {
    fn new(mesh: &'m Mesh, options: &GlbOptions) -> Result<Geometry<'m>, ExportError> {
        mesh.validate()?;
        if mesh.triangles.is_empty() {
            return Err(ExportError::NoTriangles);
        }
        let regions = options
            .regions
            .map(|r| check_regions(mesh, r))
            .transpose()?;
        let target_names = check_target_names(mesh)?;
        let landmarks = landmarks_json(options.landmarks)?;
        if let Some(clip) = options.animation {
            check_animation(clip, mesh.morph_targets.len())?;
        }

        let mut glb = Builder::default();
        let width = IndexWidth::for_vertex_count(mesh.vertex_count());
        let attributes = glb.vertex_attributes(mesh, regions)?;
        // The targets' data is laid out in parallel and appended in order.
        let packed: Vec<PackedTarget> = mesh
            .morph_targets
            .par_iter()
            .map(|t| PackedTarget::new(mesh, &t.deltas, width))
            .collect();
        let targets: Vec<TargetAccessors> = packed
            .into_iter()
            .map(|t| TargetAccessors {
                positions: Some(glb.morph_target(t, width)),
                normals: None,
                tangents: None,
            })
            .collect();
        Ok(Geometry {
            glb,
            width,
            attributes,
            targets,
            target_names,
            landmarks,
        })
    }

    /// The materials (with `textures`, checked), primitives, scene and animation, and
    /// the GLB.
    fn finish(
        self,
        mesh: &Mesh,
        options: &GlbOptions,
        textures: &BTreeMap<usize, (&'static str, &[u8])>,
    ) -> Result<Vec<u8>, ExportError> {
        let Geometry {
            mut glb,
            width,
            attributes,
            targets,
            target_names,
            landmarks,
        } = self;
        let default_material = glb.materials(mesh, textures)?;

        let mut primitives = Vec::with_capacity(mesh.parts.len());
        for part in mesh.parts.iter().filter(|p| !p.triangles.is_empty()) {
            let indices = mesh.triangles[part.triangles.clone()].iter().flatten();
            let indices = glb.indices(indices.copied(), width);
            let material = part
                .material
                .map_or(default_material, |m| Index::new(m as u32));
            primitives.push(Primitive {
                attributes: attributes.clone(),
                extensions: None,
                // glTF primitives have no name; the part's name travels in extras.
                extras: Some(raw(&json!({ "name": part.name }))),
                indices: Some(indices),
                material: Some(material),
                mode: Checked::Valid(Mode::Triangles),
                targets: (!targets.is_empty()).then(|| targets.clone()),
            });
        }
        let has_targets = !targets.is_empty();
        let mesh_index = glb.root.push(json::Mesh {
            extensions: None,
            extras: has_targets.then(|| raw(&json!({ "targetNames": target_names }))),
            name: Some(options.mesh_name.to_string()),
            primitives,
            weights: has_targets.then(|| vec![0.0; targets.len()]),
        });
        let node = glb.root.push(json::Node {
            mesh: Some(mesh_index),
            name: Some(options.node_name.to_string()),
            ..Default::default()
        });
        if let Some(clip) = options.animation {
            glb.animation(clip, node);
        }
        let scene = glb.root.push(json::Scene {
            extensions: None,
            extras: None,
            name: Some(options.scene_name.to_string()),
            nodes: vec![node],
        });
        glb.root.scene = Some(scene);
        glb.root.asset = json::Asset {
            generator: Some(options.generator.to_string()),
            extras: landmarks.map(|l| raw(&json!({ "facefit": { "landmarks": l } }))),
            ..Default::default()
        };
        glb.finish()
    }
}

/// Checks the per-position region ids and expands them to one per render vertex.
fn check_regions(mesh: &Mesh, regions: &[u8]) -> Result<Vec<u8>, ExportError> {
    if regions.len() != mesh.positions.len() {
        return Err(ExportError::RegionsLength {
            found: regions.len(),
            expected: mesh.positions.len(),
        });
    }
    if let Some(position) = regions.iter().position(|&r| Region::from_id(r).is_none()) {
        return Err(ExportError::UnknownRegion {
            position,
            value: regions[position],
        });
    }
    Ok(mesh
        .vertex_position
        .iter()
        .map(|&p| regions[p as usize])
        .collect())
}

/// Checks the textures and returns the image of each material that has one, by material
/// index.
fn check_textures<'a>(
    mesh: &Mesh,
    textures: &'a [(usize, TextureImage<'a>)],
) -> Result<BTreeMap<usize, (&'static str, &'a [u8])>, ExportError> {
    if !textures.is_empty() && mesh.uvs.is_none() {
        return Err(ExportError::TextureWithoutUvs);
    }
    let mut by_material = BTreeMap::new();
    for (index, &(material, image)) in textures.iter().enumerate() {
        if material >= mesh.materials.len() {
            return Err(ExportError::TextureMaterialOutOfRange {
                index,
                material,
                count: mesh.materials.len(),
            });
        }
        let (mime, signature): (&'static str, &[u8]) = match image.mime_type {
            "image/png" => ("image/png", b"\x89PNG\r\n\x1a\n"),
            "image/jpeg" => ("image/jpeg", b"\xff\xd8\xff"),
            other => {
                return Err(ExportError::UnsupportedMime {
                    index,
                    mime: other.to_string(),
                });
            }
        };
        if !image.bytes.starts_with(signature) {
            return Err(ExportError::MimeMismatch { index, mime });
        }
        match by_material.entry(material) {
            Entry::Occupied(_) => return Err(ExportError::DuplicateTexture { index, material }),
            Entry::Vacant(slot) => {
                slot.insert((mime, image.bytes));
            }
        }
    }
    Ok(by_material)
}

/// Checks a weights clip against the mesh's `targets` morph targets.
fn check_animation(clip: &MorphAnimation, targets: usize) -> Result<(), ExportError> {
    let fail = |reason: String| {
        Err(ExportError::InvalidAnimation {
            name: clip.name.clone(),
            reason,
        })
    };
    if targets == 0 {
        return fail("the mesh has no morph targets to animate".into());
    }
    if clip.times.is_empty() {
        return fail("no keyframes".into());
    }
    if clip.weights.len() != clip.times.len() * targets {
        return fail(format!(
            "{} weights for {} keyframes × {targets} targets",
            clip.weights.len(),
            clip.times.len()
        ));
    }
    if let Some(k) = clip
        .times
        .iter()
        .position(|t| !(t.is_finite() && *t >= 0.0))
    {
        return fail(format!(
            "times[{k}] = {} is not a non-negative time",
            clip.times[k]
        ));
    }
    if let Some(k) = clip.times.windows(2).position(|w| w[1] <= w[0]) {
        return fail(format!("times[{}] does not increase", k + 1));
    }
    if let Some(k) = clip.weights.iter().position(|w| !w.is_finite()) {
        return fail(format!("weights[{k}] is not finite"));
    }
    Ok(())
}

/// The morph target names, which three.js uses as dictionary keys and so must be unique.
fn check_target_names(mesh: &Mesh) -> Result<Vec<&str>, ExportError> {
    let mut seen = std::collections::BTreeSet::new();
    mesh.morph_targets
        .iter()
        .map(|t| {
            if seen.insert(t.name.as_str()) {
                Ok(t.name.as_str())
            } else {
                Err(ExportError::DuplicateTargetName {
                    name: t.name.clone(),
                })
            }
        })
        .collect()
}

/// The `landmarks` object of `asset.extras.facefit`, or `None` when there are no sets.
///
/// Keys are inserted in sorted order so the JSON is the same whether or not serde_json's
/// `preserve_order` feature is on somewhere in the build.
fn landmarks_json(sets: &[LandmarkSet]) -> Result<Option<Value>, ExportError> {
    if sets.is_empty() {
        return Ok(None);
    }
    let mut schemes: BTreeMap<&str, BTreeMap<&str, [f64; 3]>> = BTreeMap::new();
    for set in sets {
        let Entry::Vacant(slot) = schemes.entry(set.scheme) else {
            return Err(ExportError::DuplicateLandmarkScheme {
                scheme: set.scheme.to_string(),
            });
        };
        let points = slot.insert(BTreeMap::new());
        for &(name, point) in &set.points {
            if !point.iter().all(|c| c.is_finite()) {
                return Err(ExportError::NonFiniteLandmark {
                    scheme: set.scheme.to_string(),
                    name: name.to_string(),
                });
            }
            if points.insert(name, point).is_some() {
                return Err(ExportError::DuplicateLandmark {
                    scheme: set.scheme.to_string(),
                    name: name.to_string(),
                });
            }
        }
    }
    let object = schemes
        .into_iter()
        .map(|(scheme, points)| {
            let points = points
                .into_iter()
                .map(|(name, p)| (name.to_string(), json!(p)))
                .collect();
            (scheme.to_string(), Value::Object(points))
        })
        .collect();
    Ok(Some(Value::Object(object)))
}

/// glTF `extras` from a JSON value.
fn raw(value: &Value) -> Box<json::extras::RawValue> {
    serde_json::value::to_raw_value(value).expect("a serde_json::Value always serialises")
}

/// The integer type of index data: the triangle indices and the sparse morph indices,
/// both of which count render vertices.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum IndexWidth {
    U16,
    U32,
}

impl IndexWidth {
    /// `U16` when every index fits below 65 535, the primitive-restart value that glTF
    /// forbids in triangle indices.
    fn for_vertex_count(count: usize) -> Self {
        if count <= usize::from(u16::MAX) {
            IndexWidth::U16
        } else {
            IndexWidth::U32
        }
    }

    fn component_type(self) -> ComponentType {
        match self {
            IndexWidth::U16 => ComponentType::U16,
            IndexWidth::U32 => ComponentType::U32,
        }
    }

    /// Little-endian bytes of `indices`, each below the vertex count this width was
    /// chosen for.
    fn encode(self, indices: impl Iterator<Item = u32>) -> Vec<u8> {
        let mut out = Vec::with_capacity(indices.size_hint().0 * self.component_type().size());
        match self {
            IndexWidth::U16 => {
                indices.for_each(|i| out.extend_from_slice(&(i as u16).to_le_bytes()))
            }
            IndexWidth::U32 => indices.for_each(|i| out.extend_from_slice(&i.to_le_bytes())),
        }
        out
    }
}

/// Little-endian bytes of float vectors.
fn f32_bytes<const N: usize>(values: &[[f32; N]]) -> Vec<u8> {
    let mut out = Vec::with_capacity(values.len() * N * 4);
    for c in values.iter().flatten() {
        out.extend_from_slice(&c.to_le_bytes());
    }
    out
}

/// Component-wise `min` and `max` of `values` (not empty, finite) as accessor JSON; each
/// f32 is written as the f64 of the same value, so it matches the data exactly.
fn bounds(values: &[[f32; 3]]) -> (Value, Value) {
    let mut lo = values[0];
    let mut hi = values[0];
    for v in values {
        for k in 0..3 {
            // Plain comparisons (the values are finite), which vectorise where
            // `f32::min`'s NaN rule does not.
            lo[k] = if v[k] < lo[k] { v[k] } else { lo[k] };
            hi[k] = if v[k] > hi[k] { v[k] } else { hi[k] };
        }
    }
    (json!(lo.map(f64::from)), json!(hi.map(f64::from)))
}

/// A morph target's POSITION data, per render vertex, as the BIN chunk stores it.
///
/// Sparse when fewer than half of the render vertices move (the base has no buffer view,
/// so it reads as zeros), dense otherwise. `min_max` is over the effective dense values,
/// as glTF requires.
struct PackedTarget {
    /// Render vertices.
    count: usize,
    min_max: (Value, Value),
    data: TargetData,
}

enum TargetData {
    /// Every render vertex's delta (little-endian f32 triples).
    Dense(Vec<u8>),
    /// The moved render vertices' indices (at the mesh's index width) and their deltas.
    Sparse { moved: Vec<u8>, values: Vec<u8> },
}

impl PackedTarget {
    /// `deltas` (one per position, finite: [`Mesh::validate`]) expanded per render vertex.
    fn new(mesh: &Mesh, deltas: &[nalgebra::Vector3<f32>], width: IndexWidth) -> PackedTarget {
        let dense: Vec<[f32; 3]> = mesh
            .vertex_position
            .iter()
            .map(|&p| deltas[p as usize].into())
            .collect();
        let min_max = bounds(&dense);
        let mut moved: Vec<u32> = (0..dense.len() as u32)
            .filter(|&v| dense[v as usize] != [0.0; 3])
            .collect();
        let data = if moved.len() * 2 >= dense.len() {
            TargetData::Dense(f32_bytes(&dense))
        } else {
            if moved.is_empty() {
                // A sparse accessor needs at least one entry: store vertex 0's zero delta.
                moved.push(0);
            }
            let values: Vec<[f32; 3]> = moved.iter().map(|&v| dense[v as usize]).collect();
            TargetData::Sparse {
                moved: width.encode(moved.iter().copied()),
                values: f32_bytes(&values),
            }
        };
        PackedTarget {
            count: dense.len(),
            min_max,
            data,
        }
    }
}

/// The glTF JSON being built and the BIN chunk its buffer views point into.
#[derive(Default)]
struct Builder {
    root: json::Root,
    bin: Vec<u8>,
}

impl Builder {
    /// Appends `bytes` as a buffer view starting on a 4-byte boundary.
    fn view(&mut self, bytes: &[u8], stride: Option<usize>, target: Option<Target>) -> Index<View> {
        let offset = self.bin.len();
        self.bin.extend_from_slice(bytes);
        self.bin.resize(self.bin.len().next_multiple_of(4), 0);
        self.root.push(View {
            buffer: Index::new(0),
            byte_length: USize64::from(bytes.len()),
            byte_offset: Some(USize64::from(offset)),
            byte_stride: stride.map(Stride),
            name: None,
            target: target.map(Checked::Valid),
            extensions: None,
            extras: None,
        })
    }

    /// Appends a tightly packed float vertex attribute (its own view, `byteStride` set).
    fn float_attribute<const N: usize>(
        &mut self,
        values: &[[f32; N]],
        type_: Type,
        min_max: Option<(Value, Value)>,
    ) -> Index<Accessor> {
        let view = self.view(&f32_bytes(values), Some(4 * N), Some(Target::ArrayBuffer));
        let count = values.len();
        self.accessor(Some(view), count, ComponentType::F32, type_, min_max, None)
    }

    /// Appends an accessor; `min_max` is its `(min, max)` pair, if it has one.
    fn accessor(
        &mut self,
        view: Option<Index<View>>,
        count: usize,
        component: ComponentType,
        type_: Type,
        min_max: Option<(Value, Value)>,
        sparse: Option<sparse::Sparse>,
    ) -> Index<Accessor> {
        let (min, max) = min_max.unzip();
        self.root.push(Accessor {
            buffer_view: view,
            byte_offset: None,
            count: USize64::from(count),
            component_type: Checked::Valid(GenericComponentType(component)),
            extensions: None,
            extras: None,
            type_: Checked::Valid(type_),
            min,
            max,
            name: None,
            normalized: false,
            sparse,
        })
    }

    /// The shared vertex attributes of every primitive, in render-vertex order.
    fn vertex_attributes(
        &mut self,
        mesh: &Mesh,
        regions: Option<Vec<u8>>,
    ) -> Result<BTreeMap<Checked<Semantic>, Index<Accessor>>, ExportError> {
        let mut attributes = BTreeMap::new();

        let mut positions = Vec::with_capacity(mesh.vertex_count());
        for &p in &mesh.vertex_position {
            let q = mesh.positions[p as usize].coords.cast::<f32>();
            if !q.iter().all(|c| c.is_finite()) {
                return Err(ExportError::PositionOutOfRange { index: p as usize });
            }
            positions.push([q.x, q.y, q.z]);
        }
        let accessor = self.float_attribute(&positions, Type::Vec3, Some(bounds(&positions)));
        attributes.insert(Checked::Valid(Semantic::Positions), accessor);

        let normals = unit_normals(mesh)?;
        let accessor = self.float_attribute(&normals, Type::Vec3, None);
        attributes.insert(Checked::Valid(Semantic::Normals), accessor);

        if let Some(uvs) = &mesh.uvs {
            let accessor = self.float_attribute(uvs, Type::Vec2, None);
            attributes.insert(Checked::Valid(Semantic::TexCoords(0)), accessor);
        }

        if let Some(regions) = regions {
            // See REGION_ATTRIBUTE: one byte per vertex, padded to a 4-byte stride.
            let bytes: Vec<u8> = regions.iter().flat_map(|&r| [r, 0, 0, 0]).collect();
            let view = self.view(&bytes, Some(4), Some(Target::ArrayBuffer));
            let accessor = self.accessor(
                Some(view),
                regions.len(),
                ComponentType::U8,
                Type::Scalar,
                None,
                None,
            );
            let name = REGION_ATTRIBUTE.trim_start_matches('_').to_string();
            attributes.insert(Checked::Valid(Semantic::Extras(name)), accessor);
        }
        Ok(attributes)
    }

    /// The POSITION morph accessor of a target laid out by [`PackedTarget::new`].
    fn morph_target(&mut self, target: PackedTarget, width: IndexWidth) -> Index<Accessor> {
        let PackedTarget {
            count,
            min_max,
            data,
        } = target;
        let min_max = Some(min_max);
        let (moved, values) = match data {
            TargetData::Dense(values) => {
                let view = self.view(&values, Some(12), Some(Target::ArrayBuffer));
                return self.accessor(
                    Some(view),
                    count,
                    ComponentType::F32,
                    Type::Vec3,
                    min_max,
                    None,
                );
            }
            TargetData::Sparse { moved, values } => (moved, values),
        };
        let entries = values.len() / 12;
        let indices = self.view(&moved, None, None);
        let values = self.view(&values, None, None);
        let sparse = sparse::Sparse {
            count: USize64::from(entries),
            indices: sparse::Indices {
                buffer_view: indices,
                byte_offset: USize64(0),
                component_type: Checked::Valid(IndexComponentType(width.component_type())),
                extensions: None,
                extras: None,
            },
            values: sparse::Values {
                buffer_view: values,
                byte_offset: USize64(0),
                extensions: None,
                extras: None,
            },
            extensions: None,
            extras: None,
        };
        self.accessor(
            None,
            count,
            ComponentType::F32,
            Type::Vec3,
            min_max,
            Some(sparse),
        )
    }

    /// The weights clip driving `node`'s morph targets (checked by `check_animation`).
    fn animation(&mut self, clip: &MorphAnimation, node: Index<json::Node>) {
        use json::animation::{Channel, Interpolation, Property, Sampler, Target};
        let times: Vec<[f32; 1]> = clip.times.iter().map(|&t| [t]).collect();
        let weights: Vec<[f32; 1]> = clip.weights.iter().map(|&w| [w]).collect();
        let (first, last) = (clip.times[0], clip.times[clip.times.len() - 1]);
        let view = self.view(&f32_bytes(&times), None, None);
        let input = self.accessor(
            Some(view),
            times.len(),
            ComponentType::F32,
            Type::Scalar,
            Some((json!([f64::from(first)]), json!([f64::from(last)]))),
            None,
        );
        let view = self.view(&f32_bytes(&weights), None, None);
        let output = self.accessor(
            Some(view),
            weights.len(),
            ComponentType::F32,
            Type::Scalar,
            None,
            None,
        );
        self.root.push(json::Animation {
            extensions: None,
            extras: None,
            channels: vec![Channel {
                sampler: Index::new(0),
                target: Target {
                    extensions: None,
                    extras: None,
                    node,
                    path: Checked::Valid(Property::MorphTargetWeights),
                },
                extensions: None,
                extras: None,
            }],
            name: Some(clip.name.clone()),
            samplers: vec![Sampler {
                extensions: None,
                extras: None,
                input,
                interpolation: Checked::Valid(Interpolation::Linear),
                output,
            }],
        });
    }

    /// A triangle index accessor in its own `ELEMENT_ARRAY_BUFFER` view.
    fn indices(
        &mut self,
        indices: impl Iterator<Item = u32>,
        width: IndexWidth,
    ) -> Index<Accessor> {
        let bytes = width.encode(indices);
        let count = bytes.len() / width.component_type().size();
        let view = self.view(&bytes, None, Some(Target::ElementArrayBuffer));
        self.accessor(
            Some(view),
            count,
            width.component_type(),
            Type::Scalar,
            None,
            None,
        )
    }

    /// The glTF materials, index for index with the mesh's, and their textures; returns
    /// the index of the default material for parts without one (appended only if needed).
    fn materials(
        &mut self,
        mesh: &Mesh,
        textures: &BTreeMap<usize, (&'static str, &[u8])>,
    ) -> Result<Index<json::Material>, ExportError> {
        for (i, material) in mesh.materials.iter().enumerate() {
            let texture = textures
                .get(&i)
                .map(|&(mime, bytes)| self.texture(mime, bytes));
            self.material(i, material, texture)?;
        }
        let default = Index::new(mesh.materials.len() as u32);
        if mesh.parts.iter().any(|p| p.material.is_none()) {
            self.material(default.value(), &Material::named("default"), None)?;
        }
        Ok(default)
    }

    fn material(
        &mut self,
        index: usize,
        material: &Material,
        texture: Option<Index<json::Texture>>,
    ) -> Result<(), ExportError> {
        let color = material.base_color;
        if !color.iter().all(|c| (0.0..=1.0).contains(c)) {
            return Err(ExportError::BaseColorOutOfRange {
                material: index,
                name: material.name.clone(),
                color,
            });
        }
        self.root.push(json::Material {
            name: Some(material.name.clone()),
            pbr_metallic_roughness: json::material::PbrMetallicRoughness {
                base_color_factor: json::material::PbrBaseColorFactor(color),
                base_color_texture: texture.map(|index| json::texture::Info {
                    index,
                    tex_coord: 0,
                    extensions: None,
                    extras: None,
                }),
                metallic_factor: json::material::StrengthFactor(0.0),
                roughness_factor: json::material::StrengthFactor(ROUGHNESS),
                ..Default::default()
            },
            ..Default::default()
        });
        Ok(())
    }

    /// An embedded image and its texture, with the one shared sampler (trilinear, REPEAT).
    fn texture(&mut self, mime: &str, bytes: &[u8]) -> Index<json::Texture> {
        if self.root.samplers.is_empty() {
            self.root.push(json::texture::Sampler {
                mag_filter: Some(Checked::Valid(MagFilter::Linear)),
                min_filter: Some(Checked::Valid(MinFilter::LinearMipmapLinear)),
                name: None,
                wrap_s: Checked::Valid(WrappingMode::Repeat),
                wrap_t: Checked::Valid(WrappingMode::Repeat),
                extensions: None,
                extras: None,
            });
        }
        let view = self.view(bytes, None, None);
        let image = self.root.push(json::Image {
            buffer_view: Some(view),
            mime_type: Some(json::image::MimeType(mime.to_string())),
            name: None,
            uri: None,
            extensions: None,
            extras: None,
        });
        self.root.push(json::Texture {
            name: None,
            sampler: Some(Index::new(0)),
            source: image,
            extensions: None,
            extras: None,
        })
    }

    /// Adds the buffer and assembles the GLB: 12-byte header, JSON chunk padded with
    /// spaces, BIN chunk padded with zeros (already 4-aligned by [`Builder::view`]).
    fn finish(mut self) -> Result<Vec<u8>, ExportError> {
        self.root.push(json::Buffer {
            byte_length: USize64::from(self.bin.len()),
            name: None,
            uri: None,
            extensions: None,
            extras: None,
        });
        let mut json = self
            .root
            .to_vec()
            .expect("glTF JSON of plain structs always serialises");
        json.resize(json.len().next_multiple_of(4), b' ');
        let total = 12 + 8 + json.len() + 8 + self.bin.len();
        let length = u32::try_from(total).map_err(|_| ExportError::TooLarge {
            bytes: total as u64,
        })?;
        let mut glb = Vec::with_capacity(total);
        glb.extend_from_slice(b"glTF");
        glb.extend_from_slice(&2u32.to_le_bytes());
        glb.extend_from_slice(&length.to_le_bytes());
        for (kind, data) in [(b"JSON", &json), (b"BIN\0", &self.bin)] {
            // Both lengths are below `total`, which fits in u32.
            glb.extend_from_slice(&(data.len() as u32).to_le_bytes());
            glb.extend_from_slice(kind);
            glb.extend_from_slice(data);
        }
        Ok(glb)
    }
}

/// Unit normals per render vertex: the mesh's own, renormalised (glTF requires unit
/// length), or recomputed from smoothing groups when it has none.
fn unit_normals(mesh: &Mesh) -> Result<Vec<[f32; 3]>, ExportError> {
    let computed;
    let normals = match &mesh.normals {
        Some(normals) => normals,
        None => {
            // Only what recompute_normals reads: not the morph targets or materials.
            let mut geometry = Mesh {
                positions: mesh.positions.clone(),
                vertex_position: mesh.vertex_position.clone(),
                triangles: mesh.triangles.clone(),
                smoothing_groups: mesh.smoothing_groups.clone(),
                ..Mesh::default()
            };
            geometry.recompute_normals();
            computed = geometry.normals.unwrap_or_default();
            &computed
        }
    };
    normals
        .iter()
        .enumerate()
        .map(|(vertex, n)| {
            let length = n.norm();
            if length > 0.0 && length.is_finite() {
                let n = n / length;
                Ok([n.x, n.y, n.z])
            } else {
                Err(ExportError::ZeroNormal { vertex })
            }
        })
        .collect()
}
