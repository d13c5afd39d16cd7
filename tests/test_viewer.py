"""The viewer: camera conversions and scene pieces (hand values, viser's own transforms as an
independent reference, drnerf render of the same pose), display images, batch samples,
saving a view, the training hook (training is unchanged with the viewer), and the command's
errors."""
import json
import math
import socket

import numpy as np
import pytest

from drnerf.camera import Intrinsics, look_at, orbit_poses, rays_numpy
from drnerf.cli import main
from drnerf.errors import UserError
from drnerf.io import read_exr, read_image
from drnerf.viewer import geometry as g
from drnerf.viewer.display import background_in_model_space, display_image

import viewer_data


# ------------------------------------------------------------------------------- quaternions

def test_quaternion_hand_values():
    q = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))      # 90 deg about +Z
    R = g.matrix_from_wxyz(q)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R @ [0, 1, 0], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(g.wxyz_from_matrix(R), q, atol=1e-12)
    # 180 deg about +X (w = 0: the branch that divides by 4x^2)
    np.testing.assert_allclose(g.wxyz_from_matrix(np.diag([1.0, -1.0, -1.0])), [0, 1, 0, 0],
                               atol=1e-12)


def test_quaternions_match_viser_transforms(rng):
    from viser.transforms import SO3

    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R_ref = SO3(q).as_matrix()
        np.testing.assert_allclose(g.matrix_from_wxyz(q), R_ref, atol=1e-12)
        back = g.wxyz_from_matrix(R_ref)
        assert abs(abs(np.dot(back, q)) - 1.0) < 1e-12              # q and -q: one rotation


# ------------------------------------------------------------------------------- cameras

def test_browser_camera_of_a_pose():
    c2w = look_at([0.0, -4.0, 1.0], [0.0, 0.0, 0.0])
    K = Intrinsics(50.0, 40.0, 32.0, 24.0, 64, 48)
    cam = g.browser_camera_from_pose(c2w, K)
    R = g.matrix_from_wxyz(cam.wxyz)
    np.testing.assert_allclose(R[:, 2], -c2w[:3, 2], atol=1e-12)     # OpenCV +Z = forward
    np.testing.assert_allclose(R[:, 1], -c2w[:3, 1], atol=1e-12)     # OpenCV +Y = image down
    np.testing.assert_allclose(R[:, 0], c2w[:3, 0], atol=1e-12)
    np.testing.assert_allclose(cam.position, [0.0, -4.0, 1.0])
    assert cam.fov_y == pytest.approx(2 * math.atan(24.0 / 40.0))
    assert cam.aspect == pytest.approx(64 / 48)


def test_pose_from_browser_camera_hand_example():
    cam = g.BrowserCamera(np.array([1.0, 0, 0, 0]), np.array([1.0, 2.0, 3.0]),
                          math.radians(90.0), 2.0)
    c2w, K = g.pose_from_browser_camera(cam, 100)
    assert (K.width, K.height) == (200, 100)
    assert K.fx == pytest.approx(50.0) and K.fy == pytest.approx(50.0)
    assert (K.cx, K.cy) == (100.0, 50.0)
    # identity OpenCV rotation: OpenGL axes x, -y, -z
    np.testing.assert_allclose(c2w, [[1, 0, 0, 1], [0, -1, 0, 2], [0, 0, -1, 3], [0, 0, 0, 1]])


def test_pose_round_trip_through_the_browser_camera():
    poses = orbit_poses(5, 35.0, 4.0, target=(0.2, -0.1, 0.3))
    K = Intrinsics.from_camera_angle_x(0.7, 40, 30)
    for c2w in poses:
        back, K2 = g.pose_from_browser_camera(g.browser_camera_from_pose(c2w, K), 30)
        np.testing.assert_allclose(back, c2w, atol=1e-12)
        assert (K2.width, K2.height) == (40, 30)
        assert K2.fx == pytest.approx(K.fx) and K2.fy == pytest.approx(K.fy)


def test_frustum_corners_lie_on_the_corner_pixel_rays():
    c2w = orbit_poses(3, 20.0, 3.0)[1]
    K = Intrinsics(30.0, 28.0, 17.0, 11.0, 32, 24)           # off-centre principal point
    corners = g.frustum_corners(c2w, K, distance=2.0)
    o, d = rays_numpy(c2w, K, np.array([0.0, 32.0, 32.0, 0.0]), np.array([0.0, 0.0, 24.0, 24.0]))
    v = corners - o
    np.testing.assert_allclose(v / np.linalg.norm(v, axis=-1, keepdims=True), d, atol=1e-12)
    np.testing.assert_allclose(v @ -c2w[:3, 2], 2.0, atol=1e-12)    # depth along the axis
    # hand value: top-left corner in camera space is 2 (-cx/fx, cy/fy, -1)
    cam_tl = np.linalg.inv(c2w) @ np.append(corners[0], 1.0)
    np.testing.assert_allclose(cam_tl[:3], [-2 * 17 / 30, 2 * 11 / 28, -2.0], atol=1e-12)


