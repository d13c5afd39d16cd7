"""Scene contraction (drnerf.contraction): the map and its inverse by hand, the contracted
spacing of candidates, Dr.Jit against numpy, the contracted occupancy grid and sampler, and
training with --contract on."""
import json
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from drnerf import contraction as C
from drnerf.bounds import SceneBounds
from drnerf.cli import main
from drnerf.occupancy import OccupancyConfig, OccupancyGrid, OccupancySampler

LO, HI = np.array([-2.0, -1.0, 0.0]), np.array([2.0, 3.0, 1.0])     # centre (0, 1, 0.5)


def test_contract_and_uncontract_by_hand():
    """Inside the box nothing moves; y = (3, 0, 0) → (2 - 1/3) (1, 0, 0) = (5/3, 0, 0);
    y = (2, 2, 0) → 1.5 / 2 (2, 2, 0) = (1.5, 1.5, 0); infinity lands on |u|∞ = 2; the
    inverse undoes it; |u|∞ < 2 everywhere."""
    np.testing.assert_allclose(C.contract([0.5, -0.2, 0.9]), [0.5, -0.2, 0.9])
    np.testing.assert_allclose(C.contract([3.0, 0.0, 0.0]), [5 / 3, 0, 0])
    np.testing.assert_allclose(C.contract([2.0, 2.0, 0.0]), [1.5, 1.5, 0])
    np.testing.assert_allclose(C.contract([0.0, -1e9, 0.0]), [0, -2.0, 0], atol=1e-8)
    np.testing.assert_allclose(C.uncontract([1.5, 0.0, 0.0]), [2.0, 0, 0])
    np.testing.assert_allclose(C.uncontract([5 / 3, 0.5, 0.0]), [3.0, 0.9, 0])
    y = np.random.default_rng(0).standard_cauchy(size=(2000, 3))           # heavy tails
    u = C.contract(y)
    assert np.abs(u).max() < 2.0
    np.testing.assert_allclose(C.uncontract(u), y, rtol=1e-6, atol=1e-9)


def test_spacing_by_hand():
    """t(0) = near, t(β) = the box exit, t(1) = far; linear before β, then equal steps of
    disparity: halfway through the tail 1/t is the mean of 1/mid and 1/far; increasing, and
    continuous in slope at β = 3/4 (t_mid - near) / β = t_mid² (1/t_mid - 1/far) / (1 - β)
    up to 1/far."""
    beta = C.LINEAR_SHARE
    near, mid, far = 0.5, 4.0, 2000.0
    s = np.array([0.0, beta / 2, beta, beta + (1 - beta) / 2, 1.0])
    t = C.t_of_s(s, near, mid, far)
    np.testing.assert_allclose(t, [near, (near + mid) / 2, mid,
                                   1 / ((1 / mid + 1 / far) / 2), far])
    dense = C.t_of_s(np.linspace(0, 1, 4001), near, mid, far)
    assert np.all(np.diff(dense) > 0)
    np.testing.assert_allclose(C.s_of_t(dense, near, mid, far), np.linspace(0, 1, 4001),
                               atol=1e-9)
    got = C.dr_s_of_t(mi.Float(dense[::100]), mi.Float(near), mi.Float(mid), mi.Float(far))
    np.testing.assert_allclose(got.numpy(), np.linspace(0, 1, 4001)[::100], atol=1e-5)
    eps = 1e-6
    left = (C.t_of_s(beta, near, mid, far) - C.t_of_s(beta - eps, near, mid, far)) / eps
    right = (C.t_of_s(beta + eps, near, mid, far) - C.t_of_s(beta, near, mid, far)) / eps
    assert left == pytest.approx((mid - near) / beta)
    assert right == pytest.approx(mid * mid * (1 / mid - 1 / far) / (1 - beta), rel=1e-4)


