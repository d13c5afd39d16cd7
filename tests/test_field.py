"""Fields (drnerf.field) and checkpoints (drnerf.checkpoint).

The MLP is checked against an independent float64 numpy implementation written here from the
paper's equations; gradients against central finite differences of that reference.
"""
import dataclasses
import json
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from drnerf.bounds import SceneBounds
from drnerf.checkpoint import load_checkpoint
from drnerf.errors import UserError
from drnerf.field import (CLASSIC, FIELDS, MLP, MLPField, MLPFieldConfig, expected_shapes,
                          field_spec, make_config, make_field, mlp_shapes)
from drnerf.model import Model, load_model
from drnerf.optim import adam_state_arrays, load_adam_state
from drnerf.samplers import HierarchicalSampler, StratifiedSampler, make_sampler

TINY = MLPFieldConfig(name="classic", pos_freqs=2, dir_freqs=1, depth=3, width=8, skips=(2,),
                      colour_width=4, density_activation="softplus", n_samples=8,
                      n_importance=0, seed=3)


# ------------------------------------------------------------------ float64 reference

def gamma_np(x, L):
    """[x; sin(2^k x); cos(2^k x)] rows, x: [D, N] (the paper's code: no pi)."""
    rows = [x]
    for k in range(L):
        rows += [np.sin(2.0 ** k * x), np.cos(2.0 ** k * x)]
    return np.concatenate(rows, axis=0)


def mlp_np(arrays, cfg, x, d, net="fine"):
    """sigma [N], rgb [3, N] in float64 from the field's state arrays."""
    p = {k[len(net) + 1:]: v.astype(np.float64) for k, v in arrays.items()
         if k.startswith(net + ".")}
    lin = lambda name, h: p[name + ".w"] @ h + p[name + ".b"][:, None]
    xe, de = gamma_np(x, cfg.pos_freqs), gamma_np(d, cfg.dir_freqs)
    h = xe
    for k in range(cfg.depth):
        if k in cfg.skips:
            h = np.concatenate([h, xe], axis=0)
        h = np.maximum(lin(f"trunk.{k}", h), 0)
    s = lin("sigma", h)[0]
    sigma = np.maximum(s, 0) if cfg.density_activation == "relu" else np.logaddexp(0, s)
    v = np.maximum(lin("view", np.concatenate([lin("feature", h), de], axis=0)), 0)
    return sigma, 1.0 / (1.0 + np.exp(-lin("rgb", v)))


def points_dirs(rng, n):
    x = rng.uniform(-1, 1, size=(3, n))
    d = rng.normal(size=(3, n))
    d /= np.linalg.norm(d, axis=0)
    return x, d


def to_mi(x, d):
    return mi.Point3f(*[mi.Float(r.astype(np.float32)) for r in x]), \
        mi.Vector3f(*[mi.Float(r.astype(np.float32)) for r in d])


# ------------------------------------------------------------------ shapes and values

def test_sigmoid_value_and_derivative_are_finite_at_any_logit():
    """sigmoid(x) and its forward-mode derivative s (1 - s), against float64 numpy, from
    x = -200 to 200: below x = -88 e^-x overflows in float32, and 1 / (1 + e^-x) had the
    derivative inf / inf = NaN there (a colour logit that far out, in a field's empty
    space, made localize's Jacobian NaN)."""
    from drnerf.field import sigmoid

    xs = np.array([-200.0, -100.0, -89.0, -30.0, -1.0, 0.0, 0.5, 30.0, 100.0, 200.0])
    x = mi.Float(xs.astype(np.float32))
    dr.enable_grad(x)
    y = sigmoid(x)
    dr.forward(x)
    ref = 1.0 / (1.0 + np.exp(-xs))
    np.testing.assert_allclose(np.array(y), ref, rtol=1e-6, atol=1e-38)
    grad = np.array(dr.grad(y))
    assert np.all(np.isfinite(grad))
    t = np.exp(-np.abs(xs))                      # s (1 - s) without cancellation
    np.testing.assert_allclose(grad, t / (1.0 + t) ** 2, rtol=1e-5, atol=1e-38)


