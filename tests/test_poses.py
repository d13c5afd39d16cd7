"""Camera poses as parameters (drnerf.poses): the SE(3) exponential map against float64
references, alignment, pose noise, corrected rays, and derivatives of the training and
localisation losses with respect to pose corrections against central finite differences."""
import json
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
import scipy.linalg

from drnerf import poses as P
from drnerf.camera import CameraArrays, Intrinsics, rays_numpy, spherical_pose
from drnerf.cli import main
from drnerf.errors import UserError

#: rotation vectors of several sizes: 0, inside the Taylor-series range (θ² < 0.01), at its
#: border, and large angles
OMEGAS = np.array([[0.0, 0.0, 0.0], [1e-4, -2e-4, 3e-5], [0.05, 0.07, -0.03],
                   [0.1, 0.0, 0.0], [0.3, -0.5, 0.8], [-1.2, 2.0, 0.7]])
RHOS = np.array([[0.5, -0.2, 0.1], [1.0, 2.0, 3.0], [-0.3, 0.1, 0.9], [0.0, 1.0, 0.0],
                 [0.2, 0.2, -0.4], [1.5, -0.5, 0.25]])


def twist_matrix(omega, rho):
    """The 4x4 Lie-algebra matrix [[ [ω]×, ρ ], [0, 0]] whose matrix exponential is exp(ξ)."""
    m = np.zeros((4, 4))
    m[:3, :3] = P.skew_np(omega)
    m[:3, 3] = rho
    return m


def test_numpy_exp_map_is_the_matrix_exponential_of_the_twist():
    for w, r in zip(OMEGAS, RHOS):
        ref = scipy.linalg.expm(twist_matrix(w, r))
        np.testing.assert_allclose(P.se3_exp_np(w, r), ref, atol=1e-12)


