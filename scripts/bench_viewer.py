"""Training speed with and without `drnerf train --viewer` open in a browser.

    python scripts/bench_viewer.py DATA [--config fast] [--steps 300] [--rounds 2] [--no-browser]
                                        [--budget 0.05] [--browser-cost]

Each round trains the same run twice from scratch, back to back in one process (kernels
compiled by a warm-up run first): once without a viewer, once with a TrainingViewer and a
headless Chromium tab connected to it (software WebGL, on the same machine, so the browser's
own CPU use counts too). Reports wall milliseconds per step of ``Trainer.run`` for both, the
slowdown, the viewer's share of the training thread's time and the browser's CPU use (CPU
seconds of Chromium's processes per second of training). ``--no-browser``: the viewer
serves a browser tab simulated inside the process (its camera fixed at a training view).
"""
from __future__ import annotations

import argparse
import socket
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tree_cpu_s(root: int) -> float:
    """CPU seconds (user + system) of process ``root`` and its descendants (Linux /proc)."""
    import os

    parent, cpu = {}, {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parent[int(pid)] = int(fields[1])
        cpu[int(pid)] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    tree, grew = {root}, True
    while grew:
        more = {p for p, pp in parent.items() if pp in tree} - tree
        tree |= more
        grew = bool(more)
    return sum(cpu.get(p, 0.0) for p in tree)


def _train(data, run_dir, cfg, steps, viewer=None) -> float:
    from drnerf.train import build_trainer

    trainer = build_trainer(data, run_dir, cfg, progress=False)
    trainer.log = lambda msg: None
    trainer.viewer = viewer
    t0 = time.perf_counter()
    trainer.run(max_steps=steps)
    return (time.perf_counter() - t0) / steps * 1e3


def _with_viewer(data, run_dir, cfg, steps, browser: bool, budget: float) -> tuple:
    from drnerf.viewer.app import _ClientView
    from drnerf.viewer.geometry import browser_camera_from_pose
    from drnerf.viewer.training import TrainingViewer

    tv = TrainingViewer.start("127.0.0.1", _port(), data, run_dir, budget=budget)
    driver = None
    try:
        if browser:
            from test_viewer_browser import _browser
            driver = _browser()
            driver.get(tv.url)
            deadline = time.monotonic() + 60
            while tv.viewer.n_clients == 0 and time.monotonic() < deadline:
                time.sleep(0.2)
            time.sleep(3.0)                                  # let the page settle
        else:
            from drnerf.loaders import load_dataset
            ds = load_dataset(data, "train")
            cam = browser_camera_from_pose(ds.c2w[0], ds.intrinsics[0])
            tv.viewer._clients[1] = _ClientView(cam, ds.height, 0.0)
        cpu0 = _tree_cpu_s(driver.service.process.pid) if driver else 0.0
        t0 = time.perf_counter()
        ms = _train(data, run_dir, cfg, steps, tv)
        wall = time.perf_counter() - t0
        browser_cpu = (_tree_cpu_s(driver.service.process.pid) - cpu0) / wall if driver else 0.0
        return ms, tv.viewer_s / max(tv.train_s, 1e-9), tv.viewer.renders, browser_cpu
    finally:
        if driver is not None:
            driver.quit()
        tv.close()


def browser_cost(data, seconds: float = 15.0) -> None:
    """Chromium's CPU use with a `drnerf view`-like page of DATA's cameras and an untrained
    tiny field: idle, and with a new image every 2 s and every 1 s."""
    from test_viewer_browser import _browser

    import viewer_data
    from drnerf.model import load_model
    from drnerf.viewer.app import Viewer, load_splits

    with tempfile.TemporaryDirectory() as tmp:
        viewer_data.make_run(Path(tmp) / "run")
        model = load_model(Path(tmp) / "run")
        v = Viewer("127.0.0.1", _port())
        v.show_dataset(load_splits(data), aabb=model.aabb)
        v.attach_model(model, None, height=64)
        driver = _browser()
        try:
            driver.get(v.url)
            t_end = time.monotonic() + 20.0                  # page load and first image
            while time.monotonic() < t_end:
                v.poll()
                time.sleep(0.05)
            pid = driver.service.process.pid
            for label, every in (("idle", None), ("an image every 2 s", 2.0),
                                 ("an image every 1 s", 1.0)):
                c0, t0, last = _tree_cpu_s(pid), time.perf_counter(), 0.0
                while time.perf_counter() - t0 < seconds:
                    if every and time.perf_counter() - last > every:
                        v.set_version(v.version + 1)
                        last = time.perf_counter()
                    v.poll()
                    time.sleep(0.05)
                rate = (_tree_cpu_s(pid) - c0) / (time.perf_counter() - t0)
                print(f"browser, {label}: {rate:.2f} CPU s per s", flush=True)
        finally:
            driver.quit()
            v.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data")
    ap.add_argument("--config", default="fast")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--no-browser", action="store_true")
    ap.add_argument("--budget", type=float, default=None,
                    help="the viewer's share of the training thread (default: TrainingViewer's)")
    ap.add_argument("--browser-cost", action="store_true",
                    help="only measure the browser's CPU use, idle and per new image")
    args = ap.parse_args(argv)

    import drnerf  # noqa: F401
    from drnerf.backend import set_variant
    from drnerf.train import TrainConfig

    set_variant()
    if args.browser_cost:
        browser_cost(args.data)
        return 0
    from drnerf.viewer.training import DEFAULT_BUDGET
    if args.budget is None:
        args.budget = DEFAULT_BUDGET
    cfg = TrainConfig(field=args.config, iters=args.steps, val_every=0, ckpt_every=0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _train(args.data, tmp / "warmup", cfg, 20)
        for r in range(args.rounds):
            base = _train(args.data, tmp / f"a{r}", cfg, args.steps)
            ms, share, renders, browser_cpu = _with_viewer(args.data, tmp / f"b{r}", cfg, args.steps,
                                              not args.no_browser, args.budget)
            rows.append((base, ms, share, renders))
            cpu = f", browser {browser_cpu:.2f} CPU s per s" if not args.no_browser else ""
            print(f"round {r}: without viewer {base:.1f} ms/step, with viewer {ms:.1f} "
                  f"ms/step ({100 * (ms / base - 1):+.1f} %), viewer share of the training "
                  f"thread {100 * share:.1f} %, {renders} renders{cpu}", flush=True)
    base = sum(r[0] for r in rows) / len(rows)
    ms = sum(r[1] for r in rows) / len(rows)
    print(f"mean: without {base:.1f} ms/step, with {ms:.1f} ms/step: {100 * (ms / base - 1):+.1f} %")
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "bench_viewer.py"))
