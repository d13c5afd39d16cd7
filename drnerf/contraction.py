"""Scene contraction: a field over all of space, for captures without bounds.

A photograph of a garden or a street, or a Mitsuba scene on a floor to the horizon, shows
content at every distance. A box cannot hold it; mip-NeRF 360's answer is to *contract* space:
inside the scene box space is kept as it is, outside it is squeezed into a shell, so the
whole of space fits a bounded grid. With the box's centre c and half-sizes h (per axis), a
point p has box coordinates y = (p - c) / h, and (the L∞ version, which maps the box onto
itself and keeps the grids axis-aligned)

    u = contract(y) = y                           if |y|∞ <= 1
                    = (2 - 1 / |y|∞) y / |y|∞     otherwise,

so u lies in [-2, 2]³: the box fills [-1, 1]³ and the shell 1 < |u|∞ < 2 holds everything
beyond it, infinity on its outer face. The inverse is y = u / (|u|∞ (2 - |u|∞)) in the shell.
The hash grid and the occupancy grid of a contracted field span u ∈ [-2, 2]³.

Samples along a ray o + t d (t in world units, t from ``near`` to a far distance standing in
for infinity) are spaced for that shell: with s ∈ [0, 1] the candidate's place (stratified
like any other sampler's), the first :data:`LINEAR_SHARE` of the candidates are spread evenly
from ``near`` to the ray's exit from the box ``t_mid`` (for a ray that misses the box: its
closest approach to the box's centre), the rest evenly in disparity 1 / t from ``t_mid`` to
``far``:

    t(s) = near + (s / β) (t_mid - near)                              s <= β
    1 / t(s) = 1 / t_mid - ((s - β) / (1 - β)) (1 / t_mid - 1 / far)  s > β

so equal steps of s are about equal steps of u out to infinity. The volume-rendering integral
is the usual one over world distances; the distortion loss (mip-NeRF 360's) measures
intervals in s, as mip-NeRF 360 does, since world distances out to infinity would make it
vanish.

Pure functions: numpy (float64, the reference of the tests) and Dr.Jit (``dr_*``, the same
arithmetic for ``mi.Float`` / ``mi.Point3f``).
"""
from __future__ import annotations

import numpy as np

#: The box fills |u|∞ <= BOX_SCALE of the contracted cube (1: mip-NeRF 360's half of each
#: axis; with k, u = k y inside and u = (2 - (2 - k) / |y|∞) y / |y|∞ outside).
BOX_SCALE = 1.0
#: Share β of the candidates spent between ``near`` and the ray's exit from the box.
LINEAR_SHARE = 0.75
#: The far distance of a contracted field's rays: this many times the box's largest half-size
#: (u is then within 1e-3 of the shell's outer face, |u|∞ = 2).
FAR_FACTOR = 1000.0
#: Contracted points are kept this far inside the outer face |u|∞ = 2 (finite inverse).
EDGE = 1e-6


def contract(y: np.ndarray) -> np.ndarray:
    """u of box coordinates ``y`` (..., 3). Example: y = (3, 0, 0) gives u = (5/3, 0, 0)."""
    k = BOX_SCALE
    y = np.asarray(y, np.float64)
    n = np.max(np.abs(y), axis=-1, keepdims=True)
    safe = np.maximum(n, 1.0)
    return np.where(n <= 1.0, k * y, (2.0 - (2.0 - k) / safe) * y / safe)


def uncontract(u: np.ndarray) -> np.ndarray:
    """y of contracted points ``u`` (..., 3), |u|∞ clipped below 2 - EDGE. Example: u =
    (1.5, 0, 0) gives y = (2, 0, 0)."""
    k = BOX_SCALE
    u = np.asarray(u, np.float64)
    n = np.max(np.abs(u), axis=-1, keepdims=True)
    m = np.minimum(np.maximum(n, k), 2.0 - EDGE)
    scale = np.where(n <= k, 1.0 / k, (2.0 - k) / ((2.0 - m) * np.maximum(n, 1e-30)))
    return u * scale


def t_of_s(s, near, mid, far, beta: float = LINEAR_SHARE):
    """The distance t(s) of the module docstring (numpy, broadcasting)."""
    s, near, mid, far = (np.asarray(v, np.float64) for v in (s, near, mid, far))
    lin = near + (s / beta) * (mid - near)
    w = (s - beta) / (1.0 - beta)
    disp = 1.0 / (1.0 / mid - w * (1.0 / mid - 1.0 / far))
    return np.where(s <= beta, lin, disp)


