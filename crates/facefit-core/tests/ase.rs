//! ASE importer tests: the real files in `tests/data/ase`, hand-written files for each
//! rule of `docs/SPEC.md` §1, line-numbered errors, and mutation tests (truncation,
//! byte flips and insertions, huge counts, deep nesting) that must never panic.

use std::path::Path;
use std::sync::LazyLock;

use facefit_core::ase::{AseScene, import_ase, parse_ase};
use facefit_core::{ImportError, ImportErrorKind, ImportLimits, Imported, Location};
use nalgebra::{Point3, Vector3};
use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::Config;

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/ase/");
const REGRESSIONS: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../tests/data/ase-regressions/"
);

/// The real files that must import, and the invalid one.
const VALID: [&str; 6] = [
    "01_assimp_ThreeCubesGreen.ASE",
    "02_assimp_ThreeCubesGreen_UTF16LE.ASE",
    "03_assimp_anim2.ASE",
    "04_assimp_UVTransform_ScaleOffsetRotateMirror.ase",
    "05_assimp_MotionCaptureROM.ase",
    "07_assimp_nonbsd_Rifle_AC3D.ase",
];
const INVALID_UV_INDEX: &str = "06_assimp_invalid_InvalidUVIndex.ase";

fn read(name: &str) -> Vec<u8> {
    let path = Path::new(DATA).join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn import(text: &str) -> Result<Imported, ImportError> {
    import_ase(text.as_bytes(), &ImportLimits::default())
}

fn scene(text: &str) -> AseScene {
    parse_ase(text.as_bytes(), &ImportLimits::default()).unwrap_or_else(|e| panic!("{e}"))
}

fn err(text: &str) -> ImportError {
    match import(text) {
        Ok(_) => panic!("imported, but an error was expected"),
        Err(e) => e,
    }
}

/// 1-based line of the first line of `text` containing `needle`.
fn line_of(text: &str, needle: &str) -> usize {
    1 + text
        .lines()
        .position(|l| l.contains(needle))
        .unwrap_or_else(|| panic!("{needle:?} not in text"))
}

/// The text of a real file (UTF-16 decoded by hand, independently of the importer).
fn text_of(bytes: &[u8]) -> String {
    match bytes {
        [0xFF, 0xFE, rest @ ..] => {
            let units: Vec<u16> = rest
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .collect();
            String::from_utf16(&units).unwrap()
        }
        _ => String::from_utf8(bytes.to_vec()).unwrap(),
    }
}

/// Per-object counts by a plain line scan, independent of the importer: name, and the
/// number of `*MESH_VERTEX `, `*MESH_FACE `, `*MESH_TVERT ` lines, and whether the object
/// has `*MESH_NORMALS`. Only objects with a `*MESH {` are listed.
fn scan_objects(text: &str) -> Vec<(String, usize, usize, usize, bool)> {
    assert!(
        !text.contains("*MESH_ANIMATION"),
        "the scan does not skip animation"
    );
    let mut objects = Vec::new();
    let mut current: Option<(String, usize, usize, usize, bool, bool)> = None;
    for line in text.lines() {
        let line = line.trim_start();
        if line.starts_with("*GEOMOBJECT") || line.starts_with("*HELPEROBJECT") {
            objects.extend(current.take().filter(|o| o.5));
            if line.starts_with("*GEOMOBJECT") {
                current = Some((String::new(), 0, 0, 0, false, false));
            }
            continue;
        }
        let Some(o) = current.as_mut() else { continue };
        if let Some(name) = line.strip_prefix("*NODE_NAME ")
            && o.0.is_empty()
        {
            o.0 = name.trim().trim_matches('"').to_string();
        }
        o.1 += usize::from(line.starts_with("*MESH_VERTEX "));
        o.2 += usize::from(line.starts_with("*MESH_FACE "));
        o.3 += usize::from(line.starts_with("*MESH_TVERT "));
        o.4 |= line.starts_with("*MESH_NORMALS");
        o.5 |= line.starts_with("*MESH {");
    }
    objects.extend(current.filter(|o| o.5));
    objects
        .into_iter()
        .map(|(n, v, f, t, normals, _)| (n, v, f, t, normals))
        .collect()
}

#[test]
fn real_files_import_with_the_counts_the_files_list() {
    for name in VALID {
        let bytes = read(name);
        let imported =
            import_ase(&bytes, &ImportLimits::default()).unwrap_or_else(|e| panic!("{name}: {e}"));
        let expected = scan_objects(&text_of(&bytes));
        let got: Vec<_> = imported
            .objects
            .iter()
            .map(|o| (o.name.clone(), o.vertices, o.triangles, o.uvs, o.normals))
            .collect();
        assert_eq!(got, expected, "{name}");

        let mesh = &imported.mesh;
        let stats = mesh.validate().unwrap();
        assert_eq!(stats.positions, expected.iter().map(|o| o.1).sum::<usize>());
        assert_eq!(stats.triangles, expected.iter().map(|o| o.2).sum::<usize>());
        assert!(stats.vertices >= stats.positions.min(1), "{name}");
        assert_eq!(
            mesh.uvs.is_some(),
            expected.iter().any(|o| o.3 > 0),
            "{name}"
        );
        assert!(mesh.normals.is_some());
    }
}

#[test]
fn real_file_counts_verified_by_hand() {
    let counts = |name: &str| {
        let imported = import_ase(&read(name), &ImportLimits::default()).unwrap();
        let totals = imported.objects.iter().fold((0, 0, 0), |(v, f, t), o| {
            (v + o.vertices, f + o.triangles, t + o.uvs)
        });
        (imported.objects.len(), totals)
    };
    // Numbers checked with grep on the files.
    assert_eq!(counts(VALID[0]), (3, (24, 36, 0)));
    assert_eq!(counts(VALID[1]), (3, (24, 36, 0)));
    assert_eq!(counts(VALID[2]), (2, (16, 24, 24)));
    assert_eq!(counts(VALID[3]), (1, (25, 32, 35)));
    assert_eq!(counts(VALID[4]), (26, (1057, 2016, 0)));
    assert_eq!(counts(VALID[5]), (1, (236, 366, 1098)));
}

#[test]
fn utf16_file_imports_like_its_utf8_original() {
    let utf8 = import_ase(&read(VALID[0]), &ImportLimits::default()).unwrap();
    let utf16 = import_ase(&read(VALID[1]), &ImportLimits::default()).unwrap();
    assert_eq!(utf8, utf16);
}

#[test]
fn three_cubes_have_one_part_each_with_the_referenced_material() {
    let imported = import_ase(&read(VALID[0]), &ImportLimits::default()).unwrap();
    let mesh = &imported.mesh;
    let materials: Vec<_> = imported
        .objects
        .iter()
        .map(|o| o.material.clone())
        .collect();
    let names = ["02 - Default", "03 - Default", "01 - Default"];
    assert_eq!(materials, names.map(|n| Some(n.to_string())));
    assert_eq!(mesh.parts.len(), 3);
    for (part, name) in mesh.parts.iter().zip(names) {
        assert_eq!(part.triangles.len(), 12);
        assert_eq!(mesh.materials[part.material.unwrap()].name, name);
    }
    // Each cube face has its own smoothing group: 6 faces × 4 corners per cube.
    assert_eq!(mesh.vertex_count(), 3 * 24);
}

#[test]
fn invalid_uv_index_is_reported_at_its_tface_line() {
    let bytes = read(INVALID_UV_INDEX);
    let e = import_ase(&bytes, &ImportLimits::default()).unwrap_err();
    let line = line_of(&text_of(&bytes), "*MESH_TFACE 0");
    assert_eq!(line, 35);
    assert_eq!(e.location, Location::Line(line));
    assert_eq!(
        e.kind,
        ImportErrorKind::IndexOutOfRange {
            what: "texture vertex",
            index: 7,
            count: 3
        }
    );
    let message = e.to_string();
    assert!(
        message.contains("line 35") && message.contains("texture vertex"),
        "{message}"
    );
}

#[test]
fn motion_capture_file_is_fast_enough() {
    // A sanity bound for the dev profile; the release figure is far lower.
    let bytes = read(VALID[4]);
    let start = std::time::Instant::now();
    import_ase(&bytes, &ImportLimits::default()).unwrap();
    let elapsed = start.elapsed();
    assert!(elapsed.as_millis() < 1000, "{elapsed:?}");
}

/// One triangle in the Max XY plane at z = 5, counter-clockwise seen from +Z; vertices
/// listed out of index order. Normal +Z in Max, so +Y after conversion.
const TRIANGLE: &str = "*3DSMAX_ASCIIEXPORT\t200
*GEOMOBJECT {
\t*NODE_NAME \"Tri\"
\t*NODE_TM {
\t\t*NODE_NAME \"Tri\"
\t\t*TM_ROW0 1.0000\t0.0000\t0.0000
\t\t*TM_ROW1 0.0000\t1.0000\t0.0000
\t\t*TM_ROW2 0.0000\t0.0000\t1.0000
\t\t*TM_ROW3 2.0000\t3.0000\t4.0000
\t}
\t*MESH {
\t\t*TIMEVALUE 0
\t\t*MESH_NUMVERTEX 3
\t\t*MESH_NUMFACES 1
\t\t*MESH_VERTEX_LIST {
\t\t\t*MESH_VERTEX    0\t0.0000\t0.0000\t5.0000
\t\t\t*MESH_VERTEX    2\t0.0000\t1.0000\t5.0000
\t\t\t*MESH_VERTEX    1\t1.0000\t0.0000\t5.0000
\t\t}
\t\t*MESH_FACE_LIST {
\t\t\t*MESH_FACE    0:    A:    0 B:    1 C:    2 AB:    1 BC:    1 CA:    1\t *MESH_SMOOTHING 1 \t*MESH_MTLID 0
\t\t}
\t\t*MESH_NUMTVERTEX 3
\t\t*MESH_TVERTLIST {
\t\t\t*MESH_TVERT 0\t0.0000\t0.0000\t0.0000
\t\t\t*MESH_TVERT 1\t1.0000\t0.2500\t0.0000
\t\t\t*MESH_TVERT 2\t0.0000\t1.0000\t0.0000
\t\t}
\t\t*MESH_NUMTVFACES 1
\t\t*MESH_TFACELIST {
\t\t\t*MESH_TFACE 0\t0\t1\t2
\t\t}
\t}
}
";

#[test]
fn axes_become_y_up_and_v_is_flipped() {
    let scene = scene(TRIANGLE);
    let mesh = &scene.imported.mesh;
    // Written-index order, (x, y, z) → (x, z, −y).
    assert_eq!(
        mesh.positions,
        vec![
            Point3::new(0.0, 5.0, 0.0),
            Point3::new(1.0, 5.0, 0.0),
            Point3::new(0.0, 5.0, -1.0),
        ]
    );
    assert_eq!(mesh.triangles, vec![[0, 1, 2]]);
    assert_eq!(mesh.vertex_position, vec![0, 1, 2]);
    assert_eq!(mesh.uvs, Some(vec![[0.0, 1.0], [1.0, 0.75], [0.0, 0.0]]));
    // The winding is kept, so the face still faces the old +Z, now +Y.
    assert!(mesh.face_normal(0).normalize().dot(&Vector3::y()) > 0.999);
    for n in mesh.normals.as_ref().unwrap() {
        assert!((n - Vector3::y()).norm() < 1e-6, "{n:?}");
    }
    // NODE_TM is metadata: its pivot converted the same way.
    let tm = scene.objects[0].node_tm.unwrap();
    assert_eq!(tm.pivot(), Point3::new(2.0, 4.0, -3.0));
    let world = tm.world_from_local();
    let p = world.transform_point(&Point3::new(0.0, 1.0, 0.0));
    assert_eq!(p, Point3::new(2.0, 4.0, -4.0));
}

/// Two triangles sharing the edge 0–2 of a unit square, smoothing group 1. With
/// `SEAM`, face 1 uses texture vertex 4 at position 0 instead of texture vertex 0.
const QUAD: &str = "*3DSMAX_ASCIIEXPORT\t200
*COMMENT \"AsciiExport Version  2,00\"
*GEOMOBJECT {
\t*NODE_NAME \"Quad\"
\t*MESH {
\t\t*TIMEVALUE 0
\t\t*MESH_NUMVERTEX 4
\t\t*MESH_NUMFACES 2
\t\t*MESH_VERTEX_LIST {
\t\t\t*MESH_VERTEX    0\t0.0000\t0.0000\t0.0000
\t\t\t*MESH_VERTEX    1\t1.0000\t0.0000\t0.0000
\t\t\t*MESH_VERTEX    2\t1.0000\t1.0000\t0.0000
\t\t\t*MESH_VERTEX    3\t0.0000\t1.0000\t0.0000
\t\t}
\t\t*MESH_FACE_LIST {
\t\t\t*MESH_FACE    0:    A:    0 B:    1 C:    2 AB:    1 BC:    1 CA:    0\t *MESH_SMOOTHING 1 \t*MESH_MTLID 0
\t\t\t*MESH_FACE    1:    A:    0 B:    2 C:    3 AB:    1 BC:    1 CA:    0\t *MESH_SMOOTHING 1 \t*MESH_MTLID 0
\t\t}
\t\t*MESH_NUMTVERTEX 5
\t\t*MESH_TVERTLIST {
\t\t\t*MESH_TVERT 0\t0.0000\t0.0000\t0.0000
\t\t\t*MESH_TVERT 1\t1.0000\t0.0000\t0.0000
\t\t\t*MESH_TVERT 2\t1.0000\t1.0000\t0.0000
\t\t\t*MESH_TVERT 3\t0.0000\t1.0000\t0.0000
\t\t\t*MESH_TVERT 4\t0.5000\t0.5000\t0.0000
\t\t}
\t\t*MESH_NUMTVFACES 2
\t\t*MESH_TFACELIST {
\t\t\t*MESH_TFACE 0\t0\t1\t2
\t\t\t*MESH_TFACE 1\t0\t2\t3
\t\t}
\t}
}
";

const SEAM: (&str, &str) = ("*MESH_TFACE 1\t0\t2\t3", "*MESH_TFACE 1\t4\t2\t3");

#[test]
fn shared_corners_share_render_vertices() {
    let mesh = import(QUAD).unwrap().mesh;
    assert_eq!(mesh.vertex_count(), 4);
    assert_eq!(mesh.triangles, vec![[0, 1, 2], [0, 2, 3]]);
}

#[test]
fn a_uv_seam_splits_a_position_into_two_render_vertices() {
    let mesh = import(&QUAD.replace(SEAM.0, SEAM.1)).unwrap().mesh;
    assert_eq!(mesh.positions.len(), 4);
    assert_eq!(mesh.vertex_count(), 5);
    let copies: Vec<usize> = (0..mesh.vertex_count())
        .filter(|&v| mesh.vertex_position[v] == 0)
        .collect();
    assert_eq!(copies.len(), 2);
    let uvs = mesh.uvs.as_ref().unwrap();
    assert_eq!(uvs[copies[0]], [0.0, 1.0]);
    assert_eq!(uvs[copies[1]], [0.5, 0.5]);
    // Same position and smoothing group: the split copies get the same normal.
    let normals = mesh.normals.as_ref().unwrap();
    assert!((normals[copies[0]] - normals[copies[1]]).norm() < 1e-6);
}

/// A 2-unit cube centred on the origin (Max frame), two triangles per side,
/// counter-clockwise from outside; `group(side)` gives each side's smoothing text.
fn cube(group: impl Fn(usize) -> String) -> String {
    let corners: Vec<[i32; 3]> = (0..8)
        .map(|i| [i & 1, (i >> 1) & 1, (i >> 2) & 1].map(|c| 2 * c - 1))
        .collect();
    let sides = [
        [0, 2, 3, 1],
        [4, 5, 7, 6],
        [0, 1, 5, 4],
        [2, 6, 7, 3],
        [0, 4, 6, 2],
        [1, 3, 7, 5],
    ];
    let mut text = String::from(
        "*3DSMAX_ASCIIEXPORT 200\n*GEOMOBJECT {\n*NODE_NAME \"Cube\"\n*MESH {\n\
         *MESH_NUMVERTEX 8\n*MESH_NUMFACES 12\n*MESH_VERTEX_LIST {\n",
    );
    for (i, [x, y, z]) in corners.iter().enumerate() {
        text += &format!("*MESH_VERTEX {i} {x} {y} {z}\n");
    }
    text += "}\n*MESH_FACE_LIST {\n";
    for (s, [a, b, c, d]) in sides.iter().enumerate() {
        for (k, [p, q, r]) in [[a, b, c], [a, c, d]].iter().enumerate() {
            text += &format!(
                "*MESH_FACE {}: A: {p} B: {q} C: {r} AB: 1 BC: 1 CA: 0 *MESH_SMOOTHING {} *MESH_MTLID 0\n",
                2 * s + k,
                group(s)
            );
        }
    }
    text + "}\n}\n}\n"
}

#[test]
fn a_faceted_cube_gets_flat_normals_and_split_corners() {
    let mesh = import(&cube(|side| (side + 1).to_string())).unwrap().mesh;
    assert_eq!(mesh.positions.len(), 8);
    assert_eq!(mesh.vertex_count(), 24);
    assert_eq!(mesh.smoothing_groups[0], 1);
    assert_eq!(mesh.smoothing_groups[11], 1 << 5);
    for (v, n) in mesh.normals.as_ref().unwrap().iter().enumerate() {
        let n = n.cast::<f64>();
        assert_eq!(n.iter().filter(|c| c.abs() > 1e-6).count(), 1, "{n:?}");
        assert!(n.dot(&mesh.vertex(v as u32).coords) > 0.0, "outward");
    }
}

#[test]
fn a_smooth_cube_gets_corner_normals_along_the_diagonals() {
    let mesh = import(&cube(|_| "1".to_string())).unwrap().mesh;
    assert_eq!(mesh.vertex_count(), 8);
    for (v, n) in mesh.normals.as_ref().unwrap().iter().enumerate() {
        let diagonal = mesh.vertex(v as u32).coords.normalize();
        assert!(n.cast::<f64>().dot(&diagonal) > 0.9, "{n:?}");
    }
}

#[test]
fn smoothing_groups_are_one_based_bits_and_may_be_empty() {
    let masks = |text: &str| import(text).unwrap().mesh.smoothing_groups;
    let groups = |a: &str, b: &str| {
        let [head, between, tail]: [&str; 3] = QUAD
            .splitn(3, "*MESH_SMOOTHING 1")
            .collect::<Vec<_>>()
            .try_into()
            .unwrap();
        format!("{head}*MESH_SMOOTHING {a}{between}*MESH_SMOOTHING {b}{tail}")
    };
    assert_eq!(masks(&groups("1,2", "32")), vec![0b11, 1 << 31]);
    assert_eq!(masks(&groups("3, 33", "")), vec![0b101, 0]);
    // Empty groups: faceted, so the shared corners split.
    let mesh = import(&groups("", "")).unwrap().mesh;
    assert_eq!(mesh.smoothing_groups, vec![0, 0]);
    assert_eq!(mesh.vertex_count(), 6);
}

#[test]
fn file_normals_are_matched_to_corners_and_agree_with_recomputed_ones() {
    // Box01 of anim2 has an identity NODE_TM rotation, so its object-space file
    // normals are world normals; its sides have their own smoothing groups, so
    // recomputed normals are the flat side normals the file lists.
    let text = text_of(&read(VALID[2]));
    let scene = scene(&text);
    let object = &scene.objects[0];
    assert_eq!(object.name, "Box01");
    let file_normals = object.file_normals.as_ref().unwrap();
    assert_eq!(file_normals.len(), 12);
    let mesh = &scene.imported.mesh;
    let normals = mesh.normals.as_ref().unwrap();
    let part = &mesh.parts[object.parts.start];
    assert_eq!(part.triangles, 0..12, "one part, faces in file order");
    for (t, corners) in file_normals.iter().enumerate() {
        for (k, expected) in corners.iter().enumerate() {
            let got = normals[mesh.triangles[t][k] as usize];
            assert!(
                (got - expected).norm() < 1e-3,
                "face {t} corner {k}: {got:?} vs {expected:?}"
            );
        }
    }
    assert!(
        scene.imported.warnings.is_empty(),
        "{:?}",
        scene.imported.warnings
    );
}

#[test]
fn a_mismatched_vertex_normal_is_a_warning() {
    let text = text_of(&read(VALID[2])).replacen(
        "*MESH_VERTEXNORMAL 0\t0.0000\t0.0000\t-1.0000",
        "*MESH_VERTEXNORMAL 7\t0.0000\t0.0000\t-1.0000",
        1,
    );
    let imported = import(&text).unwrap();
    assert!(
        imported
            .warnings
            .iter()
            .any(|w| w.contains("not a corner of face 0")),
        "{:?}",
        imported.warnings
    );
}

#[test]
fn node_tm_is_metadata_and_vertices_stay_as_written() {
    let text = text_of(&read(VALID[2]));
    let scene = scene(&text);
    let box02 = &scene.objects[1];
    assert_eq!(box02.name, "Box02");
    let tm = box02.node_tm.unwrap();
    assert_eq!(tm.rows[0], [0.7748, 0.0, -0.0193]);
    assert_eq!(tm.pivot(), Point3::new(-45.4570, 18.9634, 12.7152));
    // The first vertex of Box02, as written, only rotated to Y-up.
    let first = text
        .lines()
        .skip_while(|l| !l.contains("\"Box02\""))
        .find(|l| l.trim_start().starts_with("*MESH_VERTEX "))
        .unwrap();
    let xyz: Vec<f64> = first
        .split_whitespace()
        .skip(2)
        .map(|w| w.parse().unwrap())
        .collect();
    let p = scene.imported.mesh.positions[box02.positions.start];
    assert_eq!(p, Point3::new(xyz[0], xyz[2], -xyz[1]));
}

#[test]
fn uv_transform_material_of_file_04() {
    let imported = import_ase(&read(VALID[3]), &ImportLimits::default()).unwrap();
    let mesh = &imported.mesh;
    assert_eq!(imported.objects[0].material.as_deref(), Some("QuakQuak"));
    assert_eq!(mesh.materials.len(), 1);
    assert_eq!(mesh.parts.len(), 1);
    assert_eq!(mesh.parts[0].material, Some(0));
    let m = &mesh.materials[0];
    assert_eq!(m.name, "QuakQuak");
    assert_eq!(
        m.base_color_texture.as_deref(),
        Some("../../3DS/UVTransformTest/UVTransformTestImg.png")
    );
    let t = m.uv_transform.expect("a non-identity transform");
    assert_eq!(t.offset, [0.0, 0.9]);
    assert_eq!(t.scale, [1.0, 2.0]);
    assert!(
        (t.rotation - (-72f32).to_radians()).abs() < 1e-4,
        "{}",
        t.rotation
    );
    // 0.5882 sRGB is 0.305 linear.
    assert!(
        (m.base_color[0] - 0.3049).abs() < 1e-3,
        "{:?}",
        m.base_color
    );
    assert_eq!(m.base_color[3], 1.0);
}

const MULTI_MATERIAL: &str = "*3DSMAX_ASCIIEXPORT 200
*MATERIAL_LIST {
\t*MATERIAL_COUNT 2
\t*MATERIAL 0 {
\t\t*MATERIAL_NAME \"Plain\"
\t\t*MAP_DIFFUSE {
\t\t\t*BITMAP \"None\"
\t\t\t*UVW_U_TILING 3.0000
\t\t}
\t}
\t*MATERIAL 1 {
\t\t*MATERIAL_NAME \"Head\"
\t\t*MATERIAL_CLASS \"Multi/Sub-Object\"
\t\t*NUMSUBMTLS 2
\t\t*SUBMATERIAL 1 {
\t\t\t*MATERIAL_NAME \"Eyes\"
\t\t\t*MATERIAL_DIFFUSE 1.0000 0.0000 0.0000
\t\t\t*MATERIAL_TRANSPARENCY 0.2500
\t\t}
\t\t*SUBMATERIAL 0 {
\t\t\t*MATERIAL_NAME \"Skin\"
\t\t\t*MAP_DIFFUSE {
\t\t\t\t*MAP_CLASS \"Bitmap\"
\t\t\t\t*BITMAP \"C:\\maps\\skin.png\"
\t\t\t\t*UVW_U_OFFSET 0.0000
\t\t\t\t*UVW_V_OFFSET 0.0000
\t\t\t\t*UVW_U_TILING 1.0000
\t\t\t\t*UVW_V_TILING 1.0000
\t\t\t\t*UVW_ANGLE 0.0000
\t\t\t}
\t\t}
\t}
}
*GEOMOBJECT {
\t*NODE_NAME \"Head\"
\t*MESH {
\t\t*MESH_NUMVERTEX 3
\t\t*MESH_NUMFACES 4
\t\t*MESH_VERTEX_LIST {
\t\t\t*MESH_VERTEX 0 0 0 0
\t\t\t*MESH_VERTEX 1 1 0 0
\t\t\t*MESH_VERTEX 2 0 1 0
\t\t}
\t\t*MESH_FACE_LIST {
\t\t\t*MESH_FACE 0: A: 0 B: 1 C: 2 *MESH_SMOOTHING 1 *MESH_MTLID 1
\t\t\t*MESH_FACE 1: A: 0 B: 1 C: 2 *MESH_SMOOTHING 1 *MESH_MTLID 2
\t\t\t*MESH_FACE 2: A: 0 B: 1 C: 2 *MESH_SMOOTHING 1 *MESH_MTLID 3
\t\t\t*MESH_FACE 3: A: 0 B: 1 C: 2 *MESH_SMOOTHING 1 *MESH_MTLID 0
\t\t}
\t}
\t*MATERIAL_REF 1
}
*GEOMOBJECT {
\t*NODE_NAME \"Plain\"
\t*MESH {
\t\t*MESH_NUMVERTEX 3
\t\t*MESH_NUMFACES 1
\t\t*MESH_VERTEX_LIST {
\t\t\t*MESH_VERTEX 0 0 0 0
\t\t\t*MESH_VERTEX 1 1 0 0
\t\t\t*MESH_VERTEX 2 0 1 0
\t\t}
\t\t*MESH_FACE_LIST {
\t\t\t*MESH_FACE 0: A: 0 B: 1 C: 2 *MESH_SMOOTHING 1 *MESH_MTLID 5
\t\t}
\t}
\t*MATERIAL_REF 0
}
*GEOMOBJECT {
\t*NODE_NAME \"NoMaterial\"
\t*MESH {
\t\t*MESH_NUMVERTEX 3
\t\t*MESH_NUMFACES 1
\t\t*MESH_VERTEX_LIST {
\t\t\t*MESH_VERTEX 0 0 0 0
\t\t\t*MESH_VERTEX 1 1 0 0
\t\t\t*MESH_VERTEX 2 0 1 0
\t\t}
\t\t*MESH_FACE_LIST {
\t\t\t*MESH_FACE 0: A: 0 B: 1 C: 2 *MESH_SMOOTHING 1 *MESH_MTLID 0
\t\t}
\t}
}
";

#[test]
fn material_ref_picks_the_material_and_mtlid_the_sub_material() {
    let scene = scene(MULTI_MATERIAL);
    let mesh = &scene.imported.mesh;
    let parts: Vec<_> = mesh
        .parts
        .iter()
        .map(|p| {
            let material = p.material.map(|m| mesh.materials[m].name.as_str());
            (p.name.as_str(), material, p.triangles.clone())
        })
        .collect();
    // mtlid mod 2: faces 0, 2 → sub 1 (Eyes), faces 1, 3 → sub 0 (Skin); in order of
    // first use, each part contiguous.
    assert_eq!(
        parts,
        vec![
            ("Head", Some("Eyes"), 0..2),
            ("Head", Some("Skin"), 2..4),
            ("Plain", Some("Plain"), 4..5),
            ("NoMaterial", None, 5..6),
        ]
    );
    assert_eq!(scene.objects[0].parts, 0..2);
    let sources: Vec<_> = scene
        .imported
        .objects
        .iter()
        .map(|o| o.material.as_deref())
        .collect();
    assert_eq!(sources, vec![Some("Head"), Some("Plain"), None]);

    let eyes = &mesh.materials[0];
    assert_eq!(eyes.base_color, [1.0, 0.0, 0.0, 0.75]);
    assert_eq!(eyes.base_color_texture, None);
    let skin = &mesh.materials[1];
    assert_eq!(skin.base_color_texture.as_deref(), Some("C:/maps/skin.png"));
    assert_eq!(skin.uv_transform, None, "identity transform");
    let plain = &mesh.materials[2];
    assert_eq!(plain.base_color_texture, None, "\"None\" is no map");
    assert_eq!(plain.uv_transform, None);
}

#[test]
fn skipped_sections_do_not_disturb_the_mesh() {
    let in_object = "\t*TM_ANIMATION {
\t\t*NODE_NAME \"Quad\"
\t\t*CONTROL_POS_TRACK {
\t\t\t*CONTROL_POS_SAMPLE 0 0.0 0.0 0.0
\t\t}
\t}
\t*MESH_ANIMATION {
\t\t*MESH {
\t\t\t*TIMEVALUE 160
\t\t\t*MESH_NUMVERTEX 99
\t\t\t*MESH_VERTEX_LIST {
\t\t\t\t*MESH_VERTEX 0 nan 0 0
\t\t\t}
\t\t}
\t}
\t*UNKNOWN_KEYWORD 1 2 \"three\" { nested { deeper } }
";
    let other_objects = "*CAMERAOBJECT {
\t*NODE_NAME \"Camera01\"
\t*NODE_TM { *TM_ROW0 1 0 0 }
\t*NODE_TM { *TM_ROW0 1 0 0 }
}
*LIGHTOBJECT { *NODE_NAME \"Light\" *LIGHT_SETTINGS { *LIGHT_COLOR 1 1 1 } }
*HELPEROBJECT { *NODE_NAME \"Helper\" *HELPER_CLASS \"Dummy\" }
*SHAPEOBJECT { *NODE_NAME \"Line\" *SHAPE_LINECOUNT 1 *SHAPE_LINE 0 { *SHAPE_VERTEX_KNOT 0 0 0 0 } }
";
    let channel = "\t\t*MESH_MAPPINGCHANNEL 2 {
\t\t\t*MESH_NUMTVERTEX 1
\t\t\t*MESH_TVERTLIST { *MESH_TVERT 0 0 0 0 }
\t\t}
\t\t*MESH_NUMCVERTEX 1
\t\t*MESH_CVERTLIST { *MESH_VERTCOL 0 1 1 1 }
\t\t*MESH_NUMCVFACES 2
\t\t*MESH_CFACELIST { *MESH_CFACE 0 0 0 0 *MESH_CFACE 1 0 0 0 }
";
    // QUAD ends by closing its *MESH and its *GEOMOBJECT.
    let mesh_body = QUAD.strip_suffix("\t}\n}\n").unwrap();
    let text = format!("{mesh_body}{channel}\t}}\n{in_object}}}\n{other_objects}");
    let plain = import(QUAD).unwrap();
    let busy = import(&text).unwrap_or_else(|e| panic!("{e}\n{text}"));
    assert_eq!(busy.mesh, plain.mesh);
    assert_eq!(busy.objects, plain.objects);
}

#[test]
fn objects_inside_groups_are_imported() {
    let body = QUAD.trim_start_matches("*3DSMAX_ASCIIEXPORT\t200\n");
    let text =
        format!("*3DSMAX_ASCIIEXPORT 200\n*GROUP \"Head\" {{\n*GROUP \"Inner\" {{\n{body}}}\n}}\n");
    assert_eq!(import(&text).unwrap().mesh, import(QUAD).unwrap().mesh);
}

/// The same mesh must come out of every tolerated spelling of [`QUAD`].
#[test]
fn quirks_of_other_exporters_are_tolerated() {
    let reference = import(QUAD).unwrap().mesh;
    let no_colon = QUAD
        .replace("0:    A:", "0    A:")
        .replace("1:    A:", "1    A:");
    let compact = QUAD.replace(":    ", ":").replace("    0:", " 0 :");
    let counts_after = QUAD
        .replace("\t\t*MESH_NUMVERTEX 4\n", "")
        .replace("\t\t*MESH_NUMTVFACES 2\n", "")
        .replace(
            "\t}\n}\n",
            "\t\t*MESH_NUMVERTEX 4\n\t\t*MESH_NUMTVFACES 2\n\t}\n}\n",
        );
    let no_counts = QUAD
        .lines()
        .filter(|l| !l.contains("_NUM"))
        .collect::<Vec<_>>()
        .join("\n");
    let lowercase = QUAD
        .replace("A:", "a:")
        .replace("B:", "b:")
        .replace("C:", "c:");
    let crlf = QUAD.replace('\n', "\r\n");
    let cr = QUAD.replace('\n', "\r");
    for (what, text) in [
        ("no ':' after the face index", no_colon),
        ("compact labels", compact),
        ("counts after their lists", counts_after),
        ("no counts", no_counts),
        ("lower-case labels", lowercase),
        ("CRLF", crlf),
        ("CR", cr),
    ] {
        let mesh = import(&text).unwrap_or_else(|e| panic!("{what}: {e}")).mesh;
        assert_eq!(mesh, reference, "{what}");
    }
}

fn utf16(text: &str, big_endian: bool) -> Vec<u8> {
    let mut bytes = if big_endian {
        vec![0xFE, 0xFF]
    } else {
        vec![0xFF, 0xFE]
    };
    for unit in text.encode_utf16() {
        bytes.extend(if big_endian {
            unit.to_be_bytes()
        } else {
            unit.to_le_bytes()
        });
    }
    bytes
}

#[test]
fn utf16_both_byte_orders_and_utf8_bom_are_decoded() {
    let reference = import(QUAD).unwrap();
    let crlf = QUAD.replace('\n', "\r\n");
    let limits = ImportLimits::default();
    let mut bom = b"\xEF\xBB\xBF".to_vec();
    bom.extend(QUAD.as_bytes());
    for (what, bytes) in [
        ("UTF-16 LE", utf16(&crlf, false)),
        ("UTF-16 BE", utf16(&crlf, true)),
        ("UTF-8 BOM", bom),
    ] {
        let imported = import_ase(&bytes, &limits).unwrap_or_else(|e| panic!("{what}: {e}"));
        assert_eq!(imported, reference, "{what}");
    }
    // Errors keep their lines in UTF-16 too.
    let broken = crlf.replace("*MESH_TFACE 1\t0\t2\t3", "*MESH_TFACE 1\t0\t2\t9");
    let e = import_ase(&utf16(&broken, true), &limits).unwrap_err();
    assert_eq!(e.location, Location::Line(line_of(QUAD, "*MESH_TFACE 1")));
}

#[test]
fn bad_encodings_are_not_utf8_errors_with_a_line() {
    let mut bytes = QUAD.as_bytes().to_vec();
    let at = QUAD.find("\"Quad\"").unwrap() + 2;
    bytes[at] = 0xE4; // Latin-1 'ä'
    let e = import_ase(&bytes, &ImportLimits::default()).unwrap_err();
    assert_eq!(e.kind, ImportErrorKind::NotUtf8);
    assert_eq!(e.location, Location::Line(line_of(QUAD, "\"Quad\"")));

    let mut bytes = utf16("*3DSMAX_ASCIIEXPORT 200\n\n", false);
    bytes.extend([0x00, 0xD8]); // an unpaired high surrogate on line 3
    let e = import_ase(&bytes, &ImportLimits::default()).unwrap_err();
    assert_eq!(
        (e.kind, e.location),
        (ImportErrorKind::NotUtf8, Location::Line(3))
    );
}

#[test]
fn truncated_files_name_the_unclosed_block() {
    let cut = &QUAD[..QUAD.find("*MESH_VERTEX    2").unwrap()];
    let e = err(cut);
    let ImportErrorKind::Truncated {
        expected: Some(expected),
    } = &e.kind
    else {
        panic!("{e}");
    };
    assert!(expected.contains("*MESH_VERTEX_LIST"), "{expected}");
    // Reported where the text stops: the last line with a token.
    assert_eq!(
        e.location,
        Location::Line(line_of(QUAD, "*MESH_VERTEX    1"))
    );
    let e = err(&QUAD[..QUAD.find("*MESH_FACE_LIST").unwrap()]);
    assert_eq!(
        e.location,
        Location::Line(line_of(QUAD, "*MESH_VERTEX_LIST") + 5)
    );

    let e = err(&QUAD[..QUAD.find("0.5000").unwrap()]);
    assert!(matches!(e.kind, ImportErrorKind::Truncated { .. }), "{e}");
    assert!(e.to_string().starts_with("ASE line"), "{e}");
}

#[test]
fn indices_are_checked_against_their_counts() {
    let text = QUAD.replace("A:    0 B:    2 C:    3", "A:    0 B:    2 C:    4");
    let e = err(&text);
    assert_eq!(
        e.kind,
        ImportErrorKind::IndexOutOfRange {
            what: "vertex",
            index: 4,
            count: 4
        }
    );
    assert_eq!(
        e.location,
        Location::Line(line_of(&text, "*MESH_FACE    1"))
    );

    let text = QUAD.replace("*MESH_VERTEX    3", "*MESH_VERTEX    -1");
    let e = err(&text);
    assert!(
        matches!(e.kind, ImportErrorKind::IndexOutOfRange { index: -1, .. }),
        "{e}"
    );
    assert_eq!(
        e.location,
        Location::Line(line_of(&text, "*MESH_VERTEX    -1"))
    );

    let text = QUAD.replace("*MESH_VERTEX    3", "*MESH_VERTEX    1");
    let e = err(&text);
    assert!(
        matches!(&e.kind, ImportErrorKind::Syntax(m) if m.contains("repeated")),
        "{e}"
    );
    assert_eq!(
        e.location,
        Location::Line(line_of(QUAD, "*MESH_VERTEX    3"))
    );
}

#[test]
fn counts_must_match_their_lists() {
    let text = QUAD
        .replace("*MESH_NUMTVFACES 2", "*MESH_NUMTVFACES 1")
        .replace("\t\t\t*MESH_TFACE 1\t0\t2\t3\n", "");
    let e = err(&text);
    assert!(
        matches!(
            e.kind,
            ImportErrorKind::CountMismatch {
                declared: 1,
                found: 2,
                ..
            }
        ),
        "{e}"
    );
    assert_eq!(
        e.location,
        Location::Line(line_of(&text, "*MESH_NUMTVFACES"))
    );

    let text = QUAD.replace("*MESH_NUMVERTEX 4", "*MESH_NUMVERTEX 5");
    let e = err(&text);
    assert_eq!(
        e.kind,
        ImportErrorKind::CountMismatch {
            what: "*MESH_NUMVERTEX",
            declared: 5,
            found: 4
        }
    );
    assert_eq!(
        e.location,
        Location::Line(line_of(&text, "*MESH_NUMVERTEX"))
    );
}

#[test]
fn non_finite_numbers_are_refused_with_their_line() {
    for bad in ["nan", "inf", "-Infinity", "1e999"] {
        let text = QUAD.replace(
            "*MESH_VERTEX    2\t1.0000",
            &format!("*MESH_VERTEX    2\t{bad}"),
        );
        let e = err(&text);
        assert!(
            matches!(e.kind, ImportErrorKind::NonFinite { .. }),
            "{bad}: {e}"
        );
        assert_eq!(
            e.location,
            Location::Line(line_of(&text, "*MESH_VERTEX    2"))
        );
    }
    let text = QUAD.replace("*MESH_TVERT 4\t0.5000", "*MESH_TVERT 4\t1e300");
    assert!(matches!(err(&text).kind, ImportErrorKind::NonFinite { .. }));
}

#[test]
fn absurd_counts_are_refused_before_allocating() {
    // Over the limits.
    let e = err("*3DSMAX_ASCIIEXPORT 200 *GEOMOBJECT { *MESH { *MESH_NUMVERTEX 1000000000000");
    assert!(
        matches!(
            e.kind,
            ImportErrorKind::TooLarge {
                what: "*MESH_NUMVERTEX",
                value: 1_000_000_000_000,
                ..
            }
        ),
        "{e}"
    );
    assert_eq!(e.location, Location::Line(1));
    // Within the limits, but more than the rest of the file could hold.
    let e = err("*3DSMAX_ASCIIEXPORT 200\n*GEOMOBJECT {\n*MESH {\n*MESH_NUMFACES 1000000\n}}");
    let ImportErrorKind::TooLarge { what, value, limit } = e.kind else {
        panic!("{e}")
    };
    assert!(what.contains("bytes left"), "{what}");
    assert_eq!((value, limit), (1_000_000, 0));
    assert_eq!(e.location, Location::Line(4));
    for keyword in ["*MESH_NUMTVERTEX", "*MESH_NUMTVFACES", "*MATERIAL_COUNT"] {
        let block = if keyword == "*MATERIAL_COUNT" {
            "*MATERIAL_LIST {"
        } else {
            "*GEOMOBJECT { *MESH {"
        };
        let e = err(&format!(
            "*3DSMAX_ASCIIEXPORT 200 {block} {keyword} 4000000 }}}}"
        ));
        assert!(
            matches!(e.kind, ImportErrorKind::TooLarge { .. }),
            "{keyword}: {e}"
        );
    }
    // The file-wide budget counts every object.
    let limits = ImportLimits {
        max_vertices: 6,
        ..ImportLimits::default()
    };
    let two = format!("{QUAD}{}", &QUAD["*3DSMAX_ASCIIEXPORT\t200\n".len()..]);
    let e = import_ase(two.as_bytes(), &limits).unwrap_err();
    assert!(
        matches!(
            e.kind,
            ImportErrorKind::TooLarge {
                value: 4,
                limit: 2,
                ..
            }
        ),
        "{e}"
    );
    // Also without declared counts.
    let e = import_ase(
        QUAD.replace("*MESH_NUMVERTEX 4", "").as_bytes(),
        &ImportLimits {
            max_vertices: 3,
            ..ImportLimits::default()
        },
    )
    .unwrap_err();
    assert!(
        matches!(e.kind, ImportErrorKind::TooLarge { limit: 3, .. }),
        "{e}"
    );
}

#[test]
fn input_larger_than_the_limit_is_refused() {
    let limits = ImportLimits {
        max_bytes: 100,
        ..ImportLimits::default()
    };
    let e = import_ase(QUAD.as_bytes(), &limits).unwrap_err();
    assert_eq!(e.location, Location::File);
    assert!(
        matches!(e.kind, ImportErrorKind::TooLarge { limit: 100, .. }),
        "{e}"
    );
}

#[test]
fn deep_nesting_is_refused_without_recursion() {
    let deep = format!(
        "*3DSMAX_ASCIIEXPORT 200\n*GEOMOBJECT {}",
        "{\n".repeat(1_000_000)
    );
    let e = err(&deep);
    assert!(
        matches!(
            e.kind,
            ImportErrorKind::TooLarge {
                what: "block nesting depth",
                value: 65,
                limit: 64
            }
        ),
        "{e}"
    );
    assert_eq!(e.location, Location::Line(66));
    let groups = format!(
        "*3DSMAX_ASCIIEXPORT 200\n{}",
        "*GROUP \"g\" {\n".repeat(100_000)
    );
    assert!(matches!(
        err(&groups).kind,
        ImportErrorKind::TooLarge { .. }
    ));
    // A tight limit applies to known blocks too.
    let limits = ImportLimits {
        max_depth: 2,
        ..ImportLimits::default()
    };
    let e = import_ase(QUAD.as_bytes(), &limits).unwrap_err();
    assert_eq!(
        e.location,
        Location::Line(line_of(QUAD, "*MESH_VERTEX_LIST"))
    );
}

#[test]
fn other_malformed_files_are_clear_errors() {
    let cases: [(&str, &str); 6] = [
        ("", "not a ASE"),
        ("*3DSMAX_ASCIIEXPORT 200\n", "no mesh data"),
        ("solid cube\nfacet normal", "not a ASE"),
        ("*3DSMAX_ASCIIEXPORT 200\n}\n", "without a matching"),
        (
            "*3DSMAX_ASCIIEXPORT 200\n*GEOMOBJECT { *NODE_NAME \"open\n}",
            "unterminated string",
        ),
        (
            "*3DSMAX_ASCIIEXPORT 200\n*GEOMOBJECT { *MESH { *MESH_FACE_LIST { *MESH_FACE 0: A: 0 B: 1 } } }",
            "corners A:, B: and C:",
        ),
    ];
    for (text, message) in cases {
        let e = err(text);
        assert!(e.to_string().contains(message), "{text:?}: {e}");
    }
}

/// Every file in `tests/data/ase-regressions` (inputs that once crashed or hung the
/// importer, found by fuzzing) must import or fail without panicking.
#[test]
fn regression_inputs_do_not_panic() {
    let Ok(dir) = std::fs::read_dir(REGRESSIONS) else {
        return;
    };
    for entry in dir {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "md") {
            continue;
        }
        let bytes = std::fs::read(&path).unwrap();
        if let Err(e) = import_ase(&bytes, &ImportLimits::default()) {
            assert!(!e.to_string().is_empty(), "{}", path.display());
        }
    }
}

