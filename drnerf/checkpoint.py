"""Checkpoints: a run's record (``checkpoint.json``) and its arrays (``checkpoint.npz``), no pickle.

Both files are written atomically (temporary name, then ``os.replace``), the ``.npz`` first;
the JSON records the step stored in the ``.npz`` so a torn pair (a run still being written,
or files from two runs) is detected on load. While a new pair is written the previous
``.npz`` stays as ``checkpoint.prev.npz`` until the new JSON is in place, so a process killed
between the two renames leaves the previous checkpoint whole: its JSON and that ``.npz``,
which loading takes when ``checkpoint.npz`` is missing or of another step.

Array names in the ``.npz`` (format version 2):
    ``field/<param>``                 the field's ``state_arrays()``
    ``sampler/<name>``                the sampler's ``state_arrays()`` (occupancy grid and its
                                      refresh counter)
    ``opt/<param>/m``, ``/v``, ``/t`` Adam first/second moments and step count
    ``poses/omega``, ``poses/rho``    with ``--pose-refine``: the per-image pose corrections,
                                      and ``poses/adam/...`` their Adam moments
    ``__step__``                      the step, for the consistency check

``checkpoint.json`` is one :class:`RunRecord` (see its fields). Version 1 (an untyped dict with
flat copies of the scene bounds, ``estimator`` instead of ``sampler`` and no training-state
block) still loads; a newer or unknown version is refused with one line.
"""
from __future__ import annotations

import dataclasses
import json
import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drnerf.bounds import SceneBounds
from drnerf.errors import UserError

FORMAT = "drnerf-checkpoint"
#: The format version this drnerf writes; it reads every version up to it.
VERSION = 2
NPZ_NAME = "checkpoint.npz"
JSON_NAME = "checkpoint.json"
#: The previous checkpoint's arrays while a new pair is being written.
PREV_NPZ_NAME = "checkpoint.prev.npz"


@dataclass(frozen=True)
class TrainState:
    """Training state that is not an array: with the arrays it makes a resume exact.

    ``elapsed_s``: training seconds so far (the clock of ``--max-time`` and its schedule);
    ``n_rays``: rays of the next step; ``samples_per_ray``: the batch-size controller's running
    average of evaluated samples per ray (None: the run has no controller)."""

    elapsed_s: float = 0.0
    n_rays: int | None = None
    samples_per_ray: float | None = None


@dataclass(frozen=True)
class RunRecord:
    """Everything about a run but its arrays: the one content of ``checkpoint.json``.

    - ``step``: completed optimizer steps (also stored in the ``.npz``).
    - ``field``: the field config (``dataclasses.asdict``, with its registry ``name``).
    - ``sampler``: the sampler's ``to_dict()`` (with its ``type``).
    - ``bounds``: the :class:`drnerf.bounds.SceneBounds` rays are sampled in.
    - ``bg``: the evaluation background (3 floats, the dataset's colour space).
    - ``colorspace``: 'srgb' | 'linear'; ``data``: the dataset folder; ``downscale``;
      ``image_size``: (width, height) of the training images.
    - ``train``: the :class:`drnerf.train.TrainConfig` as a dict (None: not a training run);
      ``train_state``: :class:`TrainState`.
    - ``frame``: None, or (a ``--pose-refine`` run) the similarity from the dataset's world
      frame to the field's (:meth:`drnerf.poses.Similarity.to_dict`).
    - ``environment``: None, or the :class:`drnerf.environment.EnvironmentConfig` (as a
      dict) of the learned environment behind the field (its texture: ``environment/texture``).
    - ``warp``: None, or (a field trained in normalised device coordinates) the
      :meth:`drnerf.ndc.NDCWarp.to_dict` of its reference camera.
    - ``data_frame``: None, or the 4x4 (nested lists) from the world frame of the dataset's
      files to the run's world (LLFF data: drnerf puts the capture upright), so poses and
      geometry of the run map back as ``inverse(data_frame) @ pose``.
    - ``data_views``: None (runs before it), or ``{"count", "sha256"[, "scene"]}`` of the
      training views (:func:`views_fingerprint`), which a resume compares with its dataset's
      (:func:`same_views`).
    """

    step: int
    field: dict
    sampler: dict
    bounds: SceneBounds
    bg: tuple = (1.0, 1.0, 1.0)
    colorspace: str = "srgb"
    data: str | None = None
    downscale: int = 1
    image_size: tuple | None = None
    train: dict | None = None
    train_state: TrainState = TrainState()
    frame: dict | None = None
    environment: dict | None = None
    warp: dict | None = None
    data_frame: list | None = None
    data_views: dict | None = None
    version: int = VERSION

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["bounds"] = self.bounds.to_dict()
        return {"format": FORMAT, **d, "npz": NPZ_NAME}

    @classmethod
    def from_json(cls, d: dict, where) -> "RunRecord":
        """Parse version 1 or 2; UserError for anything else."""
        version = d.get("version")
        if not isinstance(version, int) or version < 1:
            raise UserError(f"checkpoint '{where}' has an unknown format version {version!r}; "
                            f"this drnerf reads versions 1 to {VERSION}")
        if version > VERSION:
            raise UserError(f"checkpoint '{where}' has format version {version}, newer than "
                            f"this drnerf reads (1 to {VERSION}): upgrade drnerf")
        try:
            return _record_v1(d) if version == 1 else _record_v2(d)
        except UserError as exc:
            raise UserError(f"checkpoint '{where}': {exc}") from None
        except (KeyError, TypeError, ValueError) as exc:
            raise UserError(f"checkpoint '{where}' lacks or has a bad {exc}; the file is "
                            "corrupt") from None


