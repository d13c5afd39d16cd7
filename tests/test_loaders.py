"""Dataset loaders (drnerf.loaders) on tiny datasets written in temporary folders."""
import json
import math
import re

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


def test_blender_near_far_follow_cameras_that_stand_elsewhere(tmp_path, rng):
    """NeRF-synthetic's near/far 2/6 hold for cameras about 4 from the origin (2.5 to 4.5);
    cameras 6.3 away keep the same reach of 2 about the origin, 4.3/8.3, with a note saying
    so (NeRF-synthetic's far 6 would cut the far half of the scene); cameras 1 away get
    near 0.05."""
    from drnerf.loaders import blender_near_far

    def at(distances):
        return np.stack([np.diag([1.0, 1.0, 1.0, 1.0]) + np.pad(
            np.array([[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, d]]), ((0, 1), (0, 0)))
            for d in distances])

    assert blender_near_far(at([4.03, 4.03])) == (2.0, 6.0, None)
    assert blender_near_far(at([6.3, 6.3])) == (pytest.approx(4.3), pytest.approx(8.3), "6.3")
    assert blender_near_far(at([1.0, 2.0])) == (pytest.approx(0.05), pytest.approx(4.0),
                                                "1 to 2")
    write_blender(tmp_path, rng)
    meta = json.loads((tmp_path / "transforms_train.json").read_text())
    for f in meta["frames"]:
        f["transform_matrix"][2][3] = 6.3
    (tmp_path / "transforms_train.json").write_text(json.dumps(meta))
    ds = load_dataset(tmp_path, "train")
    assert (ds.near, ds.far) == (pytest.approx(4.3), pytest.approx(8.38, abs=0.01))
    assert any("would cut the scene: near/far 4.3/8.38" in n for n in ds.notes), ds.notes
    assert load_dataset(tmp_path, "test").notes == []           # its cameras stand 4 away


def test_a_transforms_file_with_a_byte_order_mark_loads(tmp_path, rng):
    """Windows Notepad saves UTF-8 with a byte order mark: the file reads as without it."""
    images = write_blender(tmp_path, rng)
    for split in ("train", "test"):
        path = tmp_path / f"transforms_{split}.json"
        path.write_bytes(b"\xef\xbb\xbf" + path.read_bytes())
    ds = load_dataset(tmp_path, "train")
    np.testing.assert_allclose(ds.images[0, ..., 3], images[("train", 0)][..., 3], atol=1e-6)
    from drnerf.loaders import has_split
    assert has_split(tmp_path, "test")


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
    # no bounds in the file, parallel cameras at (i, 0, 4) looking down -z: the cube ahead of
    # them, half-size 6 x their mean distance 2.5 from their centroid (4.5, 0, 4), centred
    # 15 ahead of it
    np.testing.assert_allclose(train.aabb, [[-10.5, -15.0, -26.0], [19.5, 15.0, 4.0]])
    assert train.box_guessed and not train.forward_facing
    with pytest.raises(UserError, match="empty"):
        load_dataset(tmp_path, "val")


def test_file_paths_leaving_the_folder_or_absolute_are_read_as_others_read_them(tmp_path,
                                                                               rng):
    """A transforms.json in a subfolder of its capture names '../images/f.png', and one
    written by a script may name absolute paths: both load the same images as the file at
    the top (names relative to the folder of the JSON file)."""
    write_nerfstudio(tmp_path / "cap", rng, n=10)
    top = load_dataset(tmp_path / "cap", "train")
    meta = json.loads((tmp_path / "cap" / "transforms.json").read_text())
    for name, to in (("sub", lambda f: "../" + f), ("abs", lambda f: str(tmp_path / "cap" / f))):
        (tmp_path / "cap" / name).mkdir()
        frames = [{**fr, "file_path": to(fr["file_path"])} for fr in meta["frames"]]
        (tmp_path / "cap" / name / "transforms.json").write_text(
            json.dumps({**meta, "frames": frames}))
        ds = load_dataset(tmp_path / "cap" / name, "train")
        assert ds.names == ["../" + n for n in top.names]
        np.testing.assert_array_equal(ds.images, top.images)
        np.testing.assert_array_equal(ds.c2w, top.c2w)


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
    # frames written with backslashes match lists written with slashes, and the other way
    back = [{"file_path": f"a\\{i}.png"} for i in range(3)]
    assert nerfstudio_split(back, {"test_filenames": ["a/2.png"]}, "test") == [back[2]]
    assert nerfstudio_split(frames, {"test_filenames": [".\\a\\0.png"]}, "test") == [frames[0]]


def test_nerfstudio_file_paths_without_their_extension(tmp_path, rng):
    """instant-ngp and some nerfstudio writers leave the extension out of file_path: the image
    is found as in the Blender layout, and named by its file (also at --downscale 2 with
    nerfstudio's images_2/ copies)."""
    meta = write_nerfstudio(tmp_path, rng, n=9)
    full = load_dataset(tmp_path, "train")
    for fr in meta["frames"]:
        fr["file_path"] = fr["file_path"][:-len(".png")]
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    ds = load_dataset(tmp_path, "train")
    assert ds.names == full.names and ds.names[0] == "images/f_01.png"
    np.testing.assert_array_equal(ds.images, full.images)
    (tmp_path / "images_2").mkdir()
    for i in range(9):
        write_png(tmp_path / "images_2" / f"f_{i:02d}.png", np.full((2, 2, 3), 0.5, np.float32))
    small = load_dataset(tmp_path, "train", downscale=2)
    assert small.names[0] == "images_2/f_01.png" and small.images.shape[1:3] == (2, 2)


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
    (lambda m: m["frames"][0].update(file_path="../../no/such/image"), "does not exist"),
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
    # the transforms declare only camera_angle_x: the size named is the first image's
    with pytest.raises(UserError, match=r"r_1.png' is 3x3, the first image of the split is "
                                        r"6x8 \(one size per split\)"):
        load_dataset(tmp_path / "bl", "train")
    with pytest.raises(UserError, match="not a dataset folder"):
        load_dataset(tmp_path / "bl" / "train", "train")
    with pytest.raises(UserError, match="does not exist"):
        load_dataset(tmp_path / "nowhere", "train")
    (tmp_path / "scene.xml").write_text("<scene/>")     # a scene file given for its dataset
    with pytest.raises(UserError, match=r"'.*scene.xml' is a file, not a dataset folder: "
                                        r"render it into one first \(drnerf dataset "):
        load_dataset(tmp_path / "scene.xml", "train")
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


