"""Image error metrics, tone mapping and exposure (numpy in, float out).

Every metric takes the **reference** ``a`` first and the test image ``b`` second, both numpy
arrays of one shape (images ``[H, W, C]``), and an optional pixel mask ``mask`` (bool
``[H, W]``; True = pixel counts). With a mask, the N values averaged are the C channels of the
selected pixels. Arithmetic is float64.

Definitions (sums over the N = pixels x channels values, e = b - a):

    MSE    = (1/N) sum e^2                 RMSE = sqrt(MSE)        MAE = (1/N) sum |e|
    PSNR   = 10 log10(peak^2 / MSE)   (inf when MSE = 0)
    relMSE = (1/N) sum e^2 / (a^2 + eps)             eps = 0.01   (a = reference)
    SMAPE  = (1/N) sum |e| / (|a| + |b| + eps)       eps = 0.01   (in [0, 1))
    SSIM   = Wang et al. 2004: Gaussian window sigma 1.5 (11x11), K1 0.01, K2 0.03,
             population covariances, averaged over channels (scikit-image)
    FLIP   = mean of NVIDIA's FLIP error map (flip-evaluator): LDR-FLIP for display values in
             [0, 1], HDR-FLIP for linear values >= 0.

Example: a = [0, 1], b = [0, 0.5] -> MSE 0.125, MAE 0.25, PSNR (peak 1) = 9.03 dB.
"""
from __future__ import annotations

import math

import numpy as np

from drnerf.errors import UserError

#: Stabilizer of relMSE and SMAPE (the value used by instant-ngp's HDR error metrics).
EPS_RELATIVE = 1e-2
#: Tone-mapping operators accepted by :func:`tonemap`.
TONEMAPS = ("none", "srgb", "aces")
#: SSIM window (Gaussian sigma 1.5 truncated at 3.5 sigma -> 11 x 11 pixels).
SSIM_SIGMA = 1.5
SSIM_MIN_SIZE = 11


# ---------------------------------------------------------------------------- helpers

def _same_shape(a, b) -> tuple:
    """(a, b) as float64 arrays; UserError unless they have the same shape."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape:
        raise UserError(f"images have different shapes {a.shape} and {b.shape}")
    return a, b


def _values(a, b, mask=None):
    """(a, b) as float64 1-D arrays of the compared values; checks shapes."""
    a, b = _same_shape(a, b)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != a.shape[:2]:
            raise UserError(f"mask shape {mask.shape} does not match image {a.shape[:2]}")
        a, b = a[mask], b[mask]
    if a.size == 0:
        raise UserError("no pixels to compare (empty image or everything masked out)")
    return a.ravel(), b.ravel()


def mean_over_mask(error_map, mask=None) -> float:
    """Mean of a per-pixel map [H, W] over ``mask`` (all pixels when None)."""
    if mask is None:
        return float(np.mean(error_map, dtype=np.float64))
    if not np.any(mask):
        raise UserError("no pixels to compare (everything masked out)")
    return float(np.mean(error_map[mask], dtype=np.float64))


# ---------------------------------------------------------------------------- pointwise metrics

def mse(a, b, mask=None) -> float:
    """Mean squared error ``(1/N) sum (b - a)^2``."""
    a, b = _values(a, b, mask)
    return float(np.mean((b - a) ** 2))


def rmse(a, b, mask=None) -> float:
    """Root mean squared error ``sqrt(MSE)``."""
    return math.sqrt(mse(a, b, mask))


def mae(a, b, mask=None) -> float:
    """Mean absolute error ``(1/N) sum |b - a|``."""
    a, b = _values(a, b, mask)
    return float(np.mean(np.abs(b - a)))


def psnr_from_mse(m: float, peak: float = 1.0) -> float:
    """``10 log10(peak^2 / m)``; inf for m = 0. Example: m = 0.01, peak 1 -> 20 dB."""
    if peak <= 0 or not math.isfinite(peak):
        raise UserError(f"PSNR peak must be a positive number, got {peak}")
    return math.inf if m == 0 else 10.0 * math.log10(peak * peak / m)


def psnr(a, b, peak: float = 1.0, mask=None) -> float:
    """Peak signal-to-noise ratio in dB, ``10 log10(peak^2 / MSE)``; inf for identical images."""
    return psnr_from_mse(mse(a, b, mask), peak)


def relmse(a, b, mask=None, eps: float = EPS_RELATIVE) -> float:
    """Relative MSE ``(1/N) sum (b - a)^2 / (a^2 + eps)`` with ``a`` the reference.

    Example: a = 0.5 everywhere, b = 2a (+1 EV): 0.25 / (0.25 + 0.01) = 0.9615.
    """
    a, b = _values(a, b, mask)
    return float(np.mean((b - a) ** 2 / (a * a + eps)))


def smape(a, b, mask=None, eps: float = EPS_RELATIVE) -> float:
    """Symmetric mean absolute percentage error ``(1/N) sum |b - a| / (|a| + |b| + eps)``."""
    a, b = _values(a, b, mask)
    return float(np.mean(np.abs(b - a) / (np.abs(a) + np.abs(b) + eps)))


def abs_error_map(a, b) -> np.ndarray:
    """Per-pixel ``mean_c |b - a|``: float32 [H, W] from images [H, W, C]."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return np.mean(np.abs(b - a), axis=-1).astype(np.float32)


# ---------------------------------------------------------------------------- SSIM

