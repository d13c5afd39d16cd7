"""``drnerf compare`` through main([...]): numbers against independent computations, exit codes."""
import json
import math

import numpy as np
import pytest

from drnerf.cli import main
from drnerf.io import read_exr, read_image, srgb_to_linear, write_exr, write_png


def _exr(path, img, half=False, **extra):
    """Write img [H, W, 3|4] as R,G,B[,A] plus extra named [H, W] channels."""
    chans = {n: img[..., i] for i, n in enumerate("RGBA"[:img.shape[-1]])}
    write_exr(path, {**chans, **extra}, half=half)
    return path


def _run(capsys, *argv):
    """(exit status, stdout, stderr lines) of ``drnerf compare argv``."""
    status = main(["compare", *map(str, argv)])
    out, err = capsys.readouterr()
    return status, out, [line for line in err.splitlines() if line]


def _json(path):
    return json.loads(path.read_text())


# ----------------------------------------------------------------------------------------- numbers

def test_identical_files_give_inf_psnr_zero_errors_flip_zero(tmp_path, capsys, rng):
    a = _exr(tmp_path / "a.exr", rng.random((16, 16, 3)) * 3)
    status, out, err = _run(capsys, a, a, "--metrics", "psnr,ssim,flip,mse,rmse,mae,relmse,smape",
                            "--json", tmp_path / "r.json")
    assert status == 0 and err == []
    v = _json(tmp_path / "r.json")["pairs"][0]["values"]
    assert v["psnr"] == "inf"  # JSON has no infinity: written as the string "inf"
    assert v["mse"] == v["rmse"] == v["mae"] == v["relmse"] == v["smape"] == 0
    assert v["flip"] == 0 and v["ssim"] == pytest.approx(1.0)
    assert " inf " in out


def test_an_identical_pair_in_a_folder_names_the_others_mean(tmp_path, capsys, rng):
    """One identical pair makes a folder's mean PSNR inf (the mean of per-pair PSNR); a line
    then gives the other pairs' mean and lowest PSNR, by hand: a 0.5 offset is 6.02 dB."""
    img = rng.random((8, 8, 3)) * 0.5
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        _exr(tmp_path / d / "r_0.exr", img)
    _exr(tmp_path / "a" / "r_1.exr", img)
    _exr(tmp_path / "b" / "r_1.exr", img + 0.5)
    status, out, _ = _run(capsys, tmp_path / "a", tmp_path / "b", "--metrics", "psnr")
    assert status == 0
    psnr = 20 * math.log10(1 / 0.5)
    assert (f"note: 1 of 2 exr pair(s) [rgb] are identical (PSNR inf), so their mean is inf; "
            f"the other 1: mean PSNR {psnr:.2f} dB, lowest {psnr:.2f} dB") in out.splitlines()


def test_gaussian_noise_mse_and_psnr_closed_form(tmp_path, capsys, rng):
    # constant 0.5, noise sigma 0.05 in float EXR: E[MSE] = sigma^2 (relative std sqrt(2/N))
    s, h, w = 0.05, 128, 128
    a = np.full((h, w, 3), 0.5)
    b = a + rng.normal(0, s, a.shape)
    _exr(tmp_path / "a.exr", a)
    _exr(tmp_path / "b.exr", b)
    status, _, _ = _run(capsys, tmp_path / "a.exr", tmp_path / "b.exr", "--metrics", "mse,psnr",
                        "--json", tmp_path / "r.json")
    v = _json(tmp_path / "r.json")["pairs"][0]["values"]
    tol = 4 * math.sqrt(2 / a.size)
    assert status == 0
    assert v["mse"] == pytest.approx(s * s, rel=tol)
    assert v["psnr"] == pytest.approx(20 * math.log10(1 / s), abs=10 * math.log10(1 + tol))


def test_plus_one_ev_relmse_by_hand_and_exposure_flag(tmp_path, capsys):
    # A holds 0.1, 0.5, 2.0; B = 2 A (+1 EV). relMSE = mean a^2 / (a^2 + 0.01)
    #   = (0.01/0.02 + 0.25/0.26 + 4/4.01) / 3 = (0.5 + 0.9615385 + 0.9975062) / 3 = 0.8196816
    a = np.repeat(np.array([0.1, 0.5, 2.0]).reshape(1, 3, 1), 3, axis=-1)
    _exr(tmp_path / "a.exr", a)
    _exr(tmp_path / "b.exr", 2 * a)
    _run(capsys, tmp_path / "a.exr", tmp_path / "b.exr", "--metrics", "relmse,mse",
         "--json", tmp_path / "r.json")
    v = _json(tmp_path / "r.json")["pairs"][0]["values"]
    assert v["relmse"] == pytest.approx(0.8196816, abs=1e-6)
    assert v["mse"] == pytest.approx((0.01 + 0.25 + 4) / 3, rel=1e-6)  # e = a
    # --exposure 1 scales both images by 2: MSE x 4, relMSE x 4 / (4a^2+0.01) vs /(a^2+0.01)
    _run(capsys, tmp_path / "a.exr", tmp_path / "b.exr", "--metrics", "relmse,mse",
         "--exposure", "1", "--json", tmp_path / "r2.json")
    v2 = _json(tmp_path / "r2.json")["pairs"][0]["values"]
    assert v2["mse"] == pytest.approx(4 * v["mse"], rel=1e-6)
    assert v2["relmse"] == pytest.approx(np.mean([4 * x * x / (4 * x * x + 0.01)
                                                  for x in (0.1, 0.5, 2.0)]), rel=1e-6)


def test_ldr_pngs_compared_in_srgb_and_mixed_pairs_in_linear(tmp_path, capsys, rng):
    q = np.round(rng.random((12, 12, 3)) * 255) / 255
    r = np.round(np.clip(q + 0.1, 0, 1) * 255) / 255
    write_png(tmp_path / "a.png", q)
    write_png(tmp_path / "b.png", r)
    _run(capsys, tmp_path / "a.png", tmp_path / "b.png", "--metrics", "mse,flip",
         "--json", tmp_path / "l.json")
    p = _json(tmp_path / "l.json")["pairs"][0]
    assert p["space"] == "srgb" and p["flip_mode"] == "LDR"
    assert p["values"]["mse"] == pytest.approx(np.mean((r - q) ** 2), rel=1e-6)
    # an EXR holding the linear decode of b.png compares with a.png in linear space
    _exr(tmp_path / "b.exr", srgb_to_linear(r))
    _run(capsys, tmp_path / "a.png", tmp_path / "b.exr", "--metrics", "mse",
         "--json", tmp_path / "m.json")
    p = _json(tmp_path / "m.json")["pairs"][0]
    assert p["space"] == "linear"
    lin_mse = np.mean((srgb_to_linear(r) - srgb_to_linear(q)) ** 2)
    assert p["values"]["mse"] == pytest.approx(lin_mse, rel=1e-5)
    # --tonemap srgb brings the EXR back to display values: same MSE as the two PNGs
    _run(capsys, tmp_path / "a.png", tmp_path / "b.exr", "--metrics", "mse", "--tonemap", "srgb",
         "--json", tmp_path / "t.json")
    assert _json(tmp_path / "t.json")["pairs"][0]["values"]["mse"] == pytest.approx(
        np.mean((r - q) ** 2), rel=1e-4)


