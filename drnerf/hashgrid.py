"""Instant-NGP-style radiance field: multiresolution hash encoding + two tiny MLPs.

    x̂ = (p - aabb_min) / (aabb_max - aabb_min) ∈ [0, 1]^3
    h = HashGrid(x̂)                                  L levels x F features → TensorXf[L*F, N]
    g = W2 a(W1 h + b1) + b2                          density MLP (one hidden layer) → [16, N]
    σ = exp(min(g_0, σ_clip))                         truncated exponential (instant-NGP)
    c = sigmoid(MLP_c([g; SH_4(d)]))                  colour MLP (two hidden layers) → [3, N]
                                                      (or exp(min(·, 8) - 1): colours above 1)
    a(x) = max(x, 0.01 x)                             leaky ReLU (``activation``; or ReLU)

Level l scales x̂ by s_l = N_min b^l - 1 (res_l = ceil(s_l) + 1 vertices per axis) with
b = (N_max / N_min)^(1 / (L - 1)); levels with res_l^3 > T use a spatial hash into a table of
T = 2^log2_table_size entries (Müller et al. 2022). The table and its layout are
:class:`drjit.nn.HashGridEncoding`'s; the encoding is evaluated one level per kernel
(:func:`encode_by_level`, the same values; in training a custom derivative scatters each
level's gradient on its own), which keeps each kernel's random reads in one level's share of
the table. With gradients the MLPs run per point as cooperative vectors with a custom
derivative (:func:`drnerf.fused_mlp.mlp_rows`: one GEMM per layer, for the weight gradient;
:data:`FUSED_MLP`; Dr.Jit's tensor mode needs three). Without gradients (inside
``dr.suspend_grad()``: occupancy refresh, early-termination pass, rendering) they run as
plain cooperative vectors, and that gradient-free field is a frozen function
(``dr.freeze``, :data:`FREEZE_INFERENCE`): traced once, then replayed at any batch width.

Configs: :class:`HashGridConfig` defaults are instant-NGP-like (64-wide MLPs, 2^19 table);
:data:`FAST` is the tuned CPU preset (32-wide, 2^17, 20480 samples per step, 96 candidates
per ray) with the Adam settings :data:`ADAM`. :meth:`HashGridField.make_sampler` gives the
occupancy-grid sampler (:mod:`drnerf.occupancy`) that training and rendering use.

Implements the drnerf Field protocol: ``field(points, dirs) -> (sigma, rgb)``, ``.params``,
``.load_params``, ``.config``, ``.state_arrays()`` / ``HashGridField.from_state``.
"""
from __future__ import annotations

import functools
import gc
import math
from dataclasses import dataclass

import numpy as np

from drnerf.backend import ensure_expand_threshold
from drnerf.config import check_config, dataclass_from_dict
from drnerf.errors import UserError
from drnerf.field import sigmoid
from drnerf.fused_mlp import mlp_rows, split_rows, stack_rows
from drnerf.occupancy import OccupancyConfig

#: Name of the flattened hash table in :attr:`HashGridField.params`.
TABLE_KEY = "hash.table"


