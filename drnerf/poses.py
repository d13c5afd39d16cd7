"""Camera poses as parameters: SE(3) corrections, pose noise, alignment and pose errors.

A pose correction is a twist ξ = (ω, ρ): a rotation vector ω (radians, axis times angle) and a
translation part ρ, both in the *camera's* frame. It acts on an OpenGL camera-to-world pose by
right multiplication,

    c2w' = c2w · exp(ξ),      exp(ξ) = [[R(ω), V(ω) ρ], [0, 1]],
    R(ω) = I + A [ω]× + B [ω]×²,      V(ω) = I + B [ω]× + C [ω]×²,
    A = sin θ / θ,  B = (1 - cos θ) / θ²,  C = (θ - sin θ) / θ³,  θ = |ω|,

so ω turns the camera about its own centre and ρ moves it along its own axes (V ρ = ρ when
ω = 0). Example: ω = (0, π/2, 0), ρ = 0 turns an identity camera to look down world -X.

Two twins of each formula: Dr.Jit (differentiable in forward and reverse mode, exact at
θ = 0 through Taylor series below θ² < 0.01) for training and localisation, numpy float64 for
references and file output. :class:`PoseCorrections` holds one learned correction per training
image (with its own Adam), for ``drnerf train --pose-refine``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from drnerf.errors import UserError

_AXES = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
#: Below this θ² the exp-map coefficients use Taylor series (error < 1e-9 at the threshold).
SERIES_THETA2 = 1e-2


# ---------------------------------------------------------------------------------------------
# numpy float64
# ---------------------------------------------------------------------------------------------

def skew_np(w: np.ndarray) -> np.ndarray:
    """``[w]×`` of w ``(..., 3)`` → ``(..., 3, 3)``, so that ``[w]× v = w × v``."""
    w = np.asarray(w, dtype=np.float64)
    z = np.zeros(w.shape[:-1])
    return np.stack([np.stack([z, -w[..., 2], w[..., 1]], -1),
                     np.stack([w[..., 2], z, -w[..., 0]], -1),
                     np.stack([-w[..., 1], w[..., 0], z], -1)], -2)


def _coefficients_np(theta2: np.ndarray):
    """(A, B, C) of the module docstring as functions of θ² (series near 0)."""
    small = theta2 < SERIES_THETA2
    t2 = np.where(small, 1.0, theta2)
    t = np.sqrt(t2)
    A = np.where(small, 1 - theta2 / 6 + theta2 ** 2 / 120, np.sin(t) / t)
    B = np.where(small, 0.5 - theta2 / 24 + theta2 ** 2 / 720, (1 - np.cos(t)) / t2)
    C = np.where(small, 1 / 6 - theta2 / 120 + theta2 ** 2 / 5040, (t - np.sin(t)) / (t2 * t))
    return A, B, C


def se3_exp_np(omega, rho) -> np.ndarray:
    """``exp(ξ)`` as float64 ``(..., 4, 4)`` from ω, ρ ``(..., 3)`` (module docstring)."""
    omega, rho = np.broadcast_arrays(np.asarray(omega, np.float64), np.asarray(rho, np.float64))
    A, B, C = (c[..., None, None] for c in _coefficients_np(np.sum(omega * omega, -1)))
    W = skew_np(omega)
    W2 = W @ W
    eye = np.eye(3)
    T = np.zeros(omega.shape[:-1] + (4, 4))
    T[..., :3, :3] = eye + A * W + B * W2
    T[..., :3, 3] = np.einsum("...ij,...j->...i", eye + B * W + C * W2, rho)
    T[..., 3, 3] = 1.0
    return T


def so3_log_np(R: np.ndarray) -> np.ndarray:
    """The rotation vector ω with R(ω) = R, |ω| ≤ π: ``(..., 3, 3)`` → ``(..., 3)``."""
    R = np.asarray(R, dtype=np.float64)
    cos = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                  R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.sin(theta)
    scale = np.where(s > 1e-8, theta / np.where(s > 1e-8, 2 * s, 1.0), 0.5)
    return v * scale[..., None]


def apply_correction_np(c2w, omega, rho, pivot=None) -> np.ndarray:
    """``c2w · T(p) exp(ξ) T(-p)``: c2w ``(..., 4, 4)``, ω, ρ and the pivot p ``(..., 3)``
    (camera coordinates; None: the camera centre, T(p) = I) → ``(..., 4, 4)`` float64.

    With a pivot the rotation turns the camera about the point p instead of its centre:
    ``T(p) exp(ξ) T(-p) = [[R, V ρ + p - R p], [0, 1]]``."""
    E = se3_exp_np(omega, rho)
    if pivot is not None:
        p = np.broadcast_to(np.asarray(pivot, np.float64), E.shape[:-2] + (3,))
        E = E.copy()
        E[..., :3, 3] += p - np.einsum("...ij,...j->...i", E[..., :3, :3], p)
    return np.asarray(c2w, dtype=np.float64) @ E


def random_unit_vectors(n: int, rng: np.random.Generator) -> np.ndarray:
    """n directions uniform on the unit sphere, ``(n, 3)``."""
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def perturb_poses(c2w, degrees: float, units: float, rng: np.random.Generator) -> np.ndarray:
    """Each pose turned by exactly ``degrees`` about a random axis through its centre and its
    centre moved by exactly ``units`` in a random world direction: ``(n, 4, 4)`` float64.

    Example: degrees 2, units 0.1 gives rotation_errors = 2 and translation_errors = 0.1 for
    every pose."""
    c2w = np.asarray(c2w, dtype=np.float64).reshape(-1, 4, 4)
    n = c2w.shape[0]
    omega = random_unit_vectors(n, rng) * math.radians(degrees)
    out = apply_correction_np(c2w, omega, np.zeros((n, 3)))
    out[:, :3, 3] += random_unit_vectors(n, rng) * units
    return out


def rotation_errors(c2w_a, c2w_b) -> np.ndarray:
    """Angle in degrees of ``R_a^T R_b`` per pose pair: ``(n, 4, 4)`` x 2 → ``(n,)``."""
    Ra = np.asarray(c2w_a, dtype=np.float64).reshape(-1, 4, 4)[:, :3, :3]
    Rb = np.asarray(c2w_b, dtype=np.float64).reshape(-1, 4, 4)[:, :3, :3]
    rel = np.swapaxes(Ra, -1, -2) @ Rb
    cos = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def translation_errors(c2w_a, c2w_b) -> np.ndarray:
    """Distance between camera centres per pose pair: ``(n,)``."""
    a = np.asarray(c2w_a, dtype=np.float64).reshape(-1, 4, 4)[:, :3, 3]
    b = np.asarray(c2w_b, dtype=np.float64).reshape(-1, 4, 4)[:, :3, 3]
    return np.linalg.norm(a - b, axis=-1)


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool = True) -> tuple:
    """The similarity ``y ≈ s R x + t`` minimising Σ |y_i - (s R x_i + t)|² (Umeyama 1991).

    x, y: ``(n, 3)``, n ≥ 3 points not on a line. With centred points x̃, ỹ and
    ``Σ = ỹᵀ x̃ / n = U D Vᵀ``: ``R = U S Vᵀ`` (S = diag(1, 1, det(U V) sign) keeps R a
    rotation), ``s = tr(D S) / var(x)``, ``t = ȳ - s R x̄``. Returns (s, R (3, 3), t (3,)).
    """
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.shape != y.shape or x.ndim != 2 or x.shape[1] != 3 or x.shape[0] < 3:
        raise ValueError(f"umeyama: need two (n >= 3, 3) arrays, got {x.shape} and {y.shape}")
    mx, my = x.mean(0), y.mean(0)
    xc, yc = x - mx, y - my
    U, D, Vt = np.linalg.svd(yc.T @ xc / len(x))
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ S @ Vt
    var = np.mean(np.sum(xc * xc, -1))
    s = float(np.trace(np.diag(D) @ S) / var) if with_scale else 1.0
    return s, R, my - s * R @ mx


def apply_similarity(c2w, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Poses moved with the world by ``x → s R x + t``: rotations ``R R_i``, centres
    ``s R c_i + t``. ``(n, 4, 4)`` → ``(n, 4, 4)`` float64."""
    out = np.array(c2w, np.float64).reshape(-1, 4, 4)
    out[:, :3, :3] = R @ out[:, :3, :3]
    out[:, :3, 3] = s * out[:, :3, 3] @ np.asarray(R).T + t
    return out