def test_ray_mid_by_hand():
    """The box [-1, 1]³: from (-5, 0, 0) along +x it leaves at 6; from (-5, 3, 0) along +x it
    misses, closest to the centre at t = 5; from the centre along +y it leaves at 1; a ray
    away from the box gets near + 1e-3 (half-size 1)."""
    lo, hi = -np.ones(3), np.ones(3)
    o = np.array([[-5.0, 0, 0], [-5, 3, 0], [0, 0, 0], [5, 0, 0]])
    d = np.array([[1.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0]])
    np.testing.assert_allclose(C.ray_mid(o, d, lo, hi, 0.0), [6.0, 5.0, 1.0, 1e-3])


def test_drjit_versions_equal_numpy():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(500, 3)) * 6
    pf = mi.Point3f(*p.T.astype(np.float32))
    c, h = (LO + HI) / 2, (HI - LO) / 2
    u = np.asarray(C.dr_contract(pf, LO, HI)).T
    np.testing.assert_allclose(u, C.contract((p - c) / h), atol=1e-6)
    back = np.asarray(C.dr_uncontract(mi.Point3f(*u.T.astype(np.float32)), LO, HI)).T
    np.testing.assert_allclose(back, p, rtol=2e-4, atol=2e-4)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    mid = C.dr_ray_mid(pf, mi.Vector3f(*d.T.astype(np.float32)), LO, HI, mi.Float(0.1))
    np.testing.assert_allclose(mid.numpy(), C.ray_mid(p, d, LO, HI, 0.1), rtol=1e-5, atol=1e-5)
    s = rng.uniform(size=500)
    got = C.dr_t_of_s(mi.Float(s), mi.Float(0.2), mi.Float(mid.numpy()), mi.Float(2000.0))
    # float32: the tail's 1/t is a difference of nearby numbers
    np.testing.assert_allclose(got.numpy(), C.t_of_s(s, 0.2, mid.numpy(), 2000.0), rtol=1e-4)


def test_contracted_grid_cells_and_their_centres():
    """A point in the box is in the cell of its contracted coordinates ((u + 2) / 4 of the
    grid); a point 10^6 away lies in the last cell along its axis; every cell's world centre
    (occupied_cells) looks up its own cell; the refresh evaluates points spread beyond the box."""
    G = 16
    grid = OccupancyGrid(LO, HI, G, contract=True)
    p = np.array([[0.0, 1.0, 0.5], [1.999, 2.999, 0.999], [1e6, 1.0, 0.5]])
    c, inside = grid.cell_of(mi.Point3f(*p.T.astype(np.float32)))
    assert inside.numpy().all()
    ijk = lambda i, j, k: (i * G + j) * G + k          # noqa: E731
    assert c.numpy().tolist() == [ijk(8, 8, 8), ijk(11, 11, 11), ijk(15, 8, 8)]
    centres = grid.occupied_cells()
    assert len(centres) == G ** 3
    c2, _ = grid.cell_of(mi.Point3f(*centres.T))
    np.testing.assert_array_equal(c2.numpy(), np.arange(G ** 3))
    seen = []
    grid.update(lambda q: (seen.append(np.asarray(q.numpy()).T) or dr.zeros(mi.Float, dr.width(q))),
                1.0, 0.9)
    far = np.max(np.abs(seen[0] - (LO + HI) / 2) / ((HI - LO) / 2), axis=1)
    assert far.max() > 100 and (far <= 1).mean() == pytest.approx(1 / 8, abs=0.01)
    assert grid.occupied_fraction() == 0.0


class Shell:
    """Density 50 and red from distance 20 from the origin on (far outside the box [-1, 1]³:
    a wall around the scene), nothing nearer."""

    def density(self, p):
        return dr.select(dr.norm(p) > 20.0, 50.0, 0.0)

    def __call__(self, p, d):
        s = self.density(p)
        return s, dr.select(s > 0, mi.Color3f(1.0, 0.0, 0.0), mi.Color3f(0.0))


def _shell_render(contract: bool):
    from drnerf.camera import Intrinsics, image_rays, look_at
    from drnerf.model import Model

    cfg = OccupancyConfig(resolution=64, n_samples=128, contract=contract)
    est = OccupancySampler(-np.ones(3), np.ones(3), cfg)
    est.culling = False          # every candidate (a cell across the wall may read empty)
    field = Shell()
    bounds = SceneBounds(aabb=((-1, -1, -1), (1, 1, 1)), contract=contract)
    model = Model(field, est, bounds, (1.0, 1.0, 1.0))
    o, d = image_rays(look_at(np.array([0.3, 0.2, 0.1]), np.array([3.0, 1.0, 0.5])),
                      Intrinsics.from_camera_angle_x(0.8, 8, 8))
    with dr.suspend_grad():
        return model.render_rays(o, d, None), est


