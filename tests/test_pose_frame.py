"""The world frame of pose refinement: the common motion of all cameras (a rotation,
translation and scale of the whole world, which no image can see) and its removal, against
exact similarity transforms in float64."""
import numpy as np
import pytest

from drnerf import poses as P
from drnerf.camera import spherical_pose


def ring_of_cameras(n=7):
    """n cameras looking at the origin from radius 4 at mixed elevations, float64 (n, 4, 4)."""
    return spherical_pose(np.linspace(-40.0, 60.0, n), np.linspace(0.0, 300.0, n), 4.0)


def world_similarity(c2w, omega_g, t_g, sigma):
    """The poses after x -> (1 + σ) R(ω_g) x + t_g of the whole world (cameras included)."""
    S = P.se3_exp_np(np.asarray(omega_g, float), np.zeros(3))[:3, :3]
    out = np.array(c2w, np.float64)
    out[:, :3, :3] = S @ out[:, :3, :3]
    out[:, :3, 3] = (1 + sigma) * out[:, :3, 3] @ S.T + np.asarray(t_g, float)
    return out


def camera_frame_change(c2w, moved):
    """(turn about the centre, centre move), both in the camera frame: (n, 6)."""
    Rt = np.swapaxes(c2w[:, :3, :3], 1, 2)
    w = np.array([P.so3_log_np(r) for r in Rt @ moved[:, :3, :3]])
    return np.concatenate([w, np.einsum("nij,nj->ni", Rt, moved[:, :3, 3] - c2w[:, :3, 3])], -1)


def test_common_motion_basis_hand_worked():
    c2w = np.eye(4)[None].copy()
    c2w[0, 2, 3] = 4.0                         # identity rotation, centre (0, 0, 4)
    B = P.common_motion_basis(c2w)[0]
    np.testing.assert_allclose(B[:, 1], [0, 1, 0, 4, 0, 0])     # turn about y: ω_g × c = (4, 0, 0)
    np.testing.assert_allclose(B[:, 0], [1, 0, 0, 0, -4, 0])    # e_x × c = (0, -4, 0)
    np.testing.assert_allclose(B[:, 4], [0, 0, 0, 0, 1, 0])     # a world move along y
    np.testing.assert_allclose(B[:, 6], [0, 0, 0, 0, 0, 4])     # scale: the centre moves by c


def test_common_motion_basis_is_the_first_order_change_of_a_world_similarity(rng):
    c2w = ring_of_cameras()
    B = P.common_motion_basis(c2w)
    g = rng.normal(size=7)
    errs = []
    for eps in (1e-3, 1e-4):
        got = camera_frame_change(c2w, world_similarity(c2w, eps * g[:3], eps * g[3:6],
                                                        eps * g[6]))
        errs.append(np.abs(got - B @ (eps * g)).max())
        assert np.abs(B @ (eps * g)).max() > 200 * errs[-1]   # first order dominates
    assert errs[1] < 0.02 * errs[0]          # the rest is second order: B is the derivative


@pytest.mark.parametrize("with_pivot", [False, True])
def test_remove_common_motion_cancels_a_world_similarity(with_pivot):
    c2w = ring_of_cameras()
    n = len(c2w)
    pivot = P.scene_pivots(c2w, [0.1, -0.2, 0.3]) if with_pivot else np.zeros((n, 3))
    moved = world_similarity(c2w, [2e-4, -1e-4, 3e-4], [1e-4, 2e-4, -1e-4], 5e-5)
    # the corrections that reach the moved poses exactly: with E = c2w⁻¹ moved = [[R, t]],
    # ω = log R and V(ω) ρ = t - p + R p
    E = np.linalg.inv(c2w) @ moved
    w = np.array([P.so3_log_np(e[:3, :3]) for e in E])
    V = np.stack([P.se3_exp_np(w, np.broadcast_to(e, w.shape))[:, :3, 3] for e in np.eye(3)], -1)
    rho = np.linalg.solve(V, (E[:, :3, 3] + np.einsum("nij,nj->ni", E[:, :3, :3], pivot)
                              - pivot)[..., None])[..., 0]
    np.testing.assert_allclose(P.apply_correction_np(c2w, w, rho, pivot), moved, atol=1e-12)
    w2, r2 = P.remove_common_motion(c2w, w, rho, pivot if with_pivot else None)
    assert np.abs(np.concatenate([w, rho])).max() > 3e-4
    assert np.abs(np.concatenate([w2, r2])).max() < 1e-6       # terms of second order in g


