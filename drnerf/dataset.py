"""Ground-truth NeRF datasets rendered by Mitsuba (the ``drnerf dataset`` command's library).

Layout written under the output folder (NeRF-synthetic / Blender, readable by every NeRF tool)::

    transforms_train.json  transforms_val.json  transforms_test.json   (written last, atomically)
    train/r_0.png  train/r_0.exr  ...  val/r_*.{png,exr}  test/r_*.{png,exr}
    dataset.json           (scene file, its sha256, spp, seed, resolution, versions; written last)
    .drnerf-settings.json  (the settings of a run in progress: a resumed run must match them)

* ``transforms_*.json``: ``camera_angle_x`` (radians) and ``frames``, each with ``file_path``
  ``./<split>/r_<k>`` (no extension) and a 4x4 OpenGL camera-to-world ``transform_matrix``;
  also ``near``/``far`` (radius -/+ the scene's extent from the origin, + 0.05).
* PNG: 8-bit sRGB RGBA, **straight** alpha (Mitsuba's premultiplied film is unpremultiplied:
  ``rgb_png = srgb(rgb / a)``), transparent background.
* EXR: linear, **premultiplied** RGBA (``R G B A``, half), depth ``Z`` (float32: half would
  round a depth of 4 by up to 2e-3) = distance from the camera centre along the unit ray
  through the pixel centre, **0 where the ray hits nothing**, and world-space shading normals
  ``N.X N.Y N.Z`` (half, 0 where no hit). Depth and normals come from a separate pass at the
  pixel centre (aov integrator, box filter, one non-jittered sample) so they are exact, not
  blended at silhouettes; colour is the box-filtered pixel average at ``spp`` samples.

Cameras: train and val views look at the origin from uniformly random directions on the upper
hemisphere (or the full sphere) at ``radius``; test views orbit at a fixed elevation. All come
from ``seed``; view ``g`` (counted over train, val, test in order) is rendered with Mitsuba seed
``seed * 100003 + g``, so shards and resumed runs produce identical files.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import tempfile
from pathlib import Path

import numpy as np

from drnerf.camera import (Intrinsics, gl_to_mitsuba, mitsuba_sensor_dict, orbit_poses,
                           spherical_pose)
from drnerf.io import write_json
from drnerf.errors import UserError

SPLITS = ("train", "val", "test")
SETTINGS_FILE = ".drnerf-settings.json"
#: The Blender lego scene's horizontal field of view (0.6911 rad).
DEFAULT_FOV_X_DEG = math.degrees(0.6911112070083618)


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Everything that determines a dataset (validated on construction; UserError if bad)."""

    scene: str                      #: Mitsuba XML scene file
    out: str                        #: output folder
    n_train: int = 100              #: random views for training
    n_val: int = 10                 #: random views for validation
    n_test: int = 60                #: orbit views for testing
    width: int = 200                #: image width in pixels
    height: int = 200               #: image height in pixels
    spp: int = 256                  #: samples per pixel of the colour pass
    fov_x_deg: float = DEFAULT_FOV_X_DEG  #: horizontal field of view in degrees
    radius: float = 4.0             #: camera distance from the origin
    sphere: bool = False            #: random views on the full sphere instead of the upper hemisphere
    seed: int = 0                   #: seeds the cameras and Mitsuba's samplers
    test_elevation_deg: float = 30.0  #: elevation of the test orbit
    max_depth: int = 8              #: path length of the path tracer
    shard_index: int = 0            #: render views g with g % shard_count == shard_index
    shard_count: int = 1

    def __post_init__(self):
        for name in ("n_train", "n_val", "n_test", "width", "height", "spp", "max_depth",
                     "shard_count"):
            v = getattr(self, name)
            if int(v) != v or v <= 0:
                raise UserError(f"{_flag(name)} must be a positive integer, got {v}")
        if not 0 < self.fov_x_deg < 180:
            raise UserError(f"--fov-x must be between 0 and 180 degrees, got {self.fov_x_deg}")
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise UserError(f"--radius must be positive, got {self.radius}")
        if not -90 <= self.test_elevation_deg <= 90:
            raise UserError(f"--test-elevation must be in [-90, 90] degrees, got "
                            f"{self.test_elevation_deg}")
        if not 0 <= self.seed < 2**32:
            raise UserError(f"--seed must be in [0, 2^32), got {self.seed}")
        if not 0 <= self.shard_index < self.shard_count:
            raise UserError(f"--shard I/N needs 0 <= I < N, got {self.shard_index}/{self.shard_count}")

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_camera_angle_x(math.radians(self.fov_x_deg), self.width, self.height)

    def settings(self) -> dict:
        """What must match for a resumed run to continue this dataset (not out, not shard)."""
        d = dataclasses.asdict(self)
        for k in ("out", "shard_index", "shard_count", "scene"):
            d.pop(k)
        d["scene_sha256"] = file_sha256(self.scene)
        return d


