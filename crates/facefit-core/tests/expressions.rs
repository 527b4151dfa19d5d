//! Expressions on the real default head and on fitted heads: what each muscle expression
//! moves (in mm, at the landmarks) and what it leaves alone, symmetry, exact neutrality at
//! zero, blendshape transfer without fold-overs, and front renders saved as PNG under
//! target/expression-artifacts/ for a person to judge.

use std::path::PathBuf;

use facefit_core::camera::Camera;
use facefit_core::deform::{self, DeformConfig, RegionWeights};
use facefit_core::expressions::{
    Activation, Expression, ExpressionOptions, LocalTransforms, Rig, ShapeNames, morph_targets,
    transfer_shapes,
};
use facefit_core::photo::{LinearRgb, encode_png};
use facefit_core::raster::rasterize;
use facefit_core::template::{self, PartKind, Template};
use nalgebra::{Matrix3, Point3, Vector3};

fn fixture() -> &'static (Template, RegionWeights) {
    deform::default_prepared().expect("the built-in template decodes")
}

fn landmark(t: &Template, name: &str) -> usize {
    let s = t.scheme("facefit48").unwrap();
    let i = s
        .scheme
        .landmarks
        .iter()
        .position(|l| l.name == name)
        .unwrap();
    match s.bindings[i].point {
        template::SurfacePoint::Vertex(p) => p as usize,
        template::SurfacePoint::Barycentric { .. } => panic!("{name} is not at a vertex"),
    }
}

fn field(t: &Template, w: &RegionWeights, e: Expression) -> Vec<Vector3<f64>> {
    let rig = Rig::build(t, w, &t.mesh.positions).unwrap();
    rig.field(&t.mesh.positions, &e.activation())
}

/// Displacement of landmark `name` in mm.
fn mm(t: &Template, f: &[Vector3<f64>], name: &str) -> Vector3<f64> {
    f[landmark(t, name)] * 1e3
}

