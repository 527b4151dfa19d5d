//! OBJ import at its boundary: real meshes counted independently, every feature of the
//! format on small inputs, every error with its line, and mutated real files that must
//! never panic.

use std::path::{Path, PathBuf};

use facefit_core::obj::{import_obj, import_obj_with_mtl, mtl_libraries};
use facefit_core::{ImportError, ImportErrorKind, ImportLimits, Imported, Location, Mesh};
use nalgebra::{Point3, Vector3};
use proptest::prelude::*;

fn data(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../tests/data")
        .join(path)
}

fn read(path: &str) -> Vec<u8> {
    std::fs::read(data(path)).unwrap_or_else(|e| panic!("{path}: {e}"))
}

fn import(text: &str) -> Imported {
    let imported = import_obj(text.as_bytes(), &ImportLimits::default())
        .unwrap_or_else(|e| panic!("{e}\n{text}"));
    imported.mesh.validate().expect("importer output is valid");
    imported
}

fn error(text: &[u8]) -> ImportError {
    match import_obj(text, &ImportLimits::default()) {
        Ok(_) => panic!("accepted {:?}", String::from_utf8_lossy(text)),
        Err(e) => e,
    }
}

/// The `x y z` of every `v` line, parsed independently of the importer.
fn v_lines(text: &str) -> Vec<Point3<f64>> {
    text.lines()
        .filter_map(|l| l.strip_prefix("v "))
        .map(|l| {
            let c: Vec<f64> = l
                .split_whitespace()
                .take(3)
                .map(|t| t.parse().unwrap())
                .collect();
            Point3::new(c[0], c[1], c[2])
        })
        .collect()
}

fn triangle_area(mesh: &Mesh, t: usize) -> f64 {
    mesh.face_normal(t).norm() / 2.0
}

/// Unit normal of triangle `t` (zero for a degenerate one).
fn triangle_normal(mesh: &Mesh, t: usize) -> Vector3<f64> {
    mesh.face_normal(t).try_normalize(0.0).unwrap_or_default()
}

#[test]
fn makehuman_head_counts_match_the_file() {
    let bytes = read("obj/makehuman_head_neck_cc0.obj");
    let imported = import_obj(&bytes, &ImportLimits::default()).unwrap();
    let stats = imported.mesh.validate().unwrap();
    // Counted with awk: 4558 `v`, 4755 `vt`, 4530 quads, 4755 distinct v/vt corners.
    assert_eq!(stats.positions, 4558);
    assert_eq!(stats.triangles, 9060);
    assert_eq!(stats.vertices, 4755);
    assert_eq!(
        imported.mesh.positions,
        v_lines(std::str::from_utf8(&bytes).unwrap())
    );
    assert_eq!(imported.mesh.parts.len(), 1);
    let object = &imported.objects[0];
    assert_eq!(
        (
            object.vertices,
            object.triangles,
            object.uvs,
            object.normals
        ),
        (4558, 9060, 4755, false)
    );
    assert!(imported.mesh.uvs.is_some());
    assert!(imported.mesh.normals.is_some(), "recomputed");
    assert!(imported.warnings.is_empty(), "{:?}", imported.warnings);
}

/// The ICT FaceKit neutral mesh: the repo's copy once it has one, else the shared data.
fn ict_mesh() -> Option<Vec<u8>> {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../assets/ict-facekit/generic_neutral_mesh.obj");
    let shared = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/ict-facekit/generic_neutral_mesh.obj");
    [repo, shared].iter().find_map(|p| std::fs::read(p).ok())
}

