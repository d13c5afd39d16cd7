"""The depth loss (``drnerf train --depth-loss``) and the depth that ``drnerf eval`` compares.

The dataset: an opaque sphere (radius 0.8 at the origin), rendered exactly in float64 numpy
from cameras on a sphere of radius 3, with its exact depth (the ray-sphere distance) in the
channel Z of an EXR beside each PNG, as ``drnerf dataset`` writes them.
"""
import json
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from drnerf.camera import Intrinsics, rays_numpy, spherical_pose
from drnerf.cli import main
from drnerf.io import write_exr, write_png
from drnerf.loaders import depth_views, downscale_depth, load_dataset
from drnerf.train import depth_loss, depth_ratios

RADIUS = 0.8


def sphere_view(c2w, K):
    """(RGBA [H, W, 4], depth [H, W]: distance along the unit ray, 0 where it misses)."""
    i, j = np.meshgrid(np.arange(K.width) + 0.5, np.arange(K.height) + 0.5)
    o, d = rays_numpy(c2w, K, i.ravel(), j.ravel())
    b = np.sum(o * d, -1)
    disc = b * b - (np.sum(o * o, -1) - RADIUS ** 2)
    hit = disc > 0
    t = -b - np.sqrt(np.maximum(disc, 0))
    n = (o + t[:, None] * d) / RADIUS
    rgb = np.clip(0.5 + 0.45 * np.stack([np.sin(3 * n[:, 0]), n[:, 1], np.cos(2 * n[:, 2])], -1),
                  0, 1)
    rgba = np.concatenate([rgb * hit[:, None], hit[:, None]], -1).reshape(K.height, K.width, 4)
    return rgba, np.where(hit, t, 0.0).reshape(K.height, K.width)


def write_dataset(root, n_train=16, n_test=2, size=16, depth_scale=1.0, exr=True):
    """The sphere in the Blender layout; ``exr``: with the EXR depth (times ``depth_scale``)."""
    for split, n, offset in (("train", n_train, 0.0), ("test", n_test, 17.0)):
        (root / split).mkdir(parents=True, exist_ok=True)
        frames = []
        for k in range(n):
            c2w = spherical_pose(offset + 360.0 * k / n, 20.0 + 25.0 * math.sin(1.3 * k), 3.0)
            K = Intrinsics.from_camera_angle_x(0.7, size, size)
            rgba, depth = sphere_view(c2w, K)
            write_png(root / split / f"r_{k}.png", rgba)
            if exr:
                write_exr(root / split / f"r_{k}.exr",
                          {"R": rgba[..., 0], "G": rgba[..., 1], "B": rgba[..., 2],
                           "A": rgba[..., 3], "Z": depth * depth_scale}, half=False)
            frames.append({"file_path": f"./{split}/r_{k}", "transform_matrix": c2w.tolist()})
        (root / f"transforms_{split}.json").write_text(
            json.dumps({"camera_angle_x": 0.7, "frames": frames}))
    return root


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    return write_dataset(tmp_path_factory.mktemp("sphere_depth"))


def test_depth_loss_hand_values_and_gradient():
    """D = (3, 2, 5, 4), z = (2, 2, 0, 4) with D_3 = 0 replaced: the third ray has no known
    depth, so L = ((3 - 2)/2)² + 0 over 2 rays = 0.125 and dL/dD_0 = 2 (D_0 - z_0) / z_0² / 2
    = 0.25. A mask leaving out ray 0 gives 0; a ray rendered with no depth (D = 0) is left
    out as the one with no known depth is."""
    D = mi.Float([3.0, 2.0, 5.0, 0.0])
    dr.enable_grad(D)
    z = mi.Float([2.0, 2.0, 0.0, 4.0])
    loss = depth_loss(D, z)
    assert loss.numpy()[0] == pytest.approx(0.125)
    dr.backward(loss)
    assert np.allclose(dr.grad(D).numpy(), [0.25, 0.0, 0.0, 0.0])
    masked = depth_loss(mi.Float([3.0, 2.0, 5.0, 0.0]), z, mi.Bool([False, True, True, True]))
    assert masked.numpy()[0] == pytest.approx(0.0)
    assert depth_loss(mi.Float([1.0]), mi.Float([0.0])).numpy()[0] == 0.0    # no ray: 0


def test_downscale_depth_averages_only_blocks_fully_known():
    """2x2 blocks: (4, 4, 6, 6) → 5; (4, 4, 6, 0) → 0 (a block across a silhouette); the odd
    last row and column are cropped, as the images' area filter crops them."""
    depth = np.array([[4, 4, 1, 1, 9],
                      [6, 6, 1, 0, 9],
                      [9, 9, 9, 9, 9]], np.float32)
    assert np.array_equal(downscale_depth(depth, 2), np.array([[5.0, 0.0]], np.float32))
    assert np.array_equal(downscale_depth(depth, 1), depth)


def test_depth_views_reads_the_exr_depth_of_each_view(sphere, tmp_path):
    """The train split's depth is the Z channel written (float32, exactly), in the split's
    order, and at --downscale 2 the block means of the full-size depth; a subset keeps it
    beside its images. A dataset with PNGs alone has none (None, every view missing)."""
    ds = load_dataset(sphere, "train")
    depth, missing = depth_views(ds)
    assert depth.shape == (16, 16, 16) and missing == []
    for k in (0, 5, 15):
        c2w = ds.c2w[k]
        _, exact = sphere_view(c2w, ds.intrinsics[k])
        assert np.array_equal(depth[k], exact.astype(np.float32))
    half, missing = depth_views(load_dataset(sphere, "train", downscale=2), 2)
    assert missing == []
    assert np.array_equal(half[3], downscale_depth(depth[3], 2))
    ds.depth = depth
    ds.subset(3)                                   # views 0, 8, 15
    assert np.array_equal(ds.depth[1], depth[8])
    plain = write_dataset(tmp_path / "plain", n_train=2, n_test=1, size=8, exr=False)
    none, missing = depth_views(load_dataset(plain, "train"))
    assert none is None and [i for i, _ in missing] == [0, 1]
    assert "r_0.exr' does not exist" in missing[0][1]