fn artifacts() -> PathBuf {
    let dir = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../target"))
        .join("expression-artifacts");
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A front render of the head at `positions`, shaded by a light from above left, as PNG.
fn render(t: &Template, positions: &[Point3<f64>], name: &str) {
    let triangles = t.mesh.position_triangles();
    let (w, h) = (480u32, 560u32);
    let camera = Camera::look_at(
        Point3::new(0.0, 0.01, 0.75),
        Point3::new(0.0, 0.0, 0.05),
        Vector3::y(),
        1700.0,
        [f64::from(w) / 2.0, f64::from(h) / 2.0],
    );
    let raster = rasterize(positions, &triangles, &camera.raster_view(w, h), true).unwrap();
    let light = Vector3::new(-0.4, 0.5, 1.0).normalize();
    let pixels = raster.shade([0.02, 0.02, 0.03], |tri, _| {
        let [a, b, c] = triangles[tri as usize].map(|p| positions[p as usize]);
        let n = (b - a).cross(&(c - a)).normalize();
        let lambert = n.dot(&light).max(0.0) as f32;
        let albedo = match t
            .mesh
            .part_of_triangle(tri as usize)
            .map(|i| t.part_kinds[i])
        {
            Some(PartKind::Skin) => [0.62, 0.42, 0.33],
            Some(PartKind::Eye) => [0.8, 0.8, 0.8],
            _ => [0.7, 0.3, 0.3],
        };
        albedo.map(|c| c * (0.12 + 0.88 * lambert))
    });
    let png = encode_png(&LinearRgb {
        width: w,
        height: h,
        pixels,
    });
    std::fs::write(artifacts().join(format!("{name}.png")), png).unwrap();
}

fn moved(base: &[Point3<f64>], d: &[Vector3<f64>]) -> Vec<Point3<f64>> {
    base.iter().zip(d).map(|(p, d)| p + d).collect()
}

/// Per triangle: whether a front or 45° view of the neutral head at `positions` sees it
/// (the inside of the lips, the mouth and the eye sockets are hidden).
fn visible_triangles(t: &Template, positions: &[Point3<f64>]) -> Vec<bool> {
    let triangles = t.mesh.position_triangles();
    let mut seen = vec![false; triangles.len()];
    for yaw in [-45.0, 0.0, 45.0] {
        let camera = Camera::orbit(yaw, 0.0, 0.6, 2000.0, [500.0, 500.0]);
        let raster =
            rasterize(positions, &triangles, &camera.raster_view(1000, 1000), true).unwrap();
        for &tri in &raster.triangle {
            if tri != facefit_core::raster::Raster::EMPTY {
                seen[tri as usize] = true;
            }
        }
    }
    seen
}

/// Per triangle: whether its normal turns by more than 90° between `a` and `b`.
fn inverted_set(t: &Template, a: &[Point3<f64>], b: &[Point3<f64>]) -> Vec<bool> {
    t.mesh
        .triangles
        .iter()
        .map(|tri| {
            let [p, q, r] = tri.map(|v| t.mesh.vertex_position[v as usize] as usize);
            let before = (a[q] - a[p]).cross(&(a[r] - a[p]));
            let after = (b[q] - b[p]).cross(&(b[r] - b[p]));
            before.norm() > 0.0 && before.dot(&after) < 0.0
        })
        .collect()
}

/// Per triangle of `t`, the normal a shape moving template positions by `shape` asks of
/// the fitted head `head`: the fit's exact deformation gradient of the triangle (two edges
/// and the normal scaled by 1/√|n|, as Sumner & Popović frame it) applied to the template's
/// moved triangle. `None` for a degenerate triangle.
fn wanted_normals(
    t: &Template,
    head: &[Point3<f64>],
    shape: &[Vector3<f32>],
) -> Vec<Option<Vector3<f64>>> {
    let rest = &t.mesh.positions;
    let frame = |ps: &[Point3<f64>], [a, b, c]: [u32; 3]| {
        let [a, b, c] = [a, b, c].map(|v| ps[v as usize]);
        let n = (b - a).cross(&(c - a));
        Matrix3::from_columns(&[b - a, c - a, n / n.norm().sqrt()])
    };
    t.mesh
        .position_triangles()
        .into_iter()
        .map(|tri| {
            let f = frame(head, tri) * frame(rest, tri).try_inverse()?;
            let [a, b, c] = tri.map(|v| rest[v as usize] + shape[v as usize].cast::<f64>());
            let n = (f * (b - a)).cross(&(f * (c - a)));
            (n.iter().all(|x| x.is_finite()) && n.norm() > 0.0).then_some(n)
        })
        .collect()
}

/// How many triangles of `head` moved by `deltas` face away from their `wanted` normal
/// (folded by the transfer), and how many turn more than 45° from it.
fn transfer_folds(
    t: &Template,
    head: &[Point3<f64>],
    deltas: &[Vector3<f32>],
    wanted: &[Option<Vector3<f64>>],
) -> (usize, usize) {
    let (mut folded, mut far) = (0, 0);
    for (tri, wanted) in t.mesh.position_triangles().into_iter().zip(wanted) {
        let Some(wanted) = wanted else { continue };
        let [a, b, c] = tri.map(|v| head[v as usize] + deltas[v as usize].cast::<f64>());
        let n = (b - a).cross(&(c - a));
        let cos = n.dot(wanted) / (n.norm() * wanted.norm());
        // A NaN (a triangle squashed to nothing) counts against the transfer.
        folded += usize::from(cos.is_nan() || cos <= 0.0);
        far += usize::from(cos.is_nan() || cos <= std::f64::consts::FRAC_1_SQRT_2);
    }
    (folded, far)
}

#[test]
fn each_expression_moves_what_it_should() {
    let (t, w) = fixture();
    let fields: Vec<Vec<Vector3<f64>>> = Expression::ALL.iter().map(|&e| field(t, w, e)).collect();
    let f = |e: Expression| &fields[Expression::ALL.iter().position(|&x| x == e).unwrap()];
    for (e, d) in Expression::ALL.iter().zip(&fields) {
        let corner = mm(t, d, "mouth_corner_l");
        eprintln!(
            "{:9}: mouth corner L {:+.1?} mm, brow inner L {:+.1?}, brow mid L {:+.1?}, menton {:+.1?}, \
             upper lip {:+.1?}, alar L {:+.1?}",
            e.name(),
            corner.as_slice(),
            mm(t, d, "brow_inner_l").as_slice(),
            mm(t, d, "brow_mid_l").as_slice(),
            mm(t, d, "menton").as_slice(),
            mm(t, d, "upper_lip_l").as_slice(),
            mm(t, d, "alar_l").as_slice(),
        );
        render(t, &moved(&t.mesh.positions, d), e.name());
    }
    render(t, &t.mesh.positions, "neutral");

    // Happiness: the mouth corners go up, out and back by a smile's few millimetres.
    let c = mm(t, f(Expression::Happiness), "mouth_corner_l");
    assert!(c.y > 3.0 && c.y < 12.0 && c.x > 1.0 && c.z < 0.0, "{c:?}");
    // Sadness: inner brows up, mouth corners down.
    let d = f(Expression::Sadness);
    assert!(
        mm(t, d, "brow_inner_l").y > 1.5,
        "{:?}",
        mm(t, d, "brow_inner_l")
    );
    assert!(mm(t, d, "mouth_corner_l").y < -1.5);
    // Anger: the inner brows drawn down and together.
    let b = mm(t, f(Expression::Anger), "brow_inner_l");
    assert!(b.y < -0.5 && b.x < -0.5, "{b:?}");
    // Fear: inner brows up, jaw dropped a little.
    let d = f(Expression::Fear);
    assert!(mm(t, d, "brow_inner_l").y > 2.0 && mm(t, d, "menton").y < -3.0);
    // Surprise: all of the brow up, the jaw open.
    let d = f(Expression::Surprise);
    for name in ["brow_inner_l", "brow_mid_l", "brow_outer_l"] {
        assert!(mm(t, d, name).y > 2.5, "{name}: {:?}", mm(t, d, name));
    }
    assert!(mm(t, d, "menton").y < -8.0 && mm(t, d, "lower_lip_mid").y < -5.0);
    // Disgust: the upper lip and the nose wings go up.
    let d = f(Expression::Disgust);
    assert!(mm(t, d, "upper_lip_l").y > 1.5 && mm(t, d, "alar_l").y > 1.0);

    // Nothing moves on the back of the head, the eyes or the upper teeth.
    let skin = skin_positions(t);
    let back_of_head = |p: usize| t.mesh.positions[p].z < -0.02;
    let rigid_upper = |p: usize| {
        t.regions[p] != facefit_core::regions::Region::LowerJaw
            && !skin[p]
            && t.mesh.positions[p].y > -0.03
    };
    for (e, d) in Expression::ALL.iter().zip(&fields) {
        let worst = (0..d.len())
            .filter(|&p| back_of_head(p) || rigid_upper(p))
            .map(|p| d[p].norm())
            .fold(0.0, f64::max);
        assert_eq!(
            worst,
            0.0,
            "{} moves the back of the head or the eyes",
            e.name()
        );
    }
}

/// Whether each position is on a skin part.
fn skin_positions(t: &Template) -> Vec<bool> {
    let mut skin = vec![false; t.mesh.positions.len()];
    for (part, kind) in t.mesh.parts.iter().zip(&t.part_kinds) {
        if *kind == PartKind::Skin {
            for tri in &t.mesh.triangles[part.triangles.clone()] {
                for &v in tri {
                    skin[t.mesh.vertex_position[v as usize] as usize] = true;
                }
            }
        }
    }
    skin
}

#[test]
fn zero_contraction_is_exactly_neutral_and_fields_add_up_in_any_order() {
    let (t, w) = fixture();
    let rig = Rig::build(t, w, &t.mesh.positions).unwrap();
    let ps = &t.mesh.positions;
    let zero = Activation {
        muscles: &[
            ("zygomatic_major", 0.0),
            ("frontalis_inner", 0.0),
            ("corrugator", 0.0),
        ],
        sphincter: 0.0,
        jaw_deg: 0.0,
    };
    assert!(rig.field(ps, &zero).iter().all(|d| *d == Vector3::zeros()));

    // Anger's muscles in reverse order: the same field (fields are summed, not applied
    // one after the other).
    let anger = Expression::Anger.activation();
    let reversed: Vec<(&str, f64)> = anger.muscles.iter().rev().copied().collect();
    let reversed: &'static [(&str, f64)] = Box::leak(reversed.into_boxed_slice());
    let a = rig.field(ps, &anger);
    let b = rig.field(
        ps,
        &Activation {
            muscles: reversed,
            ..anger
        },
    );
    let worst = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).norm())
        .fold(0.0, f64::max);
    assert!(worst < 1e-15, "{worst}");
    // And each expression undone is neutral again: p + d − d.
    let back: Vec<Point3<f64>> = moved(ps, &a).iter().zip(&a).map(|(p, d)| p - d).collect();
    let worst = back
        .iter()
        .zip(ps)
        .map(|(x, y)| (x - y).norm())
        .fold(0.0, f64::max);
    assert!(worst < 1e-12, "{worst}");
}

