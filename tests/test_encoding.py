"""Encodings against hand-worked numbers, float64 numpy references and finite differences."""
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from drnerf.encoding import (arrays_from_tensor, fourier_features, gaussian_fourier_matrix,
                             positional_encoding, positional_encoding_dim, spherical_harmonics,
                             tensor_from_arrays)
from drnerf.errors import UserError

# --------------------------------------------------------------------------------------------
# float64 numpy references (written independently of drnerf)
# --------------------------------------------------------------------------------------------


def np_positional_encoding(x, L, include_input=True, use_pi=True):
    """x: [D, N] -> [D (include_input + 2L), N]."""
    out = [x] if include_input else []
    for k in range(L):
        f = 2.0 ** k * (np.pi if use_pi else 1.0)
        out += [np.sin(f * x), np.cos(f * x)]
    return np.concatenate(out, axis=0)


def np_fourier(x, B):
    proj = 2 * np.pi * B @ x
    return np.concatenate([np.cos(proj), np.sin(proj)], axis=0)


def np_assoc_legendre(l, m, z):
    """P_l^m(z) for m >= 0 with the Condon-Shortley phase (standard recurrences)."""
    pmm = np.ones_like(z)
    somx2 = np.sqrt(np.maximum(1 - z * z, 0))
    for i in range(1, m + 1):
        pmm = -pmm * (2 * i - 1) * somx2
    if l == m:
        return pmm
    pmm1 = z * (2 * m + 1) * pmm
    if l == m + 1:
        return pmm1
    for ll in range(m + 2, l + 1):
        pmm, pmm1 = pmm1, ((2 * ll - 1) * z * pmm1 - (ll + m - 1) * pmm) / (ll - m)
    return pmm1


def np_real_sh(dirs, degree):
    """Real orthonormal SH from the general formula, rows l^2 + l + m; dirs [3, N] unit."""
    x, y, z = dirs
    phi = np.arctan2(y, x)
    rows = []
    for l in range(degree):
        for m in range(-l, l + 1):
            am = abs(m)
            K = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - am)
                          / math.factorial(l + am))
            P = np_assoc_legendre(l, am, z)
            if m == 0:
                rows.append(K * P)
            elif m > 0:
                rows.append(math.sqrt(2) * K * np.cos(m * phi) * P)
            else:
                rows.append(math.sqrt(2) * K * np.sin(am * phi) * P)
    return np.stack(rows)


def random_dirs(rng, n):
    v = rng.normal(size=(3, n))
    return v / np.linalg.norm(v, axis=0)


def T(a):
    return mi.TensorXf(np.asarray(a, dtype=np.float32))


# --------------------------------------------------------------------------------------------
# Gradient helpers: AD (float32) against central differences of the float64 reference
# --------------------------------------------------------------------------------------------


def reverse_grad(dr_fn, x_np, w_np):
    """d/dx sum(w * f(x)) by dr.backward."""
    x = T(x_np)
    dr.enable_grad(x)
    y = dr_fn(x)
    dr.backward(dr.sum(y.array * mi.Float(w_np.ravel().astype(np.float32))))
    return dr.grad(x).numpy()


def forward_grad(dr_fn, x_np, v_np):
    """J v by dr.forward on a scalar s with x = x0 + s v."""
    s = mi.Float(0.0)
    dr.enable_grad(s)
    x = mi.TensorXf(mi.Float(x_np.ravel().astype(np.float32))
                    + s * mi.Float(v_np.ravel().astype(np.float32)), shape=x_np.shape)
    y = dr_fn(x)
    dr.forward(s)
    return dr.grad(y).numpy()


def fd_reverse(np_fn, x, w, eps=1e-6):
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = eps
        g[idx] = (np.sum(w * np_fn(x + e)) - np.sum(w * np_fn(x - e))) / (2 * eps)
    return g


def fd_forward(np_fn, x, v, eps=1e-6):
    return (np_fn(x + eps * v) - np_fn(x - eps * v)) / (2 * eps)


def check_both_modes(dr_fn, np_fn, x, rng, rtol=2e-3, atol=2e-4):
    y_shape = np_fn(x).shape
    w = rng.normal(size=y_shape)
    v = rng.normal(size=x.shape)
    np.testing.assert_allclose(reverse_grad(dr_fn, x, w), fd_reverse(np_fn, x, w),
                               rtol=rtol, atol=atol * max(1.0, np.abs(w).sum()))
    np.testing.assert_allclose(forward_grad(dr_fn, x, v), fd_forward(np_fn, x, v),
                               rtol=rtol, atol=atol * max(1.0, np.abs(v).sum()))


