"""Compare two renders (or two folders of renders): metrics per pair, means, thresholds.

The library behind ``drnerf compare``. ``A`` is always the **reference**, ``B`` the test.

Pipeline for one pair and one channel group (``rgb``, ``a``, ``depth`` or a channel/layer name):

1. Read both files (:func:`load_channels`): EXR channels by name (linear), PNG/JPEG as
   R,G,B[,A] or Y[,A] values in [0, 1] as stored (sRGB-encoded).
2. Pick the group's channels in each file (:func:`resolve_channels`); sizes and channel
   counts must agree.
3. NaN/Inf: pixels with a non-finite value in either image are counted; policy ``fail``
   (default) raises UserError, ``exclude`` drops them from every metric (warning on stderr).
4. Colour groups are brought to one comparison space (:func:`resolve_space`):
   ``srgb`` (display values in [0, 1]: LDR metrics, LDR-FLIP) or ``linear`` (HDR metrics,
   HDR-FLIP). Default: ``srgb`` when both files are PNG/JPEG, else ``linear`` (a PNG paired with
   an EXR is decoded to linear). ``--exposure EV`` scales linear values by 2^EV; ``--tonemap
   srgb|aces`` maps them to display values and implies ``srgb``. Data groups (alpha, depth,
   other named channels) are compared as stored.
5. Metrics (:mod:`drnerf.metrics`) over the valid pixels (``--mask alpha``: alpha of A > 0).

``--bg white|black`` first composites every file with an alpha channel over that colour
(:func:`over_background`), as ``drnerf eval`` does: PNG/JPEG straight alpha in the stored
(sRGB) values, ``rgb a + bg (1 - a)``; EXR premultiplied linear, ``rgb + bg (1 - a)``. A file
without alpha is used as is (e.g. a render already composited on that background).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drnerf import metrics as M
from drnerf.errors import UserError
from drnerf.io import IMAGE_EXTENSIONS, LDR_EXTENSIONS, read_exr, read_image, srgb_to_linear

#: Every metric, in table order.
ALL_METRICS = ("psnr", "ssim", "flip", "mse", "rmse", "mae", "relmse", "smape")
DEFAULT_METRICS = ("psnr", "ssim", "flip", "mae", "relmse")
SPACES = ("auto", "srgb", "linear")
NAN_POLICIES = ("fail", "exclude")
#: Candidate channel names of the ``depth`` group, first match wins.
DEPTH_NAMES = ("Z", "depth", "Depth", "D", "distance")
BACKGROUNDS = {"white": 1.0, "black": 0.0}


@dataclass(frozen=True)
class CompareOptions:
    """How to compare (validated on construction).

    metrics: names from ALL_METRICS. channels: groups ('rgb', 'a', 'depth', channel or layer
    name). exposure: EV added to colour groups (linear x 2^EV). tonemap: 'none', 'srgb',
    'aces'. space: 'auto', 'srgb', 'linear'. peak: PSNR peak (None: 1 for colour and alpha,
    max |A| for other data). mask: None or 'alpha'. nan_policy: 'fail' or 'exclude'.
    bg: None or 'white' / 'black' (composite files with alpha over it first).
    """

    metrics: tuple = DEFAULT_METRICS
    channels: tuple = ("rgb",)
    exposure: float = 0.0
    tonemap: str = "none"
    space: str = "auto"
    peak: float | None = None
    mask: str | None = None
    nan_policy: str = "fail"
    bg: str | None = None

    def __post_init__(self):
        bad = [m for m in self.metrics if m not in ALL_METRICS]
        if bad or not self.metrics:
            raise UserError(f"unknown metric(s) {bad or '(none)'}: "
                            f"choose from {','.join(ALL_METRICS)}")
        if not self.channels or any(not c for c in self.channels):
            raise UserError("--channels needs comma-separated names, e.g. rgb or rgb,depth")
        _check_choice("tonemap", self.tonemap, M.TONEMAPS)
        _check_choice("space", self.space, SPACES)
        _check_choice("nan-policy", self.nan_policy, NAN_POLICIES)
        if self.bg not in (None, *BACKGROUNDS):
            raise UserError(f"--bg must be one of {', '.join(BACKGROUNDS)}, got '{self.bg}'")
        if self.mask not in (None, "alpha"):
            raise UserError(f"--mask must be 'alpha', got '{self.mask}'")
        if self.tonemap != "none" and self.space == "linear":
            raise UserError(f"--tonemap {self.tonemap} gives display values: it cannot be used "
                            "with --space linear")
        if not math.isfinite(self.exposure):
            raise UserError(f"--exposure must be a finite number, got {self.exposure}")
        if self.peak is not None and not (math.isfinite(self.peak) and self.peak > 0):
            raise UserError(f"--peak must be a positive number, got {self.peak}")


def _check_choice(name, value, choices):
    if value not in choices:
        raise UserError(f"--{name} must be one of {', '.join(choices)}, got '{value}'")


# ----------------------------------------------------------------------------------------- loading

@dataclass
class Channels:
    """A file's channels: ``{name: float32 [H, W]}``; encoding 'srgb' (PNG/JPEG) or 'linear'."""

    path: Path
    planes: dict
    encoding: str


