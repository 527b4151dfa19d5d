//! The z-buffer rasteriser: exact coverage with the top-left rule (no cracks, no double
//! coverage), depth and perspective-correct barycentrics against ray casting, near-plane
//! clipping, back-face culling, visibility on the real default head, bad input, and the
//! bilinear texture lookup.

use std::sync::OnceLock;
use std::time::Instant;

use facefit_core::raster::{
    MAX_PIXELS, NEAR, Raster, RasterError, View, rasterize, sample_bilinear,
};
use facefit_core::template::{self, Template};
use nalgebra::{Matrix3, Point3, Vector3};
use proptest::prelude::*;

/// A camera at the world origin looking along +Z (camera axes = world axes).
fn origin_view(width: u32, height: u32, focal_px: f64, principal: [f64; 2]) -> View {
    View {
        rotation: Matrix3::identity(),
        translation: Vector3::zeros(),
        focal_px,
        principal,
        width,
        height,
    }
}

/// A camera at `eye` looking at `target` with world +Y up in the image.
fn look_at(eye: Point3<f64>, target: Point3<f64>, focal_px: f64, width: u32, height: u32) -> View {
    let z = (target - eye).normalize();
    let x = z.cross(&Vector3::y()).normalize();
    let y = z.cross(&x);
    let rotation = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
    View {
        rotation,
        translation: -(rotation * eye.coords),
        focal_px,
        principal: [f64::from(width) / 2.0, f64::from(height) / 2.0],
        width,
        height,
    }
}

fn index(r: &Raster, x: u32, y: u32) -> usize {
    y as usize * r.width as usize + x as usize
}

/// How many of `triangles`, each rendered on its own, cover each pixel.
fn coverage_counts(positions: &[Point3<f64>], triangles: &[[u32; 3]], view: &View) -> Vec<u32> {
    let mut counts = vec![0; view.width as usize * view.height as usize];
    for tri in triangles {
        let r = rasterize(positions, &[*tri], view, false).unwrap();
        for (c, &t) in counts.iter_mut().zip(&r.triangle) {
            *c += u32::from(t != Raster::EMPTY);
        }
    }
    counts
}

/// Where the ray through the centre of pixel (x, y) meets a triangle's plane: camera
/// depth and barycentric weights of the corners. `None` if the ray is parallel to the
/// plane.
fn cast(view: &View, tri: [Point3<f64>; 3], x: u32, y: u32) -> Option<(f64, [f64; 3])> {
    let [a, b, c] = tri.map(|p| view.to_camera(&p));
    let d = Vector3::new(
        (f64::from(x) + 0.5 - view.principal[0]) / view.focal_px,
        (f64::from(y) + 0.5 - view.principal[1]) / view.focal_px,
        1.0,
    );
    // Solve s d = a + u (b − a) + v (c − a).
    let m = Matrix3::from_columns(&[d, a - b, a - c]);
    let [s, u, v] = m.lu().solve(&a)?.into();
    Some((s, [1.0 - u - v, u, v]))
}

/// World point of barycentric weights `w` on `tri`, normalised by their sum.
fn interpolate(tri: [Point3<f64>; 3], w: [f32; 3]) -> Point3<f64> {
    let w = w.map(f64::from);
    let sum = w[0] + w[1] + w[2];
    Point3::from((tri[0].coords * w[0] + tri[1].coords * w[1] + tri[2].coords * w[2]) / sum)
}

// ---------------------------------------------------------------------------------------
// Coverage

/// An axis-aligned quad on the plane z = 2 whose screen corners are exactly the given
/// pixel coordinates (f = 64, so world = screen / 32 is exact).
fn screen_quad(x0: f64, y0: f64, x1: f64, y1: f64) -> (Vec<Point3<f64>>, Vec<[u32; 3]>, View) {
    let view = origin_view(40, 32, 64.0, [0.0, 0.0]);
    let p = |x: f64, y: f64| Point3::new(x / 32.0, y / 32.0, 2.0);
    let positions = vec![p(x0, y0), p(x1, y0), p(x1, y1), p(x0, y1)];
    // Both triangles share the diagonal 0–2.
    (positions, vec![[0, 1, 2], [0, 2, 3]], view)
}

#[test]
fn quad_pixels_are_covered_exactly_once_by_its_two_triangles() {
    // Edges through pixel centres (the fill rule decides every edge pixel, and the
    // diagonal passes through centres too), and edges at arbitrary fractions.
    for (x0, y0, x1, y1) in [
        (10.5, 5.5, 30.5, 25.5),
        (3.3, 7.9, 21.7, 19.2),
        (-5.2, -3.1, 50.0, 12.5),
    ] {
        let (positions, triangles, view) = screen_quad(x0, y0, x1, y1);
        let counts = coverage_counts(&positions, &triangles, &view);
        let both = rasterize(&positions, &triangles, &view, false).unwrap();
        let mut inside = 0;
        for y in 0..view.height {
            for x in 0..view.width {
                let (cx, cy) = (f64::from(x) + 0.5, f64::from(y) + 0.5);
                // Top-left rule: left and top edges are in, right and bottom edges out.
                let expected = x0 <= cx && cx < x1 && y0 <= cy && cy < y1;
                let i = index(&both, x, y);
                assert_eq!(
                    counts[i],
                    u32::from(expected),
                    "quad {x0},{y0}–{x1},{y1} pixel ({x}, {y})"
                );
                assert_eq!(both.triangle[i] != Raster::EMPTY, expected);
                inside += usize::from(expected);
            }
        }
        assert!(inside > 100, "{inside}");
        assert_eq!(both.covered(), inside);
    }
}

