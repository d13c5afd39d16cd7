"""Study: levers at a fixed number of training steps, paired by seed.

    python scripts/study_steps.py DATA --iters 1200 --seeds 0,1 \\
        --arm table16:log2_table_size=16 --arm late:lr_final=0.3,late_start=0 [--jobs 2]

Every arm, and the default (the ``fast`` config as ``drnerf train`` builds it), trains from
the same seeds for exactly ``--iters`` steps, its learning rate decaying over them, with one
Dr.Jit thread per run: a run then gives the same numbers however busy the machine is, so
runs may share it (``--jobs`` at once). What a fixed step count measures is the quality
per step; the cost per step is for ``bench_speed.py`` and a lever's worth per second for
runs side by side (``bench_fast.py``).

An arm is ``NAME:KEY=VALUE[,KEY=VALUE...]`` (values read as JSON, else as text). A key that
names a ``drnerf.train.TrainConfig`` entry (``bg``, ``lr_final``, ``error_rays``,
``distortion``, ...) goes to training, any other to the field (a ``HashGridConfig`` or
``OccupancyConfig`` entry, as ``bench_fast.py --set``). Prints the test PSNR of every arm and
seed at pixel centres and under 2x2 rays per pixel (``drnerf eval``'s protocols), the means,
and each arm's paired difference to the default (mean, and the smallest and largest over the
seeds). ``--json FILE`` also writes them.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def _bench_fast():
    """scripts/bench_fast.py as a module (its trainer, overrides and test PSNR)."""
    if str(HERE) not in sys.path:
        sys.path.insert(0, str(HERE))
    import bench_fast

    return bench_fast


def parse_arm(text: str) -> tuple:
    """``'name:a=1,b=x'`` → ``('name', {'a': 1, 'b': 'x'})``; UserError if malformed."""
    from drnerf.errors import UserError

    name, sep, rest = text.partition(":")
    if not sep or not name.strip() or not rest.strip():
        raise UserError(f"--arm {text!r}: give NAME:KEY=VALUE[,KEY=VALUE...], e.g. "
                        "table16:log2_table_size=16")
    items = []
    for item in rest.split(","):
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise UserError(f"--arm {text!r}: {item!r} is not KEY=VALUE")
        items.append(f"{key.strip()}={value.strip()}")
    overrides = _bench_fast().parse_overrides(items)
    if name.strip() == "default":
        raise UserError("--arm: 'default' is the name of the unchanged config; pick another")
    return name.strip(), overrides


def split_overrides(overrides: dict) -> tuple:
    """(TrainConfig overrides, field overrides); UserError for a key neither knows."""
    from drnerf.errors import UserError
    from drnerf.hashgrid import HashGridConfig
    from drnerf.occupancy import OccupancyConfig
    from drnerf.train import TrainConfig

    train_keys = {f.name for f in dataclasses.fields(TrainConfig)}
    field_keys = ({f.name for f in dataclasses.fields(HashGridConfig)}
                  | {f.name for f in dataclasses.fields(OccupancyConfig)})
    train, field = {}, {}
    for key, value in overrides.items():
        if key in ("iters", "seed", "field", "max_time"):
            raise UserError(f"--arm: {key} is set by the study itself (--iters, --seeds)")
        if key in train_keys:
            train[key] = value
        elif key in field_keys:
            field[key] = value
        else:
            raise UserError(f"--arm: {key!r} is neither a TrainConfig nor a hash-grid field "
                            "setting (see drnerf/train.py and drnerf/hashgrid.py)")
    return train, field


def run_one(data: str, run_dir: str, iters: int, seed: int, overrides: dict) -> dict:
    """Train one arm for one seed in this process and evaluate it (the worker's job)."""
    import drnerf  # noqa: F401
    from drnerf.backend import set_variant

    set_variant()
    from drnerf.loaders import load_dataset

    bench_fast = _bench_fast()
    fast_trainer, test_psnr = bench_fast.fast_trainer, bench_fast.test_psnr
    train, field = split_overrides(overrides)
    cfg = bench_fast.fast_train_config(**{"iters": iters, "seed": seed, **train})
    trainer, _ = fast_trainer(data, run_dir, cfg, field, seed)
    status = trainer.run()
    test_ds = load_dataset(data, "test")
    gt = np.clip(test_ds.composited((1.0, 1.0, 1.0)), 0, 1)
    model = bench_fast.eval_model(trainer)      # a pose-refined run: through its frame
    return {"steps": int(status["step"]), "centre": test_psnr(model, test_ds, gt),
            "2x2": test_psnr(model, test_ds, gt, supersample=2)}


def launch(args, name: str, overrides: dict, seed: int) -> dict:
    """Run one (arm, seed) in a child process with one Dr.Jit thread; its result."""
    run_dir = Path(args.run_dir) / f"{name}-s{seed}"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(overrides),
           args.data, "--iters", str(args.iters), "--seeds", str(seed), "--run-dir",
           str(run_dir)]
    env = dict(os.environ, DRNERF_THREADS="1")
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        from drnerf.errors import UserError

        tail = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise UserError(f"arm {name}, seed {seed} stopped with status {proc.returncode}: "
                        f"{tail}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def paired_table(results: dict, seeds) -> str:
    """Rows: arm, per-seed centre / 2x2, means, paired differences to the default."""
    lines = ["| arm | " + " | ".join(f"seed {s}" for s in seeds)
             + " | mean | paired difference to the default: mean (min, max) |",
             "|---" * (len(seeds) + 3) + "|"]
    base = results["default"]
    for name, per_seed in results.items():
        cells = [f"{per_seed[s]['centre']:.2f} / {per_seed[s]['2x2']:.2f}" for s in seeds]
        mean = [np.mean([per_seed[s][k] for s in seeds]) for k in ("centre", "2x2")]
        if name == "default":
            diff = ""
        else:
            d = {k: [per_seed[s][k] - base[s][k] for s in seeds] for k in ("centre", "2x2")}
            diff = " / ".join(f"{np.mean(v):+.2f} ({min(v):+.2f}, {max(v):+.2f})"
                              for v in d.values())
        lines.append(f"| {name} | " + " | ".join(cells)
                     + f" | {mean[0]:.2f} / {mean[1]:.2f} | {diff} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from drnerf.errors import UserError

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", help="dataset folder (train and test splits)")
    p.add_argument("--iters", type=int, default=1200, help="training steps per run (1200)")
    p.add_argument("--seeds", default="0,1", help="comma list of seeds (0,1)")
    p.add_argument("--arm", action="append", default=[], metavar="NAME:KEY=VALUE,...",
                   help="a variant of the default config (repeatable)")
    p.add_argument("--jobs", type=int, default=2, help="runs at once, one thread each (2)")
    p.add_argument("--run-dir", default="runs/study_steps", help="scratch run folder")
    p.add_argument("--json", default=None, metavar="FILE", help="also write results as JSON")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError:
        raise UserError(f"--seeds {args.seeds!r}: give a comma list of integers, e.g. 0,1")
    if not seeds or args.iters < 1 or args.jobs < 1:
        raise UserError("--seeds needs at least one seed, --iters and --jobs at least 1")
    if args.worker is not None:
        print(json.dumps(run_one(args.data, args.run_dir, args.iters, seeds[0],
                                 json.loads(args.worker))))
        return 0
    if not (Path(args.data) / "transforms_train.json").is_file():
        raise UserError(f"{args.data}: not a dataset folder (no transforms_train.json)")
    arms = dict([("default", {})] + [parse_arm(a) for a in args.arm])
    if len(arms) != len(args.arm) + 1:
        raise UserError("--arm: two arms have the same name")
    for overrides in arms.values():
        split_overrides(overrides)               # every key known before anything runs
    jobs = [(name, ov, s) for name, ov in arms.items() for s in seeds]
    print(f"{len(arms)} arm(s) x {len(seeds)} seed(s), {args.iters} steps each, "
          f"{args.jobs} at once, one Dr.Jit thread per run")
    results = {name: {} for name in arms}
    with concurrent.futures.ThreadPoolExecutor(args.jobs) as pool:
        futures = {pool.submit(launch, args, name, ov, s): (name, s) for name, ov, s in jobs}
        try:
            for fut in concurrent.futures.as_completed(futures):
                name, s = futures[fut]
                results[name][s] = res = fut.result()
                print(f"  {name}, seed {s}: {res['centre']:.2f} / {res['2x2']:.2f} dB "
                      f"(centre / 2x2) after {res['steps']} steps", flush=True)
        except BaseException:
            pool.shutdown(cancel_futures=True)       # the runs not started yet
            raise
    print("test PSNR (dB), centre / 2x2:")
    print(paired_table(results, seeds))
    if args.json:
        Path(args.json).write_text(json.dumps(
            {"data": args.data, "iters": args.iters, "seeds": seeds, "arms": arms,
             "results": {n: {str(s): v for s, v in r.items()} for n, r in results.items()}},
            indent=2))
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "study_steps.py"))