def load_channels(path) -> Channels:
    """Read an image file into named channels (see module docstring)."""
    path = Path(path)
    if path.suffix.lower() in LDR_EXTENSIONS:
        img = read_image(path)
        names = {1: "Y", 2: "YA", 3: "RGB", 4: "RGBA"}[img.shape[-1]]
        return Channels(path, {n: img[:, :, i] for i, n in enumerate(names)}, "srgb")
    if path.suffix.lower() == ".exr":
        return Channels(path, read_exr(path), "linear")
    raise UserError(f"'{path}': unsupported image type '{path.suffix}' "
                    f"(expected one of {', '.join(IMAGE_EXTENSIONS)})")


def over_background(ch: Channels, bg: str) -> Channels:
    """``ch`` with R, G, B composited over a constant grey ``b`` (``bg``: white 1, black 0)
    where the file has R, G, B and A: straight alpha (PNG/JPEG) ``c a + b (1 - a)``,
    premultiplied (EXR) ``c + b (1 - a)``. Files without alpha come back unchanged.
    Example: a PNG pixel with c = 0.2, a = 0.5 over white gives 0.6."""
    p = ch.planes
    if not all(k in p for k in "RGBA"):
        return ch
    b, a = BACKGROUNDS[bg], p["A"]
    straight = ch.encoding == "srgb"
    planes = dict(p)
    for k in "RGB":
        planes[k] = (p[k] * a if straight else p[k]) + b * (1.0 - a)
    return Channels(ch.path, planes, ch.encoding)


def _layer(planes: dict, suffixes) -> list | None:
    """Names 'L.s' for every s in suffixes if exactly one layer L has them all."""
    layers = {n.rsplit(".", 1)[0] for n in planes if "." in n}
    found = [L for L in sorted(layers) if all(f"{L}.{s}" in planes for s in suffixes)]
    return [f"{found[0]}.{s}" for s in suffixes] if len(found) == 1 else None