#[test]
fn edges_passing_within_rounding_of_a_pixel_centre_still_draw_it_once() {
    // Shared edges a–b whose line passes within 1e-15 px of pixel centre p, where plain
    // f64 evaluation gives the same sign from both sides (a crack or a double pixel):
    // found by search, exact in the view below (world = screen / 32 at depth 2, f = 64).
    let cases = [
        (
            [14.961427742477845, 15.163973313445075],
            [10.098616536334333, 6.299765453586169],
            [13, 12],
        ),
        (
            [9.280924879055556, 8.287597549794711],
            [3.9805256096699373, 2.967339037873593],
            [7, 6],
        ),
        (
            [17.174760933669134, 5.678657129559355],
            [26.911625034539078, 0.7855373329452013],
            [23, 2],
        ),
        (
            [3.471534598502516, 13.55793326523721],
            [14.086933337424085, 8.939402892933005],
            [10, 10],
        ),
    ];
    let view = origin_view(40, 32, 64.0, [0.0, 0.0]);
    for (a, b, [px, py]) in cases {
        let world = |s: [f64; 2]| Point3::new(s[0] / 32.0, s[1] / 32.0, 2.0);
        // The two triangles on either side of a–b.
        let normal = [a[1] - b[1], b[0] - a[0]];
        let mid = [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0];
        let side = |k: f64| world([mid[0] + k * normal[0], mid[1] + k * normal[1]]);
        let positions = vec![world(a), world(b), side(1.0), side(-1.0)];
        let counts = coverage_counts(&positions, &[[0, 1, 2], [1, 0, 3]], &view);
        let at = (py * 40 + px) as usize;
        assert_eq!(counts[at], 1, "edge {a:?}–{b:?} at pixel ({px}, {py})");
        assert!(counts.iter().all(|&c| c <= 1));
    }
}

/// A grid of `n × n` cells over a plane, its interior vertices jittered within the plane,
/// extending beyond the image on every side.
fn jittered_grid(n: usize, jitter: &[(f64, f64)], slope: f64) -> (Vec<Point3<f64>>, Vec<[u32; 3]>) {
    let mut positions = Vec::new();
    for j in 0..=n {
        for i in 0..=n {
            let (mut u, mut v) = (i as f64 / n as f64, j as f64 / n as f64);
            if (1..n).contains(&i) && (1..n).contains(&j) {
                let (du, dv) = jitter[(j * (n + 1) + i) % jitter.len()];
                u += du / n as f64;
                v += dv / n as f64;
            }
            // The plane spans [−4, 4]² around the axis, beyond the view, and tilts in
            // depth (z in [1.4, 4.6]).
            let (x, y) = (8.0 * u - 4.0, 8.0 * v - 4.0);
            positions.push(Point3::new(x, y, 3.0 + slope * x + 0.1 * y));
        }
    }
    let id = |i: usize, j: usize| (j * (n + 1) + i) as u32;
    let mut triangles = Vec::new();
    for j in 0..n {
        for i in 0..n {
            // Counter-clockwise as seen from the camera (x right, y down).
            triangles.push([id(i, j), id(i + 1, j + 1), id(i + 1, j)]);
            triangles.push([id(i, j), id(i, j + 1), id(i + 1, j + 1)]);
        }
    }
    (positions, triangles)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, failure_persistence: None, ..ProptestConfig::default() })]

    /// A crack-free mesh covering the whole view partitions the image: every pixel is
    /// drawn by exactly one triangle, with vertices at arbitrary sub-pixel positions.
    #[test]
    fn a_mesh_covering_the_view_draws_every_pixel_exactly_once(
        jitter in prop::collection::vec((-0.24f64..0.24, -0.24f64..0.24), 49),
        slope in -0.3f64..0.3,
        focal in 30.0f64..60.0,
    ) {
        let (positions, triangles) = jittered_grid(6, &jitter, slope);
        let view = origin_view(37, 29, focal, [18.3, 14.6]);
        let counts = coverage_counts(&positions, &triangles, &view);
        prop_assert!(counts.iter().all(|&c| c == 1), "{:?}", counts.iter().filter(|&&c| c != 1).count());
        let r = rasterize(&positions, &triangles, &view, true).unwrap();
        prop_assert_eq!(r.covered(), counts.len());
    }
}

