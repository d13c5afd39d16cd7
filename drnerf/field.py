"""Radiance fields: the Field protocol, the classic NeRF MLP, and the field registry.

A *field* maps 3-D points and unit view directions to a density and a colour:

    F(x, d) = (σ, c),   x: mi.Point3f[N],  d: mi.Vector3f[N]  →  σ: mi.Float[N] ≥ 0,  c: mi.Color3f[N] ∈ [0, 1]

Every field class (this module's :class:`MLPField`, ``drnerf.hashgrid.HashGridField``, ...)
implements the :class:`Field` protocol, and the trainer, ``drnerf render`` and the ``nerf``
Mitsuba plugin use only that protocol. Fields are chosen by name through :data:`FIELDS`
(``classic``, ``fast``, ``hashgrid``); :func:`make_field` builds a freshly initialised one and
``drnerf.model.load_model`` a trained one (with its sampler).

The classic field (Mildenhall et al. 2020, appendix A), written out::

    γ_L(p) = (p, sin(2^0 p), cos(2^0 p), ..., sin(2^(L-1) p), cos(2^(L-1) p))   (no π, as the paper's code)
    h_0 = γ_10(x)                                      63 rows
    h_k = ReLU(W_k [h_{k-1}; γ_10(x) if k = 5] + b_k)  k = 1..8, 256 wide (skip: input re-enters layer 5)
    σ   = softplus(w_σ h_8 + b_σ)                      (the paper: ReLU; see density_activation)
    f   = W_f h_8 + b_f                                256 features, no activation
    c   = sigmoid(W_c ReLU(W_d [f; γ_4(d)] + b_d) + b_c)   128-wide view branch, 27 direction rows

The classic config holds two such networks: ``coarse`` (evaluated at 64 stratified samples) and
``fine`` (at the 64 + 128 merged samples of hierarchical sampling); ``field(x, d)`` is the fine
network, ``field.coarse(x, d)`` the coarse one. Both are trained with the summed loss.

Networks run in Dr.Jit *tensor mode*: activations are ``mi.TensorXf[C, N]`` (one column per
point) and each layer is one GEMM ``W @ h`` (on the LLVM backend the fastest way to train
these widths).
"""
from __future__ import annotations

import dataclasses
import importlib
import math
from dataclasses import dataclass
from typing import Callable, Mapping, Protocol, runtime_checkable

import numpy as np

from drnerf.config import check_config, dataclass_from_dict
from drnerf.errors import UserError


# --------------------------------------------------------------------------------------------
# The protocol every field implements
# --------------------------------------------------------------------------------------------

@runtime_checkable
class Field(Protocol):
    """What the trainer, the renderer and the ``nerf`` plugin need from a field.

    - ``field(points, dirs) -> (sigma, rgb)``: points ``mi.Point3f[N]`` (world space), dirs
      ``mi.Vector3f[N]`` (unit) → ``sigma: mi.Float[N]`` (density ≥ 0, per world unit) and
      ``rgb: mi.Color3f[N]`` in [0, 1] (the dataset's colour space). Differentiable w.r.t.
      :attr:`params` (and the inputs).
    - ``params``: ``dict[str, mi.TensorXf]``, everything the optimizer trains (fresh dict each
      call; the tensors are the field's own).
    - ``load_params(mapping)``: take new values for the keys of ``params`` from a dict or a
      ``drjit.opt.Optimizer`` (keys missing there stay, unknown keys are ignored).
    - ``config``: a frozen dataclass with a ``name`` (the :data:`FIELDS` key) and a ``seed``;
      ``dataclasses.asdict(config)`` is its JSON form.
    - ``state_arrays() -> dict[str, np.ndarray]`` (float32) and the classmethod
      ``from_state(config | dict, arrays) -> field``: round trip for ``.npz`` checkpoints.

    Optional, used when present:
    - ``coarse(points, dirs)``: a second (proposal) network with the same signature; the
      hierarchical sampler (``drnerf.samplers.HierarchicalSampler``) uses it.
    - ``density(points) -> mi.Float[N]``: σ only (occupancy-grid updates).
    - ``make_sampler(bounds) -> sampler``: the sampling strategy this field wants (see
      ``drnerf.samplers.make_sampler``).
    """

    config: object

    def __call__(self, points, dirs): ...

    @property
    def params(self) -> dict: ...

    def load_params(self, params: Mapping) -> None: ...

    def state_arrays(self) -> dict: ...


