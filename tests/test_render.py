"""Volume rendering: the worked problem-set numbers, a float64 numpy reference, gradients in
both AD modes against central finite differences, and render_rays with analytic fields."""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from drnerf.errors import UserError
from drnerf.render import (accumulate_along_rays, composite_background, deltas_from_t,
                           distortion_loss, render_rays, render_weights_from_density)

# --------------------------------------------------------------------------------------------
# float64 numpy reference
# --------------------------------------------------------------------------------------------


def np_render(sigma, c, t, far, bg=None, last_delta=None):
    """sigma, t [R, S]; c [R, S, 3]; far [R]. Returns dict like render_rays (+ w, T, alpha)."""
    end = far[:, None] if last_delta is None else t[:, -1:] + last_delta
    delta = np.diff(np.concatenate([t, end], axis=1), axis=1)
    tau = sigma * delta
    T = np.exp(-(np.cumsum(tau, axis=1) - tau))
    alpha = 1 - np.exp(-tau)
    w = T * alpha
    rgb = np.sum(w[..., None] * c, axis=1)
    opacity = w.sum(axis=1)
    if bg is not None:
        rgb = rgb + (1 - opacity[:, None]) * np.asarray(bg)
    return {"rgb": rgb, "depth": np.sum(w * t, axis=1), "opacity": opacity, "weights": w,
            "T": T, "alpha": alpha, "delta": delta}


def F32(a):
    return mi.Float(np.asarray(a, dtype=np.float32).ravel())


def C3(a):
    a = np.asarray(a, dtype=np.float32).reshape(-1, 3)
    return mi.Color3f(a[:, 0], a[:, 1], a[:, 2])


def rgb_np(c):
    return np.stack([c.x.numpy(), c.y.numpy(), c.z.numpy()], axis=-1)


def random_problem(rng, R=3, S=5):
    t = np.sort(rng.uniform(1, 4, size=(R, S)), axis=1)
    far = t[:, -1] + rng.uniform(0.2, 1.0, size=R)
    sigma = rng.uniform(0, 2, size=(R, S))
    c = rng.uniform(0, 1, size=(R, S, 3))
    return sigma, c, t, far


# --------------------------------------------------------------------------------------------
# Worked numbers
# --------------------------------------------------------------------------------------------


def test_worked_problem_set_numbers():
    sigma, delta = F32([0.2, 2.0, 0.1]), F32([1, 1, 1])
    w, T, alpha = render_weights_from_density(sigma, delta, 3)
    np.testing.assert_allclose(alpha.numpy(), [0.1813, 0.8647, 0.0952], atol=5e-5)
    np.testing.assert_allclose(T.numpy(), [1.0, 0.8187, 0.1108], atol=5e-5)
    np.testing.assert_allclose(w.numpy(), [0.1813, 0.7079, 0.0105], atol=5e-5)
    C = accumulate_along_rays(w, F32([1.0, 0.5, 0.0]), 3)
    assert C.numpy()[0] == pytest.approx(0.5352, abs=5e-5)


@pytest.mark.parametrize("wall", [1e6, float("inf")])
def test_solid_wall_blocks_what_lies_behind(wall):
    w, T, _ = render_weights_from_density(F32([0.2, wall, 0.1]), F32([1, 1, 1]), 3)
    np.testing.assert_allclose(w.numpy(), [0.181269, 0.818731, 0.0], atol=1e-6)
    assert T.numpy()[2] == 0.0 and np.sum(w.numpy()) == pytest.approx(1.0, abs=1e-6)


def test_deltas_last_interval_to_far_or_large_value():
    t = F32([2, 3, 5, 0, 1, 1.5])
    np.testing.assert_allclose(deltas_from_t(t, F32([6, 4]), 3).numpy(), [1, 2, 1, 1, 0.5, 2.5])
    np.testing.assert_allclose(deltas_from_t(t, 6.0, 3, last_delta=1e10).numpy(),
                               [1, 2, 1e10, 1, 0.5, 1e10], rtol=1e-6)


def test_composite_background():
    out = composite_background(mi.Color3f(0.5352, 0.2, 0.0), mi.Float(0.9), (1.0, 0.0, 0.5))
    np.testing.assert_allclose(rgb_np(out), [[0.6352, 0.2, 0.05]], atol=1e-6)


