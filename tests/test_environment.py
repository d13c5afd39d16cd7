"""The learned environment behind the field: the lookup against a float64 reference and by
hand, its gradient in closed form, the model's image with it, checkpoints, and training on
opaque images (auto-detected) against training without it."""
import json
import math

import numpy as np
import pytest

from drnerf.camera import Intrinsics, orbit_poses, rays_numpy
from drnerf.environment import EnvironmentConfig, EnvironmentMap, PARAM, opaque_images
from drnerf.errors import UserError
from drnerf.io import write_png


def lookup_numpy(texture: np.ndarray, config: EnvironmentConfig, d: np.ndarray) -> np.ndarray:
    """float64 reference of :meth:`drnerf.environment.EnvironmentMap.lookup`: texture
    (height, width, 3), unit directions (N, 3) → (N, 3)."""
    W, H = config.width, config.height
    local = np.asarray(d, np.float64) @ config.basis().T
    theta = np.arccos(np.clip(local[:, 2], -1.0, 1.0))
    phi = np.arctan2(local[:, 1], local[:, 0])
    u = (phi / (2 * math.pi) + 0.5) * W - 0.5
    v = np.clip(theta * H / math.pi - 0.5, 0.0, H - 1.0)
    i0, j0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = (u - i0)[:, None], (v - j0)[:, None]
    i0 %= W
    i1, j1 = (i0 + 1) % W, np.minimum(j0 + 1, H - 1)
    t = np.asarray(texture, np.float64)
    top = t[j0, i0] * (1 - fu) + t[j0, i1] * fu
    bottom = t[j1, i0] * (1 - fu) + t[j1, i1] * fu
    return top * (1 - fv) + bottom * fv


def _pixel_dirs(c2w, K) -> np.ndarray:
    """Unit ray directions (H, W, 3) through the pixel centres."""
    j, i = np.mgrid[0:K.height, 0:K.width]
    return rays_numpy(c2w, K, i + 0.5, j + 0.5)[1]


def _dirs(rng, n):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # the poles, the seam (azimuth ±π) and the equator along e1
    extra = np.array([[0, 0, 1], [0, 0, -1], [-1, 1e-7, 0], [-1, -1e-7, 0], [1, 0, 0]], float)
    return np.concatenate([d, extra])


def _lookup(env, d):
    import mitsuba as mi

    c = env.lookup(mi.Vector3f(*[mi.Float(d[:, k].astype(np.float32)) for k in range(3)]))
    return np.stack([np.asarray(c[k].numpy()) for k in range(3)], axis=1)


@pytest.mark.parametrize("up", [(0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (0.3, -0.5, 0.8)])
def test_lookup_matches_the_float64_reference(rng, up):
    cfg = EnvironmentConfig(16, 8, up)
    tex = rng.uniform(size=(8, 16, 3))
    env = EnvironmentMap(cfg, tex)
    d = _dirs(rng, 400)
    np.testing.assert_allclose(_lookup(env, d), lookup_numpy(tex, cfg, d), atol=2e-5)


def test_lookup_by_hand():
    cfg = EnvironmentConfig(8, 4)                 # up +Z: e1 = +X, e2 = +Y
    np.testing.assert_allclose(cfg.basis(), np.eye(3))
    tex = np.zeros((4, 8, 3))
    tex[..., 0] = np.arange(8)[None, :]           # red = column index
    tex[..., 1] = np.arange(4)[:, None]           # green = row index
    env = EnvironmentMap(cfg, tex)
    # +X: azimuth 0, polar 90°: u = 0.5 * 8 - 0.5 = 3.5, v = 0.5 * 4 - 0.5 = 1.5
    # -Y: azimuth -90°: u = 0.25 * 8 - 0.5 = 1.5; straight up: v clamped to row 0
    d = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0]])
    out = _lookup(env, d)
    np.testing.assert_allclose(out[0], [3.5, 1.5, 0], atol=1e-5)
    np.testing.assert_allclose(out[1], [1.5, 1.5, 0], atol=1e-5)
    assert out[2, 1] == pytest.approx(0.0, abs=1e-6)
    # across the seam (azimuth π): halfway between the last column and the first
    out = _lookup(env, np.array([[-1.0, 0, 0]]))
    np.testing.assert_allclose(out[0, 0], 0.5 * (7 + 0), atol=1e-4)