def test_a_contracted_field_reaches_content_far_outside_its_box():
    """A red wall at distance 20 around a camera inside the box [-1, 1]³: contracted, every
    ray turns opaque red at its first candidate inside the wall (the tail's candidates are
    equal steps of 1/t, so that far out they lie several units apart); the box alone ends
    every ray at its wall, and nothing is seen. The marched render equals the sample +
    quadrature render."""
    out, est = _shell_render(True)
    rgb, opacity = np.asarray(out["rgb"].numpy()), out["opacity"].numpy()
    assert opacity.min() > 0.99
    np.testing.assert_allclose(rgb, np.tile([[1.0], [0.0], [0.0]], (1, 64)), atol=2e-3)
    flat, _ = _shell_render(False)
    assert flat["opacity"].numpy().max() == 0.0
    from drnerf.camera import Intrinsics, image_rays, look_at
    from drnerf.sampling import near_far

    eye = np.array([0.3, 0.2, 0.1])
    o, d = image_rays(look_at(eye, np.array([3.0, 1.0, 0.5])),
                      Intrinsics.from_camera_angle_x(0.8, 8, 8))
    near, far = near_far(o, d, SceneBounds(aabb=((-1, -1, -1), (1, 1, 1)), contract=True))
    t, points, _ = est.candidates(o, d, near, far, None)
    t = t.numpy().reshape(64, 128)
    radius = np.linalg.norm(np.asarray(points).T.reshape(64, 128, 3), axis=2)
    first = t[np.arange(64), np.argmax(radius > 20.0, axis=1)]
    assert first.min() > 20.0 - np.linalg.norm(eye)
    np.testing.assert_allclose(out["depth"].numpy(), first, rtol=1e-4)
    assert far.numpy()[0] == pytest.approx(C.far_distance(-np.ones(3), np.ones(3)))
    with dr.suspend_grad():
        marched = est.render(Shell(), o, d, near, far, mi.Color3f(1.0, 1.0, 1.0))
    np.testing.assert_allclose(np.asarray(marched["rgb"].numpy()), rgb, atol=2e-6)
    np.testing.assert_allclose(marched["opacity"].numpy(), opacity, atol=2e-6)