@dataclass(frozen=True)
class HashGridConfig:
    """Architecture of :class:`HashGridField` (saved as JSON beside every run)."""

    name: str = "hashgrid"
    #: Number of resolution levels L.
    n_levels: int = 16
    #: Features per table entry F (a multiple of 2 for fast gradients).
    n_features_per_level: int = 2
    #: log2 of the table size T (entries per level); 2^19 as in instant-NGP.
    log2_table_size: int = 19
    #: Coarsest grid resolution N_min (cells per axis).
    base_resolution: int = 16
    #: Finest grid resolution N_max (cells per axis); ~ 2-5x the image width is enough.
    finest_resolution: int = 512
    #: Width of the density MLP's hidden layer.
    density_hidden: int = 64
    #: Outputs of the density MLP (row 0 is the density logit; all rows feed the colour MLP).
    geo_features: int = 16
    #: Width of the colour MLP's hidden layers.
    colour_hidden: int = 64
    #: Number of hidden layers of the colour MLP.
    colour_layers: int = 2
    #: Degree of the view-direction spherical harmonics (degree**2 features).
    sh_degree: int = 4
    #: Hidden activation of both MLPs: leaky_relu (max(x, 0.01 x)) or relu. With ReLU the
    #: colour MLP can die for good in the first ~50 steps (every hidden unit negative for
    #: every input, zero gradient from then on: the image keeps one flat colour while the
    #: geometry trains; on thin objects in empty space that held test PSNR at ~20 dB for
    #: hundreds of steps in 4 of 5 seeds). A leaky unit always passes gradient back.
    activation: str = "leaky_relu"
    #: The colour's output activation: 'sigmoid' (colours in [0, 1], display and linear
    #: data without highlights) or 'exp' (:func:`hdr_colour`: unbounded, for linear data whose
    #: radiance passes 1; ``drnerf train --hdr``).
    colour_activation: str = "sigmoid"
    #: Scene box: points outside have σ = 0.
    aabb_min: tuple = (-1.5, -1.5, -1.5)
    aabb_max: tuple = (1.5, 1.5, 1.5)
    #: The density logit is clamped here before exp (σ ≤ e^11 ≈ 6e4, finite gradients).
    sigma_clip: float = 11.0
    #: The length the density is measured in (σ per unit): a power of ten that follows the
    #: scene box's size (:func:`density_unit_for`), so a capture in centimetres or kilometres
    #: starts training as one in metres; 1 for boxes whose shortest side is about 0.6 to 6.
    density_unit: float = 1.0
    #: Samples the field evaluates per training step (rays per step adapt to keep this; with
    #: the occupancy sampler's ``fill_budget``, exactly this many, padding included).
    target_samples: int = 1 << 16
    #: The occupancy-grid sampler of this field: candidate samples per ray, grid resolution,
    #: refresh schedule, early termination.
    occupancy: OccupancyConfig = OccupancyConfig()
    #: Seed of the weight initialisation.
    seed: int = 0

    def __post_init__(self):
        checks = [
            (self.n_levels >= 1, "n_levels must be >= 1"),
            (self.n_features_per_level in (1, 2, 4, 8),
             "n_features_per_level must be 1, 2, 4 or 8"),
            (10 <= self.log2_table_size <= 24, "log2_table_size must be in [10, 24]"),
            (1 <= self.base_resolution <= self.finest_resolution,
             "need 1 <= base_resolution <= finest_resolution"),
            (self.density_hidden > 0 and self.colour_hidden > 0, "hidden widths must be > 0"),
            (self.geo_features >= 1, "geo_features must be >= 1"),
            (self.colour_layers >= 1, "colour_layers must be >= 1"),
            (1 <= self.sh_degree <= 4, "sh_degree must be 1..4"),
            (self.target_samples >= 1024, "need target_samples >= 1024"),
            (isinstance(self.occupancy, OccupancyConfig), "occupancy must be an OccupancyConfig"),
            (self.activation in ("relu", "leaky_relu"), "activation must be relu or leaky_relu"),
            (self.colour_activation in ("sigmoid", "exp"),
             "colour_activation must be sigmoid or exp"),
            (len(self.aabb_min) == 3 and len(self.aabb_max) == 3,
             "aabb_min/aabb_max need 3 values"),
            (all(a < b for a, b in zip(self.aabb_min, self.aabb_max)), "need aabb_min < aabb_max"),
        ]
        check_config([(ok, f"{msg} (got {self})") for ok, msg in checks], "HashGridConfig")
        object.__setattr__(self, "aabb_min", tuple(float(v) for v in self.aabb_min))
        object.__setattr__(self, "aabb_max", tuple(float(v) for v in self.aabb_max))

    @property
    def per_level_scale(self) -> float:
        """b = (N_max / N_min)^(1 / (L - 1)); e.g. 16 → 512 over 16 levels: b ≈ 1.2599."""
        if self.n_levels == 1:
            return 1.0
        return math.exp(math.log(self.finest_resolution / self.base_resolution)
                        / (self.n_levels - 1))

    @property
    def n_encoding_features(self) -> int:
        return self.n_levels * self.n_features_per_level

    @classmethod
    def from_dict(cls, d: dict) -> "HashGridConfig":
        """Inverse of ``dataclasses.asdict`` (JSON lists become tuples). Also reads the flat
        spelling of checkpoint version 1 (``n_samples``, ``grid_resolution``, ...). A dict
        without ``activation`` (saved before that option existed) was trained with ReLU; one
        without ``occupancy.late_start`` refreshed its grid on one schedule throughout
        (``OccupancyConfig.from_dict``)."""
        d = {"activation": "relu", **d}
        occ = dict(d.pop("occupancy", None) or {})
        for old, new in LEGACY_OCCUPANCY_KEYS.items():
            if old in d:
                occ[new] = d.pop(old)
        return dataclass_from_dict(cls, {**d, "occupancy": OccupancyConfig.from_dict(occ)})