def test_bad_layout_is_a_user_error():
    with pytest.raises(UserError, match="multiple"):
        render_weights_from_density(F32([1, 2, 3, 4]), F32([1, 1, 1, 1]), 3)


# --------------------------------------------------------------------------------------------
# Against numpy on random inputs
# --------------------------------------------------------------------------------------------


def test_weights_and_accumulation_match_numpy(rng):
    sigma, c, t, far = random_problem(rng, R=4, S=7)
    ref = np_render(sigma, c, t, far, bg=(0.2, 0.4, 1.0))
    delta = deltas_from_t(F32(t), F32(far), 7)
    w, T, alpha = render_weights_from_density(F32(sigma), delta, 7)
    np.testing.assert_allclose(delta.numpy(), ref["delta"].ravel(), atol=1e-5)
    np.testing.assert_allclose(T.numpy(), ref["T"].ravel(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(alpha.numpy(), ref["alpha"].ravel(), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(w.numpy(), ref["weights"].ravel(), rtol=1e-5, atol=1e-6)
    rgb = accumulate_along_rays(w, C3(c), 7)
    opacity = accumulate_along_rays(w, None, 7)
    np.testing.assert_allclose(opacity.numpy(), ref["opacity"], rtol=1e-5)
    out = composite_background(rgb, opacity, (0.2, 0.4, 1.0))
    np.testing.assert_allclose(rgb_np(out), ref["rgb"], rtol=1e-5, atol=1e-6)


def lookup_field(sigma, c):
    """A 'field' that returns fixed per-sample values (to test render_rays' bookkeeping)."""
    def field_fn(points, dirs):
        return F32(sigma), C3(c)
    return field_fn


def test_render_rays_matches_numpy(rng):
    sigma, c, t, far = random_problem(rng, R=5, S=6)
    o, d = mi.Point3f(0, 0, 0), mi.Vector3f(0, 0, 1)
    out = render_rays(lookup_field(sigma, c), o, d, F32(t), F32(far), 6, bg=(1, 1, 1))
    ref = np_render(sigma, c, t, far, bg=(1, 1, 1))
    np.testing.assert_allclose(rgb_np(out["rgb"]), ref["rgb"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out["depth"].numpy(), ref["depth"], rtol=1e-5)
    np.testing.assert_allclose(out["opacity"].numpy(), ref["opacity"], rtol=1e-5)
    np.testing.assert_allclose(out["weights"].numpy(), ref["weights"].ravel(), rtol=1e-5,
                               atol=1e-7)
    np.testing.assert_allclose(out["depth_normalized"].numpy(), ref["depth"] / ref["opacity"],
                               rtol=1e-5)


def test_render_rays_passes_points_and_dirs(rng):
    # the field sees x = o + t d and the ray's own direction, sample-fastest layout
    R, S = 3, 4
    o = rng.normal(size=(R, 3))
    d = rng.normal(size=(R, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = np.sort(rng.uniform(1, 3, size=(R, S)), axis=1)
    seen = {}

    def field_fn(points, dirs):
        seen["p"], seen["d"] = rgb_np(points), rgb_np(dirs)
        return dr.zeros(mi.Float, R * S), dr.zeros(mi.Color3f, R * S)

    render_rays(field_fn, mi.Point3f(*o.T.astype(np.float32)),
                mi.Vector3f(*d.T.astype(np.float32)), F32(t), 4.0, S)
    expected = (o[:, None, :] + t[..., None] * d[:, None, :]).reshape(-1, 3)
    np.testing.assert_allclose(seen["p"], expected, atol=1e-5)
    np.testing.assert_allclose(seen["d"], np.repeat(d, S, axis=0), atol=1e-6)


def test_constant_density_closed_form():
    # constant sigma over [near, far]: opacity = 1 - exp(-sigma (far - near)) exactly, and the
    # quadrature depth approaches the continuous expectation as S grows
    sigma, near, far, S = 0.7, 1.0, 3.0, 64
    t = near + np.arange(S) * (far - near) / S

    def field_fn(points, dirs):
        return dr.full(mi.Float, sigma, dr.width(points)), dr.full(mi.Color3f, 0.25,
                                                                   dr.width(points))

    out = render_rays(field_fn, mi.Point3f(0, 0, 0), mi.Vector3f(1, 0, 0), F32(t), far, S)
    opacity = 1 - np.exp(-sigma * (far - near))
    assert out["opacity"].numpy()[0] == pytest.approx(opacity, rel=1e-5)
    assert out["rgb"].x.numpy()[0] == pytest.approx(0.25 * opacity, rel=1e-5)
    L = far - near   # int_0^L (near + s) sigma e^{-sigma s} ds
    depth = near * opacity + (1 - np.exp(-sigma * L) * (1 + sigma * L)) / sigma
    assert out["depth"].numpy()[0] == pytest.approx(depth, rel=2e-2)


# --------------------------------------------------------------------------------------------
# Gradients: dr.backward and dr.forward against central differences in float64 numpy
# --------------------------------------------------------------------------------------------


def fd_grad(np_loss, x, eps=1e-6):
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = eps
        g[idx] = (np_loss(x + e) - np_loss(x - e)) / (2 * eps)
    return g


def dr_outputs(sigma, c, t, far, S):
    out = render_rays(lookup_field_dr(sigma, c), mi.Point3f(0, 0, 0), mi.Vector3f(0, 0, 1),
                      t, far, S, bg=(0.3, 0.6, 0.9))
    return out


def lookup_field_dr(sigma, c):
    return lambda points, dirs: (sigma, c)


def np_loss_fn(which, sigma, c, t, far, wr, wd):
    def loss(x):
        args = {"sigma": sigma, "c": c, "t": t}
        args[which] = x
        ref = np_render(args["sigma"], args["c"], args["t"], far, bg=(0.3, 0.6, 0.9))
        return np.sum(wr * ref["rgb"]) + np.sum(wd * ref["depth"])
    return loss


@pytest.mark.parametrize("which", ["sigma", "c", "t"])
def test_render_gradients_reverse_mode(rng, which):
    R, S = 2, 4
    sigma, c, t, far = random_problem(rng, R, S)
    wr, wd = rng.normal(size=(R, 3)), rng.normal(size=R)
    s_dr, c_dr, t_dr = F32(sigma), C3(c), F32(t)
    dr.enable_grad(s_dr, c_dr, t_dr)
    out = dr_outputs(s_dr, c_dr, t_dr, F32(far), S)
    loss = dr.sum(dr.sum(out["rgb"] * C3(wr))) + dr.sum(out["depth"] * F32(wd))
    dr.backward(loss)
    grad = {"sigma": dr.grad(s_dr).numpy().reshape(R, S), "t": dr.grad(t_dr).numpy().reshape(R, S),
            "c": rgb_np(dr.grad(c_dr)).reshape(R, S, 3)}[which]
    x = {"sigma": sigma, "c": c, "t": t}[which]
    ref = fd_grad(np_loss_fn(which, sigma, c, t, far, wr, wd), x)
    np.testing.assert_allclose(grad, ref, rtol=2e-3, atol=2e-4)
    assert np.abs(ref).max() > 1e-2                     # the test exercises a real gradient


@pytest.mark.parametrize("which", ["sigma", "c", "t"])
def test_render_gradients_forward_mode(rng, which):
    R, S = 2, 4
    sigma, c, t, far = random_problem(rng, R, S)
    x0 = {"sigma": sigma, "c": c, "t": t}[which]
    v = rng.normal(size=x0.shape) * (0.1 if which == "t" else 1.0)
    s = mi.Float(0.0)
    dr.enable_grad(s)
    args = {"sigma": F32(sigma), "c": C3(c), "t": F32(t)}
    args[which] = (C3(c) + s * C3(v)) if which == "c" else (F32(x0) + s * F32(v))
    out = dr_outputs(args["sigma"], args["c"], args["t"], F32(far), S)
    dr.forward(s)
    got_rgb, got_depth = rgb_np(dr.grad(out["rgb"])), dr.grad(out["depth"]).numpy()
    eps = 1e-6

    def ref_at(h):
        a = {"sigma": sigma, "c": c, "t": t}
        a[which] = x0 + h * v
        return np_render(a["sigma"], a["c"], a["t"], far, bg=(0.3, 0.6, 0.9))

    hi, lo = ref_at(eps), ref_at(-eps)
    np.testing.assert_allclose(got_rgb, (hi["rgb"] - lo["rgb"]) / (2 * eps), rtol=2e-3, atol=2e-4)
    np.testing.assert_allclose(got_depth, (hi["depth"] - lo["depth"]) / (2 * eps),
                               rtol=2e-3, atol=2e-4)


def test_gradients_through_the_field_and_ray_origin(rng):
    # field sigma(x) = a (1 + x_z^2), c(x, d) = (sigmoid(x_x), d_y^2, 0.5); grads w.r.t. the
    # field parameter a (reverse) and a shift of the ray origins (forward)
    R, S = 3, 5
    o = rng.normal(size=(R, 3)) * 0.3
    d = rng.normal(size=(R, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = np.sort(rng.uniform(0.5, 2.5, size=(R, S)), axis=1)
    far, a0, shift = 3.0, 0.8, np.array([0.3, -0.2, 0.5])
    w = rng.normal(size=(R, 3))

    def np_loss(a, o_):
        x = o_[:, None, :] + t[..., None] * d[:, None, :]
        sig = a * (1 + x[..., 2] ** 2)
        col = np.stack([1 / (1 + np.exp(-x[..., 0])), np.broadcast_to(d[:, None, 1] ** 2,
                       (R, S)), np.full((R, S), 0.5)], axis=-1)
        return np.sum(w * np_render(sig, col, t, np.full(R, far))["rgb"])

    def dr_loss(a, o_):
        def field_fn(p, dirs):
            return a * (1 + p.z * p.z), mi.Color3f(dr.rcp(1 + dr.exp(-p.x)), dirs.y * dirs.y, 0.5)
        out = render_rays(field_fn, o_, mi.Vector3f(*d.T.astype(np.float32)), F32(t), far, S)
        return dr.sum(dr.sum(out["rgb"] * C3(w)))

    o_dr = mi.Point3f(*o.T.astype(np.float32))
    a = mi.Float(a0)
    dr.enable_grad(a)
    dr.backward(dr_loss(a, o_dr))
    fd_a = (np_loss(a0 + 1e-6, o) - np_loss(a0 - 1e-6, o)) / 2e-6
    assert dr.grad(a).numpy()[0] == pytest.approx(fd_a, rel=2e-3, abs=1e-4)

    s = mi.Float(0.0)
    dr.enable_grad(s)
    loss = dr_loss(mi.Float(a0), o_dr + s * mi.Vector3f(*[float(v) for v in shift]))
    dr.forward(s)
    fd_s = (np_loss(a0, o + 1e-6 * shift) - np_loss(a0, o - 1e-6 * shift)) / 2e-6
    assert dr.grad(loss).numpy()[0] == pytest.approx(fd_s, rel=2e-3, abs=1e-4)
    assert abs(fd_a) > 1e-2 and abs(fd_s) > 1e-2


def test_forward_mode_reaches_interior_outputs_with_forward_to(rng):
    # opacity and weights are interior nodes when bg is given: dr.forward_to(opacity) or
    # dr.forward(.., ClearNone) keeps their derivatives
    sigma, c, t, far = random_problem(rng, 2, 4)
    s = mi.Float(0.0)
    dr.enable_grad(s)
    out = dr_outputs(F32(sigma) + s, C3(c), F32(t), F32(far), 4)
    dr.set_grad(s, 1.0)
    dr.forward_to(out["opacity"])
    s2 = mi.Float(0.0)
    dr.enable_grad(s2)
    out2 = dr_outputs(F32(sigma) + s2, C3(c), F32(t), F32(far), 4)
    dr.forward(s2, dr.ADFlag.ClearNone)
    eps = 1e-6
    hi, lo = np_render(sigma + eps, c, t, far), np_render(sigma - eps, c, t, far)
    np.testing.assert_allclose(dr.grad(out["opacity"]).numpy(),
                               (hi["opacity"] - lo["opacity"]) / (2 * eps), rtol=2e-3, atol=2e-4)
    np.testing.assert_allclose(dr.grad(out2["weights"]).numpy(),
                               ((hi["weights"] - lo["weights"]) / (2 * eps)).ravel(),
                               rtol=2e-3, atol=2e-4)


def test_float32_self_consistency_finite_differences(rng):
    # FD of the Dr.Jit function itself (float32, eps 1e-3) agrees with its AD
    R, S = 1, 4
    sigma, c, t, far = random_problem(rng, R, S)
    s_dr = F32(sigma)
    dr.enable_grad(s_dr)
    out = dr_outputs(s_dr, C3(c), F32(t), F32(far), S)
    dr.backward(dr.sum(out["rgb"].x))
    g = dr.grad(s_dr).numpy()
    eps = 1e-3
    for i in range(S):
        e = np.zeros(S)
        e[i] = eps
        hi = dr_outputs(F32(sigma + e), C3(c), F32(t), F32(far), S)["rgb"].x.numpy()[0]
        lo = dr_outputs(F32(sigma - e), C3(c), F32(t), F32(far), S)["rgb"].x.numpy()[0]
        assert g[i] == pytest.approx((hi - lo) / (2 * eps), rel=1e-2, abs=1e-3)


# --------------------------------------------------------------------------------------------
# Distortion loss
# --------------------------------------------------------------------------------------------


def np_distortion(w, t, delta, near, far):
    """The double sum of the distortion loss in float64, O(S²) per ray: w, t, delta [R, S]."""
    out = []
    for r in range(w.shape[0]):
        L = far[r] - near[r]
        d = delta[r] / L
        m = (t[r] - near[r]) / L + d / 2
        out.append(np.sum(w[r][:, None] * w[r][None, :] * np.abs(m[:, None] - m[None, :]))
                   + np.sum(w[r] ** 2 * d) / 3)
    return np.array(out)


def test_distortion_worked_values():
    # w = (0.5, 0.5) on [0, 0.5], [0.5, 1]: 2 * 0.25 * 0.5 + (0.125 + 0.125) / 3 = 1/3
    got = distortion_loss(F32([0.5, 0.5]), F32([0.0, 0.5]), F32([0.5, 0.5]), 0.0, 1.0, 2)
    np.testing.assert_allclose(got.numpy(), [1 / 3], rtol=1e-6)
    # the same weights 4x closer together cost 4x less; all weight in one interval of 0.1
    # costs only its own term, 0.1 / 3
    got = distortion_loss(F32([0.5, 0.5, 0.0, 1.0, 0.0, 0.0]),
                          F32([0.0, 0.125, 0.5, 0.2, 0.3, 0.4]),
                          F32([0.125, 0.125, 0.5, 0.1, 0.1, 0.6]), F32([0.0, 0.0]),
                          F32([1.0, 1.0]), 3)
    np.testing.assert_allclose(got.numpy(), [1 / 12, 0.1 / 3], rtol=1e-6)
    # it is measured in ray-normalised distance: scaling [near, far] and t changes nothing
    got = distortion_loss(F32([0.5, 0.5]), F32([2.0, 3.0]), F32([1.0, 1.0]), 2.0, 4.0, 2)
    np.testing.assert_allclose(got.numpy(), [1 / 3], rtol=1e-6)


def test_distortion_matches_numpy(rng):
    sigma, c, t, far = random_problem(rng, R=4, S=9)
    near = t[:, 0] - rng.uniform(0.1, 0.5, size=4)
    ref = np_render(sigma, c, t, far)
    got = distortion_loss(F32(ref["weights"]), F32(t), F32(ref["delta"]), F32(near), F32(far), 9)
    np.testing.assert_allclose(got.numpy(), np_distortion(ref["weights"], t, ref["delta"],
                                                          near, far), rtol=1e-5)


def test_distortion_gradient_through_density(rng):
    """d/dσ of Σ_r a_r L_r, σ → weights → distortion in Dr.Jit reverse mode, against central
    differences of the float64 reference."""
    R, S = 2, 5
    sigma, c, t, far = random_problem(rng, R, S)
    near = t[:, 0] - 0.3
    a = rng.normal(size=R)

    def np_loss(x):
        ref = np_render(x, c, t, far)
        return np.sum(a * np_distortion(ref["weights"], t, ref["delta"], near, far))

    s_dr = F32(sigma)
    dr.enable_grad(s_dr)
    deltas = deltas_from_t(F32(t), F32(far), S)
    w, _, _ = render_weights_from_density(s_dr, deltas, S)
    dr.backward(dr.sum(distortion_loss(w, F32(t), deltas, F32(near), F32(far), S) * F32(a)))
    ref = fd_grad(np_loss, sigma)
    np.testing.assert_allclose(dr.grad(s_dr).numpy().reshape(R, S), ref, rtol=2e-3, atol=2e-5)
    assert np.abs(ref).max() > 1e-2
