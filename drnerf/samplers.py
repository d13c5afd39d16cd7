"""Samplers: where to evaluate the field along each ray (the name and split follow nerfacc).

A sampler only places samples; :class:`drnerf.model.Model` evaluates the field there and
calls the one volume-rendering integral :func:`drnerf.render.render_rays`. Protocol
(duck-typed)::

    s.sample(field, o, d, near, far, key=None, step=None, bg=None) -> sampling.RaySamples
    s.update(step, field)                    # after each optimizer step (a grid refresh, ...)
    s.samples_per_ray                        # S, for chunk sizes
    s.to_dict() / Sampler.from_dict(d)       # JSON, with a 'type' key
    s.state_arrays() / s.load_state(arrays)  # e.g. an occupancy grid, for checkpoints

``key`` is a Python int (a per-step random key, :func:`drnerf.rng.step_key`) for jittered
training samples, or None for deterministic ones (bin midpoints: evaluation and rendering).

- :class:`StratifiedSampler`: S stratified samples per ray.
- :class:`HierarchicalSampler`: NeRF's coarse S + fine F samples (uses ``field.coarse``).
- :class:`drnerf.occupancy.OccupancySampler`: occupancy-grid culling and early termination.
- :func:`make_sampler`: the sampler a field wants; :func:`sampler_from_dict`: from JSON.
"""
from __future__ import annotations

from drnerf.errors import UserError
from drnerf.occupancy import OccupancySampler
from drnerf.rng import uniform
from drnerf.sampling import RaySamples  # noqa: F401  (what every sampler returns)


def _stratified(near, far, n: int, key: int | None, stream: int):
    import drjit as dr

    from drnerf.sampling import stratified_samples

    u = None if key is None else uniform(key, dr.width(near) * n, stream)
    return stratified_samples(near, far, n, u, mode="mid")


class StratifiedSampler:
    """S samples per ray, one per equal bin of [near, far], jittered in training (``key``)."""

    type = "stratified"

    def __init__(self, n_samples: int = 64):
        if int(n_samples) < 1:
            raise UserError(f"StratifiedSampler: n_samples must be >= 1, got {n_samples}")
        self.n_samples = int(n_samples)

    @property
    def samples_per_ray(self) -> int:
        return self.n_samples

    def sample(self, field, o, d, near, far, key: int | None = None, step: int | None = None,
               bg=None) -> RaySamples:
        """t_k = near + (k + u_k)(far - near) / S (u_k = 1/2 without ``key``)."""
        return RaySamples(_stratified(near, far, self.n_samples, key, stream=1), far,
                          self.n_samples)

    def update(self, step: int, field) -> bool:
        """Nothing to refresh."""
        return False

    def to_dict(self) -> dict:
        return {"type": self.type, "n_samples": self.n_samples}

    @classmethod
    def from_dict(cls, d: dict) -> "StratifiedSampler":
        return cls(d["n_samples"])

    def state_arrays(self) -> dict:
        return {}

    def load_state(self, arrays: dict) -> None:
        """No state."""


class HierarchicalSampler(StratifiedSampler):
    """NeRF's hierarchical sampling: S stratified samples through ``field.coarse`` (the
    proposal, integrated with :func:`drnerf.render.render_rays`), then F more by inverse-CDF
    sampling of its weights (no gradient through their positions), merged with the S.

    ``extra['rgb_coarse']`` is the coarse network's colour (the trainer adds both losses, as
    in the paper).
    """

    type = "hierarchical"

    def __init__(self, n_samples: int = 64, n_importance: int = 128):
        super().__init__(n_samples)
        if int(n_importance) < 1:
            raise UserError(f"HierarchicalSampler: n_importance must be >= 1, got {n_importance}")
        self.n_importance = int(n_importance)

    @property
    def samples_per_ray(self) -> int:
        return self.n_samples + self.n_importance

    def sample(self, field, o, d, near, far, key: int | None = None, step: int | None = None,
               bg=None) -> RaySamples:
        import drjit as dr

        from drnerf.render import render_rays
        from drnerf.sampling import merge_sorted, sample_pdf

        S, F = self.n_samples, self.n_importance
        t_c = _stratified(near, far, S, key, stream=1)
        coarse = render_rays(field.coarse, o, d, t_c, far, S, bg)
        u = None if key is None else uniform(key, dr.width(near) * F, stream=2)
        t_f = sample_pdf(t_c, dr.detach(coarse["weights"]), S, F, far, u)
        t = merge_sorted(dr.detach(t_c), t_f, S, F)
        return RaySamples(t, far, S + F, extra={"rgb_coarse": coarse["rgb"]})

    def to_dict(self) -> dict:
        return {"type": self.type, "n_samples": self.n_samples, "n_importance": self.n_importance}

    @classmethod
    def from_dict(cls, d: dict) -> "HierarchicalSampler":
        return cls(d["n_samples"], d["n_importance"])


#: Sampler classes by their ``type``.
SAMPLERS: dict = {"stratified": StratifiedSampler, "hierarchical": HierarchicalSampler,
                  "occupancy": OccupancySampler}


def sampler_from_dict(d: dict):
    """Rebuild a sampler from its ``to_dict()`` (``type`` picks the class)."""
    kind = d.get("type") if isinstance(d, dict) else None
    if kind not in SAMPLERS:
        raise UserError(f"unknown sampler {kind!r}: expected one of {', '.join(sorted(SAMPLERS))}")
    try:
        return SAMPLERS[kind].from_dict(d)
    except (KeyError, TypeError, ValueError) as exc:
        raise UserError(f"sampler {kind!r}: bad settings {d}: {exc}") from None


def make_sampler(field, bounds=None):
    """The sampler for ``field``: ``field.make_sampler(bounds)`` if the field class defines
    it; else hierarchical when its config has ``n_importance > 0``, else stratified with the
    config's ``n_samples`` (128 if it has none)."""
    if hasattr(field, "make_sampler"):
        return field.make_sampler(bounds)
    cfg = getattr(field, "config", None)
    n = int(getattr(cfg, "n_samples", 128))
    n_fine = int(getattr(cfg, "n_importance", 0))
    if n_fine > 0 and hasattr(field, "coarse"):
        return HierarchicalSampler(n, n_fine)
    return StratifiedSampler(n)


def with_n_samples(sampler, n_samples: int):
    """A copy of ``sampler`` with ``n_samples`` samples per ray (its state, e.g. an occupancy
    grid, carried over)."""
    d = sampler.to_dict()
    if "n_samples" not in d:
        raise UserError(f"n_samples cannot be set for the {d.get('type')!r} sampler")
    new = sampler_from_dict({**d, "n_samples": int(n_samples)})
    new.load_state(sampler.state_arrays())
    return new