def test_classic_shapes_follow_the_paper():
    s = mlp_shapes(CLASSIC)
    assert s["trunk.0"] == (256, 63)          # gamma_10(x): 3 + 3*2*10
    assert s["trunk.5"] == (256, 256 + 63)    # skip: the input re-enters the sixth layer
    assert s["trunk.7"] == (256, 256) and "trunk.8" not in s
    assert s["sigma"] == (1, 256) and s["feature"] == (256, 256)
    assert s["view"] == (128, 256 + 27)       # gamma_4(d): 3 + 3*2*4
    assert s["rgb"] == (3, 128)
    # Hand count per network: 16384 + 6*65792 + 81920 + 257 + 65792 + 36352 + 387
    n_one = sum(int(np.prod(v)) for v in expected_shapes(CLASSIC).values()) // 2
    assert n_one == 595844
    assert set(MLPField(CLASSIC).params) == set(expected_shapes(CLASSIC))
    assert sum(k.startswith("coarse.") for k in expected_shapes(CLASSIC)) == 2 * 12


def test_field_matches_float64_reference(rng):
    cfg = dataclasses.replace(TINY, density_activation="relu", n_importance=4)
    field = MLPField(cfg)
    x, d = points_dirs(rng, 37)
    sigma, rgb = field(*to_mi(x, d))
    ref_s, ref_c = mlp_np(field.state_arrays(), cfg, x, d)
    assert dr.width(sigma) == 37 and dr.width(rgb) == 37
    np.testing.assert_allclose(sigma.numpy(), ref_s, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(rgb.numpy(), ref_c, rtol=1e-4, atol=1e-5)
    sigma_c, _ = field.coarse(*to_mi(x, d))
    ref_sc, _ = mlp_np(field.state_arrays(), cfg, x, d, net="coarse")
    np.testing.assert_allclose(sigma_c.numpy(), ref_sc, rtol=1e-4, atol=1e-5)
    assert not np.allclose(ref_sc, ref_s)       # two different networks
    np.testing.assert_allclose(field.density(to_mi(x, d)[0]).numpy(), ref_s, rtol=1e-4, atol=1e-5)


def test_gradient_matches_central_differences(rng):
    field = MLPField(TINY)
    x, d = points_dirs(rng, 16)
    a = rng.normal(size=16)
    b = rng.normal(size=(3, 16))
    name = "fine.trunk.1.w"
    params = field.params
    dr.enable_grad(params[name])
    field.load_params(params)
    sigma, rgb = field(*to_mi(x, d))
    loss = dr.sum(sigma * mi.Float(a.astype(np.float32)))
    for c in range(3):
        loss += dr.sum(rgb[c] * mi.Float(b[c].astype(np.float32)))
    dr.backward(loss)
    grad = dr.grad(params[name]).numpy()
    arrays = field.state_arrays()

    def f(arr):
        s, c = mlp_np(arr, TINY, x, d)
        return float(s @ a + np.sum(c * b))

    h = 1e-6
    for idx in [(0, 0), (3, 5), (7, 2), (5, 7)]:
        plus = {k: v.astype(np.float64) for k, v in arrays.items()}
        minus = {k: v.astype(np.float64) for k, v in arrays.items()}
        plus[name][idx] += h
        minus[name][idx] -= h
        fd = (f(plus) - f(minus)) / (2 * h)
        assert grad[idx] == pytest.approx(fd, rel=2e-3, abs=2e-5), idx


def test_state_round_trip_and_bad_state():
    field = MLPField(TINY)
    again = MLPField.from_state(dataclasses.asdict(TINY), field.state_arrays())
    for k, v in field.state_arrays().items():
        np.testing.assert_array_equal(again.state_arrays()[k], v)
    arrays = field.state_arrays()
    arrays["fine.rgb.w"] = arrays["fine.rgb.w"][:, :2]
    with pytest.raises(UserError, match="shape"):
        MLPField.from_state(TINY, arrays)
    del arrays["fine.rgb.w"]
    with pytest.raises(UserError, match="lacks"):
        MLPField.from_state(TINY, arrays)


def test_seed_changes_weights_deterministically():
    a = MLPField(TINY).state_arrays()["fine.trunk.0.w"]
    b = MLPField(TINY).state_arrays()["fine.trunk.0.w"]
    c = MLPField(dataclasses.replace(TINY, seed=4)).state_arrays()["fine.trunk.0.w"]
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    bound = 1 / np.sqrt(mlp_shapes(TINY)["trunk.0"][1])     # PyTorch's U(-1/sqrt(in), ...)
    assert np.abs(a).max() <= bound


def test_registry_and_samplers():
    assert set(FIELDS) >= {"classic", "mlp"}
    with pytest.raises(UserError, match="unknown field config"):
        field_spec("nope")
    assert make_config("mlp", aabb=[[-1] * 3, [1] * 3], seed=5).seed == 5  # no aabb fields: ignored
    with pytest.raises(UserError, match="no options"):
        make_config("mlp", colour=3)
    # 'fast' is the hash grid's CPU preset, loaded on first use
    from drnerf.hashgrid import FAST as HASH_FAST, HashGridField
    spec = field_spec("fast")
    assert spec.field_cls is HashGridField and spec.default_config == HASH_FAST
    assert field_spec("hashgrid").default_config.log2_table_size == 19
    est = make_sampler(make_field("classic"))
    assert isinstance(est, HierarchicalSampler) and est.samples_per_ray == 192
    est = make_sampler(MLPField(MLP))
    assert type(est) is StratifiedSampler and est.samples_per_ray == MLP.n_samples
    with pytest.raises(UserError):
        MLPFieldConfig(density_activation="tanh")
    with pytest.raises(UserError, match="no coarse"):
        MLPField(TINY).coarse(*to_mi(*points_dirs(np.random.default_rng(0), 2)))


# ------------------------------------------------------------------ checkpoints

def _saved(tmp_path):
    field = MLPField(TINY)
    opt = dr.opt.Adam(lr=1e-2, params=field.params)
    field.load_params(opt)
    x, d = to_mi(*points_dirs(np.random.default_rng(1), 8))
    sigma, rgb = field(x, d)
    dr.backward(dr.sum(sigma) + dr.sum(rgb.x))
    opt.step()
    field.load_params(opt)
    model = Model(field, StratifiedSampler(8), SceneBounds(2.0, 6.0))
    model.save(tmp_path, 1, {f"opt/{k}": v for k, v in adam_state_arrays(opt).items()})
    return field, opt


def test_checkpoint_round_trip(tmp_path):
    field, opt = _saved(tmp_path)
    model = load_model(tmp_path)
    rec = model.record
    assert rec.step == 1 and rec.bounds == SceneBounds(2.0, 6.0) and rec.version == 2
    assert rec.field == json.loads(json.dumps(dataclasses.asdict(TINY)))
    for k, v in field.state_arrays().items():
        np.testing.assert_array_equal(model.field.state_arrays()[k], v)
    ckpt = load_checkpoint(tmp_path / "checkpoint.npz")
    assert isinstance(model.sampler, StratifiedSampler) and model.sampler.n_samples == 8
    opt2 = dr.opt.Adam(lr=1e-2, params=model.field.params)
    load_adam_state(opt2, ckpt.arrays_with("opt/"))
    for k in opt.state:
        np.testing.assert_array_equal(opt.state[k][3][1].numpy(), opt2.state[k][3][1].numpy())
        assert int(opt2.state[k][3][0].numpy()[0]) == 1
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())   # no temp files left


