"""Checkpoints: a field (+ optimizer moments, estimator state) as ``.npz`` + JSON, no pickle.

A run folder holds ``checkpoint.npz`` (arrays) and ``checkpoint.json`` (everything else).
Both are written atomically (temporary name, then ``os.replace``), the ``.npz`` first; the JSON
records the step stored in the ``.npz`` so a torn pair is detected on load.

Array names in the ``.npz``:
    ``field/<param>``                 the field's ``state_arrays()``
    ``estimator/<name>``              the estimator's ``state_arrays()`` (e.g. occupancy grid)
    ``opt/<param>/m``, ``/v``, ``/t`` Adam first/second moments and step count (resume)
    ``__step__``                      the step, for the consistency check

``checkpoint.json`` (the ``meta`` dict returned by :func:`load_field`), keys:
    format ('drnerf-checkpoint'), version (1), step, field (field config dict with 'name'),
    estimator (``to_dict()`` with 'type'), scene ({near, far, aabb}), and flattened for
    renderers: near, far, aabb (``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` or None),
    n_samples (samples per ray of the estimator), bg (3 floats: the background the dataset
    was evaluated on), colorspace ('srgb' | 'linear'), data (dataset path), plus whatever
    ``extra`` the trainer adds (train config, rng seed, ...).

Use :func:`load_field` (field + meta) or :func:`load_checkpoint` (also the estimator and the
optimizer arrays). Every problem with the files raises :class:`~drnerf.errors.UserError`.
"""
from __future__ import annotations

import dataclasses
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drnerf.errors import UserError

FORMAT = "drnerf-checkpoint"
VERSION = 1
NPZ_NAME = "checkpoint.npz"
JSON_NAME = "checkpoint.json"


# --------------------------------------------------------------------------------------------
# Adam state <-> arrays
# --------------------------------------------------------------------------------------------

def adam_state_arrays(opt) -> dict:
    """``{'<param>/m', '<param>/v': float32, '<param>/t': uint32 [1]}`` of a ``drjit.opt.Adam``."""
    out = {}
    for key, (_, _, _, extra) in opt.state.items():
        t, m, v, _ = extra
        out[f"{key}/m"] = np.asarray(m.numpy(), dtype=np.float32)
        out[f"{key}/v"] = np.asarray(v.numpy(), dtype=np.float32)
        out[f"{key}/t"] = np.asarray(np.atleast_1d(t.numpy()), dtype=np.uint32)
    return out


def load_adam_state(opt, arrays: dict) -> None:
    """Restore moments saved by :func:`adam_state_arrays` into ``opt`` (same keys and shapes).

    Raises :class:`UserError` when a key is missing or a shape differs.
    """
    import drjit as dr

    for key, (value, promoted, lr, extra) in list(opt.state.items()):
        try:
            m, v, t = arrays[f"{key}/m"], arrays[f"{key}/v"], arrays[f"{key}/t"]
        except KeyError:
            raise UserError(f"checkpoint: no optimizer state for {key!r} "
                            "(written by another drnerf version?)") from None
        flat = type(value.array)
        n = dr.width(value.array)
        if m.size != n or v.size != n:
            raise UserError(f"checkpoint: optimizer state of {key!r} has {m.size} values, "
                            f"the parameter has {n}")
        UInt = dr.uint32_array_t(dr.leaf_t(flat))
        new_extra = (dr.opaque(UInt, int(t.reshape(-1)[0])), flat(m.reshape(-1)),
                     flat(v.reshape(-1)), extra[3])
        dr.make_opaque(new_extra[1], new_extra[2])
        opt.state[key] = (value, promoted, lr, new_extra)


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------

def _json_default(obj):
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json(path, obj) -> None:
    """Write ``obj`` as indented JSON atomically (temporary file, then rename)."""
    from drnerf.io import atomic_output

    with atomic_output(path) as tmp:
        Path(tmp).write_text(json.dumps(obj, indent=2, default=_json_default) + "\n")


def save_checkpoint(run_dir, step: int, field, optimizer_state: dict | None = None,
                    extra: dict | None = None, estimator=None) -> Path:
    """Write ``run_dir/checkpoint.npz`` + ``run_dir/checkpoint.json`` atomically.

    Args:
        run_dir: the run folder (must exist).
        step: number of completed optimizer steps.
        field: any :class:`drnerf.field.Field`.
        optimizer_state: arrays from :func:`adam_state_arrays` (or None).
        extra: JSON-able dict merged into the meta (e.g. near, far, aabb, bg, colorspace, data,
            train config). Keys ``format``, ``version``, ``step``, ``field`` are reserved.
        estimator: the ray estimator (its ``to_dict()`` and ``state_arrays()`` are stored).
    Returns:
        The path of the JSON file.
    """
    from drnerf.io import atomic_output

    run_dir = Path(run_dir)
    arrays = {f"field/{k}": v for k, v in field.state_arrays().items()}
    for k, v in (optimizer_state or {}).items():
        arrays[f"opt/{k}"] = v
    if estimator is not None:
        arrays.update({f"estimator/{k}": v for k, v in estimator.state_arrays().items()})
    arrays["__step__"] = np.array([step], dtype=np.int64)
    with atomic_output(run_dir / NPZ_NAME) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    meta = dict(extra or {})
    meta.update(format=FORMAT, version=VERSION, step=int(step), npz=NPZ_NAME,
                field=dataclasses.asdict(field.config))
    if estimator is not None:
        meta["estimator"] = estimator.to_dict()
        meta["n_samples"] = int(estimator.samples_per_ray)
    path = run_dir / JSON_NAME
    write_json(path, meta)
    return path


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

