"""Benchmark: drnerf's fast hash-grid field vs the ReLU-Fields peer, test PSNR against time.

Both methods train from random rays of the same dataset on the CPU, for the same wall-clock
budget (compilation included); test PSNR is measured at fixed training times on the test
split (white background, pixel centres, clipped to [0, 1]), evaluation time excluded.

    python scripts/bench_fast.py DATA [--max-time 300] [--methods drnerf,peer]
    python scripts/bench_fast.py DATA --methods drnerf --ablate all --times 60,300

DATA: a drnerf/Blender dataset, e.g. ``drnerf dataset scenes/lego.xml --out data/lego100
--res 100 --train 100 --val 4 --test 10``. Prints a table (time to 25 dB, PSNR at each
time), the 200x200 render time of the trained drnerf field and the peak resident memory;
writes everything as JSON with ``--json FILE``.

``--ablate LEVER`` (repeatable, or ``all``) also trains the fast config minus one of the
levers it keeps on by default (:data:`LEVERS`: the overrides that turn it off), one drnerf
run per lever, and prints an ablation table: test PSNR of the full config and of each
"minus lever" run at 60 and 300 s.
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_TIMES = (5, 10, 15, 20, 30, 45, 60, 90, 120, 180, 240, 300)


#: Levers the default fast config keeps on, each with the overrides that turn it off:
#: {'train': TrainConfig entries, 'field': HashGridConfig or OccupancyConfig entries}.
LEVERS = {
    "random_bg": {"train": {"bg": "white"}, "field": {}},
    "late_refresh": {"train": {}, "field": {"late_start": 0}},
    # the bucketed batches this budget replaced: every kept sample of rays chosen for 2^14
    "sample_budget": {"train": {}, "field": {"fill_budget": False, "target_samples": 1 << 14}},
    # 96 candidate samples per ray instead of the occupancy default's 128
    "candidates_96": {"train": {}, "field": {"n_samples": 128}},
}


def field_config(base, overrides: dict):
    """``base`` (a HashGridConfig) with ``overrides`` applied; keys that name an
    OccupancyConfig entry (``late_start``, ``update_every``, ...) go to its occupancy
    settings, the flat ``grid_*`` names as HashGridConfig.from_dict reads them."""
    import dataclasses

    from drnerf.hashgrid import HashGridConfig
    from drnerf.occupancy import OccupancyConfig

    occ_names = {f.name for f in dataclasses.fields(OccupancyConfig)}
    d = dataclasses.asdict(base)
    for key, value in overrides.items():
        if key in occ_names:
            d["occupancy"][key] = value
        else:
            d[key] = value
    return HashGridConfig.from_dict(d)


def eval_model(trainer):
    """The trainer's model as ``drnerf eval`` renders the run: with ``--pose-refine``
    (``pose_refine=true``) through the run's frame (the similarity from the dataset's frame
    to the field's, :meth:`drnerf.train.Trainer.field_frame`), else as it is."""
    if trainer.poses is None:
        return trainer.model
    model = trainer.model.replace()
    model.frame = trainer.field_frame()
    return model


def test_psnr(model, test_ds, gt, supersample: int = 1) -> float:
    """Mean PSNR over the test views (drnerf.train's protocol: white, clipped); with
    ``supersample`` S > 1 each pixel is the mean of S x S rays (``drnerf eval --supersample``)."""
    from drnerf.metrics import psnr_clipped

    return float(np.mean([psnr_clipped(model.render_camera(
        test_ds.c2w[i], test_ds.intrinsics[i], bg=(1.0, 1.0, 1.0),
        supersample=supersample)["rgb"], gt[i]) for i in range(len(test_ds))]))


def run_timed(step_fn, eval_fn, max_time: float, times, log, stop_at: float | None = None) -> dict:
    """Call ``step_fn()`` until ``max_time`` training seconds; ``eval_fn()`` at each time in
    ``times`` (not counted); stop early once a measured PSNR reaches ``stop_at``.
    Returns {'curve': [(t, step, psnr)], 'steps', 'train_s'}."""
    times = sorted(t for t in times if t <= max_time) or [max_time]
    if times[-1] < max_time:
        times.append(max_time)
    curve, elapsed, steps = [], 0.0, 0
    while times:
        t0 = time.perf_counter()
        step_fn()
        elapsed += time.perf_counter() - t0
        steps += 1
        if elapsed >= times[0]:
            while times and elapsed >= times[0]:
                times.pop(0)
            psnr = eval_fn()
            curve.append((round(elapsed, 2), steps, round(psnr, 3)))
            log(f"  {elapsed:7.1f} s  step {steps:6d}  test PSNR {psnr:6.2f} dB")
            if stop_at is not None and psnr >= stop_at:
                break
    return {"curve": curve, "steps": steps, "train_s": elapsed}