/// A mesh whose vertices project to within rounding of the pixel-centre lattice
/// `(0.5 + su·i + shear·j, 0.5 + sv·j)`, at depths from `depths`, extending beyond the
/// 40 × 30 view on every side: pixel centres sit (almost) exactly on its vertices and
/// edges, where only exact edge-function signs keep the coverage a partition.
fn lattice(
    view: &View,
    depths: &[f64],
    (su, sv, shear): (f64, f64, f64),
) -> (Vec<Point3<f64>>, Vec<[u32; 3]>) {
    let (j_lo, j_hi) = (-2, (32.0 / sv) as i64 + 2);
    let (i_lo, i_hi) = (
        ((-2.0 - shear * j_hi as f64) / su) as i64 - 2,
        (42.0 / su) as i64 + 2,
    );
    let (ni, nj) = ((i_hi - i_lo + 1) as usize, (j_hi - j_lo + 1) as usize);
    let mut positions = Vec::new();
    for j in 0..nj {
        for i in 0..ni {
            let (ii, jj) = ((i as i64 + i_lo) as f64, (j as i64 + j_lo) as f64);
            let (sx, sy) = (0.5 + su * ii + shear * jj, 0.5 + sv * jj);
            let z = depths[(j * ni + i) % depths.len()];
            let [cx, cy] = view.principal;
            positions.push(Point3::new(
                (sx - cx) * z / view.focal_px,
                (sy - cy) * z / view.focal_px,
                z,
            ));
        }
    }
    let id = |i: usize, j: usize| (j * ni + i) as u32;
    let mut triangles = Vec::new();
    for j in 0..nj - 1 {
        for i in 0..ni - 1 {
            triangles.push([id(i, j), id(i + 1, j + 1), id(i + 1, j)]);
            triangles.push([id(i, j), id(i, j + 1), id(i + 1, j + 1)]);
        }
    }
    (positions, triangles)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 16, failure_persistence: None, ..ProptestConfig::default() })]

    /// Vertices and edges through pixel centres, up to the rounding of the projection
    /// (a non-dyadic focal length and principal point): still exactly one triangle per
    /// pixel.
    #[test]
    fn vertices_on_pixel_centres_still_draw_every_pixel_exactly_once(
        depths in prop::collection::vec(2.0f64..5.0, 97),
        focal in 20.0f64..50.0,
        cx in 0.0f64..1.0,
        cy in 0.0f64..1.0,
        su in 2u32..5,
        sv in 2u32..4,
        shear in 0u32..3,
    ) {
        let view = origin_view(40, 30, focal, [cx, cy]);
        let steps = (f64::from(su), f64::from(sv), f64::from(shear));
        let (positions, triangles) = lattice(&view, &depths, steps);
        let counts = coverage_counts(&positions, &triangles, &view);
        let wrong: Vec<usize> = (0..counts.len()).filter(|&i| counts[i] != 1).collect();
        prop_assert!(wrong.is_empty(), "pixels {:?} are covered {:?} times", wrong, wrong.iter().map(|&i| counts[i]).collect::<Vec<_>>());
    }
}

// ---------------------------------------------------------------------------------------
// Depth and barycentrics

#[test]
fn depth_of_a_plane_matches_ray_casting_at_pixel_centres() {
    let view = origin_view(64, 48, 50.0, [31.7, 24.2]);
    // Fronto-parallel at z = 2.5, then slanted in x and y.
    for (sx, sy) in [(0.0, 0.0), (0.3, -0.15)] {
        let z = |x: f64, y: f64| 2.5 + sx * x + sy * y;
        let p = |x: f64, y: f64| Point3::new(x, y, z(x, y));
        let positions = vec![p(-4.0, -4.0), p(4.0, -4.0), p(4.0, 4.0), p(-4.0, 4.0)];
        let triangles = [[0, 1, 2], [0, 2, 3]];
        let r = rasterize(&positions, &triangles, &view, false).unwrap();
        assert_eq!(r.covered(), 64 * 48, "the plane fills the view");
        for y in 0..48 {
            for x in 0..64 {
                let i = index(&r, x, y);
                let tri = triangles[r.triangle[i] as usize].map(|v| positions[v as usize]);
                let (expected, _) = cast(&view, tri, x, y).unwrap();
                let err = (f64::from(r.depth[i]) - expected).abs();
                assert!(
                    err < 1e-5,
                    "pixel ({x}, {y}): depth {} vs {expected}",
                    r.depth[i]
                );
            }
        }
    }
}

#[test]
fn the_nearer_of_two_overlapping_triangles_wins_in_either_order() {
    let view = origin_view(32, 32, 32.0, [16.0, 16.0]);
    let tri = |z: f64| {
        vec![
            Point3::new(-0.5 * z, -0.5 * z, z),
            Point3::new(0.5 * z, -0.5 * z, z),
            Point3::new(0.0, 0.5 * z, z),
        ]
    };
    // The same screen triangle at depth 2 and at depth 3.
    let positions: Vec<Point3<f64>> = [tri(2.0), tri(3.0)].concat();
    for (triangles, near) in [([[0, 1, 2], [3, 4, 5]], 0), ([[3, 4, 5], [0, 1, 2]], 1)] {
        let r = rasterize(&positions, &triangles, &view, false).unwrap();
        assert!(r.covered() > 100);
        for i in 0..r.triangle.len() {
            if r.triangle[i] != Raster::EMPTY {
                assert_eq!(r.triangle[i], near);
                assert!((r.depth[i] - 2.0).abs() < 1e-6);
            }
        }
    }
    // At equal depth the lower triangle index wins, whatever the order of the corners.
    let triangles = [[0, 1, 2], [1, 2, 0]];
    let r = rasterize(&positions, &triangles, &view, false).unwrap();
    assert!(r.triangle.iter().all(|&t| t == 0 || t == Raster::EMPTY));
}

