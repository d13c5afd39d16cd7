"""Pinhole cameras: intrinsics, pose conventions and rays (pure functions, floor 1).

Conventions (each written once, here):

* **Camera-to-world** ``c2w`` is OpenGL/Blender (what ``transforms.json`` stores): the camera
  looks down its -Z axis, +Y is up in the image, +X is right. Poses are numpy float64 arrays
  of shape ``(4, 4)`` or ``(..., 4, 4)``.
* **OpenCV/COLMAP**: +Z forward, +Y down: ``c2w_cv = c2w_gl @ diag(1, -1, -1, 1)``.
* **Mitsuba** ``perspective`` sensors: +Z forward, +Y up, +X to the image's *left*:
  ``to_world = c2w_gl @ diag(-1, 1, -1, 1)`` (self-inverse, det +1: a 180 degree turn about
  the camera's Y axis; a det -1 matrix would render a mirrored image).
* **Pixels**: pixel ``(i, j)`` has column ``i`` (0 at the left) and row ``j`` (0 at the top);
  its centre is at ``(px, py) = (i + 0.5, j + 0.5)``. The camera-space direction through
  ``(px, py)`` is ``((px - cx) / fx, -(py - cy) / fy, -1)`` (OpenGL camera space).
  Mitsuba samples film position ``(px / W, py / H)``; the original NeRF code omits the 0.5.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

#: right-multiply an OpenGL c2w to get Mitsuba's to_world (and back: the matrix is its own inverse)
GL_TO_MITSUBA = np.diag([-1.0, 1.0, -1.0, 1.0])
#: right-multiply an OpenGL c2w to get the OpenCV/COLMAP c2w (and back)
GL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


# ---------------------------------------------------------------------------------------------
# Intrinsics
# ---------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels.

    fx, fy: focal lengths in pixels; cx, cy: principal point in pixels measured from the
    image's top-left corner (``cx = W / 2`` for a centred camera); width, height: image size.
    ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` maps OpenCV camera coordinates to pixels.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        for name in ("fx", "fy"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"Intrinsics: {name} must be a positive focal length in pixels, "
                                 f"got {v!r}")
        for name in ("cx", "cy"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"Intrinsics: {name} must be finite, got {getattr(self, name)!r}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if int(v) != v or v <= 0:
                raise ValueError(f"Intrinsics: {name} must be a positive integer, got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in ("fx", "fy", "cx", "cy"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @classmethod
    def from_camera_angle_x(cls, angle_x: float, width: int, height: int) -> "Intrinsics":
        """Centred camera with square pixels: ``f = 0.5 W / tan(0.5 angle_x)``, (cx, cy) = (W/2, H/2).

        ``angle_x`` is the horizontal field of view in radians (Blender ``camera_angle_x``).
        Example: angle_x = 90 deg, W = 200 gives f = 100.
        """
        if not (0 < angle_x < math.pi):
            raise ValueError(f"camera_angle_x must be in (0, pi) radians, got {angle_x!r}")
        f = 0.5 * width / math.tan(0.5 * angle_x)
        return cls(f, f, 0.5 * width, 0.5 * height, width, height)

    @classmethod
    def from_focal(cls, fl_x: float, fl_y: float, cx: float, cy: float, w: int, h: int) -> "Intrinsics":
        """From nerfstudio's ``fl_x, fl_y, cx, cy, w, h`` (pixels, principal point from top-left)."""
        return cls(fl_x, fl_y, cx, cy, w, h)

    @classmethod
    def from_transforms(cls, meta: dict, width: int | None = None,
                        height: int | None = None) -> "Intrinsics":
        """From a transforms.json dict (or one frame of it).

        Uses ``fl_x`` (``fl_y`` defaults to it), ``cx``, ``cy``, ``w``, ``h`` when present
        (nerfstudio), else ``camera_angle_x`` (Blender). ``width``/``height`` give the image
        size when the dict has no ``w``/``h`` (Blender files: read it from the image).
        """
        w = meta.get("w", width)
        h = meta.get("h", height)
        if w is None or h is None:
            raise ValueError("transforms: image size unknown: no 'w'/'h' and no width/height given")
        for key, v in (("w", w), ("h", h)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v != int(v) or v < 1:
                raise ValueError(f"'{key}' must be a positive whole number of pixels, got {v!r}")
        if "fl_x" in meta:
            fl_x = float(meta["fl_x"])
            return cls(fl_x, float(meta.get("fl_y", fl_x)), float(meta.get("cx", 0.5 * w)),
                       float(meta.get("cy", 0.5 * h)), int(w), int(h))
        if "camera_angle_x" in meta:
            return cls.from_camera_angle_x(float(meta["camera_angle_x"]), int(w), int(h))
        raise ValueError("transforms: no intrinsics: expected 'camera_angle_x' or 'fl_x'")

    @property
    def camera_angle_x(self) -> float:
        """Horizontal field of view in radians: ``2 atan(W / (2 fx))`` (centred camera)."""
        return 2.0 * math.atan(0.5 * self.width / self.fx)

    @property
    def camera_angle_y(self) -> float:
        """Vertical field of view in radians: ``2 atan(H / (2 fy))``."""
        return 2.0 * math.atan(0.5 * self.height / self.fy)

    def scaled(self, factor: float) -> "Intrinsics":
        """Intrinsics of the image downscaled by ``factor`` (2 halves the size).

        New size ``W' = round(W / factor)`` (at least 1), and per axis ``s = W' / W``:
        ``fx' = s fx``, ``cx' = s cx`` (pixel *edges* scale, so centres stay consistent with an
        area-averaging resize to ``(W', H')``).
        """
        if not factor > 0:
            raise ValueError(f"Intrinsics.scaled: factor must be positive, got {factor!r}")
        w = max(1, int(round(self.width / factor)))
        h = max(1, int(round(self.height / factor)))
        sx, sy = w / self.width, h / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, w, h)

    def matrix(self) -> np.ndarray:
        """The 3x3 float64 matrix ``K`` (OpenCV convention)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


# ---------------------------------------------------------------------------------------------
# Poses (numpy float64)
# ---------------------------------------------------------------------------------------------

def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / n


def look_at(eye, target=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenGL camera-to-world of a camera at ``eye`` looking at ``target``.

    eye, target, up: arrays ``(..., 3)`` (broadcast). Columns of the result:
    ``z = normalize(eye - target)`` (the camera looks down -z), ``x = normalize(up x z)``
    (image right), ``y = z x x`` (image up), translation ``eye``. Returns ``(..., 4, 4)``.
    Example: eye (0, -4, 0), target 0, up +Z gives x = (1, 0, 0), y = (0, 0, 1), z = (0, -1, 0).
    """
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = eye - target
    if np.any(np.linalg.norm(z, axis=-1) == 0):
        raise ValueError("look_at: eye and target coincide")
    z = _normalize(z)
    x = np.cross(up, z)
    if np.any(np.linalg.norm(x, axis=-1) < 1e-9):
        raise ValueError("look_at: the view direction is parallel to 'up'; choose another up vector")
    x = _normalize(x)
    y = np.cross(z, x)
    shape = np.broadcast_shapes(eye.shape, target.shape, up.shape)[:-1]
    c2w = np.zeros(shape + (4, 4))
    c2w[..., :3, 0], c2w[..., :3, 1], c2w[..., :3, 2] = x, y, z
    c2w[..., :3, 3] = np.broadcast_to(eye, shape + (3,))
    c2w[..., 3, 3] = 1.0
    return c2w


