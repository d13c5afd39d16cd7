"""``drnerf train DATA --out RUN``: train a radiance field (see :mod:`drnerf.train`)."""
from __future__ import annotations

import json

HELP = "Train a NeRF on a multi-view dataset (Blender/NeRF-synthetic, nerfstudio, drnerf EXR)"


def add_arguments(parser) -> None:
    parser.add_argument("data", help="dataset folder (Blender transforms_{train,val,test}.json, "
                                     "nerfstudio transforms.json, or LLFF poses_bounds.npy)")
    parser.add_argument("--out", required=True, help="run folder (checkpoints, metrics, plots)")
    parser.add_argument("--config", default=None,
                        help="field: fast (default; hash grid + occupancy grid, 32-wide MLPs, "
                             "2^17 table), hashgrid (the same with 64-wide MLPs, 2^19 table), "
                             "classic (the NeRF paper, coarse + fine), mlp (a small MLP)")
    parser.add_argument("--iters", type=int, default=None, help="optimizer steps (default 2000)")
    parser.add_argument("--batch-rays", type=int, default=None,
                        help="rays per step of the classic and mlp configs (default 1024); "
                             "fast and hashgrid fit their rays to a sample budget each step, "
                             "and this caps only their first step")
    parser.add_argument("--chunk-rays", type=int, default=None, metavar="N",
                        help="render a step's rays N at a time and add up their gradients "
                             "(the same step in less memory; default: 256 for the classic "
                             "config, the whole batch for the others; 0: the whole batch)")
    parser.add_argument("--lr", type=float, default=None,
                        help="initial Adam learning rate (default per config: fast and "
                             "hashgrid 3e-2, classic 5e-4, mlp 1e-2); decays exponentially, "
                             "see --lr-final")
    parser.add_argument("--lr-final", type=float, default=None,
                        help="the decay factor: the learning rate falls to this fraction of "
                             "--lr over the decay horizon (default 0.1)")
    parser.add_argument("--lr-decay-steps", type=int, default=None,
                        help="decay horizon in steps (default 0: the whole run, i.e. --iters "
                             "or --max-time; the NeRF paper's classic schedule is 250000)")
    parser.add_argument("--lr-warmup", type=int, default=None,
                        help="ramp the learning rate up linearly over the first K steps "
                             "(default 0: off)")
    parser.add_argument("--mlp-l2", type=float, default=None,
                        help="weight of an L2 penalty on the MLP weights (not the hash table) "
                             "added to the loss (default 0: off)")
    parser.add_argument("--distortion", type=float, default=None,
                        help="weight of the distortion loss, which pulls each ray's weights "
                             "together into a thin surface (default 0: off)")
    parser.add_argument("--depth-loss", type=float, default=None, metavar="W",
                        help="weight of a loss on each ray's rendered depth against the "
                             "dataset's own (the EXR depth drnerf dataset writes): mean "
                             "((D - z) / z)^2; helps rooms and plain walls (default 0: off)")
    parser.add_argument("--precrop-iters", type=int, default=None,
                        help="first steps draw rays from the image centres only (default 0; "
                             "the NeRF paper's code uses 500 for its Blender scenes)")
    parser.add_argument("--precrop-frac", type=float, default=None,
                        help="size of that central crop, fraction of width and height "
                             "(default 0.5)")
    parser.add_argument("--betas", type=float, nargs=2, default=None, metavar=("B1", "B2"),
                        help="Adam beta_1 beta_2 (default: fast/hashgrid 0.9 0.99, "
                             "others 0.9 0.999)")
    parser.add_argument("--eps", type=float, default=None,
                        help="Adam epsilon (default: fast/hashgrid 1e-15, others 1e-8)")
    parser.add_argument("--bg", choices=["white", "black", "random"], default=None,
                        help="training background (default: random for the fast config, "
                             "white for the others; random: a random colour per ray, evaluated "
                             "on white)")
    parser.add_argument("--seed", type=int, default=None, help="random seed (default 0)")
    parser.add_argument("--downscale", type=int, choices=[1, 2, 4, 8], default=None,
                        help="shrink images by this factor (area filter)")
    parser.add_argument("--colorspace", choices=["srgb", "linear"], default=None,
                        help="srgb: PNG values as stored (default); linear: drnerf's EXR views")
    parser.add_argument("--val-every", type=int, default=None,
                        help="validate every N steps (default 500; 0: only at the end)")
    parser.add_argument("--val-views", type=int, default=None,
                        help="views rendered at each validation (default 4)")
    parser.add_argument("--ckpt-every", type=int, default=None,
                        help="checkpoint every N steps (default 500)")
    parser.add_argument("--max-time", type=float, default=None,
                        help="stop after this many seconds of training (compilation included; "
                             "validation, every --val-every steps and at the end, comes on "
                             "top); the learning-rate schedule is fitted to the budget")
    parser.add_argument("--hdr", action="store_true", default=None,
                        help="learn linear colours above 1 (highlights, lights; needs "
                             "--colorspace linear and the fast or hashgrid config): colours "
                             "through exp instead of a sigmoid, a loss relative to the "
                             "radiance")
    parser.add_argument("--pose-refine", action="store_true", default=None,
                        help="learn an SE(3) correction of every training pose jointly with the "
                             "field; refined poses are written to RUN/transforms_train_refined.json")
    parser.add_argument("--pose-lr", type=float, default=None,
                        help="with --pose-refine: Adam learning rate of the pose corrections "
                             "(default 5e-3 for cameras around a scene, 1e-3 for cameras that "
                             "all look one way; decays to --pose-lr-final of itself)")
    parser.add_argument("--pose-lr-final", type=float, default=None,
                        help="with --pose-refine: the pose learning rate at the end of the run, "
                             "as a fraction of --pose-lr (default 0.1)")
    parser.add_argument("--pose-reg", type=float, default=None,
                        help="with --pose-refine: weight of the penalty that keeps the "
                             "corrections small (default 1e-4); the run's frame is recorded "
                             "apart from it")
    parser.add_argument("--pose-warmup", type=int, default=None,
                        help="with --pose-refine: steps that train the field only (default 100)")
    parser.add_argument("--pose-c2f", type=int, default=None,
                        help="with --pose-refine and a hash-grid field: fade the finer hash "
                             "levels in over this many first steps (coarse-to-fine; default 400 "
                             "for hash-grid fields; 0: off)")
    parser.add_argument("--pose-pivot", choices=["auto", "camera", "scene"], default=None,
                        help="with --pose-refine: a correction turns the camera about the point "
                             "on its axis at the scene centre's distance (scene) or about its "
                             "centre (camera); auto (default): camera when the training cameras "
                             "all look one way (a forward-facing capture), else scene")
    parser.add_argument("--environment", choices=["auto", "on", "off"], default=None,
                        help="learn an environment map behind the field, for images without a "
                             "transparent background (a visible environment map, photos): "
                             "auto (default) when every training pixel is opaque")
    parser.add_argument("--ndc", choices=["auto", "on", "off"], default=None,
                        help="train in the normalised device coordinates of the cameras' mean "
                             "pose, as the original paper's forward-facing scenes: auto "
                             "(default) for a forward-facing capture with depth bounds (LLFF)")
    parser.add_argument("--contract", choices=["auto", "on", "off"], default=None,
                        help="contract all of space about the scene box (mip-NeRF 360), so the "
                             "field holds content at any distance: for captures without bounds "
                             "(a garden, a street, a floor to the horizon); auto (default): "
                             "for a capture around a box drnerf guessed, opaque everywhere")
    parser.add_argument("--box", default=None, metavar="X0,Y0,Z0,X1,Y1,Z1",
                        help="train in this scene box (and contract space about it with "
                             "--contract) instead of the dataset's own or guessed box (auto), in "
                             "the frame of the dataset's files (COLMAP's for COLMAP data); write "
                             "--box=X0,... when X0 is negative")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its last checkpoint (same result "
                             "as an uninterrupted run)")
    parser.add_argument("--no-progress", "--quiet", action="store_true", dest="no_progress",
                        help="no progress bar")
    parser.add_argument("--viewer", action="store_true",
                        help="serve a live web viewer while training (see 'drnerf view'); "
                             "it takes at most ~10%% of the training time")
    parser.add_argument("--port", type=int, default=None,
                        help="the viewer's port (default 8080; needs --viewer)")
    parser.add_argument("--host", default=None,
                        help="the viewer's address (default 127.0.0.1; needs --viewer)")


