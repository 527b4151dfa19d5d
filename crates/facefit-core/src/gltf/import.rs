//! glTF 2.0 import: `.glb` files and `.gltf` JSON with embedded base64 buffers, into one
//! [`Mesh`] with a part per triangle primitive.
//!
//! What the importer does:
//! - Reads every triangle primitive (`TRIANGLES`; strips and fans are converted; points
//!   and lines are skipped with a warning) of every mesh reachable from the default scene
//!   (`scene`, else `scenes[0]`; with no scene at all, every mesh untransformed). Node
//!   world matrices are applied to positions, normals (inverse transpose) and morph
//!   deltas (linear part); a mirroring node flips the triangle winding back.
//! - Primitives of one mesh instance that use the same POSITION, NORMAL, TEXCOORD_0 and
//!   morph-target accessors share one run of render vertices, in accessor order, so a GLB
//!   with one vertex set and several primitives keeps its vertex order.
//! - Positions are the render vertices welded where their world positions are
//!   bit-identical (−0 counts as +0), in first-appearance order: a UV seam split in the
//!   file becomes one geometric position again. Morph deltas per position come from the
//!   position's first render vertex (a warning counts split copies that disagree).
//! - Morph targets (POSITION deltas only) are named from `mesh.extras.targetNames`, else
//!   `target{k}`; targets of the same name in several meshes are one target.
//! - Parts take the `name` in their primitive's extras (as facefit writes), else
//!   `{mesh name}.{primitive index}` (`mesh{m}` for an unnamed mesh).
//!
//! Errors name a JSON path (`accessors[3].count`), a byte offset (the GLB container, JSON
//! nesting deeper than [`ImportLimits::max_depth`]) or, for malformed JSON, its line (in
//! the JSON chunk of a GLB). Every accessor is bounds-checked against its buffer view
//! before it is read, and every element count is checked against [`ImportLimits`] before
//! it is allocated.
//!
//! The JSON is read into `gltf-json`'s types without the `gltf` crate's validation pass,
//! which indexes arrays unchecked (a POSITION index beyond `accessors` panics): every
//! reference is checked here, where it is used.

use std::borrow::Cow;
use std::collections::HashMap;

use gltf_json as json;
use json::accessor::{ComponentType, GenericComponentType, IndexComponentType};
use json::mesh::{Mode, Semantic};
use json::validation::Checked;
use nalgebra::{Matrix3, Matrix4, Point3, Quaternion, UnitQuaternion, Vector3};

use crate::error::{ImportError, ImportErrorKind, ImportLimits, Location};
use crate::mesh::{Imported, Material, Mesh, MorphTarget, Part, SourceObject};

const FORMAT: &str = "glTF";
const GLB_MAGIC: &[u8] = b"glTF";
const CHUNK_JSON: u32 = 0x4E4F_534A;
const CHUNK_BIN: u32 = 0x004E_4942;
/// Required extensions that change how geometry is stored: such a file cannot be read.
/// Other required extensions (materials, textures) are ignored with a warning.
const GEOMETRY_EXTENSIONS: &[&str] = &[
    "KHR_draco_mesh_compression",
    "EXT_meshopt_compression",
    "KHR_mesh_quantization",
];

/// Imports a `.glb` or a `.gltf` (JSON with `data:` URI buffers; external files are
/// [`ImportErrorKind::Unsupported`]). Positions are in the file's units (glTF: metres)
/// and world frame (Y-up); UVs are glTF's, unchanged.
///
/// Time and memory are linear in the input and output sizes. Morph data is capped at
/// `limits.max_bytes` bytes (12 bytes per delta per render vertex).
pub fn import_gltf(bytes: &[u8], limits: &ImportLimits) -> Result<Imported, ImportError> {
    if bytes.len() as u64 > limits.max_bytes {
        return Err(ImportError::new(
            FORMAT,
            Location::File,
            ImportErrorKind::TooLarge {
                what: "input size in bytes",
                value: bytes.len() as u64,
                limit: limits.max_bytes,
            },
        ));
    }
    let mut warnings = Vec::new();
    let container = if bytes.starts_with(GLB_MAGIC) {
        parse_glb(bytes, &mut warnings)?
    } else {
        let json = bytes.strip_prefix(b"\xEF\xBB\xBF").unwrap_or(bytes);
        if json.iter().find(|b| !b.is_ascii_whitespace()) != Some(&b'{') {
            return Err(byte_error(
                0,
                ImportErrorKind::BadMagic {
                    expected: "glTF (GLB or JSON)",
                },
            ));
        }
        Container {
            json,
            json_offset: bytes.len() - json.len(),
            bin: None,
        }
    };
    if let Some(at) = too_deep(container.json, limits.max_depth) {
        return Err(byte_error(
            container.json_offset + at,
            ImportErrorKind::TooLarge {
                what: "JSON nesting depth",
                value: limits.max_depth as u64 + 1,
                limit: limits.max_depth as u64,
            },
        ));
    }
    let root: json::Root = json::deserialize::from_slice(container.json).map_err(|e| {
        ImportError::new(
            FORMAT,
            Location::Line(e.line()),
            ImportErrorKind::Syntax(format!("invalid glTF JSON: {e}")),
        )
    })?;
    for (i, extension) in root.extensions_required.iter().enumerate() {
        if GEOMETRY_EXTENSIONS.contains(&extension.as_str()) {
            return Err(path_error(
                format!("extensionsRequired[{i}]"),
                ImportErrorKind::Unsupported(format!("extension {extension}")),
            ));
        }
        warnings.push(format!(
            "required extension {extension} is not supported; ignored"
        ));
    }
    let document = Document {
        root: &root,
        buffers: load_buffers(&root, container.bin),
        unbacked: std::cell::Cell::new(
            UNBACKED_BYTES_PER_INPUT_BYTE * bytes.len() as u64 + (1 << 20),
        ),
    };
    let mut builder = Builder::new(limits);
    for (i, instance) in mesh_instances(&root)?.iter().enumerate() {
        builder.add_instance(&document, i, instance, &mut warnings)?;
    }
    builder.finish(warnings)
}

