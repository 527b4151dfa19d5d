//! glTF import at its boundary: small documents built here (as `.gltf` with base64 buffers
//! and as `.glb`), a UV-split GLB of a real head, every error with its JSON path or byte
//! offset, and mutated files that must never panic.

use std::f32::consts::FRAC_1_SQRT_2;
use std::path::{Path, PathBuf};

use facefit_core::gltf::import_gltf;
use facefit_core::obj::import_obj;
use facefit_core::{
    ImportError, ImportErrorKind, ImportLimits, Imported, Location, Material, Mesh, SourceObject,
};
use nalgebra::{Point3, Vector3};
use proptest::prelude::*;
use serde_json::{Value, json};

const FLOAT: u32 = 5126;
const U8: u32 = 5121;
const U16: u32 = 5123;
const U32: u32 = 5125;

fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::new();
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            *chunk.get(1).unwrap_or(&0),
            *chunk.get(2).unwrap_or(&0),
        ];
        let n = u32::from(b[0]) << 16 | u32::from(b[1]) << 8 | u32::from(b[2]);
        for k in 0..=chunk.len() {
            out.push(ALPHABET[(n >> (18 - 6 * k) & 63) as usize] as char);
        }
        out.extend(std::iter::repeat_n('=', 3 - chunk.len()));
    }
    out
}

/// A glTF document under construction: JSON plus one binary buffer.
struct Doc {
    root: Value,
    bin: Vec<u8>,
}

fn push(array: &mut Value, item: Value) -> usize {
    if !array.is_array() {
        *array = json!([]);
    }
    let array = array.as_array_mut().unwrap();
    array.push(item);
    array.len() - 1
}

impl Doc {
    fn new() -> Self {
        Doc {
            root: json!({"asset": {"version": "2.0"}}),
            bin: Vec::new(),
        }
    }

    /// Appends a 4-byte aligned buffer view.
    fn view(&mut self, bytes: &[u8], stride: Option<usize>) -> usize {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        let mut view =
            json!({"buffer": 0, "byteOffset": self.bin.len(), "byteLength": bytes.len()});
        if let Some(stride) = stride {
            view["byteStride"] = json!(stride);
        }
        self.bin.extend_from_slice(bytes);
        push(&mut self.root["bufferViews"], view)
    }

    fn accessor(&mut self, accessor: Value) -> usize {
        push(&mut self.root["accessors"], accessor)
    }

    /// A float accessor of `N`-vectors in its own view (VEC3 with min/max, as POSITION
    /// requires).
    fn floats<const N: usize>(&mut self, data: &[[f32; N]]) -> usize {
        let bytes: Vec<u8> = data
            .iter()
            .flatten()
            .flat_map(|f| f.to_le_bytes())
            .collect();
        let view = self.view(&bytes, None);
        let kind = ["SCALAR", "VEC2", "VEC3", "VEC4"][N - 1];
        let mut accessor =
            json!({"bufferView": view, "componentType": FLOAT, "count": data.len(), "type": kind});
        if N == 3 {
            let bound = |f: fn(f32, f32) -> f32| {
                (0..N)
                    .map(|k| data.iter().map(|v| v[k]).fold(data[0][k], f))
                    .collect::<Vec<_>>()
            };
            accessor["min"] = json!(bound(f32::min));
            accessor["max"] = json!(bound(f32::max));
        }
        self.accessor(accessor)
    }

    /// Unsigned integers of `component` width (u8/u16/u32) in their own view.
    fn integers(&mut self, component: u32, kind: &str, normalized: bool, data: &[u32]) -> usize {
        let bytes: Vec<u8> = data
            .iter()
            .flat_map(|&i| match component {
                U8 => vec![i as u8],
                U16 => (i as u16).to_le_bytes().to_vec(),
                _ => i.to_le_bytes().to_vec(),
            })
            .collect();
        let view = self.view(&bytes, None);
        let count = data.len() / if kind == "VEC2" { 2 } else { 1 };
        self.accessor(
            json!({"bufferView": view, "componentType": component, "count": count,
            "type": kind, "normalized": normalized}),
        )
    }

    fn indices(&mut self, component: u32, data: &[u32]) -> usize {
        self.integers(component, "SCALAR", false, data)
    }

    /// The JSON with buffer 0 as a base64 `data:` URI.
    fn gltf_json(&self) -> Value {
        let mut root = self.root.clone();
        root["buffers"] = json!([{"byteLength": self.bin.len(),
            "uri": format!("data:application/octet-stream;base64,{}", base64(&self.bin))}]);
        root
    }

    fn gltf(&self) -> Vec<u8> {
        serde_json::to_vec_pretty(&self.gltf_json()).unwrap()
    }

    /// A GLB: header, JSON chunk (space-padded), BIN chunk (zero-padded).
    fn glb(&self) -> Vec<u8> {
        let mut root = self.root.clone();
        root["buffers"] = json!([{"byteLength": self.bin.len()}]);
        let mut json = serde_json::to_vec(&root).unwrap();
        json.resize(json.len().next_multiple_of(4), b' ');
        let mut bin = self.bin.clone();
        bin.resize(bin.len().next_multiple_of(4), 0);
        let length = 12 + 8 + json.len() + 8 + bin.len();
        let mut glb = b"glTF".to_vec();
        for word in [2, length as u32, json.len() as u32, 0x4E4F_534A] {
            glb.extend(word.to_le_bytes());
        }
        glb.extend(json);
        glb.extend((bin.len() as u32).to_le_bytes());
        glb.extend(0x004E_4942u32.to_le_bytes());
        glb.extend(bin);
        glb
    }
}

const TRIANGLE: [[f32; 3]; 3] = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];