def test_gray_pngs_compare_as_one_channel(tmp_path, capsys):
    write_png(tmp_path / "a.png", np.full((12, 12), 100, np.uint8))
    write_png(tmp_path / "b.png", np.full((12, 12), 110, np.uint8))
    _run(capsys, tmp_path / "a.png", tmp_path / "b.png", "--metrics", "mae,psnr",
         "--json", tmp_path / "r.json")
    p = _json(tmp_path / "r.json")["pairs"][0]
    assert p["channels"] == ["Y"]
    assert p["values"]["mae"] == pytest.approx(10 / 255, rel=1e-6)
    assert p["values"]["psnr"] == pytest.approx(20 * math.log10(25.5), rel=1e-6)  # 255 / 10


def test_flip_and_ssim_through_the_cli_equal_the_libraries(tmp_path, capsys, rng):
    import flip_evaluator
    from skimage.metrics import structural_similarity

    a = rng.random((20, 24, 3)).astype(np.float32) * 2
    b = np.clip(a + rng.normal(0, 0.1, a.shape), 0, None).astype(np.float32)
    _exr(tmp_path / "a.exr", a)
    _exr(tmp_path / "b.exr", b)
    _run(capsys, tmp_path / "a.exr", tmp_path / "b.exr", "--metrics", "flip,ssim", "--peak", "2",
         "--json", tmp_path / "r.json")
    v = _json(tmp_path / "r.json")["pairs"][0]["values"]
    _, flip_ref, _ = flip_evaluator.evaluate(a, b, "HDR", applyMagma=False)
    ssim_ref = structural_similarity(a.astype(np.float64), b.astype(np.float64), data_range=2.0,
                                     channel_axis=-1, gaussian_weights=True, sigma=1.5,
                                     use_sample_covariance=False)
    assert v["flip"] == pytest.approx(flip_ref, abs=1e-6)
    assert v["ssim"] == pytest.approx(ssim_ref, abs=1e-9)


def test_channel_groups_layers_and_depth_names(tmp_path, capsys, rng):
    rgb = rng.random((6, 5, 3))
    za, zb = rng.random((6, 5)) * 4, rng.random((6, 5)) * 4
    write_exr(tmp_path / "a.exr", {"view.R": rgb[..., 0], "view.G": rgb[..., 1],
                                   "view.B": rgb[..., 2], "Z": za}, half=False)
    write_exr(tmp_path / "b.exr", {"view.R": rgb[..., 0] + 0.1, "view.G": rgb[..., 1],
                                   "view.B": rgb[..., 2], "depth": zb}, half=False)
    status, out, _ = _run(capsys, tmp_path / "a.exr", tmp_path / "b.exr", "--channels", "rgb,depth",
                          "--metrics", "mae,psnr", "--json", tmp_path / "r.json")
    rows = {p["group"]: p for p in _json(tmp_path / "r.json")["pairs"]}
    assert status == 0 and "depth" in out
    assert rows["rgb"]["channels"] == ["view.R", "view.G", "view.B"]
    assert rows["rgb"]["values"]["mae"] == pytest.approx(0.1 / 3, rel=1e-5)
    zb32, za32 = zb.astype(np.float32), za.astype(np.float32)
    assert rows["depth"]["channels"] == ["Z"]
    assert rows["depth"]["values"]["mae"] == pytest.approx(np.mean(np.abs(zb32 - za32)), rel=1e-6)
    # data channels: PSNR peak defaults to max |A|
    peak = float(np.max(za32))
    assert rows["depth"]["peak"] == pytest.approx(peak)
    assert rows["depth"]["values"]["psnr"] == pytest.approx(
        10 * math.log10(peak ** 2 / np.mean((zb32 - za32) ** 2.0)), rel=1e-6)


def test_depth_of_a_mitsuba_aov_file_is_its_depth_layer_not_a_normals_z(tmp_path, capsys, rng):
    """Mitsuba's aov integrator (``aovs="depth:depth,normals:sh_normal"``) writes R, G, B,
    depth.T and normals.X/Y/Z: 'depth' is depth.T. A layer's .Z is a depth only when the
    layer is no vector, so a file whose depth layer has another name is an error that lists
    its channels, not the normal's Z compared as depth."""
    rgb, depth, n = rng.random((6, 5, 3)), 1 + 3 * rng.random((6, 5)), rng.random((6, 5, 3))
    planes = {"R": rgb[..., 0], "G": rgb[..., 1], "B": rgb[..., 2], "depth.T": depth,
              "normals.X": n[..., 0], "normals.Y": n[..., 1], "normals.Z": n[..., 2]}
    write_exr(tmp_path / "a.exr", planes, half=False)
    write_exr(tmp_path / "b.exr", {**planes, "depth.T": depth + 0.5}, half=False)
    status, _, _ = _run(capsys, tmp_path / "a.exr", tmp_path / "b.exr", "--channels", "depth",
                        "--metrics", "mae", "--json", tmp_path / "r.json")
    row, = _json(tmp_path / "r.json")["pairs"]
    assert status == 0 and row["channels"] == ["depth.T"]
    assert row["values"]["mae"] == pytest.approx(0.5, rel=1e-6)
    other = {k.replace("depth.T", "dd.T"): v for k, v in planes.items()}
    write_exr(tmp_path / "c.exr", other, half=False)
    status, _, err = _run(capsys, tmp_path / "c.exr", tmp_path / "c.exr", "--channels", "depth")
    assert status == 2 and len(err) == 1
    assert "has no channel(s) for 'depth' (it has: B, G, R, dd.T, normals.X" in err[0]


def test_mask_alpha_ignores_transparent_pixels(tmp_path, capsys, rng):
    a = np.concatenate([rng.random((16, 16, 3)), np.ones((16, 16, 1))], axis=-1)
    a[:, 8:, 3] = 0.0
    b = a.copy()
    b[:, 8:, :3] += 5.0  # big error only where A is transparent
    b[0, 12, 0] = np.nan  # ... and a NaN there: outside the mask, so not counted
    _exr(tmp_path / "a.exr", a)
    _exr(tmp_path / "b.exr", b)
    status, _, err = _run(capsys, tmp_path / "a.exr", tmp_path / "b.exr", "--metrics",
                          "mse,ssim,flip", "--mask", "alpha", "--json", tmp_path / "r.json")
    p = _json(tmp_path / "r.json")["pairs"][0]
    assert status == 0 and err == []
    assert p["values"]["mse"] == 0 and p["pixels"] == 128 and p["excluded"] == 0
    assert p["values"]["flip"] == 0 and p["values"]["ssim"] == pytest.approx(1.0)