fn path_error(path: impl Into<String>, kind: ImportErrorKind) -> ImportError {
    ImportError::new(FORMAT, Location::Path(path.into()), kind)
}

fn byte_error(at: usize, kind: ImportErrorKind) -> ImportError {
    ImportError::new(FORMAT, Location::Byte(at), kind)
}

fn syntax(path: impl Into<String>, message: String) -> ImportError {
    path_error(path, ImportErrorKind::Syntax(message))
}

fn index_error(
    path: impl Into<String>,
    what: &'static str,
    index: usize,
    count: usize,
) -> ImportError {
    path_error(
        path,
        ImportErrorKind::IndexOutOfRange {
            what,
            index: index as i64,
            count,
        },
    )
}

/// The JSON and binary chunks of the input.
struct Container<'a> {
    json: &'a [u8],
    /// Where `json` starts in the input, for byte offsets in errors.
    json_offset: usize,
    bin: Option<&'a [u8]>,
}

/// The little-endian u32 at `at`, if the input holds it.
fn word(bytes: &[u8], at: usize) -> Option<u32> {
    let word: [u8; 4] = bytes.get(at..at.checked_add(4)?)?.try_into().ok()?;
    Some(u32::from_le_bytes(word))
}

/// Splits a GLB into its chunks: a 12-byte header (magic, version 2, length), a JSON
/// chunk, an optional BIN chunk; further chunks are skipped, as the spec asks.
fn parse_glb<'a>(
    bytes: &'a [u8],
    warnings: &mut Vec<String>,
) -> Result<Container<'a>, ImportError> {
    let truncated = |at: usize, expected: String| {
        byte_error(
            at,
            ImportErrorKind::Truncated {
                expected: Some(expected),
            },
        )
    };
    let version = word(bytes, 4).ok_or_else(|| truncated(4, "GLB version".into()))?;
    if version != 2 {
        return Err(byte_error(
            4,
            ImportErrorKind::Unsupported(format!("GLB version {version}")),
        ));
    }
    let length = word(bytes, 8).ok_or_else(|| truncated(8, "GLB length".into()))? as usize;
    if length < 12 {
        return Err(truncated(8, "a GLB length of at least 12 bytes".into()));
    }
    if length > bytes.len() {
        return Err(truncated(
            8,
            format!(
                "{length} bytes as the GLB header says, found {}",
                bytes.len()
            ),
        ));
    }
    if length < bytes.len() {
        warnings.push(format!(
            "{} bytes after the GLB's declared length ignored",
            bytes.len() - length
        ));
    }
    let bytes = &bytes[..length];
    let mut at = 12;
    let mut chunks = Vec::new();
    while at < length {
        let (Some(chunk_length), Some(kind)) = (word(bytes, at), word(bytes, at + 4)) else {
            return Err(truncated(at, "a GLB chunk header".into()));
        };
        let start = at + 8;
        let end = start
            .checked_add(chunk_length as usize)
            .filter(|&end| end <= length)
            .ok_or_else(|| {
                truncated(
                    at,
                    format!("a chunk of {chunk_length} bytes from byte {start}"),
                )
            })?;
        chunks.push((kind, start, &bytes[start..end]));
        at = end;
    }
    let Some(&(CHUNK_JSON, json_offset, json)) = chunks.first() else {
        return Err(byte_error(
            12,
            ImportErrorKind::Syntax("the first GLB chunk must be JSON".into()),
        ));
    };
    let bin = match chunks.get(1) {
        Some(&(CHUNK_BIN, _, bin)) => Some(bin),
        _ => None,
    };
    Ok(Container {
        json,
        json_offset,
        bin,
    })
}

/// The offset of the first `{`/`[` nested deeper than `max`, if any (strings skipped).
fn too_deep(json: &[u8], max: usize) -> Option<usize> {
    let (mut depth, mut in_string, mut escaped) = (0usize, false, false);
    for (i, &b) in json.iter().enumerate() {
        if in_string {
            match b {
                _ if escaped => escaped = false,
                b'\\' => escaped = true,
                b'"' => in_string = false,
                _ => {}
            }
            continue;
        }
        match b {
            b'"' => in_string = true,
            b'{' | b'[' => {
                depth += 1;
                if depth > max {
                    return Some(i);
                }
            }
            b'}' | b']' => depth = depth.saturating_sub(1),
            _ => {}
        }
    }
    None
}

/// Decodes standard or URL-safe base64 (padding optional); `None` on any other byte.
fn decode_base64(text: &str) -> Option<Vec<u8>> {
    let mut out = Vec::with_capacity(text.len() / 4 * 3 + 2);
    let (mut bits, mut count) = (0u32, 0u32);
    for &c in text.trim_end_matches('=').as_bytes() {
        let value = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' | b'-' => 62,
            b'/' | b'_' => 63,
            _ => return None,
        };
        bits = (bits << 6) | u32::from(value);
        count += 6;
        if count >= 8 {
            count -= 8;
            out.push((bits >> count) as u8);
            bits &= (1 << count) - 1;
        }
    }
    Some(out)
}

/// The bytes of a `data:…;base64,…` URI.
fn decode_data_uri(uri: &str) -> Result<Vec<u8>, ImportErrorKind> {
    let Some(rest) = uri.strip_prefix("data:") else {
        let shown: String = uri.chars().take(80).collect();
        return Err(ImportErrorKind::Unsupported(format!(
            "external buffer {shown:?}: only .glb and .gltf with embedded data: URIs are read"
        )));
    };
    let Some((media, payload)) = rest.split_once(',') else {
        return Err(ImportErrorKind::Syntax("data: URI without a comma".into()));
    };
    if !media.ends_with(";base64") {
        return Err(ImportErrorKind::Unsupported(
            "data: URI that is not base64".into(),
        ));
    }
    decode_base64(payload)
        .ok_or_else(|| ImportErrorKind::Syntax("invalid base64 in data: URI".into()))
}

