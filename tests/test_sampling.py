"""Sampling: ray-box bounds, stratified bins, inverse-CDF samples, per-ray merge."""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from drnerf.errors import UserError
from drnerf.sampling import (merge_sorted, merge_sorted_indices, near_far_from_aabb,
                             near_far_planes, sample_pdf, stratified_samples)

# --------------------------------------------------------------------------------------------
# float64 numpy references
# --------------------------------------------------------------------------------------------


def np_slab(o, d, lo, hi):
    """Per-ray (near, far, hit) by clipping the ray against each slab in turn; o, d [R, 3]."""
    near, far, hit = [], [], []
    for oi, di in zip(o, d):
        t0, t1, ok = 0.0, np.inf, True
        for a in range(3):
            if di[a] == 0.0:
                ok &= lo[a] <= oi[a] <= hi[a]
                continue
            ta, tb = sorted(((lo[a] - oi[a]) / di[a], (hi[a] - oi[a]) / di[a]))
            t0, t1 = max(t0, ta), min(t1, tb)
        ok &= t1 > t0
        near.append(t0 if ok else 0.0)
        far.append(t1 if ok else 0.0)
        hit.append(ok)
    return np.array(near), np.array(far), np.array(hit)


def np_inverse_cdf(t, w, far, u, eps):
    """Fine samples per ray [R, F]: bins [t_i, t_{i+1}] (t_S = far), pdf ~ w + eps."""
    out = []
    for ti, wi, fi, ui in zip(t, w, far, u):
        edges = np.append(ti, fi)
        p = np.maximum(wi, 0) + eps
        cdf = np.concatenate([[0.0], np.cumsum(p) / p.sum()])
        out.append(np.interp(ui, cdf, edges))      # piecewise-linear inverse of the CDF
    return np.array(out)


def F32(a):
    return mi.Float(np.asarray(a, dtype=np.float32).ravel())


def P3(a):
    a = np.asarray(a, dtype=np.float32)
    return mi.Point3f(a[:, 0], a[:, 1], a[:, 2])


def V3(a):
    a = np.asarray(a, dtype=np.float32)
    return mi.Vector3f(a[:, 0], a[:, 1], a[:, 2])


# --------------------------------------------------------------------------------------------
# near/far
# --------------------------------------------------------------------------------------------


def test_aabb_worked_examples():
    o = P3([[0, 0, -5], [0, 0, 0], [0, 2, -5], [3, 0, 0], [-3, 0.5, 0]])
    d = V3([[0, 0, 1], [0, 1, 0], [0, 0, 1], [0, 1, 0], [1, 0, 0]])
    near, far, hit = near_far_from_aabb(o, d, (-1, -1, -1), (1, 1, 1))
    np.testing.assert_allclose(near.numpy(), [4, 0, 0, 0, 2])
    np.testing.assert_allclose(far.numpy(), [6, 1, 0, 0, 4])
    assert hit.numpy().tolist() == [True, True, False, False, True]


def test_aabb_matches_numpy_and_lies_on_box(rng):
    lo, hi = np.array([-1.0, -0.5, -2.0]), np.array([1.0, 1.5, 0.5])
    o = rng.uniform(-4, 4, size=(64, 3))
    d = rng.uniform(-1.5, 1.5, size=(64, 3)) - o       # aimed near the box: hits and misses
    d[:4, 0] = 0.0                                    # rays parallel to a slab
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o32, d32 = o.astype(np.float32).astype(np.float64), d.astype(np.float32).astype(np.float64)
    near, far, hit = near_far_from_aabb(P3(o), V3(d), lo, hi)
    rn, rf, rh = np_slab(o32, d32, lo, hi)
    assert 10 < rh.sum() < 60                         # both hits and misses are exercised
    np.testing.assert_array_equal(hit.numpy(), rh)
    np.testing.assert_allclose(near.numpy(), rn, atol=2e-5)
    np.testing.assert_allclose(far.numpy(), rf, atol=2e-5)
    exit_points = o32[rh] + rf[rh, None] * d32[rh]    # the exit point lies on the box surface
    dist_to_face = np.minimum(np.abs(exit_points - lo), np.abs(exit_points - hi)).min(axis=1)
    assert dist_to_face.max() < 1e-4


def test_aabb_min_near_and_planes():
    o, d = P3([[0, 0, 0]]), V3([[0, 0, 1]])
    near, far, hit = near_far_from_aabb(o, d, (-1, -1, -1), (1, 1, 1), min_near=0.25)
    assert near.numpy()[0] == pytest.approx(0.25) and far.numpy()[0] == pytest.approx(1.0)
    n, f = near_far_planes(3, 2.0, 6.0)
    np.testing.assert_array_equal(n.numpy(), [2, 2, 2])
    np.testing.assert_array_equal(f.numpy(), [6, 6, 6])
    with pytest.raises(UserError, match="near"):
        near_far_planes(3, 6.0, 2.0)


# --------------------------------------------------------------------------------------------
# Stratified samples
# --------------------------------------------------------------------------------------------


def test_stratified_bins_worked_example():
    # near 2, far 6, N = 4: bins [2,3], [3,4], [4,5], [5,6]
    near, far = mi.Float(2.0), mi.Float(6.0)
    np.testing.assert_allclose(stratified_samples(near, far, 4, mode="left").numpy(), [2, 3, 4, 5])
    np.testing.assert_allclose(stratified_samples(near, far, 4).numpy(), [2.5, 3.5, 4.5, 5.5])
    u = F32([0.0, 0.25, 0.5, 0.999])
    np.testing.assert_allclose(stratified_samples(near, far, 4, u).numpy(),
                               [2.0, 3.25, 4.5, 5.999], atol=1e-6)
    with pytest.raises(UserError, match="mode"):
        stratified_samples(near, far, 4, mode="right")