def write_ply(path, xyz, binary=False):
    """A PLY point cloud as nerfstudio's ``sparse_pc.ply`` (ASCII x y z red green blue), or
    binary little-endian through plyfile."""
    if binary:
        from plyfile import PlyData, PlyElement

        v = np.array([tuple(p) for p in xyz], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
        PlyData([PlyElement.describe(v, "vertex")]).write(str(path))
        return
    head = ["ply", "format ascii 1.0", f"element vertex {len(xyz)}", "property float x",
            "property float y", "property float z", "property uchar red",
            "property uchar green", "property uchar blue", "end_header"]
    path.write_text("\n".join(head + [f"{x} {y} {z} 10 20 30" for x, y, z in xyz]) + "\n")


def test_nerfstudio_forward_facing_capture_is_bounded_by_its_point_cloud(tmp_path, rng):
    """Ten cameras at (i, 0, 4) looking down -z (forward-facing) and a point cloud of two
    walls, at z = 0 and z = -6 (depths 4 and 10 from every camera), named by ply_file_path:
    every camera's near/far are 4 and 10, and the box is the frusta between 0.9 x 4 and 10,
    worked by hand from fl_x 10, fl_y 12, cx 2, cy 1.5, 5x4 images: x from 0 - 0.2 * 10 to
    9 + 0.3 * 10, y from -2.5 / 12 * 10 to 1.5 / 12 * 10, z from 4 - 10 to 4 - 3.6."""
    from drnerf.camera import Intrinsics
    from drnerf.loaders import FORWARD_WITHOUT_DEPTH, points_depth_bounds

    meta = write_nerfstudio(tmp_path, rng)
    gx, gy = np.meshgrid(np.arange(-2.0, 12.01, 0.1), np.arange(-0.5, 0.51, 0.1))
    walls = [np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, z)], axis=1) for z in (0, -6)]
    xyz = np.concatenate(walls + [[[0.0, 0.0, 9.0]]])        # and one point behind them all
    write_ply(tmp_path / "sparse_pc.ply", xyz)
    meta["ply_file_path"] = "sparse_pc.ply"
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    ds = load_dataset(tmp_path, "train")
    assert ds.forward_facing and not ds.box_guessed
    assert ds.depth_bounds == pytest.approx((4.0, 10.0), abs=1e-5)
    np.testing.assert_allclose(ds.aabb, [[-2.0, -2.5 / 12 * 10, -6.0], [12.0, 1.25, 0.4]],
                               atol=1e-5)
    assert not any("forward-facing" in n for n in ds.notes)
    # by hand: a camera that sees under 10 points takes the others' extremes
    K = Intrinsics(10.0, 12.0, 2.0, 1.5, 5, 4)
    far_off = np.eye(4)
    far_off[:3, 3] = (100.0, 0.0, 4.0)
    bds = points_depth_bounds(np.stack([pose(0), far_off]), [K, K], xyz)
    np.testing.assert_allclose(bds, [[4.0, 10.0], [4.0, 10.0]], atol=1e-6)
    assert points_depth_bounds(np.stack([far_off]), [K], xyz) is None
    # the same cloud written in binary reads the same
    write_ply(tmp_path / "sparse_pc.ply", xyz, binary=True)
    np.testing.assert_allclose(load_dataset(tmp_path, "train").aabb, ds.aabb, atol=1e-5)
    # a named file that is not there: a note, and the guessed box with the note saying why
    meta["ply_file_path"] = "gone.ply"
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    ds = load_dataset(tmp_path, "train")
    assert ds.box_guessed and not ds.forward_facing and ds.depth_bounds is None
    assert any("names no file" in n for n in ds.notes) and FORWARD_WITHOUT_DEPTH in ds.notes
    # a damaged one: one line
    (tmp_path / "gone.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2")
    with pytest.raises(UserError, match="gone.ply' is not a PLY point cloud with x, y, z"):
        load_dataset(tmp_path, "train")


def test_nerfstudio_point_cloud_leaves_a_360_capture_as_it_was(tmp_path, rng):
    """Cameras on a ring looking in: the point cloud is not read for the box (the guessed
    cube about what they look at stays), nor is a missing one a note."""
    from drnerf.camera import look_at

    (tmp_path / "images").mkdir()
    frames = []
    for i in range(8):
        a = 2 * math.pi * i / 8
        write_png(tmp_path / f"images/f_{i}.png", rgba_image(rng, 4, 5)[..., :3])
        frames.append({"file_path": f"images/f_{i}.png",
                       "transform_matrix": look_at([3 * math.cos(a), 3 * math.sin(a), 0.0],
                                                   [0.0, 0.0, 0.0]).tolist()})
    (tmp_path / "transforms.json").write_text(json.dumps(
        {"fl_x": 10.0, "w": 5, "h": 4, "frames": frames, "ply_file_path": "none.ply"}))
    ds = load_dataset(tmp_path, "train")
    assert ds.box_guessed and not ds.forward_facing and ds.notes == []
    np.testing.assert_allclose(ds.aabb, [[-1.5] * 3, [1.5] * 3], atol=1e-9)


# --------------------------------------------------------------------------------------------
# LLFF / COLMAP poses (poses_bounds.npy)
# --------------------------------------------------------------------------------------------

