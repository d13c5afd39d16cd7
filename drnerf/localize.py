"""Camera localisation from a trained field, by differentiating ``mi.render`` (iNeRF).

The image's pose is ``c2w = c2w_init · exp(ξ)`` (:mod:`drnerf.poses`, ξ = (ω, ρ) in the
initial camera's frame). Each iteration sets the Mitsuba sensor's

    to_world = c2w_init · exp(ξ) · diag(-1, 1, -1, 1)

(:data:`drnerf.camera.GL_TO_MITSUBA`), renders the scene (a ``perspective`` sensor from
:func:`drnerf.camera.mitsuba_sensor_dict`, the ``nerf`` integrator of the run) with
``mi.render(scene, params)``, takes the photometric loss L = mean (I - I_target)² over pixels
and channels, back-propagates it to ξ through Mitsuba's ray generation and Adam-steps ξ with a
learning rate decaying exponentially from ``lr`` to ``lr · lr_final``. The iterations run
coarse to fine on an image pyramid (:data:`PYRAMID`: image and film downscaled by 4, then 2,
then full size): a wider basin of convergence, and cheaper early iterations.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from drnerf.errors import UserError


def sensor_to_world(c2w_init: np.ndarray, omega, rho, pivot=None):
    """``mi.Transform4f`` of ``c2w_init · T(p) exp(ξ) T(-p) · diag(-1, 1, -1, 1)``;
    differentiable in ω, ρ (``mi.Vector3f`` of width 1). pivot: p (3,) in camera
    coordinates, or None (the camera centre, T(p) = I)."""
    import mitsuba as mi

    from drnerf.camera import GL_TO_MITSUBA
    from drnerf.poses import se3_exp

    T = np.eye(4)
    if pivot is not None:
        T[:3, 3] = pivot
    left = mi.Matrix4f((np.asarray(c2w_init, np.float64) @ T).astype(np.float32))
    T[:3, 3] *= -1
    right = mi.Matrix4f((T @ GL_TO_MITSUBA).astype(np.float32))
    return mi.Transform4f(left @ se3_exp(omega, rho) @ right)


def load_target(path, K, bg) -> np.ndarray:
    """The image at ``path`` composited over ``bg`` (3 floats): float32 ``[H, W, 3]``.

    UserError when its size differs from the intrinsics K."""
    from drnerf.loaders import _rgba

    rgba = _rgba(Path(path), "localize")
    h, w = rgba.shape[:2]
    if (w, h) != (K.width, K.height):
        raise UserError(f"image '{path}' is {w}x{h} but the intrinsics are for "
                        f"{K.width}x{K.height}: give the image the camera was described for")
    a = rgba[..., 3:4]
    return (rgba[..., :3] * a + np.asarray(bg, np.float32) * (1 - a)).astype(np.float32)


def intrinsics_for(pose_meta: dict, data, width: int, height: int):
    """Intrinsics from the pose file (``camera_angle_x`` or ``fl_x``..., with ``w``/``h`` if
    given), else from the run's dataset folder ``data`` (its transforms_train.json; the
    record's ``data``, or None), for a W x H image."""
    import json

    from drnerf.camera import Intrinsics

    meta = pose_meta if ("camera_angle_x" in pose_meta or "fl_x" in pose_meta) else None
    if meta is None and data:
        path = Path(data) / "transforms_train.json"
        if path.is_file():
            meta = json.loads(path.read_text())
    if meta is None:
        raise UserError("localize: no intrinsics: put 'camera_angle_x' (or fl_x, cx, cy, w, h) "
                        "in the --init pose file")
    if ("w" in meta and int(meta["w"]) != width) or ("h" in meta and int(meta["h"]) != height):
        raise UserError(f"localize: the image is {width}x{height} but the intrinsics are for "
                        f"{meta.get('w')}x{meta.get('h')}")
    try:
        return Intrinsics.from_transforms({**meta, "w": width, "h": height})
    except ValueError as exc:
        raise UserError(f"localize: bad intrinsics: {exc}") from None


def run_pivot(model, c2w_init: np.ndarray) -> np.ndarray:
    """The pivot of the correction: the point on the initial camera's axis at the distance of
    the model's scene centre (its bounds' box centre, else the origin): ``(0, 0, -D)``
    (:func:`drnerf.poses.scene_pivots`)."""
    from drnerf.poses import scene_pivots

    aabb = model.bounds.aabb
    centre = np.zeros(3) if aabb is None else np.mean(np.asarray(aabb, np.float64), axis=0)
    return scene_pivots(c2w_init[None], centre)[0]


#: Image pyramid of :func:`localize`: (downscale factor, fraction of the iterations), coarse first.
PYRAMID = ((4, 0.4), (2, 0.4), (1, 0.2))


def nerf_integrator_of(model):
    """The ``nerf`` integrator of ``model`` (a :class:`drnerf.model.Model`, e.g.
    :func:`drnerf.model.load_model` of a run) without AOVs, made once and shared by the scenes
    of every pyramid level."""
    from drnerf.integrator import nerf_integrator, register

    register()
    return nerf_integrator(model, aovs="")