def test_nan_pixels_fail_by_default_and_are_excluded_on_request(tmp_path, capsys, rng):
    a = rng.random((8, 8, 3))
    b = a + 0.1
    b[1, 2, 0], b[5, 5, 1] = np.nan, np.inf
    _exr(tmp_path / "a.exr", a)
    _exr(tmp_path / "b.exr", b)
    status, out, err = _run(capsys, tmp_path / "a.exr", tmp_path / "b.exr")
    assert status == 2 and len(err) == 1 and "has 2" in err[0] and "b.exr" in err[0]
    status, _, err = _run(capsys, tmp_path / "a.exr", tmp_path / "b.exr", "--metrics", "mae",
                          "--nan-policy", "exclude", "--json", tmp_path / "r.json")
    assert status == 0 and len(err) == 1 and "warning" in err[0] and "2 pixel(s) excluded" in err[0]
    p = _json(tmp_path / "r.json")["pairs"][0]
    assert p["excluded"] == 2 and p["pixels"] == 62
    assert p["values"]["mae"] == pytest.approx(0.1, rel=1e-5)


# ----------------------------------------------------------------------- folders, heatmaps, exit 1

def test_folders_pair_by_stem_mean_row_unpaired_and_heatmaps(tmp_path, capsys, rng):
    (tmp_path / "A" / "sub").mkdir(parents=True)
    (tmp_path / "B" / "sub").mkdir(parents=True)
    imgs = [np.round(rng.random((12, 12, 3)) * 255) / 255 for _ in range(2)]
    write_png(tmp_path / "A" / "r_0.png", imgs[0])
    write_png(tmp_path / "A" / "sub" / "r_1.png", imgs[1])
    write_png(tmp_path / "A" / "only_a.png", imgs[1])
    _exr(tmp_path / "B" / "r_0.exr", srgb_to_linear(imgs[0]))  # equal up to float32 rounding
    _exr(tmp_path / "B" / "sub" / "r_1.exr", srgb_to_linear(imgs[1]) * 1.5)
    status, out, err = _run(capsys, tmp_path / "A", tmp_path / "B", "--pair-by-stem",
                            "--metrics", "mse,psnr", "--heatmap", tmp_path / "maps",
                            "--json", tmp_path / "r.json")
    assert status == 0
    assert err == ["drnerf: warning: unpaired: only in A: only_a.png"]
    doc = _json(tmp_path / "r.json")
    mses = [p["values"]["mse"] for p in doc["pairs"]]
    lin1 = srgb_to_linear(imgs[1])
    assert mses[0] == pytest.approx(0, abs=1e-12)
    assert mses[1] == pytest.approx(np.mean((0.5 * lin1) ** 2), rel=1e-5)
    [mean] = doc["means"]  # both pairs are PNG (A) with EXR (B): one kind, one mean row
    assert (mean["group"], mean["kind"], mean["space"], mean["pairs"]) == \
        ("rgb", "exr+png", "linear", 2)
    assert mean["values"]["mse"] == pytest.approx(np.mean(mses))
    psnrs = [p["values"]["psnr"] for p in doc["pairs"]]
    assert psnrs[0] > 100
    assert mean["values"]["psnr"] == pytest.approx(np.mean(psnrs))  # mean of per-pair PSNR
    assert doc["unpaired"] == {"only_in_a": ["only_a.png"], "only_in_b": []}
    assert out.splitlines()[-1].split()[:3] == ["mean", "exr+png", "rgb"]
    for name in ("r_0.png", "sub/r_1.png"):
        heat = read_image(tmp_path / "maps" / name)
        assert heat.ndim == 3 and heat.shape[0] > 100  # a rendered figure, not the 12x12 map
    # without --pair-by-stem nothing pairs up: one clear error
    status, _, err = _run(capsys, tmp_path / "A", tmp_path / "B")
    assert status == 2 and len(err) == 1 and "--pair-by-stem" in err[0]


def test_single_pair_heatmap_file(tmp_path, capsys, rng):
    a = rng.random((16, 20, 3))
    _exr(tmp_path / "a.exr", a)
    _exr(tmp_path / "b.exr", a * 0.9)
    status, _, _ = _run(capsys, tmp_path / "a.exr", tmp_path / "b.exr", "--metrics", "mae",
                        "--heatmap", tmp_path / "heat.png")
    assert status == 0 and read_image(tmp_path / "heat.png").shape[-1] in (3, 4)


def test_thresholds_exit_1_and_name_the_failure(tmp_path, capsys, rng):
    a = np.full((16, 16, 3), 0.5)
    _exr(tmp_path / "a.exr", a)
    _exr(tmp_path / "b.exr", a + 0.01)  # MSE 1e-4 -> PSNR 40 dB
    args = (tmp_path / "a.exr", tmp_path / "b.exr", "--metrics", "psnr")
    assert _run(capsys, *args, "--fail-below-psnr", "39.9")[0] == 0
    status, out, err = _run(capsys, *args, "--fail-below-psnr", "40.1")
    assert status == 1 and len(err) == 1 and "b.exr" in err[0] and "PSNR 40.00 dB < 40.1" in err[0]
    status, out, err = _run(capsys, *args, "--fail-above-flip", "0.0")  # adds flip to metrics
    assert status == 1 and "FLIP" in err[0] and "flip" in out


# ---------------------------------------------------------------------- round trip through Mitsuba

def test_mitsuba_render_half_exr_round_trip(tmp_path, capsys):
    import mitsuba as mi

    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "path", "max_depth": 3},
        "sensor": {"type": "perspective", "fov": 40,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 4], target=[0, 0, 0],
                                                              up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 32, "height": 32, "pixel_format": "rgb"},
                   "sampler": {"type": "independent", "sample_count": 16}},
        "sphere": {"type": "sphere",
                   "bsdf": {"type": "diffuse",
                            "reflectance": {"type": "rgb", "value": [0.8, 0.3, 0.2]}}},
        "light": {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}}})
    img = np.array(mi.render(scene, seed=0), dtype=np.float32)  # [32, 32, 3] linear
    assert img.shape == (32, 32, 3) and img.min() > 0.01
    _exr(tmp_path / "float.exr", img, half=False)
    _exr(tmp_path / "half.exr", img, half=True)
    h = read_exr(tmp_path / "half.exr")["R"]
    # half has an 11-bit significand: round-to-nearest relative error <= 2^-11
    assert np.max(np.abs(h - img[..., 0]) / img[..., 0]) <= 2.0 ** -11
    status, _, _ = _run(capsys, tmp_path / "float.exr", tmp_path / "half.exr",
                        "--metrics", "mse,relmse,psnr,flip", "--json", tmp_path / "r.json")
    v = _json(tmp_path / "r.json")["pairs"][0]["values"]
    e = img.astype(np.float16).astype(np.float64) - img
    assert status == 0
    assert v["mse"] == pytest.approx(np.mean(e ** 2), rel=1e-9)
    # |e| <= 2^-11 a  =>  relMSE = mean e^2 / (a^2 + 0.01) < 2^-22
    assert 0 < v["relmse"] < 2.0 ** -22
    assert v["psnr"] > 20 * math.log10(2 ** 11 / img.max())  # error <= 2^-11 max value
    assert v["flip"] < 1e-3


