#!/usr/bin/env python3
"""Compare facefit's texture fusion with eos's extract_texture for one view at 512².

One command (needs numpy and eos: `pip install numpy eos-py`; not in CI):
    python3 benches/compare/eos_texture.py
It runs facefit's side first,
    cargo run --release -p facefit-core --example texture_compare target/texture_compare
which writes the default template's skin (render vertices, UVs, triangles), one
1600x1200 photo of it from the front (procedural texture on the skin), the pinhole
camera, facefit's best time for fusing that view into 512² (visibility, weights, gain
step, multiband blend, hole filling, gutter) and the fused texture. Then it builds the
same mesh as an eos.core.Mesh and times eos.render.extract_texture on the same photo at
512² in the same run. eos takes an affine camera only: the scaled orthographic pose
that best reproduces the pinhole camera's projection of the mesh vertices
(eos.fitting.estimate_orthographic_projection_linear on the pinhole pixels) stands in
for it; its reprojection error against the pinhole camera is printed.

Prints both timings and the ratio (eos / facefit), and the agreement (PSNR, 8-bit sRGB)
of the two textures on the texels both fill. Pass a directory to skip the cargo step
and reuse its files.
"""

import json
import subprocess
import sys
import time
from pathlib import Path

import eos
import numpy as np


def best_of(fn, repeats):
    best = float("inf")
    result = None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - start)
    return best, result


def srgb8(linear):
    c = np.clip(linear, 0.0, 1.0)
    s = np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1.0 / 2.4) - 0.055)
    return np.round(s * 255.0)


def psnr(a, b):
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0**2 / mse)


def main():
    root = Path(__file__).resolve().parents[2]
    if len(sys.argv) > 1:
        out = Path(sys.argv[1])
    else:
        out = root / "target" / "texture_compare"
        subprocess.run(
            ["cargo", "run", "--release", "-q", "-p", "facefit-core", "--example", "texture_compare", str(out)],
            cwd=root,
            check=True,
        )
    data = json.loads((out / "input.json").read_text())
    width, height, size = data["width"], data["height"], data["size"]
    vertices = np.asarray(data["vertices"], dtype=np.float64)
    texcoords = np.asarray(data["texcoords"], dtype=np.float32)
    triangles = np.asarray(data["triangles"], dtype=np.int64)
    photo = np.fromfile(out / "photo.rgba", dtype=np.uint8).reshape(height, width, 4)
    facefit = np.fromfile(out / "facefit.rgb", dtype="<f4").reshape(size, size, 3)
    seen = np.asarray(data["facefit_seen"], dtype=bool).reshape(size, size)
    print(f"mesh: {len(vertices)} vertices, {len(triangles)} skin triangles; photo {width}x{height}")

    # The pinhole camera's pixels of every vertex, and the affine camera fitted to those
    # of the vertices facing the camera (the part of the head the photo shows).
    cam = data["camera"]
    r = np.asarray(cam["rotation"])
    t = np.asarray(cam["translation"])
    q = vertices @ r.T + t
    pixels = cam["focal_px"] * q[:, :2] / q[:, 2:3] + np.asarray(cam["principal"])
    corners = vertices[triangles]
    face_normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, triangles[:, k], face_normals)
    centre = -r.T @ t
    facing = np.einsum("ij,ij->i", normals, centre - vertices) > 0.0
    pose = eos.fitting.estimate_orthographic_projection_linear(
        [p.astype(np.float32).reshape(2, 1) for p in pixels[facing]],
        [np.append(v, 1.0).astype(np.float32).reshape(4, 1) for v in vertices[facing]],
        True,
        height,
    )
    params = eos.fitting.RenderingParameters(pose, width, height)
    affine = np.asarray(eos.fitting.get_3x4_affine_camera_matrix(params, width, height), dtype=np.float64)
    projected = np.c_[vertices, np.ones(len(vertices))] @ affine.T
    err = np.linalg.norm(projected[facing, :2] - pixels[facing], axis=1)
    print(f"affine stand-in for the pinhole camera, on the {facing.sum()} vertices facing it: "
          f"reprojection error mean {err.mean():.2f} px, max {err.max():.2f} px")

    mesh = eos.core.Mesh(
        [v.astype(np.float32).reshape(3, 1) for v in vertices],
        [list(map(int, tri)) for tri in triangles],
        texcoords=[uv.reshape(2, 1) for uv in texcoords],
    )
    repeats = 3
    t_eos, texture = best_of(lambda: eos.render.extract_texture(mesh, params, photo, size), repeats)
    texture = np.asarray(texture)
    t_ff = data["facefit_seconds"]
    filled = texture[:, :, 3] > 0
    print(f"eos fills {100.0 * filled.mean():.1f}% of the {size}x{size} texels, "
          f"facefit sees {100.0 * seen.mean():.1f}% (and fills the rest)")

    ours = srgb8(facefit)
    for name, theirs, mask in [
        ("v as eos writes it", texture, filled),
        ("v flipped", texture[::-1], filled[::-1]),
    ]:
        both = mask & seen
        if both.any():
            print(f"agreement on {both.sum()} texels both fill ({name}): "
                  f"PSNR {psnr(theirs[both][:, :3], ours[both]):.2f} dB")

    print(f"one view at {size}²: eos {t_eos * 1e3:9.2f} ms (best of {repeats})   "
          f"facefit {t_ff * 1e3:7.2f} ms (best of 20)   ratio {t_eos / t_ff:7.1f}x")
    t_prepared = data.get("facefit_prepared_seconds")
    if t_prepared:
        print(f"  facefit on the template's prepared atlas (as `facefit fit` runs): "
              f"{t_prepared * 1e3:7.2f} ms   ratio {t_eos / t_prepared:7.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
