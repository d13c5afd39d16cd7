"""``drnerf compare DATA/test RENDERS`` on a tiny trained run gives ``drnerf eval``'s PSNR.

The dataset is laid out like ``drnerf dataset``'s: per view a straight-alpha RGBA PNG with a
transparent background (black RGB under alpha 0, soft edges) and a premultiplied linear RGBA
EXR. The run is 30 steps of a small MLP at 16x16: the numbers, not the quality, are the point.
"""
import json
import math

import numpy as np
import pytest

from drnerf.camera import Intrinsics, rays_numpy, spherical_pose
from drnerf.cli import main
from drnerf.field import MLPField, MLPFieldConfig, register_field
from drnerf.io import srgb_to_linear, write_exr, write_png

TINY = MLPFieldConfig(name="tiny_compare", pos_freqs=3, dir_freqs=1, depth=2, width=16,
                      skips=(1,), colour_width=8, density_activation="softplus", n_samples=16,
                      n_importance=0)
register_field("tiny_compare", MLPField, TINY, MLPFieldConfig.from_dict)


def ball_rgba(c2w, K, radius=0.8, ss=2):
    """Straight-alpha RGBA [H, W, 4] of a coloured ball, ss x ss samples per pixel (soft
    edges: alpha = covered fraction, colour = mean over covered samples, 0 where uncovered)."""
    offs = (np.arange(ss) + 0.5) / ss
    i, j = np.meshgrid(np.arange(K.width), np.arange(K.height))
    rgb_sum, hits = np.zeros((K.height * K.width, 3)), np.zeros(K.height * K.width)
    for dx in offs:
        for dy in offs:
            o, d = rays_numpy(c2w, K, i.ravel() + dx, j.ravel() + dy)
            b = np.sum(o * d, -1)
            disc = b * b - (np.sum(o * o, -1) - radius ** 2)
            hit = disc > 0
            n = (o + (-b - np.sqrt(np.maximum(disc, 0)))[:, None] * d) / radius
            rgb = 0.5 + 0.4 * np.stack([n[:, 0], n[:, 1], -n[:, 2]], -1)
            rgb_sum += rgb * hit[:, None]
            hits += hit
    a = hits / ss ** 2
    c = np.where(hits[:, None] > 0, rgb_sum / np.maximum(hits, 1)[:, None], 0.0)
    return np.concatenate([c, a[:, None]], -1).reshape(K.height, K.width, 4)


def write_ball_dataset(root, n_train=8, n_test=2, size=16, angle=0.7):
    for split, n, offset in (("train", n_train, 0.0), ("test", n_test, 23.0)):
        (root / split).mkdir(parents=True)
        frames = []
        for k in range(n):
            c2w = spherical_pose(offset + 360.0 * k / n, 15.0 + 20.0 * math.sin(k), 3.0)
            rgba = ball_rgba(c2w, Intrinsics.from_camera_angle_x(angle, size, size))
            write_png(root / split / f"r_{k}.png", rgba)
            q = np.round(rgba * 255) / 255           # the stored PNG values
            lin = srgb_to_linear(q[..., :3]) * q[..., 3:]
            write_exr(root / split / f"r_{k}.exr", {"R": lin[..., 0], "G": lin[..., 1],
                                                     "B": lin[..., 2], "A": q[..., 3]})
            frames.append({"file_path": f"./{split}/r_{k}", "transform_matrix": c2w.tolist()})
        (root / f"transforms_{split}.json").write_text(
            json.dumps({"camera_angle_x": angle, "frames": frames}))
    return root


def test_compare_of_rendered_test_views_agrees_with_eval(tmp_path, capsys):
    data, run, views = write_ball_dataset(tmp_path / "data"), tmp_path / "run", tmp_path / "views"
    assert main(["train", str(data), "--out", str(run), "--config", "tiny_compare", "--iters",
                 "30", "--batch-rays", "128", "--lr", "1e-2", "--val-every", "0",
                 "--ckpt-every", "0", "--no-progress"]) == 0
    assert main(["eval", str(run)]) == 0
    ev = json.loads((run / "eval_test.json").read_text())
    assert ev["bg"] == [1.0, 1.0, 1.0]
    assert main(["render", str(run), "--split", "test", "--out", str(views)]) == 0
    capsys.readouterr()
    status = main(["compare", str(data / "test"), str(views), "--json", str(tmp_path / "c.json")])
    out = capsys.readouterr().out
    doc = json.loads((tmp_path / "c.json").read_text())
    assert status == 0
    png = {p["name"]: p for p in doc["pairs"] if p["kind"] == "png"}
    assert sorted(png) == ["r_0.png", "r_1.png"]
    for row in ev["per_view"]:                      # eval names a view 'test/r_0.png'
        got = png[row["view"].rsplit("/", 1)[-1]]["values"]["psnr"]
        assert got == pytest.approx(row["psnr"], abs=0.01)
    means = {m["kind"]: m for m in doc["means"]}
    assert sorted(means) == ["exr", "png"]
    assert means["png"]["values"]["psnr"] == pytest.approx(ev["psnr"], abs=0.01)
    assert 8 < ev["psnr"] < 40          # a real difference, not an identical or empty pair
    assert "A has alpha, B has none: A composited over white in stored sRGB values" in out
