"""A small MLP evaluated per point, with a derivative of our own.

In Dr.Jit's tensor mode every ``drjit.nn.Linear`` layer of a training step is a GEMM, and its
reverse-mode derivative two more: one for the weight gradient, one for the input gradient.
For the instant-NGP field's 32-wide layers over 20k points these GEMMs were the largest share
of a CPU training step (about 16 of 55 ms), since each reads and writes whole activation
matrices for a contraction of only 32.

:func:`mlp_rows` evaluates the same network as a cooperative-vector program instead: all layers
for a point in one kernel, the hidden activations stored for the derivative. Its
``dr.CustomOp`` derivative computes

- the input gradient per point (``W^T g`` through the layers, again cooperative vectors);
- each layer's weight gradient ``dW = G A^T`` (G: the layer's output gradients, A: its inputs,
  one column per point) as one GEMM, and the bias gradient as row sums of G.

So one GEMM per layer remains where there were three. Forward mode (tangents of the weights
and inputs) uses tensor GEMMs: it is rare (tests, analysis), and plain.

The network is a ``drjit.nn.Sequential`` of ``Linear`` layers with ``ReLU`` or ``LeakyReLU``
between them (the fields' :func:`drnerf.hashgrid._mlp`). Values equal the tensor-mode network
up to the order of float sums (``tests/test_fused_mlp.py``).
"""

from __future__ import annotations

import functools


def mlp_layers(net) -> tuple:
    """``([(W, b), ...], slope)`` of a ``drjit.nn.Sequential`` alternating ``Linear`` layers
    (``W: TensorXf[out, in]``, ``b: TensorXf[out]``) and one kind of activation: ReLU
    (slope 0) or LeakyReLU (its negative slope). Raises ``ValueError`` for other networks."""
    from drjit import nn

    layers, slopes = [], set()
    for i, layer in enumerate(net.layers):
        if i % 2 == 0:
            if not isinstance(layer, nn.Linear) or layer.bias is None:
                raise ValueError(f"mlp_layers: layer {i} is {type(layer).__name__}, expected a "
                                 "Linear layer with a bias")
            layers.append((layer.weights, layer.bias))
        elif isinstance(layer, nn.LeakyReLU):
            slopes.add(float(layer.negative_slope))
        elif isinstance(layer, nn.ReLU):
            slopes.add(0.0)
        else:
            raise ValueError(f"mlp_layers: layer {i} is {type(layer).__name__}, expected "
                             "ReLU or LeakyReLU")
    if len(net.layers) % 2 == 0 or len(slopes) > 1:
        raise ValueError("mlp_layers: expected Linear (activation Linear)*, one activation kind")
    return layers, (slopes.pop() if slopes else 0.0)


def mlp_rows(net, rows: list) -> list:
    """The network ``net`` (see :func:`mlp_layers`) at the points whose inputs are ``rows``
    (a list of ``n_in`` ``mi.Float[N]``): its ``n_out`` outputs, a list of ``mi.Float[N]``.
    Differentiable with respect to the layers' weights and biases and to ``rows`` (reverse
    and forward mode) through :func:`fused_mlp_op`'s custom derivative."""
    import drjit as dr

    layers, slope = mlp_layers(net)
    return list(dr.custom(fused_mlp_op(), [list(wb) for wb in layers], list(rows), slope=slope))


def _act(v, slope: float):
    import drjit as dr
    return dr.maximum(v, 0.0) if slope == 0.0 else dr.maximum(v, 0.0) + dr.minimum(v, 0.0) * slope


def _act_grad(g, a, slope: float):
    """g times the activation's derivative, from the activation's output a (same sign as its
    input for slope >= 0)."""
    import drjit as dr
    return dr.select(a > 0.0, g, g * slope)


def stack_rows(rows):
    """A ``TensorXf[len(rows), N]`` whose rows are the ``mi.Float[N]`` in ``rows``. Unlike
    :func:`drnerf.encoding.tensor_from_arrays` it neither broadcasts widths nor concatenates:
    Dr.Jit writes the rows straight into the tensor, which in this module's kernels measured
    4-10 % faster per forward and backward pass of the fast config's MLPs."""
    import mitsuba as mi
    return mi.TensorXf(mi.ArrayXf(rows))


def split_rows(t) -> list:
    """The rows of a ``TensorXf[C, N]`` as ``C`` ``mi.Float[N]`` (slices of the tensor; cf.
    :func:`drnerf.encoding.arrays_from_tensor`, which gathers with an opaque width)."""
    import mitsuba as mi
    return [mi.Float(t[i].array) for i in range(t.shape[0])]


@functools.lru_cache(maxsize=None)
def fused_mlp_op():
    """The ``dr.CustomOp`` class (made once a variant is set) of :func:`mlp_rows`."""
    import drjit as dr
    import mitsuba as mi
    from drjit import nn

    class FusedMLP(dr.CustomOp):
        def eval(self, params, rows, slope=0.0):
            self.params, self.slope = params, slope
            views = nn.pack(*[v for wb in params for v in wb], layout="training")
            self.views = [(views[2 * i], views[2 * i + 1]) for i in range(len(params))]
            # each layer's input as a TensorXf[n_in, N] for its weight gradient: the hidden
            # activations are written by the forward kernel itself, straight into tensors
            self.inputs, a = [stack_rows(list(rows))], list(rows)
            for i, (w, b) in enumerate(self.views):
                z = list(nn.matvec(w, nn.CoopVec(a), b))
                if i == len(self.views) - 1:
                    a = z
                else:
                    a = [_act(v, slope) for v in z]
                    self.inputs.append(stack_rows(a))
            dr.eval(self.inputs, a)         # one kernel: every layer of every point
            return a

        def backward(self):
            g = [mi.Float(v) for v in self.grad_out()]
            grads = [None] * len(self.views)
            for i in reversed(range(len(self.views))):
                G = stack_rows(g)
                dr.eval(G)
                grads[i] = [dr.matmul(G, self.inputs[i], Bt=True), dr.sum(G, axis=1)]
                ga = list(nn.matvec(self.views[i][0], nn.CoopVec(split_rows(G)),
                                    transpose=True))
                g = ga if i == 0 else [_act_grad(v, a, self.slope)
                                       for v, a in zip(ga, split_rows(self.inputs[i]))]
            dr.eval(g)
            self.set_grad_in("params", grads)
            self.set_grad_in("rows", g)

        def forward(self):
            dparams, drows = self.grad_in("params"), self.grad_in("rows")
            A, dA = self.inputs[0], stack_rows(list(drows))
            for i, ((w, b), (dw, db)) in enumerate(zip(self.params, dparams)):
                dz = (dr.matmul(mi.TensorXf(dw), A) + dr.matmul(mi.TensorXf(w), dA)
                      + dr.reshape(mi.TensorXf(db), (w.shape[0], 1)))
                if i == len(self.params) - 1:
                    self.set_grad_out(split_rows(dz))
                    return
                A = self.inputs[i + 1]
                dA = stack_rows([_act_grad(v, a, self.slope)
                                 for v, a in zip(split_rows(dz), split_rows(A))])

        def name(self):
            return "FusedMLP"

    return FusedMLP
