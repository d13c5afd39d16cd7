"""Benchmark: render and training-step speed of a trained run, old path against new, A/B in
one process (arms alternate, so machine load hits both alike).

    python scripts/bench_speed.py RUN [--size 200] [--repeats 7] [--steps 8]

- render: ``Model.render_camera`` of test view 0 at size x size (the segment-marching
  renderer, :meth:`drnerf.occupancy.OccupancySampler.render`) against the same rays through
  :meth:`drnerf.model.Model.render_rays` in chunks of ``render_chunk_samples`` candidates
  (the sampler's own marching pass + the one integral, as ``render_camera`` did before),
  the marched renderer with its field traced on every call and frozen
  (``drnerf.hashgrid.FREEZE_INFERENCE``), frozen with the hash encoding in one kernel for
  all levels instead of one per level (``drnerf.hashgrid.BY_LEVEL``), and frozen with rays
  ending at transmittance 1e-4 instead of the run's 1e-3 (or 1e-3 for a run at 1e-4); also
  the largest pixel difference to the first, and that of the other cut-off to the run's;
- encoding: the run's hash encoding alone at ``--points`` random points, Dr.Jit's one
  kernel for all levels against one kernel per level (``encode_by_level``);
- train: ms per training step of the run's field on its dataset (fresh Adam, the field and
  occupancy grid of the run) with the early-termination march in 1 and in 4 segments
  (``--segments``), which keep the same samples (tests/test_occupancy.py), and with the
  first of those and the gradient-free field traced on every call instead of frozen, with
  the encoding (and its gradient) in one kernel, or with the MLPs in Dr.Jit's tensor mode
  (three GEMMs per layer) instead of :func:`drnerf.fused_mlp.mlp_rows`
  (``drnerf.hashgrid.FUSED_MLP``).

Reports medians of wall and process CPU seconds per arm and their ratios.
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import tempfile
import time

import numpy as np


def timed(fn):
    """(wall s, process CPU s, result) of fn(), Dr.Jit's queue drained before and after."""
    import drjit as dr

    dr.sync_thread()
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    dr.sync_thread()
    return time.perf_counter() - t0, time.process_time() - c0, out


@contextlib.contextmanager
def hashgrid_setting(name: str, value: bool):
    """Run the block with the hash-grid field's switch ``drnerf.hashgrid.<name>`` set to
    ``value``, restoring it afterwards: ``BY_LEVEL`` (the encoding one level per kernel, or
    all levels in one), ``FREEZE_INFERENCE`` (the gradient-free passes frozen, or traced),
    ``FUSED_MLP`` (the training MLPs per point, or in Dr.Jit's tensor mode)."""
    import drnerf.hashgrid as hg

    saved = getattr(hg, name)
    setattr(hg, name, value)
    try:
        yield
    finally:
        setattr(hg, name, saved)