#[test]
fn ict_facekit_counts_match_the_file() {
    let Some(bytes) = ict_mesh() else {
        eprintln!("skipped: ICT FaceKit mesh not found in assets/ or ../shared/data/");
        return;
    };
    let start = std::time::Instant::now();
    let imported = import_obj(&bytes, &ImportLimits::default()).unwrap();
    eprintln!("ICT FaceKit OBJ imported in {:?}", start.elapsed());
    let mesh = &imported.mesh;
    let stats = mesh.validate().unwrap();
    // Counted with awk: 26719 `v`, 28911 `vt`, 548 triangles + 25836 quads, 28911
    // distinct v/vt corners; per material: triangles, distinct v, distinct vt.
    assert_eq!(stats.positions, 26719);
    assert_eq!(stats.triangles, 548 + 2 * 25836);
    assert_eq!(stats.vertices, 28911);
    assert_eq!(
        mesh.positions,
        v_lines(std::str::from_utf8(&bytes).unwrap())
    );
    let expected = [
        ("M_Face", 18460, 9409, 9547),
        ("M_BackHead", 9608, 5015, 5082),
        ("M_GumsTongue", 5808, 2977, 3362),
        ("M_Teeth", 8696, 4412, 5352),
        ("M_ScleraLeft", 1536, 770, 802),
        ("M_IrisLeft", 1596, 800, 918),
        ("M_ScleraRight", 1536, 770, 802),
        ("M_IrisRight", 1596, 800, 918),
        ("M_LacrimalFluid", 652, 408, 408),
        ("M_EyeBlend", 60, 48, 48),
        ("M_EyeOcclusion", 512, 304, 304),
        ("M_EyeLashes", 2160, 1368, 1368),
    ];
    let found: Vec<_> = imported
        .objects
        .iter()
        .map(|o| (o.name.as_str(), o.triangles, o.vertices, o.uvs))
        .collect();
    assert_eq!(found, expected);
    for (part, object) in mesh.parts.iter().zip(&imported.objects) {
        assert_eq!(part.name, object.name);
        assert_eq!(mesh.materials[part.material.unwrap()].name, part.name);
        assert_eq!(object.material.as_deref(), Some(part.name.as_str()));
    }
    // UVs are laid out in tiles u ∈ [0, 7) (awk: 7 integer parts of u); v is flipped
    // into [0, 1].
    let uvs = mesh.uvs.as_ref().unwrap();
    let max_u = uvs.iter().map(|uv| uv[0]).fold(f32::MIN, f32::max);
    assert!(max_u > 6.0 && max_u < 7.0, "{max_u}");
    assert!(uvs.iter().all(|uv| (-1e-6..=1.0 + 1e-6).contains(&uv[1])));
    assert_eq!(imported.warnings.len(), 1, "{:?}", imported.warnings);
    assert!(imported.warnings[0].contains("ICTFaceModelMaterial.mtl"));
}

#[test]
fn features_file_with_its_mtl() {
    let obj = read("obj/features.obj");
    let mtl = read("obj/features.mtl");
    assert_eq!(mtl_libraries(&obj), ["features.mtl"]);
    let imported = import_obj_with_mtl(&obj, Some(&mtl), &ImportLimits::default()).unwrap();
    let mesh = &imported.mesh;
    mesh.validate().unwrap();

    assert_eq!(mesh.positions.len(), 7, "the unused v 9 9 9 is kept");
    assert_eq!(mesh.positions[6], Point3::new(9.0, 9.0, 9.0));
    assert_eq!(
        mesh.positions[1],
        Point3::new(2.0, 0.0, 0.0),
        "colours ignored"
    );

    let parts: Vec<_> = mesh
        .parts
        .iter()
        .map(|p| (p.name.as_str(), p.triangles.clone()))
        .collect();
    assert_eq!(
        parts,
        [
            ("plate/red", 0..4),
            ("plate/blue", 4..5),
            ("rim/blue", 5..7),
            ("rim/red", 7..8)
        ]
    );
    // The L-shaped hexagon, joined across a `\` continuation, keeps its area of 3.
    let hexagon: f64 = (0..4).map(|t| triangle_area(mesh, t)).sum();
    assert!((hexagon - 3.0).abs() < 1e-12, "{hexagon}");
    assert_eq!(mesh.smoothing_groups, [0, 0, 0, 0, 4, 4, 4, 4]);

    let red = &mesh.materials[mesh.parts[0].material.unwrap()];
    assert_eq!(red.name, "red");
    assert_eq!(red.base_color, [0.8, 0.1, 0.1, 0.5]);
    assert_eq!(red.base_color_texture.as_deref(), Some("red.png"));
    let blue = &mesh.materials[mesh.parts[1].material.unwrap()];
    assert_eq!(blue.base_color, [0.1, 0.1, 0.9, 0.75]);
    assert_eq!(mesh.materials.len(), 2);

    let objects: Vec<_> = imported
        .objects
        .iter()
        .map(|o| {
            (
                o.vertices,
                o.triangles,
                o.uvs,
                o.normals,
                o.material.as_deref(),
            )
        })
        .collect();
    assert_eq!(
        objects,
        [
            (6, 4, 4, true, Some("red")),
            (3, 1, 0, true, Some("blue")),
            (4, 2, 4, false, Some("blue")),
            (3, 1, 0, false, Some("red"))
        ]
    );
    // Corners without vt / vn and the `l` statement are reported.
    let warnings = imported.warnings.join("\n");
    assert!(
        warnings.contains("`l`") && warnings.contains("line 28"),
        "{warnings}"
    );
    assert!(warnings.contains("no vt"), "{warnings}");
    assert!(warnings.contains("recomputed"), "{warnings}");
}

