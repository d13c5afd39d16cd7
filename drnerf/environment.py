"""A learned environment behind the field: radiance at infinity, by ray direction.

A ray that leaves the scene box without turning opaque sees what lies beyond it. When the
training images have no transparent background (a visible environment map, a photo), that is
a colour per direction, so the model renders

    C(r) = Σ_i w_i c_i + (1 - Σ_i w_i) E(d)

with E a lat-long texture of ``width`` x ``height`` RGB texels (the model's colour space),
trained with the field. Direction d (unit, world frame) in the map's frame (e1, e2, up) has
polar angle θ = acos(d·up) and azimuth φ = atan2(d·e2, d·e1); texel (i, j) holds the
direction at u = (i + ½) / width, v = (j + ½) / height with φ = 2π (u - ½), θ = π v. The
lookup is bilinear, wrapping in u and clamped in v; it is differentiable in the texels and in
d. The rendered opacity is then 1 everywhere (the environment covers every direction).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from drnerf.errors import UserError

#: The parameter's name (in the optimizer and, under ``environment/``, in checkpoints).
PARAM = "environment.texture"


@dataclasses.dataclass(frozen=True)
class EnvironmentConfig:
    """Texture size and the map's up axis (world; the poles lie along it)."""

    width: int = 128
    height: int = 64
    up: tuple = (0.0, 0.0, 1.0)

    def __post_init__(self):
        up = np.asarray(self.up, np.float64).reshape(-1)
        if not (int(self.width) >= 2 and int(self.height) >= 2):
            raise UserError(f"environment map: width and height must be >= 2, got "
                            f"{self.width}x{self.height}")
        if up.shape != (3,) or not np.all(np.isfinite(up)) or np.linalg.norm(up) == 0:
            raise UserError(f"environment map: up must be a non-zero 3-vector, got {self.up!r}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "up", tuple(float(v) for v in up / np.linalg.norm(up)))

    def basis(self) -> np.ndarray:
        """(3, 3) float64 rows e1, e2, up: a right-handed orthonormal frame about ``up``."""
        up = np.asarray(self.up)
        helper = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = helper - (helper @ up) * up
        e1 /= np.linalg.norm(e1)
        return np.stack([e1, np.cross(up, e1), up])


class EnvironmentMap:
    """The texture (``params``: ``{PARAM: mi.TensorXf[height * width * 3]}``, row j, column
    i, channel c at (j width + i) 3 + c) and its lookup."""

    def __init__(self, config: EnvironmentConfig = EnvironmentConfig(), texture=None):
        import mitsuba as mi

        self.config = config
        n = config.width * config.height * 3
        values = np.full(n, 0.5, np.float32) if texture is None else \
            np.asarray(texture, np.float32).reshape(-1)
        if values.size != n:
            raise UserError(f"environment map: the texture has {values.size} values, its "
                            f"{config.width}x{config.height} RGB size needs {n}")
        self._params = {PARAM: mi.TensorXf(values)}

    @property
    def params(self) -> dict:
        return dict(self._params)

    def load_params(self, params) -> None:
        """Take the texture from a dict or an optimizer (other keys are ignored)."""
        import mitsuba as mi

        if PARAM in params:
            v = params[PARAM]
            self._params[PARAM] = v if isinstance(v, mi.TensorXf) else mi.TensorXf(v)

    def state_arrays(self) -> dict:
        return {"texture": np.asarray(self._params[PARAM].numpy(), np.float32)}

    def to_dict(self) -> dict:
        return dataclasses.asdict(self.config)

    @classmethod
    def from_state(cls, d: dict, arrays: dict) -> "EnvironmentMap":
        try:
            cfg = EnvironmentConfig(int(d["width"]), int(d["height"]), tuple(d["up"]))
        except (KeyError, TypeError, ValueError):
            raise UserError("the environment map record needs width, height and up") from None
        if "texture" not in arrays:
            raise UserError("the checkpoint has no environment/texture array")
        return cls(cfg, arrays["texture"])

    def lookup(self, d):
        """E(d): ``mi.Color3f`` of unit directions ``d: mi.Vector3f`` (see the module)."""
        import drjit as dr
        import mitsuba as mi

        W, H = self.config.width, self.config.height
        b = self.config.basis()
        x = d.x * float(b[0, 0]) + d.y * float(b[0, 1]) + d.z * float(b[0, 2])
        y = d.x * float(b[1, 0]) + d.y * float(b[1, 1]) + d.z * float(b[1, 2])
        z = d.x * float(b[2, 0]) + d.y * float(b[2, 1]) + d.z * float(b[2, 2])
        theta = dr.acos(dr.clip(z, -1.0, 1.0))
        phi = dr.atan2(y, x)
        u = (phi * (0.5 / math.pi) + 0.5) * W - 0.5          # texel-centre coordinates
        v = theta * (H / math.pi) - 0.5
        v = dr.clip(v, 0.0, H - 1.0)
        i0f, j0f = dr.floor(u), dr.floor(v)
        fu, fv = u - i0f, v - j0f
        i0 = mi.Int32(i0f)
        j0 = mi.Int32(j0f)
        i0 = dr.select(i0 < 0, i0 + W, i0)
        i1 = dr.select(i0 + 1 >= W, i0 + 1 - W, i0 + 1)
        j1 = dr.minimum(j0 + 1, H - 1)
        tex = self._params[PARAM].array
        out = []
        for c in range(3):
            def texel(i, j):
                return dr.gather(mi.Float, tex, mi.UInt32((j * W + i) * 3 + c))
            top = dr.lerp(texel(i0, j0), texel(i1, j0), fu)
            bottom = dr.lerp(texel(i0, j1), texel(i1, j1), fu)
            out.append(dr.lerp(top, bottom, fv))
        return mi.Color3f(*out)


def texture_size(n_pixels: int, per_texel: int = 16, largest: int = 64) -> tuple:
    """(width, height) = (2 h, h) of the environment texture for ``n_pixels`` training
    pixels: h = sqrt(n_pixels / (2 per_texel)), within [8, largest], so that there are at
    least ``per_texel`` pixels per texel and every texel is seen (a texel no ray sees keeps
    its start value). Examples: 100 views of 100x100 give 128x64; 12 of 24x18, 24x12."""
    h = int(math.sqrt(max(0, int(n_pixels)) / (2.0 * per_texel)))
    h = max(8, min(int(largest), h))
    return 2 * h, h


def opaque_backdrop(images: np.ndarray, tol: float = 0.02, share: float = 0.5) -> str | None:
    """'white' or 'black' when the images are opaque (:func:`opaque_images`) and at least
    ``share`` of their border pixels are within ``tol`` of that colour in every channel: a
    scene composited onto a plain backdrop, whose exact model is that constant background
    (no environment needed); else None. The object may cross the border (lego on white at
    100x100: 89 % of the border is white; the studio environment of ``community.xml``:
    0.5 %)."""
    if not opaque_images(images):
        return None
    rgb = np.asarray(images)[..., :3]
    border = np.concatenate([rgb[:, 0], rgb[:, -1], rgb[:, :, 0], rgb[:, :, -1]], axis=1)
    for name, value in (("white", 1.0), ("black", 0.0)):
        if np.mean(np.all(np.abs(border - value) <= tol, axis=-1)) >= share:
            return name
    return None


def opaque_images(images: np.ndarray, threshold: float = 0.999) -> bool:
    """Whether every pixel of ``images`` (float ``[n, H, W, 4]``, straight alpha) is opaque:
    the images have no transparent background to learn, so an environment must stand behind
    the field."""
    return bool(np.min(images[..., 3]) >= threshold)
