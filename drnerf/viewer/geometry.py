"""What the viewer draws and how its camera maps to drnerf's: pure numpy functions.

The browser (viser, three.js underneath) describes a camera by a rotation quaternion ``wxyz``,
a position, a *vertical* field of view and an aspect ratio, in the **OpenCV** convention:
the camera looks down +Z, +Y points down the image, +X right, and ``P_world = R p_cam + t``.
drnerf's poses are OpenGL camera-to-world matrices (looks down -Z, +Y up), so

    c2w_gl = [[R, t], [0, 1]] @ diag(1, -1, -1, 1)       (drnerf.camera.opencv_to_gl)

and back with the same diagonal matrix. Quaternions are unit, scalar first (w, x, y, z).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np


# -------------------------------------------------------------------------------- quaternions

def matrix_from_wxyz(wxyz) -> np.ndarray:
    """Rotation matrix ``(3, 3)`` float64 of a quaternion (w, x, y, z) (normalised first).

    Example: (cos 45°, 0, 0, sin 45°), a quarter turn about +Z, maps +X to +Y.
    """
    w, x, y, z = np.asarray(wxyz, np.float64) / np.linalg.norm(wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def wxyz_from_matrix(R) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix ``(3, 3)`` (Shepperd's
    method: divide by the largest of 4w², 4x², 4y², 4z² for accuracy)."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    cands = [tr, R[0, 0], R[1, 1], R[2, 2]]
    k = int(np.argmax(cands))
    if k == 0:
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    else:
        i, j, m = k - 1, k % 3, (k + 1) % 3
        s = 2.0 * math.sqrt(max(1.0 + R[i, i] - R[j, j] - R[m, m], 0.0))
        q = [0.0] * 4
        q[0] = (R[m, j] - R[j, m]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + m] = (R[m, i] + R[i, m]) / s
    q = np.asarray(q) / np.linalg.norm(q)
    return q if q[0] >= 0 else -q


# -------------------------------------------------------------------------------- cameras

@dataclasses.dataclass(frozen=True)
class BrowserCamera:
    """A camera as the browser holds it: OpenCV ``wxyz`` (4,), ``position`` (3,), vertical
    field of view ``fov_y`` (radians) and ``aspect`` = width / height."""

    wxyz: np.ndarray
    position: np.ndarray
    fov_y: float
    aspect: float


def browser_camera_from_pose(c2w_gl, K) -> BrowserCamera:
    """The browser camera (and frustum placement) of an OpenGL pose ``(4, 4)`` and
    :class:`drnerf.camera.Intrinsics`: fov_y = 2 atan(H / (2 fy)), aspect = W / H. A mirrored
    pose (a Mitsuba sensor with a negative scale) gives the camera with its first axis
    negated: the same place, direction and frustum, whose image is the mirror image (a
    browser camera cannot mirror)."""
    from drnerf.camera import gl_to_opencv, is_mirrored

    c2w_gl = np.array(c2w_gl, np.float64)
    if is_mirrored(c2w_gl):
        c2w_gl[:3, 0] *= -1.0
    c2w_cv = gl_to_opencv(c2w_gl)
    return BrowserCamera(wxyz_from_matrix(c2w_cv[:3, :3]), c2w_cv[:3, 3].copy(),
                         K.camera_angle_y, K.width / K.height)


def pose_from_browser_camera(cam: BrowserCamera, height: int):
    """``(c2w_gl (4, 4) float64, Intrinsics)`` that render what the browser camera shows, as an
    image ``height`` pixels high and ``round(aspect height)`` wide: square pixels, centred
    principal point, fy = H / (2 tan(fov_y / 2)).

    Example: fov_y = 90°, height 100, aspect 2: 200x100 image, fx = fy = 50, (cx, cy) = (100, 50).
    """
    from drnerf.camera import Intrinsics, opencv_to_gl

    H = max(1, int(height))
    W = max(1, int(round(cam.aspect * H)))
    f = 0.5 * H / math.tan(0.5 * float(cam.fov_y))
    c2w_cv = np.eye(4)
    c2w_cv[:3, :3] = matrix_from_wxyz(cam.wxyz)
    c2w_cv[:3, 3] = np.asarray(cam.position, np.float64)
    return opencv_to_gl(c2w_cv), Intrinsics(f, f, 0.5 * W, 0.5 * H, W, H)


def slerp(q0, q1, s: float) -> np.ndarray:
    """The unit quaternion a fraction ``s`` in [0, 1] of the way from ``q0`` to ``q1`` along the
    shorter arc (q and -q are one rotation). Example: from the identity to a half turn about
    +Y, s = 0.5 gives a quarter turn, (cos 45°, 0, sin 45°, 0)."""
    a = np.asarray(q0, np.float64) / np.linalg.norm(q0)
    b = np.asarray(q1, np.float64) / np.linalg.norm(q1)
    dot = float(a @ b)
    if dot < 0.0:
        b, dot = -b, -dot
    if dot > 1.0 - 1e-12:                      # the same rotation: nothing to interpolate
        q = a + s * (b - a)
        return q / np.linalg.norm(q)
    theta = math.acos(min(1.0, dot))
    q = (math.sin((1.0 - s) * theta) * a + math.sin(s * theta) * b) / math.sin(theta)
    return q / np.linalg.norm(q)


def interpolate_keyframes(keys: list, n: int) -> list:
    """``n`` >= 2 browser cameras through keyframes ``keys`` (>= 2 :class:`BrowserCamera`), the
    first and last on the first and last keyframe: frame i sits at u = i (K - 1) / (n - 1)
    along the K keyframes, between keyframes k = floor(u) and k + 1 at s = u - k, with the
    position and the vertical field of view linear in s and the rotation :func:`slerp`-ed.
    Every frame has the first keyframe's aspect ratio."""
    if len(keys) < 2 or int(n) < 2:
        raise ValueError("interpolate_keyframes needs at least 2 keyframes and 2 frames")
    out = []
    last = len(keys) - 1
    for i in range(int(n)):
        u = i * last / (int(n) - 1)
        k = min(int(math.floor(u)), last - 1)
        s = u - k
        a, b = keys[k], keys[k + 1]
        pos = (1.0 - s) * np.asarray(a.position, np.float64) + s * np.asarray(b.position,
                                                                             np.float64)
        out.append(BrowserCamera(slerp(a.wxyz, b.wxyz, s), pos,
                                 (1.0 - s) * float(a.fov_y) + s * float(b.fov_y),
                                 float(keys[0].aspect)))
    return out