class Similarity:
    """A similarity transform ``x → s R x + t`` of world points (s > 0, R a rotation).

    A pose-refined field lives in a frame of its own: moving every camera and the scene
    together renders the same images, so nothing holds the refined cameras to the dataset's
    frame. :func:`field_frame` fits the similarity from the dataset's frame to the field's;
    :class:`drnerf.model.Model` maps rays and points of the dataset's frame through it.
    """

    def __init__(self, s: float, R, t):
        self.s = float(s)
        self.R = np.asarray(R, np.float64).reshape(3, 3)
        self.t = np.asarray(t, np.float64).reshape(3)

    def points(self, p: np.ndarray) -> np.ndarray:
        """``s R p + t`` of points ``(..., 3)``."""
        return self.s * np.asarray(p, np.float64) @ self.R.T + self.t

    def inverse(self) -> "Similarity":
        """``x → R^T (x - t) / s``."""
        return Similarity(1.0 / self.s, self.R.T, -self.R.T @ self.t / self.s)

    def poses(self, c2w) -> np.ndarray:
        """Camera poses moved with the world (:func:`apply_similarity`)."""
        return apply_similarity(c2w, self.s, self.R, self.t)

    def rays(self, o, d):
        """Rays (``mi.Point3f``, ``mi.Vector3f``) mapped: ``(s R o + t, R d)`` (still unit);
        differentiable in o and d."""
        import mitsuba as mi

        R = mi.Matrix3f(self.R.astype(np.float32))
        return (mi.Point3f(self.s * (R @ mi.Vector3f(o)) + mi.Vector3f(self.t.astype(np.float32))),
                mi.Vector3f(R @ mi.Vector3f(d)))

    def to_dict(self) -> dict:
        return {"scale": self.s, "rotation": self.R.tolist(), "translation": self.t.tolist()}

    @classmethod
    def from_dict(cls, d) -> "Similarity | None":
        """None for None; UserError for anything but a finite similarity."""
        if d is None:
            return None
        try:
            sim = cls(d["scale"], d["rotation"], d["translation"])
        except (KeyError, TypeError, ValueError) as exc:
            raise UserError(f"bad field frame {d!r} ({exc})") from None
        ok = (np.all(np.isfinite(sim.R)) and np.all(np.isfinite(sim.t))
              and math.isfinite(sim.s) and sim.s > 0
              and np.allclose(sim.R.T @ sim.R, np.eye(3), atol=1e-5) and np.linalg.det(sim.R) > 0)
        if not ok:
            raise UserError(f"bad field frame {d!r}: need scale > 0, a rotation and a finite "
                            "translation")
        return sim


