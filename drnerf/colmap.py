"""COLMAP sparse models: ``cameras``, ``images`` and ``points3D``, binary or text.

COLMAP (the structure-from-motion tool behind most real NeRF and Gaussian-splatting captures)
writes its reconstruction as three files in ``sparse/0/``, either binary (``.bin``) or text
(``.txt``), in the layout of COLMAP's documentation:

- **cameras**: per camera an id, a model (``PINHOLE``, ``OPENCV``, ...; binary: the model's
  number), the image width and height, and the model's parameters (:data:`MODELS`).
- **images**: per registered image an id, the rotation as a unit quaternion ``(qw, qx, qy,
  qz)`` and the translation ``t`` of its *world-to-camera* transform ``X_cam = R X + t`` in
  OpenCV axes (+Z forward, +Y down), its camera id, its file name (relative to the image
  folder), and its 2D points with the id of the 3D point each observes (-1: none).
- **points3D**: per point an id, its position, colour, reprojection error and track.

Binary files are little-endian: counts and ids of points are uint64, camera, model and image
ids int32, all real numbers float64. A pixel's centre is at ``(i + 0.5, j + 0.5)``, drnerf's
convention, so principal points are used as they are.

:func:`read_model` returns :class:`Camera` and :class:`Image` records and the 3D points;
:func:`write_model` writes the same layout (for tests and for converting datasets). Malformed
files raise :class:`~drnerf.errors.UserError` naming the file.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drnerf.errors import UserError

#: COLMAP's camera models: name → (model number in binary files, parameter names).
MODELS = {
    "SIMPLE_PINHOLE": (0, ("f", "cx", "cy")),
    "PINHOLE": (1, ("fx", "fy", "cx", "cy")),
    "SIMPLE_RADIAL": (2, ("f", "cx", "cy", "k")),
    "RADIAL": (3, ("f", "cx", "cy", "k1", "k2")),
    "OPENCV": (4, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    "OPENCV_FISHEYE": (5, ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")),
    "FULL_OPENCV": (6, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5",
                        "k6")),
    "FOV": (7, ("fx", "fy", "cx", "cy", "omega")),
    "SIMPLE_RADIAL_FISHEYE": (8, ("f", "cx", "cy", "k")),
    "RADIAL_FISHEYE": (9, ("f", "cx", "cy", "k1", "k2")),
    "THIN_PRISM_FISHEYE": (10, ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4",
                                "sx1", "sy1")),
}
_BY_NUMBER = {num: name for name, (num, _) in MODELS.items()}
#: The models drnerf loads: pinhole, and the radial-tangential (OpenCV) family whose
#: distortion :func:`drnerf.loaders.undistort_image` removes.
SUPPORTED = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV")


@dataclass
class Camera:
    id: int
    model: str
    width: int
    height: int
    params: tuple

    def param(self, name: str) -> float:
        return float(self.params[MODELS[self.model][1].index(name)])

    def focal(self) -> tuple:
        """(fx, fy)."""
        names = MODELS[self.model][1]
        if "f" in names:
            return self.param("f"), self.param("f")
        return self.param("fx"), self.param("fy")

    def opencv_coefficients(self, where: str):
        """(k1, k2, k3, p1, p2) of OpenCV's radial-tangential model, None for a pinhole
        camera; UserError for a fisheye or other model drnerf cannot undo."""
        names = MODELS[self.model][1]
        if self.model not in SUPPORTED:
            raise UserError(f"{where}: camera {self.id} is {self.model}, not supported (pinhole "
                            "and OpenCV cameras are); undistort the images first (colmap "
                            "image_undistorter) and read its sparse/ model")
        if self.model == "FULL_OPENCV" and any(self.param(k) for k in ("k4", "k5", "k6")):
            raise UserError(f"{where}: camera {self.id} is FULL_OPENCV with k4..k6 (a rational "
                            "model); undistort the images first (colmap image_undistorter)")
        get = {k: self.param(k) for k in names if k not in ("f", "fx", "fy", "cx", "cy")}
        k1 = get.get("k1", get.get("k", 0.0))
        c = (k1, get.get("k2", 0.0), get.get("k3", 0.0), get.get("p1", 0.0), get.get("p2", 0.0))
        return c if any(c) else None


@dataclass
class Image:
    id: int
    qvec: np.ndarray          # (qw, qx, qy, qz), world-to-camera rotation
    tvec: np.ndarray          # world-to-camera translation
    camera_id: int
    name: str
    point3d_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def world_to_camera(self) -> np.ndarray:
        """(4, 4) OpenCV world-to-camera ``[R | t]``."""
        m = np.eye(4)
        m[:3, :3] = quaternion_to_rotation(self.qvec)
        m[:3, 3] = self.tvec
        return m


def quaternion_to_rotation(q) -> np.ndarray:
    """The rotation of the unit quaternion ``(w, x, y, z)`` (normalised first).
    Example: (cos 45°, 0, 0, sin 45°) turns +X onto +Y."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def rotation_to_quaternion(R) -> np.ndarray:
    """(w, x, y, z) with w >= 0 of a rotation matrix (the inverse of
    :func:`quaternion_to_rotation`)."""
    R = np.asarray(R, np.float64)
    # Shepperd's method: divide by the largest of 4w², 4x², 4y², 4z² for accuracy
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s,
                      (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([(R[2, 1] - R[1, 2]) / s, s / 4, (R[0, 1] + R[1, 0]) / s,
                      (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, s / 4,
                      (R[1, 2] + R[2, 1]) / s])
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s,
                      (R[1, 2] + R[2, 1]) / s, s / 4])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