def test_hand_worked_exp_map():
    # a quarter turn about +Y (θ = π/2): x -> -z, z -> x. For ρ = (0, 0, 1):
    # ω × ρ = (π/2, 0, 0), ω × (ω × ρ) = (0, 0, -π²/4), B = 4/π², C = (π/2 - 1) / (π/2)³,
    # V ρ = ρ + B ω × ρ + C ω × (ω × ρ) = (2/π, 0, 1 - (1 - 2/π)) = (2/π, 0, 2/π)
    T = P.se3_exp_np([0.0, np.pi / 2, 0.0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(T[:3, :3], [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [2 / np.pi, 0.0, 2 / np.pi], atol=1e-15)


def test_drjit_exp_map_matches_numpy_float64():
    T = P.se3_exp(mi.Vector3f(OMEGAS.T.astype(np.float32)), mi.Vector3f(RHOS.T.astype(np.float32)))
    got = np.array(T).transpose(2, 0, 1)
    np.testing.assert_allclose(got, P.se3_exp_np(OMEGAS, RHOS), atol=2e-6)


def test_drjit_exp_map_derivative_at_zero_is_the_twist():
    # d exp(ξ)/dξ at ξ = 0 is the generator: d R / d ω_x = [e_x]×, d t / d ρ = I. Both AD modes.
    for k in range(6):
        xi = dr.zeros(mi.Float, 6)
        dr.enable_grad(xi)
        T = P.se3_exp(dr.gather(mi.Vector3f, xi, 0), dr.gather(mi.Vector3f, xi, 1))
        e = np.zeros(6)
        e[k] = 1
        dr.set_grad(xi, mi.Float(e.astype(np.float32)))
        dr.enqueue(dr.ADMode.Forward, xi)
        dr.traverse(dr.ADMode.Forward)
        fwd = np.array(dr.grad(T))[..., 0]
        np.testing.assert_allclose(fwd, twist_matrix(e[:3], e[3:]), atol=1e-6)
    xi = dr.zeros(mi.Float, 6)
    dr.enable_grad(xi)
    T = P.se3_exp(dr.gather(mi.Vector3f, xi, 0), dr.gather(mi.Vector3f, xi, 1))
    # reverse: d (T[2,1] + 2 T[0,3]) / dξ = ([e_x]×)[2,1] e_ωx + 2 e_ρx = (1, 0, 0, 2, 0, 0)
    dr.backward(T[2, 1] + 2 * T[0, 3])
    np.testing.assert_allclose(dr.grad(xi).numpy(), [1, 0, 0, 2, 0, 0], atol=1e-6)


def test_so3_log_inverts_the_rotation():
    R = P.se3_exp_np(OMEGAS, RHOS)[:, :3, :3]
    np.testing.assert_allclose(P.so3_log_np(R), OMEGAS, atol=1e-9)


def test_umeyama_recovers_a_similarity_in_closed_form(rng):
    x = rng.normal(size=(20, 3))
    R = P.se3_exp_np([0.4, -1.1, 0.6], [0, 0, 0])[:3, :3]
    s, t = 1.7, np.array([0.3, -2.0, 5.0])
    y = s * x @ R.T + t
    s2, R2, t2 = P.umeyama(x, y)
    assert s2 == pytest.approx(s, abs=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)
    # a mirror image is not a rotation: the best rotation keeps det +1
    assert np.linalg.det(P.umeyama(x, x * [1, 1, -1])[1]) == pytest.approx(1.0)


def test_align_poses_undoes_a_global_similarity():
    ref = spherical_pose(np.arange(8) * 45.0, 10.0 + 5 * np.arange(8), 4.0)
    G = P.se3_exp_np([0.1, 0.2, -0.3], [0.5, -0.2, 0.1])
    moved = G @ ref
    moved[:, :3, 3] *= 1.3
    assert P.rotation_errors(moved, ref).min() > 5
    summary = P.pose_error_summary(moved, ref)
    assert summary["rot_max_deg"] < 1e-5 and summary["trans_max"] < 1e-9


def test_pose_similarity_recovers_a_similarity_in_closed_form(rng):
    """Poses moved by x -> s R x + t: the fit gives s, R and t back; without scale, s = 1."""
    ref = spherical_pose(rng.uniform(0, 360, 12), rng.uniform(5, 60, 12), 4.0)
    R = P.se3_exp_np([0.4, -1.1, 0.6], [0, 0, 0])[:3, :3]
    s, t = 1.7, np.array([0.3, -2.0, 5.0])
    s2, R2, t2 = P.pose_similarity(ref, P.apply_similarity(ref, s, R, t))
    assert s2 == pytest.approx(s, abs=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)
    assert P.pose_similarity(ref, P.apply_similarity(ref, s, R, t), with_scale=False)[0] == 1.0


def test_a_forward_facing_cluster_turned_together_is_aligned_by_its_orientations():
    """Cameras within 0.5 of a point, all looking down -z (a forward-facing capture), turned
    together by 3 degrees about their centroid, then each turned by 0.5 degrees and moved by
    0.1: the centres alone (umeyama) miss the common rotation by more than a degree (3.3), the
    orientations give it to 0.2 degrees (0.14; the frame a pose-refined run renders
    through)."""
    rng = np.random.default_rng(0)
    n = 20
    v = rng.normal(size=(n, 3))
    eye = 0.5 * v / np.linalg.norm(v, axis=1, keepdims=True) * rng.uniform(0, 1, (n, 1)) ** (1 / 3)
    given = np.tile(np.eye(4), (n, 1, 1))
    given[:, :3, 3] = eye
    G = P.se3_exp_np(np.radians(3.0) * np.array([0.6, 0.8, 0.0]), [0, 0, 0])
    moved = P.perturb_poses(G @ given, 0.5, 0.1, rng)      # 0.5 degrees, 0.1 units each

    def angle(R):
        return np.degrees(np.arccos(np.clip((np.trace(R @ G[:3, :3].T) - 1) / 2, -1, 1)))

    assert angle(P.umeyama(given[:, :3, 3], moved[:, :3, 3])[1]) > 1.0
    assert angle(P.pose_similarity(given, moved)[1]) < 0.2
    assert angle(P.field_frame(given, moved).R) < 0.2


def test_perturbed_poses_have_the_exact_noise_magnitudes(rng):
    ref = spherical_pose(np.arange(10) * 36.0, 30.0, 4.0)
    noisy = P.perturb_poses(ref, 2.0, 0.1, rng)
    np.testing.assert_allclose(P.rotation_errors(noisy, ref), 2.0, atol=1e-9)
    np.testing.assert_allclose(P.translation_errors(noisy, ref), 0.1, atol=1e-12)


def test_pivot_correction_turns_about_the_pivot():
    # a camera at (0, -4, 0) looking at the origin, pivot 4 units ahead: a quarter turn about
    # camera +Y (world +Z) moves it to (4, 0, 0), still looking at the origin; no pivot: stays
    c2w = spherical_pose(-90.0, 0.0, 4.0)
    p = P.scene_pivots(c2w[None], [0, 0, 0])[0]
    np.testing.assert_allclose(p, [0, 0, -4], atol=1e-12)
    out = P.apply_correction_np(c2w, [0, np.pi / 2, 0], [0, 0, 0], p)
    np.testing.assert_allclose(out, spherical_pose(0.0, 0.0, 4.0), atol=1e-12)
    same = P.apply_correction_np(c2w, [0, np.pi / 2, 0], [0, 0, 0])
    np.testing.assert_allclose(same[:3, 3], c2w[:3, 3], atol=1e-12)


@pytest.mark.parametrize("with_pivot", [False, True])
def test_corrected_camera_rays_match_numpy(with_pivot):
    K = Intrinsics.from_camera_angle_x(0.8, 12, 10)
    c2w = spherical_pose([10.0, 100.0, 230.0], [20.0, 35.0, 60.0], 4.0)
    w, r = OMEGAS[[2, 4, 5]], RHOS[[2, 4, 5]]
    pivot = P.scene_pivots(c2w, [0.1, 0.2, -0.3]) if with_pivot else None
    cams = P.corrected_cameras(CameraArrays.from_numpy(c2w, K),
                               mi.Vector3f(w.T.astype(np.float32)),
                               mi.Vector3f(r.T.astype(np.float32)),
                               None if pivot is None else mi.Vector3f(pivot.T.astype(np.float32)))
    from drnerf.camera import rays_for_pixels

    cam = np.array([0, 1, 2, 2, 1])
    px, py = np.array([0.5, 3.5, 11.5, 6.0, 2.25]), np.array([0.5, 9.5, 4.5, 5.0, 7.75])
    o, d = rays_for_pixels(cams, mi.UInt32(cam), mi.Float(px), mi.Float(py))
    o_ref, d_ref = rays_numpy(P.apply_correction_np(c2w, w, r, pivot)[cam], K, px, py)
    np.testing.assert_allclose(np.array(o).T, o_ref, atol=5e-6)
    np.testing.assert_allclose(np.array(d).T, d_ref, atol=2e-6)


# ------------------------------------------------------------------------------ files and CLI

def _transforms(folder, n=5):
    poses = spherical_pose(np.arange(n) * 72.0, 30.0, 4.0)
    meta = {"camera_angle_x": 0.7, "frames": [{"file_path": f"./train/r_{k}",
                                               "transform_matrix": c.tolist()}
                                              for k, c in enumerate(poses)]}
    (folder / "transforms_train.json").write_text(json.dumps(meta))
    return poses


def test_pose_noise_file_keeps_the_exact_poses_and_does_not_accumulate(tmp_path):
    exact = _transforms(tmp_path)
    first = tmp_path / "transforms_train.json"
    P.perturb_transforms_file(tmp_path, "train", 2.0, 0.1, seed=3)
    once = json.loads(first.read_text())
    P.perturb_transforms_file(tmp_path, "train", 2.0, 0.1, seed=3)
    twice = json.loads(first.read_text())
    assert once == twice and once["pose_noise"] == {"degrees": 2.0, "units": 0.1, "seed": 3}
    kept = json.loads((tmp_path / "transforms_train_exact.json").read_text())
    np.testing.assert_array_equal([f["transform_matrix"] for f in kept["frames"]], exact)
    noisy = np.array([f["transform_matrix"] for f in once["frames"]])
    np.testing.assert_allclose(P.rotation_errors(noisy, exact), 2.0, atol=1e-9)
    np.testing.assert_allclose(P.translation_errors(noisy, exact), 0.1, atol=1e-12)
    assert [f["file_path"] for f in once["frames"]] == [f["file_path"] for f in kept["frames"]]


@pytest.mark.parametrize("text", ["2", "a,b", "-1,0.1", "2,nan", "1,2,3"])
def test_bad_pose_noise_is_one_line_and_exit_2(text, tmp_path, capsys):
    assert main(["dataset", "scenes/analytic.xml", "--out", str(tmp_path / "d"),
                 "--pose-noise", text]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--pose-noise" in err[0]


@pytest.mark.parametrize("content, words", [
    ("not json", "not valid JSON"),
    ("[[1, 0, 0], [0, 1, 0], [0, 0, 1]]", "finite 4x4"),
    (json.dumps({"transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, float("nan")],
                                      [0, 0, 0, 1]]}), "finite 4x4"),
    (json.dumps([[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
     r"the 3x3 part of the matrix is not a rotation \(times one scale\)"),
    (json.dumps([[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
     r"the 3x3 part of the matrix is a mirror"),
    (json.dumps([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]), "not 0 0 0 1"),
])
def test_read_pose_file_rejects_bad_matrices(tmp_path, content, words):
    from drnerf.errors import UserError

    path = tmp_path / "pose.json"
    path.write_text(content)
    with pytest.raises(UserError, match=words):
        P.read_pose_file(path)


def test_read_pose_file_forms(tmp_path):
    c2w = spherical_pose(30.0, 20.0, 4.0)
    for i, content in enumerate([c2w.tolist(), {"transform_matrix": c2w.tolist()},
                                 {"camera_angle_x": 0.5,
                                  "frames": [{"transform_matrix": c2w.tolist()}]}]):
        path = tmp_path / f"p{i}.json"
        path.write_text(json.dumps(content))
        got, meta = P.read_pose_file(path)
        np.testing.assert_array_equal(got, c2w)
    assert meta["camera_angle_x"] == 0.5
    # a uniformly scaled pose renders the same rays: accepted with the scale taken out, as
    # in a dataset's frames
    scaled = c2w.copy()
    scaled[:3, :3] *= 2.5
    path = tmp_path / "scaled.json"
    path.write_text(json.dumps(scaled.tolist()))
    got, _ = P.read_pose_file(path)
    np.testing.assert_allclose(got, c2w, atol=1e-15)


# ------------------------------------------------------------------------------ derivatives

@pytest.fixture(scope="module")
def sphere_run(tmp_path_factory):
    """The analytic-sphere dataset of test_train and a tiny MLP field trained 40 steps on it."""
    from test_train import write_sphere_dataset

    from drnerf.train import TrainConfig, build_trainer

    root = write_sphere_dataset(tmp_path_factory.mktemp("sphere"), n_train=6, n_test=2,
                                size=12)
    run = root / "run"
    cfg = TrainConfig(field="tiny", iters=40, batch_rays=128, val_every=0, ckpt_every=0)
    trainer = build_trainer(root, run, cfg, progress=False)
    trainer.run()
    return root, run, trainer


def _directional(loss_fn, x0: np.ndarray, v: np.ndarray):
    """Reverse-mode <∇L, v>, forward-mode dL·v and the central difference of L along v."""
    x = mi.Float(x0.astype(np.float32))
    dr.enable_grad(x)
    loss = loss_fn(x)
    dr.backward(loss)
    rev = float(np.dot(dr.grad(x).numpy(), v))
    x = mi.Float(x0.astype(np.float32))
    dr.enable_grad(x)
    loss = loss_fn(x)
    dr.set_grad(x, mi.Float(v.astype(np.float32)))
    dr.enqueue(dr.ADMode.Forward, x)
    dr.traverse(dr.ADMode.Forward)
    fwd = float(dr.grad(loss).numpy().reshape(-1)[0])
    eps = 2e-3
    lp, lm = (float(loss_fn(mi.Float((x0 + s * eps * v).astype(np.float32))).numpy().reshape(-1)[0])
              for s in (1, -1))
    return rev, fwd, (lp - lm) / (2 * eps)


class BlobField:
    """A smooth analytic field (Field protocol): σ = 8 exp(-|x|² / 0.6), rgb = 0.5 + 0.4 sin(3x)
    per channel. Smooth everywhere, so central differences converge (a ReLU MLP has kinks)."""

    params: dict = {}
    config = None

    def load_params(self, params) -> None:
        """No parameters."""

    def density(self, points):
        return 8.0 * dr.exp(-dr.squared_norm(mi.Vector3f(points)) / 0.6)

    def __call__(self, points, dirs):
        p = mi.Vector3f(points)
        rgb = mi.Color3f(0.5 + 0.4 * dr.sin(3 * p.x), 0.5 + 0.4 * dr.sin(3 * p.y + 1),
                         0.5 + 0.4 * dr.sin(3 * p.z + 2))
        return self.density(points), rgb


@pytest.mark.parametrize("pivot", ["camera", "scene"])
def test_training_loss_derivative_wrt_pose_corrections_matches_finite_differences(sphere_run,
                                                                                    rng, pivot):
    from drnerf.model import Model
    from drnerf.samplers import StratifiedSampler
    from drnerf.train import mse_loss

    _, _, trainer = sphere_run
    n = trainer.batcher.n
    idx = dr.arange(mi.UInt32, n)
    model = Model(BlobField(), StratifiedSampler(32), trainer.model.bounds)
    reg = 0.05
    pv = (None if pivot == "camera" else
          mi.Vector3f(P.scene_pivots(trainer.data.train.c2w, [0, 0, 0]).T.astype(np.float32)))

    def loss_fn(x):       # x = (ω of every camera, ρ of every camera), width 6n
        w = dr.gather(mi.Vector3f, x, idx)
        r = dr.gather(mi.Vector3f, x, idx + n)
        cams = P.corrected_cameras(trainer.batcher.cams, w, r, pv)
        o, d, target, b = trainer.batcher.sample(7, 96, "white", 1.0, cams=cams)
        out = model.render_rays(o, d, 7, b)   # jittered
        return mse_loss(out["rgb"], target) + reg * dr.sum(x * x) / n

    x0 = rng.normal(size=6 * n) * 0.02
    for _ in range(2):
        v = rng.normal(size=6 * n)
        rev, fwd, fd = _directional(loss_fn, x0, v)
        assert abs(fwd - rev) <= 1e-4 * abs(rev) + 1e-7
        assert fd == pytest.approx(rev, rel=1e-2, abs=1e-5)
        assert abs(rev) > 1e-3       # the check is not a trivial 0 = 0


def test_pose_corrections_penalty_and_step(sphere_run):
    pc = P.PoseCorrections(2, lr=0.1, reg=0.5)
    pc.opt["poses/omega"] = mi.Float([0.1, 0.0, 0.0, 0.0, 0.2, 0.0])
    # 0.5 · (0.1² + 0.2²) / 2 = 0.0125
    assert float(pc.penalty().numpy()[0]) == pytest.approx(0.0125, rel=1e-6)
    dr.backward(pc.penalty())
    pc.step(0)                         # Adam's first step moves each nonzero entry by lr
    np.testing.assert_allclose(pc.numpy()[0].ravel(), [0.0, 0, 0, 0, 0.1, 0], atol=1e-6)
    arrays = pc.state_arrays()
    other = P.PoseCorrections(2, lr=0.1, reg=0.5)
    other.load_state(arrays)
    np.testing.assert_array_equal(other.numpy()[0], pc.numpy()[0])
    c2w = spherical_pose([0.0, 90.0], [10.0, 20.0], 4.0)
    np.testing.assert_allclose(pc.refined(c2w),
                               P.apply_correction_np(c2w, *pc.numpy()), atol=1e-12)


@pytest.mark.parametrize("pivot", [None, (0.0, 0.0, -3.0)])
def test_localisation_loss_derivative_wrt_sensor_transform_matches_finite_differences(
        rng, pivot):
    from drnerf.camera import mitsuba_sensor_dict
    from drnerf.bounds import SceneBounds
    from drnerf.integrator import nerf_integrator, register
    from drnerf.localize import sensor_to_world
    from drnerf.model import Model
    from drnerf.samplers import StratifiedSampler

    register()
    K = Intrinsics.from_camera_angle_x(0.7, 10, 8)
    c2w0 = spherical_pose(40.0, 25.0, 3.0)
    sensor = mitsuba_sensor_dict(c2w0, K, 1, sampler="stratified")
    sensor["sampler"]["jitter"] = False       # pixel centres: every pass sees the same rays
    model = Model(BlobField(), StratifiedSampler(48), SceneBounds(near=2.0, far=6.0),
                  bg=(1.0, 1.0, 1.0))
    scene = mi.load_dict({"type": "scene", "sensor": sensor,
                          "integrator": nerf_integrator(model, aovs="")})
    params = mi.traverse(scene)
    target = mi.TensorXf(rng.uniform(size=(8, 10, 3)).astype(np.float32))

    def loss_fn(x):
        params["sensor.to_world"] = sensor_to_world(c2w0, dr.gather(mi.Vector3f, x, 0),
                                                    dr.gather(mi.Vector3f, x, 1), pivot)
        params.update()
        img = mi.render(scene, params, spp=1, seed=0)
        return dr.mean(dr.square(img - target), axis=None)

    x0 = np.array([0.01, -0.02, 0.015, 0.05, -0.03, 0.02])
    for v in (np.array([1.0, 0, 0, 0, 0, 0]), np.array([0, 0, 0, 0, 0, 1.0]), rng.normal(size=6)):
        rev, fwd, fd = _directional(loss_fn, x0, v)
        assert fwd == pytest.approx(rev, rel=1e-3, abs=1e-7)
        assert fd == pytest.approx(rev, rel=3e-2, abs=1e-5)
        assert abs(rev) > 1e-3


# ------------------------------------------------------------------------------ train --pose-refine

def _train_args(data, out, *extra):
    return ["train", str(data), "--out", str(out), "--config", "tiny", "--batch-rays", "64",
            "--val-every", "0", "--ckpt-every", "0", "--no-progress", *extra]


def test_pose_refine_resume_repeats_the_uninterrupted_run(sphere_run, tmp_path):
    from drnerf.train import TrainConfig, build_trainer

    root, _, _ = sphere_run
    cfg = TrainConfig(field="tiny", iters=6, batch_rays=64, val_every=0, ckpt_every=0,
                      pose_refine=True, pose_warmup=2, pose_lr=0.01)
    assert build_trainer(root, tmp_path / "a", cfg, progress=False).run()["status"] == "done"
    assert build_trainer(root, tmp_path / "b", cfg, progress=False).run(max_steps=3)["status"] \
        == "paused"
    assert build_trainer(root, tmp_path / "b", resume=True, progress=False).run()["step"] == 6
    za, zb = (np.load(tmp_path / r / "checkpoint.npz") for r in "ab")
    for key in ("poses/omega", "poses/rho"):
        np.testing.assert_allclose(za[key], zb[key], rtol=1e-5, atol=1e-7)
        assert np.abs(za[key]).max() > 1e-3          # the corrections moved
    refined = json.loads((tmp_path / "a" / "transforms_train_refined.json").read_text())
    given = json.loads((root / "transforms_train.json").read_text())
    assert [f["file_path"] for f in refined["frames"]] == [f["file_path"] for f in given["frames"]]
    c2w = np.array([f["transform_matrix"] for f in given["frames"]])
    raw = P.apply_correction_np(c2w, za["poses/omega"].reshape(-1, 3),
                                za["poses/rho"].reshape(-1, 3),
                                P.scene_pivots(c2w, [0, 0, 0]))    # no box: the origin
    expect = P.field_frame(c2w, raw).inverse().poses(raw)         # in the dataset's frame
    np.testing.assert_allclose([f["transform_matrix"] for f in refined["frames"]], expect,
                               atol=1e-6)


def _nerfstudio_copy(root, dst):
    meta = json.loads((root / "transforms_train.json").read_text())
    K = Intrinsics.from_camera_angle_x(meta["camera_angle_x"], 12, 12)
    dst.mkdir()
    frames = []
    for f in meta["frames"]:
        name = f["file_path"].split("/")[-1] + ".png"
        (dst / name).write_bytes((root / "train" / name).read_bytes())
        frames.append({"file_path": name, "transform_matrix": f["transform_matrix"]})
    (dst / "transforms.json").write_text(json.dumps(
        {"fl_x": K.fx, "fl_y": K.fy, "cx": K.cx, "cy": K.cy, "w": 12, "h": 12, "frames": frames}))
    return dst


@pytest.mark.parametrize("extra, words", [
    (("--pose-lr", "0.01"), "only apply with --pose-refine"),
    (("--pose-refine", "--pose-lr", "0"), "pose-lr must be > 0"),
    (("--pose-refine", "--pose-reg", "-1"), "pose-reg must be >= 0"),
    (("--pose-lr-final", "0.5"), "only apply with --pose-refine"),
    (("--pose-refine", "--pose-lr-final", "2"), "pose-lr-final must be in (0, 1]"),
])
def test_bad_pose_refine_config_is_one_line_and_exit_2(sphere_run, tmp_path, capsys, extra, words):
    root, _, _ = sphere_run
    assert main(_train_args(root, tmp_path / "run", "--iters", "2", *extra)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0]
    assert not (tmp_path / "run").exists()          # refused before the run folder exists


def test_pose_refine_on_a_nerfstudio_capture_names_its_frames(sphere_run, tmp_path):
    """A nerfstudio capture (one transforms.json, no Blender split files) refines its poses
    too: RUN/transforms_train_refined.json holds one frame per training view, by the name
    its transforms.json gives it, with the checkpoint's corrections less the common motion;
    eval --align-poses takes the capture's whole transforms.json (its test frames too) as
    the reference."""
    root, _, _ = sphere_run
    ns = _nerfstudio_copy(root, tmp_path / "ns")
    assert main(_train_args(ns, tmp_path / "run", "--iters", "6", "--pose-refine",
                            "--pose-warmup", "2", "--pose-lr", "0.01")) == 0
    assert "look one way" not in (tmp_path / "run" / "train.log").read_text()   # a ring
    meta = json.loads((ns / "transforms.json").read_text())
    train = [f for k, f in enumerate(meta["frames"]) if k % 8]       # every 8th is test
    given = np.array([f["transform_matrix"] for f in train])
    written = json.loads((tmp_path / "run" / "transforms_train_refined.json").read_text())
    assert written["format"] == P.REFINED_POSES_FORMAT
    assert [f["file_path"] for f in written["frames"]] == [f["file_path"] for f in train]
    z = np.load(tmp_path / "run" / "checkpoint.npz")
    raw = P.apply_correction_np(given, z["poses/omega"].reshape(-1, 3),
                                z["poses/rho"].reshape(-1, 3), P.scene_pivots(given, [0, 0, 0]))
    np.testing.assert_allclose([f["transform_matrix"] for f in written["frames"]],
                               P.field_frame(given, raw).inverse().poses(raw), atol=1e-6)
    assert main(["eval", str(tmp_path / "run"), "--align-poses", str(ns / "transforms.json")]) == 0
    aligned = json.loads((tmp_path / "run" / "eval_test_aligned.json").read_text())
    assert aligned["poses"] == "aligned" and aligned["similarity"]["scale"] == pytest.approx(
        1.0, abs=1e-9)                # the written poses keep the given frame


def test_frames_match_by_path_without_dot_or_extension(tmp_path, capsys):
    """A reference and the refined poses name one frame './train/r_0', 'train/r_0.png' or
    'train/r_0'; the reference may hold more frames; one it lacks is a UserError naming it."""
    assert P.frame_key("./train/r_0") == P.frame_key("train/r_0.png") == "train/r_0"
    assert P.frame_key("images/a.JPG") == P.frame_key("images/./a") == "images/a"
    assert P.frame_key("images/a.b") == "images/a.b"        # not an image extension
    run = tmp_path / "run"
    run.mkdir()
    c2w = np.stack([np.eye(4)] * 3)
    c2w[:, :3, 3] = [[0, 0, 4], [4, 0, 0], [0, 4, 0]]
    (run / "transforms_train_refined.json").write_text(json.dumps({"frames": [
        {"file_path": f"./train/r_{k}", "transform_matrix": c2w[k].tolist()} for k in range(3)]}))
    moved = c2w.copy()
    moved[:, :3, 3] += [1.0, 2.0, 3.0]
    ref = tmp_path / "ref.json"
    ref.write_text(json.dumps({"frames": [
        {"file_path": f"train/r_{k}.png", "transform_matrix": moved[k].tolist()}
        for k in range(3)] + [{"file_path": "test/r_0.png", "transform_matrix": np.eye(4).tolist()}]}))
    sim = P.refined_frame_similarity(run, ref)
    np.testing.assert_allclose(sim.t, [-1.0, -2.0, -3.0], atol=1e-12)
    assert sim.s == pytest.approx(1.0, abs=1e-12)
    ref.write_text(json.dumps({"frames": [
        {"file_path": f"train/r_{k}.png", "transform_matrix": moved[k].tolist()} for k in (0, 2)]}))
    with pytest.raises(UserError, match="lack 1 of the run's 3 training frames.*'train/r_1'"):
        P.refined_frame_similarity(run, ref)


# ------------------------------------------------------------------------------ localize CLI

def _pose_file(path, c2w, **extra):
    path.write_text(json.dumps({**extra, "frames": [{"transform_matrix": np.asarray(c2w).tolist()}]}))
    return str(path)


def test_localize_finds_the_camera_of_the_image_in_the_dataset_one_split_at_a_time(
        tmp_path, monkeypatch):
    """Without intrinsics in --init, localize takes the dataset's camera: the view of the
    image's name, else the first of the image's size, else the first scaled to it. Splits
    are read one at a time and the search stops at the first match (a published dataset's
    800x800 images would otherwise all be in memory at once)."""
    import sys

    import drnerf.loaders as L
    from drnerf.localize import _dataset_intrinsics

    sys.path.insert(0, str(Path(__file__).parent))
    import viewer_data

    data = tmp_path / "data"
    viewer_data.make_dataset(data)
    meta = json.loads((data / "transforms_test.json").read_text())
    meta["camera_angle_x"] = 0.5
    meta["frames"][2]["file_path"] = "./test/special"
    (data / "test" / "r_2.png").rename(data / "test" / "special.png")
    (data / "transforms_test.json").write_text(json.dumps(meta))
    loaded, load = [], L.load_dataset
    monkeypatch.setattr(L, "load_dataset", lambda d, split, **kw: loaded.append(split) or
                        load(d, split, **kw))

    def find(w, h, name):
        loaded.clear()
        return _dataset_intrinsics(data, w, h, 1, name), list(loaded)

    fx = lambda angle, w: 0.5 * w / np.tan(0.5 * angle)
    K, read = find(16, 12, "elsewhere/special.png")
    assert K.fx == pytest.approx(fx(0.5, 16)) and read == ["train", "val", "test"]
    K, read = find(16, 12, None)
    assert K.fx == pytest.approx(fx(0.8, 16)) and read == ["train"]
    K, read = find(16, 12, "r_1.png")
    assert K.fx == pytest.approx(fx(0.8, 16)) and read == ["train"]
    K, read = find(32, 24, None)
    assert (K.width, K.height, K.fx) == (32, 24, pytest.approx(fx(0.8, 32)))
    with pytest.raises(UserError, match=r"the image is 16x16.*no camera of that size or aspect "
                                        r"\(16x12\)"):
        find(16, 16, None)


def test_lm_refuses_a_nan_jacobian_in_one_line_instead_of_standing_still():
    """A render whose derivatives are NaN at the pose: every trial step would be NaN and
    rejected, and the search would report the initial pose as found. It is one clear error
    naming the other method instead; a finite Jacobian steps as before."""
    from drnerf.localize import _lm_level

    class Problem:
        def __init__(self, J):
            self.J = J

        def gradient(self, c2w):
            return 1.0, np.ones(6)

        def jacobian(self, c2w):
            return self.J

        def pivot_fn(self, c2w):
            return None

    J = np.ones((10, 6))
    J[3, 2] = np.nan
    opts = {"deadline": None, "refresh": 2}
    with pytest.raises(UserError, match="NaN or infinite derivatives.*--method adam"):
        _lm_level(Problem(J), np.eye(4), 3, 1.0, opts)


def test_localize_takes_per_frame_intrinsics_of_the_dataset(tmp_path):
    """A training split whose cameras are given per frame (drnerf's views around a scene's
    sensors write them so), none at its top level: the camera comes from the dataset's
    view of the image's size, not an error about the top level."""
    import sys

    from drnerf.localize import intrinsics_for

    sys.path.insert(0, str(Path(__file__).parent))
    import viewer_data

    data = tmp_path / "data"
    viewer_data.make_dataset(data)
    meta = json.loads((data / "transforms_train.json").read_text())
    angle = meta.pop("camera_angle_x")
    for k, f in enumerate(meta["frames"]):
        f["fl_x"] = f["fl_y"] = 20.0 + k                  # per frame, each its own
        f["cx"], f["cy"], f["w"], f["h"] = 8.0, 6.0, 16, 12
    (data / "transforms_train.json").write_text(json.dumps(meta))
    K = intrinsics_for({}, data, 16, 12, image_name="r_1.png")
    assert (K.fx, K.width, K.height) == (pytest.approx(21.0), 16, 12)    # the frame of r_1
    K = intrinsics_for({}, data, 16, 12)
    assert K.fx == pytest.approx(20.0)                   # the first of that size
    # one camera at the top level (a Blender split) is still read from there
    meta["camera_angle_x"] = angle
    for f in meta["frames"]:
        for key in ("fl_x", "fl_y", "cx", "cy", "w", "h"):
            f.pop(key)
    (data / "transforms_train.json").write_text(json.dumps(meta))
    K = intrinsics_for({}, data, 16, 12)
    assert K.fx == pytest.approx(0.5 * 16 / np.tan(0.5 * angle))


@pytest.mark.parametrize("method", ["lm", "adam"])
def test_localize_cli_writes_a_pose_and_reports_errors(sphere_run, tmp_path, capsys, method):
    root, run, _ = sphere_run
    meta = json.loads((root / "transforms_test.json").read_text())
    gt = np.array(meta["frames"][0]["transform_matrix"])
    init = P.perturb_poses(gt, 3.0, 0.1, np.random.default_rng(0))[0]
    out = tmp_path / "pose.json"
    assert main(["localize", str(run), str(root / "test" / "r_0.png"),
                 "--init", _pose_file(tmp_path / "init.json", init),
                 "--gt", _pose_file(tmp_path / "gt.json", gt), "--iters", "3",
                 "--method", method, "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "error vs --gt: rotation 3.000 ->" in text and "translation 0.1000 ->" in text
    if method == "lm":
        assert "levels, coarse to fine (a level's loss is on its own downscaled, blurred " \
               "image): 1/" in text
    saved = json.loads(out.read_text())
    c2w, _ = P.read_pose_file(out)
    # Adam runs every iteration; LM may stop a level early (no smaller loss in 5 tries)
    n = len(saved["localize"]["loss"])
    assert (n == 3 if method == "adam" else 1 <= n <= 3) and saved["w"] == 12
    assert saved["localize"]["method"] == method
    assert saved["localize"]["errors"]["rot_deg"] == pytest.approx(
        float(P.rotation_errors(c2w, gt)[0]), abs=1e-4)
    # how far the result moved from the initial pose; the initial pose's own error, before
    assert saved["localize"]["moved_from_init"]["rot_deg"] == pytest.approx(
        float(P.rotation_errors(c2w, init)[0]), abs=1e-4)
    assert saved["localize"]["errors_before"]["rot_deg"] == pytest.approx(3.0, abs=1e-6)
    # camera_angle_x from the run's dataset (the init file has none): 0.7 rad
    assert saved["camera_angle_x"] == pytest.approx(0.7)


@pytest.mark.parametrize("case, words", [
    ("not4x4", "finite 4x4"), ("nan", "finite 4x4"), ("size", "intrinsics are for 16x16"),
    ("iters", "--iters must be >= 1"), ("gt", "finite 4x4"),
    ("max_time", "--max-time must be > 0"),
    ("lr_with_lm", "--lr sets Adam's learning rate"),
    ("max_time_with_adam", "--max-time applies with --method lm only"),
    ("out_folder", "it is a folder"), ("out_nowhere", "does not exist"),
    ("out_image", "must end in .json"), ("out_init", "is the input --init"),
    ("out_checkpoint", "is a file of the run or of its dataset"),
    ("out_transforms", "is a file of the run or of its dataset"),
])
def test_localize_bad_input_is_one_line_and_exit_2(sphere_run, tmp_path, capsys, case, words):
    root, run, _ = sphere_run
    good = spherical_pose(10.0, 20.0, 3.0)
    bad = good.copy()
    bad[0, 3] = np.nan
    init = {"not4x4": good[:3], "nan": bad}.get(case, good)
    extra = {"w": 16, "h": 16, "camera_angle_x": 0.7} if case == "size" else {}
    args = ["localize", str(run), str(root / "test" / "r_0.png"),
            "--init", _pose_file(tmp_path / "init.json", init, **extra), "--iters",
            "0" if case == "iters" else "2"]
    if case == "gt":
        args += ["--gt", _pose_file(tmp_path / "gt.json", good[:2])]
    if case == "max_time":
        args += ["--max-time", "0"]
    args += {"lr_with_lm": ["--lr", "0.01"],
             "max_time_with_adam": ["--method", "adam", "--max-time", "5"],
             "out_folder": ["--out", str(tmp_path)],       # refused before the optimisation
             "out_nowhere": ["--out", str(tmp_path / "no" / "pose.json")],
             "out_image": ["--out", str(root / "test" / "r_0.png")],
             "out_init": ["--out", str(tmp_path / "init.json")],
             "out_checkpoint": ["--out", str(run / "checkpoint.json")],
             "out_transforms": ["--out", str(root / "transforms_test.json")]}.get(case, [])
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0]


def test_localize_target_is_read_in_the_runs_colour_space(tmp_path):
    """An EXR (linear) target for an sRGB run is encoded to sRGB, a PNG (sRGB) for a linear
    run decoded to linear, each then composited over the background; an image in the run's
    own space is used as it is."""
    from drnerf.camera import Intrinsics
    from drnerf.io import linear_to_srgb, srgb_to_linear, write_exr, write_png
    from drnerf.localize import load_target

    K = Intrinsics.from_camera_angle_x(0.7, 4, 3)
    rgb = np.linspace(0.05, 0.95, 36, dtype=np.float32).reshape(3, 4, 3)
    a = np.ones((3, 4, 1), np.float32)
    a[0, 0] = 0.0
    write_exr(tmp_path / "t.exr", {"R": rgb[..., 0] * a[..., 0], "G": rgb[..., 1] * a[..., 0],
                                   "B": rgb[..., 2] * a[..., 0], "A": a[..., 0]}, half=False)
    write_png(tmp_path / "t.png", np.concatenate([rgb, a], -1))
    bg = (1.0, 1.0, 1.0)
    over = lambda c: c * a + (1 - a)                                     # noqa: E731
    png_rgb = load_target(tmp_path / "t.png", K, bg, "srgb")
    assert np.abs(png_rgb - over(np.round(rgb * 255) / 255)).max() < 1e-6
    np.testing.assert_allclose(load_target(tmp_path / "t.exr", K, bg, "srgb"),
                               over(linear_to_srgb(rgb)), atol=1e-5)
    np.testing.assert_allclose(load_target(tmp_path / "t.exr", K, bg, "linear"), over(rgb),
                               atol=1e-6)
    np.testing.assert_allclose(load_target(tmp_path / "t.png", K, bg, "linear"),
                               over(srgb_to_linear(np.round(rgb * 255) / 255)), atol=1e-6)


# ------------------------------------------------------------------------------ coarse-to-fine

def test_c2f_level_weights_hand_worked():
    # L = 4, 30 steps: α = 1 + 3 step / 30
    np.testing.assert_allclose(P.c2f_level_weights(0, 4, 30), [1, 0, 0, 0])
    np.testing.assert_allclose(P.c2f_level_weights(10, 4, 30), [1, 1, 0, 0], atol=1e-7)
    # step 15: α = 2.5, level 2 at (1 - cos(π/2)) / 2 = 0.5
    np.testing.assert_allclose(P.c2f_level_weights(15, 4, 30), [1, 1, 0.5, 0], atol=1e-7)
    np.testing.assert_allclose(P.c2f_level_weights(99, 4, 30), [1, 1, 1, 1])


def test_level_weights_scale_the_hash_features():
    from drnerf.hashgrid import HashGridConfig, HashGridField

    field = HashGridField(HashGridConfig(n_levels=3, log2_table_size=10, finest_resolution=64))
    p = mi.Point3f(mi.Float([0.1, -0.4]), mi.Float([0.3, 0.2]), mi.Float([-0.7, 0.5]))
    full = [np.array(v) for v in field._features(p)[0]]
    field.level_weights = mi.Float([1.0, 0.25, 0.0])
    part = [np.array(v) for v in field._features(p)[0]]
    for i, (a, b) in enumerate(zip(full, part)):         # F = 2 features per level
        np.testing.assert_allclose(b, a * [1.0, 0.25, 0.0][i // 2], rtol=1e-6)
    assert np.abs(full[2]).max() > 0


def test_pose_c2f_needs_a_hash_grid_field(sphere_run, tmp_path, capsys):
    root, _, _ = sphere_run
    assert main(_train_args(root, tmp_path / "run", "--iters", "2", "--pose-refine",
                            "--pose-c2f", "10")) == 2
    assert "needs a hash-grid field" in capsys.readouterr().err


def test_sensor_to_world_is_the_corrected_pose_in_mitsuba_axes():
    from drnerf.camera import gl_to_mitsuba
    from drnerf.localize import sensor_to_world

    c2w = spherical_pose(30.0, 20.0, 4.0)
    w, r, p = OMEGAS[4], RHOS[4], np.array([0.0, 0.0, -4.0])
    T = sensor_to_world(c2w, mi.Vector3f(*map(float, w)), mi.Vector3f(*map(float, r)), p)
    np.testing.assert_allclose(np.array(T.matrix)[..., 0],
                               gl_to_mitsuba(P.apply_correction_np(c2w, w, r, p)), atol=5e-6)


def test_localize_pyramid_levels(rng):
    from drnerf.localize import pyramid_levels

    K = Intrinsics.from_camera_angle_x(0.7, 100, 60)
    img = rng.uniform(size=(60, 100, 3)).astype(np.float32)
    levels = pyramid_levels(K, img, 10)
    assert [(n, k.width, k.height) for n, k, _ in levels] == [(4, 25, 15), (4, 50, 30),
                                                              (2, 100, 60)]
    np.testing.assert_allclose(levels[0][2][1, 2], img[4:8, 8:12].mean((0, 1)), rtol=1e-5)
    assert levels[0][1].fx == pytest.approx(K.fx / 4)
    # 36 px: 36 / 4 = 9 and 36 / 2 = 18 pixels are fine; 28 px: no factor-4 level (28/4 = 7 < 8)
    K = Intrinsics.from_camera_angle_x(0.7, 28, 28)
    levels = pyramid_levels(K, img[:28, :28], 10)
    assert [(n, k.width) for n, k, _ in levels] == [(8, 14), (2, 28)]


def test_lm_levels_share_the_iterations_and_carry_a_dropped_level(rng):
    from drnerf.localize import LM_LEVELS, lm_levels

    K = Intrinsics.from_camera_angle_x(0.7, 32, 32)
    img = rng.uniform(size=(32, 32, 3)).astype(np.float32)
    # LM_LEVELS: (factor, spp, sigma, fraction, lambda0); 40 iterations at 50 / 25 / 25 %
    plan = lm_levels(K, img, 40)
    assert [(n, k.width, spp, sig, lam) for n, k, spp, sig, lam, _ in plan] == [
        (20, 8, 4, 1.5, 1.0), (10, 32, 1, 1.0, 0.01), (10, 32, 1, 0.0, 0.01)]
    np.testing.assert_allclose(plan[0][5][0, 0], img[:4, :4].mean((0, 1)), rtol=1e-5)
    assert plan[1][5] is img
    # 30 px is not divisible by 4: the coarse level's 20 iterations go to the next level
    K = Intrinsics.from_camera_angle_x(0.7, 30, 30)
    plan = lm_levels(K, img[:30, :30], 40, LM_LEVELS)
    assert [(n, k.width, sig) for n, k, _, sig, _, _ in plan] == [(30, 30, 1.0), (10, 30, 0.0)]


# ------------------------------------------------------------------------------ Levenberg-Marquardt

def test_lm_step_solves_a_quadratic_exactly_and_damps_towards_scaled_gradient(rng):
    from drnerf.localize import lm_step

    J = rng.normal(size=(40, 6)) * [1, 2, 3, 0.1, 0.2, 5]
    r0 = rng.normal(size=40)
    JtJ, g = J.T @ J, J.T @ r0
    # λ = 0: the minimiser of |r0 + J δ|², i.e. least squares of J δ = -r0
    np.testing.assert_allclose(lm_step(JtJ, g, 0.0), np.linalg.lstsq(J, -r0, rcond=None)[0],
                               rtol=1e-9, atol=1e-12)
    # large λ: -g / (λ diag(JᵀJ)) to first order in 1/λ
    lam = 1e7
    np.testing.assert_allclose(lm_step(JtJ, g, lam), -g / (lam * np.diag(JtJ)), rtol=1e-5)
    # hand-worked 2 x 2 (zero-padded to 6): A = diag(2, 8), g = (2, 4), λ = 1: δ = -(1, 0.25)
    A = np.diag([2.0, 8.0, 1, 1, 1, 1])
    np.testing.assert_allclose(lm_step(A, [2.0, 4.0, 0, 0, 0, 0], 1.0)[:2], [-0.5, -0.25])


def test_clip_step_keeps_the_direction_within_the_trust_region():
    from drnerf.localize import clip_step

    d = np.array([0.3, 0.0, 0.4, 0.0, 0.02, 0.0])        # |ω| = 0.5, |ρ| = 0.02
    np.testing.assert_allclose(clip_step(d, 0.1, 1.0), d / 5)      # rotation bound: / 5
    np.testing.assert_allclose(clip_step(d, 1.0, 0.01), d / 2)     # translation bound: / 2
    np.testing.assert_allclose(clip_step(d, 1.0, 1.0), d)          # inside: unchanged


def test_gaussian_blur_matches_scipy(rng):
    import scipy.ndimage as nd

    from drnerf.localize import gaussian_blur, gaussian_taps

    # σ = 0.5, R = 2: (e^-8, e^-2, 1, e^-2, e^-8) / 1.271341
    np.testing.assert_allclose(gaussian_taps(0.5), [0.000264, 0.106451, 0.786570, 0.106451,
                                                    0.000264], atol=1e-6)
    img = rng.uniform(size=(7, 9, 3)).astype(np.float32)
    for sigma in (0.7, 1.5):
        got = gaussian_blur(mi.TensorXf(img), sigma).numpy()
        # float64 reference: the separable correlation with the (hand-checked) taps
        w = gaussian_taps(sigma)
        ref = nd.correlate1d(nd.correlate1d(img.astype(np.float64), w, axis=1, mode="nearest"),
                             w, axis=0, mode="nearest")
        np.testing.assert_allclose(got, ref, atol=2e-6)
    np.testing.assert_array_equal(gaussian_blur(mi.TensorXf(img), 0.0).numpy(), img)


def _blob_problem(rng, c2w0, sigma=1.0):
    """A level problem on the BlobField scene (10x8 film, 1 spp at pixel centres) whose
    target is rendered at ``c2w0`` moved by a small known correction."""
    from drnerf.bounds import SceneBounds
    from drnerf.integrator import register
    from drnerf.localize import level_scene, nerf_integrator_of
    from drnerf.model import Model
    from drnerf.samplers import StratifiedSampler

    register()
    K = Intrinsics.from_camera_angle_x(0.7, 10, 8)
    model = Model(BlobField(), StratifiedSampler(48), SceneBounds(near=2.0, far=6.0),
                  bg=(1.0, 1.0, 1.0))
    integ = nerf_integrator_of(model)
    scene, params = level_scene(integ, c2w0, K, 1)
    params["sensor.to_world"] = mi.ScalarTransform4f(
        __import__("drnerf.camera", fromlist=["x"]).gl_to_mitsuba(c2w0).tolist())
    params.update()
    target = mi.render(scene, params, seed=0).numpy()
    return model, K, integ, target


def test_lm_jacobian_and_gradient_match_central_differences(rng):
    from drnerf.localize import _LevelProblem

    c2w0 = spherical_pose(40.0, 25.0, 3.0)
    _, K, integ, target = _blob_problem(rng, c2w0)
    target = target + rng.uniform(-0.05, 0.05, size=target.shape).astype(np.float32)
    prob = _LevelProblem(integ, c2w0, K, 1, 1.0, target, lambda c: None)
    c2w = P.apply_correction_np(c2w0, [0.01, -0.02, 0.015], [0.05, -0.03, 0.02])
    J = prob.jacobian(c2w)                                  # forward mode, (10·8·3, 6)
    eps = 2e-3
    for k in range(6):
        e = np.zeros(6)
        e[k] = eps
        Ip, Im = (prob._render(P.apply_correction_np(c2w, s * e[:3], s * e[3:]),
                               dr.zeros(mi.Float, 6))[0].numpy().reshape(-1) for s in (1, -1))
        fd = (Ip.astype(np.float64) - Im) / (2 * eps)
        assert np.linalg.norm(J[:, k] - fd) <= 2e-2 * np.linalg.norm(fd)
        assert np.linalg.norm(fd) > 1e-2
    # the reverse-mode gradient of L = mean r² is 2 Jᵀ r / N
    L, g = prob.gradient(c2w)
    img = prob._render(c2w, dr.zeros(mi.Float, 6))[0].numpy().reshape(-1).astype(np.float64)
    r = img - prob.ref.numpy().reshape(-1)
    assert L == pytest.approx(np.mean(r ** 2), rel=1e-5)
    np.testing.assert_allclose(g, 2 * J.T @ r / r.size, rtol=1e-3, atol=1e-6)


def test_localize_lm_recovers_a_perturbed_pose(rng):
    from drnerf.localize import localize_lm

    gt = spherical_pose(40.0, 25.0, 3.0)
    model, K, _, target = _blob_problem(rng, gt)
    init = P.perturb_poses(gt, 2.0, 0.05, np.random.default_rng(3))[0]
    res = localize_lm(model, target, init, K, iters=20,
                      levels=((1, 1, 1.0, 0.5, 1.0), (1, 1, 0.0, 0.5, 0.1)))
    assert res["loss"][-1] < 1e-3 * res["loss"][0]
    assert P.rotation_errors(res["c2w"], gt)[0] < 0.05
    assert P.translation_errors(res["c2w"], gt)[0] < 2e-3


def test_localize_lm_trust_region_follows_the_scene_distance(rng, monkeypatch):
    """The LM step's translation limit is 0.025 x the distance from the initial camera to the
    scene box's centre (0.1 at NeRF-synthetic's 4 units), so a scene in other units is
    searched alike; an explicit max_trans is kept."""
    import drnerf.localize as L

    gt = spherical_pose(40.0, 25.0, 3.0)
    model, K, _, target = _blob_problem(rng, gt)
    init = P.perturb_poses(gt, 2.0, 0.05, np.random.default_rng(3))[0]
    seen = []
    clip = L.clip_step
    monkeypatch.setattr(L, "clip_step", lambda d, r, t: seen.append(t) or clip(d, r, t))
    levels = ((1, 1, 0.0, 0.5, 0.1),)
    L.localize_lm(model, target, init, K, iters=2, levels=levels)
    D = np.linalg.norm(init[:3, 3] - np.mean(model.aabb, axis=0))
    assert L.scene_distance(model, init) == pytest.approx(D, rel=1e-12)
    assert seen and all(t == pytest.approx(0.025 * D, rel=1e-12) for t in seen)
    seen.clear()
    L.localize_lm(model, target, init, K, iters=2, levels=levels, max_trans=0.3)
    assert set(seen) == {0.3}


@pytest.mark.parametrize("method", ["lm", "adam"])
def test_localize_searches_a_scene_in_other_units_alike(rng, method):
    """The same field seen in a world 1000 times as large (a model frame of scale 1/1000:
    millimetres for metres), searched from the same camera scaled alike: both optimisers
    take the same steps, so the found pose is the unit-world one scaled (its rotation equal,
    its centre 1000 times as far), because their translation steps follow the camera's
    distance from the scene."""
    from drnerf.localize import localize

    gt = spherical_pose(40.0, 25.0, 3.0)
    model, K, _, target = _blob_problem(rng, gt)
    init = P.perturb_poses(gt, 2.0, 0.05, np.random.default_rng(3))[0]
    k = 1000.0
    big = model.replace()
    big.frame = P.Similarity(1.0 / k, np.eye(3), np.zeros(3))
    scaled = init.copy()
    scaled[:3, 3] *= k
    kw = ({"levels": ((1, 1, 1.0, 0.5, 1.0), (1, 1, 0.0, 0.5, 0.1))} if method == "lm"
          else {"pyramid": ((1, 1.0),)})
    small = localize(model, target, init, K, iters=8, method=method, **kw)["c2w"]
    large = localize(big, target, scaled, K, iters=8, method=method, **kw)["c2w"]
    assert P.rotation_errors(small, init)[0] > 0.05                # it moved
    np.testing.assert_allclose(large[:3, :3], small[:3, :3], atol=2e-4)
    np.testing.assert_allclose(large[:3, 3] / k, small[:3, 3], atol=2e-4)


@pytest.mark.parametrize("fmt", ["llff", "colmap"])
def test_bench_poses_perturb_moves_the_training_poses_of_a_capture_exactly(tmp_path, fmt):
    """scripts/bench_poses.py perturb on an LLFF and a COLMAP capture: the loaded training
    poses are each turned by exactly 1.5° and moved by exactly 0.04 from the exact ones
    (files' frame, written to exact_train.json by view name), the held-out test poses and the
    images are unchanged."""
    from script_module import load_script
    from test_colmap import forward_c2w, write_capture
    from test_loaders import write_llff

    from drnerf.loaders import load_dataset

    rng = np.random.default_rng(4)
    c2w = forward_c2w(10, rng)
    src = tmp_path / "cap"
    if fmt == "llff":
        write_llff(src, rng, c2w)
    else:
        write_capture(src, rng, c2w)
    import sys
    argv, sys.argv = sys.argv, ["bench_poses.py", "perturb", str(src), str(tmp_path / "noisy"),
                                "--deg", "1.5", "--units", "0.04"]
    try:
        load_script("bench_poses").main()
    finally:
        sys.argv = argv
    noisy = tmp_path / "noisy"
    exact = load_dataset(src, "train")
    given = load_dataset(noisy, "train")
    assert given.names == exact.names
    W, Wn = exact.world_from_file, given.world_from_file
    files_exact = np.linalg.inv(W) @ exact.c2w
    files_noisy = np.linalg.inv(Wn) @ given.c2w
    np.testing.assert_allclose(P.rotation_errors(files_noisy, files_exact), 1.5, atol=1e-6)
    np.testing.assert_allclose(P.translation_errors(files_noisy, files_exact), 0.04, atol=1e-6)
    ref = P.frame_poses(noisy / "exact_train.json", "exact")
    np.testing.assert_allclose([ref[P.frame_key(n)] for n in exact.names], files_exact,
                               atol=1e-9)
    t0, t1 = load_dataset(src, "test"), load_dataset(noisy, "test")
    np.testing.assert_allclose(np.linalg.inv(t1.world_from_file) @ t1.c2w,
                               np.linalg.inv(t0.world_from_file) @ t0.c2w, atol=1e-6)
    np.testing.assert_array_equal(t1.images, t0.images)


def test_a_wide_field_refuses_an_image_its_derivatives_cannot_hold():
    """check_memory: the classic field (256 wide, 192 samples per ray) on a 100x100 image
    needs 10^4 * 192 * 256 * 100 bytes (45.8 GiB): refused in one line naming both sizes and
    the largest square image whose derivatives fit three quarters of 8 GiB (36 px); 16x16
    fits; a field without a width (the hash grid) is never refused."""
    from types import SimpleNamespace

    from drnerf.errors import UserError
    from drnerf.field import CLASSIC
    from drnerf.localize import check_memory

    from drnerf.bounds import SceneBounds
    from drnerf.model import Model

    def model(config, samples):       # check_memory reads the field's config and sampler only
        return Model(SimpleNamespace(config=config), SimpleNamespace(samples_per_ray=samples),
                     SceneBounds(2.0, 6.0))

    wide = model(CLASSIC, 192)
    with pytest.raises(UserError) as err:
        check_memory(wide, 100, 100, memory=8 << 30)
    msg = str(err.value)
    assert "a 100x100 image" in msg and "needs about 45.8 GiB" in msg and "8.0 GiB" in msg
    assert "about 36x36 pixels fit" in msg and "\n" not in msg
    check_memory(wide, 16, 16, memory=8 << 30)
    narrow = model(None, 96)
    check_memory(narrow, 4000, 3000, memory=1 << 20)
