"""Any Mitsuba scene -> dataset -> NeRF -> the scene's own camera: framing from the scene (up
axis, centre, distance), depth against float64 ray casting for a +Y-up and a +Z-up scene, the
scene's own sensors as the 'scene' split, --poses, bad input, and ``drnerf render --scene``."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from drnerf.camera import Intrinsics, look_at, rays_numpy
from drnerf.cli import main
from drnerf.dataset import SETTINGS_FILE
from drnerf.errors import UserError
from drnerf.io import read_exr, read_image
from test_dataset import _make_scenes_module, _ray_sphere

ROOT = Path(__file__).resolve().parent.parent
COMMUNITY_XML = ROOT / "scenes" / "community.xml"
ANALYTIC_XML = ROOT / "scenes" / "analytic.xml"


SCENES = _make_scenes_module()
COMMUNITY, ANALYTIC = SCENES.COMMUNITY, SCENES.ANALYTIC


# ---------------------------------------------------------------------------------------------
# float64 ray casting (spheres and boxes rotated about one world axis)
# ---------------------------------------------------------------------------------------------

def _rotation(axis: str, deg: float) -> np.ndarray:
    """Right-handed rotation by ``deg`` about world axis 'y' or 'z' (box frame -> world)."""
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    if axis == "y":
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ray_box(o, d, centre, half, rot):
    ol, dl = (o - np.asarray(centre)) @ rot, d @ rot  # R^T applied to row vectors
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-np.asarray(half) - ol) / dl, (np.asarray(half) - ol) / dl
    t_near = np.max(np.minimum(t1, t2), axis=-1)
    t_far = np.min(np.maximum(t1, t2), axis=-1)
    t = np.where(t_near > 0, t_near, t_far)
    return np.where((t_near <= t_far) & (t_far > 0), t, np.inf)


def cast(shapes: dict, axis: str, o, d):
    """(t, id) of the nearest hit among the shapes; inf, -1 where none."""
    ts = [_ray_sphere(o, d, c, r) for c, r in shapes["spheres"].values()]
    ts += [_ray_box(o, d, c, h, _rotation(axis, deg)) for c, h, deg in shapes["boxes"].values()]
    ts = np.stack(ts)
    return ts.min(axis=0), np.where(np.isfinite(ts.min(axis=0)), ts.argmin(axis=0), -1)


def frame_intrinsics(meta: dict, frame: dict, w: int, h: int) -> Intrinsics:
    keys = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x")
    return Intrinsics.from_transforms({**{k: meta[k] for k in keys if k in meta},
                                       **{k: frame[k] for k in keys if k in frame}}, w, h)


def depth_check(out: Path, shapes: dict, axis: str, splits):
    """EXR depth of every view vs ray casting from its transforms file. Interior pixels (3x3
    neighbourhood on one object or all background) must agree on the mask and the depth.
    Returns (max depth error, mask disagreements, pixels compared)."""
    worst, mask_bad, checked = 0.0, 0, 0
    for split in splits:
        meta = json.loads((out / f"transforms_{split}.json").read_text())
        for frame in meta["frames"]:
            z = read_exr(out / (frame["file_path"] + ".exr"))["Z"]
            h, w = z.shape
            K = frame_intrinsics(meta, frame, w, h)
            i, j = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
            o, d = rays_numpy(np.array(frame["transform_matrix"]), K, i.ravel(), j.ravel())
            t, ident = (a.reshape(h, w) for a in cast(shapes, axis, o, d))
            pad = np.pad(ident, 1, mode="edge")
            interior = np.all([pad[1 + a:h + 1 + a, 1 + b:w + 1 + b] == ident
                               for a in (-1, 0, 1) for b in (-1, 0, 1)], axis=0)
            mask_bad += int(np.sum(interior & (np.isfinite(t) != (z > 0))))
            both = interior & np.isfinite(t) & (z > 0)
            if both.any():
                worst = max(worst, float(np.abs(z[both] - t[both]).max()))
            checked += int(both.sum())
    return worst, mask_bad, checked


COMMUNITY_ARGS = ["--res", "40", "--train", "2", "--val", "1", "--test", "6", "--spp", "2",
                  "--seed", "2", "--quiet"]


@pytest.fixture(scope="module")
def community(tmp_path_factory):
    """The community scene at the default framing (auto up, centre and radius)."""
    out = tmp_path_factory.mktemp("community")
    assert main(["dataset", str(COMMUNITY_XML), "--out", str(out)] + COMMUNITY_ARGS) == 0
    return out


# ---------------------------------------------------------------------------------------------
# Framing: closed forms
# ---------------------------------------------------------------------------------------------

def test_framing_distance_and_axes_closed_forms():
    from drnerf.camera import orbit_basis
    from drnerf.framing import (bounding_sphere_radius, depth_bounds, framing_distance,
                                nearest_axis, parse_up)

    K = Intrinsics.from_camera_angle_x(math.radians(60.0), 64, 64)  # half fov 30 degrees
    assert framing_distance(1.0, K, 0.8) == pytest.approx(1.0 / math.sin(math.radians(24.0)))
    assert framing_distance(1.0, K, 0.8) == pytest.approx(2.4586, abs=1e-4)
    # a wide image: the narrower (vertical) half fov decides, tan(h) = 32 / f
    wide = Intrinsics.from_camera_angle_x(math.radians(60.0), 64, 32)
    h = math.atan(16.0 / wide.fy)
    assert framing_distance(1.0, wide, 0.5) == pytest.approx(1.0 / math.sin(0.5 * h))
    assert bounding_sphere_radius([0, 0, 0], [1, 1, 1], [0.5, 0.5, 0.5]) == pytest.approx(0.75**0.5)
    assert bounding_sphere_radius([0, 0, 0], [1, 1, 1], [0, 0, 0]) == pytest.approx(3**0.5)
    assert depth_bounds(3.0, 1.0) == pytest.approx((1.95, 4.05))
    assert depth_bounds(1.0, 1.0) == (0.01, 2.05)
    assert nearest_axis((-0.26, 0.91, -0.31)) == (0.0, 1.0, 0.0)
    assert nearest_axis((0.1, -0.2, -0.9)) == (0.0, 0.0, -1.0)
    assert parse_up("-x") == (-1.0, 0.0, 0.0) and parse_up("Y") == (0.0, 1.0, 0.0)
    assert parse_up("auto") is None
    from drnerf.scene_sensors import scaled_size
    assert scaled_size(320, 240, 100) == (100, 75) and scaled_size(180, 240, 48) == (36, 48)
    assert scaled_size(320, 240, ("height", 60)) == (80, 60)
    assert scaled_size(320, 240, ("width", 50)) == (50, 38) and scaled_size(3, 2, None) == (3, 2)
    e1, e2, u = orbit_basis((0.0, 1.0, 0.0))
    np.testing.assert_allclose(np.stack([e1, e2, u]), [[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    assert np.linalg.det(np.stack([e1, e2, u])) == pytest.approx(1.0)


def test_up_axis_comes_from_the_first_sensor_drnerf_renders_through():
    """An orthographic top view listed first (image-up -Z), then a Y-up perspective camera:
    the up axis is the perspective camera's +Y, not the top view's; with the top view alone
    it is still the first sensor's."""
    import mitsuba as mi

    from drnerf.scene_sensors import renders_through
    from drnerf.framing import sensor_up

    top = {"type": "orthographic", "to_world": mi.ScalarTransform4f().look_at(
        origin=[0, 10, 0], target=[0, 0, 0], up=[0, 0, -1])}
    side = {"type": "perspective", "fov": 40, "to_world": mi.ScalarTransform4f().look_at(
        origin=[0, 1, 5], target=[0, 0, 0], up=[0, 1, 0])}
    shape = {"type": "sphere"}
    both = mi.load_dict({"type": "scene", "top": top, "side": side, "ball": shape})
    assert [renders_through(s) for s in both.sensors()] == [False, True]
    assert sensor_up(both, renders_through) == (0.0, 1.0, 0.0)
    assert sensor_up(both) == (0.0, 0.0, -1.0)                  # the first of all
    alone = mi.load_dict({"type": "scene", "top": top, "ball": shape})
    assert sensor_up(alone, renders_through) == (0.0, 0.0, -1.0)