@dataclass
class Checkpoint:
    """Everything :func:`load_checkpoint` read: the field, its estimator, the meta dict, and the
    optimizer arrays (``'<param>/m'`` ...; empty if none were saved)."""

    field: object
    estimator: object
    meta: dict
    optimizer_state: dict
    path: Path


def checkpoint_paths(path) -> tuple:
    """``(json_path, npz_path)`` for a run folder, a ``checkpoint.json`` or a ``.npz`` path."""
    path = Path(path)
    if path.is_dir():
        return path / JSON_NAME, path / NPZ_NAME
    if path.suffix == ".npz":
        return path.with_suffix(".json"), path
    return path, path.with_suffix(".npz")


def _read_meta(json_path: Path, given) -> dict:
    if not json_path.is_file():
        raise UserError(f"no checkpoint at '{given}': train first ('drnerf train DATA --out "
                        f"RUN') or give a run folder that has {JSON_NAME}")
    try:
        meta = json.loads(json_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"checkpoint '{json_path}' is not valid JSON ({exc}); the file is "
                        "corrupt") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise UserError(f"'{json_path}' is not a drnerf checkpoint (no \"format\": \"{FORMAT}\")")
    if meta.get("version") != VERSION:
        raise UserError(f"checkpoint '{json_path}' has version {meta.get('version')!r}; this "
                        f"drnerf reads version {VERSION}")
    return meta


def _read_arrays(npz_path: Path, step: int) -> dict:
    if not npz_path.is_file():
        raise UserError(f"checkpoint arrays '{npz_path}' are missing (the run folder is "
                        "incomplete)")
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise UserError(f"checkpoint arrays '{npz_path}' are corrupt or not an .npz file "
                        f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    stored = arrays.pop("__step__", None)
    if stored is None or int(np.asarray(stored).reshape(-1)[0]) != step:
        raise UserError(f"checkpoint '{npz_path}' does not match its JSON (step {step}); the "
                        "pair was not written together: retrain or restore both files")
    for k, v in arrays.items():
        if v.dtype.kind == "f" and not np.all(np.isfinite(v)):
            raise UserError(f"checkpoint '{npz_path}': array {k!r} contains NaN or inf")
    return arrays


def _split(arrays: dict, prefix: str) -> dict:
    n = len(prefix)
    return {k[n:]: v for k, v in arrays.items() if k.startswith(prefix)}


def load_checkpoint(path) -> Checkpoint:
    """Load a checkpoint (run folder, ``checkpoint.json`` or ``checkpoint.npz``).

    Raises :class:`UserError` for a missing, corrupt, foreign or inconsistent checkpoint.
    """
    from drnerf.field import field_from_state
    from drnerf.render_image import StratifiedEstimator, estimator_from_dict

    json_path, npz_path = checkpoint_paths(path)
    meta = _read_meta(json_path, path)
    try:
        step = int(meta["step"])
    except (KeyError, TypeError, ValueError):
        raise UserError(f"checkpoint '{json_path}' has no valid 'step'") from None
    arrays = _read_arrays(npz_path, step)
    field = field_from_state(meta.get("field"), _split(arrays, "field/"))
    est_cfg = meta.get("estimator")
    estimator = (estimator_from_dict(est_cfg) if est_cfg is not None
                 else StratifiedEstimator(int(meta.get("n_samples", 128))))
    estimator.load_state(_split(arrays, "estimator/"))
    return Checkpoint(field, estimator, meta, _split(arrays, "opt/"), json_path)


def load_field(path) -> tuple:
    """``(field, meta)`` from a checkpoint (run folder, ``.json`` or ``.npz`` path).

    ``meta`` is the JSON dict described in the module docstring; for rendering use
    ``meta['near'], meta['far'], meta['aabb'], meta['bg'], meta['n_samples']`` or, to sample
    exactly as in training (hierarchical / occupancy), :func:`load_checkpoint` ``.estimator``
    with :func:`drnerf.render_image.render_image`.
    """
    ckpt = load_checkpoint(path)
    return ckpt.field, ckpt.meta


def scene_from_meta(meta: dict):
    """The :class:`drnerf.render_image.SceneBounds` stored in a checkpoint's meta."""
    from drnerf.render_image import SceneBounds

    scene = meta.get("scene") or {k: meta.get(k) for k in ("near", "far", "aabb")}
    try:
        return SceneBounds.from_dict(scene)
    except (TypeError, ValueError) as exc:
        raise UserError(f"checkpoint: bad scene bounds {scene}: {exc}") from None


def bg_from_meta(meta: dict) -> tuple:
    """The evaluation background (3 floats) stored in a checkpoint's meta (white if absent)."""
    bg = meta.get("bg", (1.0, 1.0, 1.0))
    if not (isinstance(bg, (list, tuple)) and len(bg) == 3 and all(math.isfinite(float(v)) for v in bg)):
        raise UserError(f"checkpoint: bad background {bg!r}")
    return tuple(float(v) for v in bg)
