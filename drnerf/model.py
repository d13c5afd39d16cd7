"""The Model: a field with its sampler, scene bounds, background and colour space.

Everything that turns rays or cameras into colours goes through a :class:`Model`: training,
``drnerf eval``, ``drnerf render``, the demo, the ``nerf`` Mitsuba plugin and the benchmarks.
One ray batch renders as

1. near/far per ray from the scene bounds (:func:`drnerf.sampling.near_far`);
2. the sampler says where to evaluate (:mod:`drnerf.samplers`, :mod:`drnerf.occupancy`);
3. the field runs there (only on the kept samples, compacted, when the sampler culls);
4. the one volume-rendering integral :func:`drnerf.render.render_rays`::

       C(r) = Σ_i T_i (1 - exp(-σ_i δ_i)) c_i + (1 - Σ_i w_i) c_bg,   T_i = exp(-Σ_{j<i} σ_j δ_j)

Whole images without gradients (:meth:`Model.render_camera`, :meth:`Model.render_rays_chunked`)
go through :meth:`Model.render_inference`: a sampler with a renderer of its own (the occupancy
grid's segment marcher) sums the same quadrature per ray without holding all R·S candidates.

:func:`load_model` reads a checkpoint (its :class:`drnerf.checkpoint.RunRecord` and arrays);
:meth:`Model.state_arrays` / :meth:`Model.load_state` are the model's whole state (field
parameters and sampler state, e.g. the occupancy grid and its refresh counter).
"""
from __future__ import annotations

import numpy as np

from drnerf.bounds import DEFAULT_AABB, SceneBounds
from drnerf.errors import UserError
from drnerf.io import available_memory  # noqa: F401  (part of this module's API)

#: Points per field call in :meth:`Model.density` / :meth:`Model.query`.
QUERY_CHUNK = 1 << 18
#: Bytes of the output of :meth:`Model.render_camera` per pixel (rgb, opacity, depth float32).
BYTES_PER_PIXEL = 20
#: Rough working memory per sample of one render chunk (points, directions, field values, the
#: integral's arrays), for the memory check of :meth:`Model.render_camera`.
BYTES_PER_SAMPLE = 128
#: Floats one hidden layer's activations over a render chunk may hold: a field whose MLP is
#: ``config.width`` wide renders at most this over the width samples at a time (the classic
#: field, 256 wide: 2^18). A 200x200 frame of the classic field through the ``nerf``
#: integrator (2^21 samples a chunk) peaked at 10.22 GB resident without this cap, 1.64 GB
#: with it (``scripts/bench_memory.py RUN --render SCENE``). The hash-grid fields (MLPs 32
#: or 64 wide, no ``width``) keep their chunks.
CHUNK_ACTIVATION_FLOATS = 1 << 26


def require_memory(nbytes: int, what: str) -> None:
    """Raise :class:`UserError` (before anything is allocated) when ``nbytes`` exceed the
    available memory."""
    avail = available_memory()
    if avail is not None and nbytes > avail:
        raise UserError(f"{what} needs about {nbytes / 2 ** 30:.1f} GiB of memory and "
                        f"{avail / 2 ** 30:.1f} GiB are available: use a smaller size "
                        "(--width/--height)")


def _field_aabb(field):
    cfg = getattr(field, "config", None)
    if getattr(cfg, "aabb_min", None) is not None:
        return (tuple(cfg.aabb_min), tuple(cfg.aabb_max))
    return None