def pyramid_levels(K, target: np.ndarray, iters: int, pyramid=PYRAMID) -> list:
    """[(iterations, intrinsics, target image)] per level of ``pyramid``; a level whose factor
    does not divide the image size is left out (its iterations go to the next level)."""
    from drnerf.loaders import downscale_rgba

    levels, carry = [], 0
    counts = [int(round(frac * iters)) for _, frac in pyramid]
    counts[-1] = iters - sum(counts[:-1])
    for (f, _), n in zip(pyramid, counts):
        n += carry
        if f > 1 and (K.width % f or K.height % f or min(K.width, K.height) // f < 8):
            carry = n
            continue
        carry = 0
        if n <= 0:
            continue
        img = target if f == 1 else downscale_rgba(
            np.concatenate([target, np.ones_like(target[..., :1])], -1), f)[..., :3]
        levels.append((n, K.scaled(f) if f > 1 else K, img))
    return levels


def _render_loss(scene, params, c2w_init, x, p, ref, seed: int):
    """(loss mi.Float[1], image) at the correction x (mi.Float[6], maybe grad-enabled)."""
    import drjit as dr
    import mitsuba as mi

    params["sensor.to_world"] = sensor_to_world(c2w_init, dr.gather(mi.Vector3f, x, 0),
                                                dr.gather(mi.Vector3f, x, 1), p)
    params.update()
    img = mi.render(scene, params, seed=seed)
    return dr.mean(dr.square(img - ref), axis=None), img


def localize(model, target: np.ndarray, c2w_init: np.ndarray, K, iters: int = 100,
             lr: float = 0.02, lr_final: float = 0.05, pyramid=PYRAMID, spp: int = 1,
             pivot: str = "camera", log=None) -> dict:
    """Optimise the pose of ``target`` (float32 [H, W, 3], on the model's background) in
    the field of ``model`` (:class:`drnerf.model.Model`).

    Iterations run coarse to fine over ``pyramid`` (image and film downscaled together).
    ``pivot``: 'scene' turns the camera about :func:`run_pivot`, 'camera' about its centre.
    Returns {'c2w': float64 (4, 4), 'loss': [per iteration], 'seconds' (wall clock),
    'cpu_seconds' (CPU time of all threads)}.
    """
    import drjit as dr
    import mitsuba as mi

    from drnerf.camera import mitsuba_sensor_dict
    from drnerf.poses import apply_correction_np

    t0, c0 = time.perf_counter(), time.process_time()
    integrator = nerf_integrator_of(model)
    p = run_pivot(model, c2w_init) if pivot == "scene" else None
    opt = dr.opt.Adam(lr=lr, params={"xi": dr.zeros(mi.Float, 6)})
    losses, it = [], 0
    for n, Ks, tgt in pyramid_levels(K, target, iters, pyramid):
        # f x f samples per pixel of a level downscaled by f, on a regular grid (no jitter):
        # the box average of the full-size pixel centres, as the downscaled target
        f = int(round(K.width / Ks.width))
        sensor = mitsuba_sensor_dict(c2w_init, Ks, spp * f * f, sampler="stratified")
        sensor["sampler"]["jitter"] = False
        scene = mi.load_dict({"type": "scene", "integrator": integrator, "sensor": sensor})
        params = mi.traverse(scene)
        ref = mi.TensorXf(np.ascontiguousarray(tgt, dtype=np.float32))
        for _ in range(n):
            opt.set_learning_rate(lr * lr_final ** (it / max(1, iters - 1)))
            loss, _ = _render_loss(scene, params, c2w_init, opt["xi"], p, ref, it)
            dr.backward(loss)
            opt.step()
            losses.append(float(loss.numpy().reshape(-1)[0]))
            if log is not None:
                log(it, losses[-1])
            it += 1
    xi = np.asarray(opt["xi"].numpy(), np.float64)
    c2w = apply_correction_np(c2w_init, xi[:3], xi[3:], p)
    return {"c2w": c2w, "loss": losses, "seconds": time.perf_counter() - t0,
            "cpu_seconds": time.process_time() - c0}


def pose_json(c2w: np.ndarray, K, image: str, extra: dict) -> dict:
    """A transforms-style dict holding one frame (readable by :func:`drnerf.poses.read_pose_file`)."""
    return {"camera_angle_x": K.camera_angle_x, "fl_x": K.fx, "fl_y": K.fy, "cx": K.cx,
            "cy": K.cy, "w": K.width, "h": K.height,
            "frames": [{"file_path": str(image), "transform_matrix": np.asarray(c2w).tolist()}],
            **extra}


def pose_errors(c2w, c2w_gt) -> dict:
    """{'rot_deg', 'trans'}: rotation angle between the poses and distance of the centres."""
    from drnerf.poses import rotation_errors, translation_errors

    return {"rot_deg": float(rotation_errors(c2w, c2w_gt)[0]),
            "trans": float(translation_errors(c2w, c2w_gt)[0])}


def check_settings(iters: int, lr: float) -> None:
    if iters < 1:
        raise UserError(f"localize: --iters must be >= 1, got {iters}")
    if not (math.isfinite(lr) and lr > 0):
        raise UserError(f"localize: --lr must be > 0, got {lr}")
