//! GLB export at its boundary: meshes built by hand are written with `write_glb`, then
//! read back with the `gltf` crate (accessor data decoded here, by hand, from the BIN
//! chunk), pinned by a golden JSON chunk, and checked by the Khronos glTF-Validator.
//!
//! `FACEFIT_BLESS=1 cargo test -p facefit-core --test glb_export` rewrites the golden file.
//! The validator test needs `node` and `npm ci` in `tools/validate-gltf`; without them it
//! prints a skip message, or fails when `CI` is set.

use std::path::{Path, PathBuf};
use std::process::Command;

use facefit_core::gltf::{
    ExportError, GlbOptions, LandmarkSet, MorphAnimation, REGION_ATTRIBUTE, TextureImage,
    write_glb, write_glb_encoding,
};
use facefit_core::{Material, Mesh, MeshError, MorphTarget, Part};
use gltf::accessor::{DataType, sparse::IndexType};
use gltf::buffer::Target;
use gltf::mesh::Semantic;
use nalgebra::{Point3, Vector3};
use serde_json::{Value, json};

// ---------------------------------------------------------------------------------------
// Fixtures

/// Half the side of the test cube, and the heights of its bottom and top, in metres.
/// Dyadic values, so every coordinate is exact in f32 and short in JSON.
const H: f64 = 0.125;
const Y0: f64 = 1.5;
const Y1: f64 = 1.75;

/// A box head-sized cube, Y-up: positions 0..4 are the bottom ring and 4..8 the top ring.
///
/// 18 render vertices: the four sides are one UV strip (u = 0..1 around, v = 0.5..1)
/// whose ends meet at a seam, so positions 0 and 4 have two side render vertices each;
/// each cap has render vertices of its own (u < 0.5 top, u > 0.5 bottom, v < 0.5).
/// Part "sides" (material 0, smoothing group 1) and part "caps" (material 1, faceted).
/// No normals: the exporter must compute them. Three morph targets: `jaw_open` moves two
/// positions (sparse), `inflate` moves all (dense), `neutral` moves none.
fn cube() -> Mesh {
    let ring = [(-H, H), (H, H), (H, -H), (-H, -H)]; // (x, z), outward faces counter-clockwise
    let mut positions: Vec<Point3<f64>> =
        ring.iter().map(|&(x, z)| Point3::new(x, Y0, z)).collect();
    positions.extend(ring.iter().map(|&(x, z)| Point3::new(x, Y1, z)));

    let mut mesh = Mesh {
        positions,
        ..Mesh::default()
    };
    let mut uvs = Vec::new();
    // Side strip: column k has bottom vertex 2k and top vertex 2k + 1.
    for k in 0..=4u32 {
        let u = k as f32 / 4.0;
        mesh.vertex_position.extend([k % 4, k % 4 + 4]);
        uvs.extend([[u, 1.0], [u, 0.5]]);
    }
    for k in 0..4 {
        let [b0, t0, b1, t1] = [2 * k, 2 * k + 1, 2 * k + 2, 2 * k + 3];
        mesh.triangles.extend([[b0, b1, t1], [b0, t1, t0]]);
    }
    mesh.smoothing_groups.extend([1; 8]);
    // Caps: top vertices 10..14, bottom vertices 14..18.
    let corner = [[0.0, 0.0], [0.25, 0.0], [0.25, 0.25], [0.0, 0.25]];
    for (base, offset_u) in [(4u32, 0.0f32), (0, 0.5)] {
        for (i, c) in corner.iter().enumerate() {
            mesh.vertex_position.push(base + i as u32);
            uvs.push([c[0] + offset_u, c[1]]);
        }
    }
    mesh.triangles.extend([[10, 11, 12], [10, 12, 13]]); // top, facing +Y
    mesh.triangles.extend([[14, 16, 15], [14, 17, 16]]); // bottom, facing −Y
    mesh.smoothing_groups.extend([2, 2, 4, 4]);
    mesh.uvs = Some(uvs);

    mesh.parts = vec![
        Part {
            name: "sides".into(),
            material: Some(0),
            triangles: 0..8,
        },
        Part {
            name: "caps".into(),
            material: Some(1),
            triangles: 8..12,
        },
    ];
    mesh.materials = vec![
        Material {
            base_color: [0.9, 0.7, 0.6, 1.0],
            ..Material::named("skin")
        },
        Material {
            base_color: [0.25, 0.125, 0.0625, 1.0],
            ..Material::named("hair")
        },
    ];
    let centre = Point3::new(0.0, (Y0 + Y1) / 2.0, 0.0);
    let mut jaw = vec![Vector3::zeros(); 8];
    jaw[0] = Vector3::new(0.0, -0.0625, 0.03125);
    jaw[1] = Vector3::new(0.0, -0.0625, 0.03125);
    mesh.morph_targets = vec![
        MorphTarget {
            name: "jaw_open".into(),
            deltas: jaw,
        },
        MorphTarget {
            name: "inflate".into(),
            deltas: mesh
                .positions
                .iter()
                .map(|p| ((p - centre) * 0.25).cast::<f32>())
                .collect(),
        },
        MorphTarget {
            name: "neutral".into(),
            deltas: vec![Vector3::zeros(); 8],
        },
    ];
    mesh.validate().expect("the cube fixture is a valid mesh");
    mesh
}

/// Region id per cube position.
const CUBE_REGIONS: [u8; 8] = [8, 8, 7, 7, 1, 1, 6, 0];

