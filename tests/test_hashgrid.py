"""Tests of drnerf.hashgrid: the encoding against a float64 numpy reference, gradients
against central finite differences, seeds, checkpoints, config validation."""
import dataclasses

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from drnerf.errors import UserError
from drnerf.backend import ensure_expand_threshold
from drnerf.hashgrid import FAST, TABLE_KEY, HashGridConfig, HashGridField, encode_by_level

TINY = HashGridConfig(n_levels=3, n_features_per_level=2, log2_table_size=10, base_resolution=4,
                      finest_resolution=16, density_hidden=8, geo_features=4, colour_hidden=8,
                      colour_layers=2, sh_degree=2, aabb_min=(-1, -1, -1), aabb_max=(1, 1, 1))


def points_dirs(rng, n):
    p = rng.uniform(-0.95, 0.95, size=(n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return p, d


def to_mi(p, d):
    return mi.Point3f(*[mi.Float(p[:, k]) for k in range(3)]), \
        mi.Vector3f(*[mi.Float(d[:, k]) for k in range(3)])


# ------------------------------------------------------------------------------------------
# Independent float64 reference of the multiresolution hash encoding (Müller et al. 2022,
# with drjit.nn.HashGridEncoding's conventions: level l has scale s_l = N_min b^l - 1 and
# res_l = ceil(s_l) + 1 vertices per axis, x = p s_l + 0.5, dense index x + y res + z res^2
# while res^3 fits the level, else the XOR hash with primes (1, 2654435761, 805459861)
# modulo the level size; features interpolated trilinearly).
# ------------------------------------------------------------------------------------------

def level_layout(cfg):
    T = 2 ** cfg.log2_table_size
    sizes, scales = [], []
    for lvl in range(cfg.n_levels):
        s = np.float32(2.0 ** (lvl * np.log2(np.float32(cfg.per_level_scale)))) * \
            cfg.base_resolution - 1.0
        res = int(np.ceil(s)) + 1
        size = res ** 3
        size = -(-size // cfg.n_features_per_level) * cfg.n_features_per_level
        sizes.append(min(size, T))
        scales.append(float(s))
    return sizes, scales


def reference_encoding(table, cfg, x01):
    """h [N, L*F] from the flat table (float64), unit-cube points x01 [N, 3]."""
    F = cfg.n_features_per_level
    sizes, scales = level_layout(cfg)
    out = np.zeros((len(x01), cfg.n_levels * F))
    offset = 0
    primes = np.array([1, 2654435761, 805459861], dtype=np.uint64)
    for lvl, (size, s) in enumerate(zip(sizes, scales)):
        res = int(np.ceil(s)) + 1
        pos = x01 * s + 0.5
        p0 = np.floor(pos).astype(np.int64)
        w1 = pos - p0
        for corner in range(8):
            off = np.array([(corner >> k) & 1 for k in range(3)])
            v = (p0 + off).astype(np.uint64)
            w = np.prod(np.where(off == 1, w1, 1 - w1), axis=1)
            if res ** 3 <= size:
                idx = v[:, 0] + v[:, 1] * res + v[:, 2] * res * res
            else:
                h = np.zeros(len(v), dtype=np.uint64)
                for k in range(3):
                    h ^= (v[:, k] * primes[k]) & np.uint64(0xFFFFFFFF)
                idx = h
            idx = offset + (idx % np.uint64(size)).astype(np.int64)
            for f in range(F):
                out[:, lvl * F + f] += w * table[idx * F + f]
        offset += size
    return out


def test_encoding_matches_float64_reference(rng):
    cfg = dataclasses.replace(TINY, n_levels=4, finest_resolution=32)   # levels 3, 4 hashed
    field = HashGridField(cfg)
    sizes, _ = level_layout(cfg)
    assert field.n_table_params == sum(sizes) * cfg.n_features_per_level
    table = rng.uniform(-1, 1, size=field.n_table_params)
    field.load_params({TABLE_KEY: mi.TensorXf(table.astype(np.float32))})
    p, _ = points_dirs(rng, 200)
    x01 = (p + 1) / 2
    ours = np.asarray(mi.TensorXf(field.encoding(list(field.normalized(to_mi(p, p)[0])[0])))
                      .numpy()).T
    ref = reference_encoding(table.astype(np.float32).astype(np.float64), cfg, x01)
    np.testing.assert_allclose(ours, ref, atol=2e-5)


def _random_table_field(rng, cfg):
    field = HashGridField(cfg)
    field.load_params({TABLE_KEY: mi.TensorXf(
        rng.uniform(-1, 1, size=field.n_table_params).astype(np.float32))})
    return field


def _unit_points(rng, n):
    x = rng.uniform(0, 1, size=(n, 3))
    x[:3] = [[0, 0, 0], [1, 1, 1], [0, 1, 0.5]]          # the box's faces and corners
    return x, [mi.Float(x[:, k]) for k in range(3)]


def test_encoding_by_level_equals_drjit_encoding_bit_for_bit_and_the_reference(rng):
    """encode_by_level (one kernel per level) computes drjit.nn.HashGridEncoding's values
    exactly, on dense and hashed levels, at the fast config's 16 levels and 2^17 table too,
    and matches the float64 reference."""
    tiny = dataclasses.replace(TINY, n_levels=4, finest_resolution=32)   # levels 3, 4 hashed
    for cfg in (tiny, FAST):
        field = _random_table_field(rng, cfg)
        x01, x = _unit_points(rng, 2000)
        ours = encode_by_level(field.encoding, x)
        theirs = list(field.encoding(x))
        assert len(ours) == cfg.n_levels * cfg.n_features_per_level
        for a, b in zip(ours, theirs):
            np.testing.assert_array_equal(a.numpy(), b.numpy())
    field = _random_table_field(rng, tiny)
    x01, x = _unit_points(rng, 300)
    table = np.asarray(field.encoding.data.numpy(), np.float64)
    ours = np.stack([v.numpy() for v in encode_by_level(field.encoding, x)], axis=1)
    np.testing.assert_allclose(ours, reference_encoding(table, tiny, x01), atol=2e-5)


def _features_and_grads(field, x, weights, tangent, by_level, point_grads=False):
    """Features, d(Σ weights·features)/d table (reverse mode), the features' tangent for a
    table tangent (forward mode) and, with ``point_grads``, d(...)/d points."""
    table = field.encoding.data
    pts = mi.Point3f(*[mi.Float(v) for v in x])
    if point_grads:
        dr.enable_grad(pts)
    dr.enable_grad(table)
    h, _ = field._features(pts * 2.0 - 1.0, by_level=by_level)    # TINY's box is [-1, 1]^3
    dr.backward(dr.sum(sum(w * v for w, v in zip(weights, h))))
    grads = [np.asarray(dr.grad(table).numpy())]
    if point_grads:
        grads.append(np.stack([dr.grad(pts)[k].numpy() for k in range(3)]))
    dr.disable_grad(table)
    dr.enable_grad(table)
    h, _ = field._features(mi.Point3f(*[mi.Float(v) for v in x]) * 2.0 - 1.0,
                           by_level=by_level)
    dr.set_grad(table, tangent)
    dr.forward_to(*h)
    tangents = [np.asarray(dr.grad(v).numpy()) for v in h]
    dr.disable_grad(table)
    return [np.asarray(v.numpy()) for v in h], grads, tangents


def test_level_encoding_derivatives_equal_drjit_autodiff(rng):
    """The encoding's custom derivative (table gradients scattered one level per kernel)
    against Dr.Jit's automatic one of its own encoding: the same reverse-mode table gradient
    up to float rounding (the sums run in another order), the same forward-mode tangent, and,
    when the points carry gradients too (camera derivatives, pose refinement; the custom
    operation is not used then), the same point gradients."""
    field = _random_table_field(rng, dataclasses.replace(TINY, n_levels=4, finest_resolution=32))
    _, x = _unit_points(rng, 3000)
    x = [dr.clip(v, 0.01, 0.99) for v in x]
    n = field.config.n_levels * field.config.n_features_per_level
    weights = [mi.Float(rng.normal(size=3000).astype(np.float32)) for _ in range(n)]
    tangent = mi.Float(rng.normal(size=field.n_table_params).astype(np.float32))
    for point_grads in (False, True):
        h_dr, g_dr, t_dr = _features_and_grads(field, x, weights, tangent, False, point_grads)
        h_lv, g_lv, t_lv = _features_and_grads(field, x, weights, tangent, True, point_grads)
        for a, b in zip(h_dr, h_lv):
            np.testing.assert_array_equal(a, b)
        for a, b in zip(g_dr, g_lv):
            assert np.abs(a).max() > 1.0
            np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5 * np.abs(a).max())
        for a, b in zip(t_dr, t_lv):
            np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)


def test_table_gradient_matches_finite_differences(rng):
    field = HashGridField(TINY)
    table = rng.uniform(-0.5, 0.5, size=field.n_table_params).astype(np.float32)
    p, d = points_dirs(rng, 64)
    P, D = to_mi(p, d)
    target = mi.Color3f(0.2, 0.5, 0.7)

    def loss_of(tab):
        field.load_params({TABLE_KEY: tab})
        sigma, rgb = field(P, D)
        return dr.sum(dr.sum(dr.square(rgb - target))) + 1e-3 * dr.sum(sigma)

    def loss64(tab):      # the same loss summed in float64 (finite differences need it)
        sigma, rgb = (np.asarray(v.numpy(), np.float64) for v in
                      (field.load_params({TABLE_KEY: tab}) or field(P, D)))
        return np.sum((rgb - np.array([[0.2], [0.5], [0.7]])) ** 2) + 1e-3 * np.sum(sigma)

    tab = mi.TensorXf(table)
    dr.enable_grad(tab)
    loss = loss_of(tab)
    dr.backward(loss)
    grad = np.asarray(dr.grad(tab).numpy())
    # entries that the points touch most, plus some with zero gradient
    probe = list(np.argsort(-np.abs(grad))[:6]) + [int(np.argmin(np.abs(grad)))]
    eps = 1e-2
    for i in probe:
        fd = []
        for sgn in (1, -1):
            t2 = table.astype(np.float64).copy()
            t2[i] += sgn * eps
            fd.append(loss64(mi.TensorXf(t2.astype(np.float32))))
        fd = (fd[0] - fd[1]) / (2 * eps)
        assert abs(fd - grad[i]) <= 2e-2 * abs(grad[i]) + 2e-4, (i, fd, grad[i])


def test_mlp_weight_gradient_matches_finite_differences(rng):
    field = HashGridField(TINY)
    field.load_params({TABLE_KEY: mi.TensorXf(
        rng.uniform(-0.5, 0.5, size=field.n_table_params).astype(np.float32))})
    P, D = to_mi(*points_dirs(rng, 64))
    key = "colour.layers.0.weights"
    w0 = np.asarray(field.params[key].numpy(), dtype=np.float64)

    coeff = np.array([[0.3], [-0.2], [0.5]])

    def loss_of(w):
        field.load_params({key: w})
        _, rgb = field(P, D)
        return dr.sum(dr.sum(rgb * mi.Color3f(*[float(v) for v in coeff[:, 0]])))

    def loss64(w):
        field.load_params({key: w})
        return np.sum(np.asarray(field(P, D)[1].numpy(), np.float64) * coeff)

    w = mi.TensorXf(w0.astype(np.float32))
    dr.enable_grad(w)
    dr.backward(loss_of(w))
    g = np.asarray(dr.grad(w).numpy())
    for (r, c) in [(0, 0), (3, 2), (7, 5)]:
        fd = []
        for sgn in (1, -1):
            w2 = w0.copy()
            w2[r, c] += sgn * 3e-4      # small: activation kinks make larger steps inexact
            fd.append(loss64(mi.TensorXf(w2.astype(np.float32))))
        fd = (fd[0] - fd[1]) / 6e-4
        assert abs(fd - g[r, c]) <= 2e-2 * abs(g[r, c]) + 2e-4


def test_identical_seeds_identical_fields_and_outputs(rng):
    P, D = to_mi(*points_dirs(rng, 100))
    a, b = HashGridField(TINY), HashGridField(TINY)
    c = HashGridField(dataclasses.replace(TINY, seed=1))
    for k, v in a.state_arrays().items():
        np.testing.assert_array_equal(v, b.state_arrays()[k])
    sa, ca = a(P, D)
    sb, cb = b(P, D)
    sc, cc = c(P, D)
    np.testing.assert_array_equal(sa.numpy(), sb.numpy())
    np.testing.assert_array_equal(ca.numpy(), cb.numpy())
    assert np.max(np.abs(cc.numpy() - ca.numpy())) > 1e-4


def test_mlp_matches_float64_reference(rng):
    """g = W2 a(W1 h + b1) + b2, c = sigmoid(MLP_c([g; SH(d)])) with a(x) = max(x, 0.01 x),
    recomputed in numpy from the encoding's features and the weights."""
    field = HashGridField(TINY)
    for key, v in field.params.items():   # non-zero biases, so the negative branch is hit
        if key.endswith("bias"):
            field.load_params({key: mi.TensorXf(rng.uniform(-1, 1, v.shape).astype(np.float32))})
    p, d = points_dirs(rng, 40)
    P, D = to_mi(p, d)
    sigma, rgb = field(P, D)
    prm = {k: np.asarray(v.numpy(), np.float64) for k, v in field.params.items()}
    act = lambda x: np.where(x >= 0, x, 0.01 * x)
    lin = lambda name, i, x: prm[f"{name}.layers.{i}.weights"] @ x + \
        prm[f"{name}.layers.{i}.bias"][:, None]
    h = np.asarray(mi.TensorXf(mi.ArrayXf(field._features(P)[0])).numpy(), np.float64)
    g = lin("density", 2, act(lin("density", 0, h)))
    sh = np.asarray(mi.TensorXf(mi.ArrayXf(field._sh(D, 40))).numpy(), np.float64)
    x = np.concatenate([g, sh], axis=0)
    for i in range(TINY.colour_layers):
        x = act(lin("colour", 2 * i, x))
    c = 1 / (1 + np.exp(-lin("colour", 2 * TINY.colour_layers, x)))
    np.testing.assert_allclose(sigma.numpy(), np.exp(g[0]), rtol=1e-4)
    np.testing.assert_allclose(rgb.numpy(), c, atol=1e-5)


@pytest.mark.parametrize("activation", [None, "relu"], ids=["default", "relu"])
def test_hidden_units_pass_gradient_when_every_input_is_negative(rng, activation):
    """The colour MLP must not be able to die: with every first-layer pre-activation pushed
    below 0 (bias -100) the colour still sends gradient to those biases with the default
    (leaky) activation; with ReLU the gradient is exactly 0 (a dead layer never recovers),
    while the same units with bias +100 do get gradient."""
    cfg = TINY if activation is None else dataclasses.replace(TINY, activation=activation)
    field = HashGridField(cfg)
    P, D = to_mi(*points_dirs(rng, 64))
    key = "colour.layers.0.bias"
    n = field.params[key].shape[0]
    grads = []
    for b in (-100.0, 100.0):
        bias = dr.full(mi.TensorXf, b, (n,))
        dr.enable_grad(bias)
        field.load_params({key: bias})
        _, rgb = field(P, D)
        dr.backward(dr.sum(rgb.x + rgb.y + rgb.z))
        grads.append(np.asarray(dr.grad(bias).numpy(), np.float64))
    neg, pos = grads
    assert np.all(pos != 0)
    if activation == "relu":
        assert np.all(neg == 0)
    else:
        assert np.all(neg != 0)


def test_outputs_ranges_and_outside_box(rng):
    field = HashGridField(TINY)
    P = mi.Point3f([0.0, 5.0, -1.5], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    D = mi.Vector3f(0, 0, 1)
    sigma, rgb = field(P, D)
    s = sigma.numpy()
    assert s[0] > 0 and s[1] == 0 and s[2] == 0           # σ = 0 outside the box
    assert np.all((rgb.numpy() > 0) & (rgb.numpy() < 1))
    np.testing.assert_allclose(field.density(P).numpy(), s, rtol=1e-6)


def test_state_round_trip_and_bad_state(rng):
    field = HashGridField(TINY)
    field.load_params({TABLE_KEY: mi.TensorXf(
        rng.uniform(-1, 1, size=field.n_table_params).astype(np.float32))})
    arrays = field.state_arrays()
    back = HashGridField.from_state(dataclasses.asdict(TINY), arrays)
    P, D = to_mi(*points_dirs(rng, 50))
    np.testing.assert_array_equal(back(P, D)[1].numpy(), field(P, D)[1].numpy())
    bad = dict(arrays)
    bad[TABLE_KEY] = bad[TABLE_KEY][:-2]
    with pytest.raises(UserError, match="shape"):
        HashGridField.from_state(TINY, bad)
    with pytest.raises(UserError, match="lacks"):
        HashGridField.from_state(TINY, {})


def test_config_validation_and_levels():
    with pytest.raises(UserError, match="log2_table_size"):
        HashGridConfig(log2_table_size=40)
    with pytest.raises(UserError, match="aabb_min < aabb_max"):
        HashGridConfig(aabb_min=(1, 1, 1), aabb_max=(0, 2, 2))
    with pytest.raises(UserError, match="unknown keys"):
        HashGridConfig.from_dict({"bogus": 1})
    # b = (512 / 16)^(1/15) = 2^(1/3)
    assert HashGridConfig().per_level_scale == pytest.approx(2 ** (1 / 3), rel=1e-12)
    cfg = HashGridConfig.from_dict(dataclasses.asdict(HashGridConfig(aabb_min=[-2, -2, -2])))
    assert cfg.aabb_min == (-2.0, -2.0, -2.0)


def test_expand_threshold_raised_above_table():
    """Raised to the next power of two above the table, never lowered (the conftest fixture
    restores the global value after the test)."""
    dr.set_expand_threshold(1 << 20)
    ensure_expand_threshold(3_000_000)
    assert dr.expand_threshold() == 1 << 22
    ensure_expand_threshold(10)                               # never lowered
    assert dr.expand_threshold() == 1 << 22
    HashGridField(TINY)                                       # a small table: unchanged
    assert dr.expand_threshold() == 1 << 22


def test_legacy_flat_occupancy_keys_are_read():
    """Version-1 checkpoints kept the occupancy settings flat in the field config."""
    old = {k: v for k, v in dataclasses.asdict(HashGridConfig()).items() if k != "occupancy"}
    old.update(n_samples=48, grid_resolution=32, grid_decay=0.8, termination_start=8)
    cfg = HashGridConfig.from_dict(old)
    assert (cfg.occupancy.n_samples, cfg.occupancy.resolution, cfg.occupancy.decay,
            cfg.occupancy.termination_start) == (48, 32, 0.8, 8)
    assert HashGridConfig.from_dict(dataclasses.asdict(cfg)) == cfg


def test_inference_path_matches_training_path(rng):
    """Without gradients the MLPs run as cooperative vectors: same σ and colour (and
    density() gives the σ of the whole field)."""
    field = HashGridField(TINY)
    field.load_params({TABLE_KEY: mi.TensorXf(
        rng.uniform(-1, 1, size=field.n_table_params).astype(np.float32))})
    P, D = to_mi(*points_dirs(rng, 300))
    params = {k: dr.detach(v) for k, v in field.params.items()}
    for v in params.values():
        dr.enable_grad(v)
    field.load_params(params)
    assert not field._inference()
    s_ad, c_ad = field(P, D)
    d_ad = field.density(P)
    with dr.suspend_grad():
        assert field._inference()
        s_in, c_in = field(P, D)
        d_in = field.density(P)
    np.testing.assert_allclose(s_in.numpy(), s_ad.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(d_in.numpy(), d_ad.numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(c_in.numpy(), c_ad.numpy(), atol=1e-5)
    # density() runs the density MLP cut to its σ row: the same values as the whole MLP's
    np.testing.assert_array_equal(d_in.numpy(), s_in.numpy())
    assert field._sigma_net()["layers.2.weights"].shape == (1, TINY.density_hidden)


def _traced_and_frozen(field, P, D, monkeypatch):
    """(σ, rgb, density) of the gradient-free field traced every call, then frozen."""
    import drnerf.hashgrid as hg

    out = []
    for frozen in (False, True):
        monkeypatch.setattr(hg, "FREEZE_INFERENCE", frozen)
        with dr.suspend_grad():
            s, c = field(P, D)
            d = field.density(P)
            out.append((s.numpy(), c.numpy(), d.numpy()))
    return out


def test_frozen_inference_equals_traced_at_any_width_and_follows_new_weights(rng, monkeypatch):
    """The frozen primal field (dr.freeze, replayed at other batch widths) returns exactly
    the traced field's values, for one direction per point or one for all, and after new
    weights are loaded it returns the new field's values, not replayed old ones."""
    field = HashGridField(TINY)
    for n in (300, 37, 1000, 1):
        P, D = to_mi(*points_dirs(rng, n))
        for dirs in (D, mi.Vector3f(0.0, 0.6, 0.8)):
            traced, frozen = _traced_and_frozen(field, P, dirs, monkeypatch)
            for a, b in zip(traced, frozen):
                np.testing.assert_array_equal(a, b)
    before = frozen
    new = {k: mi.TensorXf(np.asarray(v.numpy()) + rng.normal(0, 0.3, size=v.shape)
                          .astype(np.float32)) for k, v in field.params.items()}
    field.load_params(new)
    traced, frozen = _traced_and_frozen(field, P, mi.Vector3f(0.0, 0.6, 0.8), monkeypatch)
    for a, b, old in zip(traced, frozen, before):
        np.testing.assert_array_equal(a, b)
        assert not np.array_equal(b, old)
    # coarse-to-fine level weights (read by the body as an input) take effect too
    P, D = to_mi(*points_dirs(rng, 500))
    plain = _traced_and_frozen(field, P, D, monkeypatch)[1]
    field.level_weights = mi.Float([1.0, 0.5, 0.0])
    traced, frozen = _traced_and_frozen(field, P, D, monkeypatch)
    for a, b, old in zip(traced, frozen, plain):
        np.testing.assert_array_equal(a, b)
        assert not np.array_equal(b, old)
    assert set(field._frozen_fns) == {("full", True), ("density", True)}


def test_gradient_free_field_by_level_equals_one_encoding_kernel(rng, monkeypatch):
    """The gradient-free field (frozen or traced) with its encoding one level per kernel
    returns the values of Dr.Jit's one-kernel encoding, bit for bit; each setting keeps its
    own frozen recordings."""
    import drnerf.hashgrid as hg

    field = _random_table_field(rng, dataclasses.replace(TINY, n_levels=4, finest_resolution=32))
    P, D = to_mi(*points_dirs(rng, 700))
    out = {}
    for by_level in (False, True):
        monkeypatch.setattr(hg, "BY_LEVEL", by_level)
        out[by_level] = _traced_and_frozen(field, P, D, monkeypatch)
    for a, b in zip(out[False], out[True]):
        for u, v in zip(a, b):
            np.testing.assert_array_equal(u, v)
    assert set(field._frozen_fns) == {(k, b) for k in ("full", "density") for b in (False, True)}


def test_config_dicts_without_activation_are_relu_fields():
    """Checkpoints saved before the activation option existed were trained with ReLU."""
    d = dataclasses.asdict(TINY)
    assert HashGridConfig.from_dict(d).activation == "leaky_relu" == TINY.activation
    del d["activation"]
    assert HashGridConfig.from_dict(d).activation == "relu"
    with pytest.raises(UserError, match="activation"):
        dataclasses.replace(TINY, activation="tanh")


def test_density_unit_by_hand():
    """The power of ten nearest half the box's shortest side: 1 for lego's box (shortest
    side 1.375), the default box and a floor to the horizon (22 x 2.19 x 22), 100 and 0.01
    for boxes scaled by 100 and 0.01."""
    from drnerf.hashgrid import density_unit_for

    lego = np.array([[-1.2, -1.2, -0.62], [1.2, 1.2, 0.755]])
    assert density_unit_for(lego) == 1.0
    assert density_unit_for([[-1.5] * 3, [1.5] * 3]) == 1.0
    assert density_unit_for([[-11, 0, -11], [11, 2.19, 11]]) == 1.0
    assert density_unit_for(100 * lego) == 100.0 and density_unit_for(0.01 * lego) == 0.01
    # the band of unit 1 ends at 2 * 10^(+-0.5): 0.632 and 6.32
    assert density_unit_for([[0] * 3, [0.64] * 3]) == 1.0
    assert density_unit_for([[0] * 3, [0.62] * 3]) == 0.1
    assert density_unit_for([[0] * 3, [6.4] * 3]) == 10.0


def test_a_scaled_world_with_its_density_unit_has_the_same_optical_depths(rng):
    """The same parameters over a box scaled by 100 with density unit 100: at the scaled
    points σ is a hundredth, so σ times a scaled step (the optical depth a renderer sees) is
    the same; the colours are the same."""
    scaled = dataclasses.replace(TINY, aabb_min=(-100, -100, -100), aabb_max=(100, 100, 100),
                                 density_unit=100.0)
    a = HashGridField(TINY)
    a.load_params({TABLE_KEY: mi.TensorXf(
        rng.uniform(-1, 1, size=a.n_table_params).astype(np.float32))})
    b = HashGridField.from_state(dataclasses.asdict(scaled), a.state_arrays())
    p, d = points_dirs(rng, 200)
    sa, ca = a(*to_mi(p, d))
    sb, cb = b(*to_mi(100.0 * p, d))
    np.testing.assert_allclose(sb.numpy() * 100.0, sa.numpy(), rtol=1e-5)
    np.testing.assert_allclose(cb.numpy(), ca.numpy(), atol=1e-6)
    assert np.max(sa.numpy()) > 0


def test_new_model_measures_density_in_its_box_unit():
    from drnerf.bounds import SceneBounds
    from drnerf.model import new_model

    big = new_model("fast", SceneBounds(aabb=((-300.0, -200.0, -300.0), (300.0, 250.0, 300.0))))
    assert big.field.config.density_unit == 100.0
    lego = new_model("fast", SceneBounds(aabb=((-1.2, -1.2, -0.62), (1.2, 1.2, 0.755))))
    assert lego.field.config.density_unit == 1.0


def test_hdr_colours_are_exp_of_the_sigmoids_logit_in_both_paths(rng):
    """colour_activation='exp': the same weights give colour exp(min(x, 8) - 1) where the
    sigmoid field gives sigmoid(x) (x recovered from the sigmoid field's colour), in the
    training path and the cooperative-vector inference path alike; hdr_colour by hand
    (above 1 from x = 1 on, clamped at 8); the option is validated and kept through
    from_dict (a config saved before it is a sigmoid field)."""
    from drnerf.hashgrid import hdr_colour

    table = rng.uniform(-1, 1, size=HashGridField(TINY).n_table_params).astype(np.float32)
    fields = {}
    for act in ("sigmoid", "exp"):
        f = HashGridField(dataclasses.replace(TINY, colour_activation=act))
        f.load_params({TABLE_KEY: mi.TensorXf(table)})
        fields[act] = f
    P, D = to_mi(*points_dirs(rng, 200))
    for grad in (True, False):
        outs = {}
        for act, f in fields.items():
            params = {k: dr.detach(v) for k, v in f.params.items()}
            if grad:
                for v in params.values():
                    dr.enable_grad(v)
            f.load_params(params)
            if grad:
                outs[act] = np.asarray(f(P, D)[1].numpy())
            else:
                with dr.suspend_grad():
                    assert f._inference()
                    outs[act] = np.asarray(f(P, D)[1].numpy())
        s = np.clip(outs["sigmoid"].astype(np.float64), 1e-7, 1 - 1e-7)
        x = np.log(s / (1 - s))
        np.testing.assert_allclose(outs["exp"], np.exp(np.minimum(x, 8.0) - 1.0), rtol=2e-4)
    x = mi.Float(-3.0, 0.0, 3.0, 20.0)
    np.testing.assert_allclose(hdr_colour(x).numpy(), np.exp([-4.0, -1.0, 2.0, 7.0]), rtol=1e-6)
    with pytest.raises(UserError, match="colour_activation must be sigmoid or exp"):
        dataclasses.replace(TINY, colour_activation="relu")
    d = dataclasses.asdict(dataclasses.replace(TINY, colour_activation="exp"))
    assert HashGridConfig.from_dict(d).colour_activation == "exp"
    d.pop("colour_activation")
    assert HashGridConfig.from_dict(d).colour_activation == "sigmoid"   # saved before it
