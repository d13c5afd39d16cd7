"""drnerf fit2d: the 2D neural field, its training loop, its outputs and its CLI errors."""
import json
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from drnerf.cli import main
from drnerf.errors import UserError
from drnerf.fit2d import (Fit2DConfig, Fit2DTrainer, default_image_path, encoding_dim,
                          fit_image, learning_rate_at, pixel_coordinates, psnr, target_from_array)
from drnerf.io import read_exr, read_image, write_exr, write_png
from script_module import load_script


# A 64x64 crop of the bundled image over the radial chirp (ring periods ~9-40 px).
CROP = (slice(109, 173), slice(51, 115))
SMALL = dict(width=32, depth=2, iters=300, batch=1024)


@pytest.fixture(scope="module")
def crop():
    return target_from_array(read_image(default_image_path())[CROP], linear=False)


@pytest.fixture
def small_png(tmp_path):
    path = tmp_path / "small.png"
    write_png(path, read_image(default_image_path())[CROP][::2, ::2])  # 32x32 RGB
    return path


# ------------------------------------------------------------------------------ the bundled image

def test_bundled_image_is_256_rgb_with_detail():
    img = read_image(default_image_path())
    assert img.shape == (256, 256, 3)
    # it is exactly what scripts/make_fit2d_image.py makes
    module = load_script("make_fit2d_image")
    np.testing.assert_array_equal(np.round(module.make_image() * 255), np.round(img * 255))
    # detail: more than 10% of the pixels differ from their right neighbour by > 8/255
    assert np.mean(np.abs(np.diff(img, axis=1)).max(-1) > 8 / 255) > 0.10


# ------------------------------------------------------------------------------ pure pieces

def test_pixel_coordinates_are_centres_with_aspect_kept():
    # 4 wide, 2 high: S = 4, x = (i + 0.5 - 2) / 2, y = (j + 0.5 - 1) / 2
    x = pixel_coordinates(dr.arange(mi.UInt32, 8), 2, 4).numpy()
    assert x.shape == (2, 8)
    np.testing.assert_allclose(x[0], [-0.75, -0.25, 0.25, 0.75] * 2, atol=1e-7)
    np.testing.assert_allclose(x[1], [-0.25] * 4 + [0.25] * 4, atol=1e-7)


def test_encoding_dims():
    assert encoding_dim(Fit2DConfig(n_freqs=6)) == 2 * (1 + 12)
    assert encoding_dim(Fit2DConfig(encoding="fourier", fourier_features=16)) == 32
    assert encoding_dim(Fit2DConfig(encoding="none")) == 2


def test_psnr_hand_value():
    a, b = np.zeros((2, 2, 3)), np.full((2, 2, 3), 0.1)          # MSE 0.01 -> 20 dB
    assert psnr(a, b) == pytest.approx(20.0)
    assert psnr(a, 4 * b, peak=4.0) == pytest.approx(20.0)       # scaled by the peak
    assert psnr(a, a) == math.inf


def test_alpha_on_white_grayscale_and_exr_peak():
    rgba = np.array([[[0.2, 0.4, 1.0, 0.5]]])                     # straight alpha
    np.testing.assert_allclose(target_from_array(rgba, False).pixels[0, 0], [0.6, 0.7, 1.0])
    exr = np.array([[[0.2, 0.4, 3.0, 0.5]], [[2.0, -1.0, 0.0, 1.0]]])  # premultiplied, HDR
    t = target_from_array(exr, True)
    assert t.peak == pytest.approx(3.5)                          # 3.0 + (1 - 0.5)
    np.testing.assert_allclose(t.pixels[0, 0] * 3.5, [0.7, 0.9, 3.5], rtol=1e-6)
    np.testing.assert_allclose(t.pixels[1, 0] * 3.5, [2.0, 0.0, 0.0], atol=1e-6)
    gray = target_from_array(np.full((3, 5), 0.25), False)
    assert gray.shape == (3, 5, 1) and gray.peak == 1.0
    gray_alpha = target_from_array(np.array([[[0.25, 0.5]]]), False)
    np.testing.assert_allclose(gray_alpha.pixels[0, 0], [0.625])


