"""Views around a scene's own sensor (``drnerf dataset --views``): the placement in closed
form, ``--views auto`` on a room and on an object, the room's depth against float64 ray
casting, the box the cameras see, and bad input."""
import json
import math
from pathlib import Path

import numpy as np
import pytest

from drnerf.camera import look_at
from drnerf.cli import main
from drnerf.framing import (DEFAULT_SPREAD, around_sensor_poses, encloses, probe_statistics,
                            sensor_circle_poses, sensor_focus, visible_box)
from drnerf.io import read_exr
from test_dataset import _make_scenes_module
from test_scene import COMMUNITY_XML, _bad, depth_check

ROOT = Path(__file__).resolve().parent.parent
ROOM_XML = ROOT / "scenes" / "room.xml"
ROOM = _make_scenes_module().ROOM
ROOM_ARGS = ["--res", "32", "--train", "4", "--val", "1", "--test", "4", "--spp", "2",
             "--quiet"]


def room_shapes() -> dict:
    """ROOM's rectangles (boxes of zero thickness), light and boxes for test_scene.cast."""
    boxes = {name: (c, h, 0.0) for name, (c, h, _) in ROOM["walls"].items()}
    boxes["light"] = (ROOM["light"][0], ROOM["light"][1], 0.0)
    boxes.update(ROOM["boxes"])
    return {"spheres": {}, "boxes": boxes}


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    out = tmp_path_factory.mktemp("room")
    assert main(["dataset", str(ROOM_XML), "--out", str(out)] + ROOM_ARGS) == 0
    return out


# ---------------------------------------------------------------------------------------------
# Closed forms
# ---------------------------------------------------------------------------------------------

def test_probe_statistics_of_a_wall_a_ball_and_the_sky():
    # a camera at (0, 0, 3) looking down -z at the wall z = -1 (box centre at the origin)
    dirs = np.tile([0.0, 0.0, -1.0], (4, 1))
    depth = np.full(4, 4.0)
    for n in ((0.0, 0.0, 1.0), (0.0, 0.0, -1.0)):        # either orientation of the normal
        s = probe_statistics((0, 0, 3), dirs, depth, np.tile(n, (4, 1)), (0, 0, 0))
        assert s == {"coverage": 1.0, "inward": 1.0, "focus": 4.0}
    # the near side of a unit ball about the centre: every hit faces away from the centre
    d = np.array([[0.0, 0.0, -1.0], [0.1, 0.0, -1.0], [0.0, 0.2, -1.0]])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.array([0.0, 0.0, 3.0])
    b = d @ o
    t = -b - np.sqrt(b * b - (o @ o - 1.0))
    x = o + t[:, None] * d
    s = probe_statistics(o, d, t, x, (0, 0, 0))
    assert s["coverage"] == 1.0 and s["inward"] == 0.0
    assert s["focus"] == pytest.approx(np.median(t))
    # half of the rays see nothing: coverage 1/2, the median over the hits only
    s = probe_statistics(o, np.tile([0.0, 0.0, -1.0], (4, 1)), [4.0, 6.0, 0.0, 0.0],
                         np.tile([0.0, 0.0, 1.0], (4, 1)), (0, 0, 0))
    assert (s["coverage"], s["inward"], s["focus"]) == (0.5, 1.0, 5.0)
    assert probe_statistics(o, dirs, np.zeros(4), np.zeros((4, 3)), (0, 0, 0))["focus"] is None
    # the focus comes from the central rays' hits, or from all hits when none of them hits
    n4 = np.tile([0.0, 0.0, 1.0], (4, 1))
    assert probe_statistics(o, dirs, [4.0, 6.0, 8.0, 0.0], n4, (0, 0, 0),
                            central=[False, False, True, True])["focus"] == 8.0
    assert probe_statistics(o, dirs, [4.0, 6.0, 8.0, 0.0], n4, (0, 0, 0),
                            central=[False, False, False, True])["focus"] == 6.0
    assert encloses({"coverage": 0.9, "inward": 0.5}) and not encloses(
        {"coverage": 0.89, "inward": 1.0}) and not encloses({"coverage": 1.0, "inward": 0.49})


def test_views_around_a_sensor_lie_in_its_ball_and_look_at_the_focus():
    c2w = look_at((1.0, 2.0, 5.0), (0.0, 1.0, 0.0), (0.0, 1.0, 0.0))
    f = 4.0
    q = sensor_focus(c2w, f)
    np.testing.assert_allclose(q, c2w[:3, 3] - f * c2w[:3, 2], atol=1e-12)
    assert np.linalg.norm(q - c2w[:3, 3]) == pytest.approx(f)
    r = 0.5
    poses = around_sensor_poses(c2w, q, r, 4000, np.random.default_rng(0))
    off = poses[:, :3, 3] - c2w[:3, 3]
    dist = np.linalg.norm(off, axis=1)
    assert dist.max() <= r + 1e-12
    # uniform in the ball: (|v| / r)^3 is uniform in [0, 1), the mean offset is the centre
    assert np.mean((dist / r) ** 3) == pytest.approx(0.5, abs=0.02)
    np.testing.assert_allclose(off.mean(axis=0), 0.0, atol=0.02)
    to_q = q - poses[:, :3, 3]
    np.testing.assert_allclose(-poses[:, :3, 2], to_q / np.linalg.norm(to_q, axis=1)[:, None],
                               atol=1e-12)
    assert np.all(poses[:, :3, 1] @ c2w[:3, 1] > 0.98)   # the sensor's image-up kept
    # the test path: 4 views at +x, +y, -x, -y of the sensor in its image plane
    ring = sensor_circle_poses(c2w, q, r, 4)
    expect = c2w[:3, 3] + r * np.stack([c2w[:3, 0], c2w[:3, 1], -c2w[:3, 0], -c2w[:3, 1]])
    np.testing.assert_allclose(ring[:, :3, 3], expect, atol=1e-12)
    to_q = q - ring[:, :3, 3]
    np.testing.assert_allclose(-ring[:, :3, 2], to_q / np.linalg.norm(to_q, axis=1)[:, None],
                               atol=1e-12)


