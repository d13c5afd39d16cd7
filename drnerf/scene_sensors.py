"""A Mitsuba scene file's own cameras: as drnerf cameras, and rendered by a trained run.

* :func:`scene_cameras` turns every ``perspective`` (or ``thinlens``) sensor of a loaded scene into an OpenGL
  camera-to-world and :class:`~drnerf.camera.Intrinsics`, resized with its aspect ratio kept
  (by default the longer image side becomes the dataset's; the horizontal field of view and
  the principal point, as a fraction of the image, are kept). ``drnerf dataset`` renders them as the ``scene`` split.
* :func:`render_scene_sensors` (``drnerf render RUN --scene SCENE.xml --out DIR``) renders
  those cameras with the run through ``mi.render`` and the ``nerf`` integrator: a new scene
  holding only the sensor and ``{'type': 'nerf', 'checkpoint': RUN}`` (the file's shapes,
  emitters and integrator play no part). Outputs are named like the ``scene`` split's files
  (``r_0``, ``r_1``, ... in sensor order), so ``drnerf compare DATA/scene DIR`` pairs them.

A sensor's ``to_world`` (Mitsuba camera frame: +Z forward, +X to the image's left) becomes
``c2w_gl = to_world @ diag(-1, 1, -1, 1)`` with its rotation columns normalised (a uniformly
scaled ``to_world`` renders the same rays). Mitsuba perspective cameras have square pixels:
``fx = fy = 0.5 W / tan(x_fov / 2)``, ``cx = W (0.5 - principal_point_offset_x)``,
``cy = H (0.5 - principal_point_offset_y)``. A film with a crop window (``crop_offset_x/y``,
``crop_width/height``) renders only that window: the image is the window, its principal point
moved by the offset (Mitsuba's render of the sensor is the same rectangle of the full film).

A ``thinlens`` sensor is taken as the pinhole camera at its pose and field of view (its
aperture shrunk to a point): a NeRF dataset's cameras are pinholes, so its images are sharp
everywhere where the file's own render would blur what lies off its focus distance.
:func:`pinhole_notes` says so for each such sensor, and names what else of a sensor drnerf's
cameras leave out: a ``near_clip`` that removes geometry from the file's own render (drnerf's
rays start at the eye, so that geometry shows), a reconstruction filter other than the box (drnerf's
pixels are box-filtered, as its datasets'), and sensor types with no pinhole equivalent
(``orthographic``, ...), which the ``scene`` split leaves out.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from drnerf.errors import UserError

#: Mitsuba sensor plugins these functions can turn into pinhole cameras.
SUPPORTED_SENSORS = ("perspective", "thinlens")
_CLASS_TO_PLUGIN = {"PerspectiveCamera": "perspective", "ThinLensCamera": "thinlens",
                    "OrthographicCamera": "orthographic", "RadianceMeter": "radiancemeter",
                    "IrradianceMeter": "irradiancemeter", "DistantSensor": "distant",
                    "BatchSensor": "batch"}


def sensor_type(sensor) -> str:
    """The plugin name of a loaded Mitsuba sensor ('perspective', 'thinlens', ...)."""
    name = sensor.class_name() if hasattr(sensor, "class_name") else type(sensor).__name__
    return _CLASS_TO_PLUGIN.get(name, name)


def renders_through(sensor) -> bool:
    """Whether drnerf renders through this Mitsuba sensor (:data:`SUPPORTED_SENSORS`): the
    sensors that become the scene split and that views go around."""
    return sensor_type(sensor) in SUPPORTED_SENSORS


def scaled_size(width: int, height: int, size) -> tuple[int, int]:
    """The film size (width, height) scaled with its aspect kept (rounded, >= 1) so that
    ``size`` holds: an int is the longer side, ``('width', W)`` / ``('height', H)`` one side;
    None keeps the film size. Example: 320x240 at 100 gives 100x75, at ('height', 60) 80x60."""
    if size is None:
        return int(width), int(height)
    if isinstance(size, tuple):
        s = size[1] / (width if size[0] == "width" else height)
    else:
        s = size / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def sensor_camera(sensor, size=None):
    """(c2w_gl float64 (4, 4), Intrinsics) of a perspective sensor (see the module docstring);
    ``size`` as in :func:`scaled_size`."""
    import mitsuba as mi

    from drnerf.camera import Intrinsics, mitsuba_to_gl

    params = mi.traverse(sensor)
    x_fov = math.radians(float(params["x_fov"][0]))
    # a thin lens has no principal point offset
    ppx = float(params["principal_point_offset_x"][0]) if "principal_point_offset_x" in params else 0.0
    ppy = float(params["principal_point_offset_y"][0]) if "principal_point_offset_y" in params else 0.0
    film = sensor.film()
    (W, H), (cw, ch), (ox, oy) = (tuple(int(v) for v in s)
                                  for s in (film.size(), film.crop_size(), film.crop_offset()))
    w, h = scaled_size(cw, ch, size)            # the image is the film's crop window
    sx, sy = w / cw, h / ch
    f = 0.5 * W / math.tan(0.5 * x_fov) * sx
    K = Intrinsics(f, f, (W * (0.5 - ppx) - ox) * sx, (H * (0.5 - ppy) - oy) * sy, w, h)
    to_world = np.array(sensor.world_transform().matrix, dtype=np.float64).reshape(4, 4)
    to_world[:3, :3] /= np.linalg.norm(to_world[:3, :3], axis=0, keepdims=True)
    return mitsuba_to_gl(to_world), K


#: Mitsuba's default ``near_clip``: a sensor's larger one is named by :func:`pinhole_notes`.
DEFAULT_NEAR_CLIP = 0.01


def _clips_geometry(scene, sensor, clip: float) -> bool:
    """Whether any of a 32-pixel grid of the sensor's pixel-centre rays hits geometry nearer
    than ``clip`` along its axis (what its near clip removes from the file's own render)."""
    import drjit as dr

    from drnerf.dataset import first_hits, pixel_centre_rays

    c2w, K = sensor_camera(sensor, 32)
    o, d = pixel_centre_rays(c2w, K)
    si = first_hits(scene, o, d)
    dr.eval(si.t)
    t = np.asarray(si.t.numpy(), np.float64)
    along = t * (d @ -c2w[:3, 2])                    # depth along the sensor's axis
    return bool(np.any(np.isfinite(t) & (along < clip)))


def pinhole_notes(scene) -> list:
    """One line for each thing of a loaded scene's sensors that drnerf's pinhole cameras do
    not reproduce (module docstring): a thin lens, a larger near clip, a reconstruction filter
    other than the box, an unsupported sensor type."""
    import mitsuba as mi

    notes = []
    for i, sensor in enumerate(scene.sensors()):
        kind = sensor_type(sensor)
        if kind not in SUPPORTED_SENSORS:
            notes.append(f"sensor {i} is of type '{kind}': no pinhole camera matches it, so "
                         "the dataset's scene split and render --scene leave it out")
            continue
        if kind == "thinlens":
            r = float(mi.traverse(sensor)["aperture_radius"][0])
            notes.append(f"sensor {i} is a thin lens (aperture radius {r:g}): taken as the "
                         "pinhole camera at its pose and field of view, without depth of field")
        clip = float(sensor.near_clip())
        if clip > DEFAULT_NEAR_CLIP * 1.001 and _clips_geometry(scene, sensor, clip):
            notes.append(f"sensor {i} clips at near_clip {clip:g}: drnerf's rays start at the "
                         "eye, so geometry nearer than that shows in its images")
        filt = str(sensor.film().rfilter()).split("[")[0].strip()
        if filt != "BoxFilter":
            default = " (the file's, or Mitsuba's default where the film names none)" \
                if filt == "GaussianFilter" else ""
            notes.append(f"sensor {i} reconstructs with a {filt}{default}: drnerf's images "
                         "are box-filtered, each pixel the mean over its square, so they are "
                         "a little sharper than the file's own render")
    return notes


def scene_cameras(scene, size=None) -> list:
    """[(index, c2w_gl, K)] for the scene's sensors of the supported types, in file order;
    ``size`` as in :func:`scaled_size` (an int: the longer side). Sensors of other types are
    skipped (:func:`pinhole_notes` names them)."""
    cams = []
    for i, sensor in enumerate(scene.sensors()):
        if renders_through(sensor):
            c2w, K = sensor_camera(sensor, size)
            cams.append((i, c2w, K))
    return cams


# --------------------------------------------------------------------------------- rendering

def _image_size(args, data):
    """--width or --height (the other side keeps the sensor's aspect), else the longer side
    of the run's dataset (dataset.json), else None (the film's own size)."""
    import json

    for v in (args.width, args.height):
        if v is not None and v < 1:
            raise UserError(f"--width/--height must be positive, got {v}")
    if args.width is not None and args.height is not None:
        raise UserError("with --scene give --width or --height, not both (the sensor's aspect "
                        "ratio is kept)")
    if args.width is not None:
        return ("width", int(args.width))
    if args.height is not None:
        return ("height", int(args.height))
    data = args.data if args.data is not None else data
    info = Path(data) / "dataset.json" if data else None
    if info is not None and info.is_file():
        try:
            d = json.loads(info.read_text())
            return max(int(d["width"]), int(d["height"]))
        except (ValueError, KeyError, TypeError):
            return None
    return None


def nerf_sensor_dict(c2w_gl: np.ndarray, K, supersample: int = 1) -> dict:
    """A perspective sensor at (c2w_gl, K) with one sample per pixel at the pixel centre
    (stratified, no jitter) and a box filter, so ``mi.render`` with the nerf integrator equals
    the run's pixel-centre renders (``drnerf render``, ``drnerf eval``). ``supersample`` s:
    s² samples per pixel at the centres of its s x s strata (the stratified sampler without
    jitter), averaged by the box filter, as ``Model.render_camera(..., supersample=s)``."""
    from drnerf.camera import mitsuba_sensor_dict

    sensor = mitsuba_sensor_dict(c2w_gl, K, int(supersample) ** 2, {"pixel_format": "rgb"},
                                 sampler="stratified")
    sensor["sampler"]["jitter"] = False
    return sensor


def nerf_scene(run: str, first_sensor: dict, **props):
    """A Mitsuba scene holding only ``first_sensor`` and ``{'type': 'nerf', 'checkpoint':
    run}`` (no background: RGB premultiplied by opacity; AOVs depth, opacity). ``props``:
    more plugin properties (n_samples, chunk_samples)."""
    import mitsuba as mi

    integrator = {"type": "nerf", "checkpoint": str(run), "bg": "none", "aovs": "depth,opacity",
                  **props}
    try:
        return mi.load_dict({"type": "scene", "sensor": first_sensor, "integrator": integrator})
    except RuntimeError as exc:
        raise UserError(f"cannot set up the nerf integrator for '{run}': "
                        f"{plugin_error(str(exc))}") from None


def plugin_error(text: str) -> str:
    """One line for an error Mitsuba raised while it built a plugin: the Python exception a
    plugin's constructor raised, when Mitsuba's message carries its traceback (its last
    ``SomeError: ...`` line), else the message squashed to 200 characters. Example:
    'failed to instantiate ...: Traceback ...\nValueError: needs RGB' gives 'needs RGB'."""
    import re

    raised = [m.group(1) for m in re.finditer(r"^\w*(?:Error|Exception): (.+)$", text,
                                              re.MULTILINE)]
    return raised[-1].strip() if raised else " ".join(text.split())[:200]


def render_nerf_sensor(scene, sensor: dict) -> dict:
    """``mi.render`` of ``scene`` (see :func:`nerf_scene`) from a sensor dict.

    Returns float32 {'rgb': [H, W, 3] premultiplied, 'opacity': [H, W], 'depth': [H, W]}
    (the layout of :func:`drnerf.views.render_view`)."""
    import mitsuba as mi

    spp = int(sensor["sampler"]["sample_count"])
    img = np.array(mi.render(scene, sensor=mi.load_dict(sensor), spp=spp), dtype=np.float32)
    return {"rgb": img[..., :3], "depth": img[..., 3], "opacity": img[..., 4]}


def render_scene_sensors(run, scene_path, out_dir, size, bg, colorspace: str,
                         log=print, supersample: int = 1, notes=(), params=(),
                         **props) -> list:
    """Render every sensor of ``scene_path`` with ``run``; write ``r_k.png``, ``r_k.exr``,
    ``depth/r_k.png``, ``opacity/r_k.png`` into ``out_dir`` (:func:`drnerf.views.write_view`,
    PNG composited on ``bg``); ``size`` as in :func:`scaled_size`; ``supersample``: see
    :func:`nerf_sensor_dict` (depth is then the plain mean of the samples' depths, 0 for
    samples that miss); ``notes``: lines logged once the scene file has loaded; ``params``:
    the file's ``$name`` values (:func:`drnerf.dataset.load_scene`). Returns
    [(name, Intrinsics)].

    Sensors of types the integrator cannot render are skipped with a note, as the dataset's
    scene split skips them (its ``r_k`` are the same sensors). UserError for a scene with no
    sensor it can render.
    """
    from drnerf.dataset import load_scene
    from drnerf.model import require_memory
    from drnerf.views import (WRITE_BYTES_PER_PIXEL, earlier_views_note, make_output_folder,
                              write_view)

    scene_path = str(scene_path)
    source = load_scene(scene_path, need_shapes=False, params=params)
    cams = scene_cameras(source, size)
    if not cams:
        kinds = [sensor_type(s) for s in source.sensors()]
        found = f" (its sensors: {', '.join(kinds)})" if kinds else ""
        raise UserError(f"scene '{scene_path}' has no sensor drnerf can render{found}: add a "
                        f"<sensor type=\"perspective\"> (supported: "
                        f"{', '.join(SUPPORTED_SENSORS)})")
    for note in list(notes) + pinhole_notes(source):
        log(note)
    largest = max((K for _, _, K in cams), key=lambda K: K.width * K.height)
    require_memory(largest.width * largest.height * WRITE_BYTES_PER_PIXEL,
                   f"rendering a {largest.width}x{largest.height} view")
    sensors = [nerf_sensor_dict(c2w, K, supersample) for _, c2w, K in cams]
    scene = nerf_scene(run, sensors[0], **props)
    make_output_folder(out_dir)
    out = []
    for k, ((i, _, K), sensor) in enumerate(zip(cams, sensors)):
        write_view(Path(out_dir), f"r_{k}", render_nerf_sensor(scene, sensor), bg, colorspace)
        log(f"sensor {i} ({K.width}x{K.height}) -> {Path(out_dir) / f'r_{k}.png'}")
        out.append((f"r_{k}", K))
    note = earlier_views_note(out_dir, [name for name, _ in out])
    if note is not None:
        log(note)
    return out


def _scene_record(data, scene_path) -> tuple:
    """``(dataset.json of data, whether it was rendered from scene_path)``: the second by the
    recorded sha256; (None, None) when data is no drnerf dataset that records its scene file,
    or scene_path is no file."""
    from drnerf.dataset import file_sha256
    from drnerf.loaders import drnerf_meta

    meta = drnerf_meta(Path(data)) if data is not None and Path(data).is_dir() else None
    if not meta or not meta.get("scene_sha256") or not Path(scene_path).is_file():
        return None, None
    return meta, file_sha256(scene_path) == meta["scene_sha256"]


def other_scene_note(data, scene_path, params=()) -> str | None:
    """One line when the run's dataset (``data``) was rendered by ``drnerf dataset`` from a
    scene file other than ``scene_path`` (``dataset.json``'s sha256 differs), or from the same
    file with other ``-D`` values than ``params``; None when it is the same, or the dataset
    records none."""
    meta, same = _scene_record(data, scene_path)
    if meta is None:
        return None
    if same:
        recorded = meta.get("scene_params") or {}
        if recorded == dict(params):
            return None
        given = ", ".join(f"{k}={v}" for k, v in params) or "none"
        was = ", ".join(f"{k}={v}" for k, v in recorded.items()) or "none"
        return (f"note: the run's dataset was rendered from '{scene_path}' with -D {was}; "
                f"this render gives -D {given}")
    return (f"note: the run was trained on a dataset of '{meta.get('scene')}', and "
            f"'{scene_path}' is another file: its sensors see what the run learned of that one")


def recorded_params(data, scene_path) -> tuple:
    """The ``-D`` values the run's dataset (``data``) was rendered with, as ((name, value),
    ...), when it was rendered by ``drnerf dataset`` from this very file (same sha256);
    () otherwise."""
    meta, same = _scene_record(data, scene_path)
    recorded = (meta.get("scene_params") or {}) if same else None
    if not isinstance(recorded, dict):
        return ()
    return tuple((str(k), str(v)) for k, v in recorded.items())


def run_render_command(args) -> int:
    """``drnerf render RUN --scene SCENE.xml --out DIR [--width W | --height H] [--bg ...]``:
    image size from --width or --height, else the run's dataset's resolution (longer side),
    else the sensor's film; background the run's unless --bg."""
    from drnerf.checkpoint import read_record
    from drnerf.config import parse_background
    from drnerf.dataset import parse_params

    for flag in ("split", "orbit", "video", "limit"):
        if getattr(args, flag, None) is not None:
            raise UserError(f"--scene renders the scene file's sensors: drop --{flag}")
    if args.chunk_samples < 1:
        raise UserError(f"--chunk-samples must be positive, got {args.chunk_samples}")
    record = read_record(args.run)
    bg = record.bg if args.bg is None else parse_background(args.bg, "--bg")
    props = {"chunk_samples": int(args.chunk_samples)}
    if args.n_samples is not None:
        props["n_samples"] = int(args.n_samples)
    params = parse_params(getattr(args, "define", None))
    if not params and (params := recorded_params(record.data, args.scene)):
        note = ("note: -D " + ", ".join(f"{k}={v}" for k, v in params) + " as the run's "
                "dataset was rendered from this file (give -D to set others)")
    else:
        note = other_scene_note(record.data, args.scene, params)
    rendered = render_scene_sensors(args.run, args.scene, args.out, _image_size(args, record.data),
                                    bg, record.colorspace, supersample=args.supersample,
                                    notes=[note] if note else (), params=params, **props)
    print(f"done: {len(rendered)} sensor view(s) of '{args.scene}' rendered by '{args.run}' "
          f"into {args.out}")
    return 0
