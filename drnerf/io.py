"""Image files: EXR (named channels, half or float), PNG/JPEG, and atomic writes.

Conventions
-----------
- Images are numpy arrays ``[H, W, C]`` (row 0 at the top); single channels ``[H, W]``.
- :func:`read_image` returns float32. PNG/JPEG values are divided by the format's maximum
  (255 or 65535) and stay **as stored** (sRGB-encoded, not linearized); EXR values are linear.
- :func:`read_exr` returns every channel of the first part by its full name
  (``'R'``, ``'Z'``, ``'view.R'``, ...), float32 ``[H, W]``, whatever the stored type
  (half, float or uint).
- Every writer writes to a temporary file in the destination folder and renames it into place
  (:func:`atomic_output`), so an interrupted or failed write never leaves a half-written file.
- Bad input (missing file, corrupt file, not an image) raises :class:`~drnerf.errors.UserError`
  naming the path.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np

from drnerf.errors import UserError

#: Extensions read by imageio (8/16-bit, sRGB-encoded).
LDR_EXTENSIONS = (".png", ".jpg", ".jpeg")
#: Extensions read by the OpenEXR package (linear).
HDR_EXTENSIONS = (".exr",)
IMAGE_EXTENSIONS = LDR_EXTENSIONS + HDR_EXTENSIONS


# ---------------------------------------------------------------------------- atomic writes

def check_output_file(path, flag: str | None = None) -> None:
    """UserError (one line) unless ``path`` can be written as a file: not a folder, in a folder
    that exists and is writable. For options checked as a command starts, before its work.
    ``flag``: the option that named the path, for the message."""
    p = Path(path)
    what = f"{flag} '{p}'" if flag else f"'{p}'"
    if p.is_dir():
        raise UserError(f"cannot write {what}: it is a folder (give a file name)")
    if not p.parent.is_dir():
        above = next((q for q in p.parents if q.exists()), None)
        if above is not None and not above.is_dir():
            raise UserError(f"cannot write {what}: '{above}' is a file, not a folder (give "
                            "a path in a folder)")
        raise UserError(f"cannot write {what}: folder '{p.parent}' does not exist "
                        "(create it first)")
    if not os.access(p.parent, os.W_OK):
        raise UserError(f"cannot write {what}: folder '{p.parent}' is not writable")


def check_not_an_input(path, inputs: dict, flag: str, folder: bool = False) -> None:
    """UserError (one line) when the output ``path`` of option ``flag`` is one of the
    command's ``inputs`` ({what: path}, e.g. {'A': a, 'B': b}), which writing it would
    overwrite; ``folder``: ``path`` is an output folder, which may not be an input folder
    nor lie inside one (what it writes there would be read as input next time)."""
    out = Path(path).resolve()
    for what, given in inputs.items():
        if given is None:
            continue
        src = Path(given).resolve()
        if out == src or (folder and src.is_dir() and src in out.parents):
            how = "is" if out == src else "lies inside"
            raise UserError(f"{flag} '{path}' {how} the input {what} ('{given}'): writing there "
                            "would overwrite or add to what is read; choose another "
                            + ("folder" if folder else "file"))


@contextlib.contextmanager
def atomic_output(path):
    """Yield a temporary path next to ``path``; rename it to ``path`` if the block succeeds.

    The temporary name keeps the suffix of ``path`` (writers that choose a format from the
    extension still work). On an exception the temporary file is removed and ``path`` is left
    untouched. The parent folder must exist.

    >>> with atomic_output("out/a.png") as tmp:   # doctest: +SKIP
    ...     write_something(tmp)                   # out/a.png appears only now
    """
    path = Path(path)
    check_output_file(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=f".tmp{path.suffix}",
                               dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        if os.path.exists(tmp):  # mkstemp creates 0600: give the file the usual mode
            os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise


def _json_default(obj):
    import dataclasses

    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if dataclasses.is_dataclass(obj):
        return dataclasses.asdict(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def write_json(path, obj, allow_nan: bool = True) -> None:
    """Write ``obj`` as indented JSON (numpy numbers, arrays, paths and dataclasses allowed)
    atomically: a temporary file, then a rename. ``allow_nan=False``: strict JSON (NaN and
    inf raise ValueError)."""
    import json

    with atomic_output(path) as tmp:
        Path(tmp).write_text(json.dumps(obj, indent=2, default=_json_default,
                                        allow_nan=allow_nan) + "\n")


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# ---------------------------------------------------------------------------- colour

def srgb_to_linear(c):
    """sRGB-encoded values to linear (IEC 61966-2-1), elementwise.

    ``c <= 0.04045: c / 12.92``, else ``((c + 0.055) / 1.055) ** 2.4``; negative values are
    mapped with the sign kept. Example: ``srgb_to_linear(0.5) ≈ 0.21404``.

    c: numpy array of any shape (float); returns float array of the same shape.
    """
    c = np.asarray(c, dtype=np.float64 if np.asarray(c).dtype == np.float64 else np.float32)
    a = np.abs(c)
    lin = np.where(a <= 0.04045, a / 12.92, ((a + 0.055) / 1.055) ** 2.4)
    return (np.sign(c) * lin).astype(c.dtype)


def linear_to_srgb(x):
    """Linear values to sRGB encoding (IEC 61966-2-1), elementwise; inverse of srgb_to_linear.

    ``x <= 0.0031308: 12.92 x``, else ``1.055 x^(1/2.4) - 0.055``; no clipping (values
    above 1 stay above 1), negative values keep their sign. Example:
    ``linear_to_srgb(0.21404) ≈ 0.5``.

    x: numpy array of any shape (float); returns float array of the same shape.
    """
    x = np.asarray(x, dtype=np.float64 if np.asarray(x).dtype == np.float64 else np.float32)
    a = np.abs(x)
    enc = np.where(a <= 0.0031308, 12.92 * a, 1.055 * np.power(a, 1.0 / 2.4) - 0.055)
    return (np.sign(x) * enc).astype(x.dtype)


# ---------------------------------------------------------------------------- reading

def _check_readable(path: Path) -> None:
    if not path.exists():
        raise UserError(f"'{path}' does not exist")
    if path.is_dir():
        raise UserError(f"'{path}' is a folder, expected an image file")


def read_exr(path) -> dict:
    """All channels of an EXR file by name, as float32 ``[H, W]`` arrays.

    Channel names are kept exactly (``'R'``, ``'A'``, ``'Z'``, ``'depth'``, ``'view.R'``);
    half, float and uint channels are all returned as float32. A multi-part file gives the
    channels of every part: a later part's channel under its own name when no earlier part
    has that name, else as ``<part name>.<channel>``.

    Raises UserError naming the path for a missing, corrupt or non-EXR file.
    """
    import OpenEXR

    path = Path(path)
    _check_readable(path)
    try:
        f = OpenEXR.File(str(path), separate_channels=True)
        parts = [(str(part.name() or k), part.channels) for k, part in enumerate(f.parts)]
    except Exception as exc:  # the package raises RuntimeError for anything unreadable
        raise UserError(f"cannot read EXR '{path}': not a valid OpenEXR file "
                        f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})")
    out = {}
    for part, channels in parts:
        for name, ch in channels.items():
            if not isinstance(ch.pixels, np.ndarray) or ch.pixels.ndim != 2:
                raise UserError(f"EXR '{path}': channel '{name}' has no flat pixel array "
                                "(deep EXR files are not supported)")
            out[name if name not in out else f"{part}.{name}"] = np.asarray(ch.pixels,
                                                                             dtype=np.float32)
    if not out:
        raise UserError(f"EXR '{path}' has no channels")
    return out


def exr_image_channels(channels) -> list:
    """The EXR channel names that make its image, in order: R,G,B[,A] if present, else Y[,A],
    else every channel sorted by name (A, if there, last: it is the alpha)."""
    alpha = ["A"] if "A" in channels else []
    if all(k in channels for k in "RGB"):
        return ["R", "G", "B"] + alpha
    if "Y" in channels:
        return ["Y"] + alpha
    return sorted(k for k in channels if k != "A") + alpha


def image_from_exr_channels(channels: dict, path: Path) -> np.ndarray:
    """[H, W, C] from named channels, as :func:`exr_image_channels` orders them."""
    order = exr_image_channels(channels)
    shapes = {channels[k].shape for k in order}
    if len(shapes) != 1:
        raise UserError(f"EXR '{path}': channels {order} have different sizes {sorted(shapes)} "
                        "(subsampled channels are not supported)")
    return np.stack([channels[k] for k in order], axis=-1)


def read_image(path) -> np.ndarray:
    """An image file as float32 ``[H, W, C]``.

    PNG/JPEG: values / max of the integer type (255 or 65535), sRGB-encoded as stored, C = 1,
    3 or 4 (grayscale gets C = 1). EXR: linear; channels R, G, B (+A) when present, else Y (+A),
    else all channels sorted by name, A last (use :func:`read_exr` for named access).

    Raises UserError naming the path for a missing, corrupt or unsupported file.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext in HDR_EXTENSIONS:
        return image_from_exr_channels(read_exr(path), path)
    if ext not in LDR_EXTENSIONS:
        raise UserError(f"'{path}': unsupported image type '{path.suffix}' "
                        f"(expected one of {', '.join(IMAGE_EXTENSIONS)})")
    _check_readable(path)
    import imageio.v3 as iio

    try:
        data = _png16(path) if ext == ".png" else None
        if data is None:
            data = _pillow_converted(path)
        if data is None:
            data = iio.imread(path, plugin="pillow")
    except Exception:
        raise UserError(f"cannot read image '{path}': not a valid {ext[1:].upper()} file "
                        "(cannot decode it)") from None
    data = np.asarray(data)
    if data.ndim == 2:
        data = data[:, :, None]
    if data.ndim != 3 or data.shape[-1] not in (1, 2, 3, 4):
        raise UserError(f"image '{path}' has unsupported shape {data.shape} "
                        "(expected [H, W] or [H, W, 1|2|3|4])")
    if np.issubdtype(data.dtype, np.integer):
        return (data.astype(np.float32) / np.float32(np.iinfo(data.dtype).max))
    return data.astype(np.float32)


