"""Benchmark: one training step of drnerf's hash-grid field, Dr.Jit vs PyTorch (CPU).

Both sides run the same model on the same number of samples: a 16-level x 2-feature
multiresolution hash encoding (table 2^T entries per level, dense levels where they fit,
XOR-prime hashing elsewhere: the layout of drjit.nn.HashGridEncoding), a density MLP
32 → 64 → 16 (trunc-exp density), a colour MLP (16 + SH_4) → 64 → 64 → 3 (sigmoid), a mean
squared colour loss plus a small density term, backward, and an Adam step over every
parameter. The PyTorch hash grid is written here (gather + trilinear weights, autograd).

    python scripts/bench_hashgrid.py [--samples 65536] [--log2-table 17] [--steps 10]

Prints ms/step for each (median of --steps steps after 3 warm-up steps, run back to back),
the ratio, and the Dr.Jit step with the default expand threshold (gradient scatter with
atomics) for comparison.
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np


# ----------------------------------------------------------------------------------------------
# PyTorch model
# ----------------------------------------------------------------------------------------------

def torch_model(cfg, seed: int = 0):
    import torch

    class TorchHashGrid(torch.nn.Module):
        def __init__(self):
            super().__init__()
            T = 2 ** cfg.log2_table_size
            self.levels = []
            offset = 0
            for lvl in range(cfg.n_levels):
                s = 2.0 ** (lvl * math.log2(cfg.per_level_scale)) * cfg.base_resolution - 1.0
                res = int(math.ceil(s)) + 1
                size = min(-(-res ** 3 // 2) * 2, T)
                self.levels.append((s, res, size, offset, res ** 3 <= size))
                offset += size
            g = torch.Generator().manual_seed(seed)
            self.table = torch.nn.Parameter((torch.rand(offset, 2, generator=g) * 2 - 1) * 1e-4)
            corners = [[(c >> k) & 1 for k in range(3)] for c in range(8)]
            self.register_buffer("corners", torch.tensor(corners, dtype=torch.int64))
            self.primes = torch.tensor([1, 2654435761, 805459861], dtype=torch.int64)

        def forward(self, x01):                          # [N, 3] in [0, 1]
            feats = []
            for s, res, size, offset, dense in self.levels:
                pos = x01 * s + 0.5
                p0 = torch.floor(pos)
                w1 = pos - p0
                p0 = p0.to(torch.int64)
                acc = 0
                for c in range(8):
                    off = self.corners[c]
                    v = p0 + off
                    w = torch.prod(torch.where(off.bool(), w1, 1 - w1), dim=1)
                    if dense:
                        idx = v[:, 0] + v[:, 1] * res + v[:, 2] * res * res
                    else:
                        h = (v * self.primes) & 0xFFFFFFFF
                        idx = h[:, 0] ^ h[:, 1] ^ h[:, 2]
                    acc = acc + w[:, None] * self.table[offset + idx % size]
                feats.append(acc)
            return torch.cat(feats, dim=1)               # [N, 32]

    def mlp(n_in, width, n_hidden, n_out):
        layers, d = [], n_in
        for _ in range(n_hidden):
            layers += [torch.nn.Linear(d, width), torch.nn.ReLU()]
            d = width
        return torch.nn.Sequential(*layers, torch.nn.Linear(d, n_out))

    class TorchField(torch.nn.Module):
        def __init__(self):
            super().__init__()
            torch.manual_seed(seed)
            self.grid = TorchHashGrid()
            self.density = mlp(cfg.n_encoding_features, cfg.density_hidden, 1, cfg.geo_features)
            self.colour = mlp(cfg.geo_features + cfg.sh_degree ** 2, cfg.colour_hidden,
                              cfg.colour_layers, 3)

        def forward(self, x01, d):
            g = self.density(self.grid(x01))
            sigma = torch.exp(torch.clamp(g[:, 0], max=cfg.sigma_clip))
            rgb = torch.sigmoid(self.colour(torch.cat([g, sh4_torch(d)], dim=1)))
            return sigma, rgb

    return TorchField()


def sh4_torch(d):
    """Real spherical harmonics of degree 4 (16 terms, instant-NGP's constants): [N, 16]."""
    import torch

    x, y, z = d[:, 0], d[:, 1], d[:, 2]
    xx, yy, zz = x * x, y * y, z * z
    return torch.stack([
        torch.full_like(x, 0.28209479177387814), -0.48860251190291987 * y,
        0.48860251190291987 * z, -0.48860251190291987 * x, 1.0925484305920792 * x * y,
        -1.0925484305920792 * y * z, 0.94617469575755997 * zz - 0.31539156525251999,
        -1.0925484305920792 * x * z, 0.54627421529603959 * (xx - yy),
        0.59004358992664352 * y * (-3.0 * xx + yy), 2.8906114426405538 * x * y * z,
        0.45704579946446572 * y * (1.0 - 5.0 * zz), 0.3731763325901154 * z * (5.0 * zz - 3.0),
        0.45704579946446572 * x * (1.0 - 5.0 * zz), 1.4453057213202769 * z * (xx - yy),
        0.59004358992664352 * x * (-xx + 3.0 * yy)], dim=1)


def torch_step_fn(cfg, n: int):
    import torch

    model = torch_model(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2, betas=(0.9, 0.99), eps=1e-15)
    g = torch.Generator().manual_seed(1)
    target = torch.tensor([0.2, 0.5, 0.7])

    def step():
        x = torch.rand(n, 3, generator=g)
        d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=1)
        sigma, rgb = model(x, d)
        loss = ((rgb - target) ** 2).mean() + 1e-4 * sigma.mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss.item()

    return step