#[test]
fn positions_keep_file_order_even_if_unused() {
    let imported = import("v 5 0 0\nv 0 0 0\nv 9 9 9\nv 1 0 0\nv 0 1 0\nf 2 4 5\n");
    let mesh = &imported.mesh;
    assert_eq!(
        mesh.positions,
        v_lines("v 5 0 0\nv 0 0 0\nv 9 9 9\nv 1 0 0\nv 0 1 0\n")
    );
    assert_eq!(
        mesh.vertex_position,
        [1, 3, 4],
        "render vertices by first use"
    );
    assert_eq!(mesh.triangles, [[0, 1, 2]]);
    // A single-object file reports all its `v`.
    assert_eq!(imported.objects[0].vertices, 5);
    assert_eq!(imported.objects[0].name, "default");
    assert_eq!(mesh.smoothing_groups, [1], "no `s` means smooth");
}

#[test]
fn quads_split_along_the_shorter_diagonal_and_keep_their_area() {
    // A convex kite: diagonal 1–3 (length 2) is shorter than 2–4 (length 4).
    let kite = import("v 0 0 0\nv 1 -2 0\nv 2 0 0\nv 1 2 0\nf 1 2 3 4\n");
    assert_eq!(kite.mesh.triangles, [[0, 1, 2], [0, 2, 3]]);
    let area: f64 = (0..2).map(|t| triangle_area(&kite.mesh, t)).sum();
    assert!((area - 4.0).abs() < 1e-12, "{area}");

    // The same kite listed from the other corner: now the split is 2–4 in file terms,
    // still the shorter diagonal.
    let turned = import("v 1 -2 0\nv 2 0 0\nv 1 2 0\nv 0 0 0\nf 1 2 3 4\n");
    assert_eq!(turned.mesh.triangles, [[0, 1, 3], [1, 2, 3]]);

    // A concave dart: the shorter diagonal 2–4 would fold outside the quad; the longer
    // one, through the reflex corner 3, keeps the area and the facing.
    let dart = import("v 0 0 0\nv 4 -0.5 0\nv 3 0 0\nv 4 0.5 0\nf 1 2 3 4\n");
    assert_eq!(dart.mesh.triangles, [[0, 1, 2], [0, 2, 3]]);
    let area: f64 = (0..2).map(|t| triangle_area(&dart.mesh, t)).sum();
    assert!((area - 1.5).abs() < 1e-12, "{area}");
    for t in 0..2 {
        assert!(triangle_normal(&dart.mesh, t).z > 0.99);
    }
}

