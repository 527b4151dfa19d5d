//! Behaviour of the RBF interpolants (SPEC §2–§3) on the default template's 48 feature
//! points and on generated point sets: exactness, affine reproduction, linearity,
//! locality of the compact kernels, error reporting, and the thinning into levels.

use std::sync::OnceLock;

use facefit_core::rbf::{
    self, Kernel, Levels, Multilevel, MultilevelConfig, Polynomial, RbfError, ThinningConfig,
    WendlandKind, fit, fit_multilevel, thin,
};
use facefit_core::template::{self, Template};
use nalgebra::{Matrix3, Point3, Vector3};
use proptest::prelude::*;

fn template() -> &'static Template {
    static T: OnceLock<Template> = OnceLock::new();
    T.get_or_init(|| template::default_template().unwrap())
}

/// The template's 48 feature points (metres) and their region ids.
fn features() -> (Vec<Point3<f64>>, Vec<u8>) {
    let t = template();
    let points = t
        .landmark_positions("facefit48")
        .unwrap()
        .into_iter()
        .map(|(_, p)| p)
        .collect();
    let regions = t
        .scheme("facefit48")
        .unwrap()
        .scheme
        .landmarks
        .iter()
        .map(|l| l.region.id())
        .collect();
    (points, regions)
}

/// Deterministic pseudo-random numbers in [-1, 1) (SplitMix64).
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 52) as f64 - 1.0
    }
    fn vector(&mut self, scale: f64) -> Vector3<f64> {
        Vector3::new(self.next(), self.next(), self.next()) * scale
    }
}

fn random_values(n: usize, scale: f64, seed: u64) -> Vec<Vector3<f64>> {
    let mut rng = Rng(seed);
    (0..n).map(|_| rng.vector(scale)).collect()
}

fn diag(points: &[Point3<f64>]) -> f64 {
    rbf::bbox_diagonal(points)
}

/// Every kernel, with lengths relative to the point set's size.
fn kernels(points: &[Point3<f64>]) -> Vec<Kernel> {
    let d = diag(points);
    vec![
        Kernel::Wendland31 { support: 0.5 * d },
        Kernel::Wendland32 { support: 0.5 * d },
        Kernel::Exponential { scale: 0.3 * d },
        Kernel::Biharmonic,
        Kernel::Triharmonic,
    ]
}

fn max_error(got: &[Vector3<f64>], want: &[Vector3<f64>]) -> f64 {
    got.iter()
        .zip(want)
        .map(|(g, w)| (g - w).norm())
        .fold(0.0, f64::max)
}

fn max_norm(v: &[Vector3<f64>]) -> f64 {
    v.iter().map(|x| x.norm()).fold(0.0, f64::max)
}

fn assert_exact(got: &[Vector3<f64>], want: &[Vector3<f64>], what: &str) {
    let rel = max_error(got, want) / max_norm(want);
    assert!(rel < 1e-9, "{what}: relative error at centres {rel:e}");
}

#[test]
fn every_kernel_and_polynomial_interpolates_the_centres() {
    let (points, _) = features();
    let values = random_values(points.len(), 0.01, 1);
    for kernel in kernels(&points) {
        for polynomial in [Polynomial::None, Polynomial::Affine] {
            let f = fit(&points, &values, kernel, polynomial).unwrap();
            assert_exact(
                &f.eval_many(&points),
                &values,
                &format!("{kernel:?} {polynomial:?}"),
            );
            assert_eq!(f.centres(), &points[..]);
        }
    }
}