def test_candidates_follow_the_contracted_spacing():
    """The sampler's midpoint candidates are t(s) at s = (k + 1/2) / S for each ray's exit
    mid, and the marcher's per-sample t and δ are the same numbers."""
    from drnerf.render import deltas_from_t

    S = 16
    est = OccupancySampler(LO, HI, OccupancyConfig(resolution=16, n_samples=S, contract=True))
    o = mi.Point3f([0.0, -6.0], [1.0, 1.0], [0.5, 0.5])
    d = mi.Vector3f([0.0, 1.0], [1.0, 0.0], [0.0, 0.0])
    near, far = mi.Float(0.0, 0.5), mi.Float(1000.0, 1000.0)
    t, _, _ = est.candidates(o, d, near, far, None)
    mid = C.ray_mid(np.array([[0.0, 1, 0.5], [-6, 1, 0.5]]), np.array([[0.0, 1, 0], [1, 0, 0]]),
                    LO, HI, np.array([0.0, 0.5]))
    np.testing.assert_allclose(mid, [2.0, 8.0])
    s = (np.arange(S) + 0.5) / S
    want = np.concatenate([C.t_of_s(s, 0.0, 2.0, 1000.0), C.t_of_s(s, 0.5, 8.0, 1000.0)])
    np.testing.assert_allclose(t.numpy(), want, rtol=1e-5)
    j = dr.arange(mi.UInt32, 2 * S)
    t2, delta, _ = est._segment_t(near, far, j // S, j % S, mi.Float(mid))
    np.testing.assert_allclose(t2.numpy(), t.numpy(), rtol=1e-6)
    np.testing.assert_allclose(delta.numpy(), deltas_from_t(t, far, S).numpy(), rtol=1e-5,
                               atol=1e-5)


def test_hashgrid_field_normalises_contracted_points():
    from drnerf.field import make_config, make_field
    import dataclasses

    cfg = make_config("fast", aabb=np.stack([LO, HI]))
    field = make_field(dataclasses.replace(cfg, occupancy=dataclasses.replace(
        cfg.occupancy, contract=True)))
    p = np.array([[0.0, 1.0, 0.5], [2.0, 3.0, 1.0], [100.0, 1.0, 0.5]])
    x, inside = field.normalized(mi.Point3f(*p.T.astype(np.float32)))
    u = C.contract((p - (LO + HI) / 2) / ((HI - LO) / 2))
    np.testing.assert_allclose(np.asarray(x).T, (u + 2) / 4, atol=1e-6)
    assert inside.numpy().all()


def _capture(root, n=12, w=16):
    """Opaque views of a ring of cameras (a capture with a background): random colours."""
    from drnerf.camera import look_at
    from drnerf.io import write_png

    rng = np.random.default_rng(0)
    (root / "train").mkdir(parents=True)
    frames = []
    for i in range(n):
        a = 2 * math.pi * i / n
        c2w = look_at(np.array([3 * math.cos(a), 3 * math.sin(a), 1.0]), np.zeros(3))
        write_png(root / "train" / f"r_{i}.png", rng.uniform(0, 1, (w, w, 3)).astype(np.float32))
        frames.append({"file_path": f"./train/r_{i}", "transform_matrix": c2w.tolist()})
    meta = {"camera_angle_x": 0.8, "aabb": [[-1, -1, -1], [1, 1, 1]], "frames": frames}
    (root / "transforms_train.json").write_text(json.dumps(meta))


def test_training_with_contract_on_records_it_and_reloads_the_same(tmp_path, capsys):
    from drnerf.model import load_model

    _capture(tmp_path / "data")
    run = tmp_path / "run"
    assert main(["train", str(tmp_path / "data"), "--out", str(run), "--iters", "30",
                 "--val-every", "0", "--no-progress", "--contract", "on"]) == 0
    log = capsys.readouterr().out
    assert "space contracted about the box (-1, -1, -1) - (1, 1, 1)" in log
    assert "environment:" not in log           # opaque images, yet no environment map
    rec = json.loads((run / "checkpoint.json").read_text())
    assert rec["bounds"]["contract"] is True and rec["sampler"]["contract"] is True
    assert rec["sampler"]["n_samples"] == 128 > 96        # the fast config's 96, raised
    assert rec["field"]["occupancy"]["contract"] is True and rec["environment"] is None
    model = load_model(run)
    assert model.bounds.contract and model.sampler.grid.contract
    cells = model.occupied_cells()             # drawn by the viewer: not out to infinity
    reach = np.abs(cells).max(axis=1)          # the box is [-1, 1]^3
    assert reach.max() <= 4.0 and (reach > 1.0).any() and (reach <= 1.0).any()
    from drnerf.viewer.samples import batch_samples

    drawn = batch_samples(model, np.array([[0.0, 0.0, 0.0], [0.0, -3.0, 1.0]]),
                          np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), 16)
    np.testing.assert_allclose(drawn["segments"][:, 1], [[4.0, 0, 0], [0, 4.0, 1.0]], atol=1e-5)
    from drnerf.camera import Intrinsics, look_at

    K = Intrinsics.from_camera_angle_x(0.8, 12, 12)
    img = model.render_camera(look_at(np.array([0.0, -3.0, 1.0]), np.zeros(3)), K)
    again = load_model(run).render_camera(look_at(np.array([0.0, -3.0, 1.0]), np.zeros(3)), K)
    np.testing.assert_array_equal(img["rgb"], again["rgb"])
    assert np.isfinite(img["depth"]).all()


