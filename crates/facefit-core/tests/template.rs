//! The built-in template: it decodes, is valid, carries both landmark schemes and the
//! functional regions, is symmetric where the ICT head is, and is exactly what the ICT
//! sources rebuild to.

use std::path::{Path, PathBuf};
use std::time::Instant;

use facefit_core::landmarks::View;
use facefit_core::regions::Region;
use facefit_core::template::{self, PartKind, SurfacePoint, Template, ict, pack};
use nalgebra::Point3;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn load() -> Template {
    template::default_template().expect("built-in template decodes")
}

#[test]
fn default_template_decodes_valid_in_metres() {
    let start = Instant::now();
    let t = load();
    eprintln!(
        "default template decoded in {:?} (this build profile)",
        start.elapsed()
    );
    let stats = t.mesh.validate().unwrap();
    assert_eq!(stats.positions, ict::KEPT_POSITIONS);
    assert_eq!(t.regions.len(), stats.positions);
    assert_eq!(t.part_kinds.len(), t.mesh.parts.len());
    let (lo, hi) = t.mesh.bounds().unwrap();
    let size = hi - lo;
    // A human head and neck: about 25 cm wide, 34 cm tall, in metres.
    assert!((0.2..0.3).contains(&size.x), "{size:?}");
    assert!((0.3..0.4).contains(&size.y), "{size:?}");
    // The face looks along +Z: the nose tip is the frontmost landmark.
    let f48 = t.landmark_positions("facefit48").unwrap();
    let tip = f48.iter().find(|(n, _)| *n == "pronasale").unwrap().1;
    assert!(f48.iter().all(|(_, p)| p.z <= tip.z + 1e-9));
    // Left is +X: the left eye's outer corner.
    let outer_l = f48.iter().find(|(n, _)| *n == "eye_outer_l").unwrap().1;
    assert!(outer_l.x > 0.03);
    // UVs are all inside the [0,1] atlas.
    assert!(
        t.mesh
            .uvs
            .as_ref()
            .unwrap()
            .iter()
            .all(|uv| uv.iter().all(|c| (-1e-6..=1.0 + 1e-6).contains(c)))
    );
    let kinds: Vec<_> = t
        .mesh
        .parts
        .iter()
        .zip(&t.part_kinds)
        .map(|(p, k)| (p.name.as_str(), *k))
        .collect();
    assert!(kinds.contains(&("face", PartKind::Skin)));
    assert!(kinds.contains(&("teeth", PartKind::Teeth)));
    assert_eq!(kinds.iter().filter(|(_, k)| *k == PartKind::Eye).count(), 4);
}

#[test]
fn every_landmark_lies_in_its_own_region_and_all_regions_are_used() {
    let t = load();
    for s in &t.schemes {
        for (l, b) in s.scheme.landmarks.iter().zip(&s.bindings) {
            let SurfacePoint::Vertex(p) = b.point else {
                panic!("ICT binds to vertices")
            };
            // Jaw-contour points of ibug68 sit on the border of cheek and jaw regions.
            if s.scheme.name == "ibug68" && l.silhouette {
                continue;
            }
            assert_eq!(
                t.regions[p as usize], l.region,
                "{}.{}",
                s.scheme.name, l.name
            );
        }
    }
    for r in Region::ALL {
        let n = t.regions.iter().filter(|x| **x == r).count();
        assert!(n > 100, "region {} has only {n} positions", r.name());
    }
}

#[test]
fn regions_and_landmarks_are_mirror_symmetric() {
    let t = load();
    // Mirror vertices matched to 1 µm.
    let mirror = t.mesh.mirror_positions(1e-6);
    let mut checked = 0;
    for (p, m) in mirror.iter().enumerate() {
        if let Some(m) = *m {
            assert_eq!(
                t.regions[m],
                t.regions[p].mirror(),
                "position {p} vs its mirror {m}"
            );
            checked += 1;
        }
    }
    assert!(
        checked > t.mesh.positions.len() * 9 / 10,
        "only {checked} mirrored positions"
    );
    for name in ["facefit48", "ibug68"] {
        let s = t.scheme(name).unwrap();
        let pts = t.landmark_positions(name).unwrap();
        for (i, l) in s.scheme.landmarks.iter().enumerate() {
            let m = l.mirror.unwrap_or(i);
            let (a, b) = (pts[i].1, pts[m].1);
            let err = (Point3::new(-a.x, a.y, a.z) - b).norm();
            assert!(
                err < 2e-5,
                "{name}.{} is {err} m from the mirror of {}",
                l.name,
                s.scheme.landmarks[m].name
            );
        }
    }
}

