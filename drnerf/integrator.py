"""The ``nerf`` Mitsuba integrator: a trained radiance field rendered by ``mi.render``.

The plugin turns each Mitsuba camera ray into drnerf's volume-rendering integral,

    C(r) = sum_k T_k (1 - exp(-sigma_k delta_k)) c_k + (1 - sum_k w_k) c_bg,
    T_k = exp(-sum_{j<k} sigma_j delta_j),   w_k = T_k (1 - exp(-sigma_k delta_k)),

through the same code as training, evaluation and ``drnerf render``: near/far from the
checkpoint's scene bounds, then the field's ray estimator (stratified, hierarchical or
occupancy-grid, :mod:`drnerf.render_image`), which calls :func:`drnerf.render.render_rays`.
Samples are deterministic (bin midpoints, no jitter), so a render does not depend on
Mitsuba's seed (``mi.render`` re-renders the backward pass with another seed) and primal,
forward and backward passes see the same samples.

World space: a Mitsuba scene's world space *is* drnerf's world space; only camera frames
differ (handled by :func:`drnerf.camera.mitsuba_sensor_dict`). Mitsuba's projective cameras
start rays on the near-clip plane; :meth:`NeRFIntegratorMixin.sample_rays` moves them back to
the camera centre so that depth is measured from the centre, as in drnerf.

Python::

    scene = mi.load_dict({'type': 'scene',
                          'integrator': {'type': 'nerf', 'checkpoint': 'runs/demo'},
                          'sensor': sensor_dict})
    img = mi.render(scene)            # TensorXf[H, W, 3 + n_aovs]: R, G, B, depth, opacity

XML: ``<integrator type="nerf"><string name="checkpoint" value="runs/demo"/></integrator>``.

Properties: ``checkpoint`` (path given to :func:`drnerf.checkpoint.load_field`), ``bg``
(float, rgb, or 'white' | 'black' | 'none'; default: the checkpoint's background),
``n_samples`` (int, replaces the estimator's sample count), ``aovs`` (comma-separated subset
of 'depth,opacity', default both; '' for none), ``chunk_samples`` (primal renders are
evaluated about this many samples at a time, so large frames fit in memory; derivative
passes run in one piece). An in-memory field (any object following the Field protocol) is
attached with :meth:`NeRFIntegratorMixin.set_field` or :func:`nerf_integrator`.

AOVs: ``depth`` is the expected distance of the surface from the camera centre,
sum_k w_k t_k / sum_k w_k (0 where the opacity is below 1e-4, as in ``drnerf render``'s EXR
Z channel); ``opacity`` is sum_k w_k. The
film's own alpha (rgba films) is binary: 1 where the ray crosses the scene bounds.

Derivatives: the field's parameters appear in ``mi.traverse(scene)`` as
``integrator.<name>`` (dots in names become '/'), so ``dr.backward`` of a loss on
``mi.render(scene, params)`` reaches them, and ``dr.forward`` from a parameter or from
``params['sensor.to_world']`` gives a derivative image.
"""
from __future__ import annotations

import dataclasses

import drjit as dr
import mitsuba as mi

#: Name of the plugin in Mitsuba scene descriptions.
PLUGIN_NAME = "nerf"
#: Output variables the plugin can return next to RGB, in this order.
AOV_CHOICES = ("depth", "opacity")
_BG_NAMES = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0), "none": None}
#: Scene box and samples per ray for a field that comes with neither metadata nor a config.
DEFAULT_AABB = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))
DEFAULT_SAMPLES = 128
#: Below this opacity a pixel has no depth (reported as 0).
MIN_OPACITY = 1e-4
#: Samples evaluated at a time in primal renders. Measured on the demo's hash-grid run (2
#: loaded cores): a 200x200 frame took 3.3-4.2 s at 2^18, 2.8-2.9 s at 2^21; an 800x800 frame
#: peaked at 0.56 GB resident memory at 2^18 and 0.50 GB at 2^21 (2.4 GB at 2^22).
DEFAULT_CHUNK_SAMPLES = 1 << 21