def resolve_channels(token: str, ch: Channels) -> tuple[list, bool]:
    """Channel names of group ``token`` in ``ch`` and whether the group is colour.

    'rgb': R,G,B (or a single layer's L.R, L.G, L.B; or Y for gray files) - colour.
    'a'/'alpha': A (or L.A). 'depth'/'z': Z, depth, D, ... (or L.Z / L.depth).
    Any other token: an exact channel name, or a layer prefix (L.R,L.G,L.B is colour, else all
    L.* channels sorted). Raises UserError listing the file's channels when nothing matches.
    """
    p, t = ch.planes, token.lower()
    if t == "rgb":
        names = ["R", "G", "B"] if all(k in p for k in "RGB") else _layer(p, "RGB")
        names = names or (["Y"] if "Y" in p else None)
        found = (names, True)
    elif t in ("a", "alpha"):
        found = (["A"] if "A" in p else _layer(p, ["A"]), False)
    elif t in ("depth", "z"):
        direct = [n for n in DEPTH_NAMES if n in p]
        layered = next((_layer(p, [n]) for n in DEPTH_NAMES if _layer(p, [n])), None)
        found = (direct[:1] or layered, False)
    elif token in p:
        found = ([token], False)
    elif all(f"{token}.{s}" in p for s in "RGB"):
        found = ([f"{token}.{s}" for s in "RGB"], True)
    else:
        found = (sorted(n for n in p if n.startswith(token + ".")) or None, False)
    if not found[0]:
        raise UserError(f"'{ch.path}' has no channel(s) for '{token}' "
                        f"(it has: {', '.join(sorted(p))}); choose with --channels")
    return found


# ---------------------------------------------------------------------------------------- one pair

def resolve_space(enc_a: str, enc_b: str, opts: CompareOptions) -> str:
    """Comparison space of a colour group: 'srgb' (display, LDR metrics) or 'linear'."""
    if opts.tonemap != "none":
        return "srgb"
    if opts.space != "auto":
        return opts.space
    return "srgb" if enc_a == enc_b == "srgb" else "linear"


def to_space(x, encoding: str, space: str, opts: CompareOptions) -> np.ndarray:
    """Colour values x [H, W, C] stored with ``encoding`` in the comparison ``space``."""
    if space == "srgb" and encoding == "srgb" and opts.exposure == 0 and opts.tonemap != "aces":
        return x  # compared as stored, no rounding from a decode/encode round trip
    lin = x if encoding == "linear" else srgb_to_linear(x)
    lin = M.apply_exposure(lin, opts.exposure) if opts.exposure else lin
    if space == "linear":
        return lin
    return M.tonemap(lin, "srgb" if opts.tonemap == "none" else opts.tonemap)


@dataclass
class PairResult:
    """Metrics of one pair and channel group; ``values[name]`` is a float or None (n/a)."""

    name: str
    a: str
    b: str
    group: str
    channels: list
    space: str
    peak: float
    pixels: int
    excluded: int
    values: dict
    error_map: np.ndarray | None = field(default=None, repr=False)
    error_label: str = ""

    def to_json(self) -> dict:
        d = {k: v for k, v in dataclasses.asdict(self).items() if k not in ("error_map",
                                                                             "error_label")}
        d["values"] = {k: json_number(v) for k, v in self.values.items()}
        d["peak"] = json_number(self.peak)
        d["flip_mode"] = None if self.values.get("flip") is None else \
            ("HDR" if self.space == "linear" else "LDR")
        return d


def json_number(v):
    """JSON-safe number: inf -> "inf", -inf -> "-inf", NaN/None -> null."""
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return v


def _stack(ch: Channels, names: list) -> np.ndarray:
    shapes = {ch.planes[n].shape for n in names}
    if len(shapes) != 1:
        raise UserError(f"'{ch.path}': channels {names} have different sizes {sorted(shapes)}")
    return np.stack([ch.planes[n] for n in names], axis=-1).astype(np.float32)


def _check_sizes(a: np.ndarray, b: np.ndarray, ca: Channels, cb: Channels, token: str):
    if a.shape[:2] != b.shape[:2]:
        raise UserError(f"different sizes: '{ca.path}' is {a.shape[1]}x{a.shape[0]}, "
                        f"'{cb.path}' is {b.shape[1]}x{b.shape[0]} (width x height)")
    if a.shape[-1] != b.shape[-1]:
        raise UserError(f"channel group '{token}': '{ca.path}' has {a.shape[-1]} channel(s), "
                        f"'{cb.path}' has {b.shape[-1]}")