def test_visible_box_is_clipped_to_the_scene_and_grown_by_its_margin():
    pts = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 2.0], [5.0, 0.5, 1.0]])   # x = 5 outside
    lo, hi = visible_box(pts, (-1, -1, -1), (2, 2, 2), margin=0.1)
    # clipped: [0, 2] x [0, 2] x [0, 2], diagonal 2 sqrt(3), grown by 0.2 sqrt(3)
    e = 0.2 * math.sqrt(3.0)
    np.testing.assert_allclose(lo, [-e] * 3, atol=1e-5)
    np.testing.assert_allclose(hi, [2 + e] * 3, atol=1e-5)
    assert visible_box(np.zeros((0, 3)), (0, 0, 0), (1, 1, 1)) is None


def test_visible_box_leaves_out_a_few_far_points():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0.0, 1.0, (10000, 3))
    pts[0] = 1.2                               # near: the box spans every point
    lo, hi = visible_box(pts, (-50, -50, -50), (50, 50, 50), margin=0.0)
    np.testing.assert_allclose(hi, 1.2, atol=1e-5)
    assert np.all(lo < 1e-3)
    pts[:20] = 40.0                            # 0.2 % of the points far away: the quantiles
    lo, hi = visible_box(pts, (-50, -50, -50), (50, 50, 50), margin=0.0, quantile=0.005)
    np.testing.assert_allclose(hi, np.quantile(pts, 0.995, axis=0), atol=1e-5)
    assert np.all(hi < 1.0) and np.all(lo > 0.0)


# ---------------------------------------------------------------------------------------------
# The room: auto picks views around its sensor
# ---------------------------------------------------------------------------------------------

def test_room_gets_views_around_its_sensor_that_see_its_inside(room):
    meta = json.loads((room / "dataset.json").read_text())
    assert meta["views"] == "sensor" and meta["cameras"] == "around the sensor"
    assert "100% of the pixels" in meta["views_reason"], meta["views_reason"]
    origin, target, up, fov, (w, h) = ROOM["sensor"]
    assert (meta["width"], meta["height"]) == (32, 24)       # the sensor's 4:3, longer side --res
    assert meta["fov_x_deg"] == pytest.approx(fov, abs=1e-5)    # Mitsuba keeps it in float32
    f = meta["framing"]
    sensor_c2w = look_at(origin, target, up)
    np.testing.assert_allclose(f["up"], sensor_c2w[:3, 1], atol=1e-6)
    focus = np.asarray(f["center"])
    # the focus lies on the sensor's axis, at the median depth: between the boxes and the back wall
    np.testing.assert_allclose(focus, sensor_focus(sensor_c2w, f["radius"]), atol=1e-6)
    assert 3.2 < f["radius"] <= 4.8     # the middle of the image: the back wall 4.7 ahead, a box
    for split, n in (("train", 4), ("val", 1), ("test", 4)):
        tf = json.loads((room / f"transforms_{split}.json").read_text())
        assert len(tf["frames"]) == n and tf["aabb"] == meta["aabb"]
        for fr in tf["frames"]:
            c2w = np.array(fr["transform_matrix"])
            assert (fr["w"], fr["h"]) == (32, 24)
            assert np.linalg.norm(c2w[:3, 3] - np.asarray(origin)) <= (
                DEFAULT_SPREAD * f["radius"] + 1e-9)
            to_q = focus - c2w[:3, 3]
            np.testing.assert_allclose(-c2w[:3, 2], to_q / np.linalg.norm(to_q), atol=1e-9)
            z = read_exr(room / (fr["file_path"] + ".exr"))["Z"]
            assert np.mean(z > 0) >= 0.9, (split, fr["file_path"])      # the inside, not a wall's back


def test_room_depth_matches_ray_casting(room):
    worst, mask_bad, checked = depth_check(room, room_shapes(), "y",
                                           ("train", "val", "test", "scene"))
    assert checked > 2000 and mask_bad == 0
    assert worst < 2e-3, worst


def test_room_box_is_what_the_cameras_see(room, tmp_path):
    from drnerf.train import TrainConfig, build_trainer

    meta = json.loads((room / "dataset.json").read_text())
    lo, hi = np.array(meta["aabb"])
    slo, shi = np.array(meta["scene_aabb"])
    np.testing.assert_allclose([slo, shi], [[-0.5, 0.0, -1.5], [1.5, 2.0, 0.5]], atol=1e-6)
    # every wall is seen, so the box is the room grown by 2 % of its diagonal on each side
    e = 0.02 * np.linalg.norm(shi - slo)
    np.testing.assert_allclose(lo, slo - e, atol=2e-3)
    np.testing.assert_allclose(hi, shi + e, atol=2e-3)
    trainer = build_trainer(room, tmp_path / "run", TrainConfig(iters=1), progress=False)
    np.testing.assert_allclose([trainer.field.config.aabb_min, trainer.field.config.aabb_max],
                               [lo, hi], rtol=1e-6)