#[test]
fn back_faces_are_culled_only_when_asked() {
    let view = origin_view(32, 32, 32.0, [16.0, 16.0]);
    // Counter-clockwise as seen from the camera: its normal (b − a) × (c − a) points
    // back at the camera.
    let positions = vec![
        Point3::new(-1.0, -1.0, 2.0),
        Point3::new(-1.0, 1.0, 2.0),
        Point3::new(1.0, 0.0, 2.0),
    ];
    let n = (positions[1] - positions[0]).cross(&(positions[2] - positions[0]));
    assert!(n.z < 0.0, "faces the camera");
    let front = [[0, 1, 2]];
    let back = [[0, 2, 1]];
    let drawn = |tris: &[[u32; 3]], cull| rasterize(&positions, tris, &view, cull).unwrap();
    let reference = drawn(&front, false);
    assert!(reference.covered() > 100);
    assert_eq!(drawn(&front, true).triangle, reference.triangle);
    assert_eq!(drawn(&back, false).triangle, reference.triangle);
    assert_eq!(drawn(&back, false).depth, reference.depth);
    assert_eq!(drawn(&back, true).covered(), 0);
    // Seen exactly edge-on, a triangle covers nothing.
    let edge_on = vec![
        Point3::new(0.0, -1.0, 1.0),
        Point3::new(0.0, 1.0, 1.0),
        Point3::new(0.0, 0.0, 3.0),
    ];
    assert_eq!(
        rasterize(&edge_on, &front, &view, false).unwrap().covered(),
        0
    );
}

#[test]
fn barycentrics_are_perspective_correct() {
    let view = origin_view(48, 40, 60.0, [24.0, 20.0]);
    // Strongly slanted: depth 1.0 at the left corner, 4 at the right ones.
    let tri = [
        Point3::new(-0.3, 0.0, 1.0),
        Point3::new(1.2, -0.9, 4.0),
        Point3::new(1.6, 1.0, 4.0),
    ];
    let normal = (tri[1] - tri[0]).cross(&(tri[2] - tri[0])).normalize();
    let r = rasterize(&tri, &[[0, 1, 2]], &view, false).unwrap();
    assert!(r.covered() > 200, "{}", r.covered());
    let screen = tri.map(|p| view.project(&p).unwrap().0);
    let mut worst_affine: f64 = 0.0;
    for y in 0..view.height {
        for x in 0..view.width {
            let i = index(&r, x, y);
            if r.triangle[i] == Raster::EMPTY {
                continue;
            }
            let w = r.barycentric[i];
            assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6, "{w:?}");
            assert!(w.iter().all(|&c| c >= -1e-6), "{w:?}");
            let p = interpolate(tri, w);
            assert!((p - tri[0]).dot(&normal).abs() < 1e-9, "off the plane");
            let (back, depth) = view.project(&p).unwrap();
            let centre = [f64::from(x) + 0.5, f64::from(y) + 0.5];
            let err = (back.x - centre[0]).hypot(back.y - centre[1]);
            assert!(err < 1e-6, "pixel ({x}, {y}) reprojects {err} px away");
            assert!((f64::from(r.depth[i]) - depth).abs() < 1e-5);
            // The weights differ from the screen-space (affine) ones: this test would
            // catch interpolation without the 1/z correction.
            let affine = screen[0].coords * f64::from(w[0])
                + screen[1].coords * f64::from(w[1])
                + screen[2].coords * f64::from(w[2]);
            worst_affine = worst_affine.max((affine.x - centre[0]).hypot(affine.y - centre[1]));
        }
    }
    assert!(worst_affine > 1.0, "{worst_affine}");
}

// ---------------------------------------------------------------------------------------
// Near plane

