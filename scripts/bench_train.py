"""Benchmark: one training step of the classic NeRF in drnerf (Dr.Jit) vs PyTorch, and render time.

Both implementations run the same model (the paper's 8x256 MLP with the skip into layer 5 and
the 128-wide view branch, coarse 64 + fine 128 hierarchical samples, summed loss, Adam) with the
same weights on the same batch of rays, with deterministic samples (bin midpoints, u = (j+0.5)/F
for the fine samples) so that the two compute the same numbers: the first-step losses are
printed side by side as a check. Steps alternate (Dr.Jit, PyTorch, Dr.Jit, ...) so that both
see the same machine load; the ratio of the medians is the result.

Then the time to render a full 200x200 frame (chunked, deterministic) of a classic and a fast
field (untrained weights: the cost does not depend on them for these fields).

    python scripts/bench_train.py                      # 1024 rays (the paper's batch), 5 steps
    python scripts/bench_train.py --rays 128 --steps 3 --render-fields fast   # short version
    python scripts/bench_train.py --skip-step --skip-render --race DATA        # time to 25 dB

With ``--race DATA``: the time to reach test PSNR 25 dB of the fast config against the classic
one, trained back to back on the same dataset (see :func:`bench_race`).

PyTorch is only needed here (pip install torch==2.13.0, CPU).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

import drnerf  # noqa: F401  (chooses libLLVM before drjit loads)
from drnerf.backend import set_variant


def make_batch(n_rays: int, seed: int = 0):
    """Rays from cameras on a sphere of radius 4 towards the origin's neighbourhood, float32."""
    rng = np.random.default_rng(seed)
    o = rng.normal(size=(n_rays, 3))
    o *= 4.0 / np.linalg.norm(o, axis=1, keepdims=True)
    target = rng.uniform(-0.5, 0.5, size=(n_rays, 3))
    d = target - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rgb = rng.uniform(0, 1, size=(n_rays, 3))
    return o.astype(np.float32), d.astype(np.float32), rgb.astype(np.float32)


# --------------------------------------------------------------------------------------------
# PyTorch implementation of the same model
# --------------------------------------------------------------------------------------------

def torch_model(arrays: dict, cfg):
    import torch

    params = {k: torch.nn.Parameter(torch.from_numpy(v.copy())) for k, v in arrays.items()}

    def gamma(x, L):
        out = [x]
        for k in range(L):
            out += [torch.sin(2.0 ** k * x), torch.cos(2.0 ** k * x)]
        return torch.cat(out, dim=-1)

    def mlp(net, x, d):
        lin = lambda name, h: h @ params[f"{net}.{name}.w"].T + params[f"{net}.{name}.b"]
        xe, de = gamma(x, cfg.pos_freqs), gamma(d, cfg.dir_freqs)
        h = xe
        for k in range(cfg.depth):
            if k in cfg.skips:
                h = torch.cat([h, xe], dim=-1)
            h = torch.relu(lin(f"trunk.{k}", h))
        raw = lin("sigma", h)[..., 0]
        sigma = torch.nn.functional.softplus(raw) if cfg.density_activation == "softplus" \
            else torch.relu(raw)
        v = torch.relu(lin("view", torch.cat([lin("feature", h), de], dim=-1)))
        return sigma, torch.sigmoid(lin("rgb", v))

    return params, mlp


def torch_render(mlp, net, o, d, t, far):
    """t [R, S] sorted → rgb [R, 3] over white, weights [R, S] (drnerf's quadrature)."""
    import torch

    pts = o[:, None, :] + t[..., None] * d[:, None, :]
    dirs = d[:, None, :].expand_as(pts)
    sigma, rgb = mlp(net, pts, dirs)
    delta = torch.cat([t[:, 1:] - t[:, :-1], far - t[:, -1:]], dim=1)
    tau = sigma * delta
    T = torch.exp(-(torch.cumsum(tau, dim=1) - tau))
    w = T * (1 - torch.exp(-tau))
    c = (w[..., None] * rgb).sum(1)
    return c + (1 - w.sum(1, keepdim=True)), w


def torch_sample_pdf(t, w, far, F, eps=1e-5):
    import torch

    w = w.detach().clamp_min(0) + eps
    cdf = torch.cumsum(w, 1) - w
    cdf = cdf / w.sum(1, keepdim=True)
    R, S = t.shape
    u = ((torch.arange(F, dtype=t.dtype) + 0.5) / F).expand(R, F).contiguous()
    k = torch.searchsorted(cdf, u, right=True) - 1
    cdf_e = torch.cat([cdf, torch.ones(R, 1)], 1)
    t_e = torch.cat([t, far.expand(R, 1)], 1)
    c0, c1 = cdf_e.gather(1, k), cdf_e.gather(1, k + 1)
    t0, t1 = t_e.gather(1, k), t_e.gather(1, k + 1)
    frac = ((u - c0) / (c1 - c0).clamp_min(1e-12)).clamp(0, 1)
    return t0 + frac * (t1 - t0)