def _bg(value) -> tuple:
    if not (isinstance(value, (list, tuple)) and len(value) == 3
            and all(math.isfinite(float(v)) for v in value)):
        raise UserError(f"bad background {value!r}")
    return tuple(float(v) for v in value)


def _of_type(d: dict, key: str, types: tuple, what: str):
    """``d[key]`` (None when absent) when None or of ``types``; UserError naming the key."""
    v = d.get(key)
    if v is not None and (not isinstance(v, types) or isinstance(v, bool)):
        raise UserError(f"'{key}' must be {what}, got {v!r}; the file is corrupt")
    return v


def _check_record_values(d: dict) -> None:
    """UserError for a value of the record that a command would trip over later (a file
    edited by hand, or damaged): each key's type, the colour space, the downscale, the NDC
    warp and the data frame."""
    from drnerf.ndc import NDCWarp

    _of_type(d, "data", (str,), "a folder name")
    for key in ("train", "frame", "environment", "warp", "data_views"):   # train_state: v2
        _of_type(d, key, (dict,), "an object")
    if d.get("colorspace", "srgb") not in ("srgb", "linear"):
        raise UserError(f"'colorspace' must be srgb or linear, got {d.get('colorspace')!r}")
    down = d.get("downscale", 1)
    if isinstance(down, bool) or not isinstance(down, int) or down < 1:
        raise UserError(f"'downscale' must be a whole number >= 1, got {down!r}")
    for key, types in (("elapsed_s", (int, float)), ("n_rays", (int,)),
                       ("samples_per_ray", (int, float))):
        _of_type(d.get("train_state") or {}, key, types, "a number")
    NDCWarp.from_dict(d.get("warp"))
    m = d.get("data_frame")
    if m is not None:
        try:
            ok = np.asarray(m, np.float64).shape == (4, 4) and np.all(np.isfinite(m))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise UserError(f"'data_frame' must be a finite 4x4 matrix, got {m!r}")


def _record(d: dict, sampler: dict, bounds: dict, state: TrainState) -> RunRecord:
    """The RunRecord of the keys every format version spells alike, plus the three it does
    not (sampler, bounds, train state)."""
    _check_record_values(d)
    size = d.get("image_size")
    return RunRecord(step=int(d["step"]), field=dict(d["field"]), sampler=dict(sampler),
                     bounds=SceneBounds.from_dict(bounds), bg=_bg(d.get("bg", (1, 1, 1))),
                     colorspace=str(d.get("colorspace", "srgb")), data=d.get("data"),
                     downscale=int(d.get("downscale", 1)),
                     image_size=None if size is None else tuple(size), train=d.get("train"),
                     train_state=state, frame=d.get("frame"),
                     environment=d.get("environment"), warp=d.get("warp"),
                     data_frame=d.get("data_frame"), data_views=d.get("data_views"),
                     version=VERSION)


def _record_v2(d: dict) -> RunRecord:
    _of_type(d, "train_state", (dict,), "an object")
    names = {f.name for f in dataclasses.fields(TrainState)}
    state = TrainState(**{k: v for k, v in (d.get("train_state") or {}).items() if k in names})
    return _record(d, d["sampler"], d["bounds"], state)


