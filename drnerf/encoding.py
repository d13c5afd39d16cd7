"""Input encodings for coordinate networks: positional, Fourier-feature, spherical harmonics.

Every encoding maps a ``mi.TensorXf`` of shape ``[D, N]`` (one column per point, the layout of
Dr.Jit's tensor-mode ``nn`` modules) to a ``mi.TensorXf`` of shape ``[C, N]``, built lazily
from elementwise maths on the flat row-major storage and one ``dr.concat`` of the feature
rows (measured ~4x faster forward and backward than one gather per output element, whose
reverse mode needs atomics). All are differentiable in forward and reverse mode with respect
to the input.

Helpers :func:`tensor_from_arrays` and :func:`arrays_from_tensor` move between
structure-of-arrays values (``mi.Point3f``, lists of ``mi.Float``) and tensors.

No work happens at import time; the types come from the active variant (``mi.Float``, ...).
"""
from __future__ import annotations

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from drnerf.errors import UserError

# --------------------------------------------------------------------------------------------
# Tensors <-> structure-of-arrays
# --------------------------------------------------------------------------------------------


def tensor_from_arrays(arrays) -> mi.TensorXf:
    """Stack ``D`` flat arrays of width ``N`` as the rows of a ``TensorXf[D, N]``.

    ``arrays``: a list of ``mi.Float`` (all of width N) or any Dr.Jit vector such as
    ``mi.Point3f`` / ``mi.Color3f`` of width N (its components become the rows).
    Differentiable (rows are concatenated lazily).

    Example: ``tensor_from_arrays(mi.Point3f([1, 2], [3, 4], [5, 6]))`` has shape (3, 2)
    and rows ``[1, 2], [3, 4], [5, 6]``.
    """
    rows = [mi.Float(arrays[i]) for i in range(len(arrays))]
    if not rows:
        raise UserError("tensor_from_arrays: got no arrays; pass a list of mi.Float of width N")
    n = max(dr.width(r) for r in rows)
    rows = [r if dr.width(r) == n else dr.zeros(mi.Float, n) + r for r in rows]
    flat = dr.concat(rows) if len(rows) > 1 else rows[0]
    return mi.TensorXf(flat, shape=(len(rows), n))


def arrays_from_tensor(t: mi.TensorXf) -> list:
    """Rows of a ``TensorXf[C, N]`` as a list of ``C`` flat ``mi.Float`` of width N.

    Use ``mi.Point3f(*arrays_from_tensor(t))`` for a 3-row tensor. Differentiable (gathers).
    """
    if len(t.shape) != 2:
        raise UserError(f"arrays_from_tensor: expected a 2-D TensorXf[C, N], got shape {t.shape}")
    c, n = t.shape
    idx = dr.arange(mi.UInt32, n)
    n_op = dr.opaque(mi.UInt32, n)      # opaque: a new batch size does not recompile kernels
    return [dr.gather(mi.Float, t.array, idx + k * n_op) for k in range(c)]


def _check_tensor(x, name: str, rows: int | None = None) -> tuple:
    if not isinstance(x, mi.TensorXf) or len(x.shape) != 2:
        raise UserError(f"{name}: expected a TensorXf[D, N] (use tensor_from_arrays), "
                        f"got {type(x).__name__} with shape {getattr(x, 'shape', None)}")
    if rows is not None and x.shape[0] != rows:
        raise UserError(f"{name}: expected {rows} rows, got shape {x.shape}")
    return x.shape


# --------------------------------------------------------------------------------------------
# Positional encoding (Mildenhall et al. 2020, eq. 4)
# --------------------------------------------------------------------------------------------


def positional_encoding_dim(in_dim: int, n_freqs: int, include_input: bool = True) -> int:
    """Number of rows of :func:`positional_encoding`: ``C = D * (include_input + 2 L)``.

    Example: ``positional_encoding_dim(3, 10) == 63`` (the NeRF position encoding).
    """
    if in_dim < 1 or n_freqs < 0:
        raise UserError(f"positional encoding needs in_dim >= 1 and n_freqs >= 0, "
                        f"got in_dim={in_dim}, n_freqs={n_freqs}")
    return in_dim * (int(bool(include_input)) + 2 * n_freqs)


def positional_encoding(x: mi.TensorXf, n_freqs: int, include_input: bool = True,
                        use_pi: bool = True) -> mi.TensorXf:
    """NeRF positional encoding gamma(p), applied to every coordinate.

    gamma(p) = (p, sin(2^0 pi p), cos(2^0 pi p), ..., sin(2^(L-1) pi p), cos(2^(L-1) pi p))

    Rows of the result: ``x`` (D rows, only if ``include_input``), then for k = 0..L-1 the D rows
    ``sin(2^k pi x)`` followed by the D rows ``cos(2^k pi x)``. ``use_pi=False`` gives the
    original NeRF code's frequencies ``2^k`` (no pi; that code also includes the input).
    ``n_freqs = 0`` returns the identity (a copy of x; needs ``include_input``).

    Args:
        x: ``mi.TensorXf[D, N]``, one point per column.
        n_freqs: L, the number of octaves.
    Returns:
        ``mi.TensorXf[C, N]`` with ``C = D * (include_input + 2 L)``.

    Example (D = 1, L = 2, without the input): gamma(0.25) =
    (sin(pi/4), cos(pi/4), sin(pi/2), cos(pi/2)) = (0.7071, 0.7071, 1.0, 0.0).
    """
    d, n = _check_tensor(x, "positional_encoding")
    c = positional_encoding_dim(d, n_freqs, include_input)
    if c == 0:
        raise UserError("positional_encoding: n_freqs=0 with include_input=False gives no "
                        "features; set n_freqs >= 1 or include_input=True")
    rows = [x.array] if include_input else []
    for k in range(n_freqs):
        f_k = (2.0 ** k) * (math.pi if use_pi else 1.0)
        sin_k, cos_k = dr.sincos(x.array * f_k)      # D rows each (flat, row-major)
        rows += [sin_k, cos_k]
    flat = dr.concat(rows) if len(rows) > 1 else mi.Float(rows[0])
    return mi.TensorXf(flat, shape=(c, n))


