"""``drnerf view RUN|DATA``: a live web viewer of a dataset's cameras and a trained field.

See :mod:`drnerf.viewer.app`. The page is served from the installed ``viser`` package (no
internet needed); Ctrl-C (or SIGTERM) stops the server and exits with status 0.
"""
from __future__ import annotations

HELP = "Web viewer: a dataset's cameras, a trained run's live render (viser, in the browser)"

#: How often the loop looks for work when the browsers want nothing (seconds).
IDLE_S = 0.03


def add_arguments(parser) -> None:
    parser.add_argument("target", metavar="RUN|DATA",
                        help="a run folder (checkpoint.json) or a dataset folder "
                             "(transforms_*.json, transforms.json or poses_bounds.npy)")
    parser.add_argument("--port", type=int, default=8080, help="port to listen on (default 8080)")
    parser.add_argument("--host", default="127.0.0.1",
                        help="address to listen on (default 127.0.0.1: this machine only)")
    parser.add_argument("--data", default=None, metavar="DATA",
                        help="dataset whose cameras to show with a run (default: the one "
                             "the run records)")
    parser.add_argument("--resolution", type=int, default=None, metavar="H",
                        help="height in pixels of the still render (default: the dataset's "
                             "image height within [64, 400]; 200 without a dataset)")


def resolve_target(target, data=None) -> tuple:
    """``(model or None, dataset path or None, note)`` for a run folder / checkpoint file or
    a dataset folder; UserError for anything else."""
    from pathlib import Path

    from drnerf.errors import UserError
    from drnerf.loaders import detect_format

    path = Path(target)
    if not path.exists():
        raise UserError(f"'{target}' does not exist: give a run folder (drnerf train --out) "
                        "or a dataset folder")
    is_run = path.is_file() or (path / "checkpoint.json").exists() or \
        (path / "config.json").exists()
    if not is_run:
        detect_format(path)                       # UserError when not a dataset either
        return None, path, f"dataset {path}"
    from drnerf.model import load_model

    if data is not None and not Path(data).is_dir():
        raise UserError(f"--data '{data}' is not a folder: give the dataset to show the "
                        "cameras of, or leave --data out")
    model = load_model(path)
    data = data if data is not None else model.record.data
    if data is None or not Path(data).is_dir():
        return model, None, (f"run {path} (step {model.record.step}); its dataset "
                             f"{data!r} was not found (pass --data DATA to show the cameras)")
    return model, Path(data), f"run {path} (step {model.record.step}), dataset {data}"


def start_viewer(host: str, port: int, model, data, out_dir, resolution=None,
                 downscale: int = 1):
    """A running :class:`drnerf.viewer.app.Viewer` showing ``data``'s cameras (if any) and
    ``model`` (if any)."""
    from drnerf.viewer.app import Viewer, load_splits

    splits = load_splits(data, downscale) if data is not None else {}
    for ds in splits.values() if model is not None else ():
        model.move_into_run_frame(ds)
    viewer = Viewer(host, port)
    viewer.show_dataset(splits, aabb=None if model is None else model.aabb)
    if model is not None:
        if resolution is None:
            h = next(iter(splits.values())).height if splits else 200
            resolution = max(64, min(400, h))
        viewer.attach_model(model, out_dir, height=resolution)
    return viewer


def run(args) -> int:
    import signal
    import time

    from drnerf.errors import UserError
    from drnerf.viewer.app import check_port_free

    if args.resolution is not None and not 8 <= args.resolution <= 1024:
        raise UserError(f"--resolution must be between 8 and 1024 pixels, got {args.resolution}")
    check_port_free(args.host, args.port)
    model, data, note = resolve_target(args.target, args.data)
    out_dir, downscale = None, 1
    if model is not None:
        from drnerf.checkpoint import checkpoint_paths

        out_dir = checkpoint_paths(args.target)[0].parent / "views"
        downscale = int(model.record.downscale)
    viewer = start_viewer(args.host, args.port, model, data, out_dir, args.resolution, downscale)
    stop = []
    old = signal.signal(signal.SIGTERM, lambda *_: stop.append("SIGTERM"))
    print(f"drnerf view: {note}", flush=True)
    print(f"open {viewer.url} in a browser (Ctrl-C to stop)", flush=True)
    try:
        while not stop:
            if viewer.poll() < 0.005:             # nothing to do: wait a little
                time.sleep(IDLE_S)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, old)
        viewer.close()
    print("drnerf view: stopped", flush=True)
    return 0