def test_community_framing_is_y_up_about_the_box_centre(community):
    meta = json.loads((community / "dataset.json").read_text())
    lo, hi = np.array(meta["aabb"])
    # the box of COMMUNITY's shapes: plinth x, z in [0.25, 0.75], y from 0 to the cap's top
    np.testing.assert_allclose(lo[:2], [0.25, 0.0], atol=1e-6)
    np.testing.assert_allclose(hi[:2], [0.75, 0.99], atol=1e-6)
    f = meta["framing"]
    assert f["up"] == [0.0, 1.0, 0.0]  # the sensor's lookat up="0, 1, 0"
    centre = 0.5 * (lo + hi)
    np.testing.assert_allclose(f["center"], centre)
    rho = float(np.linalg.norm(hi - centre))
    half = 0.5 * math.radians(39.6)  # square images: the Blender default fov on both axes
    assert f["sphere_radius"] == pytest.approx(rho)
    assert f["radius"] == pytest.approx(rho / math.sin(0.85 * half), rel=1e-3)
    assert (meta["near"], meta["far"]) == pytest.approx((f["radius"] - rho - 0.05,
                                                         f["radius"] + rho + 0.05))
    assert meta["views"] == "mixed"     # its own sensor: half the train and val views near it
    for split in ("train", "val", "test"):
        tf = json.loads((community / f"transforms_{split}.json").read_text())
        c2w = np.array([fr["transform_matrix"] for fr in tf["frames"]])
        n_orbit = len(c2w) if split == "test" else len(c2w) - len(c2w) // 2
        assert n_orbit >= 1
        c2w = c2w[:n_orbit]                                  # the orbit's views come first
        rel = c2w[:, :3, 3] - centre
        np.testing.assert_allclose(np.linalg.norm(rel, axis=-1), f["radius"], rtol=1e-9)
        np.testing.assert_allclose(-c2w[:, :3, 2], rel / -np.linalg.norm(rel, axis=-1)[:, None],
                                   atol=1e-12)                # looking at the centre
        assert np.all(rel[:, 1] >= 0)                        # upper hemisphere about +Y
        assert np.all(c2w[:, 1, 1] > 0)                      # image up towards +Y
        if split == "test":                                  # orbit at 30 degrees about +Y
            np.testing.assert_allclose(rel[:, 1], f["radius"] * 0.5, rtol=1e-9)
        assert tf["aabb"] == meta["aabb"]


def test_community_test_views_frame_the_object_inside_the_border(community):
    for k in range(6):
        a = read_image(community / "test" / f"r_{k}.png")[..., 3]
        coverage = float(np.mean(a > 0))
        assert 0.10 <= coverage <= 0.80, (k, coverage)
        border = np.concatenate([a[0], a[-1], a[:, 0], a[:, -1]])
        assert border.max() == 0.0, k


def test_old_framing_misses_the_off_origin_object(tmp_path):
    """The previous defaults (look at the origin from radius 4, +Z up) leave the object small
    and near the edge: the check above is not trivially met."""
    out = tmp_path / "old"
    assert main(["dataset", str(COMMUNITY_XML), "--out", str(out), "--radius", "4", "--center",
                 "0,0,0", "--up", "z", "--res", "40", "--train", "1", "--val", "1", "--test",
                 "4", "--spp", "1", "--quiet"]) == 0
    cover = [np.mean(read_image(out / "test" / f"r_{k}.png")[..., 3] > 0) for k in range(4)]
    assert max(cover) < 0.10, cover


# ---------------------------------------------------------------------------------------------
# Depth equals ray casting: +Y up (community) and +Z up (analytic), scene split included
# ---------------------------------------------------------------------------------------------

def test_y_up_depth_matches_ray_casting(community):
    worst, mask_bad, checked = depth_check(community, COMMUNITY, "y",
                                           ("train", "val", "test", "scene"))
    assert checked > 9 * 40 * 40 * 0.04    # the view around the sensor sees the object small
    assert mask_bad == 0 and worst < 1e-3, (worst, mask_bad)


def test_y_up_depth_check_catches_a_wrong_axis(community):
    """The same casting with the boxes turned about Z instead of Y disagrees."""
    worst, mask_bad, _ = depth_check(community, COMMUNITY, "z", ("test",))
    assert worst > 1e-2 or mask_bad > 0


def test_z_up_auto_framing_depth_matches_ray_casting(tmp_path):
    assert main(["dataset", str(ANALYTIC_XML), "--out", str(tmp_path), "--res", "32", "--train",
                 "2", "--val", "1", "--test", "2", "--spp", "1", "--quiet"]) == 0
    meta = json.loads((tmp_path / "dataset.json").read_text())
    # no sensor: +Z; centre (0, 0, -0.05); rho = |(1.2, 1.2, 0.55)| = 1.78396;
    # D = rho / sin(0.85 * 19.80 deg) = 6.1618
    assert meta["framing"]["up"] == [0.0, 0.0, 1.0]
    np.testing.assert_allclose(meta["framing"]["center"], [0.0, 0.0, -0.05], atol=1e-6)
    assert meta["radius"] == pytest.approx(6.1618, abs=1e-3)
    worst, mask_bad, checked = depth_check(tmp_path, ANALYTIC, "z", ("train", "val", "test"))
    assert checked > 200 and mask_bad == 0 and worst < 1e-3
    assert not (tmp_path / "transforms_scene.json").exists()  # the file has no sensor


def test_a_radius_inside_the_scenes_bounding_sphere_is_named(tmp_path, capsys):
    """ANALYTIC's bounding sphere about its centre (0, 0, -0.05) has radius |(1.2, 1.2,
    0.55)| = 1.784: --radius 1.5 puts the orbit inside it and the dataset says so in one
    line; --radius 4 says nothing."""
    args = ["--res", "16", "--train", "1", "--val", "1", "--test", "1", "--spp", "1", "--quiet"]
    for r, inside in (("1.5", True), ("4", False)):
        capsys.readouterr()
        assert main(["dataset", str(ANALYTIC_XML), "--out", str(tmp_path / r), "--radius", r]
                    + args) == 0
        lines = [ln for ln in capsys.readouterr().out.splitlines() if "bounding sphere" in ln]
        assert lines == ([f"note: --radius {r} puts the cameras inside the scene's bounding "
                          "sphere (radius 1.784 about the centre 0, 0, -0.05): they stand "
                          "among its geometry; leave --radius out for a framing of the whole "
                          "scene"] if inside else [])


# ---------------------------------------------------------------------------------------------
# The scene's own sensor: the 'scene' split
# ---------------------------------------------------------------------------------------------

def test_scene_split_keeps_the_sensors_intrinsics_and_pose(community):
    tf = json.loads((community / "transforms_scene.json").read_text())
    (frame,) = tf["frames"]
    origin, target, up, fov_deg, (w, h) = COMMUNITY["sensor"]
    # 320x240 film, longer side scaled to the dataset's 40 px: 40x30, horizontal fov kept
    f = 20.0 / math.tan(math.radians(fov_deg) / 2)
    assert (frame["w"], frame["h"]) == (40, 30)
    assert frame["fl_x"] == pytest.approx(f, rel=1e-5) and frame["fl_y"] == frame["fl_x"]
    assert (frame["cx"], frame["cy"]) == pytest.approx((20.0, 15.0), abs=1e-5)
    assert frame["camera_angle_x"] == pytest.approx(math.radians(fov_deg), rel=1e-5)
    np.testing.assert_allclose(frame["transform_matrix"], look_at(origin, target, up), atol=1e-5)
    png = read_image(community / "scene" / "r_0.png")
    exr = read_exr(community / "scene" / "r_0.exr")
    assert png.shape == (30, 40, 4) and exr["Z"].shape == (30, 40)
    assert set(exr) == {"R", "G", "B", "A", "Z", "N.X", "N.Y", "N.Z"}
    assert 0.05 < np.mean(png[..., 3] > 0) < 0.9