/// One textured triangle: accessors 0 POSITION, 1 NORMAL, 2 TEXCOORD_0, 3 indices (u16);
/// mesh "tri" with material "skin". No scene.
fn triangle() -> Doc {
    let mut doc = Doc::new();
    let position = doc.floats(&TRIANGLE);
    let normal = doc.floats(&[[0.0, 0.0, 1.0]; 3]);
    let uv = doc.floats(&[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]);
    let indices = doc.indices(U16, &[0, 1, 2]);
    doc.root["meshes"] = json!([{"name": "tri", "primitives": [{
        "attributes": {"POSITION": position, "NORMAL": normal, "TEXCOORD_0": uv},
        "indices": indices, "material": 0}]}]);
    doc.root["materials"] = json!([{"name": "skin", "pbrMetallicRoughness": {
        "baseColorFactor": [0.5, 0.25, 1.0, 1.0], "baseColorTexture": {"index": 0}}}]);
    doc.root["textures"] = json!([{"source": 0}]);
    doc.root["images"] = json!([{"name": "skin.png", "uri": "textures/skin.png"}]);
    doc
}

fn import(bytes: &[u8]) -> Imported {
    let imported = import_gltf(bytes, &ImportLimits::default())
        .unwrap_or_else(|e| panic!("{e}\n{}", String::from_utf8_lossy(bytes)));
    imported.mesh.validate().expect("importer output is valid");
    imported
}

fn error(bytes: &[u8]) -> ImportError {
    match import_gltf(bytes, &ImportLimits::default()) {
        Ok(_) => panic!("accepted {}", String::from_utf8_lossy(bytes)),
        Err(e) => e,
    }
}

fn points(mesh: &Mesh) -> Vec<[f64; 3]> {
    mesh.positions.iter().map(|p| [p.x, p.y, p.z]).collect()
}

fn assert_close(a: Point3<f64>, b: [f64; 3]) {
    assert!((a - Point3::from(b)).norm() < 1e-6, "{a} vs {b:?}");
}

#[test]
fn textured_triangle_from_gltf_json() {
    let imported = import(&triangle().gltf());
    let mesh = &imported.mesh;
    assert_eq!(points(mesh), TRIANGLE.map(|p| p.map(f64::from)));
    assert_eq!(mesh.triangles, [[0, 1, 2]]);
    assert_eq!(
        mesh.uvs.as_ref().unwrap(),
        &[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]
    );
    assert_eq!(mesh.normals.as_ref().unwrap(), &[Vector3::z(); 3]);
    assert_eq!(mesh.smoothing_groups, [1]);
    assert_eq!(mesh.parts.len(), 1);
    assert_eq!(
        (
            mesh.parts[0].name.as_str(),
            mesh.parts[0].triangles.clone(),
            mesh.parts[0].material
        ),
        ("tri.0", 0..1, Some(0))
    );
    assert_eq!(
        mesh.materials,
        [Material {
            name: "skin".into(),
            base_color: [0.5, 0.25, 1.0, 1.0],
            base_color_texture: Some("skin.png".into()),
            uv_transform: None,
        }]
    );
    assert_eq!(
        imported.objects,
        [SourceObject {
            name: "tri.0".into(),
            vertices: 3,
            triangles: 1,
            uvs: 3,
            normals: true,
            material: Some("skin".into()),
        }]
    );
    assert!(imported.warnings.is_empty(), "{:?}", imported.warnings);
}

#[test]
fn glb_and_gltf_import_the_same() {
    let doc = triangle();
    assert_eq!(import(&doc.glb()), import(&doc.gltf()));
    // An image without a name is named by its URI.
    let mut doc = triangle();
    doc.root["images"][0] = json!({"uri": "textures/skin.png"});
    let imported = import(&doc.glb());
    assert_eq!(
        imported.mesh.materials[0].base_color_texture.as_deref(),
        Some("textures/skin.png")
    );
}

#[test]
fn index_widths_and_non_indexed_primitives() {
    for component in [U8, U16, U32] {
        let mut doc = triangle();
        let indices = doc.indices(component, &[2, 1, 0]);
        doc.root["meshes"][0]["primitives"][0]["indices"] = json!(indices);
        assert_eq!(import(&doc.glb()).mesh.triangles, [[2, 1, 0]]);
    }
    let mut doc = triangle();
    doc.root["meshes"][0]["primitives"][0]
        .as_object_mut()
        .unwrap()
        .remove("indices");
    assert_eq!(import(&doc.glb()).mesh.triangles, [[0, 1, 2]]);
}

#[test]
fn strips_and_fans_are_converted_and_points_skipped() {
    let mut doc = Doc::new();
    let strip = doc.floats(&[
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [1.0, 1.0, 0.0],
    ]);
    let fan = doc.floats(&[
        [0.0, 0.0, 5.0],
        [1.0, 0.0, 5.0],
        [1.0, 1.0, 5.0],
        [0.0, 1.0, 5.0],
    ]);
    doc.root["meshes"] = json!([{"name": "m", "primitives": [
        {"attributes": {"POSITION": strip}, "mode": 5},
        {"attributes": {"POSITION": fan}, "mode": 6},
        {"attributes": {"POSITION": fan}, "mode": 0},
        {"attributes": {"POSITION": fan}, "mode": 1}]}]);
    let imported = import(&doc.gltf());
    let mesh = &imported.mesh;
    assert_eq!(mesh.triangles, [[0, 1, 2], [1, 3, 2], [5, 6, 4], [6, 7, 4]]);
    for t in 0..4 {
        assert!(mesh.face_normal(t).z > 0.0, "triangle {t} is flipped");
    }
    assert_eq!(mesh.parts.len(), 2);
    assert_eq!(imported.warnings.len(), 2, "{:?}", imported.warnings);
    assert!(imported.warnings[0].contains("meshes[0].primitives[2]: Points"));
    assert!(imported.warnings[1].contains("Lines"));
    // Without NORMAL the normals are recomputed.
    assert!(mesh.normals.as_ref().unwrap().iter().all(|n| n.z > 0.99));
}