/// Landmark sets, deliberately not in sorted order.
fn landmark_sets() -> Vec<LandmarkSet<'static>> {
    vec![
        LandmarkSet {
            scheme: "ibug68",
            points: vec![
                ("nose_tip", [0.0, 1.625, 0.1875]),
                ("chin", [0.0, 1.5, 0.125]),
            ],
        },
        LandmarkSet {
            scheme: "custom",
            points: vec![("vertex_crown", [0.0, 1.75, 0.0])],
        },
    ]
}

/// A valid 2×2 RGB PNG: IHDR, one IDAT holding a stored (uncompressed) deflate block,
/// IEND, each with its CRC.
fn tiny_png() -> Vec<u8> {
    fn crc32(bytes: &[u8]) -> u32 {
        let mut crc = !0u32;
        for &b in bytes {
            crc ^= u32::from(b);
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    0xEDB8_8320 ^ (crc >> 1)
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }
    fn chunk(png: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        png.extend((data.len() as u32).to_be_bytes());
        let start = png.len();
        png.extend(kind);
        png.extend(data);
        let crc = crc32(&png[start..]);
        png.extend(crc.to_be_bytes());
    }
    // Two rows, each a filter byte (0, none) and two RGB pixels.
    let raw = [
        0, 230, 180, 150, 200, 150, 120, 0, 200, 150, 120, 230, 180, 150,
    ];
    let (mut a, mut b) = (1u32, 0u32);
    for &x in &raw {
        a = (a + u32::from(x)) % 65521;
        b = (b + a) % 65521;
    }
    let len = raw.len() as u16;
    let mut zlib = vec![0x78, 0x01, 0x01];
    zlib.extend(len.to_le_bytes());
    zlib.extend((!len).to_le_bytes());
    zlib.extend(raw);
    zlib.extend(((b << 16) | a).to_be_bytes());

    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend(2u32.to_be_bytes());
    ihdr.extend(2u32.to_be_bytes());
    ihdr.extend([8, 2, 0, 0, 0]); // 8-bit, RGB, deflate, no filter method, no interlace
    chunk(&mut png, b"IHDR", &ihdr);
    chunk(&mut png, b"IDAT", &zlib);
    chunk(&mut png, b"IEND", &[]);
    png
}

/// The cube with everything: a PNG on material 0, regions, landmarks, morph targets.
fn cube_glb(mesh: &Mesh, png: &[u8], landmarks: &[LandmarkSet]) -> Vec<u8> {
    let textures = [(
        0,
        TextureImage {
            mime_type: "image/png",
            bytes: png,
        },
    )];
    write_glb(mesh, &cube_options(&textures, landmarks)).expect("the cube exports")
}

/// The cube's export options: its regions, `textures` and `landmarks`.
fn cube_options<'a>(
    textures: &'a [(usize, TextureImage<'a>)],
    landmarks: &'a [LandmarkSet<'a>],
) -> GlbOptions<'a> {
    GlbOptions {
        generator: "facefit-test",
        scene_name: "test-scene",
        node_name: "test-node",
        mesh_name: "test-head",
        regions: Some(&CUBE_REGIONS),
        textures,
        landmarks,
        animation: None,
    }
}

/// A flat grid facing +Z with more than 65 535 render vertices (so u32 indices), given
/// non-unit normals (the exporter must normalise them), one part without a material and
/// a sparse morph target that moves ten vertices.
fn big_grid() -> Mesh {
    let (columns, rows) = (256u32, 257u32);
    let mut mesh = Mesh::default();
    for j in 0..rows {
        for i in 0..columns {
            mesh.positions.push(Point3::new(
                f64::from(i) / 1024.0,
                f64::from(j) / 1024.0,
                0.0,
            ));
        }
    }
    mesh.vertex_position = (0..columns * rows).collect();
    mesh.normals = Some(vec![Vector3::new(0.0, 0.0, 2.0); mesh.positions.len()]);
    for j in 0..rows - 1 {
        for i in 0..columns - 1 {
            let a = j * columns + i;
            let [b, c, d] = [a + 1, a + columns + 1, a + columns];
            mesh.triangles.extend([[a, b, c], [a, c, d]]);
        }
    }
    mesh.smoothing_groups = vec![1; mesh.triangles.len()];
    mesh.parts.push(Part {
        name: "grid".into(),
        material: None,
        triangles: 0..mesh.triangles.len(),
    });
    let mut deltas = vec![Vector3::zeros(); mesh.positions.len()];
    for d in deltas.iter_mut().skip(65_530).take(10) {
        *d = Vector3::new(0.0, 0.0, 0.5);
    }
    mesh.morph_targets.push(MorphTarget {
        name: "bulge".into(),
        deltas,
    });
    mesh
}

// ---------------------------------------------------------------------------------------
// Reading a GLB back by hand

/// A parsed (and by the `gltf` crate validated) GLB with its BIN chunk.
struct Parsed {
    doc: gltf::Document,
    bin: Vec<u8>,
}

fn parse(glb: &[u8]) -> Parsed {
    let gltf = gltf::Gltf::from_slice(glb).expect("the gltf crate accepts the GLB");
    Parsed {
        doc: gltf.document,
        bin: gltf.blob.expect("a BIN chunk"),
    }
}

/// A scalar component type that accessors hold.
trait Component: Copy + Default {
    const TYPE: DataType;
    fn from_le(bytes: &[u8]) -> Self;
}

