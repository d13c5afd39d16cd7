"""Benchmark: peak memory and time of training steps, per ``--chunk-rays``; of a render.

    python scripts/bench_memory.py DATA                       # classic, chunks 0 (whole), 256, 128
    python scripts/bench_memory.py DATA --config fast --chunks 0 --steps 20
    python scripts/bench_memory.py RUN --render SCENE.xml     # drnerf render RUN --scene SCENE.xml

With ``--render SCENE``, DATA is a run folder: ``drnerf render RUN --scene SCENE`` (the
``nerf`` integrator through ``mi.render``) runs in a process of its own, once with the
field's chunk cap (``drnerf.model.CHUNK_ACTIVATION_FLOATS``) and once without it (the
integrator's 2^21 samples a chunk for every field), and the peak of each is printed.

Each setting trains ``--steps`` steps of a fresh run of ``--config`` on DATA (no validation)
in a process of its own, so that each peak resident set size (``ru_maxrss``) is that
setting's alone; it prints the peak, the first step's time (compilation included) and the
median of the others. ``--chunk-rays 0`` renders the whole batch in one backward pass; N > 0
renders it N rays at a time and adds up the gradients (the same step; see ``drnerf train
--chunk-rays``).
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def one_setting(data: str, config: str, chunk: int, steps: int, rays: int | None) -> dict:
    """Run in this process: ``steps`` training steps; {peak_gb, first_s, step_s, loss}."""
    import resource
    import time

    import drnerf  # noqa: F401  (chooses libLLVM before drjit loads)
    from drnerf.backend import set_variant

    set_variant()
    from drnerf.train import TrainConfig, build_trainer

    kw = {} if rays is None else {"batch_rays": rays}
    cfg = TrainConfig(field=config, iters=steps, val_every=0, ckpt_every=0,
                      chunk_rays=chunk, **kw)
    with tempfile.TemporaryDirectory() as run:
        tr = build_trainer(data, Path(run) / "run", cfg, progress=False)
        times, loss = [], None
        for _ in range(steps):
            t = time.perf_counter()
            loss = tr.train_step()["loss"]
            times.append(time.perf_counter() - t)
    return {"chunk_rays": chunk, "peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            / 1e6, "first_s": times[0],
            "step_s": statistics.median(times[1:]) if len(times) > 1 else times[0],
            "loss": loss}


def one_render(run: str, scene: str, capped: bool) -> dict:
    """Run in this process: ``drnerf render RUN --scene SCENE``; {peak_gb, seconds, capped}."""
    import resource
    import time

    import drnerf.model
    from drnerf.cli import main as cli

    if not capped:
        drnerf.model.CHUNK_ACTIVATION_FLOATS = 1 << 62
    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        status = cli(["render", run, "--scene", scene, "--out", str(Path(out) / "r")])
        seconds = time.perf_counter() - t
    if status != 0:
        from drnerf.errors import UserError
        raise UserError(f"drnerf render {run} --scene {scene} failed (status {status})")
    return {"capped": capped, "seconds": seconds,
            "peak_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6}


def in_own_process(args: list, what: str) -> dict:
    """This script run again with ``args`` (a ``--one`` / ``--one-render`` setting): the JSON
    line it prints; UserError naming ``what`` with its last error line if it fails."""
    from drnerf.errors import UserError

    res = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True)
    if res.returncode != 0:
        last = res.stderr.strip().splitlines()[-1] if res.stderr.strip() else "no output"
        raise UserError(f"{what} failed: {last}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("data", help="dataset folder")
    p.add_argument("--config", default="classic", help="field config (default classic)")
    p.add_argument("--chunks", default="0,256,128",
                   help="comma-separated --chunk-rays values (default 0,256,128)")
    p.add_argument("--steps", type=int, default=3, help="steps per setting (default 3)")
    p.add_argument("--rays", type=int, default=None, help="--batch-rays (default the config's)")
    p.add_argument("--json", help="also write the results here")
    p.add_argument("--render", metavar="SCENE",
                   help="measure drnerf render DATA --scene SCENE instead (DATA: a run)")
    p.add_argument("--one", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--one-render", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    from drnerf.errors import UserError

    if args.one is not None:
        print(json.dumps(one_setting(args.data, args.config, args.one, args.steps, args.rays)))
        return 0
    if args.one_render is not None:
        print(json.dumps(one_render(args.data, args.render, bool(args.one_render))))
        return 0
    if not Path(args.data).is_dir():
        raise UserError(f"{'run' if args.render else 'dataset'} '{args.data}' is not a folder")
    if args.render:
        rows = []
        for capped in (1, 0):
            r = in_own_process([args.data, "--render", args.render, "--one-render",
                                str(capped)], "the render")
            rows.append(r)
            print(f"render --scene, chunks {'capped by the field width' if capped else 'of 2^21'}"
                  f": peak RSS {r['peak_gb']:.2f} GB, {r['seconds']:.1f} s", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
        return 0
    try:
        chunks = [int(v) for v in args.chunks.split(",")]
    except ValueError:
        raise UserError(f"--chunks {args.chunks!r}: give integers, e.g. 0,256,128") from None
    rows = []
    for chunk in chunks:
        r = in_own_process([args.data, "--config", args.config, "--steps", str(args.steps),
                            "--one", str(chunk)]
                           + ([] if args.rays is None else ["--rays", str(args.rays)]),
                           f"the run with --chunk-rays {chunk}")
        rows.append(r)
        print(f"{args.config}, --chunk-rays {chunk}: peak RSS {r['peak_gb']:.2f} GB, first step "
              f"{r['first_s']:.1f} s, then {r['step_s']:.2f} s per step (loss {r['loss']:.5f})",
              flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "bench_memory.py"))