def fast_train_config(**entries):
    """The TrainConfig the benchmarks train the ``fast`` field with: drnerf.hashgrid.ADAM's
    Adam (``lr`` None: its rate), no validation or periodic checkpoints, ``entries`` (any
    TrainConfig entries) on top."""
    from drnerf.hashgrid import ADAM
    from drnerf.train import TrainConfig

    lr, betas, eps = ADAM
    entries = {"field": "fast", "val_every": 0, "ckpt_every": 0, "betas": betas, "eps": eps,
               **entries}
    entries["lr"] = entries.get("lr") or lr
    return TrainConfig(**entries)


def fast_trainer(data, run_dir, cfg, field_overrides: dict, seed: int):
    """A Trainer of ``cfg`` (a TrainConfig) on a fresh ``fast`` field (weights seeded by
    ``seed``) over the dataset's scene box, with ``field_overrides`` (:func:`field_config`)
    applied. Returns (trainer, field config)."""
    from drnerf.config import eval_background
    from drnerf.field import make_config
    from drnerf.hashgrid import HashGridField
    from drnerf.loaders import load_dataset
    from drnerf.model import Model
    from drnerf.train import build_trainer

    bounds = load_dataset(data, "train").scene_bounds()
    base = make_config("fast", aabb=bounds.aabb, seed=seed)   # the dataset's scene box
    config = field_config(base, field_overrides)
    model = Model(HashGridField(config), None, bounds, eval_background(cfg.bg))
    return build_trainer(data, run_dir, cfg, progress=False, model=model), config


def bench_drnerf(data, args, test_ds, gt, log, ablate: str | None = None) -> dict:
    """Train drnerf's fast hash-grid field (drnerf.hashgrid.FAST + --set overrides, the
    TrainConfig defaults of ``fast`` + --train-set overrides) with the pipeline's Trainer (its
    train_step: random rays, occupancy sampler, Adam); ``ablate``: a :data:`LEVERS` name
    whose overrides turn that lever off."""
    import dataclasses

    lever = LEVERS[ablate] if ablate else {"train": {}, "field": {}}
    cfg = fast_train_config(**{"iters": 10 ** 9, "max_time": args.max_time, "lr": args.lr,
                               "seed": args.seed, **parse_overrides(args.train_set),
                               **lever["train"]})
    run_dir = Path(args.run_dir) / ("drnerf" + (f"-{ablate}" if ablate else ""))
    trainer, config = fast_trainer(data, run_dir, cfg,
                                   {**parse_overrides(args.set), **lever["field"]}, args.seed)
    log(f"  field: {config}")
    log(f"  train: {cfg}")
    supersampled = []                        # PSNR under --supersample, one per evaluation

    def evaluate():
        psnr = test_psnr(eval_model(trainer), test_ds, gt)
        if args.supersample > 1:
            supersampled.append(round(test_psnr(eval_model(trainer), test_ds, gt,
                                                args.supersample), 3))
            log(f"  step {trainer.step:6d}  {args.supersample}x{args.supersample} test PSNR "
                f"{supersampled[-1]:6.2f} dB")
        return psnr

    result = run_timed(trainer.train_step,   # it keeps the trainer's clock (lr schedule)
                       evaluate, args.max_time, args.times, log)
    if supersampled:            # the times and steps of run_timed's curve, evaluation by evaluation
        result["supersampled"] = {"supersample": args.supersample,
                                  "curve": supersampled_curve(result["curve"], supersampled)}
    trainer.field.load_params(trainer.opt)
    result["render_200"] = render_time(trainer.model, test_ds, 200)
    grid = getattr(trainer.model.sampler, "grid", None)
    if grid is not None:
        result["occupied_fraction"] = grid.occupied_fraction()
        log(f"  occupancy grid: {100 * result['occupied_fraction']:.1f} % of cells occupied")
    result["config"] = {k: v for k, v in dataclasses.asdict(config).items()
                        if k not in ("aabb_min", "aabb_max")}
    return result