def test_config_validation_and_schedule():
    cfg = Fit2DConfig(iters=300, snapshots=(5, 1, 5), lr=1e-2, lr_decay=0.1)
    assert cfg.snapshot_iters() == (1, 5, 300)
    assert Fit2DConfig(iters=1000).snapshot_iters() == (1, 50, 250, 1000)
    three = Fit2DConfig(iters=3, lr=1e-2, lr_decay=0.1, lr_warmup=0)
    assert [learning_rate_at(three, i) for i in (1, 2, 3)] == pytest.approx(
        [1e-2, 1e-2 * 0.1 ** 0.5, 1e-3])
    ramped = Fit2DConfig(iters=3, lr=1e-2, lr_decay=0.1, lr_warmup=2)   # min(1, it / 2)
    assert [learning_rate_at(ramped, i) for i in (1, 2, 3)] == pytest.approx(
        [5e-3, 1e-2 * 0.1 ** 0.5, 1e-3])
    assert learning_rate_at(cfg, 300) == pytest.approx(1e-3)
    assert learning_rate_at(cfg, 10) == pytest.approx(1e-2 * 0.1 ** (9 / 299) * 10 / 50)
    for bad in [dict(iters=0), dict(width=-1), dict(depth=-2), dict(batch=0),
                dict(n_freqs=-1), dict(encoding="hash"), dict(iters=10, snapshots=(11,)),
                dict(lr=0.0), dict(fourier_scale=-1.0), dict(lr_warmup=-1)]:
        with pytest.raises(UserError):
            Fit2DConfig(**bad)
    with pytest.raises(UserError, match="zero size"):
        target_from_array(np.zeros((0, 4, 3)), False)
    Fit2DConfig(n_freqs=20)                       # the last frequency float32 can hold
    with pytest.raises(UserError, match=r"--frequencies 21: must be in \[0, 20\]"):
        Fit2DConfig(n_freqs=21)


# ------------------------------------------------------------------------------ training

def test_positional_encoding_beats_no_encoding(crop):
    # Measured (llvm_ad_rgb, this crop, 300 steps of 1024 pixels, 2x32 MLP):
    # L = 6 -> 35.6 dB, no encoding -> 20.9 dB.
    pe = fit_image(crop, Fit2DConfig(n_freqs=6, **SMALL))
    plain = fit_image(crop, Fit2DConfig(encoding="none", **SMALL))
    assert pe.psnr > 30.0
    assert plain.psnr < 24.0
    # the PSNR over the whole image agrees with an independent evaluation
    assert pe.psnr == pytest.approx(psnr(pe.reconstruction, crop.pixels), abs=1e-9)
    assert pe.snapshot_psnr[1] < pe.snapshot_psnr[250] < pe.psnr + 1e-9


def test_fourier_features_fit(crop):
    r = fit_image(crop, Fit2DConfig(encoding="fourier", fourier_scale=4.0,
                                    fourier_features=64, **SMALL))
    assert r.psnr > 28.0


def test_same_seed_same_psnr_other_seed_differs(crop):
    cfg = Fit2DConfig(n_freqs=4, width=16, depth=2, iters=60, batch=512)
    a, b = fit_image(crop, cfg), fit_image(crop, cfg)
    c = fit_image(crop, Fit2DConfig(**{**cfg.to_json(), "seed": 1, "snapshots": ()}))
    assert a.psnr == b.psnr
    np.testing.assert_array_equal(a.batch_psnr, b.batch_psnr)
    assert abs(a.psnr - c.psnr) > 1e-4


def test_steady_state_steps_do_not_recompile(crop):
    trainer = Fit2DTrainer(crop, Fit2DConfig(width=16, depth=2, iters=10, batch=256))
    trainer.step(1)
    trainer.step(2)
    with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True):
        dr.kernel_history_clear()
        for it in range(3, 6):
            trainer.step(it)
        jit = [k for k in dr.kernel_history() if k["type"] == dr.KernelType.JIT]
    assert len(jit) >= 3
    assert all(k["cache_hit"] for k in jit), "a training step compiled a new kernel"