# --------------------------------------------------------------------------------------------
# Random Fourier features (Tancik et al. 2020)
# --------------------------------------------------------------------------------------------


def gaussian_fourier_matrix(n_features: int, in_dim: int, scale: float,
                            seed: int = 0) -> np.ndarray:
    """The Gaussian random matrix ``B ~ N(0, scale^2)`` of Tancik et al., shape ``[M, D]`` float64.

    ``scale`` is the paper's sigma (larger: higher frequencies, sharper fits, more noise).
    Deterministic for a given ``seed`` (numpy ``default_rng``).
    """
    if n_features < 1 or in_dim < 1 or not scale > 0:
        raise UserError(f"gaussian_fourier_matrix: need n_features >= 1, in_dim >= 1, scale > 0; "
                        f"got {n_features}, {in_dim}, {scale}")
    return np.random.default_rng(seed).normal(0.0, scale, size=(n_features, in_dim))


def fourier_features(x: mi.TensorXf, B) -> mi.TensorXf:
    """Fourier features gamma(x) = (cos(2 pi B x), sin(2 pi B x)).

    Args:
        x: ``mi.TensorXf[D, N]``.
        B: ``np.ndarray[M, D]`` (e.g. :func:`gaussian_fourier_matrix`; the identity gives
           ``cos(2 pi x), sin(2 pi x)``).
    Returns:
        ``mi.TensorXf[2M, N]``: rows 0..M-1 are ``cos(2 pi (B x)_m)``, rows M..2M-1 the sines.

    Example: B = [[1.0]], x = 0.125 gives (cos(pi/4), sin(pi/4)) = (0.7071, 0.7071).
    """
    B = np.asarray(B, dtype=np.float64)
    d, n = _check_tensor(x, "fourier_features")
    if B.ndim != 2 or B.shape[1] != d:
        raise UserError(f"fourier_features: B must have shape [M, {d}] for x with {d} rows, "
                        f"got {B.shape}")
    x_rows = arrays_from_tensor(x)
    phases = []
    for m in range(B.shape[0]):                  # (2 pi B x)_m = sum_j 2 pi B_mj x_j
        phase = 0.0
        for j in range(d):
            phase = dr.fma(x_rows[j], float(2.0 * math.pi * B[m, j]), phase)
        phases.append(phase)
    sines, cosines = dr.sincos(dr.concat(phases) if len(phases) > 1 else phases[0])
    return mi.TensorXf(dr.concat([cosines, sines]), shape=(2 * B.shape[0], n))


# --------------------------------------------------------------------------------------------
# Real spherical harmonics (the basis and sign convention of instant-NGP / tiny-cuda-nn)
# --------------------------------------------------------------------------------------------


def _sh_rows(x, y, z, degree: int) -> list:
    """Real SH Y_l^m(x, y, z) for l < degree, m = -l..l, as a list of degree**2 arrays.

    Orthonormal on the unit sphere, Condon-Shortley phase (so Y_1^{-1} = -0.4886 y).
    """
    rows = [0.28209479177387814 + 0.0 * x]
    if degree > 1:
        rows += [-0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x]
    if degree > 2:
        xx, yy, zz = x * x, y * y, z * z
        rows += [1.0925484305920792 * x * y, -1.0925484305920792 * y * z,
                 0.94617469575755997 * zz - 0.31539156525251999, -1.0925484305920792 * x * z,
                 0.54627421529603959 * (xx - yy)]
    if degree > 3:
        rows += [0.59004358992664352 * y * (yy - 3.0 * xx),
                 2.8906114426405538 * x * y * z,
                 0.45704579946446572 * y * (1.0 - 5.0 * zz),
                 0.3731763325901154 * z * (5.0 * zz - 3.0),
                 0.45704579946446572 * x * (1.0 - 5.0 * zz),
                 1.4453057213202769 * z * (xx - yy),
                 0.59004358992664352 * x * (3.0 * yy - xx)]
    return rows


def spherical_harmonics(d: mi.TensorXf, degree: int = 4) -> mi.TensorXf:
    """Real spherical harmonics of unit directions, bands l = 0..degree-1.

    Row ``l^2 + l + m`` holds Y_l^m(d) for m = -l..l (instant-NGP's order and signs, with the
    Condon-Shortley phase), e.g. Y_0^0 = 0.2821, (Y_1^-1, Y_1^0, Y_1^1) = 0.4886 (-y, z, -x),
    Y_2^0 = 0.3154 (3 z^2 - 1). Orthonormal: integral over the sphere of Y_a Y_b = delta_ab.
    Directions are used as given (pass unit vectors; instant-NGP's [0, 1] input mapping is
    not applied).

    Args:
        d: ``mi.TensorXf[3, N]`` unit directions (or use ``tensor_from_arrays(mi.Vector3f)``).
        degree: number of bands, 1..4.
    Returns:
        ``mi.TensorXf[degree**2, N]``.

    Example: d = (0, 0, 1), degree 2 gives (0.2821, -0.0, 0.4886, -0.0).
    """
    _, n = _check_tensor(d, "spherical_harmonics", rows=3)
    if degree not in (1, 2, 3, 4):
        raise UserError(f"spherical_harmonics: degree must be 1..4, got {degree}")
    x, y, z = arrays_from_tensor(d)
    return tensor_from_arrays(_sh_rows(x, y, z, degree))