#[test]
fn node_transforms_apply_to_positions_normals_and_deltas() {
    let mut doc = Doc::new();
    let position = doc.floats(&TRIANGLE);
    let normal = doc.floats(&[[1.0, 0.0, 0.0]; 3]);
    let delta = doc.floats(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]);
    doc.root["meshes"] = json!([{"name": "tri", "extras": {"targetNames": ["push"]},
        "primitives": [{"attributes": {"POSITION": position, "NORMAL": normal},
        "targets": [{"POSITION": delta}]}]}]);
    let (s, c) = (
        std::f32::consts::FRAC_PI_4.sin(),
        std::f32::consts::FRAC_PI_4.cos(),
    );
    doc.root["nodes"] = json!([
        {"translation": [10.0, 0.0, 0.0], "children": [1]},
        {"rotation": [0.0, 0.0, s, c], "scale": [2.0, 2.0, 2.0], "mesh": 0},
        {"matrix": [-1.0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1], "mesh": 0},
        {"mesh": 0}
    ]);
    // Node 3 is in no scene: not imported.
    doc.root["scenes"] = json!([{"nodes": [0, 2]}]);
    doc.root["scene"] = json!(0);
    let imported = import(&doc.glb());
    let mesh = &imported.mesh;
    assert_eq!(mesh.vertex_count(), 6);
    assert_eq!(mesh.positions.len(), 6);
    // Scale 2, rotate 90° about +Z, translate +10 x.
    assert_close(mesh.positions[0], [10.0, 0.0, 0.0]);
    assert_close(mesh.positions[1], [10.0, 2.0, 0.0]);
    assert_close(mesh.positions[2], [8.0, 0.0, 0.0]);
    let normals = mesh.normals.as_ref().unwrap();
    assert!((normals[0] - Vector3::y()).norm() < 1e-6, "{}", normals[0]);
    let push = &mesh.morph_targets[0];
    assert_eq!(push.name, "push");
    assert!((push.deltas[1] - Vector3::new(0.0, 2.0, 0.0)).norm() < 1e-6);
    // The mirrored instance: x negated, normals mirrored, winding flipped back so the
    // triangle still faces +Z as the original does.
    assert_close(mesh.positions[4], [-1.0, 0.0, 0.0]);
    assert!((normals[3] + Vector3::x()).norm() < 1e-6, "{}", normals[3]);
    assert_eq!(mesh.triangles[1], [3, 5, 4]);
    assert!(mesh.face_normal(1).z > 0.0);
    assert_eq!(
        mesh.parts
            .iter()
            .map(|p| p.name.as_str())
            .collect::<Vec<_>>(),
        ["tri.0", "tri.0"]
    );
}

#[test]
fn primitives_sharing_accessors_share_vertices_in_order() {
    let mut doc = Doc::new();
    let square = [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, 1.0, 0.0],
        [0.0, 1.0, 0.0],
    ];
    let position = doc.floats(&square);
    let uv = doc.floats(&[[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]]);
    let copy = doc.floats(&square);
    let first = doc.indices(U16, &[0, 1, 2]);
    let second = doc.indices(U16, &[0, 2, 3]);
    doc.root["meshes"] = json!([{"name": "head", "primitives": [
        {"attributes": {"POSITION": position, "TEXCOORD_0": uv}, "indices": second, "material": 1},
        {"attributes": {"POSITION": position, "TEXCOORD_0": uv}, "indices": first, "material": 0},
        {"attributes": {"POSITION": copy, "TEXCOORD_0": uv}, "indices": first}]}]);
    doc.root["materials"] = json!([{"name": "a"}, {"name": "b"}]);
    let imported = import(&doc.glb());
    let mesh = &imported.mesh;
    // The first two primitives share one run of 4 vertices, in accessor order; the third
    // has its own, welded back onto the same 4 positions.
    assert_eq!(mesh.vertex_count(), 8);
    assert_eq!(mesh.vertex_position, [0, 1, 2, 3, 0, 1, 2, 3]);
    assert_eq!(points(mesh), square.map(|p| p.map(f64::from)));
    assert_eq!(mesh.triangles, [[0, 2, 3], [0, 1, 2], [4, 5, 6]]);
    let parts: Vec<_> = mesh
        .parts
        .iter()
        .map(|p| (p.name.as_str(), p.triangles.clone(), p.material))
        .collect();
    assert_eq!(
        parts,
        [
            ("head.0", 0..1, Some(0)),
            ("head.1", 1..2, Some(1)),
            ("head.2", 2..3, None)
        ]
    );
    assert_eq!(mesh.materials[0].name, "b");
    assert_eq!(mesh.materials[1].name, "a");
    assert_eq!(
        mesh.materials[1].base_color, [1.0; 4],
        "glTF default factor"
    );
}

#[test]
fn uv_seams_weld_and_morph_deltas_come_from_the_first_copy() {
    let mut doc = Doc::new();
    let position = doc.floats(&[
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 1.0, 0.0],
        [1.0, -0.0, 0.0],
        [1.0, 1.0, 0.0],
    ]);
    let uv = doc.floats(&[[0.0, 0.0], [0.5, 0.0], [0.0, 1.0], [0.6, 0.0], [1.0, 1.0]]);
    let smile = doc.floats(&[
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [0.0, 0.0, 0.0],
        [2.0, 0.0, 0.0],
        [0.0, 0.0, 1.0],
    ]);
    let indices = doc.indices(U8, &[0, 1, 2, 3, 4, 2]);
    doc.root["meshes"] = json!([{"extras": {"targetNames": ["smile"]}, "primitives": [{
        "attributes": {"POSITION": position, "TEXCOORD_0": uv}, "indices": indices,
        "targets": [{"POSITION": smile}]}]}]);
    let imported = import(&doc.gltf());
    let mesh = &imported.mesh;
    assert_eq!(
        points(mesh),
        [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [1.0, 1.0, 0.0]
        ]
    );
    assert_eq!(mesh.vertex_position, [0, 1, 2, 1, 3]);
    assert_eq!(mesh.parts[0].name, "mesh0.0");
    let smile = &mesh.morph_targets[0];
    assert_eq!(smile.name, "smile");
    assert_eq!(
        smile.deltas,
        [
            Vector3::zeros(),
            Vector3::x(),
            Vector3::zeros(),
            Vector3::z()
        ]
    );
    assert_eq!(imported.warnings.len(), 1, "{:?}", imported.warnings);
    assert!(imported.warnings[0].contains("\"smile\": 1 render vertices disagree"));
}