@pytest.mark.parametrize("flags, message", [
    (["--contract", "on", "--ndc", "on"], "--contract on and --ndc on exclude each other"),
    (["--contract", "on", "--environment", "on"], "--contract on and --environment on (the "
                                                   "contracted shell holds the background) "
                                                   "exclude each other"),
    (["--contract", "on", "--config", "classic"], "cannot contract space: --contract needs an "
                                                  "occupancy-grid field"),
])
def test_contract_refusals_are_one_line(tmp_path, capsys, flags, message):
    _capture(tmp_path / "data")
    assert main(["train", str(tmp_path / "data"), "--out", str(tmp_path / "run"), "--iters",
                 "2", "--val-every", "0", "--no-progress"] + flags) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_contract_auto_is_for_360_captures_and_boxes_far_larger_than_the_cameras_view(
        tmp_path, capsys):
    """auto contracts a COLMAP ring of cameras (box guessed, opaque photographs) about its
    box, and a Blender capture whose own box is many times the cube its cameras look at (a
    floor to the horizon) about that cube; not: a forward-facing capture, one on a plain
    backdrop, transparent images, a Blender capture with a box of its scale, --environment
    on, or the classic field. The run says so and `drnerf info` shows the contracted space."""
    from test_colmap import forward_c2w, write_capture

    from drnerf.camera import look_at
    from drnerf.commands.info import describe_run
    from drnerf.loaders import guess_box, load_dataset
    from drnerf.train import OVERSIZED_BOX, TrainConfig, contract_box

    rng = np.random.default_rng(2)
    ring = np.stack([look_at(np.array([3 * math.cos(a), 3 * math.sin(a), 1.0]), np.zeros(3))
                     for a in np.linspace(0, 2 * math.pi, 10, endpoint=False)])
    write_capture(tmp_path / "ring", rng, ring, h=12, w=16)
    write_capture(tmp_path / "ff", rng, forward_c2w(10, rng), h=12, w=16)
    ring_ds = load_dataset(tmp_path / "ring", "train")
    assert ring_ds.box_guessed and not ring_ds.forward_facing
    auto = TrainConfig()
    np.testing.assert_array_equal(contract_box(auto, ring_ds), ring_ds.aabb)
    assert contract_box(auto, ring_ds, backdrop="white") is None
    for cfg in (TrainConfig(environment="on"), TrainConfig(field="classic"),
                TrainConfig(contract="off")):
        assert contract_box(cfg, ring_ds) is None
    ff = load_dataset(tmp_path / "ff", "train")
    assert not ff.box_guessed and contract_box(auto, ff) is None
    see_through = load_dataset(tmp_path / "ring", "train")
    see_through.images[0, 0, 0, 3] = 0.5
    assert contract_box(auto, see_through) is None
    _capture(tmp_path / "blender")                  # a ring about a [-1, 1]^3 box: its scale
    blender = load_dataset(tmp_path / "blender", "train")
    assert not blender.box_guessed and contract_box(auto, blender) is None
    np.testing.assert_array_equal(contract_box(TrainConfig(contract="on"), blender),
                                  [[-1, -1, -1], [1, 1, 1]])
    cube = guess_box(blender.c2w, "x")                 # half-size half of 3.16: 1.58
    blender.aabb = np.array([[-20.0, -20.0, -1.0], [20.0, 20.0, 3.0]])   # 40 / 3.16 > 4
    assert 40.0 / (cube[1, 0] - cube[0, 0]) >= OVERSIZED_BOX
    np.testing.assert_allclose(contract_box(auto, blender), cube)
    blender.aabb = np.array([[-5.0, -5.0, -1.0], [5.0, 5.0, 3.0]])       # 10 / 3.16 < 4
    assert contract_box(auto, blender) is None
    run = tmp_path / "run"
    assert main(["train", str(tmp_path / "ring"), "--out", str(run), "--iters", "4",
                 "--val-every", "0", "--no-progress"]) == 0
    assert "a capture around a guessed box, opaque everywhere; --contract off" in \
        capsys.readouterr().out
    assert describe_run(run)["space"]["contracted"] is True
    assert main(["info", str(run)]) == 0
    assert "all of space, contracted about the box (" in capsys.readouterr().out