def _alpha(ca: Channels, cb: Channels) -> np.ndarray:
    for ch in (ca, cb):
        try:
            names, _ = resolve_channels("a", ch)
        except UserError:
            continue
        return ch.planes[names[0]]
    raise UserError(f"--mask alpha: neither '{ca.path}' nor '{cb.path}' has an alpha channel")


def _finite_mask(a, b, ca, cb, token, opts, warn, region=None) -> np.ndarray | None:
    """Pixels finite in both images (or outside ``region``); None when all are.

    Applies the NaN/Inf policy to the pixels inside ``region`` (bool [H, W]; None = all).
    """
    outside = np.zeros(a.shape[:2], bool) if region is None else ~region
    fa = np.isfinite(a).all(axis=-1) | outside
    fb = np.isfinite(b).all(axis=-1) | outside
    finite = fa & fb
    if finite.all():
        return None
    counts = [f"'{c.path}' has {int((~f).sum())}" for c, f in ((ca, fa), (cb, fb)) if not f.all()]
    what = f"NaN/Inf pixels in channel group '{token}': {' and '.join(counts)}"
    if opts.nan_policy == "fail":
        raise UserError(f"{what} (use --nan-policy exclude to leave them out of the metrics)")
    warn(f"{what}; {int((~finite).sum())} pixel(s) excluded from the metrics")
    return finite


def _metric_values(a, b, valid, colour, space, peak, opts, want_map):
    """{metric: value} and the error map (FLIP map when computed, else |b - a|)."""
    values, fmap = {}, None
    for m in opts.metrics:
        if m == "psnr":
            values[m] = M.psnr(a, b, peak, valid)
        elif m == "ssim":
            values[m] = M.ssim(a, b, peak, valid)
        elif m == "flip":
            if colour and a.shape[-1] in (1, 3):
                fmap = M.flip_map(a, b, hdr=(space == "linear"))
                values[m] = M.mean_over_mask(fmap, valid)
            else:
                values[m] = None
        else:
            values[m] = getattr(M, m)(a, b, valid)
    if not want_map:
        return values, None, ""
    if fmap is not None:
        return values, fmap, f"FLIP ({'HDR' if space == 'linear' else 'LDR'})"
    return values, M.abs_error_map(a, b), "absolute error"


def compare_images(path_a, path_b, opts: CompareOptions, name: str | None = None,
                   warn=lambda msg: None, want_map: bool = False) -> list:
    """Compare two image files: one :class:`PairResult` per channel group in opts.channels."""
    ca, cb = load_channels(path_a), load_channels(path_b)
    if opts.bg is not None:
        ca, cb = over_background(ca, opts.bg), over_background(cb, opts.bg)
    results = []
    for token in opts.channels:
        (na, colour), (nb, _) = resolve_channels(token, ca), resolve_channels(token, cb)
        a, b = _stack(ca, na), _stack(cb, nb)
        _check_sizes(a, b, ca, cb, token)
        inside = _alpha(ca, cb) > 0 if opts.mask == "alpha" else None
        finite = _finite_mask(a, b, ca, cb, token, opts, warn, inside)
        valid = finite if inside is None else (inside if finite is None else inside & finite)
        if valid is not None:  # excluded pixels = 0 in both: nothing leaks into SSIM/FLIP windows
            a, b = np.where(valid[..., None], a, 0), np.where(valid[..., None], b, 0)
        if colour:
            space = resolve_space(ca.encoding, cb.encoding, opts)
            a, b = to_space(a, ca.encoding, space, opts), to_space(b, cb.encoding, space, opts)
            peak = opts.peak or 1.0
        else:
            space = "data"
            peak = opts.peak or (1.0 if token.lower() in ("a", "alpha") else _data_peak(a, valid))
        values, emap, label = _metric_values(a, b, valid, colour, space, peak, opts, want_map)
        pixels = a.shape[0] * a.shape[1] if valid is None else int(valid.sum())
        results.append(PairResult(name or Path(path_b).name, str(path_a), str(path_b), token,
                                  na, space, float(peak), pixels,
                                  0 if finite is None else int((~finite).sum()), values,
                                  None if emap is None else _hide(emap, valid), label))
    return results


