"""Tests of drnerf.fused_mlp: the per-point MLP and its custom derivative against float64
numpy backpropagation and Dr.Jit's tensor mode, in reverse and forward mode, and inside the
hash-grid field."""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest
from drjit import nn

import drnerf.hashgrid as hashgrid
from drnerf.fused_mlp import mlp_layers, mlp_rows
from drnerf.hashgrid import HashGridConfig, HashGridField

TINY = HashGridConfig(n_levels=3, n_features_per_level=2, log2_table_size=10, base_resolution=4,
                      finest_resolution=16, density_hidden=8, geo_features=4, colour_hidden=8,
                      colour_layers=2, sh_degree=2, aabb_min=(-1, -1, -1), aabb_max=(1, 1, 1))


def make_net(rng, sizes, act):
    """A drjit.nn Sequential with random weights and biases (biases of both signs, so some
    pre-activations are negative)."""
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(act())
    net = nn.Sequential(*layers).alloc(mi.TensorXf)
    for i in range(0, len(net.layers), 2):
        n_out, n_in = net.layers[i].weights.shape
        w = rng.normal(0, 0.7, (n_out, n_in)).astype(np.float32)
        net[f"layers.{i}.weights"] = mi.TensorXf(w)
        net[f"layers.{i}.bias"] = mi.TensorXf(rng.uniform(-0.5, 0.5, n_out).astype(np.float32))
    return net


def numpy_backprop(net, X, C, slope):
    """Float64 y = MLP(X) (X [n_in, N]) and the gradients of loss = sum(C * y) with respect to
    every weight, bias and X, by the chain rule."""
    linear = net.layers[0::2]
    Ws = [np.asarray(layer.weights.numpy(), np.float64) for layer in linear]
    bs = [np.asarray(layer.bias.numpy(), np.float64) for layer in linear]
    A, Z = [X], []
    for i, (W, b) in enumerate(zip(Ws, bs)):
        z = W @ A[-1] + b[:, None]
        Z.append(z)
        if i < len(Ws) - 1:
            A.append(np.where(z > 0, z, slope * z))
    G, grads = C, [None] * len(Ws)
    for i in reversed(range(len(Ws))):
        grads[i] = (G @ A[i].T, G.sum(1))
        G = Ws[i].T @ G
        if i > 0:
            G = G * np.where(Z[i - 1] > 0, 1.0, slope)
    return Z, grads, G


@pytest.mark.parametrize("act,slope", [(nn.LeakyReLU, 0.01), (nn.ReLU, 0.0)],
                         ids=["leaky_relu", "relu"])