/// The data of every buffer, cut to its `byteLength`; a buffer that cannot be had holds
/// its error, reported only if the buffer is used.
fn load_buffers<'a>(
    root: &json::Root,
    bin: Option<&'a [u8]>,
) -> Vec<Result<Cow<'a, [u8]>, ImportError>> {
    root.buffers
        .iter()
        .enumerate()
        .map(|(i, buffer)| {
            let data = match (&buffer.uri, bin) {
                (Some(uri), _) => Cow::Owned(
                    decode_data_uri(uri)
                        .map_err(|kind| path_error(format!("buffers[{i}].uri"), kind))?,
                ),
                (None, Some(bin)) if i == 0 => Cow::Borrowed(bin),
                (None, _) => {
                    return Err(syntax(
                        format!("buffers[{i}]"),
                        "buffer without uri, and no GLB BIN chunk for it".into(),
                    ));
                }
            };
            let declared = buffer.byte_length.0;
            if (data.len() as u64) < declared {
                return Err(path_error(
                    format!("buffers[{i}].byteLength"),
                    ImportErrorKind::CountMismatch {
                        what: "buffer bytes",
                        declared: usize::try_from(declared).unwrap_or(usize::MAX),
                        found: data.len(),
                    },
                ));
            }
            let declared = declared as usize;
            Ok(match data {
                Cow::Borrowed(data) => Cow::Borrowed(&data[..declared]),
                Cow::Owned(mut data) => {
                    data.truncate(declared);
                    Cow::Owned(data)
                }
            })
        })
        .collect()
}

/// One placement of a mesh in the scene.
struct Instance {
    /// The node placing it (`None` when a file without scenes is read mesh by mesh).
    node: Option<usize>,
    mesh: usize,
    /// Node-to-world transform.
    world: Matrix4<f64>,
}

/// Where a node was referred from, for errors.
#[derive(Clone, Copy)]
enum NodeRef {
    Scene(usize, usize),
    Child(usize, usize),
}

impl NodeRef {
    fn path(self) -> String {
        match self {
            NodeRef::Scene(s, k) => format!("scenes[{s}].nodes[{k}]"),
            NodeRef::Child(n, k) => format!("nodes[{n}].children[{k}]"),
        }
    }
}

/// The node's local transform: `matrix`, else translation · rotation · scale.
fn local_transform(node: &json::Node) -> Matrix4<f64> {
    if let Some(m) = node.matrix {
        return Matrix4::from_column_slice(&m.map(f64::from));
    }
    let t = node.translation.unwrap_or([0.0; 3]).map(f64::from);
    let [x, y, z, w] = node
        .rotation
        .map_or([0.0, 0.0, 0.0, 1.0], |q| q.0)
        .map(f64::from);
    let s = node.scale.unwrap_or([1.0; 3]).map(f64::from);
    // A zero quaternion normalises to NaN, which the caller reports.
    let rotation = UnitQuaternion::new_normalize(Quaternion::new(w, x, y, z));
    Matrix4::new_translation(&Vector3::from(t))
        * rotation.to_homogeneous()
        * Matrix4::new_nonuniform_scaling(&Vector3::from(s))
}

/// Every mesh placement of the default scene in depth-first order, with world transforms.
fn mesh_instances(root: &json::Root) -> Result<Vec<Instance>, ImportError> {
    let scene = match root.scene {
        Some(scene) => scene.value(),
        None if root.scenes.is_empty() => {
            return Ok((0..root.meshes.len())
                .map(|mesh| Instance {
                    node: None,
                    mesh,
                    world: Matrix4::identity(),
                })
                .collect());
        }
        None => 0,
    };
    let nodes = &root
        .scenes
        .get(scene)
        .ok_or_else(|| index_error("scene", "scene", scene, root.scenes.len()))?
        .nodes;
    let mut visited = vec![false; root.nodes.len()];
    let mut stack: Vec<(usize, NodeRef, Matrix4<f64>)> = nodes
        .iter()
        .enumerate()
        .rev()
        .map(|(k, n)| (n.value(), NodeRef::Scene(scene, k), Matrix4::identity()))
        .collect();
    let mut instances = Vec::new();
    while let Some((n, reference, parent)) = stack.pop() {
        let node = root
            .nodes
            .get(n)
            .ok_or_else(|| index_error(reference.path(), "node", n, root.nodes.len()))?;
        if std::mem::replace(&mut visited[n], true) {
            return Err(syntax(
                reference.path(),
                format!("node {n} is reached twice: the node hierarchy must be a tree"),
            ));
        }
        let world = parent * local_transform(node);
        if !world.iter().all(|c| c.is_finite()) {
            return Err(path_error(
                format!("nodes[{n}]"),
                ImportErrorKind::NonFinite {
                    what: "node transform",
                },
            ));
        }
        if let Some(mesh) = node.mesh {
            let mesh = mesh.value();
            if mesh >= root.meshes.len() {
                return Err(index_error(
                    format!("nodes[{n}].mesh"),
                    "mesh",
                    mesh,
                    root.meshes.len(),
                ));
            }
            instances.push(Instance {
                node: Some(n),
                mesh,
                world,
            });
        }
        for (k, child) in node
            .children
            .as_deref()
            .unwrap_or_default()
            .iter()
            .enumerate()
            .rev()
        {
            stack.push((child.value(), NodeRef::Child(n, k), world));
        }
    }
    Ok(instances)
}

/// The parsed document with its buffer data.
struct Document<'a> {
    root: &'a json::Root,
    buffers: Vec<Result<Cow<'a, [u8]>, ImportError>>,
    /// Bytes that accessors without a buffer view (zero-filled, maybe sparse) may still
    /// expand to: such an accessor has no bytes behind its count, so a tiny file could
    /// otherwise ask for gigabytes.
    unbacked: std::cell::Cell<u64>,
}

/// How many bytes of zero-filled accessor data each input byte may expand to. facefit's
/// own sparse morph targets expand about 10×; the allowance also has a 1 MiB floor.
const UNBACKED_BYTES_PER_INPUT_BYTE: u64 = 64;

/// An accessor with its index (for error paths).
#[derive(Clone, Copy)]
struct Accessor<'a> {
    index: usize,
    json: &'a json::Accessor,
}

impl Accessor<'_> {
    fn count(&self) -> u64 {
        self.json.count.0
    }

    fn path(&self, field: &str) -> String {
        format!("accessors[{}]{field}", self.index)
    }
}

