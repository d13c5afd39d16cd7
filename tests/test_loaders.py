"""Dataset loaders (drnerf.loaders) on tiny datasets written in temporary folders."""
import json
import math

import numpy as np
import pytest

from drnerf.cli import main
from drnerf.errors import UserError
from drnerf.io import write_exr, write_png
from drnerf.loaders import downscale_rgba, load_dataset, nerfstudio_split


def pose(tx):
    m = np.eye(4)
    m[:3, 3] = (tx, 0.0, 4.0)
    return m


def rgba_image(rng, h=8, w=6):
    img = rng.uniform(0, 1, size=(h, w, 4))
    img[..., 3] = (np.arange(w)[None, :] % 3 == 0) * 1.0 + (np.arange(w)[None, :] % 3 == 1) * 0.5
    return (np.round(img * 255) / 255).astype(np.float32)


def write_blender(root, rng, splits=("train", "test"), n=2, h=8, w=6, angle=0.9, exr=False):
    """Blender layout: transforms_<split>.json, <split>/r_<i>.png (8-bit RGBA straight alpha)."""
    images = {}
    for split in splits:
        (root / split).mkdir(parents=True, exist_ok=True)
        frames = []
        for i in range(n):
            img = rgba_image(rng, h, w)
            write_png(root / split / f"r_{i}.png", img)
            if exr:  # drnerf writes linear EXR with premultiplied alpha
                lin = img.copy()
                lin[..., :3] = lin[..., :3] ** 2.2 * lin[..., 3:]
                write_exr(root / split / f"r_{i}.exr", {c: lin[..., k] for k, c in
                                                        enumerate("RGBA")}, half=False)
            images[(split, i)] = img
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": pose(i).tolist()})
        (root / f"transforms_{split}.json").write_text(
            json.dumps({"camera_angle_x": angle, "frames": frames}))
    return images


def write_nerfstudio(root, rng, n=10, h=4, w=5, per_frame=False, lists=None):
    (root / "images").mkdir(parents=True)
    frames = []
    for i in range(n):
        write_png(root / "images" / f"f_{i:02d}.png", rgba_image(rng, h, w)[..., :3])
        fr = {"file_path": f"images/f_{i:02d}.png", "transform_matrix": pose(i).tolist()}
        if per_frame:
            fr.update(fl_x=10.0 + i, fl_y=11.0 + i, cx=2.5, cy=2.0, w=w, h=h)
        frames.append(fr)
    meta = {"frames": frames}
    if not per_frame:
        meta.update(fl_x=10.0, fl_y=12.0, cx=2.0, cy=1.5, w=w, h=h)
    if lists:
        meta.update(lists)
    (root / "transforms.json").write_text(json.dumps(meta))
    return meta


# ------------------------------------------------------------------ Blender

def test_blender_as_published(tmp_path, rng):
    images = write_blender(tmp_path, rng)
    ds = load_dataset(tmp_path, "train")
    assert ds.images.shape == (2, 8, 6, 4) and ds.format == "blender"
    np.testing.assert_allclose(ds.images[1], images[("train", 1)], atol=1e-6)
    np.testing.assert_array_equal(ds.c2w[1], pose(1))
    K = ds.intrinsics[0]
    assert K.fx == pytest.approx(0.5 * 6 / math.tan(0.45)) and (K.cx, K.cy) == (3.0, 4.0)
    assert (ds.near, ds.far, ds.aabb) == (2.0, 6.0, None)
    assert ds.names == ["train/r_0.png", "train/r_1.png"]
    # white background: rgb a + (1 - a)
    img = images[("train", 0)]
    np.testing.assert_allclose(ds.composited()[0],
                               img[..., :3] * img[..., 3:] + 1 - img[..., 3:], atol=1e-6)
    with pytest.raises(UserError, match="no split 'val'.*train, test"):
        load_dataset(tmp_path, "val")