def bench_peer(data, args, train_ds, test_ds, gt, log) -> dict:
    sys.path.insert(0, str(Path(__file__).parent))
    from peer_relufields import PeerTrainer

    aabb = train_ds.aabb if train_ds.aabb is not None else np.array([[-1.5] * 3, [1.5] * 3])
    peer = PeerTrainer(train_ds, aabb, batch_rays=args.peer_rays, lr=args.peer_lr, seed=args.seed)
    result = run_timed(peer.train_step,
                       lambda: test_psnr(peer.model(), test_ds, gt),
                       args.max_time, args.times, log)
    result["render_200"] = render_time(peer.model(), test_ds, 200)
    return result


def render_time(model, ds, size: int) -> dict:
    """Seconds to render test view 0 at size x size: first call (compiles) and a repeat."""
    K = ds.intrinsics[0].scaled(ds.width / size)
    out = {}
    for name in ("first_s", "warm_s"):
        t0 = time.perf_counter()
        model.render_camera(ds.c2w[0], K, bg=(1.0, 1.0, 1.0))
        out[name] = round(time.perf_counter() - t0, 3)
    return out


def parse_overrides(items) -> dict:
    """['log2_table_size=19', 'grid_decay=0.9'] → {'log2_table_size': 19, 'grid_decay': 0.9}
    (the flat ``grid_*`` names of HashGridConfig.from_dict reach its occupancy settings)."""
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def time_to(curve, psnr: float):
    """First measured training time with test PSNR >= psnr (None if never)."""
    return next((t for t, _, p in curve if p >= psnr), None)


def psnr_at(curve, t: float):
    """Test PSNR measured when training time first reached t (evaluations happen right after
    the step that crosses t); None if training stopped before t."""
    vals = [(tt, p) for tt, _, p in curve if tt >= t - 1e-6]
    if not vals or vals[0][0] > t + 2.0 + 0.02 * t:    # no evaluation was scheduled at t
        return None
    return vals[0][1]


def format_rows(rows) -> str:
    """Rows of strings as left-aligned columns two spaces apart (the first row the header)."""
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(row, widths)) for row in rows)


def table(results: dict, times=(30, 60, 120, 300)) -> str:
    head = ["method", "t(25 dB) s"] + [f"PSNR@{t}s" for t in times] + ["steps", "ms/step",
                                                                       "render 200² s"]
    rows = [head]
    for name, r in results.items():
        c = r["curve"]
        t25 = time_to(c, 25.0)
        rows.append([name, "-" if t25 is None else f"{t25:.1f}"] +
                    ["-" if psnr_at(c, t) is None else f"{psnr_at(c, t):.2f}" for t in times] +
                    [str(r["steps"]), f"{1000 * r['train_s'] / max(r['steps'], 1):.0f}",
                     f"{r['render_200']['warm_s']:.2f} ({r['render_200']['first_s']:.2f} first)"])
    return format_rows(rows)


def ablation_table(results: dict, times=(60, 300)) -> str:
    """Test PSNR at ``times`` of the full config ('drnerf') and of each 'drnerf-LEVER' run
    (the full config minus that lever): one column per run."""
    names = [n for n in results if n == "drnerf" or n.startswith("drnerf-")]
    head = ["PSNR"] + ["full" if n == "drnerf" else "- " + n[len("drnerf-"):] for n in names]
    rows = [head] + [[f"@{t:g}s"] + ["-" if psnr_at(results[n]["curve"], t) is None
                                     else f"{psnr_at(results[n]['curve'], t):.2f}"
                                     for n in names] for t in times]
    return format_rows(rows)


def supersampled_curve(curve, values) -> list:
    """``(time, step, PSNR)`` under --supersample for each evaluation of a run: the times and
    steps of its ``curve`` (run_timed's training clock, which ``psnr_at`` reads) with
    ``values``, the supersampled PSNRs in evaluation order."""
    return [(t, step, v) for (t, step, _), v in zip(curve, values)]


def supersampled_table(results: dict, times=(30, 60, 120, 300)) -> str:
    """Test PSNR at ``times`` under --supersample of every run that measured it, one row
    per run (the main table's protocol is the pixel centre)."""
    runs = {n: r["supersampled"] for n, r in results.items() if r.get("supersampled")}
    if not runs:
        return ""
    s = next(iter(runs.values()))["supersample"]
    head = [f"method ({s}x{s} rays per pixel)"] + [f"PSNR@{t:g}s" for t in times]
    rows = [head] + [[n] + ["-" if psnr_at(r["curve"], t) is None
                            else f"{psnr_at(r['curve'], t):.2f}" for t in times]
                     for n, r in runs.items()]
    return format_rows(rows)