/// How the elements of an accessor are stored.
#[derive(Clone, Copy)]
struct Layout {
    component: ComponentType,
    dims: usize,
    normalized: bool,
}

impl Layout {
    fn component_size(&self) -> usize {
        match self.component {
            ComponentType::I8 | ComponentType::U8 => 1,
            ComponentType::I16 | ComponentType::U16 => 2,
            ComponentType::U32 | ComponentType::F32 => 4,
        }
    }
}

/// `count` bounds-checked elements in a buffer view.
struct Elements<'a> {
    bytes: &'a [u8],
    stride: usize,
    layout: Layout,
}

impl Elements<'_> {
    /// Component `k` of element `i` (normalised integers mapped to [0, 1] or [−1, 1]).
    /// The constructor checked that every element below `count` lies inside `bytes`.
    fn get(&self, i: usize, k: usize) -> f64 {
        let size = self.layout.component_size();
        let b = &self.bytes[i * self.stride + k * size..][..size];
        let (raw, max) = match self.layout.component {
            ComponentType::I8 => (f64::from(b[0] as i8), 127.0),
            ComponentType::U8 => (f64::from(b[0]), 255.0),
            ComponentType::I16 => (f64::from(i16::from_le_bytes([b[0], b[1]])), 32767.0),
            ComponentType::U16 => (f64::from(u16::from_le_bytes([b[0], b[1]])), 65535.0),
            ComponentType::U32 => (
                f64::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]])),
                f64::from(u32::MAX),
            ),
            ComponentType::F32 => (f64::from(f32::from_le_bytes([b[0], b[1], b[2], b[3]])), 1.0),
        };
        if self.layout.normalized {
            (raw / max).max(-1.0)
        } else {
            raw
        }
    }
}

/// Component types each semantic may use (glTF 2.0 §3.7.2.1), with `normalized`.
const FLOAT: &[(ComponentType, bool)] = &[(ComponentType::F32, false)];
const TEXCOORD: &[(ComponentType, bool)] = &[
    (ComponentType::F32, false),
    (ComponentType::U8, true),
    (ComponentType::U16, true),
];
const INDEX: &[(ComponentType, bool)] = &[
    (ComponentType::U8, false),
    (ComponentType::U16, false),
    (ComponentType::U32, false),
];