def test_a_floor_beyond_the_views_does_not_stretch_the_box(tmp_path):
    """The room on a 40-unit floor, seen past the room's edges by a few pixels: the scene box
    grows to the floor's size, the box of the views does not."""
    xml = tmp_path / "room_on_floor.xml"
    floor = ('  <shape type="rectangle" id="ground"><transform name="to_world">'
             '<scale x="20" y="20" z="1"/><rotate x="1" y="0" z="0" angle="-90"/>'
             '<translate x="0.5" y="-0.01" z="-0.5"/></transform>'
             '<bsdf type="diffuse"/></shape>\n</scene>')
    xml.write_text(ROOM_XML.read_text().replace("</scene>", floor))
    out = tmp_path / "d"
    assert main(["dataset", str(xml), "--out", str(out), "--res", "24", "--train", "3",
                 "--val", "1", "--test", "2", "--spp", "1", "--quiet"]) == 0
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["views"] == "sensor"
    assert meta["scene_aabb"][0][0] == pytest.approx(-19.5)
    lo, hi = np.array(meta["aabb"])
    room_lo, room_hi = np.array([-0.5, 0.0, -1.5]), np.array([1.5, 2.0, 0.5])
    assert np.all(lo <= room_lo) and np.all(hi >= room_hi), meta["aabb"]     # the room inside
    scene_diag = np.linalg.norm(np.subtract(*meta["scene_aabb"][::-1]))
    assert np.linalg.norm(hi - lo) < 0.25 * scene_diag, meta["aabb"]          # 56.6 units


def test_orbit_views_of_the_room_on_request(tmp_path, capsys):
    out = tmp_path / "orbit"
    assert main(["dataset", str(ROOM_XML), "--out", str(out), "--views", "orbit"]
                + ROOM_ARGS) == 0
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["views"] == "orbit" and meta["cameras"] == "hemisphere"
    assert meta["aabb"] == meta["scene_aabb"]
    tf = json.loads((out / "transforms_train.json").read_text())
    assert "camera_angle_x" in tf and "near" in tf               # the Blender layout
    # an orbit flag means the orbit under --views auto as well
    out2 = tmp_path / "radius"
    capsys.readouterr()
    assert main(["dataset", str(ROOM_XML), "--out", str(out2), "--radius", "6"]
                + ROOM_ARGS) == 0
    meta = json.loads((out2 / "dataset.json").read_text())
    assert meta["views"] == "orbit"
    # ... and the log says why, and that the room encloses its sensor: the orbit sees outside
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("views:")]
    assert lines == [f"views: an orbit of the scene's box ({meta['views_reason']})"]
    assert meta["views_reason"].startswith("--radius given; but its sensor's rays hit geometry")
    assert "the scene encloses its sensor, so orbit cameras see its outside" in lines[0]


def _frames(path: Path) -> tuple:
    """(c2w (n, 4, 4), [frame dict]) of a transforms file."""
    frames = json.loads(path.read_text())["frames"]
    return np.array([f["transform_matrix"] for f in frames], np.float64), frames


def test_an_object_gets_mixed_views_under_auto(tmp_path, capsys):
    """The community object (its sensor sees little, none of it enclosing): half the train and
    val views (floor) lie around its sensor, the rest are the orbit's own first views, the
    test views the orbit's. Views around the sensor: within --spread x the focus distance of
    the sensor, their axis through the focus point, the dataset's image size at the focal
    that holds the sensor's whole 320x240 view (its horizontal one: 100 / 320 of its fx)."""
    from drnerf.dataset import load_scene
    from drnerf.scene_sensors import scene_cameras

    args = ["--res", "16", "--train", "7", "--val", "2", "--test", "2", "--spp", "1", "--quiet"]
    mixed, orbit = tmp_path / "mixed", tmp_path / "orbit"
    assert main(["dataset", str(COMMUNITY_XML), "--out", str(mixed)] + args) == 0
    line = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("views:")]
    assert main(["dataset", str(COMMUNITY_XML), "--out", str(orbit), "--views", "orbit"]
                + args) == 0
    meta = json.loads((mixed / "dataset.json").read_text())
    assert meta["views"] == "mixed" and meta["sensor_share"] == 0.5, meta["views_reason"]
    assert meta["cameras"] == "hemisphere and around the sensors"
    assert line == [f"views: an orbit of the scene's box, with 3 of the 7 train and 1 of the 2 "
                    f"val views around the scene's sensor (within 0.1 times its focus distance "
                    f"of it: the scene's own views train from nearby; {meta['views_reason']}; "
                    "--views orbit or --views sensor for one kind)"]
    cover = float(meta["views_reason"].split("geometry at ")[1].split("%")[0])
    assert cover < 90.0
    _, c2w, K = scene_cameras(load_scene(COMMUNITY_XML), 16)[0]
    centre = np.array(meta["framing"]["center"])
    radius = meta["framing"]["radius"]
    for split, n_orbit in (("train", 4), ("val", 1)):
        P, frames = _frames(mixed / f"transforms_{split}.json")
        P_orbit, _ = _frames(orbit / f"transforms_{split}.json")
        assert len(P) == len(frames) == (7 if split == "train" else 2)
        np.testing.assert_allclose(P[:n_orbit], P_orbit[:n_orbit], atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(P[:n_orbit, :3, 3] - centre, axis=1),
                                   radius, rtol=1e-9)
        f_orbit = 8.0 / math.tan(meta["camera_angle_x"] / 2)
        for fr in frames[:n_orbit]:
            assert (fr["w"], fr["h"]) == (16, 16)
            assert fr["fl_x"] == pytest.approx(f_orbit, rel=1e-6)
        eye = P[n_orbit:, :3, 3]
        dist = np.linalg.norm(eye - c2w[:3, 3], axis=1)
        # the focus: where the around-views' axes and the sensor's own meet (least squares)
        forward = -c2w[:3, 2] / np.linalg.norm(c2w[:3, 2])
        lines = [(e, a / np.linalg.norm(a)) for e, a in zip(eye, -P[n_orbit:, :3, 2])]
        lines.append((c2w[:3, 3], forward))
        A = sum(np.eye(3) - np.outer(a, a) for _, a in lines)
        q = np.linalg.solve(A, sum((np.eye(3) - np.outer(a, a)) @ e for e, a in lines))
        for e, a in lines:
            assert np.linalg.norm(np.cross(q - e, a)) < 1e-9
        focus = float((q - c2w[:3, 3]) @ forward)
        assert 1.0 < focus < 5.0 and np.all(dist <= DEFAULT_SPREAD * focus * (1 + 1e-9))
        for fr in frames[n_orbit:]:
            assert (fr["w"], fr["h"]) == (16, 16)
            assert fr["fl_x"] == pytest.approx(K.fx * 16 / K.width, rel=1e-6)
            assert fr["fl_y"] == pytest.approx(K.fy * 16 / K.width, rel=1e-6)
            assert (fr["cx"], fr["cy"]) == (8.0, 8.0)
    P_test, _ = _frames(mixed / "transforms_test.json")
    np.testing.assert_allclose(P_test, _frames(orbit / "transforms_test.json")[0], atol=1e-12)