def camera_path_dict(cams: list, height: int, fps: float = 24.0) -> dict:
    """The nerfstudio viewer's camera-path layout of browser cameras rendered ``height`` pixels
    high (the width from the first camera's aspect): ``render_width``, ``render_height``,
    ``fps``, ``seconds`` and ``camera_path`` entries with the OpenGL ``camera_to_world`` (16
    numbers row by row), the vertical ``fov`` in degrees and the ``aspect``; what ``drnerf
    render --poses`` reads (:func:`drnerf.camera_path.read_cameras`)."""
    H = max(1, int(height))
    W = max(1, int(round(float(cams[0].aspect) * H)))
    path = []
    for cam in cams:
        c2w, _ = pose_from_browser_camera(cam, H)
        path.append({"camera_to_world": c2w.reshape(-1).tolist(),
                     "fov": math.degrees(float(cam.fov_y)), "aspect": W / H})
    return {"camera_type": "perspective", "render_width": W, "render_height": H,
            "fps": float(fps), "seconds": len(cams) / float(fps), "camera_path": path}


def frustum_corners(c2w_gl, K, distance: float = 1.0) -> np.ndarray:
    """World positions ``(4, 3)`` of the image corners at ``distance`` along the optical axis
    (z = -distance in OpenGL camera space): top-left, top-right, bottom-right, bottom-left
    pixel *edges* (0, 0), (W, 0), (W, H), (0, H). Corner (i, j) sits at camera-space
    ``distance * ((i - cx) / fx, -(j - cy) / fy, -1)``."""
    c2w = np.asarray(c2w_gl, np.float64)
    px = np.array([0.0, K.width, K.width, 0.0])
    py = np.array([0.0, 0.0, K.height, K.height])
    cam = distance * np.stack([(px - K.cx) / K.fx, -(py - K.cy) / K.fy, -np.ones(4)], axis=-1)
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


def frustum_scale(c2w: np.ndarray, centre) -> float:
    """A frustum size that reads well: 1/16 of the median camera distance from ``centre``
    (0.1 when there are no cameras or they sit on it)."""
    if len(c2w) == 0:
        return 0.1
    dist = np.linalg.norm(np.asarray(c2w)[:, :3, 3] - np.asarray(centre), axis=-1)
    med = float(np.median(dist))
    return med / 16.0 if med > 0 else 0.1


def up_direction(c2w: np.ndarray) -> np.ndarray:
    """The scene's up: the normalised mean of the cameras' up axes (OpenGL +Y, column 1);
    +Z when there are no cameras or they cancel. Cameras on the upper hemisphere of a +Z-up
    scene give about +Z."""
    if len(c2w):
        up = np.asarray(c2w, np.float64)[:, :3, 1].sum(axis=0)
        n = np.linalg.norm(up)
        if n > 1e-6 * len(c2w):
            return up / n
    return np.array([0.0, 0.0, 1.0])