impl<'a> Document<'a> {
    fn accessor(
        &self,
        index: usize,
        reference: impl FnOnce() -> String,
    ) -> Result<Accessor<'a>, ImportError> {
        let accessors = &self.root.accessors;
        let json = accessors
            .get(index)
            .ok_or_else(|| index_error(reference(), "accessor", index, accessors.len()))?;
        Ok(Accessor { index, json })
    }

    /// A vertex attribute's accessor, which must have the POSITION accessor's `count`.
    fn attribute(
        &self,
        index: usize,
        count: u64,
        reference: impl FnOnce() -> String,
        what: &'static str,
    ) -> Result<Accessor<'a>, ImportError> {
        let accessor = self.accessor(index, reference)?;
        if accessor.count() != count {
            return Err(path_error(
                accessor.path(".count"),
                ImportErrorKind::CountMismatch {
                    what,
                    declared: usize::try_from(count).unwrap_or(usize::MAX),
                    found: usize::try_from(accessor.count()).unwrap_or(usize::MAX),
                },
            ));
        }
        Ok(accessor)
    }

    fn buffer(
        &self,
        index: usize,
        reference: impl FnOnce() -> String,
    ) -> Result<&[u8], ImportError> {
        match self.buffers.get(index) {
            Some(Ok(data)) => Ok(data),
            Some(Err(e)) => Err(e.clone()),
            None => Err(index_error(
                reference(),
                "buffer",
                index,
                self.buffers.len(),
            )),
        }
    }

    /// The elements at `offset` in buffer view `view`, after checking that `count` of
    /// them (at the view's stride, or packed) fit inside the view and the view inside
    /// its buffer. `reference` is the JSON path of the object that points at the view.
    fn elements(
        &self,
        view: json::Index<json::buffer::View>,
        reference: &str,
        offset: u64,
        count: u64,
        layout: Layout,
        packed: bool,
    ) -> Result<Elements<'_>, ImportError> {
        let v = view.value();
        let views = &self.root.buffer_views;
        let json_view = views.get(v).ok_or_else(|| {
            index_error(
                format!("{reference}.bufferView"),
                "bufferView",
                v,
                views.len(),
            )
        })?;
        let buffer = self.buffer(json_view.buffer.value(), || {
            format!("bufferViews[{v}].buffer")
        })?;
        let start = json_view.byte_offset.map_or(0, |o| o.0);
        let length = json_view.byte_length.0;
        let end = start
            .checked_add(length)
            .filter(|&end| end <= buffer.len() as u64)
            .ok_or_else(|| {
                syntax(
                    format!("bufferViews[{v}].byteLength"),
                    format!(
                        "{length} bytes from byte {start} overrun buffer {} ({} bytes)",
                        json_view.buffer.value(),
                        buffer.len()
                    ),
                )
            })?;
        let bytes = &buffer[start as usize..end as usize];
        let element = (layout.component_size() * layout.dims) as u64;
        let stride = match json_view.byte_stride {
            Some(stride) if !packed && stride.0 != 0 => stride.0 as u64,
            _ => element,
        };
        if stride < element {
            return Err(syntax(
                format!("bufferViews[{v}].byteStride"),
                format!("stride {stride} is smaller than the {element}-byte elements"),
            ));
        }
        if count > 0 {
            let needed = (count - 1)
                .checked_mul(stride)
                .and_then(|n| n.checked_add(element))
                .and_then(|n| n.checked_add(offset));
            if needed.is_none_or(|n| n > length) {
                return Err(syntax(
                    format!("{reference}.count"),
                    format!(
                        "{count} elements of {element} bytes (stride {stride}) from byte \
                         {offset} overrun bufferViews[{v}] ({length} bytes)"
                    ),
                ));
            }
        }
        Ok(Elements {
            bytes: bytes.get(offset as usize..).unwrap_or_default(),
            stride: stride as usize,
            layout,
        })
    }

    /// The layout of an accessor, checked against the `allowed` component types and the
    /// expected number of components; `what` names the use for the error.
    fn layout(
        &self,
        accessor: Accessor,
        dims: usize,
        allowed: &[(ComponentType, bool)],
        what: &str,
    ) -> Result<Layout, ImportError> {
        let json = accessor.json;
        let (Checked::Valid(GenericComponentType(component)), Checked::Valid(kind)) =
            (json.component_type, json.type_)
        else {
            return Err(syntax(
                accessor.path(""),
                "unknown componentType or type".into(),
            ));
        };
        if kind.multiplicity() != dims || !allowed.contains(&(component, json.normalized)) {
            let normalized = if json.normalized { " normalized" } else { "" };
            return Err(path_error(
                accessor.path(""),
                ImportErrorKind::Unsupported(format!(
                    "{what} stored as {kind:?} of {component:?}{normalized}"
                )),
            ));
        }
        Ok(Layout {
            component,
            dims,
            normalized: json.normalized,
        })
    }

    /// Reads every element of `accessor` (base view or zeros, then sparse substitutions)
    /// with `element`. The caller bounds `accessor.count()` first: an accessor without a
    /// view allocates its count with no bytes behind it.
    fn read<T: Copy>(
        &self,
        accessor: Accessor,
        layout: Layout,
        zero: T,
        element: impl Fn(&Elements, usize) -> T,
    ) -> Result<Vec<T>, ImportError> {
        let json = accessor.json;
        let count = accessor.count();
        let mut values = match json.buffer_view {
            Some(view) => {
                let offset = json.byte_offset.map_or(0, |o| o.0);
                let elements =
                    self.elements(view, &accessor.path(""), offset, count, layout, false)?;
                (0..count as usize).map(|i| element(&elements, i)).collect()
            }
            None => {
                let bytes = count.saturating_mul(std::mem::size_of::<T>() as u64);
                let left = self.unbacked.get();
                if bytes > left {
                    return Err(path_error(
                        accessor.path(".count"),
                        ImportErrorKind::TooLarge {
                            what: "zero-filled accessor bytes (no bufferView) for this input size",
                            value: bytes,
                            limit: left,
                        },
                    ));
                }
                self.unbacked.set(left - bytes);
                vec![zero; count as usize]
            }
        };
        if let Some(sparse) = &json.sparse {
            let n = sparse.count.0;
            if n > count {
                return Err(syntax(
                    accessor.path(".sparse.count"),
                    format!("{n} sparse values for {count} elements"),
                ));
            }
            let index_layout = match sparse.indices.component_type {
                Checked::Valid(IndexComponentType(component))
                    if INDEX.contains(&(component, false)) =>
                {
                    Layout {
                        component,
                        dims: 1,
                        normalized: false,
                    }
                }
                _ => {
                    return Err(syntax(
                        accessor.path(".sparse.indices.componentType"),
                        "sparse indices must be unsigned integers".into(),
                    ));
                }
            };
            let indices_path = accessor.path(".sparse.indices");
            let indices = self.elements(
                sparse.indices.buffer_view,
                &indices_path,
                sparse.indices.byte_offset.0,
                n,
                index_layout,
                true,
            )?;
            let substitutes = self.elements(
                sparse.values.buffer_view,
                &accessor.path(".sparse.values"),
                sparse.values.byte_offset.0,
                n,
                layout,
                true,
            )?;
            for j in 0..n as usize {
                let target = indices.get(j, 0) as usize;
                let slot = values.get_mut(target).ok_or_else(|| {
                    index_error(indices_path.clone(), "sparse index", target, count as usize)
                })?;
                *slot = element(&substitutes, j);
            }
        }
        Ok(values)
    }

    /// Reads an accessor of `N`-vectors as f32; float data must be finite.
    fn read_vectors<const N: usize>(
        &self,
        accessor: Accessor,
        allowed: &[(ComponentType, bool)],
        what: &str,
    ) -> Result<Vec<[f32; N]>, ImportError> {
        let layout = self.layout(accessor, N, allowed, what)?;
        let values = self.read(accessor, layout, [0.0; N], |e, i| {
            std::array::from_fn(|k| e.get(i, k) as f32)
        })?;
        if let Some(i) = values.iter().position(|v| !v.iter().all(|c| c.is_finite())) {
            return Err(path_error(
                accessor.path(""),
                ImportErrorKind::NonFinite {
                    what: if i == 0 { "first element" } else { "element" },
                },
            ));
        }
        Ok(values)
    }

    fn read_indices(&self, accessor: Accessor) -> Result<Vec<u32>, ImportError> {
        let layout = self.layout(accessor, 1, INDEX, "indices")?;
        self.read(accessor, layout, 0, |e, i| e.get(i, 0) as u32)
    }
}

/// How a primitive's index list forms triangles.
#[derive(Clone, Copy)]
enum Topology {
    List,
    Strip,
    Fan,
}

impl Topology {
    fn of(mode: Mode) -> Option<Self> {
        match mode {
            Mode::Triangles => Some(Topology::List),
            Mode::TriangleStrip => Some(Topology::Strip),
            Mode::TriangleFan => Some(Topology::Fan),
            Mode::Points | Mode::Lines | Mode::LineLoop | Mode::LineStrip => None,
        }
    }

    fn triangle_count(self, indices: u64) -> u64 {
        match self {
            Topology::List => indices / 3,
            Topology::Strip | Topology::Fan => indices.saturating_sub(2),
        }
    }

    /// Triangles with glTF's winding rules (§3.7.2.1).
    fn triangles(self, indices: &[u32]) -> Vec<[u32; 3]> {
        let n = indices.len();
        match self {
            Topology::List => indices
                .chunks_exact(3)
                .map(|t| [t[0], t[1], t[2]])
                .collect(),
            Topology::Strip => (0..n.saturating_sub(2))
                .map(|i| {
                    let [a, b, c] = [indices[i], indices[i + 1], indices[i + 2]];
                    if i % 2 == 0 { [a, b, c] } else { [a, c, b] }
                })
                .collect(),
            Topology::Fan => (1..n.saturating_sub(1))
                .map(|i| [indices[i], indices[i + 1], indices[0]])
                .collect(),
        }
    }
}