#: Version-1 checkpoints kept the occupancy settings flat in the field config, under these
#: names; :meth:`HashGridConfig.from_dict` moves them into ``occupancy``.
LEGACY_OCCUPANCY_KEYS = {"n_samples": "n_samples", "grid_resolution": "resolution",
                         "grid_warmup": "warmup_steps", "grid_update_every": "update_every",
                         "grid_cells_per_update": "cells_per_update", "grid_decay": "decay",
                         "min_transmittance": "min_transmittance",
                         "termination_start": "termination_start"}


#: drnerf's fast CPU config (measured on the detailed scene at 100x100, see
#: scripts/bench_fast.py): 32-wide MLPs (step time is GEMM-bound; 32 beat 64 at a fixed
#: time budget), a 2^17 table (2^19 was slower with no gain at this
#: resolution) and a budget of 20480 = 5 · 2^12 samples per step (many small steps beat fewer
#: large ones: 2^14 to 2^16 gave the same PSNR per second). Steps used to evaluate every kept
#: sample of rays chosen for 2^14, about 18.5k padded to 20480; the budget fills that size.
#: Rays end at transmittance 10^-3 (the default 10^-4): the samples after that point hold at
#: most 10^-3 of a pixel (a rendered pixel moves by less than 10^-3, a quarter of an 8-bit
#: step); a 200x200 frame took 0.83-0.97x the time (scripts/bench_speed.py), and the test PSNR
#: after 1200 steps moved by +0.11, +0.03, -0.02 and -0.03 dB on lego, the analytic scene, the
#: crane and the glossy scene (two seeds each, scripts/study_steps.py).
#: 96 candidate samples per ray (the default 128): the budget then holds more rays, a step
#: costs the same, and a trained field's frame evaluates fewer samples (a 200x200 frame in
#: 0.71-0.82x the time, fields of 1200 steps and of 5 minutes). After 1200 steps the test
#: PSNR moved by +0.15 dB on lego (four seeds), -0.02 on the crane, +0.03 on the glossy scene
#: and +0.02 on the analytic one; 64 candidates gained more on lego (+0.23) but lost 0.39 dB
#: on the crane, whose thin parts a coarser step misses.
#: Train it with Adam lr 3e-2, betas (0.9, 0.99).
FAST = HashGridConfig(name="fast", log2_table_size=17, density_hidden=32, colour_hidden=32,
                      target_samples=5 << 12,
                      occupancy=OccupancyConfig(n_samples=96, min_transmittance=1e-3))

#: Evaluate the gradient-free field through frozen functions (:meth:`HashGridField._primal`);
#: False traces it on every call (the same values, tested).
FREEZE_INFERENCE = True

#: The hash encoding runs one level per kernel (:func:`encode_by_level`; in training with
#: a custom derivative); False: Dr.Jit's encoding, all levels in one kernel (the same
#: values, tested). Read on every call.
BY_LEVEL = True

#: The MLPs of a training step (weights with gradients) run per point as cooperative vectors
#: with a custom derivative (:func:`drnerf.fused_mlp.mlp_rows`: one GEMM per layer, for the
#: weight gradient); False: Dr.Jit's tensor mode (three GEMMs per layer). The same values
#: up to the order of float sums (tested). Read on every call.
FUSED_MLP = True

#: Input layouts a frozen field keeps (least recently used dropped). Dr.Jit records a new
#: layout for some batch widths (about 7 over 36 random widths from 1 to 50000, measured), and
#: for width 1.
FROZEN_LIMIT = 16

#: Recommended Adam settings for hash-grid fields (lr, (beta_1, beta_2), eps).
ADAM = (3e-2, (0.9, 0.99), 1e-15)