#[test]
fn sparse_accessors_for_positions_and_morph_targets() {
    let mut doc = triangle();
    let indices = doc.view(&[2, 0], None);
    let values = doc.view(
        &[[0.0f32, 0.0, 1.0], [0.0, 2.0, 0.0]]
            .iter()
            .flatten()
            .flat_map(|f| f.to_le_bytes())
            .collect::<Vec<_>>(),
        None,
    );
    // POSITION: the triangle's vertex 2 replaced by (0, 0, 1) by a sparse substitution.
    doc.root["accessors"][0]["sparse"] = json!({"count": 1,
        "indices": {"bufferView": indices, "componentType": U8},
        "values": {"bufferView": values}});
    // A morph target with no buffer view: zeros, then vertex 2 ← (0,0,1), vertex 0 ← (0,2,0).
    let target = doc.accessor(json!({"componentType": FLOAT, "count": 3, "type": "VEC3",
        "sparse": {"count": 2, "indices": {"bufferView": indices, "componentType": U8},
                   "values": {"bufferView": values}}}));
    doc.root["meshes"][0]["primitives"][0]["targets"] = json!([{"POSITION": target}]);
    let imported = import(&doc.glb());
    let mesh = &imported.mesh;
    assert_eq!(mesh.positions[2], Point3::new(0.0, 0.0, 1.0));
    let target = &mesh.morph_targets[0];
    assert_eq!(target.name, "target0");
    assert_eq!(
        target.deltas,
        [Vector3::new(0.0, 2.0, 0.0), Vector3::zeros(), Vector3::z()]
    );
    assert!(imported.warnings[0].contains("1 morph targets but 0 extras.targetNames"));
}

#[test]
fn interleaved_views_and_normalized_texcoords() {
    let mut doc = triangle();
    // POSITION and NORMAL interleaved at a 24-byte stride.
    let bytes: Vec<u8> = TRIANGLE
        .iter()
        .flat_map(|p| {
            p.iter()
                .chain(&[0.0, 0.0, 1.0])
                .flat_map(|f| f.to_le_bytes())
                .collect::<Vec<_>>()
        })
        .collect();
    let view = doc.view(&bytes, Some(24));
    doc.root["accessors"][0]["bufferView"] = json!(view);
    doc.root["accessors"][1] = json!({"bufferView": view, "byteOffset": 12,
        "componentType": FLOAT, "count": 3, "type": "VEC3"});
    let expected = [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]];
    for (component, max) in [(U8, 255), (U16, 65535)] {
        let uv = doc.integers(component, "VEC2", true, &[max, 0, 0, max, 0, 0]);
        doc.root["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"] = json!(uv);
        let imported = import(&doc.gltf());
        assert_eq!(imported.mesh.uvs.as_ref().unwrap(), &expected);
        assert_eq!(points(&imported.mesh), TRIANGLE.map(|p| p.map(f64::from)));
        assert_eq!(imported.mesh.normals.as_ref().unwrap(), &[Vector3::z(); 3]);
    }
}

/// The MakeHuman head as a UV-split GLB (one render vertex per distinct v/vt corner), as
/// facefit writes heads: importing it welds the seams back onto the OBJ's 4558 positions.
#[test]
fn uv_split_real_head_welds_back_to_its_positions() {
    let bytes = std::fs::read(data("obj/makehuman_head_neck_cc0.obj")).unwrap();
    let obj = import_obj(&bytes, &ImportLimits::default()).unwrap().mesh;
    let mut doc = Doc::new();
    let expanded: Vec<[f32; 3]> = (0..obj.vertex_count() as u32)
        .map(|v| obj.vertex(v).coords.map(|c| c as f32).into())
        .collect();
    let position = doc.floats(&expanded);
    let uv = doc.floats(obj.uvs.as_ref().unwrap());
    let flat: Vec<u32> = obj.triangles.iter().flatten().copied().collect();
    let indices = doc.indices(U32, &flat);
    doc.root["meshes"] = json!([{"name": "head", "primitives": [{
        "attributes": {"POSITION": position, "TEXCOORD_0": uv}, "indices": indices}]}]);
    let gltf = import(&doc.glb()).mesh;
    assert_eq!(gltf.vertex_count(), 4755);
    assert_eq!(gltf.positions.len(), 4558);
    assert_eq!(gltf.triangles, obj.triangles);
    assert_eq!(gltf.uvs, obj.uvs);
    for v in 0..obj.vertex_count() as u32 {
        let same = |w: u32| obj.vertex_position[w as usize] == obj.vertex_position[v as usize];
        // Two render vertices share a glTF position exactly when they share an OBJ one.
        let gltf_same =
            |w: u32| gltf.vertex_position[w as usize] == gltf.vertex_position[v as usize];
        for w in [0, v.saturating_sub(1), (v + 1) % 4755] {
            assert_eq!(same(w), gltf_same(w), "render vertices {v}, {w}");
        }
        assert_close(
            gltf.vertex(v),
            obj.vertex(v).coords.map(|c| f64::from(c as f32)).into(),
        );
    }
}

fn data(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data")
        .join(path)
}

/// Whether an error kind is the expected one.
type KindCheck = fn(&ImportErrorKind) -> bool;

/// A change to a valid document's JSON that makes it invalid.
type Mutation = fn(&mut Value);

fn unsupported(k: &ImportErrorKind) -> bool {
    matches!(k, ImportErrorKind::Unsupported(_))
}
fn syntax(k: &ImportErrorKind) -> bool {
    matches!(k, ImportErrorKind::Syntax(_))
}
fn out_of_range(k: &ImportErrorKind) -> bool {
    matches!(k, ImportErrorKind::IndexOutOfRange { .. })
}
fn mismatch(k: &ImportErrorKind) -> bool {
    matches!(k, ImportErrorKind::CountMismatch { .. })
}
fn non_finite(k: &ImportErrorKind) -> bool {
    matches!(k, ImportErrorKind::NonFinite { .. })
}
fn too_large(k: &ImportErrorKind) -> bool {
    matches!(k, ImportErrorKind::TooLarge { .. })
}