# --------------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------------

class _Reader:
    """Little-endian fields from a byte string, with one clear error where it ends early."""

    def __init__(self, data: bytes, where: str):
        self.data, self.pos, self.where = data, 0, where

    def take(self, fmt: str):
        size = struct.calcsize("<" + fmt)
        if self.pos + size > len(self.data):
            raise UserError(f"{self.where}: the file ends early (byte {self.pos} of "
                            f"{len(self.data)}): a truncated or non-COLMAP file")
        out = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += size
        return out

    def array(self, dtype, count: int) -> np.ndarray:
        size = np.dtype(dtype).itemsize * count
        if self.pos + size > len(self.data):
            raise UserError(f"{self.where}: the file ends early (byte {self.pos} of "
                            f"{len(self.data)}): a truncated or non-COLMAP file")
        out = np.frombuffer(self.data, dtype, count, self.pos)
        self.pos += size
        return out

    def name(self) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise UserError(f"{self.where}: an image name runs to the end of the file")
        text = self.data[self.pos:end].decode("utf-8", errors="replace")
        self.pos = end + 1
        return text

    def done(self) -> None:
        if self.pos != len(self.data):
            raise UserError(f"{self.where}: {len(self.data) - self.pos} bytes after the last "
                            "record: not a COLMAP model of this layout")


def _count(r: _Reader, what: str) -> int:
    (n,) = r.take("Q")
    if n > len(r.data):
        raise UserError(f"{r.where}: claims {n} {what}, more than the file can hold: not a "
                        "COLMAP binary file")
    return n


def _model_of(number_or_name, where: str) -> str:
    if isinstance(number_or_name, int):
        if number_or_name not in _BY_NUMBER:
            raise UserError(f"{where}: unknown camera model number {number_or_name}")
        return _BY_NUMBER[number_or_name]
    if number_or_name not in MODELS:
        raise UserError(f"{where}: unknown camera model {number_or_name!r} (COLMAP's are "
                        f"{', '.join(MODELS)})")
    return number_or_name


def _check_camera(cam: Camera, where: str) -> Camera:
    if not (cam.width > 0 and cam.height > 0 and np.all(np.isfinite(cam.params))):
        raise UserError(f"{where}: camera {cam.id} needs a size > 0 and finite parameters")
    fx, fy = cam.focal()
    if not (fx > 0 and fy > 0):
        raise UserError(f"{where}: camera {cam.id} has focal length {fx:g}, {fy:g}; it must "
                        "be > 0")
    return cam


def _read_cameras_bin(path: Path) -> dict:
    r = _Reader(path.read_bytes(), str(path))
    cams = {}
    for _ in range(_count(r, "cameras")):
        cid, model_no, w, h = r.take("iiQQ")
        model = _model_of(model_no, str(path))
        params = r.take("d" * len(MODELS[model][1]))
        cams[cid] = _check_camera(Camera(cid, model, int(w), int(h), tuple(params)), str(path))
    r.done()
    return cams


def _text_rows(path: Path) -> list:
    """(line number in the file, text) of a COLMAP text file's lines without its ``#``
    comments (empty lines kept: an image's line of 2D points may be empty)."""
    try:
        lines = path.read_text().splitlines()
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a text file (a binary model is named .bin)") from None
    return [(n + 1, ln.strip()) for n, ln in enumerate(lines) if not ln.lstrip().startswith("#")]


def _numbers(tokens: list, kind, where: str) -> list:
    try:
        return [kind(t) for t in tokens]
    except ValueError:
        raise UserError(f"{where}: expected numbers, got {' '.join(tokens)[:80]!r}") from None


