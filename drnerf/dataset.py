"""Ground-truth NeRF datasets rendered by Mitsuba (the ``drnerf dataset`` command's library).

Layout written under the output folder (NeRF-synthetic / Blender, readable by every NeRF tool)::

    transforms_train.json  transforms_val.json  transforms_test.json   (written last, atomically)
    transforms_scene.json  (the scene file's own perspective sensors, if it has any)
    train/r_0.png  train/r_0.exr  ...  val/r_*.{png,exr}  test/r_*.{png,exr}  scene/r_*.{png,exr}
    dataset.json           (scene file, its sha256, spp, seed, resolution, framing, bounding box,
                            versions; written last)
    .drnerf-settings.json  (the settings of a run in progress: a resumed run must match them)

* ``transforms_{train,val,test}.json``: ``camera_angle_x`` (radians) and ``frames``, each with
  ``file_path`` ``./<split>/r_<k>`` (no extension) and a 4x4 OpenGL camera-to-world
  ``transform_matrix``; also ``near``/``far`` (:mod:`drnerf.framing`) and the scene's bounding
  box ``aabb`` ``[[xmin, ymin, zmin], [xmax, ymax, zmax]]``.
* ``transforms_scene.json`` (and ``transforms_test.json`` with ``poses``): frames carry their
  own intrinsics, ``camera_angle_x`` and nerfstudio's ``fl_x, fl_y, cx, cy, w, h``; ``aabb``,
  no near/far (their cameras are not on the orbit). A sensor keeps its aspect ratio and
  horizontal field of view; its longer side becomes max(width, height) of the dataset.
* PNG: 8-bit sRGB RGBA, **straight** alpha (Mitsuba's premultiplied film is unpremultiplied:
  ``rgb_png = srgb(rgb / a)``), transparent background.
* EXR: linear, **premultiplied** RGBA (``R G B A``, half), depth ``Z`` (float32: half would
  round a depth of 4 by up to 2e-3) = distance from the camera centre along the unit ray
  through the pixel centre, **0 where the ray hits nothing**, and world-space shading normals
  ``N.X N.Y N.Z`` (half, 0 where no hit). Depth and normals come from a separate pass at the
  pixel centre (aov integrator, box filter, one non-jittered sample) so they are exact, not
  blended at silhouettes; colour is the box-filtered pixel average at ``spp`` samples
  (``test_spp`` for the test and scene splits, the references that evaluation and
  ``drnerf compare`` score against), by
  drnerf's path tracer or (``integrator='scene'``) the scene file's own integrator, emitters
  hidden unless ``show_emitters``.

Cameras (:mod:`drnerf.framing`, :func:`plan_views`): in an orbit, train and val views look at
the framing centre from uniformly random directions on the upper hemisphere about the up axis
(or the full sphere) at the framing radius, and test views orbit at a fixed elevation about the
same axis. Views around the scene's sensor (rooms, boxes, backdrops: ``views``) sit near the
scene file's first perspective sensor and look at its focus point, with its field of view and
aspect; their frames carry per-frame intrinsics and the box they see. With ``poses`` the
test split is the cameras of that transforms file instead (no train/val). Poses stay in the
scene's world frame. All come from ``seed``; view ``g`` (counted over the splits in order,
``scene`` last) is rendered with Mitsuba seed ``seed * 100003 + g``, so shards and resumed
runs produce identical files.
"""
from __future__ import annotations

import contextlib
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
from drnerf.io import show_progress, write_json
from drnerf.errors import UserError
from drnerf.framing import (DEFAULT_FILL, DEFAULT_SPREAD, VIEW_MODES, parse_center,
                            parse_radius, parse_spread, parse_up)

SPLITS = ("train", "val", "test")
#: The scene file's own sensors (``transforms_scene.json``), rendered after the other splits.
SCENE_SPLIT = "scene"
SETTINGS_FILE = ".drnerf-settings.json"
#: The Blender lego scene's horizontal field of view (0.6911 rad).
DEFAULT_FOV_X_DEG = math.degrees(0.6911112070083618)
#: Most views a split may have (two files each).
MAX_VIEWS = 100_000
#: Peak bytes per pixel of the numpy side of one view (pixel-centre offsets and the AOV pass
#: in float64, the float32 film, depth and normals, the PNG and EXR conversions); checked
#: against the free memory before anything is rendered. Mitsuba's own sample arrays are not
#: counted (it splits a view into passes of at most 2^32 samples).
BYTES_PER_PIXEL = 256


