"""The world frame of a pose-refined run: the similarity between the dataset's frame and the
field's, fitted from the given and refined training cameras, recorded in the run, and applied by
the Model (rays, points, depths) and so by the nerf plugin, eval and render; against exact
similarity transforms in float64 and renders at the mapped cameras."""
import json

import mitsuba as mi
import numpy as np
import pytest

from drnerf import poses as P
from drnerf.camera import spherical_pose
from drnerf.errors import UserError


def ring_of_cameras(n=7):
    """n cameras looking at the origin from radius 4 at mixed elevations, float64 (n, 4, 4)."""
    return spherical_pose(np.linspace(-40.0, 60.0, n), np.linspace(0.0, 300.0, n), 4.0)


SIM = P.Similarity(1.25, P.se3_exp_np(np.array([0.3, -0.2, 0.5]), np.zeros(3))[:3, :3],
                   np.array([0.4, -1.0, 0.7]))


def test_similarity_maps_points_poses_and_rays_consistently(rng):
    p = rng.normal(size=(5, 3))
    np.testing.assert_allclose(SIM.points(p), 1.25 * p @ SIM.R.T + SIM.t, atol=1e-12)
    np.testing.assert_allclose(SIM.inverse().points(SIM.points(p)), p, atol=1e-12)
    c2w = ring_of_cameras()
    moved = SIM.poses(c2w)
    np.testing.assert_allclose(moved[:, :3, 3], SIM.points(c2w[:, :3, 3]), atol=1e-12)
    np.testing.assert_allclose(moved[:, :3, :3], SIM.R @ c2w[:, :3, :3], atol=1e-12)
    d = rng.normal(size=(5, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o2, d2 = SIM.rays(mi.Point3f(p.T.astype(np.float32)), mi.Vector3f(d.T.astype(np.float32)))
    np.testing.assert_allclose(np.array(o2.numpy()).reshape(3, -1).T, SIM.points(p), atol=1e-5)
    np.testing.assert_allclose(np.array(d2.numpy()).reshape(3, -1).T, d @ SIM.R.T, atol=1e-6)
    back = P.Similarity.from_dict(json.loads(json.dumps(SIM.to_dict())))
    np.testing.assert_allclose(back.points(p), SIM.points(p), atol=1e-12)
    assert P.Similarity.from_dict(None) is None


@pytest.mark.parametrize("bad", [{"scale": -1.0, "rotation": np.eye(3).tolist(),
                                  "translation": [0, 0, 0]},
                                 {"scale": 1.0, "rotation": (2 * np.eye(3)).tolist(),
                                  "translation": [0, 0, 0]},
                                 {"scale": 1.0, "rotation": np.eye(3).tolist()}])
def test_bad_frames_are_refused(bad):
    with pytest.raises(UserError, match="field frame"):
        P.Similarity.from_dict(bad)


def test_field_frame_recovers_a_similarity_of_all_cameras():
    c2w = ring_of_cameras()
    sim = P.field_frame(c2w, SIM.poses(c2w))
    assert sim.s == pytest.approx(SIM.s, rel=1e-12)
    np.testing.assert_allclose(sim.R, SIM.R, atol=1e-12)
    np.testing.assert_allclose(sim.t, SIM.t, atol=1e-12)


@pytest.mark.parametrize("kind", ["classic", "hashgrid"])
def test_a_model_with_a_frame_renders_and_queries_the_field_through_it(tmp_path, kind):
    """The frame model at camera C equals the plain model at the mapped camera (depth in the
    dataset's units); density at p is the field's at the mapped point; the frame goes through
    the checkpoint, and the nerf plugin renders with it. 'classic': rays through render_rays
    (hierarchical sampler); 'hashgrid': the occupancy sampler's marched renderer."""
    from test_integrator import BOX, camera, save_tiny_run, tiny_hashgrid_run

    from drnerf.bounds import SceneBounds
    from drnerf.model import Model, load_model

    for name in ("plain", "framed"):
        (tmp_path / name).mkdir()
    if kind == "classic":
        plain = save_tiny_run(tmp_path / "plain")
    else:
        plain = Model(*tiny_hashgrid_run(), SceneBounds(aabb=BOX), (0.0, 0.0, 0.0))
    framed = plain.replace()
    framed.frame = P.Similarity(1.1, P.se3_exp_np(np.array([0.05, 0.1, -0.08]),
                                                  np.zeros(3))[:3, :3], [0.1, -0.05, 0.02])
    framed.save(tmp_path / "framed", 0)
    loaded = load_model(tmp_path / "framed")
    np.testing.assert_allclose(loaded.frame.R, framed.frame.R, atol=1e-12)
    c2w, K = camera()
    ref = plain.render_camera(framed.frame.poses(c2w[None])[0], K, bg=None)
    got = loaded.render_camera(c2w, K, bg=None)
    assert ref["opacity"].max() > 0.05
    np.testing.assert_allclose(got["rgb"], ref["rgb"], atol=2e-5)
    seen = ref["opacity"] > 1e-2
    np.testing.assert_allclose(got["depth"][seen], ref["depth"][seen] / 1.1, rtol=1e-4)
    pts = np.random.default_rng(1).uniform(-1, 1, size=(64, 3))
    np.testing.assert_allclose(loaded.density(pts), plain.density(framed.frame.points(pts)),
                               rtol=1e-4, atol=1e-5)
    from test_integrator import sensor_dict

    scene = mi.load_dict({"type": "scene", "sensor": sensor_dict(c2w, K),
                          "integrator": {"type": "nerf", "checkpoint": str(tmp_path / "framed")}})
    img = np.array(mi.render(scene))
    np.testing.assert_allclose(img[..., :3], ref["rgb"], atol=1e-4)


def test_occupied_cells_come_back_in_the_models_frame():
    from drnerf.model import Model

    class Cells:
        samples_per_ray = 1

        def occupied_cells(self):
            return np.array([[0.1, 0.2, 0.3], [-0.5, 0.0, 0.25]], np.float32)

    class NoField:
        config = None

    m = Model(NoField(), Cells())
    m.frame = SIM
    np.testing.assert_allclose(SIM.points(m.occupied_cells()), Cells().occupied_cells(),
                               atol=1e-5)


def test_the_models_box_is_given_in_the_callers_frame():
    """Field box [-1, 1]^3, frame x → 2 R x + (1, 0, 0) with R a quarter turn about z
    (x → y): back in the caller's frame p = R^T (f - t) / 2, so x in [-0.5, 0.5], y in [0, 1],
    z in [-0.5, 0.5]. The sampler (and the viewer's free-camera view) keep the field's box."""
    from drnerf.bounds import SceneBounds
    from drnerf.model import Model
    from drnerf.viewer.app import free_camera_view

    class NoField:
        config = None

    class Sampler:
        samples_per_ray = 1

    box = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
    m = Model(NoField(), Sampler(), SceneBounds(aabb=box))
    np.testing.assert_array_equal(m.aabb, box)
    m.frame = P.Similarity(2.0, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], [1.0, 0.0, 0.0])
    np.testing.assert_allclose(m.aabb, [[-0.5, 0.0, -0.5], [0.5, 1.0, 0.5]], atol=1e-12)
    np.testing.assert_array_equal(m.field_aabb, box)
    np.testing.assert_array_equal(np.asarray(free_camera_view(m).bounds.aabb), box)
    m.frame = SIM                                  # any frame: the mapped box holds the field's
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    back = SIM.inverse().points(corners)
    assert np.all(back >= m.aabb[0] - 1e-12) and np.all(back <= m.aabb[1] + 1e-12)
    np.testing.assert_allclose(m.aabb, [back.min(0), back.max(0)], atol=1e-12)


@pytest.fixture(scope="module")
def sphere_data(tmp_path_factory):
    from test_train import write_sphere_dataset

    return write_sphere_dataset(tmp_path_factory.mktemp("sphere"), n_train=6, n_test=2, size=12)


def _poses_of(path):
    return np.array([f["transform_matrix"] for f in json.loads(path.read_text())["frames"]])


def test_pose_refine_records_the_field_frame_and_writes_poses_in_the_datasets(sphere_data,
                                                                              tmp_path):
    from drnerf.model import load_model
    from drnerf.train import TrainConfig, build_trainer

    cfg = TrainConfig(field="tiny", iters=30, batch_rays=64, val_every=0, ckpt_every=0,
                      pose_refine=True, pose_warmup=5, pose_lr=0.01)
    build_trainer(sphere_data, tmp_path / "run", cfg, progress=False).run()
    given = _poses_of(sphere_data / "transforms_train.json")
    z = np.load(tmp_path / "run" / "checkpoint.npz")
    raw = P.apply_correction_np(given, z["poses/omega"].reshape(-1, 3),
                                z["poses/rho"].reshape(-1, 3), P.scene_pivots(given, [0, 0, 0]))
    sim = P.field_frame(given, raw)
    assert P.pose_error_summary(raw, given, align=False)["rot_mean_deg"] > 0.05   # they moved
    model = load_model(tmp_path / "run")
    np.testing.assert_allclose(model.frame.R, sim.R, atol=1e-6)
    np.testing.assert_allclose(model.frame.t, sim.t, atol=1e-6)
    assert model.frame.s == pytest.approx(sim.s, rel=1e-6)
    written = _poses_of(tmp_path / "run" / "transforms_train_refined.json")
    np.testing.assert_allclose(written, sim.inverse().poses(raw), atol=1e-6)
    left = P.field_frame(given, written)         # no common motion left in the written poses
    assert left.s == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(left.R, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(left.t, 0.0, atol=1e-9)


def test_the_benchmarks_score_a_pose_refined_trainer_through_its_frame(sphere_data, tmp_path):
    """scripts/bench_fast.py's eval_model (study_steps.py's too): a --pose-refine trainer's
    model renders through the trainer's frame, as drnerf eval renders the saved run; a plain
    trainer's model is the trainer's own."""
    from script_module import load_script

    from drnerf.train import TrainConfig, build_trainer

    eval_model = load_script("bench_fast").eval_model
    cfg = TrainConfig(field="tiny", iters=20, batch_rays=64, val_every=0, ckpt_every=0,
                      pose_refine=True, pose_warmup=5, pose_lr=0.01)
    trainer = build_trainer(sphere_data, tmp_path / "run", cfg, progress=False)
    trainer.run()
    model, frame = eval_model(trainer), trainer.field_frame()
    assert model is not trainer.model and model.field is trainer.model.field
    assert model.frame.to_dict() == frame.to_dict()
    assert np.degrees(np.arccos(np.clip((np.trace(frame.R) - 1) / 2, -1, 1))) > 1e-4
    plain = build_trainer(sphere_data, tmp_path / "plain",
                          TrainConfig(field="tiny", iters=2, batch_rays=64, val_every=0,
                                      ckpt_every=0), progress=False)
    assert eval_model(plain) is plain.model


# ------------------------------------------------------------------- evaluation in the refined frame

def _moved_copy(root, dst, s, R, t):
    """The dataset at ``root`` with every pose moved by the world similarity x -> s R x + t."""
    import json
    import shutil

    shutil.copytree(root, dst)
    for split in ("train", "test"):
        path = dst / f"transforms_{split}.json"
        meta = json.loads(path.read_text())
        c2w = P.apply_similarity([f["transform_matrix"] for f in meta["frames"]], s, R, t)
        for f, m in zip(meta["frames"], c2w):
            f["transform_matrix"] = m.tolist()
        path.write_text(json.dumps(meta))
    return dst


def test_eval_with_aligned_poses_renders_in_the_refined_frame(sphere_data, tmp_path, capsys):
    """A run whose 'refined' poses are the dataset's own, evaluated on a copy of the dataset in
    another world frame: with --align-poses it scores what it scores on the original."""
    import json
    import shutil

    from drnerf.cli import main
    from drnerf.train import TrainConfig, build_trainer

    run = tmp_path / "run"
    cfg = TrainConfig(field="tiny", iters=250, batch_rays=256, lr=1e-2, val_every=0,
                      ckpt_every=0)
    build_trainer(sphere_data, run, cfg, progress=False).run()
    shutil.copy(sphere_data / "transforms_train.json", run / "transforms_train_refined.json")
    R = P.se3_exp_np(np.array([0.3, -0.2, 0.5]), np.zeros(3))[:3, :3]
    s, t = 1.25, np.array([0.4, -1.0, 0.7])
    moved = _moved_copy(sphere_data, tmp_path / "moved", s, R, t)
    sim = P.refined_frame_similarity(run, moved / "transforms_train.json")   # moved -> original
    assert sim.s == pytest.approx(1 / s, rel=1e-9)
    np.testing.assert_allclose(sim.R, R.T, atol=1e-9)
    np.testing.assert_allclose(sim.t, -R.T @ t / s, atol=1e-9)

    assert main(["eval", str(run)]) == 0
    plain = json.loads((run / "eval_test.json").read_text())
    assert main(["eval", str(run), "--data", str(moved), "--align-poses",
                 str(moved / "transforms_train.json")]) == 0
    aligned = json.loads((run / "eval_test_aligned_data-moved.json").read_text())
    assert main(["eval", str(run), "--data", str(moved)]) == 0
    unaligned = json.loads((run / "eval_test_data-moved.json").read_text())
    # another dataset's evaluation has its own file: the run's own is kept
    assert json.loads((run / "eval_test.json").read_text()) == plain
    assert unaligned["data"] == str(moved.resolve())
    assert (plain["poses"], aligned["poses"]) == ("dataset", "aligned")
    assert aligned["psnr"] == pytest.approx(plain["psnr"], abs=0.01)
    assert unaligned["psnr"] < plain["psnr"] - 3          # the moved poses miss the field
    assert aligned["similarity"]["scale"] == pytest.approx(1 / s, rel=1e-9)
    capsys.readouterr()

    assert main(["eval", str(run), "--align-poses", str(tmp_path / "nope.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
    (run / "transforms_train_refined.json").unlink()
    assert main(["eval", str(run), "--align-poses", str(moved / "transforms_train.json")]) == 2
    err = capsys.readouterr().err
    assert "--pose-refine" in err and len(err.strip().splitlines()) == 1


def test_the_pose_pivot_auto_turns_forward_facing_cameras_about_their_centres():
    """--pose-pivot auto: 'camera' for cameras that all look one way (or a capture marked
    forward-facing), 'scene' for a ring about an object; a pivot given is kept."""
    from types import SimpleNamespace

    from drnerf.camera import look_at
    from drnerf.train import TrainConfig, resolved_pose_pivot

    ahead = np.stack([look_at(np.array([x, 0.0, 0.0]), np.array([0.0, 5.0, 0.0]))
                      for x in (-0.3, 0.0, 0.3)])
    ring = np.stack([look_at(4.0 * np.array([np.cos(a), np.sin(a), 0.3]), np.zeros(3))
                     for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)])
    auto = TrainConfig(field="tiny", pose_refine=True)
    assert auto.pose_pivot == "auto"
    ds = lambda c2w, ff=False: SimpleNamespace(c2w=c2w, forward_facing=ff)  # noqa: E731
    assert resolved_pose_pivot(auto, ds(ahead)) == "camera"
    assert resolved_pose_pivot(auto, ds(ring)) == "scene"
    assert resolved_pose_pivot(auto, ds(ring, ff=True)) == "camera"
    for given in ("camera", "scene"):
        cfg = TrainConfig(field="tiny", pose_refine=True, pose_pivot=given)
        assert resolved_pose_pivot(cfg, ds(ahead)) == resolved_pose_pivot(cfg, ds(ring)) == given