def test_contract_auto_takes_a_forward_facing_capture_without_depth_about_its_box_ahead(
        tmp_path, capsys):
    """A nerfstudio capture of parallel cameras with no box, near/far or point cloud (opaque
    photographs): its box is the cube ahead of the cameras, and auto contracts about it (the
    log says why); transparent images keep the box. The same capture with a point cloud is
    bounded by it (forward-facing, not a guess) and is not contracted."""
    from test_loaders import write_nerfstudio, write_ply

    from drnerf.loaders import FORWARD_WITHOUT_DEPTH, load_dataset
    from drnerf.train import TrainConfig, contract_box

    rng = np.random.default_rng(3)
    meta = write_nerfstudio(tmp_path / "ff", rng, n=12, h=12, w=16)
    ds = load_dataset(tmp_path / "ff", "train")
    assert ds.box_guessed and not ds.forward_facing and FORWARD_WITHOUT_DEPTH in ds.notes
    np.testing.assert_array_equal(contract_box(TrainConfig(), ds), ds.aabb)
    see_through = load_dataset(tmp_path / "ff", "train")
    see_through.images[0, 0, 0, 3] = 0.5
    assert contract_box(TrainConfig(), see_through) is None
    run = tmp_path / "run"
    assert main(["train", str(tmp_path / "ff"), "--out", str(run), "--iters", "2",
                 "--val-every", "0", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert ("(a forward-facing capture without depth, its box guessed ahead of the cameras, "
            "opaque everywhere; --contract off") in out and FORWARD_WITHOUT_DEPTH in out
    assert main(["train", str(tmp_path / "ff"), "--out", str(tmp_path / "run2"), "--iters",
                 "2", "--val-every", "0", "--no-progress", "--box=-1,-1,-1,1,1,1"]) == 0
    assert FORWARD_WITHOUT_DEPTH not in capsys.readouterr().out     # a box given: moot
    gx, gy = np.meshgrid(np.linspace(-3, 15, 40), np.linspace(-2, 2, 10))
    write_ply(tmp_path / "ff" / "sparse_pc.ply",
              np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, -3.0)], axis=1))
    meta["ply_file_path"] = "sparse_pc.ply"
    (tmp_path / "ff" / "transforms.json").write_text(json.dumps(meta))
    bounded = load_dataset(tmp_path / "ff", "train")
    assert bounded.forward_facing and not bounded.box_guessed
    assert bounded.depth_bounds == pytest.approx((7.0, 7.0 * 1.01))     # one wall, 7 ahead
    assert contract_box(TrainConfig(), bounded) is None

def test_box_option_sets_the_box_trained_in_and_contracted_about(tmp_path, capsys):
    """--box replaces the dataset's box (here the transforms' [-1, 1]^3), also as the box of
    the contraction; a malformed box is one line."""
    _capture(tmp_path / "data")
    run = tmp_path / "run"
    assert main(["train", str(tmp_path / "data"), "--out", str(run), "--iters", "3",
                 "--val-every", "0", "--no-progress", "--contract", "on",
                 "--box=-0.5,-0.25,0,0.5,0.75,2"]) == 0
    assert "contracted about the box (-0.5, -0.25, 0) - (0.5, 0.75, 2)" in capsys.readouterr().out
    rec = json.loads((run / "checkpoint.json").read_text())
    assert rec["bounds"]["aabb"] == [[-0.5, -0.25, 0.0], [0.5, 0.75, 2.0]]
    assert rec["field"]["aabb_min"] == [-0.5, -0.25, 0.0]
    for box, message in (("1,2,3", "--box needs 6 comma-separated numbers"),
                         ("0,0,0,1,1,nan", "the box is not finite"),
                         ("0,0,0,1,-1,1", "the box is empty")):
        assert main(["train", str(tmp_path / "data"), "--out", str(tmp_path / "r2"),
                     "--iters", "2", f"--box={box}"]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1


def test_a_contracted_run_resumes_to_the_uninterrupted_result(tmp_path, monkeypatch):
    """Paused at half its steps and resumed from the checkpoint, a contracted run ends with
    the uninterrupted run's parameters (one Dr.Jit thread: the same arithmetic) and stays
    contracted."""
    from test_train import run_full_and_resumed

    from drnerf.train import TrainConfig

    _capture(tmp_path / "data")
    prev = dr.thread_count()
    dr.set_thread_count(1)
    try:
        cfg = TrainConfig(iters=12, val_every=0, ckpt_every=0, seed=3, contract="on")
        full, resumed = run_full_and_resumed(tmp_path / "data", tmp_path, cfg)
    finally:
        dr.set_thread_count(prev)
    assert resumed.model.bounds.contract and resumed.model.sampler.grid.contract
    a, b = full.model.field.state_arrays(), resumed.model.field.state_arrays()
    from drnerf.train import build_trainer

    start = build_trainer(tmp_path / "data", tmp_path / "fresh", cfg,
                          progress=False).model.field.state_arrays()
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-6)
    assert not np.allclose(a["hash.table"], start["hash.table"])       # it did train


