#!/usr/bin/env python3
"""Compare facefit's single-view resection with OpenCV's solvePnP on the same points.

One command (needs numpy and OpenCV: `pip install numpy opencv-python-headless`; not in
CI):
    python3 benches/compare/opencv_pnp.py
It runs facefit's side first,
    cargo run --release -p facefit-core --example pnp_compare target/pnp_compare.json
(the facefit48 landmarks of the default template seen from five cameras around the
head, noise-free and with 1 px Gaussian noise, focal length known), then solves each case with cv2.solvePnP
(SOLVEPNP_ITERATIVE and SOLVEPNP_EPNP) and prints the rotation angle between facefit's
and OpenCV's poses and between each and the truth. Exits 1 if facefit and OpenCV's
iterative solution differ by 0.1 degree or more on any noise-free case.
"""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np


def angle_deg(r_a, r_b):
    """Angle of r_a r_b^T from its skew part and trace (accurate near zero)."""
    m = r_a @ r_b.T
    v = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    return float(np.degrees(np.arctan2(np.linalg.norm(v) / 2.0, (np.trace(m) - 1.0) / 2.0)))


def main():
    root = Path(__file__).resolve().parents[2]
    if len(sys.argv) > 1:
        path = Path(sys.argv[1])
    else:
        path = root / "target" / "pnp_compare.json"
        subprocess.run(
            ["cargo", "run", "--release", "-q", "-p", "facefit-core", "--example", "pnp_compare", str(path)],
            cwd=root,
            check=True,
        )
    worst = 0.0
    for case in json.loads(path.read_text()):
        world = np.asarray(case["world"], dtype=np.float64)
        image = np.asarray(case["image"], dtype=np.float64)
        f = case["focal"]
        cx, cy = case["principal"]
        k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]], dtype=np.float64)
        r_true = np.asarray(case["truth"]["rotation"])
        r_ff = np.asarray(case["facefit"]["rotation"])
        row = [f"yaw {case['yaw']:>5}, noise {case['noise_px']} px: {len(world):2d} points"]
        for name, flag in [("iterative", cv2.SOLVEPNP_ITERATIVE), ("epnp", cv2.SOLVEPNP_EPNP)]:
            ok, rvec, tvec = cv2.solvePnP(world, image, k, None, flags=flag)
            if not ok:
                row.append(f"{name}: failed")
                continue
            r_cv, _ = cv2.Rodrigues(rvec)
            d = angle_deg(r_ff, r_cv)
            if name == "iterative" and case["noise_px"] == 0:
                worst = max(worst, d)
            row.append(f"facefit vs {name} {d:.2e} deg ({name} vs truth {angle_deg(r_cv, r_true):.2e})")
        row.append(f"facefit vs truth {angle_deg(r_ff, r_true):.2e} deg")
        print("   ".join(row))
    print(f"worst facefit vs OpenCV iterative: {worst:.2e} deg (bound 0.1)")
    return 0 if worst < 0.1 else 1


if __name__ == "__main__":
    sys.exit(main())
