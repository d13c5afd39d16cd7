"""Throwaway shim of the Model API over today's code (replaced by the real module at merge).

Only the names and semantics of the agreed Model API: ``load_model`` and ``Model`` with
field, sampler, bounds, aabb, bg, colorspace, record, render_rays, render_camera, density,
query, occupied_cells.
"""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

_CHUNK = 1 << 18


class Model:
    def __init__(self, field, sampler, meta: dict):
        from drnerf.checkpoint import bg_from_meta, scene_from_meta

        self.field = field
        self.sampler = sampler
        self.meta = meta
        self.bounds = scene_from_meta(meta)
        if self.bounds.aabb is not None:
            self.aabb = np.asarray(self.bounds.aabb, np.float64)
        elif getattr(field.config, "aabb_min", None) is not None:
            self.aabb = np.array([field.config.aabb_min, field.config.aabb_max], np.float64)
        else:
            self.aabb = np.array([[-1.5] * 3, [1.5] * 3])
        self.bg = bg_from_meta(meta) if meta.get("bg") is not None else None
        self.colorspace = meta.get("colorspace", "srgb")
        self.record = SimpleNamespace(data=meta.get("data"), step=meta.get("step"))

    def _setup(self, bg):
        from drnerf.integrator import setup_from_meta

        bg = self.bg if (isinstance(bg, str) and bg == "model") else bg
        return setup_from_meta(self.field, self.meta, bg=bg, estimator=self.sampler,
                               bounds=self.bounds)

    def render_rays(self, o, d, key=None, bg="model"):
        from drnerf.integrator import integrate_rays

        out = integrate_rays(self.field, o, d, self._setup(bg))
        return {k: out[k] for k in ("rgb", "opacity", "depth")}

    def render_camera(self, c2w, K, bg=None, chunk_samples=None, progress=False):
        from drnerf.render_image import render_image
        from drnerf.integrator import MIN_OPACITY

        out = render_image(self.field, c2w, K, self.bounds, bg=bg, estimator=self.sampler,
                           chunk_samples=chunk_samples)
        a = out["opacity"]
        depth = np.where(a > MIN_OPACITY, out["depth"] / np.maximum(a, MIN_OPACITY), 0.0)
        return {"rgb": out["rgb"], "opacity": a, "depth": depth.astype(np.float32)}

    def density(self, points):
        return self.query(points, None)[0]

    def query(self, points, dirs):
        import drjit as dr
        import mitsuba as mi

        points = np.asarray(points, np.float32).reshape(-1, 3)
        n = points.shape[0]
        sigma = np.zeros(n, np.float32)
        rgb = np.zeros((n, 3), np.float32)
        with dr.suspend_grad():
            for s in range(0, n, _CHUNK):
                p = points[s:s + _CHUNK]
                P = mi.Point3f(p[:, 0], p[:, 1], p[:, 2])
                if dirs is None:
                    fn = getattr(self.field, "density", None)
                    if fn is not None:
                        sg = fn(P)
                    else:
                        sg = self.field(P, dr.zeros(mi.Vector3f, len(p)) + mi.Vector3f(0, 0, 1))[0]
                    sigma[s:s + len(p)] = np.asarray(sg.numpy())
                else:
                    q = np.asarray(dirs, np.float32).reshape(-1, 3)[s:s + _CHUNK]
                    sg, c = self.field(P, mi.Vector3f(q[:, 0], q[:, 1], q[:, 2]))
                    dr.eval(sg, c)
                    sigma[s:s + len(p)] = np.asarray(sg.numpy())
                    rgb[s:s + len(p)] = np.asarray(c.numpy()).reshape(3, -1).T
        return (sigma, rgb) if dirs is not None else (sigma, None)

    def occupied_cells(self):
        grid = getattr(self.sampler, "grid", None)
        if grid is None:
            return None
        bits = np.asarray(grid.bits.numpy(), np.uint32)
        G = grid.resolution
        occ = ((bits[:, None] >> np.arange(32, dtype=np.uint32)) & 1).astype(bool).ravel()
        c = np.nonzero(occ[:G ** 3])[0]
        ijk = np.stack([c // (G * G), (c // G) % G, c % G], -1).astype(np.float64)
        lo, hi = np.asarray(grid.aabb_min), np.asarray(grid.aabb_max)
        return (lo + (ijk + 0.5) * (hi - lo) / G).astype(np.float32)


def load_model(run) -> Model:
    from drnerf.checkpoint import load_checkpoint

    ckpt = load_checkpoint(run)
    return Model(ckpt.field, ckpt.estimator, ckpt.meta)
