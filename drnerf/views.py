"""Rendering a trained run to files: dataset-split views, orbits, PNG/EXR/depth/opacity, videos.

The library behind ``drnerf render`` (and the demo's orbit video). Every pixel comes from
:meth:`drnerf.model.Model.render_camera` (chunked, so an 800x800 frame fits in memory) with
the run's own sampler (the one used in training and evaluation, occupancy grid included)
and deterministic samples. The field is rendered once *without* a background
(premultiplied colour C = sum_k w_k c_k, opacity a = sum_k w_k); the outputs follow from it:

    <name>.png          sRGB, composited over the background: C + (1 - a) bg (no background:
                        RGBA with straight alpha C / a)
    <name>.exr          linear RGBA (premultiplied, the EXR convention) + Z (depth)
    depth/<name>.png    depth colour-mapped (turbo, near = dark), composited over white by a
    opacity/<name>.png  a as 8-bit grey

Split views are named like the dataset's files (``r_0``), so ``drnerf compare DATA/test OUT``
pairs each render with its ground truth (the EXRs share the channel names R, G, B, A, Z and
conventions of ``drnerf dataset``'s); orbit frames are ``orbit_000``, ``orbit_001``, ...

Depth is the expected distance of the surface from the camera centre along the unit ray,
z = sum_k w_k t_k / a (0 where a < 1e-4). Colour spaces: a run trained on sRGB PNGs predicts
sRGB-encoded colours (its PNG is written as predicted, its EXR is linearized per pixel on the
straight colour C / a); a run trained on linear EXRs is written the other way round.
All writes are atomic (temporary file in the same folder, then rename).
"""
from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from drnerf.errors import UserError
from drnerf.render import MIN_OPACITY as _MIN_OPACITY

#: Blender's default horizontal field of view (radians), for orbits of runs without a dataset.
DEFAULT_ANGLE_X = 0.6911112070083618
DEFAULT_SIZE = (200, 200)
VIDEO_SUFFIXES = (".mp4", ".gif")
#: Peak bytes per pixel of rendering and writing one view: the render's 20, the composited,
#: linear and display copies (float32), the depth colour map (float64 RGBA) and the 8-bit
#: images; checked against the free memory before anything is rendered.
WRITE_BYTES_PER_PIXEL = 160
#: Most frames an orbit may have (4 files each; at 24 frames a second over an hour of video).
MAX_ORBIT_FRAMES = 100_000
#: Most samples per ray ``--n-samples`` may ask for: one ray's samples are evaluated in one
#: chunk, and Dr.Jit arrays hold at most 2^32 entries (a few dozen per sample).
MAX_SAMPLES_PER_RAY = 1 << 16


@dataclasses.dataclass(frozen=True)
class View:
    """One camera to render: a file stem, an OpenGL c2w ``(4, 4)`` float64 and Intrinsics."""

    name: str
    c2w: np.ndarray
    K: object


# ------------------------------------------------------------------------------------- cameras

def resize_intrinsics(K, width: int | None = None, height: int | None = None):
    """Intrinsics for the same field of view at a new size (the other side keeps the aspect).

    The focal lengths both scale by s = W' / W (by H' / H when only the height is given), so
    the pixels keep their shape and the given side its field of view; the principal point
    keeps its place in the image (cx' = cx W' / W, cy' = cy H' / H). Example: 100x80 at width
    50 gives 50x40 with half the focal length; at 200x80 the horizontal field of view is kept,
    and the vertical one narrows to the new aspect (no stretching).
    """
    from drnerf.camera import Intrinsics

    for name, v in (("--width", width), ("--height", height)):
        if v is not None and int(v) < 1:
            raise UserError(f"{name} must be a positive number of pixels, got {v}")
    if width is None and height is None:
        return K
    width_given = width is not None
    if width is None:
        width = max(1, round(K.width * height / K.height))
    if height is None:
        height = max(1, round(K.height * width / K.width))
    sx, sy = width / K.width, height / K.height
    f = sx if width_given else sy
    return Intrinsics(K.fx * f, K.fy * f, K.cx * sx, K.cy * sy, int(width), int(height))


def split_views(dataset, width: int | None = None, height: int | None = None) -> list:
    """The cameras of a loaded :class:`drnerf.loaders.Dataset` split, named after the image
    files (``test/r_0.png`` -> ``r_0``; ``<split>_<i:03d>`` when the names are unknown)."""
    names = [Path(n).stem for n in dataset.names] if len(dataset.names) == len(dataset) else []
    if len(set(names)) != len(dataset):
        names = [f"{dataset.split}_{i:03d}" for i in range(len(dataset))]
    return [View(names[i], np.asarray(dataset.c2w[i], np.float64),
                 resize_intrinsics(dataset.intrinsics[i], width, height))
            for i in range(len(dataset))]