/// The accessors that define a run of render vertices within one mesh instance.
#[derive(Clone, PartialEq, Eq, Hash)]
struct VertexSetKey {
    instance: usize,
    position: usize,
    normal: Option<usize>,
    uv: Option<usize>,
    targets: Vec<Option<usize>>,
}

/// `mesh.extras.targetNames`, if present.
fn target_names(mesh: &json::Mesh) -> Vec<String> {
    let extras = mesh
        .extras
        .as_ref()
        .and_then(|raw| serde_json::from_str::<serde_json::Value>(raw.get()).ok());
    let names = extras
        .as_ref()
        .and_then(|e| e.get("targetNames")?.as_array().cloned())
        .unwrap_or_default();
    names
        .iter()
        .map(|n| n.as_str().unwrap_or_default().to_string())
        .collect()
}

/// The normal matrix of a linear map: its cofactor matrix (= det · inverse transpose),
/// sign-corrected so it is defined, and points the right way, for any matrix.
fn normal_matrix(linear: &Matrix3<f64>) -> Matrix3<f64> {
    let [a, b, c] = [0, 1, 2].map(|i| linear.column(i).into_owned());
    let cofactor = Matrix3::from_columns(&[b.cross(&c), c.cross(&a), a.cross(&b)]);
    if linear.determinant() < 0.0 {
        -cofactor
    } else {
        cofactor
    }
}

/// Accumulates render vertices, triangles and parts across primitives.
struct Builder<'l> {
    limits: &'l ImportLimits,
    vertex_sets: HashMap<VertexSetKey, u32>,
    /// World position, normal and UV of each render vertex.
    positions: Vec<Point3<f64>>,
    normals: Vec<Vector3<f32>>,
    uvs: Vec<[f32; 2]>,
    vertex_sets_without_normals: usize,
    vertex_sets_without_uvs: usize,
    any_uvs: bool,
    /// Per morph target, a delta per render vertex.
    target_names: Vec<String>,
    target_slot: HashMap<String, usize>,
    deltas: Vec<Vec<Vector3<f32>>>,
    triangles: Vec<[u32; 3]>,
    parts: Vec<Part>,
    objects: Vec<SourceObject>,
    materials: Vec<Material>,
    material_of: HashMap<usize, usize>,
}

impl<'l> Builder<'l> {
    fn new(limits: &'l ImportLimits) -> Self {
        Builder {
            limits,
            vertex_sets: HashMap::new(),
            positions: Vec::new(),
            normals: Vec::new(),
            uvs: Vec::new(),
            vertex_sets_without_normals: 0,
            vertex_sets_without_uvs: 0,
            any_uvs: false,
            target_names: Vec::new(),
            target_slot: HashMap::new(),
            deltas: Vec::new(),
            triangles: Vec::new(),
            parts: Vec::new(),
            objects: Vec::new(),
            materials: Vec::new(),
            material_of: HashMap::new(),
        }
    }

    fn add_instance(
        &mut self,
        document: &Document,
        index: usize,
        instance: &Instance,
        warnings: &mut Vec<String>,
    ) -> Result<(), ImportError> {
        let mesh = &document.root.meshes[instance.mesh];
        for p in 0..mesh.primitives.len() {
            self.add_primitive(document, index, instance, p, warnings)?;
        }
        Ok(())
    }

    fn add_primitive(
        &mut self,
        document: &Document,
        instance_index: usize,
        instance: &Instance,
        p: usize,
        warnings: &mut Vec<String>,
    ) -> Result<(), ImportError> {
        let m = instance.mesh;
        let mesh = &document.root.meshes[m];
        let primitive = &mesh.primitives[p];
        let path = format!("meshes[{m}].primitives[{p}]");
        let Checked::Valid(mode) = primitive.mode else {
            return Err(syntax(
                format!("{path}.mode"),
                "unknown primitive mode".into(),
            ));
        };
        let Some(topology) = Topology::of(mode) else {
            warnings.push(format!(
                "{path}: {mode:?} primitive skipped (only triangles are imported)"
            ));
            return Ok(());
        };
        let attribute = |semantic| {
            primitive
                .attributes
                .get(&Checked::Valid(semantic))
                .map(|a| a.value())
        };
        let Some(position) = attribute(Semantic::Positions) else {
            return Err(syntax(
                format!("{path}.attributes"),
                "no POSITION attribute".into(),
            ));
        };
        let key = VertexSetKey {
            instance: instance_index,
            position,
            normal: attribute(Semantic::Normals),
            uv: attribute(Semantic::TexCoords(0)),
            targets: primitive
                .targets
                .iter()
                .flatten()
                .map(|t| t.positions.map(|a| a.value()))
                .collect(),
        };
        let positions = document.accessor(position, || format!("{path}.attributes.POSITION"))?;
        let vertex_count = positions.count();
        let has_normals = key.normal.is_some();
        let uv_count = match key.uv {
            Some(uv) => document
                .accessor(uv, || format!("{path}.attributes.TEXCOORD_0"))?
                .count(),
            None => 0,
        };
        let first = match self.vertex_sets.get(&key) {
            Some(&first) => first,
            None => {
                let first = self.add_vertex_set(document, instance, &key, &path, warnings)?;
                self.vertex_sets.insert(key, first);
                first
            }
        };

        // Triangles, checked against the budget before the indices are read.
        let source = match primitive.indices {
            Some(i) => document.accessor(i.value(), || format!("{path}.indices"))?,
            None => positions,
        };
        self.check_triangle_budget(
            topology.triangle_count(source.count()),
            &source.path(".count"),
        )?;
        let indices: Vec<u32> = match primitive.indices {
            Some(_) => document.read_indices(source)?,
            None => (0..vertex_count as u32).collect(),
        };
        if matches!(topology, Topology::List) && !indices.len().is_multiple_of(3) {
            return Err(syntax(
                source.path(".count"),
                format!("{} triangle indices is not a multiple of 3", indices.len()),
            ));
        }
        if let Some(&bad) = indices.iter().find(|&&i| u64::from(i) >= vertex_count) {
            return Err(index_error(
                source.path(""),
                "vertex index",
                bad as usize,
                vertex_count as usize,
            ));
        }
        let mirrored = instance.world.fixed_view::<3, 3>(0, 0).determinant() < 0.0;
        let start = self.triangles.len();
        self.triangles
            .extend(topology.triangles(&indices).into_iter().map(|t| {
                let [a, b, c] = t.map(|v| first + v);
                if mirrored { [a, c, b] } else { [a, b, c] }
            }));

        let material = match primitive.material {
            Some(index) => Some(self.material(document.root, index.value(), &path)?),
            None => None,
        };
        // facefit writes each part's name as `extras.name` of its primitive.
        let extras_name = primitive
            .extras
            .as_ref()
            .and_then(|raw| serde_json::from_str::<serde_json::Value>(raw.get()).ok())
            .and_then(|v| v.get("name")?.as_str().map(str::to_string));
        let name = extras_name.unwrap_or_else(|| {
            format!(
                "{}.{p}",
                mesh.name.clone().unwrap_or_else(|| format!("mesh{m}"))
            )
        });
        self.objects.push(SourceObject {
            name: name.clone(),
            vertices: vertex_count as usize,
            triangles: self.triangles.len() - start,
            uvs: uv_count as usize,
            normals: has_normals,
            material: material.map(|m| self.materials[m].name.clone()),
        });
        self.parts.push(Part {
            name,
            material,
            triangles: start..self.triangles.len(),
        });
        Ok(())
    }