def test_dataset_frustums_cover_the_dataset_images():
    """The frustum viser draws (fov_y, aspect, pose) spans exactly the image's pixel rays."""
    c2w = orbit_poses(4, 30.0, 3.5)[2]
    K = Intrinsics.from_camera_angle_x(0.8, 16, 12)
    cam = g.browser_camera_from_pose(c2w, K)
    R = g.matrix_from_wxyz(cam.wxyz)
    half_h = math.tan(cam.fov_y / 2)
    half_w = cam.aspect * half_h
    tl_cv = R @ [-half_w, -half_h, 1.0]                       # OpenCV: +Y down, +Z forward
    _, d = rays_numpy(c2w, K, np.array([0.0]), np.array([0.0]))
    np.testing.assert_allclose(tl_cv / np.linalg.norm(tl_cv), d[0], atol=1e-12)


def test_scene_pieces():
    edges = g.box_edges([[-1, -2, -3], [1, 2, 3]])
    assert edges.shape == (12, 2, 3)
    lengths = np.sort(np.linalg.norm(edges[:, 1] - edges[:, 0], axis=-1))
    np.testing.assert_allclose(lengths, [2] * 4 + [4] * 4 + [6] * 4)
    ring = orbit_poses(8, 30.0, 4.0)
    np.testing.assert_allclose(g.up_direction(ring), [0, 0, 1], atol=1e-12)
    assert g.frustum_scale(ring, (0, 0, 0)) == pytest.approx(0.25)
    # cameras every 45 deg at elevation 30: the start is halfway between two of them in
    # azimuth (22.5 deg off, the largest gap), at twice their distance
    start = g.orbit_start(ring, (0, 0, 0), (0, 0, 1), 2.0)
    assert np.linalg.norm(start) == pytest.approx(8.0)
    az = math.degrees(math.atan2(start[1], start[0])) % 45.0
    assert abs(az - 22.5) <= 5.0
    cos_min = (ring[:, :3, 3] @ start / (4.0 * 8.0)).max()
    assert cos_min < math.cos(math.radians(15.0))


def test_thumbnail_and_weight_colours():
    img = np.zeros((4, 6, 4), np.float32)
    img[..., 0] = 1.0
    img[:, :3, 3] = 1.0                                        # left half opaque red
    th = g.thumbnail(img, max_side=3)                          # factor 2 -> 2x3
    assert th.shape == (2, 3, 3) and th.dtype == np.uint8
    np.testing.assert_array_equal(th[:, 0], [[255, 0, 0]] * 2)
    np.testing.assert_array_equal(th[:, 1], [[255, 128, 128]] * 2)   # half red, half white
    np.testing.assert_array_equal(th[:, 2], [[255, 255, 255]] * 2)
    from matplotlib import colormaps
    c = g.weight_colours(np.array([0.0, 0.5, 2.0]))
    np.testing.assert_array_equal(c[2], np.round(np.array(colormaps["turbo"](1.0)[:3]) * 255))
    np.testing.assert_array_equal(c[0], np.round(np.array(colormaps["turbo"](0.0)[:3]) * 255))


def test_random_pixel_rays_go_through_pixel_centres():
    poses = orbit_poses(3, 30.0, 3.5)
    Ks = [Intrinsics.from_camera_angle_x(0.8, 16, 12)] * 3
    o, d = g.random_pixel_rays(poses, Ks, 50, seed=3)
    K = Ks[0]
    for r in range(50):
        c = int(np.argmin(np.linalg.norm(poses[:, :3, 3] - o[r], axis=-1)))
        cam = np.linalg.inv(poses[c])[:3, :3] @ d[r]
        px, py = K.cx + K.fx * cam[0] / -cam[2], K.cy - K.fy * cam[1] / -cam[2]
        assert abs(px - round(px - 0.5) - 0.5) < 1e-9 and 0 < px < 16
        assert abs(py - round(py - 0.5) - 0.5) < 1e-9 and 0 < py < 12


# ------------------------------------------------------------------------------- display