impl Component for f32 {
    const TYPE: DataType = DataType::F32;
    fn from_le(b: &[u8]) -> Self {
        f32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }
}

impl Component for u8 {
    const TYPE: DataType = DataType::U8;
    fn from_le(b: &[u8]) -> Self {
        b[0]
    }
}

impl Component for u16 {
    const TYPE: DataType = DataType::U16;
    fn from_le(b: &[u8]) -> Self {
        u16::from_le_bytes([b[0], b[1]])
    }
}

impl Component for u32 {
    const TYPE: DataType = DataType::U32;
    fn from_le(b: &[u8]) -> Self {
        u32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }
}

/// `count` elements of `N` components from `view` at `offset`, honouring the stride and
/// checking that every element lies inside the view.
fn elements<T: Component, const N: usize>(
    bin: &[u8],
    view: &gltf::buffer::View,
    offset: usize,
    count: usize,
) -> Vec<[T; N]> {
    let size = std::mem::size_of::<T>();
    let stride = view.stride().unwrap_or(size * N);
    (0..count)
        .map(|i| {
            let at = offset + i * stride;
            assert!(
                at + size * N <= view.length(),
                "element {i} outside its view"
            );
            let at = view.offset() + at;
            std::array::from_fn(|k| T::from_le(&bin[at + k * size..]))
        })
        .collect()
}

/// All elements of an accessor, dense or sparse (a sparse accessor without a view starts
/// from zeros).
fn read<T: Component, const N: usize>(p: &Parsed, a: &gltf::Accessor) -> Vec<[T; N]> {
    assert_eq!(a.data_type(), T::TYPE, "accessor {}", a.index());
    assert_eq!(a.dimensions().multiplicity(), N, "accessor {}", a.index());
    let mut values = match a.view() {
        Some(view) => elements(&p.bin, &view, a.offset(), a.count()),
        None => vec![[T::default(); N]; a.count()],
    };
    if let Some(sparse) = a.sparse() {
        let (indices, values_at) = (sparse.indices(), sparse.values());
        let (view, offset, count) = (indices.view(), indices.offset(), sparse.count());
        let indices: Vec<usize> = match indices.index_type() {
            IndexType::U8 => elements::<u8, 1>(&p.bin, &view, offset, count)
                .iter()
                .map(|[i]| usize::from(*i))
                .collect(),
            IndexType::U16 => elements::<u16, 1>(&p.bin, &view, offset, count)
                .iter()
                .map(|[i]| usize::from(*i))
                .collect(),
            IndexType::U32 => elements::<u32, 1>(&p.bin, &view, offset, count)
                .iter()
                .map(|[i]| *i as usize)
                .collect(),
        };
        assert!(
            indices.windows(2).all(|w| w[0] < w[1]),
            "sparse indices increase"
        );
        let replacements: Vec<[T; N]> =
            elements(&p.bin, &values_at.view(), values_at.offset(), count);
        for (i, v) in indices.into_iter().zip(replacements) {
            values[i] = v;
        }
    }
    values
}

/// Triangle indices of a primitive, whatever their width.
fn read_indices(p: &Parsed, a: &gltf::Accessor) -> Vec<u32> {
    match a.data_type() {
        DataType::U16 => read::<u16, 1>(p, a)
            .iter()
            .map(|[i]| u32::from(*i))
            .collect(),
        DataType::U32 => read::<u32, 1>(p, a).iter().map(|[i]| *i).collect(),
        other => panic!("index type {other:?}"),
    }
}

fn f32_json(values: &[f32]) -> Value {
    json!(values.iter().map(|&v| f64::from(v)).collect::<Vec<_>>())
}

fn extras(raw: &gltf::json::Extras) -> Value {
    serde_json::from_str(raw.as_ref().expect("extras").get()).unwrap()
}

// ---------------------------------------------------------------------------------------
// Round trip