#[test]
fn triangles_crossing_the_near_plane_draw_their_visible_part() {
    let view = origin_view(64, 48, 40.0, [32.0, 24.0]);
    // A floor 0.5 below the camera: one corner, then two, behind the camera.
    let floors = [
        [
            Point3::new(-2.0, 0.5, 4.0),
            Point3::new(2.0, 0.5, 4.0),
            Point3::new(0.3, 0.5, -2.0),
        ],
        [
            Point3::new(-1.5, 0.5, -1.0),
            Point3::new(0.0, 0.5, 5.0),
            Point3::new(1.5, 0.5, -1.5),
        ],
    ];
    for tri in floors {
        let r = rasterize(&tri, &[[0, 1, 2]], &view, false).unwrap();
        let mut seen = 0;
        for y in 0..view.height {
            for x in 0..view.width {
                let i = index(&r, x, y);
                let hit = cast(&view, tri, x, y)
                    .filter(|(z, w)| *z > NEAR && w.iter().all(|&c| c > -1e-9));
                match hit {
                    Some((z, w)) => {
                        if w.iter().all(|&c| c > 1e-9) {
                            assert_eq!(r.triangle[i], 0, "pixel ({x}, {y}) should be drawn");
                            assert!((f64::from(r.depth[i]) - z).abs() < 1e-5 * z);
                            let p = interpolate(tri, r.barycentric[i]);
                            let back = view.project(&p).unwrap().0;
                            let err =
                                (back.x - f64::from(x) - 0.5).hypot(back.y - f64::from(y) - 0.5);
                            assert!(err < 1e-5, "pixel ({x}, {y}) reprojects {err} px away");
                            seen += 1;
                        }
                    }
                    None => assert_eq!(r.triangle[i], Raster::EMPTY, "pixel ({x}, {y})"),
                }
            }
        }
        assert!(seen > 300, "{seen}");
    }
}

