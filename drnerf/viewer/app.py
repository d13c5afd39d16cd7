"""The web viewer: a viser server showing a dataset's cameras and a Model's live render.

Threads: viser runs its own web server thread; its callbacks (camera moves, buttons,
toggles) only record what the browser asked for. All Dr.Jit work — renders, densities,
samples — happens in :meth:`Viewer.poll`, called by the thread that owns the model (the
``drnerf view`` loop, or the trainer between two steps), so the model is only ever read, by
its owner's thread.

Progressive rendering: while a browser camera moves (updated within ``STILL_S`` seconds) the
view renders at 1/``LOW_RES_DIVISOR`` of the chosen resolution; once it stops, at the full
resolution, once per (camera, settings, model version).
"""
from __future__ import annotations

import copy
import dataclasses
import os
import socket
import threading
import time
from pathlib import Path

import numpy as np

from drnerf.dataset import SCENE_SPLIT
from drnerf.errors import UserError
from drnerf.viewer.display import MODES, background_in_model_space, display_image
from drnerf.viewer.geometry import (BrowserCamera, box_edges, browser_camera_from_pose,
                                    camera_path_dict, frustum_scale, interpolate_keyframes,
                                    orbit_start, pose_from_browser_camera, random_pixel_rays,
                                    thumbnail, up_direction, weight_colours)

#: Frustum colours per split (RGB 0-255).
SPLIT_COLOURS = {"train": (230, 70, 30), "val": (40, 170, 60), "test": (40, 90, 230),
                 "scene": (0, 190, 200)}
STILL_S = 0.3
LOW_RES_DIVISOR = 4
#: Largest number of occupied cells drawn (an evenly strided subset beyond it).
MAX_GRID_POINTS = 60000
BATCH_RAYS, BATCH_SAMPLES = 64, 48
#: While training, the grid and the batch's samples are redrawn at most this often (s).
REFRESH_S = 5.0


def free_camera_view(model):
    """The model as the viewer renders it: a shallow copy whose rays are bounded by the scene
    box alone (a browser camera may stand anywhere, so the dataset's near/far planes, measured
    from the dataset's cameras, do not apply), with its own shallow copy of the sampler (so
    rendering never touches the owner's sampler attributes). Field and grid are shared, read
    only."""
    view = copy.copy(model)
    view.bounds = type(model.bounds)(near=None, far=None,
                                     aabb=np.asarray(model.field_aabb).tolist())
    view.sampler = copy.copy(model.sampler)
    return view


def check_port_free(host: str, port: int) -> None:
    """UserError (one line) when ``host:port`` cannot be bound (in use, or not an address).
    The probe binds as the server will (``SO_REUSEADDR``, asyncio's default on POSIX), so the
    connections a viewer stopped a moment ago leaves waiting (TIME_WAIT) do not count as the
    port being in use; a server listening there still does."""
    if not 0 < int(port) < 65536:
        raise UserError(f"--port {port}: choose a port between 1 and 65535")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        if hasattr(socket, "SO_REUSEADDR") and os.name == "posix":
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, int(port)))
        except OSError as exc:
            raise UserError(f"cannot listen on {host}:{port} ({exc.strerror or exc}): the port "
                            "is in use or the address is not local; pass another --port") from None


@dataclasses.dataclass
class _ClientView:
    """What one browser tab shows: its camera, when it last moved, the last image's key."""

    camera: BrowserCamera | None = None
    height: int = 0
    moved_at: float = 0.0
    shown: tuple | None = None
    shown_at: float = 0.0


