"""Frozen-dataclass configs to and from JSON."""
from __future__ import annotations

import dataclasses
from typing import Mapping

from drnerf.errors import UserError


def check_config(checks, where: str) -> None:
    """Raise :class:`UserError` ``'<where>: <message>'`` for the first ``(ok, message)`` of
    ``checks`` that is not ok (the validation of every config dataclass)."""
    for ok, msg in checks:
        if not ok:
            raise UserError(f"{where}: {msg}")


def dataclass_from_dict(cls, d: Mapping):
    """Inverse of ``dataclasses.asdict`` for a flat config: JSON lists become tuples, and an
    unknown key raises :class:`UserError` naming the class (e.g. a checkpoint from another
    drnerf version or a foreign file)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise UserError(f"{cls.__name__}: unknown keys {sorted(unknown)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


#: Named backgrounds: (r, g, b) in the dataset's colour space; ``none`` keeps colour
#: premultiplied (no compositing).
BACKGROUNDS = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0), "none": None}


#: Largest ``--supersample`` (rays per pixel side) the commands accept.
MAX_SUPERSAMPLE = 16


def check_supersample(value: int, where: str = "--supersample") -> int:
    """``value`` if it is 1..:data:`MAX_SUPERSAMPLE` rays per pixel side, else UserError."""
    if not 1 <= value <= MAX_SUPERSAMPLE:
        raise UserError(f"{where} must be 1..{MAX_SUPERSAMPLE} rays per pixel side, got {value}")
    return value


def parse_background(value, where: str = "background"):
    """A background given as a name (:data:`BACKGROUNDS`), one number or 3 numbers (or their
    text, ``'0.5'`` / ``'1,0,0'``) -> (r, g, b) floats, or None for ``'none'`` / None. Anything else raises :class:`UserError`.

    >>> parse_background('white'), parse_background(0.5), parse_background([1, 0, 0])
    ((1.0, 1.0, 1.0), (0.5, 0.5, 0.5), (1.0, 0.0, 0.0))
    """
    import math

    if value is None:
        return None
    if isinstance(value, str):
        if value.strip().lower() in BACKGROUNDS:
            return BACKGROUNDS[value.strip().lower()]
        try:
            parts = [float(t) for t in value.split(",")]
        except ValueError:
            raise UserError(f"{where} {value!r} is not one of {', '.join(BACKGROUNDS)} "
                            "(or give a number or R,G,B)") from None
        value = parts[0] if len(parts) == 1 else parts
    try:
        rgb = (float(value),) * 3 if isinstance(value, (int, float)) else \
            tuple(float(v) for v in value)
    except (TypeError, ValueError):
        raise UserError(f"{where} {value!r}: give a name, a number or 3 numbers") from None
    if len(rgb) != 3 or not all(math.isfinite(v) for v in rgb):
        raise UserError(f"{where} must be 3 finite numbers, got {value!r}")
    return rgb


def eval_background(train_bg: str) -> tuple:
    """The constant background a run trained on ``train_bg`` is evaluated on (random -> white)."""
    if train_bg not in ("white", "black", "random"):
        raise UserError(f"background {train_bg!r}: choose white, black or random")
    return BACKGROUNDS["black"] if train_bg == "black" else BACKGROUNDS["white"]
