"""The optimizer: Adam from Dr.Jit, its saved state, and the learning-rate decay.

Adam's moments are kept by ``drjit.opt.Adam`` in its ``state`` dict. Dr.Jit 1.5 offers no
public call to read or set them, so :func:`adam_state_arrays` / :func:`load_adam_state` use
that dict's layout, which is Dr.Jit 1.5's::

    opt.state[name] = (value, promoted, lr, (t, m_t, v_t, v_max))

(t: ``UInt32`` step count, m_t / v_t: first and second moments, v_max: AMSGrad's maximum or
None). :func:`check_adam_layout` verifies that layout (and the Dr.Jit version, which
``pyproject.toml`` pins to 1.5.x) before either function touches it, so another Dr.Jit gives
one clear error instead of a wrong resume; ``tests/test_model.py`` checks a restored optimizer
takes the same step as the one it was saved from.
"""
from __future__ import annotations

import numpy as np

from drnerf.errors import UserError

#: Dr.Jit versions (major, minor) whose Adam state layout the functions below read.
ADAM_LAYOUT_VERSIONS = ((1, 5),)


def exponential_decay(lr0: float, factor: float, progress: float) -> float:
    """η = η_0 · factor^p: the learning rate after a fraction p of the decay horizon.

    Example: η_0 = 1e-3, factor 0.1, p = 0.5 → 3.16e-4."""
    return lr0 * factor ** progress


def make_adam(params: dict, lr: float, betas: tuple, eps: float):
    """``drjit.opt.Adam`` over ``params`` (``{name: mi.TensorXf}``)."""
    import drjit as dr

    return dr.opt.Adam(lr=lr, params=params, beta_1=betas[0], beta_2=betas[1], epsilon=eps)


def check_adam_layout(opt) -> None:
    """Raise :class:`UserError` unless ``opt`` is a Dr.Jit Adam with the documented layout."""
    import drjit as dr

    version = tuple(int(v) for v in dr.__version__.split(".")[:2])
    if version not in ADAM_LAYOUT_VERSIONS:
        raise UserError(f"drnerf reads Adam's moments in the layout of Dr.Jit "
                        f"{', '.join('%d.%d' % v for v in ADAM_LAYOUT_VERSIONS)}; this is Dr.Jit "
                        f"{dr.__version__}: install drjit 1.5 (pip install 'drjit~=1.5.0')")
    for key, entry in opt.state.items():
        if not (isinstance(entry, tuple) and len(entry) == 4 and isinstance(entry[3], tuple)
                and len(entry[3]) == 4):
            raise UserError(f"Adam state of {key!r} is not (value, promoted, lr, (t, m, v, "
                            "v_max)): Dr.Jit's optimizer changed; install drjit 1.5")


def adam_state_arrays(opt) -> dict:
    """``{'<param>/m', '<param>/v': float32, '<param>/t': uint32 [1]}`` of a Dr.Jit Adam."""
    check_adam_layout(opt)
    out = {}
    for key, (_, _, _, (t, m, v, _)) in opt.state.items():
        out[f"{key}/m"] = np.asarray(m.numpy(), dtype=np.float32)
        out[f"{key}/v"] = np.asarray(v.numpy(), dtype=np.float32)
        out[f"{key}/t"] = np.asarray(np.atleast_1d(t.numpy()), dtype=np.uint32)
    return out


def load_adam_state(opt, arrays: dict) -> None:
    """Restore moments saved by :func:`adam_state_arrays` into ``opt`` (same keys and sizes).

    Raises :class:`UserError` when a key is missing or a size differs."""
    import drjit as dr

    check_adam_layout(opt)
    for key, (value, promoted, lr, extra) in list(opt.state.items()):
        try:
            m, v, t = arrays[f"{key}/m"], arrays[f"{key}/v"], arrays[f"{key}/t"]
        except KeyError:
            raise UserError(f"checkpoint: no optimizer state for {key!r} "
                            "(written for another field?)") from None
        flat = type(value.array)
        n = dr.width(value.array)
        if m.size != n or v.size != n:
            raise UserError(f"checkpoint: optimizer state of {key!r} has {m.size} values, "
                            f"the parameter has {n}")
        UInt = dr.uint32_array_t(dr.leaf_t(flat))
        new_extra = (dr.opaque(UInt, int(t.reshape(-1)[0])), flat(m.reshape(-1)),
                     flat(v.reshape(-1)), extra[3])
        dr.make_opaque(new_extra[1], new_extra[2])
        opt.state[key] = (value, promoted, lr, new_extra)