def _flag(field: str) -> str:
    return {"n_train": "--train", "n_val": "--val", "n_test": "--test", "max_depth": "--max-depth",
            "shard_count": "--shard N", "width": "--width/--res", "height": "--height/--res"
            }.get(field, "--" + field.replace("_", "-"))


def parse_shard(text: str) -> tuple[int, int]:
    """``'I/N'`` -> (I, N), I counted from 0 (``--shard 0/4`` ... ``--shard 3/4``)."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text or "")
    if not m:
        raise UserError(f"--shard must look like I/N (e.g. 0/4), got {text!r}")
    i, n = int(m.group(1)), int(m.group(2))
    if n <= 0 or i >= n:
        raise UserError(f"--shard I/N needs N > 0 and 0 <= I < N (I counts from 0), got {text!r}")
    return i, n


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# Cameras
# ---------------------------------------------------------------------------------------------

def random_view_poses(n: int, radius: float, sphere: bool, rng: np.random.Generator) -> np.ndarray:
    """``n`` look-at poses (n, 4, 4) at directions uniform over the upper hemisphere or sphere.

    Uniform on the sphere means z = sin(elevation) uniform in [0, 1] (hemisphere) or [-1, 1],
    azimuth uniform in [0, 360).
    """
    z = rng.uniform(-1.0 if sphere else 0.0, 1.0, n)
    azimuth = rng.uniform(0.0, 360.0, n)
    return spherical_pose(azimuth, np.degrees(np.arcsin(z)), radius)


def camera_poses(cfg: DatasetConfig) -> dict:
    """{'train': (n_train, 4, 4), 'val': ..., 'test': ...} OpenGL c2w, all from cfg.seed."""
    train_seq, val_seq = np.random.SeedSequence(cfg.seed).spawn(2)
    return {
        "train": random_view_poses(cfg.n_train, cfg.radius, cfg.sphere, np.random.default_rng(train_seq)),
        "val": random_view_poses(cfg.n_val, cfg.radius, cfg.sphere, np.random.default_rng(val_seq)),
        "test": orbit_poses(cfg.n_test, cfg.test_elevation_deg, cfg.radius),
    }


def view_list(poses: dict) -> list:
    """[(split, k, c2w, g)] over all splits; g is the global view index (train, val, test)."""
    views, g = [], 0
    for split in SPLITS:
        for k, c2w in enumerate(poses[split]):
            views.append((split, k, c2w, g))
            g += 1
    return views


def view_seed(seed: int, g: int) -> int:
    return (seed * 100003 + g) % 2**32


def near_far(radius: float, lo: np.ndarray, hi: np.ndarray, margin: float = 0.05) -> tuple:
    """Depth bounds for cameras at ``radius`` looking at the origin, scene box [lo, hi]:
    ``radius -/+ (e + margin)`` with e the largest distance of a box corner from the origin
    (near at least 0.01)."""
    e = float(np.linalg.norm(np.maximum(np.abs(lo), np.abs(hi)))) + margin
    return max(0.01, radius - e), radius + e


def transforms_dict(poses: np.ndarray, split: str, K: Intrinsics, near: float | None = None,
                    far: float | None = None) -> dict:
    """The Blender ``transforms_<split>.json`` content for poses (n, 4, 4).

    ``near``/``far`` (optional extra keys, ignored by tools that do not know them) bound the
    depth of every ray that hits the scene."""
    bounds = {} if near is None else {"near": near, "far": far}
    return {"camera_angle_x": K.camera_angle_x, **bounds,
            "frames": [{"file_path": f"./{split}/r_{k}", "transform_matrix": c2w.tolist()}
                       for k, c2w in enumerate(poses)]}


# ---------------------------------------------------------------------------------------------
# Scene loading
# ---------------------------------------------------------------------------------------------

def _one_line(message: str, limit: int = 240) -> str:
    """Mitsuba's exception text on one line, without '[file.cpp:123]' tags, at most ``limit``."""
    text = re.sub(r"\[[\w./-]+\.cpp:\d+\]\s*", "", str(message))
    text = " ".join(text.split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def load_scene(path):
    """Load a Mitsuba XML scene; UserError if missing, unparsable or without shapes."""
    import mitsuba as mi

    path = Path(path)
    if not path.exists():
        raise UserError(f"scene file '{path}' does not exist")
    if not path.is_file():
        raise UserError(f"scene '{path}' is not a file (give a Mitsuba XML scene)")
    try:
        scene = mi.load_file(str(path))
    except Exception as exc:  # Mitsuba raises RuntimeError with a multi-line parser message
        raise UserError(f"Mitsuba cannot load scene '{path}': {_one_line(exc)}") from None
    if len(scene.shapes()) == 0:
        raise UserError(f"scene '{path}' has no shapes: nothing to render (add a <shape>)")
    return scene


# ---------------------------------------------------------------------------------------------
# Rendering one view
# ---------------------------------------------------------------------------------------------

class ViewRenderer:
    """Renders colour (spp samples) and exact depth/normals (one centred sample) for one K.

    The two sensors are built once and re-posed through ``mi.traverse`` so every view reuses
    the same compiled kernels.
    """

    NEAR_CLIP = 0.01

    def __init__(self, scene, K: Intrinsics, spp: int, max_depth: int):
        import mitsuba as mi

        self.scene, self.K, self.spp = scene, K, spp
        film = {"pixel_format": "rgba"}
        self.colour_sensor = mi.load_dict(mitsuba_sensor_dict(
            np.eye(4), K, spp, film, near_clip=self.NEAR_CLIP))
        depth_dict = mitsuba_sensor_dict(np.eye(4), K, 1, film, near_clip=self.NEAR_CLIP,
                                         sampler="stratified")
        depth_dict["sampler"]["jitter"] = False  # the one sample sits at the pixel centre
        self.depth_sensor = mi.load_dict(depth_dict)
        self.path = mi.load_dict({"type": "path", "max_depth": max_depth, "hide_emitters": True})
        self.aov = mi.load_dict({"type": "aov", "aovs": "dd:depth,nn:sh_normal"})
        # depth AOV starts at the near plane: add back near_clip / cos(theta) = near |(u, v, 1)|
        i, j = np.meshgrid(np.arange(K.width) + 0.5, np.arange(K.height) + 0.5)
        self.near_offset = self.NEAR_CLIP * np.sqrt(
            ((i - K.cx) / K.fx) ** 2 + ((j - K.cy) / K.fy) ** 2 + 1.0)

    def _pose(self, sensor, c2w_gl):
        import mitsuba as mi

        params = mi.traverse(sensor)
        params["to_world"] = mi.Transform4f(gl_to_mitsuba(c2w_gl).tolist())
        params.update()

    def render(self, c2w_gl: np.ndarray, seed: int) -> dict:
        """{'rgba': [H, W, 4] premultiplied linear, 'depth': [H, W], 'normals': [H, W, 3]}."""
        import mitsuba as mi

        self._pose(self.colour_sensor, c2w_gl)
        self._pose(self.depth_sensor, c2w_gl)
        rgba = np.array(mi.render(self.scene, sensor=self.colour_sensor, integrator=self.path,
                                  spp=self.spp, seed=seed), dtype=np.float32)
        aov = np.array(mi.render(self.scene, sensor=self.depth_sensor, integrator=self.aov,
                                 spp=1, seed=seed), dtype=np.float64)
        t = aov[..., 0]
        hit = t > 0
        depth = np.where(hit, t + self.near_offset, 0.0).astype(np.float32)
        normals = np.where(hit[..., None], aov[..., 1:4], 0.0).astype(np.float32)
        return {"rgba": rgba, "depth": depth, "normals": normals}


def straight_alpha_srgb(rgba: np.ndarray) -> np.ndarray:
    """[H, W, 4] premultiplied linear -> [H, W, 4] sRGB with straight alpha, in [0, 1].

    rgb_straight = rgb / a where a > 0 (0 elsewhere), clipped to [0, 1], sRGB-encoded.
    """
    from drnerf.io import linear_to_srgb

    a = np.clip(rgba[..., 3:4], 0.0, 1.0)
    rgb = np.where(a > 0, rgba[..., :3] / np.maximum(a, 1e-12), 0.0)
    return np.concatenate([linear_to_srgb(np.clip(rgb, 0.0, 1.0)), a], axis=-1)


def write_view_exr(path, rgba: np.ndarray, depth: np.ndarray, normals: np.ndarray) -> None:
    """EXR with half R G B A (premultiplied), float32 Z (depth), half N.X N.Y N.Z. Atomic."""
    import OpenEXR

    from drnerf.io import atomic_output

    ch = {c: rgba[..., k].astype(np.float16) for k, c in enumerate("RGBA")}
    ch["Z"] = np.ascontiguousarray(depth, dtype=np.float32)
    ch.update({f"N.{c}": normals[..., k].astype(np.float16) for k, c in enumerate("XYZ")})
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_output(path) as tmp:
        with OpenEXR.File(header, {k: np.ascontiguousarray(v) for k, v in ch.items()}) as f:
            f.write(str(tmp))


def view_paths(out: Path, split: str, k: int) -> tuple[Path, Path]:
    return out / split / f"r_{k}.exr", out / split / f"r_{k}.png"


def view_complete(out: Path, split: str, k: int) -> bool:
    """Both files exist (each is written atomically, the PNG last)."""
    return all(p.is_file() for p in view_paths(out, split, k))


def write_view(out: Path, split: str, k: int, result: dict) -> None:
    from drnerf.io import write_png

    exr, png = view_paths(out, split, k)
    write_view_exr(exr, result["rgba"], result["depth"], result["normals"])
    write_png(png, straight_alpha_srgb(result["rgba"]))


# ---------------------------------------------------------------------------------------------
# The whole dataset
# ---------------------------------------------------------------------------------------------

_TEMP_VIEW_FILE = re.compile(r"^\.r_(\d+)\..*\.tmp\.(exr|png)$")


def remove_stale_temp_files(out: Path) -> None:
    """Delete temp files a killed run left behind (``.r_<k>.*.tmp.exr``), for complete views
    only: an incomplete view's temp file may belong to a shard still writing it."""
    import contextlib

    for split in SPLITS:
        for f in (out / split).glob(".r_*.tmp.*"):
            m = _TEMP_VIEW_FILE.match(f.name)
            if m and view_complete(out, split, int(m.group(1))):
                with contextlib.suppress(FileNotFoundError):
                    f.unlink()


def prepare_out_folder(out: Path) -> None:
    """Create ``out`` and its split folders; UserError if that or writing a file fails."""
    try:
        for split in SPLITS:
            (out / split).mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".drnerf-write-test.", dir=out)
        os.close(fd)
        os.remove(probe)
    except OSError as exc:
        raise UserError(f"cannot write to output folder '{out}': {exc.strerror or exc} "
                        "(choose another --out)") from None


