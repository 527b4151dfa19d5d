//! Writes single-view resection problems and facefit's answers for the side-by-side
//! comparison with OpenCV's `solvePnP` (`benches/compare/opencv_pnp.py`): the facefit48
//! landmarks of the default template seen by cameras at the five nominal yaws (plus a
//! few degrees of jitter), noise-free, with the focal length known. facefit resects with
//! the normalised DLT (the affine camera where the DLT fails) and refines with
//! Levenberg–Marquardt at fixed focal length.
//!
//! Run: `python3 benches/compare/opencv_pnp.py` (it runs this example first).

use facefit_core::camera::{self, Camera, RefineOptions};
use nalgebra::Point2;

fn main() {
    let out_path = std::env::args().nth(1).unwrap_or_else(|| {
        concat!(env!("CARGO_MANIFEST_DIR"), "/../../target/pnp_compare.json").to_string()
    });
    let t = facefit_core::template::default_template().expect("built-in template");
    let landmarks = t.landmark_positions("facefit48").expect("facefit48");
    let world: Vec<_> = landmarks.iter().map(|(_, p)| *p).collect();
    let principal = [800.0, 600.0];
    let focal = 1920.0;
    let mut cases = Vec::new();
    for (k, yaw) in [0.0, 45.0, -45.0, 90.0, -90.0].into_iter().enumerate() {
        let truth = Camera::orbit(yaw + 3.0 * k as f64 - 6.0, 4.0, 0.8, focal, principal);
        // The landmarks facing this camera (a profile sees about half of them).
        let visible: Vec<usize> = (0..world.len())
            .filter(|&i| {
                let to_camera = truth.centre() - world[i];
                let outward = world[i].coords - nalgebra::Vector3::new(0.0, 0.0, 0.0);
                to_camera.dot(&outward) > 0.0
            })
            .collect();
        let pts: Vec<_> = visible.iter().map(|&i| world[i]).collect();
        let exact: Vec<Point2<f64>> = pts
            .iter()
            .map(|p| truth.project(p).expect("in front"))
            .collect();
        for noise in [0.0, 1.0] {
            // Deterministic pseudo-random noise (a fixed sequence, Box–Muller).
            let mut state = 0x2545_f491_4f6c_dd1du64 ^ (k as u64 + 1);
            let mut uniform = move || {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 11) as f64 / (1u64 << 53) as f64
            };
            let mut gauss = move || {
                let (a, b) = (uniform().max(1e-300), uniform());
                (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
            };
            let image: Vec<Point2<f64>> = exact
                .iter()
                .map(|p| Point2::new(p.x + noise * gauss(), p.y + noise * gauss()))
                .collect();
            let start = camera::resect_dlt(&pts, &image, principal)
                .map(|c| Camera {
                    focal_px: focal,
                    ..c
                })
                .or_else(|_| camera::resect_affine(&pts, &image, principal, focal))
                .expect("resection");
            let options = RefineOptions {
                refine_focal: false,
                ..RefineOptions::default()
            };
            let got = camera::refine(&start, &pts, &image, &options).camera;
            let rot = |c: &Camera| {
                let m = c.rotation.matrix();
                (0..3)
                    .map(|r| (0..3).map(|c| m[(r, c)]).collect::<Vec<_>>())
                    .collect::<Vec<_>>()
            };
            cases.push(serde_json::json!({
                "yaw": yaw,
                "noise_px": noise,
                "world": pts.iter().map(|p| [p.x, p.y, p.z]).collect::<Vec<_>>(),
                "image": image.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
                "focal": focal,
                "principal": principal,
                "truth": {"rotation": rot(&truth), "translation": truth.translation.as_slice()},
                "facefit": {"rotation": rot(&got), "translation": got.translation.as_slice()},
            }));
            println!(
                "yaw {yaw:>5}, noise {noise} px: {} points, facefit vs truth {:.2e}°",
                pts.len(),
                got.rotation_error_deg(&truth)
            );
        }
    }
    std::fs::write(&out_path, serde_json::to_vec(&cases).expect("json")).expect("write");
    println!("wrote {out_path}");
}