#[test]
fn fits_do_not_depend_on_units_or_origin() {
    // Millimetres far from the origin: the normalised frame must absorb both.
    let (points, _) = features();
    let values = random_values(points.len(), 0.01, 2);
    let far: Vec<Point3<f64>> = points
        .iter()
        .map(|p| Point3::from(p.coords * 1000.0 + Vector3::repeat(5e4)))
        .collect();
    let probes: Vec<Point3<f64>> = template()
        .mesh
        .positions
        .iter()
        .step_by(97)
        .copied()
        .collect();
    let far_probes: Vec<Point3<f64>> = probes
        .iter()
        .map(|p| Point3::from(p.coords * 1000.0 + Vector3::repeat(5e4)))
        .collect();
    for kernel in kernels(&points) {
        let far_kernel = match kernel {
            Kernel::Wendland31 { support } => Kernel::Wendland31 {
                support: support * 1000.0,
            },
            Kernel::Wendland32 { support } => Kernel::Wendland32 {
                support: support * 1000.0,
            },
            Kernel::Exponential { scale } => Kernel::Exponential {
                scale: scale * 1000.0,
            },
            k => k,
        };
        let a = fit(&points, &values, kernel, Polynomial::Affine)
            .unwrap()
            .eval_many(&probes);
        let b = fit(&far, &values, far_kernel, Polynomial::Affine)
            .unwrap()
            .eval_many(&far_probes);
        assert!(
            max_error(&a, &b) < 1e-9 * max_norm(&a),
            "{kernel:?}: {:e}",
            max_error(&a, &b)
        );
    }
}

#[test]
fn affine_term_reproduces_affine_data_everywhere() {
    let (points, _) = features();
    let m = Matrix3::new(0.1, -0.2, 0.05, 0.3, 0.02, -0.1, -0.05, 0.15, 0.2);
    let t = Vector3::new(0.01, -0.02, 0.003);
    let values: Vec<Vector3<f64>> = points.iter().map(|p| m * p.coords + t).collect();
    let probes: Vec<Point3<f64>> = template()
        .mesh
        .positions
        .iter()
        .step_by(31)
        .copied()
        .collect();
    let want: Vec<Vector3<f64>> = probes.iter().map(|p| m * p.coords + t).collect();
    for kernel in kernels(&points) {
        let f = fit(&points, &values, kernel, Polynomial::Affine).unwrap();
        let err = max_error(&f.eval_many(&probes), &want) / max_norm(&want);
        assert!(err < 1e-9, "{kernel:?}: {err:e}");
        let (fm, ft) = f.affine();
        assert!(
            (fm - m).norm() < 1e-9 && (ft - t).norm() < 1e-9,
            "{kernel:?}"
        );
    }
    // The multilevel interpolant's level-0 fit takes all of it.
    let levels = thin(&points, &features().1, &ThinningConfig::default()).unwrap();
    let s = fit_multilevel(&points, &values, &levels, &MultilevelConfig::default()).unwrap();
    let err = max_error(&s.eval_many(&probes), &want) / max_norm(&want);
    assert!(err < 1e-9, "multilevel: {err:e}");
}

#[test]
fn degenerate_spans_reduce_the_affine_term() {
    // Coplanar (z = 0.2 x plane through a square grid), collinear, and tiny sets: exact
    // at the centres, and affine data reproduced on the span.
    let m = Matrix3::new(0.1, -0.2, 0.05, 0.3, 0.02, -0.1, -0.05, 0.15, 0.2);
    let t = Vector3::new(0.01, -0.02, 0.003);
    let planar: Vec<Point3<f64>> = (0..16)
        .map(|i| Point3::new((i % 4) as f64, (i / 4) as f64, 0.2 * (i % 4) as f64))
        .collect();
    let line: Vec<Point3<f64>> = (0..5)
        .map(|i| Point3::new(i as f64, 2.0 * i as f64, -(i as f64)))
        .collect();
    let cases: Vec<(&str, Vec<Point3<f64>>)> = vec![
        ("planar", planar),
        ("line", line),
        ("one", vec![Point3::new(1.0, 2.0, 3.0)]),
        (
            "two",
            vec![Point3::new(1.0, 2.0, 3.0), Point3::new(0.0, 1.0, 0.0)],
        ),
        (
            "three",
            vec![
                Point3::new(1.0, 2.0, 3.0),
                Point3::new(0.0, 1.0, 0.0),
                Point3::new(2.0, 0.0, 1.0),
            ],
        ),
    ];
    for (name, points) in cases {
        let values: Vec<Vector3<f64>> = points.iter().map(|p| m * p.coords + t).collect();
        // Probes on the span: midpoints and extrapolations of pairs of centres.
        let mut probes = points.clone();
        for a in 0..points.len() {
            for b in 0..points.len() {
                probes.push(points[a] + (points[b] - points[a]) * 1.7);
            }
        }
        let want: Vec<Vector3<f64>> = probes.iter().map(|p| m * p.coords + t).collect();
        for kernel in kernels(&points)
            .into_iter()
            .filter(|_| points.len() > 1)
            .chain([Kernel::Biharmonic])
        {
            let f = fit(&points, &values, kernel, Polynomial::Affine).unwrap();
            let err = max_error(&f.eval_many(&probes), &want) / max_norm(&want);
            assert!(err < 1e-9, "{name} {kernel:?}: {err:e}");
        }
        let s = fit_multilevel(
            &points,
            &values,
            &Levels::single(points.len()),
            &MultilevelConfig::default(),
        )
        .unwrap();
        assert_exact(&s.eval_many(&points), &values, name);
    }
}