def test_display_modes_and_background():
    out = {"rgb": np.array([[[0.2, 0.4, 0.0], [0.0, 0.0, 0.0]]], np.float32),
           "opacity": np.array([[0.5, 0.0]], np.float32),
           "depth": np.array([[3.0, 0.0]], np.float32)}
    img = display_image(out, "RGB", (0.8, 0.0, 0.0), "srgb")
    np.testing.assert_array_equal(img[0, 0], [153, 102, 0])      # 0.2 + 0.5 * 0.8 = 0.6 -> 153
    np.testing.assert_array_equal(img[0, 1], [204, 0, 0])
    np.testing.assert_array_equal(display_image(out, "opacity", None, "srgb")[0, :, 0], [128, 0])
    assert display_image(out, "depth", None, "srgb")[0, 1].tolist() == [255, 255, 255]
    assert background_in_model_space((128, 0, 255), "linear") == pytest.approx(
        (0.21586, 0.0, 1.0), abs=1e-4)
    assert background_in_model_space((255, 0, 51), "srgb") == pytest.approx((1.0, 0.0, 0.2))


# ------------------------------------------------------------------------------- with a model

@pytest.fixture
def tiny_run(tmp_path):
    data, run = tmp_path / "data", tmp_path / "run"
    viewer_data.make_dataset(data)
    field, est = viewer_data.make_run(run, data)
    return run, data


def _look_at_browser_camera(eye, target, K):
    """A browser camera built with viser's own rotation code (not drnerf's): OpenCV axes
    right = forward x up, down = forward x right."""
    from viser.transforms import SO3

    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    wxyz = SO3.from_matrix(np.stack([x, y, z], axis=1)).wxyz
    return g.BrowserCamera(wxyz, np.asarray(eye, float), K.camera_angle_y, K.width / K.height)


def test_browser_camera_renders_what_drnerf_render_renders(tiny_run, tmp_path):
    from drnerf.model import load_model

    run, _ = tiny_run
    out = tmp_path / "orbit"
    assert main(["render", str(run), "--orbit", "1", "--elevation", "25", "--radius", "3.5",
                 "--width", "16", "--height", "12", "--out", str(out)]) == 0
    ref = read_image(out / "orbit_000.png")[..., :3]
    assert np.abs(ref - ref[:, ::-1]).max() > 0.02      # not mirror-symmetric: a flip shows
    assert np.abs(ref - ref[::-1]).max() > 0.02
    e = math.radians(25.0)
    eye = 3.5 * np.array([math.cos(e), 0.0, math.sin(e)])    # the orbit's first camera
    K = viewer_data.intrinsics(16, 12)         # an orbit takes the run's dataset's camera
    cam = _look_at_browser_camera(eye, (0, 0, 0), K)
    c2w, K2 = g.pose_from_browser_camera(cam, 12)
    np.testing.assert_allclose(c2w, orbit_poses(1, 25.0, 3.5)[0], atol=1e-9)
    model = load_model(run)
    img = model.render_camera(c2w, K2, bg=model.bg)["rgb"]
    np.testing.assert_allclose(np.clip(img, 0, 1), ref, atol=0.5 / 255 + 1e-4)


def test_batch_samples_weights(tiny_run):
    from drnerf.model import load_model
    from drnerf.viewer.samples import batch_samples

    run, _ = tiny_run
    model = load_model(run)
    o = np.array([[0.0, -3.0, 0.0], [0.0, -3.0, 5.0]])
    d = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])          # through the box; misses it
    s = batch_samples(model, o, d, 8)
    np.testing.assert_allclose(s["segments"][0], [[0, -1, 0], [0, 1, 0]], atol=1e-5)
    t = -1.0 + (np.arange(8) + 0.5) * 2.0 / 8                  # midpoints of [-1, 1] in y
    np.testing.assert_allclose(s["points"][:8, 1], t, atol=1e-5)
    sigma = model.density(s["points"][:8]).astype(np.float64)
    delta = np.append(np.diff(t), 1.0 - t[-1])
    tau = sigma * delta
    w_ref = np.exp(-np.concatenate([[0.0], np.cumsum(tau)[:-1]])) * (1 - np.exp(-tau))
    np.testing.assert_allclose(s["weights"][:8], w_ref, rtol=1e-4, atol=1e-6)
    assert w_ref.sum() > 0.01
    np.testing.assert_array_equal(s["weights"][8:], 0.0)


def test_free_camera_view_ignores_the_dataset_near_far(tmp_path):
    """A browser camera 6 units from the box, beyond the dataset's far plane (0.5 .. 4):
    bounds with that plane see nothing there, the viewer's (box only) see the field. (A run
    saved with both loads with its box alone, so it sees the field too.)"""
    from drnerf.bounds import SceneBounds
    from drnerf.camera import look_at
    from drnerf.model import load_model
    from drnerf.viewer.app import free_camera_view

    viewer_data.make_run(tmp_path / "run", near_far=(0.5, 4.0))
    loaded = load_model(tmp_path / "run")
    model = loaded.replace()
    model.bounds = SceneBounds(0.5, 4.0, loaded.bounds.aabb)
    c2w, K = look_at([6.0, 0.0, 1.0], [0.0, 0.0, 0.0]), viewer_data.intrinsics()
    assert model.render_camera(c2w, K)["opacity"].max() < 1e-6
    view = free_camera_view(model)
    seen = view.render_camera(c2w, K)["opacity"]
    assert seen.max() > 0.05
    assert model.bounds.far == 4.0 and view.sampler is not model.sampler
    assert view.field is model.field
    assert loaded.bounds.far is None
    np.testing.assert_array_equal(loaded.render_camera(c2w, K)["opacity"], seen)


