"""drnerf.metrics against hand values, closed forms, scikit-image and flip-evaluator."""
import math

import flip_evaluator
import numpy as np
import pytest
from skimage.metrics import structural_similarity

from drnerf import metrics as M
from drnerf.errors import UserError


def test_hand_example():
    a = np.array([[[0.0], [1.0]]])
    b = np.array([[[0.0], [0.5]]])
    # e = (0, -0.5): MSE = 0.25 / 2, MAE = 0.5 / 2, PSNR = 10 log10(1 / 0.125) = 10 log10(8)
    assert M.mse(a, b) == 0.125
    assert M.rmse(a, b) == pytest.approx(math.sqrt(0.125))
    assert M.mae(a, b) == 0.25
    assert M.psnr(a, b) == pytest.approx(9.0308998699)
    assert M.psnr(a, b, peak=2.0) == pytest.approx(10 * math.log10(4 / 0.125))
    # relMSE: (0 + 0.25 / (1 + 0.01)) / 2 ; SMAPE: (0 + 0.5 / (1 + 0.5 + 0.01)) / 2
    assert M.relmse(a, b) == pytest.approx(0.25 / 1.01 / 2)
    assert M.smape(a, b) == pytest.approx(0.5 / 1.51 / 2)


def test_identical_images_give_inf_psnr_and_zero_errors(rng):
    a = rng.random((16, 16, 3)).astype(np.float32)
    assert M.psnr(a, a) == math.inf
    for f in (M.mse, M.rmse, M.mae, M.relmse, M.smape):
        assert f(a, a) == 0.0
    assert M.ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    assert M.flip(a, a, hdr=False) == 0.0
    assert M.flip(4 * a, 4 * a, hdr=True) == 0.0


def test_gaussian_noise_on_constant_image_matches_closed_form(rng):
    # b = 0.5 + n, n ~ N(0, s^2), no clipping (0.5 is 10 s from 0 and 1): E[MSE] = s^2,
    # std(MSE) = s^2 sqrt(2 / N); N = 3 * 256^2 -> relative std 0.32 %, tolerance 4 std = 1.3 %.
    s, n = 0.05, 3 * 256 * 256
    a = np.full((256, 256, 3), 0.5)
    b = a + rng.normal(0.0, s, a.shape)
    tol = 4 * math.sqrt(2 / n)
    assert M.mse(a, b) == pytest.approx(s * s, rel=tol)
    assert M.psnr(a, b) == pytest.approx(-10 * math.log10(s * s), abs=10 * math.log10(1 + tol))
    assert M.rmse(a, b) == pytest.approx(s, rel=tol)
    # E|n| = s sqrt(2 / pi); std(|n|) = s sqrt(1 - 2 / pi)
    assert M.mae(a, b) == pytest.approx(s * math.sqrt(2 / math.pi),
                                        rel=4 * math.sqrt((math.pi / 2 - 1) / n))


def test_plus_one_ev_relmse_and_smape_by_hand():
    # b = 2^1 a, so e = a and relMSE terms are a^2 / (a^2 + 0.01):
    #   a = 0.1: 0.01 / 0.02 = 0.5 ; a = 0.5: 0.25 / 0.26 = 0.9615385 ; a = 2: 4 / 4.01 = 0.9975062
    #   mean = (0.5 + 0.9615385 + 0.9975062) / 3 = 0.8196816
    # SMAPE terms |e| / (|a| + |b| + 0.01) = a / (3a + 0.01):
    #   0.1 / 0.31 = 0.3225806 ; 0.5 / 1.51 = 0.3311258 ; 2 / 6.01 = 0.3327787 -> mean 0.3288284
    a = np.array([0.1, 0.5, 2.0]).reshape(1, 3, 1)
    b = M.apply_exposure(a, 1.0)
    np.testing.assert_array_equal(b, 2 * a)
    assert M.relmse(a, b) == pytest.approx(0.8196816, abs=1e-7)
    assert M.smape(a, b) == pytest.approx(0.3288284, abs=1e-7)


