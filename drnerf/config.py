"""Frozen-dataclass configs to and from JSON."""
from __future__ import annotations

import dataclasses
from typing import Mapping

from drnerf.errors import UserError


def dataclass_from_dict(cls, d: Mapping):
    """Inverse of ``dataclasses.asdict`` for a flat config: JSON lists become tuples, and an
    unknown key raises :class:`UserError` naming the class (e.g. a checkpoint from another
    drnerf version or a foreign file)."""
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise UserError(f"{cls.__name__}: unknown keys {sorted(unknown)}")
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