# ----------------------------------------------------------------------------------------- alpha

def _rgba_png_and_composite(tmp_path, rng):
    """A: 12x12 RGBA PNG (straight alpha), columns 0-5 opaque, 6-7 alpha 128/255, 8-11
    transparent with black RGB under them (what a transparent ground-truth PNG stores).
    Returns (A's stored RGB, A's alpha, A composited over white: c a + (1 - a))."""
    c = np.round(rng.random((12, 12, 3)) * 255) / 255
    a = np.ones((12, 12))
    a[:, 6:8], a[:, 8:] = 128 / 255, 0.0
    c[:, 8:] = 0.0
    write_png(tmp_path / "a.png", np.concatenate([c, a[..., None]], axis=-1))
    return c, a, c * a[..., None] + (1 - a[..., None])


def test_rgba_png_vs_rgb_png_is_composited_over_the_background(tmp_path, capsys, rng):
    c, a, on_white = _rgba_png_and_composite(tmp_path, rng)
    b = np.round(np.clip(on_white + 10 / 255, 0, 1) * 255) / 255   # B: a render on white
    write_png(tmp_path / "b.png", b)
    status, out, _ = _run(capsys, tmp_path / "a.png", tmp_path / "b.png", "--metrics", "mse,psnr",
                          "--json", tmp_path / "r.json")
    p = _json(tmp_path / "r.json")["pairs"][0]
    assert status == 0 and p["space"] == "srgb" and p["kind"] == "png"
    assert p["alpha"] == {"mode": "composite", "has_alpha": ["a"], "bg": [1.0, 1.0, 1.0],
                          "in": "srgb"}
    assert p["values"]["mse"] == pytest.approx(np.mean((b - on_white) ** 2), rel=1e-5)
    # the transparent columns are white on both sides: the error is ~10/255 everywhere it is
    # not clipped, not the ~1 that the black RGB under A's transparent pixels would give
    assert p["values"]["psnr"] > 25
    assert np.mean((b - c) ** 2) > 0.25       # comparing the stored RGB: under 6 dB
    assert "alpha: 1 png pair(s) [rgb]: A has alpha, B has none: A composited over white" in out
    # --bg black: c a + 0 (1 - a); the same B now differs by ~1 in the transparent columns
    _run(capsys, tmp_path / "a.png", tmp_path / "b.png", "--metrics", "mse", "--bg", "black",
         "--json", tmp_path / "k.json")
    p = _json(tmp_path / "k.json")["pairs"][0]
    assert p["alpha"]["bg"] == [0.0, 0.0, 0.0]
    assert p["values"]["mse"] == pytest.approx(np.mean((b - c * a[..., None]) ** 2), rel=1e-5)
    # the other way round (B has alpha) and a grey --bg R,G,B: B composited, said so
    write_png(tmp_path / "g.png", c * a[..., None] + 0.5 * (1 - a[..., None]))
    status, out, _ = _run(capsys, tmp_path / "g.png", tmp_path / "a.png", "--metrics", "mse",
                          "--bg", "0.5,0.5,0.5", "--json", tmp_path / "g.json")
    p = _json(tmp_path / "g.json")["pairs"][0]
    assert p["alpha"]["has_alpha"] == ["b"] and "B has alpha, A has none" in out
    assert p["values"]["mse"] < (0.5 / 255) ** 2     # equal up to 8-bit rounding of g.png


def test_straight_alpha_png_against_premultiplied_exr(tmp_path, capsys, rng):
    """The same RGBA pixels as a straight-alpha sRGB PNG (c, a) and a premultiplied linear EXR
    (p = lin(c) a, A = a) agree in both alpha modes; an EXR that stored straight colour
    instead (lin(c)) differs, when composited, by exactly lin(c) (1 - a)."""
    c = np.round(rng.random((12, 12, 3)) * 255) / 255
    a = np.round(rng.random((12, 12)) * 255) / 255
    write_png(tmp_path / "s.png", np.concatenate([c, a[..., None]], axis=-1))
    lin = srgb_to_linear(c)
    _exr(tmp_path / "p.exr", np.concatenate([lin * a[..., None], a[..., None]], axis=-1))
    _exr(tmp_path / "wrong.exr", np.concatenate([lin, a[..., None]], axis=-1))
    for mode in ("composite", "premultiplied"):
        _run(capsys, tmp_path / "s.png", tmp_path / "p.exr", "--metrics", "mse", "--alpha", mode,
             "--json", tmp_path / "r.json")
        p = _json(tmp_path / "r.json")["pairs"][0]
        assert p["kind"] == "exr+png" and p["space"] == "linear"
        assert p["alpha"]["mode"] == mode and p["alpha"]["in"] == "linear"
        assert p["values"]["mse"] < 1e-12                 # float32 rounding only
    _run(capsys, tmp_path / "s.png", tmp_path / "wrong.exr", "--metrics", "mse",
         "--json", tmp_path / "w.json")
    mse = _json(tmp_path / "w.json")["pairs"][0]["values"]["mse"]
    assert mse == pytest.approx(np.mean((lin * (1 - a[..., None])) ** 2), rel=1e-5)


def test_both_rgba_pngs_premultiplied_or_composited(tmp_path, capsys, rng):
    """Two RGBA PNGs with one alpha and different colours: premultiplied, the error is
    (c_b - c_a) a, so colour under alpha 0 does not count; composited over white the same
    (the (1 - a) bg terms cancel)."""
    ca, cb = (np.round(rng.random((12, 12, 3)) * 255) / 255 for _ in range(2))
    a = np.round(rng.random((12, 12)) * 255) / 255
    a[:, :4] = 0.0
    write_png(tmp_path / "a.png", np.concatenate([ca, a[..., None]], axis=-1))
    write_png(tmp_path / "b.png", np.concatenate([cb, a[..., None]], axis=-1))
    expected = np.mean(((cb - ca) * a[..., None]) ** 2)
    for mode in ("premultiplied", "composite"):
        status, out, _ = _run(capsys, tmp_path / "a.png", tmp_path / "b.png", "--metrics", "mse",
                              "--alpha", mode, "--json", tmp_path / "r.json")
        p = _json(tmp_path / "r.json")["pairs"][0]
        assert status == 0 and p["alpha"]["mode"] == mode and p["alpha"]["in"] == "srgb"
        assert p["values"]["mse"] == pytest.approx(expected, rel=1e-5)
        assert "both have alpha" in out


# ------------------------------------------------------------------- mixed folders, stems, groups