def test_scene_split_is_a_held_out_reference_at_test_spp(tmp_path):
    """--test-spp renders the scene split (the reference `compare` scores renders against) as
    it renders the test split: byte for byte what --spp at that count gives, while the
    training views stay those of --spp."""
    base = ["--res", "16", "--train", "1", "--val", "1", "--test", "1", "--seed", "3",
            "--quiet"]
    runs = {"mixed": ["--spp", "2", "--test-spp", "16"], "high": ["--spp", "16"],
            "low": ["--spp", "2"]}
    for name, extra in runs.items():
        assert main(["dataset", str(COMMUNITY_XML), "--out", str(tmp_path / name)]
                    + base + extra) == 0
    for ext in ("png", "exr"):
        def raw(name, view):
            return (tmp_path / name / f"{view}.{ext}").read_bytes()
        assert raw("mixed", "scene/r_0") == raw("high", "scene/r_0") != raw("low", "scene/r_0")
        assert raw("mixed", "train/r_0") == raw("low", "train/r_0")


def test_scene_sensor_principal_point_and_scale(tmp_path):
    """An off-centre principal point and a portrait film survive the conversion: depth of
    the scene split still matches ray casting."""
    xml = COMMUNITY_XML.read_text().replace(
        '<string name="fov_axis" value="x"/>',
        '<string name="fov_axis" value="x"/><float name="principal_point_offset_x" value="0.1"/>'
        '<float name="principal_point_offset_y" value="-0.05"/>').replace(
        'name="width" value="320"', 'name="width" value="180"')
    scene = tmp_path / "scene.xml"
    scene.write_text(xml.replace('value="textures/', f'value="{ROOT / "scenes" / "textures"}/'))
    out = tmp_path / "ds"
    assert main(["dataset", str(scene), "--out", str(out), "--res", "48", "--train", "1",
                 "--val", "1", "--test", "1", "--spp", "1", "--quiet"]) == 0
    (frame,) = json.loads((out / "transforms_scene.json").read_text())["frames"]
    assert (frame["w"], frame["h"]) == (36, 48)  # 180x240 -> longer side 48
    assert frame["cx"] == pytest.approx(36 * 0.4) and frame["cy"] == pytest.approx(48 * 0.55)
    worst, mask_bad, checked = depth_check(out, COMMUNITY, "y", ("scene",))
    assert checked > 25 and mask_bad == 0 and worst < 1e-3


# ---------------------------------------------------------------------------------------------
# --poses: ground truth at the cameras of a transforms file
# ---------------------------------------------------------------------------------------------

def _poses_file(path: Path) -> list:
    centre = np.array([0.5, 0.5, 0.5])
    c2w = [look_at(centre + [1.4, 0.9, 1.1], centre, (0, 1, 0)),
           look_at(centre + [-1.2, 0.4, 1.5], centre, (0, 1, 0))]
    frames = [{"file_path": "images/a.png", "fl_x": 50.0, "cx": 20.0, "cy": 18.0, "w": 48,
               "h": 32, "transform_matrix": c2w[0].tolist()},
              {"file_path": "images/b.png", "camera_angle_x": 0.7,
               "transform_matrix": c2w[1].tolist()}]
    path.write_text(json.dumps({"frames": frames}))
    return c2w


def test_poses_file_renders_its_cameras(tmp_path):
    c2w = _poses_file(tmp_path / "cams.json")
    out = tmp_path / "ds"
    assert main(["dataset", str(COMMUNITY_XML), "--out", str(out), "--poses",
                 str(tmp_path / "cams.json"), "--width", "48", "--height", "32", "--spp", "1",
                 "--quiet"]) == 0
    assert not (out / "transforms_train.json").exists()
    tf = json.loads((out / "transforms_test.json").read_text())
    assert [f["file_path"] for f in tf["frames"]] == ["./test/r_0", "./test/r_1"]
    for k in range(2):
        np.testing.assert_array_equal(tf["frames"][k]["transform_matrix"], c2w[k])
    assert (tf["frames"][0]["w"], tf["frames"][0]["h"], tf["frames"][0]["cx"]) == (48, 32, 20.0)
    assert read_exr(out / "test" / "r_0.exr")["Z"].shape == (32, 48)
    assert read_exr(out / "test" / "r_1.exr")["Z"].shape == (32, 48)  # Blender fov at the size
    from drnerf.loaders import load_dataset

    K = load_dataset(out, "test").intrinsics              # one size: eval --data reads it
    assert (K[0].fx, K[0].cx, K[1].cx) == (50.0, 20.0, 24.0)
    worst, mask_bad, checked = depth_check(out, COMMUNITY, "y", ("test",))
    assert checked > 60 and mask_bad == 0 and worst < 1e-3
    assert (out / "transforms_scene.json").exists()


# ---------------------------------------------------------------------------------------------
# The training box
# ---------------------------------------------------------------------------------------------

def test_training_grids_cover_the_recorded_box(community, tmp_path):
    from drnerf.train import TrainConfig, build_trainer

    box = np.array(json.loads((community / "dataset.json").read_text())["aabb"])
    trainer = build_trainer(community, tmp_path / "run", TrainConfig(iters=1), progress=False)
    cfg = trainer.field.config
    np.testing.assert_allclose([cfg.aabb_min, cfg.aabb_max], box, rtol=1e-6)
    grid = trainer.model.sampler.grid
    np.testing.assert_allclose([grid.aabb_min, grid.aabb_max], box, rtol=1e-6)
    np.testing.assert_allclose(trainer.model.bounds.aabb, box, rtol=1e-6)