def write_llff(root, rng, c2w, h=6, w=8, focal=7.0, bounds=(1.0, 5.0), folders=("images",)):
    """An LLFF folder: poses_bounds.npy rows (rotation columns down, right, back as LLFF
    writes them, from OpenGL poses: down = -up), [H, W, focal] of the full-size images, and
    near/far; RGB PNGs named so that their sorted order is the pose order."""
    rows = []
    for P in c2w:
        drb = np.stack([-P[:3, 1], P[:3, 0], P[:3, 2]], axis=1)
        rows.append(np.concatenate([np.concatenate([drb, P[:3, 3:4], [[h], [w], [focal]]],
                                                   axis=1).ravel(), bounds]))
    root.mkdir(parents=True, exist_ok=True)
    np.save(root / "poses_bounds.npy", np.asarray(rows))
    images = {}
    for folder in folders:
        f = 1 if folder == "images" else int(folder.split("_")[1])
        (root / folder).mkdir()
        for i in range(len(c2w)):
            img = rgba_image(rng, h // f, w // f)[..., :3]
            write_png(root / folder / f"IMG_{i:04d}.JPG.png", img)
            images[(folder, i)] = img
    return images


def forward_poses(n, rng):
    """n cameras near (1, 2, 3) looking roughly along -X (a forward-facing capture)."""
    from drnerf.camera import look_at

    eyes = np.array([1.0, 2.0, 3.0]) + rng.uniform(-0.3, 0.3, size=(n, 3))
    return np.stack([look_at(e, e + np.array([-5.0, 0.3, 0.2])) for e in eyes])


def test_llff_columns_down_right_back_become_opengl():
    """Hand-worked: columns down = -Y, right = +X, back = +Z are the identity rotation; a
    camera looking along +X with up +Z: down = -Z, right = -Y, back = -X."""
    from drnerf.loaders import llff_to_opengl

    P = np.zeros((2, 3, 5))
    P[0, :, :3] = np.stack([[0, -1, 0], [1, 0, 0], [0, 0, 1]], axis=1)
    P[1, :, :3] = np.stack([[0, 0, -1], [0, -1, 0], [-1, 0, 0]], axis=1)
    P[:, :, 3] = [[1, 2, 3], [4, 5, 6]]
    c2w = llff_to_opengl(P)
    np.testing.assert_array_equal(c2w[0, :3, :3], np.eye(3))
    np.testing.assert_array_equal(c2w[1, :3, :3], [[0, 0, -1], [-1, 0, 0], [0, 1, 0]])
    np.testing.assert_array_equal(c2w[:, :3, 3], [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(c2w[:, 3], [[0, 0, 0, 1]] * 2)


def test_llff_split_poses_intrinsics_and_upright_frame(tmp_path, rng):
    """Every 8th image (0, 8, 16) is test, the rest train, no val; the poses are the written
    ones up to one rigid motion (relative poses kept) that puts the cameras' mean centre at
    the origin, their mean up on +Z and their mean view on +Y; f and the centre from hwf."""
    from drnerf.loaders import has_split

    c2w = forward_poses(17, rng)
    images = write_llff(tmp_path, rng, c2w)
    train, test = load_dataset(tmp_path, "train"), load_dataset(tmp_path, "test")
    assert train.format == "llff" and len(test) == 3 and len(train) == 14
    assert test.names == [f"images/IMG_{i:04d}.JPG.png" for i in (0, 8, 16)]
    assert not has_split(tmp_path, "val") and has_split(tmp_path, "test")
    assert not has_split(tmp_path, "scene")       # a capture has no scene file's cameras
    from drnerf.viewer.app import load_splits
    assert sorted(load_splits(tmp_path)) == ["test", "train"]     # drnerf view DATA
    np.testing.assert_allclose(test.images[1, ..., :3], images[("images", 8)], atol=1e-6)
    np.testing.assert_array_equal(test.images[..., 3], 1.0)
    K = train.intrinsics[0]
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (7.0, 7.0, 4.0, 3.0, 8, 6)
    got = np.concatenate([test.c2w[:1], train.c2w[:7], test.c2w[1:2]])   # poses 0 .. 8
    for i in range(9):
        np.testing.assert_allclose(np.linalg.inv(got[0]) @ got[i],
                                   np.linalg.inv(c2w[0]) @ c2w[i], atol=1e-9)
    every = np.concatenate([got, train.c2w[7:], test.c2w[2:]])
    np.testing.assert_allclose(every[:, :3, 3].mean(axis=0), 0.0, atol=1e-9)
    up, view = every[:, :3, 1].mean(axis=0), -every[:, :3, 2].mean(axis=0)
    np.testing.assert_allclose(up / np.linalg.norm(up), [0, 0, 1], atol=1e-9)
    assert view[1] > 0.99 and abs(view[2]) < 0.2 and abs(view[0]) < 1e-9


def test_llff_forward_facing_box_holds_every_frustum_between_its_bounds(tmp_path, rng):
    """Two cameras at one pose (the frame is then the camera's own, looking along +Y with up
    +Z), f = 7 on 8x6 pixels, bounds 1 and 5: the box spans x in ±5·4/7, y in [0.9, 5], z in
    ±5·3/7."""
    from drnerf.camera import look_at

    write_llff(tmp_path, rng, np.stack([look_at(np.array([3.0, 1.0, 0.0]), np.zeros(3))] * 2))
    ds = load_dataset(tmp_path, "train")
    np.testing.assert_allclose(ds.aabb, [[-20 / 7, 0.9, -15 / 7], [20 / 7, 5.0, 15 / 7]],
                               atol=1e-9)
    assert ds.near is None and ds.far is None


def test_llff_cameras_around_an_object_get_the_cube_about_it(tmp_path, rng):
    """A ring of 16 cameras of radius 4 about (5, -2, 1), looking at it: in the upright frame
    that point is the origin and the box the cube of half-size 2 about it."""
    from drnerf.camera import look_at

    centre = np.array([5.0, -2.0, 1.0])
    c2w = np.stack([look_at(centre + 4.0 * np.array([math.cos(a), math.sin(a), 0.2]), centre)
                    for a in np.linspace(0, 2 * math.pi, 16, endpoint=False)])
    write_llff(tmp_path, rng, c2w)
    ds = load_dataset(tmp_path, "test")
    r = 4.0 * math.sqrt(1.04)
    np.testing.assert_allclose(ds.aabb, [[-r / 2, -r / 2, -0.8 - r / 2],
                                         [r / 2, r / 2, -0.8 + r / 2]], atol=1e-9)


def test_llff_downscale_prefers_the_published_smaller_images(tmp_path, rng):
    """--downscale 2 reads images_2/ when it holds every image (focal and centre scaled by
    its size); without it, images/ area-downscaled."""
    c2w = forward_poses(3, rng)
    images = write_llff(tmp_path / "a", rng, c2w, folders=("images", "images_2"))
    ds = load_dataset(tmp_path / "a", "train", downscale=2)
    np.testing.assert_allclose(ds.images[0, ..., :3], images[("images_2", 1)], atol=1e-6)
    K = ds.intrinsics[0]
    assert (K.fx, K.cx, K.cy, K.width, K.height) == (3.5, 2.0, 1.5, 4, 3)
    images = write_llff(tmp_path / "b", rng, c2w)
    ds = load_dataset(tmp_path / "b", "train", downscale=2)
    full = np.concatenate([images[("images", 1)], np.ones((6, 8, 1), np.float32)], axis=-1)
    np.testing.assert_allclose(ds.images[0], downscale_rgba(full, 2), atol=1e-6)
    assert (ds.intrinsics[0].fx, ds.intrinsics[0].width) == (3.5, 4)
    assert not any("not 1/2" in n for n in ds.notes)


def test_a_predownscaled_folder_of_another_size_is_noted(tmp_path, rng):
    """images_2/ that holds quarter-size images (16x12 of a declared 64x48): read as they
    are, the intrinsics scaled to them (focal 28 -> 7), and one note says so; half-size ones
    give no note."""
    import shutil

    c2w = forward_poses(3, rng)
    write_llff(tmp_path, rng, c2w, h=48, w=64, focal=28.0, folders=("images", "images_4"))
    shutil.move(tmp_path / "images_4", tmp_path / "images_2")
    ds = load_dataset(tmp_path, "train", downscale=2)
    K = ds.intrinsics[0]
    assert (K.fx, K.width, K.height) == (7.0, 16, 12)
    assert [n for n in ds.notes if "images_2/" in n] == [
        "note: images_2/ holds 16x12 images, 1/4 of the 64x48 the capture declares, not 1/2: "
        "training runs at 16x12 (the intrinsics follow the images)"]


def test_llff_bad_input_is_one_line(tmp_path, rng, monkeypatch, capsys):
    c2w = forward_poses(3, rng)
    write_llff(tmp_path, rng, c2w, folders=("images_4",))
    with pytest.raises(UserError, match=r"no images/ folder.*images_4: pass --downscale"):
        load_dataset(tmp_path, "train")
    (tmp_path / "images").mkdir()
    write_png(tmp_path / "images" / "a.png", rgba_image(rng, 6, 8)[..., :3])
    with pytest.raises(UserError, match="3 poses but 1 images"):
        load_dataset(tmp_path, "train")
    assert main(["train", str(tmp_path), "--out", str(tmp_path / "run")]) == 2
    assert "3 poses but 1 images" in capsys.readouterr().err
    arr = np.load(tmp_path / "poses_bounds.npy")
    np.save(tmp_path / "poses_bounds.npy", arr[:, :15])
    with pytest.raises(UserError, match=r"expected an \(n, 17\) array"):
        load_dataset(tmp_path, "train")
    bad = arr.copy()
    bad[1, 15:] = (2.0, 1.0)
    np.save(tmp_path / "poses_bounds.npy", bad)
    with pytest.raises(UserError, match="0 < near < far"):
        load_dataset(tmp_path, "train")
    bad[1, 15:], bad[0, 3] = (1.0, 2.0), np.nan
    np.save(tmp_path / "poses_bounds.npy", bad)
    with pytest.raises(UserError, match="NaN or inf"):
        load_dataset(tmp_path, "train")
    (tmp_path / "poses_bounds.npy").write_bytes(b"not numpy")
    with pytest.raises(UserError, match="not a numpy array file"):
        load_dataset(tmp_path, "train")
    with pytest.raises(UserError, match="has no split 'val'"):
        write_llff(tmp_path / "ok", rng, c2w)
        load_dataset(tmp_path / "ok", "val")
    import drnerf.io

    monkeypatch.setattr(drnerf.io, "available_memory", lambda: 1000)
    with pytest.raises(UserError, match=r"need .* GB at --downscale 1, .* free: pass a larger"):
        load_dataset(tmp_path / "ok", "train")


def write_depth_views(src, c2w, rng):
    """A drnerf-layout dataset of 8x6 views at poses ``c2w``: the first 8 ``train``, the rest
    ``test``, each an opaque PNG and an EXR with depth Z in [2, 4] (0 at pixel (0, 0), a miss).
    Returns the depth maps in view order."""
    depths = []
    for split, idx in (("train", range(8)), ("test", range(8, len(c2w)))):
        (src / split).mkdir(parents=True)
        frames = []
        for i in idx:
            img = rgba_image(rng, 6, 8)
            img[..., 3] = 1.0
            write_png(src / split / f"r_{i}.png", img)
            z = rng.uniform(2, 4, size=(6, 8)).astype(np.float32)
            z[0, 0] = 0.0
            depths.append(z)
            write_exr(src / split / f"r_{i}.exr", {"R": img[..., 0], "G": img[..., 1],
                                                  "B": img[..., 2], "A": img[..., 3], "Z": z},
                      half=False)
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": c2w[i].tolist()})
        (src / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": 1.0,
                                                                  "frames": frames}))
    return depths


def check_written_again(test, src, c2w):
    """The test split of :func:`write_depth_views`' dataset written again as LLFF or COLMAP
    data: views 0 and 8 of the split order, with the source's images, relative pose and
    focal length."""
    assert test.names == ["images/view_0000.png", "images/view_0008.png"]
    np.testing.assert_allclose(test.images, load_dataset(src, "train").images[:1].tolist()
                               + load_dataset(src, "test").images[:1].tolist(), atol=1e-6)
    np.testing.assert_allclose(np.linalg.inv(test.c2w[0]) @ test.c2w[1],
                               np.linalg.inv(c2w[0]) @ c2w[8], atol=1e-9)
    assert test.intrinsics[0].fx == pytest.approx(4.0 / math.tan(0.5))


def test_make_llff_writes_a_dataset_the_llff_loader_reads_back(tmp_path, rng):
    """scripts/make_llff.py on a drnerf-layout dataset (PNG, EXR with depth Z): the LLFF
    folder's test split is views 0 and 8 of the split order train, test; their images, the
    relative pose and the intrinsics are the source's, and the bounds are the depth's 0.1th
    and 99.9th percentiles over the pixels that hit."""
    from script_module import load_script

    src, c2w = tmp_path / "src", forward_poses(10, rng)
    depths = write_depth_views(src, c2w, rng)
    assert load_script("make_llff").main([str(src), str(tmp_path / "llff")]) == 0
    test = load_dataset(tmp_path / "llff", "test")
    check_written_again(test, src, c2w)
    bds = np.load(tmp_path / "llff" / "poses_bounds.npy")[:, 15:]
    np.testing.assert_allclose(bds[3], np.percentile(depths[3][depths[3] > 0], [0.1, 99.9]))



def test_make_nerfstudio_writes_a_capture_the_loader_reads_back(tmp_path, rng):
    """scripts/make_nerfstudio.py on a drnerf-layout dataset: the transforms.json's test split
    is views 0 and 8 with the source's images, relative pose and intrinsics; with --points,
    the first view's points lie at depths its EXR holds (along its optical axis), and the
    forward-facing capture is bounded by them."""
    from script_module import load_script

    from drnerf.loaders import _ply_points, points_depth_bounds

    src, c2w = tmp_path / "src", forward_poses(10, rng)
    depths = write_depth_views(src, c2w, rng)
    out = tmp_path / "ns"
    assert load_script("make_nerfstudio").main([str(src), str(out), "--points", "5"]) == 0
    test = load_dataset(out, "test")
    assert test.format == "nerfstudio"
    check_written_again(test, src, c2w)
    meta = json.loads((out / "transforms.json").read_text())
    xyz, notes = _ply_points(out, meta, "x")
    assert xyz.shape == (50, 3) and notes == []
    z = (xyz[:5] - c2w[0][:3, 3]) @ -c2w[0][:3, 2]
    assert np.abs(z[:, None] - depths[0][depths[0] > 0][None]).min(axis=1).max() < 1e-4
    bds = points_depth_bounds(c2w, [test.intrinsics[0]] * 10, xyz)        # the 10 views' own
    assert test.forward_facing and test.depth_bounds == (bds[:, 0].min(), bds[:, 1].max())

def test_llff_forward_facing_orbit_is_a_spiral_about_the_mean_camera(tmp_path, rng):
    """Nine cameras looking along -Z with up +Y, one at the origin and eight on a circle of
    radius 0.2 about it, 0.1 forward and back in turn, bounds 1 and 5. The upright frame
    maps (x, y, z) to (x, -z, y). The train split (views 1-7) circles its mean camera (their
    mean centre m, looking along +Y, up +Z) with radius the 90th percentile of their
    distances from m across the view, moving along it by the 90th percentile of their
    offsets along it (depth sin 2a), looking at the focus depth 1 / (0.25 / 1 + 0.75 / 5) =
    2.5 ahead."""
    from drnerf.views import orbit_defaults, sensor_circle_views

    eyes = np.array([np.zeros(3)] + [np.array([0.2 * math.cos(a), 0.2 * math.sin(a),
                                               0.1 * (-1) ** k])
                                     for k, a in enumerate(np.linspace(0, 2 * math.pi, 8,
                                                                       endpoint=False))])
    c2w = np.stack([np.eye(4)] * 9)
    c2w[:, :3, 3] = eyes
    write_llff(tmp_path, rng, c2w)
    ds = load_dataset(tmp_path, "train")
    assert ds.forward_facing and ds.depth_bounds == (1.0, 5.0)
    upright = eyes[1:8][:, [0, 2, 1]] * [1.0, -1.0, 1.0]
    m = upright.mean(axis=0)
    d = orbit_defaults(ds)
    want = np.eye(4)
    want[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    want[:3, 3] = m
    np.testing.assert_allclose(d["sensor"], want, atol=1e-9)
    r = np.percentile(np.linalg.norm((upright - m)[:, [0, 2]], axis=1), 90)
    depth = np.percentile(np.abs((upright - m)[:, 1]), 90)
    assert 0.19 < r < 0.23 and 0.09 < depth < 0.12
    assert d["radius"] == pytest.approx(r) and d["depth"] == pytest.approx(depth)
    np.testing.assert_allclose(d["target"], m + [0.0, 2.5, 0.0], atol=1e-9)
    views = sensor_circle_views(6, d["sensor"], d["target"], d["radius"], d["K"], d["depth"])
    eyes_out = np.array([v.c2w[:3, 3] for v in views]) - m
    a = 2 * math.pi * np.arange(6) / 6
    np.testing.assert_allclose(eyes_out[:, [0, 2]], r * np.stack([np.cos(a), np.sin(a)], 1),
                               atol=1e-9)
    np.testing.assert_allclose(eyes_out[:, 1], depth * np.sin(2 * a), atol=1e-9)


def test_llff_refuses_what_published_loaders_would_read_wrong(tmp_path, rng):
    """Each in one line: an empty file, a .npz, integer poses, one image, a mirrored or
    singular rotation, rotated images (another aspect ratio than [H, W]); a macOS '._' file
    is not an image; each row's focal gives its own intrinsics; the run records the frame."""
    c2w = forward_poses(4, rng)
    write_llff(tmp_path / "ok", rng, c2w)
    arr = np.load(tmp_path / "ok" / "poses_bounds.npy")

    def refused(name, match, rows=None, raw=None, setup=None):
        root = tmp_path / name
        write_llff(root, rng, c2w)
        if raw is not None:
            (root / "poses_bounds.npy").write_bytes(raw)
        elif rows is not None:
            np.save(root / "poses_bounds.npy", rows)
        if setup is not None:
            setup(root)
        with pytest.raises(UserError, match=match):
            load_dataset(root, "train")

    refused("empty", "not a numpy array file", raw=b"")
    refused("npz", r"a numpy archive \(.npz\)",
            setup=lambda r: np.savez(r / "x.npz", a=arr) or (r / "x.npz").replace(
                r / "poses_bounds.npy"))
    refused("int", "stored as int64", rows=arr.astype(np.int64))
    refused("one", "one image; LLFF data needs at least 2", rows=arr[:1])
    mirror = arr.copy()
    mirror[1, [0, 5, 10, 1, 6, 11]] = mirror[1, [1, 6, 11, 0, 5, 10]]   # down <-> right
    refused("mirror", "row 1's pose is not a rotation", rows=mirror)
    zero = arr.copy()
    zero[2, [0, 1, 2, 5, 6, 7, 10, 11, 12]] = 0.0
    refused("zero", "row 2's pose is not a rotation", rows=zero)
    tall = arr.copy()
    tall[:, [4, 9]] = tall[:, [9, 4]]                                  # [W, H] for [H, W]
    refused("rot90", "row 0 declares 6x8 images, but 'images/IMG_0001.JPG.png' is 8x6", rows=tall)
    write_png(tmp_path / "ok" / "images" / "._IMG_0000.JPG.png", rgba_image(rng, 6, 8)[..., :3])
    focal = arr.copy()
    focal[2, 14] = 14.0                                                # row 2: twice the focal
    np.save(tmp_path / "ok" / "poses_bounds.npy", focal)
    ds = load_dataset(tmp_path / "ok", "train")
    assert [K.fx for K in ds.intrinsics] == [7.0, 14.0, 7.0]
    np.testing.assert_allclose(ds.world_from_file @ c2w[1], ds.c2w[0], atol=1e-9)


def test_nerfstudio_opencv_distortion_is_removed_as_images_load(tmp_path):
    """A photograph through OpenCV distortion (k1, k2, p1, p2, as ns-process-data writes
    them) of a smooth pattern f of the normalised ray: the loaded image is f at each pixel
    centre's pinhole ray, to PNG precision and bilinear sampling. The photograph is made by
    inverting the model by fixed-point iteration (the loader only applies it forwards).
    Fisheye models and k4 are refused in one line."""
    from drnerf.loaders import distort_normalized

    w, h, fx, cx, cy = 32, 24, 20.0, 16.0, 12.0
    coeffs = (-0.2, 0.05, 0.0, 0.01, -0.005)

    def pattern(x, y):
        return np.stack([0.5 + 0.4 * np.sin(3 * x) * np.cos(2 * y), 0.5 + 0.3 * x * y,
                         0.5 + 0.4 * np.cos(2 * x + y)], axis=-1)

    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    xd, yd = (u - cx) / fx, (v - cy) / fx
    x, y = xd.copy(), yd.copy()
    for _ in range(100):                                    # solve distort(x, y) = (xd, yd)
        ex, ey = distort_normalized(x, y, coeffs)
        x, y = x - (ex - xd), y - (ey - yd)
    assert np.abs(np.stack(distort_normalized(x, y, coeffs)) - np.stack([xd, yd])).max() < 1e-9
    (tmp_path / "images").mkdir()
    write_png(tmp_path / "images" / "a.png", pattern(x, y).astype(np.float32))
    meta = {"camera_model": "OPENCV", "fl_x": fx, "fl_y": fx, "cx": cx, "cy": cy, "w": w, "h": h,
            "k1": coeffs[0], "k2": coeffs[1], "p1": coeffs[3], "p2": coeffs[4],
            "frames": [{"file_path": "images/a.png", "transform_matrix": pose(0).tolist()}],
            "test_filenames": ["images/a.png"]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    got = load_dataset(tmp_path, "test").images[0, ..., :3]
    want = pattern((u - cx) / fx, (v - cy) / fx)
    inside = (slice(3, -3), slice(3, -3))
    assert np.abs(got[inside] - want[inside]).max() < 0.012
    assert np.abs(load_dataset(tmp_path, "test").images[0, ..., :3] - pattern(x, y)).max() > 0.05
    path = tmp_path / "transforms.json"
    for extra, match in (({"camera_model": "OPENCV_FISHEYE"}, "camera_model OPENCV_FISHEYE"),
                         ({"k4": 0.01}, "k4=0.01 is a fisheye coefficient")):
        path.write_text(json.dumps({**meta, **extra}))      # file-wide: the file's fault
        with pytest.raises(UserError) as info:
            load_dataset(tmp_path, "test")
        assert str(info.value).startswith(f"{path}: {match}"), str(info.value)
        frame = {**meta["frames"][0], **extra}               # the frame's own key: the frame's
        path.write_text(json.dumps({**meta, "frames": [frame]}))
        with pytest.raises(UserError) as info:
            load_dataset(tmp_path, "test")
        assert str(info.value).startswith(f"{path} frame 'images/a.png': {match}")


def test_a_split_too_large_for_memory_is_one_line_for_every_format(tmp_path, rng, monkeypatch):
    import drnerf.io

    write_blender(tmp_path / "bl", rng, splits=("train",))
    write_nerfstudio(tmp_path / "ns", rng, n=3)
    monkeypatch.setattr(drnerf.io, "available_memory", lambda: 1000)
    for root in ("bl", "ns"):
        with pytest.raises(UserError, match=r"images of .* need .* GB at --downscale 1"):
            load_dataset(tmp_path / root, "train")


def test_nerfstudio_downscaled_folders_split_lists_and_coefficients(tmp_path, rng):
    """--downscale 2 reads images_2/ when it holds every frame (intrinsics scaled to its
    size), also without images/; a split list naming a file no frame has is one line; a
    frame's "k1": null keeps the file's k1; a distortion that folds over in the image is
    refused."""
    write_nerfstudio(tmp_path / "ns", rng, n=3, h=8, w=10)
    meta = json.loads((tmp_path / "ns" / "transforms.json").read_text())
    (tmp_path / "ns" / "images_2").mkdir()
    small = {}
    for i in range(3):
        small[i] = rgba_image(rng, 4, 5)[..., :3]
        write_png(tmp_path / "ns" / "images_2" / f"f_{i:02d}.png", small[i])
    for p in (tmp_path / "ns" / "images").iterdir():
        p.unlink()
    (tmp_path / "ns" / "images").rmdir()
    ds = load_dataset(tmp_path / "ns", "train", downscale=2)
    np.testing.assert_allclose(ds.images[0, ..., :3], small[1], atol=1e-6)
    K = ds.intrinsics[0]
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (5.0, 6.0, 1.0, 0.75, 5, 4)
    with pytest.raises(UserError, match=r"f_01.png.* does not exist"):
        load_dataset(tmp_path / "ns", "train")                     # images/ is gone
    _rewrite(tmp_path / "ns" / "transforms.json",
             lambda m: m.update(train_filenames=["images/f_01.png", "images/nope.png"]))
    with pytest.raises(UserError, match=r"train_filenames lists 1 file\(s\) no frame has "
                                        r"\(first: 'images/nope.png'\)"):
        load_dataset(tmp_path / "ns", "train", downscale=2)
    meta["k1"] = -2.0
    (tmp_path / "ns2").mkdir()
    (tmp_path / "ns2" / "images").mkdir()
    for fr in meta["frames"]:
        write_png(tmp_path / "ns2" / fr["file_path"], rgba_image(rng, 8, 10)[..., :3])
    (tmp_path / "ns2" / "transforms.json").write_text(json.dumps(meta))
    with pytest.raises(UserError, match=r"k1=-2.*folds over inside the image"):
        load_dataset(tmp_path / "ns2", "train")
    meta["k1"] = 0.1
    meta["frames"][1]["k1"] = None                                  # inherits 0.1
    (tmp_path / "ns2" / "transforms.json").write_text(json.dumps(meta))
    ds = load_dataset(tmp_path / "ns2", "train")
    plain = json.loads(json.dumps(meta))
    plain["frames"][1].pop("k1")
    (tmp_path / "ns2" / "transforms.json").write_text(json.dumps(plain))
    np.testing.assert_array_equal(load_dataset(tmp_path / "ns2", "train").images, ds.images)


# ------------------------------------------------------------------ layouts as tools write them

def test_blender_layouts_of_jpegs_with_and_without_the_extension(tmp_path, rng):
    """A Blender layout of JPEGs: a file_path naming 'r_0.jpg' reads that file, one without
    an extension finds 'r_0.jpg' when there is no 'r_0.png'; the same pixels either way."""
    import imageio.v3 as iio

    write_blender(tmp_path, rng, splits=("train",))
    meta = json.loads((tmp_path / "transforms_train.json").read_text())
    for i in range(2):
        rgb = np.round(rng.uniform(0, 255, (8, 6, 3))).astype(np.uint8)
        (tmp_path / "train" / f"r_{i}.png").unlink()
        iio.imwrite(tmp_path / "train" / f"r_{i}.jpg", rgb, quality=95)
    bare = load_dataset(tmp_path, "train")
    assert bare.names == ["train/r_0.jpg", "train/r_1.jpg"]
    for fr in meta["frames"]:
        fr["file_path"] += ".jpg"
    (tmp_path / "transforms_train.json").write_text(json.dumps(meta))
    named = load_dataset(tmp_path, "train")
    np.testing.assert_array_equal(named.images, bare.images)
    (tmp_path / "train" / "r_1.jpg").unlink()
    with pytest.raises(UserError, match=r"image '.*r_1.jpg' does not exist"):
        load_dataset(tmp_path, "train")
    meta["frames"][1]["file_path"] = "./train/r_1"
    (tmp_path / "transforms_train.json").write_text(json.dumps(meta))
    with pytest.raises(UserError, match=r"image '.*r_1.png' does not exist \(nor .jpg, .jpeg\)"):
        load_dataset(tmp_path, "train")


def test_an_empty_val_split_is_no_val_split(tmp_path, rng):
    """transforms_val.json with no frames: validation falls back to the test views, as when
    the file is missing."""
    from drnerf.loaders import has_split
    from drnerf.train import TrainConfig, load_val_split

    write_blender(tmp_path, rng, splits=("train", "test"))
    (tmp_path / "transforms_val.json").write_text(json.dumps({"camera_angle_x": 0.9,
                                                              "frames": []}))
    assert not has_split(tmp_path, "val") and has_split(tmp_path, "test")
    ds, note = load_val_split(tmp_path, TrainConfig())
    assert ds.split == "test" and note.startswith("no val split: validating on test views")


def test_instant_ngp_transforms_with_an_angle_only(tmp_path, rng):
    """instant-ngp's transforms.json may give camera_angle_x without fl_x, w, h: the size
    comes from the images, the focal from the angle (f = W / (2 tan(angle / 2)));
    is_fisheye true (its colmap2nerf flag) is refused."""
    meta = write_nerfstudio(tmp_path, rng)
    for k in ("fl_x", "fl_y", "cx", "cy", "w", "h"):
        meta.pop(k)
    meta.update(camera_angle_x=0.9, aabb_scale=16, scale=0.33, offset=[0.5, 0.5, 0.5])
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    ds = load_dataset(tmp_path, "train")
    K = ds.intrinsics[0]
    assert (K.width, K.height) == (5, 4)
    assert K.fx == pytest.approx(2.5 / math.tan(0.45)) and (K.cx, K.cy) == (2.5, 2.0)
    (tmp_path / "transforms.json").write_text(json.dumps({**meta, "is_fisheye": True}))
    with pytest.raises(UserError, match=r"camera_model fisheye \(is_fisheye\) is not supported"):
        load_dataset(tmp_path, "train")


def test_instant_ngp_aabb_scale_up_to_1_is_the_cube_it_marches(tmp_path, rng):
    """instant-ngp maps a point p of the file to s p + o (scale s = 0.33, offset o = ½ by
    default) and marches the cube of side a = aabb_scale about (½, ½, ½): the box is
    [(½ − a/2 − o) / s, (½ + a/2 − o) / s] per axis. By hand: a = 1 with the defaults gives
    ±0.5 / 0.33 = ±1.51515; a = 0.5, s = 0.5, o = (½, 0.3, 1): x ±0.5, y [−0.1, 0.9], z
    [−1.5, −0.5]. a above 1 (the scene goes on beyond the unit cube) leaves the capture
    bounded as one without a box, and says so. A nerfstudio file and a Blender one alike; an
    aabb, near or far of the file's own wins; bad numbers are one line."""
    from drnerf.loaders import instant_ngp_box

    meta = write_nerfstudio(tmp_path / "ns", rng)
    guess = load_dataset(tmp_path / "ns", "train")
    (tmp_path / "ns" / "transforms.json").write_text(json.dumps({**meta, "aabb_scale": 1}))
    ds = load_dataset(tmp_path / "ns", "train")
    np.testing.assert_allclose(ds.aabb, [[-0.5 / 0.33] * 3, [0.5 / 0.33] * 3], rtol=1e-12)
    assert not ds.box_guessed
    assert any("instant-ngp's cube of aabb_scale 1 (scale 0.33, offset 0.5, 0.5, 0.5), "
               "(-1.515, -1.515, -1.515) - (1.515, 1.515, 1.515) in the files' frame" in n
               for n in ds.notes)
    (tmp_path / "ns" / "transforms.json").write_text(json.dumps({**meta, "aabb_scale": 16}))
    ds = load_dataset(tmp_path / "ns", "train")
    np.testing.assert_array_equal(ds.aabb, guess.aabb)
    assert ds.box_guessed == guess.box_guessed
    assert any("aabb_scale 16 says the scene goes on beyond its unit cube" in n
               for n in ds.notes)
    odd = {"scale": 0.5, "offset": [0.5, 0.3, 1.0]}
    np.testing.assert_allclose(instant_ngp_box(odd, "f", 2.0),
                               [[-2.0, -1.6, -3.0], [2.0, 2.4, 1.0]], atol=1e-12)
    own = {**meta, "aabb_scale": 1, "aabb": [[-1, -1, -1], [1, 1, 1]]}
    (tmp_path / "ns" / "transforms.json").write_text(json.dumps(own))
    ds = load_dataset(tmp_path / "ns", "train")
    np.testing.assert_array_equal(ds.aabb, [[-1, -1, -1], [1, 1, 1]])
    assert not any("instant-ngp" in n for n in ds.notes)
    write_blender(tmp_path / "bl", rng)
    _rewrite(tmp_path / "bl" / "transforms_train.json",
             lambda m: m.update(aabb_scale=0.5, **odd))
    ds = load_dataset(tmp_path / "bl", "train")
    np.testing.assert_allclose(ds.aabb, [[-0.5, -0.1, -1.5], [0.5, 0.9, -0.5]], atol=1e-12)
    assert (ds.near, ds.far) == (None, None)              # not the published 2 / 6
    for bad, words in (({"aabb_scale": 0}, "aabb_scale must be a positive number"),
                       ({"aabb_scale": "big"}, "aabb_scale must be a positive number"),
                       ({"aabb_scale": 4, "scale": -1}, "scale .-1. must be positive"),
                       ({"aabb_scale": 1, "offset": [0.5, 0.5]}, "offset 3 numbers")):
        (tmp_path / "ns" / "transforms.json").write_text(json.dumps({**meta, **bad}))
        with pytest.raises(UserError, match=words) as e:
            load_dataset(tmp_path / "ns", "train")
        assert "transforms.json" in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("matrix, words", [
    ([[0, 0, 0, 0]] * 3 + [[0, 0, 0, 1]], "is singular"),
    (np.diag([1.0, 2.0, 1.0, 1.0]).tolist(), "is not a rotation (times one scale)"),
    ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4], [0, 0, 1, 1]], "not 0 0 0 1"),
])
def test_a_pose_that_is_not_a_camera_is_refused(tmp_path, rng, matrix, words):
    write_blender(tmp_path, rng, splits=("train",))
    meta = json.loads((tmp_path / "transforms_train.json").read_text())
    meta["frames"][1]["transform_matrix"] = matrix
    (tmp_path / "transforms_train.json").write_text(json.dumps(meta))
    with pytest.raises(UserError, match=r"transforms_train.json frame 1: .*" + re.escape(words)):
        load_dataset(tmp_path, "train")