def _check_orbit(n: int, radius: float) -> None:
    """UserError unless 1 <= n <= MAX_ORBIT_FRAMES and radius is a positive distance."""
    if int(n) < 1:
        raise UserError(f"--orbit needs a positive number of frames, got {n}")
    if int(n) > MAX_ORBIT_FRAMES:
        raise UserError(f"--orbit {n}: at most {MAX_ORBIT_FRAMES} frames (4 files each)")
    if not (math.isfinite(radius) and radius > 0):
        raise UserError(f"--radius must be a positive distance, got {radius}")


def orbit_views(n: int, elevation_deg: float, radius: float, K, target=(0.0, 0.0, 0.0),
                up=(0.0, 0.0, 1.0)) -> list:
    """``n`` cameras circling ``target`` at a fixed elevation above the plane normal to ``up``
    (default world +Z), image up towards ``up``, named ``orbit_<k:03d>``
    (:func:`drnerf.camera.orbit_poses`)."""
    from drnerf.camera import orbit_poses

    _check_orbit(n, radius)
    if not -90.0 < elevation_deg < 90.0:
        raise UserError(f"--elevation must be in (-90, 90) degrees, got {elevation_deg}")
    poses = orbit_poses(int(n), float(elevation_deg), float(radius), target, up)
    return [View(f"orbit_{k:03d}", poses[k], K) for k in range(int(n))]


def sensor_circle_views(n: int, sensor_c2w, focus, radius: float, K, depth: float = 0.0) -> list:
    """``n`` cameras on the circle of ``radius`` about a sensor in its image plane, looking at
    ``focus`` (:func:`drnerf.framing.sensor_circle_poses`; ``depth``: also forward and back
    along its axis, a spiral), named ``orbit_<k:03d>``: the orbit of a dataset of views around
    a scene's sensor, or of a forward-facing capture."""
    from drnerf.framing import sensor_circle_poses

    _check_orbit(n, radius)
    poses = sensor_circle_poses(sensor_c2w, focus, float(radius), int(n), depth)
    return [View(f"orbit_{k:03d}", poses[k], K) for k in range(int(n))]


def orbit_defaults(dataset=None, bounds=None) -> dict:
    """Radius, target, up axis and intrinsics of an orbit: ``{'radius', 'target', 'up', 'K'}``
    (and ``'sensor'``, the sensor's pose, for views around a sensor).

    * a dataset of views around a scene's sensor (``drnerf dataset --views sensor``): the
      circle its test views lie on (radius, focus point as the target, the sensor's pose), so
      an orbit of the dataset's test view count repeats its test cameras;

    * a forward-facing capture (LLFF data): a spiral about the cameras' mean camera
      (:func:`drnerf.loaders.mean_camera`): the circle in its image plane of radius the 90th
      percentile of their distances from it in that plane, moving along its axis by the 90th
      percentile of their offsets along it (``'depth'``), looking at the point on its axis at
      the focus depth 1 / (0.25 / near + 0.75 / far) of the capture's depth bounds (weighted
      towards the far bound in disparity);
    * a dataset whose ``dataset.json`` records its framing (``drnerf dataset``): that up axis,
      centre and camera distance, so an orbit at the dataset's test elevation and view count
      repeats its test cameras;
    * else up +Z, target the centre of ``bounds.aabb`` (else the origin), radius the mean
      distance of the dataset's camera centres from the target (else 4 units).

    K: the dataset's first camera, else 200x200 with Blender's default field of view.
    """
    from drnerf.camera import Intrinsics
    from drnerf.loaders import recorded_framing, recorded_sensor_circle

    K = (dataset.intrinsics[0] if dataset is not None and len(dataset)
         else Intrinsics.from_camera_angle_x(DEFAULT_ANGLE_X, *DEFAULT_SIZE))
    if dataset is not None and dataset.forward_facing and dataset.depth_bounds is not None:
        from drnerf.loaders import mean_camera

        ref = mean_camera(dataset.c2w)
        offset = (dataset.c2w[:, :3, 3] - ref[:3, 3]) @ ref[:3, :3]     # in its frame
        radius = float(np.percentile(np.linalg.norm(offset[:, :2], axis=1), 90))
        near, far = dataset.depth_bounds
        focus = ref[:3, 3] - ref[:3, 2] / (0.25 / near + 0.75 / far)
        return {"radius": radius if radius > 0 else 0.1 * near, "target": focus,
                "up": ref[:3, 1], "K": K, "sensor": ref,
                "depth": float(np.percentile(np.abs(offset[:, 2]), 90))}
    framing = recorded_framing(dataset.path) if dataset is not None else None
    if framing is not None:
        circle = recorded_sensor_circle(dataset.path)
        if circle is not None:
            return {"radius": circle["radius"], "target": circle["focus"],
                    "up": np.asarray(framing.up), "K": K, "sensor": circle["c2w"]}
        return {"radius": framing.radius, "target": np.asarray(framing.center),
                "up": np.asarray(framing.up), "K": K}
    target = np.zeros(3)
    if bounds is not None and bounds.aabb is not None:
        target = 0.5 * (np.asarray(bounds.aabb[0]) + np.asarray(bounds.aabb[1]))
    radius = 4.0
    if dataset is not None and len(dataset):
        radius = float(np.mean(np.linalg.norm(dataset.c2w[:, :3, 3] - target, axis=-1)))
    return {"radius": radius, "target": target, "up": np.array([0.0, 0.0, 1.0]), "K": K}