def test_depth_loss_on_a_dataset_without_depth_is_one_line_and_exit_2(tmp_path, capsys):
    plain = write_dataset(tmp_path / "plain", n_train=2, n_test=1, size=8, exr=False)
    rc = main(["train", str(plain), "--out", str(tmp_path / "run"), "--iters", "2",
               "--depth-loss", "0.1", "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert "--depth-loss needs the depth" in err[0] and "has none" in err[0]
    assert not (tmp_path / "run").exists()
    rc = main(["train", str(plain), "--out", str(tmp_path / "run"), "--iters", "2",
               "--depth-loss", "-1", "--no-progress"])
    assert rc == 2 and "depth-loss must be >= 0" in capsys.readouterr().err


def test_views_without_depth_are_named(sphere, tmp_path, capsys):
    """A dataset where one training EXR is gone and one has no Z: --depth-loss is refused in
    one line that counts them and names one; eval compares depth over the test views that
    have it and says which do not."""
    import shutil

    data = tmp_path / "data"
    shutil.copytree(sphere, data)
    (data / "train" / "r_3.exr").unlink()
    rgba, _ = sphere_view(np.eye(4), Intrinsics.from_camera_angle_x(0.7, 16, 16))
    write_exr(data / "train" / "r_5.exr", {"R": rgba[..., 0], "G": rgba[..., 1],
                                           "B": rgba[..., 2], "A": rgba[..., 3]})
    assert main(["train", str(data), "--out", str(tmp_path / "run"), "--iters", "2",
                 "--depth-loss", "0.1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "2 of 16 training views have none" in err[0]
    assert "r_3.exr' does not exist" in err[0] and not (tmp_path / "run").exists()
    assert main(["train", str(data), "--out", str(tmp_path / "run"), "--iters", "2",
                 "--val-every", "0", "--no-progress"]) == 0
    (data / "test" / "r_1.exr").unlink()
    capsys.readouterr()
    assert main(["eval", str(tmp_path / "run")]) == 0
    assert "depth: 1 of 2 views have none" in capsys.readouterr().out
    dep = json.loads((tmp_path / "run" / "eval_test.json").read_text())["depth"]
    assert dep["views_without_depth"] == ["test/r_1.png"] and dep["of_pixels"] == 256


def test_depth_weight_adds_its_share_to_the_loss(sphere, tmp_path):
    """Depth weights 0, λ and 3λ: loss - mse is 0, λ L and 3 λ L for the same L > 0."""
    from test_train import loss_terms

    extra = loss_terms(sphere, tmp_path, "depth_loss", (0.0, 0.5, 1.5))
    assert extra[0] == pytest.approx(0.0, abs=1e-9)
    assert extra[1] > 1e-4
    assert extra[2] == pytest.approx(3 * extra[1], rel=1e-3)


def test_depth_ratios_hand_values():
    """D = (2, 3, 0, 4), z = (2, 2, 1, 0), opacity (1, 1, 1, 1) → (1.0, 1.5): no rendered depth
    at the third pixel, no true one at the fourth; opacity 0.4 < 0.5 leaves a pixel out."""
    r = depth_ratios(np.array([[2.0, 3.0], [0.0, 4.0]]), np.ones((2, 2)),
                     np.array([[2.0, 2.0], [1.0, 0.0]]))
    assert np.allclose(r, [1.0, 1.5])
    r = depth_ratios(np.array([2.0, 3.0]), np.array([0.4, 1.0]), np.array([2.0, 2.0]))
    assert np.allclose(r, [1.5])


def test_the_loss_pulls_the_rendered_depth_to_the_datasets(tmp_path, capsys):
    """A sphere whose EXR depth says 1.3 times its true distance: trained with the depth loss
    at weight 1, the test views' rendered depth (``drnerf eval``'s median ratio against that
    EXR depth) moves well towards it, where the colour loss alone renders about the true
    depth (ratio 1/1.3 = 0.77; 0.82 measured at 150 steps on these 16x16 views). ``drnerf
    eval`` prints the line and writes the numbers, and ``drnerf info`` gives the weight and
    the ratio."""
    data = write_dataset(tmp_path / "far", depth_scale=1.3)
    ratio = {}
    for w in (0.0, 1.0):
        run = tmp_path / f"w{w}"
        args = ["train", str(data), "--out", str(run), "--iters", "150", "--val-every", "0",
                "--no-progress"] + (["--depth-loss", str(w)] if w else [])
        assert main(args) == 0
        capsys.readouterr()
        log = (run / "train.log").read_text()
        assert ("depth loss: weight 1 on the dataset's depth" in log) == bool(w)
        assert ("note: the dataset holds each view's depth" in log) == (not w)
        assert main(["eval", str(run)]) == 0
        assert "depth against the dataset's: median ratio" in capsys.readouterr().out
        result = json.loads((run / "eval_test.json").read_text())
        ratio[w] = result["depth"]["median_ratio"]
        assert result["depth"]["pixels"] > 0
        assert main(["info", str(run), "--json"]) == 0        # the run's own record says so
        info = json.loads(capsys.readouterr().out)
        assert info["depth_loss"] == w
        assert info["evaluations"]["test"]["depth_ratio"] == pytest.approx(ratio[w])
    assert ratio[0.0] == pytest.approx(1 / 1.3, abs=0.08)
    assert ratio[1.0] > ratio[0.0] + 0.08
