"""Training speed of ``drnerf fit2d`` (Dr.Jit) against the same model in PyTorch (CPU).

Both sides train the same network on the same image with the same batch: positional encoding
(L octaves, input included) -> depth x (Linear(width) + ReLU) -> Linear(3) -> sigmoid, MSE on
``batch`` random pixels per step, Adam(lr). Each timed step includes reading the loss back
(drnerf's training loop does that for its progress bar; PyTorch's ``loss.item()``).
The two are timed back to back, alternating, ``--rounds`` times, after ``--warmup`` untimed
steps each (Dr.Jit compiles its kernels in the first step), and the ratio of the medians is
printed: > 1 means drnerf is faster.

Needs PyTorch (``pip install -e .[bench]``, i.e. torch==2.13.0); drnerf itself does not.

Usage: python scripts/bench_fit2d.py [--steps 30] [--rounds 2] [--width 256] [--depth 4]
       [--batch 10000] [--frequencies 6] [--threads N]
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np


def bench_drnerf(target, cfg, warmup: int, steps: int, rounds: int):
    """Generator: yields steps/s of one round of Fit2DTrainer.step each time it is resumed."""
    from drnerf.fit2d import Fit2DTrainer

    trainer = Fit2DTrainer(target, cfg)
    it = 1
    for _ in range(warmup):
        trainer.step(it)
        it += 1
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(steps):
            trainer.step(it)
            it += 1
        yield steps / (time.perf_counter() - t0)


def bench_torch(pixels: np.ndarray, cfg, warmup: int, steps: int, rounds: int):
    """Generator: the same model and step in PyTorch; yields steps/s per round."""
    import torch

    torch.manual_seed(cfg.seed)
    h, w, c = pixels.shape
    s = 2.0 / max(h, w)
    target = torch.from_numpy(pixels.reshape(-1, c).copy())
    freqs = [(2.0 ** k) * math.pi for k in range(cfg.n_freqs)]
    layers, n_in = [], 2 * (1 + 2 * cfg.n_freqs)
    for _ in range(cfg.depth):
        layers += [torch.nn.Linear(n_in, cfg.width), torch.nn.ReLU()]
        n_in = cfg.width
    net = torch.nn.Sequential(*layers, torch.nn.Linear(n_in, c), torch.nn.Sigmoid())
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)

    def step():
        idx = torch.randint(0, h * w, (cfg.batch,))
        xy = torch.stack([(idx % w).float(), torch.div(idx, w, rounding_mode="floor").float()], 1)
        x = (xy + 0.5 - torch.tensor([w / 2, h / 2])) * s
        feats = [x] + [f(k * x) for k in freqs for f in (torch.sin, torch.cos)]
        loss = torch.mean((net(torch.cat(feats, 1)) - target[idx]) ** 2)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.item()

    for _ in range(warmup):
        step()
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(steps):
            step()
        yield steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30, help="timed steps per round (default 30)")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds (default 2)")
    ap.add_argument("--warmup", type=int, default=5, help="untimed steps first (default 5)")
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--depth", type=int, default=4)
    ap.add_argument("--batch", type=int, default=10000)
    ap.add_argument("--frequencies", type=int, default=6)
    ap.add_argument("--threads", type=int, default=0,
                    help="CPU threads for both (default: all cores)")
    ap.add_argument("--variant", default=None, help="Mitsuba variant (default llvm_ad_rgb)")
    args = ap.parse_args()

    import drnerf  # noqa: F401  (chooses libLLVM before drjit loads)
    from drnerf.backend import set_variant
    set_variant(args.variant)
    import drjit as dr
    import torch

    from drnerf.fit2d import Fit2DConfig, default_image_path, load_target

    if args.threads:
        dr.set_thread_count(args.threads)
        torch.set_num_threads(args.threads)
    target = load_target(default_image_path())
    cfg = Fit2DConfig(n_freqs=args.frequencies, width=args.width, depth=args.depth,
                      batch=args.batch, iters=10**6, lr_decay=1.0)
    print(f"model: PE L={cfg.n_freqs}, {cfg.depth}x{cfg.width} ReLU, batch {cfg.batch}, "
          f"image {target.shape[1]}x{target.shape[0]}; threads: drjit {dr.thread_count()}, "
          f"torch {torch.get_num_threads()} (torch {torch.__version__})")
    ours = bench_drnerf(target, cfg, args.warmup, args.steps, args.rounds)
    theirs = bench_torch(target.pixels, cfg, args.warmup, args.steps, args.rounds)
    a, b = [], []
    for r in range(args.rounds):
        a.append(next(ours))
        b.append(next(theirs))
        print(f"round {r + 1}: drnerf {a[-1]:.2f} it/s, torch {b[-1]:.2f} it/s")
    ma, mb = float(np.median(a)), float(np.median(b))
    print(f"median: drnerf {ma:.2f} it/s, torch {mb:.2f} it/s, ratio drnerf/torch = {ma / mb:.2f}")


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "bench_fit2d.py"))