# --------------------------------------------------------------------------------------------
# Configuration of the MLP fields
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MLPFieldConfig:
    """Architecture of :class:`MLPField` and its sampling (saved as JSON beside every run).

    The defaults are the paper's (``classic``); :data:`MLP` is the small ``mlp`` preset.
    """

    #: Registry name (:data:`FIELDS` key) this config came from.
    name: str = "classic"
    #: L of the position encoding γ_L(x) (paper: 10 → 63 rows).
    pos_freqs: int = 10
    #: L of the direction encoding γ_L(d) (paper: 4 → 27 rows).
    dir_freqs: int = 4
    #: Multiply the encoding frequencies by π (the paper's code does not: sin(2^k x)).
    use_pi: bool = False
    #: Number of hidden layers of the trunk (paper: 8).
    depth: int = 8
    #: Width of the trunk (paper: 256).
    width: int = 256
    #: 0-based trunk layers whose input is [h; γ(x)] (paper: 5, the sixth layer's input).
    skips: tuple = (5,)
    #: Width of the view-dependent colour branch (paper: 128).
    colour_width: int = 128
    #: Density head activation: 'softplus' (default) or 'relu' (the paper). A ReLU head is dead
    #: at initialization for about half the seeds: the trunk's features are all >= 0, so
    #: w_σ·h + b_σ has nearly the same sign everywhere; with seed 0 the fine network gave σ = 0
    #: at all of 20,000 random points and classic training never left a blank image (7.9 dB
    #: after 250 steps). softplus keeps a gradient everywhere.
    density_activation: str = "softplus"
    #: Samples per ray of the coarse (or only) network (paper: 64).
    n_samples: int = 64
    #: Extra importance samples per ray for the fine network; 0: one network, no hierarchy.
    n_importance: int = 128
    #: Seed of the weight initialisation.
    seed: int = 0

    def __post_init__(self):
        object.__setattr__(self, "skips", tuple(int(s) for s in self.skips))
        checks = [
            (self.pos_freqs >= 0 and self.dir_freqs >= 0, "pos_freqs/dir_freqs must be >= 0"),
            (self.depth >= 1 and self.width >= 1, "depth and width must be >= 1"),
            (all(0 < s < self.depth for s in self.skips), "skips must be layers 1..depth-1"),
            (self.colour_width >= 1, "colour_width must be >= 1"),
            (self.density_activation in ("relu", "softplus"),
             "density_activation must be 'relu' or 'softplus'"),
            (self.n_samples >= 2, "n_samples must be >= 2"),
            (self.n_importance >= 0, "n_importance must be >= 0"),
        ]
        check_config([(ok, f"{msg} (got {self})") for ok, msg in checks], "MLPFieldConfig")

    @classmethod
    def from_dict(cls, d: Mapping) -> "MLPFieldConfig":
        """Inverse of ``dataclasses.asdict`` (JSON lists become tuples); unknown keys → UserError."""
        return dataclass_from_dict(cls, d)


#: The paper's model (Mildenhall et al. 2020).
CLASSIC = MLPFieldConfig()