def render_via_render_rays(model, c2w, K, segments: int = 4) -> np.ndarray:
    """rgb [H, W, 3] of one camera through Model.render_rays, chunked as render_camera was
    before the segment-marching renderer (chunks of ``render_chunk_samples`` candidates, the
    sampler's marching pass in ``segments`` segments, 4 then)."""
    import drjit as dr
    import mitsuba as mi

    from drnerf.camera import image_rays

    o, d = image_rays(np.asarray(c2w, np.float64), K)
    n = dr.width(o)
    chunk = max(1, model.sampler.render_chunk_samples // model.sampler.samples_per_ray)
    rgb = np.empty((n, 3), np.float32)
    saved, model.sampler.render_segments = model.sampler.render_segments, segments
    try:
        with dr.suspend_grad():
            for s in range(0, n, chunk):
                idx = dr.arange(mi.UInt32, min(chunk, n - s)) + dr.opaque(mi.UInt32, s)
                out = model.render_rays(dr.gather(mi.Point3f, o, idx),
                                        dr.gather(mi.Vector3f, d, idx), None, (1.0, 1.0, 1.0))
                rgb[s:s + dr.width(idx)] = np.asarray(out["rgb"].numpy()).T
    finally:
        model.sampler.render_segments = saved
    return rgb.reshape(K.height, K.width, 3)


def summarise(arms: dict) -> dict:
    out = {name: {"wall_s": float(np.median([w for w, _ in v])),
                  "cpu_s": float(np.median([c for _, c in v]))} for name, v in arms.items()}
    return out


def bench_render(model, ds, size: int, repeats: int) -> dict:
    K = ds.intrinsics[0].scaled(ds.width / size)
    def marched(frozen: bool, by_level: bool = True):
        def run():
            with hashgrid_setting("FREEZE_INFERENCE", frozen), \
                    hashgrid_setting("BY_LEVEL", by_level):
                return model.render_camera(ds.c2w[0], K, bg=(1.0, 1.0, 1.0))["rgb"]
        return run

    base = model.sampler.config
    other = 1e-4 if base.min_transmittance != 1e-4 else 1e-3

    def cut_off(t_min: float):
        def run():
            model.sampler.config = dataclasses.replace(base, min_transmittance=t_min)
            try:
                return marched(True)()
            finally:
                model.sampler.config = base
        return run

    cut_name = f"frozen, rays end at {other:g}"
    arms = {"render_rays (before)": lambda: render_via_render_rays(model, ds.c2w[0], K),
            "render_camera (traced)": marched(False),
            "frozen, one encoding kernel": marched(True, by_level=False),
            "render_camera (frozen)": marched(True),
            cut_name: cut_off(other)}
    images = {name: fn() for name, fn in arms.items()}           # compile every arm
    diff = max(float(np.abs(images["render_rays (before)"] - images[k]).max())
               for k in arms if k not in ("render_rays (before)", cut_name))
    cut_diff = float(np.abs(images[cut_name] - images["render_camera (frozen)"]).max())
    times = {name: [] for name in arms}
    for _ in range(repeats):
        for name, fn in arms.items():
            w, c, _ = timed(fn)
            times[name].append((w, c))
    return {"size": size, "max_abs_diff": diff, "cut_off": base.min_transmittance,
            "other_cut_off": other, "cut_off_max_abs_diff": cut_diff, "arms": summarise(times)}


def bench_encoding(model, n_points: int, repeats: int) -> dict:
    """The run's hash encoding alone (its table) at ``n_points`` uniform random points of
    [0, 1]^3, gradient-free: Dr.Jit's one kernel for all levels against
    :func:`drnerf.hashgrid.encode_by_level` (one kernel per level); seconds per call."""
    import drjit as dr
    import mitsuba as mi

    from drnerf.hashgrid import encode_by_level

    enc = model.field.encoding
    rng = np.random.default_rng(0)
    x = [mi.Float(rng.uniform(0, 1, n_points).astype(np.float32)) for _ in range(3)]
    dr.eval(x)
    arms = {"one kernel": lambda: dr.eval(list(enc(x))),
            "one level per kernel": lambda: dr.eval(encode_by_level(enc, x))}
    with dr.suspend_grad():
        for fn in arms.values():
            fn()                                          # compile
        times = {name: [] for name in arms}
        for _ in range(repeats):
            for name, fn in arms.items():
                w, c, _ = timed(fn)
                times[name].append((w, c))
    return {"n_points": n_points, "arms": summarise(times)}


def bench_train(run, model, data, steps: int, repeats: int, segments) -> dict:
    from drnerf.train import TrainConfig, build_trainer

    cfg = TrainConfig(field=model.field.config.name, iters=10 ** 9, val_every=0, ckpt_every=0)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = build_trainer(data, tmp, cfg, progress=False, model=model)
        trainer.step = 10 ** 4           # past warm-up and termination_start: steady state
        base = model.sampler.config

        def block(n_seg, frozen, by_level, fused, n):
            model.sampler.config = dataclasses.replace(base, termination_segments=n_seg)
            with hashgrid_setting("FREEZE_INFERENCE", frozen), \
                    hashgrid_setting("BY_LEVEL", by_level), hashgrid_setting("FUSED_MLP", fused):
                w, c, _ = timed(lambda: [trainer.train_step() for _ in range(n)])
            return w / n, c / n

        arms = {f"{n_seg} segment(s)": (n_seg, True, True, True) for n_seg in segments}
        arms[f"{segments[0]} segment(s), traced"] = (segments[0], False, True, True)
        arms[f"{segments[0]} segment(s), one encoding kernel"] = (segments[0], True, False, True)
        arms[f"{segments[0]} segment(s), tensor-mode MLPs"] = (segments[0], True, True, False)
        for arm in arms.values():
            block(*arm, 3)                                # compile
        times = {name: [] for name in arms}
        for _ in range(repeats):
            for name, arm in arms.items():
                times[name].append(block(*arm, steps))
        model.sampler.config = base
    return {"steps_per_block": steps, "arms": summarise(times)}


def print_arms(title: str, result: dict, unit: float, unit_name: str) -> None:
    arms = result["arms"]
    first = next(iter(arms.values()))
    print(title)
    for name, v in arms.items():
        print(f"  {name:26s} wall {unit * v['wall_s']:8.3f} {unit_name}  "
              f"cpu {unit * v['cpu_s']:8.3f} {unit_name}  "
              f"(first arm / this: wall {first['wall_s'] / v['wall_s']:.2f}x, "
              f"cpu {first['cpu_s'] / v['cpu_s']:.2f}x)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="trained run folder (occupancy-grid field)")
    p.add_argument("--data", default=None, help="dataset (default: the run's)")
    p.add_argument("--size", type=int, default=200, help="render width and height (200)")
    p.add_argument("--repeats", type=int, default=7, help="A/B rounds (7)")
    p.add_argument("--steps", type=int, default=8, help="training steps per timed block (8)")
    p.add_argument("--segments", default="4,1", help="march segments to compare (4,1)")
    p.add_argument("--points", type=int, default=1 << 16,
                   help="random points of the encoding part (65536)")
    p.add_argument("--skip", default="",
                   help="comma list of parts to skip: encoding, render, train")
    args = p.parse_args(argv)
    if args.points < 1:
        from drnerf.errors import UserError
        raise UserError(f"--points must be >= 1, got {args.points}")

    import drnerf  # noqa: F401
    from drnerf.backend import set_variant

    set_variant()
    from drnerf.loaders import load_dataset
    from drnerf.model import load_model

    model = load_model(args.run)
    data = args.data or model.record.data
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    if "encoding" not in skip:
        res = bench_encoding(model, args.points, args.repeats)
        print_arms(f"hash encoding of {args.points} random points:", res,
                   1e9 / args.points, "ns")
    if "render" not in skip:
        res = bench_render(model, load_dataset(data, "test"), args.size, args.repeats)
        print_arms(f"render {args.size}x{args.size} (largest pixel difference "
                   f"{res['max_abs_diff']:.2e}; rays ending at {res['other_cut_off']:g} instead "
                   f"of the run's {res['cut_off']:g}: {res['cut_off_max_abs_diff']:.2e}):",
                   res, 1.0, "s ")
    if "train" not in skip:
        segs = [int(s) for s in args.segments.split(",") if s]
        res = bench_train(args.run, model, data, args.steps, args.repeats, segs)
        print_arms(f"training step ({args.steps} steps per block):", res, 1e3, "ms")
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "bench_speed.py"))