# ------------------------------------------------------------------------------------- rendering

def composite(rgb: np.ndarray, opacity: np.ndarray, bg) -> np.ndarray:
    """C + (1 - a) bg for premultiplied rgb [H, W, 3], opacity [H, W], bg 3 floats or None."""
    if bg is None:
        return rgb
    return rgb + (1.0 - opacity[..., None]) * np.asarray(bg, np.float32)


def linear_premultiplied(rgb: np.ndarray, opacity: np.ndarray, colorspace: str) -> np.ndarray:
    """Premultiplied linear RGB [H, W, 3] for the EXR, from premultiplied field colours.

    'linear': as is. 'srgb': a * srgb_to_linear(C / a) per pixel (0 where a < 1e-4).
    """
    from drnerf.io import srgb_to_linear

    if colorspace == "linear":
        return rgb
    straight = straight_alpha(rgb, opacity)
    return (srgb_to_linear(np.clip(straight, 0.0, None)) * opacity[..., None]).astype(np.float32)


def straight_alpha(rgb: np.ndarray, opacity: np.ndarray) -> np.ndarray:
    """C / a per pixel for premultiplied rgb [H, W, 3] (0 where a < 1e-4)."""
    a = opacity[..., None]
    return np.where(a > _MIN_OPACITY, rgb / np.maximum(a, _MIN_OPACITY), 0.0)


def display_rgb(rgb: np.ndarray, opacity: np.ndarray, bg, colorspace: str) -> np.ndarray:
    """sRGB-encoded composited image [H, W, 3] in [0, 1] (for PNGs and videos)."""
    from drnerf.io import linear_to_srgb

    img = composite(rgb, opacity, bg)
    if colorspace == "linear":
        img = linear_to_srgb(np.clip(img, 0.0, None))
    return np.clip(img, 0.0, 1.0)


def display_rgba(rgb: np.ndarray, opacity: np.ndarray, colorspace: str) -> np.ndarray:
    """sRGB straight-alpha RGBA [H, W, 4] in [0, 1] (the PNG when there is no background)."""
    straight = straight_alpha(rgb, opacity)
    rgb_out = display_rgb(straight.astype(np.float32), np.ones_like(opacity), None, colorspace)
    return np.concatenate([rgb_out, np.clip(opacity[..., None], 0.0, 1.0)], axis=-1)


def depth_colormap(depth: np.ndarray, opacity: np.ndarray, lo: float | None = None,
                   hi: float | None = None) -> np.ndarray:
    """Depth [H, W] as turbo colours [H, W, 3] in [0, 1], composited over white by opacity.

    Range [lo, hi] (default: 1st/99th percentile of depth where opacity > 0.5, or all
    visible pixels). Near is dark blue, far red.
    """
    from matplotlib import colormaps

    seen = depth[opacity > 0.5] if np.any(opacity > 0.5) else depth[opacity > _MIN_OPACITY]
    if lo is None or hi is None:
        if seen.size:
            p_lo, p_hi = np.percentile(seen, [1, 99])
        else:
            p_lo, p_hi = 0.0, 1.0
        lo = p_lo if lo is None else lo
        hi = p_hi if hi is None else hi
    x = np.clip((depth - lo) / max(hi - lo, 1e-8), 0.0, 1.0)
    colours = colormaps["turbo"](x)[..., :3]
    a = np.clip(opacity, 0.0, 1.0)[..., None]
    return (colours * a + (1.0 - a)).astype(np.float32)


