"""Study: does the default ``fast`` training leave the early PSNR plateau? Step budgets.

Trains the ``fast`` field with the pipeline's Trainer for a fixed number of steps (the
learning-rate schedule decays over ``--iters``, so runs do not depend on the machine's
speed) and prints, at each of ``--at`` steps: test PSNR, training PSNR, rays per step, the
occupied fraction of the occupancy grid and the median density at the grid's cell centres.

    python scripts/study_stall.py DATA --iters 600 --seeds 0,1,2,3,4 [--set KEY=VALUE]
    python scripts/study_stall.py DATA --iters 2000 --stop 120 --at 60 --test-views 3

``--set`` overrides a field config entry (drnerf.hashgrid.HashGridConfig), ``--train-set`` a
TrainConfig entry (e.g. lr=0.01). ``--test-views K``: test PSNR over the first K test views.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


sys.path.insert(0, str(Path(__file__).parent))      # bench_fast, beside this script


def first_views(ds, k: int):
    """The dataset ``ds`` cut to its first ``k`` views (in place; returns it)."""
    ds.images, ds.c2w, ds.intrinsics = ds.images[:k], ds.c2w[:k], ds.intrinsics[:k]
    ds.names = ds.names[:k]
    return ds


def build(data, seed, args):
    """A Trainer of the ``fast`` config as ``drnerf train`` makes it (its field config with
    the ``--set`` overrides, the TrainConfig with ``--train-set``)."""
    from bench_fast import fast_trainer, parse_overrides

    from drnerf.train import TrainConfig

    cfg = TrainConfig(**{"field": "fast", "iters": args.iters, "val_every": 0, "ckpt_every": 0,
                         "seed": seed, **parse_overrides(args.train_set)})
    return fast_trainer(data, Path(args.run_dir) / f"s{seed}", cfg,
                        parse_overrides(args.set), seed)[0]


def median_density(trainer) -> float:
    """Median σ over one random point per occupancy-grid cell of a 32^3 subgrid."""
    import drjit as dr
    import mitsuba as mi

    lo = np.array(trainer.field.config.aabb_min)
    hi = np.array(trainer.field.config.aabb_max)
    g = (np.arange(32) + 0.5) / 32
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    p = lo + np.stack([x.ravel(), y.ravel(), z.ravel()], 1) * (hi - lo)
    with dr.suspend_grad():
        s = trainer.field.density(mi.Point3f(*[mi.Float(p[:, k].astype(np.float32))
                                               for k in range(3)]))
    return float(np.median(s.numpy()))


def run_seed(data, seed, args, test_ds, gt, log):
    from bench_fast import test_psnr

    trainer = build(data, seed, args)
    at = sorted(args.at)
    rows, t_train, last = [], 0.0, {}
    log(f"seed {seed}: init median sigma {median_density(trainer):.3g}")
    while trainer.step < (args.stop or args.iters):
        t0 = time.perf_counter()
        last = trainer.train_step()
        t_train += time.perf_counter() - t0
        if trainer.step in at:
            trainer.field.load_params(trainer.opt)
            p = test_psnr(trainer.model, test_ds, gt)
            occ = trainer.model.sampler.grid.occupied_fraction()
            row = dict(seed=seed, step=trainer.step, test=round(p, 2),
                       train=round(last["psnr"], 2), rays=last["rays"],
                       occ=round(occ, 4), med_sigma=round(median_density(trainer), 4),
                       ms_step=round(1000 * t_train / trainer.step, 1))
            rows.append(row)
            log("  " + json.dumps(row))
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data")
    p.add_argument("--iters", type=int, default=600)
    p.add_argument("--at", default="50,100,200,400,600", help="steps at which to measure")
    p.add_argument("--stop", type=int, default=None,
                   help="stop after this many steps (the lr schedule still follows --iters)")
    p.add_argument("--seeds", default="0")
    p.add_argument("--set", action="append", default=[])
    p.add_argument("--train-set", action="append", default=[])
    p.add_argument("--test-views", type=int, default=5)
    p.add_argument("--run-dir", default="runs/study_stall")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    args.at = [int(s) for s in args.at.split(",")] + [args.stop or args.iters]

    from drnerf.backend import set_variant

    set_variant()
    from drnerf.loaders import load_dataset

    test_ds = first_views(load_dataset(args.data, "test"), args.test_views)
    gt = np.clip(test_ds.composited((1.0, 1.0, 1.0)), 0, 1)
    log = lambda m: (print(m), sys.stdout.flush())
    log(f"{args.data} set={args.set} train_set={args.train_set}")
    rows = []
    for seed in [int(s) for s in args.seeds.split(",")]:
        rows += run_seed(args.data, seed, args, test_ds, gt, log)
    finals = [r["test"] for r in rows if r["step"] == (args.stop or args.iters)]
    log(f"final test PSNR over seeds: min {min(finals):.2f} median {np.median(finals):.2f} "
        f"max {max(finals):.2f}")
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "study_stall.py"))