#[test]
fn a_quad_crossing_the_near_plane_stays_watertight() {
    let view = origin_view(40, 30, 25.0, [20.3, 9.7]);
    // A floor quad from behind the camera to far ahead, its diagonal crossing z = NEAR.
    let positions = vec![
        Point3::new(-3.0, 0.7, -2.0),
        Point3::new(2.5, 0.7, -1.5),
        Point3::new(3.5, 0.7, 6.0),
        Point3::new(-2.7, 0.7, 5.5),
    ];
    let triangles = [[0, 1, 2], [0, 2, 3]];
    let counts = coverage_counts(&positions, &triangles, &view);
    assert!(counts.iter().all(|&c| c <= 1));
    let quad = rasterize(&positions, &triangles, &view, false).unwrap();
    let covered = counts.iter().filter(|&&c| c == 1).count();
    assert_eq!(quad.covered(), covered);
    // Every pixel below the horizon that sees the quad is drawn.
    for y in 0..view.height {
        for x in 0..view.width {
            let hits = triangles.iter().any(|t| {
                cast(&view, t.map(|v| positions[v as usize]), x, y)
                    .is_some_and(|(z, w)| z > NEAR && w.iter().all(|&c| c > 1e-9))
            });
            if hits {
                assert_eq!(counts[index(&quad, x, y)], 1, "pixel ({x}, {y})");
            }
        }
    }
    assert!(covered > 200, "{covered}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, failure_persistence: None, ..ProptestConfig::default() })]

    /// Two triangles sharing an edge that crosses the near plane and projects (up to
    /// rounding) onto the column of pixel centres x = 20.5: both clip the edge at the very
    /// same point, so the pixels along it are drawn exactly once.
    #[test]
    fn a_clipped_shared_edge_through_pixel_centres_is_drawn_once(
        focal in 20.0f64..60.0,
        cx in 15.0f64..25.0,
        behind in -3.0f64..-0.1,
        ahead in 2.0f64..6.0,
        floor in 0.2f64..0.6,
    ) {
        let view = origin_view(40, 60, focal, [cx, 0.37]);
        // x / z = k on the shared edge: it projects to x = f k + cx = 20.5.
        let k = (20.5 - cx) / focal;
        let positions = vec![
            Point3::new(k * behind, floor, behind),
            Point3::new(3.0, floor, 1.0),
            Point3::new(k * ahead, floor, ahead),
            Point3::new(-3.0, floor, 1.0),
        ];
        let triangles = [[0, 1, 2], [0, 2, 3]];
        let counts = coverage_counts(&positions, &triangles, &view);
        let column: Vec<u32> = (0..60).map(|y| counts[y * 40 + 20]).collect();
        prop_assert!(counts.iter().all(|&c| c <= 1), "{:?}", column);
        // Below the edge's far end, every pixel centre of the column is on the quad.
        let start = (focal * floor / ahead + 0.37).ceil() as usize + 1;
        prop_assert!(start < 20);
        prop_assert!(column[start..].iter().all(|&c| c == 1), "{:?}", column);
    }
}

#[test]
fn triangles_behind_the_camera_draw_nothing() {
    let view = origin_view(32, 32, 32.0, [16.0, 16.0]);
    let behind = vec![
        Point3::new(-1.0, -1.0, -2.0),
        Point3::new(1.0, -1.0, -2.0),
        Point3::new(0.0, 1.0, -2.0),
        Point3::new(0.0, 0.0, NEAR),
    ];
    let r = rasterize(&behind, &[[0, 1, 2], [0, 2, 1], [0, 1, 3]], &view, false).unwrap();
    assert_eq!(r.covered(), 0);
    assert!(r.depth.iter().all(|d| *d == f32::INFINITY));
    assert!(!r.is_visible(&view, &behind[0], 1.0));
}

// ---------------------------------------------------------------------------------------
// Visibility and shading

#[test]
fn points_in_front_of_a_surface_are_visible_and_behind_it_hidden() {
    let view = origin_view(64, 64, 64.0, [32.0, 32.0]);
    // Covers pixels [16, 48)² at depth 2.
    let wall = vec![
        Point3::new(-0.5, -0.5, 2.0),
        Point3::new(0.5, -0.5, 2.0),
        Point3::new(0.5, 0.5, 2.0),
        Point3::new(-0.5, 0.5, 2.0),
    ];
    let r = rasterize(&wall, &[[0, 1, 2], [0, 2, 3]], &view, false).unwrap();
    let on = Point3::new(0.1, 0.2, 2.0);
    assert!(r.is_visible(&view, &on, 1e-3));
    assert!(r.is_visible(&view, &Point3::new(0.1, 0.2, 1.5), 1e-3));
    assert!(!r.is_visible(&view, &Point3::new(0.1, 0.2, 2.01), 1e-3));
    assert!(r.is_visible(&view, &Point3::new(0.1, 0.2, 2.01), 0.02));
    // Behind the wall but past its silhouette, outside the image, behind the camera.
    assert!(r.is_visible(&view, &Point3::new(0.0, 1.0, 3.0), 1e-3));
    assert!(!r.is_visible(&view, &Point3::new(0.0, 0.5, 3.0), 1e-3));
    assert!(!r.is_visible(&view, &Point3::new(5.0, 0.0, 2.0), 1e-3));
    assert!(!r.is_visible(&view, &Point3::new(0.0, 0.0, -1.0), 1e-3));
}

#[test]
fn points_at_the_bottom_of_a_crease_are_visible() {
    let view = origin_view(100, 100, 100.0, [50.0, 50.0]);
    // A valley along y whose floor, at depth 2.5, projects to x = 50.35: the depth drops
    // by 0.05 per pixel to either side, so every pixel centre is nearer than the floor.
    let x0 = 0.35 * 2.5 / 100.0;
    let p = |x: f64, y: f64| Point3::new(x, y, 2.5 - 2.0 * (x - x0).abs());
    let positions = vec![
        p(x0 - 1.0, -1.0),
        p(x0, -1.0),
        p(x0 + 1.0, -1.0),
        p(x0 - 1.0, 1.0),
        p(x0, 1.0),
        p(x0 + 1.0, 1.0),
    ];
    let triangles = [[0, 4, 1], [0, 3, 4], [1, 5, 2], [1, 4, 5]];
    let r = rasterize(&positions, &triangles, &view, true).unwrap();
    for y in [-0.3, 0.0, 0.25] {
        let floor = Point3::new(x0, y, 2.5);
        let centre = view.project(&floor).unwrap().0;
        let i = index(&r, centre.x as u32, centre.y as u32);
        assert!(
            f64::from(r.depth[i]) < 2.5 - 5e-3,
            "the floor is below the z-buffer"
        );
        assert!(r.is_visible(&view, &floor, 1e-3), "{floor:?}");
        assert!(!r.is_visible(&view, &Point3::new(x0, y, 2.56), 1e-3));
    }
}

#[test]
fn shading_calls_the_closure_on_covered_pixels_only() {
    let (positions, triangles, view) = screen_quad(10.5, 5.5, 30.5, 25.5);
    let r = rasterize(&positions, &triangles, &view, false).unwrap();
    let background = [0.1, 0.2, 0.3];
    let image = r.shade(background, |t, w| [t as f32, w[0] + w[1] + w[2], 7.0]);
    assert_eq!(image.len(), r.triangle.len());
    for (i, c) in image.iter().enumerate() {
        if r.triangle[i] == Raster::EMPTY {
            assert_eq!(*c, background);
        } else {
            assert_eq!(c[0], r.triangle[i] as f32);
            assert!((c[1] - 1.0).abs() < 1e-6);
        }
    }
}

// ---------------------------------------------------------------------------------------
// The default head

fn head() -> &'static (Template, Vec<Point3<f64>>) {
    static HEAD: OnceLock<(Template, Vec<Point3<f64>>)> = OnceLock::new();
    HEAD.get_or_init(|| {
        let t = template::default_template().unwrap();
        // Triangles index render vertices; the rasteriser wants positions.
        let positions = t
            .mesh
            .vertex_position
            .iter()
            .map(|&p| t.mesh.positions[p as usize])
            .collect();
        (t, positions)
    })
}

fn head_centre(t: &Template) -> Point3<f64> {
    let (lo, hi) = t.mesh.bounds().unwrap();
    nalgebra::center(&lo, &hi)
}

/// Empty pixels whose four neighbours are all covered: a crack in a closed surface.
fn pinholes(r: &Raster) -> usize {
    let (w, h) = (r.width as usize, r.height as usize);
    let empty = |x: usize, y: usize| r.triangle[y * w + x] == Raster::EMPTY;
    (1..h - 1)
        .flat_map(|y| (1..w - 1).map(move |x| (x, y)))
        .filter(|&(x, y)| {
            empty(x, y)
                && !empty(x - 1, y)
                && !empty(x + 1, y)
                && !empty(x, y - 1)
                && !empty(x, y + 1)
        })
        .count()
}