def write_view(out_dir: Path, name: str, result: dict, bg, colorspace: str) -> dict:
    """Write the four files of one rendered view (module docstring); returns {kind: path}."""
    from drnerf.io import write_exr, write_png

    out_dir = Path(out_dir)
    rgb, a, z = result["rgb"], result["opacity"], result["depth"]
    lin = linear_premultiplied(rgb, a, colorspace)
    paths = {"png": out_dir / f"{name}.png", "exr": out_dir / f"{name}.exr",
             "depth": out_dir / "depth" / f"{name}.png",
             "opacity": out_dir / "opacity" / f"{name}.png"}
    write_png(paths["png"], display_rgb(rgb, a, bg, colorspace) if bg is not None
              else display_rgba(rgb, a, colorspace))
    write_exr(paths["exr"], {"R": lin[..., 0], "G": lin[..., 1], "B": lin[..., 2], "A": a, "Z": z},
              half=False)
    write_png(paths["depth"], depth_colormap(z, a))
    write_png(paths["opacity"], a)
    return paths


# ------------------------------------------------------------------------------------- video

def check_video_path(path, out_dir=None) -> Path:
    """The video path, validated: .mp4 or .gif, in an existing folder (or in ``out_dir``, the
    render's output folder, which the render creates)."""
    path = Path(path)
    if path.suffix.lower() not in VIDEO_SUFFIXES:
        raise UserError(f"--video '{path}': use a .mp4 or .gif file name")
    created = out_dir is not None and path.parent.resolve() == Path(out_dir).resolve()
    if not (path.parent.is_dir() or created):
        raise UserError(f"--video '{path}': folder '{path.parent}' does not exist")
    if path.is_dir():
        raise UserError(f"--video '{path}' is a folder: give the video's file name")
    return path


#: The keys of a ``transforms*.json`` frame that name a file of the dataset.
FRAME_FILE_KEYS = ("file_path", "mask_path", "depth_file_path")


def _frame_folders(folder: Path) -> set:
    """The folders that hold a dataset's own images: those its ``transforms*.json`` frames
    name (``file_path``, and nerfstudio's ``mask_path`` and ``depth_file_path``), and
    ``images*/`` and ``masks/`` beside an LLFF ``poses_bounds.npy`` or a COLMAP ``sparse/``."""
    import json

    out = set()
    for meta_path in folder.glob("transforms*.json"):
        try:
            frames = json.loads(meta_path.read_text()).get("frames") or []
        except (OSError, ValueError, AttributeError):
            continue
        for fr in frames:
            if not isinstance(fr, dict):
                continue
            out.update((folder / fr[key]).resolve().parent for key in FRAME_FILE_KEYS
                       if isinstance(fr.get(key), str))
    if (folder / "poses_bounds.npy").exists() or (folder / "sparse").exists():
        out.update(p.resolve() for p in folder.glob("images*") if p.is_dir())
        if (folder / "masks").is_dir():
            out.add((folder / "masks").resolve())
    return out


def inside_dataset(out_dir) -> Path | None:
    """The dataset folder whose own images a render into ``out_dir`` could overwrite: the
    folder (``out_dir`` itself or its parent) whose frames name images in ``out_dir``
    (``DATA/test``), when ``out_dir`` already holds images; None otherwise (a folder of
    earlier renders inside a dataset is fine)."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir() or not any(p.suffix.lower() in (".png", ".exr", ".jpg", ".jpeg")
                                       for p in out_dir.iterdir() if p.is_file()):
        return None
    here = out_dir.resolve()
    for folder in (here, here.parent):
        if here in _frame_folders(folder):
            return folder
    return None


def make_output_folder(out_dir) -> Path:
    """Create a render's output folder with its depth/ and opacity/ subfolders; UserError (one
    line) when ``out_dir`` is a file or cannot be created."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UserError(f"--out '{out_dir}' is a file: give a folder for the rendered views")
    data = inside_dataset(out_dir)
    if data is not None:
        raise UserError(f"--out '{out_dir}' holds images of the dataset '{data}': rendering "
                        "there would overwrite its ground truth; choose another folder")
    try:
        for sub in ("depth", "opacity"):
            (out_dir / sub).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create output folder '{out_dir}': "
                        f"{exc.strerror or exc}") from None
    return out_dir