def orbit_start(c2w: np.ndarray, centre, up, factor: float = 1.8) -> np.ndarray:
    """A first viewpoint that shows the cameras and the scene with no camera in the way:
    ``factor`` times the median camera distance from ``centre``, in the direction, among
    azimuths every 10° at elevations 15°, 30° and 45° above the plane normal to ``up``, whose
    smallest angle to any camera's direction from the centre is largest. Without cameras:
    distance 4."""
    centre, up = np.asarray(centre, np.float64), np.asarray(up, np.float64)
    up = up / np.linalg.norm(up)
    side = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    other = np.cross(up, side)
    az, el = np.meshgrid(np.radians(np.arange(0, 360, 10)), np.radians([15.0, 30.0, 45.0]))
    dirs = (np.cos(el)[..., None] * (np.cos(az)[..., None] * side + np.sin(az)[..., None] * other)
            + np.sin(el)[..., None] * up).reshape(-1, 3)
    if len(c2w) == 0:
        return centre + 4.0 * dirs[0]
    offsets = np.asarray(c2w)[:, :3, 3] - centre
    dist = np.linalg.norm(offsets, axis=-1)
    unit = offsets / np.maximum(dist, 1e-12)[:, None]
    best = dirs[int(np.argmin((dirs @ unit.T).max(axis=1)))]       # min over cos = max angle
    return centre + factor * float(np.median(dist)) * best


# -------------------------------------------------------------------------------- scene pieces

def box_edges(aabb) -> np.ndarray:
    """The 12 edges of an axis-aligned box ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` as
    segments ``(12, 2, 3)`` float32: corners c_k = lo + bits(k) (hi - lo), joined when their
    indices differ in one bit."""
    lo, hi = np.asarray(aabb, np.float64).reshape(2, 3)
    bits = np.array([[(k >> a) & 1 for a in range(3)] for k in range(8)], np.float64)
    corners = lo + bits * (hi - lo)
    pairs = [(k, k | (1 << a)) for k in range(8) for a in range(3) if not k & (1 << a)]
    return corners[np.array(pairs)].astype(np.float32)


def thumbnail(rgba: np.ndarray, max_side: int = 64) -> np.ndarray:
    """A small uint8 RGB ``[h, w, 3]`` of a straight-alpha image ``[H, W, 4]`` in [0, 1],
    composited on white, shrunk by block averaging with the integer factor
    ceil(max(H, W) / max_side)."""
    img = np.asarray(rgba, np.float32)
    rgb = img[..., :3] * img[..., 3:4] + (1.0 - img[..., 3:4]) if img.shape[-1] == 4 \
        else img[..., :3]
    k = max(1, math.ceil(max(rgb.shape[:2]) / max_side))
    h, w = rgb.shape[0] // k * k, rgb.shape[1] // k * k
    small = rgb[:h, :w].reshape(h // k, k, w // k, k, 3).mean(axis=(1, 3))
    return np.round(np.clip(small, 0.0, 1.0) * 255).astype(np.uint8)


def random_pixel_rays(c2w: np.ndarray, intrinsics: list, n_rays: int, seed: int = 0) -> tuple:
    """``n_rays`` rays through uniformly random pixel centres of random cameras, like one
    training batch: ``(o (n, 3), d (n, 3) unit)`` float64."""
    from drnerf.camera import rays_numpy

    rng = np.random.default_rng(seed)
    cam = rng.integers(0, len(c2w), n_rays)
    K0 = intrinsics[0]
    px = rng.integers(0, K0.width, n_rays) + 0.5
    py = rng.integers(0, K0.height, n_rays) + 0.5
    o = np.zeros((n_rays, 3))
    d = np.zeros((n_rays, 3))
    for c in np.unique(cam):
        sel = cam == c
        o[sel], d[sel] = rays_numpy(c2w[c], intrinsics[c], px[sel], py[sel])
    return o, d


def weight_colours(w: np.ndarray) -> np.ndarray:
    """uint8 RGB ``(N, 3)`` of weights: turbo colour map of w / max(w) (all dark blue when
    every weight is 0)."""
    from matplotlib import colormaps

    w = np.asarray(w, np.float64)
    x = w / w.max() if w.size and w.max() > 0 else np.zeros_like(w)
    return np.round(colormaps["turbo"](x)[..., :3] * 255).astype(np.uint8)