def _data_peak(a, valid) -> float:
    """PSNR peak of a data channel: max |a| over valid pixels (1 when that is 0)."""
    v = np.abs(a if valid is None else a[valid])
    peak = float(v.max()) if v.size else 0.0
    return peak if peak > 0 else 1.0


def _hide(emap, valid):
    """Error map with pixels outside ``valid`` set to NaN (drawn grey in heatmaps)."""
    return emap if valid is None else np.where(valid, emap, np.nan).astype(np.float32)


# ----------------------------------------------------------------------------------------- folders

def list_images(folder: Path) -> list:
    """Image files under ``folder`` (recursive, sorted, hidden files skipped), relative paths."""
    return sorted(p.relative_to(folder) for p in folder.rglob("*")
                  if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
                  and not any(part.startswith(".") for part in p.relative_to(folder).parts))


def _keyed(folder: Path, by_stem: bool) -> dict:
    files = list_images(folder)
    if not files:
        raise UserError(f"folder '{folder}' contains no image files "
                        f"({', '.join(IMAGE_EXTENSIONS)})")
    keyed = {}
    for rel in files:
        key = rel.with_suffix("").as_posix() if by_stem else rel.as_posix()
        if key in keyed:
            raise UserError(f"--pair-by-stem: '{folder / keyed[key]}' and '{folder / rel}' have "
                            "the same stem (remove one, or pair by full name without "
                            "--pair-by-stem)")
        keyed[key] = rel
    return keyed


def find_pairs(a, b, pair_by_stem: bool = False):
    """Pairs to compare: ``([(name, path_a, path_b)], only_in_a, only_in_b)``.

    Two files give one pair. Two folders are paired by relative path (``sub/r_0.png``), or with
    pair_by_stem by relative path without extension (``sub/r_0.png`` with ``sub/r_0.exr``).
    """
    a, b = Path(a), Path(b)
    for p in (a, b):
        if not p.exists():
            raise UserError(f"'{p}' does not exist")
    if a.is_dir() != b.is_dir():
        raise UserError(f"'{a}' and '{b}': compare two files or two folders, not one of each")
    if not a.is_dir():
        return [(b.name, a, b)], [], []
    ka, kb = _keyed(a, pair_by_stem), _keyed(b, pair_by_stem)
    common = sorted(set(ka) & set(kb))
    only_a = [ka[k].as_posix() for k in sorted(set(ka) - set(kb))]
    only_b = [kb[k].as_posix() for k in sorted(set(kb) - set(ka))]
    if not common:
        hint = "" if pair_by_stem else " (pair PNG with EXR by name with --pair-by-stem)"
        raise UserError(f"no files pair up between '{a}' ({len(ka)} images) and '{b}' "
                        f"({len(kb)} images){hint}")
    return [(kb[k].as_posix(), a / ka[k], b / kb[k]) for k in common], only_a, only_b


# ------------------------------------------------------------------------- aggregation, thresholds

def mean_rows(results: list, opts: CompareOptions) -> dict:
    """Per channel group, the mean of each metric over pairs (None where n/a).

    PSNR is the mean of per-pair PSNR (the NeRF protocol), so one identical pair makes it inf.
    """
    out = {}
    for group in opts.channels:
        rows = [r for r in results if r.group == group]
        out[group] = {m: (float(np.mean(vals)) if (vals := [r.values[m] for r in rows
                                                            if r.values[m] is not None]) else None)
                      for m in opts.metrics}
    return out