def test_a_uniformly_scaled_pose_loads_as_its_rotation(tmp_path, rng):
    write_blender(tmp_path, rng, splits=("train",))
    meta = json.loads((tmp_path / "transforms_train.json").read_text())
    m = np.array(meta["frames"][1]["transform_matrix"], np.float64)
    m[:3, :3] *= 3.0
    meta["frames"][1]["transform_matrix"] = m.tolist()
    (tmp_path / "transforms_train.json").write_text(json.dumps(meta))
    np.testing.assert_allclose(load_dataset(tmp_path, "train").c2w[1], pose(1), atol=1e-12)


def test_frames_with_a_time_are_named_as_a_dynamic_scene(tmp_path, rng, capsys):
    """D-NeRF's frames carry a 'time': the loader says that one static field is trained of
    them, and training logs it; frames without one get no note."""
    write_blender(tmp_path, rng, splits=("train",))
    assert load_dataset(tmp_path, "train").notes == []
    meta = json.loads((tmp_path / "transforms_train.json").read_text())
    meta["frames"][0]["time"] = 0.0
    meta["frames"][1]["time"] = 1.0
    (tmp_path / "transforms_train.json").write_text(json.dumps(meta))
    line = ("2 of the 2 frames of transforms_train.json carry a 'time' (a dynamic scene, as "
            "D-NeRF's): drnerf trains one static field of them")
    assert load_dataset(tmp_path, "train").notes == [line]
    assert main(["train", str(tmp_path), "--out", str(tmp_path / "run"), "--config", "fast",
                 "--iters", "1", "--val-every", "0", "--no-progress"]) == 0
    assert line in capsys.readouterr().out.splitlines()