#[test]
fn cube_round_trips_with_shared_vertices_in_render_order() {
    let mesh = cube();
    let png = tiny_png();
    let p = parse(&cube_glb(&mesh, &png, &landmark_sets()));

    let scene = p.doc.default_scene().expect("scene 0");
    assert_eq!(scene.name(), Some("test-scene"));
    let nodes: Vec<_> = scene.nodes().collect();
    assert_eq!(nodes.len(), 1);
    assert_eq!(nodes[0].name(), Some("test-node"));
    let gmesh = nodes[0].mesh().expect("the node holds the mesh");
    assert_eq!(gmesh.name(), Some("test-head"));
    assert_eq!(p.doc.meshes().count(), 1);

    let primitives: Vec<_> = gmesh.primitives().collect();
    assert_eq!(primitives.len(), 2, "one primitive per part");
    let attribute_indices = |prim: &gltf::Primitive| {
        prim.attributes()
            .map(|(s, a)| (s.to_string(), a.index()))
            .collect::<Vec<_>>()
    };
    assert_eq!(
        attribute_indices(&primitives[0]),
        attribute_indices(&primitives[1]),
        "primitives share their vertex attributes"
    );

    let prim = &primitives[0];
    let nv = mesh.vertex_count();
    let position = prim.get(&Semantic::Positions).unwrap();
    let positions = read::<f32, 3>(&p, &position);
    assert_eq!(positions.len(), nv);
    for (v, got) in positions.iter().enumerate() {
        let want = mesh.vertex(v as u32).coords.cast::<f32>();
        assert_eq!(*got, [want.x, want.y, want.z], "render vertex {v}");
    }
    let (lo, hi) = mesh.bounds().unwrap();
    assert_eq!(
        position.min(),
        Some(f32_json(lo.coords.cast::<f32>().as_slice()))
    );
    assert_eq!(
        position.max(),
        Some(f32_json(hi.coords.cast::<f32>().as_slice()))
    );

    // Normals: what recompute_normals gives, so outward and equal across the UV seam.
    let mut expected = mesh.clone();
    expected.recompute_normals();
    let normals = read::<f32, 3>(&p, &prim.get(&Semantic::Normals).unwrap());
    for (v, n) in normals.iter().enumerate() {
        let want = expected.normals.as_ref().unwrap()[v];
        assert!((Vector3::from(*n) - want).norm() < 1e-6, "normal {v}");
        let outward = mesh.vertex(v as u32) - Point3::new(0.0, (Y0 + Y1) / 2.0, 0.0);
        assert!(
            Vector3::from(*n).cast::<f64>().dot(&outward) > 0.0,
            "normal {v}"
        );
    }
    assert_eq!(
        normals[0], normals[8],
        "seam vertices of position 0 share a normal"
    );

    let uvs = read::<f32, 2>(&p, &prim.get(&Semantic::TexCoords(0)).unwrap());
    assert_eq!(&uvs, mesh.uvs.as_ref().unwrap());

    let region = prim
        .get(&Semantic::Extras(REGION_ATTRIBUTE[1..].to_string()))
        .expect("the _REGION attribute");
    assert_eq!(region.view().unwrap().stride(), Some(4));
    assert!(!region.normalized());
    let regions = read::<u8, 1>(&p, &region);
    let want: Vec<[u8; 1]> = mesh
        .vertex_position
        .iter()
        .map(|&q| [CUBE_REGIONS[q as usize]])
        .collect();
    assert_eq!(regions, want);

    for (prim, part) in primitives.iter().zip(&mesh.parts) {
        assert_eq!(prim.mode(), gltf::mesh::Mode::Triangles);
        let indices = prim.indices().unwrap();
        assert_eq!(indices.data_type(), DataType::U16);
        let want: Vec<u32> = mesh.triangles[part.triangles.clone()]
            .iter()
            .flatten()
            .copied()
            .collect();
        assert_eq!(read_indices(&p, &indices), want, "part {}", part.name);
        assert_eq!(prim.material().index(), part.material);
    }

    let materials: Vec<_> = p.doc.materials().collect();
    assert_eq!(
        materials.len(),
        2,
        "no default material: every part has one"
    );
    for (gm, m) in materials.iter().zip(&mesh.materials) {
        assert_eq!(gm.name(), Some(m.name.as_str()));
        let pbr = gm.pbr_metallic_roughness();
        assert_eq!(pbr.base_color_factor(), m.base_color);
        assert_eq!(pbr.metallic_factor(), 0.0);
        assert_eq!(pbr.roughness_factor(), 0.6);
    }
    assert!(
        materials[1]
            .pbr_metallic_roughness()
            .base_color_texture()
            .is_none()
    );
    let info = materials[0]
        .pbr_metallic_roughness()
        .base_color_texture()
        .expect("material 0 is textured");
    assert_eq!(info.tex_coord(), 0);
    let texture = info.texture();
    let sampler = texture.sampler();
    assert_eq!(sampler.mag_filter(), Some(gltf::texture::MagFilter::Linear));
    assert_eq!(
        sampler.min_filter(),
        Some(gltf::texture::MinFilter::LinearMipmapLinear)
    );
    assert_eq!(sampler.wrap_s(), gltf::texture::WrappingMode::Repeat);
    assert_eq!(sampler.wrap_t(), gltf::texture::WrappingMode::Repeat);
    let gltf::image::Source::View { view, mime_type } = texture.source().source() else {
        panic!("the image is embedded");
    };
    assert_eq!(mime_type, "image/png");
    assert_eq!(
        &p.bin[view.offset()..view.offset() + view.length()],
        &png[..]
    );

    let asset = extras(&p.doc.as_json().asset.extras);
    assert_eq!(
        asset,
        json!({ "facefit": { "landmarks": {
            "custom": { "vertex_crown": [0.0, 1.75, 0.0] },
            "ibug68": { "chin": [0.0, 1.5, 0.125], "nose_tip": [0.0, 1.625, 0.1875] },
        } } })
    );
    assert_eq!(
        p.doc.as_json().asset.generator.as_deref(),
        Some("facefit-test")
    );
}