def _mixed_folders(tmp_path, rng):
    """A: ground truth r_k.png (RGBA, transparent right half) + r_k.exr (premultiplied RGBA).
    B: renders r_k.png (RGB on white, +0.04 on the object) + r_k.exr (premultiplied, x1.1),
    plus an opacity/ folder only in B. Returns the expected per-pair MSEs {name: mse}."""
    for d in ("A", "B/opacity"):
        (tmp_path / d).mkdir(parents=True)
    expected = {}
    for k in range(2):
        c = np.round(rng.random((12, 12, 3)) * 200) / 255
        a = np.ones((12, 12, 1))
        a[:, 6:] = 0.0
        write_png(tmp_path / "A" / f"r_{k}.png", np.concatenate([c * a, a], axis=-1))
        render = np.round((c * a + (1 - a) + 0.04 * a) * 255) / 255
        write_png(tmp_path / "B" / f"r_{k}.png", render)
        expected[f"r_{k}.png"] = np.mean((render - (c * a + 1 - a)) ** 2)
        lin = srgb_to_linear(c) * a
        _exr(tmp_path / "A" / f"r_{k}.exr", np.concatenate([lin, a], axis=-1))
        _exr(tmp_path / "B" / f"r_{k}.exr", np.concatenate([1.1 * lin, a], axis=-1))
        expected[f"r_{k}.exr"] = np.mean((0.1 * lin) ** 2)   # the 1 - a terms cancel
        write_png(tmp_path / "B" / "opacity" / f"r_{k}.png", a[..., 0])
    return expected


def test_mixed_folder_means_and_thresholds_per_kind(tmp_path, capsys, rng):
    expected = _mixed_folders(tmp_path, rng)
    status, out, err = _run(capsys, tmp_path / "A", tmp_path / "B", "--metrics", "mse,psnr",
                            "--json", tmp_path / "r.json", "--heatmap", tmp_path / "maps")
    doc = _json(tmp_path / "r.json")
    assert status == 0
    # r_0.png and r_0.exr share a stem: their maps are told apart by type
    assert sorted(p.name for p in (tmp_path / "maps").iterdir()) == [
        "r_0_exr.png", "r_0_png.png", "r_1_exr.png", "r_1_png.png"]
    # drnerf render's opacity/ folder, which A lacks, is one line (the JSON lists its files)
    assert err == ["drnerf: warning: unpaired: only in B: opacity/ (2 images; A has no such "
                   "folder)"]
    pairs = {p["name"]: p for p in doc["pairs"]}
    assert sorted(pairs) == ["r_0.exr", "r_0.png", "r_1.exr", "r_1.png"]
    for name, mse in expected.items():
        assert pairs[name]["values"]["mse"] == pytest.approx(mse, rel=1e-4)
    means = {m["kind"]: m for m in doc["means"]}
    assert sorted(means) == ["exr", "png"]                 # never one mean over both
    for kind, space in (("exr", "linear"), ("png", "srgb")):
        psnrs = [pairs[f"r_{k}.{kind}"]["values"]["psnr"] for k in range(2)]
        assert means[kind]["space"] == space and means[kind]["pairs"] == 2
        assert means[kind]["values"]["psnr"] == pytest.approx(np.mean(psnrs))
    mean_lines = [line.split()[:4] for line in out.splitlines() if line.startswith("mean")]
    assert mean_lines == [["mean", "exr", "rgb", "linear"], ["mean", "png", "rgb", "srgb"]]
    # thresholds per kind: between the two kinds' PSNRs, only the named kind fails
    png_psnr = max(pairs[f"r_{k}.png"]["values"]["psnr"] for k in range(2))
    exr_psnr = min(pairs[f"r_{k}.exr"]["values"]["psnr"] for k in range(2))
    assert png_psnr + 1 < exr_psnr
    x = (png_psnr + exr_psnr) / 2
    status, _, err = _run(capsys, tmp_path / "A", tmp_path / "B", "--metrics", "psnr",
                          "--fail-below-psnr", f"png={x}", "--json", tmp_path / "t.json")
    fails = [e for e in err if "threshold failed" in e]
    assert status == 1 and len(fails) == 2 and all("png]" in e for e in fails)
    assert _json(tmp_path / "t.json")["thresholds"]["fail_below_psnr"] == {"png": x}
    assert _run(capsys, tmp_path / "A", tmp_path / "B", "--metrics", "psnr",
                "--fail-below-psnr", f"exr={x}")[0] == 0
    status, _, err = _run(capsys, tmp_path / "A", tmp_path / "B", "--fail-below-psnr", f"{x}")
    assert status == 1 and sum("threshold failed" in e for e in err) == 2   # '*': every kind
    status, _, err = _run(capsys, tmp_path / "A", tmp_path / "B", "--fail-below-psnr", "jpg=20")
    assert status == 2 and "no pair of kind jpg" in err[-1]


def test_depth_of_a_folder_compares_the_pairs_that_have_it(tmp_path, capsys, rng):
    """A dataset split beside a render (PNG + EXR per view) and ``--channels rgb,depth``: the
    EXR pairs get a depth row with its MAE by hand, the PNG pairs (no depth) their colour row
    and one warning line for all of them; a folder with no depth at all is one error line."""
    for d in ("A", "B"):
        (tmp_path / d).mkdir()
    mae = []
    for k in range(2):
        img = rng.random((8, 8, 3)).astype(np.float32)
        z = 2.0 + rng.random((8, 8)).astype(np.float32)
        for d, dz in (("A", 0.0), ("B", 0.1 * (k + 1))):
            write_png(tmp_path / d / f"r_{k}.png", img)
            zd = z + dz
            if d == "A":
                zd[:2] = 0.0           # the ground truth's sky: no depth there, B has 50
            else:
                zd[:2] = 50.0
            _exr(tmp_path / d / f"r_{k}.exr", img, Z=zd)
        mae.append(0.1 * (k + 1))
    status, out, err = _run(capsys, tmp_path / "A", tmp_path / "B", "--channels", "rgb,depth",
                            "--metrics", "mae", "--json", tmp_path / "r.json")
    assert status == 0
    assert err == ["drnerf: warning: 'depth' left out of 2 pair(s) whose files have no such "
                   "channel (PNG; e.g. r_0.png)"]
    doc = _json(tmp_path / "r.json")
    assert doc["left_out"] == [{"name": "r_0.png", "group": "depth"},
                               {"name": "r_1.png", "group": "depth"}]
    assert {p["pixels"] for p in doc["pairs"] if p["group"] == "depth"} == {48}   # 64 - 16
    rows = {(p["name"], p["group"]): p["values"]["mae"] for p in doc["pairs"]}
    assert sorted(rows) == [("r_0.exr", "depth"), ("r_0.exr", "rgb"), ("r_0.png", "rgb"),
                            ("r_1.exr", "depth"), ("r_1.exr", "rgb"), ("r_1.png", "rgb")]
    for k in range(2):
        assert rows[f"r_{k}.exr", "depth"] == pytest.approx(mae[k], rel=1e-4)
        assert rows[f"r_{k}.png", "rgb"] == 0.0
    # a threshold that would check nothing: PNG pairs whose every group was left out, or
    # FLIP (colour only) on depth
    for flag in (["--fail-below-psnr", "png=99"], ["--fail-above-flip", "0.01"]):
        status, _, err = _run(capsys, tmp_path / "A", tmp_path / "B", "--channels", "depth",
                              "--metrics", "psnr,flip", *flag)
        assert status == 2 and len(err) == 2 and "value to check" in err[-1], err
    status, _, err = _run(capsys, tmp_path / "A", tmp_path / "B", "--channels", "depth,Z",
                          "--metrics", "mae")
    assert status == 2 and "names the group(s) depth twice" in err[-1]
    for f in (tmp_path / "A").glob("*.exr"):
        f.unlink()
    for f in (tmp_path / "B").glob("*.exr"):
        f.unlink()
    status, _, err = _run(capsys, tmp_path / "A", tmp_path / "B", "--channels", "depth")
    assert status == 2 and len(err) == 1
    assert "no pair of files has channel(s) for 'depth'" in err[0]


