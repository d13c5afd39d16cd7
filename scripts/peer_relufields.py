"""ReLU-Fields peer: a dense voxel radiance field trained from random rays (Dr.Jit, CPU).

Written for drnerf's benchmarks from this description (Karnewar et al. 2022, "ReLU Fields",
and the grid radiance field of Mitsuba's radiance-field tutorial), not from their code:

    σ(x) = ReLU(trilerp(D, x))                               D: G^3 densities
    c(x, d) = ReLU(Σ_{k<9} Y_k(d) trilerp(C_k, x))            C: 9 SH coefficients x RGB per voxel
    coarse to fine: G = 16 → 32 → 64 → 128 (trilinear upsampling of D and C)
    loss: L1 between rendered and ground-truth colours; Adam, lr 0.05

Rendering uses drnerf's own integral (drnerf.render.render_rays) with S stratified samples
per ray inside the scene box, so both methods share one quadrature and evaluation protocol.

Used by scripts/bench_fast.py; run alone:

    python scripts/peer_relufields.py DATA --max-time 60
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np


class ReLUField:
    """Dense grid field over a box: ``field(points, dirs) -> (σ mi.Float, rgb mi.Color3f)``.

    ``params``: ``'density'`` TensorXf[G^3] and ``'sh'`` TensorXf[G^3 * 27] (voxel-major:
    27 = 9 SH coefficients x 3 channels per voxel, contiguous). Vertex (i, j, k) ↔ index
    (i G + j) G + k, vertices spanning the box corners.
    """

    def __init__(self, aabb_min, aabb_max, resolution: int = 16, init_density: float = 0.1):
        import mitsuba as mi

        self.aabb_min, self.aabb_max = tuple(aabb_min), tuple(aabb_max)
        self.resolution = int(resolution)
        n = self.resolution ** 3
        self.params = {"density": mi.TensorXf(np.full(n, init_density, np.float32)),
                       "sh": mi.TensorXf(np.zeros(n * 27, np.float32))}
        sh = np.asarray(self.params["sh"].numpy()).reshape(n, 9, 3)
        sh[:, 0, :] = 0.5 / 0.28209479177387814      # grey start: Y_0 c_0 = 0.5
        self.params["sh"] = mi.TensorXf(sh.reshape(-1).astype(np.float32))

    def load_params(self, params) -> None:
        for k in ("density", "sh"):
            if k in params:
                self.params[k] = params[k]

    def _corners(self, points):
        """Trilinear corners: [(index mi.UInt32, weight mi.Float)] x 8 and the inside mask."""
        import drjit as dr
        import mitsuba as mi

        G = self.resolution
        lo, hi = mi.ScalarPoint3f(self.aabb_min), mi.ScalarPoint3f(self.aabb_max)
        x = (points - lo) / (hi - lo)
        inside = dr.all((x >= 0) & (x <= 1))
        x = dr.clip(x, 0.0, 1.0) * (G - 1)
        i0 = mi.Vector3u(dr.minimum(mi.Vector3u(dr.floor(x)), G - 2))
        f = x - mi.Vector3f(i0)
        out = []
        for c in range(8):
            o = [(c >> a) & 1 for a in range(3)]
            idx = ((i0.x + o[0]) * G + (i0.y + o[1])) * G + (i0.z + o[2])
            w = 1.0
            for a in range(3):
                w = w * (f[a] if o[a] else 1.0 - f[a])
            out.append((idx, w))
        return out, inside

    def density(self, points):
        import drjit as dr
        import mitsuba as mi

        corners, inside = self._corners(points)
        s = mi.Float(0.0)
        for idx, w in corners:
            s = dr.fma(dr.gather(mi.Float, self.params["density"].array, idx), w, s)
        return dr.select(inside, dr.maximum(s, 0.0), 0.0)

    def __call__(self, points, dirs):
        import drjit as dr
        import mitsuba as mi

        corners, inside = self._corners(points)
        sigma = mi.Float(0.0)
        coeff = [mi.Float(0.0)] * 27
        for idx, w in corners:
            sigma = dr.fma(dr.gather(mi.Float, self.params["density"].array, idx), w, sigma)
            v = dr.gather(mi.ArrayXf, self.params["sh"].array, idx, shape=(27, dr.width(idx)))
            coeff = [dr.fma(v[k], w, coeff[k]) for k in range(27)]
        Y = dr.sh_eval(dirs, 2)
        rgb = [sum(Y[k] * coeff[3 * k + ch] for k in range(9)) for ch in range(3)]
        rgb = mi.Color3f(*[dr.maximum(c, 0.0) for c in rgb])
        return dr.select(inside, dr.maximum(sigma, 0.0), 0.0), rgb

    def upsampled(self, resolution: int) -> "ReLUField":
        """A new field on a finer grid, trilinearly interpolated from this one (numpy)."""
        import mitsuba as mi

        G, H = self.resolution, int(resolution)
        d = np.asarray(self.params["density"].numpy()).reshape(G, G, G, 1)
        c = np.asarray(self.params["sh"].numpy()).reshape(G, G, G, 27)
        up = [upsample_trilinear(a, H) for a in (d, c)]
        new = ReLUField(self.aabb_min, self.aabb_max, H)
        new.params = {"density": mi.TensorXf(up[0].reshape(-1).astype(np.float32)),
                      "sh": mi.TensorXf(up[1].reshape(-1).astype(np.float32))}
        return new


def upsample_trilinear(a: np.ndarray, n: int) -> np.ndarray:
    """Resample a vertex grid ``[G, G, G, C]`` spanning [0, 1]^3 to ``[n, n, n, C]``."""
    G = a.shape[0]
    x = np.linspace(0, G - 1, n)
    i0 = np.minimum(np.floor(x).astype(int), G - 2)
    f = x - i0
    for axis in range(3):
        a0 = np.take(a, i0, axis=axis)
        a1 = np.take(a, i0 + 1, axis=axis)
        shape = [1, 1, 1, 1]
        shape[axis] = n
        a = a0 * (1 - f).reshape(shape) + a1 * f.reshape(shape)
    return a


def l1_loss(pred, target):
    """mean |pred - target| over rays and channels (mi.Float[1])."""
    import drjit as dr

    return dr.mean(dr.sum(dr.abs(pred - target))) * (1.0 / 3.0)


class PeerTrainer:
    """Coarse-to-fine training of :class:`ReLUField` from random rays of a drnerf dataset.

    ``schedule``: [(step, resolution)], e.g. 16 at step 0, 32 at 60, 64 at 120, 128 at 200.
    """

    def __init__(self, train_ds, aabb, n_samples: int = 128, batch_rays: int = 4096,
                 lr: float = 0.05, schedule=((0, 16), (60, 32), (120, 64), (200, 128)),
                 seed: int = 0):
        import drjit as dr

        from drnerf.train import RayBatcher

        self.batcher = RayBatcher(train_ds)
        self.scene = train_ds.scene_bounds()
        self.aabb = aabb
        self.n_samples, self.batch_rays, self.lr, self.seed = n_samples, batch_rays, lr, seed
        self.schedule = list(schedule)
        self.field = ReLUField(aabb[0], aabb[1], self.schedule[0][1])
        self.opt = dr.opt.Adam(lr=lr, params=self.field.params)
        self.step = 0

    def model(self):
        """The current field as a :class:`drnerf.model.Model` (stratified samples, white)."""
        from drnerf.model import Model
        from drnerf.samplers import StratifiedSampler

        return Model(self.field, StratifiedSampler(self.n_samples), self.scene)

    def _maybe_upsample(self) -> None:
        import drjit as dr

        for step, res in self.schedule:
            if step == self.step and res != self.field.resolution:
                self.field.load_params(self.opt)
                self.field = self.field.upsampled(res)
                self.opt = dr.opt.Adam(lr=self.lr, params=self.field.params)

    def train_step(self) -> float:
        import drjit as dr

        from drnerf.rng import step_key

        self._maybe_upsample()
        key = step_key(self.seed, self.step)
        self.field.load_params(self.opt)
        o, d, target, b = self.batcher.sample(key, self.batch_rays, "white")
        out = self.model().render_rays(o, d, key, b)
        loss = l1_loss(out["rgb"], target)
        dr.backward(loss)
        self.opt.step()
        self.field.load_params(self.opt)
        self.step += 1
        return float(loss.numpy()[0])


def main(argv=None) -> int:
    import drnerf  # noqa: F401
    from drnerf.backend import set_variant

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", help="drnerf/Blender dataset folder")
    p.add_argument("--max-time", type=float, default=60.0, help="training seconds (default 60)")
    p.add_argument("--batch-rays", type=int, default=4096, help="rays per step (default 4096)")
    args = p.parse_args(argv)
    set_variant()
    from drnerf.loaders import load_dataset

    ds = load_dataset(args.data, "train")
    aabb = ds.aabb if ds.aabb is not None else np.array([[-1.5] * 3, [1.5] * 3])
    trainer = PeerTrainer(ds, aabb, batch_rays=args.batch_rays)
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < args.max_time:
        loss = trainer.train_step()
        if trainer.step % 20 == 0:
            print(f"step {trainer.step} res {trainer.field.resolution} L1 {loss:.4f} "
                  f"{time.perf_counter() - t0:.1f} s")
    return 0 if math.isfinite(loss) else 1


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "peer_relufields.py"))