# --------------------------------------------------------------------------------------------
# Positional encoding
# --------------------------------------------------------------------------------------------


def test_gamma_worked_number():
    # gamma(0.25), L = 2: (sin(pi/4), cos(pi/4), sin(pi/2), cos(pi/2)) = (0.7071, 0.7071, 1, 0)
    out = positional_encoding(T([[0.25]]), 2, include_input=False).numpy().ravel()
    np.testing.assert_allclose(out, [0.7071, 0.7071, 1.0, 0.0], atol=1e-4)
    with_input = positional_encoding(T([[0.25]]), 2).numpy().ravel()
    np.testing.assert_allclose(with_input, [0.25, 0.7071, 0.7071, 1.0, 0.0], atol=1e-4)


def test_gamma_without_pi_is_original_nerf_code():
    # the original NeRF code: sin(2^k x), cos(2^k x); x = 1: sin 1, cos 1, sin 2, cos 2
    out = positional_encoding(T([[1.0]]), 2, include_input=True, use_pi=False).numpy().ravel()
    np.testing.assert_allclose(out, [1.0, 0.841471, 0.540302, 0.909297, -0.416147], atol=1e-5)


def test_zero_frequencies_is_identity(rng):
    x = rng.uniform(-1, 1, size=(3, 5))
    np.testing.assert_allclose(positional_encoding(T(x), 0).numpy(), x, rtol=1e-6)
    with pytest.raises(UserError):
        positional_encoding(T(x), 0, include_input=False)


@pytest.mark.parametrize("L", [1, 4])
@pytest.mark.parametrize("include_input", [True, False])
@pytest.mark.parametrize("use_pi", [True, False])
def test_positional_encoding_matches_numpy(rng, L, include_input, use_pi):
    x = rng.uniform(-1, 1, size=(3, 11))
    out = positional_encoding(T(x), L, include_input, use_pi).numpy()
    ref = np_positional_encoding(x, L, include_input, use_pi)
    assert out.shape == ref.shape == (positional_encoding_dim(3, L, include_input), 11)
    np.testing.assert_allclose(out, ref, atol=2e-6 * 2 ** L)


def test_positional_encoding_dim():
    assert positional_encoding_dim(3, 10) == 63
    assert positional_encoding_dim(3, 4) == 27
    assert positional_encoding_dim(2, 6, include_input=False) == 24
    assert positional_encoding_dim(3, 0) == 3


def test_positional_encoding_gradients_both_modes(rng):
    x = rng.uniform(-1, 1, size=(2, 3))
    check_both_modes(lambda t: positional_encoding(t, 3), lambda a: np_positional_encoding(a, 3),
                     x, rng)


def test_positional_encoding_rejects_bad_input():
    with pytest.raises(UserError, match="TensorXf"):
        positional_encoding(mi.Float(1, 2), 2)


# --------------------------------------------------------------------------------------------
# Fourier features
# --------------------------------------------------------------------------------------------


def test_fourier_features_worked_number():
    # B = [[1]], x = 0.125: (cos(pi/4), sin(pi/4))
    out = fourier_features(T([[0.125]]), [[1.0]]).numpy().ravel()
    np.testing.assert_allclose(out, [0.7071068, 0.7071068], atol=1e-6)


def test_fourier_features_matches_numpy(rng):
    B = gaussian_fourier_matrix(8, 2, scale=3.0, seed=1)
    x = rng.uniform(0, 1, size=(2, 13))
    np.testing.assert_allclose(fourier_features(T(x), B).numpy(), np_fourier(x, B), atol=2e-5)


def test_gaussian_fourier_matrix_statistics():
    B = gaussian_fourier_matrix(2000, 2, scale=10.0, seed=3)
    assert B.shape == (2000, 2) and B.dtype == np.float64
    assert abs(B.std() - 10.0) < 0.3 and abs(B.mean()) < 0.5
    np.testing.assert_array_equal(B, gaussian_fourier_matrix(2000, 2, 10.0, seed=3))
    assert not np.allclose(B, gaussian_fourier_matrix(2000, 2, 10.0, seed=4))
    with pytest.raises(UserError):
        gaussian_fourier_matrix(4, 2, scale=0.0)


def test_fourier_features_gradients_both_modes(rng):
    B = gaussian_fourier_matrix(3, 2, scale=1.0, seed=0)
    x = rng.uniform(0, 1, size=(2, 3))
    check_both_modes(lambda t: fourier_features(t, B), lambda a: np_fourier(a, B), x, rng)


def test_fourier_features_shape_error():
    with pytest.raises(UserError, match="shape"):
        fourier_features(T(np.zeros((3, 4))), np.ones((5, 2)))