def image_size(path) -> tuple:
    """(width, height) of an image file: from the header for PNG/JPEG (Pillow), by reading it
    for EXR. UserError as :func:`read_image` for a file it cannot read."""
    path = Path(path)
    if path.suffix.lower() in LDR_EXTENSIONS:
        _check_readable(path)
        from PIL import Image

        try:
            with Image.open(path) as im:
                return tuple(int(v) for v in im.size)
        except Exception:
            pass                                      # read_image names what is wrong
    h, w = read_image(path).shape[:2]
    return int(w), int(h)


#: Pillow modes whose planes are not R, G, B (a CMYK JPEG from print software, YCbCr, Lab,
#: HSV): read converted to RGB by Pillow, not as four planes taken for RGBA.
OTHER_COLOUR_MODES = ("CMYK", "YCbCr", "LAB", "HSV")


def _pillow_converted(path: Path):
    """An image Pillow's plain decoding would misread, converted: one whose transparency is
    not an alpha channel, as uint8 RGBA ``[H, W, 4]`` (a palette image with transparent
    entries, PNG's tRNS, as pngquant and GIF-like tools write small images, or a grey or RGB
    image with a transparent colour key), or one in another colour model
    (:data:`OTHER_COLOUR_MODES`), as uint8 RGB; else None (read as any other)."""
    from PIL import Image

    with Image.open(path) as im:
        if im.mode in OTHER_COLOUR_MODES:
            return np.asarray(im.convert("RGB"))
        if im.mode not in ("P", "PA") and "transparency" not in im.info:
            return None
        if im.mode == "P" and "transparency" not in im.info:
            return np.asarray(im.convert("RGB"))
        return np.asarray(im.convert("RGBA"))


