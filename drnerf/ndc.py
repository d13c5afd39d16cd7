"""Normalised device coordinates (NDC) for forward-facing captures.

The original NeRF paper trains its real forward-facing scenes (the LLFF captures) in NDC: the
space of one reference camera's view frustum, from its near plane out to infinity, mapped
projectively onto a cube. In the reference camera's frame (OpenGL: it looks down -z), with
``a_x = 2 f_x / W``, ``a_y = 2 f_y / H`` and the near plane at depth ``n``, a point p maps to

    π(p) = (-a_x p_x / p_z,  -a_y p_y / p_z,  1 + 2 n / p_z)

so the near plane lands on z' = -1 and infinity on z' = +1, and the image of that camera
fills x', y' in [-1, 1]. Straight lines stay straight: the ray o + t d becomes o' + s d' with
o' = π(o) and d' = π(o + ∞ d) - π(o),

    d' = (-a_x (d_x / d_z - o_x / o_z),  -a_y (d_y / d_z - o_y / o_z),  -2 n / o_z),

and s in [0, 1) covers the ray from o to infinity. Equal steps in z' are equal steps in
disparity 1/depth, so the field and its samples are dense near the cameras and sparse far
away, as the images resolve them. A ray that starts behind the near plane starts where it
crosses it; a ray that does not go forward (d_z >= 0 in the reference frame) never reaches
the frustum, and misses the field.

:class:`NDCWarp` maps rays (Dr.Jit, differentiable) and points (numpy) of the caller's world
into NDC, and depths back; :class:`drnerf.model.Model` applies it after its pose frame, so a
field trained in NDC renders from any camera of the world like any other.
"""
from __future__ import annotations

import math

import numpy as np

from drnerf.errors import UserError

#: Rays whose reference-frame direction has d_z above -MIN_FORWARD do not enter the frustum.
MIN_FORWARD = 1e-4