def pose_similarity(c2w_a, c2w_b, with_scale: bool = True) -> tuple:
    """The similarity ``x → s R x + t`` that best carries the poses ``c2w_a`` onto
    ``c2w_b`` (both ``(n, 4, 4)``): R the rotation nearest Σ_k R_b,k R_a,kᵀ (the chordal mean
    of the relative orientations, by SVD), then s and t the least-squares fit of the centres
    given R, ``s = Σ (b_k - b̄)·R (a_k - ā) / Σ |a_k - ā|²``, ``t = b̄ - s R ā``.
    Returns (s, R (3, 3), t (3,)).

    The orientations fix R however the centres lie. A fit of the centres alone
    (:func:`umeyama`) cannot: cameras that all look one way from a small region (a
    forward-facing capture) turn together about that region with their centres barely
    moving, so a few hundredths of a unit of noise in the centres leaves degrees of the
    common rotation unseen."""
    a = np.asarray(c2w_a, np.float64).reshape(-1, 4, 4)
    b = np.asarray(c2w_b, np.float64).reshape(-1, 4, 4)
    if a.shape != b.shape or len(a) < 1:
        raise ValueError(f"pose_similarity: need two (n >= 1, 4, 4) arrays, got {a.shape} "
                         f"and {b.shape}")
    M = np.einsum("kij,klj->il", b[:, :3, :3], a[:, :3, :3])       # Σ R_b R_aᵀ
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt
    pa, pb = a[:, :3, 3], b[:, :3, 3]
    ac, bc = pa - pa.mean(0), pb - pb.mean(0)
    var = float(np.sum(ac * ac))
    s = float(np.sum(bc * (ac @ R.T)) / var) if with_scale and var > 0 else 1.0
    if not s > 0:
        s = 1.0
    return s, R, pb.mean(0) - s * R @ pa.mean(0)