    fn check_triangle_budget(&self, more: u64, path: &str) -> Result<(), ImportError> {
        let total = self.triangles.len() as u64 + more;
        if total > self.limits.max_triangles {
            return Err(path_error(
                path,
                ImportErrorKind::TooLarge {
                    what: "triangles",
                    value: total,
                    limit: self.limits.max_triangles,
                },
            ));
        }
        Ok(())
    }

    /// Reads and transforms one vertex set, appending its render vertices; returns the
    /// index of the first.
    fn add_vertex_set(
        &mut self,
        document: &Document,
        instance: &Instance,
        key: &VertexSetKey,
        path: &str,
        warnings: &mut Vec<String>,
    ) -> Result<u32, ImportError> {
        let positions =
            document.accessor(key.position, || format!("{path}.attributes.POSITION"))?;
        let count = positions.count();
        let first = self.positions.len() as u64;
        let total = first + count;
        // Render-vertex indices are u32.
        let limit = self.limits.max_vertices.min(u64::from(u32::MAX));
        if total > limit {
            return Err(path_error(
                positions.path(".count"),
                ImportErrorKind::TooLarge {
                    what: "vertices",
                    value: total,
                    limit,
                },
            ));
        }
        // Morph targets: check the budget (targets × render vertices) before reading.
        let mesh = &document.root.meshes[instance.mesh];
        let names = target_names(mesh);
        if !key.targets.is_empty() && names.len() != key.targets.len() {
            warnings.push(format!(
                "meshes[{}]: {} morph targets but {} extras.targetNames",
                instance.mesh,
                key.targets.len(),
                names.len()
            ));
        }
        let slots: Vec<usize> = (0..key.targets.len())
            .map(|k| {
                let name = names
                    .get(k)
                    .cloned()
                    .unwrap_or_else(|| format!("target{k}"));
                let next = self.target_names.len();
                let slot = *self.target_slot.entry(name.clone()).or_insert(next);
                if slot == next {
                    self.target_names.push(name);
                }
                slot
            })
            .collect();
        let delta_budget = self.limits.max_bytes / 12;
        let deltas = self.target_names.len() as u64 * total;
        if deltas > delta_budget {
            return Err(path_error(
                format!("{path}.targets"),
                ImportErrorKind::TooLarge {
                    what: "morph target deltas",
                    value: deltas,
                    limit: delta_budget,
                },
            ));
        }

        let world = &instance.world;
        let linear: Matrix3<f64> = world.fixed_view::<3, 3>(0, 0).into_owned();
        let translation: Vector3<f64> = world.fixed_view::<3, 1>(0, 3).into_owned();
        let node_path = || {
            instance.node.map_or_else(
                || format!("meshes[{}]", instance.mesh),
                |n| format!("nodes[{n}]"),
            )
        };
        for p in document.read_vectors::<3>(positions, FLOAT, "POSITION")? {
            let p = linear * Vector3::from(p.map(f64::from)) + translation;
            if !p.iter().all(|c| c.is_finite()) {
                return Err(path_error(
                    node_path(),
                    ImportErrorKind::NonFinite {
                        what: "transformed position",
                    },
                ));
            }
            self.positions.push(Point3::from(p));
        }

        let normals = match key.normal {
            Some(n) => {
                let accessor = document.attribute(
                    n,
                    count,
                    || format!("{path}.attributes.NORMAL"),
                    "NORMAL",
                )?;
                let normals = document.read_vectors::<3>(accessor, FLOAT, "NORMAL")?;
                // The normal matrix of the node scaled to entries ≤ 1, so that huge ones
                // cannot overflow; a zero matrix (scale 0) leaves no usable normal.
                let largest = linear.amax();
                let transform = normal_matrix(&(linear / largest));
                let normals: Option<Vec<Vector3<f32>>> = if largest > 0.0 {
                    normals
                        .into_iter()
                        .map(|n| {
                            let n = transform * Vector3::from(n.map(f64::from));
                            n.try_normalize(0.0).map(|n| n.cast::<f32>())
                        })
                        .collect()
                } else {
                    None
                };
                if normals.is_none() {
                    warnings.push(format!("{path}: zero-length normals; normals recomputed"));
                }
                normals
            }
            None => None,
        };
        match normals {
            Some(normals) => self.normals.extend(normals),
            None => {
                self.vertex_sets_without_normals += 1;
                self.normals.resize(total as usize, Vector3::zeros());
            }
        }

        match key.uv {
            Some(uv) => {
                self.any_uvs = true;
                let accessor = document.attribute(
                    uv,
                    count,
                    || format!("{path}.attributes.TEXCOORD_0"),
                    "TEXCOORD_0",
                )?;
                self.uvs
                    .extend(document.read_vectors::<2>(accessor, TEXCOORD, "TEXCOORD_0")?);
            }
            None => {
                self.vertex_sets_without_uvs += 1;
                self.uvs.resize(total as usize, [0.0; 2]);
            }
        }

        for (target, &slot) in key.targets.iter().zip(&slots) {
            let delta = &mut self.deltas;
            while delta.len() <= slot {
                delta.push(Vec::new());
            }
            delta[slot].resize(first as usize, Vector3::zeros());
            if let Some(accessor) = target {
                let accessor = document.attribute(
                    *accessor,
                    count,
                    || format!("{path}.targets"),
                    "morph target POSITION",
                )?;
                let values =
                    document.read_vectors::<3>(accessor, FLOAT, "morph target POSITION")?;
                for d in values {
                    let d = (linear * Vector3::from(d.map(f64::from))).cast::<f32>();
                    if !d.iter().all(|c| c.is_finite()) {
                        return Err(path_error(
                            node_path(),
                            ImportErrorKind::NonFinite {
                                what: "transformed morph delta",
                            },
                        ));
                    }
                    delta[slot].push(d);
                }
            }
        }
        for delta in &mut self.deltas {
            delta.resize(total as usize, Vector3::zeros());
        }
        Ok(first as u32)
    }

