"""Normalised device coordinates (drnerf.ndc): the map by hand, its inverse, rays that stay
straight lines, depths back in world units, directions and derivatives against finite
differences, the boxes, the record; a Model in NDC against the same field given NDC rays."""
import math

import numpy as np
import pytest

from drnerf.camera import Intrinsics, look_at
from drnerf.errors import UserError
from drnerf.ndc import NDCWarp


def warp_at(c2w=None, near=1.0, far=30.0):
    """f = 6 on 12x8 pixels: a_x = 1, a_y = 1.5."""
    return NDCWarp(np.eye(4) if c2w is None else c2w, 6.0, 6.0, 12, 8, near, far)


def tilted():
    return look_at(np.array([0.5, -1.0, 0.3]), np.array([2.0, 3.0, 0.6]))


def dr_rays(o, d):
    import mitsuba as mi

    o, d = np.asarray(o, np.float32), np.asarray(d, np.float32)
    return (mi.Point3f(*[mi.Float(np.ascontiguousarray(o[:, k])) for k in range(3)]),
            mi.Vector3f(*[mi.Float(np.ascontiguousarray(d[:, k])) for k in range(3)]))


def np3(v) -> np.ndarray:
    return np.stack([np.asarray(v[k].numpy(), np.float64) for k in range(3)], axis=-1)


def test_points_by_hand_and_inverse():
    """(1, 2, -2) with a_x = 1, a_y = 1.5, n = 1: (-1/-2, -1.5·2/-2, 1 + 2/-2) = (0.5, 1.5, 0);
    the near plane goes to z' = -1, far points towards +1; π⁻¹ π = identity."""
    w = warp_at()
    np.testing.assert_allclose(w.points(np.array([1.0, 2.0, -2.0])), [0.5, 1.5, 0.0])
    np.testing.assert_allclose(w.points(np.array([0.0, 0.0, -1.0]))[2], -1.0)
    assert w.points(np.array([0.0, 0.0, -1e6]))[2] == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_array_equal(w.points(np.array([0.0, 0.0, -0.5])), [0.0, 0.0, -2.0])
    rng = np.random.default_rng(0)
    w = warp_at(tilted(), near=0.7)
    cam = np.stack([rng.uniform(-3, 3, 50), rng.uniform(-3, 3, 50), -rng.uniform(0.8, 40, 50)], 1)
    p = cam @ tilted()[:3, :3].T + tilted()[:3, 3]
    np.testing.assert_allclose(w.inverse_points(w.points(p)), p, atol=1e-9)


def test_rays_stay_lines_and_depths_come_back():
    """Points o + t d of world rays map onto the NDC ray o' + s d' (unit d'); o' = π(o) for
    an origin past the near plane, the near-plane crossing otherwise; the depth of s is t."""
    rng = np.random.default_rng(1)
    c2w = tilted()
    w = warp_at(c2w, near=0.8)
    R = c2w[:3, :3]
    o_cam = np.stack([rng.uniform(-0.3, 0.3, 8), rng.uniform(-0.3, 0.3, 8),
                      np.r_[np.zeros(4), -rng.uniform(1.0, 2.0, 4)]], 1)
    d_cam = np.stack([rng.uniform(-0.5, 0.5, 8), rng.uniform(-0.4, 0.4, 8), -np.ones(8)], 1)
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    o, d = o_cam @ R.T + c2w[:3, 3], d_cam @ R.T
    on, dn, valid = w.rays(*dr_rays(o, d))
    on, dn = np3(on), np3(dn)
    assert np.all(valid.numpy())
    np.testing.assert_allclose(np.linalg.norm(dn, axis=1), 1.0, atol=1e-6)
    start = np.where((o_cam[:, 2] <= -0.8)[:, None], o, o + ((-0.8 - o_cam[:, 2]) / d_cam[:, 2])[:, None] * d)
    np.testing.assert_allclose(on, w.points(start), atol=1e-5)
    np.testing.assert_allclose(on[:4, 2], -1.0, atol=1e-6)
    import mitsuba as mi

    for t in (1.5, 4.0, 25.0):
        q = w.points(o + (t + 2.0) * d)                       # beyond the near plane for all
        s = np.linalg.norm(q - on, axis=1)
        np.testing.assert_allclose((q - on) / s[:, None], dn, atol=2e-4)
        depth = w.depth(*dr_rays(o, d), *dr_rays(on, dn), mi.Float(s.astype(np.float32)))
        np.testing.assert_allclose(depth.numpy(), t + 2.0, rtol=2e-4)
    depth = w.depth(*dr_rays(o, d), *dr_rays(on, dn), mi.Float(np.zeros(8, np.float32)))
    np.testing.assert_array_equal(depth.numpy(), 0.0)