fn render_head(view: &View) -> Raster {
    let (t, positions) = head();
    let start = Instant::now();
    let r = rasterize(positions, &t.mesh.triangles, view, true).unwrap();
    eprintln!(
        "rendered {} triangles at {}×{} in {:?} (this build profile)",
        t.mesh.triangles.len(),
        view.width,
        view.height,
        start.elapsed()
    );
    r
}

#[test]
fn default_head_from_the_front() {
    let (t, _) = head();
    let centre = head_centre(t);
    let view = look_at(centre + Vector3::z(), centre, 1.2 * 1600.0, 1600, 1200);
    // Looking along −Z from +Z with y down: R = diag(1, −1, −1).
    assert!(
        (view.rotation - Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0))).norm() < 1e-12
    );
    let r = render_head(&view);

    let fraction = r.covered() as f64 / r.triangle.len() as f64;
    eprintln!("head covers {:.1}% of the image", 100.0 * fraction);
    assert!((0.05..0.6).contains(&fraction), "{fraction}");
    assert_eq!(pinholes(&r), 0, "cracks between the head's triangles");

    let by_z = |a: &&Point3<f64>, b: &&Point3<f64>| a.z.total_cmp(&b.z);
    let nose_tip = t.mesh.positions.iter().max_by(by_z).unwrap();
    let back = t.mesh.positions.iter().min_by(by_z).unwrap();
    assert!(r.is_visible(&view, nose_tip, 1e-3));
    assert!(!r.is_visible(&view, back, 1e-3));

    // The seen surface is the front of the head: near pixels have small depth and the
    // triangle seen at the nose tip's pixel is one of the nose tip's own.
    let (pixel, depth) = view.project(nose_tip).unwrap();
    let i = index(&r, pixel.x as u32, pixel.y as u32);
    assert!(
        (f64::from(r.depth[i]) - depth).abs() < 2e-3,
        "{} vs {depth}",
        r.depth[i]
    );
    let tri = t.mesh.triangles[r.triangle[i] as usize];
    let near_tip = tri.iter().any(|&v| {
        (t.mesh.positions[t.mesh.vertex_position[v as usize] as usize] - nose_tip).norm() < 5e-3
    });
    assert!(near_tip);

    // Facial landmarks are visible from the front.
    for name in ["pronasale", "eye_outer_l", "eye_outer_r", "menton"] {
        let f48 = t.landmark_positions("facefit48").unwrap();
        let p = f48.iter().find(|(n, _)| *n == name).unwrap().1;
        assert!(r.is_visible(&view, &p, 2e-3), "{name}");
    }
}

#[test]
fn default_head_in_profile_hides_the_far_side() {
    let (t, _) = head();
    let centre = head_centre(t);
    // Yaw 90°: the camera on the subject's left (+X) looking toward −X.
    let view = look_at(centre + Vector3::x(), centre, 1.2 * 1600.0, 1600, 1200);
    let r = render_head(&view);
    let fraction = r.covered() as f64 / r.triangle.len() as f64;
    assert!((0.05..0.6).contains(&fraction), "{fraction}");
    assert_eq!(pinholes(&r), 0, "cracks between the head's triangles");

    let (lo, hi) = t.mesh.bounds().unwrap();
    let band = |near_side: bool| -> Vec<Point3<f64>> {
        t.mesh
            .positions
            .iter()
            .filter(|p| {
                if near_side {
                    p.x > hi.x - 0.04
                } else {
                    p.x < lo.x + 0.04
                }
            })
            .copied()
            .collect()
    };
    // The far ear and the side of the head within 4 cm of it are hidden behind the head;
    // their mirror images on the near side are in plain view.
    let far = band(false);
    let near = band(true);
    assert!(
        far.len() > 50 && near.len() > 50,
        "{} {}",
        far.len(),
        near.len()
    );
    let visible = |pts: &[Point3<f64>]| pts.iter().filter(|p| r.is_visible(&view, p, 2e-3)).count();
    assert_eq!(visible(&far), 0, "of {}", far.len());
    assert!(
        visible(&near) * 10 > near.len() * 7,
        "{} of {}",
        visible(&near),
        near.len()
    );

    let f48 = t.landmark_positions("facefit48").unwrap();
    let get = |n: &str| f48.iter().find(|(m, _)| *m == n).unwrap().1;
    assert!(r.is_visible(&view, &get("eye_outer_l"), 2e-3));
    assert!(!r.is_visible(&view, &get("eye_outer_r"), 2e-3));
}

// ---------------------------------------------------------------------------------------
// Bad input

