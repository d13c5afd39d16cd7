"""``drnerf render RUN --out DIR``: render a trained run's test/val/train views or an orbit.

Per view: ``<name>.png`` (sRGB, composited on the run's background), ``<name>.exr`` (linear
RGBA premultiplied + Z depth), ``depth/<name>.png`` (colour-mapped), ``opacity/<name>.png``;
with ``--video`` an .mp4 (imageio-ffmpeg) or .gif of the frames. See :mod:`drnerf.views`.
"""
from __future__ import annotations

HELP = "Render a trained run: dataset views or an orbit (PNG, EXR + depth, opacity, video)"


def add_arguments(parser) -> None:
    parser.add_argument("run", metavar="RUN", help="run folder (or its checkpoint.json/.npz)")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder (created if missing)")
    parser.add_argument("--split", choices=["test", "val", "train"], default=None,
                        help="render the cameras of this dataset split (default: test, "
                             "unless --orbit is given)")
    parser.add_argument("--scene", default=None, metavar="SCENE.xml",
                        help="render the perspective sensors of this Mitsuba scene file through "
                             "mi.render and the nerf integrator (files r_0, r_1, ... like the "
                             "dataset's 'scene' split; size: --width or --height with the "
                             "sensor's aspect, else the dataset's resolution)")
    parser.add_argument("-D", action="append", default=[], metavar="NAME=VALUE",
                        dest="define", help="with --scene: set the scene file's $NAME (as "
                        "Mitsuba's -D); repeat for more")
    parser.add_argument("--poses", default=None, metavar="FILE.json",
                        help="render the cameras of a JSON file: a transforms file (frames "
                             "with transform_matrix; camera_angle_x or fl_x, w, h, else the "
                             "dataset's camera) or a nerfstudio viewer camera path "
                             "(camera_path with camera_to_world and fov), in the dataset's "
                             "world frame")
    parser.add_argument("--frame", choices=["run", "data"], default="run",
                        help="the world frame of --poses: run (default: the run's, that of "
                             "its dataset as loaded) or data (that of the dataset's files: "
                             "for LLFF and COLMAP captures, which drnerf puts upright, "
                             "COLMAP's own frame in OpenGL axes)")
    parser.add_argument("--orbit", type=int, default=None, metavar="N",
                        help="render N frames on a circle around the scene instead (for a "
                             "dataset of views around a scene's sensor: the circle about the "
                             "sensor its test views lie on; for a forward-facing capture, LLFF "
                             "data: a spiral about its mean camera; --elevation does not apply "
                             "to either)")
    parser.add_argument("--elevation", type=float, default=None, metavar="DEG",
                        help="orbit elevation in degrees above the plane normal to the "
                             "dataset's up axis (the one drnerf dataset recorded, else +Z; "
                             "default 30)")
    parser.add_argument("--radius", type=float, default=None, metavar="R",
                        help="orbit radius about the dataset's centre (default: the camera "
                             "distance drnerf dataset recorded, else the mean camera distance "
                             "of the dataset, else 4; views around a sensor: the radius of "
                             "their circle; a forward-facing capture: of its spiral)")
    parser.add_argument("--width", type=int, default=None, metavar="W",
                        help="image width (default: the dataset's; height keeps the aspect)")
    parser.add_argument("--height", type=int, default=None, metavar="H",
                        help="image height (default: the dataset's; width keeps the aspect)")
    parser.add_argument("--video", default=None, metavar="FILE",
                        help="also write the frames as a video: FILE.mp4 (H.264 via "
                             "imageio-ffmpeg; .gif if ffmpeg is missing) or FILE.gif")
    parser.add_argument("--fps", type=float, default=24.0, help="video frame rate (default 24)")
    parser.add_argument("--data", default=None, metavar="DATA",
                        help="dataset folder (default: the one recorded in the checkpoint)")
    parser.add_argument("--bg", default=None, choices=["white", "black", "none"],
                        help="background for the PNGs/video (default: the run's evaluation "
                             "background)")
    parser.add_argument("--limit", type=int, default=None, metavar="K",
                        help="render only the first K views of the split")
    parser.add_argument("--n-samples", type=int, default=None, metavar="S",
                        help="samples per ray (default: the run's sampler)")
    parser.add_argument("--supersample", type=int, default=1, metavar="S",
                        help="average S x S rays per pixel through its sub-pixel centres (a "
                             "box filter, as Mitsuba's ground truth with a box rfilter; "
                             "default 1: the pixel centre)")
    parser.add_argument("--chunk-samples", type=int, default=1 << 21, metavar="M",
                        help="samples evaluated at a time; lower it to save memory "
                             "(default 2097152: an 800x800 frame then needs ~0.5 GB)")