#: Hash primes of the spatial hash (x, y, z), tiny-cuda-nn's and drjit.nn.HashGridEncoding's.
HASH_PRIMES = (1, 2654435761, 805459861)


def _levels(encoding):
    """Per level of a ``drjit.nn.HashGridEncoding``: (scale s_l, vertices per axis r, first
    entry, entries, dense?). Its table holds the levels' entries one after another, F
    floats per entry."""
    import drjit as dr

    log2_b = dr.log2(encoding.per_level_scale)
    out = []
    for level in range(encoding.n_levels):
        scale = dr.exp2(level * log2_b) * encoding.base_resolution - 1.0
        res = int(dr.ceil(scale)) + 1
        first = encoding.level_offset(level)
        size = encoding.level_offset(level + 1) - first
        out.append((scale, res, first, size, res ** 3 <= size))
    return out


def _corners(p, scale, res, size, dense):
    """The 8 corners of each point's cell at one level: (entry within the level
    ``mi.UInt32[N]``, trilinear weight ``mi.Float[N]``) for each corner."""
    import drjit as dr
    import mitsuba as mi

    pos = dr.fma(p, scale, 0.5)
    pos0 = mi.ArrayXu(dr.floor(pos))
    w1 = pos - pos0
    w0 = 1.0 - w1
    for i in range(8):
        c = mi.ArrayXu([(i >> j) & 1 for j in range(3)])
        key = pos0 + c
        weight = dr.prod(dr.select(c == 0, w0, w1), axis=0)
        if dense:
            index = key[0] + key[1] * res + key[2] * (res * res)
        else:
            index = mi.UInt32(0)
            for d in range(3):
                index ^= key[d] * mi.UInt32(HASH_PRIMES[d])
        yield index % mi.UInt32(size), weight


def encode_by_level(encoding, x, data=None) -> list:
    """The multiresolution hash encoding of points ``x`` (3 ``mi.Float[N]`` in [0, 1]),
    computed and evaluated one level at a time: the same values, bit for bit, as
    ``encoding(x)`` (``drjit.nn.HashGridEncoding``; ``tests/test_hashgrid.py``), which traces
    all levels into one kernel. ``data``: the table to read (default ``encoding.data``).

    Level l scales x by s_l = 2^(l log2 b) N_min - 1, takes the cell ⌊s_l x + ½⌋ and blends
    the F features of its 8 corners trilinearly; a corner's entry is its dense index
    (x + y r + z r², r = ⌈s_l⌉ + 1) when the level's grid fits its share of the table, else
    the spatial hash x·π_1 ⊕ y·π_2 ⊕ z·π_3, modulo the level's size. A hashed level of a 2^17
    table is 1 MB of random reads: one level per kernel keeps them in a core's L2 cache,
    where one kernel for all 16 levels reads from the whole table (11 MB) at once. Measured
    on 2^16 random points, 2 cores (``scripts/bench_speed.py RUN --skip render,train``):
    156 to 197 against 278 to 585 ns per point.
    Returns L*F ``mi.Float[N]`` (level-major)."""
    return _encode(tuple(_levels(encoding)), encoding.n_features_per_level,
                   encoding.data if data is None else data, x)


def _encode(levels, F: int, data, x) -> list:
    """:func:`encode_by_level` from the levels' geometry (:func:`_levels`), F and the table."""
    import drjit as dr
    import mitsuba as mi

    p = mi.ArrayXf(x)
    out = []
    for scale, res, first, size, dense in levels:
        acc = [mi.Float(0.0)] * F
        for index, weight in _corners(p, scale, res, size, dense):
            v = dr.gather(mi.ArrayXf, data, first + index, shape=(F, dr.width(index)))
            acc = [dr.fma(v[k], weight, acc[k]) for k in range(F)]
        dr.eval(acc)
        out += acc
    return out