#[test]
fn zero_data_give_zero_everywhere() {
    let (points, regions) = features();
    let zeros = vec![Vector3::zeros(); points.len()];
    let probes = &template().mesh.positions;
    for kernel in kernels(&points) {
        for polynomial in [Polynomial::None, Polynomial::Affine] {
            let f = fit(&points, &zeros, kernel, polynomial).unwrap();
            assert!(
                f.eval_many(probes).iter().all(|v| *v == Vector3::zeros()),
                "{kernel:?} {polynomial:?}"
            );
        }
    }
    let levels = thin(&points, &regions, &ThinningConfig::default()).unwrap();
    for per_level_affine in [false, true] {
        let config = MultilevelConfig {
            per_level_affine,
            ..MultilevelConfig::default()
        };
        let s = fit_multilevel(&points, &zeros, &levels, &config).unwrap();
        assert!(s.eval_many(probes).iter().all(|v| *v == Vector3::zeros()));
    }
}

#[test]
fn multilevel_interpolates_every_centre() {
    let (points, regions) = features();
    let values = random_values(points.len(), 0.01, 3);
    let levels = thin(&points, &regions, &ThinningConfig::default()).unwrap();
    for kernel in [WendlandKind::Phi31, WendlandKind::Phi32] {
        for per_level_affine in [false, true] {
            for alpha in [2.0, 10.0, 40.0] {
                let config = MultilevelConfig {
                    kernel,
                    alpha,
                    per_level_affine,
                    ..MultilevelConfig::default()
                };
                let s = fit_multilevel(&points, &values, &levels, &config).unwrap();
                assert_exact(&s.eval_many(&points), &values, &format!("{config:?}"));
                assert_eq!(s.supports.len(), 3);
                assert!(
                    s.supports.windows(2).all(|w| w[0] >= w[1]),
                    "{:?}",
                    s.supports
                );
                assert!(s.supports.iter().all(|&d| d > 0.0 && d <= diag(&points)));
                assert_eq!(s.levels().len(), 3);
            }
        }
    }
}

#[test]
fn multilevel_supports_follow_the_separation_distance_with_clamps() {
    let (points, regions) = features();
    let levels = thin(&points, &regions, &ThinningConfig::default()).unwrap();
    let values = random_values(points.len(), 0.01, 4);
    let s = fit_multilevel(&points, &values, &levels, &MultilevelConfig::default()).unwrap();
    let mut previous = f64::INFINITY;
    for (level, &delta) in levels.levels.iter().zip(&s.supports) {
        let pts: Vec<Point3<f64>> = level.iter().map(|&i| points[i]).collect();
        let q = rbf::separation_distance(&pts);
        let h = rbf::fill_distance(&pts, &points);
        let want = (10.0 * q).max(2.5 * h).min(diag(&points)).min(previous);
        assert!((delta - want).abs() <= 1e-15 * want, "{delta} vs {want}");
        previous = delta;
    }
}