def threshold_failures(results: list, fail_below_psnr=None, fail_above_flip=None) -> list:
    """One line per pair and group whose PSNR < fail_below_psnr or FLIP > fail_above_flip."""
    fails = []
    for r in results:
        p, f = r.values.get("psnr"), r.values.get("flip")
        if fail_below_psnr is not None and p is not None and p < fail_below_psnr:
            fails.append(f"{r.name} [{r.group}]: PSNR {p:.2f} dB < {fail_below_psnr:g}")
        if fail_above_flip is not None and f is not None and f > fail_above_flip:
            fails.append(f"{r.name} [{r.group}]: FLIP {f:.4f} > {fail_above_flip:g}")
    return fails


def format_value(metric: str, v) -> str:
    """Table text of one value: PSNR 2 decimals or 'inf', SSIM/FLIP 4, others 4 significant."""
    if v is None:
        return "-"
    if math.isinf(v):
        return "inf"
    return f"{v:.2f}" if metric == "psnr" else f"{v:.4f}" if metric in ("ssim", "flip") \
        else f"{v:.4g}"


def format_table(results: list, means: dict | None, opts: CompareOptions) -> str:
    """Text table: one row per pair and group, then a mean row per group (when given)."""
    head = ["pair", "channels", "space", "peak"] + [m if m != "psnr" else "psnr_dB"
                                                    for m in opts.metrics]
    rows = [[r.name, r.group, r.space, f"{r.peak:.4g}"]
            + [format_value(m, r.values[m]) for m in opts.metrics] for r in results]
    for group, vals in (means or {}).items():
        rows.append(["mean", group, "", ""] + [format_value(m, vals[m]) for m in opts.metrics])
    widths = [max(len(x) for x in col) for col in zip(head, *rows)]
    line = lambda cells: "  ".join(c.ljust(w) if i < 3 else c.rjust(w)  # noqa: E731
                                   for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join([line(head)] + [line(r) for r in rows])


# ---------------------------------------------------------------------------------------- heatmaps

def write_heatmap(path, error_map: np.ndarray, title: str, label: str) -> None:
    """False-colour PNG of ``error_map`` (float [H, W]; NaN = excluded, drawn grey) with a bar.

    FLIP maps use the 'magma' colour map on [0, 1] (FLIP's own convention); other maps
    'inferno' on [0, max]. Written atomically (matplotlib's Agg backend, no display needed).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    import matplotlib

    from drnerf.io import atomic_output

    h, w = error_map.shape
    finite = error_map[np.isfinite(error_map)]
    is_flip = label.startswith("FLIP")
    vmax = 1.0 if is_flip else (float(finite.max()) if finite.size and finite.max() > 0 else 1.0)
    cmap = matplotlib.colormaps["magma" if is_flip else "inferno"].with_extremes(bad="0.5")
    width_in = 6.0
    fig = Figure(figsize=(width_in, max(2.0, width_in * h / w * 0.85 + 0.6)), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    im = ax.imshow(np.ma.masked_invalid(error_map), cmap=cmap, vmin=0.0, vmax=vmax,
                   interpolation="nearest")
    ax.set_axis_off()
    ax.set_title(title, fontsize=8)
    fig.colorbar(im, ax=ax, label=label)
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")


def heatmap_paths(target, results: list, is_folder: bool) -> list:
    """Where each result's heatmap goes.

    Files: ``target`` itself (``OUT_<group>.png`` when several groups). Folders: ``target`` is a
    folder and each pair's map is ``target/<relative path without extension>[_<group>].png``.
    """
    target = Path(target)
    groups = len({r.group for r in results}) > 1
    paths = []
    for r in results:
        tag = f"_{_safe(r.group)}" if groups else ""
        if is_folder:
            paths.append(target / f"{Path(r.name).with_suffix('').as_posix()}{tag}.png")
        else:
            paths.append(target.with_name(f"{target.stem}{tag}.png"))
    return paths


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
