"""Write a drnerf dataset again in the LLFF layout (``poses_bounds.npy`` + ``images/``).

The LLFF loader is checked against data of known ground truth this way: every view of every
split of DATA (its PNGs, in split order train, val, test) becomes one row of LLFF's pose
matrix (rotation columns down, right, back; the centre; ``[H, W, focal]``) with the near and
far bound LLFF's tools record: the 0.1th and 99.9th percentile of the view's depth ``Z`` (the
EXR's depth channel) over the pixels that hit the scene.

    python scripts/make_llff.py DATA OUT

``drnerf train OUT`` then trains on every view but each 8th, which it holds out as test.
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np


def llff_row(c2w: np.ndarray, height: int, width: int, focal: float, near: float,
             far: float) -> np.ndarray:
    """The 17 numbers of one LLFF row for an OpenGL camera-to-world ``c2w`` (down = -up)."""
    drb = np.stack([-c2w[:3, 1], c2w[:3, 0], c2w[:3, 2]], axis=1)
    pose = np.concatenate([drb, c2w[:3, 3:4], [[height], [width], [focal]]], axis=1)
    return np.concatenate([pose.ravel(), [near, far]])


def main(argv=None) -> int:
    from drnerf.errors import UserError
    from drnerf.loaders import views_with_depth

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path, help="a drnerf dataset (PNG and EXR per view)")
    ap.add_argument("out", type=Path, help="the LLFF folder to write (must not exist)")
    args = ap.parse_args(argv)
    if args.out.exists():
        raise UserError(f"{args.out} already exists: choose a new folder")
    rows, files = [], []
    for c2w, K, depth, png, name in views_with_depth(args.data):
        hit = depth[depth > 0]
        if hit.size == 0:
            raise UserError(f"{name}: no pixel hits the scene, no depth bounds")
        rows.append(llff_row(c2w, K.height, K.width, K.fy, *np.percentile(hit, [0.1, 99.9])))
        files.append(png)
    tmp = args.out.with_name(args.out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "images").mkdir(parents=True)
    for i, f in enumerate(files):
        shutil.copy(f, tmp / "images" / f"view_{i:04d}.png")
    np.save(tmp / "poses_bounds.npy", np.asarray(rows))
    tmp.rename(args.out)
    print(f"wrote {len(rows)} views to {args.out}")
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "make_llff.py"))