def test_downscale_is_an_area_filter_on_premultiplied_colour(tmp_path, rng):
    img = np.zeros((2, 2, 4), np.float32)
    img[0, 0] = (1.0, 0.5, 0.0, 1.0)      # one opaque pixel, three transparent ones
    img[1, 1, :3] = 0.3                   # colour under alpha 0 must not leak
    np.testing.assert_allclose(downscale_rgba(img, 2)[0, 0], (1.0, 0.5, 0.0, 0.25), atol=1e-7)
    write_blender(tmp_path, rng, h=8, w=6)
    ds = load_dataset(tmp_path, "train", downscale=2)
    assert ds.images.shape == (2, 4, 3, 4)
    full = load_dataset(tmp_path, "train")
    assert ds.intrinsics[0].fx == pytest.approx(full.intrinsics[0].fx / 2)
    a = full.images[0, :2, :2, 3]
    assert ds.images[0, 0, 0, 3] == pytest.approx(a.mean(), abs=1e-6)


def test_drnerf_linear_exr_views(tmp_path, rng):
    images = write_blender(tmp_path, rng, exr=True)
    ds = load_dataset(tmp_path, "test", colorspace="linear")
    img = images[("test", 0)]
    a = img[..., 3:]
    expect = np.where(a > 0, img[..., :3] ** 2.2, 0)   # straight alpha again
    np.testing.assert_allclose(ds.images[0, ..., :3], expect, atol=1e-5)
    np.testing.assert_allclose(ds.images[0, ..., 3:], a, atol=1e-6)
    assert ds.colorspace == "linear"


# ------------------------------------------------------------------ nerfstudio

def test_nerfstudio_global_intrinsics_and_deterministic_split(tmp_path, rng):
    write_nerfstudio(tmp_path, rng, n=10)
    test = load_dataset(tmp_path, "test")
    train = load_dataset(tmp_path, "train")
    assert test.names == ["images/f_00.png", "images/f_08.png"]        # every 8th
    assert len(train) == 8 and "images/f_01.png" in train.names
    K = train.intrinsics[0]
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (10.0, 12.0, 2.0, 1.5, 5, 4)
    assert train.images.shape == (8, 4, 5, 4) and np.all(train.images[..., 3] == 1)
    # no bounds in the file: cube of half-size half the mean camera distance
    d = np.mean([np.linalg.norm([i, 0, 4]) for i in range(10)])
    np.testing.assert_allclose(train.aabb, [[-d / 2] * 3, [d / 2] * 3])
    with pytest.raises(UserError, match="empty"):
        load_dataset(tmp_path, "val")


def test_nerfstudio_per_frame_intrinsics_and_split_lists(tmp_path, rng):
    lists = {"train_filenames": ["images/f_01.png", "images/f_03.png"],
             "test_filenames": ["images/f_02.png"], "val_filenames": []}
    write_nerfstudio(tmp_path, rng, n=4, per_frame=True, lists=lists)
    train = load_dataset(tmp_path, "train", downscale=1)
    assert train.names == ["images/f_01.png", "images/f_03.png"]
    assert [K.fx for K in train.intrinsics] == [11.0, 13.0]
    assert load_dataset(tmp_path, "test").intrinsics[0].fy == 13.0
    frames = [{"file_path": f"a/{i}.png"} for i in range(3)]
    assert nerfstudio_split(frames, {"test_filenames": ["./a/1.png"]}, "test") == [frames[1]]


def test_subset_keeps_views_intrinsics_and_names_together(tmp_path, rng):
    write_nerfstudio(tmp_path, rng, n=10, per_frame=True)
    ds = load_dataset(tmp_path, "train")
    full = (ds.images.copy(), ds.c2w.copy(), [K.fx for K in ds.intrinsics], list(ds.names))
    assert ds.subset(3) is ds and len(ds) == 3
    idx = np.linspace(0, len(full[0]) - 1, 3).round().astype(int)   # first, middle, last
    assert idx[0] == 0 and idx[-1] == len(full[0]) - 1
    np.testing.assert_array_equal(ds.images, full[0][idx])
    np.testing.assert_array_equal(ds.c2w, full[1][idx])
    assert [K.fx for K in ds.intrinsics] == [full[2][i] for i in idx]
    assert ds.names == [full[3][i] for i in idx]
    assert len(ds.subset(50)) == 3