def field_frame(c2w_given, c2w_refined) -> Similarity:
    """The similarity from the frame of the given poses to the frame of the refined ones
    (:func:`pose_similarity` of the given poses onto the refined ones). Refinement moves each
    camera a little and all cameras together freely; this is the common part, so the
    dataset's frame is kept as well as the given (noisy) poses define it."""
    return Similarity(*pose_similarity(c2w_given, c2w_refined))


def align_poses(c2w_est, c2w_ref, with_scale: bool = True) -> np.ndarray:
    """Estimated poses mapped by the similarity that best carries them onto the reference
    poses (:func:`pose_similarity`, :func:`apply_similarity`). ``(n, 4, 4)`` →
    ``(n, 4, 4)``."""
    est = np.asarray(c2w_est, np.float64).reshape(-1, 4, 4)
    ref = np.asarray(c2w_ref, np.float64).reshape(-1, 4, 4)
    return apply_similarity(est, *pose_similarity(est, ref, with_scale))


def pose_error_summary(c2w_est, c2w_ref, align: bool = True) -> dict:
    """Mean and max rotation (degrees) and translation errors, after :func:`align_poses`
    when ``align`` (needs ≥ 3 poses)."""
    est = align_poses(c2w_est, c2w_ref) if align else np.asarray(c2w_est, np.float64)
    r, t = rotation_errors(est, c2w_ref), translation_errors(est, c2w_ref)
    return {"rot_mean_deg": float(r.mean()), "rot_max_deg": float(r.max()),
            "trans_mean": float(t.mean()), "trans_max": float(t.max()), "aligned": bool(align)}


# ---------------------------------------------------------------------------------------------
# Dr.Jit
# ---------------------------------------------------------------------------------------------

def se3_coefficients(theta2):
    """(A, B, C) of the module docstring from θ² (``mi.Float``), differentiable at θ = 0.

    The closed forms see a θ² that is 1 where the series is used, so neither branch makes a
    NaN derivative (d sqrt(θ²) is infinite at 0)."""
    import drjit as dr

    small = theta2 < SERIES_THETA2
    t2 = dr.select(small, 1.0, theta2)
    t = dr.sqrt(t2)
    s, c = dr.sin(t), dr.cos(t)
    A = dr.select(small, 1 - theta2 / 6 + theta2 * theta2 / 120, s / t)
    B = dr.select(small, 0.5 - theta2 / 24 + theta2 * theta2 / 720, (1 - c) / t2)
    C = dr.select(small, 1 / 6 - theta2 / 120 + theta2 * theta2 / 5040, (t - s) / (t2 * t))
    return A, B, C


def se3_act(omega, rho, v):
    """``R(ω) v`` and ``V(ω) ρ``: ω, ρ, v ``mi.Vector3f`` (width n or 1) → (Vector3f, Vector3f).

    Uses ``[ω]× v = ω × v``: R v = v + A ω × v + B ω × (ω × v)."""
    import drjit as dr

    A, B, C = se3_coefficients(dr.squared_norm(omega))
    wv = dr.cross(omega, v)
    wr = dr.cross(omega, rho)
    Rv = v + A * wv + B * dr.cross(omega, wv)
    Vrho = rho + B * wr + C * dr.cross(omega, wr)
    return Rv, Vrho