#[test]
fn every_json_error_names_its_path() {
    let cases: &[(Mutation, &str, KindCheck)] = &[
        (
            |v| v["buffers"][0]["uri"] = json!("mesh.bin"),
            "buffers[0].uri",
            unsupported,
        ),
        (
            |v| v["buffers"][0]["uri"] = json!("data:application/octet-stream;base64,@@"),
            "buffers[0].uri",
            syntax,
        ),
        (
            |v| v["buffers"][0]["uri"] = json!("data:text/plain,abc"),
            "buffers[0].uri",
            unsupported,
        ),
        (
            |v| v["buffers"][0]["byteLength"] = json!(100_000),
            "buffers[0].byteLength",
            mismatch,
        ),
        (
            |v| v["accessors"][0]["count"] = json!(1000),
            "accessors[0].count",
            syntax,
        ),
        (
            |v| v["accessors"][0]["byteOffset"] = json!(4),
            "accessors[0].count",
            syntax,
        ),
        (
            |v| v["bufferViews"][0]["byteLength"] = json!(10_000),
            "bufferViews[0].byteLength",
            syntax,
        ),
        (
            |v| v["bufferViews"][0]["byteOffset"] = json!(u64::MAX),
            "bufferViews[0].byteLength",
            syntax,
        ),
        (
            |v| v["bufferViews"][0]["byteStride"] = json!(4),
            "bufferViews[0].byteStride",
            syntax,
        ),
        (
            |v| v["bufferViews"][0]["buffer"] = json!(3),
            "bufferViews[0].buffer",
            out_of_range,
        ),
        (
            |v| v["accessors"][0]["bufferView"] = json!(42),
            "accessors[0].bufferView",
            out_of_range,
        ),
        (
            |v| v["accessors"][0]["componentType"] = json!(U16),
            "accessors[0]",
            unsupported,
        ),
        (
            |v| v["accessors"][0]["type"] = json!("VEC2"),
            "accessors[0]",
            unsupported,
        ),
        (
            |v| v["accessors"][0]["componentType"] = json!(1234),
            "accessors[0]",
            syntax,
        ),
        (
            |v| v["accessors"][1]["count"] = json!(2),
            "accessors[1].count",
            mismatch,
        ),
        (
            |v| v["accessors"][3]["count"] = json!(2),
            "accessors[3].count",
            syntax,
        ),
        (
            |v| v["accessors"][3]["componentType"] = json!(FLOAT),
            "accessors[3]",
            unsupported,
        ),
        (
            |v| v["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = json!(99),
            "meshes[0].primitives[0].attributes.POSITION",
            out_of_range,
        ),
        (
            |v| v["meshes"][0]["primitives"][0]["attributes"]["TEXCOORD_0"] = json!(99),
            "meshes[0].primitives[0].attributes.TEXCOORD_0",
            out_of_range,
        ),
        (
            |v| v["meshes"][0]["primitives"][0]["indices"] = json!(99),
            "meshes[0].primitives[0].indices",
            out_of_range,
        ),
        (
            |v| {
                v["meshes"][0]["primitives"][0]["attributes"]
                    .as_object_mut()
                    .unwrap()
                    .remove("POSITION");
            },
            "meshes[0].primitives[0].attributes",
            syntax,
        ),
        (
            |v| v["meshes"][0]["primitives"][0]["mode"] = json!(9),
            "meshes[0].primitives[0].mode",
            syntax,
        ),
        (
            |v| v["meshes"][0]["primitives"][0]["material"] = json!(5),
            "meshes[0].primitives[0].material",
            out_of_range,
        ),
        (
            |v| v["materials"][0]["pbrMetallicRoughness"]["baseColorTexture"]["index"] = json!(7),
            "materials[0].pbrMetallicRoughness.baseColorTexture.index",
            out_of_range,
        ),
        (
            |v| v["textures"][0]["source"] = json!(7),
            "textures[0].source",
            out_of_range,
        ),
        (
            |v| v["materials"][0]["pbrMetallicRoughness"]["baseColorFactor"][0] = json!(1e39),
            "materials[0].pbrMetallicRoughness.baseColorFactor",
            non_finite,
        ),
        (|v| v["scene"] = json!(5), "scene", out_of_range),
        (
            |v| {
                v["scenes"] = json!([{"nodes": [0]}]);
                v["nodes"] = json!([{"children": [1]}, {"children": [0], "mesh": 0}]);
            },
            "nodes[1].children[0]",
            syntax,
        ),
        (
            |v| {
                v["scenes"] = json!([{"nodes": [0, 4]}]);
                v["nodes"] = json!([{"mesh": 0}]);
            },
            "scenes[0].nodes[1]",
            out_of_range,
        ),
        (
            |v| {
                v["scenes"] = json!([{"nodes": [0]}]);
                v["nodes"] = json!([{"mesh": 3}]);
            },
            "nodes[0].mesh",
            out_of_range,
        ),
        (
            |v| {
                v["scenes"] = json!([{"nodes": [0]}]);
                v["nodes"] = json!([{"mesh": 0, "scale": [1e39, 1, 1]}]);
            },
            "nodes[0]",
            non_finite,
        ),
        (
            |v| {
                v["scenes"] = json!([{"nodes": [0]}]);
                v["nodes"] = json!([{"mesh": 0, "rotation": [0, 0, 0, 0]}]);
            },
            "nodes[0]",
            non_finite,
        ),
        (
            |v| v["extensionsRequired"] = json!(["KHR_draco_mesh_compression"]),
            "extensionsRequired[0]",
            unsupported,
        ),
    ];
    for (mutate, path, kind) in cases {
        let mut v = triangle().gltf_json();
        mutate(&mut v);
        let err = error(&serde_json::to_vec(&v).unwrap());
        assert_eq!(err.format, "glTF");
        assert_eq!(err.location, Location::Path(path.to_string()), "{err}");
        assert!(kind(&err.kind), "{path}: {err}");
    }
}

#[test]
fn data_errors_name_the_accessor() {
    // An index beyond the 3 vertices.
    let mut doc = triangle();
    let bad = doc.indices(U16, &[0, 1, 3]);
    doc.root["meshes"][0]["primitives"][0]["indices"] = json!(bad);
    let err = error(&doc.glb());
    assert_eq!(err.location, Location::Path(format!("accessors[{bad}]")));
    assert_eq!(
        err.kind,
        ImportErrorKind::IndexOutOfRange {
            what: "vertex index",
            index: 3,
            count: 3
        }
    );
    // NaN and infinity in float data.
    for bad in [f32::NAN, f32::INFINITY] {
        let mut doc = triangle();
        let normal = doc.floats(&[[0.0, 0.0, 1.0], [0.0, bad, 1.0], [0.0, 0.0, 1.0]]);
        doc.root["meshes"][0]["primitives"][0]["attributes"]["NORMAL"] = json!(normal);
        let err = error(&doc.glb());
        assert_eq!(err.location, Location::Path(format!("accessors[{normal}]")));
        assert!(non_finite(&err.kind), "{err}");
    }
    // Finite data and finite node matrices whose product overflows f64.
    let mut doc = triangle();
    let far = doc.floats(&[[0.0, 0.0, 0.0], [1e30, 0.0, 0.0], [0.0, 1.0, 0.0]]);
    doc.root["meshes"][0]["primitives"][0]["attributes"]["POSITION"] = json!(far);
    let chain: Vec<Value> = (0..8)
        .map(|n| json!({"scale": [1e38, 1, 1], "children": [n + 1]}))
        .chain([json!({"mesh": 0})])
        .collect();
    doc.root["nodes"] = json!(chain);
    doc.root["scenes"] = json!([{"nodes": [0]}]);
    let err = error(&doc.glb());
    assert_eq!(err.location, Location::Path("nodes[8]".into()));
    assert_eq!(
        err.kind,
        ImportErrorKind::NonFinite {
            what: "transformed position"
        }
    );
    // A morph delta that the node's scale pushes beyond f32.
    let mut doc = triangle();
    let delta = doc.floats(&[[3e38, 0.0, 0.0]; 3]);
    doc.root["meshes"][0]["primitives"][0]["targets"] = json!([{"POSITION": delta}]);
    doc.root["nodes"] = json!([{"mesh": 0, "scale": [10, 1, 1]}]);
    doc.root["scenes"] = json!([{"nodes": [0]}]);
    let err = error(&doc.glb());
    assert_eq!(err.location, Location::Path("nodes[0]".into()));
    assert_eq!(
        err.kind,
        ImportErrorKind::NonFinite {
            what: "transformed morph delta"
        }
    );
    // Huge node scales still give unit normals; a zero scale leaves none to use.
    for (scale, recomputed) in [(1e38, false), (0.0, true)] {
        let mut doc = triangle();
        doc.root["nodes"] = json!([{"mesh": 0, "scale": [scale, scale, scale]}]);
        doc.root["scenes"] = json!([{"nodes": [0]}]);
        let imported = import(&doc.glb());
        let normals = imported.mesh.normals.as_ref().unwrap();
        assert!(normals.iter().all(|n| (n.norm() - 1.0).abs() < 1e-6));
        assert_eq!(
            imported.warnings.iter().any(|w| w.contains("recomputed")),
            recomputed
        );
    }
    // A sparse index beyond the accessor.
    let mut doc = triangle();
    let indices = doc.view(&[7], None);
    let values = doc.view(&[0; 12], None);
    doc.root["accessors"][0]["sparse"] = json!({"count": 1,
        "indices": {"bufferView": indices, "componentType": U8},
        "values": {"bufferView": values}});
    let err = error(&doc.glb());
    assert_eq!(
        err.location,
        Location::Path("accessors[0].sparse.indices".into())
    );
    assert!(out_of_range(&err.kind));
    // More sparse values than elements, and sparse values beyond their view.
    doc.root["accessors"][0]["sparse"]["count"] = json!(4);
    let err = error(&doc.glb());
    assert_eq!(
        err.location,
        Location::Path("accessors[0].sparse.count".into())
    );
    doc.root["accessors"][0]["sparse"]["count"] = json!(2);
    let err = error(&doc.glb());
    assert_eq!(
        err.location,
        Location::Path("accessors[0].sparse.indices.count".into())
    );
}

#[test]
fn text_errors_name_their_line_or_byte() {
    let err = error(b"{\n  \"asset\": {\"version\": \"2.0\"},\n  \"meshes\": [}\n");
    assert_eq!(err.location, Location::Line(3));
    assert!(syntax(&err.kind));

    let mut deep = b"{\"a\":".to_vec();
    deep.extend([b'['; 100]);
    let err = error(&deep);
    assert_eq!(err.location, Location::Byte(5 + 63), "{err}");
    assert!(too_large(&err.kind));

    let err = error(b"PK\x03\x04 not a glTF");
    assert_eq!(err.location, Location::Byte(0));
    assert!(matches!(err.kind, ImportErrorKind::BadMagic { .. }));

    let err = error(b"{\"asset\": {\"version\": \"2.0\"}}");
    assert_eq!(
        err,
        ImportError::new("glTF", Location::File, ImportErrorKind::Empty)
    );
}

#[test]
fn glb_structure_errors_name_their_byte() {
    let glb = triangle().glb();
    let with = |at: usize, word: u32| {
        let mut glb = glb.clone();
        glb[at..at + 4].copy_from_slice(&word.to_le_bytes());
        glb
    };
    let cases: Vec<(Vec<u8>, usize, KindCheck)> = vec![
        (with(4, 1), 4, unsupported),
        (with(8, glb.len() as u32 + 1), 8, |k| {
            matches!(k, ImportErrorKind::Truncated { .. })
        }),
        (with(8, 8), 8, |k| {
            matches!(k, ImportErrorKind::Truncated { .. })
        }),
        (with(12, u32::MAX), 12, |k| {
            matches!(k, ImportErrorKind::Truncated { .. })
        }),
        (with(16, 0x004E_4942), 12, syntax),
        (glb[..10].to_vec(), 8, |k| {
            matches!(k, ImportErrorKind::Truncated { .. })
        }),
        (glb[..6].to_vec(), 4, |k| {
            matches!(k, ImportErrorKind::Truncated { .. })
        }),
    ];
    for (bytes, at, kind) in cases {
        let err = error(&bytes);
        assert_eq!(err.location, Location::Byte(at), "{err}");
        assert!(kind(&err.kind), "{err}");
    }
    // A truncated GLB whose header length is patched to match: the BIN chunk overruns.
    let mut cut = glb[..glb.len() - 8].to_vec();
    let n = cut.len() as u32;
    cut[8..12].copy_from_slice(&n.to_le_bytes());
    let json_length = u32::from_le_bytes(glb[12..16].try_into().unwrap()) as usize;
    let err = error(&cut);
    assert_eq!(err.location, Location::Byte(20 + json_length));

    // A GLB without its BIN chunk: the buffer has no data.
    let mut no_bin = glb[..20 + json_length].to_vec();
    let n = no_bin.len() as u32;
    no_bin[8..12].copy_from_slice(&n.to_le_bytes());
    let err = error(&no_bin);
    assert_eq!(err.location, Location::Path("buffers[0]".into()));

    // Trailing bytes after the declared length are ignored with a warning.
    let mut trailing = glb.clone();
    trailing.extend([0; 8]);
    let imported = import(&trailing);
    assert!(imported.warnings[0].contains("8 bytes after"));
}

#[test]
fn limits_refuse_absurd_counts_before_allocating() {
    // Accessors without views claim 10^12 elements: refused on the count alone.
    let mut v = triangle().gltf_json();
    v["accessors"][0] =
        json!({"componentType": FLOAT, "count": 1_000_000_000_000u64, "type": "VEC3"});
    let err = error(&serde_json::to_vec(&v).unwrap());
    assert_eq!(err.location, Location::Path("accessors[0].count".into()));
    assert!(matches!(
        err.kind,
        ImportErrorKind::TooLarge {
            what: "vertices",
            ..
        }
    ));

    let mut v = triangle().gltf_json();
    v["accessors"][3] =
        json!({"componentType": U32, "count": 1_000_000_000_000u64, "type": "SCALAR"});
    let err = error(&serde_json::to_vec(&v).unwrap());
    assert_eq!(err.location, Location::Path("accessors[3].count".into()));
    assert!(matches!(
        err.kind,
        ImportErrorKind::TooLarge {
            what: "triangles",
            ..
        }
    ));

    // Many morph targets over the same accessor: capped by the delta budget.
    let mut v = triangle().gltf_json();
    v["meshes"][0]["primitives"][0]["targets"] = json!(vec![json!({"POSITION": 0}); 2000]);
    let bytes = serde_json::to_vec(&v).unwrap();
    let limits = ImportLimits {
        max_bytes: 60_000,
        ..ImportLimits::default()
    };
    let err = import_gltf(&bytes, &limits).unwrap_err();
    assert_eq!(
        err.location,
        Location::Path("meshes[0].primitives[0].targets".into())
    );
    assert!(matches!(
        err.kind,
        ImportErrorKind::TooLarge {
            what: "morph target deltas",
            ..
        }
    ));

    let limits = ImportLimits {
        max_bytes: 100,
        ..ImportLimits::default()
    };
    let err = import_gltf(&triangle().glb(), &limits).unwrap_err();
    assert_eq!(err.location, Location::File);
    assert!(too_large(&err.kind));

    let limits = ImportLimits {
        max_vertices: 2,
        ..ImportLimits::default()
    };
    let err = import_gltf(&triangle().glb(), &limits).unwrap_err();
    assert_eq!(err.location, Location::Path("accessors[0].count".into()));
}

/// A document touching most features: shared accessors, interleaving, every index width,
/// sparse data, morph targets, a node tree, strips and a skipped points primitive.
fn kitchen_sink() -> Doc {
    let mut doc = Doc::new();
    let square = [
        [0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0],
        [1.0, 1.0, 0.0],
        [0.0, 1.0, 0.0],
    ];
    let position = doc.floats(&square);
    let interleaved: Vec<u8> = square
        .iter()
        .flat_map(|p| {
            p.iter()
                .chain(&[0.0, 0.0, 1.0])
                .flat_map(|f| f.to_le_bytes())
                .collect::<Vec<_>>()
        })
        .collect();
    let view = doc.view(&interleaved, Some(24));
    let normal = doc.accessor(json!({"bufferView": view, "byteOffset": 12,
        "componentType": FLOAT, "count": 4, "type": "VEC3"}));
    let uv = doc.integers(U16, "VEC2", true, &[0, 0, 65535, 0, 65535, 65535, 0, 65535]);
    let smile = doc.floats(&[[0.0, 0.1, 0.0]; 4]);
    let sparse_indices = doc.view(&[3], None);
    let sparse_values = doc.view(&[0u8; 12], None);
    let blink = doc.accessor(json!({"componentType": FLOAT, "count": 4, "type": "VEC3",
        "sparse": {"count": 1, "indices": {"bufferView": sparse_indices, "componentType": U8},
        "values": {"bufferView": sparse_values}}}));
    let first = doc.indices(U8, &[0, 1, 2]);
    let second = doc.indices(U16, &[0, 2, 3]);
    let strip = doc.indices(U32, &[0, 1, 3, 2]);
    let attributes = json!({"POSITION": position, "NORMAL": normal, "TEXCOORD_0": uv});
    let targets = json!([{"POSITION": smile}, {"POSITION": blink}]);
    doc.root["meshes"] = json!([
        {"name": "head", "extras": {"targetNames": ["smile", "blink"]}, "primitives": [
            {"attributes": attributes, "indices": first, "material": 0, "targets": targets},
            {"attributes": attributes, "indices": second, "material": 1, "targets": targets}]},
        {"name": "strip", "primitives": [
            {"attributes": {"POSITION": position}, "indices": strip, "mode": 5},
            {"attributes": {"POSITION": position}, "mode": 0}]}
    ]);
    doc.root["materials"] = json!([
        {"name": "skin", "pbrMetallicRoughness": {"baseColorFactor": [0.9, 0.7, 0.6, 1.0],
            "baseColorTexture": {"index": 0}}},
        {"name": "eyes"}
    ]);
    doc.root["textures"] = json!([{"source": 0}]);
    doc.root["images"] = json!([{"uri": "skin.png"}]);
    doc.root["nodes"] = json!([
        {"name": "root", "translation": [0.0, 1.6, 0.0], "children": [1, 2]},
        {"name": "head", "mesh": 0, "rotation": [0.0, FRAC_1_SQRT_2, 0.0, FRAC_1_SQRT_2]},
        {"name": "strip", "mesh": 1, "matrix": [0.01, 0, 0, 0, 0, 0.01, 0, 0, 0, 0, 0.01, 0, 0, 0, 0, 1]}
    ]);
    doc.root["scenes"] = json!([{"nodes": [0]}]);
    doc.root["scene"] = json!(0);
    doc
}

#[test]
fn kitchen_sink_imports_every_feature() {
    let doc = kitchen_sink();
    let imported = import(&doc.glb());
    assert_eq!(imported, import(&doc.gltf()));
    let mesh = &imported.mesh;
    assert_eq!(mesh.vertex_count(), 8);
    assert_eq!(mesh.triangles.len(), 4);
    assert_eq!(
        mesh.parts
            .iter()
            .map(|p| p.name.as_str())
            .collect::<Vec<_>>(),
        ["head.0", "head.1", "strip.0"]
    );
    assert_eq!(
        mesh.morph_targets
            .iter()
            .map(|t| t.name.as_str())
            .collect::<Vec<_>>(),
        ["smile", "blink"]
    );
    // Rotated 90° about +Y and lifted 1.6: (1, 0, 0) → (0, 1.6, −1).
    assert_close(mesh.positions[1], [0.0, 1.6, -1.0]);
    assert!(imported.warnings.iter().any(|w| w.contains("Points")));
}

/// The kitchen sink as fuzz seeds and mutation inputs; `FACEFIT_BLESS=1` rewrites them.
#[test]
fn seed_files_match_the_builder() {
    let doc = kitchen_sink();
    for (name, bytes) in [
        ("kitchen_sink.glb", doc.glb()),
        ("kitchen_sink.gltf", doc.gltf()),
    ] {
        let path = data("gltf").join(name);
        if std::env::var_os("FACEFIT_BLESS").is_some() {
            std::fs::write(&path, &bytes).unwrap();
        }
        let stored = std::fs::read(&path).unwrap_or_default();
        assert!(
            stored == bytes,
            "{path:?} is stale: rerun with FACEFIT_BLESS=1"
        );
    }
}

/// Inputs the fuzzer found problems with: each must import or fail cleanly.
#[test]
fn fuzz_regressions_do_not_panic() {
    let Ok(dir) = std::fs::read_dir(data("gltf-regressions")) else {
        return;
    };
    for entry in dir {
        let path = entry.unwrap().path();
        survives(&std::fs::read(&path).unwrap());
    }
}

/// Imports mutated input: any result is fine except a panic or an invalid mesh.
fn survives(bytes: &[u8]) {
    if let Ok(imported) = import_gltf(bytes, &ImportLimits::default()) {
        imported.mesh.validate().unwrap();
    }
}

fn seed(name: &str) -> &'static [u8] {
    static GLB: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    static GLTF: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    let cell = if name.ends_with(".glb") { &GLB } else { &GLTF };
    cell.get_or_init(|| std::fs::read(data("gltf").join(name)).unwrap())
}

