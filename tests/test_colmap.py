"""COLMAP sparse models (drnerf.colmap) and COLMAP captures (drnerf.loaders), on small models
written in temporary folders: bytes packed by hand in COLMAP's layout, text files written by
hand, and drnerf.colmap.write_model."""
import json
import math
import struct

import numpy as np
import pytest

from drnerf.camera import GL_TO_OPENCV, Intrinsics, look_at
from drnerf.cli import main
from drnerf.colmap import (Camera, Image, quaternion_to_rotation, read_model,
                           rotation_to_quaternion, write_model)
from drnerf.errors import UserError
from drnerf.io import write_png
from drnerf.loaders import load_dataset, looks_one_way, undistort_image


def test_quaternions_by_hand_and_back():
    """(cos 45°, 0, 0, sin 45°) turns +X onto +Y; (0, 1, 0, 0) is a half turn about X; every
    rotation (half turns included, where the trace is -1) comes back from its quaternion."""
    s = math.sqrt(0.5)
    np.testing.assert_allclose(quaternion_to_rotation([s, 0, 0, s]),
                               [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(quaternion_to_rotation([0, 1, 0, 0]), np.diag([1, -1, -1]),
                               atol=1e-15)
    np.testing.assert_allclose(quaternion_to_rotation([2, 0, 0, 0]), np.eye(3))   # normalised
    rng = np.random.default_rng(3)
    rots = [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1]), np.eye(3)]
    for _ in range(200):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        rots.append(q * np.sign(np.linalg.det(q)))
    for R in rots:
        q = rotation_to_quaternion(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(quaternion_to_rotation(q), R, atol=1e-12)


def _pack_model(folder, trailing=b""):
    """cameras.bin, images.bin, points3D.bin packed field by field as COLMAP writes them:
    a PINHOLE camera 1 (40x30, fx 50, fy 52, cx 20.5, cy 14.5) and an OPENCV camera 7; two
    images (ids 5 and 2) with 2D points naming 3D points 11, 12 and -1 (none)."""
    folder.mkdir(parents=True)
    cams = struct.pack("<Q", 2)
    cams += struct.pack("<iiQQ", 1, 1, 40, 30) + struct.pack("<4d", 50, 52, 20.5, 14.5)
    cams += struct.pack("<iiQQ", 7, 4, 40, 30) + struct.pack("<8d", 50, 50, 20, 15, 0.1,
                                                             -0.01, 0.001, 0.002)
    (folder / "cameras.bin").write_bytes(cams)
    ims = struct.pack("<Q", 2)
    ims += struct.pack("<idddddddi", 5, 1, 0, 0, 0, 0.5, -1, 2, 1) + b"b.png\0"
    ims += struct.pack("<Q", 3) + struct.pack("<ddq", 1, 2, 11) + struct.pack("<ddq", 3, 4, -1)
    ims += struct.pack("<ddq", 5, 6, 12)
    ims += struct.pack("<idddddddi", 2, 0, 0, 1, 0, 0, 0, 3, 7) + b"a.png\0"
    ims += struct.pack("<Q", 0)
    (folder / "images.bin").write_bytes(ims + trailing)
    pts = struct.pack("<Q", 2)
    pts += struct.pack("<QdddBBBdQ", 11, 1, 2, 3, 9, 9, 9, 0.5, 1) + struct.pack("<ii", 5, 0)
    pts += struct.pack("<QdddBBBdQ", 12, -1, 0, 7, 9, 9, 9, 0.5, 0)
    (folder / "points3D.bin").write_bytes(pts)


def test_binary_model_packed_by_hand():
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        folder = Path(d) / "sparse" / "0"
        _pack_model(folder)
        cams, images, points = read_model(folder)
    assert cams[1].model == "PINHOLE" and (cams[1].width, cams[1].height) == (40, 30)
    assert cams[1].focal() == (50.0, 52.0) and cams[1].param("cx") == 20.5
    assert cams[1].opencv_coefficients("here") is None
    assert cams[7].model == "OPENCV"
    assert cams[7].opencv_coefficients("here") == (0.1, -0.01, 0.0, 0.001, 0.002)
    assert sorted(images) == [2, 5] and images[5].name == "b.png" and images[2].camera_id == 7
    np.testing.assert_array_equal(images[5].point3d_ids, [11, -1, 12])
    assert images[2].point3d_ids.size == 0
    np.testing.assert_array_equal(images[5].world_to_camera()[:3, 3], [0.5, -1, 2])
    # (0, 0, 1, 0): a half turn about Y
    np.testing.assert_allclose(images[2].world_to_camera()[:3, :3], np.diag([-1, 1, -1]),
                               atol=1e-15)
    np.testing.assert_array_equal(points["ids"], [11, 12])
    np.testing.assert_array_equal(points["xyz"], [[1, 2, 3], [-1, 0, 7]])


def test_text_model_with_comments_and_an_empty_points_line(tmp_path):
    """COLMAP's text layout: '#' comments, two lines per image, the second empty for an image
    without 2D points; the same model as the binary one reads the same."""
    folder = tmp_path / "sparse" / "0"
    folder.mkdir(parents=True)
    (folder / "cameras.txt").write_text(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, "
        "PARAMS[]\n# Number of cameras: 2\n1 PINHOLE 40 30 50 52 20.5 14.5\n"
        "7 OPENCV 40 30 50 50 20 15 0.1 -0.01 0.001 0.002\n")
    (folder / "images.txt").write_text(
        "# Image list with two lines of data per image:\n"
        "5 1 0 0 0 0.5 -1 2 1 b.png\n1 2 11 3 4 -1 5 6 12\n"
        "2 0 0 1 0 0 0 3 7 a.png\n\n")
    (folder / "points3D.txt").write_text("# 3D point list\n11 1 2 3 9 9 9 0.5 5 0\n"
                                         "12 -1 0 7 9 9 9 0.5\n")
    cams, images, points = read_model(folder)
    packed = tmp_path / "bin" / "sparse" / "0"
    _pack_model(packed)
    cams_b, images_b, points_b = read_model(packed)
    assert cams == cams_b
    for k in (2, 5):
        a, b = images[k], images_b[k]
        assert (a.name, a.camera_id) == (b.name, b.camera_id)
        np.testing.assert_array_equal(a.point3d_ids, b.point3d_ids)
        np.testing.assert_array_equal(a.world_to_camera(), b.world_to_camera())
    np.testing.assert_array_equal(points["xyz"], points_b["xyz"])


def test_text_errors_name_the_files_own_line(tmp_path):
    """Line numbers count the file's lines, comments included; an image line without its line
    of 2D points says that each image line is followed by one."""
    folder = tmp_path / "sparse" / "0"
    folder.mkdir(parents=True)
    (folder / "cameras.txt").write_text("# a comment\n# another\n1 PINHOLE 40 30 50 52 20\n")
    (folder / "images.txt").write_text("")
    (folder / "points3D.txt").write_text("")
    with pytest.raises(UserError, match=r"cameras.txt line 3: PINHOLE has 4 parameters"):
        read_model(folder)
    (folder / "cameras.txt").write_text("1 PINHOLE 40 30 50 52 20.5 14.5\n")
    (folder / "images.txt").write_text("# Image list\n# two lines per image\n"
                                       "5 1 0 0 0 0.5 -1 2 1 b.png\n2 0 0 1 0 0 0 3 1 a.png\n")
    (folder / "points3D.txt").write_text("")
    with pytest.raises(UserError, match=r"images.txt line 4: 2D points come as X Y POINT3D_ID "
                                        r"triples \(each image line is followed by its line"):
        read_model(folder)


@pytest.mark.parametrize("text", [False, True])
def test_write_model_reads_back(tmp_path, text):
    rng = np.random.default_rng(1)
    cams = [Camera(1, "SIMPLE_RADIAL", 64, 48, (60.0, 32.0, 24.0, -0.05)),
            Camera(3, "PINHOLE", 64, 48, (61.0, 62.0, 31.5, 23.5))]
    ims = []
    for k in range(3):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        q *= np.sign(np.linalg.det(q))
        ims.append(Image(10 + k, rotation_to_quaternion(q), rng.normal(size=3), 1 + 2 * (k % 2),
                         f"dir/im {k}.jpg", np.array([k + 1, -1, 4], np.int64)))
    pts = {"ids": np.arange(1, 5, dtype=np.int64), "xyz": rng.normal(size=(4, 3))}
    write_model(tmp_path, cams, ims, pts, text=text)
    c, i, p = read_model(tmp_path)
    assert c == {cam.id: cam for cam in cams}
    for im in ims:
        got = i[im.id]
        assert (got.name, got.camera_id) == (im.name, im.camera_id)
        np.testing.assert_allclose(got.world_to_camera(), im.world_to_camera(), atol=1e-12)
        np.testing.assert_array_equal(got.point3d_ids, im.point3d_ids)
    np.testing.assert_allclose(p["xyz"], pts["xyz"], atol=1e-15)


# ------------------------------------------------------------------ COLMAP captures

def forward_c2w(n, rng):
    """n OpenGL cameras near (1, 2, 3) looking roughly along -X (forward-facing)."""
    eyes = np.array([1.0, 2.0, 3.0]) + rng.uniform(-0.3, 0.3, size=(n, 3))
    return np.stack([look_at(e, e + np.array([-5.0, 0.3, 0.2])) for e in eyes])


def write_capture(root, rng, c2w, h=6, w=8, fx=7.0, fy=7.5, model="PINHOLE", extra=(),
                  depths=None, folders=("images",), text=False):
    """A COLMAP capture of RGB PNGs: one camera, image ids in reverse name order (the loader
    sorts by name), and for image k 3D points straight ahead at the depths ``depths[k]``
    (default 2, 3, 4), each on the camera's optical axis."""
    params = {"PINHOLE": (fx, fy, w / 2, h / 2)}.get(model, (fx, fy, w / 2, h / 2) + tuple(extra))
    cam = Camera(1, model, w, h, params)
    ims, ids, xyz, images = [], [], [], {}
    n = len(c2w)
    for k, P in enumerate(c2w):
        w2c = np.linalg.inv(P @ GL_TO_OPENCV)
        zs = (2.0, 3.0, 4.0) if depths is None else depths[k]
        first = len(ids) + 1
        for z in zs:
            ids.append(len(ids) + 1)
            xyz.append(P[:3, 3] - P[:3, 2] * z)            # z ahead along -Z of the OpenGL pose
        ims.append(Image(n - k, rotation_to_quaternion(w2c[:3, :3]), w2c[:3, 3].copy(), 1,
                         f"IMG_{k:04d}.jpg.png", np.arange(first, first + len(zs))))
    write_model(root / "sparse" / "0", [cam], ims,
                {"ids": np.asarray(ids), "xyz": np.asarray(xyz)}, text=text)
    for folder in folders:
        f = 1 if folder == "images" else int(folder.split("_")[1])
        (root / folder).mkdir(parents=True)
        for k in range(n):
            img = np.round(rng.uniform(0, 1, size=(h // f, w // f, 3)) * 255) / 255
            write_png(root / folder / f"IMG_{k:04d}.jpg.png", img.astype(np.float32))
            images[(folder, k)] = img
    return images


@pytest.mark.parametrize("text", [False, True])
def test_colmap_capture_split_poses_intrinsics_and_bounds(tmp_path, rng, text):
    """Every 8th image by name is test; the poses are the written ones up to the upright
    frame; the intrinsics are the camera's; each image's bounds are the 0.1th / 99.9th
    percentiles of the depths of its points (2, 3, 4: 2.002 and 3.998); the forward-facing
    box is every frustum between 0.9 x near and far."""
    from drnerf.loaders import _frustum_box, has_split

    c2w = forward_c2w(10, rng)
    images = write_capture(tmp_path, rng, c2w, text=text)
    train, test = load_dataset(tmp_path, "train"), load_dataset(tmp_path, "test")
    assert train.format == "colmap" and len(train) == 8 and len(test) == 2
    assert test.names == ["images/IMG_0000.jpg.png", "images/IMG_0008.jpg.png"]
    assert not has_split(tmp_path, "val")
    np.testing.assert_allclose(test.images[1, ..., :3], images[("images", 8)], atol=1e-6)
    K = train.intrinsics[0]
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (7.0, 7.5, 4.0, 3.0, 8, 6)
    np.testing.assert_allclose(np.linalg.inv(test.c2w[0]) @ test.c2w[1],
                               np.linalg.inv(c2w[0]) @ c2w[8], atol=1e-9)
    np.testing.assert_allclose(test.world_from_file @ c2w[8], test.c2w[1], atol=1e-9)
    assert test.forward_facing
    near, far = np.percentile([2.0, 3.0, 4.0], [0.1, 99.9])
    assert (near, far) == pytest.approx((2.002, 3.998))
    assert test.depth_bounds == pytest.approx((near, far))
    every = test.world_from_file @ c2w
    box = _frustum_box(every, [K] * 10, np.full(10, 0.9 * near), np.full(10, far))
    np.testing.assert_allclose(test.aabb, box, atol=1e-9)


def test_colmap_bounds_use_only_points_in_front_and_fill_images_without_points(tmp_path, rng):
    """Image 0 sees points at depths 1..100 (bounds: their percentiles), image 1 only a point
    behind it (depth -2) and image 2 none: both get the nearest near and farthest far of the
    others. Forward-facing: unit viewing directions averaging to at least 0.7."""
    from drnerf.loaders import colmap_depth_bounds

    c2w = forward_c2w(3, rng)
    write_capture(tmp_path, rng, c2w, depths=[np.arange(1.0, 101.0), [-2.0], []])
    from drnerf.colmap import find_model
    cams, by_id, points = read_model(find_model(tmp_path))
    ims = sorted(by_id.values(), key=lambda im: im.name)
    bds = colmap_depth_bounds(ims, points, "here")
    expect = np.percentile(np.arange(1.0, 101.0), [0.1, 99.9])
    np.testing.assert_allclose(bds, [expect, expect, expect])
    dome = np.stack([look_at(4.0 * np.array([math.cos(a) * math.cos(e), math.sin(a) * math.cos(e),
                                             math.sin(e)]), np.zeros(3))
                     for a in np.linspace(0, 2 * math.pi, 12, endpoint=False)
                     for e in (math.radians(30), math.radians(60))])
    # the dome's directions average to (0, 0, -(sin 30° + sin 60°) / 2): 0.683 long
    assert not looks_one_way(dome) and looks_one_way(c2w)
    assert looks_one_way(dome[1::2])                             # 60° alone: 0.866, one way


def test_colmap_images_2_of_another_size_is_noted(tmp_path, rng):
    """images_2/ holding quarter-size images of a model of 32x24 cameras: read as they are
    (intrinsics scaled to 8x6), with one note."""
    import shutil

    centre = np.zeros(3)
    c2w = np.stack([look_at(4.0 * np.array([math.cos(a), math.sin(a), 0.2]), centre)
                    for a in np.linspace(0, 2 * math.pi, 8, endpoint=False)])
    write_capture(tmp_path, rng, c2w, h=24, w=32, fx=28.0, fy=30.0,
                  folders=("images", "images_4"))
    shutil.move(tmp_path / "images_4", tmp_path / "images_2")
    ds = load_dataset(tmp_path, "train", downscale=2)
    K = ds.intrinsics[0]
    assert (K.fx, K.fy, K.width, K.height) == (7.0, 7.5, 8, 6)
    assert [n for n in ds.notes if "images_2/" in n] == [
        "note: images_2/ holds 8x6 images, 1/4 of the 32x24 the capture declares, not 1/2: "
        "training runs at 8x6 (the intrinsics follow the images)"]


def test_colmap_cameras_around_an_object_and_downscaled_images(tmp_path, rng):
    """A ring of cameras about (5, -2, 1): the cube about it (as LLFF's); --downscale 2 reads
    images_2/ with the intrinsics scaled to its size, and without it area-downscales."""
    centre = np.array([5.0, -2.0, 1.0])
    c2w = np.stack([look_at(centre + 4.0 * np.array([math.cos(a), math.sin(a), 0.2]), centre)
                    for a in np.linspace(0, 2 * math.pi, 16, endpoint=False)])
    images = write_capture(tmp_path, rng, c2w, folders=("images", "images_2"))
    ds = load_dataset(tmp_path, "train", downscale=2)
    assert not ds.forward_facing
    r = 4.0 * math.sqrt(1.04)
    np.testing.assert_allclose(ds.aabb, [[-r / 2, -r / 2, -0.8 - r / 2],
                                         [r / 2, r / 2, -0.8 + r / 2]], atol=1e-9)
    np.testing.assert_allclose(ds.images[0, ..., :3], images[("images_2", 1)], atol=1e-6)
    K = ds.intrinsics[0]
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == (3.5, 3.75, 2.0, 1.5, 4, 3)
    assert not any("not 1/2" in n for n in ds.notes)
    # a model of known poses, not triangulated (no points3D): the same cameras and box
    (tmp_path / "sparse" / "0" / "points3D.bin").rename(tmp_path / "points3D.bin")
    bare = load_dataset(tmp_path, "train", downscale=2)
    np.testing.assert_array_equal(bare.c2w, ds.c2w)
    np.testing.assert_array_equal(bare.aabb, ds.aabb)
    assert bare.depth_bounds is None and ds.depth_bounds == pytest.approx((2.002, 3.998))
    (tmp_path / "points3D.bin").rename(tmp_path / "sparse" / "0" / "points3D.bin")
    (tmp_path / "images_2" / "IMG_0003.jpg.png").unlink()        # incomplete: images/ then
    ds = load_dataset(tmp_path, "train", downscale=2)
    assert ds.images.shape[1:3] == (3, 4) and ds.intrinsics[0].fx == 3.5
    np.testing.assert_allclose(ds.images[0, 0, 0, :3], images[("images", 1)][:2, :2].mean(axis=(0, 1)),
                               atol=1e-6)


def test_colmap_opencv_distortion_is_removed_and_fisheye_refused(tmp_path, rng):
    c2w = forward_c2w(3, rng)
    coeffs = (0.05, -0.01, 0.002, 0.001)                        # k1, k2, p1, p2
    images = write_capture(tmp_path / "cv", rng, c2w, h=12, w=16, fx=14.0, fy=14.0,
                           model="OPENCV", extra=coeffs)
    ds = load_dataset(tmp_path / "cv", "train")
    K = Intrinsics(14.0, 14.0, 8.0, 6.0, 16, 12)
    want = undistort_image(images[("images", 1)].astype(np.float32), K,
                           (0.05, -0.01, 0.0, 0.002, 0.001))
    np.testing.assert_allclose(ds.images[0, ..., :3], want, atol=1e-6)
    assert np.abs(want - images[("images", 1)]).max() > 0.05      # the distortion mattered
    write_capture(tmp_path / "fish", rng, c2w, model="OPENCV_FISHEYE", extra=(0.1, 0, 0, 0))
    with pytest.raises(UserError, match="OPENCV_FISHEYE, not supported.*image_undistorter"):
        load_dataset(tmp_path / "fish", "train")
    write_capture(tmp_path / "full", rng, c2w, model="FULL_OPENCV",
                  extra=(0.1, 0, 0, 0, 0, 0.2, 0, 0))
    with pytest.raises(UserError, match="FULL_OPENCV with k4..k6"):
        load_dataset(tmp_path / "full", "train")


def test_colmap_bad_input_is_one_line(tmp_path, rng, capsys):
    c2w = forward_c2w(3, rng)

    def capture(name, **kw):
        root = tmp_path / name
        write_capture(root, rng, c2w, **kw)
        return root

    def refused(root, match):
        with pytest.raises(UserError, match=match):
            load_dataset(root, "train")

    root = capture("trunc")
    data = (root / "sparse/0/images.bin").read_bytes()
    (root / "sparse/0/images.bin").write_bytes(data[:-5])
    refused(root, r"images.bin: the file ends early .*truncated or non-COLMAP")
    (root / "sparse/0/images.bin").write_bytes(data + b"\0\0")
    refused(root, r"images.bin: 2 bytes after the last record")
    (root / "sparse/0/images.bin").unlink()
    refused(root, r"no images.bin \(it has cameras.bin, points3D.bin\)")
    (root / "sparse/0/images.bin").write_bytes(data)        # a model without its cameras
    (root / "sparse/0/cameras.bin").unlink()
    refused(root, r"sparse/0: no cameras.bin \(it has images.bin, points3D.bin\): a COLMAP "
                  "model needs cameras, images and points3D")
    root = capture("noimg")
    (root / "images" / "IMG_0001.jpg.png").unlink()
    refused(root, r"1 of the model's 3 images are not in .*first: 'IMG_0001.jpg.png'")
    assert main(["train", str(root), "--out", str(tmp_path / "run")]) == 2
    assert "1 of the model's 3 images are not in" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    root = capture("cam", text=True)
    txt = (root / "sparse/0/cameras.txt").read_text().replace("\n1 PINHOLE", "\n4 PINHOLE")
    (root / "sparse/0/cameras.txt").write_text(txt)
    refused(root, "uses camera 1, which cameras.txt does not define")
    (root / "sparse/0/cameras.txt").write_text("1 PINHOLE_X 8 6 7 7 4 3\n")
    refused(root, "unknown camera model 'PINHOLE_X'")
    (root / "sparse/0/cameras.txt").write_text("1 PINHOLE 8 6 7 7 4\n")
    refused(root, "PINHOLE has 4 parameters, the line gives 3")
    (root / "sparse/0/cameras.txt").write_text("1 PINHOLE 8 6 0 7 4 3\n")
    refused(root, "focal length 0, 7")
    root = capture("quat", text=True)
    rows = (root / "sparse/0/images.txt").read_text().splitlines()
    k = next(i for i, r in enumerate(rows) if r and not r.startswith("#"))
    t = rows[k].split()
    t[1:5] = [repr(0.76 * float(v)) for v in t[1:5]]                 # a hand-edited pose
    rows[k] = " ".join(t)
    (root / "sparse/0/images.txt").write_text("\n".join(rows) + "\n")
    refused(root, r"needs a finite unit quaternion \(QW QX QY QZ, norm 0.76\)")
    root = capture("one")
    write_capture(root / "x", rng, c2w[:1])
    (root / "sparse").rename(root / "old")
    (root / "x" / "sparse").rename(root / "sparse")
    refused(root, "1 registered image")
    root = capture("nopts")
    (root / "sparse/0/points3D.bin").unlink()
    refused(root, "the cameras all look one way .* and the model has none in front of them")
    root = capture("behind", depths=[[-1.0], [-2.0], []])
    refused(root, "the cameras all look one way .* and the model has none in front of them")
    root = capture("tall")
    for f in (root / "images").iterdir():
        write_png(f, np.zeros((8, 6, 3), np.float32))
    refused(root, r"camera 1 is 8x6, but 'IMG_0001.jpg.png' is 6x8, another aspect ratio")


def test_make_colmap_writes_a_capture_the_loader_reads_back(tmp_path, rng):
    """scripts/make_colmap.py on a drnerf-layout dataset (PNG, EXR with depth Z): view k of
    the split order train, test is image view_<k>; the test split is views 0 and 8 with their
    images and relative pose; each image's points lie at its depths, so its bounds are
    percentiles of them; the text model reads the same."""
    from script_module import load_script

    from test_loaders import check_written_again, write_depth_views

    src, c2w = tmp_path / "src", forward_c2w(10, rng)
    depths = write_depth_views(src, c2w, rng)
    script = load_script("make_colmap")
    assert script.main([str(src), str(tmp_path / "cm"), "--points", "1000"]) == 0
    assert script.main([str(src), str(tmp_path / "cmt"), "--text", "--points", "1000"]) == 0
    test = load_dataset(tmp_path / "cm", "test")
    check_written_again(test, src, c2w)
    # every pixel that hits (47 per view, fewer than --points) is a point: depth along the
    # ray is the EXR's, so the optical-axis depth is it times the ray's cosine
    from drnerf.colmap import find_model
    from drnerf.camera import rays_numpy
    from drnerf.loaders import colmap_depth_bounds

    K = test.intrinsics[0]
    cams, by_id, points = read_model(find_model(tmp_path / "cm"))
    ims = sorted(by_id.values(), key=lambda im: im.name)
    j, i = np.nonzero(depths[3] > 0)
    _, d = rays_numpy(c2w[3], K, i + 0.5, j + 0.5)
    axial = depths[3][j, i] * (d @ -c2w[3][:3, 2])
    np.testing.assert_allclose(colmap_depth_bounds(ims, points, "x")[3],
                               np.percentile(axial, [0.1, 99.9]), rtol=1e-6)
    text = load_dataset(tmp_path / "cmt", "test")
    np.testing.assert_allclose(text.c2w, test.c2w, atol=1e-12)
    assert text.depth_bounds == pytest.approx(test.depth_bounds)
    # --scale 100: the same capture in a world 100 times as large (centres, bounds, box)
    assert script.main([str(src), str(tmp_path / "big"), "--points", "1000", "--scale",
                        "100"]) == 0
    big = load_dataset(tmp_path / "big", "test")
    gap = lambda ds: np.linalg.norm(ds.c2w[1][:3, 3] - ds.c2w[0][:3, 3])   # noqa: E731
    assert gap(big) == pytest.approx(100 * gap(test), rel=1e-6)
    np.testing.assert_allclose(big.c2w[:, :3, :3], test.c2w[:, :3, :3], atol=1e-9)
    assert big.depth_bounds == pytest.approx(tuple(100 * v for v in test.depth_bounds))
    np.testing.assert_allclose(np.ptp(np.asarray(big.aabb), axis=0),
                               100 * np.ptp(np.asarray(test.aabb), axis=0), rtol=1e-6)


def test_render_poses_and_export_in_the_files_frame(tmp_path, rng, capsys):
    """A COLMAP capture is put upright; `render --poses FILE --frame data` takes cameras in
    the files' (COLMAP's) frame: the test cameras given that way render the test views'
    images; `export --frame data` maps geometry back by the inverse of data_frame."""
    from types import SimpleNamespace

    from drnerf.commands.export import _in_frame
    from drnerf.io import read_image
    from drnerf.model import load_model

    c2w = forward_c2w(10, rng)
    write_capture(tmp_path / "cap", rng, c2w, h=12, w=16, fx=14.0, fy=14.0)
    run = tmp_path / "run"
    assert main(["train", str(tmp_path / "cap"), "--out", str(run), "--iters", "6",
                 "--val-every", "0", "--no-progress"]) == 0
    model = load_model(run)
    test = load_dataset(tmp_path / "cap", "test")
    np.testing.assert_allclose(model.data_frame(), test.world_from_file, atol=1e-12)
    frames = [{"file_path": f"v{k}", "transform_matrix": c2w[i].tolist()}
              for k, i in enumerate((0, 8))]                  # the test images, files' frame
    (tmp_path / "p.json").write_text(json.dumps({"fl_x": 14.0, "fl_y": 14.0, "cx": 8.0,
                                                 "cy": 6.0, "w": 16, "h": 12,
                                                 "frames": frames}))
    assert main(["render", str(run), "--split", "test", "--out", str(tmp_path / "a")]) == 0
    assert main(["render", str(run), "--poses", str(tmp_path / "p.json"), "--frame", "data",
                 "--out", str(tmp_path / "b")]) == 0
    a = sorted((tmp_path / "a").glob("*.png"))
    b = sorted((tmp_path / "b").glob("*.png"))
    a = [f for f in a if "depth" not in f.name and "opacity" not in f.name]
    b = [f for f in b if "depth" not in f.name and "opacity" not in f.name]
    assert len(a) == len(b) == 2
    for fa, fb in zip(a, b):
        np.testing.assert_allclose(read_image(fb), read_image(fa), atol=1.5 / 255)
    assert main(["render", str(run), "--frame", "data", "--out", str(tmp_path / "c")]) == 2
    assert "--frame is the frame of --poses" in capsys.readouterr().err
    pts = rng.normal(size=(5, 3))
    back = _in_frame(SimpleNamespace(frame="data"), model, pts)
    want = (np.linalg.inv(test.world_from_file) @ np.c_[pts, np.ones(5)].T).T[:, :3]
    np.testing.assert_allclose(back, want, atol=1e-5)
    assert _in_frame(SimpleNamespace(frame="run"), model, pts) is pts


def test_another_capture_of_the_same_world_is_seen_in_the_runs_frame(tmp_path, rng, capsys):
    """A COLMAP capture is put upright about its own cameras, so a second model of the same
    world with fewer cameras has another upright frame. eval --data and render --data take
    its cameras through the files' frame into the run's: the test views both captures share
    (same images, same COLMAP poses) score and render exactly as from the run's own data."""
    import shutil

    from drnerf.io import read_image
    from drnerf.model import load_model

    c2w = forward_c2w(12, rng)
    write_capture(tmp_path / "a", rng, c2w, h=12, w=16, fx=14.0, fy=14.0)
    write_capture(tmp_path / "b", rng, c2w[:9], h=12, w=16, fx=14.0, fy=14.0)
    for k in range(9):                     # the same images under the same names
        name = f"IMG_{k:04d}.jpg.png"
        shutil.copy(tmp_path / "a" / "images" / name, tmp_path / "b" / "images" / name)
    run = tmp_path / "run"
    assert main(["train", str(tmp_path / "a"), "--out", str(run), "--iters", "6",
                 "--val-every", "0", "--no-progress"]) == 0
    model = load_model(run)
    a, b = load_dataset(tmp_path / "a", "test"), load_dataset(tmp_path / "b", "test")
    assert a.names == b.names == ["images/IMG_0000.jpg.png", "images/IMG_0008.jpg.png"]
    assert np.abs(a.c2w - b.c2w).max() > 0.05          # two upright frames
    assert not model.move_into_run_frame(a)              # the run's own: nothing moves
    lo, hi = b.aabb
    assert model.move_into_run_frame(b)
    np.testing.assert_allclose(b.c2w, a.c2w, atol=1e-9)
    np.testing.assert_allclose(b.world_from_file, model.data_frame(), atol=0)
    assert np.all(b.aabb[1] - b.aabb[0] >= (hi - lo).min() - 1e-9)
    capsys.readouterr()
    assert main(["eval", str(run)]) == 0
    own = json.loads((run / "eval_test.json").read_text())["per_view"]
    assert main(["eval", str(run), "--data", str(tmp_path / "b")]) == 0
    assert "taken from its files' frame into the run's" in capsys.readouterr().out
    other = json.loads((run / "eval_test_data-b.json").read_text())["per_view"]
    assert [r["view"] for r in other] == [r["view"] for r in own]
    np.testing.assert_allclose([r["psnr"] for r in other], [r["psnr"] for r in own],
                               rtol=1e-6)
    for folder, extra in (("ra", []), ("rb", ["--data", str(tmp_path / "b")])):
        assert main(["render", str(run), "--split", "test", "--out", str(tmp_path / folder),
                     *extra]) == 0
    for fa in sorted((tmp_path / "ra").glob("*.png")):
        np.testing.assert_allclose(read_image(tmp_path / "rb" / fa.name), read_image(fa),
                                   atol=1.5 / 255)


def test_localize_takes_a_captures_camera_and_refuses_non_square_pixels(tmp_path, rng,
                                                                        capsys):
    """A pose file without intrinsics: localize takes the camera of the run's dataset (here
    COLMAP's PINHOLE, fx = fy = 14 at 16x12, the principal point at the centre). A camera
    with fx != fy cannot be Mitsuba's perspective sensor: one line, exit 2."""
    from drnerf.poses import read_pose_file

    for name, fy in (("sq", 14.0), ("rect", 15.0)):
        write_capture(tmp_path / name, rng, forward_c2w(9, rng), h=12, w=16, fx=14.0, fy=fy)
        assert main(["train", str(tmp_path / name), "--out", str(tmp_path / f"run_{name}"),
                     "--iters", "4", "--val-every", "0", "--no-progress"]) == 0
        test = load_dataset(tmp_path / name, "test")
        (tmp_path / "init.json").write_text(json.dumps(
            {"frames": [{"transform_matrix": test.c2w[0].tolist()}]}))
        out = tmp_path / f"pose_{name}.json"
        capsys.readouterr()
        rc = main(["localize", str(tmp_path / f"run_{name}"),
                   str(tmp_path / name / test.names[0]), "--init", str(tmp_path / "init.json"),
                   "--iters", "2", "--out", str(out)])
        if name == "sq":
            assert rc == 0
            saved = json.loads(out.read_text())
            assert (saved["fl_x"], saved["fl_y"], saved["cx"], saved["cy"], saved["w"],
                    saved["h"]) == (14.0, 14.0, 8.0, 6.0, 16, 12)
            assert saved["camera_angle_x"] == pytest.approx(2 * math.atan(8 / 14))
            assert np.isfinite(read_pose_file(out)[0]).all()
        else:
            err = capsys.readouterr().err.strip().splitlines()
            assert rc == 2 and len(err) == 1 and not out.exists()
            assert "non-square pixels (fx 14, fy 15)" in err[0]


def test_linked_image_folders_load_and_names_may_not_leave_the_folder(tmp_path, rng):
    """images/ may be a link to a folder shared with another capture (the check is on the
    name as written); a name with '..' that leaves the folder is one line."""
    c2w = forward_c2w(3, rng)
    images = write_capture(tmp_path / "a", rng, c2w)
    (tmp_path / "b").mkdir()
    (tmp_path / "a" / "sparse").rename(tmp_path / "b" / "sparse")
    (tmp_path / "b" / "images").symlink_to(tmp_path / "a" / "images")
    ds = load_dataset(tmp_path / "b", "train")
    assert ds.names == ["images/IMG_0001.jpg.png", "images/IMG_0002.jpg.png"]
    np.testing.assert_allclose(ds.images[0, ..., :3], images[("images", 1)], atol=1e-6)
    txt = tmp_path / "c" / "sparse" / "0"
    write_capture(tmp_path / "c", rng, c2w, text=True)
    rows = (txt / "images.txt").read_text().replace("IMG_0002.jpg.png", "../../IMG_0002.jpg.png")
    (txt / "images.txt").write_text(rows)
    with pytest.raises(UserError, match=r"image name 'images/\.\./\.\./IMG_0002.jpg.png' points "
                                         "outside the dataset folder"):
        load_dataset(tmp_path / "c", "train")


def test_box_is_given_in_the_files_frame(tmp_path, rng, capsys):
    """--box for a COLMAP capture is in COLMAP's frame: the run trains in the axis-aligned box
    holding it in its upright frame (not in NDC, which this forward-facing capture gets
    otherwise), and says so; --box=auto is as no --box; --box with --ndc on is one line."""
    from drnerf.bounds import box_in_frame

    c2w = forward_c2w(10, rng)
    write_capture(tmp_path / "cap", rng, c2w, h=12, w=16, fx=14.0, fy=14.0)
    box = np.array([[-4.0, 1.0, 2.0], [0.5, 3.0, 4.0]])           # ahead of the cameras
    run = tmp_path / "run"
    assert main(["train", str(tmp_path / "cap"), "--out", str(run), "--iters", "2",
                 "--val-every", "0", "--no-progress", "--contract", "off",
                 "--box=" + ",".join(str(v) for v in box.ravel())]) == 0
    assert "--box (the dataset files' frame) is (" in capsys.readouterr().out
    want = box_in_frame(box, load_dataset(tmp_path / "cap", "test").world_from_file)
    rec = json.loads((run / "checkpoint.json").read_text())
    np.testing.assert_allclose(rec["bounds"]["aabb"], want, rtol=1e-6, atol=1e-6)
    assert main(["train", str(tmp_path / "cap"), "--out", str(tmp_path / "r2"), "--iters", "2",
                 "--val-every", "0", "--no-progress", "--box=auto"]) == 0
    assert "NDC: the field lives" in capsys.readouterr().out      # as without --box
    assert main(["train", str(tmp_path / "cap"), "--out", str(tmp_path / "r3"), "--iters", "2",
                 "--box=0,0,0,1,1,1", "--ndc", "on"]) == 2
    assert "--box and --ndc on exclude each other" in capsys.readouterr().err


def test_box_in_frame_by_hand():
    """A quarter turn about +Z moves [0, 1] x [0, 2] x [0, 3] to [-2, 0] x [0, 1] x [0, 3];
    an eighth of a turn needs the box holding the turned one (its corners reach √2·...)."""
    from drnerf.bounds import box_in_frame

    quarter = np.eye(4)
    quarter[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    np.testing.assert_allclose(box_in_frame([[0, 0, 0], [1, 2, 3]], quarter),
                               [[-2, 0, 0], [0, 1, 3]], atol=1e-12)
    c = math.sqrt(0.5)
    eighth = np.eye(4)
    eighth[:3, :3] = [[c, -c, 0], [c, c, 0], [0, 0, 1]]
    eighth[:3, 3] = (1, 0, 0)
    np.testing.assert_allclose(box_in_frame([[-1, -1, 0], [1, 1, 1]], eighth),
                               [[1 - 2 * c, -2 * c, 0], [1 + 2 * c, 2 * c, 1]], atol=1e-12)


def test_pose_refine_on_a_capture_writes_its_poses_in_the_files_frame(tmp_path, rng):
    """--pose-refine on a COLMAP capture (loaded upright, forward-facing, so in NDC): the
    refined poses are the checkpoint's corrections applied to the loaded cameras, less the
    field frame's common motion, taken back into the files' frame through the inverse of the
    upright frame, one frame per training view under the view's name."""
    from drnerf import poses as P
    from drnerf.train import TrainConfig, build_trainer

    c2w = forward_c2w(10, rng)
    write_capture(tmp_path / "cap", rng, c2w, h=12, w=16, fx=14.0, fy=14.0)
    cfg = TrainConfig(iters=12, val_every=0, ckpt_every=0, pose_refine=True, pose_warmup=2,
                      pose_lr=0.01)
    build_trainer(tmp_path / "cap", tmp_path / "run", cfg, progress=False).run()
    assert "note: --pose-refine on cameras that all look one way" in \
        (tmp_path / "run" / "train.log").read_text()          # measured to drift there
    ds = load_dataset(tmp_path / "cap", "train")
    z = np.load(tmp_path / "run" / "checkpoint.npz")
    raw = P.apply_correction_np(ds.c2w, z["poses/omega"].reshape(-1, 3),
                                z["poses/rho"].reshape(-1, 3), None)   # about their centres
    assert P.pose_error_summary(raw, ds.c2w, align=False)["rot_mean_deg"] > 0.01   # moved
    expect = np.linalg.inv(ds.world_from_file) @ P.field_frame(ds.c2w, raw).inverse().poses(raw)
    written = json.loads((tmp_path / "run" / "transforms_train_refined.json").read_text())
    assert written["format"] == P.REFINED_POSES_FORMAT
    assert [f["file_path"] for f in written["frames"]] == ds.names
    got = np.array([f["transform_matrix"] for f in written["frames"]])
    np.testing.assert_allclose(got, expect, atol=1e-5)
    train_idx = [k for k in range(10) if k % 8]          # every 8th by name is test
    given = np.linalg.inv(ds.world_from_file) @ ds.c2w
    np.testing.assert_allclose(given, c2w[train_idx], atol=1e-9)   # the files' own poses
    left = P.field_frame(given, got)          # no common motion left in the files' frame
    np.testing.assert_allclose(left.R, np.eye(3), atol=1e-6)
    np.testing.assert_allclose(left.t, 0.0, atol=1e-6)


def test_eval_aligns_a_moved_capture_through_the_files_frame(tmp_path, rng, capsys):
    """A run on a COLMAP capture A whose refined poses are A's own (files' frame); B: the
    same images with every pose moved by a rigid motion S of the files' world. eval --data B
    --align-poses (B's training poses) finds S⁻¹ and renders B's test views where the run
    sees A's: the same scores as eval on A, where unaligned B scores otherwise."""
    import shutil

    from drnerf import poses as P

    c2w = forward_c2w(12, rng)
    S = np.eye(4)
    S[:3, :3] = P.se3_exp_np(np.array([0.1, -0.25, 0.15]), np.zeros(3))[:3, :3]
    S[:3, 3] = [0.3, -0.2, 0.5]
    write_capture(tmp_path / "a", rng, c2w, h=12, w=16, fx=14.0, fy=14.0)
    write_capture(tmp_path / "b", rng, S @ c2w, h=12, w=16, fx=14.0, fy=14.0)
    for k in range(12):
        name = f"IMG_{k:04d}.jpg.png"
        shutil.copy(tmp_path / "a" / "images" / name, tmp_path / "b" / "images" / name)
    run = tmp_path / "run"
    assert main(["train", str(tmp_path / "a"), "--out", str(run), "--iters", "40",
                 "--val-every", "0", "--no-progress"]) == 0
    train_idx = [k for k in range(12) if k % 8]
    names = [f"images/IMG_{k:04d}.jpg.png" for k in train_idx]

    def pose_file(path, poses):
        path.write_text(json.dumps({"frames": [{"file_path": n, "transform_matrix": m.tolist()}
                                               for n, m in zip(names, poses)]}))
        return path

    pose_file(run / "transforms_train_refined.json", c2w[train_idx])
    ref = pose_file(tmp_path / "b_poses.json", (S @ c2w)[train_idx])
    sim = P.refined_frame_similarity(run, ref)
    assert sim.s == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(sim.R, S[:3, :3].T, atol=1e-9)
    np.testing.assert_allclose(sim.t, -S[:3, :3].T @ S[:3, 3], atol=1e-9)
    capsys.readouterr()
    assert main(["eval", str(run)]) == 0
    own = [r["psnr"] for r in json.loads((run / "eval_test.json").read_text())["per_view"]]
    assert main(["eval", str(run), "--data", str(tmp_path / "b"), "--align-poses",
                 str(ref)]) == 0
    aligned = json.loads((run / "eval_test_aligned_data-b.json").read_text())
    np.testing.assert_allclose([r["psnr"] for r in aligned["per_view"]], own, rtol=1e-5)
    assert main(["eval", str(run), "--data", str(tmp_path / "b")]) == 0
    moved = [r["psnr"] for r in json.loads((run / "eval_test_data-b.json").read_text())
             ["per_view"]]
    assert np.abs(np.array(moved) - own).max() > 0.05


def test_localize_in_the_files_frame(tmp_path, rng, capsys):
    """localize --frame data takes --init and --gt in the files' (COLMAP's) frame and gives
    the found pose in it: the run-frame search from the same camera, taken back through the
    inverse of the upright frame, with the same errors (the upright frame is rigid)."""
    from drnerf.model import load_model
    from drnerf.poses import read_pose_file

    c2w = forward_c2w(9, rng)
    write_capture(tmp_path / "cap", rng, c2w, h=12, w=16, fx=14.0, fy=14.0)
    run = tmp_path / "run"
    assert main(["train", str(tmp_path / "cap"), "--out", str(run), "--iters", "20",
                 "--val-every", "0", "--no-progress"]) == 0
    D = load_model(run).data_frame()
    test = load_dataset(tmp_path / "cap", "test")
    np.testing.assert_allclose(np.linalg.inv(D) @ test.c2w[0], c2w[0], atol=1e-9)
    start = c2w[0].copy()
    start[:3, 3] += [0.02, -0.01, 0.015]                   # a nearby camera, files' frame
    image = str(tmp_path / "cap" / test.names[0])
    found, printed = {}, {}
    for frame, init, gt in (("data", start, c2w[0]), ("run", D @ start, D @ c2w[0])):
        (tmp_path / f"init_{frame}.json").write_text(json.dumps({"transform_matrix": init.tolist()}))
        (tmp_path / f"gt_{frame}.json").write_text(json.dumps({"transform_matrix": gt.tolist()}))
        out = tmp_path / f"pose_{frame}.json"
        capsys.readouterr()
        assert main(["localize", str(run), image, "--init", str(tmp_path / f"init_{frame}.json"),
                     "--gt", str(tmp_path / f"gt_{frame}.json"), "--iters", "4",
                     "--frame", frame, "--out", str(out)]) == 0
        printed[frame] = [ln for ln in capsys.readouterr().out.splitlines()
                          if ln.startswith("error vs --gt")]
        found[frame] = read_pose_file(out)[0]
        assert json.loads(out.read_text())["localize"]["frame"] == frame
    np.testing.assert_allclose(found["data"], np.linalg.inv(D) @ found["run"], atol=1e-5)
    assert np.abs(found["data"] - start).max() > 1e-4              # it moved
    assert printed["data"] == printed["run"] and len(printed["data"]) == 1