def orbit_basis(up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal right-handed frame ``(e1, e2, u)`` about the unit axis ``up`` (float64 (3,)).

    ``e1`` is world +X made orthogonal to ``u`` (world +Y when ``up`` is within ~26 degrees of
    X), ``e2 = u x e1``. Example: up +Z gives (+X, +Y, +Z); up +Y gives (+X, -Z, +Y).
    """
    u = np.asarray(up, dtype=np.float64)
    norm = float(np.linalg.norm(u))
    if not (np.all(np.isfinite(u)) and norm > 0):
        raise ValueError(f"orbit_basis: up must be a non-zero vector, got {up!r}")
    u = u / norm
    helper = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = helper - np.dot(helper, u) * u
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1), u


def spherical_pose(azimuth_deg, elevation_deg, radius, target=(0.0, 0.0, 0.0),
                   up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Look-at pose on a sphere around ``target`` with ``up`` as the pole (default world +Z).

    With the frame ``(e1, e2, u) = orbit_basis(up)``:
    eye = target + radius (cos e cos a e1 + cos e sin a e2 + sin e u), azimuth a and elevation e
    in degrees (scalars or arrays, broadcast); the camera's image up is towards ``u``. Returns
    ``(..., 4, 4)`` OpenGL c2w. At the poles (|e| = 90) the image up becomes ``e2`` so the pose
    stays defined. With up +Z, eye = target + radius (cos e cos a, cos e sin a, sin e).
    """
    e1, e2, u = orbit_basis(up)
    a = np.radians(np.asarray(azimuth_deg, dtype=np.float64))
    e = np.radians(np.asarray(elevation_deg, dtype=np.float64))
    a, e, r = np.broadcast_arrays(a, e, np.asarray(radius, dtype=np.float64))
    target = np.asarray(target, dtype=np.float64)
    offset = ((np.cos(e) * np.cos(a))[..., None] * e1 + (np.cos(e) * np.sin(a))[..., None] * e2
              + np.sin(e)[..., None] * u)
    eye = target + r[..., None] * offset
    polar = (np.abs(np.cos(e)) < 1e-6)[..., None]
    return look_at(eye, target, np.where(polar, e2, u))


def orbit_poses(n: int, elevation_deg: float, radius: float, target=(0.0, 0.0, 0.0),
                up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``n`` look-at poses at azimuths 360 k / n (k = 0..n-1) and fixed elevation about the
    axis ``up`` through ``target``: ``(n, 4, 4)`` (see :func:`spherical_pose`)."""
    if n <= 0:
        raise ValueError(f"orbit_poses: n must be positive, got {n}")
    az = 360.0 * np.arange(n) / n
    return spherical_pose(az, elevation_deg, radius, target, up)


def gl_to_mitsuba(c2w_gl: np.ndarray) -> np.ndarray:
    """Mitsuba sensor ``to_world`` from an OpenGL c2w: ``c2w_gl @ diag(-1, 1, -1, 1)``."""
    return np.asarray(c2w_gl, dtype=np.float64) @ GL_TO_MITSUBA


def mitsuba_to_gl(to_world: np.ndarray) -> np.ndarray:
    """OpenGL c2w from a Mitsuba sensor ``to_world``: ``to_world @ diag(-1, 1, -1, 1)``."""
    return np.asarray(to_world, dtype=np.float64) @ GL_TO_MITSUBA


def gl_to_opencv(c2w_gl: np.ndarray) -> np.ndarray:
    """OpenCV/COLMAP c2w from an OpenGL c2w: ``c2w_gl @ diag(1, -1, -1, 1)``."""
    return np.asarray(c2w_gl, dtype=np.float64) @ GL_TO_OPENCV


def opencv_to_gl(c2w_cv: np.ndarray) -> np.ndarray:
    """OpenGL c2w from an OpenCV/COLMAP c2w: ``c2w_cv @ diag(1, -1, -1, 1)``."""
    return np.asarray(c2w_cv, dtype=np.float64) @ GL_TO_OPENCV


# ---------------------------------------------------------------------------------------------
# Rays
# ---------------------------------------------------------------------------------------------

def rays_numpy(c2w: np.ndarray, K: Intrinsics, px, py) -> tuple[np.ndarray, np.ndarray]:
    """Float64 reference rays through pixel positions ``(px, py)`` (centres: ``i + 0.5``).

    c2w: ``(4, 4)`` or ``(..., 4, 4)`` OpenGL; px, py: arrays broadcasting with c2w's leading
    shape. Direction ``d = normalize(R ((px - cx) / fx, -(py - cy) / fy, -1))``, origin the
    camera centre. Returns ``(o, d)``, each ``(..., 3)`` float64.
    Example: the centre pixel of a centred camera gives ``d = -c2w[:3, 2]``.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    px, py = np.asarray(px, dtype=np.float64), np.asarray(py, dtype=np.float64)
    d_cam = np.stack(np.broadcast_arrays((px - K.cx) / K.fx, -(py - K.cy) / K.fy, -1.0), axis=-1)
    d = _normalize(np.einsum("...ij,...j->...i", c2w[..., :3, :3], d_cam))
    o = np.broadcast_to(c2w[..., :3, 3], d.shape).copy()
    return o, d


@dataclasses.dataclass(frozen=True)
class CameraArrays:
    """n cameras as flat Dr.Jit arrays, for gathering rays across cameras in one kernel.

    right, up, back: ``mi.Float`` of width 3n (camera c's c2w columns 0, 1, 2 at [3c, 3c+3));
    origin: ``mi.Float`` 3n (camera centres); focal: ``mi.Float`` 4n (fx, fy, cx, cy per
    camera); count: n.
    """

    right: object
    up: object
    back: object
    origin: object
    focal: object
    count: int

    @classmethod
    def from_numpy(cls, c2w: np.ndarray, intrinsics) -> "CameraArrays":
        """From OpenGL poses ``(n, 4, 4)`` (or ``(4, 4)``) and one Intrinsics or a list of n."""
        import mitsuba as mi

        c2w = np.asarray(c2w, dtype=np.float64).reshape(-1, 4, 4)
        n = c2w.shape[0]
        Ks = [intrinsics] * n if isinstance(intrinsics, Intrinsics) else list(intrinsics)
        if len(Ks) != n:
            raise ValueError(f"CameraArrays: {n} poses but {len(Ks)} intrinsics")
        focal = np.array([[K.fx, K.fy, K.cx, K.cy] for K in Ks], dtype=np.float64)

        def flat(a):
            return mi.Float(np.ascontiguousarray(a, dtype=np.float32).ravel())

        return cls(flat(c2w[:, :3, 0]), flat(c2w[:, :3, 1]), flat(c2w[:, :3, 2]),
                   flat(c2w[:, :3, 3]), flat(focal), n)


def subpixel_positions(i, j, sub, s: int, du=0.5, dv=0.5):
    """Positions in pixel (i, j) of its sub-pixel ``sub`` = b s + a of an s x s grid (a the
    column, b the row): ``(i + (a + du) / s, j + (b + dv) / s)``, ``du, dv`` the offsets inside
    the sub-pixel (½: its centre; ``mi.Float`` for jitter). i, j, sub: ``mi.UInt32``; returns
    ``(px, py)`` as ``mi.Float``. Example: s = 2, sub = 3 → (i + ¾, j + ¾)."""
    import mitsuba as mi

    px = mi.Float(i) + (mi.Float(sub % s) + du) * (1.0 / s)
    py = mi.Float(j) + (mi.Float(sub // s) + dv) * (1.0 / s)
    return px, py


def rays_for_pixels(cams: CameraArrays, cam_index, px, py):
    """Rays through pixel positions of many cameras at once (one gather per quantity).

    cam_index: ``mi.UInt32`` of width R (which camera); px, py: ``mi.Float`` of width R (pixel
    positions, ``i + 0.5`` at centres). With camera c's axes (x, y, z) and centre o:
    ``d = normalize(((px - cx) / fx) x - ((py - cy) / fy) y - z)``.
    Returns ``(o: mi.Point3f[R], d: mi.Vector3f[R])``, d unit length.
    """
    import drjit as dr
    import mitsuba as mi

    x = dr.gather(mi.Vector3f, cams.right, cam_index)
    y = dr.gather(mi.Vector3f, cams.up, cam_index)
    z = dr.gather(mi.Vector3f, cams.back, cam_index)
    o = dr.gather(mi.Point3f, cams.origin, cam_index)
    f = dr.gather(mi.Vector4f, cams.focal, cam_index)
    u = (px - f.z) / f.x
    v = (f.w - py) / f.y
    d = dr.normalize(u * x + v * y - z)
    return o, d


def image_rays(c2w: np.ndarray, K: Intrinsics):
    """Rays through every pixel centre of one camera, row-major from the top-left.

    c2w: ``(4, 4)`` OpenGL. Ray index ``j W + i`` is pixel column i, row j (row 0 at the top).
    Returns ``(o: mi.Point3f[H W], d: mi.Vector3f[H W])``. The camera goes in as data (not
    kernel literals), so rendering many views reuses one compiled kernel.
    """
    import drjit as dr
    import mitsuba as mi

    idx = dr.arange(mi.UInt32, K.width * K.height)
    i = idx % K.width
    j = idx // K.width
    cams = CameraArrays.from_numpy(c2w, K)
    return rays_for_pixels(cams, dr.zeros(mi.UInt32, K.width * K.height),
                           mi.Float(i) + 0.5, mi.Float(j) + 0.5)


# ---------------------------------------------------------------------------------------------
# Mitsuba sensors
# ---------------------------------------------------------------------------------------------

def mitsuba_principal_point_offsets(K: Intrinsics) -> tuple[float, float]:
    """Mitsuba's ``principal_point_offset_x/y`` for intrinsics K (units of film width/height).

    Measured (tests/test_camera.py pins it): a positive offset moves the principal point left
    (x) or up (y), so ``offset_x = 0.5 - cx / W`` and ``offset_y = 0.5 - cy / H``.
    """
    return 0.5 - K.cx / K.width, 0.5 - K.cy / K.height


def mitsuba_sensor_dict(c2w_gl: np.ndarray, K: Intrinsics, spp: int = 1, film_extra: dict | None = None,
                        *, near_clip: float = 0.01, far_clip: float = 1.0e4,
                        sampler: str = "independent") -> dict:
    """A ``perspective`` sensor dict for ``mi.load_dict`` that matches (c2w_gl, K).

    fov = degrees(camera_angle_x) with fov_axis 'x', principal-point offsets from (cx, cy),
    ``to_world = c2w_gl @ diag(-1, 1, -1, 1)``; film ``hdrfilm`` W x H with a box
    reconstruction filter (override or extend with ``film_extra``), ``sampler`` with ``spp``
    samples. Mitsuba cameras have square pixels: ``fx != fy`` raises ValueError.
    """
    import mitsuba as mi

    if abs(K.fx - K.fy) > 1e-6 * K.fx:
        raise ValueError(f"mitsuba_sensor_dict: Mitsuba's perspective camera needs square pixels, "
                         f"got fx={K.fx} fy={K.fy}")
    ppx, ppy = mitsuba_principal_point_offsets(K)
    film = {"type": "hdrfilm", "width": K.width, "height": K.height, "rfilter": {"type": "box"}}
    film.update(film_extra or {})
    return {
        "type": "perspective",
        "fov": math.degrees(K.camera_angle_x),
        "fov_axis": "x",
        "principal_point_offset_x": ppx,
        "principal_point_offset_y": ppy,
        "near_clip": near_clip,
        "far_clip": far_clip,
        "to_world": mi.ScalarTransform4f(gl_to_mitsuba(c2w_gl).tolist()),
        "sampler": {"type": sampler, "sample_count": int(spp)},
        "film": film,
    }


#: How far a pose's 3x3 part may be from a rotation times a uniform scale (relative).
RIGID_TOLERANCE = 1e-3


def pose_matrix(value, where: str, key: str = "transform_matrix",
                flat: bool = False, mirrored_ok: bool = False) -> np.ndarray:
    """A pose read from JSON: a 4x4 list of numbers (``flat``: 16 numbers row by row are
    accepted too), checked by :func:`rigid_pose`; UserError naming ``where`` and ``key``."""
    from drnerf.errors import UserError

    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if flat and arr is not None and arr.shape == (16,):
        arr = arr.reshape(4, 4)
    if arr is None or arr.shape != (4, 4):
        shape = None if arr is None else arr.shape
        also = " (or 16 numbers row by row)" if flat else ""
        raise UserError(f"{where}: {key} must be a 4x4 matrix{also}, got shape {shape}")
    return rigid_pose(arr, where, key, mirrored_ok)


def is_mirrored(c2w: np.ndarray) -> bool:
    """Whether a camera-to-world is left-handed (its 3x3 part has determinant < 0)."""
    return bool(np.linalg.det(np.asarray(c2w, np.float64)[:3, :3]) < 0)


def rigid_pose(arr: np.ndarray, where: str, key: str = "transform_matrix",
               mirrored_ok: bool = False) -> np.ndarray:
    """A finite (4, 4) camera-to-world checked: last row 0 0 0 1 and its 3x3 part a rotation
    times one scale (a uniform scale renders the same rays; returned with it taken out).
    UserError naming ``where`` and ``key`` otherwise (NaN, a singular, sheared or
    non-uniformly scaled matrix, and a mirrored one unless ``mirrored_ok``).

    A mirrored (left-handed) camera, such as a Mitsuba sensor with a negative scale, is an
    exact camera: the rays of its pixels follow from the matrix as for any other, and its
    image is the mirror image of the right-handed camera with the first column negated
    (about the principal point). Cameras to render may be mirrored; a dataset's may not,
    since there a determinant of -1 is far more often a pose converted with one axis flipped
    by mistake, which would train on images that do not fit together."""
    from drnerf.errors import UserError

    if not np.all(np.isfinite(arr)):
        raise UserError(f"{where}: {key} contains NaN or inf")
    if abs(np.linalg.det(arr[:3, :3])) < 1e-9:
        raise UserError(f"{where}: the 3x3 rotation part of {key} is singular")
    if not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise UserError(f"{where}: the last row of {key} is {arr[3].tolist()}, not 0 0 0 1 "
                        "(a camera-to-world pose)")
    scale = np.linalg.norm(arr[:3, :3], axis=0)
    rot = arr[:3, :3] / scale
    if (scale.max() / scale.min() - 1.0 > RIGID_TOLERANCE
            or np.abs(rot.T @ rot - np.eye(3)).max() > RIGID_TOLERANCE):
        raise UserError(f"{where}: the 3x3 part of {key} is not a rotation (times one scale): "
                        f"its columns have lengths {', '.join(f'{v:.4g}' for v in scale)} "
                        "or are not orthogonal; give camera-to-world poses")
    if np.linalg.det(rot) < 0 and not mirrored_ok:
        raise UserError(f"{where}: the 3x3 part of {key} is a mirror (determinant < 0), not a "
                        "rotation: a camera seen in a mirror renders its image flipped. Give "
                        "right-handed camera-to-world poses; if the image was taken by a "
                        "mirrored camera (a Mitsuba sensor with a negative scale), negate the "
                        "matrix's first column and flip the image left to right")
    if np.abs(scale - 1.0).max() > 1e-9:
        arr = np.array(arr, np.float64)
        arr[:3, :3] = rot
    return arr
