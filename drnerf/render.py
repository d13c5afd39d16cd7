"""The volume-rendering integral (Mildenhall et al. 2020, eq. 3), in Dr.Jit, differentiable.

Sample layout: flat arrays of width ``R * S``, ray-contiguous, ``index = r * S + i``.
With samples t_0 < ... < t_{S-1} on a ray and the field's sigma_i, c_i at them:

    delta_i = t_{i+1} - t_i          (delta_{S-1} = far - t_{S-1}, or a given large value)
    alpha_i = 1 - exp(-sigma_i delta_i)
    T_i     = exp(-sum_{j<i} sigma_j delta_j)          (exclusive prefix sum, log space)
    w_i     = T_i alpha_i
    C       = sum_i w_i c_i,   depth = sum_i w_i t_i,   opacity = sum_i w_i
    C_bg    = C + (1 - opacity) bg

Worked example (sigma = (0.2, 2.0, 0.1), c = (1.0, 0.5, 0.0), delta = 1): alpha =
(0.1813, 0.8647, 0.0952), T = (1, 0.8187, 0.1108), w = (0.1813, 0.7079, 0.0105),
C = 0.5352.

T is computed as exp of an exclusive ``dr.block_prefix_reduce(Add, ...)``, which is
differentiable in forward and reverse mode (a ``Mul`` prefix reduction is not, in reverse).
:func:`render_rays` is the one per-ray integral used by training, ``drnerf render`` and the
Mitsuba ``nerf`` integrator; the field enters as a callback, so this module imports no network.
"""
from __future__ import annotations

import drjit as dr
import mitsuba as mi

from drnerf.errors import UserError

#: Below this opacity a ray has no depth: :func:`normalized_depth` reports 0.
MIN_OPACITY = 1e-4


def _n_rays(samples, n_samples: int, name: str) -> int:
    width = dr.width(samples)
    if n_samples < 1 or width % n_samples != 0:
        raise UserError(f"{name}: array width {width} is not a multiple of "
                        f"n_samples={n_samples} (layout: R*S, index r*S + i)")
    return width // n_samples


def deltas_from_t(t: mi.Float, far, n_samples: int, last_delta: float | None = None) -> mi.Float:
    """Interval lengths delta_i = t_{i+1} - t_i; the last one is far - t_{S-1}.

    With ``last_delta`` given (e.g. 1e10, as the original NeRF code), delta_{S-1} = last_delta
    instead, so the last sample absorbs all remaining transmittance when its sigma > 0.

    Args:
        t: ``mi.Float[R*S]`` sorted per ray. far: ``mi.Float[R]`` or a float (ignored when
           ``last_delta`` is given). n_samples: S.
    Returns:
        ``mi.Float[R*S]``. Differentiable in t and far.

    Example: t = (2, 3, 5), far 6 gives (1, 2, 1).
    """
    S = n_samples
    n_rays = _n_rays(t, S, "deltas_from_t")
    i = dr.arange(mi.UInt32, n_rays * S)
    last = dr.arange(mi.UInt32, n_rays * S) % S == S - 1
    t_next = dr.gather(mi.Float, t, i + 1, ~last)
    if last_delta is None:
        end = dr.repeat(mi.Float(far) + dr.zeros(mi.Float, n_rays), S)
    else:
        end = t + last_delta
    return dr.select(last, end, t_next) - t


def render_weights_from_density(sigmas: mi.Float, deltas: mi.Float, n_samples: int):
    """Quadrature weights w_i = T_i alpha_i from densities and interval lengths.

    alpha_i = 1 - exp(-sigma_i delta_i), T_i = exp(-sum_{j<i} sigma_j delta_j).

    Args:
        sigmas, deltas: ``mi.Float[R*S]`` (sigma >= 0; the field applies its activation).
    Returns:
        ``(weights, transmittance, alphas)``, each ``mi.Float[R*S]``. Differentiable in both
        modes. A solid wall (sigma_i -> inf) gives w_i = T_i and w_j = 0 behind it.

    Example: sigma = (0.2, 2.0, 0.1), delta = 1: w = (0.1813, 0.7079, 0.0105).
    """
    _n_rays(sigmas, n_samples, "render_weights_from_density")
    tau = sigmas * deltas                                           # optical depth per sample
    transmittance = dr.exp(-dr.block_prefix_reduce(dr.ReduceOp.Add, tau, n_samples))
    alphas = 1.0 - dr.exp(-tau)
    return transmittance * alphas, transmittance, alphas


