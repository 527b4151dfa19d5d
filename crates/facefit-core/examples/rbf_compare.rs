//! Writes the input and facefit's answer for the side-by-side comparison with SciPy's
//! `RBFInterpolator` (`benches/compare/scipy_rbf.py`), with facefit's timings: the
//! `global` interpolant (biharmonic φ(r) = r + affine, SciPy's `linear`, degree 1) on the
//! 48 facefit48 landmarks of the default template, evaluated at every template position,
//! and the whole `regionwise` deformation of the template.
//!
//! Run: `cargo run --release -p facefit-core --example rbf_compare [OUT.json]`
//! (default `target/rbf_compare.json`), then `python3 benches/compare/scipy_rbf.py`.

use std::time::Instant;

use facefit_core::deform::{DeformConfig, RegionWeights, deform};
use facefit_core::rbf::{Kernel, Polynomial, pighin};
use nalgebra::{Point3, Vector3};

/// Best wall time of `reps` runs, seconds: the machine is shared, the minimum is stable.
fn best_of<T>(reps: u32, mut f: impl FnMut() -> T) -> (f64, T) {
    let mut best = f64::INFINITY;
    let mut out = f();
    for _ in 0..reps {
        let start = Instant::now();
        out = f();
        best = best.min(start.elapsed().as_secs_f64());
    }
    (best, out)
}

fn main() {
    let out_path = std::env::args().nth(1).unwrap_or_else(|| {
        concat!(env!("CARGO_MANIFEST_DIR"), "/../../target/rbf_compare.json").to_string()
    });
    let t = facefit_core::template::default_template().expect("built-in template");
    let landmarks = t.landmark_positions("facefit48").expect("facefit48");
    let centres: Vec<Point3<f64>> = landmarks.iter().map(|(_, p)| *p).collect();
    let values: Vec<Vector3<f64>> = (0..centres.len())
        .map(|i| {
            let a = i as f64 * 0.71 + 0.3;
            Vector3::new(a.sin(), (1.3 * a).cos(), (0.7 * a).sin()) * 0.004
        })
        .collect();
    let points = &t.mesh.positions;

    let (fit_s, global) = best_of(200, || {
        pighin::fit(&centres, &values, Kernel::Biharmonic, Polynomial::Affine).expect("fit")
    });
    let (eval_s, result) = best_of(200, || global.eval_many(points));
    let weights = RegionWeights::compute(&t);
    let names: Vec<(&str, Vector3<f64>)> = landmarks
        .iter()
        .map(|(n, _)| *n)
        .zip(values.iter().copied())
        .collect();
    let (regionwise_s, _) = best_of(200, || {
        deform(&t, &weights, "facefit48", &names, &DeformConfig::default()).expect("deform")
    });

    println!("{} centres x {} points", centres.len(), points.len());
    println!(
        "facefit global (biharmonic + affine): fit {:.3} ms, eval {:.3} ms",
        fit_s * 1e3,
        eval_s * 1e3
    );
    println!(
        "facefit regionwise deformation of the whole template: {:.3} ms",
        regionwise_s * 1e3
    );
    let xyz = |v: &[Vector3<f64>]| v.iter().map(|p| vec![p.x, p.y, p.z]).collect::<Vec<_>>();
    let pts = |v: &[Point3<f64>]| v.iter().map(|p| vec![p.x, p.y, p.z]).collect::<Vec<_>>();
    let json = serde_json::json!({
        "kernel": "biharmonic r + affine (scipy: linear, degree 1)",
        "centres": pts(&centres),
        "values": xyz(&values),
        "points": pts(points),
        "facefit": xyz(&result),
        "facefit_fit_seconds": fit_s,
        "facefit_eval_seconds": eval_s,
        "facefit_regionwise_seconds": regionwise_s,
    });
    std::fs::write(&out_path, serde_json::to_vec(&json).expect("json"))
        .expect("write comparison file");
    println!("wrote {out_path}");
}