#[test]
fn compact_kernel_has_no_influence_beyond_its_support() {
    // One non-zero value at a centre whose support holds no other centre: the
    // interpolant is that centre's bump and exactly zero farther than δ from it.
    let (points, _) = features();
    let j = 20;
    let nearest = (0..points.len())
        .filter(|&i| i != j)
        .map(|i| (points[i] - points[j]).norm())
        .fold(f64::INFINITY, f64::min);
    let delta = 0.9 * nearest;
    let mut values = vec![Vector3::zeros(); points.len()];
    values[j] = Vector3::new(0.0, 0.0, 0.01);
    let probes = &template().mesh.positions;
    for kernel in [
        Kernel::Wendland31 { support: delta },
        Kernel::Wendland32 { support: delta },
    ] {
        let f = fit(&points, &values, kernel, Polynomial::None).unwrap();
        let got = f.eval_many(probes);
        let mut inside = 0;
        for (p, v) in probes.iter().zip(&got) {
            if (p - points[j]).norm() >= delta {
                assert_eq!(*v, Vector3::zeros(), "{kernel:?} at {p}");
            } else if v.norm() > 0.0 {
                inside += 1;
            }
        }
        assert!(inside > 0, "{kernel:?}: the bump must move some vertex");
    }

    // Multilevel: farther than the coarsest support from every centre only the level-0
    // affine part remains, whatever the data.
    let values = random_values(points.len(), 0.01, 5);
    let levels = thin(&points, &features().1, &ThinningConfig::default()).unwrap();
    let config = MultilevelConfig {
        alpha: 1.0,
        ..MultilevelConfig::default()
    };
    let s: Multilevel = fit_multilevel(&points, &values, &levels, &config).unwrap();
    let (m, t) = s.affine();
    let mut far = 0;
    for (p, v) in probes.iter().zip(s.eval_many(probes)) {
        if points.iter().all(|c| (p - c).norm() >= s.supports[0]) {
            far += 1;
            assert!((v - (m * p.coords + t)).norm() <= 1e-15, "at {p}");
        }
    }
    assert!(
        far >= 10,
        "the test needs vertices outside every support: {far}"
    );
}

#[test]
fn inputs_are_validated() {
    let (points, regions) = features();
    let values = random_values(points.len(), 0.01, 6);
    let k = Kernel::Wendland31 { support: 0.1 };
    let a = Polynomial::Affine;

    let mut dup = points.clone();
    dup[30] = dup[7];
    assert_eq!(
        fit(&dup, &values, k, a).unwrap_err(),
        RbfError::DuplicateCentres { a: 7, b: 30 }
    );
    dup[30] = dup[7] + Vector3::new(1e-12, 0.0, 0.0);
    assert_eq!(
        fit(&dup, &values, k, a).unwrap_err(),
        RbfError::DuplicateCentres { a: 7, b: 30 }
    );

    let mut nan = points.clone();
    nan[11].y = f64::NAN;
    assert_eq!(
        fit(&nan, &values, k, a).unwrap_err(),
        RbfError::NonFinite { index: 11 }
    );
    let mut bad_values = values.clone();
    bad_values[5].z = f64::INFINITY;
    assert_eq!(
        fit(&points, &bad_values, k, a).unwrap_err(),
        RbfError::NonFinite { index: 5 }
    );

    assert_eq!(
        fit(&[], &[], k, a).unwrap_err(),
        RbfError::TooFewPoints {
            needed: 1,
            found: 0
        }
    );
    assert_eq!(
        fit(&points, &values[1..], k, a).unwrap_err(),
        RbfError::LengthMismatch {
            centres: 48,
            values: 47
        }
    );
    for bad in [0.0, -1.0, f64::NAN] {
        assert!(matches!(
            fit(&points, &values, Kernel::Wendland31 { support: bad }, a),
            Err(RbfError::InvalidConfig(_))
        ));
        assert!(matches!(
            fit(&points, &values, Kernel::Exponential { scale: bad }, a),
            Err(RbfError::InvalidConfig(_))
        ));
    }

    let levels = thin(&points, &regions, &ThinningConfig::default()).unwrap();
    let config = MultilevelConfig::default();
    assert_eq!(
        fit_multilevel(&dup, &values, &levels, &config).unwrap_err(),
        RbfError::DuplicateCentres { a: 7, b: 30 }
    );
    assert_eq!(
        fit_multilevel(&nan, &values, &levels, &config).unwrap_err(),
        RbfError::NonFinite { index: 11 }
    );
    let not_nested = Levels {
        levels: vec![vec![0, 1, 2], vec![1, 2, 3], (0..48).collect()],
    };
    assert!(matches!(
        fit_multilevel(&points, &values, &not_nested, &config),
        Err(RbfError::InvalidConfig(_))
    ));
    let incomplete = Levels {
        levels: vec![(0..47).collect()],
    };
    assert!(matches!(
        fit_multilevel(&points, &values, &incomplete, &config),
        Err(RbfError::InvalidConfig(_))
    ));

    assert_eq!(
        thin(&dup, &regions, &ThinningConfig::default()).unwrap_err(),
        RbfError::DuplicateCentres { a: 7, b: 30 }
    );
    for targets in [vec![48], vec![28, 36], vec![36, 36], vec![0]] {
        let config = ThinningConfig {
            targets,
            ..ThinningConfig::default()
        };
        assert!(matches!(
            thin(&points, &regions, &config),
            Err(RbfError::InvalidConfig(_))
        ));
    }
    assert!(matches!(
        thin(&points, &regions[1..], &ThinningConfig::default()),
        Err(RbfError::LengthMismatch { .. })
    ));
}