def test_gradient_is_the_bilinear_weights():
    import drjit as dr
    import mitsuba as mi

    cfg = EnvironmentConfig(8, 4)
    env = EnvironmentMap(cfg)
    tex = env.params[PARAM]
    dr.enable_grad(tex)
    env.load_params({PARAM: tex})
    d = np.array([[math.cos(0.3), math.sin(0.3), 0.2]])
    d /= np.linalg.norm(d)
    c = env.lookup(mi.Vector3f(*[mi.Float(float(v)) for v in d[0]]))
    dr.backward(c.x * 2.0 + c.z * 3.0)
    g = np.asarray(dr.grad(tex).numpy()).reshape(4, 8, 3)
    # the same weights from the reference: the response to a unit texel, per texel
    w = np.zeros((4, 8))
    for j in range(4):
        for i in range(8):
            t = np.zeros((4, 8, 3))
            t[j, i] = 1.0
            w[j, i] = lookup_numpy(t, cfg, d)[0, 0]
    assert np.count_nonzero(w > 1e-9) == 4 and w.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(g[..., 0], 2.0 * w, atol=1e-6)
    np.testing.assert_allclose(g[..., 2], 3.0 * w, atol=1e-6)
    assert np.all(g[..., 1] == 0.0)


def test_bad_configs_are_one_line():
    with pytest.raises(UserError, match="width and height"):
        EnvironmentConfig(1, 4)
    with pytest.raises(UserError, match="up must be"):
        EnvironmentConfig(8, 4, (0.0, 0.0, 0.0))
    with pytest.raises(UserError, match="needs 96"):
        EnvironmentMap(EnvironmentConfig(8, 4), np.zeros(10))


def _tiny_model(tmp_path):
    from test_render_cmd import make_run

    return make_run(tmp_path / "run")


def test_the_image_ends_on_the_environment_and_survives_a_checkpoint(tmp_path, rng):
    """rgb = premultiplied field colour + (1 - opacity) E(d), opacity 1, also for rays that
    miss the box; saved and loaded, the model renders the same image."""
    from drnerf.model import load_model

    model = _tiny_model(tmp_path)
    K = Intrinsics.from_camera_angle_x(1.6, 12, 10)      # wide: some rays miss the box
    c2w = orbit_poses(3, 20.0, 3.0)[1]
    plain = model.render_camera(c2w, K, bg=None)
    assert plain["opacity"].max() > 0.05 and plain["opacity"].min() < 1e-4
    cfg = EnvironmentConfig(16, 8, (0.0, 0.2, 1.0))
    tex = rng.uniform(size=(8, 16, 3))
    model.environment = EnvironmentMap(cfg, tex)
    out = model.render_camera(c2w, K, bg=(1.0, 1.0, 1.0))
    d = _pixel_dirs(c2w, K)
    E = lookup_numpy(tex, cfg, d.reshape(-1, 3)).reshape(10, 12, 3)
    want = plain["rgb"] + (1.0 - plain["opacity"][..., None]) * E
    np.testing.assert_allclose(out["rgb"], want, atol=2e-5)
    assert np.all(out["opacity"] == 1.0)
    (tmp_path / "run2").mkdir()
    model.save(tmp_path / "run2", 3)
    rec = json.loads((tmp_path / "run2" / "checkpoint.json").read_text())
    assert rec["environment"]["width"] == 16 and rec["environment"]["height"] == 8
    again = load_model(tmp_path / "run2").render_camera(c2w, K, bg=(1.0, 1.0, 1.0))
    np.testing.assert_array_equal(again["rgb"], out["rgb"])