def test_thresholds_per_channel_group_and_kind(tmp_path, capsys, rng):
    """EXR colour and depth compared at once: a threshold per group, per kind and group, the
    most specific key winning; a key that names no kind and no group is one error line."""
    for d in ("A", "B"):
        (tmp_path / d).mkdir()
    img = rng.random((16, 16, 3)).astype(np.float32)
    z = 2.0 + rng.random((16, 16)).astype(np.float32)
    for k in range(2):
        noise = 0.01 * (k + 1)
        _exr(tmp_path / "A" / f"r_{k}.exr", img, Z=z)
        _exr(tmp_path / "B" / f"r_{k}.exr", img + noise, Z=z + 0.001 * (k + 1))
    # by hand: rgb PSNR = -10 log10(noise^2) (peak 1); depth PSNR with peak max |A|
    rgb = [-10 * math.log10((0.01 * (k + 1)) ** 2) for k in range(2)]      # 40.0, 33.98
    dep = [10 * math.log10(float(z.max()) ** 2 / (0.001 * (k + 1)) ** 2) for k in range(2)]
    assert max(rgb) < min(dep)
    base = (tmp_path / "A", tmp_path / "B", "--channels", "rgb,depth", "--metrics", "psnr")
    # one number for every group: the colour rows fail at 45, the depth rows do not
    status, _, err = _run(capsys, *base, "--fail-below-psnr", "45")
    fails = [e for e in err if "threshold failed" in e]
    assert status == 1 and len(fails) == 2 and all("[rgb, exr]" in e for e in fails)
    # per group: colour at 30 holds, depth above its larger PSNR fails both depth rows
    status, _, err = _run(capsys, *base, "--fail-below-psnr", f"rgb=30,depth={max(dep) + 1}")
    fails = [e for e in err if "threshold failed" in e]
    assert status == 1 and len(fails) == 2 and all("[depth, exr]" in e for e in fails)
    # between the two colour PSNRs: only r_1 (more noise) fails
    x = (rgb[0] + rgb[1]) / 2
    status, _, err = _run(capsys, *base, "--fail-below-psnr", f"rgb={x}")
    fails = [e for e in err if "threshold failed" in e]
    assert status == 1 and fails == [f"drnerf: threshold failed: r_1.exr [rgb, exr]: PSNR "
                                     f"{rgb[1]:.2f} dB < {x:g}"]
    # the most specific key wins: exr:depth over depth over exr over '*'
    assert _run(capsys, *base, "--fail-below-psnr", f"99,exr=30,Z={max(dep) + 1},"
                f"exr:depth={min(dep) - 1}")[0] == 0
    status, _, err = _run(capsys, *base, "--fail-below-psnr", f"exr=99,depth={min(dep) - 1}")
    fails = [e for e in err if "threshold failed" in e]
    assert status == 1 and len(fails) == 2 and all("[rgb, exr]" in e for e in fails)
    # a key naming nothing compared, or a group whose rows have no value to check
    status, _, err = _run(capsys, *base, "--fail-below-psnr", "normals=30")
    assert status == 2 and len(err) == 1
    assert "no pair of kind normals here and no channel group normals" in err[0]
    status, _, err = _run(capsys, *base, "--fail-below-psnr", "png:rgb=30")
    assert status == 2 and "no pair of kind png here" in err[0]
    status, _, err = _run(capsys, *base, "--fail-below-psnr", "exr:a=30")
    assert status == 2 and "no channel group a in --channels" in err[0]
    status, _, err = _run(capsys, *base, "--metrics", "psnr,flip", "--fail-above-flip",
                          "depth=0.1")
    assert status == 2 and "in channel group depth has a FLIP value to check" in err[-1]


def test_folders_that_pair_by_no_path_say_how_they_would_pair(tmp_path, capsys, rng):
    """A capture's JPEGs against a render's PNG + EXR per view: no relative path pairs, and
    --pair-by-stem would refuse (two types on one side, none shared), so the line names
    --prefer; PNGs against EXRs of the same names name --pair-by-stem; folders whose names
    never meet name neither."""
    img = rng.random((8, 8, 3)).astype(np.float32)
    for d in ("jpg", "render", "png", "exr", "other"):
        (tmp_path / d).mkdir()
    for k in range(2):
        import imageio.v3 as iio
        iio.imwrite(tmp_path / "jpg" / f"r_{k}.jpg", (img * 255).astype(np.uint8))
        write_png(tmp_path / "render" / f"r_{k}.png", img)
        _exr(tmp_path / "render" / f"r_{k}.exr", img)
        write_png(tmp_path / "png" / f"r_{k}.png", img)
        _exr(tmp_path / "exr" / f"r_{k}.exr", img)
        write_png(tmp_path / "other" / f"v_{k}.png", img)
    cases = (("jpg", "render", "they share names, not types: pair them by name with --prefer"),
             ("png", "exr", "they share names: pair them by name with --pair-by-stem"))
    for a, b, words in cases:
        status, _, err = _run(capsys, tmp_path / a, tmp_path / b)
        assert status == 2 and len(err) == 1 and words in err[0], err
    status, _, err = _run(capsys, tmp_path / "png", tmp_path / "other")
    assert status == 2 and "no files pair up" in err[0] and "pair them" not in err[0]
    status, _, err = _run(capsys, tmp_path / "jpg", tmp_path / "render", "--prefer", "png",
                          "--metrics", "psnr")
    assert status == 0


