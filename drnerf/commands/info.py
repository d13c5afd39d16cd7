"""``drnerf info [RUN]``: versions, the active variant, the libLLVM in use, thread count; with a
run folder, what that run is (field, data, steps, space, background, last evaluations)."""
from __future__ import annotations

import json
import platform

HELP = ("Show versions of drnerf, Mitsuba, Dr.Jit and numpy, the variant, libLLVM and threads; "
        "or, given a run folder, what the run is")


def add_arguments(parser) -> None:
    parser.add_argument("run", nargs="?", default=None, metavar="RUN",
                        help="a run folder (checkpoint.json): describe the run instead")
    parser.add_argument("--json", action="store_true", help="print as JSON")


def describe_run(path) -> dict:
    """What a run is, from its checkpoint record and the ``eval_*.json`` beside it: field,
    data (folder, image size, downscale), steps and training seconds, the space the field
    lives in (its box or near/far; contracted about its box; NDC; a pose-refined frame; the
    data's upright frame), the
    background or environment, the depth loss's weight, and each evaluation's PSNR with its
    protocol (and its depth ratio, on a dataset with depth). UserError (one
    line) for a folder without a checkpoint."""
    from pathlib import Path

    from drnerf.checkpoint import read_record

    rec = read_record(path)
    train = rec.train if isinstance(rec.train, dict) else {}
    warp = rec.warp
    space = {"box": None if rec.bounds.aabb is None else [list(r) for r in rec.bounds.aabb],
             "near_far": None if rec.bounds.near is None else [rec.bounds.near, rec.bounds.far],
             "ndc": None if warp is None else {"near": warp["near"], "far": warp["far"]},
             "contracted": bool(rec.bounds.contract),
             "pose_refined": rec.frame is not None,
             "data_frame": rec.data_frame}
    evals = {}
    root = Path(path) if Path(path).is_dir() else Path(path).parent
    for f in sorted(root.glob("eval_*.json")):
        try:
            e = json.loads(f.read_text())
            evals[f.stem[5:]] = {"psnr": float(e["psnr"]), "step": e.get("step"),
                                 "protocol": e.get("protocol"), "views": e.get("n_views"),
                                 "data": e.get("data"),
                                 "depth_ratio": (e.get("depth") or {}).get("median_ratio")}
        except (OSError, ValueError, KeyError, TypeError):
            evals[f.stem[5:]] = None
    return {"run": str(root), "field": train.get("field", rec.field.get("name")),
            "step": rec.step, "status": run_status(rec.step, rec.train_state.elapsed_s, train),
            "training_s": round(float(rec.train_state.elapsed_s), 1),
            "data": rec.data,
            "image_size": None if rec.image_size is None else list(rec.image_size),
            "downscale": rec.downscale, "colorspace": rec.colorspace,
            "background": list(rec.bg),
            "environment": None if rec.environment is None
            else [rec.environment.get("width"), rec.environment.get("height")],
            "depth_loss": float(train.get("depth_loss", 0.0) or 0.0),
            "hdr": bool(train.get("hdr", False)),
            "space": space, "evaluations": evals}


def run_status(step: int, elapsed: float, train: dict) -> str:
    """Whether a run reached its end (``--iters`` steps, or its ``--max-time``) or stopped
    before it (interrupted, or paused), from its record. Example: step 3 of ``iters`` 10 ->
    'stopped at step 3 of 10 (--resume continues it)'."""
    from drnerf.train import TIME_ONLY_STEPS

    if not train:
        return "not a training run"
    iters, budget = train.get("iters"), train.get("max_time")
    if isinstance(iters, int) and step >= iters:
        return f"finished: all {iters} steps"
    if isinstance(budget, (int, float)) and elapsed >= budget:
        return f"finished: its {budget:g} s of training"
    of = [f"{iters}" if isinstance(iters, int) and iters < TIME_ONLY_STEPS else None,
          f"{budget:g} s" if isinstance(budget, (int, float)) else None]
    target = " or ".join(x for x in of if x)
    return (f"stopped at step {step}" + (f" of {target}" if target else "")
            + " (--resume continues it)")


def _print_run(info: dict) -> None:
    space, evals = info.pop("space"), info.pop("evaluations")
    for key, value in info.items():
        print(f"{key:>11}: {value}")
    if space["ndc"]:
        where = f"NDC of its cameras' mean pose, near plane at {space['ndc']['near']:.4g}"
    elif space["box"]:
        lo, hi = (", ".join(f"{v:.4g}" for v in c) for c in space["box"])
        where = f"box ({lo}) - ({hi})"
        if space.get("contracted"):
            where = f"all of space, contracted about the {where}"
    else:
        where = f"near/far {space['near_far']}"
    if space["pose_refined"]:
        where += "; pose-refined frame"
    if space["data_frame"]:
        where += "; the data's files moved upright (data_frame)"
    print(f"{'space':>11}: {where}")
    for split, e in evals.items():
        text = "unreadable" if e is None else (f"{e['psnr']:.2f} dB at step {e['step']} "
                                               f"({e['views']} views, {e['protocol']}"
                                               + (f", on {e['data']}" if "_data-" in split
                                                  else "")
                                               + ("" if e.get("depth_ratio") is None else
                                                  f", rendered/true depth "
                                                  f"{e['depth_ratio']:.3f} at the median")
                                               + ")")
        print(f"{'eval ' + split:>11}: {text}")


def collect() -> dict:
    """Everything ``drnerf info`` reports, as a dict."""
    import drjit as dr
    import mitsuba as mi
    import numpy as np

    from drnerf import __version__
    from drnerf.backend import llvm_info

    return {
        "drnerf": __version__,
        "mitsuba": mi.__version__,
        "drjit": dr.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
        "variant": mi.variant(),
        "libllvm": llvm_info(),
        "threads": dr.thread_count(),
    }


def run(args) -> int:
    if args.run is not None:
        info = describe_run(args.run)
        if args.json:
            print(json.dumps(info, indent=2))
        else:
            _print_run(info)
        return 0
    info = collect()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    llvm = info.pop("libllvm")
    for key, value in info.items():
        print(f"{key:>8}: {value}")
    print(f"{'libLLVM':>8}: {llvm['version']} ({llvm['path']}; from {llvm['source']})")
    return 0
