"""The ``nerf`` Mitsuba integrator: a trained radiance field rendered by ``mi.render``.

The plugin is a thin adapter from Mitsuba's camera rays to :meth:`drnerf.model.Model.render_rays`,
drnerf's volume-rendering integral,

    C(r) = sum_k T_k (1 - exp(-sigma_k delta_k)) c_k + (1 - sum_k w_k) c_bg,
    T_k = exp(-sum_{j<k} sigma_j delta_j),   w_k = T_k (1 - exp(-sigma_k delta_k)),

the same code as training, evaluation and ``drnerf render``: near/far from the run's scene
bounds, then its sampler (stratified, hierarchical or occupancy-grid) and
:func:`drnerf.render.render_rays`.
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

Properties: ``checkpoint`` (path given to :func:`drnerf.model.load_model`), ``bg``
(float, rgb, or 'white' | 'black' | 'none'; default: the checkpoint's background),
``n_samples`` (int, replaces the sampler's sample count), ``aovs`` (comma-separated subset
of 'depth,opacity', default both; '' for none), ``chunk_samples`` (primal renders are
evaluated about this many samples at a time, so large frames fit in memory; derivative
passes run in one piece). An in-memory :class:`drnerf.model.Model` (or a bare field) is
attached with :meth:`NeRFIntegratorMixin.set_model` or :func:`nerf_integrator`.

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


import drjit as dr
import mitsuba as mi

#: Name of the plugin in Mitsuba scene descriptions.
PLUGIN_NAME = "nerf"
#: Output variables the plugin can return next to RGB, in this order.
AOV_CHOICES = ("depth", "opacity")
#: Samples evaluated at a time in primal renders. Measured on the demo's hash-grid run (2
#: loaded cores): a 200x200 frame took 3.3-4.2 s at 2^18, 2.8-2.9 s at 2^21; an 800x800 frame
#: peaked at 0.56 GB resident memory at 2^18 and 0.50 GB at 2^21 (2.4 GB at 2^22).
DEFAULT_CHUNK_SAMPLES = 1 << 21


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
        self.model = None
        self._params: dict = {}
        self._aovs = _parse_aovs(props.get("aovs", ",".join(AOV_CHOICES)))
        self._overrides = _overrides_from_props(props)
        self.chunk_samples = self._overrides.pop("chunk_samples", DEFAULT_CHUNK_SAMPLES)
        checkpoint = props.get("checkpoint", None)
        if checkpoint is not None:
            from drnerf.model import load_model
            self.set_model(load_model(str(checkpoint)))

    @property
    def field(self):
        return None if self.model is None else self.model.field

    def set_model(self, model):
        """Render ``model`` (a :class:`drnerf.model.Model`, or a bare field, which gets the
        default bounds and sampler); the plugin's bg and n_samples properties override the
        model's. Returns self."""
        from drnerf.model import Model

        if not isinstance(model, Model):
            model = Model(model)
        if "n_samples" in self._overrides:
            model = model.with_n_samples(self._overrides["n_samples"])
        if "bg" in self._overrides:
            model = model.replace(bg=self._overrides["bg"])
        self.model = model
        self._params = {_param_key(k): v for k, v in model.field.params.items()}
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
        m = self.model
        if m is None:
            return "NeRFIntegrator[no field]"
        return (f"NeRFIntegrator[field={type(m.field).__name__}, "
                f"sampler={m.sampler.to_dict()}, bounds={m.bounds.to_dict()}, bg={m.bg}, "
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
        if self.model is None:
            raise RuntimeError("integrator 'nerf': no field to render: give a 'checkpoint' "
                               "property or call integrator.set_model(model)")
        active = mi.Bool(active)

        # ---------------------------------------------------- Phase 1: rays in world space
        o, d = mi.Point3f(ray.o), dr.normalize(mi.Vector3f(ray.d))

        # ---------------------------------------------------- Phase 2: the volume integral
        if mode == dr.ADMode.Primal:
            out = self.model.render_rays_chunked(o, d, chunk_samples=self.chunk_samples)
        else:
            self._push_params()
            out = self.model.render_rays(o, d)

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
    """bg, n_samples, chunk_samples given as plugin properties (absent ones left out)."""
    from drnerf.config import parse_background

    out = {}
    if "bg" in props:
        out["bg"] = parse_background(props.get("bg") if not _is_color(props.get("bg"))
                                     else list(props.get("bg")), "integrator 'nerf': background")
    for key in ("n_samples", "chunk_samples"):
        if key in props:
            out[key] = int(props.get(key))
            if out[key] < 1:
                raise ValueError(f"integrator 'nerf': {key} must be >= 1, got {out[key]}")
    return out


def _is_color(value) -> bool:
    return not isinstance(value, (str, int, float)) and hasattr(value, "__len__")


def _param_key(name: str) -> str:
    return name.replace(".", "/")


def _field_key(name: str) -> str:
    return name.replace("/", ".")


def nerf_integrator(model, **props):
    """A ``nerf`` integrator for an in-memory :class:`drnerf.model.Model` (or a bare field):
    ``mi.load_dict`` + :meth:`set_model`.

    ``props`` are plugin properties (bg, n_samples, aovs, chunk_samples). Put the result in a
    scene dict (``'integrator': nerf_integrator(model)``) to have ``mi.traverse(scene)`` list
    the field's parameters.
    """
    integrator = mi.load_dict({"type": PLUGIN_NAME, **props})
    return integrator.set_model(model)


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