def run(args) -> int:
    import math
    from pathlib import Path

    from drnerf.config import check_supersample, parse_background
    from drnerf.errors import UserError
    from drnerf.model import load_model
    from drnerf.views import MAX_SAMPLES_PER_RAY, check_video_path, render_views

    if args.n_samples is not None and not 1 <= args.n_samples <= MAX_SAMPLES_PER_RAY:
        raise UserError(f"--n-samples must be in [1, {MAX_SAMPLES_PER_RAY}], got "
                        f"{args.n_samples}")
    check_supersample(args.supersample)
    if args.scene is not None and args.poses is not None:
        raise UserError("give either --scene or --poses, not both")
    if args.frame != "run" and args.poses is None:
        raise UserError("--frame is the frame of --poses: give --poses FILE.json with it")
    if args.define and args.scene is None:
        raise UserError("-D sets a parameter of the --scene file: give --scene SCENE.xml")
    if args.scene is not None:
        from drnerf.scene_sensors import run_render_command
        return run_render_command(args)
    given = [f"--{k}" for k in ("split", "orbit", "poses") if getattr(args, k) is not None]
    if len(given) > 1:
        raise UserError(f"give one of --split, --orbit and --poses, not {' and '.join(given)}")
    if args.limit is not None and args.limit < 1:
        raise UserError(f"--limit must be positive, got {args.limit}")
    if args.chunk_samples < 1:
        raise UserError(f"--chunk-samples must be positive, got {args.chunk_samples}")
    if not (math.isfinite(args.fps) and args.fps > 0):
        raise UserError(f"--fps must be a positive number of frames per second, got {args.fps}")
    if args.video is not None:
        check_video_path(args.video, args.out)
    model = load_model(args.run)
    if args.n_samples is not None:
        model = model.with_n_samples(args.n_samples)
    bg = "model" if args.bg is None else parse_background(args.bg, "--bg")
    views = _views(args, model)
    out = Path(args.out)
    result = render_views(model, views, out, bg, video=args.video, fps=args.fps,
                          chunk_samples=args.chunk_samples, supersample=args.supersample,
                          announce=f"rendering {len(views)} view(s) of '{args.run}' (step "
                                   f"{model.record.step}) into {out}")
    print(f"done: {len(views)} view(s), {result['seconds_per_view']:.2f} s per view; "
          f"files in {out}" + (f"; video {result['video']}" if result["video"] else ""))
    return 0


def _dataset_path(args, record, required: bool):
    from pathlib import Path

    from drnerf.errors import UserError

    data = args.data if args.data is not None else record.data
    if data is None or not Path(data).is_dir():
        if required:
            where = "--data" if args.data is not None else "the checkpoint"
            raise UserError(f"dataset folder {str(data)!r} (from {where}) not found: pass "
                            "--data DATA to render its cameras, or use --orbit N")
        return None
    return data


def _in_run_frame(model, data, split, kw, say: bool = False):
    """Split ``split`` of ``data`` with its cameras in the run's world frame
    (:meth:`drnerf.model.Model.move_into_run_frame`); ``say``: print a note when they move."""
    from drnerf.loaders import load_dataset

    if say:
        from drnerf.train import other_scene_note

        note = other_scene_note(data, model.record.data)
        if note:
            print(note)
    ds = load_dataset(data, split, **kw)
    if model.move_into_run_frame(ds) and say:
        from drnerf.model import moved_cameras_note

        print(moved_cameras_note(data))
    return ds


