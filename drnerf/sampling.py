"""Where to evaluate the field along each ray: ray-box bounds, stratified and hierarchical samples.

Sample layout (everywhere in drnerf): flat Dr.Jit arrays of width ``R * S``, ray-contiguous,
``index = r * S + s`` (the sample index runs fastest). ``S`` is a Python int fixed per
configuration; ``R`` may change from call to call without recompiling.

- :func:`near_far_from_aabb`: slab test, per-ray ``[near, far]`` inside a box.
- :func:`near_far_planes`: constant near/far planes.
- :func:`near_far`: the interval of a :class:`drnerf.bounds.SceneBounds` (planes and/or box).
- :func:`stratified_samples`: one sample per equal bin (jittered, midpoint or left edge).
- :func:`sample_pdf`: inverse-CDF (hierarchical) samples from coarse weights.
- :func:`merge_sorted`: per-ray merge of two sorted sample lists (coarse + fine).
- :class:`RaySamples`: what a sampler (:mod:`drnerf.samplers`) returns.

Sorting strategy (:func:`merge_sorted`): both lists are already sorted per ray, so each
element's place in the merged list is ``its index in its own list + the number of elements
of the other list that come before it``; that count is a binary search (an unrolled
lower-bound of ``ceil(log2)`` gathers) in the other list's block of the same ray. One
``dr.scatter`` per list writes the merged array: O((S + F) log) work, no sort kernel, no
atomics, and differentiable (scatter/gather) with respect to the sample values.
"""
from __future__ import annotations

from dataclasses import dataclass, field as dataclass_field

import drjit as dr
import mitsuba as mi

from drnerf.errors import UserError


@dataclass
class RaySamples:
    """Where to evaluate the field along R rays, S samples each (index r S + i).

    - ``t``: ``mi.Float[R*S]`` sorted per ray; ``far``: ``mi.Float[R]`` (end of the last
      interval); ``n_samples``: S.
    - ``keep``: ``mi.Bool[R*S]``, the samples to evaluate (σ = 0 at the others), or None: all.
    - ``values``: ``(sigma mi.Float[R*S], rgb mi.Color3f[R*S])`` when the sampler already
      evaluated the field at the ``keep`` samples without gradients (they are used as they
      are), else None.
    - ``n_evaluated``: samples evaluated for ``values`` (None otherwise); ``n_marched`` and
      ``buckets``: samples and padded batch sizes of a marching pass (diagnostics).
    - ``ray_mask``: ``mi.Bool[R]`` when only some rays fit the step's sample budget: the rays
      whose samples are in ``keep`` (the others have none and are not part of the step), else
      None (every ray); ``n_pad``: the padded batch size to evaluate ``keep`` at (None: a
      bucket size of its count).
    - ``extra``: more outputs for the caller (``rgb_coarse`` of hierarchical sampling).
    """

    t: object
    far: object
    n_samples: int
    keep: object = None
    values: tuple | None = None
    n_evaluated: int | None = None
    n_marched: int | None = None
    buckets: tuple = ()
    ray_mask: object = None
    n_pad: int | None = None
    extra: dict = dataclass_field(default_factory=dict)



def sample_index(n_rays: int, n_samples: int) -> mi.UInt32:
    """Index of each sample within its ray, ``i mod S`` for i < R*S (``mi.UInt32[R*S]``).

    (Unlike ``dr.tile``, the kernel does not depend on R, so a new ray count does not
    recompile it.)
    """
    return dr.arange(mi.UInt32, n_rays * n_samples) % n_samples


# --------------------------------------------------------------------------------------------
# Per-ray bounds
# --------------------------------------------------------------------------------------------


def _as_point(p):
    if isinstance(p, (mi.Point3f, mi.Vector3f, mi.ScalarPoint3f)):
        return p
    values = [float(v) for v in p]
    if len(values) != 3:
        raise UserError(f"near_far_from_aabb: a box corner needs 3 values, got {p!r}")
    return mi.ScalarPoint3f(values)