def test_mixed_views_share_out_among_the_sensors_by_hand():
    """floor(n / 2) views around the sensors, the first sensors taking the remainder."""
    from drnerf.dataset import sensor_share_counts

    assert sensor_share_counts(7, 2) == [2, 1]
    assert sensor_share_counts(10, 3) == [2, 2, 1]
    assert sensor_share_counts(1, 1) == [0]
    assert sensor_share_counts(100, 1) == [50]


def test_mixed_views_need_a_sensor_that_sees_geometry(tmp_path, capsys):
    """--views mixed on a scene whose only sensor looks away from everything: one line."""
    xml = tmp_path / "away.xml"
    xml.write_text(_ball_scene(tmp_path / "b.xml", "0, 0, 3").read_text().replace(
        'target="0, 0, 0"', 'target="0, 0, 6"'))
    assert main(["dataset", str(xml), "--out", str(tmp_path / "d"), "--views", "mixed",
                 "--res", "8", "--train", "2", "--val", "1", "--test", "1", "--spp", "1",
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"drnerf: error: --views mixed: no sensor of '{xml}' sees geometry (check its "
                   "to_world and field of view, or use --views orbit)"]


def test_resuming_with_other_views_is_refused(tmp_path, capsys):
    out = tmp_path / "d"
    args = ["dataset", str(ROOM_XML), "--out", str(out), "--res", "16", "--train", "1",
            "--val", "1", "--test", "1", "--spp", "1", "--quiet"]
    assert main(args + ["--views", "orbit"]) == 0
    capsys.readouterr()
    _bad(capsys, args, "views differ: orbit there, sensor here; --views orbit continues "
         "it)")                                                  # auto: around the sensor
    assert main(args + ["--views", "orbit"]) == 0                # as the hint says


@pytest.mark.parametrize("extra,scene,expect", [
    (["--views", "sensor"], "analytic", "has no perspective (or thinlens) sensor"),
    (["--views", "sensor", "--radius", "4"], "room", "--radius place orbit cameras"),
    (["--views", "sensor", "--up", "y", "--center", "0,0,0"], "room",
     "--up, --center place orbit cameras"),
    (["--spread", "0"], "room", "--spread must be a fraction of the focus distance in (0, 1]"),
    (["--spread", "1.5"], "room", "--spread must be"),
    (["--spread", "nan"], "room", "--spread must be"),
])
def test_bad_views(tmp_path, capsys, extra, scene, expect):
    xml = ROOM_XML if scene == "room" else ROOT / "scenes" / "analytic.xml"
    _bad(capsys, ["dataset", str(xml), "--out", str(tmp_path / "o"), "--quiet"] + extra, expect)
    assert not (tmp_path / "o" / "dataset.json").exists()


def test_a_sensor_that_sees_nothing_is_refused(tmp_path, capsys):
    xml = tmp_path / "away.xml"
    xml.write_text(ROOM_XML.read_text().replace('target="0.5, 1, -0.5"', 'target="0.5, 1, 9"'))
    _bad(capsys, ["dataset", str(xml), "--out", str(tmp_path / "o"), "--views", "sensor",
                  "--quiet"], "sees no geometry")


def test_a_camera_inside_the_room(tmp_path):
    """The scene's camera inside the room, as in most interior scenes: views around it stay
    inside (the ball about it is within the walls) and their depth is the ray-cast one."""
    xml = tmp_path / "inside.xml"
    xml.write_text(ROOM_XML.read_text()
                   .replace('lookat origin="0.5, 1, 3.2" target="0.5, 1, -0.5"',
                            'lookat origin="0.9, 1.1, 0.35" target="0.3, 0.8, -1.2"')
                   .replace('<float name="fov" value="39.3"/>', '<float name="fov" value="70"/>'))
    out = tmp_path / "d"
    assert main(["dataset", str(xml), "--out", str(out)] + ROOM_ARGS) == 0
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["views"] == "sensor"
    for split in ("train", "val", "test"):
        for fr in json.loads((out / f"transforms_{split}.json").read_text())["frames"]:
            eye = np.array(fr["transform_matrix"])[:3, 3]
            assert np.all(eye > [-0.5, 0.0, -1.5]) and np.all(eye < [1.5, 2.0, 0.5]), eye
            assert np.mean(read_exr(out / (fr["file_path"] + ".exr"))["Z"] > 0) == 1.0
    worst, mask_bad, checked = depth_check(out, room_shapes(), "y", ("train", "test", "scene"))
    assert checked > 1500 and mask_bad == 0 and worst < 2e-3, (worst, mask_bad, checked)


def test_orbit_of_a_room_is_the_circle_about_its_sensor(room, tmp_path):
    """``drnerf render --orbit`` of views around a sensor follows their test circle: with the
    test split's count it repeats the test cameras, and it renders exactly those cameras."""
    from drnerf.loaders import load_dataset
    from drnerf.views import orbit_defaults, resize_intrinsics, sensor_circle_views
    from test_scene import _tiny_run

    ds = load_dataset(room, "test")
    d = orbit_defaults(ds, None)
    meta = json.loads((room / "dataset.json").read_text())
    assert d["radius"] == pytest.approx(DEFAULT_SPREAD * meta["framing"]["radius"])
    np.testing.assert_allclose(d["target"], meta["framing"]["center"])
    vs = sensor_circle_views(4, d["sensor"], d["target"], d["radius"], d["K"])
    np.testing.assert_allclose(np.stack([v.c2w for v in vs]), ds.c2w, atol=1e-6)
    model = _tiny_run(tmp_path / "run", room, meta["aabb"])
    assert main(["render", str(tmp_path / "run"), "--orbit", "3", "--width", "8", "--out",
                 str(tmp_path / "o")]) == 0
    K8 = resize_intrinsics(d["K"], 8)
    for v in sensor_circle_views(3, d["sensor"], d["target"], d["radius"], K8):
        exr = read_exr(tmp_path / "o" / f"{v.name}.exr")
        ref = model.render_camera(v.c2w, K8, bg=None)
        np.testing.assert_allclose(exr["A"], ref["opacity"], atol=1e-5)
        np.testing.assert_allclose(exr["Z"], ref["depth"], atol=1e-4)


def test_broken_sensor_circle_record_is_one_error_line(room, tmp_path, capsys):
    import shutil

    from test_scene import _tiny_run

    data = tmp_path / "data"
    shutil.copytree(room, data)
    meta = json.loads((data / "dataset.json").read_text())
    meta["sensor_circle"]["radius"] = -1.0
    (data / "dataset.json").write_text(json.dumps(meta))
    _tiny_run(tmp_path / "run", data, meta["aabb"])
    _bad(capsys, ["render", str(tmp_path / "run"), "--orbit", "2", "--out", str(tmp_path / "o")],
         "'sensor_circle' needs finite numbers and a positive radius")


def test_an_object_on_a_huge_floor_gets_views_around_its_sensor(tmp_path):
    """The community object on a 40-unit ground plane, its camera lowered so the sky shows:
    the sensor's view is not enclosed, but an orbit of the floor-sized box would stand about
    100 units away from a 1-unit object, over 4 times the sensor's focus distance."""
    xml = tmp_path / "ground.xml"
    ground = ('  <shape type="rectangle" id="ground"><transform name="to_world">'
              '<scale x="20" y="20" z="1"/><rotate x="1" y="0" z="0" angle="-90"/>'
              '<translate x="0.5" y="0" z="0.5"/></transform><bsdf type="diffuse"/></shape>\n'
              '</scene>')
    text = (COMMUNITY_XML.read_text().replace("</scene>", ground)
            .replace('lookat origin="2, 1.4, 2.3"', 'lookat origin="2, 0.7, 2.3"')
            .replace('"textures/studio.exr"', f'"{COMMUNITY_XML.parent / "textures/studio.exr"}"'))
    xml.write_text(text)
    args = ["--res", "24", "--train", "3", "--val", "1", "--test", "2", "--spp", "1", "--quiet"]
    assert main(["dataset", str(xml), "--out", str(tmp_path / "auto")] + args) == 0
    meta = json.loads((tmp_path / "auto" / "dataset.json").read_text())
    assert meta["views"] == "sensor", meta["views_reason"]
    assert meta["views_reason"].startswith("an orbit would stand"), meta["views_reason"]
    assert float(meta["views_reason"].split("stand ")[1].split(" times")[0]) > 4.0
    coverage = float(meta["views_reason"].split("geometry at ")[1].split("%")[0])
    assert coverage < 90.0                                        # the sky: not enclosed
    assert main(["dataset", str(xml), "--out", str(tmp_path / "orbit"), "--views", "orbit"]
                + args) == 0
    orbit = json.loads((tmp_path / "orbit" / "dataset.json").read_text())["framing"]
    assert orbit["radius"] > 4.0 * meta["framing"]["radius"] and orbit["radius"] > 50.0


def test_viewer_starts_at_the_sensor_of_a_room(room):
    """The web viewer's first viewpoint on views around a sensor is the sensor itself looking
    at the focus point (an orbit start would look at the outside of the walls)."""
    import viewer_data

    from drnerf.viewer.app import Viewer, load_splits

    viewer = Viewer("127.0.0.1", viewer_data.free_port())
    try:
        viewer.show_dataset(load_splits(room))
        cam = viewer.server.initial_camera
        position, look_at = np.array(cam.position), np.array(cam.look_at)
    finally:
        viewer.close()
    meta = json.loads((room / "dataset.json").read_text())
    np.testing.assert_allclose(position, ROOM["sensor"][0], atol=1e-6)
    np.testing.assert_allclose(look_at, meta["framing"]["center"], atol=1e-6)


def test_a_thin_lens_room_is_a_pinhole_at_its_pose(room, tmp_path, capsys):
    """A thin-lens sensor (common in shared interiors) gives the same views as the perspective
    sensor at its pose and field of view, and says that it is taken as a pinhole; so are a
    near clip, a tent filter and an orthographic sensor named, each in one line."""
    from drnerf.dataset import load_scene
    from drnerf.scene_sensors import pinhole_notes, scene_cameras

    thin = ROOM_XML.read_text().replace(
        '<sensor type="perspective" id="camera"><float name="fov" value="39.3"/>',
        '<sensor type="thinlens" id="camera"><float name="fov" value="39.3"/>'
        '<float name="aperture_radius" value="0.05"/><float name="focus_distance" value="4"/>')
    assert "thinlens" in thin
    xml = tmp_path / "thin.xml"
    xml.write_text(thin)
    ((_, c2w_t, K_t),) = scene_cameras(load_scene(xml), 32)
    ((_, c2w_p, K_p),) = scene_cameras(load_scene(ROOM_XML), 32)
    assert K_t == K_p and (K_t.width, K_t.height) == (32, 24)
    np.testing.assert_allclose(c2w_t, c2w_p, atol=1e-7)
    tent = ("sensor 0 reconstructs with a TentFilter: drnerf's images are box-filtered, "
            "each pixel the mean over its square, so they are a little sharper than the file's "
            "own render")
    assert pinhole_notes(load_scene(xml)) == [
        "sensor 0 is a thin lens (aperture radius 0.05): taken as the pinhole camera at its "
        "pose and field of view, without depth of field", tent]
    assert pinhole_notes(load_scene(ROOM_XML)) == [tent]
    # the room's walls begin 2.7 ahead of its sensor: a clip at 1.5 removes nothing, 3 does
    clip_at = {c: ROOM_XML.read_text().replace('<float name="fov" value="39.3"/>',
                                               '<float name="fov" value="39.3"/>'
                                               f'<float name="near_clip" value="{c}"/>')
               for c in ("1.5", "3")}
    ortho = ROOM_XML.read_text().replace(
        "</scene>", '<sensor type="orthographic"><film type="hdrfilm">'
        '<rfilter type="box"/></film></sensor></scene>')
    for name, text in (("clip1.xml", clip_at["1.5"]), ("clip3.xml", clip_at["3"]),
                       ("ortho.xml", ortho)):
        (tmp_path / name).write_text(text)
    assert pinhole_notes(load_scene(tmp_path / "clip1.xml")) == [tent]
    assert pinhole_notes(load_scene(tmp_path / "clip3.xml")) == [
        "sensor 0 clips at near_clip 3: drnerf's rays start at the eye, so geometry nearer "
        "than that shows in its images", tent]
    assert pinhole_notes(load_scene(tmp_path / "ortho.xml"))[1:] == [
        "sensor 1 is of type 'orthographic': no pinhole camera matches it, so the dataset's "
        "scene split and render --scene leave it out"]
    out = tmp_path / "d"
    capsys.readouterr()
    assert main(["dataset", str(xml), "--out", str(out)] + ROOM_ARGS) == 0
    assert "sensor 0 is a thin lens" in capsys.readouterr().out
    meta, ref = (json.loads((d / "dataset.json").read_text()) for d in (out, room))
    assert meta["views"] == "sensor" and meta["aabb"] == ref["aabb"]
    for split in ("train", "test", "scene"):
        a, b = (json.loads((d / f"transforms_{split}.json").read_text())["frames"]
                for d in (out, room))
        for fa, fb in zip(a, b):
            np.testing.assert_allclose(fa["transform_matrix"], fb["transform_matrix"], atol=1e-9)
    # the scene split is the pinhole's sharp image: the perspective room's, up to noise
    za, zb = (read_exr(d / "scene" / "r_0.exr")["Z"] for d in (out, room))
    np.testing.assert_allclose(za, zb, atol=1e-4)


CROPPED = ('<scene version="3.0.0"><sensor type="perspective">'
           '<float name="fov" value="50"/><string name="fov_axis" value="x"/>'
           '<float name="principal_point_offset_x" value="0.1"/>'
           '<transform name="to_world"><lookat origin="1, 2, 3" target="0, 0, 0" up="0, 1, 0"/>'
           '</transform><film type="hdrfilm"><integer name="width" value="120"/>'
           '<integer name="height" value="160"/><integer name="crop_offset_x" value="10"/>'
           '<integer name="crop_offset_y" value="20"/><integer name="crop_width" value="100"/>'
           '<integer name="crop_height" value="120"/><rfilter type="box"/></film></sensor>'
           '<shape type="sphere"><float name="radius" value="0.5"/></shape>'
           '<emitter type="constant"/></scene>')


def test_a_film_crop_window_is_the_image(tmp_path):
    """A film with a crop window renders only that window (Mitsuba's own render of the sensor):
    the camera is the window, 100x120 of a 120x160 film at offset (10, 20), its pixel-centre
    rays Mitsuba's at the window's film positions; halved, 50x60 with the same rays at the
    same fractions of the window. The scene split is the window too."""
    import mitsuba as mi

    from drnerf.camera import rays_numpy
    from drnerf.dataset import load_scene
    from drnerf.scene_sensors import scene_cameras

    xml = tmp_path / "crop.xml"
    xml.write_text(CROPPED)
    scene = load_scene(xml)
    sensor = scene.sensors()[0]
    for size, (w, h) in ((None, (100, 120)), (60, (50, 60))):
        ((_, c2w, K),) = scene_cameras(scene, size)
        assert (K.width, K.height) == (w, h)
        i, j = (v.ravel() for v in np.meshgrid(np.arange(w), np.arange(h)))
        o, d = rays_numpy(c2w, K, i + 0.5, j + 0.5)
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f((i + 0.5) / w, (j + 0.5) / h),
                                   mi.Point2f(0.5, 0.5))
        np.testing.assert_allclose(np.array(ray.d, np.float64).T, d, atol=2e-6)
    out = tmp_path / "d"
    assert main(["dataset", str(xml), "--out", str(out), "--res", "12", "--train", "2",
                 "--val", "1", "--test", "1", "--spp", "4"]) == 0
    (frame,) = json.loads((out / "transforms_scene.json").read_text())["frames"]
    assert (frame["w"], frame["h"]) == (10, 12)
    ((_, c2w, K),) = scene_cameras(scene, 12)
    np.testing.assert_allclose([frame["fl_x"], frame["cx"], frame["cy"]], [K.fx, K.cx, K.cy],
                               rtol=1e-6)
    np.testing.assert_allclose(frame["transform_matrix"], c2w, atol=1e-6)
    assert read_exr(out / "scene" / "r_0.exr")["A"].shape == (12, 10)