def test_a_mirrored_blender_pose_is_refused_naming_its_frame(tmp_path, rng):
    """A transform_matrix whose 3x3 part has determinant -1 (a camera seen in a mirror, whose
    image would render flipped) is refused in one line naming the frame."""
    from drnerf.loaders import load_dataset

    write_blender(tmp_path, rng)
    meta = json.loads((tmp_path / "transforms_train.json").read_text())
    m = np.array(meta["frames"][1]["transform_matrix"])
    m[:3, 0] *= -1.0
    meta["frames"][1]["transform_matrix"] = m.tolist()
    (tmp_path / "transforms_train.json").write_text(json.dumps(meta))
    with pytest.raises(UserError, match=r"frame 1: the 3x3 part of transform_matrix is a mirror"):
        load_dataset(tmp_path, "train")


def test_nerfstudio_downscaled_folder_counts_for_the_whole_capture(tmp_path, rng):
    """images_2/ missing one train frame's image: no split reads images_2/ (the test split,
    whose images are all there, reads images/ too), and each split's log names the folder's
    count; complete, both splits read it without a note."""
    meta = write_nerfstudio(tmp_path, rng, n=9)
    (tmp_path / "images_2").mkdir()
    for i in range(9):
        write_png(tmp_path / "images_2" / f"f_{i:02d}.png", np.full((2, 2, 3), 0.5, np.float32))
    for split in ("train", "test"):
        ds = load_dataset(tmp_path, split, downscale=2)
        assert all(n.startswith("images_2/") for n in ds.names)
        assert not any("images_2/ holds" in n for n in ds.notes)
    train = load_dataset(tmp_path, "train")
    missing = train.names[0].split("/")[-1]
    (tmp_path / "images_2" / missing).unlink()
    for split in ("train", "test"):
        ds = load_dataset(tmp_path, split, downscale=2)
        assert all(n.startswith("images/") for n in ds.names), ds.names
        assert "images_2/ holds 8 of the capture's 9 images: every split reads images/, " \
               "downscaled by 2 here" in ds.notes
    assert len(meta["frames"]) == 9