def _sky_dataset(root, n=12, w=24, h=18):
    """Opaque views of nothing but a sky: colour 0.5 + 0.4 d of each pixel's ray direction
    (what an environment map at infinity looks like), on a ring of cameras about a small
    scene box that most of their rays miss."""
    angle = 0.9
    K = Intrinsics.from_camera_angle_x(angle, w, h)
    frames = {"train": [], "val": []}
    for split, elev in (("train", 25.0), ("val", 20.0)):
        (root / split).mkdir(parents=True)
        poses = orbit_poses(n if split == "train" else 2, elev, 3.0)
        if split == "val":                # between the training cameras' azimuths
            turn = np.eye(4)
            a = math.pi / n
            turn[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
            poses = turn @ poses
        for i, c2w in enumerate(poses):
            d = _pixel_dirs(c2w, K)
            img = np.ones((h, w, 4), np.float32)
            img[..., :3] = 0.5 + 0.4 * d
            write_png(root / split / f"r_{i}.png", img)
            frames[split].append({"file_path": f"./{split}/r_{i}",
                                  "transform_matrix": c2w.tolist()})
    for split, fr in frames.items():
        (root / f"transforms_{split}.json").write_text(json.dumps(
            {"camera_angle_x": angle, "frames": fr, "aabb": [[-0.3] * 3, [0.3] * 3]}))


def test_opaque_images_train_an_environment_and_beat_training_without(tmp_path):
    from drnerf.loaders import load_dataset
    from drnerf.train import TrainConfig, build_trainer

    data = tmp_path / "sky"
    _sky_dataset(data)
    assert opaque_images(load_dataset(data, "train").images)
    assert not opaque_images(np.concatenate([np.ones((1, 2, 2, 4)), np.zeros((1, 2, 2, 4))]))
    psnr, logs = {}, {}
    for mode in ("auto", "off"):
        cfg = TrainConfig(field="fast", iters=150, val_every=0, ckpt_every=0, environment=mode)
        lines = []
        trainer = build_trainer(data, tmp_path / mode, cfg, progress=False)
        trainer.log = lines.append
        trainer.run()
        psnr[mode], logs[mode] = trainer.validate(), trainer.model.environment
    assert logs["auto"] is not None and logs["off"] is None
    up = np.asarray(logs["auto"].config.up)
    np.testing.assert_allclose(up, [0.0, 0.0, 1.0], atol=0.05)    # the cameras' mean image-up
    # without it the rays that miss the small box render the background instead of the sky
    assert psnr["auto"] > 30.0 and psnr["off"] < 15.0, psnr
    rec = json.loads((tmp_path / "auto" / "checkpoint.json").read_text())
    assert rec["environment"] is not None and rec["train"]["environment"] == "auto"


def test_environment_up_is_the_recorded_up_of_a_drnerf_dataset(tmp_path):
    """A drnerf dataset's recorded up axis (its framing; here +Y, on cameras whose mean
    image-up is +Z) is the map's up, not the cameras' mean, which may lean (a scene's own
    sensors looking down at it); without a record, the cameras' mean image-up as before."""
    from drnerf.loaders import load_dataset
    from drnerf.train import TrainConfig, environment_for

    data = tmp_path / "sky"
    _sky_dataset(data)
    cfg = TrainConfig(field="fast", environment="on")
    mean_up = np.asarray(load_dataset(data, "train").c2w)[:, :3, 1].mean(axis=0)
    env = environment_for(cfg, load_dataset(data, "train"))
    np.testing.assert_allclose(env.config.up, mean_up / np.linalg.norm(mean_up), atol=1e-9)
    (data / "dataset.json").write_text(json.dumps({
        "format": "drnerf-dataset/1", "framing": {
            "up": [0.0, 2.0, 0.0], "center": [0, 0, 0], "radius": 2.0, "near": 1.0,
            "far": 3.0, "sphere_radius": 0.5}}))
    env = environment_for(cfg, load_dataset(data, "train"))
    assert tuple(env.config.up) == (0.0, 1.0, 0.0)


def test_texture_size_by_hand():
    from drnerf.environment import texture_size

    assert texture_size(100 * 100 * 100) == (128, 64)     # sqrt(1e6 / 32) = 176.8 -> 64
    assert texture_size(12 * 24 * 18) == (24, 12)         # sqrt(5184 / 32) = 12.7
    assert texture_size(10) == (16, 8)


def test_resume_with_an_environment_gives_the_uninterrupted_result(tmp_path):
    from drnerf.train import TrainConfig
    from test_train import run_full_and_resumed    # also registers the 'tiny' field config

    data = tmp_path / "sky"
    _sky_dataset(data, n=4, w=12, h=9)
    cfg = TrainConfig(field="tiny", iters=8, batch_rays=64, lr=5e-3, val_every=0,
                      ckpt_every=0, seed=3)
    full, resumed = run_full_and_resumed(data, tmp_path, cfg)
    assert resumed.model.environment is not None
    a = full.model.environment.state_arrays()["texture"]
    b = resumed.model.environment.state_arrays()["texture"]
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    assert not np.allclose(a, 0.5)                         # it did train


@pytest.mark.parametrize("kind", ["classic", "fast"])
def test_a_pose_refined_frame_looks_the_environment_up_in_the_field_frame(tmp_path, rng, kind):
    """Training learns the environment in the field's frame: a model with a frame renders at
    a camera what the frameless model renders at that camera moved into the field's frame
    (through render_rays, and through the occupancy sampler's own marched renderer)."""
    from drnerf.bounds import SceneBounds
    from drnerf.model import new_model
    from drnerf.poses import Similarity

    model = _tiny_model(tmp_path) if kind == "classic" else new_model(
        "fast", SceneBounds(aabb=((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))), 0)
    assert (getattr(model.sampler, "render", None) is not None) == (kind == "fast")
    model.environment = EnvironmentMap(EnvironmentConfig(16, 8), rng.uniform(size=(8, 16, 3)))
    a = 0.7
    R = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])
    sim = Similarity(1.0, R, [0.1, -0.2, 0.05])
    K = Intrinsics.from_camera_angle_x(1.6, 12, 10)
    c2w = orbit_poses(3, 20.0, 3.0)[2]
    want = model.render_camera(sim.poses(c2w), K, bg=(1.0, 1.0, 1.0))
    model.frame = sim
    got = model.render_camera(c2w, K, bg=(1.0, 1.0, 1.0))
    assert want["rgb"].std() > 0.05
    np.testing.assert_allclose(got["rgb"], want["rgb"], atol=2e-5)


