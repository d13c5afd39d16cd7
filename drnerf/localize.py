"""Camera localisation from a trained field, by differentiating ``mi.render`` (iNeRF).

The image's pose is a correction of a pose c2w, ``c2w · T(p) exp(ξ) T(-p)`` (:mod:`drnerf.poses`,
ξ = (ω, ρ) in the camera's frame, p the pivot). Every pass sets the Mitsuba sensor's

    to_world = c2w · T(p) exp(ξ) T(-p) · diag(-1, 1, -1, 1)

(:data:`drnerf.camera.GL_TO_MITSUBA`) with ξ a grad-enabled Dr.Jit variable and renders the
scene (a ``perspective`` sensor from :func:`drnerf.camera.mitsuba_sensor_dict`, the run's
``nerf`` integrator) with ``mi.render(scene, params)``; derivatives reach ξ through Mitsuba's
ray generation, so nothing here depends on the sensor being a pinhole.

Two optimisers:

- ``lm`` (default, :func:`localize_lm`): Levenberg-Marquardt. The loss of a level is
  L = mean over pixels and channels of (B I - B I_target)², B a Gaussian blur. Its gradient
  g = ∂L/∂ξ comes from a reverse-mode pass (``dr.backward`` through mi.render), the
  Gauss-Newton curvature 2 JᵀJ / N from the Jacobian J = ∂(B I)/∂ξ of six forward-mode
  passes (``dr.forward`` of each pose parameter). The step solves
  (JᵀJ + λ diag JᵀJ) δ = -g (scaled), is clipped to a trust region in angle and distance,
  and is taken only if it lowers L (λ shrinks), else λ grows. Levels
  (:data:`LM_LEVELS`) run coarse to fine: 1/4 size with 2 x 2 grid samples per pixel and a
  blur, full size with a blur, full size sharp; a strongly damped start (λ = 1) follows the
  scaled gradient before Gauss-Newton steps take over.
- ``adam`` (:func:`localize_adam`): Adam on the reverse-mode gradient of the unblurred loss,
  coarse to fine on an image pyramid (:data:`PYRAMID`), learning rate decaying from ``lr`` to
  ``lr · lr_final``.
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


def load_target(path, K, bg, colorspace: str = "srgb") -> np.ndarray:
    """The image at ``path`` in the run's ``colorspace`` ('srgb' or 'linear': an EXR is
    linear, a PNG or JPEG sRGB, and each is converted to the run's), composited over ``bg``
    (3 floats, in that space): float32 ``[H, W, 3]``.

    UserError when its size differs from the intrinsics K."""
    from drnerf.io import HDR_EXTENSIONS, linear_to_srgb, srgb_to_linear
    from drnerf.loaders import _rgba

    rgba = _rgba(Path(path), "localize")
    h, w = rgba.shape[:2]
    if (w, h) != (K.width, K.height):
        raise UserError(f"image '{path}' is {w}x{h} but the intrinsics are for "
                        f"{K.width}x{K.height}: give the image the camera was described for")
    linear = Path(path).suffix.lower() in HDR_EXTENSIONS
    if linear and colorspace == "srgb":
        rgba = np.concatenate([linear_to_srgb(np.clip(rgba[..., :3], 0.0, None)),
                               rgba[..., 3:]], -1)
    elif not linear and colorspace == "linear":
        rgba = np.concatenate([srgb_to_linear(rgba[..., :3]), rgba[..., 3:]], -1)
    a = rgba[..., 3:4]
    return (rgba[..., :3] * a + np.asarray(bg, np.float32) * (1 - a)).astype(np.float32)


def intrinsics_for(pose_meta: dict, data, width: int, height: int, downscale: int = 1,
                   image_name: str | None = None):
    """Intrinsics for a W x H image: from the pose file (``camera_angle_x`` or ``fl_x``...,
    with ``w``/``h`` if given), else from the run's dataset folder ``data`` (the record's, or
    None): a Blender dataset's ``transforms_train.json``, any other layout's cameras as its
    loader reads them at the run's ``downscale`` (the view whose file is named
    ``image_name`` if there is one, else the first of the image's size, else the first
    scaled to it when the aspect is the same). Mitsuba's perspective sensor, which localize
    renders through, has square pixels: fx != fy is refused."""
    import json

    from drnerf.camera import Intrinsics

    meta = pose_meta if _has_intrinsics(pose_meta) else None
    if meta is None and data and (Path(data) / "transforms_train.json").is_file():
        train = json.loads((Path(data) / "transforms_train.json").read_text())
        frames = train.get("frames") if isinstance(train, dict) else None
        per_frame = isinstance(frames, list) and any(
            isinstance(f, dict) and _has_intrinsics(f) for f in frames)
        if isinstance(train, dict) and _has_intrinsics(train) and not per_frame:
            meta = train                   # one camera for the split: its top level
    if meta is not None:
        if ("w" in meta and int(meta["w"]) != width) or \
                ("h" in meta and int(meta["h"]) != height):
            raise UserError(f"localize: the image is {width}x{height} but the intrinsics are for "
                            f"{meta.get('w')}x{meta.get('h')}")
        try:
            K = Intrinsics.from_transforms({**meta, "w": width, "h": height})
        except ValueError as exc:
            raise UserError(f"localize: bad intrinsics: {exc}") from None
        where = f"the intrinsics of {'--init' if meta is pose_meta else data}"
    elif data and Path(data).is_dir():
        K, where = _dataset_intrinsics(data, width, height, downscale, image_name), \
            f"the camera of the run's dataset '{data}'"
    else:
        raise UserError("localize: no intrinsics: put 'camera_angle_x' (or fl_x, cx, cy, w, h) "
                        "in the --init pose file")
    if abs(K.fx - K.fy) > 1e-6 * K.fx:
        verb = "have" if where.startswith("the intrinsics") else "has"
        raise UserError(f"localize: {where} {verb} non-square pixels (fx {K.fx:.6g}, fy "
                        f"{K.fy:.6g}), and Mitsuba's perspective sensor, which localize renders "
                        "through, has square ones: give --init a pose file with one focal "
                        "length (fl_x and fl_y equal, or camera_angle_x)")
    return K


def _has_intrinsics(meta) -> bool:
    return isinstance(meta, dict) and ("camera_angle_x" in meta or "fl_x" in meta)


def _dataset_intrinsics(data, width: int, height: int, downscale: int, image_name):
    """The camera of the run's dataset for a W x H image (see :func:`intrinsics_for`): the
    view of the image's file name, else the first of its size, else the first view scaled to
    the image if the aspect agrees. The splits are read one at a time (train, val, test), their
    images dropped before the next, and the search stops at the first view of that name (or,
    without a name, of that size)."""
    from drnerf.loaders import has_split, load_dataset
    from drnerf.views import resize_intrinsics

    name = None if image_name is None else Path(image_name).name
    first = sized = None
    for split in ("train", "val", "test"):
        if not has_split(data, split):
            continue
        ds = load_dataset(data, split, downscale=downscale)
        names, Ks = ds.names or [None] * len(ds), list(ds.intrinsics)
        del ds
        first = first or (Ks[0] if Ks else None)
        for n, K in zip(names, Ks):
            if name is not None and n and Path(str(n)).name == name \
                    and (K.width, K.height) == (width, height):
                return K
            if sized is None and (K.width, K.height) == (width, height):
                sized = K
        if sized is not None and name is None:
            return sized
    if sized is not None:
        return sized
    K = first
    if K is not None and round(K.height * width / K.width) == height:
        return resize_intrinsics(K, width=width)
    have = f"{K.width}x{K.height}" if K is not None else "none"
    raise UserError(f"localize: the image is {width}x{height}, and the run's dataset '{data}' "
                    f"has no camera of that size or aspect ({have}): put the intrinsics "
                    "(fl_x, fl_y, cx, cy, w, h) in the --init pose file")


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


def split_levels(K, target: np.ndarray, iters: int, factors, fractions) -> list:
    """[(level index, iterations, intrinsics, target image)] for downscale ``factors`` sharing
    ``iters`` by ``fractions`` (the last level takes the rounding rest). A level whose factor
    does not divide the image size, or leaves fewer than 8 pixels, is left out and its
    iterations go to the next level; levels with no iterations are left out."""
    from drnerf.loaders import downscale_rgba

    out, carry = [], 0
    counts = [int(round(frac * iters)) for frac in fractions]
    counts[-1] = iters - sum(counts[:-1])
    for k, (f, n) in enumerate(zip(factors, counts)):
        n += carry
        if f > 1 and (K.width % f or K.height % f or min(K.width, K.height) // f < 8):
            carry = n
            continue
        carry = 0
        if n <= 0:
            continue
        img = target if f == 1 else downscale_rgba(
            np.concatenate([target, np.ones_like(target[..., :1])], -1), f)[..., :3]
        out.append((k, n, K.scaled(f) if f > 1 else K, img))
    return out


def pyramid_levels(K, target: np.ndarray, iters: int, pyramid=PYRAMID) -> list:
    """[(iterations, intrinsics, target image)] per level of ``pyramid`` ((factor, fraction)
    pairs), as :func:`split_levels` keeps them."""
    return [(n, Kf, img) for _, n, Kf, img in
            split_levels(K, target, iters, [f for f, _ in pyramid], [fr for _, fr in pyramid])]


def _render_loss(scene, params, c2w_init, x, p, ref, seed: int):
    """(loss mi.Float[1], image) at the correction x (mi.Float[6], maybe grad-enabled)."""
    import drjit as dr
    import mitsuba as mi

    params["sensor.to_world"] = sensor_to_world(c2w_init, dr.gather(mi.Vector3f, x, 0),
                                                dr.gather(mi.Vector3f, x, 1), p)
    params.update()
    img = mi.render(scene, params, seed=seed)
    return dr.mean(dr.square(img - ref), axis=None), img


def level_scene(integrator, c2w, Ks, spp: int):
    """(scene, params): a ``perspective`` sensor at ``c2w`` with intrinsics Ks and spp
    samples per pixel on a regular non-jittered grid (the same rays on every pass), and the
    ``nerf`` integrator."""
    import mitsuba as mi

    from drnerf.camera import mitsuba_sensor_dict

    sensor = mitsuba_sensor_dict(c2w, Ks, spp, sampler="stratified")
    sensor["sampler"]["jitter"] = False
    scene = mi.load_dict({"type": "scene", "integrator": integrator, "sensor": sensor})
    return scene, mi.traverse(scene)


def localize(model, target: np.ndarray, c2w_init: np.ndarray, K, iters: int | None = None,
             method: str = "lm", **kwargs) -> dict:
    """Pose of ``target`` in the field of ``model``: :func:`localize_lm` (``method='lm'``,
    default) or :func:`localize_adam` (``'adam'``); ``iters`` None takes the method's
    default. Returns their dict: {'c2w', 'loss', 'seconds', 'cpu_seconds', ...}."""
    if method == "lm":
        return localize_lm(model, target, c2w_init, K, iters=iters or LM_ITERS, **kwargs)
    if method == "adam":
        return localize_adam(model, target, c2w_init, K, iters=iters or 100, **kwargs)
    raise UserError(f"localize: unknown method {method!r}: choose lm or adam")


#: The initial learning rate of :func:`localize_adam` (radians, and units of D / 4 for the
#: translation: scene units at the 4 units of the NeRF-synthetic cameras).
ADAM_LR = 0.02


def localize_adam(model, target: np.ndarray, c2w_init: np.ndarray, K, iters: int = 100,
                  lr: float = ADAM_LR, lr_final: float = 0.05, pyramid=PYRAMID, spp: int = 1,
                  pivot: str = "camera", log=None) -> dict:
    """Optimise the pose of ``target`` (float32 [H, W, 3], on the model's background) in
    the field of ``model`` (:class:`drnerf.model.Model`) with Adam on the reverse-mode
    gradient of the loss.

    Iterations run coarse to fine over ``pyramid`` (image and film downscaled together).
    ``pivot``: 'scene' turns the camera about :func:`run_pivot`, 'camera' about its centre.
    The translation is optimised in units of D / 4 (D: :func:`scene_distance`), so that
    ``lr`` means the same at NeRF-synthetic's 4 units and in a scene of other units.
    Returns {'c2w': float64 (4, 4), 'loss': [per iteration], 'seconds' (wall clock),
    'cpu_seconds' (CPU time of all threads)}.
    """
    import drjit as dr
    import mitsuba as mi

    from drnerf.poses import apply_correction_np

    t0, c0 = time.perf_counter(), time.process_time()
    integrator = nerf_integrator_of(model)
    p = run_pivot(model, c2w_init) if pivot == "scene" else None
    opt = dr.opt.Adam(lr=lr, params={"xi": dr.zeros(mi.Float, 6)})
    unit = scene_distance(model, c2w_init) / 4.0       # the translation's unit
    units = mi.Float([1.0, 1.0, 1.0, unit, unit, unit])
    losses, it = [], 0
    for n, Ks, tgt in pyramid_levels(K, target, iters, pyramid):
        # f x f samples per pixel of a level downscaled by f, on a regular grid (no jitter):
        # the box average of the full-size pixel centres, as the downscaled target
        f = int(round(K.width / Ks.width))
        scene, params = level_scene(integrator, c2w_init, Ks, spp * f * f)
        ref = mi.TensorXf(np.ascontiguousarray(tgt, dtype=np.float32))
        for _ in range(n):
            opt.set_learning_rate(lr * lr_final ** (it / max(1, iters - 1)))
            loss, _ = _render_loss(scene, params, c2w_init, opt["xi"] * units, p, ref, it)
            dr.backward(loss)
            opt.step()
            losses.append(float(loss.numpy().reshape(-1)[0]))
            if log is not None:
                log(it, losses[-1])
            it += 1
    xi = np.asarray(opt["xi"].numpy(), np.float64)
    c2w = apply_correction_np(c2w_init, xi[:3], xi[3:] * unit, p)
    return {"c2w": c2w, "loss": losses, "seconds": time.perf_counter() - t0,
            "cpu_seconds": time.process_time() - c0}


# ------------------------------------------------------------------ Levenberg-Marquardt

def gaussian_taps(sigma: float) -> np.ndarray:
    """Normalised 1-D Gaussian weights w_k ∝ exp(-k² / 2σ²), k = -R..R, R = int(3σ + 0.5)
    (scipy.ndimage's default truncation). Example: σ = 0.5 gives R = 2,
    w = (e⁻⁸, e⁻², 1, e⁻², e⁻⁸) / 1.2713 ≈ (0.0003, 0.1065, 0.7866, 0.1065, 0.0003)."""
    R = int(3.0 * sigma + 0.5)
    k = np.arange(-R, R + 1, dtype=np.float64)
    w = np.exp(-0.5 * (k / sigma) ** 2)
    return w / w.sum()


def gaussian_blur(img, sigma: float):
    """Separable Gaussian blur of ``img`` (``mi.TensorXf`` [H, W, C]) with standard deviation
    ``sigma`` pixels, edges clamped (scipy's mode 'nearest'); differentiable in forward and
    reverse mode (weighted gathers). sigma <= 0 returns img."""
    import drjit as dr
    import mitsuba as mi

    if sigma <= 0:
        return img
    H, W, C = img.shape
    w = gaussian_taps(sigma)
    R = len(w) // 2
    y, x, c = np.meshgrid(np.arange(H), np.arange(W), np.arange(C), indexing="ij")
    flat = img.array
    for axis in (1, 0):                       # along x, then along y
        out = dr.zeros(mi.Float, H * W * C)
        for k, wk in zip(range(-R, R + 1), w):
            yy = np.clip(y + k, 0, H - 1) if axis == 0 else y
            xx = np.clip(x + k, 0, W - 1) if axis == 1 else x
            idx = mi.UInt32(((yy * W + xx) * C + c).ravel().astype(np.uint32))
            out += float(wk) * dr.gather(mi.Float, flat, idx)
        flat = out
    return mi.TensorXf(flat, (H, W, C))


def lm_step(JtJ: np.ndarray, g: np.ndarray, lam: float) -> np.ndarray:
    """Levenberg-Marquardt step δ = -(JᵀJ + λ diag(JᵀJ))⁻¹ g for the loss ½|r + J δ|²
    (g = Jᵀ r its gradient), float64 (6, 6), (6,) → (6,). λ → 0 gives the Gauss-Newton
    step (exact minimiser of the quadratic model), large λ a short step along the
    diagonally scaled gradient, -g / (λ diag(JᵀJ)). Marquardt's diagonal scaling makes it
    independent of the units of each parameter (radians, scene units)."""
    A = np.asarray(JtJ, np.float64)
    D = np.diag(np.maximum(np.diag(A), 1e-12 * max(1.0, np.abs(A).max())))
    return -np.linalg.solve(A + lam * D, np.asarray(g, np.float64))


def clip_step(delta: np.ndarray, max_rot: float, max_trans: float) -> np.ndarray:
    """δ = (ω, ρ) scaled down (direction kept) so that |ω| <= max_rot (radians) and
    |ρ| <= max_trans (scene units): a trust region on the pose, not on the pixels."""
    s = max(np.linalg.norm(delta[:3]) / max_rot, np.linalg.norm(delta[3:]) / max_trans, 1.0)
    return delta / s


class _LevelProblem:
    """The loss of one pyramid level as a function of a pose c2w: the scene (film Ks, spp
    grid samples per pixel) and the blurred target; the loss is the mean over pixels and
    channels of (B I(c2w) - B I_target)², B the Gaussian blur of ``sigma`` pixels."""

    def __init__(self, integrator, c2w, Ks, spp, sigma, target, pivot_fn):
        import mitsuba as mi

        self.scene, self.params = level_scene(integrator, c2w, Ks, spp)
        self.sigma, self.pivot_fn = sigma, pivot_fn
        self.ref = gaussian_blur(mi.TensorXf(np.ascontiguousarray(target, np.float32)), sigma)

    def _render(self, c2w, x):
        import drjit as dr
        import mitsuba as mi

        self.params["sensor.to_world"] = sensor_to_world(
            c2w, dr.gather(mi.Vector3f, x, 0), dr.gather(mi.Vector3f, x, 1), self.pivot_fn(c2w))
        self.params.update()
        img = gaussian_blur(mi.render(self.scene, self.params, seed=0), self.sigma)
        return img, dr.mean(dr.square(img - self.ref), axis=None)

    def loss(self, c2w) -> float:
        """L(c2w), one primal render."""
        import drjit as dr
        import mitsuba as mi

        return float(self._render(c2w, dr.zeros(mi.Float, 6))[1].numpy().reshape(-1)[0])

    def gradient(self, c2w) -> tuple:
        """(L, ∂L/∂ξ at ξ = 0 (6,)): reverse mode, ``dr.backward`` through mi.render."""
        import drjit as dr
        import mitsuba as mi

        x = dr.zeros(mi.Float, 6)
        dr.enable_grad(x)
        _, L = self._render(c2w, x)
        dr.backward(L)
        return float(L.numpy().reshape(-1)[0]), np.asarray(dr.grad(x).numpy(), np.float64)

    def jacobian(self, c2w) -> np.ndarray:
        """∂(B I)/∂ξ at ξ = 0, float64 (H·W·C, 6): one forward-mode pass (``dr.forward``
        through mi.render) per pose parameter."""
        import drjit as dr
        import mitsuba as mi

        cols = []
        for k in range(6):
            x = dr.zeros(mi.Float, 6)
            dr.enable_grad(x)
            img, _ = self._render(c2w, x)
            e = np.zeros(6, np.float32)
            e[k] = 1.0
            dr.set_grad(x, mi.Float(e))
            dr.enqueue(dr.ADMode.Forward, x)
            # keep the tangent of the image, an interior node (the loss is computed from it)
            dr.traverse(dr.ADMode.Forward, flags=dr.ADFlag.ClearEdges | dr.ADFlag.ClearInput)
            cols.append(np.asarray(dr.grad(img).numpy(), np.float64).reshape(-1))
        return np.stack(cols, 1)


#: Levels of :func:`localize_lm`, coarse first: (downscale factor f, samples per pixel on a
#: regular grid, blur σ in level pixels, fraction of the iterations, initial damping λ).
LM_LEVELS = ((4, 4, 1.5, 0.5, 1.0), (1, 1, 1.0, 0.25, 0.01), (1, 1, 0.0, 0.25, 0.01))
#: Default iteration budget of :func:`localize_lm` (trial steps, taken or rejected).
LM_ITERS = 40


def lm_levels(K, target: np.ndarray, iters: int, levels=LM_LEVELS) -> list:
    """[(iterations, intrinsics, spp, σ, λ0, target image)] per level of ``levels``, as
    :func:`split_levels` keeps them (a level that does not fit the image gives its
    iterations to the next)."""
    kept = split_levels(K, target, iters, [lv[0] for lv in levels], [lv[3] for lv in levels])
    return [(n, Kf, levels[k][1], levels[k][2], levels[k][4], img) for k, n, Kf, img in kept]


#: :func:`localize_lm`'s trust region and stopping step in translation, per unit of the
#: distance from the initial camera to the scene box's centre (0.1 and 2e-4 at the 4 units of
#: the NeRF-synthetic cameras), so that a scene in millimetres or kilometres is searched alike.
LM_MAX_TRANS_PER_DISTANCE, LM_TOL_TRANS_PER_DISTANCE = 0.025, 5e-5


def scene_distance(model, c2w: np.ndarray) -> float:
    """Distance from the camera centre of ``c2w`` to the centre of the model's scene box (in
    the caller's frame, :attr:`drnerf.model.Model.aabb`), at least 1e-6 of the box's size."""
    box = np.asarray(model.aabb, np.float64)
    d = float(np.linalg.norm(np.asarray(c2w, np.float64)[:3, 3] - box.mean(axis=0)))
    return max(d, 1e-6 * float(np.linalg.norm(box[1] - box[0])), 1e-12)


def localize_lm(model, target: np.ndarray, c2w_init: np.ndarray, K, iters: int = LM_ITERS,
                levels=LM_LEVELS, pivot: str = "camera", max_rot_deg: float = 3.0,
                max_trans: float | None = None, lam_down: float = 1.5, lam_min: float = 1e-2,
                refresh: int = 2, tol_deg: float = 0.005, tol_trans: float | None = None,
                max_seconds: float | None = None, log=None) -> dict:
    """Levenberg-Marquardt localisation of ``target`` (float32 [H, W, 3], on the model's
    background), coarse to fine over ``levels`` (:data:`LM_LEVELS`).

    Each iteration linearises the blurred image around the current pose c2w and takes
    c2w ← c2w · T(p) exp(δ) T(-p) (p: the pivot, :func:`run_pivot` for 'scene'), with
    δ = :func:`lm_step` (JᵀJ, g, λ) clipped to ``max_rot_deg`` / ``max_trans``
    (:func:`clip_step`; ``max_trans`` and ``tol_trans`` None: :data:`LM_MAX_TRANS_PER_DISTANCE`
    and :data:`LM_TOL_TRANS_PER_DISTANCE` times :func:`scene_distance`). g = ∂L/∂ξ comes from a reverse-mode pass through mi.render, JᵀJ
    from the forward-mode Jacobian (6 passes), refreshed every ``refresh`` accepted steps.
    The trial pose's L and g come from one reverse-mode pass; a trial that lowers L is taken
    and λ ← max(λ / lam_down, lam_min), otherwise λ ← 4 λ and a shorter step is tried. A level ends when a taken step is below
    ``tol_deg`` and ``tol_trans``, after 5 rejections in a row, or when its iterations run
    out, or when the next iteration (timed as the longest so far) would end after its share of
    ``max_seconds`` (wall clock, in proportion to its iterations; None: no limit).
    Returns {'c2w': float64 (4, 4), 'loss': [L after each iteration, on its level's
    blurred image], 'levels': [(factor, σ, iterations run)], 'seconds', 'cpu_seconds'}.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    integrator = nerf_integrator_of(model)
    pivot_fn = (lambda c: run_pivot(model, c)) if pivot == "scene" else (lambda c: None)
    c2w = np.asarray(c2w_init, np.float64)
    dist = scene_distance(model, c2w)
    max_trans = LM_MAX_TRANS_PER_DISTANCE * dist if max_trans is None else max_trans
    tol_trans = LM_TOL_TRANS_PER_DISTANCE * dist if tol_trans is None else tol_trans
    losses, ran, it = [], [], 0
    plan = lm_levels(K, target, iters, levels)
    total = sum(n for n, *_ in plan)
    done = 0
    for n, Ks, spp, sigma, lam, tgt in plan:
        done += n
        # each level may use the share of max_seconds its iterations have
        deadline = None if max_seconds is None else t0 + max_seconds * done / total
        prob = _LevelProblem(integrator, c2w, Ks, spp, sigma, tgt, pivot_fn)
        c2w, k = _lm_level(prob, c2w, n, lam, opts=dict(
            max_rot=math.radians(max_rot_deg), max_trans=max_trans, lam_down=lam_down,
            lam_min=lam_min, refresh=refresh, tol_rot=math.radians(tol_deg),
            tol_trans=tol_trans, deadline=deadline, losses=losses, log=log, it0=it))
        it += k
        ran.append((int(round(K.width / Ks.width)), sigma, k))
    return {"c2w": c2w, "loss": losses, "levels": ran, "seconds": time.perf_counter() - t0,
            "cpu_seconds": time.process_time() - c0}


def _lm_level(prob, c2w, n: int, lam: float, opts: dict) -> tuple:
    """Up to n Levenberg-Marquardt iterations of one level (see :func:`localize_lm`);
    returns (c2w, iterations run)."""
    from drnerf.poses import apply_correction_np

    o = opts
    loss, g = prob.gradient(c2w)
    JtJ, since, fails, k = None, 0, 0, 0
    t_last, dt = time.perf_counter(), 0.0
    while k < n:
        # stop when the next iteration (as long as the longest so far) would end too late
        if o["deadline"] is not None and time.perf_counter() + dt > o["deadline"]:
            break
        if JtJ is None or since >= o["refresh"]:
            J = prob.jacobian(c2w)
            JtJ, since = 2.0 * J.T @ J / J.shape[0], 0     # L = mean r²: Hessian ≈ 2 JᵀJ / N
        if not (np.all(np.isfinite(JtJ)) and np.all(np.isfinite(g)) and math.isfinite(loss)):
            raise UserError("localize: the run's render has NaN or infinite derivatives at "
                            "this pose, so Levenberg-Marquardt cannot step; try --method adam "
                            "(a bug worth reporting with the run)")
        d = clip_step(lm_step(JtJ, g, lam), o["max_rot"], o["max_trans"])
        p = prob.pivot_fn(c2w)
        c_try = apply_correction_np(c2w, d[:3], d[3:], p)
        l_try, g_try = prob.gradient(c_try)      # the trial's loss and, if taken, its gradient
        k += 1
        if l_try < loss:
            c2w, loss, g = c_try, l_try, g_try
            lam, fails, since = max(lam / o["lam_down"], o["lam_min"]), 0, since + 1
        else:
            lam, fails = 4.0 * lam, fails + 1
        o["losses"].append(loss)
        if o["log"] is not None:
            o["log"](o["it0"] + k - 1, loss)
        small = np.linalg.norm(d[:3]) < o["tol_rot"] and np.linalg.norm(d[3:]) < o["tol_trans"]
        if (fails == 0 and small) or fails >= 5:
            break
        dt, t_last = max(dt, time.perf_counter() - t_last), time.perf_counter()
    return c2w, k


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


def check_settings(iters: int | None, lr: float, max_time: float | None = None) -> None:
    """UserError (one line) for iterations < 1, a learning rate or time limit that is not
    a positive finite number; None means the default."""
    if iters is not None and iters < 1:
        raise UserError(f"localize: --iters must be >= 1, got {iters}")
    if not (math.isfinite(lr) and lr > 0):
        raise UserError(f"localize: --lr must be > 0, got {lr}")
    if max_time is not None and not (math.isfinite(max_time) and max_time > 0):
        raise UserError(f"localize: --max-time must be > 0 seconds, got {max_time}")


#: Bytes per (sample, hidden unit) that a derivative of ``mi.render`` through a field with
#: wide MLPs holds: the classic field (256 wide, 192 samples per ray for the fine network,
#: 64 more for the coarse one) localizing a 25x25 image peaked at 3.46 GB resident with LM
#: and 2.43 GB with Adam (about 0.35 GB of it the process itself), i.e. 101 and 68 bytes.
DERIVATIVE_BYTES = 100
#: The share of the available memory that :func:`check_memory` lets them take.
MEMORY_SHARE = 0.75


def check_memory(model, width: int, height: int, memory: int | None = None) -> None:
    """UserError (one line) when localizing a ``width`` x ``height`` image through ``model``
    would hold more memory for the derivatives of its render than :data:`MEMORY_SHARE` of
    ``memory`` bytes (default: :func:`drnerf.io.available_memory`). Only fields with wide
    MLPs (:attr:`drnerf.model.Model.mlp_width`) are checked: the render's derivative holds
    every layer's activations of every sample at once, and the hash-grid fields' MLPs (32 or
    64 wide, over the samples the occupancy grid keeps) stay far below."""
    from drnerf.io import available_memory

    layer = model.mlp_width
    if layer is None:
        return
    samples = int(getattr(model.sampler, "samples_per_ray", 0)) or 1
    need = int(width) * int(height) * samples * layer * DERIVATIVE_BYTES
    memory = available_memory() if memory is None else int(memory)
    if memory is None or need <= MEMORY_SHARE * memory:
        return
    side = max(1, int((MEMORY_SHARE * memory / (samples * layer * DERIVATIVE_BYTES)) ** 0.5))
    raise UserError(f"localize: a {width}x{height} image through this run's field "
                    f"({layer}-wide MLPs, {samples} samples per ray) needs about "
                    f"{need / 2**30:.1f} GiB for the derivatives of its render, and "
                    f"{memory / 2**30:.1f} GiB are available: give a smaller copy of the "
                    f"image (about {side}x{side} pixels fit), or localize with a run of the "
                    "fast config")