#[test]
fn bilateral_expressions_are_mirror_symmetric() {
    let (t, w) = fixture();
    let mirror = t.mesh.mirror_positions(2e-5);
    for e in Expression::ALL {
        let d = field(t, w, e);
        let mut worst = 0.0f64;
        for (p, m) in mirror.iter().enumerate() {
            if let Some(m) = *m {
                let flipped = Vector3::new(-d[m].x, d[m].y, d[m].z);
                worst = worst.max((d[p] - flipped).norm());
            }
        }
        eprintln!("{}: worst asymmetry {:.1} µm", e.name(), worst * 1e6);
        assert!(worst < 1e-4, "{}: {worst}", e.name());
    }
}

/// A fitted head: the template deformed so that its `facefit48` landmarks land on those of
/// ICT identity `k` at `gain` standard deviations.
fn fitted(k: usize, gain: f64) -> Vec<Point3<f64>> {
    let (t, w) = fixture();
    let lib = template::default_shapes(t).unwrap();
    let delta = lib.set("identities").unwrap().decode(k);
    let s = t.scheme("facefit48").unwrap();
    let disp: Vec<(&str, Vector3<f64>)> = s
        .scheme
        .landmarks
        .iter()
        .map(|l| {
            let p = landmark(t, &l.name);
            (l.name.as_str(), delta[p].cast::<f64>() * gain)
        })
        .collect();
    deform::deform(t, w, "facefit48", &disp, &DeformConfig::default())
        .unwrap()
        .positions
}