class Viewer:
    """A viser server on ``host:port`` (127.0.0.1 by default); see the module docstring."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, title: str = "drnerf"):
        import viser

        check_port_free(host, port)
        self.server = viser.ViserServer(host=host, port=int(port), label=title, verbose=False)
        if self.server.get_port() != int(port):
            self.server.stop()
            raise UserError(f"port {port} on {host} is in use: pass another --port")
        self.host, self.port = host, int(port)
        # no share button: it would open a tunnel to a public relay
        self.server.gui.configure_theme(show_share_button=False, show_logo=False)
        self.model, self.version, self.out_dir = None, 0, None
        #: Images rendered so far (live views and saved ones).
        self.renders = 0
        self._clients: dict[int, _ClientView] = {}
        self._lock = threading.Lock()
        self._saves: list[int] = []
        #: Keyframes of the camera path being built (browser cameras, in order).
        self.keyframes: list[BrowserCamera] = []
        self._frustum_scale = 0.1
        self._train_cams = None
        self._drawn = {"grid": None, "rays": None}          # version and time drawn
        self._handles = {}
        self.gui = {}
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def n_clients(self) -> int:
        with self._lock:
            return len(self._clients)

    # ------------------------------------------------------------------ browser callbacks
    def _connect(self, client) -> None:
        with self._lock:
            self._clients[client.client_id] = _ClientView()

        @client.camera.on_update
        def _(cam) -> None:
            snap = BrowserCamera(np.array(cam.wxyz, np.float64), np.array(cam.position, np.float64),
                                 float(cam.fov), float(cam.aspect))
            with self._lock:
                view = self._clients.get(client.client_id)
                if view is not None:
                    view.camera, view.height = snap, int(cam.image_height)
                    view.moved_at = time.monotonic()

    def _disconnect(self, client) -> None:
        with self._lock:
            self._clients.pop(client.client_id, None)

    # ------------------------------------------------------------------ the dataset
    def show_dataset(self, splits: dict, aabb=None) -> None:
        """Frustums (split-coloured, image thumbnails; a click moves the camera there), the
        scene box, world axes and the up direction. ``splits``: {name: drnerf Dataset}."""
        scene = self.server.scene
        all_c2w = np.concatenate([ds.c2w for ds in splits.values()]) if splits else np.zeros((0, 4, 4))
        box = np.asarray(aabb if aabb is not None else _dataset_box(splits), np.float64)
        centre = 0.5 * (box[0] + box[1])
        size = float(np.max(box[1] - box[0]))
        self._frustum_scale = frustum_scale(all_c2w, centre)
        self._add_frustums(splits, self._frustum_scale)
        if "train" in splits:
            self._train_cams = (splits["train"].c2w, splits["train"].intrinsics)
        scene.add_line_segments("/scene_box", box_edges(box), (90, 90, 90), thickness=1.5,
                                thickness_units="screen")
        scene.add_frame("/world_axes", axes_length=0.3 * size, axes_radius=0.01 * size)
        up = up_direction(all_c2w)
        scene.set_up_direction(tuple(float(v) for v in up))
        scene.add_line_segments("/up", np.array([[centre, centre + 0.6 * size * up]], np.float32),
                                (230, 200, 0), thickness=4.0, thickness_units="screen")
        scene.add_label("/up/label", "up", position=tuple(centre + 0.65 * size * up))
        start, target, fov = orbit_start(all_c2w, centre, up), centre, float(np.radians(60.0))
        circle = _sensor_circle(splits)
        if circle is not None:   # views around a scene's sensor (a room): start at the sensor
            start, target = circle["c2w"][:3, 3], circle["focus"]
        if SCENE_SPLIT in splits and len(splits[SCENE_SPLIT]):   # the scene file's own camera
            start, target, fov = scene_camera_start(splits[SCENE_SPLIT], centre,
                                                    None if circle is None else circle["focus"])
        cam = self.server.initial_camera
        cam.position, cam.look_at = tuple(float(v) for v in start), tuple(float(v) for v in target)
        cam.up = tuple(float(v) for v in up)
        cam.fov = fov

    def _add_frustums(self, splits: dict, scale: float) -> None:
        for split, ds in splits.items():
            for i in range(len(ds)):
                cam = browser_camera_from_pose(ds.c2w[i], ds.intrinsics[i])
                h = self.server.scene.add_camera_frustum(
                    f"/cameras/{split}/{i}", cam.fov_y, cam.aspect, scale=scale,
                    color=SPLIT_COLOURS.get(split, (128, 128, 128)),
                    image=thumbnail(ds.images[i]), wxyz=cam.wxyz, position=cam.position,
                    thickness=1.5, thickness_units="screen")
                h.on_click(lambda event, cam=cam: self._go_to(event.client, cam))

    def _go_to(self, client, cam: BrowserCamera) -> None:
        """Put the browser's camera on a dataset camera (pose and field of view)."""
        if client is None:
            return
        with client.atomic():
            client.camera.fov = cam.fov_y
            client.camera.position = cam.position
            client.camera.wxyz = cam.wxyz

    # ------------------------------------------------------------------ the model and its GUI
    def attach_model(self, model, out_dir=None, height: int = 200,
                     refresh_s: float | None = None) -> None:
        """Render ``model`` live; "render this view" writes into ``out_dir`` (None: no
        button). ``refresh_s`` (a model that changes, i.e. training): a still view follows the
        model at most this often (a control in the panel)."""
        gui = self.server.gui
        model = free_camera_view(model)
        self.model, self.out_dir = model, None if out_dir is None else Path(out_dir)
        bg = model.bg if model.bg is not None else (1.0, 1.0, 1.0)
        from drnerf.io import linear_to_srgb
        bg_disp = linear_to_srgb(np.asarray(bg)) if model.colorspace == "linear" else np.asarray(bg)
        self.gui["mode"] = gui.add_dropdown("Render", MODES, initial_value="RGB")
        self.gui["bg"] = gui.add_rgb("Background", tuple(int(round(255 * float(c)))
                                                           for c in np.clip(bg_disp, 0, 1)))
        self.gui["res"] = gui.add_slider("Resolution (px)", 8, 1024, 8, int(height))
        self.gui["grid"] = gui.add_checkbox("Occupancy grid", False,
                                            disabled=model.occupied_cells() is None)
        self.gui["rays"] = gui.add_checkbox("Rays and samples", False,
                                            disabled=self._train_cams is None,
                                            hint="one batch of training rays; samples "
                                                 "coloured by weight")
        if refresh_s is not None:
            self.gui["refresh"] = gui.add_slider(
                "Refresh (s)", 1.0, 60.0, 1.0, float(refresh_s),
                hint="while training, a still view re-renders at most this often")
        if self.out_dir is not None:
            button = gui.add_button("Render this view")
            button.on_click(lambda event: self._queue_save(event.client_id))
            with gui.add_folder("Camera path"):
                self.gui["keys"] = gui.add_markdown("No keyframes")
                add = gui.add_button("Add keyframe", hint="the current view")
                add.on_click(lambda event: self.add_keyframe(event.client_id))
                clear = gui.add_button("Clear keyframes")
                clear.on_click(lambda event: self.clear_keyframes())
                self.gui["path_frames"] = gui.add_slider("Path frames", 2, 1200, 1, 120)
                save = gui.add_button("Save camera path",
                                      hint="for drnerf render RUN --poses FILE --video F.mp4")
                save.on_click(lambda event: self.save_camera_path(event.client_id))

    # ------------------------------------------------------------------ camera paths
    def add_keyframe(self, client_id: int) -> BrowserCamera | None:
        """Append the tab's current camera to the path's keyframes (drawn as a frustum)."""
        with self._lock:
            view = self._clients.get(client_id)
            cam = None if view is None else view.camera
            if cam is not None:
                self.keyframes.append(cam)
            n = len(self.keyframes)
        if cam is None:
            return None
        self._handles[f"key{n}"] = self.server.scene.add_camera_frustum(
            f"/camera_path/{n - 1}", cam.fov_y, cam.aspect, scale=self._frustum_scale,
            color=(200, 40, 200), wxyz=cam.wxyz, position=cam.position, thickness=2.0,
            thickness_units="screen")
        self._show_keyframes()
        return cam

    def clear_keyframes(self) -> None:
        with self._lock:
            self.keyframes = []
        for name in [k for k in self._handles if k.startswith("key")]:
            self._handles.pop(name).remove()
        self._show_keyframes()

    def _show_keyframes(self) -> None:
        if "keys" in self.gui:
            n = len(self.keyframes)
            self.gui["keys"].content = f"{n} keyframe{'s' if n != 1 else ''}" if n else \
                "No keyframes"

    def save_camera_path(self, client_id: int | None = None) -> Path | None:
        """Write the keyframes, interpolated into the "Path frames" count
        (:func:`drnerf.viewer.geometry.interpolate_keyframes`) at the chosen resolution, as a
        camera path (:func:`drnerf.viewer.geometry.camera_path_dict`, plus the keyframes) to
        ``<out_dir>/camera_path_<date-time>.json``; None, with a notification, with fewer than
        2 keyframes."""
        from drnerf.io import write_json

        with self._lock:
            keys = list(self.keyframes)
        client = self.server.get_clients().get(client_id) if client_id is not None else None
        if len(keys) < 2:
            if client is not None:
                client.add_notification("Camera path", "add at least 2 keyframes first",
                                        auto_close_seconds=5.0)
            return None
        height = int(self.gui["res"].value)
        doc = camera_path_dict(interpolate_keyframes(keys, int(self.gui["path_frames"].value)),
                               height)
        doc["keyframes"] = camera_path_dict(keys, height)["camera_path"]
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = self.out_dir / f"{_unused_name(self.out_dir, 'camera_path', '.json')}.json"
        write_json(path, doc, allow_nan=False)
        print(f"saved camera path {path} ({len(doc['camera_path'])} frames): render it with "
              f"drnerf render RUN --poses {path} --video path.mp4", flush=True)
        if client is not None:
            client.add_notification("Saved", str(path), auto_close_seconds=5.0)
        return path

    def _queue_save(self, client_id: int) -> None:
        with self._lock:
            self._saves.append(client_id)

    def set_version(self, version: int) -> None:
        """The model changed (a training step): views re-render when their turn comes."""
        self.version = int(version)

    # ------------------------------------------------------------------ work, on the owner's thread
    def poll(self) -> float:
        """Do what the browsers are waiting for (renders, saves, overlays); returns seconds
        spent. Call from the thread that owns the model."""
        if self.model is None:
            return 0.0
        t0 = time.perf_counter()
        with self._lock:
            saves, self._saves = self._saves, []
            views = {cid: dataclasses.replace(v) for cid, v in self._clients.items()}
        for cid in saves:
            if cid in views and views[cid].camera is not None:
                self._save_view(cid, views[cid])
        self._overlays()
        for cid, view in views.items():
            self._refresh(cid, view)
        return time.perf_counter() - t0

    def _settings(self) -> tuple:
        return (self.gui["mode"].value, tuple(int(c) for c in self.gui["bg"].value),
                int(self.gui["res"].value))

    def _refresh(self, cid: int, view: _ClientView) -> None:
        if view.camera is None:
            return
        moving = time.monotonic() - view.moved_at < STILL_S
        cam = view.camera
        base = (tuple(np.round(cam.wxyz, 6)), tuple(np.round(cam.position, 6)),
                round(cam.fov_y, 6), round(cam.aspect, 4), self._settings(), self.version)
        if view.shown == (base, "full") or (moving and view.shown == (base, "low")):
            return
        if (not moving and "refresh" in self.gui and view.shown is not None
                and view.shown[1] == "full" and view.shown[0][:-1] == base[:-1]
                and time.monotonic() - view.shown_at < float(self.gui["refresh"].value)):
            return                                   # only the model changed: not yet
        key = (base, "low" if moving else "full")
        full = int(self.gui["res"].value)
        height = max(8, full // LOW_RES_DIVISOR) if moving else full
        img = self._render(cam, height)
        client = self.server.get_clients().get(cid)
        if client is None:
            return
        client.scene.set_background_image(img, format="jpeg", jpeg_quality=90)
        with self._lock:
            if cid in self._clients:
                self._clients[cid].shown, self._clients[cid].shown_at = key, time.monotonic()

    def _render(self, cam: BrowserCamera, height: int, raw: bool = False):
        c2w, K = pose_from_browser_camera(cam, height)
        mode, bg_u8, _ = self._settings()
        model = self.model
        if not raw and mode != "RGB" and getattr(model, "environment", None) is not None:
            model = model.without_environment()    # depth and opacity of the field itself
        out = model.render_camera(c2w, K, bg=None)
        self.renders += 1
        if raw:
            return out
        bg = background_in_model_space(bg_u8, self.model.colorspace)
        return display_image(out, mode, bg, self.model.colorspace)

    def _save_view(self, cid: int, view: _ClientView) -> None:
        from drnerf.views import write_view

        out = self._render(view.camera, int(self.gui["res"].value), raw=True)
        bg = background_in_model_space(self._settings()[1], self.model.colorspace)
        for sub in ("depth", "opacity"):
            (self.out_dir / sub).mkdir(parents=True, exist_ok=True)
        name = _unused_name(self.out_dir, "view", ".png")
        paths = write_view(self.out_dir, name, out, bg, self.model.colorspace)
        print(f"saved {paths['png']} and {paths['exr']}", flush=True)
        client = self.server.get_clients().get(cid)
        if client is not None:
            client.add_notification("Saved", f"{paths['png']}\n{paths['exr']}",
                                    auto_close_seconds=5.0)

    def _overlays(self) -> None:
        for name, draw in (("grid", self._draw_grid), ("rays", self._draw_rays)):
            want = bool(self.gui[name].value)
            drawn = self._drawn[name]
            if not want:
                if name in self._handles:
                    self._handles.pop(name).remove()
                    self._drawn[name] = None
                continue
            stale = drawn is None or (drawn[0] != self.version
                                      and time.monotonic() - drawn[1] > REFRESH_S)
            if stale:
                draw()
                self._drawn[name] = (self.version, time.monotonic())

    def _draw_grid(self) -> None:
        cells = self.model.occupied_cells()
        if cells is None:
            return
        if len(cells) > MAX_GRID_POINTS:
            cells = cells[::int(np.ceil(len(cells) / MAX_GRID_POINTS))]
        box = self.model.aabb
        size = float(np.max(box[1] - box[0])) / 128.0
        self._handles["grid"] = self.server.scene.add_point_cloud(
            "/occupancy", cells.astype(np.float32), (255, 140, 0), point_size=size)

    def _draw_rays(self) -> None:
        from drnerf.viewer.samples import batch_samples

        o, d = random_pixel_rays(*self._train_cams, BATCH_RAYS, seed=self.version)
        s = batch_samples(self.model, o, d, BATCH_SAMPLES)
        scene = self.server.scene
        self._handles["rays"] = scene.add_frame("/batch", show_axes=False)
        scene.add_line_segments("/batch/rays", s["segments"], (150, 150, 150), thickness=1.0,
                                thickness_units="screen")
        size = float(np.max(self.model.aabb[1] - self.model.aabb[0])) / 150.0
        scene.add_point_cloud("/batch/samples", s["points"], weight_colours(s["weights"]),
                              point_size=size)

    def close(self) -> None:
        self.server.stop()


def _unused_name(folder: Path, prefix: str, suffix: str) -> str:
    """``<prefix>_<date-time>`` (then ``_1``, ``_2``, ...) with no ``<name><suffix>`` in
    ``folder`` yet."""
    name, k = time.strftime(f"{prefix}_%Y%m%d-%H%M%S"), 1
    while (folder / f"{name}{suffix}").exists():
        name, k = f"{time.strftime(f'{prefix}_%Y%m%d-%H%M%S')}_{k}", k + 1
    return name


def _dataset_box(splits: dict) -> np.ndarray:
    """The scene box of the first split that has one, else [-1.5, 1.5]^3."""
    for ds in splits.values():
        if ds.aabb is not None:
            return np.asarray(ds.aabb, np.float64).reshape(2, 3)
    return np.array([[-1.5] * 3, [1.5] * 3])


def _sensor_circle(splits: dict):
    """The recorded circle about the scene's sensor of a dataset of views around it
    (:func:`drnerf.loaders.recorded_sensor_circle`), else None."""
    from drnerf.loaders import recorded_sensor_circle

    for ds in splits.values():
        if getattr(ds, "path", None) is not None:
            return recorded_sensor_circle(ds.path)
    return None


def scene_camera_start(ds, centre, focus=None) -> tuple:
    """The first viewpoint on the first of a scene file's own cameras (``ds``, the dataset's
    ``scene`` split): (position, look-at point, vertical field of view in radians). The
    look-at point lies on the camera's axis, as far as ``focus`` (else the box centre
    ``centre``) lies along it, at least 1e-3 of the way to the centre."""
    c2w = np.asarray(ds.c2w[0], np.float64)
    position, forward = c2w[:3, 3], -c2w[:3, 2]             # OpenGL: the camera looks down -Z
    aim = np.asarray(centre if focus is None else focus, np.float64) - position
    depth = max(float(aim @ forward), 1e-3 * float(np.linalg.norm(aim)), 1e-6)
    fov = browser_camera_from_pose(c2w, ds.intrinsics[0]).fov_y
    return position, position + depth * forward, float(fov)


@dataclasses.dataclass
class DisplaySplit:
    """A split as the viewer draws it, of images of several sizes (the scene split of a
    scene whose sensors' films differ): poses, cameras and the images of the thumbnails,
    with the attributes of a :class:`drnerf.loaders.Dataset` the viewer reads."""

    c2w: np.ndarray
    intrinsics: list
    images: list
    names: list
    aabb: np.ndarray | None
    path: Path
    world_from_file: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.c2w)

    @property
    def height(self) -> int:
        return self.intrinsics[0].height


def load_splits(data, downscale: int = 1) -> dict:
    """Every split the dataset has, as stored for display (sRGB): {name: drnerf Dataset}
    (train, val, test order, then the scene file's own cameras of a rendered dataset, a
    :class:`DisplaySplit` when their images have several sizes)."""
    from drnerf.loaders import has_split, load_dataset, load_split_by_size

    out = {s: load_dataset(data, s, downscale=downscale)
           for s in ("train", "val", "test") if has_split(data, s)}
    if has_split(data, SCENE_SPLIT):
        groups = load_split_by_size(data, SCENE_SPLIT, downscale=downscale)
        out[SCENE_SPLIT] = groups[0] if len(groups) == 1 else DisplaySplit(
            np.concatenate([g.c2w for g in groups]), [K for g in groups for K in g.intrinsics],
            [img for g in groups for img in g.images], [n for g in groups for n in g.names],
            groups[0].aabb, groups[0].path, groups[0].world_from_file)
    return out