#: A CPU-sized MLP: γ_8(x) (no π), a 4x64 trunk with the skip into layer 2, a 32-wide colour
#: branch, softplus density, one network at 32 stratified samples per ray inside the scene box
#: (no hierarchy): ~23x fewer multiply-adds per sample than ``classic`` and 8x fewer samples.
#: Chosen by 120-s runs on the 100x100 lego data (lr 1e-2): 64 samples gave 19.7 dB, 32 samples
#: 21.2 dB (more steps win). Registered as ``mlp``; ``fast`` is the hash-grid field's preset
#: (:data:`drnerf.hashgrid.FAST`).
MLP = MLPFieldConfig(name="mlp", pos_freqs=8, dir_freqs=4, depth=4, width=64, skips=(2,),
                      colour_width=32, density_activation="softplus", n_samples=32,
                      n_importance=0)


# --------------------------------------------------------------------------------------------
# Tensor-mode building blocks
# --------------------------------------------------------------------------------------------

def _linear_init(rng: np.random.Generator, n_in: int, n_out: int) -> tuple:
    """PyTorch's nn.Linear default: W, b ~ U(-1/√n_in, 1/√n_in); float32 [n_out, n_in], [n_out]."""
    k = 1.0 / math.sqrt(n_in)
    w = rng.uniform(-k, k, size=(n_out, n_in)).astype(np.float32)
    b = rng.uniform(-k, k, size=(n_out,)).astype(np.float32)
    return w, b


def linear(params: Mapping, name: str, h):
    """y = W h + b for ``h: TensorXf[n_in, N]`` with ``params[name + '.w']: TensorXf[n_out, n_in]``
    and ``params[name + '.b']: TensorXf[n_out]`` → ``TensorXf[n_out, N]`` (one GEMM)."""
    import drjit as dr

    b = params[name + ".b"]
    return params[name + ".w"] @ h + dr.reshape(b, (b.shape[0], 1))


def relu(x):
    """max(x, 0) elementwise (any Dr.Jit array or tensor)."""
    import drjit as dr

    return dr.maximum(x, 0.0)


def softplus(x):
    """log(1 + e^x), computed as max(x, 0) + log(1 + e^-|x|) (no overflow)."""
    import drjit as dr

    return dr.maximum(x, 0.0) + dr.log(1.0 + dr.exp(-dr.abs(x)))


def sigmoid(x):
    """1 / (1 + e^-x) elementwise, as 1 / (1 + t) for x >= 0 and t / (1 + t) below, with
    t = e^-|x| in (0, 1]: no exponential overflows, so neither value nor derivative is NaN
    at any x (1 / (1 + e^-x) itself has the derivative inf / inf below x = -88, where e^-x
    overflows in float32)."""
    import drjit as dr

    positive = x >= 0
    t = dr.exp(dr.select(positive, -x, x))    # e^-|x|, its derivative -t sign(x) at 0 too
    r = dr.rcp(1.0 + t)
    return dr.select(positive, r, t * r)


# --------------------------------------------------------------------------------------------
# The NeRF MLP (one network)
# --------------------------------------------------------------------------------------------

def mlp_shapes(config: MLPFieldConfig) -> dict:
    """Parameter names → (n_out, n_in) of one NeRF MLP for ``config``.

    Layers: ``trunk.0 .. trunk.{depth-1}``, ``sigma``, ``feature``, ``view``, ``rgb``.
    Example (classic): trunk.0 (256, 63), trunk.5 (256, 319), sigma (1, 256), view (128, 283).
    """
    from drnerf.encoding import positional_encoding_dim

    c_x = positional_encoding_dim(3, config.pos_freqs)
    c_d = positional_encoding_dim(3, config.dir_freqs)
    shapes = {}
    for k in range(config.depth):
        n_in = c_x if k == 0 else config.width + (c_x if k in config.skips else 0)
        shapes[f"trunk.{k}"] = (config.width, n_in)
    shapes["sigma"] = (1, config.width)
    shapes["feature"] = (config.width, config.width)
    shapes["view"] = (config.colour_width, config.width + c_d)
    shapes["rgb"] = (3, config.colour_width)
    return shapes