def _viewer_with_camera(model, out_dir, cam, height, refresh_s=None):
    from drnerf.viewer.app import Viewer, _ClientView

    port = viewer_data.free_port()
    viewer = Viewer("127.0.0.1", port)
    viewer.attach_model(model, out_dir, height=height, refresh_s=refresh_s)
    viewer._clients[1] = _ClientView(cam, height, 0.0)        # a browser tab, camera still
    return viewer


def test_a_still_resolution_of_8_to_15_pixels_is_the_sliders_value(tiny_run):
    """--resolution allows 8 to 1024 rows: the GUI's slider starts at 8, so 12 is its value
    (a slider from 16 refused it with a traceback)."""
    from drnerf.model import load_model

    run, _ = tiny_run
    K = Intrinsics.from_camera_angle_x(0.8, 16, 12)
    cam = g.browser_camera_from_pose(orbit_poses(2, 20.0, 3.5)[1], K)
    viewer = _viewer_with_camera(load_model(run), run / "views", cam, 12)
    try:
        assert int(viewer.gui["res"].value) == 12
    finally:
        viewer.close()


def test_render_this_view_writes_png_and_exr(tiny_run):
    from drnerf.model import load_model

    run, _ = tiny_run
    model = load_model(run)
    K = Intrinsics.from_camera_angle_x(0.8, 16, 12)
    c2w = orbit_poses(2, 20.0, 3.5)[1]
    viewer = _viewer_with_camera(model, run / "views", g.browser_camera_from_pose(c2w, K), 16)
    try:
        viewer._queue_save(1)
        viewer.poll()
    finally:
        viewer.close()
    pngs = sorted((run / "views").glob("view_*.png"))
    assert len(pngs) == 1
    c2w2, K2 = g.pose_from_browser_camera(g.browser_camera_from_pose(c2w, K), 16)
    ref = model.render_camera(c2w2, K2, bg=model.bg)
    np.testing.assert_allclose(read_image(pngs[0])[..., :3], np.clip(ref["rgb"], 0, 1),
                               atol=0.5 / 255 + 1e-4)
    exr = read_exr(pngs[0].with_suffix(".exr"))
    np.testing.assert_allclose(exr["A"], ref["opacity"], atol=1e-5)
    assert exr["A"].shape == (16, 21)                          # 16 rows, aspect 4:3


def test_progressive_and_refresh_schedule(tiny_run):
    """Still camera: one full render per (camera, settings, model version), a new model version
    only after the refresh interval; a moving camera: a low-resolution render, then the full
    one once it is still."""
    import time

    from drnerf.model import load_model

    run, _ = tiny_run
    model = load_model(run)
    K = Intrinsics.from_camera_angle_x(0.8, 16, 12)
    cam = g.browser_camera_from_pose(orbit_poses(2, 20.0, 3.5)[0], K)
    viewer = _viewer_with_camera(model, None, cam, 16, refresh_s=5.0)
    heights = []
    render = viewer._render
    viewer._render = lambda c, h, raw=False: heights.append(h) or render(c, h, raw)
    viewer.server.get_clients = lambda: {1: _RecordingClient()}
    try:
        viewer.poll()
        viewer.poll()                                           # nothing new
        assert heights == [16]
        viewer.set_version(1)
        viewer.poll()
        assert heights == [16]                                  # refresh interval not over
        viewer._clients[1].shown_at -= 10.0
        viewer.poll()
        assert heights == [16, 16]
        moved = g.BrowserCamera(cam.wxyz, cam.position + 0.1, cam.fov_y, cam.aspect)
        viewer._clients[1].camera, viewer._clients[1].moved_at = moved, time.monotonic()
        viewer.poll()
        assert heights == [16, 16, 8]                           # moving: max(8, 16 // 4)
        viewer._clients[1].moved_at -= 1.0
        viewer.poll()
        assert heights == [16, 16, 8, 16]                       # still again: full
    finally:
        viewer.close()