    /// The mesh material for glTF material `index`, added on first use.
    fn material(
        &mut self,
        root: &json::Root,
        index: usize,
        path: &str,
    ) -> Result<usize, ImportError> {
        if let Some(&m) = self.material_of.get(&index) {
            return Ok(m);
        }
        let json = root.materials.get(index).ok_or_else(|| {
            index_error(
                format!("{path}.material"),
                "material",
                index,
                root.materials.len(),
            )
        })?;
        let pbr = &json.pbr_metallic_roughness;
        let base_color = pbr.base_color_factor.0;
        if !base_color.iter().all(|c| c.is_finite()) {
            return Err(path_error(
                format!("materials[{index}].pbrMetallicRoughness.baseColorFactor"),
                ImportErrorKind::NonFinite {
                    what: "base colour",
                },
            ));
        }
        let texture = match &pbr.base_color_texture {
            Some(info) => {
                let t = info.index.value();
                let texture = root.textures.get(t).ok_or_else(|| {
                    index_error(
                        format!("materials[{index}].pbrMetallicRoughness.baseColorTexture.index"),
                        "texture",
                        t,
                        root.textures.len(),
                    )
                })?;
                let i = texture.source.value();
                let image = root.images.get(i).ok_or_else(|| {
                    index_error(
                        format!("textures[{t}].source"),
                        "image",
                        i,
                        root.images.len(),
                    )
                })?;
                let uri = image.uri.as_ref().filter(|uri| !uri.starts_with("data:"));
                Some(
                    image
                        .name
                        .clone()
                        .or_else(|| uri.cloned())
                        .unwrap_or_else(|| format!("images[{i}]")),
                )
            }
            None => None,
        };
        self.materials.push(Material {
            name: json
                .name
                .clone()
                .unwrap_or_else(|| format!("material{index}")),
            base_color,
            base_color_texture: texture,
            uv_transform: None,
        });
        let m = self.materials.len() - 1;
        self.material_of.insert(index, m);
        Ok(m)
    }

    fn finish(self, mut warnings: Vec<String>) -> Result<Imported, ImportError> {
        if self.triangles.is_empty() {
            return Err(ImportError::new(
                FORMAT,
                Location::File,
                ImportErrorKind::Empty,
            ));
        }
        // Weld render vertices at bit-identical positions (+0.0 folds −0 into +0).
        let mut welded: HashMap<[u64; 3], u32> = HashMap::with_capacity(self.positions.len());
        let mut positions = Vec::new();
        let vertex_position: Vec<u32> = self
            .positions
            .iter()
            .map(|p| {
                let key = [p.x, p.y, p.z].map(|c| (c + 0.0).to_bits());
                *welded.entry(key).or_insert_with(|| {
                    positions.push(*p);
                    (positions.len() - 1) as u32
                })
            })
            .collect();

        let mut morph_targets = Vec::with_capacity(self.target_names.len());
        for (name, per_vertex) in self.target_names.into_iter().zip(self.deltas) {
            let mut deltas = vec![Vector3::zeros(); positions.len()];
            let mut seen = vec![false; positions.len()];
            let mut disagreeing = 0;
            for (&p, d) in vertex_position.iter().zip(per_vertex) {
                let p = p as usize;
                if !std::mem::replace(&mut seen[p], true) {
                    deltas[p] = d;
                } else if deltas[p] != d {
                    disagreeing += 1;
                }
            }
            if disagreeing > 0 {
                warnings.push(format!(
                    "morph target {name:?}: {disagreeing} render vertices disagree with the \
                     first vertex at their position; the first one's delta is used"
                ));
            }
            morph_targets.push(MorphTarget { name, deltas });
        }

        let uvs = self.any_uvs.then(|| {
            if self.vertex_sets_without_uvs > 0 {
                warnings.push(format!(
                    "{} vertex set(s) without TEXCOORD_0 get UV (0, 0)",
                    self.vertex_sets_without_uvs
                ));
            }
            self.uvs
        });
        let has_normals = self.vertex_sets_without_normals == 0;
        if !has_normals && self.vertex_sets_without_normals < self.vertex_sets.len() {
            warnings.push("some vertex sets lack usable normals; all normals recomputed".into());
        }
        let smoothing_groups = vec![1; self.triangles.len()];
        let mut mesh = Mesh {
            positions,
            vertex_position,
            uvs,
            normals: has_normals.then_some(self.normals),
            triangles: self.triangles,
            smoothing_groups,
            parts: self.parts,
            materials: self.materials,
            morph_targets,
        };
        if !has_normals {
            mesh.recompute_normals();
        }
        Ok(Imported {
            mesh,
            objects: self.objects,
            warnings,
        })
    }
}