# ----------------------------------------------------------------------------------------------
# Dr.Jit model (drnerf.hashgrid.HashGridField)
# ----------------------------------------------------------------------------------------------

def drjit_step_fn(cfg, n: int, raise_threshold: bool = True):
    import drjit as dr
    import mitsuba as mi

    from drnerf.hashgrid import HashGridField
    from drnerf.rng import uniform

    before = dr.expand_threshold()
    field = HashGridField(cfg)
    if not raise_threshold:
        dr.set_expand_threshold(before)
    opt = dr.opt.Adam(lr=1e-2, params=field.params, beta_1=0.9, beta_2=0.99, epsilon=1e-15)
    target = mi.Color3f(0.2, 0.5, 0.7)
    inv = dr.opaque(mi.Float, 1.0 / n)
    state = {"k": 0}

    def step():
        k = state["k"] = state["k"] + 1
        field.load_params(opt)
        lo, hi = np.array(cfg.aabb_min), np.array(cfg.aabb_max)
        u = [uniform(k, n, s) for s in range(3)]
        p = mi.Point3f(*[lo[i] + (hi[i] - lo[i]) * u[i] for i in range(3)])
        d = dr.normalize(mi.Vector3f(*[uniform(k, n, 3 + s) - 0.5 for s in range(3)]))
        sigma, rgb = field(p, d)
        loss = (dr.sum(dr.sum(dr.square(rgb - target))) * (1.0 / 3.0) +
                1e-4 * dr.sum(sigma)) * inv
        dr.backward(loss)
        opt.step()
        return float(loss.numpy()[0])

    def restore():
        dr.set_expand_threshold(max(before, dr.expand_threshold()))

    return step, restore


def time_steps(step, n_steps: int, warmup: int = 3) -> float:
    """Median wall time (ms) of ``n_steps`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        step()
    times = []
    for _ in range(n_steps):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=65536, help="samples per step (default 65536)")
    p.add_argument("--log2-table", type=int, default=17,
                   help="log2 of the hash table entries per level (default 17)")
    p.add_argument("--steps", type=int, default=10, help="timed steps per side (default 10)")
    p.add_argument("--skip-atomics", action="store_true",
                   help="skip the Dr.Jit run with the default expand threshold")
    args = p.parse_args(argv)

    import drnerf  # noqa: F401
    from drnerf.backend import set_variant

    set_variant()
    import drjit as dr
    import torch

    from drnerf.hashgrid import HashGridConfig

    cfg = HashGridConfig(log2_table_size=args.log2_table, aabb_min=(0, 0, 0), aabb_max=(1, 1, 1))
    print(f"model: {cfg.n_levels} levels x {cfg.n_features_per_level} features, table 2^"
          f"{cfg.log2_table_size}, density 32-{cfg.density_hidden}-{cfg.geo_features}, colour "
          f"{cfg.geo_features + cfg.sh_degree ** 2}-{cfg.colour_hidden}x{cfg.colour_layers}-3; "
          f"{args.samples} samples/step; torch {torch.__version__} with "
          f"{torch.get_num_threads()} threads")
    rows = []
    step, restore = drjit_step_fn(cfg, args.samples, raise_threshold=True)
    rows.append((f"Dr.Jit (expand threshold {dr.expand_threshold()})",
                 time_steps(step, args.steps)))
    restore()
    rows.append(("PyTorch", time_steps(torch_step_fn(cfg, args.samples), args.steps)))
    if not args.skip_atomics:
        default = 1 << 20
        prev = dr.expand_threshold()
        dr.set_expand_threshold(default)
        step, _ = drjit_step_fn(cfg, args.samples, raise_threshold=False)
        dr.set_expand_threshold(default)
        rows.append((f"Dr.Jit (default threshold {default}: atomics)",
                     time_steps(step, args.steps)))
        dr.set_expand_threshold(prev)
    torch_ms = rows[1][1]
    width = max(len(r[0]) for r in rows)
    print(f"{'implementation':<{width}}  {'ms/step':>8}  {'PyTorch / this':>14}")
    for name, ms in rows:
        print(f"{name:<{width}}  {ms:8.1f}  {torch_ms / ms:14.2f}")
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "bench_hashgrid.py"))