def test_clicking_a_frustum_puts_the_camera_on_it(tmp_path):
    """The click handler of a dataset frustum sets the tab's camera to that camera's pose and
    vertical field of view, which convert back to the dataset's c2w."""
    import contextlib

    from drnerf.viewer.app import Viewer, load_splits

    data = tmp_path / "data"
    poses = viewer_data.make_dataset(data)
    port = viewer_data.free_port()
    viewer = Viewer("127.0.0.1", port)
    clicked = []
    add = viewer.server.scene.add_camera_frustum

    def add_and_keep(name, *a, **kw):
        handle = add(name, *a, **kw)
        on_click = handle.on_click
        handle.on_click = lambda cb: clicked.append((name, cb)) or on_click(cb)
        return handle

    viewer.server.scene.add_camera_frustum = add_and_keep
    try:
        viewer.show_dataset(load_splits(data))
    finally:
        viewer.close()
    assert [n for n, _ in clicked][:2] == ["/cameras/train/0", "/cameras/train/1"]
    assert len(clicked) == sum(n for n, _ in viewer_data.SPLIT_VIEWS.values())
    tab = type("Tab", (), {})()
    tab.camera = type("Camera", (), {})()
    tab.atomic = contextlib.nullcontext
    name, callback = clicked[7]                                   # val/1
    callback(type("Click", (), {"client": tab})())
    cam = g.BrowserCamera(tab.camera.wxyz, tab.camera.position, tab.camera.fov, 16 / 12)
    c2w, K = g.pose_from_browser_camera(cam, 12)
    np.testing.assert_allclose(c2w, poses["val"][1], atol=1e-12)
    assert name == "/cameras/val/1" and K.fx == pytest.approx(viewer_data.intrinsics().fx)


class _RecordingClient:
    """Stands in for a connected browser tab: keeps the images the viewer sends it."""

    def __init__(self):
        self.scene = self
        self.images = []

    def set_background_image(self, img, **kw):
        self.images.append(img)


def test_training_is_unchanged_by_the_viewer(tmp_path, one_thread):
    """The same run with and without a viewer that renders, draws the batch's samples and
    serves a client after every step: bit-identical weights (one Dr.Jit thread, so that the
    two runs sum in the same order)."""
    from drnerf.train import TrainConfig, build_trainer
    from drnerf.viewer.training import TrainingViewer

    data = tmp_path / "data"
    viewer_data.make_dataset(data)
    cfg = TrainConfig(field="mlp", iters=3, batch_rays=64, val_every=2, ckpt_every=0)
    weights = []
    for with_viewer in (False, True):
        trainer = build_trainer(data, tmp_path / f"run{int(with_viewer)}", cfg, progress=False)
        tv = None
        if with_viewer:
            K = trainer.data.train.intrinsics[0]
            cam = g.browser_camera_from_pose(trainer.data.train.c2w[0], K)
            port = viewer_data.free_port()
            tv = TrainingViewer.start("127.0.0.1", port, data, trainer.run_dir,
                                      budget=float("inf"))
            from drnerf.viewer.app import _ClientView
            tv.viewer._clients[1] = _ClientView(cam, 12, 0.0)
            tv._attach(trainer.model)
            tv.viewer.gui["rays"].value = True
            trainer.viewer = tv
        try:
            trainer.run()
        finally:
            if tv is not None:
                tv.close()
        if with_viewer:
            assert tv.viewer.renders >= 1
            assert "rays" in tv.viewer._handles
            assert tv.steps == [1, 2, 3] and [s for s, _ in tv.val] == [2, 3]
            assert tv.viewer_s > 0
        weights.append({k: np.array(v) for k, v in trainer.field.state_arrays().items()})
    for k in weights[0]:
        np.testing.assert_array_equal(weights[0][k], weights[1][k])


def _training_viewer_with_a_client(run, data):
    """A TrainingViewer on a free 127.0.0.1 port, no time budget, one browser client at an
    orbit camera (close it when done)."""
    from drnerf.viewer.app import _ClientView
    from drnerf.viewer.training import TrainingViewer

    port = viewer_data.free_port()
    tv = TrainingViewer.start("127.0.0.1", port, data, run, budget=float("inf"))
    cam = g.browser_camera_from_pose(orbit_poses(2, 20.0, 3.5)[0], viewer_data.intrinsics())
    tv.viewer._clients[1] = _ClientView(cam, 12, 0.0)
    return tv


def test_closed_browser_means_no_work(tiny_run):
    """A tab that disconnects (closes) stops all rendering; the steps are still recorded."""
    from drnerf.model import load_model

    run, data = tiny_run
    model = load_model(run)
    tv = _training_viewer_with_a_client(run, data)
    try:
        tv.on_step(1, model, {"psnr": 10.0})
        assert tv.viewer.renders == 1
        tv.viewer._disconnect(type("Tab", (), {"client_id": 1})())
        for step in (2, 3, 4):
            tv.on_step(step, model, {"psnr": 11.0})
        assert tv.viewer.renders == 1 and tv.viewer.n_clients == 0
        assert tv.steps == [1, 2, 3, 4] and tv.psnr == [10.0, 11.0, 11.0, 11.0]
    finally:
        tv.close()


