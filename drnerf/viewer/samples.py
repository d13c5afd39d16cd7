"""The rays of one training batch and the weights of their samples, for drawing.

For rays o, d (numpy ``(R, 3)``), S samples at the bin midpoints of each ray's [near, far]
inside the model's scene bounds, the model's density σ there and the volume-rendering
weights w_i = T_i (1 - exp(-σ_i δ_i)) of :func:`drnerf.render.render_weights_from_density`
(the same integral the renderer uses). Rays, points and segments are in the caller's frame;
a model with a frame (a pose-refined run) samples its rays in the field's, where distances
are s times the caller's, and a model in NDC samples the NDC rays (drawn up to its far depth).
"""
from __future__ import annotations

import numpy as np


def batch_samples(model, o: np.ndarray, d: np.ndarray, n_samples: int = 32) -> dict:
    """``{'segments': (R, 2, 3) float32 (ray from near to far), 'points': (R S, 3) float32,
    'weights': (R S,) float32}``; rays that miss the scene get zero-length segments and zero
    weights."""
    import drjit as dr
    import mitsuba as mi

    from drnerf.render import deltas_from_t, render_weights_from_density
    from drnerf.sampling import near_far
    from drnerf.sampling import stratified_samples

    R, S = len(o), int(n_samples)
    o_mi = mi.Point3f(*[mi.Float(np.ascontiguousarray(o[:, k], np.float32)) for k in range(3)])
    d_mi = mi.Vector3f(*[mi.Float(np.ascontiguousarray(d[:, k], np.float32)) for k in range(3)])
    frame = getattr(model, "frame", None)
    warp = getattr(model, "warp", None)
    with dr.suspend_grad():
        o_f, d_f = (o_mi, d_mi) if frame is None else frame.rays(o_mi, d_mi)
        if warp is not None:                              # sample the NDC rays
            o_f, d_f, _ = warp.rays(o_f, d_f)
        near, far = near_far(o_f, d_f, model.bounds)
        far = dr.minimum(far, near + 1e4)                 # no box and no far plane
        if model.bounds.contract:           # draw out to where the drawn grid cells end
            from drnerf.sampling import near_far_from_aabb

            lo, hi = (np.asarray(v, np.float64) for v in model.bounds.aabb)
            grow = 0.5 * (hi - lo) * (model.CONTRACTED_CELLS_EXTENT - 1.0)
            _, out, _ = near_far_from_aabb(o_f, d_f, tuple(lo - grow), tuple(hi + grow))
            far = dr.maximum(dr.minimum(far, out), near)
        if warp is not None:                              # draw up to the far depth
            zf = 1.0 - 2.0 * warp.near / warp.far
            cut = (zf - o_f.z) / dr.select(d_f.z > 1e-9, d_f.z, 1e-9)
            far = dr.maximum(dr.minimum(far, cut), near)
        t = stratified_samples(near, far, S, None, mode="mid")
        o_np, d_np = np.stack([np.asarray(v.numpy(), np.float64) for v in o_f], 1), \
            np.stack([np.asarray(v.numpy(), np.float64) for v in d_f], 1)
        near_np, far_np, t_np = (np.asarray(v.numpy(), np.float64) for v in (near, far, t))

    def to_caller(q):                                     # field-space points → caller's
        if warp is not None:
            q = warp.inverse_points(q)
        return q if frame is None else frame.inverse().points(q)

    pts = to_caller((o_np[:, None, :] + t_np.reshape(R, S)[..., None] * d_np[:, None, :])
                    .reshape(-1, 3))
    sigma = model.density(pts)
    with dr.suspend_grad():
        w, _, _ = render_weights_from_density(mi.Float(sigma), deltas_from_t(t, far, S), S)
        w_np = np.asarray(w.numpy(), np.float32)
    ends = [to_caller(o_np + x[:, None] * d_np) for x in (near_np, far_np)]
    seg = np.stack(ends, axis=1)
    missed = ~(far_np > near_np)
    seg[missed] = np.repeat(o[missed][:, None, :], 2, axis=1)
    return {"segments": seg.astype(np.float32), "points": pts.astype(np.float32),
            "weights": w_np}