fn check_levels(levels: &Levels, sizes: &[usize]) {
    assert_eq!(
        levels.levels.iter().map(Vec::len).collect::<Vec<_>>(),
        sizes
    );
    assert_eq!(
        levels.levels.last().unwrap(),
        &(0..*sizes.last().unwrap()).collect::<Vec<_>>()
    );
    for w in levels.levels.windows(2) {
        assert!(w[0].windows(2).all(|p| p[0] < p[1]), "ascending");
        assert!(w[0].iter().all(|i| w[1].binary_search(i).is_ok()), "nested");
    }
}

#[test]
fn thinning_gives_nested_levels_of_the_configured_sizes() {
    let (points, regions) = features();
    let config = ThinningConfig::default();
    let levels = thin(&points, &regions, &config).unwrap();
    check_levels(&levels, &[28, 36, 48]);
    // Every region keeps its minimum (each has at least 4 of the 48 points).
    for level in &levels.levels {
        for r in 1..=8u8 {
            let total = regions.iter().filter(|&&x| x == r).count();
            let kept = level.iter().filter(|&&i| regions[i] == r).count();
            assert!(
                kept >= config.min_per_region.min(total),
                "region {r}: {kept} of {total}"
            );
        }
    }
    // Deterministic.
    assert_eq!(thin(&points, &regions, &config).unwrap(), levels);

    // Other targets, and a target so low that the minimums must relax.
    let config = ThinningConfig {
        targets: vec![40, 20, 10, 4],
        ..ThinningConfig::default()
    };
    let levels = thin(&points, &regions, &config).unwrap();
    check_levels(&levels, &[4, 10, 20, 40, 48]);
    let regions_in_20 = {
        let mut r: Vec<u8> = levels.levels[2].iter().map(|&i| regions[i]).collect();
        r.dedup();
        r.sort();
        r.dedup();
        r
    };
    assert_eq!(
        regions_in_20.len(),
        8,
        "20 points leave every region at least one"
    );
}

#[test]
fn thinning_removes_the_densest_point_first() {
    // One region: a coarse 3×3 grid plus one point squeezed next to a grid point. The
    // squeezed pair has the smallest d_min; of the two the squeezed point is strictly
    // closer to its neighbours (Pareto winner), so it goes first.
    let mut points: Vec<Point3<f64>> = (0..9)
        .map(|i| Point3::new((i % 3) as f64, (i / 3) as f64, 0.0))
        .collect();
    points.push(Point3::new(1.05, 1.02, 0.0));
    let regions = vec![1u8; points.len()];
    let config = ThinningConfig {
        targets: vec![9],
        ..ThinningConfig::default()
    };
    let levels = thin(&points, &regions, &config).unwrap();
    assert_eq!(levels.levels[0], (0..9).collect::<Vec<_>>());
}