def test_running_mean():
    from drnerf.viewer.training import running_mean

    np.testing.assert_allclose(running_mean([1, 2, 3, 4], 2), [1, 1.5, 2.5, 3.5])


# ------------------------------------------------------------------------------- the command

def test_a_port_just_given_back_is_free_again():
    """A viewer stopped a moment ago leaves its closed connections waiting (TIME_WAIT) on its
    port: the port check binds as the server does (SO_REUSEADDR, which the server's socket
    had too) and lets it start again; a port with a listener stays refused."""
    from drnerf.viewer.app import check_port_free

    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)    # as asyncio's server does
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    cli = socket.create_connection(("127.0.0.1", port))
    conn, _ = srv.accept()
    conn.close()                          # the server's side closes first: TIME_WAIT there
    cli.close()
    srv.close()
    with socket.socket() as plain:        # a bind without SO_REUSEADDR is refused just now
        with pytest.raises(OSError):
            plain.bind(("127.0.0.1", port))
    check_port_free("127.0.0.1", port)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        with pytest.raises(UserError, match="in use"):
            check_port_free("127.0.0.1", s.getsockname()[1])


def test_view_errors_are_one_line(tmp_path, capsys):
    data = tmp_path / "data"
    viewer_data.make_dataset(data)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        assert main(["view", str(data), "--port", str(port)]) == 2
        err = capsys.readouterr().err
        assert f"127.0.0.1:{port}" in err and "in use" in err and err.count("\n") == 1
    assert main(["view", str(tmp_path / "missing"), "--port", str(port)]) == 2
    assert "does not exist" in capsys.readouterr().err
    writing = tmp_path / "writing"
    writing.mkdir()
    (writing / "config.json").write_text("{}")
    assert main(["view", str(writing), "--port", str(port)]) == 2
    assert "stopped before the first one" in capsys.readouterr().err
    from drnerf.checkpoint import lock_run

    lock = lock_run(writing)                      # as a training process holds its run
    try:
        assert main(["view", str(writing), "--port", str(port)]) == 2
        assert "it is being trained now" in capsys.readouterr().err
    finally:
        lock.close()
    assert main(["view", str(tmp_path), "--port", str(port)]) == 2
    assert "not a dataset folder" in capsys.readouterr().err
    run = tmp_path / "run"
    viewer_data.make_run(run, data)
    assert main(["view", str(run), "--port", str(port), "--data", str(tmp_path / "gone")]) == 2
    err = capsys.readouterr().err
    assert "--data" in err and "is not a folder" in err and err.count("\n") == 1
    assert main(["train", str(data), "--out", str(tmp_path / "r"), "--port", "9000"]) == 2
    assert "--viewer" in capsys.readouterr().err


def test_batch_samples_of_a_framed_model_are_the_fields_mapped_back(tiny_run):
    """A model with a frame x → s R x + t samples a ray o, d where the plain model samples
    the mapped ray (s R o + t, R d): the same weights, points mapped back, segments too."""
    from drnerf.model import load_model
    from drnerf.poses import Similarity, se3_exp_np
    from drnerf.viewer.samples import batch_samples

    run, _ = tiny_run
    plain = load_model(run)
    framed = plain.replace()
    framed.frame = Similarity(1.2, se3_exp_np(np.array([0.1, -0.2, 0.15]), np.zeros(3))[:3, :3],
                              [0.05, -0.1, 0.08])
    rng = np.random.default_rng(3)
    o = rng.normal(size=(16, 3)) * 0.2 + np.array([0.0, -3.0, 0.5])
    d = -o / np.linalg.norm(o, axis=1, keepdims=True)
    o_f, d_f = framed.frame.points(o), d @ framed.frame.R.T
    ref = batch_samples(plain, o_f, d_f, 24)
    got = batch_samples(framed, o, d, 24)
    assert ref["weights"].max() > 0.05
    np.testing.assert_allclose(got["weights"], ref["weights"], atol=2e-4)
    back = framed.frame.inverse()
    np.testing.assert_allclose(got["points"], back.points(ref["points"]), atol=2e-4)
    np.testing.assert_allclose(got["segments"], back.points(ref["segments"]), atol=2e-4)


def test_training_viewer_renders_through_the_frame_it_is_given(tiny_run):
    """With --pose-refine the trainer gives the viewer the dataset-to-field similarity: the
    viewer's view renders through it, the trainer's model keeps no frame."""
    from drnerf.model import load_model
    from drnerf.poses import Similarity

    run, data = tiny_run
    model = load_model(run)
    sim = Similarity(1.1, np.eye(3), [0.1, 0.0, 0.0])
    tv = _training_viewer_with_a_client(run, data)
    try:
        tv.on_step(1, model, {"psnr": 10.0}, frame=lambda: sim)
        assert tv.viewer.renders == 1
        assert tv.viewer.model.frame is sim and model.frame is None
        tv.on_step(2, model, {"psnr": 10.0})
        assert tv.viewer.model.frame is None
    finally:
        tv.close()