# ---------------------------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Everything that determines a dataset (validated on construction; UserError if bad).

    Framing (see :mod:`drnerf.framing`): ``up``/``center`` 'auto' or an axis / 'X,Y,Z';
    ``radius`` None (auto: the bounding sphere fills ``fill`` of the half field of view).
    """

    scene: str                      #: Mitsuba XML scene file
    out: str                        #: output folder
    n_train: int = 100              #: random views for training
    n_val: int = 10                 #: random views for validation
    n_test: int = 60                #: orbit views for testing
    width: int = 200                #: image width in pixels
    height: int = 200               #: image height in pixels
    spp: int = 256                  #: samples per pixel of the colour pass
    test_spp: int | None = None     #: samples per pixel of the test split (None: spp)
    fov_x_deg: float = DEFAULT_FOV_X_DEG  #: horizontal field of view in degrees
    radius: float | None = None     #: camera distance from the centre (None: auto)
    sphere: bool = False            #: random views on the full sphere instead of the upper hemisphere
    seed: int = 0                   #: seeds the cameras and Mitsuba's samplers
    test_elevation_deg: float = 30.0  #: elevation of the test orbit
    max_depth: int = 8              #: path length of the path tracer
    shard_index: int = 0            #: render views g with g % shard_count == shard_index
    shard_count: int = 1
    up: str = "auto"                #: auto | x | y | z | -x | -y | -z
    center: str = "auto"            #: auto | 'X,Y,Z'
    fill: float = DEFAULT_FILL      #: auto radius: angular size of the bounding sphere / half fov
    poses: str | None = None        #: transforms file: render its cameras (as 'test') instead
    integrator: str = "path"        #: 'path' (drnerf's path tracer) or 'scene' (the file's own)
    show_emitters: bool = False     #: let camera rays see emitters (opaque background)
    views: str = "auto"             #: auto | orbit | sensor (cameras around the scene's sensor)
    spread: float = DEFAULT_SPREAD  #: views around the sensor: ball radius / focus distance
    #: the scene file's $parameters, set as Mitsuba's ``-D name=value`` does: ((name, value),)
    params: tuple = ()

    def __post_init__(self):
        for name in ("n_train", "n_val", "n_test", "width", "height", "spp", "test_spp",
                     "max_depth", "shard_count"):
            v = getattr(self, name)
            if v is not None and (int(v) != v or v <= 0):   # test_spp None: the spp
                raise UserError(f"{_flag(name)} must be a positive integer, got {v}")
        for name in ("n_train", "n_val", "n_test"):
            if getattr(self, name) > MAX_VIEWS:
                raise UserError(f"{_flag(name)} {getattr(self, name)}: at most {MAX_VIEWS} "
                                "views per split")
        if not 0 < self.fov_x_deg < 180:
            raise UserError(f"--fov-x must be between 0 and 180 degrees, got {self.fov_x_deg}")
        if self.radius is not None:
            parse_radius(self.radius)
        parse_up(self.up)
        parse_center(self.center)
        if not 0 < self.fill < 1:
            raise UserError(f"--fill must be between 0 and 1 (exclusive), got {self.fill}")
        if self.views not in VIEW_MODES:
            raise UserError(f"--views must be {', '.join(VIEW_MODES)}, got {self.views!r}")
        parse_spread(self.spread)
        if self.integrator not in ("path", "scene"):
            raise UserError(f"--integrator must be path or scene, got {self.integrator!r}")
        if self.poses is not None and not Path(self.poses).is_file():
            raise UserError(f"--poses file '{self.poses}' does not exist")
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
        for k in ("out", "shard_index", "shard_count", "scene", "poses"):
            d.pop(k)
        d["scene_sha256"] = file_sha256(self.scene)
        up, center = parse_up(self.up), parse_center(self.center)
        d["up"] = "auto" if up is None else list(up)
        d["center"] = "auto" if center is None else list(center)
        d["poses_sha256"] = None if self.poses is None else file_sha256(self.poses)
        d["params"] = params_key(self.params)
        return d

    def split_spp(self, split: str) -> int:
        """Samples per pixel of a split's colour pass: ``test_spp`` for the held-out references
        (the test split, and the scene split of the file's own sensors, which ``drnerf
        compare`` scores renders against) when given, ``spp`` for the others."""
        held_out = split in ("test", SCENE_SPLIT)
        return self.spp if not held_out or self.test_spp is None else int(self.test_spp)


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

def random_view_poses(n: int, framing, sphere: bool, rng: np.random.Generator) -> np.ndarray:
    """``n`` look-at poses (n, 4, 4) at directions uniform over the upper hemisphere (about
    ``framing.up``) or the sphere, at ``framing.radius`` from ``framing.center``.

    Uniform on the sphere means sin(elevation) uniform in [0, 1] (hemisphere) or [-1, 1],
    azimuth uniform in [0, 360).
    """
    z = rng.uniform(-1.0 if sphere else 0.0, 1.0, n)
    azimuth = rng.uniform(0.0, 360.0, n)
    return spherical_pose(azimuth, np.degrees(np.arcsin(z)), framing.radius, framing.center,
                          framing.up)


def camera_poses(cfg: DatasetConfig, framing) -> dict:
    """{'train': (n_train, 4, 4), 'val': ..., 'test': ...} OpenGL c2w, all from cfg.seed,
    placed by a :class:`drnerf.framing.Framing`."""
    train_seq, val_seq = np.random.SeedSequence(cfg.seed).spawn(2)
    return {
        "train": random_view_poses(cfg.n_train, framing, cfg.sphere, np.random.default_rng(train_seq)),
        "val": random_view_poses(cfg.n_val, framing, cfg.sphere, np.random.default_rng(val_seq)),
        "test": orbit_poses(cfg.n_test, cfg.test_elevation_deg, framing.radius, framing.center,
                            framing.up),
    }


def view_list(cameras: dict) -> list:
    """[(split, k, c2w, K, g)] over the splits in order; g is the global view index.

    cameras: {split: [(c2w (4, 4), Intrinsics), ...]} in render order."""
    views, g = [], 0
    for split, cams in cameras.items():
        for k, (c2w, K) in enumerate(cams):
            views.append((split, k, c2w, K, g))
            g += 1
    return views


def view_seed(seed: int, g: int) -> int:
    return (seed * 100003 + g) % 2**32


def transforms_dict(poses: np.ndarray, split: str, K: Intrinsics, near: float | None = None,
                    far: float | None = None, aabb=None) -> dict:
    """The Blender ``transforms_<split>.json`` content for poses (n, 4, 4).

    ``near``/``far`` and ``aabb`` (optional extra keys, ignored by tools that do not know them)
    bound the depth of every ray that hits the scene and give the scene box."""
    bounds = {} if near is None else {"near": near, "far": far}
    if aabb is not None:
        bounds["aabb"] = [list(map(float, aabb[0])), list(map(float, aabb[1]))]
    return {"camera_angle_x": K.camera_angle_x, **bounds,
            "frames": [{"file_path": f"./{split}/r_{k}", "transform_matrix": np.asarray(c2w).tolist()}
                       for k, c2w in enumerate(poses)]}


def per_frame_transforms(cams: list, split: str, aabb=None, extra=None) -> dict:
    """A transforms file whose frames carry their own pinhole intrinsics (``camera_angle_x``
    and nerfstudio's ``fl_x, fl_y, cx, cy, w, h``): for cameras of different sizes.
    cams: [(c2w (4, 4), Intrinsics)]; extra: optional per-frame dicts merged in."""
    frames = []
    for k, (c2w, K) in enumerate(cams):
        frames.append({"file_path": f"./{split}/r_{k}", **((extra or [{}] * len(cams))[k]),
                       "camera_angle_x": K.camera_angle_x, "fl_x": K.fx, "fl_y": K.fy,
                       "cx": K.cx, "cy": K.cy, "w": K.width, "h": K.height,
                       "transform_matrix": np.asarray(c2w).tolist()})
    out = {} if aabb is None else {"aabb": [list(map(float, aabb[0])), list(map(float, aabb[1]))]}
    return {**out, "frames": frames}


def read_poses_file(path, width: int, height: int) -> list:
    """[(c2w (4, 4) OpenGL, Intrinsics)] for every camera of a transforms file or a nerfstudio
    camera path (:func:`drnerf.camera_path.read_cameras`): Blender ``camera_angle_x`` frames
    and camera paths without a size get ``width`` x ``height``; every frame must give its
    intrinsics, with square pixels (Mitsuba's perspective camera). UserError (one line)
    otherwise."""
    from drnerf.camera_path import read_cameras

    cams = [(v.c2w, v.K) for v in read_cameras(path, size=(width, height), square=True)]
    sizes = sorted({(K.width, K.height) for _, K in cams})
    if len(sizes) > 1:
        listed = ", ".join(f"{w}x{h}" for w, h in sizes[:4]) + (", ..." if len(sizes) > 4 else "")
        raise UserError(f"--poses {path}: its cameras have {len(sizes)} image sizes ({listed}), "
                        "and a dataset's split has one: give the file one size (w, h), or "
                        "render the cameras with drnerf render RUN --poses FILE")
    return cams


# ---------------------------------------------------------------------------------------------
# Scene loading
# ---------------------------------------------------------------------------------------------

def _one_line(message: str, limit: int = 240) -> str:
    """Mitsuba's exception text on one line, without '[file.cpp:123]' tags, at most ``limit``."""
    text = re.sub(r"\[[\w./-]+\.cpp:\d+\]\s*", "", str(message))
    text = " ".join(text.split())
    return text if len(text) <= limit else text[:limit - 3] + "..."


def parse_params(items) -> tuple:
    """``-D NAME=VALUE`` flags to ((name, value), ...), in order; UserError for an item
    without '=' or a name that is not an identifier. Example: ['spp=64'] -> (('spp', '64'),)."""
    out = []
    for item in items or ():
        name, eq, value = str(item).partition("=")
        if not eq or not name.strip().isidentifier():
            raise UserError(f"-D {item!r}: give NAME=VALUE for a $NAME of the scene file, e.g. "
                            "-D spp=64")
        out.append((name.strip(), value))
    return tuple(out)


def params_key(params) -> list:
    """``-D`` values as they decide a scene: the last value of each name (as Mitsuba takes
    it), sorted by name, as [[name, value], ...]. Example: (('b', '1'), ('a', '2'), ('b', '3'))
    -> [['a', '2'], ['b', '3']]."""
    return sorted([str(k), str(v)] for k, v in dict((k, v) for k, v in params).items())


def load_scene(path, need_shapes: bool = True, params=()):
    """Load a Mitsuba XML scene; UserError if missing, unparsable or (``need_shapes``)
    without shapes. ``params``: ((name, value), ...) for the file's ``$name``s, as Mitsuba's
    ``-D name=value``."""
    import mitsuba as mi

    path = Path(path)
    if not path.exists():
        raise UserError(f"scene file '{path}' does not exist")
    if not path.is_file():
        raise UserError(f"scene '{path}' is not a file (give a Mitsuba XML scene)")
    from drnerf.backend import loading_threads

    try:
        with loading_threads():
            scene = mi.load_file(str(path), **dict(params))
    except Exception as exc:  # Mitsuba raises RuntimeError with a multi-line parser message
        raise UserError(f"Mitsuba cannot load scene '{path}': {_one_line(exc)}") from None
    if need_shapes and len(scene.shapes()) == 0:
        raise UserError(f"scene '{path}' has no shapes: nothing to render (add a <shape>)")
    for i, sensor in enumerate(scene.sensors()):
        film = sensor.film()
        (W, H), (w, h) = (tuple(int(v) for v in s) for s in (film.size(), film.crop_size()))
        if min(w, h) < 1:
            size = f"{W}x{H}" + (f", its crop window {w}x{h}" if (w, h) != (W, H) else "")
            raise UserError(f"scene '{path}': sensor {i}'s film is {size} pixels; give its "
                            "film a width and a height of at least 1")
    return scene


# ---------------------------------------------------------------------------------------------
# Rendering one view
# ---------------------------------------------------------------------------------------------

#: Mitsuba's default clip planes, which drnerf's sensors keep for scenes of ordinary size.
NEAR_CLIP, FAR_CLIP = 0.01, 1.0e4


def clip_planes(lo, hi) -> tuple:
    """(near_clip, far_clip) of drnerf's sensors for a scene whose box is (lo, hi): Mitsuba's
    0.01 and 1e4, the near one at most 1 % of the box's diagonal and the far one at least 100
    diagonals, so that a millimetre scene is not clipped away before the camera, nor a scene
    of kilometres behind it. Example: a box of diagonal 0.003 gives (3e-5, 1e4)."""
    diag = float(np.linalg.norm(np.asarray(hi, np.float64) - np.asarray(lo, np.float64)))
    return min(NEAR_CLIP, 0.01 * diag), max(FAR_CLIP, 100.0 * diag)


class DepthPass:
    """Exact depth and normals for one K: one non-jittered sample at each pixel centre (aov
    integrator, box filter). The sensor is built once and re-posed through ``mi.traverse``.
    ``clips``: its (near_clip, far_clip) (:func:`clip_planes`). ``hide_emitters``: the colour
    pass hides emitters, so its camera rays pass through the shapes that emit light (Mitsuba's
    path tracer does), and so do these."""

    def __init__(self, K: Intrinsics, clips: tuple = (NEAR_CLIP, FAR_CLIP),
                 hide_emitters: bool = True):
        import mitsuba as mi

        self.K, self.hide_emitters = K, bool(hide_emitters)
        self.near_clip = clips[0]
        depth_dict = mitsuba_sensor_dict(np.eye(4), K, 1, {"pixel_format": "rgba"},
                                         near_clip=clips[0], far_clip=clips[1],
                                         sampler="stratified")
        depth_dict["sampler"]["jitter"] = False  # the one sample sits at the pixel centre
        self.sensor = mi.load_dict(depth_dict)
        self.aov = mi.load_dict({"type": "aov", "aovs": "dd:depth,nn:sh_normal"})
        # depth AOV starts at the near plane: add back near_clip / cos(theta) = near |(u, v, 1)|
        i, j = np.meshgrid(np.arange(K.width) + 0.5, np.arange(K.height) + 0.5)
        self.near_offset = self.near_clip * np.sqrt(
            ((i - K.cx) / K.fx) ** 2 + ((j - K.cy) / K.fy) ** 2 + 1.0)

    def render(self, scene, c2w_gl: np.ndarray, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(depth [H, W] float32, 0 where no hit; world normals [H, W, 3] float32)."""
        import mitsuba as mi

        _pose(self.sensor, c2w_gl)
        aov = np.array(mi.render(scene, sensor=self.sensor, integrator=self.aov, spp=1,
                                 seed=seed), dtype=np.float64)
        t = aov[..., 0]
        hit = t > 0
        depth = np.where(hit, t + self.near_offset, 0.0).astype(np.float32)
        normals = np.where(hit[..., None], aov[..., 1:4], 0.0).astype(np.float32)
        self._through_see_through_surfaces(scene, c2w_gl, depth, normals)
        return depth, normals

    def _through_see_through_surfaces(self, scene, c2w_gl, depth, normals) -> None:
        """Where the pixel-centre ray first meets a surface it passes through (a null BSDF, the
        boundary of a medium; a mask whose opacity there is below one half; a shape that emits
        light, while emitters are hidden), the depth and
        normal of the first surface behind it that it does not pass through (0 where there is
        none), in place: the aov integrator stops at the first surface of any kind."""
        import drjit as dr

        hide = self.hide_emitters
        if not any(_may_see_through(s, hide) for s in scene.shapes()):
            return                      # no surface a ray could pass through
        K = self.K
        o, d, si = self._centre_hits(scene, c2w_gl)
        through = _see_through(si, hide)
        if not dr.any(through):
            return
        first = np.asarray(through.numpy(), dtype=bool)
        si = past_surfaces(scene, si, d, through, lambda hit: _see_through(hit, hide))
        p, n, valid = si.p, si.sh_frame.n, si.is_valid()
        dr.eval(p, n, valid)
        pts, nrm = (np.stack([np.asarray(v[k].numpy(), np.float64) for k in range(3)], -1)
                    for v in (p, n))
        ok = np.asarray(valid.numpy(), dtype=bool)
        dist = np.linalg.norm(pts - o, axis=-1)
        rows = first.reshape(K.height, K.width)
        depth[rows] = np.where(ok, dist, 0.0)[first]
        normals[rows] = np.where(ok[:, None], nrm, 0.0)[first]

    def _centre_hits(self, scene, c2w_gl) -> tuple:
        """(origins, directions, first hits) of the pixel-centre rays from the near plane,
        as the aov integrator casts them."""
        o, d = pixel_centre_rays(c2w_gl, self.K)
        return o, d, first_hits(scene, o + self.near_offset.reshape(-1, 1) * d, d)


#: Most see-through surfaces (null BSDFs, mask holes) a depth ray passes in a row.
MAX_SEE_THROUGH = 16


def past_surfaces(scene, si, d, through, passes):
    """Hits ``si`` of rays with directions ``d`` (numpy (N, 3)) carried on through the surfaces
    they pass through: where ``through`` (mi.Bool) holds, the ray is cast again from its hit,
    and again while ``passes(hit)`` (mi.Bool) says the new hit is passed through too, at most
    :data:`MAX_SEE_THROUGH` times. Returns the final hits (mi.SurfaceInteraction3f)."""
    import drjit as dr
    import mitsuba as mi

    direction = mi.Vector3f(*[mi.Float(np.ascontiguousarray(d[:, k], np.float32))
                              for k in range(3)])
    for _ in range(MAX_SEE_THROUGH):
        if not dr.any(through):
            break
        si[through] = scene.ray_intersect(si.spawn_ray(direction), through)
        through = through & passes(si)
    return si


def _may_see_through(shape, hide_emitters: bool = False) -> bool:
    """Whether a ray could pass through ``shape``: its BSDF has a null component (a null
    BSDF, a mask), it is an instance (whose shapes' BSDFs its own does not show), or it emits
    light and emitters are hidden."""
    import mitsuba as mi

    if shape.class_name() == "Instance" or (hide_emitters and shape.is_emitter()):
        return True
    bsdf = shape.bsdf()
    return bsdf is not None and mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null)


def nothing_to_see(scene, hide_emitters: bool) -> str | None:
    """Why a camera ray meets no shape of ``scene`` that shows in an image, or None when one
    may: every shape emits light while emitters are hidden (camera rays pass through them),
    or has a null BSDF and no medium inside (rays pass through it unchanged)."""
    import mitsuba as mi

    def unseen(shape):
        if shape.class_name() == "Instance":
            return None
        if hide_emitters and shape.is_emitter():
            return "lit"
        bsdf = shape.bsdf()
        lobes = int(bsdf.flags()) & int(mi.BSDFFlags.All) if bsdf is not None else None
        if lobes == int(mi.BSDFFlags.Null) \
                and shape.interior_medium() is None and shape.exterior_medium() is None:
            return "null"
        return None

    kinds = {unseen(shape) for shape in scene.shapes()}
    if None in kinds or not kinds:
        return None
    parts = []
    if "lit" in kinds:
        parts.append("the shapes that emit light are hidden from camera rays, as every emitter "
                     "is (--show-emitters keeps them)")
    if "null" in kinds:
        parts.append("a null BSDF without a medium lets every ray through")
    return "; ".join(parts) + ": add a shape with a BSDF that reflects light"


def _see_through(si, hide_emitters: bool = False):
    """mi.Bool: hits whose surface a pixel-centre ray passes through: a null BSDF (a medium's
    boundary, transmission 1), a mask whose null transmission there (1 - opacity) is at
    least one half, or (``hide_emitters``) a shape that emits light."""
    import drjit as dr
    import mitsuba as mi

    bsdf = si.bsdf()
    null = si.is_valid() & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null)
    tr = bsdf.eval_null_transmission(si, null)
    through = null & ((tr[0] + tr[1] + tr[2]) >= 1.5)
    if hide_emitters:
        through |= si.is_valid() & si.shape.is_emitter()
    dr.eval(through)
    return through


def pixel_centre_rays(c2w_gl, K) -> tuple:
    """(origins, unit directions), float64 (H W, 3) each, of the rays through the pixel
    centres of camera (``c2w_gl`` OpenGL, ``K``), row by row from the top."""
    from drnerf.camera import rays_numpy

    i, j = np.meshgrid(np.arange(K.width) + 0.5, np.arange(K.height) + 0.5)
    o, d = rays_numpy(c2w_gl, K, i, j)
    return np.broadcast_to(o, d.shape).reshape(-1, 3), d.reshape(-1, 3)


def first_hits(scene, o, d):
    """Mitsuba's first intersections of the rays o + t d (numpy (N, 3); ``o`` may be one
    point (3,)) with a loaded scene: its ``SurfaceInteraction3f`` (``t`` inf where none)."""
    import mitsuba as mi

    d = np.asarray(d, np.float32).reshape(-1, 3)
    o = np.broadcast_to(np.asarray(o, np.float32), d.shape)
    return scene.ray_intersect(mi.Ray3f(
        mi.Point3f(*[mi.Float(np.ascontiguousarray(o[:, k])) for k in range(3)]),
        mi.Vector3f(*[mi.Float(np.ascontiguousarray(d[:, k])) for k in range(3)])))


def _pose(sensor, c2w_gl) -> None:
    import mitsuba as mi

    params = mi.traverse(sensor)
    params["to_world"] = mi.Transform4f(gl_to_mitsuba(c2w_gl).tolist())
    params.update()


class ViewRenderer:
    """Renders colour (spp samples) and exact depth/normals (:class:`DepthPass`) for one K.

    The sensors are built once and re-posed through ``mi.traverse`` so every view reuses
    the same compiled kernels.
    """

    def __init__(self, scene, K: Intrinsics, spp: int, max_depth: int, integrator=None,
                 clips: tuple = (NEAR_CLIP, FAR_CLIP)):
        """integrator: a loaded Mitsuba integrator for the colour pass (default: 'path' with
        ``max_depth`` and hidden emitters); ``clips``: the sensors' (near_clip, far_clip)."""
        import mitsuba as mi

        self.scene, self.K, self.spp = scene, K, spp
        self.colour_sensor = mi.load_dict(mitsuba_sensor_dict(
            np.eye(4), K, spp, {"pixel_format": "rgba"}, near_clip=clips[0],
            far_clip=clips[1]))
        self.path = integrator or mi.load_dict({"type": "path", "max_depth": max_depth,
                                                 "hide_emitters": True})
        self.depth = DepthPass(K, clips, bool(getattr(self.path, "hide_emitters", True)))

    def render(self, c2w_gl: np.ndarray, seed: int) -> dict:
        """{'rgba': [H, W, 4] premultiplied linear, 'depth': [H, W], 'normals': [H, W, 3]}."""
        import mitsuba as mi

        _pose(self.colour_sensor, c2w_gl)
        rgba = np.array(mi.render(self.scene, sensor=self.colour_sensor, integrator=self.path,
                                  spp=self.spp, seed=seed), dtype=np.float32)
        if rgba.shape[-1] != 4:
            raise UserError(f"the colour integrator ({integrator_name(self.path)}) returned "
                            f"{rgba.shape[-1]} channels, not RGBA: it renders no colour (use "
                            "--integrator path)")
        # with hidden emitters the depth passes through the shapes that emit light, as the
        # colour pass's camera rays do (DepthPass)
        depth, normals = self.depth.render(self.scene, c2w_gl, seed)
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


def remove_stale_temp_files(out: Path, splits=SPLITS) -> None:
    """Delete temp files a killed run left behind (``.r_<k>.*.tmp.exr``), for complete views
    only: an incomplete view's temp file may belong to a shard still writing it."""
    import contextlib

    for split in splits:
        for f in (out / split).glob(".r_*.tmp.*"):
            m = _TEMP_VIEW_FILE.match(f.name)
            if m and view_complete(out, split, int(m.group(1))):
                with contextlib.suppress(FileNotFoundError):
                    f.unlink()


def prepare_out_folder(out: Path, splits=SPLITS) -> None:
    """Create ``out`` and its split folders; UserError if that or writing a file fails."""
    try:
        for split in splits:
            (out / split).mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".drnerf-write-test.", dir=out)
        os.close(fd)
        os.remove(probe)
    except OSError as exc:
        raise UserError(f"cannot write to output folder '{out}': {exc.strerror or exc} "
                        "(choose another --out)") from None


#: Settings that datasets written by earlier drnerf versions lack, with the value they had.
#: (those versions looked at the origin with +Z up).
_LATER_SETTINGS = {"up": [0.0, 0.0, 1.0], "center": [0.0, 0.0, 0.0], "fill": DEFAULT_FILL,
                   "poses_sha256": None, "integrator": "path", "show_emitters": False,
                   "test_spp": None, "views": "orbit", "spread": DEFAULT_SPREAD, "params": []}


def check_settings(out: Path, settings: dict) -> None:
    """Record the settings of this run, or refuse to mix with a run that used other ones."""
    path = out / SETTINGS_FILE
    if path.is_file():
        try:
            old = json.loads(path.read_text())
        except (OSError, ValueError):
            old = None
        if isinstance(old, dict):  # settings added since that run took their default values
            old = {**{k: v for k, v in _LATER_SETTINGS.items() if k in settings}, **old}
            if isinstance(old.get("params"), list):          # recorded in the flags' order
                try:
                    old["params"] = params_key(old["params"])
                except (TypeError, ValueError):
                    pass
        if old != settings:
            diff = sorted(k for k in set(settings) | set(old or {})
                          if not old or old.get(k) != settings.get(k))
            hint = ""
            if diff == ["views"] and old.get("views") in ("orbit", "sensor", "mixed"):
                hint = (f": {old['views']} there, {settings.get('views')} here; --views "
                        f"{old['views']} continues it")
            raise UserError(f"'{out}' holds a dataset rendered with other settings "
                            f"({', '.join(diff) or 'unreadable settings'} differ{hint}): use "
                            "another --out or delete that folder")
    else:
        write_json(path, settings)


def scene_box(scene, where: str = "scene", hide_emitters: bool = True) -> tuple[np.ndarray,
                                                                              np.ndarray]:
    """The scene's bounding box (lo, hi) float64 (3,); UserError if infinite or empty.

    The union of its shapes' boxes, each mesh's from its vertices, without the emitting
    shapes (area lights) when ``hide_emitters``: the images show them as empty, so a light
    above the scene must not stretch its box (or its framing). Not ``scene.bbox()``:
    Mitsuba (3.9) merges shapes without an id that share a BSDF into one mesh while loading,
    and that mesh keeps a stale box (one part's) or an invalid one (rectangles only), so a
    Cornell box written with anonymous walls reported only its two blocks (tested)."""
    from drnerf.framing import check_box

    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    shapes = [s for s in scene.shapes() if not (hide_emitters and s.is_emitter())]
    for shape in shapes or scene.shapes():
        if shape.is_mesh() and shape.vertex_count() > 0:
            v = np.asarray(shape.vertex_positions_buffer(), dtype=np.float64).reshape(-1, 3)
            s_lo, s_hi = v.min(axis=0), v.max(axis=0)
        else:
            bbox = shape.bbox()
            if not bbox.valid():
                continue
            s_lo = np.array(bbox.min, dtype=np.float64)
            s_hi = np.array(bbox.max, dtype=np.float64)
        lo, hi = np.minimum(lo, s_lo), np.maximum(hi, s_hi)
    if not np.all(np.isfinite(lo) & np.isfinite(hi)):
        bbox = scene.bbox()          # no finite shape box: let check_box name the problem
        lo, hi = np.array(bbox.min, dtype=np.float64), np.array(bbox.max, dtype=np.float64)
    check_box(lo, hi, where)
    return lo, hi


def scene_framing(cfg: DatasetConfig, scene):
    """The :class:`drnerf.framing.Framing` of this dataset's orbit cameras."""
    from drnerf.framing import resolve_framing, sensor_up
    from drnerf.scene_sensors import renders_through

    lo, hi = scene_box(scene, cfg.scene, not cfg.show_emitters)
    return resolve_framing(lo, hi, cfg.intrinsics, up=parse_up(cfg.up),
                           center=parse_center(cfg.center), radius=parse_radius(cfg.radius),
                           scene_up=sensor_up(scene, renders_through), fill=cfg.fill)


#: Longer image side of the depth passes that place views around a sensor (its focus,
#: ``--views auto``, the box the cameras see).
PROBE_SIZE = 64


def _probe(scene, depth_pass: DepthPass, c2w) -> tuple:
    """(origin (3,), unit rays (H, W, 3), depth (H, W), normals (H, W, 3)) of one pass."""
    from drnerf.camera import rays_numpy

    K = depth_pass.K
    depth, normals = depth_pass.render(scene, c2w)
    i, j = np.meshgrid(np.arange(K.width) + 0.5, np.arange(K.height) + 0.5)
    o, d = rays_numpy(c2w, K, i, j)
    return np.asarray(c2w, dtype=np.float64)[:3, 3], d, depth, normals


#: Share of a sensor's hits on the back of a one-sided surface above which drnerf dataset
#: asks whether the sensor sits inside a closed object.
DARK_BACK_SHARE = 0.5


def dark_back_share(scene, c2w, K, hide_emitters: bool = True) -> float:
    """Share of the pixel-centre rays of camera (``c2w``, ``K``) that hit something whose
    first hit is the back of a surface with a one-sided BSDF (no back side: it renders black
    from there), 0 without hits; with ``hide_emitters`` the rays pass through the shapes that
    emit light, as the colour pass's do. A camera inside a closed mesh of outward normals
    sees nothing else."""
    import drjit as dr
    import mitsuba as mi

    o, d = pixel_centre_rays(c2w, K)
    si = first_hits(scene, o, d)
    if hide_emitters:
        def lit(hit):
            return hit.is_valid() & hit.shape.is_emitter()

        si = past_surfaces(scene, si, d, lit(si), lit)
    valid = si.is_valid()
    back = valid & (dr.dot(si.n, si.to_world(si.wi)) < 0)   # wi points back along the ray
    bsdf = si.bsdf()
    dark = back & ~mi.has_flag(bsdf.flags(), mi.BSDFFlags.BackSide)
    dr.eval(valid, dark)
    hits = int(np.count_nonzero(valid.numpy()))
    return float(np.count_nonzero(dark.numpy())) / hits if hits else 0.0


def _middle(K) -> np.ndarray:
    """(H, W) bool: the pixels in the central half of the image's width and height."""
    j, i = np.meshgrid(np.arange(K.height), np.arange(K.width), indexing="ij")
    return ((np.abs(i + 0.5 - 0.5 * K.width) <= 0.25 * K.width)
            & (np.abs(j + 0.5 - 0.5 * K.height) <= 0.25 * K.height))


def _orbit_flags(cfg: DatasetConfig) -> list:
    """The orbit-only flags this config sets (``--up``, ``--center``, ``--radius``)."""
    return [flag for flag, given in (("--up", parse_up(cfg.up) is not None),
                                     ("--center", parse_center(cfg.center) is not None),
                                     ("--radius", cfg.radius is not None)) if given]


def plan_views(cfg: DatasetConfig, scene) -> dict:
    """Where this dataset's cameras go: ``{'mode': 'orbit' | 'sensor' | 'mixed', 'reason':
    str, 'framing': Framing, 'poses': {split: (n, 4, 4)}, 'K': Intrinsics, 'aabb': (lo, hi)}``
    (a mixed plan also ``'Ks': {split: [Intrinsics]}`` for its train and val views).

    ``cfg.views`` 'orbit': the bounding-box orbit (:func:`scene_framing`, :func:`camera_poses`;
    ``aabb`` the scene box). 'sensor': views around the scene file's first perspective sensor
    (:mod:`drnerf.framing`; K the sensor's, its longer side max(width, height); ``aabb`` the
    box the cameras see). 'mixed': the orbit, with :data:`SENSOR_SHARE` of its train and val
    views around the scene's sensors instead (:func:`_mixed_plan`). 'auto': 'orbit' when an
    orbit flag is given or the scene has no sensor that sees geometry; 'sensor' when the first
    sensor's view is enclosed (:func:`drnerf.framing.encloses`) or an orbit would stand more
    than FAR_ORBIT times its focus distance away; else 'mixed'. With ``poses`` no
    train/val/test poses are planned (the file's cameras are the test split).
    """
    from drnerf.framing import FAR_ORBIT, encloses, probe_statistics
    from drnerf.scene_sensors import scene_cameras

    lo, hi = scene_box(scene, cfg.scene, not cfg.show_emitters)
    orbit = {"mode": "orbit", "K": cfg.intrinsics, "aabb": (lo, hi)}
    if cfg.poses is not None:
        return {**orbit, "reason": "--poses", "framing": scene_framing(cfg, scene), "poses": {}}
    flags = _orbit_flags(cfg)
    if cfg.views == "sensor" and flags:
        raise UserError(f"{', '.join(flags)} place orbit cameras; with --views sensor the "
                        "cameras go around the scene's own sensor (drop them, or use --views "
                        "orbit)")
    probe_cams = scene_cameras(scene, PROBE_SIZE)
    if cfg.views == "sensor" and not probe_cams:
        raise UserError(f"--views sensor: scene '{cfg.scene}' has no perspective (or "
                        "thinlens) sensor to place the cameras around (use --views orbit)")

    notes: list = []                    # what the probe of the first sensor found

    def orbit_plan(reason, framing=None):
        framing = framing or scene_framing(cfg, scene)
        return {**orbit, "reason": reason, "framing": framing,
                "poses": camera_poses(cfg, framing), "notes": list(notes)}

    if not probe_cams:
        return orbit_plan("--views orbit" if cfg.views == "orbit"
                          else "the scene has no perspective or thinlens sensor")
    _, c2w, K_probe = probe_cams[0]
    probe = DepthPass(K_probe, clip_planes(lo, hi), not cfg.show_emitters)
    o, d, depth, normals = _probe(scene, probe, c2w)
    stats = probe_statistics(o, d, depth, normals, 0.5 * (lo + hi), _middle(K_probe))
    dark = dark_back_share(scene, c2w, K_probe, not cfg.show_emitters)
    if dark > DARK_BACK_SHARE:
        notes.append(f"note: {dark:.0%} of the rays of the scene's first sensor meet the back "
                     "of a one-sided surface first, which renders black: is the sensor inside "
                     "a closed object? Move it, or give that surface a twosided BSDF")
    seen = (f"its sensor's rays hit geometry at {stats['coverage']:.0%} of the pixels, "
            f"{stats['inward']:.0%} of them facing the box's interior")
    if cfg.views == "orbit":
        plan = orbit_plan("--views orbit")
        ratio = 0.0 if stats["focus"] is None else plan["framing"].radius / stats["focus"]
        if ratio > CLOSER_SENSOR:
            plan["notes"].append(
                f"note: the orbit stands {ratio:.1f} times as far from the box as the scene's "
                "first sensor from what it looks at, so that sensor's view holds finer detail "
                "than any training view: --views mixed (or auto) adds views around it")
        return plan
    if flags and cfg.views == "auto":
        given = f"{', '.join(flags)} given"
        if encloses(stats):             # an orbit of an enclosed view sees the outside
            given += (f"; but {seen}: the scene encloses its sensor, so orbit cameras see "
                      "its outside: drop them for views around the sensor")
        return orbit_plan(given)
    if cfg.views == "mixed" or (cfg.views == "auto" and not encloses(stats)):
        framing = scene_framing(cfg, scene)
        orbit_radius = framing.radius
        if cfg.views == "mixed" or stats["focus"] is None \
                or orbit_radius <= FAR_ORBIT * stats["focus"]:
            sensors = _sensors_in_view(scene, probe_cams, (lo, hi), stats["focus"],
                                       not cfg.show_emitters)
            if not sensors:
                if cfg.views == "mixed":
                    raise UserError(f"--views mixed: no sensor of '{cfg.scene}' sees geometry "
                                    "(check its to_world and field of view, or use --views "
                                    "orbit)")
                return orbit_plan(seen, framing)
            reason = seen if cfg.views == "auto" else "--views mixed"
            return _mixed_plan(cfg, scene, orbit_plan(reason, framing), sensors)
        seen = (f"an orbit would stand {orbit_radius / stats['focus']:.1f} times as far from "
                f"the box as its sensor from what it looks at; {seen}")
    if stats["focus"] is None:
        raise UserError(f"--views sensor: the first sensor of '{cfg.scene}' sees no geometry "
                        "(check its to_world and field of view, or use --views orbit)")
    reason = seen if cfg.views == "auto" else "--views sensor"
    plan = _sensor_plan(cfg, scene, (lo, hi), c2w, stats["focus"], probe, reason)
    K = plan["K"]
    if (K.width, K.height) != (cfg.width, cfg.height):
        notes.append(f"note: views around the sensor keep its aspect: {K.width}x{K.height} "
                     f"(its longer side {max(cfg.width, cfg.height)}), not {cfg.width}x"
                     f"{cfg.height}")
    if len(probe_cams) > 1:
        notes.append(f"note: the views go around the scene's first sensor only; its other "
                     f"{len(probe_cams) - 1} sensor(s) see it from elsewhere and render from "
                     "fewer nearby views: --views mixed trains around each of them (with half "
                     "the views on an orbit)")
    plan["notes"] = notes
    return plan


#: ``--views orbit`` on a scene whose first sensor stands more than this many times closer
#: to what it sees than the orbit to the box centre gets a note naming mixed views (a sweep
#: of community-style scenes: a sensor 2.3 times closer scored 6 dB below the test views).
CLOSER_SENSOR = 2.0


#: ``--views mixed`` (and ``auto`` on a scene that neither encloses its sensor nor lies far
#: beyond it): this share of the train and val views goes around the scene's sensors, the
#: rest and the test views on the orbit. An orbit alone serves a sensor badly: it stands
#: wherever the box puts it, often farther than the sensor (finer detail in the sensor's
#: view than in any training view), and spreads its views over every direction.
SENSOR_SHARE = 0.5


def _sensors_in_view(scene, probe_cams: list, box, first_focus, hide_emitters=True) -> list:
    """[(c2w, Intrinsics at the probe size, focus distance)] of the scene's sensors whose
    middle of the image sees geometry (:func:`drnerf.framing.probe_statistics`' focus);
    ``first_focus``: the first sensor's, which :func:`plan_views` has probed already;
    ``hide_emitters`` as in :class:`DepthPass`."""
    from drnerf.framing import probe_statistics

    lo, hi = box
    out = []
    for k, (_, c2w, K) in enumerate(probe_cams):
        if k == 0:
            focus = first_focus
        else:
            o, d, depth, normals = _probe(scene, DepthPass(K, clip_planes(lo, hi),
                                                           hide_emitters), c2w)
            focus = probe_statistics(o, d, depth, normals, 0.5 * (lo + hi),
                                     _middle(K))["focus"]
        if focus is not None:
            out.append((np.asarray(c2w, np.float64), K, float(focus)))
    return out


def sensor_share_counts(n: int, n_sensors: int) -> list:
    """Views of a split of ``n`` that go around each of ``n_sensors`` sensors in a mixed plan:
    ``floor(SENSOR_SHARE n)`` in all, as evenly as possible, the first sensors taking the
    remainder. Example: n = 7, 2 sensors -> [2, 1] (3 around sensors, 4 on the orbit)."""
    total = int(math.floor(SENSOR_SHARE * n))
    return [total // n_sensors + (1 if k < total % n_sensors else 0) for k in range(n_sensors)]


def _mixed_plan(cfg: DatasetConfig, scene, orbit: dict, sensors: list) -> dict:
    """:func:`plan_views`' mixed views: the orbit plan ``orbit`` with :data:`SENSOR_SHARE` of
    its train and val views replaced by views around ``sensors`` (:func:`_sensors_in_view`),
    drawn as ``--views sensor`` draws them (the ball of ``--spread`` x the focus distance,
    looking at the focus point, kept in free space). Every view has the dataset's image size;
    a view around a sensor has the focal length at which that sensor's whole view fits it
    (its horizontal field of view on a landscape sensor and a square image; ``plan['Ks']``)."""
    from drnerf.camera import Intrinsics
    from drnerf.framing import around_sensor_poses, sensor_focus

    W, H = cfg.width, cfg.height
    seqs = dict(zip(("train", "val"), np.random.SeedSequence([cfg.seed, 1]).spawn(2)))
    poses, Ks, around = dict(orbit["poses"]), {}, {}
    for split, seq in seqs.items():
        counts = sensor_share_counts(len(poses[split]), len(sensors))
        around[split] = sum(counts)
        rngs = [np.random.default_rng(s) for s in seq.spawn(len(sensors))]
        n_orbit = len(poses[split]) - sum(counts)
        parts, part_K = [poses[split][:n_orbit]], [orbit["K"]] * n_orbit
        for (c2w, K, f), n, rng in zip(sensors, counts, rngs):
            if n == 0:
                continue
            q = sensor_focus(c2w, f)
            parts.append(in_free_space(scene, c2w, around_sensor_poses(c2w, q, cfg.spread * f,
                                                                       n, rng), q))
            scale = min(W / K.width, H / K.height)  # the sensor's whole view in the image
            part_K += [Intrinsics(K.fx * scale, K.fy * scale, 0.5 * W, 0.5 * H, W, H)] * n
        poses[split] = np.concatenate(parts)
        Ks[split] = part_K
    return {**orbit, "mode": "mixed", "poses": poses, "Ks": Ks, "around": around,
            "n_sensors": len(sensors)}


#: A view around the sensor keeps at most this share of the free distance from the sensor to
#: the first surface in its direction (so no camera stands in or behind a floor or a wall).
FREE_SPACE_SHARE = 0.5


def in_free_space(scene, c2w, poses: np.ndarray, focus) -> np.ndarray:
    """``poses`` (n, 4, 4) around the sensor at ``c2w`` with every eye moved towards the
    sensor until it lies within :data:`FREE_SPACE_SHARE` of the free distance from the sensor
    to the scene's first surface along the way, each still looking at ``focus`` with the
    sensor's image-up. Eyes already that clear are kept as they are.

    Example: a sensor 1.2 above a floor and an eye 1.3 below it: the eye moves to 0.6 below."""
    import drjit as dr

    from drnerf.camera import look_at

    c2w = np.asarray(c2w, dtype=np.float64)
    p = c2w[:3, 3]
    v = np.asarray(poses, dtype=np.float64)[:, :3, 3] - p
    length = np.linalg.norm(v, axis=1)
    move = length > 0
    if not np.any(move):
        return np.asarray(poses, dtype=np.float64)
    d = np.where(move[:, None], v / np.maximum(length, 1e-30)[:, None], [0.0, 0.0, 1.0])
    si = first_hits(scene, p, d)
    dr.eval(si.t)
    free = np.asarray(si.t.numpy(), np.float64)          # inf where nothing is hit
    keep = np.minimum(length, FREE_SPACE_SHARE * free)
    if np.all(keep >= length):
        return np.asarray(poses, dtype=np.float64)
    eyes = p + keep[:, None] * d
    out = look_at(eyes, np.asarray(focus, dtype=np.float64), c2w[:3, 1])
    return np.where((keep < length)[:, None, None], out, poses)


def _sensor_plan(cfg: DatasetConfig, scene, scene_bbox, c2w, f: float, probe: DepthPass,
                 reason: str) -> dict:
    """:func:`plan_views`' views around the sensor at ``c2w`` (OpenGL) with focus distance
    ``f``; ``scene_bbox``: the scene's (lo, hi); ``probe``: the depth pass that finds the box the
    cameras see."""
    from drnerf.framing import (Framing, around_sensor_poses, sensor_circle_poses,
                                sensor_focus, visible_box)
    from drnerf.scene_sensors import scene_cameras

    lo, hi = scene_bbox
    q = sensor_focus(c2w, f)
    r = cfg.spread * f
    train_seq, val_seq = np.random.SeedSequence(cfg.seed).spawn(2)
    poses = {"train": around_sensor_poses(c2w, q, r, cfg.n_train, np.random.default_rng(train_seq)),
             "val": around_sensor_poses(c2w, q, r, cfg.n_val, np.random.default_rng(val_seq)),
             "test": sensor_circle_poses(c2w, q, r, cfg.n_test)}
    poses = {split: in_free_space(scene, c2w, p, q) for split, p in poses.items()}
    points, depths = [], []
    for pose in np.concatenate(list(poses.values())):
        o, d, depth, _ = _probe(scene, probe, pose)
        hit = depth > 0
        points.append(o + depth[hit][:, None] * d[hit])
        depths.append(depth[hit])
    depths = np.concatenate(depths)
    box = visible_box(np.concatenate(points), lo, hi)
    if box is None:
        raise UserError(f"the views around the sensor of '{cfg.scene}' see no geometry "
                        "(use --views orbit)")
    K = scene_cameras(scene, max(cfg.width, cfg.height))[0][2]
    up = c2w[:3, 1] / np.linalg.norm(c2w[:3, 1])
    framing = Framing(tuple(float(v) for v in up), tuple(float(v) for v in q), float(f),
                      max(0.01, 0.9 * float(depths.min())), 1.1 * float(depths.max()),
                      0.5 * float(np.linalg.norm(box[1] - box[0])))
    return {"mode": "sensor", "reason": reason, "framing": framing, "poses": poses, "K": K,
            "aabb": box, "circle": {"transform_matrix": np.asarray(c2w).tolist(),
                                    "focus": [float(v) for v in q], "radius": float(r)}}


def dataset_cameras(cfg: DatasetConfig, scene, plan: dict) -> dict:
    """{split: [(c2w, Intrinsics)]} in render order: train, val, test (or, with --poses, the
    file's cameras as 'test'), then the scene file's perspective sensors as 'scene'.
    plan: :func:`plan_views`."""
    from drnerf.scene_sensors import scene_cameras

    if cfg.poses is not None:
        cams = {"test": read_poses_file(cfg.poses, cfg.width, cfg.height)}
    else:
        Ks = plan.get("Ks", {})                  # a mixed plan's views: their own K
        cams = {split: list(zip(poses, Ks.get(split, [plan["K"]] * len(poses))))
                for split, poses in plan["poses"].items()}
    own = scene_cameras(scene, max(cfg.width, cfg.height))
    if own:
        cams[SCENE_SPLIT] = [(c2w, K) for _, c2w, K in own]
    return cams


def _discard(out: Path, todo: list, cameras: dict) -> None:
    """Remove what a first run into ``out`` wrote (its views ``todo``, its settings, the
    folders it left empty), so that a second run with other settings starts afresh."""
    for split, k, *_ in todo:
        for path in view_paths(out, split, k):
            path.unlink(missing_ok=True)
    (out / SETTINGS_FILE).unlink(missing_ok=True)
    for folder in [out / split for split in cameras] + [out]:
        with contextlib.suppress(OSError):
            folder.rmdir()                                # only when empty


def integrator_name(integrator) -> str:
    """A Mitsuba integrator's class (e.g. 'AOVIntegrator', 'MomentIntegrator'): its
    ``class_name()``, which Mitsuba's printed form does not always give (3.9 prints a moment
    integrator as 'Scene[...]')."""
    name = getattr(integrator, "class_name", None)
    return str(name()) if callable(name) else str(integrator).split("[")[0].strip()


#: Mitsuba integrators whose "colour" is another quantity, which no dataset's images hold.
NOT_RADIANCE = {"DepthIntegrator": "the distance to the surface",
                "MomentIntegrator": "moments of its inner integrator's samples"}


def colour_integrator(cfg: DatasetConfig, scene):
    """The integrator of the colour pass: drnerf's path tracer (``cfg.max_depth``) or the
    scene file's own (``--integrator scene``); emitters hidden unless ``show_emitters``."""
    import mitsuba as mi

    if cfg.integrator == "scene":
        integrator = scene.integrator()
        if integrator is None:
            raise UserError(f"--integrator scene: '{cfg.scene}' has no <integrator>; add one "
                            "or use --integrator path")
        kind = integrator_name(integrator)
        if kind in NOT_RADIANCE:
            raise UserError(f"--integrator scene: the integrator of '{cfg.scene}' ({kind}) "
                            f"renders {NOT_RADIANCE[kind]}, not colour; use --integrator path")
        if kind == "AOVIntegrator":
            raise UserError(f"--integrator scene: the integrator of '{cfg.scene}' is an aov "
                            "integrator, whose inner integrator drnerf cannot reach to hide the "
                            "emitters (drnerf renders depth and normals itself): make the "
                            "inner one the scene's <integrator>, or use --integrator path")
        if not hasattr(integrator, "hide_emitters"):
            raise UserError(f"--integrator scene: the integrator of '{cfg.scene}' "
                            f"({kind}) has no hide_emitters setting; use "
                            "--integrator path")
        integrator.hide_emitters = not cfg.show_emitters
        return integrator
    kind = "volpath" if has_media(scene) else "path"
    return mi.load_dict({"type": kind, "max_depth": cfg.max_depth,
                         "hide_emitters": not cfg.show_emitters})


def media_notes(cfg: DatasetConfig, scene) -> list:
    """One line when the colour pass renders participating media with ``volpath``."""
    if cfg.integrator == "path" and has_media(scene):
        return [f"the scene holds participating media: its views are rendered with Mitsuba's "
                f"volpath (max_depth {cfg.max_depth}), which path would leave out"]
    return []


def emitter_shape_notes(cfg: DatasetConfig, scene) -> list:
    """One line when emitters are hidden and some shapes emit light (area emitters): camera
    rays pass through them (they render transparent) and the scene box leaves them out."""
    if cfg.show_emitters:
        return []
    lit = [s for s in scene.shapes() if s.is_emitter()]
    if not lit:
        return []
    names = ", ".join(repr(s.id()) for s in lit[:3] if s.id()) or "unnamed"
    return [f"{len(lit)} shape(s) of the scene emit light (area emitters: {names}): they are "
            "hidden from camera rays like every emitter, so they render transparent and lie "
            "outside the scene box; --show-emitters to keep them (it shows an environment "
            "emitter too, as an opaque background)"]


def empty_sensor_notes(empty: list) -> list:
    """A line (in a list) naming the scene's own sensors (scene split indices) whose views
    meet no geometry at any pixel: scoring them against a render of the run compares two
    empty images, PSNR inf, which says nothing; [] when there are none."""
    if not empty:
        return []
    which = ", ".join(f"scene/r_{k}" for k in empty)
    verb = "meet" if len(empty) > 1 else "meets"
    return [f"note: the scene's sensor view{'s' if len(empty) > 1 else ''} {which} {verb} no "
            "geometry at any pixel (the sensor looks away from the scene, or everything it "
            "sees is hidden): comparing them scores two empty images (PSNR inf)"]


def orbit_inside_notes(cfg: DatasetConfig, plan: dict) -> list:
    """One line when a ``--radius`` given by hand puts the orbit's cameras inside the scene
    box's bounding sphere about the framing centre: they stand among the geometry, and the
    images show its inside, or nothing, instead of the scene from outside."""
    r = parse_radius(cfg.radius)
    if plan["mode"] != "orbit" or r is None:
        return []
    from drnerf.framing import bounding_sphere_radius

    centre = np.asarray(plan["framing"].center, np.float64)
    reach = float(bounding_sphere_radius(*plan["aabb"], centre))
    if r >= reach:
        return []
    return [f"note: --radius {r:g} puts the cameras inside the scene's bounding sphere (radius "
            f"{reach:.4g} about the centre {', '.join(f'{v:.4g}' for v in centre)}): they "
            "stand among its geometry; leave --radius out for a framing of the whole scene"]


def has_media(scene) -> bool:
    """Whether a loaded scene holds participating media (a shape's interior or exterior
    medium, or a sensor's): Mitsuba's ``path`` integrator leaves them out."""
    shapes = any(s.interior_medium() is not None or s.exterior_medium() is not None
                 for s in scene.shapes())
    return shapes or any(getattr(s, "medium", lambda: None)() is not None
                         for s in scene.sensors())


def dataset_metadata(cfg: DatasetConfig, scene, plan: dict, cameras: dict) -> dict:
    import drjit as dr
    import mitsuba as mi

    import drnerf

    framing = plan["framing"]
    lo, hi = scene_box(scene, cfg.scene, not cfg.show_emitters)
    sensor = plan["mode"] == "sensor"
    return {
        "format": "drnerf-dataset/1",
        "scene": os.path.abspath(cfg.scene),
        "scene_sha256": file_sha256(cfg.scene),
        "scene_params": dict(cfg.params),
        "spp": cfg.spp, "test_spp": cfg.split_spp("test"), "seed": cfg.seed,
        "width": plan["K"].width, "height": plan["K"].height,
        "camera_angle_x": plan["K"].camera_angle_x,
        "fov_x_deg": math.degrees(plan["K"].camera_angle_x) if sensor else cfg.fov_x_deg,
        "radius": framing.radius,
        "views": plan["mode"], "views_reason": plan["reason"],
        "cameras": "around the sensor" if sensor else
                   ("sphere" if cfg.sphere else "hemisphere")
                   + (" and around the sensors" if plan["mode"] == "mixed" else ""),
        "spread": cfg.spread if sensor or plan["mode"] == "mixed" else None,
        "sensor_share": SENSOR_SHARE if plan["mode"] == "mixed" else None,
        # views around the sensor: the sensor's pose, focus point and the radius of the test
        # circle (drnerf render --orbit follows that circle)
        "sensor_circle": plan.get("circle"),
        "test_elevation_deg": cfg.test_elevation_deg, "max_depth": cfg.max_depth,
        "integrator": cfg.integrator, "show_emitters": cfg.show_emitters,
        "poses": None if cfg.poses is None else os.path.abspath(cfg.poses),
        "counts": {split: len(c) for split, c in cameras.items()},
        "framing": {**framing.to_dict(), "fill": cfg.fill,
                    "up_flag": cfg.up, "center_flag": cfg.center},
        "aabb": [list(map(float, plan["aabb"][0])), list(map(float, plan["aabb"][1]))],
        "scene_aabb": [lo.tolist(), hi.tolist()],
        "near": framing.near, "far": framing.far,
        "png": "8-bit sRGB RGBA, straight alpha, transparent background",
        "exr": {"R,G,B,A": "linear, premultiplied alpha, half",
                "Z": "float32 distance from the camera centre along the unit pixel-centre ray; "
                     "0 where no hit",
                "N.X,N.Y,N.Z": "world-space shading normal, half; 0 where no hit"},
        "versions": {"drnerf": drnerf.__version__, "mitsuba": mi.__version__,
                     "drjit": dr.__version__},
    }


def write_transforms(out: Path, cfg: DatasetConfig, cameras: dict, plan: dict) -> None:
    """transforms_<split>.json for every split (atomic). Orbit splits: Blender layout with
    the framing's near/far; --poses, scene splits and views around the sensor: per-frame
    intrinsics (their cameras are not on the orbit, so only the box bounds them)."""
    framing, aabb = plan["framing"], plan["aabb"]
    for split, cams in cameras.items():
        if split == SCENE_SPLIT or cfg.poses is not None or plan["mode"] == "sensor" \
                or split in plan.get("Ks", {}):
            data = per_frame_transforms(cams, split, aabb)
        else:
            data = transforms_dict([c for c, _ in cams], split, cfg.intrinsics, framing.near,
                                   framing.far, aabb)
        write_json(out / f"transforms_{split}.json", data)


def generate_dataset(cfg: DatasetConfig, progress: bool = True) -> dict:
    """Render this shard's missing views; write the JSON files once every view exists.

    Returns {'rendered': n, 'skipped': n, 'missing': n (views of any shard still absent),
    'complete': bool, 'seconds_per_view': float | None, 'framing': Framing,
    'splits': {split: n}, 'notes': [line] (thin-lens sensors taken as pinholes)}.
    """
    import time

    from tqdm import tqdm

    from drnerf.model import require_memory

    scene = load_scene(cfg.scene, params=cfg.params)
    unseen = nothing_to_see(scene, not cfg.show_emitters)
    if unseen:
        raise UserError(f"scene '{cfg.scene}': no shape of it can be seen: {unseen}")
    plan = plan_views(cfg, scene)
    cameras = dataset_cameras(cfg, scene, plan)
    if not scene.emitters():
        raise UserError(f"scene '{cfg.scene}' has no emitter, so every image would be black: "
                        "add a light (e.g. <emitter type=\"constant\"/>, or an area emitter "
                        "on a shape)")
    integrator = colour_integrator(cfg, scene)       # refused before anything is written
    big = max((K for cams in cameras.values() for _, K in cams),
              key=lambda K: K.width * K.height)
    require_memory(big.width * big.height * BYTES_PER_PIXEL,
                   f"rendering a {big.width}x{big.height} view")
    out = Path(cfg.out)
    prepare_out_folder(out, tuple(cameras))
    check_settings(out, {**cfg.settings(), "views": plan["mode"]})
    views = view_list(cameras)
    mine = [v for v in views if v[4] % cfg.shard_count == cfg.shard_index]
    todo = [v for v in mine if not view_complete(out, v[0], v[1])]
    clips = clip_planes(*scene_box(scene, cfg.scene, not cfg.show_emitters))
    renderers: dict = {}
    seen = False                     # whether a view rendered here has an opaque pixel
    empty_sensors: list = []         # the scene's own sensors whose views hold nothing
    t0 = time.perf_counter()
    bar = tqdm(todo, unit="view", desc=Path(cfg.scene).stem,
               disable=not show_progress(progress), dynamic_ncols=True)
    fresh = bool(todo) and len(todo) == len(views)       # nothing of it was here before
    try:
        for split, k, c2w, K, g in bar:
            key = (K, cfg.split_spp(split))    # one pair of sensors per image size and spp
            if key not in renderers:
                renderers[key] = ViewRenderer(scene, K, key[1], cfg.max_depth, integrator,
                                              clips)
            view = renderers[key].render(c2w, view_seed(cfg.seed, g))
            hit = bool(np.any(view["rgba"][..., 3] > 0))
            seen = seen or hit
            if split == SCENE_SPLIT and not hit:
                empty_sensors.append(k)
            write_view(out, split, k, view)
    except UserError:
        if fresh:                  # a refused first run leaves nothing that blocks the next
            _discard(out, todo, cameras)
        raise
    finally:
        bar.close()
    if fresh and not seen:
        _discard(out, todo, cameras)
        raise UserError(f"'{cfg.scene}': every one of the {len(views)} rendered views is empty "
                        "(no pixel meets geometry): the cameras miss the scene. Check its "
                        "framing (--center, --radius, --up, or the sensor's pose); nothing was "
                        "kept")
    elapsed = time.perf_counter() - t0
    remove_stale_temp_files(out, tuple(cameras))
    missing = sum(not view_complete(out, s, k) for s, k, *_ in views)
    if missing == 0:
        write_transforms(out, cfg, cameras, plan)
        write_json(out / "dataset.json", dataset_metadata(cfg, scene, plan, cameras))
    from drnerf.scene_sensors import pinhole_notes, renders_through

    return {"rendered": len(todo), "skipped": len(mine) - len(todo), "missing": missing,
            "complete": missing == 0, "framing": plan["framing"], "views": plan["mode"],
            "up_from": "--up" if parse_up(cfg.up) is not None else
            "the image-up of the scene's first perspective or thinlens sensor"
            if any(renders_through(s) for s in scene.sensors()) else
            "the image-up of the scene's first sensor" if scene.sensors() else
            "+Z: the scene has no sensor",
            "notes": pinhole_notes(scene) + media_notes(cfg, scene)
            + emitter_shape_notes(cfg, scene) + orbit_inside_notes(cfg, plan)
            + plan.get("notes", []) + empty_sensor_notes(empty_sensors),
            "views_reason": plan["reason"],
            "around": plan.get("around"), "n_sensors": plan.get("n_sensors"),
            "splits": {split: len(c) for split, c in cameras.items()},
            "seconds_per_view": elapsed / len(todo) if todo else None}
