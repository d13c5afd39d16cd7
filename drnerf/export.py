"""Geometry out of a trained field: meshes, point clouds and Mitsuba scenes.

The library behind ``drnerf export``. Everything here takes a *model* (an object with
``density(points)``, ``query(points, dirs)``, ``render_camera(c2w, K)`` and ``aabb``, see
:mod:`drnerf.model`) or plain numpy arrays, so each step can be tested on a closed-form field.

Mesh (``--mesh``), in world coordinates (the dataset's frame):

1. **Grid.** The box (``--bbox``; default the model's scene box grown by 2 %, :func:`auto_box`)
   is sampled on a grid of cubic voxels with ``resolution`` samples along its longest side
   (:func:`grid_spec`).
2. **Surface field** ``f`` on the grid, one of (``--surface``):

   - ``tsdf`` (default): truncated signed distances to the surfaces seen in the training
     views, fused over the views (:func:`fuse_tsdf`). Each training view is rendered
     (expected depth z = sum_k w_k t_k / sum_k w_k and opacity a = sum_k w_k); a voxel at
     distance r from the camera along the ray of pixel p gets s = min(1, (z_p - r) / tau)
     when the pixel is opaque (a_p >= 0.5) and s = 1 when it is background; views with
     s <= -1 (the voxel hides behind the surface) do not vote. f = -mean(s), so f > 0 inside;
     voxels no view votes on count as inside (f = 1) when some view has them in its image
     (hidden in all) and as empty (f = -1) when none does. The surface is f = 0.
   - ``density``: the field's density sigma itself, at ``--level`` (see :func:`auto_level`).
   - ``carve``: sigma, emptied (0) where the fused views say "free" (mean s > 0.5) and filled
     (+inf) where no view sees the voxel in front of a surface; surface at ``--level``.

3. **Marching cubes** (scikit-image's ``marching_cubes``) at the level, with ``f`` oriented
   so that larger is inside (:func:`mesh_from_grid`).
4. **Floaters**: connected components with fewer than ``min_component`` of the mesh's faces
   are dropped (:func:`remove_small_components`; ``--keep-floaters`` keeps them).
5. **Vertex colours** (:func:`colours_along_normals`): the colour seen looking at the vertex
   along its inward normal, -n: the field's (sigma, rgb) at ``n_steps`` points from 3 voxels
   outside to 3 voxels inside, composited like a ray (w_k = T_k (1 - exp(-sigma_k delta))),
   normalised by sum_k w_k; where that is below 1e-3, the field's colour at the vertex seen
   along -n. The colours are in the run's colour space (sRGB for PNG datasets).

Point cloud (``--pointcloud``): the expected-depth points of the training views' pixels with
opacity >= 0.9, coloured with the rendered colour C / a (:func:`depth_points`).

Files: PLY written with ``plyfile`` (binary little endian; vertex ``x y z`` float,
``red green blue`` uchar sRGB-encoded, optionally ``linear_r linear_g linear_b`` float; faces
``vertex_indices`` int lists), which Blender, MeshLab and Mitsuba read; a Mitsuba XML scene
with the mesh and its linear vertex colours as a diffuse ``mesh_attribute`` texture
(:func:`mitsuba_scene_xml`). All writes are atomic.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drnerf.errors import UserError
from drnerf.io import available_memory, show_progress

#: Smallest grid resolution accepted (samples along the longest box side).
MIN_RESOLUTION = 16
#: Bytes of memory per grid sample the export needs at its peak (float32 surface field and
#: weights on the host and in Dr.Jit, marching cubes' float64 copy and edge tables).
BYTES_PER_SAMPLE = 40
#: Opacity above which a rendered pixel counts as a surface (TSDF) / a point (point cloud).
SURFACE_OPACITY = 0.5
POINT_OPACITY = 0.9
SURFACES = ("tsdf", "density", "carve")
#: Training views are rendered at most this wide for the TSDF, the auto level and point clouds.
MAX_VIEW_WIDTH = 200
#: Training views used by default (spread evenly over the split).
DEFAULT_VIEWS = 50


# --------------------------------------------------------------------------------------------
# The grid
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class GridSpec:
    """A regular grid of samples: point (i, j, k) is ``lo + (i, j, k) * spacing``.

    lo: float64 (3,) first sample; spacing: float (voxel edge); shape: (nx, ny, nz) ints.
    """

    lo: np.ndarray
    spacing: float
    shape: tuple

    @property
    def n(self) -> int:
        return int(np.prod(self.shape))

    @property
    def hi(self) -> np.ndarray:
        return self.lo + (np.asarray(self.shape) - 1) * self.spacing

    def points(self, start: int, stop: int) -> np.ndarray:
        """float32 (stop - start, 3) world points of flat indices [start, stop) (C order:
        index = (i ny + j) nz + k)."""
        idx = np.arange(start, stop, dtype=np.int64)
        nx, ny, nz = self.shape
        ijk = np.stack([idx // (ny * nz), (idx // nz) % ny, idx % nz], -1)
        return (self.lo + ijk * self.spacing).astype(np.float32)


def parse_bbox(text, default) -> np.ndarray:
    """``--bbox``: :func:`drnerf.bounds.parse_box` ('auto' -> ``default``)."""
    from drnerf.bounds import parse_box

    return parse_box(text, default, "--bbox")


def auto_box(aabb, pad: float = 0.02) -> np.ndarray:
    """``--bbox auto``: the model's box grown by ``pad`` of its longest side on every face,
    so surfaces that touch the box are closed. Example: [0, 1]^3 -> [-0.02, 1.02]^3."""
    box = np.asarray(aabb, np.float64).reshape(2, 3)
    m = pad * float((box[1] - box[0]).max())
    return np.stack([box[0] - m, box[1] + m])


def grid_spec(box: np.ndarray, resolution: int, memory: int | None = None) -> GridSpec:
    """Cubic voxels over ``box`` (2, 3) with ``resolution`` samples along its longest side.

    spacing h = L_max / (resolution - 1); axis a gets floor(L_a / h) + 1 samples (at least 2),
    so the grid never leaves the box: a box 2 x 1.1 x 1 at resolution 17 gives h = 0.125 and
    shape (17, 9, 9), its samples up to (2, 1, 1).
    UserError if resolution < 16, or the grid needs more than ``memory`` bytes
    (:data:`BYTES_PER_SAMPLE` per sample; default: :func:`drnerf.io.available_memory`,
    no check when that is unknown).
    """
    resolution = int(resolution)
    if resolution < MIN_RESOLUTION:
        raise UserError(f"--resolution {resolution} is too small: use at least "
                        f"{MIN_RESOLUTION} (default 256)")
    ext = box[1] - box[0]
    h = float(ext.max()) / (resolution - 1)
    shape = tuple(int(max(2, math.floor(e / h + 1e-9) + 1)) for e in ext)
    spec = GridSpec(np.asarray(box[0], np.float64), h, shape)
    memory = available_memory() if memory is None else int(memory)
    need = spec.n * BYTES_PER_SAMPLE
    if memory is not None and need > memory:
        fit = int(resolution * (memory / need) ** (1 / 3))
        raise UserError(f"--resolution {resolution}: a {'x'.join(map(str, shape))} grid needs "
                        f"about {need / 2**30:.1f} GiB, {memory / 2**30:.1f} GiB are available "
                        f"(use --resolution {max(fit, MIN_RESOLUTION)} or less)")
    return spec


def check_box_meets_field(box, model) -> None:
    """UserError (one line) when a bounded field's box and ``box`` (``--bbox``, in the run's
    frame) share no volume: the field is empty there. A contracted field reaches all of
    space, so any box meets it."""
    if model.bounds.contract or model.aabb is None:
        return
    lo, hi = (np.asarray(v, np.float64) for v in model.aabb)
    box = np.asarray(box, np.float64)
    if np.all(box[0] < hi) and np.all(box[1] > lo):
        return
    text = lambda b: "(" + ", ".join(f"{v:.4g}" for v in b) + ")"   # noqa: E731
    raise UserError(f"--bbox {text(box[0])} - {text(box[1])} lies outside the run's box "
                    f"{text(lo)} - {text(hi)}, where its field is empty: give a box that "
                    "meets it")


def _bar(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    enabled = show_progress(enabled)

    return tqdm(total=total, desc=desc, unit="pt" if total > 10_000 else "it",
                unit_scale=True, disable=not enabled, leave=False)


def density_grid(density_fn, spec: GridSpec, chunk: int = 1 << 18, progress: bool = False,
                 keep=None) -> np.ndarray:
    """sigma at every grid point, float32 ``spec.shape``, evaluated ``chunk`` points at a time.

    density_fn: (N, 3) float32 world points -> (N,) densities. keep: optional callable
    (N, 3) -> bool (N,); points where it is False get 0 without calling density_fn (e.g.
    cells the occupancy grid marks empty).
    """
    out = np.zeros(spec.n, np.float32)
    with _bar(spec.n, "density", progress) as bar:
        for s in range(0, spec.n, chunk):
            e = min(s + chunk, spec.n)
            p = spec.points(s, e)
            if keep is None:
                out[s:e] = density_fn(p)
            else:
                m = np.asarray(keep(p), bool)
                if m.any():
                    out[s:e][m] = density_fn(p[m])
            bar.update(e - s)
    return out.reshape(spec.shape)


def occupied_mask_fn(cells: np.ndarray | None, aabb: np.ndarray, margin_cells: int = 1):
    """A ``keep`` callable for :func:`density_grid` from occupied cell centres (M, 3), or None.

    The cell size is the smallest gap between distinct centre x coordinates (None when fewer
    than two distinct x occur: no masking); a point is kept when its cell or a neighbour
    within ``margin_cells`` is occupied.
    """
    if cells is None or len(cells) == 0:
        return None
    lo, hi = np.asarray(aabb[0], np.float64), np.asarray(aabb[1], np.float64)
    xs = np.unique(cells[:, 0])
    if len(xs) < 2:
        return None
    G = max(1, int(round((hi[0] - lo[0]) / float(np.min(np.diff(xs))))))
    res = np.zeros((G, G, G), bool)
    ijk = np.clip(np.floor((cells - lo) / (hi - lo) * G).astype(int), 0, G - 1)
    res[ijk[:, 0], ijk[:, 1], ijk[:, 2]] = True
    if margin_cells > 0:
        from scipy.ndimage import binary_dilation
        res = binary_dilation(res, iterations=margin_cells)

    def keep(p):
        q = np.floor((p - lo) / (hi - lo) * G).astype(int)
        inside = np.all((q >= 0) & (q < G), axis=1)
        out = np.zeros(len(p), bool)
        qi = q[inside]
        out[inside] = res[qi[:, 0], qi[:, 1], qi[:, 2]]
        return out

    return keep


# --------------------------------------------------------------------------------------------
# Marching cubes, components, normals
# --------------------------------------------------------------------------------------------

def value_range_text(values: np.ndarray) -> str:
    """'min .. max (median m)' of the finite values of a grid, for error messages."""
    v = values[np.isfinite(values)]
    if v.size == 0:
        return "no finite values"
    return f"{float(v.min()):.4g} .. {float(v.max()):.4g} (median {float(np.median(v)):.4g})"


def mesh_from_grid(values: np.ndarray, level: float, spec: GridSpec, what: str = "density",
                   fix: str = "choose --level inside that range"):
    """Marching cubes of ``values`` (``spec.shape``, larger = inside) at ``level``.

    Returns ``(verts float64 (V, 3) world, faces int64 (F, 3))``; faces are wound so that
    their normals (v1 - v0) x (v2 - v0) point outward (towards smaller values).
    UserError when the level gives no surface, naming the range of ``values`` (``what``) and
    the ``fix``.
    """
    from skimage.measure import marching_cubes

    v = np.asarray(values, np.float32)
    if not np.all(np.isfinite(v)):   # carve's +inf (filled space): the largest float32
        v = np.where(np.isfinite(v), v, np.float32(np.finfo(np.float32).max))
    v = np.ascontiguousarray(v)
    lo, hi = float(v.min()), float(v.max())
    if not (lo < level < hi):
        raise UserError(f"level {level:.4g} gives an empty mesh: the {what} on the grid spans "
                        f"{value_range_text(values)}; {fix}")
    verts, faces, _, _ = marching_cubes(v, level=float(level),
                                        spacing=(spec.spacing,) * 3,
                                        gradient_direction="ascent", allow_degenerate=False)
    verts = verts.astype(np.float64) + spec.lo
    return verts, faces.astype(np.int64)


def face_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(v1 - v0) x (v2 - v0) per face, (F, 3) float64 (length = twice the face's area)."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return np.cross(b - a, c - a)


def vertex_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit area-weighted vertex normals (V, 3): sum of the adjacent faces' normals."""
    fn = face_normals(verts, faces)
    n = np.zeros_like(verts)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.maximum(length, 1e-30)