#[test]
fn back_of_head_neck_and_ears_are_rest() {
    let t = load();
    let f48 = t.landmark_positions("facefit48").unwrap();
    let get = |n: &str| f48.iter().find(|(m, _)| *m == n).unwrap().1;
    let (tragus, menton, hairline) = (get("tragus_l"), get("menton"), get("hairline_mid"));
    for (p, r) in t.mesh.positions.iter().zip(&t.regions) {
        let behind_ears = p.z < tragus.z - 0.03;
        let low_neck = p.y < menton.y - 0.04;
        let crown = p.y > hairline.y + 0.04;
        if behind_ears || low_neck || crown {
            assert_eq!(*r, Region::Rest, "{p:?}");
        }
    }
}

#[test]
fn profile_points_are_visible_in_profile_views() {
    let t = load();
    let s = t.scheme("facefit48").unwrap();
    let views = |n: &str| s.bindings[s.scheme.index_of(n).unwrap()].views;
    for n in [
        "nasion",
        "pronasale",
        "subnasale",
        "pogonion",
        "menton",
        "upper_lip_mid",
    ] {
        for v in View::ALL {
            assert!(views(n).contains(v), "{n} in {}", v.name());
        }
    }
    assert!(views("tragus_l").contains(View::LeftProfile));
    assert!(views("tragus_l").contains(View::Left45));
    assert!(!views("tragus_l").contains(View::RightProfile));
    assert!(!views("tragus_l").contains(View::Right45));
    assert!(views("ear_top_r").contains(View::RightProfile));
    assert!(!views("eye_outer_r").contains(View::LeftProfile));
    assert!(views("eye_outer_l").contains(View::Front));
    // Every landmark is seen by at least two views, so it can be triangulated.
    for (l, b) in s.scheme.landmarks.iter().zip(&s.bindings) {
        assert!(
            b.views.iter().count() >= 2,
            "{} views {:?}",
            l.name,
            b.views.iter().collect::<Vec<_>>()
        );
    }
}

#[test]
fn shapes_decode_for_every_template_position() {
    let t = load();
    let lib = template::default_shapes(&t).unwrap();
    let expressions = lib.set("expressions").unwrap();
    let identities = lib.set("identities").unwrap();
    assert_eq!(expressions.len(), 53);
    assert_eq!(identities.len(), 100);
    let jaw_open = expressions.decode(expressions.index_of("jawOpen").unwrap());
    assert_eq!(jaw_open.len(), t.mesh.positions.len());
    // jawOpen moves the chin down by centimetres and leaves the crown alone.
    let f48 = t.landmark_positions("facefit48").unwrap();
    let idx = |n: &str| {
        let s = t.scheme("facefit48").unwrap();
        match s.bindings[s.scheme.index_of(n).unwrap()].point {
            SurfacePoint::Vertex(p) => p as usize,
            _ => unreachable!(),
        }
    };
    assert!(
        jaw_open[idx("menton")].y < -0.01,
        "{:?}",
        jaw_open[idx("menton")]
    );
    assert!(jaw_open[idx("hairline_mid")].norm() < 1e-4);
    assert!(!f48.is_empty());
    assert!(expressions.max_error(0) < 1e-6);
    assert!(identities.max_error(0) < 1e-4);
}

/// The packed assets are reproducible: rebuilding from the ICT sources gives the same
/// bytes. The mesh sources ship in `assets/ict-facekit/`; the 49 MB raw shape files do
/// not, so the shape half runs where they are found (`FACEFIT_ICT_SHAPES` or
/// `../shared/data/ict-facekit`), and must run in CI.
#[test]
fn packed_assets_match_a_rebuild_from_source() {
    let src = repo().join("assets/ict-facekit");
    let read = |p: PathBuf| std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    let built = ict::build_template(&ict::IctSource {
        obj: &read(src.join("generic_neutral_mesh.obj")),
        mtl: &read(src.join("ICTFaceModelMaterial.mtl")),
        vertex_indices_json: &read(src.join("vertex_indices.json")),
    })
    .unwrap();
    let packed = pack::encode_template(&built);
    let assets = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets");
    let bless = std::env::var_os("FACEFIT_BLESS").is_some();
    if bless {
        std::fs::write(assets.join("ict-head.fftemplate"), &packed).unwrap();
    } else {
        assert!(
            packed == template::DEFAULT_TEMPLATE_BYTES,
            "ict-head.fftemplate is stale: rerun with FACEFIT_BLESS=1"
        );
    }

    let shapes_dir = std::env::var_os("FACEFIT_ICT_SHAPES")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join("../shared/data/ict-facekit"));
    if !shapes_dir.join("identities.f32").exists() {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must check the shapes: {} missing",
            shapes_dir.display()
        );
        eprintln!(
            "skipping the shape half: {} not found",
            shapes_dir.display()
        );
        return;
    }
    let shapes = ict::build_shapes(
        &read(src.join("shapes.json")),
        &read(shapes_dir.join("expressions.f32")),
        &read(shapes_dir.join("identities.f32")),
    )
    .unwrap();
    if bless {
        std::fs::write(assets.join("ict-shapes.ffshapes"), &shapes).unwrap();
    } else {
        assert!(
            shapes == template::DEFAULT_SHAPES_BYTES,
            "ict-shapes.ffshapes is stale: rerun with FACEFIT_BLESS=1"
        );
    }
}