def se3_exp(omega, rho):
    """``exp(ξ)`` as ``mi.Matrix4f`` from ω, ρ ``mi.Vector3f`` (module docstring)."""
    import mitsuba as mi

    cols = [se3_act(omega, rho, mi.Vector3f(*e))[0] for e in _AXES]
    t = se3_act(omega, rho, mi.Vector3f(0.0))[1]
    return mi.Matrix4f(cols[0].x, cols[1].x, cols[2].x, t.x,
                       cols[0].y, cols[1].y, cols[2].y, t.y,
                       cols[0].z, cols[1].z, cols[2].z, t.z,
                       0.0, 0.0, 0.0, 1.0)


def corrected_cameras(cams, omega, rho, pivot=None):
    """The cameras of :class:`drnerf.camera.CameraArrays` ``cams`` with
    ``c2w_k · T(p_k) exp(ξ_k) T(-p_k)`` (:func:`apply_correction_np`).

    omega, rho: ``mi.Vector3f`` of width ``cams.count`` (camera frame); pivot: ``mi.Vector3f``
    (camera coordinates) or None (the camera centres). New axes ``x' = R_k R(ω_k) e_x``
    (etc.) and centre ``o' = o_k + R_k (V(ω_k) ρ_k + p_k - R(ω_k) p_k)``, where R_k has
    columns (right, up, back). Returns a CameraArrays whose arrays depend on ω, ρ under AD.
    """
    import drjit as dr
    import mitsuba as mi

    from drnerf.camera import CameraArrays

    idx = dr.arange(mi.UInt32, cams.count)
    X, Y, Z, o = (dr.gather(mi.Vector3f, a, idx) for a in (cams.right, cams.up, cams.back,
                                                            cams.origin))

    def world(v):
        return v.x * X + v.y * Y + v.z * Z

    axes = [world(se3_act(omega, rho, mi.Vector3f(*e))[0]) for e in _AXES]
    offset = se3_act(omega, rho, mi.Vector3f(0.0))[1]
    if pivot is not None:
        offset = offset + pivot - se3_act(omega, rho, pivot)[0]
    centre = o + world(offset)
    flat = [dr.ravel(a) for a in (*axes, centre)]
    return CameraArrays(*flat, cams.focal, cams.count)