def remove_small_components(verts: np.ndarray, faces: np.ndarray, min_fraction: float):
    """Drop connected components (sharing vertices) with fewer than ``min_fraction`` of the
    faces; unused vertices go too. Returns ``(verts, faces, n_components_removed)``.

    Example: two disjoint tetrahedra (4 faces each) and min_fraction 0.6 keep neither
    (each has 50 %); 0.4 keeps both.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(faces) == 0:
        return verts, faces, 0
    V = len(verts)
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(V, V))
    n_comp, label = connected_components(graph, directed=False)
    face_label = label[faces[:, 0]]
    counts = np.bincount(face_label, minlength=n_comp)
    keep_comp = counts >= min_fraction * len(faces)
    keep_face = keep_comp[face_label]
    removed = int(np.count_nonzero((~keep_comp) & (counts > 0)))
    return (*compact_mesh(verts, faces[keep_face]), removed)


def compact_mesh(verts: np.ndarray, faces: np.ndarray) -> tuple:
    """Remove vertices no face uses; faces renumbered. Returns ``(verts, faces)``."""
    used = np.zeros(len(verts), bool)
    used[faces.ravel()] = True
    new_index = np.cumsum(used) - 1
    return verts[used], new_index[faces]


# --------------------------------------------------------------------------------------------
# Vertex colours
# --------------------------------------------------------------------------------------------

def composite_colours(sigma: np.ndarray, rgb: np.ndarray, delta: float) -> tuple:
    """Volume-render K samples per ray: (C (V, 3), A (V,)) from sigma (V, K), rgb (V, K, 3).

    alpha_k = 1 - exp(-sigma_k delta), T_k = prod_{j<k} (1 - alpha_j), w_k = T_k alpha_k,
    C = sum_k w_k c_k, A = sum_k w_k. Example: sigma = (0, inf) gives w = (0, 1): C = c_1.
    """
    alpha = 1.0 - np.exp(-np.maximum(sigma, 0.0).astype(np.float64) * delta)
    T = np.cumprod(np.concatenate([np.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1]], 1), 1)
    w = T * alpha
    return np.einsum("vk,vkc->vc", w, rgb), w.sum(1)


def colours_along_normals(query_fn, verts: np.ndarray, normals: np.ndarray, h: float,
                          n_steps: int = 12, chunk: int = 1 << 15,
                          progress: bool = False) -> np.ndarray:
    """The colour seen looking at each vertex along its inward normal, (V, 3) in [0, 1].

    Samples x_k = v + n (3 h - 6 h (k + 0.5) / K), k < K = n_steps (3 voxels h outside to 3
    inside), direction -n; :func:`composite_colours` with delta = 6 h / K, divided by the
    opacity A. Where A < 1e-3 the field's colour at v (direction -n) is used.
    query_fn: (points (N, 3), dirs (N, 3)) -> (sigma (N,), rgb (N, 3)).
    """
    V, K = len(verts), int(n_steps)
    delta = 6.0 * h / K
    offs = 3.0 * h - delta * (np.arange(K) + 0.5)
    out = np.zeros((V, 3), np.float32)
    with _bar(V, "colours", progress) as bar:
        for s in range(0, V, chunk):
            v, n = verts[s:s + chunk], normals[s:s + chunk]
            m = len(v)
            p = (v[:, None, :] + n[:, None, :] * offs[None, :, None]).reshape(-1, 3)
            d = np.repeat(-n, K, axis=0)
            sigma, rgb = query_fn(p.astype(np.float32), d.astype(np.float32))
            C, A = composite_colours(sigma.reshape(m, K), rgb.reshape(m, K, 3), delta)
            col = C / np.maximum(A, 1e-3)[:, None]
            weak = A < 1e-3
            if weak.any():
                col[weak] = query_fn(v[weak].astype(np.float32), (-n[weak]).astype(np.float32))[1]
            out[s:s + m] = np.clip(col, 0.0, 1.0)
            bar.update(m)
    return out


# --------------------------------------------------------------------------------------------
# Training-view renders: depth points, TSDF fusion, auto level
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DepthView:
    """One rendered view: OpenGL c2w (4, 4), Intrinsics K, float32 [H, W] expected depth
    (distance from the camera centre) and opacity, and rgb [H, W, 3] premultiplied."""

    c2w: np.ndarray
    K: object
    depth: np.ndarray
    opacity: np.ndarray
    rgb: np.ndarray


def render_depth_views(model, cameras, progress: bool = False,
                       max_width: int | None = MAX_VIEW_WIDTH) -> list:
    """Render ``cameras`` (list of (c2w, K)) with ``model.render_camera`` (no background, and
    the field alone: a learned environment would make every pixel opaque); views wider than
    ``max_width`` are rendered at that width (same field of view)."""
    from tqdm import tqdm

    from drnerf.views import resize_intrinsics

    if getattr(model, "environment", None) is not None:
        model = model.without_environment()
    views = []
    for c2w, K in tqdm(cameras, desc="views", unit="view", disable=not show_progress(progress),
                       leave=False):
        if max_width is not None and K.width > max_width:
            K = resize_intrinsics(K, width=int(max_width))
        out = model.render_camera(np.asarray(c2w, np.float64), K, bg=None)
        views.append(DepthView(np.asarray(c2w, np.float64), K, out["depth"], out["opacity"],
                               out["rgb"]))
    return views


def depth_points(view: DepthView, min_opacity: float = POINT_OPACITY) -> tuple:
    """World points at the expected depth of pixels with opacity >= ``min_opacity`` and their
    colours C / a: ``(points float64 (N, 3), rgb float32 (N, 3))``.

    Pixel (i, j) looks along the unit direction of ``drnerf.camera.rays_numpy`` (pixel
    centres); x = o + z d.
    """
    from drnerf.camera import rays_numpy

    H, W = view.opacity.shape
    j, i = np.nonzero(view.opacity >= min_opacity)
    o, d = rays_numpy(view.c2w, view.K, i + 0.5, j + 0.5)
    p = o + d * view.depth[j, i, None].astype(np.float64)
    a = view.opacity[j, i, None]
    return p, np.clip(view.rgb[j, i] / np.maximum(a, 1e-6), 0.0, 1.0).astype(np.float32)


def auto_level(density_fn, views: list) -> float:
    """``--level auto``: the median density sigma at the training views' surface points
    (expected depth of pixels with opacity >= 0.5), i.e. the iso-value the field has where
    the training rays end. UserError when no pixel is opaque."""
    pts = [depth_points(v, SURFACE_OPACITY)[0] for v in views]
    pts = np.concatenate(pts) if pts else np.zeros((0, 3))
    if len(pts) == 0:
        raise UserError("--level auto: no training pixel has opacity >= 0.5; the field is "
                        "empty (give --level SIGMA, or train longer)")
    if len(pts) > 200_000:
        pts = pts[np.random.default_rng(0).choice(len(pts), 200_000, replace=False)]
    return float(np.median(density_fn(pts.astype(np.float32))))


def fuse_tsdf(spec: GridSpec, views: list, tau: float, progress: bool = False) -> tuple:
    """Fused truncated signed distance of the views' surfaces (see the module docstring).

    For grid point x and view (c2w, K, z, a): q = c2w^-1 x (camera frame, looking down -Z),
    pixel (u, v) = (cx + fx q_x / -q_z, cy - fy q_y / -q_z), r = |q|;
    s = min(1, (z_p - r) / tau) if a_p >= 0.5 else 1; the view votes when x projects inside
    the image in front of the camera and s > -1.
    Returns ``(f, seen)`` numpy float32 / bool ``spec.shape``: f = -mean(s) over the votes
    (> 0 inside); points no view votes on get f = 1 when some view has them in its image
    (hidden behind surfaces in all) and f = -1 when none does (outside every view: unknown,
    treated as empty). ``seen``: some view has the point in its image.
    Runs in Dr.Jit, one kernel per view over the whole grid (camera values are opaque, so the
    kernel compiles once).
    """
    import drjit as dr
    import mitsuba as mi
    from tqdm import tqdm

    nx, ny, nz = spec.shape
    n = spec.n
    with dr.suspend_grad():
        idx = dr.arange(mi.UInt32, n)
        ijk = mi.Point3f(mi.Float(idx // (ny * nz)), mi.Float((idx // nz) % ny),
                         mi.Float(idx % nz))
        op = lambda v: dr.opaque(mi.Float, float(v))
        # recomputed inside every view's kernel: cheaper than keeping 12 bytes per point
        x = mi.Point3f(op(spec.lo[0]), op(spec.lo[1]), op(spec.lo[2])) + ijk * op(spec.spacing)
        total = dr.zeros(mi.Float, n)
        votes = dr.zeros(mi.Float, n)
        seen = dr.zeros(mi.Bool, n)
        for view in tqdm(views, desc="fusing", unit="view",
                         disable=not show_progress(progress), leave=False):
            s, vote, inside = _view_sdf(x, view, tau)
            total += dr.select(vote, s, 0.0)
            votes += dr.select(vote, 1.0, 0.0)
            seen |= inside
            dr.eval(total, votes, seen)
        f = dr.select(votes > 0, -total / dr.maximum(votes, 1.0), dr.select(seen, 1.0, -1.0))
        dr.eval(f)
        return (np.asarray(f.numpy(), np.float32).reshape(spec.shape),
                np.asarray(seen.numpy(), bool).reshape(spec.shape))


def _view_sdf(x, view: DepthView, tau: float) -> tuple:
    """Per-point (s, votes, inside image) of one view for :func:`fuse_tsdf` (Dr.Jit)."""
    import drjit as dr
    import mitsuba as mi

    w2c = np.linalg.inv(view.c2w)
    op = lambda v: dr.opaque(mi.Float, float(v))
    R = [[op(w2c[r, c]) for c in range(3)] for r in range(3)]
    t = [op(w2c[r, 3]) for r in range(3)]
    q = [R[r][0] * x.x + R[r][1] * x.y + R[r][2] * x.z + t[r] for r in range(3)]
    z = -q[2]
    K = view.K
    H, W = view.opacity.shape
    zs = dr.maximum(z, 1e-6)
    u = op(K.cx) + op(K.fx) * q[0] / zs
    v = op(K.cy) - op(K.fy) * q[1] / zs
    inside = (z > 1e-6) & (u >= 0) & (u < op(W)) & (v >= 0) & (v < op(H))
    pix = mi.UInt32(dr.floor(v)) * W + mi.UInt32(dr.floor(u))
    depth = dr.gather(mi.Float, mi.Float(view.depth.ravel()), pix, inside)
    alpha = dr.gather(mi.Float, mi.Float(view.opacity.ravel()), pix, inside)
    r = dr.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2])
    s = dr.select(alpha >= SURFACE_OPACITY, dr.minimum(1.0, (depth - r) / op(tau)), 1.0)
    return s, inside & (s > -1.0), inside


def carve_density(sigma: np.ndarray, f: np.ndarray) -> np.ndarray:
    """``--surface carve``: sigma with free space emptied and hidden space filled.

    f is :func:`fuse_tsdf`'s field (f = -mean s): f < -0.5 (the views agree the point is in
    front of the surfaces) -> 0; f >= 1 (no view sees the point in front of a surface) ->
    +inf; elsewhere sigma.
    """
    out = np.where(f < -0.5, np.float32(0.0), sigma).astype(np.float32)
    out[f >= 1.0] = np.inf
    return out


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------

def colours_to_uint8(rgb: np.ndarray) -> np.ndarray:
    """[0, 1] floats (N, 3) -> uint8 round(255 c), clipped. Example: 0.5 -> 128."""
    return np.clip(np.round(np.asarray(rgb, np.float64) * 255.0), 0, 255).astype(np.uint8)


def display_and_linear(rgb: np.ndarray, colorspace: str) -> tuple:
    """(sRGB-encoded, linear) copies of colours given in a run's colour space ('srgb' or
    'linear'), both (N, 3) float in [0, 1]. Example: srgb 0.5 -> (0.5, 0.2140)."""
    from drnerf.io import linear_to_srgb, srgb_to_linear

    c = np.clip(np.asarray(rgb, np.float64), 0.0, 1.0)
    if colorspace == "linear":
        return linear_to_srgb(c), c
    return c, srgb_to_linear(c)


def write_ply(path, verts: np.ndarray, rgb: np.ndarray, faces: np.ndarray | None = None,
              linear_rgb: np.ndarray | None = None) -> None:
    """Binary little-endian PLY, atomic, written with plyfile.

    vertex: ``x y z`` float32, ``red green blue`` uchar (``rgb`` in [0, 1], sRGB-encoded:
    what MeshLab and Blender show; Mitsuba loads them as the attribute ``vertex_color`` with
    values 0..255) and, when ``linear_rgb`` is given, ``linear_r linear_g linear_b`` float32
    (Mitsuba: attribute ``vertex_linear_color``); face (when given): ``vertex_indices``
    (uchar count, int32 indices).
    """
    from plyfile import PlyData, PlyElement

    from drnerf.io import atomic_output

    c = colours_to_uint8(rgb)
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "u1"), ("green", "u1"),
              ("blue", "u1")]
    if linear_rgb is not None:
        fields += [("linear_r", "f4"), ("linear_g", "f4"), ("linear_b", "f4")]
    vert = np.empty(len(verts), dtype=fields)
    for k, name in enumerate("xyz"):
        vert[name] = verts[:, k]
    for k, name in enumerate(("red", "green", "blue")):
        vert[name] = c[:, k]
    for k, name in enumerate(("linear_r", "linear_g", "linear_b") if linear_rgb is not None
                             else ()):
        vert[name] = linear_rgb[:, k]
    elements = [PlyElement.describe(vert, "vertex")]
    if faces is not None:
        face = np.empty(len(faces), dtype=[("vertex_indices", "i4", (3,))])
        face["vertex_indices"] = faces.astype(np.int32)
        elements.append(PlyElement.describe(face, "face"))
    with atomic_output(path) as tmp:
        PlyData(elements, text=False, byte_order="<").write(str(tmp))


def read_ply(path) -> dict:
    """``{'verts': float64 (V, 3), 'rgb': uint8 (V, 3) or None, 'faces': int64 (F, 3) or
    None}`` of a PLY (for tests and checks)."""
    from plyfile import PlyData

    ply = PlyData.read(str(path))
    v = ply["vertex"].data
    names = v.dtype.names
    out = {"verts": np.stack([v["x"], v["y"], v["z"]], -1).astype(np.float64),
           "rgb": (np.stack([v["red"], v["green"], v["blue"]], -1)
                   if "red" in names else None), "faces": None,
           "linear_rgb": (np.stack([v["linear_r"], v["linear_g"], v["linear_b"]], -1)
                          if "linear_r" in names else None)}
    if "face" in ply:
        out["faces"] = np.stack(ply["face"].data["vertex_indices"]).astype(np.int64)
    return out


def sensor_xml(c2w_gl, K, spp: int = 64) -> str:
    """A Mitsuba ``perspective`` sensor element for the camera (c2w_gl OpenGL (4, 4), K
    :class:`~drnerf.camera.Intrinsics` with square pixels): the field of view along x, the
    principal point, ``to_world = c2w_gl @ diag(-1, 1, -1, 1)`` (rotation columns made unit),
    an RGBA ``hdrfilm`` of K's size with a box filter, ``spp`` independent samples."""
    import math

    from drnerf.camera import gl_to_mitsuba, mitsuba_principal_point_offsets

    c2w = np.array(c2w_gl, dtype=np.float64)
    c2w[:3, :3] /= np.linalg.norm(c2w[:3, :3], axis=0, keepdims=True)
    m = " ".join(f"{v:.9g}" for v in gl_to_mitsuba(c2w).ravel())
    ppx, ppy = mitsuba_principal_point_offsets(K)
    return f"""  <sensor type="perspective">
    <float name="fov" value="{math.degrees(K.camera_angle_x):.9g}"/>
    <string name="fov_axis" value="x"/>
    <float name="principal_point_offset_x" value="{ppx:.9g}"/>
    <float name="principal_point_offset_y" value="{ppy:.9g}"/>
    <transform name="to_world"><matrix value="{m}"/></transform>
    <sampler type="independent"><integer name="sample_count" value="{int(spp)}"/></sampler>
    <film type="hdrfilm"><integer name="width" value="{K.width}"/><integer name="height" value="{K.height}"/><string name="pixel_format" value="rgba"/><rfilter type="box"/></film>
  </sensor>
"""


