"""``drnerf render --poses FILE``: camera paths from a transforms file or a nerfstudio viewer
camera path, their intrinsics by hand, the renders against Model.render_camera, bad input."""
import json
import math

import numpy as np
import pytest

from drnerf.camera import Intrinsics, look_at, orbit_poses
from drnerf.camera_path import read_cameras
from drnerf.cli import main
from drnerf.io import read_image
from test_render_cmd import BG, make_dataset, make_run


def _run_with_data(tmp_path):
    data = tmp_path / "data"
    poses, K = make_dataset(data, n=2, w=10, h=8)
    model = make_run(tmp_path / "run", data=data)
    return model, data, poses, K


def test_a_transforms_file_renders_what_the_split_renders(tmp_path):
    _, data, _, _ = _run_with_data(tmp_path)
    run = str(tmp_path / "run")
    assert main(["render", run, "--split", "test", "--out", str(tmp_path / "a")]) == 0
    assert main(["render", run, "--poses", str(data / "transforms_test.json"),
                 "--out", str(tmp_path / "b")]) == 0
    for name in ("r_0", "r_1"):
        a = read_image(tmp_path / "a" / f"{name}.png")
        b = read_image(tmp_path / "b" / f"{name}.png")
        assert a.std() > 0.0
        np.testing.assert_array_equal(a, b)


def test_frames_named_with_backslashes_are_named_by_their_stem(tmp_path):
    """A transforms file written on Windows (``.\\test\\r_0``) names its renders as the
    split does, ``r_0``, not a hidden file with backslashes in its name."""
    path = tmp_path / "poses.json"
    path.write_text(json.dumps({"camera_angle_x": 0.8, "frames": [
        {"file_path": ".\\test\\r_%d" % k, "transform_matrix": np.eye(4).tolist()}
        for k in range(2)]}))
    views = read_cameras(path, size=(8, 6))
    assert [v.name for v in views] == ["r_0", "r_1"]


def test_camera_path_intrinsics_by_hand_and_renders(tmp_path):
    model, _, _, _ = _run_with_data(tmp_path)
    pose = orbit_poses(3, 15.0, 3.2)[1]
    path = tmp_path / "camera_path.json"
    path.write_text(json.dumps({
        "camera_type": "perspective", "render_width": 12, "render_height": 9,
        "camera_path": [{"camera_to_world": pose.reshape(-1).tolist(), "fov": 40.0},
                        {"camera_to_world": pose.tolist(), "fov": 60.0}]}))
    views = read_cameras(path)
    # f = H / (2 tan(fov / 2)): 9 / (2 tan 20 deg) = 12.3636..., 9 / (2 tan 30 deg) = 7.7942...
    assert [v.name for v in views] == ["path_000", "path_001"]
    K0 = views[0].K
    assert math.isclose(K0.fx, 12.36364839, rel_tol=1e-7) and K0.fy == K0.fx
    assert (K0.cx, K0.cy, K0.width, K0.height) == (6.0, 4.5, 12, 9)
    assert math.isclose(views[1].K.fy, 7.79422863, rel_tol=1e-7)
    np.testing.assert_array_equal(views[0].c2w, pose)
    np.testing.assert_array_equal(views[1].c2w, pose)
    out = tmp_path / "out"
    assert main(["render", str(tmp_path / "run"), "--poses", str(path), "--out", str(out),
                 "--video", str(tmp_path / "path.gif")]) == 0
    for v in views:
        ref = model.render_camera(v.c2w, v.K, bg=BG)
        assert ref["opacity"].max() > 0.05
        png = read_image(out / f"{v.name}.png")
        assert png.shape[:2] == (9, 12)
        np.testing.assert_allclose(png, np.clip(ref["rgb"], 0, 1), atol=0.5 / 255 + 1e-4)
    assert (tmp_path / "path.gif").stat().st_size > 0


def test_poses_without_intrinsics_take_the_dataset_camera(tmp_path):
    _, data, poses, K = _run_with_data(tmp_path)
    path = tmp_path / "poses.json"
    path.write_text(json.dumps({"frames": [{"transform_matrix": p.tolist()} for p in poses]}))
    views = read_cameras(path, fallback_K=K)
    assert [v.name for v in views] == ["pose_000", "pose_001"]
    assert all(v.K == K for v in views)
    # a size without a field of view keeps the fallback's field of view: 20 wide is twice
    path.write_text(json.dumps({"w": 20, "frames": [{"transform_matrix": poses[0].tolist()}]}))
    (v,) = read_cameras(path, fallback_K=K)
    assert (v.K.width, v.K.height) == (20, 16) and math.isclose(v.K.fx, 2.0 * K.fx)
    # per-frame intrinsics win over the file's; a field of view without a size takes the
    # fallback camera's size
    path.write_text(json.dumps({"camera_angle_x": 0.8, "frames": [
        {"transform_matrix": poses[0].tolist(), "fl_x": 7.0, "w": 10, "h": 8,
         "file_path": "a/x.png"},
        {"transform_matrix": poses[1].tolist(), "file_path": "a/y.png"}]}))
    a, b = read_cameras(path, fallback_K=K)
    assert (a.name, b.name) == ("x", "y")
    assert a.K == Intrinsics(7.0, 7.0, 5.0, 4.0, 10, 8)
    assert b.K == Intrinsics.from_camera_angle_x(0.8, 10, 8)
    out = tmp_path / "out"
    assert main(["render", str(tmp_path / "run"), "--poses", str(path), "--width", "5",
                 "--out", str(out)]) == 0
    assert read_image(out / "x.png").shape[:2] == (4, 5)