#[test]
fn morph_targets_are_sparse_when_most_deltas_are_zero() {
    let mesh = cube();
    let png = tiny_png();
    let glb = cube_glb(&mesh, &png, &[]);
    let p = parse(&glb);
    let gmesh = p.doc.meshes().next().unwrap();
    assert_eq!(
        extras(gmesh.extras()),
        json!({ "targetNames": ["jaw_open", "inflate", "neutral"] })
    );
    assert_eq!(gmesh.weights(), Some(&[0.0, 0.0, 0.0][..]));
    let primitives: Vec<_> = gmesh.primitives().collect();
    let target_accessors = |prim: &gltf::Primitive| {
        prim.morph_targets()
            .map(|t| {
                assert!(t.normals().is_none() && t.tangents().is_none());
                t.positions().unwrap().index()
            })
            .collect::<Vec<_>>()
    };
    assert_eq!(
        target_accessors(&primitives[0]),
        target_accessors(&primitives[1])
    );

    // jaw_open moves 5 of 18 render vertices, inflate all of them, neutral none.
    for (target, (morph, sparse_count)) in primitives[0].morph_targets().zip([
        (&mesh.morph_targets[0], Some(5)),
        (&mesh.morph_targets[1], None),
        (&mesh.morph_targets[2], Some(1)),
    ]) {
        let accessor = target.positions().unwrap();
        assert_eq!(
            accessor.sparse().map(|s| s.count()),
            sparse_count,
            "{}",
            morph.name
        );
        assert_eq!(
            accessor.view().is_none(),
            sparse_count.is_some(),
            "{}",
            morph.name
        );
        let deltas = read::<f32, 3>(&p, &accessor);
        let want: Vec<[f32; 3]> = mesh
            .vertex_position
            .iter()
            .map(|&q| morph.deltas[q as usize].into())
            .collect();
        assert_eq!(deltas, want, "{}", morph.name);
        let column =
            |k: usize, pick: fn(f32, f32) -> f32| want.iter().map(|d| d[k]).fold(want[0][k], pick);
        let min: Vec<f32> = (0..3).map(|k| column(k, f32::min)).collect();
        let max: Vec<f32> = (0..3).map(|k| column(k, f32::max)).collect();
        assert_eq!(accessor.min(), Some(f32_json(&min)), "{}", morph.name);
        assert_eq!(accessor.max(), Some(f32_json(&max)), "{}", morph.name);
    }

    // A second opinion on the sparse encoding: the gltf crate's own reader.
    let reader = primitives[0].reader(|_| Some(&p.bin[..]));
    let jaw: Vec<[f32; 3]> = reader
        .read_morph_targets()
        .next()
        .and_then(|(positions, _, _)| positions)
        .unwrap()
        .collect();
    assert_eq!(jaw[0], [0.0, -0.0625, 0.03125]);
    assert_eq!(
        jaw[8],
        [0.0, -0.0625, 0.03125],
        "the seam twin of position 0 moves too"
    );
    assert_eq!(jaw[4], [0.0; 3]);
}

#[test]
fn a_weights_clip_drives_the_morph_targets_and_bad_clips_are_refused() {
    let mesh = cube();
    let clip = MorphAnimation {
        name: "cycle".into(),
        times: vec![0.0, 0.5, 1.0],
        weights: vec![0.0, 0.0, 0.0, 1.0, 0.5, 0.0, 0.0, 0.0, 1.0],
    };
    let options = GlbOptions {
        animation: Some(&clip),
        ..GlbOptions::default()
    };
    let glb = write_glb(&mesh, &options).unwrap();
    let p = parse(&glb);
    let animation = p.doc.animations().next().expect("one animation");
    assert_eq!(animation.name(), Some("cycle"));
    let channel = animation.channels().next().unwrap();
    assert_eq!(
        channel.target().property(),
        gltf::animation::Property::MorphTargetWeights
    );
    assert_eq!(channel.target().node().index(), 0);
    let sampler = channel.sampler();
    assert_eq!(read::<f32, 1>(&p, &sampler.input()), [[0.0], [0.5], [1.0]]);
    assert_eq!(sampler.input().min(), Some(json!([0.0])));
    assert_eq!(sampler.input().max(), Some(json!([1.0])));
    let output: Vec<f32> = read::<f32, 1>(&p, &sampler.output()).concat();
    assert_eq!(output, clip.weights);

    for (bad, why) in [
        (
            MorphAnimation {
                weights: vec![0.0; 8],
                ..clip.clone()
            },
            "8 weights for 3 keyframes × 3 targets",
        ),
        (
            MorphAnimation {
                times: vec![0.0, 0.5, 0.5],
                ..clip.clone()
            },
            "times[2] does not increase",
        ),
        (
            MorphAnimation {
                times: vec![f32::NAN, 0.5, 1.0],
                ..clip.clone()
            },
            "times[0] = NaN",
        ),
    ] {
        let options = GlbOptions {
            animation: Some(&bad),
            ..GlbOptions::default()
        };
        match write_glb(&mesh, &options) {
            Err(e @ ExportError::InvalidAnimation { .. }) => {
                assert!(e.to_string().contains(why), "{e}")
            }
            other => panic!("{other:?}"),
        }
    }
}

#[test]
fn big_mesh_uses_u32_indices_unit_normals_and_a_default_material() {
    let mesh = big_grid();
    let p = parse(&write_glb(&mesh, &GlbOptions::default()).unwrap());
    let prim = p.doc.meshes().next().unwrap().primitives().next().unwrap();
    let indices = prim.indices().unwrap();
    assert_eq!(indices.data_type(), DataType::U32);
    let want: Vec<u32> = mesh.triangles.iter().flatten().copied().collect();
    assert_eq!(read_indices(&p, &indices), want);

    let normals = read::<f32, 3>(&p, &prim.get(&Semantic::Normals).unwrap());
    assert!(normals.iter().all(|n| *n == [0.0, 0.0, 1.0]));
    assert!(prim.get(&Semantic::TexCoords(0)).is_none());

    let material = prim.material();
    assert_eq!(material.index(), Some(0));
    assert_eq!(material.name(), Some("default"));

    let bulge = prim.morph_targets().next().unwrap().positions().unwrap();
    let sparse = bulge.sparse().expect("10 of 65 792 vertices move");
    assert!(matches!(sparse.indices().index_type(), IndexType::U32));
    let deltas = read::<f32, 3>(&p, &bulge);
    assert_eq!(deltas.iter().filter(|d| **d != [0.0; 3]).count(), 10);
    assert_eq!(deltas[65_535], [0.0, 0.0, 0.5]);
    assert_eq!(bulge.min(), Some(json!([0.0, 0.0, 0.0])));
    assert_eq!(bulge.max(), Some(json!([0.0, 0.0, 0.5])));
}