def test_mask_selects_pixels(rng):
    a, b = rng.random((8, 9, 3)), rng.random((8, 9, 3))
    mask = np.zeros((8, 9), bool)
    mask[2:5, 3:7] = True
    for f in (M.mse, M.mae, M.relmse, M.smape):
        assert f(a, b, mask) == pytest.approx(f(a[2:5, 3:7], b[2:5, 3:7]), rel=1e-14)
    with pytest.raises(UserError, match="no pixels"):
        M.mse(a, b, np.zeros((8, 9), bool))


def test_ssim_equals_scikit_image(rng):
    a = rng.random((40, 48, 3))
    b = np.clip(a + rng.normal(0, 0.1, a.shape), 0, 1)
    ref = structural_similarity(a, b, data_range=1.0, channel_axis=-1, gaussian_weights=True,
                                sigma=1.5, use_sample_covariance=False)
    assert M.ssim(a, b) == pytest.approx(ref, abs=1e-12)
    ref2 = structural_similarity(3 * a, 3 * b, data_range=3.0, channel_axis=-1,
                                 gaussian_weights=True, sigma=1.5, use_sample_covariance=False)
    assert M.ssim(3 * a, 3 * b, data_range=3.0) == pytest.approx(ref2, abs=1e-12)


def test_ssim_of_two_constant_images_is_the_luminance_term():
    # no variance: SSIM = (2 mu_a mu_b + C1) / (mu_a^2 + mu_b^2 + C1), C1 = (0.01 * 1)^2
    # = (2 * 0.2 * 0.6 + 1e-4) / (0.04 + 0.36 + 1e-4) = 0.2401 / 0.4001
    a, b = np.full((16, 16, 1), 0.2), np.full((16, 16, 1), 0.6)
    assert M.ssim(a, b) == pytest.approx(0.2401 / 0.4001, rel=1e-9)
    with pytest.raises(UserError, match="at least 11x11"):
        M.ssim(a[:8, :8], b[:8, :8])


@pytest.mark.parametrize("hdr", [False, True])
def test_flip_equals_flip_evaluator(rng, hdr):
    a = rng.random((24, 32, 3)).astype(np.float32) * (4 if hdr else 1)
    b = np.clip(a + rng.normal(0, 0.05, a.shape), 0, None if hdr else 1).astype(np.float32)
    fmap, mean, _ = flip_evaluator.evaluate(a, b, "HDR" if hdr else "LDR", applyMagma=False)
    assert M.flip(a, b, hdr=hdr) == pytest.approx(mean, abs=1e-6)
    np.testing.assert_allclose(M.flip_map(a, b, hdr=hdr), fmap[..., 0], atol=1e-7)


def test_flip_gray_and_black_reference(rng):
    g = rng.random((16, 16, 1)).astype(np.float32)
    h = np.clip(g + 0.1, 0, 1)
    _, mean, _ = flip_evaluator.evaluate(np.repeat(g, 3, -1), np.repeat(h, 3, -1), "LDR",
                                         applyMagma=False)
    assert M.flip(g, h, hdr=False) == pytest.approx(mean, abs=1e-6)
    assert M.flip(np.zeros((8, 8, 3)), np.zeros((8, 8, 3)), hdr=True) == 0.0
    with pytest.raises(UserError, match="black"):
        M.flip(np.zeros((8, 8, 3)), np.ones((8, 8, 3)), hdr=True)
    with pytest.raises(UserError, match="1 or 3"):
        M.flip(np.zeros((8, 8, 2)), np.ones((8, 8, 2)), hdr=False)


def test_tonemaps():
    x = np.array([0.0, 0.001, 0.5, 1.0, 8.0])
    np.testing.assert_allclose(M.tonemap(x, "none"), x.astype(np.float32))
    # sRGB: 0.001 -> 12.92e-3 ; 0.5 -> 1.055 * 0.5^(1/2.4) - 0.055 = 0.7353570 ; >= 1 -> 1
    np.testing.assert_allclose(M.tonemap(x, "srgb"), [0, 0.01292, 0.7353570, 1, 1], atol=1e-6)
    # ACES fit at 1: (2.51 + 0.03) / (2.43 + 0.59 + 0.14) = 2.54 / 3.16 = 0.8037975
    assert M.aces_filmic(1.0) == pytest.approx(2.54 / 3.16)
    assert M.aces_filmic(1e6) == 1.0 and M.aces_filmic(-1.0) == 0.0
    with pytest.raises(UserError, match="tone mapping"):
        M.tonemap(x, "reinhard")