def init_mlp_arrays(config: MLPFieldConfig, rng: np.random.Generator) -> dict:
    """Initial weights of one NeRF MLP: ``{'<layer>.w': [n_out, n_in], '<layer>.b': [n_out]}``
    float32 numpy, PyTorch's default nn.Linear initialisation, layers in :func:`mlp_shapes` order."""
    arrays = {}
    for name, (n_out, n_in) in mlp_shapes(config).items():
        arrays[name + ".w"], arrays[name + ".b"] = _linear_init(rng, n_in, n_out)
    return arrays


def nerf_mlp(params: Mapping, config: MLPFieldConfig, x_enc, d_enc) -> tuple:
    """Evaluate one NeRF MLP (see the module docstring) on encoded inputs.

    Args:
        params: ``{'<layer>.w', '<layer>.b': mi.TensorXf}`` as from :func:`init_mlp_arrays`.
        x_enc: ``TensorXf[C_x, N]`` = γ(x);  d_enc: ``TensorXf[C_d, N]`` = γ(d).
    Returns:
        ``(sigma_raw TensorXf[1, N], rgb TensorXf[3, N])``: density before its activation,
        colour after the sigmoid.
    """
    import drjit as dr

    h = x_enc
    for k in range(config.depth):
        if k in config.skips:
            h = dr.concat([h, x_enc], axis=0)
        h = relu(linear(params, f"trunk.{k}", h))
    sigma_raw = linear(params, "sigma", h)
    f = linear(params, "feature", h)
    v = relu(linear(params, "view", dr.concat([f, d_enc], axis=0)))
    return sigma_raw, sigmoid(linear(params, "rgb", v))


# --------------------------------------------------------------------------------------------
# The field
# --------------------------------------------------------------------------------------------

