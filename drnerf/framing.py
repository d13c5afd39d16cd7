"""Where ``drnerf dataset`` puts its cameras: up axis, centre, distance and depth bounds.

A scene is framed by its bounding box ``[lo, hi]`` (float64 (3,) each):

* **up** ``u``: a signed world axis (``--up x|y|z|-x|-y|-z``) or ``auto``: the signed world
  axis closest to the image-up (+Y column of ``to_world``) of the scene's first sensor, else
  +Z. (A ``lookat`` camera tilted down at the object has an image-up tilted away from its
  ``up="0, 1, 0"``; the closest axis recovers it for tilts under 45 degrees.)
* **centre** ``c``: ``--center X,Y,Z`` or ``auto``: the box centre ``(lo + hi) / 2``.
* **bounding sphere**: centre ``c``, radius ``rho = max over box corners |corner - c|``
  (the half diagonal when ``c`` is the box centre).
* **distance** ``D``: ``--radius R`` or ``auto``: the distance at which the bounding sphere's
  angular radius is ``fill`` times the half field of view of the narrower image axis,

      asin(rho / D) = fill * h,   h = min(atan(W / 2 fx), atan(H / 2 fy)),
      D = rho / sin(fill * h).

  A camera at distance D looking at ``c`` sees the sphere as a disc of angular radius
  ``fill * h < h``, so with ``fill < 1`` no part of the scene touches the image border.
  Example: rho = 1, h = 30 degrees, fill = 0.8 gives D = 1 / sin(24 deg) = 2.459.
* **near/far**: ``D - rho - m`` (at least ``min(0.01, 0.01 D)``) and ``D + rho + m``, with
  ``m = min(margin, rho)``, bound the depth of every ray from such a camera that hits the
  scene (the margin and the floor shrink with a scene smaller than them: a millimetre scene
  keeps its near and far about itself).

Cameras then sit on the sphere of radius D about ``c``, with ``u`` as the pole (see
:func:`drnerf.camera.spherical_pose`).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from drnerf.errors import UserError

AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}
#: Default angular size of the bounding sphere, as a fraction of the half field of view.
DEFAULT_FILL = 0.85
DEPTH_MARGIN = 0.05


@dataclasses.dataclass(frozen=True)
class Framing:
    """Resolved camera framing: up (unit, 3 floats), center (3 floats), radius (distance of
    every camera from ``center``), near/far (depth bounds), sphere_radius (rho)."""

    up: tuple
    center: tuple
    radius: float
    near: float
    far: float
    sphere_radius: float

    def to_dict(self) -> dict:
        return {"up": list(self.up), "center": list(self.center), "radius": self.radius,
                "near": self.near, "far": self.far, "sphere_radius": self.sphere_radius}

    @classmethod
    def from_dict(cls, d, where: str) -> "Framing":
        """Inverse of :meth:`to_dict` (extra keys ignored); UserError naming ``where`` unless
        up is a non-zero 3-vector (normalised here), center 3 finite numbers and radius,
        near, far, sphere_radius finite with radius > 0."""
        try:
            up = np.asarray(d["up"], dtype=np.float64).reshape(3)
            center = np.asarray(d["center"], dtype=np.float64).reshape(3)
            scalars = [float(d[k]) for k in ("radius", "near", "far", "sphere_radius")]
        except (KeyError, TypeError, ValueError):
            raise UserError(f"{where}: 'framing' needs up and center (3 numbers each), radius, "
                            "near, far and sphere_radius") from None
        norm = float(np.linalg.norm(up))
        if not (np.all(np.isfinite(np.concatenate([up, center, scalars]))) and norm > 0
                and scalars[0] > 0):
            raise UserError(f"{where}: 'framing' needs a non-zero up, finite numbers and a "
                            f"positive radius, got {d!r}")
        return cls(tuple(float(v) for v in up / norm), tuple(float(v) for v in center),
                   *scalars)


# ------------------------------------------------------------------------------ parsing flags

def parse_up(text: str) -> tuple | None:
    """``'auto'`` -> None; ``'y'``, ``'+y'``, ``'-z'``, ... -> the unit axis as 3 floats."""
    t = str(text).strip().lower()
    if t == "auto":
        return None
    sign = -1.0 if t.startswith("-") else 1.0
    axis = t.lstrip("+-")
    if axis not in AXES or len(t) - len(axis) > 1:
        raise UserError(f"--up must be auto, x, y, z, -x, -y or -z, got {text!r}")
    return tuple(sign * v for v in AXES[axis])


def parse_center(text: str) -> tuple | None:
    """``'auto'`` -> None; ``'X,Y,Z'`` -> 3 finite floats."""
    t = str(text).strip()
    if t.lower() == "auto":
        return None
    try:
        v = tuple(float(p) for p in t.split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise UserError(f"--center must be auto or three numbers X,Y,Z, got {text!r}")
    return v


def parse_radius(text) -> float | None:
    """``'auto'`` (or None) -> None; a positive finite number -> float."""
    if text is None or str(text).strip().lower() == "auto":
        return None
    try:
        r = float(text)
    except ValueError:
        r = float("nan")
    if not (math.isfinite(r) and r > 0):
        raise UserError(f"--radius must be auto or a positive distance, got {text!r}")
    return r


# ------------------------------------------------------------------------------ maths

def bounding_sphere_radius(lo, hi, center) -> float:
    """rho = the largest distance of a corner of the box [lo, hi] from ``center``.

    Example: box [0, 1]^3 about its centre gives sqrt(3) / 2 = 0.866."""
    lo, hi, c = (np.asarray(a, dtype=np.float64) for a in (lo, hi, center))
    return float(np.linalg.norm(np.maximum(np.abs(lo - c), np.abs(hi - c))))


def half_fov(K) -> float:
    """h = min(atan(W / 2 fx), atan(H / 2 fy)) in radians: the narrower half field of view
    (of a centred camera)."""
    return min(math.atan(0.5 * K.width / K.fx), math.atan(0.5 * K.height / K.fy))


def framing_distance(sphere_radius: float, K, fill: float = DEFAULT_FILL) -> float:
    """D = rho / sin(fill h): the bounding sphere then spans ``fill`` of the half field of view."""
    return sphere_radius / math.sin(fill * half_fov(K))


def depth_bounds(radius: float, sphere_radius: float, margin: float = DEPTH_MARGIN) -> tuple:
    """(near, far) = (max(min(0.01, 0.01 D), D - e), D + e), e = rho + min(margin, rho)."""
    e = sphere_radius + min(margin, sphere_radius)
    return max(min(0.01, 0.01 * radius), radius - e), radius + e


# ------------------------------------------------------------------------------ the scene

def check_box(lo: np.ndarray, hi: np.ndarray, where: str) -> None:
    """UserError unless the box is finite and not empty (hi >= lo, hi > lo on some axis).

    Mitsuba reports a scene whose shapes hold no geometry as lo = +inf, hi = -inf (empty),
    and one with an unbounded or overflowing shape with inf or NaN corners."""
    box = f"{lo.tolist()} - {hi.tolist()}"
    if np.all(lo > hi) or (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
                           and not (np.all(hi >= lo) and np.any(hi > lo))):
        raise UserError(f"scene '{where}' has an empty bounding box {box}: its shapes have no "
                        "size (check their radius/scale)")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise UserError(f"scene '{where}' has an infinite bounding box {box}: remove unbounded "
                        "or huge shapes")


def nearest_axis(v) -> tuple:
    """The signed world axis closest to ``v`` (largest |component|).

    Example: (-0.26, 0.91, -0.31) gives (0, 1, 0)."""
    v = np.asarray(v, dtype=np.float64)
    k = int(np.argmax(np.abs(v)))
    axis = [0.0, 0.0, 0.0]
    axis[k] = 1.0 if v[k] > 0 else -1.0
    return tuple(axis)


def sensor_up(scene, usable=None) -> tuple | None:
    """The world axis closest to the image-up (+Y column of ``to_world``) of the scene's
    first sensor that ``usable(sensor)`` accepts (the first of all when none is, or without
    ``usable``), or None without sensors. drnerf passes the sensors it renders through, so
    an orthographic top view listed first does not set the up axis."""
    sensors = list(scene.sensors())
    if not sensors:
        return None
    chosen = [s for s in sensors if usable(s)] if usable is not None else []
    first = (chosen or sensors)[0]
    m = np.array(first.world_transform().matrix, dtype=np.float64).reshape(4, 4)
    y = m[:3, 1]
    if not (np.all(np.isfinite(y)) and np.linalg.norm(y) > 0):
        return None
    return nearest_axis(y)


def resolve_framing(lo, hi, K, *, up=None, center=None, radius=None, scene_up=None,
                    fill: float = DEFAULT_FILL) -> Framing:
    """The :class:`Framing` for box [lo, hi] and intrinsics K (see the module docstring).

    up/center/radius None mean auto: ``scene_up`` (else +Z), the box centre, the distance at
    which the bounding sphere fills ``fill`` of the narrower half field of view.
    """
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    u = np.asarray(up if up is not None else (scene_up or AXES["z"]), dtype=np.float64)
    u = u / np.linalg.norm(u)
    c = 0.5 * (lo + hi) if center is None else np.asarray(center, dtype=np.float64)
    rho = bounding_sphere_radius(lo, hi, c)
    D = framing_distance(rho, K, fill) if radius is None else float(radius)
    near, far = depth_bounds(D, rho)
    return Framing(tuple(float(v) for v in u), tuple(float(v) for v in c), float(D),
                   float(near), float(far), rho)


# ------------------------------------------------------------------------------ views around a sensor
#
# Orbiting a scene's bounding box suits an object in empty space. A room, a Cornell box or an
# object in front of a backdrop is different: its shapes enclose the scene's own camera or
# fill its view, and cameras on a sphere around the box see the outside of the walls. For
# such scenes ``drnerf dataset`` places its cameras around the scene file's first perspective
# sensor instead ("views around the sensor"):
#
# * the **focus point** ``q = p + f d``: the sensor's centre ``p`` moved along its viewing
#   direction ``d`` by the median depth ``f`` of what the pixel centres of the middle of its
#   image (the central half of its width and height) hit;
# * **train and val**: eyes uniform in the ball of radius ``s = spread * f`` about ``p``, each
#   looking at ``q`` with the sensor's image-up;
# * **test**: eyes on the circle of radius ``s`` about ``p`` in the sensor's image plane
#   (``p + s (cos a x + sin a y)``, a = 360 k / n degrees), looking at ``q``;
# * images keep the sensor's field of view and aspect ratio.
#
# ``--views auto`` decides from one pass of the sensor's pixel centres: around the sensor
# when its rays hit geometry in at least ENCLOSED_COVERAGE of the pixels *and* at least
# ENCLOSED_INWARD of the hits see a surface that faces the box's interior (the normal turned
# towards the camera points away from the point's offset from the box centre, n_f . (x - c)
# < 0: the inside of a wall, a floor below the centre), or when the orbit's distance is more
# than FAR_ORBIT times the sensor's focus distance (a ground plane far larger than the object
# makes the box, and so the orbit, huge); otherwise the orbit with half its train and val views
# around the scene's sensors (``mixed``, :func:`drnerf.dataset.plan_views`), or the orbit alone
# when no sensor sees geometry.

#: Radius of the ball the cameras around a sensor are drawn from, as a fraction of its focus
#: distance.
DEFAULT_SPREAD = 0.1
#: ``--views auto``: least share of the sensor's pixels that hit geometry, and least share of
#: those hits on surfaces facing the box's interior, for views around the sensor.
ENCLOSED_COVERAGE = 0.9
ENCLOSED_INWARD = 0.5
#: ``--views auto``: views around the sensor also when an orbit's cameras would stand more
#: than this many times farther from the box centre than the sensor is from what the middle
#: of its image sees (its focus distance): a floor or backdrop far larger than the object.
FAR_ORBIT = 4.0
VIEW_MODES = ("auto", "orbit", "sensor", "mixed")


def parse_spread(value) -> float:
    """``--spread``: a finite number in (0, 1]."""
    try:
        s = float(value)
    except (TypeError, ValueError):
        s = float("nan")
    if not (math.isfinite(s) and 0 < s <= 1):
        raise UserError(f"--spread must be a fraction of the focus distance in (0, 1], got "
                        f"{value!r}")
    return s


def probe_statistics(origin, dirs, depth, normals, center, central=None) -> dict:
    """What a sensor's pixel-centre pass saw: ``{'coverage', 'inward', 'focus'}``.

    origin (3,), dirs (..., 3) unit rays, depth (...) distance along them (0: no hit), normals
    (..., 3) (any orientation), center (3,) the box centre; central (...) bool, the rays the
    focus is taken from (None: all). coverage: share of rays that hit; inward: share of hits
    whose normal, turned to face the camera (n_f = -sign(n . d) n), satisfies n_f . (x - c)
    < 0; focus: the median depth of the central rays' hits (of all hits when none of them
    hits; None without hits).
    Example: a camera at (0, 0, 3) looking at a wall z = -1 (c = 0): coverage 1, inward 1, focus 4.
    """
    dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
    depth = np.asarray(depth, dtype=np.float64).reshape(-1)
    normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    hit = depth > 0
    if not np.any(hit):
        return {"coverage": 0.0, "inward": 0.0, "focus": None}
    mid = hit if central is None else hit & np.asarray(central, dtype=bool).reshape(-1)
    focus = float(np.median(depth[mid if np.any(mid) else hit]))
    d, t, n = dirs[hit], depth[hit], normals[hit]
    x = np.asarray(origin, dtype=np.float64) + t[:, None] * d
    facing = -np.sign(np.sum(n * d, axis=1))[:, None] * n
    inward = np.sum(facing * (x - np.asarray(center, dtype=np.float64)), axis=1) < 0
    return {"coverage": float(np.mean(hit)), "inward": float(np.mean(inward)), "focus": focus}


def encloses(stats: dict) -> bool:
    """``--views auto``: True (views around the sensor) when the probe ``stats``
    (:func:`probe_statistics`) reach ENCLOSED_COVERAGE and ENCLOSED_INWARD."""
    return stats["coverage"] >= ENCLOSED_COVERAGE and stats["inward"] >= ENCLOSED_INWARD


def sensor_focus(c2w, focus_distance: float) -> np.ndarray:
    """q = p + f d: the point ``focus_distance`` ahead of an OpenGL camera (it looks down -z)."""
    c2w = np.asarray(c2w, dtype=np.float64)
    return c2w[:3, 3] - float(focus_distance) * c2w[:3, 2] / np.linalg.norm(c2w[:3, 2])


def around_sensor_poses(c2w, focus, radius: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` OpenGL poses (n, 4, 4) with eyes uniform in the ball of ``radius`` about the
    camera centre of ``c2w``, each looking at ``focus`` with the camera's image-up.

    Uniform in the ball: a direction uniform on the sphere and a distance ``radius u^(1/3)``."""
    from drnerf.camera import look_at

    c2w = np.asarray(c2w, dtype=np.float64)
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    eye = c2w[:3, 3] + (radius * rng.uniform(0.0, 1.0, n) ** (1.0 / 3.0))[:, None] * v
    return look_at(eye, np.asarray(focus, dtype=np.float64), c2w[:3, 1])


