"""Empty-space skipping: a bit-packed occupancy grid and the ray marcher that uses it.

The scene box is split into G^3 cells (G = 128). Each cell keeps an exponential moving
average of the maximum density seen in it,

    ρ_c ← max(λ ρ_c, σ(x_c))      x_c uniform in cell c, λ = decay   (instant-NGP)

and a cell is *occupied* when ρ_c > σ_min, with σ_min = α_min / δ (the density whose opacity
over one sample spacing δ is α_min). Cells start *unvisited* (ρ_c = -1, occupied: the grid
is conservative) until their first update. Occupancy bits are packed 32 per ``UInt32``.

:class:`OccupancySampler` (a sampler of :mod:`drnerf.samplers`) says where to evaluate the
field along each ray with the grid, in training and rendering:

1. S stratified candidate samples per ray inside the box;
2. cull: keep samples in occupied cells;
3. early termination: a density-only, gradient-free pass marches the kept samples in
   segments along the rays (a segment only for rays still transparent at its start) and
   gives the transmittance T_i before each sample; samples with T_i < T_min are dropped
   (the colour lost per ray is at most T_min times the largest colour). In training it
   starts after ``termination_start`` steps; rendering always uses it;
4. the surviving samples are returned as a mask; :class:`drnerf.model.Model` compacts them
   (:func:`evaluate_compacted`: ``dr.compress``, count padded to a bucket size), runs the
   field only on them and integrates with :func:`drnerf.render.render_rays` (σ = 0 elsewhere).

Whole images without gradients take :meth:`OccupancySampler.render` instead: the same
candidates, culling, cut-off and quadrature, marched segment by segment over the rays still
transparent, so that no array holds all R·S candidates and opaque rays cost nothing later.

Kernel shapes depend on array sizes, so sizes that change from step to step are padded to
a small ladder of buckets (:func:`bucket_size`) and counts/seeds enter kernels through
``dr.opaque``: steady-state steps compile nothing (tests/test_occupancy.py checks it).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from drnerf.config import check_config, dataclass_from_dict
from drnerf.errors import UserError
from drnerf.rng import uniform

#: Keys of the grid's arrays in checkpoints (the refresh counter decides which cells the next
#: refresh visits, so an exact resume needs it).
DENSITY_KEY = "occupancy.density"
BITS_KEY = "occupancy.bits"
UPDATES_KEY = "occupancy.n_updates"


#: Settings saved before the grid had a late refresh schedule lack ``late_start``; such runs
#: refreshed the same way throughout, and they resume that way. Settings saved before the
#: fixed sample budget lack ``fill_budget`` and resume without it.
SINGLE_PHASE = {"late_start": 0, "fill_budget": False}


@dataclass(frozen=True)
class OccupancyConfig:
    """Occupancy grid and marching settings (saved in checkpoints)."""

    #: Cells per axis G (a power of two; G^3 cells).
    resolution: int = 128
    #: Candidate samples per ray S (stratified between the box entry and exit).
    n_samples: int = 128
    #: A cell is occupied when its density could give opacity > alpha_min over one sample step.
    alpha_min: float = 0.01
    #: EMA decay λ of the per-cell max density, applied at every update.
    decay: float = 0.95
    #: Refresh the grid every this many training steps ...
    update_every: int = 8
    #: ... starting after this many steps (before: all cells occupied, nothing culled).
    warmup_steps: int = 16
    #: Cells visited per refresh (all G^3 cells are visited once every G^3 / this refreshes).
    cells_per_update: int = 1 << 18
    #: From this training step on (0: never), refreshes come every ``late_update_every``
    #: steps over ``late_cells_per_update`` cells, with the decay λ^(late cells / cells) per
    #: refresh, so a cell decays by the same factor between two of its visits. While the
    #: field takes shape the grid must learn fast where empty space is (a refresh of 2^18
    #: cells is a fifth of a step's time); later the occupied set changes slowly and a
    #: quarter of the refresh work keeps it (lego 100x100, 2 cores: steps 1.09-1.15x faster,
    #: the same test PSNR per step over 2100 steps; used from step 0 it cost 0.5 dB after 500).
    late_start: int = 512
    late_update_every: int = 16
    late_cells_per_update: int = 1 << 17
    #: Early ray termination: drop samples whose transmittance is below this (0: off).
    min_transmittance: float = 1e-4
    #: Training steps before early termination starts (while the field is still a fog its
    #: extra density pass costs more than it saves); rendering always terminates early.
    termination_start: int = 256
    #: Segments of the gradient-free marching pass (rays stop one segment after turning
    #: opaque). The samples it keeps do not depend on this, only its cost: more segments
    #: evaluate fewer samples behind opaque points but launch more kernels and wait on more
    #: compactions. One segment made a training step of the fast field 1.17x cheaper than 4
    #: (scripts/bench_speed.py on a trained lego field, 2 cores).
    termination_segments: int = 1
    #: A training step evaluates exactly ``target_samples`` samples (instant-NGP's fixed
    #: sample budget): the step's rays are taken in order while their kept samples fit, the
    #: rest are dropped from the step, and the batch is padded to the budget. The field's
    #: training kernels then have one shape for the whole run (compiled once, not again for
    #: every padded size the adaptive ray count passes through), and no padding beyond the
    #: budget is evaluated. False: every kept sample of every ray, padded to a bucket size.
    fill_budget: bool = True
    #: The grid and the candidates cover all of space contracted (:mod:`drnerf.contraction`):
    #: the box held as it is, everything beyond it in a shell, rays out to a far distance
    #: standing in for infinity. For captures without bounds.
    contract: bool = False

    def __post_init__(self):
        g = self.resolution
        checks = [
            (4 <= g <= 512 and g & (g - 1) == 0, "resolution must be a power of two in [4, 512]"),
            (self.n_samples >= 2, "n_samples must be >= 2"),
            (0 < self.alpha_min < 1, "alpha_min must be in (0, 1)"),
            (0 < self.decay <= 1, "decay must be in (0, 1]"),
            (self.update_every >= 1 and self.warmup_steps >= 0, "bad update_every/warmup_steps"),
            (0 < self.cells_per_update, "cells_per_update must be > 0"),
            (self.late_start == 0 or self.late_start >= self.warmup_steps,
             "late_start must be 0 (off) or >= warmup_steps"),
            (self.late_update_every >= 1 and self.late_cells_per_update > 0,
             "late_update_every and late_cells_per_update must be > 0"),
            (0 <= self.min_transmittance < 1, "min_transmittance must be in [0, 1)"),
            (self.termination_start >= 0, "termination_start must be >= 0"),
            (self.termination_segments >= 1, "termination_segments must be >= 1"),
        ]
        check_config([(ok, f"{msg} (got {self})") for ok, msg in checks], "OccupancyConfig")

    @classmethod
    def from_dict(cls, d: dict) -> "OccupancyConfig":
        """Inverse of ``dataclasses.asdict`` (an unknown key raises UserError). Settings saved
        before the late refresh phase lack ``late_start`` and keep one schedule, those saved
        before the sample budget lack ``fill_budget`` and keep bucketed batches
        (:data:`SINGLE_PHASE`)."""
        return dataclass_from_dict(cls, {**SINGLE_PHASE, **d})


def bucket_size(n: int, minimum: int = 1024) -> int:
    """Smallest size of the ladder m·2^k (m ∈ {4, 5, 6, 7}, multiples of 256) ≥ n.

    Consecutive buckets differ by ≤ 25 %, so padding wastes at most that, and a batch whose
    count wanders by a few percent maps to one or two kernel shapes.
    Examples: 1000 → 1024, 1100 → 1280, 5000 → 5120, 70000 → 81920.
    """
    n = max(int(n), minimum)
    k = max(n.bit_length() - 3, 0)
    for m in (4, 5, 6, 7, 8):
        size = m << k
        if size >= n:
            return -(-size // 256) * 256
    raise AssertionError("unreachable")


def compact_indices(mask, n_pad: int | None = None):
    """Indices of the True entries of ``mask``, padded to a bucket size.

    Args:
        mask: ``mi.Bool[M]``.
        n_pad: padded length (None: :func:`bucket_size` of the count).
    Returns:
        ``(idx: mi.UInt32[P], valid: mi.Bool[P], n: int)``: idx[j] for j < n are the True
        positions in increasing order, the padding repeats the last one (or 0 when n = 0);
        valid = j < n. The count enters kernels as an opaque value, so a new count does not
        recompile anything that depends only on P.
    """
    import drjit as dr
    import mitsuba as mi

    found = dr.compress(mask)
    n = dr.width(found)
    P = bucket_size(n) if n_pad is None else int(n_pad)
    if n > P:
        raise ValueError(f"compact_indices: {n} entries do not fit a padded size of {P}")
    j = dr.arange(mi.UInt32, P)
    if n == 0:
        return dr.zeros(mi.UInt32, P), dr.full(mi.Bool, False, P), 0
    last = dr.opaque(mi.UInt32, n - 1)
    idx = dr.gather(mi.UInt32, found, dr.minimum(j, last))
    return idx, j <= last, n


def fit_to_budget(keep, n_samples: int, budget: int):
    """Whole rays, in order, while their kept samples fit ``budget``.

    Args:
        keep: ``mi.Bool[R*S]`` (sample i of ray r at r S + i); n_samples: S; budget: P.
    Returns:
        ``(keep', ray_ok)``: ``ray_ok: mi.Bool[R]`` is True for the rays r whose kept samples,
        added to those of rays 0..r-1, number at most P (a prefix of the rays), and ``keep'``
        is ``keep`` on those rays and False on the others. Example: S = 2, keep = (T T, T F,
        T T), P = 3 → ray_ok = (T, T, F), keep' = (T T, T F, F F).
    """
    import drjit as dr
    import mitsuba as mi

    S = int(n_samples)
    counts = dr.block_sum(mi.UInt32(keep), S)
    ray_ok = dr.cumsum(counts) <= dr.opaque(mi.UInt32, int(budget))
    ray = dr.arange(mi.UInt32, dr.width(keep)) // S
    return keep & dr.gather(mi.Bool, ray_ok, ray), ray_ok


class OccupancyGrid:
    """G^3 occupancy over an axis-aligned box (see the module docstring).

    ``density``: ``mi.Float[G^3]`` (ρ_c, -1 for unvisited cells), cell index
    c = (i_x G + i_y) G + i_z; ``bits``: ``mi.UInt32[G^3 / 32]``, bit c & 31 of word c >> 5.
    """

    def __init__(self, aabb_min, aabb_max, resolution: int = 128, contract: bool = False):
        import drjit as dr
        import mitsuba as mi

        self.aabb_min = tuple(float(v) for v in aabb_min)
        self.aabb_max = tuple(float(v) for v in aabb_max)
        self.resolution = int(resolution)
        #: The cells cover contracted space u in [-2, 2]^3 of the box (all of space), not
        #: the box itself.
        self.contract = bool(contract)
        n = self.n_cells
        # opaque (evaluated) arrays: kernels that read them stay the same after a refresh
        self.density = dr.opaque(mi.Float, -1.0, n)
        self.bits = dr.opaque(mi.UInt32, 0xFFFFFFFF, max(n // 32, 1))
        self.n_updates = 0

    @property
    def n_cells(self) -> int:
        return self.resolution ** 3

    # ------------------------------------------------------------------ lookups
    def cell_of(self, points):
        """Cell index c (``mi.UInt32[N]``) and inside-box mask (``mi.Bool[N]``) of points."""
        import drjit as dr
        import mitsuba as mi

        G = self.resolution
        if self.contract:
            from drnerf.contraction import dr_contract

            x = (dr_contract(points, self.aabb_min, self.aabb_max) + 2.0) * (G / 4.0)
            inside = dr.full(mi.Bool, True, dr.width(x))
        else:
            lo, hi = mi.ScalarPoint3f(self.aabb_min), mi.ScalarPoint3f(self.aabb_max)
            x = (points - lo) * (G / (hi - lo))
            inside = dr.all((x >= 0) & (x <= G))
        i = mi.Vector3u(dr.clip(mi.Vector3i(dr.floor(x)), 0, G - 1))
        return (i.x * G + i.y) * G + i.z, inside

    def occupied(self, points):
        """``mi.Bool[N]``: point inside the box and in an occupied cell."""
        import drjit as dr
        import mitsuba as mi

        c, inside = self.cell_of(points)
        word = dr.gather(mi.UInt32, self.bits, c >> 5, inside)
        return inside & (((word >> (c & 31)) & 1) != 0)

    def occupied_fraction(self) -> float:
        """Fraction of occupied cells (a host read: for logs and tests)."""
        import drjit as dr
        import mitsuba as mi

        ones = dr.popcnt(self.bits)
        return float(dr.sum(mi.Float(ones))[0]) / self.n_cells

    # ------------------------------------------------------------------ refresh
    def cells_for_update(self, count: int):
        """``mi.UInt32[count]`` cells for refresh number ``self.n_updates``: consecutive slices
        of the bijection k ↦ (a k + b) mod G^3 (a odd), so every cell is visited once per
        G^3 / count refreshes and each slice is spread over the whole box."""
        import drjit as dr
        import mitsuba as mi

        n = self.n_cells
        count = min(count, n)
        start = dr.opaque(mi.UInt32, (self.n_updates * count) % n)
        k = dr.arange(mi.UInt32, count) + start
        return (k * 2654435761 + 12345) & (n - 1)

    def update(self, density_fn, sigma_min: float, decay: float, count: int | None = None,
               seed: int = 0) -> None:
        """One refresh: ρ_c ← max(λ ρ_c, σ(x_c)) for ``count`` cells (all when None) at one
        uniform point x_c per cell, λ ρ_c for the others; unvisited cells take σ(x_c); then
        repack the bits (occupied: ρ_c > σ_min or unvisited).

        ``density_fn(points: mi.Point3f[M]) -> mi.Float[M]`` is evaluated without gradients.
        """
        import drjit as dr
        import mitsuba as mi

        G, n = self.resolution, self.n_cells
        cells = dr.arange(mi.UInt32, n) if count is None or count >= n else \
            self.cells_for_update(count)
        m = dr.width(cells)
        u = [uniform(seed, m, 10 + k) for k in range(3)]
        ijk = mi.Point3f(mi.Float(cells // (G * G)), mi.Float((cells // G) % G),
                         mi.Float(cells % G))
        if self.contract:
            from drnerf.contraction import dr_uncontract

            p = dr_uncontract((ijk + mi.Point3f(*u)) * (4.0 / G) - 2.0, self.aabb_min,
                              self.aabb_max)
        else:
            lo, hi = mi.ScalarPoint3f(self.aabb_min), mi.ScalarPoint3f(self.aabb_max)
            p = lo + (ijk + mi.Point3f(*u)) * ((hi - lo) / G)
        with dr.suspend_grad():
            sigma = dr.detach(density_fn(p))
            old = self.density
            decayed = dr.select(old < 0, old, old * decay)
            seen = dr.gather(mi.Float, decayed, cells)
            new = dr.select(seen < 0, sigma, dr.maximum(seen, sigma))
            dr.scatter(decayed, new, cells)
            self.density = decayed
            self.bits = pack_bits((decayed > sigma_min) | (decayed < 0))
            dr.eval(self.density, self.bits)
        self.n_updates += 1

    # ------------------------------------------------------------------ checkpoints
    def state_arrays(self) -> dict:
        """``{'occupancy.density': float32 [G^3], 'occupancy.bits': uint32 [G^3/32],
        'occupancy.n_updates': int64 [1]}``."""
        return {DENSITY_KEY: np.asarray(self.density.numpy(), np.float32),
                BITS_KEY: np.asarray(self.bits.numpy(), np.uint32),
                UPDATES_KEY: np.array([self.n_updates], np.int64)}

    def load_state(self, arrays: dict) -> None:
        """Inverse of :meth:`state_arrays` (UserError on a size mismatch)."""
        import mitsuba as mi

        missing = [k for k in (DENSITY_KEY, BITS_KEY) if k not in arrays]
        if missing:
            raise UserError(f"checkpoint: the occupancy grid lacks {', '.join(missing)} "
                            f"(it holds {', '.join(sorted(arrays)) or 'nothing'}): the .npz "
                            "is damaged; train the run again")
        dens, bits = np.asarray(arrays[DENSITY_KEY]), np.asarray(arrays[BITS_KEY])
        if dens.size != self.n_cells or bits.size != max(self.n_cells // 32, 1):
            raise UserError(f"OccupancyGrid.load_state: arrays hold {dens.size} cells and "
                             f"{bits.size} words, a {self.resolution}^3 grid needs "
                             f"{self.n_cells} and {self.n_cells // 32}")
        self.density = mi.Float(dens.astype(np.float32).ravel())
        self.bits = mi.UInt32(bits.astype(np.uint32).ravel())
        # version-1 checkpoints did not save the counter; they resumed with 1
        self.n_updates = int(np.asarray(arrays.get(UPDATES_KEY, [1])).reshape(-1)[0])

    def occupied_cells(self) -> np.ndarray:
        """World-space centres float32 (M, 3) of the occupied cells (unvisited ones included)."""
        G = self.resolution
        bits = np.asarray(self.bits.numpy(), np.uint32)
        occ = ((bits[:, None] >> np.arange(32, dtype=np.uint32)) & 1).astype(bool).ravel()
        c = np.nonzero(occ[:self.n_cells])[0]
        ijk = np.stack([c // (G * G), (c // G) % G, c % G], axis=1).astype(np.float64)
        lo, hi = np.array(self.aabb_min), np.array(self.aabb_max)
        if self.contract:
            from drnerf.contraction import uncontract

            y = uncontract((ijk + 0.5) * (4.0 / G) - 2.0)
            return (0.5 * (lo + hi) + y * 0.5 * (hi - lo)).astype(np.float32)
        return (lo + (ijk + 0.5) * (hi - lo) / G).astype(np.float32)


def pack_bits(occ):
    """Pack ``mi.Bool[M]`` (M a multiple of 32) into ``mi.UInt32[M/32]``: bit b of word w is
    occ[32 w + b]. Example: (T, F, T, F, ... F) → word 0 = 5."""
    import drjit as dr
    import mitsuba as mi

    m = dr.width(occ)
    b = dr.arange(mi.UInt32, m) & 31
    return dr.block_sum(dr.select(occ, mi.UInt32(1) << b, mi.UInt32(0)), 32)


# ----------------------------------------------------------------------------------------------
# The sampler
# ----------------------------------------------------------------------------------------------

class OccupancySampler:
    """Sampler (:mod:`drnerf.samplers` protocol) with occupancy culling and early ray
    termination; see the module docstring.

    ``sample(field, o, d, near, far, key, step)`` returns a :class:`drnerf.sampling.RaySamples`
    whose ``keep`` mask marks the samples to evaluate (``n_evaluated`` of them) or, without
    gradients, whose ``values`` already hold the field there. ``update(step, field)`` refreshes
    the grid when due; the field needs ``density(points)``.
    """

    type = "occupancy"
    #: Samples per chunk in full-image rendering: culling leaves few samples of the 128
    #: candidates, so large chunks are cheap; 2^20 was ~1.5x faster than 2^18 at 200x200
    #: (about 50 MB per chunk).
    render_chunk_samples = 1 << 20

    def __init__(self, aabb_min, aabb_max, config: OccupancyConfig = OccupancyConfig(),
                 target_samples: int = 1 << 16, culling: bool = True):
        self.config = config
        self.grid = OccupancyGrid(aabb_min, aabb_max, config.resolution, config.contract)
        #: Culling on/off (off: every candidate in the box is evaluated; for tests/benchmarks).
        self.culling = culling
        #: Samples per training step the trainer's batch-size controller aims at.
        self.target_samples = int(target_samples)

    @property
    def samples_per_ray(self) -> int:
        return self.config.n_samples

    @property
    def step_size(self) -> float:
        """δ = |box diagonal| / S: the longest candidate spacing."""
        lo, hi = np.array(self.grid.aabb_min), np.array(self.grid.aabb_max)
        return float(np.linalg.norm(hi - lo)) / self.config.n_samples

    @property
    def sigma_min(self) -> float:
        """σ_min = -ln(1 - α_min) / δ."""
        return -math.log1p(-self.config.alpha_min) / self.step_size

    # ------------------------------------------------------------------ training hook
    def refresh_schedule(self, step: int) -> tuple | None:
        """``(cells, decay)`` of the refresh due at training step ``step``, or None: every
        ``update_every`` steps after the warm-up, every ``late_update_every`` steps from
        ``late_start`` on (see :class:`OccupancyConfig`)."""
        c = self.config
        if step < c.warmup_steps:
            return None
        if c.late_start and step >= c.late_start:
            if (step - c.late_start) % c.late_update_every:
                return None
            return (c.late_cells_per_update,
                    c.decay ** (c.late_cells_per_update / c.cells_per_update))
        if (step - c.warmup_steps) % c.update_every:
            return None
        return c.cells_per_update, c.decay

    def update(self, step: int, field) -> bool:
        """Refresh the grid if ``step`` is due (:meth:`refresh_schedule`)."""
        due = self.refresh_schedule(step)
        if due is None:
            return False
        cells, decay = due
        self.grid.update(field.density, self.sigma_min, decay, cells, seed=step)
        return True

    # ------------------------------------------------------------------ marching
    def candidates(self, o, d, near, far, key: int | None):
        """Stratified candidates in [near, far]: (t mi.Float[R*S], points mi.Point3f[R*S],
        dirs mi.Vector3f[R*S]); key None → bin midpoints."""
        import drjit as dr
        import mitsuba as mi

        from drnerf.sampling import stratified_samples

        S = self.config.n_samples
        u = None if key is None else uniform(key, dr.width(o) * S, 1)
        if self.config.contract:
            from drnerf.contraction import dr_ray_mid, dr_t_of_s

            k = mi.Float(dr.tile(dr.arange(mi.UInt32, S), dr.width(o)))
            s = (k + (0.5 if u is None else u)) * (1.0 / S)
            mid = dr_ray_mid(o, d, self.grid.aabb_min, self.grid.aabb_max, near)
            t = dr_t_of_s(s, dr.repeat(near, S), dr.repeat(mid, S), dr.repeat(far, S))
        else:
            t = stratified_samples(near, far, S, u)
        dirs = dr.repeat(d, S)
        points = dr.fma(dirs, t, dr.repeat(o, S))
        return t, mi.Point3f(points), mi.Vector3f(dirs)

    def candidate_mask(self, t, far, points):
        """``mi.Bool[R*S]``: candidates with a non-empty interval, in occupied cells."""
        from drnerf.render import deltas_from_t

        keep = deltas_from_t(t, far, self.config.n_samples) > 0
        return keep & self.grid.occupied(points) if self.culling else keep

    def march(self, field, t, far, points, dirs, keep, colour: bool = False, rays=None):
        """Gradient-free marching pass for early termination.

        The S samples of each ray are split into ``termination_segments`` (density only,
        training) or :attr:`render_segments` (with ``colour``) consecutive
        segments; segment k evaluates the ``keep`` samples of the rays whose transmittance
        at the segment's start is still >= T_min, so rays stop being marched one segment
        after they turn opaque. Evaluates σ only (``field.density``) or, with ``colour``,
        the whole field (for rendering: no second pass is needed).

        Returns ``(T, sigma, rgb, n_marched, buckets)``: transmittance before each sample and
        the field values (0 where not evaluated; rgb None without ``colour``), all of width
        R*S; the number of samples evaluated and the padded size of each segment's batch.
        ``rays``: optional ``(o, d)`` the candidates come from (:func:`gather_samples`).
        """
        import drjit as dr
        import mitsuba as mi

        from drnerf.render import deltas_from_t, render_weights_from_density

        S, M = self.config.n_samples, dr.width(t)
        n_seg = max(1, min(self.render_segments if colour else self.config.termination_segments,
                           S))
        seg = dr.tile(dr.arange(mi.UInt32, S), M // S) * n_seg // S
        delta = deltas_from_t(t, far, S)
        T_min = self.config.min_transmittance
        with dr.suspend_grad():
            sigma, T = dr.zeros(mi.Float, M), dr.ones(mi.Float, M)
            rgb = dr.zeros(mi.Color3f, M) if colour else None
            n_marched, buckets = 0, []
            for k in range(n_seg):
                idx, valid, n = compact_indices(keep & (seg == k) & (T >= T_min))
                n_marched += n
                buckets.append(bucket_size(n) if n else 0)
                if n == 0:
                    continue
                p, dirs_c = gather_samples(points, dirs, idx,
                                           None if rays is None else (*rays, t, S))
                if colour:
                    sigma_c, rgb_c = field(p, dirs_c)
                    dr.scatter(rgb, rgb_c, idx, valid)
                else:
                    sigma_c = field.density(p)
                dr.scatter(sigma, sigma_c, idx, valid)
                _, T, _ = render_weights_from_density(sigma, delta, S)
                dr.eval(sigma, T, rgb)
        return T, sigma, rgb, n_marched, tuple(buckets)

    def sample(self, field, o, d, near, far, key: int | None = None, step: int | None = None,
               bg=None):
        """Where to evaluate ``field`` along rays ``o: mi.Point3f[R]``, unit
        ``d: mi.Vector3f[R]`` over [near, far] (``mi.Float[R]``). ``key``: jitter (None: bin
        midpoints); ``step``: the training step (early termination starts at
        ``termination_start``; None: always on). Returns :class:`drnerf.sampling.RaySamples`.

        Without gradients (e.g. inside ``dr.suspend_grad()``) the marching pass evaluates the
        whole field and its values are returned (one pass); with gradients the kept samples
        are to be evaluated again, compacted, with the AD graph.
        """
        import drjit as dr

        from drnerf.sampling import RaySamples

        c = self.config
        t, points, dirs = self.candidates(o, d, near, far, key)
        training = key is not None and step is not None
        terminate = c.min_transmittance > 0 and (not training or step >= c.termination_start)
        keep = self.candidate_mask(t, far, points)
        params = getattr(field, "params", {})
        # values from the gradient-free pass are detached: evaluate again with AD when the
        # field's parameters or the rays themselves (camera poses) are differentiated
        grad = (any(dr.grad_enabled(v) for v in params.values()) or dr.grad_enabled(o)
                or dr.grad_enabled(d))
        n, buckets = None, ()
        if terminate:
            T, sigma, rgb, n, buckets = self.march(field, t, far, points, dirs, keep,
                                                   colour=not grad, rays=(o, d))
            keep = keep & (T >= c.min_transmittance)
            if not grad:
                values = (dr.select(keep, sigma, 0.0), dr.select(keep, rgb, 0.0))
                return RaySamples(t, far, c.n_samples, keep=keep, values=values,
                                  n_evaluated=n, n_marched=n, buckets=buckets)
        if training and grad and c.fill_budget:
            keep, ray_ok = fit_to_budget(keep, c.n_samples, self.target_samples)
            dr.eval(keep, ray_ok)
            return RaySamples(t, far, c.n_samples, keep=keep, n_marched=n, buckets=buckets,
                              ray_mask=ray_ok, n_pad=self.target_samples)
        if terminate:
            dr.eval(keep)
        return RaySamples(t, far, c.n_samples, keep=keep, n_marched=n, buckets=buckets)

    # ------------------------------------------------------------------ rendering
    def render(self, field, o, d, near, far, bg=None, n_segments: int | None = None) -> dict:
        """Inference-only rendering of rays ``o: mi.Point3f[R]``, unit ``d: mi.Vector3f[R]``
        over [near, far] (``mi.Float[R]``): the quadrature of :func:`drnerf.render.render_rays`
        on the deterministic candidates (bin midpoints) of :meth:`sample`, with culling and
        early termination, marched one segment of samples at a time.

        Segment k holds samples i ∈ [k S / K, (k + 1) S / K) (K = ``n_segments``, default
        ``render_segments``) of the rays still transparent at its start (Σ_{j<i} σ_j δ_j
        carried per ray, T_i = exp(-that sum)); only its kept candidates (``candidate_mask``)
        are evaluated, compacted without padding, and samples with T_i < T_min get w_i = 0,
        exactly as :meth:`sample` + :func:`render_rays` do. No array is R S wide: memory is
        one segment (R S / K samples) and terminated or missing rays cost nothing later.

        Returns ``{'rgb': mi.Color3f[R]`` (composited over bg when given), ``'opacity'``,
        ``'depth'`` (Σ w t / Σ w, 0 where opacity < 1e-4): ``mi.Float[R]``,
        ``'n_evaluated'``: int}``. Must run without gradients (inside ``dr.suspend_grad()``).
        """
        import drjit as dr
        import mitsuba as mi

        from drnerf.render import composite_background, normalized_depth

        S, R, T_min = self.config.n_samples, dr.width(o), self.config.min_transmittance
        K = max(1, min(S, self.render_segments if n_segments is None else int(n_segments)))
        tau_ray = dr.zeros(mi.Float, R)              # optical depth before the segment
        acc = [dr.zeros(mi.Float, R) for _ in range(5)]     # Σ w r, Σ w g, Σ w b, Σ w, Σ w t
        n_evaluated = 0
        alive = far > near
        mid = None
        if self.config.contract:
            from drnerf.contraction import dr_ray_mid

            mid = dr_ray_mid(o, d, self.grid.aabb_min, self.grid.aabb_max, near)
            dr.eval(mid)
        for k in range(K):
            rays = dr.compress(alive if T_min <= 0 else alive & (dr.exp(-tau_ray) >= T_min))
            if dr.width(rays) == 0:
                break
            part, n = self._render_segment(field, o, d, near, far, rays, S * k // K,
                                           S * (k + 1) // K, tau_ray, mid)
            n_evaluated += n
            for a, v in zip(acc + [tau_ray], part):        # rays are distinct: no atomics
                dr.scatter(a, dr.gather(mi.Float, a, rays) + v, rays)
            dr.eval(acc, tau_ray)
        rgb, opacity = mi.Color3f(acc[0], acc[1], acc[2]), acc[3]
        if bg is not None:
            rgb = composite_background(rgb, opacity, bg)
        return {"rgb": rgb, "opacity": opacity, "depth": normalized_depth(acc[4], opacity),
                "n_evaluated": n_evaluated}

    #: Segments of gradient-free rendering (:meth:`render`, and :meth:`sample` without
    #: gradients): more segments stop rays closer to where they turn opaque but launch more
    #: kernels; 8 rendered a trained 200x200 frame faster than 4 or 16. Like
    #: ``termination_segments`` it changes the cost, not the image.
    render_segments = 8

    @property
    def render_samples_per_ray(self) -> int:
        """Candidate samples per ray that :meth:`render` holds at once (one segment): what a
        render chunk's memory scales with."""
        return -(-self.config.n_samples // max(1, min(self.config.n_samples,
                                                       self.render_segments)))

    def _render_segment(self, field, o, d, near, far, rays, i0: int, i1: int, tau_ray,
                        mid=None):
        """Samples i0 <= i < i1 of the rays ``rays`` (``mi.UInt32[A]``): per-ray partial sums
        (Σ w r, Σ w g, Σ w b, Σ w, Σ w t, Σ σ δ), each ``mi.Float[A]``, and the number of
        samples evaluated. t_i and δ_i are those of :func:`stratified_samples` (midpoints)
        and :func:`deltas_from_t` (δ_{S-1} = far - t_{S-1}); the weights those of
        :func:`drnerf.render.render_weights_from_density`, accumulated in one per-ray loop."""
        import drjit as dr
        import mitsuba as mi

        L, A = i1 - i0, dr.width(rays)
        start = dr.opaque(mi.UInt32, i0)      # one set of kernels for every segment

        def candidate(j):
            """Point, direction and δ of candidate j of the segment (sample j % L of ray
            j // L of ``rays``)."""
            t, delta, ray = self._segment_t(near, far, dr.gather(mi.UInt32, rays, j // L),
                                            j % L + start, mid)
            dirs = dr.gather(mi.Vector3f, d, ray)
            return mi.Point3f(dr.fma(dirs, t, dr.gather(mi.Point3f, o, ray))), dirs, delta

        points, _, delta = candidate(dr.arange(mi.UInt32, A * L))
        keep = delta > 0
        if self.culling:
            keep &= self.grid.occupied(points)
        idx = dr.compress(keep)
        n = dr.width(idx)
        # written only where kept and read only there (no memset of the A L samples)
        sigma, rgb = dr.empty(mi.Float, A * L), dr.empty(mi.Color3f, A * L)
        if n:
            # the kept candidates computed again from their index, with the same arithmetic:
            # only the mask is stored for all A L candidates, not their points and directions
            points_c, dirs_c, _ = candidate(idx)
            sigma_c, rgb_c = field(points_c, dirs_c)
            dr.scatter(sigma, sigma_c, idx)
            dr.scatter(rgb, rgb_c, idx)
            dr.eval(sigma, rgb)
        # the quadrature along each ray's L samples (unrolled: one kernel per segment)
        tau = dr.gather(mi.Float, tau_ray, rays)
        sums = [dr.zeros(mi.Float, A) for _ in range(5)]
        base = dr.arange(mi.UInt32, A) * L
        for k in range(L):
            t_k, delta_k, _ = self._segment_t(near, far, rays, start + k, mid)
            kept = dr.gather(mi.Bool, keep, base + k)
            sigma_k = dr.gather(mi.Float, sigma, base + k, kept)
            T = dr.exp(-tau)                          # T_i = exp(-Σ_{j<i} σ_j δ_j)
            tau = dr.fma(sigma_k, delta_k, tau)
            alpha = 1.0 - dr.exp(-sigma_k * delta_k)
            w = dr.select(T >= self.config.min_transmittance, T * alpha, 0.0)
            c = dr.gather(mi.Color3f, rgb, base + k, kept)
            sums = [dr.fma(w, v, acc) for v, acc in zip((c.x, c.y, c.z, 1.0, t_k), sums)]
        return sums + [tau - dr.gather(mi.Float, tau_ray, rays)], n

    def _segment_t(self, near, far, ray, i, mid=None):
        """Midpoint candidate t_i of ray ``ray`` (``mi.UInt32``, index into near/far) and its
        interval δ_i = t_{i+1} - t_i (far - t_{S-1} for the last): ``(t, δ, ray)``. With a
        contracted grid ``mid`` holds each ray's exit from the box
        (:func:`drnerf.contraction.dr_ray_mid`) and t_i follows the contracted spacing."""
        import drjit as dr
        import mitsuba as mi

        S = self.config.n_samples
        n0, f0 = dr.gather(mi.Float, near, ray), dr.gather(mi.Float, far, ray)
        if mid is not None:
            from drnerf.contraction import dr_t_of_s

            m0 = dr.gather(mi.Float, mid, ray)
            t = dr_t_of_s((mi.Float(i) + 0.5) * (1.0 / S), n0, m0, f0)
            t_next = dr.select(i == S - 1, f0,
                               dr_t_of_s((mi.Float(i) + 1.5) * (1.0 / S), n0, m0, f0))
            return t, t_next - t, ray
        step = (f0 - n0) * (1.0 / S)
        t = dr.fma(mi.Float(i) + 0.5, step, n0)
        t_next = dr.select(i == S - 1, f0, dr.fma(mi.Float(i + 1) + 0.5, step, n0))
        return t, t_next - t, ray

    # ------------------------------------------------------------------ persistence
    def to_dict(self) -> dict:
        d = {"type": self.type, "aabb": [list(self.grid.aabb_min), list(self.grid.aabb_max)],
             "target_samples": self.target_samples}
        d.update(dataclasses.asdict(self.config))
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "OccupancySampler":
        names = {f.name for f in dataclasses.fields(OccupancyConfig)}
        cfg = OccupancyConfig.from_dict({k: v for k, v in d.items() if k in names})
        lo, hi = d["aabb"]
        return cls(lo, hi, cfg, int(d.get("target_samples", 1 << 16)))

    def state_arrays(self) -> dict:
        return self.grid.state_arrays()

    def load_state(self, arrays: dict) -> None:
        """Restore the grid (an empty dict leaves it all-occupied)."""
        if arrays:
            self.grid.load_state(arrays)

    def occupied_cells(self) -> np.ndarray:
        """World centres float32 (M, 3) of the occupied grid cells."""
        return self.grid.occupied_cells()


def gather_samples(points, dirs, idx, rays=None):
    """Points and directions of samples ``idx`` (``mi.UInt32``) of ``points``, ``dirs``
    (``mi.Point3f[M]``, ``mi.Vector3f[M]``). With ``rays = (o, d, t, S)``, where the samples
    are ``points = o_r + t d_r`` of ray r = index // S (as :func:`drnerf.render.render_rays`
    and :meth:`OccupancySampler.candidates` make them), the chosen samples are computed from
    the rays with the same arithmetic instead: the same values, and the M points are never
    stored (a gather from a lazy array evaluates all of it first)."""
    import drjit as dr
    import mitsuba as mi

    if rays is None:
        return dr.gather(mi.Point3f, points, idx), dr.gather(mi.Vector3f, dirs, idx)
    o, d, t, S = rays
    ray = idx // S
    dirs_c = d + dr.zeros(type(d), dr.width(idx)) if dr.width(d) == 1 else \
        dr.gather(type(d), d, ray)
    o_c = o if dr.width(o) == 1 else dr.gather(type(o), o, ray)
    points_c = mi.Point3f(dr.fma(dirs_c, dr.gather(mi.Float, t, idx), o_c))
    dirs_c = mi.Vector3f(dirs_c)
    dr.eval(points_c, dirs_c)       # once, not again in each kernel of the field that reads them
    return points_c, dirs_c


def evaluate_compacted(field, points, dirs, keep, n_pad: int | None = None, rays=None):
    """Run ``field`` only where ``keep`` is True; σ = 0, rgb = 0 elsewhere.

    Args: points ``mi.Point3f[M]``, dirs ``mi.Vector3f[M]``, keep ``mi.Bool[M]``; ``n_pad``:
    the padded batch size (at least the count; None: :func:`bucket_size` of the count);
    ``rays``: optional ``(o, d, t, S)`` the samples come from (see :func:`gather_samples`).
    Returns: ``(sigma mi.Float[M], rgb mi.Color3f[M], n_kept int)``; differentiable w.r.t.
    the field (the scatter back is a gather through the inverse index map).
    """
    import drjit as dr
    import mitsuba as mi

    M = dr.width(keep)
    idx, valid, n = compact_indices(keep, n_pad)
    if n == 0:
        return dr.zeros(mi.Float, M), dr.zeros(mi.Color3f, M), 0
    sigma_c, rgb_c = field(*gather_samples(points, dirs, idx, rays))
    slot = dr.zeros(mi.UInt32, M)
    dr.scatter(slot, dr.arange(mi.UInt32, dr.width(idx)), idx, valid)
    sigma = dr.gather(mi.Float, sigma_c, slot, keep)
    rgb = dr.gather(mi.Color3f, rgb_c, slot, keep)
    return sigma, rgb, n