def test_a_save_cut_off_between_its_two_files_keeps_the_previous_checkpoint(tmp_path,
                                                                           monkeypatch):
    """A process killed after the new .npz is in place but before the new JSON (the window
    between the two renames), or after the old .npz was set aside but before the new one is
    in place, leaves the previous pair loadable, its arrays as they were."""
    import os

    import drnerf.io

    field, _ = _saved(tmp_path)                                   # step 1
    want = {k: np.array(v) for k, v in field.state_arrays().items()}
    model = load_model(tmp_path)
    real = drnerf.io.write_json

    def killed(path, data):
        if Path(path).name == "checkpoint.json":
            raise KeyboardInterrupt("killed between the two files")
        real(path, data)

    monkeypatch.setattr(drnerf.io, "write_json", killed)
    with pytest.raises(KeyboardInterrupt):
        model.save(tmp_path, 2)
    monkeypatch.setattr(drnerf.io, "write_json", real)
    assert (tmp_path / "checkpoint.prev.npz").is_file()
    back = load_model(tmp_path)
    assert back.record.step == 1
    for k, v in want.items():
        np.testing.assert_array_equal(back.field.state_arrays()[k], v)
    os.replace(tmp_path / "checkpoint.npz", tmp_path / "elsewhere.npz")   # not yet renamed
    assert load_model(tmp_path).record.step == 1
    os.replace(tmp_path / "elsewhere.npz", tmp_path / "checkpoint.npz")
    monkeypatch.setattr(drnerf.io, "write_json", killed)      # cut off a second time
    with pytest.raises(KeyboardInterrupt):
        model.save(tmp_path, 3)
    monkeypatch.setattr(drnerf.io, "write_json", real)
    back = load_model(tmp_path)                   # still the step-1 pair, not the stale npz's
    assert back.record.step == 1
    for k, v in want.items():
        np.testing.assert_array_equal(back.field.state_arrays()[k], v)
    model.save(tmp_path, 2)                       # a whole save: the new pair, no .prev
    assert load_model(tmp_path).record.step == 2
    assert not (tmp_path / "checkpoint.prev.npz").exists()