def test_anonymous_walls_sharing_a_material_are_in_the_scene_box(tmp_path):
    """Shared scenes often leave shapes without an id; Mitsuba then merges those with one
    BSDF into a single mesh whose own box is stale or invalid (here ``scene.bbox()`` gave
    only the blocks and the light). The scene box still holds every wall: the same box as
    the room with named walls, the room's closed-form box."""
    import re

    from drnerf.dataset import load_scene, scene_box

    text = re.sub(r'<shape type="(rectangle|cube)" id="\w+"', r'<shape type="\1"',
                  ROOM_XML.read_text())
    text = text.replace('<ref id="red"/>', '<ref id="white"/>').replace('<ref id="green"/>',
                                                                       '<ref id="white"/>')
    assert ' id="floor"' not in text and text.count('<shape type="rectangle">') == 6
    xml = tmp_path / "anonymous.xml"
    xml.write_text(text)
    lo, hi = scene_box(load_scene(xml))
    lo_named, hi_named = scene_box(load_scene(ROOM_XML))
    np.testing.assert_allclose(lo, lo_named, atol=1e-6)
    np.testing.assert_allclose(hi, hi_named, atol=1e-6)
    # the walls: x in [-0.5, 1.5], y in [0, 2], z in [-1.5, 0.5] (scenes/README.md)
    np.testing.assert_allclose(lo, [-0.5, 0.0, -1.5], atol=1e-6)
    np.testing.assert_allclose(hi, [1.5, 2.0, 0.5], atol=1e-6)