class MLPField:
    """The classic NeRF field (and its smaller ``fast`` variant): see the module docstring.

    ``params`` keys: ``'fine.<layer>.w'`` / ``'fine.<layer>.b'`` and, when
    ``config.n_importance > 0``, the same under ``'coarse.'``. Shapes: :func:`mlp_shapes`.
    Construct with ``MLPField(config)`` (weights from ``config.seed``) or
    :meth:`from_state`.
    """

    def __init__(self, config: MLPFieldConfig = CLASSIC, arrays: Mapping | None = None):
        import mitsuba as mi

        self.config = config
        if arrays is None:
            arrays = {}
            rng = np.random.default_rng(config.seed)
            for net in self.networks:
                arrays.update({f"{net}.{k}": v for k, v in init_mlp_arrays(config, rng).items()})
        self._params = {k: mi.TensorXf(np.asarray(v, dtype=np.float32)) for k, v in arrays.items()}

    @property
    def networks(self) -> tuple:
        """Names of the networks: ('coarse', 'fine') with hierarchical sampling, else ('fine',)."""
        return ("coarse", "fine") if self.config.n_importance > 0 else ("fine",)

    # ------------------------------------------------------------------ parameters
    @property
    def params(self) -> dict:
        """Everything the optimizer trains: ``{name: mi.TensorXf}`` (a new dict, same tensors)."""
        return dict(self._params)

    def load_params(self, params: Mapping) -> None:
        """Take new values for known keys from a dict or an optimizer (others are ignored)."""
        import mitsuba as mi

        for k in self._params:
            if k in params:
                v = params[k]
                self._params[k] = v if isinstance(v, mi.TensorXf) else mi.TensorXf(v)

    def state_arrays(self) -> dict:
        """Parameters as float32 numpy arrays (for ``.npz`` checkpoints)."""
        return {k: np.asarray(v.numpy(), dtype=np.float32) for k, v in self._params.items()}

    @classmethod
    def from_state(cls, config, arrays: Mapping) -> "MLPField":
        """Rebuild a field from a config (object or dict) and :meth:`state_arrays` output.

        Raises :class:`UserError` when an array is missing or has the wrong shape."""
        if isinstance(config, Mapping):
            config = MLPFieldConfig.from_dict(config)
        expected = expected_shapes(config)
        missing = sorted(set(expected) - set(arrays))
        if missing:
            raise UserError(f"MLPField.from_state: the checkpoint lacks {missing[:3]}"
                            f"{' ...' if len(missing) > 3 else ''} for config {config.name!r}")
        for k, shape in expected.items():
            if tuple(np.shape(arrays[k])) != shape:
                raise UserError(f"MLPField.from_state: {k!r} has shape {np.shape(arrays[k])}, "
                                f"config {config.name!r} needs {shape}")
        return cls(config, {k: arrays[k] for k in expected})

    # ------------------------------------------------------------------ evaluation
    def _net_params(self, net: str) -> dict:
        n = len(net) + 1
        return {k[n:]: v for k, v in self._params.items() if k.startswith(net + ".")}

    def _evaluate(self, net: str, points, dirs) -> tuple:
        import mitsuba as mi

        from drnerf.encoding import positional_encoding, tensor_from_arrays

        cfg = self.config
        x_enc = positional_encoding(tensor_from_arrays(points), cfg.pos_freqs, use_pi=cfg.use_pi)
        d_enc = positional_encoding(tensor_from_arrays(dirs), cfg.dir_freqs, use_pi=cfg.use_pi)
        sigma_raw, c = nerf_mlp(self._net_params(net), cfg, x_enc, d_enc)
        act = relu if cfg.density_activation == "relu" else softplus
        sigma = act(sigma_raw.array)
        return sigma, mi.Color3f(c[0].array, c[1].array, c[2].array)

    def __call__(self, points, dirs) -> tuple:
        """(σ mi.Float[N], rgb mi.Color3f[N]) of the fine network at points mi.Point3f[N],
        unit directions mi.Vector3f[N]."""
        return self._evaluate("fine", points, dirs)

    def coarse(self, points, dirs) -> tuple:
        """Like ``__call__`` with the coarse network (configs with ``n_importance > 0`` only)."""
        if "coarse" not in self.networks:
            raise UserError(f"field config {self.config.name!r} has no coarse network "
                            "(n_importance = 0)")
        return self._evaluate("coarse", points, dirs)

    def density(self, points):
        """σ of the fine network at points mi.Point3f[N] (the direction does not change σ)."""
        import drjit as dr
        import mitsuba as mi

        zero = dr.zeros(mi.Vector3f, dr.width(points)) + mi.Vector3f(0, 0, 1)
        return self._evaluate("fine", points, zero)[0]

    def __repr__(self) -> str:
        n = sum(int(np.prod(v.shape)) for v in self._params.values())
        return f"MLPField({self.config.name!r}, {len(self.networks)} network(s), {n} parameters)"


def expected_shapes(config: MLPFieldConfig) -> dict:
    """``{param name: shape}`` of an :class:`MLPField` with ``config`` (both networks)."""
    nets = ("coarse", "fine") if config.n_importance > 0 else ("fine",)
    out = {}
    for net in nets:
        for layer, (n_out, n_in) in mlp_shapes(config).items():
            out[f"{net}.{layer}.w"] = (n_out, n_in)
            out[f"{net}.{layer}.b"] = (n_out,)
    return out


# --------------------------------------------------------------------------------------------
# Registry: config name → (field class, default config)
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FieldSpec:
    """A registered field: its class, the config used by default, and the config loader.

    ``field_cls(config)`` builds a fresh field; ``field_cls.from_state(config, arrays)`` a
    trained one; ``config_from_dict(d)`` parses ``dataclasses.asdict(config)``.
    """

    field_cls: type
    default_config: object
    config_from_dict: Callable


