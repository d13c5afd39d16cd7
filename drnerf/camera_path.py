"""Camera paths from a file: the cameras ``drnerf render --poses FILE`` renders.

Two JSON layouts are read, both with OpenGL camera-to-world poses in the world frame of the
run's dataset (the frame its ``transforms_*.json`` use):

- **transforms** (Blender / nerfstudio style, no images needed): ``frames[]`` each with a
  4x4 ``transform_matrix``; intrinsics ``camera_angle_x`` (horizontal field of view in
  radians; the image size is ``w``, ``h`` if given, else the caller's) or ``fl_x`` [``fl_y``,
  ``cx``, ``cy``] in pixels with ``w``, ``h``, globally or per frame (a frame's own keys win).
  Where a frame has no intrinsics at all, the caller's fallback camera is used (``drnerf
  render``: the run's dataset camera, resized to ``w``/``h`` if given). Lens distortion is
  refused. A frame's name is the stem of its ``file_path`` when every frame has a distinct
  one, else ``pose_<k:03d>``. Any ``transforms_test.json`` is such a file.
- **camera path** (what the nerfstudio viewer exports): ``render_width``, ``render_height``
  and ``camera_path[]`` each with ``camera_to_world`` (16 numbers, row by row, or 4x4) and
  ``fov``, the *vertical* field of view in degrees (f = H / (2 tan(fov / 2)), square
  pixels, centred). ``camera_type``, when given, must be ``perspective``. Frames are named
  ``path_<k:03d>``.

Bad input raises :class:`drnerf.errors.UserError` with one line naming the file, the frame
and the fix.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from drnerf.errors import UserError

#: Most frames a camera path may hold (4 files each, as an orbit).
MAX_PATH_FRAMES = 100_000
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x")


def read_cameras(path, size=None, fallback_K=None, square: bool = False,
                 flag: str = "--poses", mirrored_ok: bool = False) -> list:
    """The cameras of the file at ``path`` as :class:`drnerf.views.View` objects (see the module
    docstring). ``size``: (width, height) for frames that give a field of view but no image
    size (default: ``fallback_K``'s); ``fallback_K``: the :class:`drnerf.camera.Intrinsics` of
    frames without intrinsics (None: they are refused); ``square``: refuse fl_x != fl_y
    (Mitsuba's perspective camera has square pixels). ``flag`` names the option in errors;
    ``mirrored_ok``: accept left-handed cameras (:func:`drnerf.camera.rigid_pose`)."""
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{flag} file '{p}' does not exist: give a JSON file of cameras (frames "
                        "with transform_matrix, or a camera_path list)")
    try:
        meta = json.loads(p.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{flag} '{p}' is not valid JSON ({exc})") from None
    if size is None and fallback_K is not None:
        size = (fallback_K.width, fallback_K.height)
    where = f"{flag} '{p}'"
    if isinstance(meta, dict) and isinstance(meta.get("frames"), list):
        views = _transforms_views(meta, where, size, fallback_K, mirrored_ok)
    elif isinstance(meta, dict) and isinstance(meta.get("camera_path"), list):
        views = _camera_path_views(meta, where, size, mirrored_ok)
    else:
        raise UserError(f"{where}: expected a JSON object with a 'frames' list (transforms "
                        "layout) or a 'camera_path' list (nerfstudio viewer)")
    if not views:
        raise UserError(f"{where} holds no cameras")
    if len(views) > MAX_PATH_FRAMES:
        raise UserError(f"{where}: {len(views)} cameras, at most {MAX_PATH_FRAMES}")
    if square:
        for k, v in enumerate(views):
            if abs(v.K.fx - v.K.fy) > 1e-6 * v.K.fx:
                raise UserError(f"{where} frame {k}: fl_x={v.K.fx} != fl_y={v.K.fy}: Mitsuba's "
                                "perspective camera needs square pixels")
    return views


def _transforms_views(meta: dict, where: str, size, fallback_K, mirrored_ok: bool) -> list:
    from drnerf.camera import Intrinsics, pose_matrix
    from drnerf.loaders import _check_distortion
    from drnerf.views import View, resize_intrinsics

    keys = _INTRINSIC_KEYS + ("k1", "k2", "k3", "k4", "p1", "p2", "camera_model", "is_fisheye")
    frames = meta["frames"]
    stems = [Path(str(f.get("file_path")).replace("\\", "/")).stem
             if isinstance(f, dict) and f.get("file_path")
             else None for f in frames]
    named = all(stems) and len(set(stems)) == len(stems)
    views = []
    for k, fr in enumerate(frames):
        w_k = f"{where} frame {k}"
        if not isinstance(fr, dict):
            raise UserError(f"{w_k}: expected an object with transform_matrix")
        pose = pose_matrix(fr.get("transform_matrix"), w_k, flat=True, mirrored_ok=mirrored_ok)
        src = {**{key: meta[key] for key in keys if key in meta},
               **{key: fr[key] for key in keys if key in fr}}
        _check_distortion(src, w_k)
        if "fl_x" not in src and "camera_angle_x" not in src:
            if fallback_K is None:
                raise UserError(f"{w_k}: no intrinsics: expected 'camera_angle_x' (Blender) or "
                                "'fl_x', 'w', 'h' (nerfstudio)")
            K = resize_intrinsics(fallback_K, src.get("w"), src.get("h"))
        else:
            if "fl_x" in src and not ("w" in src and "h" in src):
                raise UserError(f"{w_k}: fl_x needs the image size 'w' and 'h'")
            try:
                K = Intrinsics.from_transforms(src, *(size or (None, None)))
            except (ValueError, TypeError) as exc:
                raise UserError(f"{w_k}: bad intrinsics: {exc}") from None
        views.append(View(stems[k] if named else f"pose_{k:03d}", pose, K))
    return views


def _camera_path_views(meta: dict, where: str, size, mirrored_ok: bool) -> list:
    from drnerf.camera import Intrinsics, pose_matrix
    from drnerf.views import View

    kind = meta.get("camera_type", "perspective")
    if kind != "perspective":
        raise UserError(f"{where}: camera_type {kind!r} is not supported: drnerf renders "
                        "perspective (pinhole) cameras")
    wh = []
    for i, key in enumerate(("render_width", "render_height")):
        v = meta.get(key, None if size is None else size[i])
        if isinstance(v, bool) or not isinstance(v, (int, float)) or int(v) != v or v < 1:
            raise UserError(f"{where}: '{key}' must be a positive number of pixels, got {v!r}")
        wh.append(int(v))
    W, H = wh
    views = []
    for k, cam in enumerate(meta["camera_path"]):
        w_k = f"{where} camera_path[{k}]"
        if not isinstance(cam, dict):
            raise UserError(f"{w_k}: expected an object with camera_to_world and fov")
        pose = pose_matrix(cam.get("camera_to_world"), w_k, "camera_to_world", flat=True,
                           mirrored_ok=mirrored_ok)
        fov = cam.get("fov")
        if (isinstance(fov, bool) or not isinstance(fov, (int, float))
                or not 0.0 < float(fov) < 180.0):
            raise UserError(f"{w_k}: 'fov' must be the vertical field of view in degrees, in "
                            f"(0, 180), got {fov!r}")
        f = 0.5 * H / math.tan(0.5 * math.radians(float(fov)))
        views.append(View(f"path_{k:03d}", pose, Intrinsics(f, f, 0.5 * W, 0.5 * H, W, H)))
    return views