def test_pair_by_stem_with_both_types_on_a_side(tmp_path, capsys, rng):
    expected = _mixed_folders(tmp_path, rng)
    (tmp_path / "B" / "r_1.png").unlink()                  # B: r_1 only as EXR
    status, _, err = _run(capsys, tmp_path / "A", tmp_path / "B", "--pair-by-stem",
                          "--metrics", "mse", "--json", tmp_path / "r.json")
    doc = _json(tmp_path / "r.json")
    got = [(p["name"], p["a"].rsplit("/", 1)[-1]) for p in doc["pairs"]]
    assert status == 0
    # like with like; A's r_1.png has no PNG partner and is not paired with B's EXR
    assert got == [("r_0.exr", "r_0.exr"), ("r_0.png", "r_0.png"), ("r_1.exr", "r_1.exr")]
    assert doc["unpaired"]["only_in_a"] == ["r_1.png"]
    assert doc["pairs"][1]["values"]["mse"] == pytest.approx(expected["r_0.png"], rel=1e-4)
    # --prefer png: one pair per stem, PNG where a side has one (r_1: A's PNG with B's EXR)
    _run(capsys, tmp_path / "A", tmp_path / "B", "--prefer", "png", "--metrics", "mse",
         "--json", tmp_path / "p.json")
    doc = _json(tmp_path / "p.json")
    got = [(p["name"], p["a"].rsplit("/", 1)[-1], p["kind"]) for p in doc["pairs"]]
    assert got == [("r_0.png", "r_0.png", "png"), ("r_1.exr", "r_1.png", "exr+png")]
    # the stems' other types were left out on purpose: only the opacity images are unpaired
    assert doc["unpaired"] == {"only_in_a": [],
                               "only_in_b": ["opacity/r_0.png", "opacity/r_1.png"]}
    # no type in common and several on a side: ask for --prefer
    write_png(tmp_path / "A" / "v.png", np.zeros((12, 12, 3)))
    write_png(tmp_path / "A" / "v.jpg", np.zeros((12, 12, 3)))
    _exr(tmp_path / "B" / "v.exr", np.zeros((12, 12, 3)))
    status, _, err = _run(capsys, tmp_path / "A", tmp_path / "B", "--pair-by-stem")
    assert status == 2 and "'v' is jpg/png in A and exr in B" in err[-1] and "--prefer" in err[-1]


# --------------------------------------------------------------------- bad input: exit 2, one line

def _bad_cases(tmp_path, rng):
    rgb = rng.random((8, 8, 3))
    _exr(tmp_path / "a.exr", rgb)
    _exr(tmp_path / "small.exr", rgb[:4])
    write_png(tmp_path / "a.png", rgb)
    (tmp_path / "corrupt.exr").write_bytes(b"\x76\x2f\x31\x01 broken")
    (tmp_path / "notes.png").write_text("not an image\n")
    (tmp_path / "empty").mkdir()
    (tmp_path / "full").mkdir()
    _exr(tmp_path / "full" / "x.exr", rgb)
    write_png(tmp_path / "b.png", rgb[::-1])
    (tmp_path / "full2").mkdir()
    _exr(tmp_path / "full2" / "x.exr", rgb)
    return {
        "sizes": (["a.exr", "small.exr"], "different sizes"),
        "missing channel": (["a.exr", "a.exr", "--channels", "depth"], "no channel"),
        "missing alpha": (["a.exr", "a.exr", "--mask", "alpha"], "alpha"),
        "corrupt": (["a.exr", "corrupt.exr"], "corrupt.exr"),
        "non-image": (["a.png", "notes.png"], "notes.png"),
        "empty folder": (["empty", "full"], "no image files"),
        "missing file": (["a.exr", "nope.exr"], "does not exist"),
        "file vs folder": (["a.exr", "full"], "two files or two folders"),
        "bad metric": (["a.exr", "a.exr", "--metrics", "psnr,lpips"], "lpips"),
        "bad heatmap": (["a.exr", "a.exr", "--heatmap", "h.jpg"], ".png"),
        "ssim too small": (["small.exr", "small.exr", "--metrics", "ssim"], "11x11"),
        "bad bg": (["a.exr", "a.exr", "--bg", "1,0"], "--bg '1,0'"),
        "bg out of range": (["a.exr", "a.exr", "--bg", "0,0,2"], "[0, 1]"),
        "bad threshold": (["a.exr", "a.exr", "--fail-below-psnr", "png=x"], "KEY=X"),
        "unknown kind": (["a.exr", "a.exr", "--fail-above-flip", "png=0.1"], "no pair of kind"),
        "flip out of range": (["a.exr", "a.exr", "--fail-above-flip", "-1"], "in [0, 1]"),
        "flip kind out of range": (["a.exr", "a.exr", "--fail-above-flip", "exr=1.5"],
                                   "in [0, 1]"),
        "json is a folder": (["a.exr", "a.exr", "--json", str(tmp_path / "full")],
                             "it is a folder"),
        "json not .json": (["a.exr", "small.exr", "--json", str(tmp_path / "out.png")],
                           "must end in .json"),
        "heatmap is A": (["a.png", "b.png", "--heatmap", "a.png"], "is the input A"),
        "heatmap is B": (["a.png", "b.png", "--heatmap", "b.png"], "is the input B"),
        "heatmap in A": (["full", "full2", "--heatmap", "full/maps"], "lies inside the input A"),
        "folders, heatmap a png": (["full", "full2", "--heatmap", "maps.png"],
                                   "names an image, but comparing folders writes a folder"),
    }


@pytest.mark.parametrize("case", ["sizes", "missing channel", "missing alpha", "corrupt",
                                  "non-image", "empty folder", "missing file", "file vs folder",
                                  "bad metric", "bad heatmap", "ssim too small", "bad bg",
                                  "bg out of range", "bad threshold", "unknown kind",
                                  "flip out of range", "flip kind out of range",
                                  "json is a folder", "json not .json",
                                  "heatmap is A", "heatmap is B", "heatmap in A",
                                  "folders, heatmap a png"])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, rng, case):
    argv, expected = _bad_cases(tmp_path, rng)[case]
    argv = [str(tmp_path / x) if i < 2 else x for i, x in enumerate(argv)]
    if "--heatmap" in argv:
        argv[-1] = str(tmp_path / argv[-1])
    status, out, err = _run(capsys, *argv)
    assert status == 2
    assert len(err) == 1 and err[0].startswith("drnerf: error:") and expected in err[0], err
    assert "Traceback" not in out
    assert not list(tmp_path.glob("*.json")) and not (tmp_path / "h.jpg").exists()
    assert not (tmp_path / "maps.png").exists()


def test_one_background_parser_for_compare_and_render():
    """compare's --bg reads its text with config.parse_background (the one render and the
    plugin use) and adds the display range [0, 1]; 'none' is not a background to compare on."""
    from drnerf.compare import bg_label, parse_bg
    from drnerf.config import parse_background
    from drnerf.errors import UserError

    assert parse_background("0.25,0.5,1", "--bg") == (0.25, 0.5, 1.0)
    assert parse_background(" White ") == (1.0, 1.0, 1.0) and parse_background("none") is None
    assert parse_bg("0.5") == (0.5, 0.5, 0.5) and parse_bg("black") == (0.0, 0.0, 0.0)
    assert bg_label((1.0, 1.0, 1.0)) == "white" and bg_label((0.5, 0.25, 1.0)) == "0.5,0.25,1"
    for bad in ("none", "1,0", "0,0,2", "nan,0,0", "grey"):
        with pytest.raises(UserError, match=r"--bg '.*': give white, black or R,G,B"):
            parse_bg(bad)
    with pytest.raises(UserError, match="not one of white, black, none"):
        parse_background("grey", "--bg")