def _png16(path: Path):
    """A 16-bit PNG with colour (RGB, RGBA or grey + alpha) as uint16 ``[H, W, C]``, else
    None (the file is read as any other). Pillow reads these at 8 bits, keeping each value's
    high byte; pypng decodes all 16 (in Python: about a second for 800x800 RGBA)."""
    with open(path, "rb") as f:
        head = f.read(26)
    # signature (8), IHDR length and type (8), width, height (8), bit depth, colour type
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[24] != 16 or \
            head[25] not in (2, 4, 6):
        return None
    import png

    width, height, rows, info = png.Reader(filename=str(path)).asDirect()
    planes = int(info["planes"])
    data = np.vstack([np.asarray(row, np.uint16) for row in rows])
    return data.reshape(height, width, planes)


# ---------------------------------------------------------------------------- writing

def write_exr(path, channels: dict, half: bool = True) -> None:
    """Write named channels to an EXR file (ZIP compression), atomically.

    channels: ``{name: array [H, W]}`` (any float dtype; all the same shape), e.g.
    ``{'R': r, 'G': g, 'B': b, 'A': a, 'Z': depth}``. half=True stores float16 (relative
    rounding error <= 2^-11 within the half range), half=False float32.
    """
    import OpenEXR

    if not channels:
        raise UserError(f"write_exr('{path}'): no channels given")
    dtype = np.float16 if half else np.float32
    arrays = {str(k): np.ascontiguousarray(np.asarray(v), dtype=dtype) for k, v in channels.items()}
    shapes = {a.shape for a in arrays.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise UserError(f"write_exr('{path}'): channels must all be 2-D [H, W] of one shape, "
                        f"got {sorted(shapes)}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_output(path) as tmp:
        with OpenEXR.File(header, arrays) as f:
            f.write(str(tmp))


def write_png(path, img) -> None:
    """Write ``img`` ([H, W], [H, W, C] with C in 1..4; float in [0, 1] or uint8) as 8-bit PNG.

    Floats are clipped to [0, 1] and rounded (``round(255 x)``); values are written as given
    (encode linear data with :func:`linear_to_srgb` first). Atomic.
    """
    import imageio.v3 as iio

    img = np.asarray(img)
    if img.ndim == 3 and img.shape[-1] == 1:
        img = img[:, :, 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[-1] not in (2, 3, 4)):
        raise UserError(f"write_png('{path}'): expected [H, W] or [H, W, 1..4], got {img.shape}")
    if img.dtype != np.uint8:
        img = np.round(np.clip(np.nan_to_num(img.astype(np.float64)), 0.0, 1.0) * 255.0)
        img = img.astype(np.uint8)
    with atomic_output(path) as tmp:
        iio.imwrite(tmp, img, extension=".png")


def available_memory() -> int | None:
    """Bytes of memory available to new allocations (``MemAvailable``), None if unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def show_progress(enabled: bool = True) -> bool:
    """Whether to draw a progress bar: asked for, and standard error is a terminal (a bar
    written into a log file is noise)."""
    import sys

    return bool(enabled) and sys.stderr.isatty()