def mitsuba_scene_xml(ply_file: str, emitter_radiance: float = 1.0, camera=None) -> str:
    """A Mitsuba 3 scene: the PLY mesh with a diffuse BSDF whose reflectance is the mesh's
    linear vertex colour (``mesh_attribute`` texture of ``vertex_linear_color``, the PLY's
    ``linear_r linear_g linear_b``), a constant environment (``emitter_radiance``) and a path
    tracer that hides the emitter (transparent background, as ``drnerf dataset`` renders).
    ``camera``: (c2w_gl, K) of a sensor to include (:func:`sensor_xml`; the scene then
    renders as it is), or None. ``ply_file`` is written as given (relative paths resolve
    against the XML's folder). The colours are the radiance the field shows, used as albedo:
    under a constant unit environment an unoccluded diffuse surface gives back exactly its
    albedo.
    """
    from xml.sax.saxutils import quoteattr

    sensor = "" if camera is None else sensor_xml(*camera)
    return f"""<?xml version="1.0" encoding="utf-8"?>
<!-- mesh exported by drnerf export; vertex colours as diffuse reflectance -->
<scene version="3.0.0">
  <integrator type="path"><integer name="max_depth" value="8"/><boolean name="hide_emitters" value="true"/></integrator>
{sensor}  <emitter type="constant"><rgb name="radiance" value="{emitter_radiance:g}"/></emitter>
  <shape type="ply">
    <string name="filename" value={quoteattr(ply_file)}/>
    <bsdf type="diffuse"><texture type="mesh_attribute" name="reflectance"><string name="name" value="vertex_linear_color"/></texture></bsdf>
  </shape>
</scene>
"""