def test_a_uniformly_scaled_pose_is_its_rotation(tmp_path):
    """A pose whose 3x3 part is a rotation times one scale renders the same rays: read with
    the scale taken out (the translation kept)."""
    pose = look_at([0.5, -3.0, 1.0], [0.0, 0.0, 0.0])
    scaled = pose.copy()
    scaled[:3, :3] *= 2.5
    path = tmp_path / "poses.json"
    path.write_text(json.dumps({"camera_angle_x": 0.8, "w": 8, "h": 6,
                                "frames": [{"transform_matrix": scaled.tolist()}]}))
    (v,) = read_cameras(path)
    np.testing.assert_allclose(v.c2w, pose, atol=1e-12)


def _write(tmp_path, content):
    p = tmp_path / "poses.json"
    p.write_text(content if isinstance(content, str) else json.dumps(content))
    return str(p)


EYE = np.eye(4).tolist()


@pytest.mark.parametrize("content, extra, message", [
    (None, [], "does not exist"),
    ("{not json", [], "not valid JSON"),
    ({"cameras": []}, [], "expected a JSON object with a 'frames' list"),
    ({"frames": []}, [], "holds no cameras"),
    ({"frames": [{"transform_matrix": [[1, 0], [0, 1]]}]}, [], "4x4 matrix"),
    ({"frames": [{"transform_matrix": [[float("nan")] * 4] * 4}]}, [], "NaN"),
    ({"frames": [{"transform_matrix": np.zeros((4, 4)).tolist()}]}, [], "singular"),
    ({"frames": [{"transform_matrix": np.diag([2.0, 1.0, 1.0, 1.0]).tolist()}]}, [],
     "not a rotation (times one scale): its columns have lengths 2, 1, 1"),
    ({"frames": [{"transform_matrix": [[1, 0.1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                       [0, 0, 0, 1]]}]}, [], "or are not orthogonal"),
    ({"frames": [{"transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                       [0, 0, 1, 1]]}]}, [], "is [0.0, 0.0, 1.0, 1.0], not 0 0 0 1"),
    ({"camera_angle_x": 4.0, "frames": [{"transform_matrix": EYE}]}, [], "bad intrinsics"),
    ({"fl_x": 20.0, "frames": [{"transform_matrix": EYE}]}, [], "needs the image size"),
    ({"camera_angle_x": 0.8, "k1": 0.1, "frames": [{"transform_matrix": EYE}]}, [],
     "lens distortion"),
    ({"camera_angle_x": 0.8, "camera_model": "OPENCV_FISHEYE",
      "frames": [{"transform_matrix": EYE}]}, [], "camera_model OPENCV_FISHEYE is not supported"),
    ({"camera_angle_x": 0.8, "frames": [{"transform_matrix": EYE,
                                         "camera_model": "EQUIRECTANGULAR"}]}, [],
     "camera_model EQUIRECTANGULAR is not supported"),
    ({"camera_angle_x": 0.8, "is_fisheye": True, "frames": [{"transform_matrix": EYE}]}, [],
     "camera_model fisheye (is_fisheye) is not supported"),
    ({"camera_angle_x": 0.8, "w": 0, "h": 6, "frames": [{"transform_matrix": EYE}]}, [],
     "'w' must be a positive whole number of pixels, got 0"),
    ({"camera_type": "fisheye", "camera_path": [{"camera_to_world": EYE, "fov": 50}]}, [],
     "not supported"),
    ({"render_width": 8, "render_height": 6, "camera_path": [{"camera_to_world": EYE,
                                                              "fov": 180}]}, [], "'fov'"),
    ({"render_width": 0, "render_height": 6, "camera_path": [{"camera_to_world": EYE,
                                                              "fov": 50}]}, [], "render_width"),
    ({"frames": [{"transform_matrix": EYE}]}, ["--split", "test"],
     "give one of --split, --orbit and --poses"),
    ({"frames": [{"transform_matrix": EYE}]}, ["--scene", "x.xml"], "either --scene or --poses"),
    ({"camera_angle_x": 0.8, "frames": [{"transform_matrix": EYE, "w": 8, "h": 6},
                                        {"transform_matrix": EYE, "w": 6, "h": 6}]},
     ["--video", "v.gif"], "different image sizes"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, content, extra, message):
    make_run(tmp_path / "run")
    path = str(tmp_path / "missing.json") if content is None else _write(tmp_path, content)
    out = tmp_path / "out"
    rc = main(["render", str(tmp_path / "run"), "--poses", path, "--out", str(out)] + extra)
    err = capsys.readouterr().err
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not out.exists() or not any(out.iterdir())
