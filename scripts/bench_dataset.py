"""Seconds per view of `drnerf dataset` for each scene in scenes/ (default 200x200, 256 spp).

    python scripts/bench_dataset.py [--res 200] [--spp 256] [--views 3] [--scenes lego glossy analytic]

Per scene: the first view (kernel compilation included) is reported separately; the steady
state is the mean over ``--views`` further views, colour pass + depth/normal pass + writing
the PNG and EXR (what one view of a dataset costs). Prints a Markdown table.
"""
from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def bench_scene(path: Path, res: int, spp: int, views: int, tmp: Path) -> tuple[float, float]:
    """(first view seconds, mean seconds per later view) for scene ``path``."""
    from drnerf.camera import Intrinsics, orbit_poses
    from drnerf.dataset import DEFAULT_FOV_X_DEG, SPLITS, ViewRenderer, load_scene, write_view

    for split in SPLITS:
        (tmp / split).mkdir(parents=True, exist_ok=True)
    scene = load_scene(path)
    K = Intrinsics.from_camera_angle_x(math.radians(DEFAULT_FOV_X_DEG), res, res)
    renderer = ViewRenderer(scene, K, spp, max_depth=8)
    poses = orbit_poses(views + 1, 30.0, 4.0)
    times = []
    for k, c2w in enumerate(poses):
        t0 = time.perf_counter()
        write_view(tmp, "train", k, renderer.render(c2w, seed=k))
        times.append(time.perf_counter() - t0)
    return times[0], sum(times[1:]) / max(1, len(times) - 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--res", type=int, default=200, help="image size (default 200)")
    ap.add_argument("--spp", type=int, default=256, help="samples per pixel (default 256)")
    ap.add_argument("--views", type=int, default=3, help="views timed after the first (default 3)")
    ap.add_argument("--scenes", nargs="+", default=["lego", "glossy", "analytic"],
                    help="scene names in scenes/ or XML paths")
    args = ap.parse_args(argv)

    import drnerf  # noqa: F401  (chooses libLLVM before drjit loads)
    from drnerf.backend import set_variant

    variant = set_variant()
    print(f"variant {variant}, {args.res}x{args.res}, {args.spp} spp, {args.views} timed views\n")
    print("| scene | first view (s, incl. compile) | s / view |")
    print("|---|---|---|")
    for name in args.scenes:
        path = Path(name) if name.endswith(".xml") else ROOT / "scenes" / f"{name}.xml"
        with tempfile.TemporaryDirectory() as tmp:
            first, per_view = bench_scene(path, args.res, args.spp, args.views, Path(tmp))
        print(f"| {path.stem} | {first:.2f} | {per_view:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "bench_dataset.py"))