def test_unpaired_files_in_a_folder_both_sides_have_are_listed_one_by_one(tmp_path, capsys, rng):
    img = rng.uniform(size=(12, 12, 3)).astype(np.float32)
    for side, names in (("A", ("sub/x.png", "sub/y.png", "extra/z.png")), ("B", ("sub/x.png",))):
        for n in names:
            (tmp_path / side / n).parent.mkdir(parents=True, exist_ok=True)
            write_png(tmp_path / side / n, img)
    status, _, err = _run(capsys, tmp_path / "A", tmp_path / "B", "--json", tmp_path / "r.json")
    assert status == 0
    assert err == ["drnerf: warning: unpaired: only in A: extra/ (1 image; B has no such folder)",
                   "drnerf: warning: unpaired: only in A: sub/y.png"]
    assert _json(tmp_path / "r.json")["unpaired"] == {"only_in_a": ["extra/z.png", "sub/y.png"],
                                                     "only_in_b": []}


def test_an_opaque_render_against_a_transparent_reference_says_why_it_differs(tmp_path,
                                                                            capsys, rng):
    """A: alpha 1 everywhere (a render that shows its environment: grey background), B:
    the object with a transparent background (a quarter of the pixels alpha 0): a warning
    names the opaque side and the share (25%); two opaque files, or one side without alpha,
    say nothing of it."""
    c = np.round(rng.random((12, 12, 3)) * 255) / 255
    a = np.ones((12, 12, 1))
    a[:, 9:] = 0.0
    write_png(tmp_path / "a.png", np.concatenate([c, np.ones((12, 12, 1))], axis=-1))
    write_png(tmp_path / "b.png", np.concatenate([c, a], axis=-1))
    write_png(tmp_path / "c.png", c)
    status, _, err = _run(capsys, tmp_path / "a.png", tmp_path / "b.png")
    assert status == 0
    lines = [ln for ln in err if "opaque at every pixel" in ln]
    assert lines == ["drnerf: warning: b.png: A is opaque at every pixel, B transparent at 25% "
                     "of its pixels (B composited over white): if A shows a background (a "
                     "render with its emitters visible), render it with them hidden "
                     "(hide_emitters, as drnerf's datasets are) to compare objects"]
    for other in ("a.png", "c.png"):
        status, _, err = _run(capsys, tmp_path / "a.png", tmp_path / other)
        assert status == 0 and not any("opaque at every pixel" in ln for ln in err)


def test_a_render_without_alpha_against_a_transparent_reference_says_why(tmp_path, capsys,
                                                                           rng):
    """A: a render without an alpha channel (Mitsuba's rgb film) that shows a grey background
    where B, the object on a transparent background, has alpha 0 at a quarter of its pixels:
    a warning names A, the share and the mean difference from the white it is compared
    over (by hand: |0.5 - 1| = 0.50 in every channel); the same pixels already composited
    over white (or over black, with --bg black) say nothing; so does a linear EXR of them."""
    c = np.round(rng.random((12, 12, 3)) * 255) / 255
    alpha = np.ones((12, 12, 1))
    alpha[:, 9:] = 0.0
    write_png(tmp_path / "ref.png", np.concatenate([c, alpha], axis=-1))
    for name, back in (("grey.png", 0.5), ("white.png", 1.0), ("black.png", 0.0)):
        img = c.copy()
        img[:, 9:] = back
        write_png(tmp_path / name, img)
    status, _, err = _run(capsys, tmp_path / "grey.png", tmp_path / "ref.png")
    assert status == 0
    assert [ln for ln in err if "no alpha channel" in ln] == [
        "drnerf: warning: ref.png: A has no alpha channel, B is transparent at 25% of its "
        "pixels (B composited over white), and there A is not that background (mean "
        "difference 0.50): if A is a Mitsuba render, render it with an rgba film "
        "(pixel_format rgba) and its emitters hidden (hide_emitters, as drnerf's datasets "
        "are) to compare objects"]
    status, _, err = _run(capsys, tmp_path / "ref.png", tmp_path / "grey.png")    # either side
    assert status == 0 and any("B has no alpha channel, A is transparent at 25%" in ln
                               for ln in err)
    for args in (("white.png",), ("black.png", "--bg", "black")):
        status, _, err = _run(capsys, tmp_path / args[0], tmp_path / "ref.png", *args[1:])
        assert status == 0 and not any("no alpha channel" in ln for ln in err), err
    lin = srgb_to_linear(c)
    lin[:, 9:] = 1.0                                  # white in linear values too
    _exr(tmp_path / "white.exr", lin.astype(np.float32))
    status, _, err = _run(capsys, tmp_path / "white.exr", tmp_path / "ref.png")
    assert status == 0 and not any("no alpha channel" in ln for ln in err), err


def test_highlights_on_one_side_only_are_named_with_their_share_and_peak(tmp_path, capsys, rng):
    """A: a linear EXR with 4 of 144 pixels at 5 (a highlight), B: the same clipped at 1 (a
    radiance field's render): a warning names A, 2.8 % of its pixels, the peak 5 and
    --tonemap srgb, whichever side is A; two EXRs that both stay at or below 1, the pair
    compared as display values (--tonemap srgb), or a side above 1 at many pixels that never
    reaches 2 (a brighter copy, no highlight), say nothing of it."""
    c = rng.uniform(0.1, 0.9, size=(12, 12, 3))
    hot = c.copy()
    hot[2:4, 5:7] = 5.0
    write_exr(tmp_path / "a.exr", {k: hot[..., i] for i, k in enumerate("RGB")})
    write_exr(tmp_path / "b.exr", {k: np.minimum(hot, 1.0)[..., i] for i, k in enumerate("RGB")})
    write_exr(tmp_path / "c.exr", {k: c[..., i] for i, k in enumerate("RGB")})
    status, _, err = _run(capsys, tmp_path / "a.exr", tmp_path / "b.exr")
    assert status == 0
    lines = [ln for ln in err if "exceeds 1" in ln]
    assert lines == ["drnerf: warning: b.exr: A exceeds 1 at 2.8% of its pixels (up to 5), B "
                     "never (at most 1): a radiance field trained without --hdr has colours "
                     "in [0, 1], so the linear scores measure the clipped highlights; compare "
                     "display values with --tonemap srgb"]
    status, _, err = _run(capsys, tmp_path / "b.exr", tmp_path / "a.exr")
    assert any(ln.startswith("drnerf: warning: a.exr: B exceeds 1 at 2.8%") for ln in err)
    warm = np.minimum(c + 0.3, 1.5)          # above 1 at many pixels, but no highlight
    write_exr(tmp_path / "w.exr", {k: warm[..., i] for i, k in enumerate("RGB")})
    assert warm.max() > 1.0 and np.mean(warm.max(-1) > 1.0) > 0.1
    for args in ((tmp_path / "c.exr", tmp_path / "b.exr"),
                 (tmp_path / "a.exr", tmp_path / "b.exr", "--tonemap", "srgb"),
                 (tmp_path / "w.exr", tmp_path / "c.exr")):
        status, _, err = _run(capsys, *args)
        assert status == 0 and not any("exceeds 1" in ln for ln in err)