def accumulate_along_rays(weights: mi.Float, values, n_samples: int):
    """Per-ray weighted sum: sum_i w_i v_i (values None: sum_i w_i, the opacity).

    Args:
        weights: ``mi.Float[R*S]``. values: ``mi.Float`` or ``mi.Color3f`` / any Dr.Jit vector
           of width R*S, or None.
    Returns:
        the same type as values (``mi.Float`` for None), width R.

    Example: w = (0.1813, 0.7079, 0.0105), c = (1.0, 0.5, 0.0) gives 0.5352.
    """
    _n_rays(weights, n_samples, "accumulate_along_rays")
    return dr.block_sum(weights if values is None else weights * values, n_samples)


def distortion_loss(weights: mi.Float, t: mi.Float, deltas: mi.Float, near, far,
                    n_samples: int) -> mi.Float:
    """Per-ray distortion (Barron et al. 2022, mip-NeRF 360, eq. 15) of the weights along
    each ray, in ray-normalised distance s = (t - near) / (far - near):

        L = sum_{i,j} w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 d_i

    with interval i = [s_i, s_i + d_i] (d_i = delta_i / (far - near)) and midpoint
    m_i = s_i + d_i / 2. It is small when a ray's weight sits in one short stretch (a sharp
    surface) and grows with weight spread along the ray (fog, a surface many samples
    thick). The double sum is 2 sum_i w_i (m_i W_i - M_i) with the exclusive prefix sums
    W_i = sum_{j<i} w_j and M_i = sum_{j<i} w_j m_j, so the cost is linear in S.

    Args: weights, t, deltas ``mi.Float[R*S]`` (t sorted per ray), near, far ``mi.Float[R]``
    (or floats), n_samples S. Returns ``mi.Float[R]``; differentiable in both modes.

    Example: one ray over [0, 1] with w = (0.5, 0.5) on intervals [0, 0.5], [0.5, 1]:
    2 * 0.25 * 0.5 + 1/3 * (0.25 * 0.5 + 0.25 * 0.5) = 0.25 + 0.0833 = 0.3333.
    """
    S = n_samples
    n_rays = _n_rays(weights, S, "distortion_loss")
    lo = dr.repeat(mi.Float(near) + dr.zeros(mi.Float, n_rays), S)
    scale = dr.repeat(1.0 / dr.maximum(mi.Float(far) - mi.Float(near), 1e-12)
                      + dr.zeros(mi.Float, n_rays), S)
    d = deltas * scale
    m = dr.fma(t - lo, scale, 0.5 * d)
    w_before = dr.block_prefix_reduce(dr.ReduceOp.Add, weights, S)
    wm_before = dr.block_prefix_reduce(dr.ReduceOp.Add, weights * m, S)
    per_sample = 2.0 * weights * (m * w_before - wm_before) + (1.0 / 3.0) * weights * weights * d
    return dr.block_sum(per_sample, S)


def composite_background(rgb, opacity: mi.Float, bg):
    """Composite over a background: C + (1 - opacity) bg.

    rgb: ``mi.Color3f[R]``; opacity: ``mi.Float[R]``; bg: ``mi.Color3f`` (width 1 or R) or
    3 floats. Example: C = 0.5352, opacity 0.9, bg 1 gives 0.6352.
    """
    if not isinstance(bg, (mi.Color3f, mi.Float)) and not isinstance(bg, (int, float)):
        bg = mi.Color3f(*[float(v) for v in bg])
    return dr.fma(1.0 - opacity, bg, rgb)


