"""nerfstudio's per-frame ``mask_path``: masked pixels are neither trained on nor scored."""
import json
import math

import numpy as np
import pytest

from drnerf.camera import Intrinsics
from drnerf.cli import main
from drnerf.errors import UserError
from drnerf.io import read_image, write_png
from drnerf.loaders import load_dataset

MAGENTA = np.array([1.0, 0.0, 1.0], np.float32)


def write_masked_capture(root, rng, n=6, h=8, w=10):
    """A nerfstudio capture of noise images; frame k's mask keeps all but a block whose place
    moves with k (the last frame has no mask_path). Returns (meta, masks at the image size)."""
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    frames, masks = [], []
    for k in range(n):
        write_png(root / "images" / f"f_{k}.png",
                  (np.round(rng.uniform(0, 1, (h, w, 3)) * 255) / 255).astype(np.float32))
        c2w = np.eye(4)
        c2w[:3, 3] = (0.3 * k, 0.0, 4.0)
        fr = {"file_path": f"images/f_{k}.png", "transform_matrix": c2w.tolist()}
        keep = np.ones((h, w), bool)
        if k < n - 1:
            keep[k % h:k % h + 3, k:k + 4] = False
            write_png(root / "masks" / f"f_{k}.png",
                      keep[..., None].astype(np.float32))          # grey, 0 or 1
            fr["mask_path"] = f"masks/f_{k}.png"
        frames.append(fr)
        masks.append(keep)
    meta = {"fl_x": 9.0, "fl_y": 9.0, "cx": w / 2, "cy": h / 2, "w": w, "h": h,
            "frames": frames, "train_filenames": [f["file_path"] for f in frames]}
    (root / "transforms.json").write_text(json.dumps(meta))
    return meta, np.stack(masks)


