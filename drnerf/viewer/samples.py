"""The rays of one training batch and the weights of their samples, for drawing.

For rays o, d (numpy ``(R, 3)``), S samples at the bin midpoints of each ray's [near, far]
inside the model's scene bounds, the model's density σ there and the volume-rendering
weights w_i = T_i (1 - exp(-σ_i δ_i)) of :func:`drnerf.render.render_weights_from_density`
(the same integral the renderer uses). Rays, points and segments are in the caller's frame;
a model with a frame (a pose-refined run) samples its rays in the field's, where distances
are s times the caller's.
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
    scale = 1.0 if frame is None else frame.s            # field distance / caller distance
    with dr.suspend_grad():
        o_f, d_f = (o_mi, d_mi) if frame is None else frame.rays(o_mi, d_mi)
        near, far = near_far(o_f, d_f, model.bounds)
        far = dr.minimum(far, near + 1e4)                 # no box and no far plane
        t = stratified_samples(near, far, S, None, mode="mid")
        near_np, far_np, t_np = (v.numpy() / scale for v in (near, far, t))
    pts = (o[:, None, :] + t_np.reshape(R, S)[..., None] * d[:, None, :]).reshape(-1, 3)
    sigma = model.density(pts)
    with dr.suspend_grad():
        w, _, _ = render_weights_from_density(mi.Float(sigma), deltas_from_t(t, far, S), S)
        w_np = np.asarray(w.numpy(), np.float32)
    seg = np.stack([o + near_np[:, None] * d, o + far_np[:, None] * d], axis=1)
    return {"segments": seg.astype(np.float32), "points": pts.astype(np.float32),
            "weights": w_np}
