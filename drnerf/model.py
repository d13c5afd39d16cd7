"""A Model: a trained field with its sampler, scene bounds and background (interim version).

``load_model(run)`` reads a checkpoint; ``Model(field, sampler, bounds, bg, colorspace,
record)`` wraps a field in memory (the trainer's). The render methods all go through
:mod:`drnerf.render_image` (the same code as ``drnerf render`` and ``drnerf eval``).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from drnerf.errors import UserError

_CHUNK_POINTS = 1 << 18


@dataclasses.dataclass(frozen=True)
class RunRecord:
    """What a run records about itself: its folder, dataset path, step and the raw meta."""

    path: Path | None
    data: str | None
    step: int
    meta: dict


class Model:
    """field + sampler (ray estimator) + scene bounds + background + colour space."""

    def __init__(self, field, sampler, bounds, bg=None, colorspace: str = "srgb", record=None):
        self.field, self.sampler, self.bounds = field, sampler, bounds
        self.bg = None if bg is None else tuple(float(v) for v in bg)
        self.colorspace = colorspace
        self.record = record or RunRecord(None, None, 0, {})

    @property
    def aabb(self) -> np.ndarray:
        if self.bounds.aabb is not None:
            return np.asarray(self.bounds.aabb, np.float64).reshape(2, 3)
        cfg = getattr(self.field, "config", None)
        if getattr(cfg, "aabb_min", None) is not None:
            return np.array([cfg.aabb_min, cfg.aabb_max], np.float64)
        return np.array([[-1.5] * 3, [1.5] * 3])

    def render_rays(self, o, d, key=None, bg="model") -> dict:
        from drnerf.integrator import MIN_OPACITY
        from drnerf.render_image import bg_color, render_rays_batch
        import drjit as dr

        bg = self.bg if isinstance(bg, str) and bg == "model" else bg
        out = render_rays_batch(self.field, self.sampler, self.bounds, o, d, bg_color(bg), key)
        a = out["opacity"]
        depth = dr.select(a > MIN_OPACITY, out["depth"] / dr.maximum(a, MIN_OPACITY), 0.0)
        return {"rgb": out["rgb"], "opacity": a, "depth": depth}

    def render_camera(self, c2w, K, bg=None, chunk_samples=None, progress=False) -> dict:
        from drnerf.integrator import RenderSetup
        from drnerf.views import View, composite, render_view

        setup = RenderSetup(self.bounds, self.sampler, None,
                            chunk_samples or getattr(self.sampler, "render_chunk_samples",
                                                     1 << 21))
        out = render_view(self.field, View("view", np.asarray(c2w, np.float64), K), setup)
        out["rgb"] = composite(out["rgb"], out["opacity"], bg).astype(np.float32)
        return out

    def _chunks(self, fn, n: int):
        return [fn(s, min(n, s + _CHUNK_POINTS)) for s in range(0, n, _CHUNK_POINTS)]

    def density(self, points) -> np.ndarray:
        import drjit as dr
        import mitsuba as mi

        p = np.asarray(points, np.float32).reshape(-1, 3)

        def part(a, b):
            with dr.suspend_grad():
                s = self.field.density(mi.Point3f(*[mi.Float(np.ascontiguousarray(p[a:b, k]))
                                                    for k in range(3)]))
                return np.asarray(s.numpy(), np.float32)
        parts = self._chunks(part, len(p))
        return np.concatenate(parts) if parts else np.zeros(0, np.float32)

    def query(self, points, dirs) -> tuple:
        import drjit as dr
        import mitsuba as mi

        p = np.asarray(points, np.float32).reshape(-1, 3)
        q = np.asarray(dirs, np.float32).reshape(-1, 3)

        def part(a, b):
            def arr(x, T):
                return T(*[mi.Float(np.ascontiguousarray(x[a:b, k])) for k in range(3)])
            with dr.suspend_grad():
                s, c = self.field(arr(p, mi.Point3f), arr(q, mi.Vector3f))
                return np.asarray(s.numpy(), np.float32), np.asarray(c.numpy(), np.float32).T
        parts = self._chunks(part, len(p))
        if not parts:
            return np.zeros(0, np.float32), np.zeros((0, 3), np.float32)
        return np.concatenate([s for s, _ in parts]), np.concatenate([c for _, c in parts])

    def occupied_cells(self):
        grid = getattr(self.sampler, "grid", None)
        if grid is None:
            return None
        G = grid.resolution
        bits = np.asarray(grid.bits.numpy(), np.uint32)
        occ = ((bits[:, None] >> np.arange(32, dtype=np.uint32)) & 1).astype(bool).ravel()
        c = np.nonzero(occ[:G ** 3])[0]
        ijk = np.stack([c // (G * G), (c // G) % G, c % G], axis=-1).astype(np.float64)
        lo, hi = np.asarray(grid.aabb_min), np.asarray(grid.aabb_max)
        return (lo + (ijk + 0.5) * (hi - lo) / G).astype(np.float32)


def load_model(run) -> Model:
    from drnerf.checkpoint import JSON_NAME, bg_from_meta, load_checkpoint
    from drnerf.integrator import setup_from_meta

    path = Path(run)
    if path.is_dir() and not (path / JSON_NAME).exists() and (path / "config.json").exists():
        raise UserError(f"run '{path}' is still being written (no checkpoint yet): wait for "
                        "its first checkpoint")
    ckpt = load_checkpoint(path)
    meta = ckpt.meta
    setup = setup_from_meta(ckpt.field, meta, estimator=ckpt.estimator)
    record = RunRecord(path if path.is_dir() else path.parent, meta.get("data"),
                       int(meta.get("step", 0)), meta)
    return Model(ckpt.field, ckpt.estimator, setup.bounds, bg_from_meta(meta),
                 meta.get("colorspace", "srgb"), record)