#[test]
fn corrupt_template_bytes_are_errors_not_panics() {
    let bytes = template::DEFAULT_TEMPLATE_BYTES;
    assert!(matches!(
        pack::decode_template(b"nope"),
        Err(pack::PackError::BadMagic(_))
    ));
    for cut in [8, 9, 20, 1000, bytes.len() / 2, bytes.len() - 1] {
        assert!(
            pack::decode_template(&bytes[..cut]).is_err(),
            "cut at {cut}"
        );
    }
    let mut b = bytes.to_vec();
    // Claim 2^32-1 positions in the POSN section: refused before allocating.
    let posn = b.windows(4).position(|w| w == b"POSN").unwrap();
    b[posn + 8..posn + 12].copy_from_slice(&u32::MAX.to_le_bytes());
    assert!(pack::decode_template(&b).is_err());
}

/// ICT FaceKit's README lists the Multi-PIE 68 landmark vertex ids; the binding built
/// from `vertex_indices.json` must be exactly that list.
#[test]
fn ibug68_binding_is_icts_published_vertex_list() {
    const ICT_README_IDS: [u32; 68] = [
        1225, 1888, 1052, 367, 1719, 1722, 2199, 1447, 966, 3661, 4390, 3927, 3924, 2608, 3272,
        4088, 3443, 268, 493, 1914, 2044, 1401, 3615, 4240, 4114, 2734, 2509, 978, 4527, 4942,
        4857, 1140, 2075, 1147, 4269, 3360, 1507, 1542, 1537, 1528, 1518, 1511, 3742, 3751, 3756,
        3721, 3725, 3732, 5708, 5695, 2081, 0, 4275, 6200, 6213, 6346, 6461, 5518, 5957, 5841,
        5702, 5711, 5533, 6216, 6207, 6470, 5517, 5966,
    ];
    let t = load();
    let bound: Vec<u32> = t
        .scheme("ibug68")
        .unwrap()
        .bindings
        .iter()
        .map(|b| match b.point {
            SurfacePoint::Vertex(p) => p,
            other => panic!("{other:?}"),
        })
        .collect();
    assert_eq!(bound, ICT_README_IDS);
}

/// The template's GLB reads back through facefit's own importer with the same render
/// vertices, in the same order, and the same triangles.
#[test]
fn template_glb_round_trips_through_the_importer() {
    use facefit_core::gltf::{GlbOptions, import_gltf, write_glb};
    let t = load();
    let regions = t.region_ids();
    let options = GlbOptions {
        regions: Some(&regions),
        ..GlbOptions::default()
    };
    let glb = write_glb(&t.mesh, &options).unwrap();
    let back = import_gltf(&glb, &facefit_core::ImportLimits::default())
        .unwrap()
        .mesh;
    assert_eq!(back.vertex_count(), t.mesh.vertex_count());
    // The template's positions are all distinct, so welding split vertices on import
    // recovers exactly as many positions.
    assert_eq!(back.positions.len(), t.mesh.positions.len());
    assert_eq!(back.triangles, t.mesh.triangles);
    for v in 0..t.mesh.vertex_count() as u32 {
        let (a, b) = (t.mesh.vertex(v), back.vertex(v));
        assert!((a - b).norm() < 1e-7, "vertex {v}: {a:?} vs {b:?}");
    }
    assert_eq!(back.uvs, t.mesh.uvs);
    let names = |m: &facefit_core::Mesh| m.parts.iter().map(|p| p.name.clone()).collect::<Vec<_>>();
    assert_eq!(names(&back), names(&t.mesh));
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]
    /// Flipped bytes anywhere in the packed template give an error or a valid template,
    /// never a panic.
    #[test]
    fn flipped_template_bytes_never_panic(flips in proptest::collection::vec((0usize..template::DEFAULT_TEMPLATE_BYTES.len(), proptest::prelude::any::<u8>()), 1..4)) {
        let mut b = template::DEFAULT_TEMPLATE_BYTES.to_vec();
        for (at, byte) in flips {
            b[at] = byte;
        }
        if let Ok(t) = pack::decode_template(&b) {
            proptest::prop_assert!(t.mesh.validate().is_ok());
        }
    }
}