def normalized_depth(depth_sum: mi.Float, opacity: mi.Float) -> mi.Float:
    """The depth of the visible surface, z = Σ w_i t_i / Σ w_i, and 0 where the opacity
    Σ w_i is below :data:`MIN_OPACITY` (an empty ray has no surface).

    Example: Σ w t = 0.7290, Σ w = 0.8997 → 0.8103; Σ w = 5e-5 → 0."""
    return dr.select(opacity > MIN_OPACITY, depth_sum / dr.maximum(opacity, MIN_OPACITY), 0.0)


def render_rays(field_fn, o: mi.Point3f, d: mi.Vector3f, t: mi.Float, far, n_samples: int,
                bg=None, last_delta: float | None = None) -> dict:
    """Render R rays through a radiance field with S samples each (the NeRF quadrature).

    x_i = o + t_i d, (sigma_i, c_i) = field_fn(x_i, d), then the module equations.

    Args:
        field_fn: ``(points: mi.Point3f[R*S], dirs: mi.Vector3f[R*S]) -> (sigma: mi.Float[R*S],
            rgb: mi.Color3f[R*S])``.
        o: ``mi.Point3f[R]``; d: ``mi.Vector3f[R]`` (unit, so t is distance); t:
           ``mi.Float[R*S]`` sorted per ray; far: ``mi.Float[R]`` or a float (end of the
           last interval); n_samples: S; bg: ``mi.Color3f`` / 3 floats / None.
        last_delta: see :func:`deltas_from_t`.
    Returns:
        dict with ``rgb`` (``mi.Color3f[R]``, composited over bg if given), ``depth``
        (``mi.Float[R]``, sum w_i t_i, NOT normalized by opacity: an empty ray has depth 0;
        see ``depth_normalized``), ``depth_normalized`` (``mi.Float[R]``,
        :func:`normalized_depth`: the depth of the visible surface), ``opacity``
        (``mi.Float[R]``), ``weights`` and ``deltas`` (``mi.Float[R*S]``).

    Differentiable in both modes through the field's outputs (and so its parameters), t, o, d.
    Forward mode: ``dr.forward(x)`` keeps gradients only at leaves of the graph; ``weights``
    (and ``opacity`` when bg is given) are interior nodes: read them after
    ``dr.set_grad(x, 1); dr.forward_to(out['opacity'])`` or
    ``dr.forward(x, dr.ADFlag.ClearNone)``.

    Example: one ray, sigma = (0.2, 2.0, 0.1), red = (1.0, 0.5, 0.0), t = (0, 1, 2), far 3,
    bg white: rgb.x = 0.5352 + (1 - 0.8997) = 0.6355, opacity 0.8997, depth 0.7290.
    """
    S = n_samples
    n_rays = _n_rays(t, S, "render_rays")
    if dr.width(o) != n_rays and dr.width(o) != 1:
        raise UserError(f"render_rays: {dr.width(o)} ray origins but t holds {n_rays} rays of "
                        f"{S} samples")
    dirs = dr.repeat(d, S) if dr.width(d) != 1 else d + dr.zeros(mi.Vector3f, n_rays * S)
    origins = dr.repeat(o, S) if dr.width(o) != 1 else o + dr.zeros(mi.Point3f, n_rays * S)
    points = dr.fma(dirs, t, origins)
    sigmas, colors = field_fn(mi.Point3f(points), mi.Vector3f(dirs))
    deltas = deltas_from_t(t, far, S, last_delta)
    weights, _, _ = render_weights_from_density(sigmas, deltas, S)
    rgb = accumulate_along_rays(weights, mi.Color3f(colors), S)
    opacity = accumulate_along_rays(weights, None, S)
    depth = accumulate_along_rays(weights, t, S)
    if bg is not None:
        rgb = composite_background(rgb, opacity, bg)
    # separate sums, so that depth and opacity stay leaves of the AD graph (see above)
    depth_normalized = normalized_depth(accumulate_along_rays(weights, t, S),
                                        accumulate_along_rays(weights, None, S))
    return {"rgb": rgb, "depth": depth, "opacity": opacity, "weights": weights,
            "deltas": deltas, "depth_normalized": depth_normalized}