def test_distortion_of_a_contracted_ray_is_measured_in_s():
    """All of a ray's weight on one candidate (the red wall: opaque at its first candidate
    inside it): the distortion loss is w² d / 3 with the candidate's interval in s, 1/S for
    the midpoint candidates (t_i = t(s_i), s_i = (i + 1/2) / S; 1/(2S) for the last, which
    runs to the far end), not its world length over 1000 half-sizes (which would make it
    vanish)."""
    from drnerf.camera import Intrinsics, image_rays, look_at
    from drnerf.model import Model

    S = 128
    cfg = OccupancyConfig(resolution=64, n_samples=S, contract=True, min_transmittance=0.0)
    est = OccupancySampler(-np.ones(3), np.ones(3), cfg)
    est.culling = False
    model = Model(Shell(), est, SceneBounds(aabb=((-1, -1, -1), (1, 1, 1)), contract=True),
                  (1.0, 1.0, 1.0))
    o, d = image_rays(look_at(np.array([0.3, 0.2, 0.1]), np.array([3.0, 1.0, 0.5])),
                      Intrinsics.from_camera_angle_x(0.8, 4, 4))
    with dr.suspend_grad():
        out = model.render_rays(o, d, None, distortion=True)
    assert out["opacity"].numpy().min() > 0.999
    from drnerf.sampling import near_far

    near, far = near_far(o, d, model.bounds)
    _, points, _ = est.candidates(o, d, near, far, None)
    radius = np.linalg.norm(np.asarray(points).T.reshape(16, S, 3), axis=2)
    first = np.argmax(radius > 20.0, axis=1)
    assert (first < S - 1).any() and (first == S - 1).any()           # both cases occur
    want = np.where(first < S - 1, 1.0, 0.5) / (3 * S)
    np.testing.assert_allclose(out["distortion"].numpy(), want, rtol=2e-3)


def test_a_larger_box_share_by_hand(monkeypatch):
    """BOX_SCALE k = 1.5: the box fills |u|∞ <= 1.5 (u = 1.5 y inside), y = 3 lands at
    2 - 0.5 / 3 = 11/6, the inverse undoes it, and Dr.Jit agrees with numpy."""
    monkeypatch.setattr(C, "BOX_SCALE", 1.5)
    np.testing.assert_allclose(C.contract([0.5, -1.0, 0.0]), [0.75, -1.5, 0.0])
    np.testing.assert_allclose(C.contract([3.0, 0.0, 0.0]), [11 / 6, 0, 0])
    np.testing.assert_allclose(C.uncontract([11 / 6, 0.5, 0.0]), [3.0, 0.5 * 3 / (11 / 6), 0])
    y = np.random.default_rng(4).standard_cauchy(size=(1000, 3))
    np.testing.assert_allclose(C.uncontract(C.contract(y)), y, rtol=1e-6, atol=1e-9)
    u = np.asarray(C.dr_contract(mi.Point3f(*y.T.astype(np.float32)), -np.ones(3),
                                 np.ones(3))).T
    np.testing.assert_allclose(u, C.contract(y), atol=1e-6)