# ------------------------------------------------------------------ bad input

def _rewrite(path, fn):
    meta = json.loads(path.read_text())
    fn(meta)
    path.write_text(json.dumps(meta))


@pytest.mark.parametrize("mutate, message", [
    (lambda m: m["frames"][0].update(transform_matrix=np.eye(3).tolist()), "4x4"),
    (lambda m: m["frames"][0]["transform_matrix"][0].__setitem__(3, float("nan")), "NaN"),
    (lambda m: m["frames"][0].update(file_path="../../etc/passwd"), "outside the dataset"),
    (lambda m: m["frames"][0].update(file_path="./train/missing"), "does not exist"),
    (lambda m: m.update(frames=[]), "empty"),
    (lambda m: m.pop("camera_angle_x"), "intrinsics"),
])
def test_bad_blender_input(tmp_path, rng, mutate, message):
    write_blender(tmp_path, rng, splits=("train",))
    _rewrite(tmp_path / "transforms_train.json", mutate)
    with pytest.raises(UserError, match=message):
        load_dataset(tmp_path, "train")
    assert main(["train", str(tmp_path), "--out", str(tmp_path / "run")]) == 2
    assert not (tmp_path / "run" / "checkpoint.json").exists()


def test_bad_sizes_and_folders(tmp_path, rng):
    write_nerfstudio(tmp_path / "ns", rng, n=3)
    _rewrite(tmp_path / "ns" / "transforms.json", lambda m: m.update(w=7))
    with pytest.raises(UserError, match="is 5x4 but the transforms declare 7x4"):
        load_dataset(tmp_path / "ns", "train")
    write_blender(tmp_path / "bl", rng, splits=("train",))
    write_png(tmp_path / "bl" / "train" / "r_1.png", np.zeros((3, 3, 4), np.float32))
    with pytest.raises(UserError, match="r_1.png.* is 3x3"):
        load_dataset(tmp_path / "bl", "train")
    with pytest.raises(UserError, match="not a dataset folder"):
        load_dataset(tmp_path / "bl" / "train", "train")
    with pytest.raises(UserError, match="does not exist"):
        load_dataset(tmp_path / "nowhere", "train")
    (tmp_path / "bl" / "train" / "r_1.png").write_bytes(b"not a png")
    with pytest.raises(UserError, match="r_1.png"):
        load_dataset(tmp_path / "bl", "train")


def test_nerfstudio_box_of_an_off_centre_capture_is_about_what_the_cameras_look_at(tmp_path, rng):
    """Cameras on a tilted ring of radius 3 about (5, -2, 1), each looking at it, no bounds in
    the file: the box is the cube of half-size 1.5 about that point. Parallel cameras (the
    test above) keep the cube about the origin."""
    from drnerf.camera import look_at
    from drnerf.loaders import attention_centre

    centre = np.array([5.0, -2.0, 1.0])
    frames = []
    for i in range(8):
        a = 2 * math.pi * i / 8
        eye = centre + 3.0 * np.array([math.cos(a) * math.cos(0.4), math.sin(a) * math.cos(0.4),
                                       math.sin(0.4)])
        name = f"images/f_{i:02d}.png"
        (tmp_path / "images").mkdir(exist_ok=True)
        write_png(tmp_path / name, rgba_image(rng, 4, 5)[..., :3])
        frames.append({"file_path": name, "transform_matrix": look_at(eye, centre).tolist()})
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"fl_x": 10.0, "w": 5, "h": 4, "frames": frames}))
    ds = load_dataset(tmp_path, "train")
    np.testing.assert_allclose(ds.aabb, [centre - 1.5, centre + 1.5], atol=1e-9)
    # parallel axes (a forward-facing capture) and a point behind the cameras: no centre
    assert attention_centre(np.stack([pose(i) for i in range(4)])) is None
    away = np.stack([look_at(centre + [3.0 * math.cos(a), 3.0 * math.sin(a), 0.0],
                             centre + [6.0 * math.cos(a), 6.0 * math.sin(a), 0.0])
                     for a in np.linspace(0, 2 * math.pi, 6, endpoint=False)])
    assert attention_centre(away) is None