#[test]
fn bad_input_is_an_error_not_a_panic() {
    let view = origin_view(16, 16, 16.0, [8.0, 8.0]);
    let good = vec![
        Point3::new(-1.0, -1.0, 2.0),
        Point3::new(1.0, -1.0, 2.0),
        Point3::new(0.0, 1.0, 2.0),
    ];
    assert_eq!(
        rasterize(&good, &[[0, 1, 2], [0, 3, 1]], &view, false),
        Err(RasterError::IndexOutOfRange {
            triangle: 1,
            corner: 1,
            index: 3,
            positions: 3
        })
    );
    let mut nan = good.clone();
    nan[2].y = f64::NAN;
    assert_eq!(
        rasterize(&nan, &[[0, 1, 2]], &view, false),
        Err(RasterError::NonFinitePosition { index: 2 })
    );
    let mut inf = good.clone();
    inf[0].z = f64::INFINITY;
    assert_eq!(
        rasterize(&inf, &[[0, 1, 2]], &view, false),
        Err(RasterError::NonFinitePosition { index: 0 })
    );
    let sized = |width, height| View {
        width,
        height,
        ..view
    };
    assert_eq!(
        rasterize(&good, &[[0, 1, 2]], &sized(0, 0), false),
        Err(RasterError::EmptyImage {
            width: 0,
            height: 0
        })
    );
    assert!(matches!(
        rasterize(&good, &[[0, 1, 2]], &sized(16, 0), false),
        Err(RasterError::EmptyImage { .. })
    ));
    // Refused before anything is allocated.
    assert_eq!(
        rasterize(&good, &[[0, 1, 2]], &sized(u32::MAX, u32::MAX), false),
        Err(RasterError::ImageTooLarge {
            width: u32::MAX,
            height: u32::MAX,
            max: MAX_PIXELS
        })
    );
    for bad in [
        View {
            focal_px: 0.0,
            ..view
        },
        View {
            focal_px: f64::NAN,
            ..view
        },
        View {
            principal: [f64::INFINITY, 0.0],
            ..view
        },
        View {
            translation: Vector3::new(0.0, f64::NAN, 0.0),
            ..view
        },
    ] {
        assert!(matches!(
            rasterize(&good, &[[0, 1, 2]], &bad, false),
            Err(RasterError::InvalidView(_))
        ));
    }
    // Valid but hostile: huge coordinates, degenerate and repeated-corner triangles.
    let huge = vec![
        Point3::new(-1e300, -1e300, 1e-300),
        Point3::new(1e300, 0.0, 1e300),
        Point3::new(0.0, 1e300, 1.0),
        Point3::new(0.0, 0.0, 2.0),
    ];
    let r = rasterize(
        &huge,
        &[[0, 1, 2], [3, 3, 3], [0, 3, 1], [2, 1, 0]],
        &view,
        false,
    )
    .unwrap();
    assert!(r.depth.iter().all(|d| !d.is_nan()));
    assert_eq!(rasterize(&[], &[], &view, true).unwrap().covered(), 0);
}

// ---------------------------------------------------------------------------------------
// Texture lookup

#[test]
fn bilinear_sampling_is_exact_at_texel_centres_and_clamps_at_edges() {
    // 4 × 2 texels, value (x, y, x + 10 y).
    let (w, h) = (4u32, 2u32);
    let texture: Vec<[f32; 3]> = (0..h)
        .flat_map(|y| (0..w).map(move |x| [x as f32, y as f32, (x + 10 * y) as f32]))
        .collect();
    let at = |u: f32, v: f32| sample_bilinear(&texture, w, h, [u, v]);
    let centre = |x: u32, y: u32| [(x as f32 + 0.5) / w as f32, (y as f32 + 0.5) / h as f32];
    for y in 0..h {
        for x in 0..w {
            let [u, v] = centre(x, y);
            assert_eq!(at(u, v), texture[(y * w + x) as usize], "texel ({x}, {y})");
        }
    }
    // Halfway between texels (1, 0) and (2, 0), and between (1, 0) and (1, 1) (v down).
    assert_eq!(at(0.5, 0.25), [1.5, 0.0, 1.5]);
    assert_eq!(at(0.375, 0.5), [1.0, 0.5, 6.0]);
    // Clamp to edge: beyond the border centres the edge texel is repeated.
    assert_eq!(at(0.0, 0.0), texture[0]);
    assert_eq!(at(-3.0, 0.25), texture[0]);
    assert_eq!(at(1.0, 1.0), texture[7]);
    assert_eq!(at(7.0, 9.0), texture[7]);
    assert_eq!(at(0.99, 0.1), texture[3]);
    // Non-dyadic sizes: exact up to rounding of the coordinate.
    let tex3 = [[0.0; 3], [3.0; 3], [6.0; 3]];
    for (x, expected) in [(0, 0.0), (1, 3.0), (2, 6.0)] {
        let u = (x as f32 + 0.5) / 3.0;
        let got = sample_bilinear(&tex3, 3, 1, [u, 0.5]);
        assert!((got[0] - expected).abs() < 1e-5, "{got:?}");
    }
    // A texture too small for its size reads as black rather than panicking.
    assert_eq!(sample_bilinear(&texture, 5, 2, [0.5, 0.5]), [0.0; 3]);
    assert_eq!(sample_bilinear(&[], 0, 0, [0.5, 0.5]), [0.0; 3]);
    assert!(sample_bilinear(&texture, w, h, [f32::NAN, 0.5])[0].is_nan());
}