def sensor_circle_poses(c2w, focus, radius: float, n: int, depth: float = 0.0) -> np.ndarray:
    """``n`` OpenGL poses (n, 4, 4) on the circle of ``radius`` about the camera centre in its
    image plane, ``p + radius (cos a x + sin a y)`` at a = 360 k / n degrees, looking at
    ``focus`` with the camera's image-up (``x``, ``y``: columns 0 and 1 of ``c2w``). With
    ``depth`` the path also moves along the camera's axis, ``- depth sin(2a) z`` (a closed
    spiral: forward and back twice per turn)."""
    from drnerf.camera import look_at

    c2w = np.asarray(c2w, dtype=np.float64)
    a = 2.0 * np.pi * np.arange(n) / max(n, 1)
    x = c2w[:3, 0] / np.linalg.norm(c2w[:3, 0])
    y = c2w[:3, 1] / np.linalg.norm(c2w[:3, 1])
    z = c2w[:3, 2] / np.linalg.norm(c2w[:3, 2])
    eye = c2w[:3, 3] + radius * (np.cos(a)[:, None] * x + np.sin(a)[:, None] * y) \
        - float(depth) * np.sin(2.0 * a)[:, None] * z
    return look_at(eye, np.asarray(focus, dtype=np.float64), c2w[:3, 1])


def visible_box(points, lo, hi, margin: float = 0.02, quantile: float = 0.005,
                max_growth: float = 1.5):
    """The box of the world points the cameras see (points (N, 3)), within the scene box
    [lo, hi], grown on every side by ``margin`` times its diagonal: ``(lo', hi')`` float64.

    The box spans every point, unless a few far points would stretch it: when the box of all
    points has more than ``max_growth`` times the diagonal of the box between the
    ``quantile`` and ``1 - quantile`` quantiles on each axis (a floor or backdrop that runs far
    beyond the scene, seen past its edges by a few pixels), it spans the quantiles. None
    without points."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return None
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    a, b = p.min(axis=0), p.max(axis=0)
    qa, qb = np.quantile(p, quantile, axis=0), np.quantile(p, 1.0 - quantile, axis=0)
    if np.linalg.norm(b - a) > max_growth * np.linalg.norm(qb - qa):
        a, b = qa, qb
    a, b = np.clip(a, lo, hi), np.clip(b, lo, hi)
    e = margin * float(np.linalg.norm(b - a)) + 1e-6
    return a - e, b + e