#[test]
fn thinning_caps_removals_per_region_per_pass() {
    // Region 1 is much denser than region 2, but with cap 1 each pass takes one point
    // from each, so both lose points alike.
    let mut points = Vec::new();
    let mut regions = Vec::new();
    for i in 0..10 {
        points.push(Point3::new(i as f64 * 0.01, 0.0, 0.0));
        regions.push(1u8);
        points.push(Point3::new(i as f64, 5.0, 0.0));
        regions.push(2u8);
    }
    let config = ThinningConfig {
        targets: vec![14],
        ..ThinningConfig::default()
    };
    let levels = thin(&points, &regions, &config).unwrap();
    let kept = |r: u8| {
        levels.levels[0]
            .iter()
            .filter(|&&i| regions[i] == r)
            .count()
    };
    assert_eq!((kept(1), kept(2)), (7, 7));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn interpolants_are_linear_in_the_data(seed_u in 0u64..1000, seed_v in 1000u64..2000, a in -3.0f64..3.0, b in -3.0f64..3.0) {
        let (points, regions) = features();
        let u = random_values(points.len(), 0.01, seed_u);
        let v = random_values(points.len(), 0.01, seed_v);
        let w: Vec<Vector3<f64>> = u.iter().zip(&v).map(|(x, y)| x * a + y * b).collect();
        let probes: Vec<Point3<f64>> = template().mesh.positions.iter().step_by(211).copied().collect();
        let combine = |fu: Vec<Vector3<f64>>, fv: Vec<Vector3<f64>>| -> Vec<Vector3<f64>> {
            fu.iter().zip(&fv).map(|(x, y)| x * a + y * b).collect()
        };
        let scale = 0.01 * (a.abs() + b.abs()) + 1e-3;
        for kernel in [Kernel::Wendland31 { support: 0.1 }, Kernel::Biharmonic] {
            let f = |d: &[Vector3<f64>]| fit(&points, d, kernel, Polynomial::Affine).unwrap().eval_many(&probes);
            let err = max_error(&f(&w), &combine(f(&u), f(&v)));
            prop_assert!(err < 1e-10 * scale, "{:?}: {:e}", kernel, err);
        }
        let levels = thin(&points, &regions, &ThinningConfig::default()).unwrap();
        let s = |d: &[Vector3<f64>]| fit_multilevel(&points, d, &levels, &MultilevelConfig::default()).unwrap().eval_many(&probes);
        let err = max_error(&s(&w), &combine(s(&u), s(&v)));
        prop_assert!(err < 1e-10 * scale, "multilevel: {:e}", err);
    }
}

/// Mirror pairs of facefit48 leave the levels together: every level is closed under the
/// mirror map, and the level sizes are still the configured ones.
#[test]
fn mirrored_thinning_keeps_every_level_symmetric() {
    let (points, regions) = features();
    let scheme = facefit_core::landmarks::facefit48();
    let mirror: Vec<Option<usize>> = scheme.landmarks.iter().map(|l| l.mirror).collect();
    let levels =
        facefit_core::rbf::thin_mirrored(&points, &regions, &mirror, &ThinningConfig::default())
            .unwrap();
    let sizes: Vec<usize> = levels.levels.iter().map(Vec::len).collect();
    assert_eq!(sizes, vec![28, 36, 48]);
    for level in &levels.levels {
        for &i in level {
            if let Some(m) = mirror[i] {
                assert!(
                    level.contains(&m),
                    "{} without {}",
                    scheme.landmarks[i].name,
                    scheme.landmarks[m].name
                );
            }
        }
    }
    for w in levels.levels.windows(2) {
        assert!(w[0].iter().all(|i| w[1].contains(i)));
    }
}
