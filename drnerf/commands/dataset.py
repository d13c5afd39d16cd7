"""``drnerf dataset``: render a NeRF-synthetic dataset of a Mitsuba scene."""
from __future__ import annotations

import argparse

HELP = "render a NeRF-synthetic dataset (transforms_*.json, PNG, EXR with depth) of a Mitsuba scene"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", help="Mitsuba XML scene (its sensors and integrator are ignored)")
    p.add_argument("--out", required=True, help="output folder (created; re-running resumes)")
    p.add_argument("--train", type=int, default=100, help="random training views (default 100)")
    p.add_argument("--val", type=int, default=10, help="random validation views (default 10)")
    p.add_argument("--test", type=int, default=60,
                   help="test views on an orbit at fixed elevation (default 60)")
    p.add_argument("--res", type=int, default=None, help="square image size (default 200)")
    p.add_argument("--width", type=int, default=None, help="image width (instead of --res)")
    p.add_argument("--height", type=int, default=None, help="image height (instead of --res)")
    p.add_argument("--spp", type=int, default=256, help="samples per pixel (default 256)")
    p.add_argument("--fov-x", type=float, default=None,
                   help="horizontal field of view in degrees (default 39.6, the Blender lego's)")
    p.add_argument("--radius", type=float, default=4.0,
                   help="camera distance from the origin (default 4)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--hemisphere", dest="sphere", action="store_false",
                       help="random views on the upper hemisphere (default)")
    where.add_argument("--sphere", dest="sphere", action="store_true",
                       help="random views on the full sphere")
    p.set_defaults(sphere=False)
    p.add_argument("--test-elevation", type=float, default=30.0,
                   help="elevation of the test orbit in degrees (default 30)")
    p.add_argument("--max-depth", type=int, default=8, help="path tracer depth (default 8)")
    p.add_argument("--seed", type=int, default=0, help="seed for cameras and sampling (default 0)")
    p.add_argument("--shard", default="0/1",
                   help="I/N: render only views g with g %% N == I (I from 0), to split the work; "
                        "JSON files appear once all views exist")
    p.add_argument("--pose-noise", default=None, metavar="DEG,UNITS",
                   help="perturb the training poses (each turned by DEG degrees about a random "
                        "axis through its centre, moved UNITS in a random direction): "
                        "transforms_train.json gets the noisy poses, "
                        "transforms_train_exact.json keeps the exact ones")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _size(args) -> tuple[int, int]:
    from drnerf.errors import UserError

    if args.res is not None and (args.width is not None or args.height is not None):
        raise UserError("give either --res or --width/--height, not both")
    if args.res is not None:
        return args.res, args.res
    return (args.width if args.width is not None else 200,
            args.height if args.height is not None else 200)


def run(args) -> int:
    import sys

    from drnerf.dataset import DEFAULT_FOV_X_DEG, DatasetConfig, generate_dataset, parse_shard
    from drnerf.poses import parse_pose_noise, perturb_transforms_file

    noise = parse_pose_noise(args.pose_noise) if args.pose_noise is not None else None
    width, height = _size(args)
    shard_index, shard_count = parse_shard(args.shard)
    cfg = DatasetConfig(
        scene=args.scene, out=args.out, n_train=args.train, n_val=args.val, n_test=args.test,
        width=width, height=height, spp=args.spp,
        fov_x_deg=DEFAULT_FOV_X_DEG if args.fov_x is None else args.fov_x,
        radius=args.radius, sphere=args.sphere, seed=args.seed,
        test_elevation_deg=args.test_elevation, max_depth=args.max_depth,
        shard_index=shard_index, shard_count=shard_count)
    summary = generate_dataset(cfg, progress=not args.quiet)
    rate = (f", {summary['seconds_per_view']:.2f} s/view" if summary["seconds_per_view"] else "")
    print(f"rendered {summary['rendered']} views, skipped {summary['skipped']} complete{rate}")
    if summary["complete"]:
        print(f"dataset complete: {args.out}")
        if noise is not None:
            perturb_transforms_file(args.out, "train", *noise, seed=args.seed)
            print(f"training poses perturbed by {noise[0]:g} deg, {noise[1]:g} units "
                  "(exact ones in transforms_train_exact.json)")
    else:
        print(f"{summary['missing']} views of other shards still missing: the transforms JSON "
              "files are written when every view exists (run the other shards, or rerun without "
              "--shard)", file=sys.stderr)
    return 0