def ssim_map(a, b, data_range: float = 1.0) -> np.ndarray:
    """Per-pixel SSIM averaged over channels, float64 [H, W], from images [H, W, C].

    Uses scikit-image with Wang et al.'s settings (see module docstring); border pixels
    closer than 5 to the edge have no full window (scikit-image excludes them from its mean;
    :func:`ssim` does the same).
    """
    from skimage.metrics import structural_similarity

    a, b = _same_shape(a, b)
    if min(a.shape[:2]) < SSIM_MIN_SIZE:
        raise UserError(f"SSIM needs images of at least {SSIM_MIN_SIZE}x{SSIM_MIN_SIZE} pixels "
                        f"(Gaussian window, sigma 1.5), got {a.shape[1]}x{a.shape[0]}; "
                        "leave SSIM out for smaller images")
    _, S = structural_similarity(a, b, data_range=float(data_range), channel_axis=-1,
                                 gaussian_weights=True, sigma=SSIM_SIGMA,
                                 use_sample_covariance=False, full=True)
    return S.mean(axis=-1)


def ssim(a, b, data_range: float = 1.0, mask=None) -> float:
    """Mean SSIM over pixels with a full window (and in ``mask``); 1 for identical images.

    a, b: images [H, W, C] (C >= 1); data_range: the value range L in C1 = (K1 L)^2.
    Without a mask this equals ``skimage.metrics.structural_similarity(a, b,
    data_range=L, channel_axis=-1, gaussian_weights=True, sigma=1.5,
    use_sample_covariance=False)``.
    """
    S = ssim_map(a, b, data_range)
    pad = (SSIM_MIN_SIZE - 1) // 2
    interior = np.zeros(S.shape, dtype=bool)
    interior[pad:S.shape[0] - pad, pad:S.shape[1] - pad] = True
    if mask is not None:
        interior &= np.asarray(mask, dtype=bool)
    return mean_over_mask(S, interior)


# ---------------------------------------------------------------------------- FLIP

def flip_map(a, b, hdr: bool) -> np.ndarray:
    """NVIDIA FLIP error map float32 [H, W] (reference ``a``, test ``b``).

    a, b: [H, W, 3] or [H, W, 1] (gray, replicated to 3 channels). hdr=False: LDR-FLIP on
    sRGB-encoded display values (clipped to [0, 1]); hdr=True: HDR-FLIP on linear values
    (negatives clipped to 0; exposure range chosen by FLIP from the reference).
    """
    import flip_evaluator

    a = np.asarray(a, dtype=np.float32)
    b = np.asarray(b, dtype=np.float32)
    if a.shape != b.shape:
        raise UserError(f"images have different shapes {a.shape} and {b.shape}")
    if a.ndim != 3 or a.shape[-1] not in (1, 3):
        raise UserError(f"FLIP needs 1 or 3 colour channels, got shape {a.shape} "
                        "(drop flip from --metrics for these channels)")
    if a.shape[-1] == 1:
        a, b = np.repeat(a, 3, axis=-1), np.repeat(b, 3, axis=-1)
    lo, hi = (0.0, np.inf) if hdr else (0.0, 1.0)
    a = np.ascontiguousarray(np.clip(a, lo, hi))
    b = np.ascontiguousarray(np.clip(b, lo, hi))
    if hdr and not np.any(a > 0):
        # flip-evaluator terminates the process for an all-black HDR reference
        if not np.any(b > 0):
            return np.zeros(a.shape[:2], dtype=np.float32)  # both black: identical
        raise UserError("HDR-FLIP needs a reference with some positive pixel; the reference "
                        "is black (use --tonemap srgb for LDR-FLIP, or drop flip)")
    fmap, _, _ = flip_evaluator.evaluate(a, b, "HDR" if hdr else "LDR",
                                         applyMagma=False, computeMeanError=False)
    return np.asarray(fmap, dtype=np.float32).reshape(a.shape[:2])


def flip(a, b, hdr: bool, mask=None) -> float:
    """Mean FLIP error in [0, 1] over ``mask`` (all pixels when None); 0 for identical images."""
    return mean_over_mask(flip_map(a, b, hdr), mask)


# ---------------------------------------------------------------------------- display transforms

def apply_exposure(x, ev: float):
    """Linear values scaled by ``2^ev`` (+1 EV doubles them). x: numpy array, any shape."""
    return np.asarray(x) * np.float32(2.0 ** ev)


def aces_filmic(x):
    """Narkowicz's ACES filmic fit ``x (2.51 x + 0.03) / (x (2.43 x + 0.59) + 0.14)``, in [0, 1].

    x: linear values (negatives clipped to 0), any shape. Example: aces_filmic(1) = 0.8038.
    """
    x = np.maximum(np.asarray(x, dtype=np.float64), 0.0)
    return np.clip(x * (2.51 * x + 0.03) / (x * (2.43 * x + 0.59) + 0.14), 0.0, 1.0)


def tonemap(x, op: str):
    """Linear values to display values.

    op 'none': unchanged; 'srgb': ``clip(srgb_encode(x), 0, 1)``; 'aces':
    ``srgb_encode(aces_filmic(x))``. x: numpy array, any shape; returns float32.
    """
    from drnerf.io import linear_to_srgb

    if op == "none":
        return np.asarray(x, dtype=np.float32)
    if op == "srgb":
        return np.clip(linear_to_srgb(np.asarray(x, dtype=np.float32)), 0.0, 1.0)
    if op == "aces":
        return linear_to_srgb(aces_filmic(x).astype(np.float32))
    raise UserError(f"unknown tone mapping '{op}' (choose one of {', '.join(TONEMAPS)})")


def psnr_clipped(pred, gt, mask=None) -> float:
    """PSNR (peak 1) after clipping both images to [0, 1] (the NeRF evaluation protocol);
    ``mask`` [H, W]: over its pixels only."""
    return psnr(np.clip(pred, 0.0, 1.0), np.clip(gt, 0.0, 1.0), mask=mask)