# ----------------------------------------------------------------------------------- settings

@dataclasses.dataclass(frozen=True)
class RenderSetup:
    """How the plugin samples and composites rays (everything but the field itself).

    bounds: :class:`drnerf.render_image.SceneBounds` (near/far planes and/or the scene box).
    estimator: the ray estimator (drnerf.render_image protocol: stratified, hierarchical,
        occupancy-grid, ...) that places samples and runs drnerf.render.render_rays; it is
        always called with ``key=None`` (deterministic samples).
    bg: background colour (3 floats, the dataset's colour space) or None (RGB stays
        premultiplied by opacity).
    chunk_samples: primal renders evaluate about this many samples at a time.
    """

    bounds: object
    estimator: object
    bg: tuple | None = (1.0, 1.0, 1.0)
    chunk_samples: int = DEFAULT_CHUNK_SAMPLES

    def __post_init__(self):
        if self.bg is not None and len(self.bg) != 3:
            raise ValueError(f"RenderSetup: bg must be 3 numbers or None, got {self.bg}")
        if int(self.chunk_samples) < 1:
            raise ValueError(f"RenderSetup: chunk_samples must be >= 1, got {self.chunk_samples}")

    @property
    def chunk_rays(self) -> int:
        return max(1, int(self.chunk_samples) // max(1, int(self.estimator.samples_per_ray)))


def parse_bg(value):
    """A background given as a name, a float or 3 numbers -> (r, g, b) floats or None.

    >>> parse_bg('white'), parse_bg(0.5), parse_bg([1, 0, 0]), parse_bg('none')
    ((1.0, 1.0, 1.0), (0.5, 0.5, 0.5), (1.0, 0.0, 0.0), None)
    """
    if value is None:
        return None
    if isinstance(value, str):
        if value.lower() not in _BG_NAMES:
            raise ValueError(f"background {value!r} is not one of {', '.join(_BG_NAMES)} "
                             "(or give a float or 3 numbers)")
        return _BG_NAMES[value.lower()]
    if isinstance(value, (int, float)):
        return (float(value),) * 3
    rgb = tuple(float(v) for v in value)
    if len(rgb) != 3:
        raise ValueError(f"background must have 3 components, got {len(rgb)}: {value!r}")
    return rgb


def _bounds_from_meta(meta: dict, field):
    from drnerf.render_image import SceneBounds

    for key in ("scene", "bounds", "scene_bounds"):
        if isinstance(meta.get(key), dict):
            return SceneBounds.from_dict(meta[key])
    if meta.get("aabb") is not None or meta.get("near") is not None:
        return SceneBounds(meta.get("near"), meta.get("far"), meta.get("aabb"))
    cfg = getattr(field, "config", None)
    if getattr(cfg, "aabb_min", None) is not None:
        return SceneBounds(aabb=(tuple(cfg.aabb_min), tuple(cfg.aabb_max)))
    return SceneBounds(aabb=DEFAULT_AABB)


def _estimator_from_meta(meta: dict, field, bounds):
    from drnerf.render_image import StratifiedEstimator, estimator_from_dict, make_estimator

    if isinstance(meta.get("estimator"), dict):
        return estimator_from_dict(meta["estimator"])
    if meta.get("n_samples") is not None:
        return StratifiedEstimator(int(meta["n_samples"]))
    if getattr(field, "config", None) is not None:
        return make_estimator(field, bounds)
    return StratifiedEstimator(DEFAULT_SAMPLES)


def with_n_samples(estimator, n_samples: int):
    """A copy of ``estimator`` with ``n_samples`` samples per ray (its state, e.g. an occupancy
    grid, carried over); ValueError for an estimator without that setting."""
    from drnerf.render_image import estimator_from_dict

    d = estimator.to_dict()
    if "n_samples" not in d:
        raise ValueError(f"integrator 'nerf': n_samples cannot be set for the "
                         f"{d.get('type')!r} estimator")
    new = estimator_from_dict({**d, "n_samples": int(n_samples)})
    new.load_state(estimator.state_arrays())
    return new


def setup_from_meta(field, meta: dict | None = None, *, n_samples: int | None = None,
                    bg="meta", chunk_samples: int | None = None, estimator=None,
                    bounds=None) -> RenderSetup:
    """The RenderSetup of a field: from checkpoint metadata, the field's config, or defaults.

    meta keys used (all optional): ``scene`` (SceneBounds.to_dict()) or ``near``/``far``/``aabb``;
    ``estimator`` (an estimator's to_dict(); its state is not in meta: pass a loaded one as
    ``estimator``) or ``n_samples``; ``bg`` (see :func:`parse_bg`).
    Without bounds, a field whose config has aabb_min/aabb_max uses that box, others
    :data:`DEFAULT_AABB`. Without an estimator, :func:`drnerf.render_image.make_estimator`.
    Keyword arguments override meta (``bg='meta'`` keeps meta's, default white).
    """
    meta = dict(meta or {})
    bounds = bounds if bounds is not None else _bounds_from_meta(meta, field)
    if estimator is None:
        estimator = _estimator_from_meta(meta, field, bounds)
    if n_samples is not None:
        estimator = with_n_samples(estimator, n_samples)
    if isinstance(bg, str) and bg == "meta":
        bg = parse_bg(meta.get("bg", "white"))
    return RenderSetup(bounds, estimator, bg, chunk_samples or DEFAULT_CHUNK_SAMPLES)


# ----------------------------------------------------------------------------------- the integral

def integrate_rays(field, o, d, setup: RenderSetup) -> dict:
    """Render rays through ``field`` (Field protocol) with ``setup``'s estimator.

    near/far come from :func:`drnerf.render_image.near_far`, then ``estimator.render`` (which
    calls drnerf.render.render_rays) with deterministic samples — the same path as
    ``drnerf render`` and evaluation.
    o: mi.Point3f[R], d: mi.Vector3f[R] (unit, world space). Returns a dict with rgb
    (mi.Color3f[R], composited over setup.bg), depth (mi.Float[R], the expected distance
    of the surface from o: sum_k w_k t_k / sum_k w_k, 0 where opacity < 1e-4), opacity
    (mi.Float[R], sum_k w_k) and hit (mi.Bool[R], the ray has a non-empty sampling interval).
    Differentiable w.r.t. the field's parameters and o, d.
    """
    from drnerf.render_image import bg_color, near_far

    near, far = near_far(o, d, setup.bounds)
    out = setup.estimator.render(field, o, d, near, far, bg_color(setup.bg), None)
    a = out["opacity"]
    depth = dr.select(a > MIN_OPACITY, out["depth"] / dr.maximum(a, MIN_OPACITY), 0.0)
    return {"rgb": out["rgb"], "depth": depth, "opacity": out["opacity"], "hit": far > near}


def integrate_rays_chunked(field, o, d, setup: RenderSetup) -> dict:
    """:func:`integrate_rays` evaluated ``setup.chunk_rays`` rays at a time (primal only).

    Same inputs and outputs (evaluated arrays); memory is bounded by one chunk's samples.
    The chunk offset goes into kernels as an opaque value, so all full chunks share kernels.
    """
    n, chunk = dr.width(o), setup.chunk_rays
    if n <= chunk:
        out = integrate_rays(field, o, d, setup)
        dr.eval(out)
        return out
    dr.eval(o, d)
    res = {"rgb": dr.zeros(mi.Color3f, n), "depth": dr.zeros(mi.Float, n),
           "opacity": dr.zeros(mi.Float, n), "hit": dr.zeros(mi.Bool, n)}
    for start in range(0, n, chunk):
        m = min(chunk, n - start)
        idx = dr.arange(mi.UInt32, m) + dr.opaque(mi.UInt32, start)
        part = integrate_rays(field, dr.gather(mi.Point3f, o, idx),
                              dr.gather(mi.Vector3f, d, idx), setup)
        for key, value in part.items():
            dr.scatter(res[key], value, idx)
        dr.eval(res)
    return res


# ----------------------------------------------------------------------------------- the plugin

class NeRFIntegratorMixin:
    """Mitsuba integrator that renders a drnerf radiance field (see the module docstring).

    The methods of the plugin; :func:`integrator_class` copies them into a subclass of the
    active variant's ``ADIntegrator`` (a variant-specific nanobind base, which allows no second
    base class), so no Mitsuba class is touched at import time and every variant gets its own
    plugin class. ``self._base`` is that ADIntegrator.
    """

    _base = None

    def __init__(self, props: mi.Properties):
        self._base.__init__(self, props)
        if not mi.variant().endswith("_rgb"):
            raise ValueError(f"integrator 'nerf': needs an RGB variant (e.g. llvm_ad_rgb), "
                             f"the active one is {mi.variant()}")
        self.field = None
        self.setup = None
        self._params: dict = {}
        self._aovs = _parse_aovs(props.get("aovs", ",".join(AOV_CHOICES)))
        self._overrides = _overrides_from_props(props)
        checkpoint = props.get("checkpoint", None)
        if checkpoint is not None:
            from drnerf.checkpoint import load_checkpoint
            ckpt = load_checkpoint(str(checkpoint))   # the estimator carries its state
            self.set_field(ckpt.field, ckpt.meta, estimator=ckpt.estimator)

    def set_field(self, field, meta: dict | None = None, **overrides):
        """Render ``field`` (Field protocol) with the setup from ``meta`` (checkpoint metadata).

        Properties given to the plugin (bg, n_samples, chunk_samples) override ``meta``;
        keyword ``overrides`` (arguments of :func:`setup_from_meta`: bg, n_samples,
        estimator, bounds, chunk_samples) override both. Returns self.
        """
        self.setup = setup_from_meta(field, meta, **{**self._overrides, **overrides})
        self.field = field
        self._params = {_param_key(k): v for k, v in field.params.items()}
        return self

    # -------------------------------------------------------------- Mitsuba object interface

    def aov_names(self):
        return list(self._aovs)

    def traverse(self, callback):
        for key, value in self._params.items():
            callback.put(key, value, mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys):
        if self.field is not None and keys:
            self._push_params()

    def to_string(self):
        s = self.setup
        if s is None:
            return "NeRFIntegrator[no field]"
        return (f"NeRFIntegrator[field={type(self.field).__name__}, "
                f"estimator={s.estimator.to_dict()}, bounds={s.bounds.to_dict()}, bg={s.bg}, "
                f"aovs={list(self._aovs)}]")

    def _push_params(self):
        """Hand the (possibly replaced or grad-enabled) traversed tensors to the field."""
        self.field.load_params({_field_key(k): v for k, v in self._params.items()})

    # -------------------------------------------------------------- rays

    def sample_rays(self, scene, sensor, sampler):
        """Mitsuba's primary rays, with origins moved from the near-clip plane to the centre.

        A projective camera starts ray o + t d at t = near_clip / (d . forward); drnerf
        measures depth from the camera centre, so the origin moves back by that distance.
        """
        ray, weight, pos = self._base.sample_rays(self, scene, sensor, sampler)
        near_clip = getattr(sensor, "near_clip", None)
        if near_clip is not None and near_clip() > 0:
            with dr.resume_grad():
                fwd = dr.normalize(sensor.world_transform() @ mi.Vector3f(0, 0, 1))
                ray.o = ray.o - ray.d * (near_clip() / dr.dot(ray.d, fwd))
        return ray, weight, pos

    # -------------------------------------------------------------- sample()

    def sample(self, mode, scene, sampler, ray, depth=None, δL=None, δaovs=None,
               state_in=None, active=True, **kwargs):
        """Radiance, validity and AOVs of a wavefront of camera rays.

        Primal mode renders in chunks; forward/backward modes evaluate one differentiable
        expression that ADIntegrator's render_forward / render_backward propagate through.
        Returns ``(L: mi.Color3f, valid: mi.Bool, aovs: list[mi.Float], state)``.
        """
        if self.field is None:
            raise RuntimeError("integrator 'nerf': no field to render: give a 'checkpoint' "
                               "property or call integrator.set_field(field, meta)")
        active = mi.Bool(active)

        # ---------------------------------------------------- Phase 1: rays in world space
        o, d = mi.Point3f(ray.o), dr.normalize(mi.Vector3f(ray.d))

        # ---------------------------------------------------- Phase 2: the volume integral
        if mode == dr.ADMode.Primal:
            out = integrate_rays_chunked(self.field, o, d, self.setup)
        else:
            self._push_params()
            out = integrate_rays(self.field, o, d, self.setup)

        # ---------------------------------------------------- Phase 3: film outputs
        L = dr.select(active, out["rgb"], 0.0)
        aovs = [dr.select(active, out[name], 0.0) for name in self._aovs]
        return L, active & out["hit"], aovs, None


def _parse_aovs(value) -> tuple:
    names = tuple(n.strip() for n in str(value).split(",") if n.strip())
    bad = [n for n in names if n not in AOV_CHOICES]
    if bad:
        raise ValueError(f"integrator 'nerf': unknown AOV(s) {bad} in aovs={value!r}: choose "
                         f"from {', '.join(AOV_CHOICES)} (comma-separated, '' for none)")
    return names


def _overrides_from_props(props) -> dict:
    """:func:`setup_from_meta` overrides given as plugin properties (absent ones left out)."""
    out = {}
    if "bg" in props:
        out["bg"] = parse_bg(props.get("bg") if not _is_color(props.get("bg"))
                             else list(props.get("bg")))
    for key in ("n_samples", "chunk_samples"):
        if key in props:
            out[key] = int(props.get(key))
    return out


def _is_color(value) -> bool:
    return not isinstance(value, (str, int, float)) and hasattr(value, "__len__")


def _param_key(name: str) -> str:
    return name.replace(".", "/")


def _field_key(name: str) -> str:
    return name.replace("/", ".")


def nerf_integrator(field, meta: dict | None = None, **props):
    """A ``nerf`` integrator for an in-memory field: ``mi.load_dict`` + :meth:`set_field`.

    ``props`` are plugin properties (bg, n_samples, aovs, chunk_samples). Put the result in a
    scene dict (``'integrator': nerf_integrator(field, meta)``) to have ``mi.traverse(scene)``
    list the field's parameters.
    """
    integrator = mi.load_dict({"type": PLUGIN_NAME, **props})
    return integrator.set_field(field, meta)


_CLASSES: dict = {}


def integrator_class():
    """The plugin class for the active variant: NeRFIntegratorMixin + that variant's ADIntegrator."""
    variant = mi.variant()
    if variant not in _CLASSES:
        base = mi.ad.integrators.common.ADIntegrator
        methods = {k: v for k, v in vars(NeRFIntegratorMixin).items()
                   if k not in ("__dict__", "__weakref__")}
        _CLASSES[variant] = type("NeRFIntegrator", (base,), {**methods, "_base": base})
    return _CLASSES[variant]


def register() -> None:
    """Register the ``nerf`` plugin with Mitsuba for the active variant (idempotent)."""
    cls = integrator_class()
    mi.register_integrator(PLUGIN_NAME, lambda props: cls(props))