/// The displacement a shape stands for at full weight: ARKit's `mouthClose` is a
/// corrective that closes the lips of an open jaw, so it is only meaningful on top of
/// `jawOpen` (alone, ICT's own `mouthClose` pushes the lips through each other).
fn full_weight(name: &str, deltas: &dyn Fn(&str) -> Vec<Vector3<f32>>) -> Vec<Vector3<f32>> {
    let mut d = deltas(name);
    if name == "mouthClose" {
        d.iter_mut()
            .zip(deltas("jawOpen"))
            .for_each(|(a, b)| *a += b);
    }
    d
}

#[test]
fn transferred_blendshapes_keep_the_topology_and_do_not_fold() {
    let (t, _) = fixture();
    let lib = template::default_shapes(t).unwrap();
    let set = lib.set("expressions").unwrap();
    // On the template itself the transfer is the identity.
    let own = LocalTransforms::between(&t.mesh, &t.mesh.positions);
    let jaw = set.index_of("jawOpen").unwrap();
    let worst = own
        .carry(set, jaw)
        .iter()
        .zip(set.decode(jaw))
        .map(|(a, b)| (a - b).norm())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-6, "{worst}");

    let with = |ps: &[Point3<f64>], d: &[Vector3<f32>]| -> Vec<Point3<f64>> {
        ps.iter().zip(d).map(|(p, d)| p + d.cast::<f64>()).collect()
    };
    let template_shape = |name: &str| set.decode(set.index_of(name).unwrap());
    // ICT's own shapes invert a few triangles at full weight, mostly inside the lips:
    // that is the baseline a transfer is judged against.
    let names: Vec<&str> = set.names().collect();
    let own_folds: Vec<Vec<bool>> = names
        .iter()
        .map(|n| {
            inverted_set(
                t,
                &t.mesh.positions,
                &with(&t.mesh.positions, &full_weight(n, &template_shape)),
            )
        })
        .collect();

    for (k, gain) in [(0, 1.0), (1, 2.0), (3, 3.0)] {
        let head = fitted(k, gain);
        let seen = visible_triangles(t, &head);
        let transforms = LocalTransforms::between(&t.mesh, &head);
        let targets = transfer_shapes(set, &transforms, ShapeNames::Template);
        assert_eq!(targets.len(), 53);
        let carried = |name: &str| {
            targets
                .iter()
                .find(|x| x.name == name)
                .unwrap()
                .deltas
                .clone()
        };
        let (mut visible, mut hidden, mut copied) = (Vec::new(), 0, 0);
        let (mut folded, mut far, mut copied_far) = (Vec::new(), 0, 0);
        for (name, own) in names.iter().zip(&own_folds) {
            let target = carried(name);
            assert_eq!(target.len(), t.mesh.positions.len());
            // Against the normal each triangle should have (the fit's map of the
            // template's moved triangle): no triangle of any shape may face away from it,
            // seen or hidden.
            let wanted = wanted_normals(t, &head, &template_shape(name));
            let (f, n) = transfer_folds(t, &head, &target, &wanted);
            if f > 0 {
                folded.push((name.to_string(), f));
            }
            far += n;
            copied_far += transfer_folds(t, &head, &template_shape(name), &wanted).1;
            let new_folds = |d: &[Vector3<f32>]| -> Vec<bool> {
                inverted_set(t, &head, &with(&head, d))
                    .iter()
                    .zip(own)
                    .map(|(a, b)| *a && !*b)
                    .collect()
            };
            let folds = new_folds(&full_weight(name, &carried));
            let n = folds.iter().zip(&seen).filter(|(f, s)| **f && **s).count();
            hidden += folds.iter().filter(|f| **f).count() - n;
            // The same shape copied without turning, for comparison.
            copied += new_folds(&full_weight(name, &template_shape))
                .iter()
                .zip(&seen)
                .filter(|(f, s)| **f && **s)
                .count();
            if n > 0 {
                visible.push((name.to_string(), n));
            }
        }
        eprintln!(
            "identity {k} ×{gain}: triangles facing away from the normal the shape gives them: \
             {folded:?}; turned > 45° from it: {far} (deltas copied unturned: {copied_far}); \
             normal turned > 90° from the fitted neutral (beyond the template's own shape): \
             visible {visible:?}, hidden inside the mouth/eyes {hidden}; deltas copied \
             unturned: visible {copied}"
        );
        assert!(folded.is_empty(), "identity {k} ×{gain}: folded {folded:?}");
        assert!(
            far < copied_far,
            "identity {k} ×{gain}: {far} triangles > 45° off, copying gives {copied_far}"
        );
        // A realistic head (1σ): no more visible folds than copying the deltas unturned.
        // An extreme one (3σ): a handful (eyelids, lip rolls), of ~48,000 triangles.
        let total: usize = visible.iter().map(|(_, n)| n).sum();
        let bound = if gain <= 1.0 { copied } else { 25 };
        assert!(
            total <= bound,
            "{visible:?}: {total} visible folds, bound {bound}"
        );
        if k == 3 {
            for name in ["jawOpen", "mouthSmile_L", "eyeBlink_L", "browInnerUp_L"] {
                let d: Vec<Vector3<f64>> = carried(name).iter().map(|v| v.cast()).collect();
                render(t, &moved(&head, &d), &format!("fitted-{name}"));
            }
            render(t, &head, "fitted-neutral");
        }
    }
}