def ablations(names) -> list:
    """--ablate values → lever names (``all``: every :data:`LEVERS` entry); an unknown name
    is a UserError naming the known ones."""
    from drnerf.errors import UserError

    out = []
    for name in names:
        picked = list(LEVERS) if name == "all" else [name]
        for lever in picked:
            if lever not in LEVERS:
                raise UserError(f"--ablate {lever!r}: choose from {', '.join(LEVERS)} or all")
            if lever not in out:
                out.append(lever)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", help="dataset folder (train and test splits)")
    p.add_argument("--max-time", type=float, default=300.0,
                   help="training seconds per method, compilation included (default 300)")
    p.add_argument("--methods", default="drnerf,peer", help="comma list: drnerf, peer")
    p.add_argument("--times", default=",".join(map(str, DEFAULT_TIMES)),
                   help="training times (s) at which test PSNR is measured")
    p.add_argument("--lr", type=float, default=None,
                   help="drnerf learning rate (default drnerf.hashgrid.ADAM's 3e-2)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a field config entry, e.g. --set log2_table_size=19 "
                        "(repeatable)")
    p.add_argument("--train-set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a drnerf TrainConfig entry, e.g. --train-set lr_final=0.3 "
                        "(repeatable)")
    p.add_argument("--ablate", action="append", default=[], metavar="LEVER",
                   help="also train the fast config minus this lever (one of "
                        f"{', '.join(LEVERS)}, or all; repeatable)")
    p.add_argument("--peer-rays", type=int, default=2048, help="peer rays per step (default 2048)")
    p.add_argument("--peer-lr", type=float, default=0.05, help="peer Adam rate (default 0.05)")
    p.add_argument("--supersample", type=int, default=1, metavar="S",
                   help="also measure drnerf's test PSNR with S x S rays per pixel, the "
                        "box-filter protocol of 'drnerf eval --supersample S' (default 1: "
                        "pixel centres only)")
    p.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    p.add_argument("--run-dir", default="runs/bench_fast", help="scratch run folder")
    p.add_argument("--json", default=None, metavar="FILE", help="also write results as JSON")
    p.add_argument("--threads", type=int, default=None,
                   help="Dr.Jit worker threads (default: all cores; 1 can be faster on a "
                        "machine that other jobs keep busy)")
    args = p.parse_args(argv)
    args.times = [float(t) for t in args.times.split(",") if t]
    args.ablate = ablations(args.ablate)
    if not 1 <= args.supersample <= 8:
        p.error(f"--supersample must be 1..8 rays per pixel side, got {args.supersample}")

    import drnerf  # noqa: F401
    from drnerf.backend import set_variant

    set_variant()
    if args.threads:
        import drjit as dr

        dr.set_thread_count(args.threads)
    from drnerf.loaders import load_dataset

    train_ds = load_dataset(args.data, "train")
    test_ds = load_dataset(args.data, "test")
    gt = np.clip(test_ds.composited((1.0, 1.0, 1.0)), 0, 1)
    print(f"data: {len(train_ds)} train / {len(test_ds)} test views, "
          f"{train_ds.width}x{train_ds.height}; budget {args.max_time:.0f} s per method")
    results = {}
    for method in [m.strip() for m in args.methods.split(",") if m.strip()]:
        print(f"{method}:")
        if method == "drnerf":
            results[method] = bench_drnerf(args.data, args, test_ds, gt, print)
            for lever in args.ablate:
                print(f"drnerf-{lever} (the fast config minus {lever}):")
                results[f"drnerf-{lever}"] = bench_drnerf(args.data, args, test_ds, gt, print,
                                                          ablate=lever)
        elif method == "peer":
            results[method] = bench_peer(args.data, args, train_ds, test_ds, gt, print)
        else:
            p.error(f"unknown method {method!r}")
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20
    print()
    print(table(results))
    if args.supersample > 1:
        print()
        print(supersampled_table(results))
    if args.ablate:
        print()
        print(ablation_table(results))
    print(f"peak resident memory of this process: {rss_gb:.2f} GB")
    if args.json:
        Path(args.json).write_text(json.dumps({"results": results, "peak_rss_gb": rss_gb,
                                               "args": vars(args)}, indent=2))
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "bench_fast.py"))
