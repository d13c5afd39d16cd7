"""``drnerf dataset``: render a NeRF-synthetic dataset of a Mitsuba scene."""
from __future__ import annotations

import argparse

HELP = "render a NeRF-synthetic dataset (transforms_*.json, PNG, EXR with depth) of a Mitsuba scene"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", help="Mitsuba XML scene (its perspective sensors become the extra "
                                 "'scene' split; its integrator is used with --integrator scene)")
    p.add_argument("--out", required=True, help="output folder (created; re-running resumes)")
    p.add_argument("--train", type=int, default=None,
                   help="random training views (default 100)")
    p.add_argument("--val", type=int, default=None,
                   help="random validation views (default 10)")
    p.add_argument("--test", type=int, default=None,
                   help="test views on an orbit at fixed elevation, or on a circle about "
                        "the sensor with --views sensor (default 60)")
    p.add_argument("--res", type=int, default=None, help="square image size (default 200)")
    p.add_argument("--width", type=int, default=None, help="image width (instead of --res)")
    p.add_argument("--height", type=int, default=None, help="image height (instead of --res)")
    p.add_argument("--spp", type=int, default=256, help="samples per pixel (default 256)")
    p.add_argument("--test-spp", type=int, default=None,
                   help="samples per pixel of the test split, the reference evaluation "
                        "compares with (default: --spp); more samples make it less noisy")
    p.add_argument("--fov-x", type=float, default=None,
                   help="horizontal field of view in degrees of orbit views (default 39.6, the "
                        "Blender lego's; views around the sensor keep the sensor's)")
    p.add_argument("--radius", default="auto",
                   help="camera distance from the centre, or auto (default): the distance at "
                        "which the scene's bounding sphere fills --fill of the half field of view")
    p.add_argument("--fill", type=float, default=None,
                   help="auto radius: angular radius of the bounding sphere as a fraction of the "
                        "narrower half field of view, in (0, 1) (default 0.85)")
    p.add_argument("--up", default="auto",
                   help="up axis of the hemisphere and test orbit: auto (default: the world "
                        "axis closest to the image-up of the scene's first perspective or "
                        "thinlens sensor, else +Z), "
                        "x, y, z, -x, -y or -z")
    p.add_argument("--center", default="auto",
                   help="point the cameras look at: auto (default: the centre of the scene's "
                        "bounding box) or X,Y,Z")
    p.add_argument("--poses", default=None, metavar="FILE.json",
                   help="render ground truth at the cameras of this transforms file (Blender "
                        "camera_angle_x at --res, or nerfstudio fl_x/w/h) as the test split, "
                        "instead of random and orbit views")
    p.add_argument("--integrator", choices=["path", "scene"], default="path",
                   help="colour pass: path (default: path tracer with --max-depth) or scene "
                        "(the scene file's own integrator, e.g. volpath for media)")
    p.add_argument("--show-emitters", action="store_true",
                   help="let camera rays see emitters (an environment map becomes an opaque "
                        "background); default: hidden, background transparent")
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
    p.add_argument("--views", choices=["auto", "orbit", "sensor", "mixed"], default="auto",
                   help="where the train/val/test cameras go: orbit (around the scene's "
                        "bounding box), sensor (around the scene file's first perspective "
                        "sensor, with its field of view and aspect ratio: rooms, boxes, "
                        "backdrops), mixed (the orbit, with half the train and val views "
                        "around the scene's sensors) or auto (default: sensor when that "
                        "sensor's view is full of surfaces facing the box's interior or an "
                        "orbit would stand over 4 times as far; mixed when the scene has a "
                        "sensor that sees geometry; orbit without one, or when "
                        "--up/--center/--radius is given)")
    p.add_argument("--spread", type=float, default=None,
                   help="views around the sensor: the cameras lie within this fraction of the "
                        "sensor's focus distance (the median depth the middle of its image "
                        "sees) of the sensor "
                        "(default 0.1)")
    p.add_argument("--quiet", "--no-progress", action="store_true", dest="quiet",
                   help="no progress bar")
    p.add_argument("-D", action="append", default=[], metavar="NAME=VALUE", dest="define",
                   help="set the scene file's $NAME (as Mitsuba's -D); repeat for more")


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

    from drnerf.dataset import (DEFAULT_FOV_X_DEG, DatasetConfig, generate_dataset,
                                parse_params, parse_shard)
    from drnerf.errors import UserError
    from drnerf.framing import DEFAULT_FILL, DEFAULT_SPREAD, parse_radius
    from drnerf.poses import parse_pose_noise, perturb_transforms_file

    counts = {k: getattr(args, k) for k in ("train", "val", "test")}
    if args.poses is not None and any(v is not None for v in counts.values()):
        given = " ".join(f"--{k} {v}" for k, v in counts.items() if v is not None)
        raise UserError(f"{given}: with --poses the dataset is the file's cameras alone (its "
                        "test split); leave the counts out, or render random views into "
                        "another folder without --poses")
    defaults = {"train": 100, "val": 10, "test": 60}
    for k, v in counts.items():
        setattr(args, k, defaults[k] if v is None else v)
    noise = parse_pose_noise(args.pose_noise) if args.pose_noise is not None else None
    width, height = _size(args)
    shard_index, shard_count = parse_shard(args.shard)
    cfg = DatasetConfig(
        scene=args.scene, out=args.out, n_train=args.train, n_val=args.val, n_test=args.test,
        width=width, height=height, spp=args.spp, test_spp=args.test_spp,
        fov_x_deg=DEFAULT_FOV_X_DEG if args.fov_x is None else args.fov_x,
        radius=parse_radius(args.radius), sphere=args.sphere, seed=args.seed,
        test_elevation_deg=args.test_elevation, max_depth=args.max_depth,
        shard_index=shard_index, shard_count=shard_count, up=args.up, center=args.center,
        fill=DEFAULT_FILL if args.fill is None else args.fill, poses=args.poses,
        integrator=args.integrator, show_emitters=args.show_emitters, views=args.views,
        spread=DEFAULT_SPREAD if args.spread is None else args.spread,
        params=parse_params(args.define))
    summary = generate_dataset(cfg, progress=not args.quiet)
    for note in summary["notes"]:
        print(note)
    f = summary["framing"]
    splits = ", ".join(f"{k} {v}" for k, v in summary["splits"].items())
    if summary["views"] == "sensor":
        print(f"views around the scene's sensor ({summary['views_reason']}; --views orbit to "
              f"orbit the box instead): focus {_vec(f.center)} at {f.radius:.4g}, cameras "
              f"within {cfg.spread * f.radius:.4g} of the sensor; splits {splits}")
    else:
        how = "" if summary["up_from"] == "--up" else \
            f" ({summary['up_from']}; --up to choose another)"
        print(f"framing: up {_vec(f.up)}{how}, centre {_vec(f.center)}, radius {f.radius:.4g}, "
              f"near {f.near:.4g}, far {f.far:.4g}; splits {splits}")
        if summary["views"] == "mixed":
            k, sp = summary["n_sensors"], summary["splits"]
            whose = (f"sensor (within {cfg.spread:g} times its focus distance of it" if k == 1
                     else f"{k} sensors (within {cfg.spread:g} times each one's focus "
                          "distance of it")
            print(f"views: an orbit of the scene's box, with {summary['around']['train']} of "
                  f"the {sp.get('train', 0)} train and {summary['around']['val']} of the "
                  f"{sp.get('val', 0)} val views around the scene's {whose}: the scene's own "
                  f"views train from nearby; {summary['views_reason']}; --views orbit or "
                  "--views sensor for one kind)")
        elif summary["views_reason"] not in ("--views orbit", "--poses"):
            print(f"views: an orbit of the scene's box ({summary['views_reason']})")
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


def _vec(v) -> str:
    return "(" + ", ".join(f"{float(x) + 0.0:.4g}" for x in v) + ")"      # no "-0"
