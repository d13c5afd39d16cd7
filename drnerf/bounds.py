"""Scene bounds: where rays are sampled (near/far planes and/or an axis-aligned box).

Pure numpy (no Dr.Jit), so dataset loaders can describe their scenes without importing any
rendering code; :func:`drnerf.sampling.near_far` turns bounds into per-ray intervals.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drnerf.errors import UserError

#: The box used when neither the run nor the field gives one: the bundled scenes fit in it.
DEFAULT_AABB = ((-1.5, -1.5, -1.5), (1.5, 1.5, 1.5))


def is_box(box) -> bool:
    """Whether ``box`` is ``[[x0, y0, z0], [x1, y1, z1]]`` (6 numbers) with finite min < max."""
    try:
        b = np.asarray(box, np.float64).reshape(2, 3)
    except (TypeError, ValueError):
        return False
    return bool(np.all(np.isfinite(b)) and np.all(b[0] < b[1]))


@dataclass(frozen=True)
class SceneBounds:
    """Fixed planes ``near``/``far`` (Blender: 2, 6) and/or a box ``aabb``.

    With both, the box-clipped segment is intersected with [near, far]. ``aabb``:
    ``((xmin, ymin, zmin), (xmax, ymax, zmax))`` or None.
    """

    near: float | None = None
    far: float | None = None
    aabb: tuple | None = None
    #: All of space, contracted about ``aabb`` (:mod:`drnerf.contraction`): rays run from
    #: ``near`` (default 0) to a far distance standing in for infinity, not only inside the box.
    contract: bool = False

    def __post_init__(self):
        if self.aabb is None and (self.near is None or self.far is None):
            raise UserError("scene bounds: need near and far, or an aabb")
        if self.contract and self.aabb is None:
            raise UserError("scene bounds: a contracted scene needs its box (aabb)")
        if self.aabb is not None:
            if not is_box(self.aabb):
                raise UserError(f"scene bounds: aabb {self.aabb} needs finite min < max")
            box = np.asarray(self.aabb, dtype=np.float64).reshape(2, 3)
            object.__setattr__(self, "aabb", tuple(tuple(float(v) for v in r) for r in box))
        if self.near is not None and self.far is not None and not (0 <= self.near < self.far):
            raise UserError(f"scene bounds: need 0 <= near < far, got {self.near}, {self.far}")

    def to_dict(self) -> dict:
        d = {"near": self.near, "far": self.far,
             "aabb": None if self.aabb is None else [list(r) for r in self.aabb]}
        if self.contract:
            d["contract"] = True
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SceneBounds":
        """Inverse of :meth:`to_dict` (UserError for anything else)."""
        if not isinstance(d, dict):
            raise UserError(f"scene bounds: expected {{near, far, aabb}}, got {d!r}")
        try:
            return cls(d.get("near"), d.get("far"), d.get("aabb"), bool(d.get("contract", False)))
        except (TypeError, ValueError) as exc:
            raise UserError(f"scene bounds: bad values {d}: {exc}") from None


def parse_box(text, default, flag: str = "--box") -> np.ndarray:
    """``'auto'`` (or None) -> ``default`` (2, 3; None stays None); ``'x0,y0,z0,x1,y1,z1'`` ->
    float64 (2, 3).

    UserError naming ``flag`` for a wrong count, a non-number, a non-finite value or
    min >= max on an axis.
    """
    if text is None or str(text).strip().lower() == "auto":
        if default is None:
            return None
        box = np.asarray(default, np.float64).reshape(2, 3)
        where = "the model's scene box"
    else:
        parts = str(text).split(",")
        if len(parts) != 6:
            raise UserError(f"{flag} needs 6 comma-separated numbers x0,y0,z0,x1,y1,z1 (or "
                            f"auto), got {text!r}")
        try:
            box = np.array([float(p) for p in parts], np.float64).reshape(2, 3)
        except ValueError:
            raise UserError(f"{flag} {text!r}: not all numbers") from None
        where = f"{flag} {text}"
    if not np.all(np.isfinite(box)):
        raise UserError(f"{where}: the box is not finite ({box.tolist()})")
    if not np.all(box[1] > box[0]):
        raise UserError(f"{where}: the box is empty (need x0 < x1, y0 < y1, z0 < z1; got "
                        f"min {box[0].tolist()}, max {box[1].tolist()})")
    return box


def box_in_frame(box, m) -> np.ndarray:
    """The axis-aligned box (2, 3) holding ``box`` (2, 3) moved by the 4x4 rigid transform
    ``m``: its 8 corners moved, then their bounds (the box itself when ``m`` only
    translates or turns by quarter turns)."""
    box = np.asarray(box, np.float64).reshape(2, 3)
    m = np.asarray(m, np.float64).reshape(4, 4)
    corners = np.array([[box[i, 0], box[j, 1], box[k, 2]] for i in (0, 1) for j in (0, 1)
                        for k in (0, 1)])
    moved = corners @ m[:3, :3].T + m[:3, 3]
    return np.stack([moved.min(axis=0), moved.max(axis=0)])