# --------------------------------------------------------------------------------------------
# The whole export
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MeshSettings:
    """How :func:`export_mesh` builds the mesh (defaults of ``drnerf export``).

    resolution: grid samples along the longest box side. level: None (auto) or a density.
    surface: 'tsdf' | 'density' | 'carve'. bbox: (2, 3) box or None (the model's).
    tau_voxels: TSDF truncation in voxels. min_component: floaters are components with fewer
    than this fraction of the faces (0 keeps everything). colour_steps: samples per vertex.
    """

    resolution: int = 256
    level: float | None = None
    surface: str = "tsdf"
    bbox: tuple | None = None
    tau_voxels: float = 8.0
    min_component: float = 0.005
    colour_steps: int = 12

    def __post_init__(self):
        if self.surface not in SURFACES:
            raise UserError(f"--surface {self.surface!r}: choose one of {', '.join(SURFACES)}")
        if self.level is not None and not math.isfinite(self.level):
            raise UserError(f"--level must be a finite density or auto, got {self.level}")
        if self.level is not None and self.surface == "tsdf":
            raise UserError("--level applies to --surface density or carve; the tsdf surface "
                            "is the zero of the fused distances (drop --level or pick a surface)")
        if not 0.0 <= self.min_component < 1.0:
            raise UserError(f"--min-component must be in [0, 1), got {self.min_component}")