def s_of_t(t, near, mid, far, beta: float = LINEAR_SHARE):
    """The inverse of :func:`t_of_s`: a distance's place s in [0, 1] along its ray (numpy)."""
    t, near, mid, far = (np.asarray(v, np.float64) for v in (t, near, mid, far))
    lin = beta * (t - near) / (mid - near)
    tail = beta + (1.0 - beta) * (1.0 / mid - 1.0 / np.maximum(t, 1e-30)) / (1.0 / mid - 1.0 / far)
    return np.where(t <= mid, lin, tail)


def ray_mid(o, d, lo, hi, near):
    """t_mid of rays ``o``, unit ``d`` (n, 3) for the box [lo, hi] (numpy): where each ray
    leaves the box, or for a ray that misses it where it passes closest to the box's centre;
    at least ``near`` + 1e-3 of the box's largest half-size."""
    o, d = np.asarray(o, np.float64), np.asarray(d, np.float64)
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / np.where(d == 0, 1e-30, d)
    t0, t1 = (lo - o) * inv, (hi - o) * inv
    t_in = np.max(np.minimum(t0, t1), axis=-1)
    t_out = np.min(np.maximum(t0, t1), axis=-1)
    closest = np.sum((0.5 * (lo + hi) - o) * d, axis=-1)
    mid = np.where((t_out > t_in) & (t_out > near), t_out, closest)
    return np.maximum(mid, np.asarray(near, np.float64) + 1e-3 * float(np.max(hi - lo)) / 2)


def far_distance(lo, hi) -> float:
    """The far distance of a contracted field's rays (:data:`FAR_FACTOR`)."""
    return FAR_FACTOR * float(np.max(np.asarray(hi, np.float64) - np.asarray(lo, np.float64))) / 2


# --------------------------------------------------------------------------------------------
# Dr.Jit
# --------------------------------------------------------------------------------------------

def dr_contract(p, lo, hi):
    """Contracted u (``mi.Point3f``) of world points ``p`` for the box [lo, hi] (3 floats)."""
    import drjit as dr
    import mitsuba as mi

    k = BOX_SCALE
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    c, h = mi.ScalarPoint3f(0.5 * (lo + hi)), mi.ScalarVector3f(0.5 * (hi - lo))
    y = (p - c) / h
    n = dr.maximum(dr.maximum(dr.abs(y.x), dr.abs(y.y)), dr.abs(y.z))
    safe = dr.maximum(n, 1.0)
    scale = dr.select(n <= 1.0, k, (2.0 - (2.0 - k) * dr.rcp(safe)) / safe)
    return mi.Point3f(y * scale)


def dr_uncontract(u, lo, hi):
    """World points (``mi.Point3f``) of contracted ``u`` for the box [lo, hi]."""
    import drjit as dr
    import mitsuba as mi

    k = BOX_SCALE
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    c, h = mi.ScalarPoint3f(0.5 * (lo + hi)), mi.ScalarVector3f(0.5 * (hi - lo))
    n = dr.maximum(dr.maximum(dr.abs(u.x), dr.abs(u.y)), dr.abs(u.z))
    m = dr.minimum(dr.maximum(n, k), 2.0 - EDGE)
    scale = dr.select(n <= k, 1.0 / k, (2.0 - k) / ((2.0 - m) * dr.maximum(n, 1e-30)))
    return mi.Point3f(c + h * (u * scale))


def dr_t_of_s(s, near, mid, far, beta: float = LINEAR_SHARE):
    """:func:`t_of_s` on ``mi.Float`` arrays."""
    import drjit as dr

    lin = dr.fma(s * (1.0 / beta), mid - near, near)
    w = (s - beta) * (1.0 / (1.0 - beta))
    inv_mid = dr.rcp(mid)
    disp = dr.rcp(inv_mid - w * (inv_mid - dr.rcp(far)))
    return dr.select(s <= beta, lin, disp)


def dr_s_of_t(t, near, mid, far, beta: float = LINEAR_SHARE):
    """:func:`s_of_t` on ``mi.Float`` arrays."""
    import drjit as dr

    lin = beta * (t - near) / (mid - near)
    inv_mid = dr.rcp(mid)
    tail = beta + (1.0 - beta) * (inv_mid - dr.rcp(dr.maximum(t, 1e-30))) / (
        inv_mid - dr.rcp(far))
    return dr.select(t <= mid, lin, tail)


def dr_ray_mid(o, d, lo, hi, near):
    """:func:`ray_mid` on ``mi.Point3f`` / ``mi.Vector3f`` / ``mi.Float`` arrays."""
    import drjit as dr
    import mitsuba as mi

    from drnerf.sampling import near_far_from_aabb

    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    t_in, t_out, hit = near_far_from_aabb(o, d, tuple(lo), tuple(hi))
    closest = dr.dot(mi.ScalarPoint3f(0.5 * (lo + hi)) - o, d)
    mid = dr.select(hit & (t_out > near), t_out, closest)
    return dr.maximum(mid, near + 1e-3 * float(np.max(hi - lo)) / 2)