def _text_records(path: Path, layout: str):
    """(tokens, where) of each non-empty line of a one-line-per-record text file; UserError
    for a line with fewer fields than ``layout`` names before its ``[]`` part."""
    need = sum(1 for word in layout.split() if not word.endswith("[]"))
    for n, row in _text_rows(path):
        if not row:
            continue
        t = row.split()
        where = f"{path} line {n}"
        if len(t) < need:
            raise UserError(f"{where}: expected {layout}")
        yield t, where


def _read_cameras_txt(path: Path) -> dict:
    cams = {}
    for t, where in _text_records(path, "CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]"):
        model = _model_of(t[1], where)
        n = len(MODELS[model][1])
        if len(t) != 4 + n:
            raise UserError(f"{where}: {model} has {n} parameters, the line gives {len(t) - 4}")
        cid, w, h = _numbers([t[0], t[2], t[3]], int, where)
        params = tuple(_numbers(t[4:], float, where))
        cams[cid] = _check_camera(Camera(cid, model, w, h, params), where)
    return cams


def _read_images_bin(path: Path) -> dict:
    r = _Reader(path.read_bytes(), str(path))
    images = {}
    for _ in range(_count(r, "images")):
        iid, qw, qx, qy, qz, tx, ty, tz, cid = r.take("idddddddi")
        name = r.name()
        n2d = _count(r, "2D points")
        pts = r.array(np.dtype([("x", "<f8"), ("y", "<f8"), ("id", "<i8")]), n2d)
        images[iid] = Image(iid, np.array([qw, qx, qy, qz]), np.array([tx, ty, tz]), cid, name,
                            np.array(pts["id"], np.int64))
    r.done()
    return images