def _record_v1(d: dict) -> RunRecord:
    """Version 1: bounds under 'scene' (or flat), 'estimator', 'elapsed_s' / 'n_rays' at the top."""
    scene = d.get("scene") or {k: d.get(k) for k in ("near", "far", "aabb")}
    sampler = d.get("estimator") or {"type": "stratified", "n_samples": int(d.get("n_samples",
                                                                                  128))}
    state = TrainState(float(d.get("elapsed_s", 0.0)),
                       None if d.get("n_rays") is None else int(d["n_rays"]), None)
    return _record(d, sampler, scene, state)


def views_fingerprint(names, c2w, scene: str | None = None) -> dict:
    """``{"count", "sha256"[, "scene"]}`` of a split's views: the sha256 of their file names
    and their poses (float64, rounded to 1e-9), in order, and ``scene``, the scene a drnerf
    dataset was rendered from (its ``dataset.json``'s sha256 and -D values). The same dataset
    gives the same one wherever its folder lies; one rendered again with other views or from
    another scene does not (:func:`same_views`)."""
    import hashlib

    h = hashlib.sha256()
    for name in names:
        h.update(str(name).encode() + b"\0")
    h.update(np.round(np.asarray(c2w, np.float64), 9).tobytes())
    out = {"count": len(c2w), "sha256": h.hexdigest()}
    return out if scene is None else {**out, "scene": scene}


def same_views(recorded: dict, now: dict) -> bool:
    """Whether two :func:`views_fingerprint` are of one dataset (the scene compared only
    when both record one)."""
    keys = ["count", "sha256"] + (["scene"] if "scene" in recorded and "scene" in now else [])
    return all(recorded.get(k) == now.get(k) for k in keys)


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------

def save_checkpoint(run_dir, record: RunRecord, arrays: dict) -> Path:
    """Write ``run_dir/checkpoint.npz`` (``arrays``, names as in the module docstring) and
    ``run_dir/checkpoint.json`` (``record``) atomically; returns the JSON path."""
    from drnerf.io import atomic_output, write_json

    import os

    run_dir = Path(run_dir)
    arrays = {**arrays, "__step__": np.array([record.step], dtype=np.int64)}
    npz, prev = run_dir / NPZ_NAME, run_dir / PREV_NPZ_NAME
    with atomic_output(npz) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        # the old pair stays whole: checkpoint.json + .prev.npz; after a save cut off before
        # its JSON the .npz is of no JSON (the .prev.npz is the JSON's) and is simply replaced
        if npz.is_file() and _pair_matches(npz, run_dir / JSON_NAME):
            os.replace(npz, prev)
    path = run_dir / JSON_NAME
    write_json(path, record.to_json())
    prev.unlink(missing_ok=True)
    return path


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

@dataclass
class Checkpoint:
    """What :func:`load_checkpoint` read: the record and every array by its ``.npz`` name
    (version-1 ``estimator/`` names are read as ``sampler/``)."""

    record: RunRecord
    arrays: dict
    path: Path

    def arrays_with(self, prefix: str) -> dict:
        """The arrays whose names start with ``prefix``, with the prefix removed."""
        n = len(prefix)
        return {k[n:]: v for k, v in self.arrays.items() if k.startswith(prefix)}


def checkpoint_paths(path) -> tuple:
    """``(json_path, npz_path)`` for a run folder, a ``checkpoint.json`` or a ``.npz`` path."""
    path = Path(path)
    if path.is_dir():
        return path / JSON_NAME, path / NPZ_NAME
    if path.suffix == ".npz":
        return path.with_suffix(".json"), path
    return path, path.with_suffix(".npz")


#: The file in a run folder that a training process holds locked (``drnerf train``).
LOCK_NAME = "train.lock"


def lock_run(run_dir):
    """Lock the run folder for this process (an exclusive ``flock`` on ``RUN/train.lock``, which
    the system releases when the process ends, however it ends), writing its process id there.
    Returns the open file, to keep while training; UserError when another process holds it."""
    import fcntl
    import os

    path = Path(run_dir) / LOCK_NAME
    f = open(path, "a+")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        pid = f.read().strip()
        f.close()
        raise UserError(_locked_message(run_dir, pid)) from None
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


def _locked_message(run_dir, pid: str) -> str:
    return (f"'{run_dir}' is being trained by another process now"
            + (f" (pid {pid})" if pid else "") + ": wait for it to end, or choose another --out")