#[test]
fn parts_without_triangles_are_left_out_and_none_gets_the_default_material() {
    let mut mesh = cube();
    mesh.parts = vec![
        Part {
            name: "empty".into(),
            material: Some(0),
            triangles: 0..0,
        },
        Part {
            name: "sides".into(),
            material: None,
            triangles: 0..8,
        },
        Part {
            name: "caps".into(),
            material: Some(1),
            triangles: 8..12,
        },
    ];
    let p = parse(&write_glb(&mesh, &GlbOptions::default()).unwrap());
    let materials: Vec<_> = p
        .doc
        .meshes()
        .next()
        .unwrap()
        .primitives()
        .map(|prim| prim.material().name().unwrap().to_string())
        .collect();
    assert_eq!(materials, ["default", "hair"]);
    assert_eq!(p.doc.materials().count(), 3, "skin, hair, default");
    assert!(
        p.doc.as_json().asset.extras.is_none(),
        "no landmarks, no asset extras"
    );
    assert_eq!(p.doc.images().count() + p.doc.samplers().count(), 0);
}

// ---------------------------------------------------------------------------------------
// Binary layout and determinism

#[test]
fn glb_chunks_are_padded_and_every_view_is_aligned_and_targeted() {
    let mesh = cube();
    let png = tiny_png();
    let glb = cube_glb(&mesh, &png, &landmark_sets());
    let u32_at = |at: usize| u32::from_le_bytes(glb[at..at + 4].try_into().unwrap()) as usize;
    assert_eq!(&glb[0..4], b"glTF");
    assert_eq!(u32_at(4), 2);
    assert_eq!(u32_at(8), glb.len());
    let json_len = u32_at(12);
    assert_eq!(&glb[16..20], b"JSON");
    assert_eq!(json_len % 4, 0);
    let json = std::str::from_utf8(&glb[20..20 + json_len]).unwrap();
    assert!(
        json.trim_end_matches(' ').ends_with('}'),
        "JSON padded with spaces only"
    );
    let bin_at = 20 + json_len;
    let bin_len = u32_at(bin_at);
    assert_eq!(&glb[bin_at + 4..bin_at + 8], b"BIN\0");
    assert_eq!(bin_len % 4, 0);
    assert_eq!(bin_at + 8 + bin_len, glb.len());

    let p = parse(&glb);
    let buffer = p.doc.buffers().next().unwrap();
    assert_eq!(p.doc.buffers().count(), 1);
    assert_eq!(buffer.length(), bin_len);
    assert!(matches!(buffer.source(), gltf::buffer::Source::Bin));

    // Which role each view plays, from the accessors and images that use it.
    let mut role = vec![None; p.doc.views().count()];
    let mut set = |view: usize, r: &'static str| {
        assert!(role[view].replace(r).is_none(), "view {view} is used twice");
    };
    for prim in p.doc.meshes().next().unwrap().primitives().take(1) {
        for (_, a) in prim.attributes() {
            set(a.view().unwrap().index(), "attribute");
        }
        for t in prim.morph_targets() {
            let a = t.positions().unwrap();
            match a.sparse() {
                Some(s) => {
                    set(s.indices().view().index(), "sparse");
                    set(s.values().view().index(), "sparse");
                }
                None => set(a.view().unwrap().index(), "attribute"),
            }
        }
    }
    for prim in p.doc.meshes().next().unwrap().primitives() {
        set(prim.indices().unwrap().view().unwrap().index(), "indices");
    }
    for image in p.doc.images() {
        let gltf::image::Source::View { view, .. } = image.source() else {
            panic!("embedded image");
        };
        set(view.index(), "image");
    }
    let mut end = 0;
    for view in p.doc.views() {
        assert_eq!(
            view.offset() % 4,
            0,
            "view {} is 4-byte aligned",
            view.index()
        );
        assert!(view.offset() >= end, "views do not overlap");
        assert!(
            p.bin[end..view.offset()].iter().all(|&b| b == 0),
            "zero padding"
        );
        end = view.offset() + view.length();
        let (target, stride) = (view.target(), view.stride());
        match role[view.index()].expect("every view is used") {
            "attribute" => {
                assert_eq!(target, Some(Target::ArrayBuffer));
                assert!(stride.is_some_and(|s| s % 4 == 0), "view {}", view.index());
            }
            "indices" => assert_eq!((target, stride), (Some(Target::ElementArrayBuffer), None)),
            _ => assert_eq!((target, stride), (None, None)),
        }
    }
    assert!(p.bin[end..].iter().all(|&b| b == 0));
}

#[test]
fn export_is_deterministic_and_independent_of_landmark_order() {
    let mesh = cube();
    let png = tiny_png();
    let mut sets = landmark_sets();
    let first = cube_glb(&mesh, &png, &sets);
    assert_eq!(first, cube_glb(&mesh, &png, &sets));
    sets.reverse();
    for set in &mut sets {
        set.points.reverse();
    }
    assert_eq!(first, cube_glb(&mesh, &png, &sets));
}