def test_remove_common_motion_is_an_orthogonal_projection(rng):
    c2w = ring_of_cameras()
    n = len(c2w)
    pivot = P.scene_pivots(c2w, [0, 0, 0])
    w, r = rng.normal(size=(n, 3)) * 0.3, rng.normal(size=(n, 3))
    w2, r2 = P.remove_common_motion(c2w, w, r, pivot)
    B = P.common_motion_basis(c2w)
    u = camera_frame_change(c2w, P.apply_correction_np(c2w, w2, r2, pivot))
    u0 = camera_frame_change(c2w, P.apply_correction_np(c2w, w, r, pivot))
    np.testing.assert_allclose(np.einsum("nia,ni->a", B, u), 0, atol=1e-10)   # nothing common
    g = np.linalg.lstsq(B.reshape(-1, 7), (u0 - u).ravel(), rcond=None)[0]
    np.testing.assert_allclose(B @ g, u0 - u, atol=1e-10)       # only common motion removed
    w3, r3 = P.remove_common_motion(c2w, w2, r2, pivot)
    np.testing.assert_allclose(w3, w2, atol=1e-12)
    np.testing.assert_allclose(r3, r2, atol=1e-12)


@pytest.fixture(scope="module")
def sphere_data(tmp_path_factory):
    from test_train import write_sphere_dataset

    return write_sphere_dataset(tmp_path_factory.mktemp("sphere"), n_train=6, n_test=2, size=12)


def _common_part(run, root):
    """Size of the common motion left in a run's refined poses (least-squares g, (7,))."""
    import json

    given = np.array([f["transform_matrix"] for f in
                      json.loads((root / "transforms_train.json").read_text())["frames"]])
    refined = np.array([f["transform_matrix"] for f in
                        json.loads((run / "transforms_train_refined.json").read_text())["frames"]])
    u = camera_frame_change(given, refined)
    B = P.common_motion_basis(given)
    return np.linalg.lstsq(B.reshape(-1, 7), u.ravel(), rcond=None)[0], np.abs(u).max()


def test_pose_refine_keeps_the_dataset_frame_unless_told_otherwise(sphere_data, tmp_path):
    from drnerf.train import TrainConfig, build_trainer

    common = {}
    for frame in ("fixed", "free"):
        cfg = TrainConfig(field="tiny", iters=30, batch_rays=64, val_every=0, ckpt_every=0,
                          pose_refine=True, pose_warmup=5, pose_lr=0.01, pose_frame=frame)
        build_trainer(sphere_data, tmp_path / frame, cfg, progress=False).run()
        g, moved = _common_part(tmp_path / frame, sphere_data)
        assert moved > 1e-3                                   # the corrections moved
        common[frame] = np.abs(g).max()
    assert common["fixed"] < 2e-5                             # float32 and second order only
    assert common["free"] > 20 * common["fixed"]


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
    assert sim[0] == pytest.approx(1 / s, rel=1e-9)
    np.testing.assert_allclose(sim[1], R.T, atol=1e-9)
    np.testing.assert_allclose(sim[2], -R.T @ t / s, atol=1e-9)

    assert main(["eval", str(run)]) == 0
    plain = json.loads((run / "eval_test.json").read_text())
    assert main(["eval", str(run), "--data", str(moved), "--align-poses",
                 str(moved / "transforms_train.json")]) == 0
    aligned = json.loads((run / "eval_test_aligned.json").read_text())
    assert main(["eval", str(run), "--data", str(moved)]) == 0
    unaligned = json.loads((run / "eval_test.json").read_text())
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