# ------------------------------------------------------------------------------ CLI outputs

def test_cli_writes_all_outputs(tmp_path, small_png, capsys):
    out = tmp_path / "run"
    args = ["fit2d", str(small_png), "--out", str(out), "--iters", "40", "--width", "16",
            "--depth", "2", "--batch", "256", "--snapshots", "1,20", "--quiet"]
    assert main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["reconstruction.png", "snapshots.png", "psnr_curve.png", "metrics.json", "config.json"])
    rec = read_image(out / "reconstruction.png")
    assert rec.shape == (32, 32, 3)
    assert read_image(out / "snapshots.png").shape[-1] in (3, 4)
    assert read_image(out / "psnr_curve.png").ndim == 3
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["snapshot_psnr"]) == {"1", "20", "40"}
    assert m["psnr"] == m["snapshot_psnr"]["40"] and m["iterations_per_s"] > 0
    # the PNG holds the reconstruction: its PSNR matches the reported one up to 8-bit rounding
    assert psnr(rec, read_image(small_png)) == pytest.approx(m["psnr"], abs=0.1)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["iters"] == 40 and cfg["snapshots"] == [1, 20, 40]
    assert cfg["encoding"] == "positional" and cfg["n_freqs"] == 6
    assert "PSNR" in capsys.readouterr().out