class NDCWarp:
    """The NDC map of a reference camera (module docstring).

    Args:
        c2w: (4, 4) OpenGL camera-to-world pose of the reference camera (a rotation).
        fx, fy: its focal lengths in pixels; width, height: its image size.
        near: the depth of the near plane (> 0), in front of everything the field holds.
        far: the depth of the farthest content (for the world box of the frustum that
            geometry export and drawings use; rendering reaches infinity).
    """

    def __init__(self, c2w, fx: float, fy: float, width: int, height: int, near: float,
                 far: float):
        self.c2w = np.asarray(c2w, np.float64).reshape(4, 4)
        self.fx, self.fy = float(fx), float(fy)
        self.width, self.height = int(width), int(height)
        self.near, self.far = float(near), float(far)
        R = self.c2w[:3, :3]
        ok = (np.all(np.isfinite(self.c2w)) and np.allclose(R.T @ R, np.eye(3), atol=1e-5)
              and np.linalg.det(R) > 0 and self.fx > 0 and self.fy > 0 and self.width > 0
              and self.height > 0 and 0 < self.near < self.far and math.isfinite(self.far))
        if not ok:
            raise UserError(f"bad NDC warp {self.to_dict()}: need a rotation, focal lengths "
                            "and an image size > 0, and 0 < near < far")
        self.ax = 2.0 * self.fx / self.width
        self.ay = 2.0 * self.fy / self.height

    # ------------------------------------------------------------------ numpy
    def _to_camera(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, np.float64) - self.c2w[:3, 3]) @ self.c2w[:3, :3]

    def points(self, p: np.ndarray) -> np.ndarray:
        """π of world points ``(..., 3)``; points not in front of the near plane map to
        (0, 0, -2), outside the NDC cube."""
        c = self._to_camera(p)
        z = c[..., 2]
        ok = z <= -self.near
        zs = np.where(ok, z, -self.near)
        out = np.stack([-self.ax * c[..., 0] / zs, -self.ay * c[..., 1] / zs,
                        1.0 + 2.0 * self.near / zs], axis=-1)
        return np.where(ok[..., None], out, np.array([0.0, 0.0, -2.0]))

    def directions(self, p: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Unit NDC directions of world directions ``d`` at world points ``p`` (the Jacobian
        of π applied to d, normalised)."""
        c, v = self._to_camera(p), np.asarray(d, np.float64) @ self.c2w[:3, :3]
        z = np.minimum(c[..., 2], -self.near)
        out = np.stack([-self.ax * (v[..., 0] * z - c[..., 0] * v[..., 2]) / z ** 2,
                        -self.ay * (v[..., 1] * z - c[..., 1] * v[..., 2]) / z ** 2,
                        -2.0 * self.near * v[..., 2] / z ** 2], axis=-1)
        return out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-30)

    def inverse_points(self, q: np.ndarray) -> np.ndarray:
        """World points of NDC points ``(..., 3)`` with z' < 1 (π⁻¹)."""
        q = np.asarray(q, np.float64)
        z = 2.0 * self.near / (q[..., 2] - 1.0)
        c = np.stack([-q[..., 0] * z / self.ax, -q[..., 1] * z / self.ay, z], axis=-1)
        return c @ self.c2w[:3, :3].T + self.c2w[:3, 3]

    def ndc_box(self, c2w: np.ndarray, Ks: list, margin: float = 0.05) -> np.ndarray:
        """(2, 3) NDC box holding the frusta of cameras ``c2w`` (n, 4, 4) with intrinsics
        ``Ks``: x', y' over their corner rays from their near-plane crossing to infinity
        (widened by ``margin`` of the extent), z' in [-1, 1]."""
        lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
        for P, K in zip(np.asarray(c2w, np.float64), Ks):
            for px, py in ((0, 0), (K.width, 0), (0, K.height), (K.width, K.height),
                           (0.5 * K.width, 0.5 * K.height)):
                d = P[:3, :3] @ np.array([(px - K.cx) / K.fx, -(py - K.cy) / K.fy, -1.0])
                o, v = self._to_camera(P[:3, 3]), d @ self.c2w[:3, :3]
                if v[2] > -MIN_FORWARD:
                    continue
                t = max(0.0, (-self.near - o[2]) / v[2])
                o = o + t * v
                start = np.array([-self.ax * o[0] / o[2], -self.ay * o[1] / o[2]])
                end = np.array([-self.ax * v[0] / v[2], -self.ay * v[1] / v[2]])
                lo, hi = np.minimum(lo, np.minimum(start, end)), np.maximum(hi,
                                                                           np.maximum(start, end))
        if not np.all(np.isfinite(lo)):
            raise UserError("NDC: no camera looks forward from the reference camera")
        pad = margin * (hi - lo)
        return np.array([[lo[0] - pad[0], lo[1] - pad[1], -1.0],
                         [hi[0] + pad[0], hi[1] + pad[1], 1.0]])

    def world_box(self, box: np.ndarray) -> np.ndarray:
        """(2, 3) axis-aligned world box of the NDC box ``box`` cut at depth :attr:`far`:
        where geometry export and drawings look for the field's content."""
        zf = 1.0 + 2.0 * self.near / -self.far
        zs = (max(box[0, 2], -1.0), min(box[1, 2], zf))
        corners = np.array([[x, y, z] for x in box[:, 0] for y in box[:, 1] for z in zs])
        w = self.inverse_points(corners)
        return np.stack([w.min(axis=0), w.max(axis=0)])

    # ------------------------------------------------------------------ Dr.Jit
    def rays(self, o, d):
        """World rays (``mi.Point3f``, unit ``mi.Vector3f``) → (NDC origin, unit NDC
        direction, valid ``mi.Bool``); differentiable in o and d. Invalid rays (not going
        forward) get an origin outside the NDC cube and a direction away from it."""
        import drjit as dr
        import mitsuba as mi

        R = mi.Matrix3f(self.c2w[:3, :3].T.astype(np.float32))
        oc = R @ (mi.Vector3f(o) - mi.Vector3f(self.c2w[:3, 3].astype(np.float32)))
        dc = R @ mi.Vector3f(d)
        valid = dc.z < -MIN_FORWARD
        dz = dr.select(valid, dc.z, -1.0)
        t = dr.maximum((-self.near - oc.z) / dz, 0.0)
        oz = dr.minimum(oc.z + t * dz, -self.near)
        ox, oy = oc.x + t * dc.x, oc.y + t * dc.y
        o_ndc = mi.Point3f(-self.ax * ox / oz, -self.ay * oy / oz, 1.0 + 2.0 * self.near / oz)
        d_ndc = mi.Vector3f(-self.ax * (dc.x / dz - ox / oz), -self.ay * (dc.y / dz - oy / oz),
                            -2.0 * self.near / oz)
        d_ndc = dr.normalize(d_ndc)
        o_ndc = dr.select(valid, o_ndc, mi.Point3f(0.0, 0.0, -3.0))
        d_ndc = dr.select(valid, d_ndc, mi.Vector3f(0.0, 0.0, -1.0))
        return o_ndc, d_ndc, valid

    def depth(self, o, d, o_ndc, d_ndc, t):
        """Distance along world rays (o, unit d) to the world point of NDC point
        ``o_ndc + t d_ndc``; 0 where t is 0 (no depth)."""
        import drjit as dr
        import mitsuba as mi

        q = mi.Point3f(o_ndc) + mi.Vector3f(d_ndc) * t
        z = 2.0 * self.near / dr.minimum(q.z - 1.0, -1e-7)
        cam = mi.Vector3f(-q.x * z / self.ax, -q.y * z / self.ay, z)
        R = mi.Matrix3f(self.c2w[:3, :3].astype(np.float32))
        p = R @ cam + mi.Vector3f(self.c2w[:3, 3].astype(np.float32))
        return dr.select(t > 0, dr.maximum(dr.dot(p - mi.Vector3f(o), mi.Vector3f(d)), 0.0), 0.0)

    # ------------------------------------------------------------------ record
    def to_dict(self) -> dict:
        return {"type": "ndc", "transform_matrix": self.c2w.tolist(), "fl_x": self.fx,
                "fl_y": self.fy, "w": self.width, "h": self.height, "near": self.near,
                "far": self.far}

    @classmethod
    def from_dict(cls, d) -> "NDCWarp | None":
        """None for None; UserError for anything but an NDC warp's record."""
        if d is None:
            return None
        try:
            if d["type"] != "ndc":
                raise ValueError(f"type {d['type']!r}")
            return cls(d["transform_matrix"], d["fl_x"], d["fl_y"], d["w"], d["h"], d["near"],
                       d["far"])
        except (KeyError, TypeError, ValueError) as exc:
            raise UserError(f"bad NDC warp {d!r} ({exc})") from None
