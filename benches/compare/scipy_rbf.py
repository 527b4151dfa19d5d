#!/usr/bin/env python3
"""Compare facefit's global RBF (Biharmonic phi(r) = r + affine) with SciPy.

SciPy's RBFInterpolator(kernel="linear", degree=1) is the same interpolant: its
"linear" kernel is -r (conditionally positive definite of order 1, the sign only flips
the coefficients) plus a degree-1 polynomial with the same side conditions.

One command (needs numpy and scipy: `pip install numpy scipy`; not in CI):
    python3 benches/compare/scipy_rbf.py
It first runs facefit's side,
    cargo run --release -p facefit-core --example rbf_compare target/rbf_compare.json
which writes the input (48 template feature points, fixed displacements, every
template position as evaluation point), facefit's answer and facefit's timings; then
it times SciPy on the same data in the same run. Pass a JSON path to skip the cargo
step and reuse a file.

Prints the maximum difference relative to the largest displacement, and fit/eval
times of both sides with their ratio. Exits 1 if the relative difference is >= 1e-8.
"""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy.interpolate import RBFInterpolator


def best_of(fn, repeats):
    best = float("inf")
    result = None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - start)
    return best, result


def main():
    root = Path(__file__).resolve().parents[2]
    if len(sys.argv) > 1:
        path = Path(sys.argv[1])
    else:
        path = root / "target" / "rbf_compare.json"
        subprocess.run(
            ["cargo", "run", "--release", "-q", "-p", "facefit-core", "--example", "rbf_compare", str(path)],
            cwd=root,
            check=True,
        )
    data = json.loads(path.read_text())
    centres = np.asarray(data["centres"], dtype=np.float64)
    values = np.asarray(data["values"], dtype=np.float64)
    points = np.asarray(data["points"], dtype=np.float64)
    facefit = np.asarray(data["facefit"], dtype=np.float64)
    print(f"{len(centres)} centres x {len(points)} points ({data['kernel']})")

    t_fit, rbf = best_of(lambda: RBFInterpolator(centres, values, kernel="linear", degree=1), 20)
    t_eval, scipy_result = best_of(lambda: rbf(points), 20)

    scale = np.abs(values).max()
    diff = np.abs(scipy_result - facefit).max() / scale
    at_centres = np.abs(rbf(centres) - values).max() / scale
    print(f"max |scipy - facefit| / max|d| = {diff:.3e}   (scipy at centres: {at_centres:.1e})")
    ff_fit, ff_eval = data["facefit_fit_seconds"], data["facefit_eval_seconds"]
    print(f"fit : scipy {t_fit * 1e3:8.3f} ms   facefit {ff_fit * 1e3:8.3f} ms   ratio {t_fit / ff_fit:6.1f}x")
    print(f"eval: scipy {t_eval * 1e3:8.3f} ms   facefit {ff_eval * 1e3:8.3f} ms   ratio {t_eval / ff_eval:6.1f}x")
    total = t_fit + t_eval
    print(f"fit + eval: scipy {total * 1e3:8.3f} ms   facefit global {(ff_fit + ff_eval) * 1e3:8.3f} ms   "
          f"ratio {total / (ff_fit + ff_eval):6.1f}x")
    if "facefit_regionwise_seconds" in data:
        rw = data["facefit_regionwise_seconds"]
        print(f"whole-template deformation: facefit regionwise {rw * 1e3:8.3f} ms   "
              f"vs scipy fit + eval {total / rw:6.1f}x")
    return 0 if diff < 1e-8 else 1


if __name__ == "__main__":
    sys.exit(main())