@pytest.mark.parametrize("key, value, words", [
    ("data", 5, "'data' must be a folder name, got 5"),
    ("train_state", "x", "'train_state' must be an object, got 'x'"),
    ("train_state", {"elapsed_s": "x"}, "'elapsed_s' must be a number, got 'x'"),
    ("warp", {"near": 1}, "bad NDC warp"),
    ("colorspace", "cmyk", "'colorspace' must be srgb or linear, got 'cmyk'"),
    ("downscale", 0, "'downscale' must be a whole number >= 1, got 0"),
    ("data_frame", [[1, 0], [0, 1]], "'data_frame' must be a finite 4x4 matrix"),
    ("train", {"iters": "many"}, None),
])
def test_a_damaged_record_is_one_line_for_every_command(tmp_path, capsys, key, value, words):
    """A checkpoint.json edited by hand or damaged: info, eval, render, export and a resume
    each refuse it in one line naming what is wrong (a resume also checks the recorded
    training settings)."""
    from drnerf.cli import main

    _saved(tmp_path)
    meta = json.loads((tmp_path / "checkpoint.json").read_text())
    (tmp_path / "checkpoint.json").write_text(json.dumps({**meta, key: value}))
    commands = [["info", str(tmp_path)], ["eval", str(tmp_path)],
                ["render", str(tmp_path), "--orbit", "1", "--out", str(tmp_path / "o")],
                ["export", str(tmp_path), "--pointcloud", str(tmp_path / "p.ply")]]
    if words is None:                       # only a resume reads the training settings
        words = "the run's recorded training settings are damaged"
        commands = [["train", str(tmp_path), "--out", str(tmp_path), "--resume"]]
    for argv in commands:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], (argv, err)