def export_mesh(model, cameras, settings: MeshSettings = MeshSettings(),
                progress: bool = False, memory: int | None = None) -> dict:
    """Mesh of ``model`` (see the module docstring for the steps).

    cameras: training cameras [(c2w (4, 4), Intrinsics)] (used by tsdf/carve and by the auto
    level). Returns ``{'verts': float64 (V, 3), 'faces': int64 (F, 3), 'rgb': float32 (V, 3),
    'level': float, 'removed_components': int, 'grid': shape, 'timings': {...}}``.
    """
    import time

    t0 = time.perf_counter()
    timings = {}
    box = auto_box(model.aabb) if settings.bbox is None else np.asarray(settings.bbox)
    spec = grid_spec(box, settings.resolution, memory)
    views = []
    if settings.surface != "density" or settings.level is None:
        views = render_depth_views(model, cameras, progress)
        timings["render_views_s"] = time.perf_counter() - t0
    if settings.surface == "tsdf":
        t = time.perf_counter()
        f, _ = fuse_tsdf(spec, views, settings.tau_voxels * spec.spacing, progress)
        timings["fuse_s"] = time.perf_counter() - t
        values, level, what = f, 0.0, "fused signed distance"
        fix = "no training view sees a surface in the box (check --bbox, or train longer)"
    else:
        t = time.perf_counter()
        keep = occupied_mask_fn(model.occupied_cells(), model.aabb)
        values = density_grid(model.density, spec, progress=progress, keep=keep)
        timings["density_s"] = time.perf_counter() - t
        level = auto_level(model.density, views) if settings.level is None else settings.level
        what, fix = "density", "choose --level inside that range"
        if settings.surface == "carve":
            f, _ = fuse_tsdf(spec, views, settings.tau_voxels * spec.spacing, progress)
            values = carve_density(values, f)
    t = time.perf_counter()
    verts, faces = mesh_from_grid(values, level, spec, what, fix)
    verts, faces, removed = remove_small_components(verts, faces, settings.min_component)
    timings["marching_cubes_s"] = time.perf_counter() - t
    t = time.perf_counter()
    normals = vertex_normals(verts, faces)
    rgb = colours_along_normals(model.query, verts, normals, spec.spacing,
                                settings.colour_steps, progress=progress)
    timings["colours_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    return {"verts": verts, "faces": faces, "rgb": rgb, "level": float(level),
            "removed_components": removed, "grid": spec.shape, "timings": timings}