_FIELDS = {"config": "field", "iters": "iters", "batch_rays": "batch_rays", "lr": "lr",
           "bg": "bg", "seed": "seed", "downscale": "downscale", "colorspace": "colorspace",
           "val_every": "val_every", "ckpt_every": "ckpt_every", "max_time": "max_time",
           "lr_final": "lr_final", "lr_decay_steps": "lr_decay_steps", "betas": "betas",
           "eps": "eps", "val_views": "val_views", "precrop_iters": "precrop_iters",
           "precrop_frac": "precrop_frac", "pose_refine": "pose_refine", "pose_lr": "pose_lr",
           "pose_lr_final": "pose_lr_final",
           "pose_reg": "pose_reg", "pose_warmup": "pose_warmup", "pose_c2f": "pose_c2f",
           "pose_pivot": "pose_pivot", "lr_warmup": "lr_warmup", "mlp_l2": "mlp_l2",
           "distortion": "distortion", "environment": "environment", "ndc": "ndc",
           "contract": "contract", "depth_loss": "depth_loss", "chunk_rays": "chunk_rays",
           "hdr": "hdr"}


def config_from_args(args):
    """A TrainConfig from the given flags (defaults elsewhere); ``--max-time`` alone means
    no step limit."""
    from drnerf.errors import UserError
    from drnerf.train import TrainConfig

    kw = {dst: getattr(args, src) for src, dst in _FIELDS.items()
          if getattr(args, src) is not None}
    pose_flags = [f"--{k.replace('_', '-')}" for k in ("pose_lr", "pose_lr_final", "pose_reg",
                                                       "pose_warmup", "pose_c2f", "pose_pivot")
                  if getattr(args, k) is not None]
    if pose_flags and not args.pose_refine:
        raise UserError(f"{', '.join(pose_flags)} only apply with --pose-refine")
    if args.max_time is not None and args.iters is None:
        from drnerf.train import TIME_ONLY_STEPS

        kw["iters"] = TIME_ONLY_STEPS
    if args.box is not None:
        from drnerf.bounds import parse_box

        box = parse_box(args.box, None)
        if box is not None:                       # --box auto: the dataset's own
            kw["box"] = tuple(tuple(float(v) for v in r) for r in box)
    return TrainConfig(**kw)


