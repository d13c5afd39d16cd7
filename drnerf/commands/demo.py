"""``drnerf demo``: the whole pipeline on the bundled detailed scene, in minutes on a laptop.

1. Render the scene (``scenes/lego.xml``) with Mitsuba into a small NeRF-synthetic dataset,
   cached in ``OUT/data/<scene>_<res>px`` (re-running reuses finished views).
2. Train the fast field (``drnerf train``'s trainer) for ``--max-time`` seconds (or
   ``--iters`` steps) into ``OUT/run``.
3. Evaluate on the test views (PSNR/SSIM, ``OUT/run/eval_test.json``).
4. Render an orbit video with ``drnerf render``'s library (``OUT/orbit/``, ``OUT/orbit.mp4``).

Prints where everything is and the test PSNR; writes ``OUT/demo.json`` with the numbers.
"""
from __future__ import annotations

HELP = "Render a dataset of the bundled scene, train a fast NeRF, evaluate, make an orbit video"

#: Scene file (in the repository's scenes/ folder) and dataset size of the demo.
SCENE = "lego.xml"
N_TRAIN, N_VAL, N_TEST = 100, 4, 10
#: Field config the demo trains (the occupancy-grid hash grid, drnerf's fast one).
FIELD = "fast"


def add_arguments(parser) -> None:
    parser.add_argument("--out", default="runs/demo", metavar="DIR",
                        help="folder for the dataset cache, the run, the video (default "
                             "runs/demo)")
    parser.add_argument("--res", type=int, default=100, metavar="PX",
                        help="square image size of the dataset (default 100)")
    parser.add_argument("--max-time", type=float, default=240.0, metavar="S",
                        help="training time in seconds, compilation included (default 240)")
    parser.add_argument("--iters", type=int, default=None, metavar="N",
                        help="stop after N optimizer steps instead (or whichever comes first "
                             "with --max-time)")
    parser.add_argument("--spp", type=int, default=128,
                        help="Mitsuba samples per pixel of the dataset (default 128)")
    parser.add_argument("--field", default=FIELD,
                        help=f"field config to train (default {FIELD}; also hashgrid, classic, mlp)")
    parser.add_argument("--frames", type=int, default=36,
                        help="frames of the orbit video, played at 12 per second (default 36)")
    parser.add_argument("--scene", default=None, metavar="XML",
                        help=f"Mitsuba scene (default: the bundled scenes/{SCENE})")
    parser.add_argument("--no-progress", "--quiet", action="store_true", dest="no_progress",
                        help="no progress bars")


def run(args) -> int:
    import time
    from pathlib import Path

    from drnerf.errors import UserError
    from drnerf.views import MAX_ORBIT_FRAMES

    if args.res < 8:
        raise UserError(f"--res must be at least 8 pixels, got {args.res}")
    if args.max_time is not None and not args.max_time > 0:
        raise UserError(f"--max-time must be positive, got {args.max_time}")
    if args.iters is not None and args.iters < 1:
        raise UserError(f"--iters must be positive, got {args.iters}")
    if not 1 <= args.frames <= MAX_ORBIT_FRAMES:
        raise UserError(f"--frames must be in [1, {MAX_ORBIT_FRAMES}], got {args.frames}")
    out = Path(args.out)
    t0 = time.perf_counter()
    timings = {}
    data = _dataset(args, out, timings)
    run_dir, code = _train(args, data, out / "run", timings)
    if run_dir is None:
        return code
    result = _evaluate(run_dir, data, timings)
    video = _orbit(args, run_dir, out, timings)
    total = time.perf_counter() - t0
    _summary(out, data, run_dir, video, result, timings, total)
    return 0


def bundled_scene(name: str):
    """Path of a scene in ``scenes/``: the source checkout's, else the installed copy.

    A plain ``pip install .`` installs ``scenes/`` as the data package ``drnerf.scenes``.
    """
    from importlib import resources
    from pathlib import Path

    import drnerf

    source = Path(drnerf.__file__).resolve().parent.parent / "scenes" / name
    if source.is_file():
        return source
    try:
        return Path(str(resources.files("drnerf.scenes") / name))
    except ModuleNotFoundError:
        return source


def scene_path(args):
    """The demo's scene: ``--scene`` or the bundled ``scenes/lego.xml``."""
    from pathlib import Path

    from drnerf.errors import UserError

    path = Path(args.scene) if args.scene else bundled_scene(SCENE)
    if not path.is_file():
        raise UserError(f"scene '{path}' not found: pass --scene XML (the demo uses the "
                        f"repository's scenes/{SCENE})")
    return path


#: The NeRF-synthetic framing the bundled scenes were built for: cameras at radius 4 looking
#: at the origin, +Z up (the demo's measured numbers use it; ``drnerf dataset`` frames from
#: the scene's box unless given --radius/--center/--up).
DEMO_FRAMING = {"radius": 4.0, "center": "0,0,0", "up": "z"}