def test_views_around_a_sensor_stay_clear_of_a_floor_below_it():
    """A sensor 1.2 above a floor (y = 0) looking along -z: an eye 1.3 below it moves to half
    the free distance, 0.6 below (y = 0.6), still looking at the focus; an eye 0.3 to the
    side and one 1.3 above (nothing there) keep their place."""
    import mitsuba as mi

    from drnerf.dataset import in_free_space

    scene = mi.load_dict({"type": "scene", "floor": {
        "type": "rectangle", "to_world": mi.ScalarTransform4f().rotate([1, 0, 0], -90)
        .scale([20, 20, 1])}})
    sensor = look_at(np.array([0.0, 1.2, 0.0]), np.array([0.0, 1.2, -5.0]), (0, 1, 0))
    focus = np.array([0.0, 1.2, -5.0])
    eyes = np.array([[0.0, -0.1, 0.0], [0.3, 1.2, 0.0], [0.0, 2.5, 0.0]])
    poses = look_at(eyes, focus, (0, 1, 0))
    out = in_free_space(scene, sensor, poses, focus)
    np.testing.assert_allclose(out[0, :3, 3], [0.0, 0.6, 0.0], atol=1e-5)
    np.testing.assert_allclose(out[0], look_at(np.array([0.0, 0.6, 0.0]), focus, (0, 1, 0)),
                               atol=1e-5)
    np.testing.assert_array_equal(out[1:], poses[1:])