def test_bad_checkpoints_are_user_errors(tmp_path):
    with pytest.raises(UserError, match="no checkpoint"):
        load_model(tmp_path)
    _saved(tmp_path)
    meta = json.loads((tmp_path / "checkpoint.json").read_text())
    (tmp_path / "checkpoint.json").write_text(json.dumps({**meta, "step": 7}))
    with pytest.raises(UserError, match="does not match"):
        load_model(tmp_path)
    (tmp_path / "checkpoint.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(UserError, match="not a drnerf checkpoint"):
        load_model(tmp_path)
    (tmp_path / "checkpoint.json").write_text("{broken")
    with pytest.raises(UserError, match="not valid JSON"):
        load_model(tmp_path)
    (tmp_path / "checkpoint.json").write_text(json.dumps(meta))
    (tmp_path / "checkpoint.npz").write_bytes(b"PK\x03\x04 not a zip")
    with pytest.raises(UserError, match="corrupt"):
        load_model(tmp_path)
    from drnerf.cli import main
    assert main(["eval", str(tmp_path)]) == 2


# ------------------------------------------------------------------ full images

class SphereField:
    """Analytic field: σ = 200 inside the sphere |x| < 0.8, 0 outside; colour (0.2, 0.5, 0.8)."""

    config = None

    def __call__(self, points, dirs):
        inside = dr.squared_norm(points) < 0.64
        sigma = dr.select(inside, 200.0, 0.0)
        return sigma, dr.zeros(mi.Color3f, dr.width(points)) + mi.Color3f(0.2, 0.5, 0.8)


def test_render_camera_of_an_analytic_sphere():
    from drnerf.camera import Intrinsics, rays_numpy, spherical_pose

    K = Intrinsics.from_camera_angle_x(0.9, 12, 10)
    c2w = spherical_pose(40.0, 25.0, 3.0)
    model = Model(SphereField(), StratifiedSampler(400), SceneBounds(2.0, 6.0))
    out = model.render_camera(c2w, K, bg="model")
    small = model.render_camera(c2w, K, bg=(1.0, 1.0, 1.0),
                                chunk_samples=400 * 7)      # 7 rays per chunk, ragged end
    for k in out:
        np.testing.assert_allclose(small[k], out[k], atol=1e-6)
    i, j = np.meshgrid(np.arange(12) + 0.5, np.arange(10) + 0.5)
    o, d = rays_numpy(c2w, K, i.ravel(), j.ravel())
    b = np.sum(o * d, -1)
    disc = b * b - (np.sum(o * o, -1) - 0.64)
    chord = 2 * np.sqrt(np.maximum(disc, 0)).reshape(10, 12)
    t_hit = (-b - np.sqrt(np.maximum(disc, 0))).reshape(10, 12)
    solid, empty = chord > 0.1, disc.reshape(10, 12) < 0
    assert solid.sum() > 20 and empty.sum() > 20
    np.testing.assert_allclose(out["opacity"][solid], 1.0, atol=1e-3)
    np.testing.assert_allclose(out["opacity"][empty], 0.0, atol=1e-7)
    # expected depth: first bin (width 0.01) inside, plus the mean free path 1/200; none where
    # nothing is hit
    np.testing.assert_allclose(out["depth"][solid], t_hit[solid] + 0.005, atol=0.012)
    np.testing.assert_array_equal(out["depth"][empty], 0.0)
    np.testing.assert_allclose(out["rgb"][solid], np.tile([0.2, 0.5, 0.8], (solid.sum(), 1)),
                               atol=2e-3)
    np.testing.assert_allclose(out["rgb"][empty], 1.0, atol=1e-6)   # white background


@pytest.mark.parametrize("seed", [0, 1])
def test_classic_density_is_alive_at_initialization(seed):
    # With the paper's ReLU head, seed 0's fine network gave sigma = 0 at every random point
    # (the trunk features are >= 0, so w.h + b has one sign everywhere) and training never
    # started; the default softplus head must give sigma > 0 and a nonzero gradient everywhere.
    field = MLPField(dataclasses.replace(CLASSIC, seed=seed))
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1.5, 1.5, (3, 2000)).astype(np.float32)
    d = rng.normal(size=(3, 2000))
    d = (d / np.linalg.norm(d, axis=0)).astype(np.float32)
    for net in (field, field.coarse):
        sigma, _ = net(mi.Point3f(*p), mi.Vector3f(*d))
        assert np.array(sigma).min() > 1e-3


def test_a_wide_field_renders_in_chunks_its_width_allows(monkeypatch):
    """A field whose MLP is ``config.width`` wide renders at most CHUNK_ACTIVATION_FLOATS /
    width samples at a time, whatever chunk it is asked for (the integrator asks for 2^21),
    with the same image; a field without a width keeps the chunk it is given."""
    import drnerf.model as model_mod
    from drnerf.camera import Intrinsics, spherical_pose

    class WideSphere(SphereField):
        config = MLPFieldConfig(width=50)

    K = Intrinsics.from_camera_angle_x(0.9, 12, 10)
    c2w = spherical_pose(40.0, 25.0, 3.0)
    wide = Model(WideSphere(), StratifiedSampler(400), SceneBounds(2.0, 6.0))
    plain = Model(SphereField(), StratifiedSampler(400), SceneBounds(2.0, 6.0))
    assert wide._chunk_samples(1 << 21) == (1 << 26) // 50
    assert plain._chunk_samples(1 << 21) == 1 << 21
    assert wide._chunk_samples(1000) == 1000            # a smaller chunk stays as asked
    whole = wide.render_camera(c2w, K, bg="model", chunk_samples=1 << 21)
    monkeypatch.setattr(model_mod, "CHUNK_ACTIVATION_FLOATS", 50 * 400 * 7)
    assert wide._chunk_rays(1 << 21) == 7                 # 7 rays of 400 samples a chunk
    assert plain._chunk_rays(1 << 21) == (1 << 21) // 400
    capped = wide.render_camera(c2w, K, bg="model", chunk_samples=1 << 21)
    for k in whole:
        np.testing.assert_allclose(capped[k], whole[k], atol=1e-6)