def _read_images_txt(path: Path) -> dict:
    rows = _text_rows(path)
    while rows and not rows[-1][1]:
        rows.pop()
    images, k = {}, 0
    while k < len(rows):
        n, row = rows[k]
        if not row:
            k += 1
            continue
        t = row.split(maxsplit=9)
        where = f"{path} line {n}"
        if len(t) != 10:
            raise UserError(f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME")
        iid, cid = _numbers([t[0], t[8]], int, where)
        q = np.array(_numbers(t[1:5], float, where))
        tv = np.array(_numbers(t[5:8], float, where))
        n2, line2 = rows[k + 1] if k + 1 < len(rows) else (n + 1, "")
        pts = line2.split()
        if len(pts) % 3:
            raise UserError(f"{path} line {n2}: 2D points come as X Y POINT3D_ID triples (each "
                            "image line is followed by its line of 2D points, which may be "
                            "empty)")
        ids = np.array(_numbers(pts[2::3], int, f"{path} line {n2}"), np.int64)
        images[iid] = Image(iid, q, tv, cid, t[9], ids)
        k += 2
    return images


def _read_points_bin(path: Path) -> dict:
    r = _Reader(path.read_bytes(), str(path))
    ids, xyz = [], []
    for _ in range(_count(r, "points")):
        pid, x, y, z, _r, _g, _b, _err, n_track = r.take("QdddBBBdQ")
        if n_track * 8 > len(r.data):
            raise UserError(f"{path}: a track of {n_track} observations, more than the file "
                            "holds: not a COLMAP binary file")
        r.array(np.int32, 2 * n_track)
        ids.append(pid)
        xyz.append((x, y, z))
    r.done()
    return _points(ids, xyz)


def _read_points_txt(path: Path) -> dict:
    ids, xyz = [], []
    for t, where in _text_records(path, "POINT3D_ID X Y Z R G B ERROR TRACK[]"):
        ids.append(_numbers(t[:1], int, where)[0])
        xyz.append(tuple(_numbers(t[1:4], float, where)))
    return _points(ids, xyz)


def _points(ids: list, xyz: list) -> dict:
    return {"ids": np.asarray(ids, np.int64), "xyz": np.asarray(xyz, np.float64).reshape(-1, 3)}


def find_model(root: Path) -> Path | None:
    """The folder of a COLMAP model under a dataset folder: ``sparse/0/`` (COLMAP's mapper),
    else ``sparse/`` (its image undistorter), else None. A folder with a cameras or images
    file counts (:func:`read_model` names what else it lacks)."""
    for d in (root / "sparse" / "0", root / "sparse"):
        if any((d / f"{name}{ext}").is_file() for name in ("cameras", "images")
               for ext in (".bin", ".txt")):
            return d
    return None


def read_model(folder) -> tuple:
    """``(cameras {id: Camera}, images {id: Image}, points {'ids', 'xyz'} or None)`` of the
    model in ``folder`` (binary files when present, else text)."""
    folder = Path(folder)
    ext = ".bin" if any((folder / f"{n}.bin").is_file() for n in ("cameras", "images")) \
        else ".txt"
    readers = {".bin": (_read_cameras_bin, _read_images_bin, _read_points_bin),
               ".txt": (_read_cameras_txt, _read_images_txt, _read_points_txt)}[ext]
    for name in ("cameras", "images"):
        if not (folder / f"{name}{ext}").is_file():
            have = sorted(p.name for p in folder.iterdir() if p.is_file()
                          and p.suffix in (".bin", ".txt"))
            raise UserError(f"{folder}: no {name}{ext} (it has {', '.join(have) or 'none'}): a "
                            "COLMAP model needs cameras, images and points3D")
    cams = readers[0](folder / f"cameras{ext}")
    images = readers[1](folder / f"images{ext}")
    pts_file = folder / f"points3D{ext}"
    points = readers[2](pts_file) if pts_file.is_file() else None
    for im in images.values():
        if im.camera_id not in cams:
            raise UserError(f"{folder / ('images' + ext)}: image {im.name!r} uses camera "
                            f"{im.camera_id}, which cameras{ext} does not define")
        norm = float(np.linalg.norm(im.qvec))
        if not (np.all(np.isfinite(im.qvec)) and np.all(np.isfinite(im.tvec))
                and abs(norm - 1.0) <= 1e-2):
            raise UserError(f"{folder / ('images' + ext)}: image {im.name!r} needs a finite "
                            f"unit quaternion (QW QX QY QZ, norm {norm:.4g}) and translation")
    return cams, images, points


# --------------------------------------------------------------------------------------------
# Writing (the same layout)
# --------------------------------------------------------------------------------------------

def write_model(folder, cameras: list, images: list, points: dict | None = None,
                text: bool = False) -> None:
    """Write ``cameras`` (:class:`Camera`), ``images`` (:class:`Image`, each 2D point given
    by its 3D point id only: the 2D positions are written as 0) and ``points`` ({'ids',
    'xyz'}; colour 128 and error 0, each point's track the images whose ``point3d_ids`` name
    it) as COLMAP's ``cameras``, ``images`` and ``points3D`` files in ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    points = points or {"ids": np.zeros(0, np.int64), "xyz": np.zeros((0, 3))}
    tracks = {int(p): [] for p in points["ids"]}
    for im in images:
        for k, p in enumerate(im.point3d_ids):
            if int(p) in tracks:
                tracks[int(p)].append((im.id, k))
    if text:
        lines = ["# Camera list with one line of data per camera:"]
        lines += [" ".join([str(c.id), c.model, str(c.width), str(c.height)]
                           + [repr(float(v)) for v in c.params]) for c in cameras]
        (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
        lines = ["# Image list with two lines of data per image:"]
        for im in images:
            lines.append(" ".join([str(im.id)] + [repr(float(v)) for v in im.qvec]
                                  + [repr(float(v)) for v in im.tvec]
                                  + [str(im.camera_id), im.name]))
            lines.append(" ".join(f"0 0 {int(p)}" for p in im.point3d_ids))
        (folder / "images.txt").write_text("\n".join(lines) + "\n")
        lines = ["# 3D point list with one line of data per point:"]
        for pid, xyz in zip(points["ids"], points["xyz"]):
            track = " ".join(f"{i} {k}" for i, k in tracks[int(pid)])
            x, y, z = (repr(float(v)) for v in xyz)
            lines.append(f"{int(pid)} {x} {y} {z} 128 128 128 0.0 {track}")
        (folder / "points3D.txt").write_text("\n".join(lines) + "\n")
        return
    out = [struct.pack("<Q", len(cameras))]
    for c in cameras:
        out.append(struct.pack("<iiQQ", c.id, MODELS[c.model][0], c.width, c.height))
        out.append(struct.pack("<" + "d" * len(c.params), *c.params))
    (folder / "cameras.bin").write_bytes(b"".join(out))
    out = [struct.pack("<Q", len(images))]
    for im in images:
        out.append(struct.pack("<idddddddi", im.id, *im.qvec, *im.tvec, im.camera_id))
        out.append(im.name.encode() + b"\0")
        out.append(struct.pack("<Q", len(im.point3d_ids)))
        for p in im.point3d_ids:
            out.append(struct.pack("<ddq", 0.0, 0.0, int(p)))
    (folder / "images.bin").write_bytes(b"".join(out))
    out = [struct.pack("<Q", len(points["ids"]))]
    for pid, xyz in zip(points["ids"], points["xyz"]):
        track = tracks[int(pid)]
        out.append(struct.pack("<QdddBBBdQ", int(pid), *map(float, xyz), 128, 128, 128, 0.0,
                               len(track)))
        out.append(b"".join(struct.pack("<ii", i, k) for i, k in track))
    (folder / "points3D.bin").write_bytes(b"".join(out))