def test_stratified_matches_numpy(rng):
    R, S = 5, 7
    near = rng.uniform(0, 2, size=R)
    far = near + rng.uniform(0.5, 3, size=R)
    u = rng.uniform(0, 1, size=(R, S))
    t = stratified_samples(F32(near), F32(far), S, F32(u)).numpy().reshape(R, S)
    k = np.arange(S)
    ref = near[:, None] + (k + u) * (far - near)[:, None] / S
    np.testing.assert_allclose(t, ref, rtol=1e-5, atol=1e-5)
    lo = near[:, None] + k * (far - near)[:, None] / S
    assert np.all(t >= lo - 1e-5) and np.all(t <= lo + (far - near)[:, None] / S + 1e-5)


# --------------------------------------------------------------------------------------------
# Inverse-CDF samples
# --------------------------------------------------------------------------------------------


def test_sample_pdf_delta_weights_stay_in_bin():
    # all the weight in coarse bin [1, 2]: every fine sample lands inside it
    t = F32([0, 1, 2, 3, 0, 1, 2, 3])
    w = F32([0, 1, 0, 0, 0, 0, 0, 1])
    fine = sample_pdf(t, w, 4, 5, 4.0, eps=1e-8).numpy().reshape(2, 5)
    np.testing.assert_allclose(fine[0], [1.1, 1.3, 1.5, 1.7, 1.9], atol=1e-5)
    np.testing.assert_allclose(fine[1], [3.1, 3.3, 3.5, 3.7, 3.9], atol=1e-5)   # last bin to far
    u = F32(np.linspace(0.01, 0.99, 10))
    jittered = sample_pdf(t, w, 4, 5, 4.0, u, eps=1e-8).numpy().reshape(2, 5)
    assert np.all((jittered[0] > 1) & (jittered[0] < 2)) and np.all(np.diff(jittered[0]) > 0)


def test_sample_pdf_uniform_weights_are_stratified():
    t = F32([0, 1, 2, 3])
    fine = sample_pdf(t, F32([1, 1, 1, 1]), 4, 8, 4.0).numpy()
    np.testing.assert_allclose(fine, (np.arange(8) + 0.5) / 2, atol=1e-5)


@pytest.mark.parametrize("jitter", [False, True])
def test_sample_pdf_matches_numpy(rng, jitter):
    R, S, F = 6, 9, 12
    t = np.sort(rng.uniform(1, 5, size=(R, S)), axis=1)
    far = t[:, -1] + rng.uniform(0.1, 1.0, size=R)
    w = rng.exponential(size=(R, S)) * (rng.uniform(size=(R, S)) < 0.6)
    w[0] = 0.0                                        # an empty ray falls back to uniform
    ju = rng.uniform(0, 1, size=(R, F)) if jitter else np.full((R, F), 0.5)
    u = (np.arange(F) + ju) / F
    fine = sample_pdf(F32(t), F32(w), S, F, F32(far), F32(ju) if jitter else None)
    fine = fine.numpy().reshape(R, F)
    ref = np_inverse_cdf(t, w, far, u, eps=1e-5)
    np.testing.assert_allclose(fine, ref, rtol=1e-4, atol=1e-4)
    assert np.all(np.diff(fine, axis=1) >= 0)


# --------------------------------------------------------------------------------------------
# Merge
# --------------------------------------------------------------------------------------------


def test_merge_sorted_worked_example():
    merged = merge_sorted(F32([1, 3, 0, 5]), F32([2, 4, 6, 1, 2, 7]), 2, 3).numpy()
    np.testing.assert_array_equal(merged, [1, 2, 3, 4, 6, 0, 1, 2, 5, 7])


def test_merge_sorted_is_the_sorted_union(rng):
    R, S, F = 7, 5, 11
    tc = np.sort(rng.uniform(0, 1, size=(R, S)), axis=1).astype(np.float32)
    tf = np.sort(rng.uniform(0, 1, size=(R, F)), axis=1).astype(np.float32)
    tf[0, :3] = tc[0, 1]                              # ties with a coarse sample
    tf[0] = np.sort(tf[0])
    merged = merge_sorted(F32(tc), F32(tf), S, F).numpy().reshape(R, S + F)
    np.testing.assert_array_equal(merged, np.sort(np.concatenate([tc, tf], axis=1), axis=1))
    pos_c, pos_f = merge_sorted_indices(F32(tc), F32(tf), S, F)
    assert sorted(np.concatenate([pos_c.numpy(), pos_f.numpy()]).tolist()) == \
        list(range(R * (S + F)))                      # a permutation: nothing lost or doubled


def test_merge_sorted_gradients_follow_values():
    tc, tf = F32([1, 3]), F32([0.5, 2, 4])
    dr.enable_grad(tc, tf)
    merged = merge_sorted(tc, tf, 2, 3)               # merged = (0.5, 1, 2, 3, 4)
    dr.backward(dr.sum(merged * F32([1, 10, 100, 1000, 10000])))
    np.testing.assert_array_equal(dr.grad(tc).numpy(), [10, 1000])
    np.testing.assert_array_equal(dr.grad(tf).numpy(), [1, 100, 10000])


def test_merge_sorted_rejects_bad_widths():
    with pytest.raises(UserError, match="S=2"):
        merge_sorted(F32([1, 2, 3]), F32([1, 2]), 2, 1)