def export_pointcloud(model, cameras, n_points: int, progress: bool = False) -> dict:
    """Expected-depth points of the training views (:func:`depth_points`); at most
    ``n_points`` of them, drawn evenly at random (seed 0). ``{'points', 'rgb', 'total'}``."""
    if int(n_points) < 1:
        raise UserError(f"--points must be positive, got {n_points}")
    views = render_depth_views(model, cameras, progress)
    parts = [depth_points(v) for v in views]
    pts = np.concatenate([p for p, _ in parts]) if parts else np.zeros((0, 3))
    rgb = np.concatenate([c for _, c in parts]) if parts else np.zeros((0, 3), np.float32)
    if len(pts) == 0:
        raise UserError(f"no training pixel has opacity >= {POINT_OPACITY}: the field is empty "
                        "(train longer or check the run)")
    total = len(pts)
    if total > n_points:
        pick = np.sort(np.random.default_rng(0).choice(total, int(n_points), replace=False))
        pts, rgb = pts[pick], rgb[pick]
    return {"points": pts, "rgb": rgb, "total": total}


def training_cameras(model, data=None, max_views: int | None = None) -> list:
    """[(c2w, K)] of the run's training split (dataset ``data`` or the run's own), at most
    ``max_views`` spread evenly. UserError when the dataset is missing."""
    from pathlib import Path

    from drnerf.loaders import load_dataset

    path = data if data is not None else getattr(model.record, "data", None)
    if path is None or not Path(path).is_dir():
        raise UserError(f"the run's training dataset {str(path)!r} is not there: give it with "
                        "--data DATA")
    ds = load_dataset(path, "train")
    model.move_into_run_frame(ds)
    if max_views is not None:
        if int(max_views) < 1:
            raise UserError(f"--views must be positive, got {max_views}")
        ds.subset(int(max_views))
    return [(ds.c2w[i], ds.intrinsics[i]) for i in range(len(ds))]