# --------------------------------------------------------------------------------------------
# Spherical harmonics
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("degree", [1, 2, 3, 4])
def test_spherical_harmonics_match_general_formula(rng, degree):
    d = random_dirs(rng, 20)
    out = spherical_harmonics(T(d), degree).numpy()
    assert out.shape == (degree ** 2, 20)
    np.testing.assert_allclose(out, np_real_sh(d, degree), atol=2e-6)


def test_spherical_harmonics_known_values():
    # +z: only the m = 0 functions survive: Y00, Y10 = sqrt(3/4pi), Y20 = sqrt(5/4pi),
    # Y30 = sqrt(7/4pi)
    out = spherical_harmonics(T([[0.0], [0.0], [1.0]]), 4).numpy().ravel()
    expected = np.zeros(16)
    expected[[0, 2, 6, 12]] = [math.sqrt(1 / (4 * math.pi)), math.sqrt(3 / (4 * math.pi)),
                               math.sqrt(5 / (4 * math.pi)), math.sqrt(7 / (4 * math.pi))]
    np.testing.assert_allclose(out, expected, atol=1e-6)
    # instant-NGP's sign convention: Y_1 = 0.4886 (-y, z, -x)
    out = spherical_harmonics(T([[1.0], [0.0], [0.0]]), 2).numpy().ravel()
    np.testing.assert_allclose(out, [0.2820948, 0.0, 0.0, -0.4886025], atol=1e-6)


def test_spherical_harmonics_orthonormal_by_quadrature():
    # Gauss-Legendre in cos(theta) x uniform phi: exact for the degree-6 products here
    n_theta, n_phi = 8, 16
    z, wz = np.polynomial.legendre.leggauss(n_theta)
    phi = (np.arange(n_phi) + 0.5) * 2 * np.pi / n_phi
    Z, PHI = np.meshgrid(z, phi, indexing="ij")
    r = np.sqrt(1 - Z ** 2)
    d = np.stack([r * np.cos(PHI), r * np.sin(PHI), Z]).reshape(3, -1)
    w = (wz[:, None] * np.full(n_phi, 2 * np.pi / n_phi)[None, :]).ravel()
    Y = spherical_harmonics(T(d), 4).numpy().astype(np.float64)
    gram = (Y * w) @ Y.T
    np.testing.assert_allclose(gram, np.eye(16), atol=1e-5)


def test_spherical_harmonics_gradients_both_modes(rng):
    # The reference is defined on the sphere only (normalized input), so compare the
    # tangential parts: P g with P = I - d d^T (reverse), J v with v tangent (forward).
    d = random_dirs(rng, 2)

    def np_fn(a):
        return np_real_sh(a / np.linalg.norm(a, axis=0), 4)

    def dr_fn(t):
        return spherical_harmonics(t, 4)

    w = rng.normal(size=(16, 2))
    g = reverse_grad(dr_fn, d, w)
    g_tangent = g - np.sum(g * d, axis=0) * d
    np.testing.assert_allclose(g_tangent, fd_reverse(np_fn, d, w), rtol=2e-3, atol=1e-4)
    v = rng.normal(size=d.shape)
    v -= np.sum(v * d, axis=0) * d
    np.testing.assert_allclose(forward_grad(dr_fn, d, v), fd_forward(np_fn, d, v),
                               rtol=2e-3, atol=1e-4)


def test_spherical_harmonics_rejects_bad_degree():
    with pytest.raises(UserError, match="degree"):
        spherical_harmonics(T(np.zeros((3, 2))), 5)
    with pytest.raises(UserError, match="3 rows"):
        spherical_harmonics(T(np.zeros((2, 2))), 2)


# --------------------------------------------------------------------------------------------
# Tensor <-> arrays
# --------------------------------------------------------------------------------------------


def test_tensor_arrays_round_trip_and_gradient():
    p = mi.Point3f([1, 2], [3, 4], [5, 6])
    dr.enable_grad(p)
    t = tensor_from_arrays(p)
    np.testing.assert_array_equal(t.numpy(), [[1, 2], [3, 4], [5, 6]])
    rows = arrays_from_tensor(t)
    assert len(rows) == 3 and all(isinstance(r, mi.Float) for r in rows)
    np.testing.assert_array_equal(rows[2].numpy(), [5, 6])
    dr.backward(dr.sum(rows[0] * 2.0 + rows[2] * rows[2]))
    np.testing.assert_allclose(dr.grad(p.x).numpy(), [2, 2])
    np.testing.assert_allclose(dr.grad(p.y).numpy(), [0, 0])
    np.testing.assert_allclose(dr.grad(p.z).numpy(), [10, 12])