// ---------------------------------------------------------------------------------------
// Mutation tests
// ---------------------------------------------------------------------------------------

/// Seeds for mutation: the small and medium real files (the 1.1 MB one is left to the
/// truncation test, which it makes slow enough on its own).
static SEEDS: LazyLock<Vec<Vec<u8>>> = LazyLock::new(|| {
    [
        VALID[0],
        VALID[1],
        VALID[2],
        VALID[3],
        INVALID_UV_INDEX,
        VALID[5],
    ]
    .into_iter()
    .map(read)
    .chain([QUAD.as_bytes().to_vec(), MULTI_MATERIAL.as_bytes().to_vec()])
    .collect()
});

/// Imports hostile bytes: any outcome but a panic is fine; errors must say something,
/// and a successful import must be a valid mesh.
fn survives(bytes: &[u8]) {
    match import_ase(bytes, &ImportLimits::default()) {
        Ok(imported) => {
            imported.mesh.validate().unwrap();
        }
        Err(e) => {
            let message = e.to_string();
            assert!(
                message.starts_with("ASE ") && message.len() > 10,
                "{message}"
            );
        }
    }
}

fn pick<'a>(seeds: &'a [Vec<u8>], i: &Index) -> &'a [u8] {
    &seeds[i.index(seeds.len())]
}