/// Every number-valued field path in a JSON value.
fn number_paths(value: &Value, path: &mut Vec<Value>, out: &mut Vec<Vec<Value>>) {
    match value {
        Value::Number(_) => out.push(path.clone()),
        Value::Array(items) => {
            for (i, item) in items.iter().enumerate() {
                path.push(json!(i));
                number_paths(item, path, out);
                path.pop();
            }
        }
        Value::Object(map) => {
            for (key, item) in map {
                path.push(json!(key));
                number_paths(item, path, out);
                path.pop();
            }
        }
        _ => {}
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn truncated_glb_never_panics(cut in 0usize..4096) {
        let glb = seed("kitchen_sink.glb");
        survives(&glb[..cut.min(glb.len())]);
    }

    #[test]
    fn flipped_glb_bytes_never_panic(flips in prop::collection::vec((0usize..4096, any::<u8>()), 1..8)) {
        let mut glb = seed("kitchen_sink.glb").to_vec();
        for (at, value) in flips {
            let n = glb.len();
            glb[at % n] = value;
        }
        survives(&glb);
    }

    #[test]
    fn huge_and_odd_numbers_in_the_json_never_panic(
        pick in any::<prop::sample::Index>(),
        number in prop::sample::select(vec![
            json!(0), json!(1), json!(3), json!(255), json!(65_535), json!(4_294_967_295u64),
            json!(4_294_967_296u64), json!(1u64 << 53), json!(u64::MAX), json!(-1), json!(0.5),
            json!(1e39), json!(5120), json!(5121), json!(5122), json!(5123), json!(5125), json!(5126),
        ]),
    ) {
        let mut value: Value = serde_json::from_slice(seed("kitchen_sink.gltf")).unwrap();
        let mut paths = Vec::new();
        number_paths(&value, &mut Vec::new(), &mut paths);
        let path = &paths[pick.index(paths.len())];
        let mut slot = &mut value;
        for key in path {
            slot = match key {
                Value::String(k) => &mut slot[k.as_str()],
                _ => &mut slot[key.as_u64().unwrap() as usize],
            };
        }
        *slot = number;
        survives(&serde_json::to_vec(&value).unwrap());
    }
}

/// Accessors without a buffer view have no bytes behind their count: a few hundred bytes
/// of JSON asking for millions of zero-filled vertices are refused before allocating.
#[test]
fn tiny_file_with_huge_viewless_accessors_is_refused() {
    let doc = serde_json::json!({
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0}, "targets": [{"POSITION": 1}]}]}],
        "accessors": [
            {"componentType": 5126, "count": 5_000_000, "type": "VEC3", "min": [0, 0, 0], "max": [0, 0, 0]},
            {"componentType": 5126, "count": 5_000_000, "type": "VEC3"}
        ]
    });
    let bytes = serde_json::to_vec(&doc).unwrap();
    let err = facefit_core::gltf::import_gltf(&bytes, &Default::default()).unwrap_err();
    assert!(
        matches!(err.kind, facefit_core::ImportErrorKind::TooLarge { .. }),
        "{err}"
    );
    assert_eq!(
        err.location,
        facefit_core::Location::Path("accessors[0].count".into())
    );
}