def near_far_from_aabb(o: mi.Point3f, d: mi.Vector3f, aabb_min, aabb_max,
                       min_near: float = 0.0):
    """Ray-box (slab) intersection: the part ``[near, far]`` of each ray inside an AABB.

    For each axis a: t0_a = (min_a - o_a) / d_a, t1_a = (max_a - o_a) / d_a;
    near = max(min_near, max_a min(t0_a, t1_a)), far = min_a max(t0_a, t1_a), hit = far > near.
    An axis with d_a = 0 constrains nothing when o_a lies inside the slab, and misses
    otherwise. Rays that miss get ``near = far = min_near`` (zero-length intervals, so their
    samples carry no weight and they render as background). A ray starting inside the box
    gets ``near = min_near``.

    Args:
        o: ``mi.Point3f`` of width R (ray origins); d: ``mi.Vector3f`` of width R (any length,
           t is in units of |d|). aabb_min, aabb_max: 3 numbers (or Dr.Jit 3-vectors).
        min_near: lower bound for near (e.g. a camera near plane).
    Returns:
        ``(near: mi.Float[R], far: mi.Float[R], hit: mi.Bool[R])``.

    Example: o = (0, 0, -5), d = (0, 0, 1), box [-1, 1]^3 gives near 4, far 6, hit True.
    """
    lo, hi = _as_point(aabb_min), _as_point(aabb_max)
    t_near = mi.Float(min_near) + dr.zeros(mi.Float, dr.width(o))
    t_far = dr.full(mi.Float, dr.inf, dr.width(o))
    inside_slabs = mi.Bool(True)
    for a in range(3):
        parallel = dr.abs(d[a]) == 0
        inv = dr.rcp(dr.select(parallel, 1.0, d[a]))
        t0, t1 = (lo[a] - o[a]) * inv, (hi[a] - o[a]) * inv
        t_near = dr.select(parallel, t_near, dr.maximum(t_near, dr.minimum(t0, t1)))
        t_far = dr.select(parallel, t_far, dr.minimum(t_far, dr.maximum(t0, t1)))
        inside_slabs &= ~parallel | ((o[a] >= lo[a]) & (o[a] <= hi[a]))
    hit = inside_slabs & (t_far > t_near)
    near = dr.select(hit, t_near, min_near)
    return near, dr.select(hit, t_far, min_near), hit


def near_far_planes(n_rays: int, near: float, far: float):
    """Constant near/far planes for every ray: ``(mi.Float[R] near, mi.Float[R] far)``."""
    if not (0 <= near < far):
        raise UserError(f"near/far planes need 0 <= near < far, got near={near}, far={far}")
    return dr.full(mi.Float, near, n_rays), dr.full(mi.Float, far, n_rays)


# --------------------------------------------------------------------------------------------
# Stratified samples
# --------------------------------------------------------------------------------------------