def torch_step_fn(arrays, cfg, o, d, target, lr):
    import torch

    params, mlp = torch_model(arrays, cfg)
    opt = torch.optim.Adam(params.values(), lr=lr)
    o, d, target = map(torch.from_numpy, (o, d, target))
    R, S, F = o.shape[0], cfg.n_samples, cfg.n_importance
    near, far = 2.0, torch.tensor(6.0)
    t_c = (near + (torch.arange(S, dtype=torch.float32) + 0.5) * (4.0 / S)).expand(R, S)

    def step():
        opt.zero_grad()
        rgb_c, w_c = torch_render(mlp, "coarse", o, d, t_c, far)
        t_f = torch_sample_pdf(t_c, w_c, far, F)
        t, _ = torch.sort(torch.cat([t_c, t_f], 1), dim=1)
        rgb_f, _ = torch_render(mlp, "fine", o, d, t, far)
        loss = ((rgb_f - target) ** 2).mean() + ((rgb_c - target) ** 2).mean()
        loss.backward()
        opt.step()
        return loss.detach().item()

    return step


# --------------------------------------------------------------------------------------------
# drnerf implementation
# --------------------------------------------------------------------------------------------

def drjit_step_fn(field, o, d, target, lr):
    import drjit as dr
    import mitsuba as mi

    from drnerf.bounds import SceneBounds
    from drnerf.model import Model
    from drnerf.samplers import HierarchicalSampler
    from drnerf.train import mse_loss

    model = Model(field, HierarchicalSampler(field.config.n_samples, field.config.n_importance),
                  SceneBounds(2.0, 6.0))
    opt = dr.opt.Adam(lr=lr, params=field.params)
    to_mi = lambda a, T: T(*[mi.Float(np.ascontiguousarray(a[:, i])) for i in range(3)])
    o, d, target = to_mi(o, mi.Point3f), to_mi(d, mi.Vector3f), to_mi(target, mi.Color3f)
    white = mi.Color3f(1.0)

    def step():
        field.load_params(opt)
        out = model.render_rays(o, d, None, white)
        loss = mse_loss(out["rgb"], target) + mse_loss(out["rgb_coarse"], target)
        dr.backward(loss)
        opt.step()
        return float(loss.numpy()[0])

    return step


def time_call(fn):
    t0 = time.perf_counter()
    value = fn()
    return time.perf_counter() - t0, value


def bench_step(args) -> dict:
    import drjit as dr
    import torch

    from drnerf.field import CLASSIC, MLPField

    torch.set_num_threads(args.threads)
    dr.set_thread_count(args.threads)
    o, d, target = make_batch(args.rays)
    field = MLPField(CLASSIC)
    arrays = field.state_arrays()
    f_dr = drjit_step_fn(field, o, d, target, 5e-4)
    f_pt = torch_step_fn(arrays, CLASSIC, o, d, target, 5e-4)
    (c_dr, l_dr), (c_pt, l_pt) = time_call(f_dr), time_call(f_pt)   # includes compilation
    print(f"first step (compile included): drjit {c_dr:.2f} s, torch {c_pt:.2f} s; "
          f"loss drjit {l_dr:.6f} vs torch {l_pt:.6f}")
    if abs(l_dr - l_pt) > 1e-4 * abs(l_pt):
        raise SystemExit(f"bench_train: the two models disagree on the first loss ({l_dr:.6f} vs "
                         f"{l_pt:.6f}): they do not compute the same thing, a ratio would mean nothing")
    t_dr, t_pt = [], []
    for _ in range(args.steps):
        t_dr.append(time_call(f_dr)[0])
        t_pt.append(time_call(f_pt)[0])
    m_dr, m_pt = statistics.median(t_dr), statistics.median(t_pt)
    print(f"classic step, {args.rays} rays x (64 + 192) samples: drjit {m_dr * 1e3:.0f} ms, "
          f"torch {m_pt * 1e3:.0f} ms (median of {args.steps}); drjit/torch = {m_dr / m_pt:.2f}")
    return {"rays": args.rays, "steps": args.steps, "threads": args.threads,
            "drjit_ms": m_dr * 1e3, "torch_ms": m_pt * 1e3, "ratio_drjit_over_torch": m_dr / m_pt,
            "first_loss_drjit": l_dr, "first_loss_torch": l_pt,
            "first_step_s": {"drjit": c_dr, "torch": c_pt}}


def bench_render(args) -> dict:
    from drnerf.camera import Intrinsics, spherical_pose
    from drnerf.bounds import SceneBounds
    from drnerf.field import make_field
    from drnerf.model import Model

    K = Intrinsics.from_camera_angle_x(0.69, args.size, args.size)
    c2w = spherical_pose(30.0, 30.0, 4.0)
    scene = SceneBounds(2.0, 6.0)
    out = {}
    for name in args.render_fields.split(","):
        model = Model(make_field(name), None, scene)
        first, _ = time_call(lambda: model.render_camera(c2w, K, bg="model"))
        again, img = time_call(lambda: model.render_camera(c2w, K, bg="model"))
        print(f"render {args.size}x{args.size} {name}: {again:.2f} s "
              f"(first call, compile included: {first:.2f} s)")
        out[name] = {"s": again, "first_s": first}
    return out