# ------------------------------------------------------------------------------- camera paths

def test_slerp_and_keyframe_interpolation_by_hand():
    half = g.slerp([1, 0, 0, 0], [0, 0, 1, 0], 0.5)          # identity -> half turn about +Y
    np.testing.assert_allclose(half, [math.cos(math.pi / 4), 0, math.sin(math.pi / 4), 0],
                               atol=1e-12)
    # the shorter arc: -q is the same rotation
    np.testing.assert_allclose(g.slerp([1, 0, 0, 0], [-math.cos(0.3), 0, -math.sin(0.3), 0], 0.5),
                               [math.cos(0.15), 0, math.sin(0.15), 0], atol=1e-12)
    a = g.BrowserCamera(np.array([1.0, 0, 0, 0]), np.zeros(3), math.radians(40), 4 / 3)
    q90 = np.array([math.cos(math.pi / 4), 0, math.sin(math.pi / 4), 0])   # 90 deg about +Y
    b = g.BrowserCamera(q90, np.array([2.0, 0, 0]), math.radians(60), 2.0)
    c = g.BrowserCamera(q90, np.array([2.0, 4.0, 0]), math.radians(60), 2.0)
    frames = g.interpolate_keyframes([a, b, c], 5)             # u = 0, 0.5, 1, 1.5, 2
    np.testing.assert_allclose(frames[0].wxyz, a.wxyz, atol=1e-12)
    np.testing.assert_allclose(frames[1].wxyz, [math.cos(math.pi / 8), 0, math.sin(math.pi / 8), 0],
                               atol=1e-12)                     # 45 deg about +Y
    np.testing.assert_allclose([f.position for f in frames],
                               [[0, 0, 0], [1, 0, 0], [2, 0, 0], [2, 2, 0], [2, 4, 0]], atol=1e-12)
    np.testing.assert_allclose([math.degrees(f.fov_y) for f in frames], [40, 50, 60, 60, 60],
                               atol=1e-9)
    assert all(f.aspect == 4 / 3 for f in frames)
    np.testing.assert_allclose(frames[-1].wxyz, q90, atol=1e-12)
    with pytest.raises(ValueError):
        g.interpolate_keyframes([a], 5)


