"""Write a drnerf dataset again as a COLMAP capture (``images/`` + ``sparse/0/``).

The COLMAP loader is checked against data of known ground truth this way: every view of every
split of DATA (its PNGs, in split order train, val, test) becomes one registered image of a
COLMAP model, named ``view_<k>.png``, with its pose (COLMAP's world-to-camera quaternion and
translation in OpenCV axes) and a ``PINHOLE`` camera (one per distinct intrinsics). In place of
COLMAP's triangulated points, each view contributes up to ``--points`` 3D points from its
EXR's depth channel at random pixels that hit the scene, each observed by that view.

    python scripts/make_colmap.py DATA OUT [--text] [--points 400] [--scale S]

``--scale S`` writes the capture in a world S times as large (camera centres and points
scaled about the origin): COLMAP's world has no unit, so a capture may come in any.

``drnerf train OUT`` then trains on every view but each 8th, which it holds out as test.
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    from drnerf.camera import GL_TO_OPENCV, rays_numpy
    from drnerf.colmap import Camera, Image, rotation_to_quaternion, write_model
    from drnerf.errors import UserError
    from drnerf.loaders import views_with_depth

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path, help="a drnerf dataset (PNG and EXR per view)")
    ap.add_argument("out", type=Path, help="the COLMAP folder to write (must not exist)")
    ap.add_argument("--text", action="store_true", help="write .txt files instead of .bin")
    ap.add_argument("--points", type=int, default=400, help="3D points per view (400)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the pixels drawn (0)")
    ap.add_argument("--scale", type=float, default=1.0,
                    help="write the world this many times as large (1)")
    args = ap.parse_args(argv)
    if not (np.isfinite(args.scale) and args.scale > 0):
        raise UserError(f"--scale must be a positive number, got {args.scale}")
    if args.out.exists():
        raise UserError(f"{args.out} already exists: choose a new folder")
    if args.points < 1:
        raise UserError(f"--points must be >= 1, got {args.points}")
    rng = np.random.default_rng(args.seed)
    cameras, images, files, ids, xyz = {}, [], [], [], []
    for c2w, K, depth, png, name in views_with_depth(args.data):
        h, w = depth.shape
        key = (K.fx, K.fy, K.cx, K.cy, K.width, K.height)
        if key not in cameras:
            cameras[key] = Camera(len(cameras) + 1, "PINHOLE", w, h, key[:4])
        c2w = np.array(c2w, np.float64)
        c2w[:3, 3] *= args.scale
        w2c = np.linalg.inv(c2w @ GL_TO_OPENCV)
        hit = np.flatnonzero(depth.ravel() > 0)
        if hit.size == 0:
            raise UserError(f"{name}: no pixel hits the scene, no 3D points")
        pick = rng.choice(hit, size=min(args.points, hit.size), replace=False)
        o, d = rays_numpy(c2w, K, pick % w + 0.5, pick // w + 0.5)
        first = len(ids) + 1
        ids.extend(range(first, first + len(pick)))
        xyz.append(o + d * (args.scale * depth.ravel()[pick, None]))
        images.append(Image(len(images) + 1, rotation_to_quaternion(w2c[:3, :3]),
                            w2c[:3, 3].copy(), cameras[key].id, f"view_{len(images):04d}.png",
                            np.arange(first, first + len(pick), dtype=np.int64)))
        files.append(png)
    tmp = args.out.with_name(args.out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "images").mkdir(parents=True)
    for im, f in zip(images, files):
        shutil.copy(f, tmp / "images" / im.name)
    write_model(tmp / "sparse" / "0", list(cameras.values()), images,
                {"ids": np.asarray(ids, np.int64), "xyz": np.concatenate(xyz)}, text=args.text)
    tmp.rename(args.out)
    print(f"wrote {len(images)} views, {len(cameras)} camera(s) and {len(ids)} points to "
          f"{args.out}")
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "make_colmap.py"))