@functools.lru_cache(maxsize=None)
def _level_encoding_op():
    """The ``dr.CustomOp`` class (made once a variant is set) of :func:`encode_by_level`
    with respect to the table, for points that carry no gradient. Forward mode: the encoding
    of the table's tangent. Reverse mode: each level's gradient scattered into an array of
    that level's size, one level per kernel, then joined in the table's order; Dr.Jit's own
    derivative scatters all levels from one kernel into the whole table."""
    import drjit as dr
    import mitsuba as mi

    class LevelEncoding(dr.CustomOp):
        def eval(self, data, x, y, z, levels=(), n_features=2):
            self.levels, self.F, self.x = levels, n_features, [x, y, z]
            return _encode(levels, n_features, data, self.x)

        def forward(self):
            self.set_grad_out(_encode(self.levels, self.F, self.grad_in("data"), self.x))

        def backward(self):
            F = self.F
            grad = list(self.grad_out())
            p = mi.ArrayXf(self.x)
            parts = []
            for level, (scale, res, first, size, dense) in enumerate(self.levels):
                g = dr.zeros(mi.Float, size * F)
                go = grad[level * F:(level + 1) * F]
                for index, weight in _corners(p, scale, res, size, dense):
                    dr.scatter_add(g, mi.ArrayXf([v * weight for v in go]), index)
                dr.eval(g)
                parts.append(g)
            self.set_grad_in("data", dr.concat(parts))

        def name(self):
            return "LevelEncoding"

    return LevelEncoding


def density_unit_for(aabb) -> float:
    """The power of ten nearest (in log) to half the box's shortest side: 1 for boxes whose
    shortest side lies in [0.64, 6.3) (lego's 1.4, the default box's 3), 100 for a capture
    whose box is 200 units or more on every side, 0.01 for one of 0.02. The shortest side,
    because content that is scaled scales it, while a floor to the horizon widens a box but
    not its height."""
    lo, hi = (np.asarray(v, np.float64) for v in aabb)
    side = float(np.min(hi - lo))
    return float(10.0 ** round(math.log10(side / 2.0)))


#: :func:`hdr_colour` clamps its input here: colours up to e^7 ≈ 1100.
HDR_COLOUR_CLIP = 8.0


def hdr_colour(x):
    """exp(min(x, HDR_COLOUR_CLIP) - 1): an unbounded colour (e^-1 ≈ 0.37 at x = 0, where a
    sigmoid gives 0.5), with a finite gradient for any x."""
    import drjit as dr

    return dr.exp(dr.minimum(x, HDR_COLOUR_CLIP) - 1.0)


def trunc_exp(x, clip: float):
    """σ = exp(min(x, clip)): the density activation (gradient 0 above ``clip``)."""
    import drjit as dr
    return dr.exp(dr.minimum(x, clip))


def _run_mlp(net, rows: list) -> list:
    """A training MLP's outputs (list of ``mi.Float[N]``) at the inputs ``rows``: per point
    with the custom derivative (:data:`FUSED_MLP`) or in Dr.Jit's tensor mode."""
    if FUSED_MLP:
        return mlp_rows(net, rows)
    return split_rows(net(stack_rows(rows)))


def _mlp(n_in: int, width: int, n_hidden: int, n_out: int, activation: str = "relu"):
    """Sequential tensor-mode MLP: n_hidden layers of ``width`` (ReLU or leaky ReLU),
    linear output."""
    from drjit import nn
    act = nn.ReLU if activation == "relu" else nn.LeakyReLU
    layers = []
    for i in range(n_hidden):
        layers += [nn.Linear(n_in if i == 0 else width, width), act()]
    layers.append(nn.Linear(width, n_out))
    return nn.Sequential(*layers)