def test_saved_camera_path_renders_what_the_viewer_showed(tiny_run, tmp_path):
    """Two keyframes from the tab's camera, saved as a camera path of 4 frames: the file reads
    back (drnerf render --poses) as the browser cameras' poses at the chosen height (16), and its
    first frame renders the image the viewer renders at that camera."""
    import json

    from drnerf.camera_path import read_cameras
    from drnerf.model import load_model

    run, _ = tiny_run
    model = load_model(run)
    K = Intrinsics.from_camera_angle_x(0.8, 16, 12)
    poses = orbit_poses(4, 20.0, 3.5)
    cams = [g.browser_camera_from_pose(poses[k], K) for k in (0, 1)]
    viewer = _viewer_with_camera(model, run / "views", cams[0], 16)
    try:
        assert viewer.save_camera_path() is None                 # no keyframes yet
        viewer.add_keyframe(1)
        assert viewer.save_camera_path() is None                 # one is not a path
        viewer._clients[1].camera = cams[1]
        viewer.add_keyframe(1)
        viewer.gui["path_frames"].value = 4
        path = viewer.save_camera_path()
        shown = viewer._render(cams[0], 16, raw=True)
        viewer.clear_keyframes()
        assert viewer.keyframes == [] and viewer.save_camera_path() is None
    finally:
        viewer.close()
    doc = json.loads(path.read_text())
    assert (doc["render_width"], doc["render_height"], len(doc["camera_path"])) == (21, 16, 4)
    assert len(doc["keyframes"]) == 2
    views = read_cameras(path)
    assert [v.name for v in views] == [f"path_{k:03d}" for k in range(4)]
    for k, cam in ((0, cams[0]), (3, cams[1])):
        c2w, Kb = g.pose_from_browser_camera(cam, 16)
        np.testing.assert_allclose(views[k].c2w, c2w, atol=1e-12)
        np.testing.assert_allclose(views[k].c2w, poses[k // 3], atol=1e-9)
        assert math.isclose(views[k].K.fy, Kb.fy, rel_tol=1e-12) and views[k].K.width == 21
    # the middle frames lie on the arc between the keyframes: same distance from the target
    for v in views[1:3]:
        assert np.linalg.norm(v.c2w[:3, 3]) < 3.5                # a chord, inside the orbit
    out = tmp_path / "out"
    assert main(["render", str(run), "--poses", str(path), "--out", str(out)]) == 0
    ref = model.render_camera(views[0].c2w, views[0].K, bg=None)
    np.testing.assert_allclose(read_exr(out / "path_000.exr")["A"], ref["opacity"], atol=1e-5)
    np.testing.assert_allclose(ref["opacity"], shown["opacity"], atol=1e-6)
    assert ref["opacity"].max() > 0.05


def test_depth_and_opacity_modes_show_the_field_without_its_environment(tiny_run, rng):
    """On a run with an environment the RGB view includes it (every pixel opaque), while the
    depth and opacity views show the field's own."""
    from drnerf.environment import EnvironmentConfig, EnvironmentMap
    from drnerf.model import load_model

    run, _ = tiny_run
    model = load_model(run)
    K = Intrinsics.from_camera_angle_x(1.4, 16, 12)
    c2w = orbit_poses(2, 20.0, 3.5)[1]
    cam = g.browser_camera_from_pose(c2w, K)
    c2w2, K2 = g.pose_from_browser_camera(cam, 16)
    plain = model.render_camera(c2w2, K2, bg=None)
    assert plain["opacity"].min() < 1e-4 and plain["opacity"].max() > 0.05
    model.environment = EnvironmentMap(EnvironmentConfig(16, 8), rng.uniform(size=(8, 16, 3)))
    viewer = _viewer_with_camera(model, None, cam, 16)
    try:
        viewer.gui["mode"].value = "opacity"
        shown = viewer._render(cam, 16)
        np.testing.assert_array_equal(shown, display_image(plain, "opacity", None, "srgb"))
        viewer.gui["mode"].value = "RGB"
        rgb = viewer._render(cam, 16)
        full = model.render_camera(c2w2, K2, bg=None)
        assert np.all(full["opacity"] == 1.0)
        np.testing.assert_array_equal(rgb, display_image(full, "RGB", (1.0, 1.0, 1.0), "srgb"))
    finally:
        viewer.close()


def test_the_first_viewpoint_is_the_scene_files_own_camera(tmp_path):
    """A rendered dataset's ``scene`` split (the scene file's sensors) is drawn with the other
    frustums, and the browser starts on its first camera: its centre, a point on its axis as
    deep as the box centre lies along it, its vertical field of view. Without the split the
    first viewpoint is the orbit start."""
    from drnerf.viewer.app import SPLIT_COLOURS, Viewer, load_splits

    data = tmp_path / "data"
    viewer_data.make_dataset(data)

    def first_view():
        viewer = Viewer("127.0.0.1", viewer_data.free_port())
        names = []
        add = viewer.server.scene.add_camera_frustum
        viewer.server.scene.add_camera_frustum = lambda n, *a, **kw: names.append(
            (n, kw["color"])) or add(n, *a, **kw)
        try:
            viewer.show_dataset(load_splits(data))
            cam = viewer.server.initial_camera
            return (np.array(cam.position), np.array(cam.look_at), float(cam.fov), names)
        finally:
            viewer.close()

    pos, target, fov, names = first_view()
    assert np.linalg.norm(pos) == pytest.approx(1.8 * 3.5) and np.allclose(target, 0.0)
    assert fov == pytest.approx(math.radians(60.0)) and not any("/scene/" in n for n, _ in names)

    # a camera at (2, -3, 1) looking at (0.5, 0, 0.2), 20x10 pixels, 0.6 rad across
    c2w = look_at(np.array([2.0, -3.0, 1.0]), np.array([0.5, 0.0, 0.2]), np.array([0.0, 0.0, 1.0]))
    img = np.zeros((10, 20, 4), np.float32)
    (data / "scene").mkdir()
    viewer_data.write_png(data / "scene" / "r_0.png", img)
    (data / "transforms_scene.json").write_text(json.dumps(
        {"camera_angle_x": 0.6, "frames": [{"file_path": "./scene/r_0",
                                             "transform_matrix": c2w.tolist()}]}))
    pos, target, fov, names = first_view()
    np.testing.assert_allclose(pos, [2.0, -3.0, 1.0], atol=1e-9)
    axis = np.array([-1.5, 3.0, -0.8]) / np.linalg.norm([-1.5, 3.0, -0.8])
    depth = float(np.array([-2.0, 3.0, -1.0]) @ axis)           # the box centre (0, 0, 0) on it
    np.testing.assert_allclose(target, pos + depth * axis, atol=1e-9)
    assert fov == pytest.approx(2.0 * math.atan(10 / 20 * math.tan(0.3)), rel=1e-9)
    assert ("/cameras/scene/0", SPLIT_COLOURS["scene"]) in names