fn config() -> Config {
    Config {
        cases: 128,
        failure_persistence: None,
        ..Config::default()
    }
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn truncation_anywhere_never_panics(seed in any::<Index>(), at in any::<Index>()) {
        let bytes = pick(&SEEDS, &seed);
        survives(&bytes[..at.index(bytes.len() + 1)]);
    }

    #[test]
    fn byte_flips_and_insertions_never_panic(
        seed in any::<Index>(),
        edits in prop::collection::vec((any::<Index>(), any::<u8>(), any::<bool>()), 1..12),
    ) {
        let mut bytes = pick(&SEEDS, &seed).to_vec();
        for (at, byte, insert) in edits {
            let i = at.index(bytes.len() + 1);
            if insert || i == bytes.len() {
                bytes.insert(i, byte);
            } else {
                bytes[i] = byte;
            }
        }
        survives(&bytes);
    }

    #[test]
    fn grammar_tokens_inserted_anywhere_never_panic(
        seed in any::<Index>(),
        edits in prop::collection::vec(
            (any::<Index>(), prop::sample::select(vec![
                "{", "}", "\"", ":", ",", " ", "\n", "\r", "*MESH {", "*MESH_FACE 0:",
                "*MESH_VERTEX 0 0 0 0", "*MESH_TFACE 0 1 2 3", "*GROUP {", "A:", "-1",
                "*MESH_SMOOTHING", "*MESH_NORMALS {", "*MESH_VERTEXNORMAL 9 0 0 1",
                "*SUBMATERIAL 0 {", "*MATERIAL_REF 99", "*MESH_MTLID 18446744073709551615",
            ])),
            1..8,
        ),
    ) {
        let mut bytes = pick(&SEEDS, &seed).to_vec();
        for (at, token) in edits {
            let i = at.index(bytes.len() + 1);
            bytes.splice(i..i, token.bytes());
        }
        survives(&bytes);
    }

    #[test]
    fn huge_numbers_for_counts_and_indices_never_panic(
        seed in any::<Index>(),
        which in any::<Index>(),
        counts_only in any::<bool>(),
        number in prop_oneof![
            Just("4294967295".to_string()),
            Just("4294967296".to_string()),
            Just("18446744073709551616".to_string()),
            Just("-9223372036854775808".to_string()),
            Just("1000000000000".to_string()),
            Just("-1".to_string()),
            any::<u64>().prop_map(|n| n.to_string()),
            any::<i64>().prop_map(|n| n.to_string()),
        ],
    ) {
        let text = text_of(pick(&SEEDS, &seed));
        // Byte ranges of the number tokens, optionally only those right after a count
        // keyword.
        let mut spans = Vec::new();
        let mut previous = "";
        let mut offset = 0;
        for word in text.split_inclusive(|c: char| c.is_whitespace()) {
            let token = word.trim_end();
            let is_count = previous.contains("NUM") || previous.ends_with("COUNT");
            if token.parse::<f64>().is_ok() && (!counts_only || is_count) {
                spans.push(offset..offset + token.len());
            }
            if !token.is_empty() {
                previous = token;
            }
            offset += word.len();
        }
        prop_assume!(!spans.is_empty());
        let span = spans[which.index(spans.len())].clone();
        let mut mutated = text.clone();
        mutated.replace_range(span, &number);
        survives(mutated.as_bytes());
    }

    #[test]
    fn deep_braces_anywhere_never_panic(
        seed in any::<Index>(),
        at in any::<Index>(),
        depth in 1usize..20_000,
        close in any::<bool>(),
    ) {
        let bytes = pick(&SEEDS, &seed);
        let i = at.index(bytes.len() + 1);
        let mut mutated = bytes[..i].to_vec();
        mutated.extend("{ ".repeat(depth).bytes());
        if close {
            mutated.extend("} ".repeat(depth).bytes());
        }
        mutated.extend(&bytes[i..]);
        survives(&mutated);
    }
}

#[test]
fn truncating_the_large_file_never_panics() {
    let bytes = read(VALID[4]);
    for k in 1..16 {
        survives(&bytes[..bytes.len() * k / 16]);
    }
}
