"""Supersampled rendering and evaluation: s x s rays per pixel through sub-pixel centres."""
import json

import numpy as np
import pytest

from drnerf.camera import Intrinsics, look_at
from drnerf.cli import main
from test_render_cmd import BG, make_dataset, make_run


def doubled(K, s):
    """The same camera with s times the pixels: its pixel centres are the sub-pixel centres."""
    return Intrinsics(K.fx * s, K.fy * s, K.cx * s, K.cy * s, K.width * s, K.height * s)


def block_mean(img, s):
    H, W = img.shape[0] // s, img.shape[1] // s
    return img.reshape(H, s, W, s, *img.shape[2:]).mean(axis=(1, 3))


def fast_model():
    from drnerf.bounds import SceneBounds
    from drnerf.model import new_model

    return new_model("fast", SceneBounds(aabb=((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))), seed=3)


@pytest.mark.parametrize("kind", ["classic", "fast"])
@pytest.mark.parametrize("s", [2, 3])
def test_supersampled_pixel_is_the_mean_of_the_finer_image(tmp_path, kind, s):
    """A pixel of render_camera(..., supersample=s) is the mean of the s x s pixels of the
    same camera rendered at s times the resolution (the same rays), for both render paths
    (the classic field's chunks and the hash grid's marched renderer)."""
    model = make_run(tmp_path / "run") if kind == "classic" else fast_model()
    K = Intrinsics.from_camera_angle_x(0.7, 9, 7)
    c2w = look_at(np.array([0.4, -2.8, 1.1]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    fine = model.render_camera(c2w, doubled(K, s), bg=BG)
    ss = model.render_camera(c2w, K, bg=BG, supersample=s)
    assert ss["rgb"].shape == (7, 9, 3) and ss["opacity"].shape == (7, 9)
    assert fine["opacity"].max() > 0.05 and fine["opacity"].std() > 1e-3
    np.testing.assert_allclose(ss["rgb"], block_mean(fine["rgb"], s), atol=2e-6)
    np.testing.assert_allclose(ss["opacity"], block_mean(fine["opacity"], s), atol=2e-6)
    weighted = block_mean(fine["depth"] * fine["opacity"], s) / np.maximum(
        block_mean(fine["opacity"], s), 1e-12)
    seen = ss["opacity"] > 1e-2
    np.testing.assert_allclose(ss["depth"][seen], weighted[seen], rtol=1e-5)
    one = model.render_camera(c2w, K, bg=BG, supersample=1)
    assert np.abs(one["rgb"] - ss["rgb"]).max() > 1e-4      # not the centre ray


def test_eval_supersample_writes_its_own_file_with_the_protocol(tmp_path):
    from drnerf.loaders import load_dataset
    from drnerf.metrics import psnr_clipped

    data = tmp_path / "data"
    make_dataset(data, n=2, w=10, h=8)
    model = make_run(tmp_path / "run", data=data)
    assert main(["eval", str(tmp_path / "run")]) == 0
    assert main(["eval", str(tmp_path / "run"), "--supersample", "3"]) == 0
    centre = json.loads((tmp_path / "run" / "eval_test.json").read_text())
    ss = json.loads((tmp_path / "run" / "eval_test_ss3.json").read_text())
    assert centre["protocol"] == "pixel centres" and centre["rays_per_pixel"] == 1
    assert ss["protocol"] == "3x3 sub-pixel centres, averaged" and ss["rays_per_pixel"] == 9
    ds = load_dataset(data, "test")
    gt = np.clip(ds.composited(BG), 0, 1)
    for i in range(2):
        fine = model.render_camera(ds.c2w[i], doubled(ds.intrinsics[i], 3), bg=BG)["rgb"]
        want = psnr_clipped(np.clip(block_mean(fine, 3), 0, 1), gt[i])
        assert ss["per_view"][i]["psnr"] == pytest.approx(want, abs=1e-3)
        assert ss["per_view"][i]["psnr"] != pytest.approx(centre["per_view"][i]["psnr"],
                                                          abs=1e-3)


@pytest.mark.parametrize("value", ["0", "17"])
def test_eval_rejects_a_bad_supersample_with_one_line(tmp_path, capsys, value):
    data = tmp_path / "data"
    make_dataset(data, n=1, w=6, h=5)
    make_run(tmp_path / "run", data=data)
    assert main(["eval", str(tmp_path / "run"), "--supersample", value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--supersample must be 1..16" in err[0]
    assert not (tmp_path / "run" / f"eval_test_ss{value}.json").exists()


def test_eval_of_the_scene_split_of_a_dataset_without_one_is_one_line(tmp_path, capsys):
    """--split scene scores a rendered dataset's scene cameras; a dataset without that split
    says what it is and which splits to choose."""
    data = tmp_path / "data"
    make_dataset(data, n=1, w=6, h=5)
    make_run(tmp_path / "run", data=data)
    assert main(["eval", str(tmp_path / "run"), "--split", "scene"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no scene split (transforms_scene.json" in err[0]
    assert "choose train, val or test" in err[0]
    assert not (tmp_path / "run" / "eval_scene.json").exists()