#: ``--elevation`` of an orbit about the dataset's box, in degrees.
DEFAULT_ELEVATION = 30.0


def _first_split(args, model, kw):
    """The run's dataset's first split of test, val, train (None without a dataset or split),
    in the run's frame: the camera and framing that orbits and camera paths fall back on."""
    from drnerf.loaders import has_split

    data = _dataset_path(args, model.record, required=False)
    if data is None:
        return None
    split = next((s for s in ("test", "val", "train") if has_split(data, s)), None)
    return _in_run_frame(model, data, split, kw) if split else None


def _views(args, model) -> list:
    from drnerf.loaders import has_split
    from drnerf.errors import UserError
    from drnerf.views import (orbit_defaults, orbit_views, resize_intrinsics,
                              sensor_circle_views, split_views)

    rec = model.record
    kw = dict(downscale=rec.downscale, colorspace=rec.colorspace)
    if args.poses is not None:
        return _path_views(args, model, kw)
    if args.orbit is None:
        split = args.split or "test"
        data = _dataset_path(args, rec, required=True)
        if not has_split(data, split):
            raise UserError(f"dataset '{data}' has no {split!r} split: choose another --split")
        views = split_views(_in_run_frame(model, data, split, kw, say=True), args.width,
                            args.height)
        return views[:args.limit] if args.limit else views
    from pathlib import Path

    first = _first_split(args, model, kw)
    if first is None and args.data is None and rec.data and not Path(rec.data).is_dir():
        print(f"note: the run's dataset '{rec.data}' was not found, so the orbit does not "
              "follow its framing: up +Z about the box's centre (give --data DATA for it)")
    d = orbit_defaults(first, model.bounds)
    radius = args.radius if args.radius is not None else d["radius"]
    K = resize_intrinsics(d["K"], args.width, args.height)
    if "sensor" in d:
        if args.elevation is not None:
            what = "a spiral about the capture's mean camera" if "depth" in d else \
                "the circle about the scene's sensor its test views lie on"
            print(f"note: --elevation {args.elevation:g} is not used: the orbit of this run's "
                  f"dataset is {what}")
        return sensor_circle_views(args.orbit, d["sensor"], d["target"], radius, K,
                                   d.get("depth", 0.0))
    return orbit_views(args.orbit, DEFAULT_ELEVATION if args.elevation is None else
                       args.elevation, radius, K, d["target"], d["up"])


def _path_views(args, model, kw) -> list:
    """The cameras of ``--poses FILE`` (:func:`drnerf.camera_path.read_cameras`), sized
    by --width/--height; where the file gives no image size or field of view, the run's
    dataset's first camera (else 200x200 at Blender's default field of view) gives them."""
    import numpy as np

    from drnerf.camera import is_mirrored
    from drnerf.camera_path import read_cameras
    from drnerf.errors import UserError
    from drnerf.views import orbit_defaults, resize_intrinsics, View

    fallback = orbit_defaults(_first_split(args, model, kw), model.bounds)["K"]
    to_run = model.data_frame() if args.frame == "data" else np.eye(4)
    views = [View(v.name, to_run @ v.c2w, resize_intrinsics(v.K, args.width, args.height))
             for v in read_cameras(args.poses, fallback_K=fallback, mirrored_ok=True)]
    views = views[:args.limit] if args.limit else views
    mirrored = sum(is_mirrored(v.c2w) for v in views)
    if mirrored:
        print(f"note: {mirrored} of the {len(views)} cameras of --poses {args.poses} are "
              "mirrored (left-handed: determinant < 0, as a Mitsuba sensor with a negative "
              "scale), rendered as Mitsuba renders them: the image mirrored")
    if args.video is not None and len({(v.K.width, v.K.height) for v in views}) > 1:
        raise UserError(f"--poses {args.poses}: the cameras have different image sizes, so "
                        "they make no video: give --width and --height, or drop --video")
    return views