class PoseCorrections:
    """One learned SE(3) correction per training image, with its own Adam optimizer.

    Parameters (``params``): ``'poses/omega'`` and ``'poses/rho'``, ``mi.Float`` of width 3n
    (camera k's ω at [3k, 3k + 3)), zero at the start: the dataset poses. Regulariser
    ``reg · mean_k (|ω_k|² + |ρ_k|²)`` added to the loss keeps the corrections small. A common
    rotation, translation or scale of every camera and of the scene renders the same images, so
    the images say nothing about it and the cameras drift together with the field (lego 100²,
    300 s: 0.55° / 0.046 units). The run therefore records the similarity between the
    dataset's frame and the field's (:func:`field_frame`), and renders cameras of the dataset's
    frame through it. Usage per step: ``cams = pc.cameras(base)``, rays from ``cams``,
    ``loss += pc.penalty()``, ``dr.backward``, ``pc.step(lr)``.
    """

    def __init__(self, n: int, lr: float, reg: float, warmup: int = 0, pivot=None):
        import drjit as dr
        import mitsuba as mi

        self.n, self.lr, self.reg, self.warmup = int(n), float(lr), float(reg), int(warmup)
        #: steps of coarse-to-fine training of the field that go with these poses (0: none)
        self.c2f_steps = 0
        #: float64 (n, 3) pivots in camera coordinates, or None (see :func:`corrected_cameras`)
        self.pivot = None if pivot is None else np.asarray(pivot, np.float64).reshape(n, 3)
        self.opt = dr.opt.Adam(lr=self.lr, params={"poses/omega": dr.zeros(mi.Float, 3 * n),
                                                   "poses/rho": dr.zeros(mi.Float, 3 * n)})

    def _vectors(self):
        import drjit as dr
        import mitsuba as mi

        idx = dr.arange(mi.UInt32, self.n)
        return (dr.gather(mi.Vector3f, self.opt["poses/omega"], idx),
                dr.gather(mi.Vector3f, self.opt["poses/rho"], idx))

    def cameras(self, base):
        """:func:`corrected_cameras` of ``base`` with the current corrections (under AD)."""
        import mitsuba as mi

        pivot = None if self.pivot is None else mi.Vector3f(self.pivot.T.astype(np.float32))
        return corrected_cameras(base, *self._vectors(), pivot)

    def penalty(self):
        """``reg · mean_k (|ω_k|² + |ρ_k|²)`` as ``mi.Float[1]``."""
        import drjit as dr

        w, r = self.opt["poses/omega"], self.opt["poses/rho"]
        return self.reg * (dr.sum(w * w) + dr.sum(r * r)) * (1.0 / self.n)

    def step(self, step: int, lr_scale: float = 1.0) -> None:
        """Adam step (learning rate ``lr · lr_scale``); the first ``warmup`` steps only clear
        the gradients, so the field first learns a blurry scene from the given poses."""
        import drjit as dr

        if step < self.warmup:
            for key in ("poses/omega", "poses/rho"):
                dr.clear_grad(self.opt[key])
            return
        self.opt.set_learning_rate(self.lr * lr_scale)
        self.opt.step()

    def numpy(self) -> tuple:
        """(ω, ρ) as float64 ``(n, 3)`` arrays."""
        return tuple(np.asarray(self.opt[k].numpy(), np.float64).reshape(self.n, 3)
                     for k in ("poses/omega", "poses/rho"))

    def refined(self, c2w: np.ndarray) -> np.ndarray:
        """The refined poses ``c2w_k · exp(ξ_k)``, float64 ``(n, 4, 4)``."""
        return apply_correction_np(c2w, *self.numpy(), self.pivot)

    def state_arrays(self) -> dict:
        """Corrections and Adam moments as numpy arrays (names without a prefix)."""
        from drnerf.optim import adam_state_arrays

        w, r = self.numpy()
        return {"omega": w.astype(np.float32).ravel(), "rho": r.astype(np.float32).ravel(),
                **{f"adam/{k}": v for k, v in adam_state_arrays(self.opt).items()}}

    def load_state(self, arrays: dict) -> None:
        """Restore :meth:`state_arrays` (UserError when missing or of another size)."""
        import mitsuba as mi

        from drnerf.optim import load_adam_state

        for key in ("omega", "rho"):
            if key not in arrays or arrays[key].size != 3 * self.n:
                raise UserError(f"checkpoint: pose corrections '{key}' missing or not for "
                                f"{self.n} training images")
        for key in ("omega", "rho"):
            self.opt[f"poses/{key}"] = mi.Float(arrays[key].astype(np.float32))
        load_adam_state(self.opt, {k[5:]: v for k, v in arrays.items() if k.startswith("adam/")})


def scene_pivots(c2w: np.ndarray, centre) -> np.ndarray:
    """Pivots ``(0, 0, -D_k)`` in camera coordinates, ``D_k = |c_k - centre|``: the point on
    each camera's optical axis as far away as the scene centre. Turning a camera about it
    orbits the scene, which the image separates from a sideways move far better than a turn
    about the camera centre (both mostly shift the image). ``(n, 4, 4)`` → ``(n, 3)``."""
    c2w = np.asarray(c2w, np.float64).reshape(-1, 4, 4)
    D = np.linalg.norm(c2w[:, :3, 3] - np.asarray(centre, np.float64), axis=-1)
    return np.stack([np.zeros_like(D), np.zeros_like(D), -D], -1)


def c2f_level_weights(step: int, n_levels: int, steps: int) -> np.ndarray:
    """Coarse-to-fine weights of L encoding levels (BARF, Lin et al. 2021) at ``step``.

    α = 1 + (L - 1) min(1, step / steps) and w_l = (1 - cos(π clip(α - l, 0, 1))) / 2 for
    levels l = 0..L-1: level 0 always counts fully, the finer ones fade in one after another
    over ``steps``. Example: L = 4, steps = 30, step 10 → α = 2: w = (1, 1, 0, 0).
    Returns float32 ``(L,)``."""
    alpha = 1.0 + (n_levels - 1) * min(1.0, step / max(1, steps))
    x = np.clip(alpha - np.arange(n_levels), 0.0, 1.0)
    return ((1.0 - np.cos(np.pi * x)) / 2).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------