def run(args) -> int:
    from pathlib import Path

    from drnerf.errors import UserError
    from drnerf.train import build_trainer

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out '{out}' is a file: give a folder for the run")
    if not args.viewer and (args.port is not None or args.host is not None):
        raise UserError("--port and --host set up the viewer: add --viewer")
    host, port = args.host or "127.0.0.1", args.port if args.port is not None else 8080
    if args.viewer:
        from drnerf.viewer.app import check_port_free
        check_port_free(host, port)
    if out.is_dir():
        from drnerf.checkpoint import check_not_locked

        check_not_locked(out)
    if args.resume:
        allowed = {"iters", "max_time", "val_every", "ckpt_every", "val_views", "chunk_rays"}
        given = {k for k in _FIELDS if getattr(args, k) is not None}
        changed = _changed_settings(args, out, given - allowed)
        if changed:
            flags = lambda names: ", ".join("--" + k.replace("_", "-") for k in sorted(names))
            raise UserError(f"--resume keeps the run's settings; only {flags(allowed)} may "
                            f"change (got {flags(changed)} with other values than the run's)")
        overrides = {_FIELDS[k]: getattr(args, k) for k in given & allowed}
        trainer = build_trainer(args.data, out, resume=True, overrides=overrides,
                                progress=not args.no_progress, lock=True)
    else:
        if (out / "checkpoint.json").exists():
            raise UserError(f"'{out}' already holds a run: use --resume to continue it or "
                            "choose another --out")
        trainer = build_trainer(args.data, out, config_from_args(args),
                                progress=not args.no_progress, lock=True)
    try:
        viewer = _start_viewer(trainer, host, port) if args.viewer else None
        try:
            result = trainer.run()
        finally:
            if viewer is not None:
                viewer.close()
    finally:
        if trainer.lock is not None:          # the run folder is free for the next command
            trainer.lock.close()
    val = result["val_psnr"]
    print(f"{result['status']}: {result['step']} steps in {result['elapsed_s']:.1f} s"
          + (f", validation PSNR {val:.2f} dB" if val is not None else "")
          + f"; run in {out}")
    if result["status"] == "interrupted":
        return 130 if result.get("signal") == "SIGINT" else 143
    return 0


def _changed_settings(args, out, flags: set) -> set:
    """Of the setting ``flags`` given with --resume (``_FIELDS`` names, and ``box``), those
    whose value differs from the run's saved one: the original command with --resume added
    is accepted, a changed setting is not."""
    from drnerf.checkpoint import read_record

    flags = set(flags) | ({"box"} if args.box is not None else set())
    if not flags:
        return set()
    from drnerf.train import TrainConfig

    saved = read_record(out).train
    saved = TrainConfig.from_dict(saved if isinstance(saved, dict) else {})
    given = config_from_args(args)

    def value(cfg, name):            # as the run uses it: --lr left out is the config's
        return cfg.learning_rate if name == "lr" else getattr(cfg, name)

    same = lambda a, b: json.dumps(a) == json.dumps(b)          # noqa: E731 (tuples as lists)
    return {k for k in flags
            if not same(value(given, _FIELDS.get(k, k)), value(saved, _FIELDS.get(k, k)))}


def _start_viewer(trainer, host: str, port: int):
    """A TrainingViewer on the trainer's dataset, hooked into the trainer."""
    from drnerf.viewer.training import TrainingViewer

    viewer = TrainingViewer.start(host, port, trainer.data.path, trainer.run_dir,
                                  downscale=trainer.config.downscale)
    trainer.viewer = viewer
    trainer.log(f"viewer: open {viewer.url} in a browser")
    return viewer