#[test]
fn json_chunk_matches_the_golden_file() {
    let mesh = cube();
    let png = tiny_png();
    let glb = cube_glb(&mesh, &png, &landmark_sets());
    let json_len = u32::from_le_bytes(glb[12..16].try_into().unwrap()) as usize;
    let actual = format!(
        "{}\n",
        std::str::from_utf8(&glb[20..20 + json_len])
            .unwrap()
            .trim_end()
    );

    let path = workspace_root().join("tests/data/golden/glb_export_cube.json");
    if std::env::var_os("FACEFIT_BLESS").is_some_and(|v| v == "1") {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, &actual).unwrap();
        eprintln!("blessed {}", path.display());
        return;
    }
    let expected = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e}; run with FACEFIT_BLESS=1 to create it",
            path.display()
        )
    });
    if actual != expected {
        let at = actual
            .bytes()
            .zip(expected.bytes())
            .position(|(a, b)| a != b)
            .unwrap_or(actual.len().min(expected.len()));
        let context = |s: &str| s[at.saturating_sub(60)..(at + 60).min(s.len())].to_string();
        panic!(
            "GLB JSON chunk differs from {} at byte {at}\n  expected: …{}…\n  actual:   …{}…\n\
             If the change is intended, rerun with FACEFIT_BLESS=1 and review the diff.",
            path.display(),
            context(&expected),
            context(&actual),
        );
    }
}

// ---------------------------------------------------------------------------------------
// Errors

#[test]
fn regions_length_mismatch_is_an_error() {
    let regions = [0u8; 3];
    let options = GlbOptions {
        regions: Some(&regions),
        ..GlbOptions::default()
    };
    let err = write_glb(&cube(), &options).unwrap_err();
    assert_eq!(
        err,
        ExportError::RegionsLength {
            found: 3,
            expected: 8
        }
    );
    assert!(
        err.to_string().contains("options.regions has 3 entries"),
        "{err}"
    );
}

#[test]
fn unknown_region_id_is_an_error() {
    let mut regions = CUBE_REGIONS;
    regions[5] = 9;
    let options = GlbOptions {
        regions: Some(&regions),
        ..GlbOptions::default()
    };
    let err = write_glb(&cube(), &options).unwrap_err();
    assert_eq!(
        err,
        ExportError::UnknownRegion {
            position: 5,
            value: 9
        }
    );
    assert!(err.to_string().contains("0..=8"), "{err}");
}

#[test]
fn invalid_mesh_is_an_error() {
    let mut mesh = cube();
    mesh.triangles[3][1] = 99;
    let err = write_glb(&mesh, &GlbOptions::default()).unwrap_err();
    assert!(
        matches!(
            err,
            ExportError::InvalidMesh(MeshError::IndexOutOfRange { index: 3, .. })
        ),
        "{err:?}"
    );
    assert!(
        err.to_string().starts_with("invalid mesh: triangle 3"),
        "{err}"
    );

    let empty = Mesh::default();
    assert_eq!(
        write_glb(&empty, &GlbOptions::default()),
        Err(ExportError::NoTriangles)
    );

    let mut mesh = cube();
    mesh.materials[1].base_color[0] = 1.5;
    assert!(matches!(
        write_glb(&mesh, &GlbOptions::default()),
        Err(ExportError::BaseColorOutOfRange { material: 1, .. })
    ));

    let mut mesh = cube();
    mesh.normals = Some(vec![Vector3::zeros(); mesh.vertex_count()]);
    assert_eq!(
        write_glb(&mesh, &GlbOptions::default()),
        Err(ExportError::ZeroNormal { vertex: 0 })
    );

    let mut mesh = cube();
    mesh.morph_targets[2].name = "jaw_open".into();
    assert_eq!(
        write_glb(&mesh, &GlbOptions::default()),
        Err(ExportError::DuplicateTargetName {
            name: "jaw_open".into()
        })
    );
}

#[test]
fn wrong_mime_is_an_error() {
    let png = tiny_png();
    let export = |mime_type: &str, bytes: &[u8]| {
        let textures = [(0, TextureImage { mime_type, bytes })];
        let options = GlbOptions {
            textures: &textures,
            ..GlbOptions::default()
        };
        write_glb(&cube(), &options)
    };
    let err = export("image/jpeg", &png).unwrap_err();
    assert_eq!(
        err,
        ExportError::MimeMismatch {
            index: 0,
            mime: "image/jpeg"
        }
    );
    assert!(err.to_string().contains("options.textures[0]"), "{err}");
    assert_eq!(
        export("image/gif", b"GIF89a"),
        Err(ExportError::UnsupportedMime {
            index: 0,
            mime: "image/gif".into()
        })
    );
    assert!(matches!(
        export("image/png", &[0xFF, 0xD8, 0xFF, 0xE0]),
        Err(ExportError::MimeMismatch { .. })
    ));
    // The signature is all that is checked: the image itself is embedded as is.
    assert!(export("image/jpeg", &[0xFF, 0xD8, 0xFF, 0xE0, 0, 0x10]).is_ok());
}

#[test]
fn texture_for_a_missing_material_or_without_uvs_is_an_error() {
    let png = tiny_png();
    let image = TextureImage {
        mime_type: "image/png",
        bytes: &png,
    };
    let export = |mesh: &Mesh, textures: &[(usize, TextureImage)]| {
        let options = GlbOptions {
            textures,
            ..GlbOptions::default()
        };
        write_glb(mesh, &options)
    };
    assert_eq!(
        export(&cube(), &[(2, image)]),
        Err(ExportError::TextureMaterialOutOfRange {
            index: 0,
            material: 2,
            count: 2
        })
    );
    assert_eq!(
        export(&cube(), &[(1, image), (1, image)]),
        Err(ExportError::DuplicateTexture {
            index: 1,
            material: 1
        })
    );
    let mut no_uvs = cube();
    no_uvs.uvs = None;
    assert_eq!(
        export(&no_uvs, &[(0, image)]),
        Err(ExportError::TextureWithoutUvs)
    );
}