def check_settings(out: Path, settings: dict) -> None:
    """Record the settings of this run, or refuse to mix with a run that used other ones."""
    path = out / SETTINGS_FILE
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError):
            old = None
        if old != settings:
            diff = sorted(k for k in settings if not old or old.get(k) != settings[k])
            raise UserError(f"'{out}' holds a dataset rendered with other settings "
                            f"({', '.join(diff) or 'unreadable settings'} differ): use another "
                            "--out or delete that folder")
    else:
        write_json(path, settings)


def scene_box(scene) -> tuple[np.ndarray, np.ndarray]:
    bbox = scene.bbox()
    return np.array(bbox.min, dtype=np.float64), np.array(bbox.max, dtype=np.float64)


def dataset_metadata(cfg: DatasetConfig, scene) -> dict:
    import drjit as dr
    import mitsuba as mi

    import drnerf

    lo, hi = scene_box(scene)
    near, far = near_far(cfg.radius, lo, hi)
    return {
        "format": "drnerf-dataset/1",
        "scene": os.path.abspath(cfg.scene),
        "scene_sha256": file_sha256(cfg.scene),
        "spp": cfg.spp, "seed": cfg.seed, "width": cfg.width, "height": cfg.height,
        "camera_angle_x": cfg.intrinsics.camera_angle_x, "fov_x_deg": cfg.fov_x_deg,
        "radius": cfg.radius, "cameras": "sphere" if cfg.sphere else "hemisphere",
        "test_elevation_deg": cfg.test_elevation_deg, "max_depth": cfg.max_depth,
        "counts": {"train": cfg.n_train, "val": cfg.n_val, "test": cfg.n_test},
        "aabb": [lo.tolist(), hi.tolist()],
        "near": near, "far": far,
        "png": "8-bit sRGB RGBA, straight alpha, transparent background",
        "exr": {"R,G,B,A": "linear, premultiplied alpha, half",
                "Z": "float32 distance from the camera centre along the unit pixel-centre ray; "
                     "0 where no hit",
                "N.X,N.Y,N.Z": "world-space shading normal, half; 0 where no hit"},
        "versions": {"drnerf": drnerf.__version__, "mitsuba": mi.__version__,
                     "drjit": dr.__version__},
    }