def test_values_and_reverse_gradients_match_float64_backprop(rng, act, slope):
    net = make_net(rng, [5, 8, 8, 3], act)
    N = 300
    X = rng.normal(size=(5, N))
    C = rng.normal(size=(3, N))
    Z, grads_ref, gx_ref = numpy_backprop(net, X, C, slope)
    y_ref = Z[-1]
    # both branches of the activation are taken in both hidden layers
    assert all((z < 0).mean() > 0.2 and (z > 0).mean() > 0.2 for z in Z[:-1])

    params = [p for wb in mlp_layers(net)[0] for p in wb]
    for p in params:
        dr.enable_grad(p)
    rows = [mi.Float(X[k].astype(np.float32)) for k in range(5)]
    for r in rows:
        dr.enable_grad(r)
    y = mlp_rows(net, rows)
    np.testing.assert_allclose(np.array([v.numpy() for v in y]), y_ref, rtol=1e-4, atol=1e-5)
    loss = sum(dr.sum(v * mi.Float(C[k].astype(np.float32))) for k, v in enumerate(y))
    dr.backward(loss)
    for (W, b), (gW, gb) in zip(mlp_layers(net)[0], grads_ref):
        np.testing.assert_allclose(dr.grad(W).numpy(), gW, rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(dr.grad(b).numpy(), gb, rtol=1e-4, atol=1e-3)
    gx = np.array([dr.grad(r).numpy() for r in rows])
    np.testing.assert_allclose(gx, gx_ref, rtol=1e-4, atol=1e-5)


def test_forward_mode_tangents_equal_tensor_mode(rng):
    net = make_net(rng, [4, 8, 2], nn.LeakyReLU)
    N = 200
    X = rng.normal(size=(4, N)).astype(np.float32)
    tangents = {k: rng.normal(size=v.shape).astype(np.float32) for k, v in net.items()}
    tx = rng.normal(size=(4, N)).astype(np.float32)

    def tangent_out(fused):
        for k in list(net.keys()):
            v = mi.TensorXf(dr.detach(net[k]))
            dr.enable_grad(v)
            dr.set_grad(v, mi.TensorXf(tangents[k]))
            net[k] = v
        rows = [mi.Float(X[k]) for k in range(4)]
        for k, r in enumerate(rows):
            dr.enable_grad(r)
            dr.set_grad(r, mi.Float(tx[k]))
        if fused:
            y = mlp_rows(net, rows)
        else:
            t = net(mi.TensorXf(mi.ArrayXf(rows)))
            y = [mi.Float(t[i].array) for i in range(2)]
        dr.forward_to(y)
        return np.array([dr.grad(v).numpy() for v in y])

    ref = tangent_out(False)
    assert np.abs(ref).max() > 0.1
    np.testing.assert_allclose(tangent_out(True), ref, rtol=1e-4, atol=1e-4)


def test_field_training_gradients_equal_tensor_mode(rng, monkeypatch):
    """A training loss through the hash-grid field: every parameter's gradient (table, both
    MLPs) with the fused MLPs equals the one through Dr.Jit's tensor mode."""
    field = HashGridField(TINY)
    field.load_params({hashgrid.TABLE_KEY: mi.TensorXf(
        rng.uniform(-0.5, 0.5, size=field.n_table_params).astype(np.float32))})
    p = rng.uniform(-0.9, 0.9, size=(256, 3))
    d = rng.normal(size=(256, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    P = mi.Point3f(*[mi.Float(p[:, k]) for k in range(3)])
    D = mi.Vector3f(*[mi.Float(d[:, k]) for k in range(3)])

    def grads(fused):
        monkeypatch.setattr(hashgrid, "FUSED_MLP", fused)
        params = {k: mi.TensorXf(dr.detach(v)) for k, v in field.params.items()}
        for v in params.values():
            dr.enable_grad(v)
        field.load_params(params)
        sigma, rgb = field(P, D)
        dr.backward(dr.sum(dr.log(sigma + 1.0)) + dr.sum(dr.sum(rgb * mi.Color3f(0.3, -0.2, 0.5))))
        return {k: np.asarray(dr.grad(v).numpy()) for k, v in params.items()}

    ref, got = grads(False), grads(True)
    assert set(ref) == set(got) and len(ref) > 2
    for k in ref:
        assert np.abs(ref[k]).max() > 0, k
        np.testing.assert_allclose(got[k], ref[k], rtol=1e-4,
                                   atol=1e-5 * max(1.0, np.abs(ref[k]).max()), err_msg=k)


def test_mlp_layers_of_the_fields_and_bad_networks():
    field = HashGridField(TINY)
    layers, slope = mlp_layers(field.colour_net)
    assert slope == 0.01 and [w.shape for w, _ in layers] == [(8, 8), (8, 8), (3, 8)]
    with pytest.raises(ValueError, match="layer 1 is Tanh"):
        mlp_layers(nn.Sequential(nn.Linear(2, 2), nn.Tanh(), nn.Linear(2, 1)).alloc(mi.TensorXf))
    with pytest.raises(ValueError, match="one activation kind"):
        mlp_layers(nn.Sequential(nn.Linear(2, 2), nn.ReLU(), nn.Linear(2, 2), nn.LeakyReLU(),
                                 nn.Linear(2, 1)).alloc(mi.TensorXf))