def _dataset(args, out, timings):
    import time

    from drnerf.dataset import DatasetConfig, generate_dataset

    scene = scene_path(args)
    data = out / "data" / f"{scene.stem}_{args.res}px"
    print(f"[1/4] dataset: {N_TRAIN} train / {N_VAL} val / {N_TEST} test views of "
          f"{scene.name} at {args.res}x{args.res}, {args.spp} spp -> {data}")
    t = time.perf_counter()
    cfg = DatasetConfig(scene=str(scene), out=str(data), n_train=N_TRAIN, n_val=N_VAL,
                        n_test=N_TEST, width=args.res, height=args.res, spp=args.spp,
                        **DEMO_FRAMING)
    summary = generate_dataset(cfg, progress=not args.no_progress)
    timings["dataset_s"] = time.perf_counter() - t
    print(f"      {summary['rendered']} views rendered, {summary['skipped']} reused from the "
          f"cache ({timings['dataset_s']:.1f} s)")
    return data


def _train(args, data, run_dir, timings):
    import time

    from drnerf.train import TrainConfig, build_trainer

    iters = args.iters if args.iters is not None else 1_000_000
    limit = f"{args.max_time:.0f} s" if args.max_time else f"{iters} steps"
    if args.iters is not None and args.max_time:
        limit = f"{args.iters} steps or {args.max_time:.0f} s"
    print(f"[2/4] training the {args.field!r} field for {limit} -> {run_dir}")
    config = TrainConfig(field=args.field, iters=iters, max_time=args.max_time,
                         val_every=0, ckpt_every=0)
    t = time.perf_counter()
    trainer = build_trainer(data, run_dir, config, progress=not args.no_progress, lock=True)
    try:
        status = trainer.run()
    finally:
        trainer.lock.close()                  # the run folder is free for the next command
    timings["train_s"] = time.perf_counter() - t
    timings["train_steps"] = status["step"]
    if status["status"] == "interrupted":
        print(f"demo interrupted at step {status['step']}: the run is in {run_dir} (drnerf "
              f"train {data} --out {run_dir} --resume trains on; drnerf eval {run_dir} scores "
              "it)")
        return None, 130 if status.get("signal") == "SIGINT" else 143
    val = status["val_psnr"]
    print(f"      {status['step']} steps in {status['elapsed_s']:.1f} s of training"
          + (f"; validation PSNR {val:.2f} dB" if val is not None else ""))
    return run_dir, 0


def _evaluate(run_dir, data, timings):
    import time

    from drnerf.train import evaluate_run

    print("[3/4] evaluating on the test views")
    t = time.perf_counter()
    result = evaluate_run(run_dir, data, "test")
    timings["eval_s"] = time.perf_counter() - t
    ssim = "" if result["ssim"] is None else f", SSIM {result['ssim']:.4f}"   # None below 11 px
    print(f"      test PSNR {result['psnr']:.2f} dB{ssim} over {result['n_views']} views "
          f"({timings['eval_s']:.1f} s)")
    return result


def _orbit(args, run_dir, out, timings):
    import time

    from drnerf.loaders import load_dataset
    from drnerf.model import load_model
    from drnerf.views import orbit_defaults, orbit_views, render_views

    model = load_model(run_dir)
    ds = load_dataset(model.record.data, "test")
    d = orbit_defaults(ds, model.bounds)
    views = orbit_views(args.frames, 30.0, d["radius"], d["K"], d["target"], d["up"])
    video = out / "orbit.mp4"
    print(f"[4/4] orbit: {args.frames} frames -> {out / 'orbit'}, {video}")
    t = time.perf_counter()
    res = render_views(model, views, out / "orbit", video=video, fps=12.0,
                       log=lambda msg: None)
    timings["orbit_s"] = time.perf_counter() - t
    print(f"      {res['seconds_per_view']:.2f} s per frame ({timings['orbit_s']:.1f} s)")
    return res["video"]


def _summary(out, data, run_dir, video, result, timings, total):
    from drnerf.io import write_json

    summary = {"test_psnr": result["psnr"], "test_ssim": result["ssim"], "data": str(data),
               "run": str(run_dir), "video": str(video), "orbit_frames": str(out / "orbit"),
               "timings_s": {k: round(v, 2) for k, v in timings.items()},
               "total_s": round(total, 2)}
    write_json(out / "demo.json", summary)
    print(f"\ndemo finished in {total / 60:.1f} min: test PSNR {result['psnr']:.2f} dB")
    print(f"  dataset (cached)  {data}")
    print(f"  trained run       {run_dir}   (checkpoint, metrics.jsonl, psnr.png, "
          f"eval_test.json)")
    print(f"  orbit video       {video}")
    print(f"  orbit frames      {out / 'orbit'}   (PNG, EXR with depth, depth/opacity PNGs)")
    print(f"  summary           {out / 'demo.json'}")
    print(f"next: drnerf render {run_dir} --split test --out {out / 'test_views'}")