def test_masks_load_at_the_image_size_or_a_multiple_and_bad_ones_are_one_line(tmp_path, rng):
    """A mask of the image's size is read as it is (0 leaves a pixel out); a mask of the
    full-size photograph, for --downscale 2, keeps a loaded pixel only when all four of its
    pixels are kept (by hand: the 2x2 minimum); the note counts them."""
    _, want = write_masked_capture(tmp_path / "a", rng)
    ds = load_dataset(tmp_path / "a", "train")
    np.testing.assert_array_equal(ds.masks, want)
    from drnerf.loaders import FORWARD_WITHOUT_DEPTH       # (parallel cameras, no bounds)

    assert ds.notes == [f"masks: 5 of the 6 views have a mask_path; {1 - want.mean():.1%} of "
                        "the split's pixels are left out of training and scoring",
                        FORWARD_WITHOUT_DEPTH]
    ds.subset(2)                                     # views 0 and 5 stay with their masks
    np.testing.assert_array_equal(ds.masks, want[[0, 5]])
    from PIL import Image                            # a boolean array saved as 0/1 bytes

    Image.fromarray(want[0].astype(np.uint8), mode="L").save(tmp_path / "a" / "masks" / "f_0.png")
    np.testing.assert_array_equal(load_dataset(tmp_path / "a", "train").masks, want)

    _, full = write_masked_capture(tmp_path / "b", rng, h=8, w=12)
    small = load_dataset(tmp_path / "b", "train", downscale=2)
    by_hand = full.reshape(6, 4, 2, 6, 2).min(axis=(2, 4))
    np.testing.assert_array_equal(small.masks, by_hand)
    assert small.masks.shape == (6, 4, 6) and not by_hand.all()

    write_masked_capture(tmp_path / "c", rng)
    write_png(tmp_path / "c" / "masks" / "f_0.png", np.ones((12, 10, 1), np.float32))
    with pytest.raises(UserError, match=r"frame 'images/f_0.png': mask '.*masks/f_0.png' is 10x12, the image 10x8: a "
                                        "mask is at its image's size or a whole multiple"):
        load_dataset(tmp_path / "c", "train")
    meta, _ = write_masked_capture(tmp_path / "d", rng)
    for k in range(5):
        write_png(tmp_path / "d" / "masks" / f"f_{k}.png", np.zeros((8, 10, 1), np.float32))
    meta["frames"] = meta["frames"][:5]
    meta["train_filenames"] = meta["train_filenames"][:5]
    (tmp_path / "d" / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(UserError, match=r"masks \(mask_path\) of the train split leave none"):
        load_dataset(tmp_path / "d", "train")
    assert main(["train", str(tmp_path / "d"), "--out", str(tmp_path / "r")]) == 2


def test_rays_are_drawn_only_from_the_pixels_the_masks_keep(tmp_path, rng):
    """Uniformly over the kept pixels (every one drawn, counts within 5 standard deviations
    of R / kept), never a masked one, with or without the error map (which starts at 0 on
    the masked pixels) and inside a central crop."""
    import drjit as dr

    from drnerf.backend import set_variant
    from drnerf.train import RayBatcher

    set_variant()
    _, want = write_masked_capture(tmp_path, rng)
    batcher = RayBatcher(load_dataset(tmp_path, "train"))
    kept = np.flatnonzero(want.reshape(-1))
    R = 1 << 16
    batcher.sample(7, R, "white")
    drawn = batcher.last_pixels.numpy()
    assert np.isin(drawn, kept).all()
    counts = np.bincount(drawn, minlength=want.size)[kept]
    mean = R / kept.size
    assert counts.min() > 0 and np.abs(counts - mean).max() < 5 * math.sqrt(mean)
    batcher.enable_error_map()
    np.testing.assert_array_equal(batcher.error.numpy(), want.reshape(-1).astype(np.float32))
    batcher.sample(8, 4096, "white", error_rays=0.5)
    assert np.isin(batcher.last_pixels.numpy(), kept).all()
    x0, y0, w, h = batcher.crop_window(0.5)
    batcher.sample(9, 4096, "white", crop=0.5)
    q = batcher.last_pixels.numpy()
    i, j = q % 10, (q // 10) % 8
    assert np.isin(q, kept).all() and dr.width(batcher.last_pixels) == 4096
    assert ((i >= x0) & (i < x0 + w) & (j >= y0) & (j < y0 + h)).all()


def test_eval_scores_only_the_kept_pixels(tmp_path, rng):
    """A trained run's eval over a masked split: each view's PSNR is the one over the kept
    pixels, computed here in float64 from the run's own render; the masked block is painted
    magenta, which would cost the full-image PSNR many dB."""
    from drnerf.model import load_model

    meta, want = write_masked_capture(tmp_path / "cap", rng)
    for k in range(5):                              # the left-out pixels: magenta
        path = tmp_path / "cap" / "images" / f"f_{k}.png"
        img = read_image(path)
        img[~want[k]] = MAGENTA
        write_png(path, img)
    meta["test_filenames"] = meta["train_filenames"][:3]
    (tmp_path / "cap" / "transforms.json").write_text(json.dumps(meta))
    run = tmp_path / "run"
    assert main(["train", str(tmp_path / "cap"), "--out", str(run), "--config", "mlp",
                 "--iters", "3", "--val-every", "0", "--no-progress"]) == 0
    assert main(["eval", str(run)]) == 0
    result = json.loads((run / "eval_test.json").read_text())
    model = load_model(run)
    test = load_dataset(tmp_path / "cap", "test")
    gt = np.clip(test.composited(model.bg), 0, 1).astype(np.float64)
    K = Intrinsics(9.0, 9.0, 5.0, 4.0, 10, 8)
    for k, row in enumerate(result["per_view"]):
        img = np.clip(model.render_camera(test.c2w[k], K, bg="model")["rgb"], 0, 1)
        err = (img.astype(np.float64) - gt[k]) ** 2
        assert row["psnr"] == pytest.approx(-10 * math.log10(err[want[k]].mean()), abs=1e-4)
        assert row["psnr"] > -10 * math.log10(err.mean()) + 1.0
    assert result["masked_out"]["fraction"] == pytest.approx(1 - want[:3].mean())