#[test]
fn morph_targets_of_a_fitted_head_carry_both_kinds_with_arkit_names() {
    let (t, w) = fixture();
    let lib = template::default_shapes(t).unwrap();
    let head = fitted(1, 2.0);
    let options = ExpressionOptions {
        names: ShapeNames::Arkit,
        ..ExpressionOptions::default()
    };
    let targets = morph_targets(t, w, lib.set("expressions"), &head, &options).unwrap();
    let names: Vec<&str> = targets.iter().map(|x| x.name.as_str()).collect();
    assert_eq!(
        &names[..6],
        [
            "happiness",
            "sadness",
            "anger",
            "fear",
            "surprise",
            "disgust"
        ]
    );
    // 53 ICT shapes, with browInnerUp and cheekPuff merged as in ARKit: 51.
    assert_eq!(names.len(), 6 + 51, "{names:?}");
    for n in [
        "jawOpen",
        "mouthSmileLeft",
        "eyeBlinkRight",
        "browInnerUp",
        "cheekPuff",
    ] {
        assert!(names.contains(&n), "{n} missing from {names:?}");
    }
    // The expressions on the fitted head still do what they do on the template.
    let happy = &targets[0].deltas[landmark(t, "mouth_corner_l")];
    assert!(happy.y > 0.003, "{happy:?}");
}