def stratified_samples(near: mi.Float, far: mi.Float, n_samples: int, u: mi.Float | None = None,
                       mode: str = "mid") -> mi.Float:
    """One sample in each of S equal bins of ``[near, far]`` per ray.

    Bin k = [near + k (far - near) / S, near + (k + 1) (far - near) / S], and
    t_k = near + (k + u_k) (far - near) / S, with u_k given (jitter in [0, 1), training) or
    u_k = 0.5 (``mode='mid'``, bin midpoints) or u_k = 0 (``mode='left'``, left edges).

    Args:
        near, far: ``mi.Float`` of width R (or Python floats, with R taken from u).
        n_samples: S. u: ``mi.Float`` of width R*S or None.
    Returns:
        ``mi.Float`` of width R*S, index r*S + k, sorted per ray.

    Example: near 2, far 6, S = 4, mode 'left' gives 2, 3, 4, 5 (bins [2,3], [3,4], [4,5],
    [5,6]); mode 'mid' gives 2.5, 3.5, 4.5, 5.5.
    """
    if n_samples < 1:
        raise UserError(f"stratified_samples: n_samples must be >= 1, got {n_samples}")
    if u is None:
        if mode not in ("mid", "left"):
            raise UserError(f"stratified_samples: mode must be 'mid' or 'left', got {mode!r}")
        u = 0.5 if mode == "mid" else 0.0
    n_rays = max(dr.width(near), dr.width(far), dr.width(u) // n_samples)
    near_s = dr.repeat(mi.Float(near) + dr.zeros(mi.Float, n_rays), n_samples)
    far_s = dr.repeat(mi.Float(far) + dr.zeros(mi.Float, n_rays), n_samples)
    k = mi.Float(sample_index(n_rays, n_samples))
    return dr.fma(k + u, (far_s - near_s) * (1.0 / n_samples), near_s)


# --------------------------------------------------------------------------------------------
# Per-ray binary search (shared by sample_pdf and merge_sorted)
# --------------------------------------------------------------------------------------------


def _count_before(values: mi.Float, base: mi.UInt32, n: int, x: mi.Float,
                  strict: bool) -> mi.UInt32:
    """How many of the sorted ``values[base : base + n]`` are < x (``strict``) or <= x.

    Branchless lower bound with power-of-two steps (unrolled, ceil(log2(n + 1)) gathers).
    """
    count = dr.zeros(mi.UInt32, dr.width(x))
    step = 1 << (n.bit_length() - 1)
    while step > 0:
        cand = count + step
        ok = cand <= n
        v = dr.gather(mi.Float, values, base + cand - 1, ok)
        before = (v < x) if strict else (v <= x)
        count = dr.select(ok & before, cand, count)
        step >>= 1
    return count


# --------------------------------------------------------------------------------------------
# Hierarchical (inverse-CDF) samples
# --------------------------------------------------------------------------------------------


def sample_pdf(t: mi.Float, weights: mi.Float, n_samples: int, n_fine: int, far,
               u: mi.Float | None = None, eps: float = 1e-5) -> mi.Float:
    """Inverse-CDF samples from the piecewise-constant pdf defined by coarse weights.

    Coarse sample i stands for the interval [t_i, t_{i+1}] (t_S = far), the same interval
    the volume-rendering quadrature gives it (see :func:`drnerf.render.deltas_from_t`).
    With w'_i = w_i + eps (eps keeps empty rays uniform), CDF_0 = 0 and
    CDF_k = sum_{i<k} w'_i / sum_i w'_i, a fine sample for u in [0, 1) is
    t = t_k + (u - CDF_k) / (CDF_{k+1} - CDF_k) (t_{k+1} - t_k), with k the bin where
    CDF_k <= u < CDF_{k+1}. The F values of u per ray are stratified, so fine samples come
    out sorted: u_j = (j + 0.5) / F (deterministic, ``u=None``) or u_j = (j + u_rj) / F
    (jittered, u in [0, 1)). No gradient flows into t or weights (as in NeRF).

    Args:
        t: ``mi.Float[R*S]`` coarse samples, sorted per ray. weights: ``mi.Float[R*S]``.
        n_samples: S. n_fine: F. far: ``mi.Float[R]`` or a float (end of the last bin).
        u: ``mi.Float[R*F]`` jitter in [0, 1), or None.
    Returns:
        ``mi.Float[R*F]`` fine samples, sorted per ray.

    Example: t = (0, 1, 2, 3), far 4, weights (0, 1, 0, 0), F = 2, eps = 0: the fine samples
    are 1.25 and 1.75 (all mass in bin [1, 2]).
    """
    if n_samples < 1 or n_fine < 1:
        raise UserError(f"sample_pdf: need n_samples >= 1 and n_fine >= 1, "
                        f"got {n_samples}, {n_fine}")
    S, F = n_samples, n_fine
    t, weights = dr.detach(t), dr.detach(weights)
    n_rays = dr.width(t) // S
    w = dr.maximum(weights, 0.0) + eps
    cdf = dr.block_prefix_reduce(dr.ReduceOp.Add, w, S) / dr.repeat(dr.block_sum(w, S), S)
    u = 0.5 if u is None else dr.detach(u)
    j = mi.Float(sample_index(n_rays, F))
    u_j = dr.minimum((j + u) * (1.0 / F), dr.one_minus_epsilon(mi.Float))
    base = dr.repeat(dr.arange(mi.UInt32, n_rays) * S, F)
    k = _count_before(cdf, base, S, u_j, strict=False) - 1       # CDF_k <= u < CDF_{k+1}
    last = k == S - 1
    cdf_k = dr.gather(mi.Float, cdf, base + k)
    cdf_k1 = dr.select(last, 1.0, dr.gather(mi.Float, cdf, base + k + 1, ~last))
    far_r = dr.repeat(dr.detach(mi.Float(far)) + dr.zeros(mi.Float, n_rays), F)
    t_k = dr.gather(mi.Float, t, base + k)
    t_k1 = dr.select(last, far_r, dr.gather(mi.Float, t, base + k + 1, ~last))
    frac = dr.clip((u_j - cdf_k) / dr.maximum(cdf_k1 - cdf_k, 1e-12), 0.0, 1.0)
    return dr.fma(frac, t_k1 - t_k, t_k)


def merge_sorted_indices(t_coarse: mi.Float, t_fine: mi.Float, n_coarse: int, n_fine: int):
    """Positions of coarse and fine samples in the per-ray merged list.

    pos(coarse k) = r (S + F) + k + #{fine of ray r < t_k};
    pos(fine j) = r (S + F) + j + #{coarse of ray r <= t_j} (ties: coarse first).
    Both inputs must be sorted per ray. Returns ``(mi.UInt32[R*S], mi.UInt32[R*F])``,
    together a permutation of 0 .. R(S+F)-1; use them to scatter any per-sample quantity.
    """
    S, F = n_coarse, n_fine
    if S < 1 or F < 1:
        raise UserError(f"merge_sorted: need n_coarse >= 1 and n_fine >= 1, got {S}, {F}")
    n_rays = dr.width(t_coarse) // S
    if dr.width(t_coarse) != n_rays * S or dr.width(t_fine) != n_rays * F:
        raise UserError(f"merge_sorted: widths {dr.width(t_coarse)} and {dr.width(t_fine)} do "
                        f"not match S={S}, F={F} samples per ray")
    ray_c = dr.repeat(dr.arange(mi.UInt32, n_rays), S)
    ray_f = dr.repeat(dr.arange(mi.UInt32, n_rays), F)
    k = sample_index(n_rays, S)
    j = sample_index(n_rays, F)
    tc, tf = dr.detach(t_coarse), dr.detach(t_fine)
    pos_c = ray_c * (S + F) + k + _count_before(tf, ray_c * F, F, tc, strict=True)
    pos_f = ray_f * (S + F) + j + _count_before(tc, ray_f * S, S, tf, strict=False)
    return pos_c, pos_f


def merge_sorted(t_coarse: mi.Float, t_fine: mi.Float, n_coarse: int, n_fine: int) -> mi.Float:
    """Merge two per-ray sorted sample lists into one sorted list of S + F samples per ray.

    Args:
        t_coarse: ``mi.Float[R*S]``, t_fine: ``mi.Float[R*F]``, each sorted per ray.
    Returns:
        ``mi.Float[R*(S+F)]``, index r*(S+F) + i, sorted per ray; exactly the union (with
        multiplicity). Differentiable with respect to both inputs (gradients follow the
        values). See the module docstring for the method.

    Example: coarse (1, 3), fine (2, 4) for one ray gives (1, 2, 3, 4).
    """
    pos_c, pos_f = merge_sorted_indices(t_coarse, t_fine, n_coarse, n_fine)
    out = dr.zeros(mi.Float, dr.width(t_coarse) + dr.width(t_fine))
    dr.scatter(out, t_coarse, pos_c)
    dr.scatter(out, t_fine, pos_f)
    return out


def near_far(o: mi.Point3f, d: mi.Vector3f, bounds) -> tuple:
    """Per-ray sampling interval ``(near: mi.Float[R], far: mi.Float[R])`` for rays o
    ``mi.Point3f[R]``, unit d ``mi.Vector3f[R]`` and :class:`drnerf.bounds.SceneBounds`:
    the planes [near, far] intersected with the box's slab interval. Rays missing the box get
    far = near (they render as background). Contracted bounds (``bounds.contract``): from near
    (default 0) to :func:`drnerf.contraction.far_distance` of the box, for every ray."""
    n = dr.width(o)
    near = dr.full(mi.Float, bounds.near if bounds.near is not None else 0.0, n)
    if getattr(bounds, "contract", False):
        from drnerf.contraction import far_distance

        return near, dr.full(mi.Float, far_distance(*bounds.aabb), n)
    far = dr.full(mi.Float, bounds.far if bounds.far is not None else 1e30, n)
    if bounds.aabb is not None:
        t0, t1, hit = near_far_from_aabb(o, d, bounds.aabb[0], bounds.aabb[1])
        near = dr.maximum(near, t0)
        far = dr.select(hit, dr.minimum(far, t1), near)
        far = dr.maximum(far, near)
    return near, far
