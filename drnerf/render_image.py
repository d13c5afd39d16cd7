"""Rendering a field: ray estimators (where to sample), ray batches, and chunked full images.

This is the one place that turns rays into colours for a :class:`drnerf.field.Field`; the
trainer, ``drnerf eval``, ``drnerf render`` and the ``nerf`` plugin all go through it, and it
calls the single volume-rendering integral :func:`drnerf.render.render_rays`::

    C(r) = Σ_i T_i (1 - exp(-σ_i δ_i)) c_i + (1 - Σ_i w_i) c_bg,   T_i = exp(-Σ_{j<i} σ_j δ_j)

*Estimators* choose the samples t_i along each ray and run the integral (the name follows
nerfacc). Protocol (duck-typed; see :class:`StratifiedEstimator`)::

    est.render(field, o, d, near, far, bg, key) -> dict   # rgb, depth, opacity [, rgb_coarse]
    est.update(step, field)                               # after each optimizer step (no-op here)
    est.samples_per_ray                                   # for chunk sizes
    est.to_dict() / Estimator.from_dict(d)                # JSON, with a 'type' key
    est.state_arrays() / est.load_state(arrays)           # e.g. an occupancy grid, for checkpoints

``key`` is a Python int (a per-step random key, see :func:`step_key`) for jittered training
samples, or None for deterministic samples (bin midpoints; evaluation and rendering).
Random numbers enter kernels through ``dr.opaque``: a new key never recompiles.

- :class:`StratifiedEstimator`: S stratified samples per ray, one network.
- :class:`HierarchicalEstimator`: NeRF's coarse S + fine F samples (uses ``field.coarse``).
- :func:`make_estimator`: the estimator a field wants (``field.make_estimator(scene)`` if it
  defines one, else from its config's ``n_samples`` / ``n_importance``).
- :func:`render_rays_batch`: near/far from the scene bounds, then the estimator.
- :func:`render_image`: a whole image, in chunks (bounded memory), as numpy arrays.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass

import numpy as np

from drnerf.errors import UserError

# --------------------------------------------------------------------------------------------
# Random numbers from (key, stream) without recompiling
# --------------------------------------------------------------------------------------------

_MASK64 = (1 << 64) - 1


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


def step_key(seed: int, step: int) -> int:
    """A 32-bit random key for training step ``step`` of a run with ``seed`` (pure function:
    a resumed run draws exactly the numbers of an uninterrupted one)."""
    return _splitmix64((int(seed) << 32) ^ int(step)) & 0xFFFFFFFF


def uniform(key: int, n: int, stream: int):
    """``mi.Float[n]`` of uniform numbers in [0, 1) for ``(key, stream)``.

    Lane i draws from a PCG32 seeded by TEA(key', i) with key' = hash(key, stream) (Mitsuba's
    independent-sampler seeding). The key is an opaque kernel input: new keys reuse kernels.
    """
    return _pcg(key, n, stream).next_float32()


def uniform_index(key: int, n: int, stream: int, bound: int):
    """``mi.UInt32[n]`` uniform in {0, ..., bound - 1} for ``(key, stream)`` (exact for any
    bound < 2^32, unlike ``floor(u * bound)`` with a float32 u)."""
    return _pcg(key, n, stream).next_uint32_bounded(int(bound))


def _pcg(key: int, n: int, stream: int):
    import drjit as dr
    import mitsuba as mi

    k = _splitmix64((int(key) << 16) ^ int(stream)) & 0xFFFFFFFF
    v0, v1 = mi.sample_tea_32(dr.opaque(mi.UInt32, k), dr.arange(mi.UInt32, n))
    return mi.PCG32(n, mi.UInt64(v0), mi.UInt64(v1))


# --------------------------------------------------------------------------------------------
# Scene bounds: near/far per ray
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SceneBounds:
    """Where rays are sampled: fixed planes ``near``/``far`` (Blender: 2, 6) and/or a box.

    With both, the box-clipped segment is intersected with [near, far]. ``aabb``:
    ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` or None.
    """

    near: float | None = None
    far: float | None = None
    aabb: tuple | None = None

    def __post_init__(self):
        if self.aabb is None and (self.near is None or self.far is None):
            raise UserError("scene bounds: need near and far, or an aabb")
        if self.aabb is not None:
            box = np.asarray(self.aabb, dtype=np.float64).reshape(2, 3)
            if not np.all(np.isfinite(box)) or not np.all(box[0] < box[1]):
                raise UserError(f"scene bounds: aabb {self.aabb} needs finite min < max")
            object.__setattr__(self, "aabb", tuple(tuple(float(v) for v in r) for r in box))
        if self.near is not None and self.far is not None and not (0 <= self.near < self.far):
            raise UserError(f"scene bounds: need 0 <= near < far, got {self.near}, {self.far}")

    def to_dict(self) -> dict:
        return {"near": self.near, "far": self.far,
                "aabb": None if self.aabb is None else [list(r) for r in self.aabb]}

    @classmethod
    def from_dict(cls, d: dict) -> "SceneBounds":
        return cls(d.get("near"), d.get("far"), None if d.get("aabb") is None else d["aabb"])


def near_far(o, d, scene: SceneBounds) -> tuple:
    """Per-ray sampling interval ``(near: mi.Float[R], far: mi.Float[R])`` for rays o
    ``mi.Point3f[R]``, unit d ``mi.Vector3f[R]``. Rays missing the box get far = near
    (they render as background)."""
    import drjit as dr
    import mitsuba as mi

    n = dr.width(o)
    near = dr.full(mi.Float, scene.near if scene.near is not None else 0.0, n)
    far = dr.full(mi.Float, scene.far if scene.far is not None else 1e30, n)
    if scene.aabb is not None:
        from drnerf.sampling import near_far_from_aabb

        t0, t1, hit = near_far_from_aabb(o, d, scene.aabb[0], scene.aabb[1])
        near = dr.maximum(near, t0)
        far = dr.select(hit, dr.minimum(far, t1), near)
        far = dr.maximum(far, near)
    return near, far


# --------------------------------------------------------------------------------------------
# Estimators
# --------------------------------------------------------------------------------------------

def _stratified(near, far, n: int, key: int | None, stream: int):
    import drjit as dr

    from drnerf.sampling import stratified_samples

    u = None if key is None else uniform(key, dr.width(near) * n, stream)
    return stratified_samples(near, far, n, u, mode="mid")


class StratifiedEstimator:
    """S samples per ray, one per equal bin of [near, far], jittered in training (``key``)."""

    type = "stratified"

    def __init__(self, n_samples: int = 64):
        if int(n_samples) < 1:
            raise UserError(f"StratifiedEstimator: n_samples must be >= 1, got {n_samples}")
        self.n_samples = int(n_samples)

    @property
    def samples_per_ray(self) -> int:
        return self.n_samples

    def render(self, field, o, d, near, far, bg, key: int | None = None) -> dict:
        """rgb ``mi.Color3f[R]`` (over ``bg``: mi.Color3f or None), depth, opacity ``mi.Float[R]``."""
        from drnerf.render import render_rays

        t = _stratified(near, far, self.n_samples, key, stream=1)
        return dict(render_rays(field, o, d, t, far, self.n_samples, bg))

    def update(self, step: int, field) -> None:
        """Nothing to refresh."""

    def to_dict(self) -> dict:
        return {"type": self.type, "n_samples": self.n_samples}

    @classmethod
    def from_dict(cls, d: dict) -> "StratifiedEstimator":
        return cls(d["n_samples"])

    def state_arrays(self) -> dict:
        return {}

    def load_state(self, arrays: dict) -> None:
        """No state."""


class HierarchicalEstimator(StratifiedEstimator):
    """NeRF's hierarchical sampling: S stratified samples through ``field.coarse``, then F more
    by inverse-CDF sampling of the coarse weights (no gradient through their positions), and
    the fine network ``field(x, d)`` at all S + F merged samples.

    ``render`` returns the fine result (rgb, depth, opacity, weights) plus ``rgb_coarse`` (the
    trainer adds both losses, as in the paper).
    """

    type = "hierarchical"

    def __init__(self, n_samples: int = 64, n_importance: int = 128):
        super().__init__(n_samples)
        if int(n_importance) < 1:
            raise UserError(f"HierarchicalEstimator: n_importance must be >= 1, got {n_importance}")
        self.n_importance = int(n_importance)

    @property
    def samples_per_ray(self) -> int:
        return self.n_samples + self.n_importance

    def render(self, field, o, d, near, far, bg, key: int | None = None) -> dict:
        import drjit as dr

        from drnerf.render import render_rays
        from drnerf.sampling import merge_sorted, sample_pdf

        S, F = self.n_samples, self.n_importance
        t_c = _stratified(near, far, S, key, stream=1)
        coarse = render_rays(field.coarse, o, d, t_c, far, S, bg)
        u = None if key is None else uniform(key, dr.width(near) * F, stream=2)
        t_f = sample_pdf(t_c, dr.detach(coarse["weights"]), S, F, far, u)
        t = merge_sorted(dr.detach(t_c), t_f, S, F)
        out = dict(render_rays(field, o, d, t, far, S + F, bg))
        out["rgb_coarse"] = coarse["rgb"]
        return out

    def to_dict(self) -> dict:
        return {"type": self.type, "n_samples": self.n_samples, "n_importance": self.n_importance}

    @classmethod
    def from_dict(cls, d: dict) -> "HierarchicalEstimator":
        return cls(d["n_samples"], d["n_importance"])


#: Estimator classes by their ``type``; ``occupancy`` is imported from drnerf.occupancy on use.
ESTIMATORS: dict = {"stratified": StratifiedEstimator, "hierarchical": HierarchicalEstimator}
LAZY_ESTIMATORS: dict = {"occupancy": ("drnerf.occupancy", "OccupancyEstimator")}


def estimator_from_dict(d: dict):
    """Rebuild an estimator from its ``to_dict()`` (``type`` picks the class)."""
    kind = d.get("type") if isinstance(d, dict) else None
    if kind not in ESTIMATORS and kind in LAZY_ESTIMATORS:
        module, name = LAZY_ESTIMATORS[kind]
        ESTIMATORS[kind] = getattr(importlib.import_module(module), name)
    if kind not in ESTIMATORS:
        raise UserError(f"unknown ray estimator {kind!r}: expected one of "
                        f"{', '.join(sorted(set(ESTIMATORS) | set(LAZY_ESTIMATORS)))}")
    try:
        return ESTIMATORS[kind].from_dict(d)
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"ray estimator {kind!r}: bad settings {d}: {exc}") from None


def make_estimator(field, scene: SceneBounds | None = None):
    """The estimator for ``field``: ``field.make_estimator(scene)`` if the field class defines
    it; else hierarchical when its config has ``n_importance > 0``, else stratified with the
    config's ``n_samples`` (128 if it has none)."""
    if hasattr(field, "make_estimator"):
        return field.make_estimator(scene)
    cfg = field.config
    n = int(getattr(cfg, "n_samples", 128))
    n_fine = int(getattr(cfg, "n_importance", 0))
    if n_fine > 0 and hasattr(field, "coarse"):
        return HierarchicalEstimator(n, n_fine)
    return StratifiedEstimator(n)


# --------------------------------------------------------------------------------------------
# Rays → colours
# --------------------------------------------------------------------------------------------

def bg_color(bg):
    """``mi.Color3f`` for a background given as 3 floats, or None (no compositing)."""
    import mitsuba as mi

    return None if bg is None else mi.Color3f(*[float(v) for v in bg])


def render_rays_batch(field, estimator, scene: SceneBounds, o, d, bg, key: int | None = None):
    """Render rays o ``mi.Point3f[R]``, unit d ``mi.Vector3f[R]``: near/far from ``scene``, then
    ``estimator.render``. ``bg``: ``mi.Color3f`` (width 1 or R) or None. Differentiable.
    Returns the estimator's dict (rgb ``mi.Color3f[R]``, depth, opacity ``mi.Float[R]``, ...)."""
    near, far = near_far(o, d, scene)
    return estimator.render(field, o, d, near, far, bg, key)


def render_image(field, c2w: np.ndarray, K, scene: SceneBounds, bg=(1.0, 1.0, 1.0),
                 estimator=None, chunk_samples: int | None = None) -> dict:
    """Render one full image of ``field`` seen by camera (``c2w`` (4, 4) OpenGL, ``K``
    :class:`drnerf.camera.Intrinsics`), deterministic samples, no gradients.

    Rays go through pixel centres, index j W + i (row 0 at the top), in chunks of about
    ``chunk_samples`` samples (default: the estimator's ``render_chunk_samples`` if it has one,
    else 2^18; memory stays bounded: an 800x800 frame is fine). The chunk
    offset is an opaque kernel input, so every chunk reuses the same kernels.

    Args:
        bg: 3 floats in the dataset's colour space, or None (rgb stays premultiplied).
        estimator: default :func:`make_estimator(field, scene) <make_estimator>`.
    Returns:
        ``{'rgb': float32 [H, W, 3], 'depth': float32 [H, W] (expected distance from the camera
        centre along the unit ray), 'opacity': float32 [H, W]}`` (numpy, unclipped).
    """
    import drjit as dr
    import mitsuba as mi

    from drnerf.camera import CameraArrays, rays_for_pixels

    est = estimator if estimator is not None else make_estimator(field, scene)
    W, H = K.width, K.height
    n = W * H
    if chunk_samples is None:
        chunk_samples = getattr(est, "render_chunk_samples", 1 << 18)
    chunk = max(1, chunk_samples // max(1, est.samples_per_ray))
    cams = CameraArrays.from_numpy(np.asarray(c2w, dtype=np.float64).reshape(1, 4, 4), K)
    out = {"rgb": np.zeros((n, 3), np.float32), "depth": np.zeros(n, np.float32),
           "opacity": np.zeros(n, np.float32)}
    bg_c = bg_color(bg)
    with dr.suspend_grad():
        for start in range(0, n, chunk):
            m = min(chunk, n - start)
            idx = dr.arange(mi.UInt32, m) + dr.opaque(mi.UInt32, start)
            px = mi.Float(idx % W) + 0.5
            py = mi.Float(idx // W) + 0.5
            o, d = rays_for_pixels(cams, dr.zeros(mi.UInt32, m), px, py)
            res = render_rays_batch(field, est, scene, o, d, bg_c, None)
            dr.eval(res["rgb"], res["depth"], res["opacity"])
            out["rgb"][start:start + m] = np.asarray(res["rgb"].numpy()).reshape(3, m).T
            out["depth"][start:start + m] = res["depth"].numpy()
            out["opacity"][start:start + m] = res["opacity"].numpy()
    return {"rgb": out["rgb"].reshape(H, W, 3), "depth": out["depth"].reshape(H, W),
            "opacity": out["opacity"].reshape(H, W)}