/// Cosine of the turn (30°) past which a forehead triangle counts as creased.
const CREASE_COS: f64 = 0.866;

/// Skin triangles the muscles of an expression fold (normal reversed), and forehead
/// triangles they crease (normal turned by more than 30°). Waters' fields compress the skin towards a muscle's
/// attachment; too much compression, or overlapping muscles adding up, folded the
/// forehead into a ridge below the hairline. The jaw's rotation is left out here: where
/// its weight fades, under the jaw's angle and at the inner lips, an open jaw shears the
/// skin, and that is printed, not asserted.
#[test]
fn muscle_expressions_neither_fold_nor_crease_the_skin() {
    let (t, w) = fixture();
    let rig = Rig::build(t, w, &t.mesh.positions).unwrap();
    let skin_triangles: Vec<usize> = t
        .mesh
        .parts
        .iter()
        .zip(&t.part_kinds)
        .filter(|(_, k)| **k == PartKind::Skin)
        .flat_map(|(p, _)| p.triangles.clone())
        .collect();
    let normal = |ps: &[Point3<f64>], tri: usize| {
        let [p, q, r] = t.mesh.triangles[tri].map(|v| t.mesh.vertex_position[v as usize] as usize);
        (ps[q] - ps[p]).cross(&(ps[r] - ps[p]))
    };
    let on_forehead = |tri: usize| {
        t.mesh.triangles[tri].iter().all(|&v| {
            t.regions[t.mesh.vertex_position[v as usize] as usize]
                == facefit_core::regions::Region::Forehead
        })
    };
    let damage = |activation: &Activation| {
        let after = moved(&t.mesh.positions, &rig.field(&t.mesh.positions, activation));
        let (mut folded, mut creased) = (0, 0);
        for &tri in &skin_triangles {
            let (a, b) = (normal(&t.mesh.positions, tri), normal(&after, tri));
            if a.norm() == 0.0 {
                continue;
            }
            let cos = a.dot(&b) / (a.norm() * b.norm());
            // A NaN (a triangle collapsed to nothing) counts as folded.
            folded += usize::from(cos.is_nan() || cos <= 0.0);
            creased += usize::from((cos.is_nan() || cos <= CREASE_COS) && on_forehead(tri));
        }
        (folded, creased)
    };
    let (mut muscles, mut whole) = (Vec::new(), Vec::new());
    for &e in &Expression::ALL {
        let activation = e.activation();
        muscles.push((
            e.name(),
            damage(&Activation {
                jaw_deg: 0.0,
                ..activation
            }),
        ));
        whole.push((e.name(), damage(&activation)));
    }
    eprintln!(
        "skin triangles folded, forehead triangles turned > 30°, per expression, muscles \
         alone: {muscles:?}; \
         with the jaw: {whole:?}"
    );
    for (name, (folded, creased)) in muscles {
        assert_eq!(folded, 0, "{name} folds {folded} skin triangles");
        assert_eq!(creased, 0, "{name} creases {creased} forehead triangles");
    }
}