def test_rays_that_do_not_go_forward_miss_the_ndc_cube():
    from drnerf.bounds import SceneBounds
    from drnerf.sampling import near_far

    w = warp_at()
    on, dn, valid = w.rays(*dr_rays([[0, 0, 0]] * 3, [[0, 0, 1], [1, 0, 0], [0, 0, -1]]))
    np.testing.assert_array_equal(valid.numpy(), [False, False, True])
    near, far = near_far(on, dn, SceneBounds(aabb=((-2, -2, -1), (2, 2, 1))))
    hit = (far.numpy() > near.numpy())
    np.testing.assert_array_equal(hit, [False, False, True])


def test_directions_and_the_ray_derivative_against_finite_differences():
    import drjit as dr

    rng = np.random.default_rng(2)
    w = warp_at(tilted(), near=0.6)
    cam = np.stack([rng.uniform(-1, 1, 6), rng.uniform(-1, 1, 6), -rng.uniform(1, 6, 6)], 1)
    p = cam @ tilted()[:3, :3].T + tilted()[:3, 3]
    d = rng.normal(size=(6, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    eps = 1e-6
    fd = (w.points(p + eps * d) - w.points(p - eps * d)) / (2 * eps)
    np.testing.assert_allclose(w.directions(p, d), fd / np.linalg.norm(fd, axis=1, keepdims=True),
                               atol=1e-6)
    # d o'_x / d o_x through Dr.Jit's forward mode against central differences in float64
    o = np.array([[0.1, -0.2, 0.05]]) @ tilted()[:3, :3].T + tilted()[:3, 3]
    v = np.array([[0.2, 0.1, -1.0]]) / np.linalg.norm([0.2, 0.1, -1.0])
    v = v @ tilted()[:3, :3].T
    ox, vv = dr_rays(o, v)
    dr.enable_grad(ox)
    on, dn, _ = w.rays(ox, vv)
    dr.forward_from(ox.x)
    grad = np.array([dr.grad(on.x).numpy()[0], dr.grad(dn.y).numpy()[0]])

    def ndc(o64):
        t = max(0.0, (-0.6 - ((o64 - tilted()[:3, 3]) @ tilted()[:3, :3])[2])
                / (v @ tilted()[:3, :3])[0, 2])
        a = w.points(o64 + t * v[0])
        b = w.points(o64 + 1e7 * v[0])
        return a[0], ((b - a) / np.linalg.norm(b - a))[1]

    h = 1e-5
    num = (np.array(ndc(o[0] + [h, 0, 0])) - np.array(ndc(o[0] - [h, 0, 0]))) / (2 * h)
    np.testing.assert_allclose(grad, num, rtol=2e-3, atol=1e-4)


def test_boxes_by_hand():
    """The reference camera alone, image centred: x', y' in [-1, 1] (no margin), z' in
    [-1, 1]; its world box cut at far: |x| <= far / a_x, |y| <= far / a_y, z in [-far, -n]."""
    w = warp_at(near=1.0, far=30.0)
    K = Intrinsics(6.0, 6.0, 6.0, 4.0, 12, 8)
    box = w.ndc_box(np.eye(4)[None], [K], margin=0.0)
    np.testing.assert_allclose(box, [[-1, -1, -1], [1, 1, 1]], atol=1e-9)
    np.testing.assert_allclose(w.world_box(box), [[-30, -20, -30], [30, 20, -1]], atol=1e-6)
    # a camera 0.5 to the right, the same view: its frustum starts 0.5 · a_x right at n = 1
    shifted = np.eye(4)
    shifted[0, 3] = 0.5
    box = w.ndc_box(np.stack([np.eye(4), shifted]), [K, K], margin=0.0)
    np.testing.assert_allclose(box[:, 0], [-1.0, 1.5], atol=1e-9)


def test_record_round_trip_and_bad_warps():
    w = warp_at(tilted(), near=0.5, far=9.0)
    again = NDCWarp.from_dict(w.to_dict())
    np.testing.assert_array_equal(again.c2w, w.c2w)
    assert (again.fx, again.height, again.near, again.far) == (6.0, 8, 0.5, 9.0)
    assert NDCWarp.from_dict(None) is None
    for bad in ({"type": "ndc"}, {**w.to_dict(), "near": 0.0}, {**w.to_dict(), "type": "x"},
                {**w.to_dict(), "transform_matrix": (2 * np.eye(4)).tolist()}):
        with pytest.raises(UserError, match="bad NDC warp"):
            NDCWarp.from_dict(bad)


def test_a_model_in_ndc_renders_its_field_along_the_ndc_rays(tmp_path):
    """Model(warp) on world rays = the same field and box without a warp on the NDC rays
    (colour, opacity), its depth the NDC depth mapped back; saved and loaded, the same."""
    import mitsuba as mi

    from drnerf.bounds import SceneBounds
    from drnerf.model import Model, load_model, new_model

    w = warp_at(tilted(), near=0.5, far=9.0)
    box = SceneBounds(aabb=((-1.2, -1.2, -1.0), (1.2, 1.2, 1.0)))
    plain = new_model("hashgrid", box, seed=3)
    warped = Model(plain.field, plain.sampler, box, (1.0, 1.0, 1.0), warp=w)
    K = Intrinsics(6.0, 6.0, 6.0, 4.0, 12, 8)
    from drnerf.camera import rays_numpy

    j, i = np.mgrid[0:8, 0:12]
    o, d = rays_numpy(tilted(), K, i + 0.5, j + 0.5)
    o, d = dr_rays(o.reshape(-1, 3), d.reshape(-1, 3))
    a = warped.render_inference(o, d)
    on, dn, _ = w.rays(o, d)
    b = plain.render_inference(on, dn)
    np.testing.assert_allclose(np3(a["rgb"]), np3(b["rgb"]), atol=1e-6)
    np.testing.assert_allclose(a["opacity"].numpy(), b["opacity"].numpy(), atol=1e-6)
    assert a["opacity"].numpy().max() > 0.05
    np.testing.assert_allclose(a["depth"].numpy(), w.depth(o, d, on, dn, b["depth"]).numpy(),
                               rtol=1e-5)
    image = warped.render_camera(tilted(), K, bg="model")
    np.testing.assert_allclose(image["rgb"].reshape(-1, 3), np3(a["rgb"]), atol=1e-6)
    # points: the field at the NDC points
    pts = np.array([[0.6, 2.5, 0.5], [0.4, 1.0, 0.3]])
    np.testing.assert_allclose(warped.density(pts), plain.density(w.points(pts)), rtol=1e-6)
    (tmp_path / "run").mkdir()
    warped.save(tmp_path / "run", 1)
    back = load_model(tmp_path / "run")
    assert back.warp.to_dict() == w.to_dict()
    np.testing.assert_array_equal(back.render_camera(tilted(), K, bg="model")["rgb"], image["rgb"])
    assert mi.variant().startswith(("llvm", "cuda"))


def test_the_viewer_draws_a_ndc_models_samples_on_the_world_rays():
    """batch_samples of a Model in NDC: the points lie on the world rays, between the near
    plane and the far depth of the warp; their weights are the NDC integral's (they sum to at
    most 1)."""
    from drnerf.bounds import SceneBounds
    from drnerf.model import Model, new_model
    from drnerf.viewer.samples import batch_samples

    w = warp_at(tilted(), near=0.5, far=9.0)
    box = SceneBounds(aabb=((-1.2, -1.2, -1.0), (1.2, 1.2, 1.0)))
    plain = new_model("hashgrid", box, seed=3)
    model = Model(plain.field, plain.sampler, box, (1.0, 1.0, 1.0), warp=w)
    R = tilted()[:3, :3]
    d = np.array([[0.1, 0.05, -1.0], [-0.2, 0.1, -1.0]]) @ R.T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.repeat(tilted()[:3, 3][None], 2, axis=0)
    s = batch_samples(model, o, d, 16)
    pts = s["points"].reshape(2, 16, 3).astype(np.float64)
    along = np.einsum("rsk,rk->rs", pts - o[:, None], d)
    off = pts - o[:, None] - along[..., None] * d[:, None]
    assert np.abs(off).max() < 1e-4 * along.max()
    depth = -np.einsum("rsk,k->rs", pts - o[:, None], R[:, 2])   # along the camera's -z
    assert depth.min() >= 0.5 - 1e-4 and depth.max() <= 9.0 + 1e-3
    ends = -np.einsum("rek,k->re", s["segments"].astype(np.float64) - o[:, None], R[:, 2])
    np.testing.assert_allclose(ends, [[0.5, 9.0]] * 2, rtol=1e-4)
    assert np.all(s["weights"] >= 0) and s["weights"].reshape(2, 16).sum(axis=1).max() <= 1 + 1e-5


def test_a_forward_facing_llff_capture_trains_in_ndc_and_renders_world_depth(tmp_path):
    """scenes/street.xml seen from cameras near its sensor, written as LLFF data: --ndc auto
    trains in NDC; after 300 steps at 40x30 the held-out views score above 16.5 dB (17.5
    measured; the box scores 17.8 there), and the depth the run renders for the content
    within 3 units (world units, through the warp) is the dataset's to within 10 % at the
    median (5 % measured; the box, 31 %). Cameras spread over 10 % of the focus distance
    instead stay in the box, and the log says why."""
    import json
    from pathlib import Path

    from drnerf.cli import main
    from drnerf.io import read_exr
    from drnerf.loaders import load_dataset
    from drnerf.train import TrainConfig, build_trainer
    from script_module import load_script

    street = Path(__file__).resolve().parent.parent / "scenes" / "street.xml"
    out = {}
    for name, spread in (("near", "0.03"), ("wide", "0.1")):
        data = tmp_path / name
        assert main(["dataset", str(street), "--out", str(data), "--res", "40", "--train", "24",
                     "--val", "1", "--test", "4", "--spp", "4", "--show-emitters", "--spread",
                     spread, "--quiet"]) == 0
        assert load_script("make_llff").main([str(data), str(tmp_path / f"{name}_llff")]) == 0
        out[name] = data
    cfg = TrainConfig(field="fast", iters=300, val_every=0, ckpt_every=0)
    trainer = build_trainer(tmp_path / "near_llff", tmp_path / "run", cfg, progress=False)
    trainer.run()
    model = trainer.model
    assert model.warp is not None and model.environment is None
    test = load_dataset(tmp_path / "near_llff", "test")
    psnr = trainer.validate()
    assert psnr > 16.5, psnr
    # the LLFF test views are the source's views 0, 8, 16, 24 (train, val, test): 24 is val 0
    src = json.loads((out["near"] / "transforms_val.json").read_text())["frames"][0]
    z = read_exr(out["near"] / (src["file_path"] + ".exr"))["Z"]
    depth = model.render_camera(test.c2w[3], test.intrinsics[3])["depth"]
    near = (z > 0) & (z < 3.0)
    rel = np.abs(depth[near] - z[near]) / z[near]
    assert near.sum() > 50 and np.median(rel) < 0.10, np.median(rel)
    assert "NDC: the field lives" in (tmp_path / "run" / "train.log").read_text()
    wide = build_trainer(tmp_path / "wide_llff", tmp_path / "run_wide",
                         TrainConfig(field="fast", iters=1, val_every=0, ckpt_every=0),
                         progress=False)
    assert wide.model.warp is None
    assert "NDC: not used: with the near plane at" in (tmp_path / "run_wide" /
                                                         "train.log").read_text()


def test_ndc_on_without_depth_bounds_is_one_line(tmp_path, capsys):
    """--ndc on needs the near plane LLFF's bounds give: a Blender dataset is refused."""
    from drnerf.cli import main
    from test_loaders import write_blender

    write_blender(tmp_path / "bl", np.random.default_rng(0))
    assert main(["train", str(tmp_path / "bl"), "--out", str(tmp_path / "run"), "--ndc", "on",
                 "--iters", "1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--ndc on needs depth bounds" in err, err
    assert not (tmp_path / "run").exists()           # nothing left behind


def test_an_llff_run_records_the_frame_it_moved_the_capture_into(tmp_path):
    """checkpoint.json's data_frame is the loader's upright transform, so a pose of the file
    is the run's pose through it."""
    import json

    from drnerf.loaders import load_dataset, llff_to_opengl
    from drnerf.train import TrainConfig, build_trainer
    from test_loaders import forward_poses, write_llff

    rng = np.random.default_rng(4)
    c2w = forward_poses(9, rng)
    write_llff(tmp_path / "L", rng, c2w, h=12, w=16, focal=14.0)
    trainer = build_trainer(tmp_path / "L", tmp_path / "run",
                            TrainConfig(field="fast", iters=2, val_every=0, ckpt_every=0),
                            progress=False)
    trainer.run()
    rec = json.loads((tmp_path / "run" / "checkpoint.json").read_text())
    frame = np.array(rec["data_frame"])
    rows = np.load(tmp_path / "L" / "poses_bounds.npy")[:, :15].reshape(-1, 3, 5)
    test = load_dataset(tmp_path / "L", "test")
    np.testing.assert_allclose(frame @ llff_to_opengl(rows)[8], test.c2w[1], atol=1e-9)
    np.testing.assert_allclose(llff_to_opengl(rows)[8], c2w[8], atol=1e-9)