def earlier_views_note(out_dir, names) -> str | None:
    """One line when ``out_dir`` holds view files (``*.png``, ``*.exr``) of names other than
    ``names`` (those this render wrote): an earlier render's, which ``drnerf compare`` of the
    folder would pair too; None when there are none."""
    keep = set(names)
    other = sorted({p.stem for p in Path(out_dir).iterdir()
                    if p.is_file() and p.suffix.lower() in (".png", ".exr")} - keep)
    if not other:
        return None
    shown = ", ".join(other[:3]) + (", ..." if len(other) > 3 else "")
    return (f"note: '{out_dir}' also holds {len(other)} view(s) this render did not write "
            f"({shown}), from an earlier render; drnerf compare of the folder pairs them too")


def _even(frame: np.ndarray) -> np.ndarray:
    """Pad a frame by edge replication to even width and height (H.264 with yuv420p needs it)."""
    h, w = frame.shape[:2]
    return np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")


def write_video(path, frames: list, fps: float = 24.0) -> Path:
    """Write uint8 frames [H, W, 3] as a video; returns the path written.

    ``.mp4``: H.264 through imageio-ffmpeg (frames padded to even sizes); when ffmpeg is not
    available the frames go to a ``.gif`` beside it instead (Pillow). ``.gif``: loops forever,
    1000 / fps ms per frame. Atomic.
    """
    import imageio.v3 as iio

    from drnerf.io import atomic_output

    path = check_video_path(path)
    if not frames:
        raise UserError(f"video '{path}': no frames to write")
    if path.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg
            imageio_ffmpeg.get_ffmpeg_exe()
        except (ImportError, RuntimeError):
            path = path.with_suffix(".gif")
        else:
            import imageio.v2 as iio2
            with atomic_output(path) as tmp:
                with iio2.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                     macro_block_size=1, quality=8) as writer:
                    for f in frames:
                        writer.append_data(_even(f))
            return path
    with atomic_output(path) as tmp:
        iio.imwrite(tmp, np.stack(frames), extension=".gif", duration=1000.0 / fps, loop=0)
    return path


# ------------------------------------------------------------------------------------- a run

def render_views(model, views: list, out_dir, bg="model", video=None, fps: float = 24.0,
                 chunk_samples: int | None = None, log=print, supersample: int = 1,
                 announce: str | None = None) -> dict:
    """Render every view of ``model`` (:class:`drnerf.model.Model`) and write its files;
    optionally a video of the sRGB frames. ``bg``: 'model' (the run's), None (straight-alpha
    PNGs) or 3 floats. ``supersample``: s x s rays per pixel, averaged (a box filter). A
    view too large for the free memory raises :class:`UserError` before anything is
    rendered. ``announce``: a line logged once the output is checked, before the first view.

    Returns ``{'views': [{name: paths}], 'video': path | None, 'seconds_per_view': float}``.
    """
    from drnerf.model import require_memory

    out_dir = Path(out_dir)
    if video is not None:
        video = check_video_path(video, out_dir)
    bg = model.bg if isinstance(bg, str) and bg == "model" else bg
    largest = max((v for v in views), key=lambda v: v.K.width * v.K.height, default=None)
    if largest is not None:
        frames = 3 * len(views) if video is not None else 0     # uint8 video frames kept
        require_memory(largest.K.width * largest.K.height * (WRITE_BYTES_PER_PIXEL + frames),
                       f"rendering a {largest.K.width}x{largest.K.height} view")
    make_output_folder(out_dir)
    if announce:
        log(announce)
    frames, written, t0 = [], [], time.perf_counter()
    for i, view in enumerate(views):
        result = model.render_camera(view.c2w, view.K, bg=None, chunk_samples=chunk_samples,
                                     supersample=supersample)
        written.append(write_view(out_dir, view.name, result, bg, model.colorspace))
        if video is not None:
            img = display_rgb(result["rgb"], result["opacity"], bg, model.colorspace)
            frames.append(np.round(img * 255.0).astype(np.uint8))
        log(f"  {view.name}: {view.K.width}x{view.K.height} "
            f"({i + 1}/{len(views)}, {time.perf_counter() - t0:.1f} s)")
    seconds = (time.perf_counter() - t0) / max(1, len(views))
    video_path = write_video(video, frames, fps) if video is not None else None
    note = earlier_views_note(out_dir, [v.name for v in views])
    if note is not None:
        log(note)
    return {"views": written, "video": video_path, "seconds_per_view": seconds}