def test_geometry_export_sees_the_field_alone(tmp_path, rng):
    """Exported geometry comes from the field's own opacity and depth: the environment that
    makes every rendered pixel opaque is left out of the depth views."""
    from drnerf import export as ex

    model = _tiny_model(tmp_path)
    K = Intrinsics.from_camera_angle_x(1.6, 12, 10)
    c2w = orbit_poses(3, 20.0, 3.0)[1]
    plain = model.render_camera(c2w, K, bg=None)
    model.environment = EnvironmentMap(EnvironmentConfig(16, 8), rng.uniform(size=(8, 16, 3)))
    assert np.all(model.render_camera(c2w, K, bg=None)["opacity"] == 1.0)
    (view,) = ex.render_depth_views(model, [(c2w, K)])
    assert view.opacity.min() < 1e-4
    np.testing.assert_array_equal(view.opacity, plain["opacity"])
    np.testing.assert_array_equal(view.rgb, plain["rgb"])
    assert model.environment is not None                  # the model itself is unchanged


def test_opaque_images_on_a_plain_backdrop_train_on_that_background(tmp_path):
    """Opaque views whose borders are white (a scene composited onto white, alpha dropped)
    train on a white background without an environment; black borders on black; a sky keeps
    the environment."""
    import test_train        # noqa: F401  (registers the 'tiny' field config)
    from drnerf.environment import opaque_backdrop
    from drnerf.train import TrainConfig, build_trainer

    img = np.ones((2, 9, 12, 4))
    img[:, 3:6, 4:8, :3] = 0.3                               # the object, inside the frame
    assert opaque_backdrop(img) == "white"
    assert opaque_backdrop(np.concatenate([1.0 - img[..., :3], img[..., 3:]], -1)) == "black"
    assert opaque_backdrop(img * np.array([1, 1, 1, 0.5])) is None          # not opaque
    grey = img.copy()
    grey[..., :3] = 0.6
    assert opaque_backdrop(grey) is None
    crossing = img.copy()
    crossing[:, :, :5, :3] = 0.3     # the object crosses the border: 19 of its 42 pixels
    assert opaque_backdrop(crossing) == "white"
    crossing[:, :, :9, :3] = 0.3     # 27 of 42: 36 % white is not a backdrop
    assert opaque_backdrop(crossing) is None
    for colour, value in (("white", 1.0), ("black", 0.0)):
        root = tmp_path / colour
        frames = {"train": [], "val": []}
        for split in frames:
            (root / split).mkdir(parents=True)
            for i, c2w in enumerate(orbit_poses(3, 20.0, 3.0)):
                rgb = np.full((9, 12, 3), value, np.float32)
                rgb[3:6, 4:8] = 0.4
                write_png(root / split / f"r_{i}.png", rgb)
                frames[split].append({"file_path": f"./{split}/r_{i}",
                                      "transform_matrix": c2w.tolist()})
            (root / f"transforms_{split}.json").write_text(json.dumps(
                {"camera_angle_x": 0.8, "frames": frames[split]}))
        cfg = TrainConfig(field="tiny", iters=2, batch_rays=16, val_every=0, ckpt_every=0,
                          bg="random")
        trainer = build_trainer(root, tmp_path / f"run_{colour}", cfg, progress=False)
        assert trainer.config.bg == colour and trainer.model.environment is None
        assert trainer.model.bg == (value,) * 3
        kept = build_trainer(root, tmp_path / f"on_{colour}", dataclasses_replace(
            cfg, environment="on"), progress=False)
        assert kept.config.bg == "random" and kept.model.environment is not None
    sky = tmp_path / "sky"
    _sky_dataset(sky, n=3, w=12, h=9)
    trainer = build_trainer(sky, tmp_path / "run_sky", TrainConfig(
        field="tiny", iters=2, batch_rays=16, val_every=0, ckpt_every=0), progress=False)
    assert trainer.model.environment is not None


def dataclasses_replace(cfg, **kw):
    import dataclasses

    return dataclasses.replace(cfg, **kw)