def test_a_light_emitting_shape_hidden_with_the_emitters_is_named(tmp_path, capsys):
    """The room's area light (the shape 'light') is hidden like every emitter: the dataset
    says so in one line naming it; with --show-emitters it is kept and nothing is said."""
    args = ["--res", "16", "--train", "1", "--val", "1", "--test", "1", "--spp", "1", "--quiet"]
    for name, extra in (("hidden", []), ("shown", ["--show-emitters"])):
        capsys.readouterr()
        assert main(["dataset", str(ROOM_XML), "--out", str(tmp_path / name)] + args
                    + extra) == 0
        lines = [ln for ln in capsys.readouterr().out.splitlines() if "emit light" in ln]
        if name == "hidden":
            assert lines == ["1 shape(s) of the scene emit light (area emitters: 'light'): they "
                             "are hidden from camera rays like every emitter, so they render "
                             "transparent and lie outside the scene box; --show-emitters to "
                             "keep them (it shows an environment emitter too, as an opaque "
                             "background)"]
        else:
            assert lines == []


def _ball_scene(path, eye) -> Path:
    """A unit ball at the origin, a dim constant light and a 40° sensor at ``eye`` looking at
    the ball's centre."""
    path.write_text(f"""<scene version="3.0.0">
  <sensor type="perspective"><float name="fov" value="40"/>
    <transform name="to_world"><lookat origin="{eye}" target="0, 0, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="32"/>
    </film></sensor>
  <emitter type="constant"><rgb name="radiance" value="0.5"/></emitter>
  <shape type="sphere"><bsdf type="diffuse"/></shape>
</scene>""")
    return path


@pytest.mark.parametrize("eye, mode", [("0, 0, 8", "mixed"), ("0, 0, 3", "mixed"),
                                       ("0, 0, 1.3", "sensor")])