class Model:
    """A radiance field ready to render: ``field``, ``sampler``, ``bounds``, ``bg``,
    ``colorspace`` and the run ``record`` it came from (None for an in-memory model).

    Args:
        field: any :class:`drnerf.field.Field`.
        sampler: default :func:`drnerf.samplers.make_sampler` of the field.
        bounds: :class:`drnerf.bounds.SceneBounds`; default the field's box, else
            :data:`drnerf.bounds.DEFAULT_AABB`.
        bg: the evaluation background, 3 floats in the dataset's colour space, or None.
        colorspace: 'srgb' | 'linear', the colour space the field predicts.
        frame: None, or a :class:`drnerf.poses.Similarity` from the world frame of the
            cameras and points given to this model to the field's frame (a pose-refined run:
            the dataset's frame to the refined one). Rays, points and depths are mapped
            through it; the trainer renders in the field's frame (None).
        environment: None, or the :class:`drnerf.environment.EnvironmentMap` behind the field.
        warp: None, or a :class:`drnerf.ndc.NDCWarp`: the field lives in the normalised
            device coordinates of a reference camera (forward-facing captures), applied after
            ``frame``; ``bounds`` then give the box in NDC.
    """

    def __init__(self, field, sampler=None, bounds: SceneBounds | None = None,
                 bg=(1.0, 1.0, 1.0), colorspace: str = "srgb", record=None, frame=None,
                 environment=None, warp=None):
        from drnerf.samplers import make_sampler

        if bounds is None:
            bounds = SceneBounds(aabb=_field_aabb(field) or DEFAULT_AABB)
        self.field, self.bounds, self.record = field, bounds, record
        self.sampler = sampler if sampler is not None else make_sampler(field, bounds)
        self.bg = None if bg is None else tuple(float(v) for v in bg)
        self.colorspace = colorspace
        self.frame = frame
        #: None, or the :class:`drnerf.environment.EnvironmentMap` behind the field: rays
        #: then end on it instead of a background (opacity 1 everywhere).
        self.environment = environment
        self.warp = warp

    @property
    def params(self) -> dict:
        """Everything training optimizes: the field's parameters and the environment's."""
        out = dict(self.field.params)
        if self.environment is not None:
            out.update(self.environment.params)
        return out

    def load_params(self, params) -> None:
        """Take new parameter values from a dict or an optimizer (field and environment)."""
        self.field.load_params(params)
        if self.environment is not None:
            self.environment.load_params(params)

    def _behind(self, d, bg):
        """The background of rays ``d`` (unit, in the field's frame before any NDC warp, where
        training learned the environment): the environment's colour where there is one, else
        ``bg``."""
        return bg if self.environment is None else self.environment.lookup(d)

    def _opaque(self, res: dict) -> dict:
        """With an environment every ray ends on it: opacity 1 and every ray a hit."""
        import drjit as dr
        import mitsuba as mi

        if self.environment is not None:
            n = dr.width(res["opacity"])
            res["opacity"] = dr.full(mi.Float, 1.0, n)
            res["hit"] = dr.full(mi.Bool, True, n)
        return res

    @property
    def field_aabb(self) -> np.ndarray:
        """float64 (2, 3): the scene box in the field's frame, where the sampler marches
        (bounds, else the field's, else default; in NDC with a :attr:`warp`)."""
        box = self.bounds.aabb or _field_aabb(self.field) or DEFAULT_AABB
        return np.asarray(box, dtype=np.float64).reshape(2, 3)

    @property
    def _frame_aabb(self) -> np.ndarray:
        """The scene box in the field's frame before any warp (with an NDC warp: the world box
        of the NDC box cut at the warp's far depth)."""
        box = self.field_aabb
        return box if self.warp is None else self.warp.world_box(box)

    @property
    def aabb(self) -> np.ndarray:
        """float64 (2, 3): the scene box in the caller's frame, the frame of point queries,
        meshes and drawings: :attr:`field_aabb`, or with a :attr:`frame` the axis-aligned
        bounds of its 8 corners mapped back into the caller's frame (a box that holds it)."""
        box = self._frame_aabb
        if self.frame is None:
            return box
        corners = np.array([[box[i, 0], box[j, 1], box[k, 2]]
                            for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        back = self.frame.inverse().points(corners)
        return np.stack([back.min(axis=0), back.max(axis=0)])

    def replace(self, sampler=None, bg="model") -> "Model":
        """A model sharing this one's field and bounds with another sampler and/or bg."""
        return Model(self.field, sampler if sampler is not None else self.sampler, self.bounds,
                     self.bg if isinstance(bg, str) and bg == "model" else bg,
                     self.colorspace, self.record, self.frame, self.environment, self.warp)

    def without_environment(self) -> "Model":
        """This model with no environment behind its field (the field's own opacity and
        premultiplied colour, e.g. for geometry)."""
        m = self.replace()
        m.environment = None
        return m

    def with_n_samples(self, n_samples: int) -> "Model":
        """This model with ``n_samples`` samples per ray (sampler state carried over)."""
        from drnerf.samplers import with_n_samples

        return self.replace(sampler=with_n_samples(self.sampler, n_samples))

    # ------------------------------------------------------------------ rays
    def _bg_color(self, bg):
        import mitsuba as mi

        if isinstance(bg, str) and bg == "model":
            bg = self.bg
        if bg is None or isinstance(bg, mi.Color3f):
            return bg
        return mi.Color3f(*[float(v) for v in bg])

    def render_rays(self, o, d, key: int | None = None, bg="model", step: int | None = None,
                    distortion: bool = False):
        """Render rays o ``mi.Point3f[R]``, unit d ``mi.Vector3f[R]``; differentiable w.r.t.
        the field's parameters and o, d.

        ``key``: jittered training samples (int) or None (deterministic). ``bg``: 'model'
        (:attr:`bg`), None (premultiplied), 3 floats or a ``mi.Color3f`` (width 1 or R).
        ``step``: the training step, for samplers that change during training.
        Returns ``{'rgb': mi.Color3f[R], 'opacity', 'depth': mi.Float[R]`` (Σ w t / Σ w, 0 where
        opacity < 1e-4), ``'hit': mi.Bool[R]`` (non-empty interval), ``'weights'``} plus the
        sampler's extras (``rgb_coarse``), ``n_evaluated`` (int) when it counts samples,
        ``buckets`` (padded batch sizes of a marching pass, a tuple) when it marched, and
        ``ray_mask`` (``mi.Bool[R]``) when only those rays fit a training step's sample budget
        (the others rendered no sample and belong to no loss). ``distortion``: also return
        ``'distortion'`` (``mi.Float[R]``, :func:`drnerf.render.distortion_loss` of each ray's
        weights over its [near, far]).
        """
        from drnerf.occupancy import evaluate_compacted
        from drnerf.render import distortion_loss, render_rays
        from drnerf.sampling import near_far

        rays = self._field_rays(o, d)
        o, d = rays[2], rays[3]
        b = self._behind(rays[1], self._bg_color(bg))
        near, far = near_far(o, d, self.bounds)
        s = self.sampler.sample(self.field, o, d, near, far, key=key, step=step, bg=b)
        counted = {"n": s.n_evaluated}
        if s.values is not None:
            field_fn = lambda _p, _d: s.values             # noqa: E731
        elif s.keep is not None:
            def field_fn(points, dirs):
                sigma, rgb, counted["n"] = evaluate_compacted(
                    self.field, points, dirs, s.keep, s.n_pad, rays=(o, d, s.t, s.n_samples))
                return sigma, rgb
        else:
            field_fn = self.field
        out = render_rays(field_fn, o, d, s.t, s.far, s.n_samples, b)
        res = {"rgb": out["rgb"], "opacity": out["opacity"],
               "depth": self._caller_depth(out["depth_normalized"], rays),
               "hit": far > near, "weights": out["weights"], **s.extra}
        if counted["n"] is not None:
            res["n_evaluated"] = int(counted["n"])
        if s.buckets:
            res["buckets"] = s.buckets
        if s.ray_mask is not None:
            res["ray_mask"] = s.ray_mask
        if distortion and self.bounds.contract:     # in s, the rays' normalised places
            import drjit as dr

            from drnerf.contraction import dr_ray_mid, dr_s_of_t

            S = s.n_samples
            lo, hi = self.bounds.aabb
            mid, n0, f0 = (dr.repeat(v, S) for v in (dr_ray_mid(o, d, lo, hi, near), near,
                                                       s.far))
            s_t = dr_s_of_t(s.t, n0, mid, f0)
            s_d = dr_s_of_t(s.t + out["deltas"], n0, mid, f0) - s_t
            res["distortion"] = distortion_loss(out["weights"], s_t, s_d, 0.0, 1.0, S)
        elif distortion:
            res["distortion"] = distortion_loss(out["weights"], s.t, out["deltas"], near, s.far,
                                                s.n_samples)
        return self._opaque(res)

    def render_rays_chunked(self, o, d, bg="model", chunk_samples: int | None = None) -> dict:
        """:meth:`render_inference` (deterministic, primal only) about ``chunk_samples``
        samples at a time: rgb, opacity, depth, hit as evaluated arrays of width R. The chunk
        offset is an opaque kernel input, so all full chunks share kernels."""
        import drjit as dr
        import mitsuba as mi

        n, chunk = dr.width(o), self._chunk_rays(chunk_samples)
        keys = ("rgb", "opacity", "depth", "hit")
        if n <= chunk:
            out = self.render_inference(o, d, bg)
            dr.eval(out)
            return out
        dr.eval(o, d)
        res = {"rgb": dr.zeros(mi.Color3f, n), "depth": dr.zeros(mi.Float, n),
               "opacity": dr.zeros(mi.Float, n), "hit": dr.zeros(mi.Bool, n)}
        for start in range(0, n, chunk):
            idx = dr.arange(mi.UInt32, min(chunk, n - start)) + dr.opaque(mi.UInt32, start)
            part = self.render_inference(dr.gather(mi.Point3f, o, idx),
                                         dr.gather(mi.Vector3f, d, idx), bg)
            for k in keys:
                dr.scatter(res[k], part[k], idx)
            dr.eval(res)
        return res

    def render_inference(self, o, d, bg="model") -> dict:
        """Deterministic primal rendering of rays o ``mi.Point3f[R]``, unit d
        ``mi.Vector3f[R]``, without gradients: ``{'rgb': mi.Color3f[R], 'opacity',
        'depth': mi.Float[R], 'hit': mi.Bool[R]}`` as :meth:`render_rays` gives them (equal
        up to float rounding, tests/test_occupancy.py). A sampler with a marched
        renderer of its own (``sampler.render``, e.g.
        :meth:`drnerf.occupancy.OccupancySampler.render`) renders them; otherwise
        :meth:`render_rays` does."""
        import drjit as dr

        from drnerf.sampling import near_far

        b = self._bg_color(bg)
        render = getattr(self.sampler, "render", None)
        with dr.suspend_grad():
            if render is None:
                out = self.render_rays(o, d, None, b)
                return {k: out[k] for k in ("rgb", "opacity", "depth", "hit")}
            rays = self._field_rays(o, d)
            o, d = rays[2], rays[3]
            b = self._behind(rays[1], b)
            near, far = near_far(o, d, self.bounds)
            out = render(self.field, o, d, near, far, b)
            return self._opaque({"rgb": out["rgb"], "opacity": out["opacity"],
                                 "depth": self._caller_depth(out["depth"], rays),
                                 "hit": far > near})

    def _field_rays(self, o, d):
        """Rays of the caller's frame in the field's: ``(o, d)`` in the frame (:attr:`frame`;
        unchanged without one), then ``(o, d)`` in the field's space (the frame's, or NDC with
        a :attr:`warp`). Returns ``(o_frame, d_frame, o_field, d_field)``."""
        of, df = (o, d) if self.frame is None else self.frame.rays(o, d)
        if self.warp is None:
            return of, df, of, df
        on, dn, _ = self.warp.rays(of, df)
        return of, df, on, dn

    def _caller_depth(self, depth, rays):
        """Depths along the field's rays (``rays``: :meth:`_field_rays`) in the caller's units:
        through the warp back to the frame, divided by the frame's scale."""
        if self.warp is not None:
            depth = self.warp.depth(rays[0], rays[1], rays[2], rays[3], depth)
        return depth if self.frame is None else depth * (1.0 / self.frame.s)

    @property
    def mlp_width(self) -> int | None:
        """The hidden width of a field with wide MLPs (its ``config.width``: the classic and
        mlp fields), whose activations over every sample set a render's memory; None for the
        hash-grid fields (32- or 64-wide MLPs)."""
        width = getattr(getattr(self.field, "config", None), "width", None)
        return width if isinstance(width, int) and width > 0 else None

    def _chunk_samples(self, chunk_samples: int | None) -> int:
        if chunk_samples is None:
            chunk_samples = getattr(self.sampler, "render_chunk_samples", 1 << 18)
        if int(chunk_samples) < 1:
            raise UserError(f"chunk_samples must be >= 1, got {chunk_samples}")
        if self.mlp_width is not None:
            return min(int(chunk_samples), max(1, CHUNK_ACTIVATION_FLOATS // self.mlp_width))
        return int(chunk_samples)

    def _chunk_rays(self, chunk_samples: int | None) -> int:
        """Rays per chunk of :meth:`render_inference`: chunk_samples over the samples per ray
        it holds at once (the sampler's ``render_samples_per_ray``, else all of them)."""
        per_ray = getattr(self.sampler, "render_samples_per_ray", self.sampler.samples_per_ray)
        return max(1, self._chunk_samples(chunk_samples) // max(1, per_ray))

    # ------------------------------------------------------------------ images
    def render_camera(self, c2w: np.ndarray, K, bg=None, chunk_samples: int | None = None,
                      progress: bool = False, supersample: int = 1) -> dict:
        """Render the image of camera (``c2w`` (4, 4) OpenGL camera-to-world, ``K``
        :class:`drnerf.camera.Intrinsics`): deterministic samples, no gradients, rays through
        pixel centres (index j W + i, row 0 at the top).

        ``supersample`` s > 1: s x s rays per pixel, through the centres of an s x s grid of
        sub-pixels (pixel (i, j) gets (i + (a + ½)/s, j + (b + ½)/s), a, b = 0..s-1), averaged:
        the box-filtered pixel, as a ground truth rendered with a box filter is. Colour and
        opacity are the means; depth is the opacity-weighted mean of the sub-rays' depths.

        Streams chunks of about ``chunk_samples`` samples (default: the sampler's
        ``render_chunk_samples``, else 2^18) straight into the output, so memory is the output
        plus one chunk; a size that cannot fit raises :class:`UserError` before allocating.

        ``bg``: None (rgb premultiplied), 'model' or 3 floats (composited).
        Returns float32 numpy ``{'rgb': [H, W, 3], 'opacity': [H, W], 'depth': [H, W]}``
        (depth from the camera centre, 0 where opacity < 1e-4).
        """
        import drjit as dr
        import mitsuba as mi

        from drnerf.camera import CameraArrays, rays_for_pixels, subpixel_positions

        W, H = int(K.width), int(K.height)
        s = int(supersample)
        if s < 1:
            raise UserError(f"supersample must be >= 1 rays per pixel side, got {supersample}")
        ss = s * s
        n, chunk_samples = W * H, self._chunk_samples(chunk_samples)
        chunk = max(1, self._chunk_rays(chunk_samples) // ss)     # pixels per chunk
        require_memory(n * BYTES_PER_PIXEL + chunk_samples * BYTES_PER_SAMPLE,
                       f"a {W}x{H} image")
        b = self._bg_color(bg)
        cams = CameraArrays.from_numpy(np.asarray(c2w, dtype=np.float64).reshape(1, 4, 4), K)
        out = {"rgb": np.empty((H, W, 3), np.float32), "opacity": np.empty((H, W), np.float32),
               "depth": np.empty((H, W), np.float32)}
        flat = {"rgb": out["rgb"].reshape(n, 3), "opacity": out["opacity"].reshape(n),
                "depth": out["depth"].reshape(n)}
        bar = _chunk_bar(progress, n, chunk)
        with dr.suspend_grad():
            for start in range(0, n, chunk):
                m = min(chunk, n - start)
                r = dr.arange(mi.UInt32, m * ss)
                idx = r // ss + dr.opaque(mi.UInt32, start)
                sub = r % ss
                px, py = subpixel_positions(idx % W, idx // W, sub, s)
                o, d = rays_for_pixels(cams, dr.zeros(mi.UInt32, m * ss), px, py)
                res = self.render_inference(o, d, b)
                dr.eval(res["rgb"], res["depth"], res["opacity"])
                rgb = np.asarray(res["rgb"].numpy()).reshape(3, m, ss)
                alpha = np.asarray(res["opacity"].numpy()).reshape(m, ss)
                depth = np.asarray(res["depth"].numpy()).reshape(m, ss)
                a = alpha.mean(1)
                flat["rgb"][start:start + m] = rgb.mean(2).T
                flat["opacity"][start:start + m] = a
                flat["depth"][start:start + m] = depth[:, 0] if ss == 1 else np.where(
                    a >= 1e-4, (depth * alpha).sum(1) / np.maximum(alpha.sum(1), 1e-12), 0.0)
                if bar is not None:
                    bar.update(m)
        if bar is not None:
            bar.close()
        return out

    # ------------------------------------------------------------------ point queries
    def density(self, points: np.ndarray) -> np.ndarray:
        """σ float32 (N,) at world points (N, 3), in chunks of :data:`QUERY_CHUNK`."""
        return self._query(points, None)[0]

    def query(self, points: np.ndarray, dirs: np.ndarray) -> tuple:
        """(σ float32 (N,), rgb float32 (N, 3)) at points (N, 3) seen along unit dirs (N, 3)."""
        return self._query(points, dirs)

    def _query(self, points, dirs) -> tuple:
        import drjit as dr
        import mitsuba as mi

        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        dd = None if dirs is None else np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        if self.frame is not None:
            p = self.frame.points(p)
            dd = None if dd is None else dd @ self.frame.R.T
        if self.warp is not None:
            dd = None if dd is None else self.warp.directions(p, dd)
            p = self.warp.points(p)
        p = p.astype(np.float32)
        dd = None if dd is None else dd.astype(np.float32)
        if dd is not None and dd.shape != p.shape:
            raise UserError(f"query: {len(p)} points but {len(dd)} directions")
        sigma = np.empty(len(p), np.float32)
        rgb = None if dd is None else np.empty((len(p), 3), np.float32)
        with dr.suspend_grad():
            for s in range(0, len(p), QUERY_CHUNK):
                pc = mi.Point3f(*[mi.Float(np.ascontiguousarray(p[s:s + QUERY_CHUNK, k]))
                                  for k in range(3)])
                if dd is None and hasattr(self.field, "density"):
                    sig = self.field.density(pc)
                else:
                    dc = mi.Vector3f(0, 0, 1) if dd is None else mi.Vector3f(
                        *[mi.Float(np.ascontiguousarray(dd[s:s + QUERY_CHUNK, k]))
                          for k in range(3)])
                    sig, col = self.field(pc, dc + dr.zeros(mi.Vector3f, dr.width(pc)))
                    if rgb is not None:
                        dr.eval(col)
                        rgb[s:s + QUERY_CHUNK] = np.asarray(col.numpy()).reshape(3, -1).T
                dr.eval(sig)
                sigma[s:s + QUERY_CHUNK] = sig.numpy()
        return sigma, rgb

    def data_frame(self) -> np.ndarray:
        """(4, 4) from the world frame of the dataset's files to the run's (the record's
        ``data_frame``: LLFF and COLMAP captures are put upright), the identity when the
        files' poses were used as they are."""
        rec = self.record
        m = None if rec is None else getattr(rec, "data_frame", None)
        return np.eye(4) if m is None else np.asarray(m, np.float64).reshape(4, 4)

    def move_into_run_frame(self, ds) -> bool:
        """Put the cameras (and box) of ``ds`` (a :class:`drnerf.loaders.Dataset`) into this
        run's world frame, in place; True when they moved. A capture drnerf puts upright
        (LLFF, COLMAP) is upright about its own cameras (``ds.world_from_file``), the run's
        world about its training cameras (:meth:`data_frame`): both are taken through the
        files' frame, so another dataset of the same world (some of the cameras, or the same
        poses in another format) is seen where the run sees it. For the run's own dataset the
        two frames are one and nothing moves."""
        W = np.eye(4) if ds.world_from_file is None else \
            np.asarray(ds.world_from_file, np.float64)
        M = self.data_frame() @ np.linalg.inv(W)
        if np.allclose(M, np.eye(4), rtol=0.0, atol=1e-12):
            return False
        ds.c2w = M @ np.asarray(ds.c2w, np.float64)
        if ds.aabb is not None:                 # the box about the moved box's corners
            lo, hi = np.asarray(ds.aabb, np.float64)
            corners = np.array([[(lo, hi)[b >> k & 1][k] for k in range(3)] for b in range(8)])
            moved = corners @ M[:3, :3].T + M[:3, 3]
            ds.aabb = np.stack([moved.min(axis=0), moved.max(axis=0)])
        ds.world_from_file = self.data_frame()
        return True

    #: A contracted model's :meth:`occupied_cells` stop at this many box half-sizes from the
    #: box's centre (the cells beyond reach infinity).
    CONTRACTED_CELLS_EXTENT = 4.0

    def occupied_cells(self):
        """float32 (M, 3) world centres of the occupied occupancy-grid cells, or None (in
        contracted space, those within :data:`CONTRACTED_CELLS_EXTENT` half-sizes of the box)."""
        fn = getattr(self.sampler, "occupied_cells", None)
        cells = None if fn is None else fn()
        if cells is not None and self.bounds.contract:
            lo, hi = (np.asarray(v, np.float64) for v in self.bounds.aabb)
            y = np.abs((cells - 0.5 * (lo + hi)) / (0.5 * (hi - lo))).max(axis=1)
            cells = cells[y <= self.CONTRACTED_CELLS_EXTENT]
        if cells is not None and self.warp is not None:
            zf = 1.0 + 2.0 * self.warp.near / -self.warp.far
            cells = self.warp.inverse_points(cells[cells[:, 2] <= zf])
        if cells is None or self.frame is None:
            return None if cells is None else np.asarray(cells, np.float32)
        return self.frame.inverse().points(cells).astype(np.float32)

    # ------------------------------------------------------------------ training and state
    def update(self, step: int) -> bool:
        """After optimizer step ``step``: refresh the sampler (e.g. the occupancy grid)."""
        return bool(self.sampler.update(step, self.field))

    def state_arrays(self) -> dict:
        """The whole state as numpy arrays: ``field/<param>`` and ``sampler/<name>``."""
        out = {f"field/{k}": v for k, v in self.field.state_arrays().items()}
        out.update({f"sampler/{k}": v for k, v in self.sampler.state_arrays().items()})
        if self.environment is not None:
            out.update({f"environment/{k}": v
                        for k, v in self.environment.state_arrays().items()})
        return out

    def save(self, run_dir, step: int | None = None, extra_arrays: dict | None = None):
        """Write this model as a checkpoint into ``run_dir`` (``checkpoint.json`` +
        ``.npz``); ``step`` defaults to the record's (0 without one), ``extra_arrays`` (e.g.
        ``opt/...``) are stored beside the state. Returns the :class:`RunRecord` written."""
        import dataclasses

        from drnerf.checkpoint import RunRecord, save_checkpoint

        rec = self.record
        step = (rec.step if rec is not None else 0) if step is None else int(step)
        keep = {} if rec is None else {k: getattr(rec, k) for k in (
            "data", "downscale", "image_size", "train", "train_state", "data_frame",
            "data_views")}
        new = RunRecord(step=step, field=dataclasses.asdict(self.field.config),
                        sampler=self.sampler.to_dict(), bounds=self.bounds,
                        bg=self.bg if self.bg is not None else (1.0, 1.0, 1.0),
                        colorspace=self.colorspace,
                        frame=None if self.frame is None else self.frame.to_dict(),
                        environment=None if self.environment is None
                        else self.environment.to_dict(),
                        warp=None if self.warp is None else self.warp.to_dict(), **keep)
        save_checkpoint(run_dir, new, {**self.state_arrays(), **(extra_arrays or {})})
        return new

    def load_state(self, arrays: dict) -> None:
        """Inverse of :meth:`state_arrays` (into a model of the same configuration)."""
        import mitsuba as mi

        field = {k[6:]: v for k, v in arrays.items() if k.startswith("field/")}
        self.field.load_params({k: mi.TensorXf(np.asarray(v, np.float32))
                                for k, v in field.items()})
        self.sampler.load_state({k[8:]: v for k, v in arrays.items()
                                 if k.startswith("sampler/")})
        if self.environment is not None and "environment/texture" in arrays:
            self.environment.load_params({"environment.texture": mi.TensorXf(
                np.asarray(arrays["environment/texture"], np.float32))})


def _chunk_bar(enabled: bool, n: int, chunk: int):
    from drnerf.io import show_progress

    if not show_progress(enabled) or n <= chunk:
        return None
    from tqdm import tqdm

    return tqdm(total=n, unit="px", unit_scale=True, leave=False, dynamic_ncols=True)


#: Candidates per ray of a contracted field (at least): its rays run out to infinity. At a fixed
#: 1500 steps on two unbounded captures (scenes/garden.xml and a 360 view of
#: scenes/street.xml as COLMAP data, seed 0), 96 / 128 / 192 candidates gave 28.43 / 28.69 /
#: 28.30 and 28.37 / 29.65 / 30.01 dB.
CONTRACTED_SAMPLES = 128


def check_hdr_field(field_name: str) -> None:
    """UserError (one line) unless field config ``field_name`` can have colours above 1 (a
    hash-grid field: ``colour_activation``)."""
    from drnerf.field import make_config

    if not hasattr(make_config(field_name), "colour_activation"):
        raise UserError(f"--hdr needs a hash-grid field (--config fast or hashgrid); "
                        f"{field_name!r} has colours in [0, 1] only")


def new_model(field_name: str, bounds: SceneBounds, seed: int = 0, bg=(1.0, 1.0, 1.0),
              colorspace: str = "srgb", hdr: bool = False) -> Model:
    """A freshly initialised model of registered field config ``field_name`` for a scene
    (with contracted ``bounds``: its occupancy grid contracted, at least
    :data:`CONTRACTED_SAMPLES` candidates per ray; a hash-grid field measures its density in
    the power of ten that follows the box's size, :func:`drnerf.hashgrid.density_unit_for`).
    ``hdr``: unbounded colours (a hash-grid field's ``colour_activation='exp'``)."""
    import dataclasses

    from drnerf.field import make_config, make_field

    config = make_config(field_name, aabb=bounds.aabb, seed=seed)
    if hdr:
        check_hdr_field(field_name)
        config = dataclasses.replace(config, colour_activation="exp")
    if hasattr(config, "density_unit") and bounds.aabb is not None:
        from drnerf.hashgrid import density_unit_for

        config = dataclasses.replace(config, density_unit=density_unit_for(bounds.aabb))
    if bounds.contract:
        if not hasattr(config, "occupancy"):
            raise UserError(f"field {field_name!r} cannot contract space: --contract needs an "
                            "occupancy-grid field (--config fast or hashgrid)")
        config = dataclasses.replace(config, occupancy=dataclasses.replace(
            config.occupancy, contract=True,
            n_samples=max(config.occupancy.n_samples, CONTRACTED_SAMPLES)))
    field = make_field(config)
    return Model(field, None, bounds, bg, colorspace)


def model_from_checkpoint(ckpt) -> Model:
    """The :class:`Model` of a loaded :class:`drnerf.checkpoint.Checkpoint`."""
    from drnerf.field import field_from_state
    from drnerf.samplers import sampler_from_dict

    rec = ckpt.record
    field = field_from_state(rec.field, ckpt.arrays_with("field/"))
    sampler = sampler_from_dict(rec.sampler)
    sampler.load_state(ckpt.arrays_with("sampler/"))
    from drnerf.poses import Similarity

    env = None
    if rec.environment is not None:
        from drnerf.environment import EnvironmentMap

        env = EnvironmentMap.from_state(rec.environment, ckpt.arrays_with("environment/"))
    from drnerf.ndc import NDCWarp

    bounds = rec.bounds
    if bounds.aabb is not None and (bounds.near is not None or bounds.far is not None):
        # runs trained before near/far gave way to the box: near/far were distances from
        # the dataset's cameras, the box holds the scene for any camera
        bounds = SceneBounds(aabb=bounds.aabb, contract=bounds.contract)
    return Model(field, sampler, bounds, rec.bg, rec.colorspace, rec,
                 Similarity.from_dict(rec.frame), env, NDCWarp.from_dict(rec.warp))


def load_model(path) -> Model:
    """The model saved in a run folder, ``checkpoint.json`` or ``checkpoint.npz``.

    Raises :class:`UserError` (one line) for a missing, corrupt, foreign or newer-version
    checkpoint, or a pair of files not written together (a run still being written)."""
    from drnerf.checkpoint import load_checkpoint

    return model_from_checkpoint(load_checkpoint(path))


def moved_cameras_note(data) -> str:
    """The line saying that dataset ``data``'s cameras were moved into a run's frame
    (:meth:`Model.move_into_run_frame`)."""
    return (f"note: the cameras of '{data}' are taken from its files' frame into the run's "
            "(each capture is put upright about its own cameras)")