#[test]
fn bad_landmarks_are_an_error() {
    let export = |sets: &[LandmarkSet]| {
        let options = GlbOptions {
            landmarks: sets,
            ..GlbOptions::default()
        };
        write_glb(&cube(), &options)
    };
    let set = |scheme, points| LandmarkSet { scheme, points };
    assert_eq!(
        export(&[set("a", vec![]), set("a", vec![])]),
        Err(ExportError::DuplicateLandmarkScheme { scheme: "a".into() })
    );
    assert_eq!(
        export(&[set("a", vec![("x", [0.0; 3]), ("x", [1.0; 3])])]),
        Err(ExportError::DuplicateLandmark {
            scheme: "a".into(),
            name: "x".into()
        })
    );
    assert_eq!(
        export(&[set("a", vec![("x", [0.0, f64::NAN, 0.0])])]),
        Err(ExportError::NonFiniteLandmark {
            scheme: "a".into(),
            name: "x".into()
        })
    );
}

// ---------------------------------------------------------------------------------------
// Khronos glTF-Validator

fn workspace_root() -> PathBuf {
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"));
    manifest
        .ancestors()
        .nth(2)
        .expect("crates/facefit-core is two levels down")
        .to_path_buf()
}

/// `target/glb-artifacts` under `CARGO_TARGET_DIR` (relative to the workspace root if
/// relative) or the workspace's `target`.
fn artifact_dir() -> PathBuf {
    let target = match std::env::var_os("CARGO_TARGET_DIR") {
        Some(dir) => workspace_root().join(dir),
        None => workspace_root().join("target"),
    };
    target.join("glb-artifacts")
}

#[test]
fn gltf_validator_reports_no_errors_or_warnings() {
    let png = tiny_png();
    let cube = cube();
    let mut plain = cube.clone();
    plain.uvs = None;
    plain.morph_targets.clear();
    plain.parts = vec![Part {
        name: "all".into(),
        material: None,
        triangles: 0..12,
    }];
    plain.materials.clear();
    let fixtures = [
        ("cube_full", cube_glb(&cube, &png, &landmark_sets())),
        (
            "cube_plain",
            write_glb(&plain, &GlbOptions::default()).unwrap(),
        ),
        (
            "grid_u32",
            write_glb(&big_grid(), &GlbOptions::default()).unwrap(),
        ),
        (
            "cube_animated",
            write_glb(
                &cube,
                &GlbOptions {
                    animation: Some(&MorphAnimation {
                        name: "cycle".into(),
                        times: vec![0.0, 0.5, 1.0],
                        weights: vec![0.0, 0.0, 0.0, 1.0, 0.5, 0.0, 0.0, 0.0, 1.0],
                    }),
                    ..GlbOptions::default()
                },
            )
            .unwrap(),
        ),
    ];
    let dir = artifact_dir();
    std::fs::create_dir_all(&dir).unwrap();
    let files: Vec<PathBuf> = fixtures
        .iter()
        .map(|(name, glb)| {
            let path = dir.join(format!("{name}.glb"));
            std::fs::write(&path, glb).unwrap();
            path
        })
        .collect();

    let root = workspace_root();
    let tool = root.join("tools/validate-gltf");
    let has_node = Command::new("node")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !has_node || !tool.join("node_modules/gltf-validator").is_dir() {
        let why = "needs `node` and `npm ci --prefix tools/validate-gltf`";
        assert!(std::env::var_os("CI").is_none(), "glTF validation {why}");
        eprintln!(
            "SKIPPED: glTF validation {why}; GLBs are in {}",
            dir.display()
        );
        return;
    }
    let output = Command::new("node")
        .arg(tool.join("validate.mjs"))
        .args(&files)
        .current_dir(&root)
        .output()
        .expect("node runs");
    let report = String::from_utf8_lossy(&output.stdout);
    eprintln!("{report}{}", String::from_utf8_lossy(&output.stderr));
    assert!(
        output.status.success(),
        "gltf-validator found errors or warnings:\n{report}"
    );
    assert_eq!(
        report.lines().filter(|l| l.contains(": ok ")).count(),
        files.len()
    );
}

#[test]
fn encoding_beside_the_geometry_writes_the_same_bytes() {
    let mesh = cube();
    let png = tiny_png();
    let landmarks = landmark_sets();
    let options = cube_options(&[], &landmarks);
    let (glb, image) =
        write_glb_encoding(&mesh, &options, &[0], || ("image/png", png.clone())).unwrap();
    assert_eq!(image, png);
    assert_eq!(glb, cube_glb(&mesh, &png, &landmarks));
    // The encoded image is checked as a given one is.
    assert!(matches!(
        write_glb_encoding(&mesh, &options, &[0], || ("image/jpeg", png.clone())),
        Err(ExportError::MimeMismatch { .. })
    ));
    assert!(matches!(
        write_glb_encoding(&mesh, &options, &[7], || ("image/png", png.clone())),
        Err(ExportError::TextureMaterialOutOfRange { material: 7, .. })
    ));
}
