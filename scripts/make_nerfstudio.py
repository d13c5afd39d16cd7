"""Write a drnerf dataset again as a nerfstudio capture (``images/`` + ``transforms.json``).

The nerfstudio loader is checked against data of known ground truth this way: every view of
every split of DATA (its PNGs, in split order train, val, test) becomes one frame
``images/view_<k>.png`` of one ``transforms.json`` with its OpenGL ``transform_matrix`` and the
intrinsics ``fl_x, fl_y, cx, cy, w, h``, and no box, near or far: what ``ns-process-data``
writes. ``--points N`` adds what it writes beside them for a COLMAP capture: a sparse point
cloud ``sparse_pc.ply`` (ASCII, ``x y z red green blue``) named by ``ply_file_path``, here up
to N points per view from its EXR's depth at random pixels that hit the scene.

    python scripts/make_nerfstudio.py DATA OUT [--points 400]

``drnerf train OUT`` then trains on every view but each 8th (by file name), which it holds out
as test.
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np


def write_ply_ascii(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """An ASCII PLY of points ``xyz`` (n, 3) float and colours ``rgb`` (n, 3) uint8, as
    nerfstudio's ``sparse_pc.ply``."""
    head = ["ply", "format ascii 1.0", f"element vertex {len(xyz)}", "property float x",
            "property float y", "property float z", "property uchar red",
            "property uchar green", "property uchar blue", "end_header"]
    rows = [f"{x:.8g} {y:.8g} {z:.8g} {r} {g} {b}"
            for (x, y, z), (r, g, b) in zip(xyz.tolist(), rgb.tolist())]
    path.write_text("\n".join(head + rows) + "\n")


def main(argv=None) -> int:
    import imageio.v3 as iio

    from drnerf.camera import rays_numpy
    from drnerf.errors import UserError
    from drnerf.loaders import views_with_depth

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path, help="a drnerf dataset (PNG and EXR per view)")
    ap.add_argument("out", type=Path, help="the nerfstudio folder to write (must not exist)")
    ap.add_argument("--points", type=int, default=0,
                    help="3D points per view in sparse_pc.ply (0: no point cloud)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the pixels drawn (0)")
    args = ap.parse_args(argv)
    if args.out.exists():
        raise UserError(f"{args.out} already exists: choose a new folder")
    if args.points < 0:
        raise UserError(f"--points must be >= 0, got {args.points}")
    rng = np.random.default_rng(args.seed)
    tmp = args.out.with_name(args.out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "images").mkdir(parents=True)
    frames, xyz, rgb, K0 = [], [], [], None
    for k, (c2w, K, depth, png, name) in enumerate(views_with_depth(args.data)):
        K0 = K0 or K
        if (K.fx, K.fy, K.cx, K.cy, K.width, K.height) != (K0.fx, K0.fy, K0.cx, K0.cy,
                                                             K0.width, K0.height):
            raise UserError(f"{name}: another camera than the first view's; this writer "
                            "keeps one set of intrinsics")
        file = f"images/view_{k:04d}.png"
        shutil.copy(png, tmp / file)
        frames.append({"file_path": file, "transform_matrix": np.asarray(c2w).tolist()})
        if args.points:
            hit = np.flatnonzero(depth.ravel() > 0)
            if hit.size == 0:
                continue
            pick = rng.choice(hit, size=min(args.points, hit.size), replace=False)
            py, px = np.divmod(pick, depth.shape[1])
            o, d = rays_numpy(np.asarray(c2w), K, px + 0.5, py + 0.5)
            # the EXR's Z is the depth along the optical axis: t = Z / (d · forward)
            fwd = -np.asarray(c2w)[:3, 2]
            t = depth.ravel()[pick] / (d @ fwd)
            xyz.append(o + t[:, None] * d)
            rgb.append(np.asarray(iio.imread(png))[py, px, :3])
    meta = {"camera_model": "OPENCV", "fl_x": K0.fx, "fl_y": K0.fy, "cx": K0.cx, "cy": K0.cy,
            "w": K0.width, "h": K0.height, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
            "frames": frames}
    if args.points:
        write_ply_ascii(tmp / "sparse_pc.ply", np.concatenate(xyz), np.concatenate(rgb))
        meta["ply_file_path"] = "sparse_pc.ply"
    (tmp / "transforms.json").write_text(json.dumps(meta, indent=1))
    tmp.rename(args.out)
    print(f"wrote {len(frames)} views to {args.out}"
          + (f" and {sum(len(p) for p in xyz)} points" if args.points else ""))
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "make_nerfstudio.py"))
