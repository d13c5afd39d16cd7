"""Multi-view datasets: NeRF-synthetic/Blender, nerfstudio ``transforms.json``, LLFF, COLMAP,
drnerf EXR.

:func:`load_dataset` reads one split into a :class:`Dataset`: images float32 ``[n, H, W, 4]``
(RGB in the dataset's colour space, *straight* alpha), OpenGL camera-to-world poses
``(n, 4, 4)``, one :class:`~drnerf.camera.Intrinsics` per image, and the sampling bounds.

Formats (detected from the files present):

- **Blender / NeRF-synthetic** (``transforms_{train,val,test}.json``): ``camera_angle_x``,
  ``frames[].file_path`` without extension (``./train/r_0`` → ``train/r_0.png``; a path with
  an image extension is used as is), ``frames[].transform_matrix`` 4x4. PNGs are sRGB RGBA with
  straight alpha. near/far = 2/6 (the published protocol) unless the JSON gives ``near``/``far``.
- **nerfstudio** (``transforms.json``): intrinsics ``fl_x, fl_y, cx, cy, w, h`` globally or
  per frame; ``file_path`` with extension, relative to the folder. Splits from
  ``train_filenames`` / ``val_filenames`` / ``test_filenames`` when present, else
  deterministic: frames sorted by path, every 8th (index 0, 8, 16, ...) is ``test``, the rest
  ``train``, no ``val``. Bounds: the JSON's ``aabb`` (or ``near``/``far``) if given, else a cube
  about the point the cameras look at (:func:`attention_centre`) with half-size half their
  mean distance from it (object-centric captures). Cameras that all look one way
  (:func:`looks_one_way`) are bounded by the point cloud of ``ply_file_path``
  (ns-process-data's ``sparse_pc.ply``; :func:`points_depth_bounds`) as LLFF data by its
  bounds; without one, parallel axes are boxed ahead of the cameras (:func:`forward_box`).
  Lens distortion of the OpenCV model (``k1, k2, k3, p1, p2``, as COLMAP and ns-process-data
  write it for ``camera_model`` OPENCV) is removed as the images load
  (:func:`undistort_image`); fisheye models are refused.
- **LLFF / COLMAP poses** (``poses_bounds.npy``, the original paper's real scenes, mip-NeRF
  360): rows of a 3x5 pose (rotation columns down, right, back; centre; ``[H, W, focal]`` of
  the full-size images) and near/far; images in ``images/`` (``images_<f>/`` for
  ``downscale=f`` when present), sorted by name. Every 8th is ``test``, the rest ``train``,
  no ``val``. The poses are moved into an upright frame (:func:`upright_frame`); the box holds
  the cameras' frusta between their bounds (forward-facing), else it is :func:`guess_box`.
- **COLMAP model** (``sparse/0/`` or ``sparse/``: ``cameras``, ``images``, ``points3D`` as
  ``.bin`` or ``.txt``, read by :mod:`drnerf.colmap`; images in ``images/<name>``): raw COLMAP
  output and the published Gaussian-splatting captures. Used when the folder has no
  ``poses_bounds.npy`` (mip-NeRF 360 ships both; its published bounds are read then). The
  registered images sorted by name, every 8th ``test``; pinhole and OpenCV cameras (lens
  distortion removed as above), fisheye models refused. Each image's near/far are the 0.1th
  and 99.9th percentiles of the depths of the 3D points it observes (what LLFF's tools write
  into ``poses_bounds.npy``); the poses are put upright and boxed as LLFF's.
- **drnerf EXR** (``colorspace='linear'``): a Blender-layout dataset written by
  ``drnerf dataset`` also has ``<file_path>.exr`` per view (linear RGBA, premultiplied alpha as
  is the EXR convention); those are read and converted to straight alpha. Its optional
  ``dataset.json`` (``"format": "drnerf-dataset/..."``) gives the scene box ``aabb``.

Any transforms file may add ``near``, ``far`` and ``aabb`` (``[[xmin, ymin, zmin], [xmax,
ymax, zmax]]``), or instant-ngp's ``aabb_scale`` (with ``scale`` and ``offset``) when it gives
none of those: an ``aabb_scale`` up to 1 is the box instant-ngp marches, one above 1 leaves the
capture bounded as one without a box (:func:`instant_ngp_bounds`); nothing drnerf-specific is
required. Bad input raises
:class:`~drnerf.errors.UserError` with one line naming the file and the fix.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drnerf.config import eval_background  # noqa: F401  (part of this module's API)
from drnerf.errors import UserError

SPLITS = ("train", "val", "test")
BLENDER_NEAR_FAR = (2.0, 6.0)
_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".exr")
#: Image files in display (sRGB) values, read as they are named.
_DISPLAY_EXTS = (".png", ".jpg", ".jpeg")


@dataclass
class Dataset:
    """One split of a multi-view dataset (numpy; see the module docstring).

    images: float32 ``[n, H, W, 4]`` straight alpha; c2w: float64 ``(n, 4, 4)`` OpenGL;
    intrinsics: list of n Intrinsics (all the same size); near, far: floats or None;
    aabb: float64 ``(2, 3)`` or None; colorspace: 'srgb' | 'linear'; bg: the background name
    ('white' | 'black' | 'random'); names: the file of each image.
    """

    images: np.ndarray
    c2w: np.ndarray
    intrinsics: list
    near: float | None
    far: float | None
    aabb: np.ndarray | None
    colorspace: str
    split: str
    path: Path
    format: str
    bg: str = "white"
    names: list = field(default_factory=list)
    #: (nearest near, farthest far) depth bound of the capture's content (LLFF), or None.
    depth_bounds: tuple | None = None
    #: Whether every camera looks the same way (an LLFF-style forward-facing capture).
    forward_facing: bool = False
    #: (4, 4) from the file's world frame to this dataset's (LLFF: :func:`upright_frame`),
    #: or None when the file's poses are used as they are.
    world_from_file: np.ndarray | None = None
    #: Whether ``aabb`` is drnerf's guess (:func:`guess_box`: a capture of cameras around
    #: something, whose file gives no box), not the file's: content may lie beyond it.
    box_guessed: bool = False
    #: Lines for the log about what of the files drnerf does not use.
    notes: list = field(default_factory=list)
    #: ``[n, H, W]`` float32 depth of each view (:func:`depth_views`) when it was asked for,
    #: else None.
    depth: np.ndarray | None = None
    #: ``[n, H, W]`` bool, the pixels to train on and score (a nerfstudio ``mask_path``: its
    #: zeros are left out), or None when every pixel counts.
    masks: np.ndarray | None = None

    def __len__(self) -> int:
        return self.images.shape[0]

    def subset(self, k: int) -> "Dataset":
        """At most ``k`` views spread evenly over this split (first and last included), in
        place; returns self."""
        k = max(1, min(int(k), len(self)))
        idx = np.linspace(0, len(self) - 1, k).round().astype(int)
        self.images, self.c2w = self.images[idx], self.c2w[idx]
        if self.depth is not None:
            self.depth = self.depth[idx]
        if self.masks is not None:
            self.masks = self.masks[idx]
        self.intrinsics = [self.intrinsics[i] for i in idx]
        self.names = [self.names[i] for i in idx] if self.names else []
        return self

    @property
    def height(self) -> int:
        return self.images.shape[1]

    @property
    def width(self) -> int:
        return self.images.shape[2]

    def files_c2w(self, c2w=None) -> np.ndarray:
        """``c2w`` (n, 4, 4; default this dataset's poses) taken from this dataset's world frame
        into that of its files: ``inverse(world_from_file) @ c2w`` (LLFF and COLMAP captures
        are loaded put upright), float64; the poses as they are when the files' are used."""
        c2w = np.asarray(self.c2w if c2w is None else c2w, np.float64)
        W = self.world_from_file
        return c2w if W is None else np.linalg.inv(np.asarray(W, np.float64)) @ c2w

    def scene_bounds(self):
        """The :class:`drnerf.bounds.SceneBounds` rays are sampled in: the scene box when
        there is one, else near/far. near/far are distances from this dataset's own cameras;
        the box holds the scene for any camera (a scene file's own sensor may stand closer to
        it than the orbit that set near/far), so with a box they are left out."""
        from drnerf.bounds import SceneBounds

        if self.aabb is not None:
            return SceneBounds(aabb=self.aabb.tolist())
        return SceneBounds(self.near, self.far)

    def composited(self, bg=None) -> np.ndarray:
        """RGB over a constant background: ``rgb a + bg (1 - a)``, float32 ``[n, H, W, 3]``.

        ``bg``: 3 floats (default: this dataset's bg; 'random' composites on white, the
        evaluation protocol)."""
        c = np.asarray(eval_background(self.bg) if bg is None else bg, dtype=np.float32)
        a = self.images[..., 3:4]
        return self.images[..., :3] * a + c * (1.0 - a)


# --------------------------------------------------------------------------------------------
# Small checks
# --------------------------------------------------------------------------------------------

def _read_json(path: Path) -> dict:
    try:
        meta = json.loads(path.read_text(encoding="utf-8-sig"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"'{path}' is not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise UserError(f"'{path}': expected a JSON object with 'frames'")
    return meta


def _pose(frame: dict, where: str, mirrored_ok: bool = False) -> np.ndarray:
    from drnerf.camera import pose_matrix

    return pose_matrix(frame.get("transform_matrix"), where, mirrored_ok=mirrored_ok)


def _inside(root: Path, rel: str, where: str, what: str = "file_path",
            leave_ok: bool = False) -> Path:
    """``root / rel`` with ``rel`` normalised. ``leave_ok`` False (COLMAP's image names,
    which are relative to images/): it must stay inside ``root`` (no '..' escapes, no
    absolute paths), checked on the path as written, not on where links lead: a dataset's
    image folder may be a link to one shared with another capture. ``leave_ok`` True (a
    transforms file's ``file_path``): an absolute path is taken as it is and '..' is
    allowed, as instant-ngp and nerfstudio read them (a transforms.json in a subfolder of its
    capture). ``what`` names ``rel`` in messages."""
    if not isinstance(rel, str) or not rel:
        raise UserError(f"{where}: {what} missing or not a string")
    norm = os.path.normpath(rel.replace("\\", "/"))
    if leave_ok:
        return Path(norm) if os.path.isabs(norm) else Path(os.path.normpath(root / norm))
    if os.path.isabs(norm) or norm == ".." or norm.startswith("../"):
        raise UserError(f"{where}: {what} {rel!r} points outside the dataset folder "
                        f"'{root}'")
    return root / norm


def _name_in(root: Path, path) -> str:
    """The name a view's file is listed by: its path relative to the dataset folder
    (``../photos/a.png`` for one outside it)."""
    return os.path.relpath(path, root).replace(os.sep, "/")


def _image_file(root: Path, rel: str, where: str, ext: str | None) -> Path:
    """The image for a ``file_path``. ``ext`` '.png' (sRGB values): the file named when it has
    an image extension, else ``file_path`` + '.png' (or '.jpg', '.jpeg', whichever is there);
    '.exr' (linear values): drnerf's EXR beside it; None: the path itself; 'auto' (nerfstudio,
    instant-ngp): the path itself when it is a file, else it + '.png' (or '.jpg', '.jpeg')."""
    base = _inside(root, rel, where, leave_ok=True)
    if ext == "auto":
        ext = None if base.is_file() or base.suffix.lower() in _IMAGE_EXTS else ".png"
    if ext == ".png" and base.suffix.lower() in _DISPLAY_EXTS:
        cand = base                     # the file named, e.g. a Blender layout of JPEGs
    elif ext == ".png":                 # Blender's file_path without its extension
        tried = [base.with_name(base.name + e) for e in (".png", ".jpg", ".jpeg")]
        cand = next((c for c in tried if c.is_file()), None)
        if cand is None:
            raise UserError(f"{where}: image '{tried[0]}' does not exist (nor .jpg, .jpeg)")
    elif ext is None:
        cand = base
    elif base.suffix.lower() in _IMAGE_EXTS:
        cand = base.with_suffix(ext)
    else:
        cand = base.with_name(base.name + ext)
    if not cand.is_file():
        raise UserError(f"{where}: image '{cand}' does not exist")
    return cand


def _bounds_from_meta(meta: dict, where: str):
    near, far, aabb = meta.get("near"), meta.get("far"), meta.get("aabb")
    try:
        near = None if near is None else float(near)
        far = None if far is None else float(far)
        aabb = None if aabb is None else np.asarray(aabb, dtype=np.float64).reshape(2, 3)
    except (TypeError, ValueError):
        raise UserError(f"{where}: near/far must be numbers and aabb [[3 numbers], [3 numbers]]") \
            from None
    if aabb is not None and not (np.all(np.isfinite(aabb)) and np.all(aabb[0] < aabb[1])):
        raise UserError(f"{where}: aabb {aabb.tolist()} needs finite min < max")
    if near is not None and far is not None and not (0 <= near < far):
        raise UserError(f"{where}: need 0 <= near < far, got near={near}, far={far}")
    return near, far, aabb


#: instant-ngp's defaults for the keys ``scale`` and ``offset`` of a transforms file.
NGP_SCALE, NGP_OFFSET = 0.33, (0.5, 0.5, 0.5)


def instant_ngp_box(meta: dict, where: str, a: float = 1.0) -> np.ndarray:
    """The cube of side ``a`` about (½, ½, ½) in instant-ngp's coordinates, given in the frame
    of a transforms file with instant-ngp's ``scale`` s (default 0.33) and ``offset`` o (default
    ½, ½, ½): instant-ngp maps a point p of the file to s p + o (then permutes the axes), so
    along each axis of the file p_i ∈ [(½ − a/2 − o_i) / s, (½ + a/2 − o_i) / s]. ``a`` = 1 is
    the unit cube, which holds the scene at instant-ngp's finest resolution; ``aabb_scale`` is
    the side of the cube it marches. Example: the defaults and a = 4 give ±6.06 about the
    origin, a = 1 ±1.515."""
    scale, off = meta.get("scale", NGP_SCALE), meta.get("offset", NGP_OFFSET)
    try:
        a, scale = float(a), float(scale)
        off = np.asarray(off, dtype=np.float64).reshape(3)
    except (TypeError, ValueError):
        raise UserError(f"{where}: instant-ngp's scale must be a number and offset 3 numbers, "
                        f"got {meta.get('scale')!r}, {meta.get('offset')!r}") from None
    if not (math.isfinite(a) and a > 0 and math.isfinite(scale) and scale > 0
            and np.all(np.isfinite(off))):
        raise UserError(f"{where}: instant-ngp's scale ({scale:g}) must be positive and its "
                        "offset finite; fix them or give the box as aabb")
    return np.stack([(0.5 - a / 2 - off) / scale, (0.5 + a / 2 - off) / scale])


def instant_ngp_bounds(meta: dict, where: str) -> tuple:
    """For a transforms file with instant-ngp's ``aabb_scale`` a (and no ``aabb``, ``near`` or
    ``far``): ``(box, notes)``. a ≤ 1 says the scene lies in the cube of side a that
    instant-ngp marches (:func:`instant_ngp_box`; the published synthetic scenes are read
    with a = 1): that cube is the box. a > 1 says only that the scene goes on beyond the unit
    cube, as far as a times it, coarser away from it (instant-ngp's cascade): box None, so
    drnerf bounds the capture as one without a box (its guess from the cameras, contraction
    where it can), which measured far better than the unit cube on a capture whose content
    lies outside it (``docs/benchmarks.md``); the note says so. ``(None, [])`` without
    ``aabb_scale``."""
    if meta.get("aabb_scale") is None:
        return None, []
    try:
        a = float(meta["aabb_scale"])
    except (TypeError, ValueError):
        a = math.nan
    if not (math.isfinite(a) and a > 0):
        raise UserError(f"{where}: instant-ngp's aabb_scale must be a positive number, got "
                        f"{meta['aabb_scale']!r}; fix it or give the box as aabb")
    box = instant_ngp_box(meta, where, min(a, 1.0))
    if a > 1:
        return None, [f"note: instant-ngp's aabb_scale {a:g} says the scene goes on beyond "
                      "its unit cube: drnerf bounds it as a capture without a box; give "
                      "--box X0,Y0,Z0,X1,Y1,Z1 (the files' frame) to set one"]
    lo, hi = (", ".join(f"{v:.4g}" for v in r) for r in box)
    off = ", ".join(f"{v:g}" for v in np.asarray(meta.get("offset", NGP_OFFSET), float))
    return box, [f"box: instant-ngp's cube of aabb_scale {a:g} (scale "
                 f"{float(meta.get('scale', NGP_SCALE)):g}, offset {off}), ({lo}) - ({hi}) in "
                 "the files' frame"]


# --------------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------------

def _rgba(path: Path, where: str) -> np.ndarray:
    """float32 [H, W, 4], straight alpha (EXR: premultiplied on disk → divided by alpha)."""
    from drnerf.io import read_image

    img = read_image(path)
    c = img.shape[-1]
    if c == 1:
        img = np.concatenate([img] * 3 + [np.ones_like(img)], axis=-1)
    elif c == 2:
        img = np.concatenate([img[..., :1]] * 3 + [img[..., 1:]], axis=-1)
    elif c == 3:
        img = np.concatenate([img, np.ones_like(img[..., :1])], axis=-1)
    if not np.all(np.isfinite(img)):
        raise UserError(f"{where}: image '{path}' contains NaN or inf values")
    if path.suffix.lower() == ".exr" and c == 4:
        a = img[..., 3:4]
        img = np.concatenate([np.where(a > 0, img[..., :3] / np.maximum(a, 1e-8), 0.0), a], -1)
    return img.astype(np.float32)


def downscale_rgba(img: np.ndarray, factor: int) -> np.ndarray:
    """Area filter by an integer factor: mean of each factor x factor block.

    Colour is averaged premultiplied and divided by the mean alpha again (straight alpha in
    and out), so transparent pixels do not darken edges. Rows/columns beyond a multiple of
    ``factor`` are cropped. img: ``[H, W, 4]`` → ``[H // f, W // f, 4]``.
    Example: a 2x2 block with alphas (1, 0, 0, 0) and colour 1 in the opaque pixel gives
    alpha 0.25, colour 1.
    """
    if factor == 1:
        return img
    H, W = (img.shape[0] // factor) * factor, (img.shape[1] // factor) * factor
    x = img[:H, :W].astype(np.float64)
    premul = np.concatenate([x[..., :3] * x[..., 3:4], x[..., 3:4]], axis=-1)
    blocks = premul.reshape(H // factor, factor, W // factor, factor, 4).mean(axis=(1, 3))
    a = blocks[..., 3:4]
    rgb = np.where(a > 0, blocks[..., :3] / np.maximum(a, 1e-12), 0.0)
    return np.concatenate([rgb, a], axis=-1).astype(np.float32)


def _load_views(root: Path, entries: list, downscale: int, where: str,
                declared: str = "the transforms declare") -> tuple:
    """entries: (image path, declared Intrinsics or None, pose[, OpenCV distortion
    coefficients to remove, or None]) → images, intrinsics list;
    ``declared``: who gave the intrinsics' size, for the message when an image differs.

    Each image is downscaled as soon as it is read, so a split of large photographs never
    sits in memory at full resolution."""
    from drnerf.camera import Intrinsics

    factor = int(downscale)
    out_imgs, out_K, first = [], [], None
    bar = None
    from drnerf.io import show_progress

    if len(entries) > 200 and show_progress():          # a large capture: say how far it is
        from tqdm import tqdm

        bar = tqdm(total=len(entries), unit="image", leave=False, dynamic_ncols=True,
                   desc="loading")
    for entry in entries:
        path, K = entry[0], entry[1]
        img = _rgba(path, where)
        h, w = img.shape[:2]
        if first is not None and (w, h) != first:
            raise UserError(f"{where}: image '{path}' is {w}x{h}, the first image of the split "
                            f"is {first[0]}x{first[1]} (one size per split)")
        if K is not None and (K.width, K.height) != (w, h):
            raise UserError(f"{where}: image '{path}' is {w}x{h} but {declared} "
                            f"{K.width}x{K.height}")
        first = (w, h)
        if len(entry) > 3 and entry[3] is not None:        # lens distortion to remove
            img = undistort_image(img, K, entry[3])
        hc, wc = (h // factor) * factor, (w // factor) * factor
        if hc == 0 or wc == 0:
            raise UserError(f"{where}: --downscale {factor} is larger than the {w}x{h} images")
        Kc = Intrinsics(K.fx, K.fy, K.cx, K.cy, wc, hc)
        out_imgs.append(downscale_rgba(img, factor))
        out_K.append(Kc.scaled(factor) if factor > 1 else Kc)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return np.stack(out_imgs), out_K


# --------------------------------------------------------------------------------------------
# Blender / NeRF-synthetic (and drnerf's own, which is a superset)
# --------------------------------------------------------------------------------------------

def _blender_entries(root: Path, meta: dict, where: str, ext: str, mirrored_ok: bool = False,
                     frames_wanted=None) -> list:
    """[image path, Intrinsics, pose] per frame (``frames_wanted``: only the frames of these
    indices, in that order); ``mirrored_ok``: accept left-handed cameras (a Mitsuba sensor
    with a negative scale, as the scene split records it)."""
    from drnerf.camera import Intrinsics
    from drnerf.io import read_image

    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise UserError(f"{where}: the split is empty (no 'frames')")
    entries = []
    for i in range(len(frames)) if frames_wanted is None else frames_wanted:
        fr, w_i = frames[i], f"{where} frame {i}"
        if not isinstance(fr, dict):
            raise UserError(f"{w_i}: expected an object with file_path and transform_matrix")
        path = _image_file(root, fr.get("file_path"), w_i, ext)
        pose = _pose(fr, w_i, mirrored_ok)
        entries.append([path, fr, pose])
    h, w = read_image(entries[0][0]).shape[:2]
    for e in entries:
        fr = e[1]
        src = {**meta, **{k: v for k, v in fr.items() if k in ("fl_x", "fl_y", "cx", "cy", "w",
                                                                  "h", "camera_angle_x")}}
        if "camera_angle_x" not in src and "fl_x" not in src:
            raise UserError(f"{where}: no intrinsics: expected 'camera_angle_x' (Blender) or "
                            "'fl_x' (nerfstudio)")
        try:
            e[1] = Intrinsics.from_transforms(src, width=w, height=h)
        except (ValueError, TypeError) as exc:
            raise UserError(f"{where}: bad intrinsics: {exc}") from None
    return entries


def drnerf_meta(root: Path) -> dict | None:
    """drnerf's optional ``dataset.json`` (None if absent, unreadable or not drnerf's)."""
    path = root / "dataset.json"
    if not path.is_file():
        return None
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    if not (isinstance(meta, dict) and str(meta.get("format", "")).startswith("drnerf-dataset")):
        return None
    return meta


def downscale_depth(depth: np.ndarray, factor: int) -> np.ndarray:
    """Depth ``[H, W]`` (0 where the pixel misses) at ``1/factor`` the size: the mean of each
    factor x factor block whose depths are all known, 0 where any is not (a block across a
    silhouette has no single depth). Rows/columns beyond a multiple of ``factor`` are
    cropped, as :func:`downscale_rgba` crops them. Example: a 2x2 block (4, 4, 6, 6) gives 5,
    (4, 4, 6, 0) gives 0."""
    if factor == 1:
        return depth.astype(np.float32)
    H, W = (depth.shape[0] // factor) * factor, (depth.shape[1] // factor) * factor
    blocks = depth[:H, :W].astype(np.float64).reshape(H // factor, factor, W // factor, factor)
    known = np.all(blocks > 0, axis=(1, 3))
    return np.where(known, blocks.mean(axis=(1, 3)), 0.0).astype(np.float32)


def _depth_file(ds: Dataset, name: str) -> Path:
    """The EXR beside view ``name`` of ``ds`` (which may not exist)."""
    return (Path(ds.path) / name).with_suffix(".exr")


def has_depth(ds: Dataset) -> bool:
    """Whether ``ds``'s first view has an EXR with a depth ``Z`` beside its image (one file
    read; :func:`depth_views` reads them all)."""
    from drnerf.io import read_exr

    if ds.format != "blender" or not ds.names:
        return False
    path = _depth_file(ds, ds.names[0])
    return path.is_file() and "Z" in read_exr(path)


def depth_views(ds: Dataset, downscale: int = 1) -> tuple:
    """The depth of each view of ``ds`` and the views without one: ``(depth, missing)``.

    ``depth``: ``[n, H, W]`` float32, the distance from the camera centre along the unit ray
    through each pixel centre, 0 where the ray misses, from the channel ``Z`` of the EXR beside
    each image (``<file_path>.exr``, as ``drnerf dataset`` writes them), at the dataset's
    ``downscale`` (:func:`downscale_depth`); a view without one is all 0. ``missing``: one
    ``(index, "'path' reason")`` per view without depth (every view for a layout other than
    Blender's). UserError for an EXR depth of another size than its image."""
    from drnerf.io import read_exr

    n = len(ds)
    if ds.format != "blender" or not ds.names:
        return None, [(i, "(no EXR depth in this layout)") for i in range(n)]
    out, missing = np.zeros((n, ds.height, ds.width), np.float32), []
    for i, name in enumerate(ds.names):
        path = _depth_file(ds, name)
        z = read_exr(path).get("Z") if path.is_file() else None
        if z is None:
            missing.append((i, f"'{path}' " + ("has no channel Z" if path.is_file() else
                                               "does not exist")))
            continue
        z = downscale_depth(z, int(downscale))
        if z.shape != (ds.height, ds.width):
            raise UserError(f"'{path}': its depth is {z.shape[1]}x{z.shape[0]} at downscale "
                            f"{downscale}, the image {ds.width}x{ds.height}: render the "
                            "dataset again")
        out[i] = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    return (None if len(missing) == n else out), missing


def views_with_depth(root) -> list:
    """Every view of a drnerf-layout dataset in split order train, val, test: (OpenGL pose
    (4, 4), Intrinsics, EXR depth ``Z`` (0 where the pixel misses), PNG path, frame name).
    For tools that write a dataset again in another layout (``scripts/make_llff.py``,
    ``make_colmap.py``); UserError when ``root`` has no ``transforms_<split>.json``."""
    from drnerf.camera import Intrinsics
    from drnerf.io import read_exr

    root = Path(root)
    views = []
    for split in SPLITS:
        path = root / f"transforms_{split}.json"
        if not path.is_file():
            continue
        meta = _read_json(path)
        for fr in meta.get("frames") or []:
            depth = read_exr(root / (fr["file_path"] + ".exr"))["Z"]
            h, w = depth.shape
            K = Intrinsics.from_transforms({**meta, **fr}, width=w, height=h)
            views.append((np.asarray(fr["transform_matrix"], np.float64), K, depth,
                          root / (fr["file_path"] + ".png"), fr["file_path"]))
    if not views:
        raise UserError(f"{root}: no transforms_<split>.json: not a drnerf dataset")
    return views


def _drnerf_aabb(root: Path):
    """The scene box from drnerf's optional ``dataset.json`` (None if absent or not drnerf's)."""
    meta = drnerf_meta(root)
    if meta is None:
        return None
    return _bounds_from_meta({"aabb": meta.get("aabb")}, str(root / "dataset.json"))[2]


def recorded_framing(path):
    """The :class:`drnerf.framing.Framing` (up axis, centre, camera distance) that
    ``drnerf dataset`` recorded in ``path/dataset.json``; None for datasets without one
    (published data, nerfstudio, drnerf datasets older than the framing record)."""
    from drnerf.framing import Framing

    root = Path(path)
    meta = drnerf_meta(root)
    if meta is None or meta.get("framing") is None:
        return None
    return Framing.from_dict(meta["framing"], str(root / "dataset.json"))


def recorded_sensor_circle(path) -> dict | None:
    """For a dataset of views around a scene's sensor (``drnerf dataset --views sensor``): the
    circle its test views lie on, ``{'c2w': (4, 4) OpenGL pose of the sensor, 'focus': (3,),
    'radius': float}`` (float64); None for other datasets. UserError if the record is broken."""
    root = Path(path)
    meta = drnerf_meta(root)
    if meta is None or meta.get("sensor_circle") is None:
        return None
    where = str(root / "dataset.json")
    rec = meta["sensor_circle"]
    try:
        c2w = np.asarray(rec["transform_matrix"], dtype=np.float64).reshape(4, 4)
        focus = np.asarray(rec["focus"], dtype=np.float64).reshape(3)
        radius = float(rec["radius"])
    except (KeyError, TypeError, ValueError):
        raise UserError(f"{where}: 'sensor_circle' needs a 4x4 transform_matrix, a focus "
                        "(3 numbers) and a radius") from None
    if not (np.all(np.isfinite(c2w)) and np.all(np.isfinite(focus)) and math.isfinite(radius)
            and radius > 0):
        raise UserError(f"{where}: 'sensor_circle' needs finite numbers and a positive radius")
    return {"c2w": c2w, "focus": focus, "radius": radius}


#: Camera distances from the origin within which NeRF-synthetic's near/far hold: its cameras
#: stand 4 away, its objects within about 2 of the origin.
BLENDER_DISTANCES = (2.5, 4.5)


def blender_near_far(c2w: np.ndarray) -> tuple:
    """(near, far, text) for a Blender split without near/far or a box: NeRF-synthetic's
    :data:`BLENDER_NEAR_FAR` (text None) while every camera stands within
    :data:`BLENDER_DISTANCES` of the origin; else the same reach of 2 about the origin from
    the cameras' own distances, near = max(d_min - 2, 0.05 d_min) and far = d_max + 2, with
    the distances as text. Example: cameras 6.3 away give (4.3, 8.3)."""
    d = np.linalg.norm(np.asarray(c2w, np.float64)[:, :3, 3], axis=1)
    lo, hi = float(d.min()), float(d.max())
    if BLENDER_DISTANCES[0] <= lo and hi <= BLENDER_DISTANCES[1]:
        return BLENDER_NEAR_FAR[0], BLENDER_NEAR_FAR[1], None
    text = f"{lo:.3g}" if abs(hi - lo) < 0.005 * hi else f"{lo:.3g} to {hi:.3g}"
    return max(lo - 2.0, 0.05 * lo), hi + 2.0, text


def _load_blender(root: Path, split: str, downscale: int, colorspace: str,
                  frames=None) -> Dataset:
    path = root / f"transforms_{split}.json"
    if not path.is_file():
        have = [s for s in SPLITS if (root / f"transforms_{s}.json").is_file()]
        raise UserError(f"'{root}' has no split {split!r} (no {path.name}); splits found: "
                        f"{', '.join(have) or 'none'}")
    meta = _read_json(path)
    ext = ".exr" if colorspace == "linear" else ".png"
    entries = _blender_entries(root, meta, str(path), ext, mirrored_ok=split == "scene",
                               frames_wanted=frames)
    _check_memory(len(entries), entries[0][1].width, entries[0][1].height, downscale,
                  str(path))
    images, Ks = _load_views(root, entries, downscale, str(path))
    near, far, aabb = _bounds_from_meta(meta, str(path))
    notes = []
    if aabb is None and near is None and far is None:
        aabb, notes = instant_ngp_bounds(meta, str(path))
    if aabb is None:
        aabb = _drnerf_aabb(root)
    if near is None and far is None and aabb is None:
        near, far, moved = blender_near_far(np.stack([e[2] for e in entries]))
        if moved:
            notes.append(f"{path.name} gives no near/far or box, and its cameras stand "
                         f"{moved} from the origin, where NeRF-synthetic's near/far "
                         f"{BLENDER_NEAR_FAR[0]:g}/{BLENDER_NEAR_FAR[1]:g} (for cameras about 4 "
                         f"away) would cut the scene: near/far {near:.3g}/{far:.3g} instead "
                         "(give --box, or near/far in the file, to set them)")
    timed = sum(1 for fr in meta["frames"] if isinstance(fr, dict) and "time" in fr)
    notes += [f"{timed} of the {len(entries)} frames of {path.name} carry a 'time' (a dynamic "
              "scene, as D-NeRF's): drnerf trains one static field of them"] if timed else []
    return Dataset(images, np.stack([e[2] for e in entries]), Ks, near, far, aabb, colorspace,
                   split, root, "blender", names=[_name_in(root, e[0]) for e in entries],
                   notes=notes)


# --------------------------------------------------------------------------------------------
# nerfstudio
# --------------------------------------------------------------------------------------------

def _check_distortion(meta: dict, where: str) -> None:
    """UserError for cameras with lens distortion or a model other than the pinhole (a
    camera path to render, where drnerf's pinhole cameras cannot follow it)."""
    model = str(meta.get("camera_model", "PINHOLE")).upper()
    if meta.get("is_fisheye") is True:
        model = "fisheye (is_fisheye)"
    if model not in PINHOLE_MODELS:
        raise UserError(f"{where}: camera_model {model} is not supported for cameras to "
                        "render; give pinhole cameras (camera_model PINHOLE or OPENCV)")
    for k in ("k1", "k2", "k3", "k4", "p1", "p2"):
        if float(meta.get(k, 0.0) or 0.0) != 0.0:
            raise UserError(f"{where}: lens distortion ({k}={meta[k]}) is not supported for "
                            "cameras to render; give pinhole cameras")


#: nerfstudio camera models of a pinhole camera with (at most) OpenCV's radial and
#: tangential distortion.
PINHOLE_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "RADIAL", "SIMPLE_RADIAL")

#: The OpenCV distortion coefficients drnerf removes from nerfstudio images.
OPENCV_COEFFS = ("k1", "k2", "k3", "p1", "p2")


def opencv_distortion(meta: dict, where: str, frame: dict | None = None,
                      frame_where: str | None = None) -> tuple | None:
    """(k1, k2, k3, p1, p2) of a nerfstudio camera (``frame``'s keys over the file's ``meta``),
    None when all are 0; UserError for a fisheye camera model or a nonzero k4 (not the OpenCV
    model), naming ``frame_where`` when the frame gives the faulty key, else ``where`` (a
    file-wide setting is the file's fault, not its first frame's)."""
    frame = {k: v for k, v in (frame or {}).items() if v is not None}
    src = {**meta, **frame}

    def at(*keys):
        return frame_where if frame_where and any(k in frame for k in keys) else where

    model = str(src.get("camera_model", "OPENCV")).upper()
    if src.get("is_fisheye") is True:           # instant-ngp's colmap2nerf flag
        model = "fisheye (is_fisheye)"
    if model not in PINHOLE_MODELS:
        raise UserError(f"{at('camera_model', 'is_fisheye')}: camera_model {model} is not "
                        "supported (OpenCV and pinhole cameras are); undistort the images to "
                        "pinhole ones first")
    try:
        c = tuple(float(src.get(k, 0.0) or 0.0) for k in OPENCV_COEFFS)
        k4 = float(src.get("k4", 0.0) or 0.0)
    except (TypeError, ValueError):
        raise UserError(f"{at(*OPENCV_COEFFS, 'k4')}: distortion coefficients must be "
                        "numbers") from None
    if k4 != 0.0:
        raise UserError(f"{at('k4')}: k4={k4} is a fisheye coefficient, not of the OpenCV "
                        "model; undistort the images to pinhole ones first")
    if not all(math.isfinite(v) for v in c):
        raise UserError(f"{at(*OPENCV_COEFFS)}: distortion coefficients must be finite")
    return c if any(c) else None


def check_distortion_monotone(coeffs, K, where: str) -> None:
    """UserError when the radial part r (1 + k1 r² + k2 r⁴ + k3 r⁶) stops growing inside
    the image (out to its farthest corner): the model then folds over on itself and no
    undistortion exists (COLMAP does not estimate such lenses)."""
    k1, k2, k3 = coeffs[:3]
    corners = np.array([[0, 0], [K.width, 0], [0, K.height], [K.width, K.height]], np.float64)
    r_max = float(np.max(np.hypot((corners[:, 0] - K.cx) / K.fx, (corners[:, 1] - K.cy) / K.fy)))
    r = np.linspace(0.0, 1.05 * r_max, 512)
    r2 = r * r
    slope = 1.0 + 3.0 * k1 * r2 + 5.0 * k2 * r2 * r2 + 7.0 * k3 * r2 * r2 * r2
    if np.any(slope <= 0):
        raise UserError(f"{where}: the distortion k1={k1:g}, k2={k2:g}, k3={k3:g} folds over "
                        f"inside the image (radius {float(r[np.argmax(slope <= 0)]):.3g} of "
                        f"{r_max:.3g}): not a lens model that can be undone")


def distort_normalized(x: np.ndarray, y: np.ndarray, coeffs) -> tuple:
    """OpenCV's lens model on normalised camera coordinates (x right, y down):
    x_d = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2 x²), y_d likewise with
    p1 (r² + 2 y²) + 2 p2 x y. Example: k1 = 0.1 at (1, 0) gives (1.1, 0)."""
    k1, k2, k3, p1, p2 = coeffs
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y)


def undistort_image(img: np.ndarray, K, coeffs) -> np.ndarray:
    """The pinhole image (same intrinsics ``K``) of a photograph ``img`` [H, W, C] taken
    through OpenCV distortion ``coeffs``: each pixel centre's ray, distorted, lands at a point
    of the photograph, sampled bilinearly (the border pixel where it lands outside)."""
    h, w = img.shape[:2]
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    xd, yd = distort_normalized((u - K.cx) / K.fx, (v - K.cy) / K.fy, coeffs)
    su = np.clip(K.fx * xd + K.cx - 0.5, 0.0, w - 1.0)
    sv = np.clip(K.fy * yd + K.cy - 0.5, 0.0, h - 1.0)
    i0, j0 = np.minimum(np.floor(su).astype(int), w - 2 if w > 1 else 0), \
        np.minimum(np.floor(sv).astype(int), h - 2 if h > 1 else 0)
    i1, j1 = np.minimum(i0 + 1, w - 1), np.minimum(j0 + 1, h - 1)
    fu, fv = (su - i0)[..., None], (sv - j0)[..., None]
    src = img.astype(np.float64)
    top = src[j0, i0] * (1 - fu) + src[j0, i1] * fu
    bottom = src[j1, i0] * (1 - fu) + src[j1, i1] * fu
    return (top * (1 - fv) + bottom * fv).astype(np.float32)


def _listed_path(p) -> str:
    """A file path as split lists and frames are matched: ``\\`` as ``/``, normalised
    (``./images/a.png``, ``images\\a.png`` and ``images/a.png`` are one file)."""
    return os.path.normpath(str(p).replace("\\", "/"))


def nerfstudio_split(frames: list, meta: dict, split: str) -> list:
    """The frames of ``split``: from ``<split>_filenames`` if the file has any split list,
    else every 8th frame (sorted by file_path, index % 8 == 0) is test, the rest train."""
    lists = {s: meta.get(f"{s}_filenames") for s in SPLITS}
    if any(v is not None for v in lists.values()):
        wanted = lists.get(split) or []
        norm = {_listed_path(p) for p in wanted}
        have = {_listed_path(f.get("file_path", "")) for f in frames}
        unknown = sorted(norm - have)
        if unknown:
            raise UserError(f"transforms.json: {split}_filenames lists {len(unknown)} file(s) "
                            f"no frame has (first: {unknown[0]!r}); list frames' file_path")
        return [f for f in frames if _listed_path(f.get("file_path", "")) in norm]
    ordered = sorted(frames, key=lambda f: str(f.get("file_path", "")))
    if split == "test":
        return ordered[::8]
    if split == "train":
        return [f for i, f in enumerate(ordered) if i % 8 != 0]
    return []


def _nerfstudio_downscaled(root: Path, frames: list, entries: list, factor: int,
                           every: list | None = None) -> tuple:
    """(entries with their image files, factor still to apply, notes). ``entries``: (where,
    K, pose, coeffs) of ``frames``. With ``factor`` > 1 and ``images_<factor>/`` holding the
    image of every frame of the capture (``every``, default ``frames``: nerfstudio's
    downscaled copies, ``images/a.png`` → ``images_<factor>/a.png``), those images, with the
    intrinsics scaled to their size; otherwise each frame's own file, to be area-downscaled
    (UserError naming a missing one), with a note when ``images_<factor>/`` exists but misses
    some: every split then reads the same images."""
    from drnerf.camera import Intrinsics
    from drnerf.io import read_image

    def small_path(fr):
        parts = Path(_listed_path(fr.get("file_path", ""))).parts
        if not parts or parts[0] != "images":
            return None
        p = root.joinpath(f"images_{factor}", *parts[1:])
        return next((c for c in [p] + [p.with_name(p.name + e) for e in _DISPLAY_EXTS]
                     if c.is_file()), None)           # as named, or named without its extension

    every = frames if every is None else every
    found = [small_path(fr) for fr in every] if factor > 1 else []
    notes = []
    if factor > 1 and (root / f"images_{factor}").is_dir() and not all(found):
        notes.append(f"images_{factor}/ holds {sum(p is not None for p in found)} of the "
                     f"capture's {len(every)} images: every split reads images/, downscaled "
                     f"by {factor} here")
    small = [small_path(fr) for fr in frames] if found and all(found) else []
    if not small:
        return [(_image_file(root, fr.get("file_path"), where, "auto"), K, pose, coeffs)
                for fr, (where, K, pose, coeffs) in zip(frames, entries)], factor, notes
    h, w = read_image(small[0]).shape[:2]
    out = []
    for p, (_, K, pose, coeffs) in zip(small, entries):
        sx, sy = w / K.width, h / K.height
        out.append((p, Intrinsics(K.fx * sx, K.fy * sy, K.cx * sx, K.cy * sy, w, h), pose,
                    coeffs))
    return out, 1, notes


def _nerfstudio_intrinsics(root: Path, meta: dict, fr: dict, where: str, size: list):
    """The full-size :class:`~drnerf.camera.Intrinsics` of one nerfstudio frame (its own keys
    over the file's). ``size``: a one-element list caching the image size of instant-ngp
    files that give only ``camera_angle_x`` (read from the first such frame's image)."""
    from drnerf.camera import Intrinsics

    src = {**meta, **{k: v for k, v in fr.items() if v is not None}}
    if "fl_x" not in src and "camera_angle_x" in src and not ("w" in src and "h" in src):
        if size[0] is None:                 # instant-ngp's files may give only the angle
            from drnerf.io import read_image

            size[0] = read_image(_image_file(root, fr.get("file_path"), where, "auto")
                                 ).shape[1::-1]
        src = {"w": size[0][0], "h": size[0][1], **src}
    # the focal: fl_x, else (instant-ngp) camera_angle_x with the size
    missing = [k for k in ("fl_x", "w", "h")
               if k not in src and not (k == "fl_x" and "camera_angle_x" in src)]
    if missing:
        raise UserError(f"{where}: missing intrinsics {missing} (nerfstudio needs fl_x, fl_y, "
                        "cx, cy, w, h globally or per frame; instant-ngp camera_angle_x)")
    try:
        return Intrinsics.from_transforms(src)
    except (ValueError, TypeError) as exc:
        raise UserError(f"{where}: bad intrinsics: {exc}") from None


def _load_nerfstudio(root: Path, split: str, downscale: int) -> Dataset:
    path = root / "transforms.json"
    where = str(path)
    meta = _read_json(path)
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise UserError(f"{where}: no frames")
    chosen = nerfstudio_split(frames, meta, split)
    if not chosen:
        raise UserError(f"{where}: split {split!r} is empty")
    entries, size = [], [None]
    for i, fr in enumerate(chosen):
        w_i = f"{where} frame {fr.get('file_path')!r}"
        coeffs = opencv_distortion(meta, where, fr, w_i)
        K = _nerfstudio_intrinsics(root, meta, fr, w_i, size)
        if coeffs is not None:
            check_distortion_monotone(coeffs, K, w_i)
        entries.append((w_i, K, _pose(fr, w_i), coeffs))
    full = list(entries)
    entries, factor, folder_notes = _nerfstudio_downscaled(root, chosen, entries,
                                                           int(downscale), frames)
    _check_memory(len(entries), entries[0][1].width, entries[0][1].height, factor, where)
    images, Ks = _load_views(root, entries, factor, where)
    masks, notes = _nerfstudio_masks(root, meta, chosen, full, images.shape[1:3], split)
    notes = folder_notes + notes
    c2w = np.stack([e[2] for e in entries])
    near, far, aabb = _bounds_from_meta(meta, where)
    if aabb is None and near is None and far is None:
        aabb, more = instant_ngp_bounds(meta, where)
        notes = notes + more
    guessed = aabb is None and (near is None or far is None)
    forward, bds = False, None
    if guessed:
        poses = np.stack([_pose(f, where) for f in frames])
        if looks_one_way(poses):
            xyz, more = _ply_points(root, meta, where)
            notes = notes + more
            if xyz is not None:
                Ks_all = [_nerfstudio_intrinsics(root, meta, f, where, size) for f in frames]
                bds = points_depth_bounds(poses, Ks_all, xyz)
            if bds is not None:
                forward, guessed = True, False
                aabb = _frustum_box(poses, Ks_all, 0.9 * bds[:, 0], bds[:, 1])
            else:
                notes = notes + [FORWARD_WITHOUT_DEPTH]
        if aabb is None:
            aabb = guess_box(poses, where)
    return Dataset(images, c2w, Ks, near, far, aabb, "srgb", split, root, "nerfstudio",
                   names=[_name_in(root, e[0]) for e in entries],
                   depth_bounds=None if bds is None else
                   (float(bds[:, 0].min()), float(bds[:, 1].max())),
                   forward_facing=forward, box_guessed=guessed, masks=masks, notes=notes)


#: The log line for a forward-facing nerfstudio capture with nothing that bounds its depth.
FORWARD_WITHOUT_DEPTH = (
    "note: the cameras all look one way (a forward-facing capture) and the file gives no "
    "aabb, near/far or point cloud (ply_file_path) that says how far the scene lies: the "
    "box is drnerf's guess from the cameras; give the scene's with --box "
    "X0,Y0,Z0,X1,Y1,Z1 (the files' frame), or the point cloud ns-process-data writes "
    "(sparse_pc.ply)")


def _ply_points(root: Path, meta: dict, where: str) -> tuple:
    """(the (n, 3) float64 points of the file's ``ply_file_path``, the sparse point cloud
    that nerfstudio's ``ns-process-data`` writes in the frames' own frame, or None; log
    notes). A file that is named but absent is a note; one that is not a PLY point cloud
    with finite x, y, z is a UserError."""
    rel = meta.get("ply_file_path")
    if rel is None:
        return None, []
    path = _inside(root, rel, where, "ply_file_path", leave_ok=True)
    if not path.is_file():
        return None, [f"note: ply_file_path {rel!r} names no file ('{path}'): the capture's "
                      "depth is not known from its points"]
    from plyfile import PlyData

    try:
        vertex = PlyData.read(str(path))["vertex"]
        xyz = np.stack([np.asarray(vertex[k], np.float64) for k in "xyz"], axis=-1)
    except Exception as exc:        # plyfile raises many kinds for a damaged file
        raise UserError(f"{where}: ply_file_path '{path}' is not a PLY point cloud with "
                        f"x, y, z vertices ({type(exc).__name__}: {exc}); fix or remove "
                        "ply_file_path") from None
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    if len(xyz) > MAX_CLOUD_POINTS:                 # every k-th: the percentiles stay put
        xyz = xyz[::-(-len(xyz) // MAX_CLOUD_POINTS)]
    return (xyz if len(xyz) else None), []


#: A point cloud of more points is thinned to about this many (every k-th) for the depth
#: bounds, which are percentiles and do not need them all.
MAX_CLOUD_POINTS = 200_000


#: Points a camera must see for :func:`points_depth_bounds` to bound it by its own.
MIN_POINTS_SEEN = 10


def points_depth_bounds(c2w: np.ndarray, Ks: list, xyz: np.ndarray):
    """(n, 2) near/far of each OpenGL camera ``c2w[k]`` from a point cloud with no
    visibility (nerfstudio's ``sparse_pc.ply``): the 0.1th and 99.9th percentile
    (:data:`COLMAP_BOUND_PERCENTILES`) of the depths, along its optical axis, of the points
    in front of it that project into its image. A camera that sees fewer than
    :data:`MIN_POINTS_SEEN` gets the nearest near and farthest far of the others; None when
    no camera sees that many. Occluded points count too, so the far bound errs far."""
    bds = np.full((len(c2w), 2), np.nan)
    for k, (P, K) in enumerate(zip(np.asarray(c2w, np.float64), Ks)):
        cam = (xyz - P[:3, 3]) @ P[:3, :3]
        z = -cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K.cx + K.fx * cam[:, 0] / z
            v = K.cy - K.fy * cam[:, 1] / z
        seen = (z > 0) & (u >= 0) & (u <= K.width) & (v >= 0) & (v <= K.height)
        if np.count_nonzero(seen) >= MIN_POINTS_SEEN:
            bds[k] = np.percentile(z[seen], COLMAP_BOUND_PERCENTILES)
    if np.all(np.isnan(bds[:, 0])):
        return None
    lonely = np.isnan(bds[:, 0])
    bds[lonely] = (np.nanmin(bds[:, 0]), np.nanmax(bds[:, 1]))
    bds[:, 1] = np.maximum(bds[:, 1], bds[:, 0] * 1.01)
    return bds


def _nerfstudio_masks(root: Path, meta: dict, frames: list, entries: list, size,
                      split: str = "train") -> tuple:
    """(masks ``[n, H, W]`` bool or None, notes) of nerfstudio ``frames`` whose ``mask_path``
    (per frame, or in the file for all) names a mask image: 0 where a pixel is left out (a
    passer-by, the photographer's shadow), else 1, as nerfstudio reads it. A mask is at its
    image's size, or an integer multiple k of the loaded size (a mask of the full-size
    photograph for downscaled images): a loaded pixel counts only when all k x k pixels it
    covers do. Lens distortion is removed from a mask as from its image (the mask then at
    the photograph's size). Frames without a mask count every pixel."""
    H, W = int(size[0]), int(size[1])
    named = [fr.get("mask_path", meta.get("mask_path")) for fr in frames]
    if not any(named):
        return None, []
    out = np.ones((len(frames), H, W), bool)
    for k, (rel, (w_i, K, _, coeffs)) in enumerate(zip(named, entries)):
        if not rel:
            continue
        path = _inside(root, rel, w_i, "mask_path", leave_ok=True)
        m = _rgba(path, w_i)
        keep = m[..., 0] * m[..., 3]                      # a grey (or RGB) mask, or its alpha
        if keep.max() > 0:                 # 0/1 and 0/255 alike: nonzero keeps, as nerfstudio
            keep = keep / keep.max()
        if coeffs is not None:
            if keep.shape != (K.height, K.width):
                raise UserError(f"{w_i}: mask '{path}' is {keep.shape[1]}x{keep.shape[0]}, its "
                                f"distorted photograph {K.width}x{K.height}: give the mask of "
                                "the photograph as taken")
            keep = undistort_image(keep[..., None], K, coeffs)[..., 0]
        f = keep.shape[0] // H if H else 0
        if f < 1 or keep.shape[1] // W != f or keep.shape[0] - H * f >= f or \
                keep.shape[1] - W * f >= f:          # a whole multiple, cropped as downscaled
            raise UserError(f"{w_i}: mask '{path}' is {keep.shape[1]}x{keep.shape[0]}, the "
                            f"image {W}x{H}: a mask is at its image's size or a whole multiple "
                            "of it")
        keep = keep[:H * f, :W * f].reshape(H, f, W, f).min(axis=(1, 3))
        out[k] = keep >= 0.5
    if not out.any():
        raise UserError(f"{root / 'transforms.json'}: the masks (mask_path) of the {split} "
                        f"split leave none of its pixels: a mask is 0 where a pixel is left "
                        "out, nonzero (1 or 255) where it counts")
    with_mask = sum(bool(r) for r in named)
    notes = [f"masks: {with_mask} of the {len(frames)} views have a mask_path; "
             f"{1.0 - out.mean():.1%} of the split's pixels are left out of training and "
             "scoring"]
    return out, notes


def attention_centre(c2w: np.ndarray):
    """The point nearest to every camera's optical axis in the least-squares sense,
    c = argmin Σ_k |(I - d_k d_k^T)(c - o_k)|² (o_k the centre, d_k = -z_k the viewing
    direction of OpenGL pose k), or None when the axes are close to parallel (the smallest
    eigenvalue of Σ_k (I - d_k d_k^T) below 5 % of the camera count: a forward-facing
    capture) or c lies behind most cameras."""
    c2w = np.asarray(c2w, np.float64)
    o = c2w[:, :3, 3]
    d = -c2w[:, :3, 2] / np.linalg.norm(c2w[:, :3, 2], axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A, b = P.sum(axis=0), np.einsum("kij,kj->i", P, o)
    if np.linalg.eigvalsh(A)[0] < 0.05 * len(c2w):
        return None
    c = np.linalg.solve(A, b)
    if np.mean(np.einsum("ki,ki->k", c - o, d) > 0) < 0.5:
        return None
    return c


def guess_box(c2w: np.ndarray, where: str) -> np.ndarray:
    """The scene box of a capture whose file gives none: a cube about the cameras'
    :func:`attention_centre` of half-size half the cameras' mean distance from that centre
    (cameras around something). Cameras whose axes are about parallel and that all look one
    way (:func:`looks_one_way`, a forward-facing capture with no depth to go by) get
    :func:`forward_box`; other cameras without a centre (looking outwards, or standing at
    one point) the cube about the origin. UserError when the cameras sit on the centre."""
    c = attention_centre(c2w)
    box = forward_box(c2w) if c is None and looks_one_way(c2w) else None
    if box is not None:
        return box
    c = np.zeros(3) if c is None else c
    half = 0.5 * float(np.mean(np.linalg.norm(np.asarray(c2w)[:, :3, 3] - c, axis=1)))
    if not half > 0:
        raise UserError(f"{where}: cannot guess the scene box (cameras at its centre); add "
                        "'aabb' or 'near'/'far' to the file")
    return np.stack([c - half, c + half])


#: :func:`forward_box`'s half-size, and how far ahead its centre lies, in cameras' spreads.
#: Measured on four forward-facing captures written from Mitsuba scenes as nerfstudio data
#: without bounds (1500 steps, see the README): 3 spreads left most of two of them in the
#: contracted shell (-6.1 and -14.9 dB against 6); 6 came within 0.7 dB of the same captures
#: trained as LLFF data with their true depth bounds, or above them.
FORWARD_BOX_SPREADS = 6.0


def forward_box(c2w: np.ndarray):
    """The box of a forward-facing capture that says nothing of its depth: a cube ahead of
    the cameras, from their centroid c along their mean viewing direction v, of half-size
    h = :data:`FORWARD_BOX_SPREADS` × s, s the cameras' mean distance from c:
    [c + h v - h, c + h v + h]. The cameras' spread is the one length such a capture gives
    (the parallax depth is measured by); training contracts space beyond the cube
    (:func:`drnerf.train.contract_box`), so content farther ahead is kept, at a resolution
    falling with distance. None when the cameras stand at one point."""
    c2w = np.asarray(c2w, np.float64)
    o = c2w[:, :3, 3]
    c = o.mean(axis=0)
    spread = float(np.mean(np.linalg.norm(o - c, axis=1)))
    if not spread > 1e-9 * max(1.0, float(np.max(np.abs(o)))):
        return None
    v = -c2w[:, :3, 2] / np.linalg.norm(c2w[:, :3, 2], axis=1, keepdims=True)
    v = v.mean(axis=0)
    h = FORWARD_BOX_SPREADS * spread
    centre = c + h * v / np.linalg.norm(v)
    return np.stack([centre - h, centre + h])


# --------------------------------------------------------------------------------------------
# LLFF / COLMAP poses (poses_bounds.npy): the original NeRF paper's real scenes, mip-NeRF 360
# --------------------------------------------------------------------------------------------

LLFF_POSES = "poses_bounds.npy"
#: Every LLFF_HOLD-th image (index 0, 8, 16, ... of the sorted names) is the test split, the
#: hold-out of the published LLFF and mip-NeRF 360 evaluations.
LLFF_HOLD = 8
_LLFF_EXTS = (".png", ".jpg", ".jpeg")


def llff_to_opengl(poses: np.ndarray) -> np.ndarray:
    """(n, 3, 5) LLFF pose rows (rotation columns down, right, back; then the centre; then
    ``[H, W, focal]``) → (n, 4, 4) OpenGL camera-to-world (right, up, back, centre).

    Example: columns down = -Y, right = +X, back = +Z give the identity rotation."""
    n = poses.shape[0]
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, :3, 0] = poses[:, :, 1]
    c2w[:, :3, 1] = -poses[:, :, 0]
    c2w[:, :3, 2] = poses[:, :, 2]
    c2w[:, :3, 3] = poses[:, :, 3]
    return c2w


def upright_frame(c2w: np.ndarray) -> np.ndarray:
    """(4, 4) world-to-world transform that puts a capture in an upright frame: the origin at
    the cameras' mean centre, +Z their mean up axis, +Y their mean viewing direction made
    orthogonal to it (the first camera's where the viewing directions cancel, as on a ring
    around an object), +X completing a right-handed frame. Applied as ``T @ c2w``.

    Example: one camera at (0, 0, 1) looking along +X with up +Z gives a turn of +90° about Z
    (its view becomes +Y) and a shift of -1 in Z."""
    up = c2w[:, :3, 1].sum(axis=0)
    if np.linalg.norm(up) < 1e-3 * len(c2w):
        up = c2w[0, :3, 1]
    up = up / np.linalg.norm(up)
    view = -c2w[:, :3, 2].sum(axis=0)
    if np.linalg.norm(view - up * (up @ view)) < 1e-3 * len(c2w):
        view = -c2w[0, :3, 2]
    view = view - up * (up @ view)
    view /= np.linalg.norm(view)
    rot = np.stack([np.cross(view, up), view, up])       # rows: new X, Y, Z in old coordinates
    T = np.eye(4)
    T[:3, :3] = rot
    T[:3, 3] = -rot @ c2w[:, :3, 3].mean(axis=0)
    return T


def mean_camera(c2w: np.ndarray) -> np.ndarray:
    """(4, 4) OpenGL pose of the cameras' mean camera: at their mean centre, looking along
    their mean viewing direction with their mean up (the frame of :func:`upright_frame`)."""
    looks_y = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])
    return np.linalg.inv(upright_frame(np.asarray(c2w, np.float64))) @ looks_y


def _no_images_folder(root: Path, message: str) -> UserError:
    """The error for a capture without ``images/``: ``message``, and the ``images_<f>/``
    folders it has instead (they need --downscale f)."""
    have = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("images"))
    hint = f" (found {', '.join(have)}: pass --downscale with its factor)" if have else ""
    return UserError(message + hint)


def llff_images(root: Path, downscale: int, n: int, where: str) -> tuple:
    """(sorted image paths, factor still to apply): ``images_<f>/`` for ``--downscale f`` when
    the dataset has it (the published pre-downscaled copies), else ``images/``."""
    def listing(d: Path) -> list:
        return sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in _LLFF_EXTS
                      and not p.name.startswith("."))       # not macOS' ._IMG_0001.JPG

    pre = root / f"images_{downscale}"
    if downscale > 1 and pre.is_dir() and len(listing(pre)) == n:
        return listing(pre), 1
    full = root / "images"
    if not full.is_dir():
        raise _no_images_folder(root, f"{where}: no images/ folder beside it")
    files = listing(full)
    if len(files) != n:
        raise UserError(f"{where}: {n} poses but {len(files)} images in '{full}' (PNG/JPG); "
                        "each pose needs its image, in sorted name order")
    return files, downscale


def _check_memory(n: int, w: int, h: int, factor: int, where: str) -> None:
    """One line, not an out-of-memory kill, when a split of ``n`` images of ``w`` x ``h``
    would not fit in memory: float32 RGBA images held twice (the split and training's copy)
    and one full-size image."""
    from drnerf.io import available_memory

    need = 2 * n * (h // factor) * (w // factor) * 16 + h * w * 24
    free = available_memory()
    if free is not None and need > 0.8 * free:
        raise UserError(f"{where}: {n} images of {w}x{h} need {need / 2**30:.1f} GB "
                        f"at --downscale {factor}, {free / 2**30:.1f} GB is free: pass a larger "
                        "--downscale")


def _frustum_box(c2w: np.ndarray, Ks: list, near: np.ndarray, far: np.ndarray) -> np.ndarray:
    """(2, 3): the axis-aligned box of every camera's view frustum between its near and far
    bound (the depth range of the capture's content seen by that camera)."""
    pts = []
    for P, K, n0, f0 in zip(c2w, Ks, near, far):
        for depth in (n0, f0):
            for px, py in ((0, 0), (K.width, 0), (0, K.height), (K.width, K.height)):
                cam = np.array([(px - K.cx) / K.fx, -(py - K.cy) / K.fy, -1.0]) * depth
                pts.append(P[:3, :3] @ cam + P[:3, 3])
    pts = np.asarray(pts)
    return np.stack([pts.min(axis=0), pts.max(axis=0)])


def _llff_array(path: Path, where: str) -> np.ndarray:
    """The (n, 17) float64 rows of ``poses_bounds.npy``; UserError for anything else."""
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise UserError(f"{where}: not a numpy array file ({exc})") from None
    if not isinstance(arr, np.ndarray):
        raise UserError(f"{where}: a numpy archive (.npz), not one array: save the (n, 17) "
                        "array with np.save")
    if arr.ndim != 2 or arr.shape[1] != 17 or arr.shape[0] == 0:
        raise UserError(f"{where}: expected an (n, 17) array (3x5 pose and near, far per "
                        f"image), got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.floating):
        raise UserError(f"{where}: stored as {arr.dtype}; the poses are floating-point numbers")
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        raise UserError(f"{where}: contains NaN or inf")
    if arr.shape[0] < 2:
        raise UserError(f"{where}: one image; LLFF data needs at least 2 (every "
                        f"{LLFF_HOLD}th is held out as test)")
    return arr


def _load_llff(root: Path, split: str, downscale: int) -> Dataset:
    from drnerf.camera import Intrinsics
    from drnerf.io import read_image

    path = root / LLFF_POSES
    where = str(path)
    arr = _llff_array(path, where)
    poses, bds = arr[:, :15].reshape(-1, 3, 5), arr[:, 15:]
    if not (np.all(bds[:, 0] > 0) and np.all(bds[:, 1] > bds[:, 0])):
        raise UserError(f"{where}: every image needs bounds 0 < near < far (the last two "
                        "columns)")
    n = arr.shape[0]
    c2w_all = llff_to_opengl(poses)
    for i, P in enumerate(c2w_all):
        R = P[:3, :3]
        if not (np.allclose(R.T @ R, np.eye(3), atol=1e-3) and np.linalg.det(R) > 0):
            raise UserError(f"{where}: row {i}'s pose is not a rotation (det "
                            f"{np.linalg.det(R):.3g}): columns down, right, back must be "
                            "orthonormal and right-handed")
        if not np.all(poses[i, :, 4] > 0):
            raise UserError(f"{where}: row {i}'s fifth column must be [height, width, focal] "
                            f"> 0, got {poses[i, :, 4].tolist()}")
    files, factor = llff_images(root, int(downscale), n, where)
    chosen = _held_out_split(n, split, root, "LLFF data")
    first = files[chosen[0]]
    h, w = read_image(first).shape[:2]
    notes = prescaled_notes(first, root, int(downscale), factor, (w, h),
                            (float(poses[chosen[0], 1, 4]), float(poses[chosen[0], 0, 4])))
    K_all = []
    for i in range(n):
        H0, W0, f0 = poses[i, :, 4]
        if abs((w / h) / (W0 / H0) - 1.0) > 0.02:
            raise UserError(f"{where}: row {i} declares {W0:g}x{H0:g} images, but "
                            f"'{first.relative_to(root)}' is {w}x{h}, another aspect ratio "
                            "(rotated images?)")
        K_all.append(Intrinsics(f0 * w / W0, f0 * h / H0, 0.5 * w, 0.5 * h, w, h))
    return _capture_dataset(root, split, "llff", where, c2w_all, K_all, files, chosen, bds,
                            factor, [None] * n, notes)


#: A capture is forward-facing when its cameras' mean viewing direction (of unit vectors) is
#: at least this long: they all look about one way (the published LLFF scenes: above 0.95); on
#: a ring or a dome about an object the directions cancel out more.
FORWARD_MIN_MEAN = 0.7


def looks_one_way(c2w: np.ndarray) -> bool:
    """Whether the OpenGL poses ``c2w`` are a forward-facing capture (:data:`FORWARD_MIN_MEAN`).

    Example: a horizontal ring of cameras looking at its centre: mean direction 0, not
    forward-facing."""
    v = -np.asarray(c2w, np.float64)[:, :3, 2]
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    return bool(np.linalg.norm(v.mean(axis=0)) >= FORWARD_MIN_MEAN)


def _held_out_split(n: int, split: str, root: Path, kind: str) -> np.ndarray:
    """Indices of ``split`` among ``n`` images in name order: every LLFF_HOLD-th is test."""
    idx = np.arange(n)
    chosen = {"test": idx[::LLFF_HOLD], "train": idx[idx % LLFF_HOLD != 0],
              "val": idx[:0]}[split]
    if len(chosen) == 0:
        raise UserError(f"'{root}' has no split {split!r} ({kind}: every {LLFF_HOLD}th image "
                        "is test, the rest train)")
    return chosen


def prescaled_notes(first: Path, root: Path, downscale: int, factor: int, size: tuple,
                    full: tuple) -> list:
    """A note (in a list) when ``--downscale f`` read a pre-downscaled ``images_<f>/`` whose
    first image (``size``: width, height) is not 1/f of the ``full`` size the capture declares
    (rounding allowed): the intrinsics follow the images, so training runs at their size; else
    []. ``factor``: what is still to apply (1 when the folder was read)."""
    if downscale <= 1 or factor != 1:
        return []
    (w, h), (W0, H0) = size, full
    if abs(w * downscale - W0) <= downscale and abs(h * downscale - H0) <= downscale:
        return []
    return [f"note: {first.parent.relative_to(root)}/ holds {w}x{h} images, 1/{W0 / w:.3g} of "
            f"the {W0:g}x{H0:g} the capture declares, not 1/{downscale}: training runs at "
            f"{w}x{h} (the intrinsics follow the images)"]


def _capture_dataset(root: Path, split: str, fmt: str, where: str, c2w_file: np.ndarray,
                     K_all: list, files: list, chosen, bds: np.ndarray, factor: int,
                     coeffs: list, notes: list | None = None) -> Dataset:
    """One split of a real capture whose poses are in an arbitrary world frame (LLFF,
    COLMAP): the poses put upright (:func:`upright_frame`), the chosen images loaded (lens
    distortion ``coeffs[i]`` removed), and the box: every frustum between 0.9 x its near
    and its far bound ``bds[i]`` when the cameras all look one way (forward-facing), else
    :func:`guess_box` (cameras around the content)."""
    # COLMAP's world frame is arbitrary: drnerf's is upright about the cameras, so that the
    # axis-aligned scene box fits the capture and orbits turn about its up axis.
    world_from_file = upright_frame(c2w_file)
    c2w_all = world_from_file @ c2w_file
    K0 = K_all[chosen[0]]
    _check_memory(len(chosen), K0.width, K0.height, factor, where)
    entries = [(files[i], K_all[i], c2w_all[i], coeffs[i]) for i in chosen]
    rel = [str(Path(f).relative_to(root)) for f in files]
    images, Ks = _load_views(root, entries, factor, where,
                             declared=f"the split's first image ('{rel[chosen[0]]}') is")
    forward = looks_one_way(c2w_all)
    if forward and bds is None:
        raise UserError(f"{where}: the cameras all look one way (a forward-facing capture), "
                        "which drnerf bounds by the depth of the 3D points its images observe, "
                        "and the model has none in front of them: triangulate points (COLMAP's "
                        "point_triangulator) or give LLFF's poses_bounds.npy")
    if forward:
        aabb = _frustum_box(c2w_all, K_all, 0.9 * bds[:, 0], bds[:, 1])
    else:                                               # cameras around the content: 360
        aabb = guess_box(c2w_all, where)
    return Dataset(images, c2w_all[chosen], Ks, None, None, aabb, "srgb", split, root, fmt,
                   names=[rel[i] for i in chosen],
                   depth_bounds=None if bds is None else
                   (float(bds[:, 0].min()), float(bds[:, 1].max())),
                   forward_facing=forward, world_from_file=world_from_file,
                   box_guessed=not forward, notes=list(notes or []))


# --------------------------------------------------------------------------------------------
# COLMAP sparse models (sparse/0/*.bin|txt beside images/): raw COLMAP output, and the
# published Gaussian-splatting and mip-NeRF 360 captures
# --------------------------------------------------------------------------------------------

#: Depth percentiles of the 3D points an image sees that bound its content (LLFF's tools
#: record the same for poses_bounds.npy).
COLMAP_BOUND_PERCENTILES = (0.1, 99.9)


def _colmap_files(root: Path, names: list, downscale: int, where: str) -> tuple:
    """(image paths in ``names`` order, factor still to apply): ``images_<f>/<name>`` for
    ``--downscale f`` when every image is there, else ``images/<name>``."""
    if downscale > 1:
        pre = [_inside(root, f"images_{downscale}/{n}", where, "image name") for n in names]
        if all(p.is_file() for p in pre):
            return pre, 1
    if not (root / "images").is_dir():
        raise _no_images_folder(root, f"{where}: no images/ folder in '{root}'")
    files = [_inside(root, f"images/{n}", where, "image name") for n in names]
    missing = [n for n, f in zip(names, files) if not f.is_file()]
    if missing:
        raise UserError(f"{where}: {len(missing)} of the model's {len(names)} images are not in "
                        f"'{root / 'images'}' (first: {missing[0]!r})")
    return files, downscale


def colmap_depth_bounds(images: list, points: dict, where: str) -> np.ndarray:
    """(n, 2) near/far of each image: the 0.1th and 99.9th percentile of the depth (along
    its optical axis) of the 3D points it observes; an image that observes none gets the
    nearest near and farthest far of the others. None when no image observes a point (a
    model of known poses before triangulation)."""
    order = np.argsort(points["ids"])
    ids, xyz = points["ids"][order], points["xyz"][order]
    bds = np.full((len(images), 2), np.nan)
    for k, im in enumerate(images):
        seen = im.point3d_ids[im.point3d_ids >= 0]
        at = np.searchsorted(ids, seen)
        ok = at < len(ids)
        at = at[ok][ids[at[ok]] == seen[ok]]
        if at.size == 0:
            continue
        w2c = im.world_to_camera()
        z = xyz[at] @ w2c[2, :3] + w2c[2, 3]
        z = z[z > 0]
        if z.size:
            bds[k] = np.percentile(z, COLMAP_BOUND_PERCENTILES)
    if np.all(np.isnan(bds[:, 0])):
        return None
    lonely = np.isnan(bds[:, 0])
    bds[lonely] = (np.nanmin(bds[:, 0]), np.nanmax(bds[:, 1]))
    bds[:, 1] = np.maximum(bds[:, 1], bds[:, 0] * 1.01)       # one point: a thin interval
    return bds


def _load_colmap(root: Path, split: str, downscale: int) -> Dataset:
    from drnerf import colmap
    from drnerf.camera import GL_TO_OPENCV, Intrinsics
    from drnerf.io import read_image

    folder = colmap.find_model(root)
    where = str(folder)
    cams, by_id, points = colmap.read_model(folder)
    images = sorted(by_id.values(), key=lambda im: im.name)
    if len(images) < 2:
        raise UserError(f"{where}: {len(images)} registered image(s); a capture needs at least "
                        f"2 (every {LLFF_HOLD}th is held out as test)")
    files, factor = _colmap_files(root, [im.name for im in images], int(downscale), where)
    chosen = _held_out_split(len(images), split, root, "COLMAP data")
    c2w_file = np.stack([np.linalg.inv(im.world_to_camera()) @ GL_TO_OPENCV for im in images])
    first = files[chosen[0]]
    h, w = read_image(first).shape[:2]
    cam0 = cams[images[chosen[0]].camera_id]
    notes = prescaled_notes(first, root, int(downscale), factor, (w, h),
                            (cam0.width, cam0.height))
    sx, sy = w / cam0.width, h / cam0.height
    if abs(sx / sy - 1.0) > 0.02:
        raise UserError(f"{where}: camera {cam0.id} is {cam0.width}x{cam0.height}, but "
                        f"'{first.name}' is {w}x{h}, another aspect ratio (rotated images?)")
    K_all, coeffs = [], []
    for im in images:
        cam = cams[im.camera_id]
        fx, fy = cam.focal()
        K = Intrinsics(fx * sx, fy * sy, cam.param("cx") * sx, cam.param("cy") * sy,
                       round(cam.width * sx), round(cam.height * sy))
        c = cam.opencv_coefficients(f"{folder / 'cameras'}")
        if c is not None:
            check_distortion_monotone(c, K, f"{where} camera {cam.id}")
        K_all.append(K)
        coeffs.append(c)
    bds = None if points is None else colmap_depth_bounds(images, points, where)
    return _capture_dataset(root, split, "colmap", where, c2w_file, K_all, files, chosen, bds,
                            factor, coeffs, notes)


# --------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------

def detect_format(root: Path) -> str:
    """'blender' (transforms_<split>.json present), 'nerfstudio' (transforms.json), 'llff'
    (poses_bounds.npy) or 'colmap' (a COLMAP model in sparse/0/ or sparse/)."""
    if any((root / f"transforms_{s}.json").is_file() for s in SPLITS):
        return "blender"
    if (root / "transforms.json").is_file():
        return "nerfstudio"
    if (root / LLFF_POSES).is_file():
        return "llff"
    from drnerf.colmap import find_model

    if find_model(root) is not None:
        return "colmap"
    if (root / ".drnerf-settings.json").is_file():     # drnerf dataset's, while it renders
        raise UserError(f"'{root}' is a drnerf dataset that is not finished (its views are "
                        "written, then its transforms_*.json): run the same drnerf dataset "
                        "command again to render the views it lacks and finish it")
    raise UserError(f"'{root}' has no transforms_train.json (Blender/NeRF-synthetic), "
                    f"transforms.json (nerfstudio), {LLFF_POSES} (LLFF) or sparse/0/ (a "
                    "COLMAP model): not a dataset folder")


def is_dataset_folder(path) -> bool:
    """Whether ``path`` is a folder :func:`detect_format` reads as a dataset."""
    root = Path(path)
    if not root.is_dir():
        return False
    try:
        detect_format(root)
    except UserError:
        return False
    return True


def has_split(path, split: str) -> bool:
    """Whether the dataset at ``path`` has a non-empty ``split`` (without loading images)."""
    root = Path(path)
    fmt = detect_format(root)
    if fmt == "blender":
        path = root / f"transforms_{split}.json"
        if not path.is_file():
            return False
        try:
            frames = json.loads(path.read_text(encoding="utf-8-sig")).get("frames")
        except (OSError, ValueError, AttributeError):
            return True                 # its loader names what is wrong with it
        return not isinstance(frames, list) or len(frames) > 0
    if fmt in ("llff", "colmap"):
        return split in ("train", "test")          # every 8th image held out; no val, no scene
    meta = _read_json(root / "transforms.json")
    return bool(nerfstudio_split(meta.get("frames") or [], meta, split))


def load_dataset(path, split: str = "train", downscale: int = 1, bg: str = "white",
                 colorspace: str = "srgb", frames=None) -> Dataset:
    """Load one split of the dataset at ``path`` (see the module docstring for formats).

    Args:
        split: 'train' | 'val' | 'test' (or 'scene': a rendered dataset's views from the
            scene file's own cameras, ``transforms_scene.json``, whose cameras may be
            mirrored, as a Mitsuba sensor with a negative scale is). downscale: 1, 2, 4 or 8
            (area filter).
        bg: 'white' | 'black' | 'random' (stored; see :meth:`Dataset.composited`).
        colorspace: 'srgb' (PNG as stored) or 'linear' (drnerf's ``<file_path>.exr``).
        frames: the indices of the frames to load (Blender layout), e.g. one image size of a
            split that has several (:func:`load_split_by_size`); None: all.
    """
    root = Path(path)
    if root.is_file():
        hint = (f": render it into one first (drnerf dataset {root} --out DATA)"
                if root.suffix.lower() == ".xml" else "")
        raise UserError(f"'{root}' is a file, not a dataset folder{hint}")
    if not root.is_dir():
        raise UserError(f"dataset folder '{root}' does not exist")
    if split == "scene" and not (root / "transforms_scene.json").is_file():
        raise UserError(f"'{root}' has no scene split (transforms_scene.json: the views of the "
                        "scene file's own cameras, which drnerf dataset writes for a scene with "
                        "a perspective sensor); choose train, val or test")
    if split not in SPLITS + ("scene",):
        raise UserError(f"unknown split {split!r}: choose train, val or test")
    if int(downscale) not in (1, 2, 4, 8):
        raise UserError(f"--downscale must be 1, 2, 4 or 8, got {downscale}")
    if colorspace not in ("srgb", "linear"):
        raise UserError(f"--colorspace must be srgb or linear, got {colorspace!r}")
    eval_background(bg)
    fmt = detect_format(root)
    if fmt == "blender":
        ds = _load_blender(root, split, int(downscale), colorspace, frames)
    elif frames is not None:
        raise UserError(f"'{root}': frames of a split are chosen in the Blender layout only")
    else:
        if colorspace == "linear":
            what = {"nerfstudio": "a nerfstudio transforms.json", "llff": "LLFF data",
                    "colmap": "a COLMAP model"}[fmt]
            raise UserError(f"--colorspace linear needs a drnerf dataset (EXR per view); this "
                            f"is {what}")
        load = {"nerfstudio": _load_nerfstudio, "llff": _load_llff, "colmap": _load_colmap}[fmt]
        ds = load(root, split, int(downscale))
    ds.bg = bg
    return ds


def load_split_by_size(path, split: str, **kw) -> list:
    """A split as one :class:`Dataset` per image size, in the order of each size's first
    frame: the scene split of a scene whose sensors have films of several aspects holds
    images of several sizes, where every other use of a split wants one. ``kw`` as for
    :func:`load_dataset`. A split of one size (or not in the Blender layout) is
    ``[load_dataset(path, split, **kw)]``."""
    from drnerf.io import image_size

    root = Path(path)
    meta_path = root / f"transforms_{split}.json"
    if detect_format(root) != "blender" or not meta_path.is_file():
        return [load_dataset(path, split, **kw)]
    meta = _read_json(meta_path)
    ext = ".exr" if kw.get("colorspace") == "linear" else ".png"
    frames = meta.get("frames") if isinstance(meta.get("frames"), list) else []
    groups: dict = {}
    for i, fr in enumerate(frames):
        where = f"{meta_path} frame {i}"
        if not isinstance(fr, dict):
            return [load_dataset(path, split, **kw)]       # its own error
        groups.setdefault(image_size(_image_file(root, fr.get("file_path"), where, ext)),
                          []).append(i)
    if len(groups) <= 1:
        return [load_dataset(path, split, **kw)]
    return [load_dataset(path, split, frames=idx, **kw) for idx in groups.values()]