class HashGridField:
    """Instant-NGP field (see the module docstring). Construct with a :class:`HashGridConfig`.

    ``params`` holds ``'hash.table'`` (TensorXf[n_table_params], the flattened hash table)
    and the MLP weights as ``'density.<layer key>'`` / ``'colour.<layer key>'`` (TensorXf).
    """

    def __init__(self, config: HashGridConfig = HashGridConfig()):
        import drjit as dr
        import mitsuba as mi
        from drjit.nn import HashGridEncoding

        self.config = config
        rng = dr.rng(seed=config.seed)
        self.encoding = HashGridEncoding(
            mi.Float, 3, n_levels=config.n_levels,
            n_features_per_level=config.n_features_per_level,
            hashmap_size=2 ** config.log2_table_size, base_resolution=config.base_resolution,
            per_level_scale=config.per_level_scale, rng=rng)
        n_sh = config.sh_degree ** 2
        self.density_net = _mlp(config.n_encoding_features, config.density_hidden, 1,
                                config.geo_features, config.activation).alloc(mi.TensorXf, rng=rng)
        self.colour_net = _mlp(config.geo_features + n_sh, config.colour_hidden,
                               config.colour_layers, 3, config.activation).alloc(mi.TensorXf,
                                                                                 rng=rng)
        self._table = mi.TensorXf(self.encoding.data)
        self._packed = None          # CoopVec copies of the MLPs for inference (lazily made)
        self._frozen_fns = {}        # (kind, by level) -> frozen primal field (see _primal)
        #: None, or an evaluated mi.Float[L] weighting each level's features (coarse-to-fine
        #: training, drnerf.poses.c2f_level_weights); read from memory, so changing it
        #: compiles nothing.
        self.level_weights = None
        self._aabb = (mi.ScalarPoint3f(config.aabb_min), mi.ScalarPoint3f(config.aabb_max))
        ensure_expand_threshold(self.n_table_params)

    # ------------------------------------------------------------------ parameters
    @property
    def n_table_params(self) -> int:
        """Number of floats in the hash table (all levels, all features)."""
        return self.encoding.n_params

    @property
    def params(self) -> dict:
        """Everything the optimizer trains: {name: TensorXf}."""
        out = {TABLE_KEY: self._table}
        out.update({f"density.{k}": v for k, v in self.density_net.items()})
        out.update({f"colour.{k}": v for k, v in self.colour_net.items()})
        return out

    def load_params(self, params) -> None:
        """Take the values of every key of :attr:`params` from ``params`` (a dict or an
        optimizer); keys missing there are left unchanged, unknown keys are ignored."""
        import mitsuba as mi
        self._packed = None
        if TABLE_KEY in params:
            self._table = params[TABLE_KEY]
            self.encoding.data = self._table.array
        for prefix, net in (("density.", self.density_net), ("colour.", self.colour_net)):
            for k in list(net.keys()):
                if prefix + k in params:
                    v = params[prefix + k]
                    net[k] = v if isinstance(v, mi.TensorXf) else mi.TensorXf(v)

    def state_arrays(self) -> dict:
        """Parameters as float32 numpy arrays (for .npz checkpoints)."""
        return {k: np.asarray(v.numpy(), dtype=np.float32) for k, v in self.params.items()}

    @classmethod
    def from_state(cls, config, arrays: dict) -> "HashGridField":
        """Rebuild a field from a config (object or dict) and :meth:`state_arrays` output."""
        import mitsuba as mi
        if isinstance(config, dict):
            config = HashGridConfig.from_dict(config)
        field = cls(config)
        expected = {k: tuple(v.shape) for k, v in field.params.items()}
        missing = sorted(set(expected) - set(arrays))
        if missing:
            raise UserError(f"HashGridField.from_state: the checkpoint lacks {missing[:3]}")
        for k, shape in expected.items():
            if tuple(arrays[k].shape) != shape:
                raise UserError(f"HashGridField.from_state: {k!r} has shape "
                                 f"{tuple(arrays[k].shape)}, the config needs {shape}")
        field.load_params({k: mi.TensorXf(np.asarray(arrays[k], np.float32)) for k in expected})
        return field

    def make_sampler(self, bounds=None):
        """The occupancy-grid sampler over this field's box (:mod:`drnerf.occupancy`)."""
        from drnerf.occupancy import OccupancySampler

        cfg = self.config
        return OccupancySampler(cfg.aabb_min, cfg.aabb_max, cfg.occupancy,
                                target_samples=cfg.target_samples)

    # ------------------------------------------------------------------ evaluation
    def normalized(self, points):
        """x̂ = (p - aabb_min) / (aabb_max - aabb_min) clamped to [0, 1] and the mask of
        points inside the box; with a contracted occupancy config (``occupancy.contract``)
        x̂ = (u + 2) / 4 of the contracted point u (:mod:`drnerf.contraction`), every point
        inside. points: mi.Point3f[N] → (mi.Point3f[N], mi.Bool[N])."""
        import drjit as dr
        import mitsuba as mi
        if self.config.occupancy.contract:      # all of space, contracted into [-2, 2]^3
            from drnerf.contraction import dr_contract

            u = dr_contract(points, self.config.aabb_min, self.config.aabb_max)
            return dr.clip((u + 2.0) * 0.25, 0.0, 1.0), dr.full(mi.Bool, True, dr.width(u))
        lo, hi = self._aabb
        x = (points - lo) / (hi - lo)
        inside = dr.all((x >= 0) & (x <= 1))
        return dr.clip(x, 0.0, 1.0), inside

    def _inference(self) -> bool:
        """True when no gradient can flow (e.g. inside ``dr.suspend_grad()``): then the MLPs
        run as cooperative vectors, ~2.5x faster than tensor mode for primal-only passes
        (occupancy refresh, early-termination pass, rendering)."""
        import drjit as dr
        return not (dr.grad_enabled(self._table)
                    or any(dr.grad_enabled(v) for v in self.density_net.values())
                    or any(dr.grad_enabled(v) for v in self.colour_net.values()))

    def _packed_nets(self):
        """CoopVec copies (density MLP, colour MLP, density MLP reduced to its row 0, the
        σ logit) of the current weights, made once per :meth:`load_params`."""
        import drjit as dr
        from drjit import nn
        if self._packed is None:
            # pack detached copies (packing AD-attached weights crashes Dr.Jit 1.5)
            self._packed = (nn.pack(dr.detach(self.density_net), layout="inference"),
                            nn.pack(dr.detach(self.colour_net), layout="inference"),
                            nn.pack(dr.detach(self._sigma_net()), layout="inference"))
        return self._packed

    def _sigma_net(self):
        """The density MLP with only its first output (the σ logit g_0): what density-only
        passes need (occupancy refresh, early termination), 1 output row of the last layer
        instead of ``geo_features`` (density ~10 % faster on the CPU, the same values)."""
        import mitsuba as mi
        cfg = self.config
        net = _mlp(cfg.n_encoding_features, cfg.density_hidden, 1, 1, cfg.activation)
        net = net.alloc(mi.TensorXf)
        last = max(int(k.split(".")[1]) for k in self.density_net.keys())
        for k, v in self.density_net.items():
            if k.startswith(f"layers.{last}."):
                v = mi.TensorXf(v.array[:v.shape[1]] if v.ndim == 2 else v.array[:1],
                                (1, v.shape[1]) if v.ndim == 2 else (1,))
            net[k] = v
        return net

    def _features(self, points, by_level: bool = False):
        """Hash features (list of L*F mi.Float[N]) and the inside mask mi.Bool[N]; with
        ``by_level`` one kernel per level (:func:`encode_by_level`, the same values)."""
        import drjit as dr
        import mitsuba as mi
        x, inside = self.normalized(points)
        if by_level and dr.grad_enabled(self.encoding.data) and not dr.grad_enabled(x):
            h = list(dr.custom(_level_encoding_op(), self.encoding.data, x.x, x.y, x.z,
                               levels=tuple(_levels(self.encoding)),
                               n_features=self.config.n_features_per_level))
        elif by_level:
            h = encode_by_level(self.encoding, [x.x, x.y, x.z])
        else:
            h = list(self.encoding([x.x, x.y, x.z]))
        if self.level_weights is not None:
            F = self.config.n_features_per_level
            h = [v * dr.gather(mi.Float, self.level_weights, mi.UInt32(i // F))
                 for i, v in enumerate(h)]
        return h, inside

    def _geometry_rows(self, points):
        """Density-MLP output g as a list of geo_features ``mi.Float[N]``, and the inside mask."""
        h, inside = self._features(points, by_level=BY_LEVEL)
        return _run_mlp(self.density_net, h), inside

    def _sigma(self, g0, inside):
        import drjit as dr
        import mitsuba as mi
        sig = trunc_exp(g0, self.config.sigma_clip)
        if self.config.density_unit != 1.0:
            sig = sig * (1.0 / self.config.density_unit)
        return dr.select(inside, sig, mi.Float(0.0))

    def _colour(self, v):
        """The colour activation of one output row (``config.colour_activation``)."""
        return hdr_colour(v) if self.config.colour_activation == "exp" else sigmoid(v)

    def _sh(self, dirs, n):
        import drjit as dr
        import mitsuba as mi
        if dr.width(dirs) != n:
            dirs = dr.zeros(mi.Vector3f, n) + dirs
        return dr.sh_eval(dirs, self.config.sh_degree - 1)

    def _primal(self, kind: str, points, dirs) -> tuple:
        """The gradient-free field (cooperative-vector MLPs): (σ,) for 'density', (σ, r, g, b)
        for 'full'. With :data:`FREEZE_INFERENCE` and inputs that carry no gradient it runs
        as a frozen function (``dr.freeze``): traced once per kind and input layout, then
        replayed whatever the number of points, so a pass of gradient-free evaluations (a
        rendered segment, the occupancy refresh, the early-termination march) costs its
        kernels and not the Python tracing of the encoding (about 1,500 operations).
        Otherwise (inputs under AD, e.g. camera derivatives through the ``nerf`` integrator)
        the same body is traced. Everything the body reads is an argument: the table, the
        packed MLPs, the level weights."""
        import drjit as dr
        import mitsuba as mi

        dens, col, sig = self._packed_nets()
        nets = (sig,) if kind == "density" else (dens, col)
        if dirs is not None and dr.width(dirs) != dr.width(points):
            dirs = dr.zeros(mi.Vector3f, dr.width(points)) + dirs   # no width inside the body
        d = () if dirs is None else (mi.Float(dirs.x), mi.Float(dirs.y), mi.Float(dirs.z))
        args = (self.encoding.data, self.level_weights, nets, mi.Float(points.x),
                mi.Float(points.y), mi.Float(points.z), *d)
        if not FREEZE_INFERENCE or dr.grad_enabled(points) or (
                dirs is not None and dr.grad_enabled(dirs)):
            return self._frozen_body(kind, BY_LEVEL)(*args)
        fn = self._frozen_fns.get((kind, BY_LEVEL))
        if fn is None:
            fn = self._frozen_fns[kind, BY_LEVEL] = dr.freeze(
                self._frozen_body(kind, BY_LEVEL), limit=FROZEN_LIMIT, warn_after=1 << 30)
        # no garbage collection while Dr.Jit records or replays: in the test suite a collection
        # that ran inside a recording (cyclic garbage from earlier tests, drjit.nn modules
        # among it) aborted the process
        collecting = gc.isenabled()
        gc.disable()
        try:
            return fn(*args)
        finally:
            if collecting:
                gc.enable()

    def _frozen_body(self, kind: str, by_level: bool):
        import weakref

        import drjit as dr
        import mitsuba as mi
        from drjit import nn

        # a weak reference: the field owns its frozen functions, and a cycle through this
        # closure would leave their destruction to the garbage collector
        field_ref = weakref.ref(self)

        def body(table, level_weights, nets, x, y, z, *d):
            field = field_ref()
            saved = (field.encoding.data, field.level_weights)
            field.encoding.data, field.level_weights = table, level_weights
            try:
                h, inside = field._features(mi.Point3f(x, y, z), by_level=by_level)
            finally:
                field.encoding.data, field.level_weights = saved
            g = list(nets[0](nn.CoopVec(h)))
            sigma = field._sigma(mi.Float(g[0]), inside)
            if kind == "density":
                return (sigma,)
            sh = dr.sh_eval(mi.Vector3f(*d), field.config.sh_degree - 1)
            c = list(nets[1](nn.CoopVec(g + list(sh))))
            return (sigma,) + tuple(field._colour(mi.Float(v)) for v in c)
        return body

    def density(self, points):
        """σ(p): mi.Float[N] for points mi.Point3f[N] (0 outside the box)."""
        if self._inference():
            return self._primal("density", points, None)[0]
        g, inside = self._geometry_rows(points)
        return self._sigma(g[0], inside)

    def __call__(self, points, dirs):
        """(σ mi.Float[N], rgb mi.Color3f[N]) at points mi.Point3f[N], unit dirs mi.Vector3f[N]."""
        import drjit as dr
        import mitsuba as mi
        n = dr.width(points)
        if self._inference():
            sigma, r, g, b = self._primal("full", points, dirs)
            return sigma, mi.Color3f(r, g, b)
        g, inside = self._geometry_rows(points)
        c = _run_mlp(self.colour_net, g + list(self._sh(dirs, n)))
        rgb = mi.Color3f(*[self._colour(v) for v in c])
        return self._sigma(g[0], inside), rgb