#: Registered fields by name (``--config NAME``). ``hashgrid`` is loaded on first use from
#: ``drnerf.hashgrid`` (HashGridField / HashGridConfig); add others with :func:`register_field`.
FIELDS: dict = {
    "classic": FieldSpec(MLPField, CLASSIC, MLPFieldConfig.from_dict),
    "mlp": FieldSpec(MLPField, MLP, MLPFieldConfig.from_dict),
}

#: Fields in other modules, imported only when named:
#: name → (module, field class, config class, default config (attribute name or None: the
#: config class's defaults)). ``fast`` is drnerf.hashgrid.FAST (32-wide MLPs, 2^17 table);
#: ``hashgrid`` the larger instant-NGP-like defaults (64-wide MLPs, 2^19 table).
LAZY_FIELDS: dict = {"hashgrid": ("drnerf.hashgrid", "HashGridField", "HashGridConfig", None),
                     "fast": ("drnerf.hashgrid", "HashGridField", "HashGridConfig", "FAST")}


def register_field(name: str, field_cls: type, default_config, config_from_dict: Callable) -> None:
    """Make ``--config name`` (and checkpoints whose config has this name) use ``field_cls``."""
    FIELDS[name] = FieldSpec(field_cls, default_config, config_from_dict)


def field_spec(name: str) -> FieldSpec:
    """The :class:`FieldSpec` registered as ``name``; unknown names raise :class:`UserError`."""
    if name not in FIELDS and name in LAZY_FIELDS:
        module, cls_name, cfg_name, default_name = LAZY_FIELDS[name]
        mod = importlib.import_module(module)
        cfg_cls = getattr(mod, cfg_name)
        default = getattr(mod, default_name) if default_name else cfg_cls()
        register_field(name, getattr(mod, cls_name), default, cfg_cls.from_dict)
    if name not in FIELDS:
        known = sorted(set(FIELDS) | set(LAZY_FIELDS))
        raise UserError(f"unknown field config {name!r}: choose one of {', '.join(known)}")
    return FIELDS[name]


def make_config(name: str, aabb=None, seed: int | None = None, **overrides):
    """The default config of field ``name`` with ``overrides`` applied.

    ``aabb`` (``(2, 3)`` array-like: min, max) fills the config's ``aabb_min``/``aabb_max`` if it
    has them (hash grids normalise points to the scene box); ``seed`` its ``seed``.
    """
    spec = field_spec(name)
    config = spec.default_config
    names = {f.name for f in dataclasses.fields(config)}
    changes = dict(overrides)
    if aabb is not None and {"aabb_min", "aabb_max"} <= names:
        lo, hi = np.asarray(aabb, dtype=np.float64).reshape(2, 3)
        changes.update(aabb_min=tuple(float(v) for v in lo), aabb_max=tuple(float(v) for v in hi))
    if seed is not None and "seed" in names:
        changes["seed"] = int(seed)
    unknown = set(changes) - names
    if unknown:
        raise UserError(f"field config {name!r} has no options {sorted(unknown)}")
    return dataclasses.replace(config, **changes) if changes else config


def make_field(name_or_config, aabb=None, seed: int | None = None):
    """A freshly initialised field from a registry name (or a config object with a ``name``)."""
    if isinstance(name_or_config, str):
        config = make_config(name_or_config, aabb=aabb, seed=seed)
    else:
        config = name_or_config
    return field_spec(config.name).field_cls(config)


def field_from_state(config: Mapping, arrays: Mapping):
    """Rebuild a field from its JSON config dict (with ``name``) and its state arrays."""
    if not isinstance(config, Mapping) or "name" not in config:
        raise UserError("checkpoint: the field config has no 'name'; not a drnerf checkpoint")
    spec = field_spec(str(config["name"]))
    try:
        cfg = spec.config_from_dict(dict(config))
        return spec.field_cls.from_state(cfg, arrays)
    except UserError:
        raise
    except (ValueError, TypeError, KeyError) as exc:
        raise UserError(f"checkpoint: cannot rebuild field {config['name']!r}: {exc}") from None