def bench_race(args) -> dict:
    """Time to test PSNR ``--race-psnr`` (25 dB) of the fast config and of the classic one,
    trained one after the other on the same data with ``drnerf train``'s Trainer
    (``--max-time`` schedules), test PSNR measured at fixed training times on the same test
    views (evaluation time excluded, as scripts/bench_fast.py). A config that never reaches the
    target within its budget gives a lower bound on the ratio: budget / fast time."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from bench_fast import run_timed, test_psnr, time_to

    from drnerf.loaders import load_dataset
    from drnerf.train import TrainConfig, build_trainer

    test_ds = load_dataset(args.race, "test")
    if args.race_views:
        test_ds.subset(args.race_views)
    gt = np.clip(test_ds.composited((1.0, 1.0, 1.0)), 0, 1)
    target = args.race_psnr
    runs = {"fast": (args.race_fast_time, None, (5, 10, 15, 20, 25, 30, 40, 50, 60, 90, 120)),
            "classic": (args.race_classic_time, args.race_classic_rays,
                        tuple(t * args.race_classic_time for t in (0.25, 0.5, 1.0)))}
    print(f"race to {target:g} dB: {len(test_ds)} test views of {args.race}, "
          f"{test_ds.width}x{test_ds.height}")
    out = {"target_psnr": target, "test_views": len(test_ds)}
    for name, (budget, rays, times) in runs.items():
        kw = {"batch_rays": rays} if rays else {}
        cfg = TrainConfig(field=name, iters=10 ** 9, max_time=budget, val_every=0,
                          ckpt_every=0, **kw)
        trainer = build_trainer(args.race, Path(args.race_dir) / name, cfg, progress=False)
        print(f"{name}: budget {budget:.0f} s, {trainer.n_rays} rays/step (first step)")
        r = run_timed(trainer.train_step,
                      lambda: test_psnr(trainer.model, test_ds, gt),
                      budget, times, print, stop_at=target)
        r["t_target"] = time_to(r["curve"], target)
        r["budget_s"] = budget
        out[name] = r
    t_fast, t_classic = out["fast"]["t_target"], out["classic"]["t_target"]
    if t_fast is None:
        print(f"fast did not reach {target:g} dB within {args.race_fast_time:.0f} s")
    elif t_classic is None:
        bound = args.race_classic_time / t_fast
        print(f"time to {target:g} dB: fast {t_fast:.1f} s; classic not reached within "
              f"{args.race_classic_time:.0f} s (best {max(p for _, _, p in out['classic']['curve']):.2f}"
              f" dB): ratio > {bound:.1f}x")
        out["ratio_lower_bound"] = bound
    else:
        print(f"time to {target:g} dB: fast {t_fast:.1f} s, classic {t_classic:.1f} s: "
              f"ratio {t_classic / t_fast:.1f}x")
        out["ratio"] = t_classic / t_fast
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rays", type=int, default=1024, help="rays per training step (default 1024)")
    p.add_argument("--steps", type=int, default=5, help="timed steps per framework")
    p.add_argument("--size", type=int, default=200, help="render size (default 200)")
    p.add_argument("--threads", type=int, default=2, help="threads for both frameworks")
    p.add_argument("--render-fields", default="fast,classic",
                   help="field configs to time a full-frame render of (comma separated)")
    p.add_argument("--skip-render", action="store_true")
    p.add_argument("--skip-step", action="store_true", help="no step-time comparison")
    p.add_argument("--race", metavar="DATA",
                   help="also race fast vs classic to --race-psnr test PSNR on this dataset")
    p.add_argument("--race-psnr", type=float, default=25.0, help="race target (default 25 dB)")
    p.add_argument("--race-fast-time", type=float, default=120.0,
                   help="fast config's budget, seconds (default 120)")
    p.add_argument("--race-classic-time", type=float, default=600.0,
                   help="classic config's budget, seconds (default 600)")
    p.add_argument("--race-classic-rays", type=int, default=128,
                   help="classic rays per step (default 128, as the 1000-iteration target)")
    p.add_argument("--race-views", type=int, default=0,
                   help="test views to evaluate (default 0: all)")
    p.add_argument("--race-dir", default="runs/bench_race", help="scratch run folder")
    p.add_argument("--json", help="also write the results here")
    args = p.parse_args()
    set_variant()
    import drjit as dr

    dr.set_thread_count(args.threads)
    result = {}
    if not args.skip_step:
        result["step"] = bench_step(args)
    if not args.skip_render:
        result["render"] = bench_render(args)
    if args.race:
        result["race"] = bench_race(args)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "bench_train.py"))