def read_pose_file(path) -> tuple:
    """A camera pose from JSON: a 4x4 list, ``{"transform_matrix": ...}`` or a transforms
    file (its first frame). Returns (c2w float64 (4, 4), the dict holding intrinsics or {}).
    UserError (one line) when the file is unreadable or the matrix is not a finite rigid 4x4.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8-sig"))
    except FileNotFoundError:
        raise UserError(f"pose file '{path}' does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"pose file '{path}' is not valid JSON ({exc})") from None
    meta = {}
    if isinstance(data, dict) and isinstance(data.get("frames"), list) and data["frames"]:
        meta, data = data, data["frames"][0]
    if isinstance(data, dict):
        meta = {**data, **meta} if meta else data
        data = data.get("transform_matrix")
    return check_pose(data, f"pose file '{path}'"), meta


def check_pose(value, where: str) -> np.ndarray:
    """``value`` as a float64 (4, 4) rigid camera-to-world, or UserError naming ``where``:
    the checks of a dataset's poses (:func:`drnerf.camera.rigid_pose`: a uniform scale is
    taken out, a mirror refused)."""
    from drnerf.camera import rigid_pose

    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        m = None
    if m is None or m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise UserError(f"{where}: expected a finite 4x4 camera-to-world matrix "
                        "(a 4x4 list, {\"transform_matrix\": ...} or a transforms file)")
    return rigid_pose(m, where, "the matrix")


def perturb_transforms_file(folder, split: str, degrees: float, units: float,
                            seed: int = 0) -> dict:
    """Make ``folder/transforms_<split>.json`` a pose-refinement benchmark.

    Keeps the exact poses in ``transforms_<split>_exact.json`` (created on the first call and
    the source on every later one, so reruns do not accumulate noise) and writes
    :func:`perturb_poses` of them to ``transforms_<split>.json`` with ``"pose_noise":
    {"degrees", "units", "seed"}``. Returns that dict.
    """
    from drnerf.io import write_json

    folder = Path(folder)
    target, exact = folder / f"transforms_{split}.json", folder / f"transforms_{split}_exact.json"
    if not exact.is_file():
        if not target.is_file():
            raise UserError(f"--pose-noise: '{target}' does not exist")
        write_json(exact, json.loads(target.read_text()))
    meta = json.loads(exact.read_text())
    poses = np.array([f["transform_matrix"] for f in meta["frames"]], dtype=np.float64)
    noisy = perturb_poses(poses, degrees, units, np.random.default_rng([seed, 0x9053]))
    for frame, c2w in zip(meta["frames"], noisy):
        frame["transform_matrix"] = c2w.tolist()
    note = {"degrees": float(degrees), "units": float(units), "seed": int(seed)}
    meta["pose_noise"] = note
    write_json(target, meta)
    return note


def parse_pose_noise(text: str) -> tuple:
    """``'DEG,UNITS'`` → (degrees, units), both finite and ≥ 0, else UserError."""
    try:
        deg, units = (float(v) for v in str(text).split(","))
    except ValueError:
        raise UserError(f"--pose-noise: expected DEG,UNITS (e.g. 2,0.1), got {text!r}") from None
    if not (math.isfinite(deg) and math.isfinite(units) and deg >= 0 and units >= 0):
        raise UserError(f"--pose-noise: DEG and UNITS must be finite and >= 0, got {text!r}")
    return deg, units


#: ``format`` of the refined-poses file written for a dataset without a Blender-style
#: ``transforms_train.json`` to copy (LLFF, COLMAP, nerfstudio captures).
REFINED_POSES_FORMAT = "drnerf-refined-poses/1"


def write_refined_transforms(ds, out_path, refined: np.ndarray) -> None:
    """The refined training poses ``refined`` (n, 4, 4), OpenGL camera-to-world in the world
    frame ``ds`` (a :class:`drnerf.loaders.Dataset`, its training split) was loaded in, written
    to ``out_path``. A Blender-style dataset (``transforms_train.json``): a copy of that file
    with each frame's ``transform_matrix`` replaced (same frames, same ``file_path``). Any
    other capture: ``{"format", "frames": [{"file_path": view name, "transform_matrix"}]}``,
    in the world frame of the capture's own files (LLFF and COLMAP captures are loaded put
    upright, ``ds.world_from_file``; the poses are taken back through its inverse)."""
    from drnerf.io import write_json

    refined = np.asarray(refined, np.float64).reshape(-1, 4, 4)
    path = Path(ds.path) / "transforms_train.json"
    if ds.format == "blender" and path.is_file():
        meta = json.loads(path.read_text())
        frames = meta["frames"]
        if len(frames) != len(refined):
            raise UserError(f"'{path}': {len(frames)} training frames but {len(refined)} poses")
        for frame, c2w in zip(frames, refined):
            frame["transform_matrix"] = c2w.tolist()
        write_json(out_path, meta)
        return
    if len(ds.names) != len(refined):
        raise UserError(f"'{ds.path}': {len(ds.names)} training views but {len(refined)} poses")
    write_json(out_path, {"format": REFINED_POSES_FORMAT, "dataset": str(Path(ds.path).resolve()),
                          "world": "the files' frame of the dataset (OpenGL camera-to-world)",
                          "frames": [{"file_path": n, "transform_matrix": c2w.tolist()}
                                     for n, c2w in zip(ds.names, ds.files_c2w(refined))]})


def frame_key(name) -> str:
    """The name a frame is matched by across files: its ``file_path`` without a leading
    ``./``, folded ``..``/``.`` parts and the image extension (Blender's files give none), so
    ``./images/a.png``, ``images/a.png`` and ``images/a`` are one frame."""
    import posixpath

    key = posixpath.normpath(str(name).replace("\\", "/"))
    stem, ext = posixpath.splitext(key)
    return stem if ext.lower() in (".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff",
                                   ".bmp", ".webp") else key


def frame_poses(path, what: str) -> dict:
    """``{frame_key(file_path): c2w (4, 4)}`` of a transforms-style JSON, UserError (naming
    ``what``) when it cannot be read or holds no frames."""
    path = Path(path)
    try:
        frames = json.loads(path.read_text())["frames"]
        return {frame_key(f["file_path"]): check_pose(f["transform_matrix"], f"{what} '{path}'")
                for f in frames}
    except FileNotFoundError:
        raise UserError(f"{what} '{path}' does not exist") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise UserError(f"{what} '{path}' is not a transforms JSON with frames "
                        f"({type(exc).__name__}: {exc})") from None


def refined_frame_similarity(run_dir, reference) -> Similarity:
    """The :class:`Similarity` that takes the world frame of ``reference`` (a transforms
    JSON of the run's training frames, e.g. the exact poses beside a ``--pose-noise``
    dataset) to the frame of the run's refined poses (``RUN/transforms_train_refined.json``):
    :func:`field_frame` of the two, frames matched by ``file_path`` (:func:`frame_key`; the
    reference may hold more frames, e.g. a capture's whole ``transforms.json``). Both are in
    the world frame of the dataset's files. UserError when the run has no refined poses or
    the reference lacks one of its frames."""
    refined_path = Path(run_dir) / "transforms_train_refined.json"
    if not refined_path.is_file():
        raise UserError(f"run '{run_dir}' has no refined poses (transforms_train_refined.json): "
                        "pose alignment needs a run trained with --pose-refine")
    refined = frame_poses(refined_path, "refined poses")
    ref = frame_poses(reference, "reference poses")
    missing = sorted(set(refined) - set(ref))
    if missing:
        raise UserError(f"reference poses '{reference}' lack {len(missing)} of the run's "
                        f"{len(refined)} training frames (matched by file_path, e.g. "
                        f"{missing[0]!r}): give a file with every training frame")
    names = sorted(refined)
    return field_frame([ref[k] for k in names], [refined[k] for k in names])