/// A comb-shaped, deeply concave 12-gon, counter-clockwise, with its shoelace area
/// (5 × 3 less two 1 × 2 notches = 11).
fn comb() -> (Vec<[f64; 2]>, f64) {
    let outline = vec![
        [0.0, 0.0],
        [5.0, 0.0],
        [5.0, 3.0],
        [4.0, 3.0],
        [4.0, 1.0],
        [3.0, 1.0],
        [3.0, 3.0],
        [2.0, 3.0],
        [2.0, 1.0],
        [1.0, 1.0],
        [1.0, 3.0],
        [0.0, 3.0],
    ];
    let n = outline.len();
    let area = (0..n)
        .map(|i| {
            let (a, b) = (outline[i], outline[(i + 1) % n]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum::<f64>()
        / 2.0;
    (outline, area)
}

#[test]
fn concave_polygons_are_ear_clipped_in_their_plane() {
    let (outline, area) = comb();
    assert!((area - 11.0).abs() < 1e-12);
    // Tilt the plane: x' = x, y' = 0.6 y, z' = 0.8 y (normal (0, -0.8, 0.6)).
    let mut text = String::new();
    for [x, y] in &outline {
        text += &format!("v {x} {} {}\n", 0.6 * y, 0.8 * y);
    }
    text += "f";
    for i in 1..=outline.len() {
        text += &format!(" {i}");
    }
    let imported = import(&text);
    let mesh = &imported.mesh;
    assert_eq!(mesh.triangles.len(), outline.len() - 2);
    let sum: f64 = (0..mesh.triangles.len())
        .map(|t| triangle_area(mesh, t))
        .sum();
    assert!((sum - area).abs() < 1e-9, "{sum} vs {area}");
    let normal = Vector3::new(0.0, -0.8, 0.6);
    for t in 0..mesh.triangles.len() {
        assert!(
            triangle_normal(mesh, t).dot(&normal) > 0.999,
            "triangle {t} folds"
        );
    }
    assert!(imported.warnings.is_empty(), "{:?}", imported.warnings);
}

#[test]
fn degenerate_polygons_and_spent_budgets_fall_back_to_fans() {
    // All five corners on one line: no ear exists.
    let line = import("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nv 4 0 0\nf 1 2 3 4 5\n");
    assert_eq!(line.mesh.triangles, [[0, 1, 2], [0, 2, 3], [0, 3, 4]]);
    assert!(
        line.warnings[0].contains("fanned, first on line 6"),
        "{:?}",
        line.warnings
    );

    // Convex polygons on the parabola y = x² (exact integer corners): 300 corners are
    // ear-clipped; 8000 corners (~32M point tests, ~180 KB of file) exceed the work
    // budget and are fanned.
    let parabola = |n: usize| {
        let mut text = String::new();
        for i in 0..n {
            text += &format!("v {i} {} 0\n", i * i);
        }
        text += "f";
        for i in 1..=n {
            text += &format!(" {i}");
        }
        text
    };
    let small = import(&parabola(300));
    assert_eq!(small.mesh.triangles.len(), 298);
    assert!(small.warnings.is_empty(), "{:?}", small.warnings);
    let area: f64 = (0..298).map(|t| triangle_area(&small.mesh, t)).sum();
    // Shoelace: the chord from (299, 299²) back to the origin closes the polygon.
    let shoelace: f64 = (0..299)
        .map(|i| {
            let (x0, x1) = (i as f64, (i + 1) as f64);
            x0 * x1 * x1 - x1 * x0 * x0
        })
        .sum::<f64>()
        / 2.0;
    assert!(
        (area - shoelace).abs() < 1e-6 * shoelace,
        "{area} vs {shoelace}"
    );
    let big = import(&parabola(8000));
    assert_eq!(big.mesh.triangles.len(), 7998);
    assert!(big.warnings[0].contains("budget"), "{:?}", big.warnings);
}

#[test]
fn corner_forms_negative_indices_uvs_and_normals() {
    let imported = import(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0.25 0.75\nvt 1 0\nvn 0 0 3\nvn 0 0 -1\n\
         f 1/1/1 2/2/1 3/1/1\nf -3/-2/-1 -1/-1/-1 -2/-1/-1\n",
    );
    let mesh = &imported.mesh;
    assert_eq!(mesh.vertex_position, [0, 1, 2, 0, 2, 1]);
    assert_eq!(mesh.triangles, [[0, 1, 2], [3, 4, 5]]);
    let uvs = mesh.uvs.as_ref().unwrap();
    assert_eq!(uvs[0], [0.25, 0.25], "v flipped to 1 - v");
    assert_eq!(uvs[1], [1.0, 1.0]);
    assert_eq!(uvs[3], [0.25, 0.25]);
    let normals = mesh.normals.as_ref().unwrap();
    assert_eq!(normals[0], Vector3::new(0.0, 0.0, 1.0), "vn normalised");
    assert_eq!(
        normals[3],
        Vector3::new(0.0, 0.0, -1.0),
        "file normals kept"
    );
    assert!(imported.objects[0].normals);

    // Huge normals normalise without overflowing; a zero one means recomputed normals.
    let huge = import("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 1e300 1e300\nf 1//1 2//1 3//1\n");
    let n = huge.mesh.normals.as_ref().unwrap()[0];
    assert!(
        (n - Vector3::new(0.0, 1.0, 1.0).normalize()).norm() < 1e-6,
        "{n}"
    );
    let zero = import("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 0\nf 1//1 2//1 3//1\n");
    assert_eq!(zero.mesh.normals.as_ref().unwrap()[0], Vector3::z());
    assert!(zero.warnings[0].contains("recomputed"));

    // v//vn and bare v corners.
    let mixed = import("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\nf 1 2 3\n");
    assert_eq!(mixed.mesh.vertex_count(), 6);
    assert!(mixed.mesh.uvs.is_none());
    assert!(!mixed.objects[0].normals);
}

#[test]
fn smoothing_groups_become_bits() {
    let imported = import(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\ns off\nf 1 2 3\ns 1\nf 1 2 3\ns 3\nf 1 2 3\n\
         s 0\nf 1 2 3\ns 33\nf 1 2 3\n",
    );
    assert_eq!(imported.mesh.smoothing_groups, [1, 0, 1, 4, 0, 1]);
}

#[test]
fn bom_crlf_continuations_and_comments() {
    let imported = import(
        "\u{feff}# comment\r\nv 0 0 0 # trailing comment\r\nv 1 \\\r\n 0 0\r\nv 0 1 0\r\n\
         f 1 2 3\r\n",
    );
    assert_eq!(imported.mesh.positions[1], Point3::new(1.0, 0.0, 0.0));
    assert_eq!(imported.mesh.triangles.len(), 1);
}

#[test]
fn groups_regroup_interleaved_faces_into_contiguous_parts() {
    let imported = import(
        "v 0 0 0\nv 1 0 0\nv 0 1 0\ng a\nf 1 2 3\ng b\nf 1 2 3\ng a\nf 1 2 3\nf 1 2 3\n\
         g b\nusemtl m\nf 1 2 3\n",
    );
    let mesh = &imported.mesh;
    let parts: Vec<_> = mesh
        .parts
        .iter()
        .map(|p| (p.name.as_str(), p.triangles.clone(), p.material))
        .collect();
    assert_eq!(
        parts,
        [("a", 0..3, None), ("b", 3..4, None), ("b/m", 4..5, Some(0))]
    );
    assert_eq!(mesh.materials[0].name, "m");
    assert_eq!(mesh.materials[0].base_color, [0.8, 0.8, 0.8, 1.0]);
}

/// Whether an error kind is the expected one.
type KindCheck = fn(&ImportErrorKind) -> bool;

#[test]
fn every_error_names_its_line() {
    let head = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\n";
    let cases: &[(&str, usize, KindCheck)] = &[
        ("f 1 2 0\n", 5, |k| {
            matches!(k, ImportErrorKind::IndexOutOfRange { index: 0, .. })
        }),
        ("f 1 2 4\n", 5, |k| {
            matches!(
                k,
                ImportErrorKind::IndexOutOfRange {
                    what: "vertex",
                    index: 4,
                    count: 3
                }
            )
        }),
        ("f 1 2 -4\n", 5, |k| {
            matches!(k, ImportErrorKind::IndexOutOfRange { index: -4, .. })
        }),
        ("f 1/2 2 3\n", 5, |k| {
            matches!(
                k,
                ImportErrorKind::IndexOutOfRange {
                    what: "texture vertex",
                    ..
                }
            )
        }),
        ("f 1//1 2 3\n", 5, |k| {
            matches!(k, ImportErrorKind::IndexOutOfRange { what: "normal", .. })
        }),
        ("f 1 2 4\nv 0 0 1\n", 5, |k| {
            matches!(k, ImportErrorKind::IndexOutOfRange { .. })
        }),
        ("f 1 2 x\n", 5, |k| matches!(k, ImportErrorKind::Syntax(_))),
        ("f 1/1/1/1 2 3\n", 5, |k| {
            matches!(k, ImportErrorKind::Syntax(_))
        }),
        ("f 1 2\n", 5, |k| matches!(k, ImportErrorKind::Syntax(_))),
        ("\nv 1 2 x\n", 6, |k| {
            matches!(k, ImportErrorKind::Syntax(_))
        }),
        ("v 1 2\n", 5, |k| matches!(k, ImportErrorKind::Syntax(_))),
        ("v 1 2 3 4 5 6 7 8\n", 5, |k| {
            matches!(k, ImportErrorKind::Syntax(_))
        }),
        ("v 1 nan 3\n", 5, |k| {
            matches!(k, ImportErrorKind::NonFinite { what: "v" })
        }),
        ("vt inf 0\n", 5, |k| {
            matches!(k, ImportErrorKind::NonFinite { what: "vt" })
        }),
        ("vn 1e999 0 0\n", 5, |k| {
            matches!(k, ImportErrorKind::NonFinite { what: "vn" })
        }),
        ("s fast\n", 5, |k| matches!(k, ImportErrorKind::Syntax(_))),
        // Finite as f64, infinite as the f32 a UV is stored in.
        ("vt 0 1e39\n", 5, |k| {
            matches!(k, ImportErrorKind::NonFinite { what: "vt" })
        }),
        ("v 1 2 \\\n3 4 5 6 7 8\n", 5, |k| {
            matches!(k, ImportErrorKind::Syntax(_))
        }),
    ];
    for (tail, line, kind) in cases {
        let text = format!("{head}{tail}");
        let err = error(text.as_bytes());
        assert_eq!(err.format, "OBJ");
        assert_eq!(err.location, Location::Line(*line), "{tail:?}: {err}");
        assert!(kind(&err.kind), "{tail:?}: {err}");
    }

    let mut bytes = head.as_bytes().to_vec();
    bytes.extend_from_slice(b"# caf\xe9\nf 1 2 3\n");
    assert_eq!(
        error(&bytes),
        ImportError::new("OBJ", Location::Line(5), ImportErrorKind::NotUtf8)
    );
    assert_eq!(
        error(head.as_bytes()),
        ImportError::new("OBJ", Location::File, ImportErrorKind::Empty)
    );

    let obj = format!("{head}usemtl a\nf 1 2 3\n");
    let mtl_error = |mtl: &str| {
        import_obj_with_mtl(
            obj.as_bytes(),
            Some(mtl.as_bytes()),
            &ImportLimits::default(),
        )
        .unwrap_err()
    };
    let err = mtl_error("Kd 1 1 1\n");
    assert_eq!((err.format, err.location), ("MTL", Location::Line(1)));
    let err = mtl_error("newmtl a\n\nKd 1 x 1\n");
    assert_eq!((err.format, err.location), ("MTL", Location::Line(3)));
    let err = mtl_error("newmtl a\nd nan\n");
    assert_eq!(err.kind, ImportErrorKind::NonFinite { what: "d" });
    let err = mtl_error("newmtl a\nKd 1e39\n");
    assert_eq!(err.kind, ImportErrorKind::NonFinite { what: "Kd" });
    // A name the MTL lacks is a warning, not an error.
    let imported = import_obj_with_mtl(
        obj.as_bytes(),
        Some(b"newmtl b\n"),
        &ImportLimits::default(),
    )
    .unwrap();
    assert!(imported.warnings[0].contains("\"a\" is not in the MTL"));
}

#[test]
fn limits_refuse_absurd_input_before_parsing_it() {
    let limits = ImportLimits {
        max_vertices: 3,
        max_triangles: 2,
        max_bytes: 200,
        ..ImportLimits::default()
    };
    let four = "v 0 0 0\nv 1 0 0\nv 0 1 0\n\nv 1 1 0\nf 1 2 3\n";
    let err = import_obj(four.as_bytes(), &limits).unwrap_err();
    assert_eq!(err.location, Location::Line(5));
    assert_eq!(
        err.kind,
        ImportErrorKind::TooLarge {
            what: "vertices",
            value: 4,
            limit: 3
        }
    );
    // The triangle budget is checked on the pre-scan, even before the bad index is seen.
    let pentagon = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3 1 9\n";
    let err = import_obj(pentagon.as_bytes(), &limits).unwrap_err();
    assert_eq!(err.location, Location::Line(4));
    assert!(matches!(
        err.kind,
        ImportErrorKind::TooLarge {
            what: "triangles",
            value: 3,
            ..
        }
    ));
    let big = vec![b' '; 201];
    let err = import_obj(&big, &limits).unwrap_err();
    assert_eq!(err.location, Location::File);
    assert!(matches!(
        err.kind,
        ImportErrorKind::TooLarge { value: 201, .. }
    ));

    // A huge index is an error, not an allocation.
    let err = error(b"v 0 0 0\nf 1 1 99999999999999999\n");
    assert!(matches!(err.kind, ImportErrorKind::IndexOutOfRange { .. }));
    let err = error(b"v 0 0 0\nf 1 1 99999999999999999999999\n");
    assert!(matches!(err.kind, ImportErrorKind::Syntax(_)));
}

#[test]
fn missing_mtl_is_noted() {
    let imported = import("mtllib a.mtl b.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n");
    assert!(imported.warnings[0].contains("a.mtl, b.mtl"));
    assert_eq!(
        mtl_libraries(b"mtllib a.mtl b.mtl\nmtllib c.mtl\n"),
        ["a.mtl", "b.mtl", "c.mtl"]
    );
}

/// Inputs the fuzzer found problems with: each must import or fail cleanly.
#[test]
fn fuzz_regressions_do_not_panic() {
    let Ok(dir) = std::fs::read_dir(data("obj-regressions")) else {
        return;
    };
    for entry in dir {
        let path = entry.unwrap().path();
        let bytes = std::fs::read(&path).unwrap();
        if let Ok(imported) = import_obj(&bytes, &ImportLimits::default()) {
            imported
                .mesh
                .validate()
                .unwrap_or_else(|e| panic!("{path:?}: {e}"));
        }
    }
}

/// Imports mutated input: any result is fine except a panic or an invalid mesh.
fn survives(bytes: &[u8]) {
    if let Ok(imported) = import_obj(bytes, &ImportLimits::default()) {
        imported.mesh.validate().unwrap();
    }
}

fn makehuman() -> &'static [u8] {
    static BYTES: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    BYTES.get_or_init(|| read("obj/makehuman_head_neck_cc0.obj"))
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn truncated_real_file_never_panics(cut in 0usize..388_927) {
        let bytes = makehuman();
        survives(&bytes[..cut.min(bytes.len())]);
    }

    #[test]
    fn flipped_bytes_never_panic(flips in prop::collection::vec((0usize..388_927, any::<u8>()), 1..16)) {
        let mut bytes = makehuman().to_vec();
        for (at, value) in flips {
            let n = bytes.len();
            bytes[at % n] = value;
        }
        survives(&bytes);
    }

    #[test]
    fn huge_and_odd_numbers_never_panic(
        at in 0usize..388_927,
        token in prop::sample::select(vec![
            "99999999999", "-99999999999", "0", "-0", "4294967295", "-9223372036854775808",
            "1e308", "1e309", "nan", "/", "//", "1/1/1/1", "\\", "\u{feff}", "#",
        ]),
    ) {
        let mut bytes = makehuman().to_vec();
        let at = at % bytes.len();
        // Replace the token under `at` (up to the next space or newline).
        let end = bytes[at..].iter().position(|b| b.is_ascii_whitespace()).map_or(bytes.len(), |e| at + e);
        bytes.splice(at..end, token.bytes());
        survives(&bytes);
    }
}

/// Without `vn`, smoothing groups decide the normals: `s off` faces are faceted and two
/// groups meet at a hard edge.
#[test]
fn smoothing_groups_give_hard_edges_when_the_file_has_no_normals() {
    let cube = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\n";
    let faces = "f 1 4 3 2\nf 5 6 7 8\nf 1 2 6 5\nf 4 8 7 3\nf 1 5 8 4\nf 2 3 7 6\n";
    let faceted = facefit_core::obj::import_obj(
        format!("{cube}s off\n{faces}").as_bytes(),
        &Default::default(),
    )
    .unwrap()
    .mesh;
    assert_eq!(faceted.vertex_count(), 24);
    for n in faceted.normals.as_ref().unwrap() {
        assert_eq!(
            n.iter().filter(|c| c.abs() > 1e-6).count(),
            1,
            "{n:?} is not a face normal"
        );
    }
    let smooth = facefit_core::obj::import_obj(
        format!("{cube}s 1\n{faces}").as_bytes(),
        &Default::default(),
    )
    .unwrap()
    .mesh;
    assert_eq!(smooth.vertex_count(), 8);
    for n in smooth.normals.as_ref().unwrap() {
        // Area weighting leans toward faces split across the corner; every axis counts.
        assert!(
            n.iter().all(|c| c.abs() > 0.3),
            "{n:?} is not a corner normal"
        );
    }
}