def generate_dataset(cfg: DatasetConfig, progress: bool = True) -> dict:
    """Render this shard's missing views; write the JSON files once every view exists.

    Returns {'rendered': n, 'skipped': n, 'missing': n (views of any shard still absent),
    'complete': bool, 'seconds_per_view': float | None}.
    """
    import time

    from tqdm import tqdm

    scene = load_scene(cfg.scene)
    out = Path(cfg.out)
    prepare_out_folder(out)
    check_settings(out, cfg.settings())
    poses = camera_poses(cfg)
    views = view_list(poses)
    mine = [v for v in views if v[3] % cfg.shard_count == cfg.shard_index]
    todo = [v for v in mine if not view_complete(out, v[0], v[1])]
    renderer = ViewRenderer(scene, cfg.intrinsics, cfg.spp, cfg.max_depth) if todo else None
    t0 = time.perf_counter()
    bar = tqdm(todo, unit="view", desc=Path(cfg.scene).stem, disable=not progress, dynamic_ncols=True)
    for split, k, c2w, g in bar:
        write_view(out, split, k, renderer.render(c2w, view_seed(cfg.seed, g)))
    bar.close()
    elapsed = time.perf_counter() - t0
    remove_stale_temp_files(out)
    missing = sum(not view_complete(out, s, k) for s, k, _, _ in views)
    if missing == 0:
        near, far = near_far(cfg.radius, *scene_box(scene))
        for split in SPLITS:
            write_json(out / f"transforms_{split}.json",
                        transforms_dict(poses[split], split, cfg.intrinsics, near, far))
        write_json(out / "dataset.json", dataset_metadata(cfg, scene))
    return {"rendered": len(todo), "skipped": len(mine) - len(todo), "missing": missing,
            "complete": missing == 0, "seconds_per_view": elapsed / len(todo) if todo else None}