def test_cli_exr_is_fitted_linear_with_peak(tmp_path):
    g = np.linspace(0.0, 4.0, 16)
    src = tmp_path / "hdr.exr"
    write_exr(src, {"R": np.outer(g, np.ones(16)), "G": np.outer(np.ones(16), g),
                    "B": np.full((16, 16), 0.5)}, half=False)
    out = tmp_path / "run"
    assert main(["fit2d", str(src), "--out", str(out), "--iters", "30", "--width", "16",
                 "--depth", "1", "--batch", "256", "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["colorspace"] == "linear" and m["psnr_peak"] == pytest.approx(4.0)
    rec = read_exr(out / "reconstruction.exr")
    assert sorted(rec) == ["B", "G", "R"] and rec["R"].shape == (16, 16)
    stacked = np.stack([rec["R"], rec["G"], rec["B"]], -1)
    truth = read_image(src)
    assert psnr(stacked, truth, peak=4.0) == pytest.approx(m["psnr"], abs=1e-3)


def test_warm_up_keeps_a_gray_image_from_collapsing_to_a_constant(tmp_path):
    """A smooth 8-bit gray image (the default network, 256 wide): at the full rate from the
    first iteration Adam's first steps threw it into a constant output whose sigmoid is flat
    (PSNR stuck where it was after iteration 2); with the default warm-up it fits."""
    y, x = np.mgrid[0:48, 0:64]
    img = 0.5 + 0.4 * np.sin(x / 7.0) * np.cos(y / 9.0)
    img[10:30, 20:40] = 0.05
    src = tmp_path / "gray.png"
    write_png(src, img[..., None])
    cold, warm = tmp_path / "cold", tmp_path / "warm"
    for out, extra in ((cold, ["--lr-warmup", "0"]), (warm, [])):
        assert main(["fit2d", str(src), "--out", str(out), "--iters", "60", "--quiet",
                     "--eval-every", "10", *extra]) == 0
    m_cold = json.loads((cold / "metrics.json").read_text())
    m_warm = json.loads((warm / "metrics.json").read_text())
    assert m_warm["psnr"] > 25.0, m_warm["psnr"]
    assert m_warm["psnr"] > m_cold["psnr"] + 10.0, (m_cold["psnr"], m_warm["psnr"])


def test_cli_exr_without_colour_channels_says_what_it_fits(tmp_path, capsys):
    """An EXR of depth only (Z) is fitted as gray, and the run says so on the console and
    in metrics.json; with A beside it, A is the alpha (last), not the gray."""
    z = np.outer(np.linspace(1.0, 3.0, 12), np.ones(10))
    src = tmp_path / "depth.exr"
    write_exr(src, {"Z": z}, half=False)
    out = tmp_path / "run"
    assert main(["fit2d", str(src), "--out", str(out), "--iters", "10", "--width", "8",
                 "--depth", "1", "--batch", "64", "--quiet"]) == 0
    note = "the EXR has no R, G, B or Y channel: its channel Z fitted as gray"
    assert f"fit2d: note: {note}" in capsys.readouterr().out.splitlines()
    m = json.loads((out / "metrics.json").read_text())
    assert m["input_notes"] == [note] and m["channels"] == 1
    assert m["psnr_peak"] == pytest.approx(3.0)
    a = np.full((12, 10), 0.5)
    write_exr(src, {"A": a, "Z": z}, half=False)                  # premultiplied gray + alpha
    assert main(["fit2d", str(src), "--out", str(out), "--iters", "10", "--width", "8",
                 "--depth", "1", "--batch", "64", "--quiet"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["input_notes"][0].endswith("its channels Z, A fitted as gray + alpha")
    assert m["psnr_peak"] == pytest.approx(3.5)                   # 3.0 + (1 - 0.5) on white
    capsys.readouterr()
    # an EXR with colour: no note
    write_exr(src, {"R": z, "G": z, "B": z}, half=False)
    assert main(["fit2d", str(src), "--out", str(out), "--iters", "10", "--width", "8",
                 "--depth", "1", "--batch", "64", "--quiet"]) == 0
    assert json.loads((out / "metrics.json").read_text())["input_notes"] == []
    assert "note" not in capsys.readouterr().out


@pytest.mark.parametrize("channels, expect", [(1, 1), (2, 1), (4, 3)])
def test_cli_grayscale_and_alpha(tmp_path, channels, expect):
    img = np.random.default_rng(3).random((12, 10, channels))
    src = tmp_path / "in.png"
    write_png(src, img)
    out = tmp_path / "run"
    assert main(["fit2d", str(src), "--out", str(out), "--iters", "10", "--width", "8",
                 "--depth", "1", "--batch", "64", "--quiet"]) == 0
    assert read_image(out / "reconstruction.png").shape == (12, 10, expect)
    assert json.loads((out / "metrics.json").read_text())["channels"] == expect


# ------------------------------------------------------------------------------ CLI bad input

def _bad_inputs(tmp_path, small_png):
    text = tmp_path / "notes.png"
    text.write_text("this is not an image\n")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    small = ["--width", "8", "--iters", "5"]
    return {
        "missing file": [str(tmp_path / "nope.png")] + small,
        "non-image file": [str(text)] + small,
        "empty file": [str(empty)] + small,
        "unsupported type": [str(tmp_path)] + small,
        "--iters 0": [str(small_png), "--iters", "0"],
        "negative width": [str(small_png), "--width", "-4"],
        "negative batch": [str(small_png), "--batch", "-1", "--iters", "5"],
        "negative depth": [str(small_png), "--depth", "-1", "--iters", "5"],
        "snapshot past the end": [str(small_png), "--iters", "5", "--snapshots", "1,9"],
        "snapshot not a number": [str(small_png), "--iters", "5", "--snapshots", "1,x"],
        "unknown encoding": [str(small_png), "--encoding", "hash", "--iters", "5"],
    }


def test_cli_bad_input_exits_2_with_one_line_and_no_output(tmp_path, small_png, capsys):
    for name, args in _bad_inputs(tmp_path, small_png).items():
        out = tmp_path / f"out_{name.replace(' ', '_')}"
        code = main(["fit2d"] + args + ["--out", str(out), "--quiet"])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2, name
        assert len(err) == 1 and err[0].startswith("drnerf: error:"), (name, err)
        assert not out.exists(), name


def test_cli_out_is_a_file(tmp_path, small_png, capsys):
    out = tmp_path / "file.txt"
    out.write_text("keep me")
    assert main(["fit2d", str(small_png), "--out", str(out), "--iters", "5", "--quiet"]) == 2
    assert out.read_text() == "keep me"
    assert "not a folder" in capsys.readouterr().err