def test_auto_views_of_a_ball_follow_how_far_the_orbit_stands_behind_the_sensor(
        tmp_path, capsys, eye, mode):
    """--views auto on a ball (the orbit's radius about 6; the sensor sees little of its pixels'
    geometry from outside, no enclosure): mixed views with the sensor 7 or 2 from the surface
    (the orbit nearer or 3 times as far), views around the sensor alone when the orbit would
    stand over 4 times as far (the sensor 0.3 from it: 20 times)."""
    scene = _ball_scene(tmp_path / "ball.xml", eye)
    out = tmp_path / "d"
    assert main(["dataset", str(scene), "--out", str(out), "--res", "16", "--train", "2",
                 "--val", "1", "--test", "1", "--spp", "1", "--quiet"]) == 0
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["views"] == mode, meta["views_reason"]
    if mode == "sensor":
        ratio = float(meta["views_reason"].split("stand ")[1].split(" times")[0])
        assert 15 < ratio < 25, meta["views_reason"]


@pytest.mark.parametrize("eye, noted", [("0, 0, 3", True), ("0, 0, 8", False)])
def test_views_orbit_names_a_sensor_much_closer_than_the_orbit(tmp_path, capsys, eye, noted):
    """--views orbit, asked for: a sensor 2 from the ball's surface with the orbit about 6
    from its centre (3 times as far) gets a note naming mixed views; one 7 away none."""
    scene = _ball_scene(tmp_path / "ball.xml", eye)
    assert main(["dataset", str(scene), "--out", str(tmp_path / "d"), "--res", "16", "--train",
                 "2", "--val", "1", "--test", "1", "--spp", "1", "--views", "orbit",
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    meta = json.loads((tmp_path / "d" / "dataset.json").read_text())
    assert meta["views"] == "orbit"
    lines = [line for line in out.splitlines() if "times as far from the box" in line]
    assert len(lines) == int(noted)
    if noted:
        ratio = float(lines[0].split("stands ")[1].split(" times")[0])
        # the focus: the median depth of the middle pixels' hits, a little beyond 2
        assert 0.9 * meta["framing"]["radius"] / 2.0 < ratio < meta["framing"]["radius"] / 2.0
        assert "--views mixed (or auto) adds views around it" in lines[0]


@pytest.mark.parametrize("size, noted", [(["--res", "16"], True),
                                         (["--width", "16", "--height", "8"], False)])
def test_views_around_a_sensor_name_the_size_they_keep(tmp_path, capsys, size, noted):
    """Views around a 32x16 sensor keep its aspect at the longer side asked for: 16x8, with a
    note when another size was asked for."""
    scene = _ball_scene(tmp_path / "ball.xml", "0, 0, 1.3")
    scene.write_text(scene.read_text().replace('name="height" value="32"',
                                               'name="height" value="16"'))
    assert main(["dataset", str(scene), "--out", str(tmp_path / "d"), *size, "--train", "2",
                 "--val", "1", "--test", "1", "--spp", "1", "--no-progress"]) == 0
    out = capsys.readouterr().out
    meta = json.loads((tmp_path / "d" / "dataset.json").read_text())
    assert meta["views"] == "sensor" and (meta["width"], meta["height"]) == (16, 8)
    note = "note: views around the sensor keep its aspect: 16x8 (its longer side 16), not 16x16"
    assert (note in out) == noted


def test_an_elevation_for_the_circle_about_the_sensor_is_named_unused(room, tmp_path, capsys):
    """render --orbit of a run on views around a sensor follows the sensor's circle, so an
    --elevation given changes nothing: a note says so (and the frames are those without it);
    without --elevation no note."""
    from drnerf.io import read_image

    run = tmp_path / "run"
    assert main(["train", str(room), "--out", str(run), "--iters", "1", "--val-every", "0",
                 "--quiet"]) == 0
    outs = {}
    for name, extra in (("plain", []), ("elev", ["--elevation", "10"])):
        capsys.readouterr()
        assert main(["render", str(run), "--orbit", "2", "--width", "8", "--out",
                     str(tmp_path / name)] + extra) == 0
        outs[name] = [ln for ln in capsys.readouterr().out.splitlines()
                      if "--elevation" in ln]
    assert outs["plain"] == []
    assert outs["elev"] == ["note: --elevation 10 is not used: the orbit of this run's dataset "
                            "is the circle about the scene's sensor its test views lie on"]
    frames = sorted((tmp_path / "plain").glob("*.png"))
    assert len(frames) == 2
    for f in frames:
        np.testing.assert_array_equal(read_image(f), read_image(tmp_path / "elev" / f.name))


def test_views_around_the_first_of_two_sensors_name_the_others(tmp_path, capsys):
    """The room with a second sensor: the views go around the first (the room encloses it), and
    one note names the other and --views mixed; the room alone gets no such note."""
    text = ROOM_XML.read_text()
    start, end = text.index("<sensor"), text.index("</sensor>") + len("</sensor>")
    two = tmp_path / "two.xml"
    second = text[start:end].replace(' id="camera"', ' id="camera2"')
    two.write_text(text[:end] + second + text[end:])
    args = ["--res", "8", "--train", "2", "--val", "1", "--test", "1", "--spp", "1", "--quiet"]
    notes = {}
    for name, xml in (("one", ROOM_XML), ("two", two)):
        capsys.readouterr()
        assert main(["dataset", str(xml), "--out", str(tmp_path / name)] + args) == 0
        assert json.loads((tmp_path / name / "dataset.json").read_text())["views"] == "sensor"
        notes[name] = [ln for ln in capsys.readouterr().out.splitlines()
                       if "first sensor only" in ln]
    assert notes["one"] == []
    assert notes["two"] == ["note: the views go around the scene's first sensor only; its other "
                            "1 sensor(s) see it from elsewhere and render from fewer nearby "
                            "views: --views mixed trains around each of them (with half the "
                            "views on an orbit)"]