def test_nerfstudio_file_carries_its_box(tmp_path):
    from drnerf.io import write_png
    from drnerf.loaders import load_dataset

    write_png(tmp_path / "a.png", np.full((8, 8, 3), 0.5, np.float32))
    frame = {"file_path": "a.png", "transform_matrix": look_at((0, 3, 0), (0, 0, 0), (0, 0, 1)).tolist()}
    meta = {"fl_x": 8.0, "fl_y": 8.0, "cx": 4.0, "cy": 4.0, "w": 8, "h": 8,
            "aabb": [[0.1, 0.2, 0.3], [0.9, 1.0, 1.1]], "frames": [frame],
            "test_filenames": ["a.png"]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    ds = load_dataset(tmp_path, "test")
    np.testing.assert_array_equal(ds.aabb, meta["aabb"])
    assert ds.scene_bounds().aabb == ((0.1, 0.2, 0.3), (0.9, 1.0, 1.1))


# ---------------------------------------------------------------------------------------------
# Bad input: one line, exit 2
# ---------------------------------------------------------------------------------------------

def _bad(capsys, argv, expect):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("drnerf: error:"), err
    assert expect in err, err


@pytest.mark.parametrize("body,expect", [
    ('<shape type="merge"></shape>', "empty bounding box"),
    ('<shape type="sphere"><float name="radius" value="0"/></shape>', "empty bounding box"),
    ('<shape type="sphere"><point name="center" x="3e38" y="0" z="0"/>'
     '<float name="radius" value="3e38"/></shape>', "infinite bounding box"),
])
def test_scene_box_must_be_finite_and_not_empty(tmp_path, capsys, body, expect):
    xml = tmp_path / "s.xml"
    xml.write_text(f'<scene version="3.0.0">{body}</scene>')
    _bad(capsys, ["dataset", str(xml), "--out", str(tmp_path / "o"), "--quiet"], expect)


@pytest.mark.parametrize("frame,expect", [
    ({"camera_angle_x": 0.7, "transform_matrix": np.eye(4)[:3].tolist()},
     "transform_matrix must be a 4x4 matrix (or 16 numbers row by row), got shape (3, 4)"),
    ({"camera_angle_x": 0.7, "transform_matrix": [[float("nan")] * 4] * 4}, "NaN or inf"),
    ({"transform_matrix": np.eye(4).tolist()}, "frame 0: no intrinsics"),
    ({"fl_x": 20.0, "transform_matrix": np.eye(4).tolist()}, "needs the image size"),
    ({"fl_x": 20.0, "fl_y": 25.0, "w": 8, "h": 8, "transform_matrix": np.eye(4).tolist()},
     "square pixels"),
])
def test_bad_poses_files(tmp_path, capsys, frame, expect):
    path = tmp_path / "p.json"
    path.write_text(json.dumps({"frames": [frame]}))
    _bad(capsys, ["dataset", str(COMMUNITY_XML), "--out", str(tmp_path / "o"), "--poses",
                  str(path), "--quiet"], expect)


# ---------------------------------------------------------------------------------------------
# drnerf render RUN --scene SCENE.xml
# ---------------------------------------------------------------------------------------------

TINY = dict(name="classic", pos_freqs=2, dir_freqs=1, depth=2, width=16, skips=(1,),
            colour_width=8, n_samples=8, n_importance=8, seed=3)


def _tiny_run(run_dir, data, box):
    """A tiny classic-field run over ``box`` saved as a checkpoint; returns its Model."""
    import dataclasses

    from drnerf.bounds import SceneBounds
    from drnerf.checkpoint import RunRecord, save_checkpoint
    from drnerf.field import MLPField, MLPFieldConfig
    from drnerf.model import Model
    from drnerf.samplers import HierarchicalSampler

    run_dir.mkdir(parents=True, exist_ok=True)
    field = MLPField(MLPFieldConfig(**TINY))
    model = Model(field, HierarchicalSampler(8, 8), SceneBounds(aabb=box))
    record = RunRecord(step=3, field=dataclasses.asdict(field.config),
                       sampler=model.sampler.to_dict(), bounds=model.bounds, data=str(data))
    save_checkpoint(run_dir, record, model.state_arrays())
    return model


def test_render_scene_equals_the_run_at_the_sensor(community, tmp_path, capsys):
    from drnerf.dataset import load_scene
    from drnerf.scene_sensors import scene_cameras

    box = [[0.2, -0.05, 0.2], [0.8, 1.05, 0.8]]
    model = _tiny_run(tmp_path / "run", community, box)
    out = tmp_path / "out"
    assert main(["render", str(tmp_path / "run"), "--scene", str(COMMUNITY_XML), "--out",
                 str(out)]) == 0
    (_, c2w, K), = scene_cameras(load_scene(COMMUNITY_XML), 40)
    assert (K.width, K.height) == (40, 30)   # the dataset's resolution, like its scene split
    ref = model.render_camera(c2w, K, bg=None)
    exr = read_exr(out / "r_0.exr")
    assert exr["A"].shape == (30, 40) and all(np.all(np.isfinite(v)) for v in exr.values())
    assert ref["opacity"].max() > 0.05 and ref["opacity"].min() < ref["opacity"].max() - 0.01
    np.testing.assert_allclose(exr["A"], ref["opacity"], atol=1e-5)
    seen = ref["opacity"] > 1e-2
    np.testing.assert_allclose(exr["Z"][seen], ref["depth"][seen], rtol=1e-4)
    png = read_image(out / "r_0.png")
    white = ref["rgb"] + (1.0 - ref["opacity"][..., None])
    np.testing.assert_allclose(png, np.clip(white, 0, 1), atol=0.5 / 255 + 1e-4)
    # the files pair with the scene split's ground truth
    capsys.readouterr()
    assert main(["compare", str(community / "scene"), str(out), "--bg", "white", "--json",
                 str(tmp_path / "c.json")]) == 0
    pairs = {p["name"]: p for p in json.loads((tmp_path / "c.json").read_text())["pairs"]}
    assert sorted(pairs) == ["r_0.exr", "r_0.png"]
    gt = read_image(community / "scene" / "r_0.png").astype(np.float64)
    gt_white = gt[..., :3] * gt[..., 3:] + (1.0 - gt[..., 3:])   # straight alpha over white
    mse = np.mean((gt_white - png.astype(np.float64)) ** 2)
    assert pairs["r_0.png"]["values"]["psnr"] == pytest.approx(10 * math.log10(1 / mse), rel=1e-4)
    # drnerf eval --split scene scores the same cameras against the same references in one step
    assert main(["eval", str(tmp_path / "run"), "--split", "scene"]) == 0
    scored = json.loads((tmp_path / "run" / "eval_scene.json").read_text())
    assert scored["per_view"][0]["view"] == "scene/r_0.png"
    assert scored["psnr"] == pytest.approx(pairs["r_0.png"]["values"]["psnr"], abs=2e-3)
    assert scored["ssim"] == pytest.approx(pairs["r_0.png"]["values"]["ssim"], abs=1e-3)


MIRRORED_TWO_FILMS_XML = """<scene version="3.0.0">
  <shape type="sphere"><point name="center" x="0.3" y="0.5" z="0"/>
    <float name="radius" value="0.5"/><bsdf type="diffuse"/></shape>
  <shape type="cube"><transform name="to_world"><scale value="0.3"/>
    <translate x="-0.5" y="0.3" z="0.2"/></transform><bsdf type="diffuse">
    <rgb name="reflectance" value="0.8, 0.2, 0.1"/></bsdf></shape>
  <emitter type="constant"/>
  <sensor type="perspective"><float name="fov" value="45"/>
    <transform name="to_world"><scale x="-1"/>
      <lookat origin="1, 1.5, 4" target="0, 0.4, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="300"/><integer name="height" value="200"/>
      <rfilter type="box"/></film></sensor>
  <sensor type="perspective"><float name="fov" value="40"/>
    <transform name="to_world"><lookat origin="-3, 1, 2.5" target="0, 0.4, 0" up="0, 1, 0"/>
    </transform>
    <film type="hdrfilm"><integer name="width" value="200"/><integer name="height" value="300"/>
      <rfilter type="box"/></film></sensor>
</scene>
"""


def test_scene_split_of_a_mirrored_sensor_and_two_films_is_scored_and_shown(tmp_path, capsys):
    """A sensor with a negative scale (its image mirrored) and a second sensor of another
    aspect: drnerf's own scene split holds a mirrored camera and two image sizes. eval
    --split scene scores both views, each as compare scores render --scene's image of it
    against the same reference (an independent path through Mitsuba's sensors); the viewer
    loads the split and draws the mirrored camera as its unmirrored twin."""
    from drnerf.camera import is_mirrored
    from drnerf.loaders import load_split_by_size
    from drnerf.viewer.app import load_splits
    from drnerf.viewer.geometry import browser_camera_from_pose

    xml = tmp_path / "two.xml"
    xml.write_text(MIRRORED_TWO_FILMS_XML)
    data, run = tmp_path / "data", tmp_path / "run"
    assert main(["dataset", str(xml), "--out", str(data), "--res", "24", "--train", "8",
                 "--val", "1", "--test", "1", "--spp", "4", "--quiet"]) == 0
    groups = load_split_by_size(data, "scene")
    assert [(g.width, g.height, g.names) for g in groups] == [
        (24, 16, ["scene/r_0.png"]), (16, 24, ["scene/r_1.png"])]
    assert is_mirrored(groups[0].c2w[0]) and not is_mirrored(groups[1].c2w[0])
    assert main(["train", str(data), "--out", str(run), "--iters", "30", "--val-every", "0",
                 "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["eval", str(run), "--split", "scene"]) == 0
    assert "24x16 and 16x24 views" in capsys.readouterr().out
    scored = json.loads((run / "eval_scene.json").read_text())
    assert scored["image_sizes"] == [[24, 16], [16, 24]]
    assert main(["render", str(run), "--scene", str(xml), "--out", str(tmp_path / "r")]) == 0
    assert main(["compare", str(data / "scene"), str(tmp_path / "r"), "--bg", "white",
                 "--metrics", "psnr", "--json", str(tmp_path / "c.json")]) == 0
    pairs = {p["name"]: p["values"]["psnr"]
             for p in json.loads((tmp_path / "c.json").read_text())["pairs"]}
    for row in scored["per_view"]:
        name = Path(row["view"]).name
        assert row["psnr"] == pytest.approx(pairs[name], abs=0.01), (name, row, pairs)
    # the mirrored view's render flipped left-right scores far below it: the match above
    # is the mirror's, not a symmetric picture's
    gt = read_image(data / "scene" / "r_0.png").astype(np.float64)
    gt = gt[..., :3] * gt[..., 3:] + (1.0 - gt[..., 3:])
    flipped = read_image(tmp_path / "r" / "r_0.png")[:, ::-1, :3].astype(np.float64)
    assert 10 * math.log10(1 / np.mean((gt - flipped) ** 2)) < pairs["r_0.png"] - 3.0
    shown = load_splits(data)["scene"]
    assert len(shown) == 2 and [K.width for K in shown.intrinsics] == [24, 16]
    from drnerf.model import load_model
    assert load_model(run).move_into_run_frame(shown) is False    # drnerf view RUN's step
    cam = browser_camera_from_pose(shown.c2w[0], shown.intrinsics[0])
    twin = shown.c2w[0].copy()
    twin[:3, 0] *= -1.0
    same = browser_camera_from_pose(twin, shown.intrinsics[0])
    np.testing.assert_allclose(cam.wxyz, same.wxyz)
    np.testing.assert_allclose(cam.position, shown.c2w[0][:3, 3])
    assert abs(np.linalg.norm(cam.wxyz) - 1.0) < 1e-9


def test_a_scene_sensor_that_sees_nothing_is_named(tmp_path, capsys):
    """Of a scene's two sensors the second looks away from everything: its view in the
    scene split is empty, and the dataset names it in a note (its score would be PSNR inf
    of two empty images); the first, which sees the ball, is not named."""
    xml = tmp_path / "away.xml"
    sensor = ('<sensor type="perspective"><float name="fov" value="40"/><transform '
              'name="to_world"><lookat origin="0, 0, 4" target="{t}" up="0, 1, 0"/>'
              '</transform><film type="hdrfilm"><integer name="width" value="16"/><integer '
              'name="height" value="16"/></film></sensor>')
    xml.write_text('<scene version="3.0.0"><shape type="sphere"><bsdf type="diffuse"/>'
                   '</shape><emitter type="constant"/>' + sensor.format(t="0, 0, 0")
                   + sensor.format(t="0, 0, 8") + '</scene>')
    capsys.readouterr()
    assert main(["dataset", str(xml), "--out", str(tmp_path / "d"), "--res", "16", "--train",
                 "4", "--val", "1", "--test", "1", "--spp", "2", "--quiet"]) == 0
    notes = [ln for ln in capsys.readouterr().out.splitlines() if "no geometry at any" in ln]
    assert len(notes) == 1 and "view scene/r_1 meets" in notes[0] and "scene/r_0" not in notes[0]
    alpha = read_image(tmp_path / "d" / "scene" / "r_1.png")[..., 3]
    assert alpha.max() == 0.0 and read_image(tmp_path / "d" / "scene" / "r_0.png")[..., 3].max() > 0


def test_orbit_of_a_y_up_dataset_circles_its_recorded_up_axis(community, tmp_path):
    """Orbit defaults come from dataset.json's framing: at the dataset's test elevation and
    count they repeat its test cameras; every frame has image up towards +Y, no roll, and
    sits at the recorded distance from the recorded centre, 30 degrees above the XZ plane."""
    from drnerf.loaders import load_dataset
    from drnerf.views import orbit_defaults, orbit_views

    f = json.loads((community / "dataset.json").read_text())["framing"]
    ds = load_dataset(community, "test")
    d = orbit_defaults(ds, None)
    np.testing.assert_array_equal(d["up"], [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(d["target"], f["center"])
    assert d["radius"] == f["radius"]
    vs = orbit_views(6, 30.0, d["radius"], d["K"], d["target"], d["up"])
    np.testing.assert_allclose(np.stack([v.c2w for v in vs]), ds.c2w, atol=1e-12)
    for v in orbit_views(7, 45.0, 2.0, d["K"], d["target"], d["up"]):
        rel = v.c2w[:3, 3] - np.asarray(f["center"])
        assert np.linalg.norm(rel) == pytest.approx(2.0, rel=1e-12)
        assert rel[1] == pytest.approx(2.0 * math.sin(math.radians(45.0)), rel=1e-12)
        assert v.c2w[1, 1] == pytest.approx(math.cos(math.radians(45.0)), rel=1e-12)  # image up
        assert abs(v.c2w[1, 0]) < 1e-12                    # image x horizontal: no roll
    # drnerf render --orbit renders exactly those cameras (not the +Z orbit about the box)
    from drnerf.views import resize_intrinsics

    model = _tiny_run(tmp_path / "run", community, [[0.2, -0.05, 0.2], [0.8, 1.05, 0.8]])
    assert main(["render", str(tmp_path / "run"), "--orbit", "3", "--elevation", "10",
                 "--width", "8", "--out", str(tmp_path / "o")]) == 0
    K8 = resize_intrinsics(d["K"], 8)
    for v in orbit_views(3, 10.0, f["radius"], K8, f["center"], (0.0, 1.0, 0.0)):
        exr = read_exr(tmp_path / "o" / f"{v.name}.exr")
        ref = model.render_camera(v.c2w, K8, bg=None)
        np.testing.assert_allclose(exr["A"], ref["opacity"], atol=1e-5)
        np.testing.assert_allclose(exr["Z"], ref["depth"], atol=1e-4)


def test_render_scene_skips_sensors_it_cannot_render_as_the_scene_split_does(
        tmp_path, capsys, community):
    """A file with an orthographic sensor after its perspective one: ``render --scene``
    renders the perspective sensor as r_0 (the scene split's r_0), names the other in one
    line, and says that the file is not the dataset's after the file has loaded."""
    from drnerf.dataset import load_scene
    from drnerf.scene_sensors import scene_cameras

    model = _tiny_run(tmp_path / "run", community, [[0.2, -0.05, 0.2], [0.8, 1.05, 0.8]])
    import shutil

    shutil.copytree(COMMUNITY_XML.parent / "textures", tmp_path / "textures")
    xml = tmp_path / "two.xml"
    xml.write_text(COMMUNITY_XML.read_text().replace(
        "</scene>", '<sensor type="orthographic"><film type="hdrfilm"/></sensor></scene>'))
    capsys.readouterr()
    assert main(["render", str(tmp_path / "run"), "--scene", str(xml), "--out",
                 str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("note: the run was trained on a dataset of")
    assert ("sensor 1 is of type 'orthographic': no pinhole camera matches it, so the "
            "dataset's scene split and render --scene leave it out") in out
    assert sorted(p.name for p in (tmp_path / "o").glob("r_*")) == ["r_0.exr", "r_0.png"]
    (_, c2w, K), = scene_cameras(load_scene(xml), 40)
    np.testing.assert_allclose(read_exr(tmp_path / "o" / "r_0.exr")["A"],
                               model.render_camera(c2w, K, bg=None)["opacity"], atol=1e-5)


def test_render_scene_refuses_a_file_without_a_sensor_it_can_render(tmp_path, capsys,
                                                                     community):
    _tiny_run(tmp_path / "run", community, [[0, 0, 0], [1, 1, 1]])
    xml = tmp_path / "ortho.xml"
    xml.write_text('<scene version="3.0.0"><sensor type="orthographic"/>'
                   '<shape type="sphere"/></scene>')
    _bad(capsys, ["render", str(tmp_path / "run"), "--scene", str(xml), "--out",
                  str(tmp_path / "o")], f"scene '{xml}' has no sensor drnerf can render (its "
                                        "sensors: orthographic): add a <sensor type=\"perspective\"> "
                                        "(supported: perspective, thinlens)")
    # a file that does not load: its error alone, not the note that it is another file first
    xml.write_text('<scene version="3.0.0"><shape type="sphre"/></scene>')
    capsys.readouterr()
    assert main(["render", str(tmp_path / "run"), "--scene", str(xml), "--out",
                 str(tmp_path / "o")]) == 2
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err.count("\n") == 1 and "sphre" in cap.err, cap
    _bad(capsys, ["render", str(tmp_path / "run"), "--scene", str(COMMUNITY_XML), "--out",
                  str(tmp_path / "o"), "--width", "8", "--height", "8"], "not both")
    xml.write_text('<scene version="3.0.0"><shape type="sphere"/></scene>')
    _bad(capsys, ["render", str(tmp_path / "run"), "--scene", str(xml), "--out",
                  str(tmp_path / "o")], "has no sensor")
    _bad(capsys, ["render", str(tmp_path / "run"), "--scene", str(COMMUNITY_XML), "--out",
                  str(tmp_path / "o"), "--width", "100000"],
         "rendering a 100000x75000 view needs about")
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------------
# --integrator scene, --show-emitters
# ---------------------------------------------------------------------------------------------

def _lit_sphere(tmp_path, integrator: str) -> Path:
    xml = tmp_path / "sphere.xml"
    xml.write_text(f'<scene version="3.0.0">{integrator}<emitter type="constant"><rgb '
                   'name="radiance" value="0.7"/></emitter><shape type="sphere"><point '
                   'name="center" x="0" y="2" z="0"/><float name="radius" value="0.5"/></shape>'
                   '</scene>')
    return xml


def _exr_planes(out: Path) -> tuple:
    exr = read_exr(out / "test" / "r_0.exr")
    rgb = np.stack([exr[c] for c in "RGB"], axis=-1).astype(np.float64)
    return rgb, exr["A"].astype(np.float64)


@pytest.mark.parametrize("flags", [[], ["--integrator", "scene"],
                                   ["--integrator", "scene", "--show-emitters"]])
def test_scene_integrator_and_emitters(tmp_path, flags):
    """The file's integrator has max_depth 1: only emitters seen directly, so with emitters
    hidden the sphere renders black; drnerf's path tracer lights it; shown, the constant
    emitter fills the background with its radiance 0.7 and alpha 1."""
    xml = _lit_sphere(tmp_path, '<integrator type="path"><integer name="max_depth" '
                                'value="1"/></integrator>')
    out = tmp_path / "ds"
    assert main(["dataset", str(xml), "--out", str(out), "--res", "16", "--train", "1", "--val",
                 "1", "--test", "1", "--spp", "4", "--quiet"] + flags) == 0
    rgb, a = _exr_planes(out)
    z = np.pad(read_exr(out / "test" / "r_0.exr")["Z"], 1, mode="edge")
    near = [z[1 + u:17 + u, 1 + v:17 + v] > 0 for u in (-1, 0, 1) for v in (-1, 0, 1)]
    hit, miss = np.all(near, axis=0), ~np.any(near, axis=0)  # 3x3 neighbourhoods
    assert hit.sum() > 10 and miss.sum() > 20
    if not flags:
        assert rgb[hit].mean() > 0.1 and np.all(a[miss] == 0)
    elif "--show-emitters" not in flags:
        assert np.all(rgb == 0) and np.all(a[miss] == 0) and np.all(a[hit] == 1)
    else:
        assert np.all(a == 1)
        np.testing.assert_allclose(rgb[miss], 0.7, atol=1e-3)  # half floats
        assert np.all(rgb[hit] == 0)
    assert json.loads((out / "dataset.json").read_text())["integrator"] == \
        ("scene" if flags else "path")





def test_a_depth_integrator_or_an_aov_one_is_refused(tmp_path, capsys):
    """A depth integrator's colour is a distance; an aov integrator around a path tracer
    would render the emitters drnerf hides (its inner integrator is out of reach): each one
    line, before the output folder exists."""
    xml = _lit_sphere(tmp_path, '<integrator type="depth"/>')
    _bad(capsys, ["dataset", str(xml), "--out", str(tmp_path / "o"), "--integrator", "scene",
                  "--res", "8", "--quiet"], "(DepthIntegrator) renders the distance to the "
                  "surface, not colour; use --integrator path")
    xml = _lit_sphere(tmp_path, '<integrator type="aov"><string name="aovs" value="dd:depth"/>'
                                '<integrator type="path"/></integrator>')
    _bad(capsys, ["dataset", str(xml), "--out", str(tmp_path / "o"), "--integrator", "scene",
                  "--res", "8", "--quiet"], "is an aov integrator, whose inner integrator")
    for inner in ('<integrator type="path"/>', ""):   # Mitsuba prints this one as 'Scene[...]'
        xml = _lit_sphere(tmp_path, f'<integrator type="moment">{inner}</integrator>')
        _bad(capsys, ["dataset", str(xml), "--out", str(tmp_path / "o"), "--integrator",
                      "scene", "--res", "8", "--quiet"], "(MomentIntegrator) renders moments "
                      "of its inner integrator's samples, not colour; use --integrator path")
    assert not (tmp_path / "o").exists()


def test_a_first_run_refused_while_rendering_leaves_nothing_behind(tmp_path, capsys,
                                                                   monkeypatch):
    """A first run into a folder that fails on a view (here the colour integrator's channels,
    as an integrator with AOVs of its own would) removes what it wrote, its settings record
    included, so the corrected command with other settings is not refused as a folder of
    other settings; a folder that held views before keeps them."""
    import drnerf.dataset as D

    xml = _lit_sphere(tmp_path, "")
    out = tmp_path / "o"
    args = ["dataset", str(xml), "--out", str(out), "--res", "8", "--train", "2", "--val", "1",
            "--test", "1", "--spp", "1", "--quiet"]
    calls, render = [], D.ViewRenderer.render

    def fail_third(self, *a, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise UserError("the colour integrator (X) returned 10 channels, not RGBA")
        return render(self, *a, **kw)

    monkeypatch.setattr(D.ViewRenderer, "render", fail_third)
    _bad(capsys, args, "returned 10 channels, not RGBA")
    assert not out.exists()
    monkeypatch.setattr(D.ViewRenderer, "render", render)
    assert main(args + ["--spp", "2"]) == 0                      # other settings: accepted
    (out / "test" / "r_0.png").unlink()                          # one view to render again
    monkeypatch.setattr(D.ViewRenderer, "render", fail_third)
    calls[:] = [1, 1]
    _bad(capsys, args + ["--spp", "2"], "returned 10 channels, not RGBA")
    assert (out / "train" / "r_0.png").is_file() and (out / SETTINGS_FILE).is_file()


def test_render_scene_supersampled_equals_the_run_supersampled(community, tmp_path):
    """--supersample 2 with --scene (4 non-jittered stratified samples per pixel through the
    nerf integrator) gives what Model.render_camera(..., supersample=2) gives, and differs from
    the pixel-centre render."""
    from drnerf.dataset import load_scene
    from drnerf.scene_sensors import scene_cameras

    box = [[0.2, -0.05, 0.2], [0.8, 1.05, 0.8]]
    model = _tiny_run(tmp_path / "run", community, box)
    out = tmp_path / "out"
    assert main(["render", str(tmp_path / "run"), "--scene", str(COMMUNITY_XML), "--out",
                 str(out), "--supersample", "2"]) == 0
    (_, c2w, K), = scene_cameras(load_scene(COMMUNITY_XML), 40)
    ref = model.render_camera(c2w, K, bg=None, supersample=2)
    centre = model.render_camera(c2w, K, bg=None)
    exr = read_exr(out / "r_0.exr")
    np.testing.assert_allclose(exr["A"], ref["opacity"], atol=1e-5)
    assert np.abs(exr["A"] - centre["opacity"]).max() > 1e-3
    png = read_image(out / "r_0.png")
    white = ref["rgb"] + (1.0 - ref["opacity"][..., None])
    np.testing.assert_allclose(png, np.clip(white, 0, 1), atol=0.5 / 255 + 1e-4)


def test_a_scene_with_an_envmap_loads_with_one_worker_thread(tmp_path):
    """With $DRNERF_THREADS=1 Mitsuba alone never finishes loading a scene with an envmap
    emitter; drnerf loads scenes with 2 threads and goes back to 1 for the rest."""
    _one_thread("import sys; from drnerf.cli import main; "
                "from drnerf.backend import set_variant; set_variant(); import drjit as dr; "
                f"rc = main(['dataset', {str(COMMUNITY_XML)!r}, '--out', "
                f"{str(tmp_path / 'd')!r}, '--res', '8', '--train', '1', '--val', '1', "
                "'--test', '1', '--spp', '1', '--quiet']); print('threads', "
                "dr.thread_count()); sys.exit(rc)")
    assert (tmp_path / "d" / "transforms_train.json").is_file()


def _one_thread(code: str) -> None:
    """Run Python ``code`` with $DRNERF_THREADS=1 (2 minutes at most); it must exit 0 and
    print 'threads 1' (the worker count it ends with)."""
    import os
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**os.environ, "DRNERF_THREADS": "1"}, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "threads 1" in proc.stdout


def test_a_bitmap_written_by_mitsuba_with_one_worker_thread_needs_loading_threads(tmp_path):
    """With one Dr.Jit worker thread Mitsuba 3.9 never returns from writing a bitmap
    (``mi.util.write_bitmap``; drnerf writes its images with imageio and OpenEXR); inside
    ``drnerf.backend.loading_threads()`` it writes, and the thread count is 1 again after."""
    _one_thread("import numpy as np; from drnerf.backend import set_variant, loading_threads; "
                "set_variant(); import drjit as dr, mitsuba as mi\n"
                "with loading_threads():\n"
                f"    mi.util.write_bitmap({str(tmp_path / 'b.exr')!r}, np.ones((4, 4, 3), "
                "np.float32), write_async=False)\n"
                "print('threads', dr.thread_count())")
    np.testing.assert_allclose(read_exr(tmp_path / "b.exr")["R"], 1.0)


def test_render_scene_takes_a_thin_lens_as_its_pinhole(community, tmp_path, capsys):
    """The community scene with its sensor made a thin lens renders, with a one-line note,
    the same image as the perspective sensor at that pose and field of view."""
    text = COMMUNITY_XML.read_text().replace('value="textures/',
                                             f'value="{COMMUNITY_XML.parent}/textures/')
    thin = text.replace('<sensor type="perspective"', '<sensor type="thinlens"', 1).replace(
        '<float name="fov"', '<float name="aperture_radius" value="0.02"/>'
        '<float name="focus_distance" value="2"/><float name="fov"', 1)
    assert thin.count("thinlens") == 1 and "aperture_radius" in thin
    xml = tmp_path / "thin.xml"
    xml.write_text(thin)
    _tiny_run(tmp_path / "run", community, [[0.2, -0.05, 0.2], [0.8, 1.05, 0.8]])
    pin = tmp_path / "pin.xml"
    pin.write_text(text)
    for name, scene in (("p", pin), ("t", xml)):
        capsys.readouterr()
        assert main(["render", str(tmp_path / "run"), "--scene", str(scene), "--out",
                     str(tmp_path / name)]) == 0
        notes = [l for l in capsys.readouterr().out.splitlines() if "thin lens" in l]
        assert notes == ([] if name == "p" else [
            "sensor 0 is a thin lens (aperture radius 0.02): taken as the pinhole camera at "
            "its pose and field of view, without depth of field"])
    a, b = (read_exr(tmp_path / n / "r_0.exr") for n in ("p", "t"))
    assert a["A"].max() > 0.05
    for ch in ("R", "A", "Z"):
        np.testing.assert_allclose(b[ch], a[ch], atol=1e-5)


def test_a_mirrored_sensor_renders_alike_from_the_scene_and_from_its_pose(community, tmp_path,
                                                                        capsys):
    """A sensor with <scale x="-1"/> before its lookat (a left-handed camera, as scenes from
    older Mitsuba versions carry): the scene split's pose has determinant -1, ``render
    --poses`` of that pose gives the image ``render --scene`` gives through Mitsuba's own
    sensor, with a note, and that image is the right-handed camera's mirrored."""
    from drnerf.dataset import load_scene
    from drnerf.scene_sensors import scene_cameras

    text = COMMUNITY_XML.read_text().replace('value="textures/',
                                             f'value="{COMMUNITY_XML.parent}/textures/')
    mirrored = text.replace('<transform name="to_world"><lookat origin="2, 1.4, 2.3"',
                            '<transform name="to_world"><scale x="-1"/><lookat '
                            'origin="2, 1.4, 2.3"', 1)
    assert mirrored.count('<scale x="-1"/>') == 1
    xml = tmp_path / "mirrored.xml"
    xml.write_text(mirrored)
    (_, c2w, K), = scene_cameras(load_scene(xml), 40)
    assert np.linalg.det(c2w[:3, :3]) == pytest.approx(-1.0)
    model = _tiny_run(tmp_path / "run", community, [[0.2, -0.05, 0.2], [0.8, 1.05, 0.8]])
    poses = tmp_path / "poses.json"
    poses.write_text(json.dumps({"frames": [{
        "file_path": "r_0", "transform_matrix": c2w.tolist(), "fl_x": K.fx, "fl_y": K.fy,
        "cx": K.cx, "cy": K.cy, "w": K.width, "h": K.height}]}))
    assert main(["render", str(tmp_path / "run"), "--scene", str(xml), "--out",
                 str(tmp_path / "s")]) == 0
    capsys.readouterr()
    assert main(["render", str(tmp_path / "run"), "--poses", str(poses), "--out",
                 str(tmp_path / "p")]) == 0
    assert (f"note: 1 of the 1 cameras of --poses {poses} are mirrored (left-handed: "
            "determinant < 0, as a Mitsuba sensor with a negative scale), rendered as Mitsuba "
            "renders them: the image mirrored") in capsys.readouterr().out.splitlines()
    a, b = (read_exr(tmp_path / n / "r_0.exr") for n in ("s", "p"))
    assert a["A"].max() > 0.05 and np.abs(a["A"] - a["A"][:, ::-1]).max() > 0.02
    for ch in ("R", "A", "Z"):
        np.testing.assert_allclose(b[ch], a[ch], atol=1e-5)
    right = model.render_camera(c2w @ np.diag([-1.0, 1.0, 1.0, 1.0]),
                                Intrinsics(K.fx, K.fy, K.width - K.cx, K.cy, K.width,
                                           K.height), bg=None)
    np.testing.assert_allclose(b["A"], right["opacity"][:, ::-1], atol=1e-5)
    # a dataset's own poses stay right-handed: a mirrored one there is refused (tested in
    # test_loaders), and so is one given to drnerf dataset --poses, which writes a dataset
    assert main(["dataset", str(xml), "--out", str(tmp_path / "d"), "--poses", str(poses),
                 "--res", "16", "--spp", "1", "--quiet"]) == 2
    assert "is a mirror (determinant < 0)" in capsys.readouterr().err


def test_poses_from_a_camera_path_render_its_cameras(tmp_path):
    """A nerfstudio viewer camera path as --poses: the test split holds its cameras, at its
    render size and vertical field of view (f = H / (2 tan(fov / 2)))."""
    centre = np.array([0.5, 0.5, 0.5])
    c2w = [look_at(centre + [1.4, 0.9, 1.1], centre, (0, 1, 0)),
           look_at(centre + [-1.2, 0.4, 1.5], centre, (0, 1, 0))]
    path = tmp_path / "camera_path.json"
    path.write_text(json.dumps({"camera_type": "perspective", "render_width": 36,
                                "render_height": 24, "camera_path": [
                                    {"camera_to_world": m.reshape(-1).tolist(), "fov": 30.0}
                                    for m in c2w]}))
    out = tmp_path / "ds"
    assert main(["dataset", str(COMMUNITY_XML), "--out", str(out), "--poses", str(path),
                 "--res", "40", "--spp", "1", "--quiet"]) == 0
    tf = json.loads((out / "transforms_test.json").read_text())
    f = 12.0 / math.tan(math.radians(15.0))
    for k in range(2):
        fr = tf["frames"][k]
        np.testing.assert_allclose(fr["transform_matrix"], c2w[k], atol=1e-12)
        assert (fr["w"], fr["h"]) == (36, 24)
        assert fr["fl_x"] == pytest.approx(f, rel=1e-9) and fr["cx"] == 18.0
    assert read_exr(out / "test" / "r_1.exr")["Z"].shape == (24, 36)
    worst, mask_bad, checked = depth_check(out, COMMUNITY, "y", ("test",))
    assert checked > 60 and mask_bad == 0 and worst < 1e-3


def test_a_box_replaces_near_far_so_a_closer_camera_sees_the_scene(tmp_path):
    """drnerf datasets record the orbit's near/far (distances from its cameras) with the box:
    the run's bounds keep the box alone, so a camera closer than near (a scene's own sensor)
    sees the field; a checkpoint written with both loads with the box alone."""
    from drnerf.bounds import SceneBounds
    from drnerf.camera import Intrinsics
    from drnerf.loaders import Dataset
    from drnerf.model import Model, load_model, new_model

    box = np.array([[-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]])
    ds = Dataset(np.zeros((1, 2, 2, 4), np.float32), np.eye(4)[None], [None], 6.0, 11.0, box,
                 "srgb", "train", tmp_path, "blender")
    assert ds.scene_bounds() == SceneBounds(aabb=box.tolist())
    ds.aabb = None
    assert ds.scene_bounds() == SceneBounds(6.0, 11.0)
    old = SceneBounds(6.0, 11.0, box.tolist())
    model = new_model("hashgrid", old, seed=1)
    K = Intrinsics.from_camera_angle_x(0.8, 8, 8)
    near_cam = look_at((0.0, -3.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    assert model.render_camera(near_cam, K)["opacity"].max() == 0.0     # cut by near = 6
    model.save(tmp_path, 1)
    back = load_model(tmp_path)
    assert back.bounds == SceneBounds(aabb=box.tolist())
    seen = back.render_camera(near_cam, K)["opacity"]
    assert seen.max() > 0.05
    same = Model(model.field, model.sampler, SceneBounds(aabb=box.tolist()))
    np.testing.assert_array_equal(same.render_camera(near_cam, K)["opacity"], seen)


def test_scene_integrator_of_a_file_without_one_is_refused(tmp_path, capsys):
    xml = tmp_path / "bare.xml"
    xml.write_text('<scene version="3.0.0"><emitter type="constant"/><shape type="sphere"/>'
                   '</scene>')
    _bad(capsys, ["dataset", str(xml), "--out", str(tmp_path / "o"), "--integrator", "scene",
                  "--quiet"], "has no <integrator>; add one or use --integrator path")


def test_render_scene_says_when_the_scene_file_is_not_the_datasets(community, tmp_path):
    """The dataset records its scene file's sha256: the same file gives no note, another one
    (or an edited copy) one line, a dataset without the record none."""
    from drnerf.scene_sensors import other_scene_note

    assert other_scene_note(community, COMMUNITY_XML) is None
    edited = tmp_path / "edited.xml"
    edited.write_text(COMMUNITY_XML.read_text().replace('value="40"', 'value="41"'))
    note = other_scene_note(community, edited)
    assert note.startswith("note: the run was trained on a dataset of ") and str(edited) in note
    assert other_scene_note(tmp_path, edited) is None and other_scene_note(None, edited) is None


def test_scene_parameters_set_with_D(tmp_path, capsys):
    """A scene file with $parameters and no defaults: -D NAME=VALUE sets them (as Mitsuba's
    -D), the dataset records them, a resumed run with other values is refused, and a file
    whose parameter is left unset, or a -D without '=', is one line."""
    xml = tmp_path / "p.xml"
    xml.write_text('<scene version="3.0.0"><shape type="sphere"><float name="radius" '
                   'value="$r"/><bsdf type="diffuse"/></shape><emitter type="constant"/>'
                   '<sensor type="perspective"><float name="fov" value="$fov"/>'
                   '<transform name="to_world"><lookat origin="0, 0, 4" target="0, 0, 0" '
                   'up="0, 1, 0"/></transform><film type="hdrfilm"><integer name="width" '
                   'value="16"/><integer name="height" value="12"/></film></sensor></scene>')
    out = tmp_path / "d"
    args = ["dataset", str(xml), "--out", str(out), "--res", "12", "--train", "2", "--val",
            "1", "--test", "1", "--spp", "2", "--quiet"]
    _bad(capsys, args, "$r")
    _bad(capsys, args + ["-D", "r"], "-D 'r': give NAME=VALUE")
    assert main(args + ["-D", "r=0.5", "-D", "fov=40"]) == 0
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["scene_params"] == {"r": "0.5", "fov": "40"}
    lo, hi = np.array(meta["aabb"])
    np.testing.assert_allclose(hi - lo, 1.0, rtol=0.05)         # the ball of radius 0.5
    frame, = json.loads((out / "transforms_scene.json").read_text())["frames"]
    assert frame["camera_angle_x"] == pytest.approx(math.radians(40.0))
    _bad(capsys, args + ["-D", "r=0.6", "-D", "fov=40"], "params")
    # render --scene sets them too: the sensor's field of view comes from -D
    from drnerf.dataset import load_scene
    from drnerf.scene_sensors import scene_cameras

    run = tmp_path / "run"
    assert main(["train", str(out), "--out", str(run), "--config", "fast", "--iters", "1",
                 "--val-every", "0", "--no-progress"]) == 0
    # without -D, the render takes the dataset's values for its own scene file, and says so
    capsys.readouterr()
    assert main(["render", str(run), "--scene", str(xml), "--out", str(tmp_path / "o0")]) == 0
    assert ("note: -D r=0.5, fov=40 as the run's dataset was rendered from this file (give -D "
            "to set others)") in capsys.readouterr().out.splitlines()
    (_, _, K40), = scene_cameras(load_scene(xml, params=(("r", "0.5"), ("fov", "40"))), 12)
    assert read_exr(tmp_path / "o0" / "r_0.exr")["A"].shape == (K40.height, K40.width)
    edited = tmp_path / "p2.xml"                         # another file: nothing to take
    edited.write_text(xml.read_text().replace("<emitter", "<!-- other --><emitter"))
    _bad(capsys, ["render", str(run), "--scene", str(edited), "--out", str(tmp_path / "o")],
         "$r")
    assert main(["render", str(run), "--scene", str(xml), "--out", str(tmp_path / "o"),
                 "-D", "r=0.5", "-D", "fov=60"]) == 0
    assert (f"note: the run's dataset was rendered from '{xml}' with -D r=0.5, fov=40; this "
            "render gives -D r=0.5, fov=60") in capsys.readouterr().out.splitlines()
    assert main(["render", str(run), "--scene", str(xml), "--out", str(tmp_path / "o2"),
                 "-D", "r=0.5", "-D", "fov=40"]) == 0
    assert "note:" not in capsys.readouterr().out
    (_, _, K), = scene_cameras(load_scene(xml, params=(("r", "0.5"), ("fov", "60"))), 12)
    assert K.camera_angle_x == pytest.approx(math.radians(60.0))
    assert read_exr(tmp_path / "o" / "r_0.exr")["A"].shape == (K.height, K.width)