def run_is_locked(run_dir) -> bool:
    """Whether a training process holds ``run_dir`` (:func:`lock_run`) now."""
    import fcntl

    path = Path(run_dir) / LOCK_NAME
    if not path.is_file():
        return False
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(f, fcntl.LOCK_UN)
    return False


def check_not_locked(run_dir) -> None:
    """UserError (naming the process) when a training process holds ``run_dir`` now: what a
    second ``drnerf train`` into it is told, whatever state the run is in."""
    if run_is_locked(run_dir):
        pid = (Path(run_dir) / LOCK_NAME).read_text().strip()
        raise UserError(_locked_message(run_dir, pid))


def read_record(path) -> RunRecord:
    """The :class:`RunRecord` of a checkpoint (run folder, ``.json`` or ``.npz`` path)."""
    from drnerf.loaders import is_dataset_folder

    json_path, _ = checkpoint_paths(path)
    if not json_path.is_file() and (json_path.parent / "config.json").is_file():
        if run_is_locked(json_path.parent):
            raise UserError(f"run '{path}' has no checkpoint yet: it is being trained now "
                            "(training saves one every --ckpt-every steps and when it stops); "
                            "wait for it")
        raise UserError(f"run '{path}' has no checkpoint: its training stopped before the "
                        "first one, so there is nothing to resume or show; train it again "
                        "(drnerf train DATA --out RUN, without --resume)")
    if not json_path.is_file() and is_dataset_folder(path):
        raise UserError(f"'{path}' is a dataset, not a run: give a run folder, or train one "
                        f"first (drnerf train {path} --out RUN)")
    if not json_path.is_file():
        raise UserError(f"no checkpoint at '{path}': train first ('drnerf train DATA --out "
                        f"RUN') or give a run folder that has {JSON_NAME}")
    try:
        meta = json.loads(json_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"checkpoint '{json_path}' is not valid JSON ({exc}); the file is "
                        "corrupt") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise UserError(f"'{json_path}' is not a drnerf checkpoint (no \"format\": \"{FORMAT}\")")
    return RunRecord.from_json(meta, json_path)


def _pair_matches(npz_path: Path, json_path: Path) -> bool:
    """Whether the ``.npz`` holds the step its JSON records (False when either is unreadable)."""
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            stored = int(np.asarray(z["__step__"]).reshape(-1)[0])
        return stored == int(json.loads(json_path.read_text())["step"])
    except (OSError, ValueError, KeyError, TypeError, zipfile.BadZipFile, EOFError):
        return False


def _npz_arrays(npz_path: Path) -> tuple:
    """(arrays, stored step or None) of an ``.npz``; UserError when it is not one."""
    try:
        with np.load(npz_path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise UserError(f"checkpoint arrays '{npz_path}' are corrupt or not an .npz file "
                        f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    stored = arrays.pop("__step__", None)
    return arrays, None if stored is None else int(np.asarray(stored).reshape(-1)[0])


def _read_arrays(npz_path: Path, step: int) -> dict:
    prev = npz_path.with_name(PREV_NPZ_NAME) if npz_path.name == NPZ_NAME else None
    arrays, stored = _npz_arrays(npz_path) if npz_path.is_file() else (None, None)
    if stored != step and prev is not None and prev.is_file():
        old, old_step = _npz_arrays(prev)     # a pair whose writing was cut off: the last one
        if old_step == step:
            arrays, stored = old, old_step
    if arrays is None:
        raise UserError(f"checkpoint arrays '{npz_path}' are missing (the run folder is "
                        "incomplete)")
    if stored != step:
        raise UserError(f"checkpoint '{npz_path}' does not match its JSON (step {step}); the "
                        "pair was not written together (is the run still writing it?): wait, "
                        "retrain or restore both files")
    for k, v in arrays.items():
        if v.dtype.kind == "f" and not np.all(np.isfinite(v)):
            raise UserError(f"checkpoint '{npz_path}': array {k!r} contains NaN or inf")
    return {("sampler/" + k[10:] if k.startswith("estimator/") else k): v
            for k, v in arrays.items()}


def load_checkpoint(path) -> Checkpoint:
    """Load a checkpoint (run folder, ``checkpoint.json`` or ``checkpoint.npz``).

    Raises :class:`UserError` for a missing, corrupt, foreign, newer or inconsistent one."""
    json_path, npz_path = checkpoint_paths(path)
    record = read_record(path)
    return Checkpoint(record, _read_arrays(npz_path, record.step), json_path)
