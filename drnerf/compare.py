"""Compare two renders (or two folders of renders): metrics per pair, means, thresholds.

The library behind ``drnerf compare``. ``A`` is always the **reference**, ``B`` the test.

Pipeline for one pair and one channel group (``rgb``, ``a``, ``depth`` or a channel/layer name):

1. Read both files (:func:`load_channels`): EXR channels by name (linear), PNG/JPEG as
   R,G,B[,A] or Y[,A] values in [0, 1] as stored (sRGB-encoded).
2. Pick the group's channels in each file (:func:`resolve_channels`); sizes and channel
   counts must agree.
3. NaN/Inf: pixels with a non-finite value in either image (colour and the alpha it uses)
   are counted; policy ``fail`` (default) raises UserError, ``exclude`` drops them from every
   metric (warning on stderr).
4. Colour groups are brought to one comparison space (:func:`resolve_space`):
   ``srgb`` (display values in [0, 1]: LDR metrics, LDR-FLIP) or ``linear`` (HDR metrics,
   HDR-FLIP). Default: ``srgb`` when both files are PNG/JPEG, else ``linear`` (a PNG paired with
   an EXR is decoded to linear). ``--exposure EV`` scales linear values by 2^EV; ``--tonemap
   srgb|aces`` maps them to display values and implies ``srgb``. Data groups (alpha, depth,
   other named channels) are compared as stored.
5. Alpha (:func:`plan_alpha`, :func:`colour_in_space`): a PNG stores *straight* alpha
   (colour c, alpha a: the pixel is c a over a background), an EXR *premultiplied* alpha
   (stored colour p = c a). When one file of the pair has alpha and the other not, the one
   with alpha is composited over the background bg (``--bg``, default white):
   ``c a + (1 - a) bg`` for a PNG, ``p + (1 - a) bg`` for an EXR. When both have alpha,
   ``--alpha composite`` (default) composites both, ``--alpha premultiplied`` compares the
   premultiplied colours ``c a`` / ``p``. Either way a transparent pixel's stored colour never
   enters a metric on its own. Where it happens: two PNG/JPEG compared as stored composite in
   their stored sRGB values (the NeRF evaluation protocol, the same numbers as ``drnerf
   eval``); every other pair in linear values (a PNG's c decoded first, bg given in sRGB and
   decoded too), before exposure and tone mapping.
6. Metrics (:mod:`drnerf.metrics`) over the valid pixels (``--mask alpha``: alpha of A > 0).

Folders: every pair has a *kind*, the set of its two file types (``png``, ``exr``,
``exr+png``); means (:func:`mean_rows`) and thresholds (:func:`threshold_failures`) are per
channel group and kind, never across spaces.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drnerf import metrics as M
from drnerf.config import BACKGROUNDS, parse_background
from drnerf.errors import UserError
from drnerf.io import IMAGE_EXTENSIONS, LDR_EXTENSIONS, read_exr, read_image, srgb_to_linear

#: Every metric, in table order.
ALL_METRICS = ("psnr", "ssim", "flip", "mse", "rmse", "mae", "relmse", "smape")
DEFAULT_METRICS = ("psnr", "ssim", "flip", "mae", "relmse")
SPACES = ("auto", "srgb", "linear")
NAN_POLICIES = ("fail", "exclude")
#: What to compare when both files have alpha (one side only: always 'composite').
ALPHA_MODES = ("composite", "premultiplied")
#: Named backgrounds of ``--bg`` (display values, sRGB-encoded).
#: File types of ``--prefer`` (``jpg`` also stands for ``.jpeg``).
PREFER_TYPES = ("exr", "png", "jpg")
#: Candidate channel names of the ``depth`` group, first match wins.
DEPTH_NAMES = ("Z", "depth", "Depth", "D", "distance")


@dataclass(frozen=True)
class CompareOptions:
    """How to compare (validated on construction).

    metrics: names from ALL_METRICS. channels: groups ('rgb', 'a', 'depth', channel or layer
    name). exposure: EV added to colour groups (linear x 2^EV). tonemap: 'none', 'srgb',
    'aces'. space: 'auto', 'srgb', 'linear'. peak: PSNR peak (None: 1 for colour and alpha,
    max |A| for other data). mask: None or 'alpha'. nan_policy: 'fail' or 'exclude'.
    alpha: 'composite' or 'premultiplied' (pairs where both files have alpha). bg: background
    (r, g, b) in [0, 1], display (sRGB-encoded) values, for compositing.
    """

    metrics: tuple = DEFAULT_METRICS
    channels: tuple = ("rgb",)
    exposure: float = 0.0
    tonemap: str = "none"
    space: str = "auto"
    peak: float | None = None
    mask: str | None = None
    nan_policy: str = "fail"
    alpha: str = "composite"
    bg: tuple = BACKGROUNDS["white"]

    def __post_init__(self):
        bad = [m for m in self.metrics if m not in ALL_METRICS]
        if bad or not self.metrics:
            raise UserError(f"unknown metric(s) {bad or '(none)'}: "
                            f"choose from {','.join(ALL_METRICS)}")
        if not self.channels or any(not c for c in self.channels):
            raise UserError("--channels needs comma-separated names, e.g. rgb or rgb,depth")
        groups = [channel_group(c) for c in self.channels]
        twice = sorted({c for c in groups if groups.count(c) > 1})
        if twice:
            raise UserError(f"--channels {','.join(self.channels)}: names the group(s) "
                            f"{', '.join(twice)} twice; give each once")
        _check_choice("tonemap", self.tonemap, M.TONEMAPS)
        _check_choice("space", self.space, SPACES)
        _check_choice("nan-policy", self.nan_policy, NAN_POLICIES)
        _check_choice("alpha", self.alpha, ALPHA_MODES)
        if len(self.bg) != 3 or not all(math.isfinite(v) and 0 <= v <= 1 for v in self.bg):
            raise UserError(f"--bg must be white, black or R,G,B with values in [0, 1], "
                            f"got {self.bg}")
        if self.mask not in (None, "alpha"):
            raise UserError(f"--mask must be 'alpha', got '{self.mask}'")
        if self.tonemap != "none" and self.space == "linear":
            raise UserError(f"--tonemap {self.tonemap} gives display values: it cannot be used "
                            "with --space linear")
        if not math.isfinite(self.exposure):
            raise UserError(f"--exposure must be a finite number, got {self.exposure}")
        if self.peak is not None and not (math.isfinite(self.peak) and self.peak > 0):
            raise UserError(f"--peak must be a positive number, got {self.peak}")


def parse_bg(text: str) -> tuple:
    """``--bg`` text to (r, g, b): 'white', 'black', 'R,G,B' or one grey value, in [0, 1]
    (display values; :func:`drnerf.config.parse_background` reads the text).

    >>> parse_bg('white'), parse_bg('0.5,0.5,1')
    ((1.0, 1.0, 1.0), (0.5, 0.5, 1.0))
    """
    try:
        rgb = parse_background(text, "--bg")
    except UserError:
        rgb = None
    if rgb is None or not all(0 <= v <= 1 for v in rgb):
        raise UserError(f"--bg '{text}': give white, black or R,G,B with three values in "
                        "[0, 1] (e.g. --bg 0.5,0.5,0.5)")
    return rgb


def bg_label(bg: tuple) -> str:
    """'white', 'black' or 'R,G,B' (the ``--bg`` spelling of a background)."""
    names = {v: k for k, v in BACKGROUNDS.items()}
    return names.get(tuple(bg), ",".join(f"{v:g}" for v in bg))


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


def _layer(planes: dict, suffixes) -> list | None:
    """Names 'L.s' for every s in suffixes if exactly one layer L has them all."""
    layers = {n.rsplit(".", 1)[0] for n in planes if "." in n}
    found = [L for L in sorted(layers) if all(f"{L}.{s}" in planes for s in suffixes)]
    return [f"{found[0]}.{s}" for s in suffixes] if len(found) == 1 else None


def _depth_layer(planes: dict) -> list | None:
    """The depth channel of a file whose depth sits in a layer, if exactly one matches: the one
    channel of a layer named like a depth (Mitsuba's aov integrator writes ``depth.T``), else a
    layer's depth-named channel (``L.Z``, ``L.depth``) unless the layer is a vector (it has
    ``L.X`` and ``L.Y``: the ``.Z`` of a normal or a position is no depth)."""
    layers: dict = {}
    for n in planes:
        if "." in n:
            L, c = n.rsplit(".", 1)
            layers.setdefault(L, []).append(c)
    named = [f"{L}.{cs[0]}" for L, cs in sorted(layers.items())
             if L.rsplit(".", 1)[-1] in DEPTH_NAMES and len(cs) == 1]
    if len(named) == 1:
        return named
    for d in DEPTH_NAMES:
        found = [f"{L}.{d}" for L, cs in sorted(layers.items())
                 if d in cs and not {"X", "Y"} <= set(cs)]
        if len(found) == 1:
            return found
    return None


def channel_group(token: str) -> str:
    """The group a ``--channels`` token names: 'rgb', 'a' (also 'alpha'), 'depth' (also 'z'),
    any case; any other token is a channel name or layer prefix, as given."""
    t = token.lower()
    return {"rgb": "rgb", "a": "a", "alpha": "a", "depth": "depth", "z": "depth"}.get(t, token)


def resolve_channels(token: str, ch: Channels) -> tuple[list, bool]:
    """Channel names of group ``token`` in ``ch`` and whether the group is colour.

    'rgb': R,G,B (or a single layer's L.R, L.G, L.B; or Y for gray files) - colour.
    'a'/'alpha': A (or L.A). 'depth'/'z': Z, depth, D, ... (or L.Z / L.depth).
    Any other token: an exact channel name, or a layer prefix (L.R,L.G,L.B is colour, else all
    L.* channels sorted). Raises UserError listing the file's channels when nothing matches.
    """
    p, t = ch.planes, channel_group(token)
    if t == "rgb":
        names = ["R", "G", "B"] if all(k in p for k in "RGB") else _layer(p, "RGB")
        names = names or (["Y"] if "Y" in p else None)
        found = (names, True)
    elif t == "a":
        found = (["A"] if "A" in p else _layer(p, ["A"]), False)
    elif t == "depth":
        direct = [n for n in DEPTH_NAMES if n in p]
        found = (direct[:1] or _depth_layer(p), False)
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


def linear_to_space(lin, space: str, opts: CompareOptions) -> np.ndarray:
    """Linear colour [H, W, C] in the comparison ``space``: x 2^EV, then the display mapping."""
    lin = M.apply_exposure(lin, opts.exposure) if opts.exposure else lin
    if space == "linear":
        return np.asarray(lin, dtype=np.float32)
    return M.tonemap(lin, "srgb" if opts.tonemap == "none" else opts.tonemap)


def to_space(x, encoding: str, space: str, opts: CompareOptions) -> np.ndarray:
    """Colour values x [H, W, C] stored with ``encoding`` in the comparison ``space``."""
    if _as_stored(encoding, space, opts):
        return x  # compared as stored, no rounding from a decode/encode round trip
    return linear_to_space(x if encoding == "linear" else srgb_to_linear(x), space, opts)


def _as_stored(encoding: str, space: str, opts: CompareOptions) -> bool:
    return space == "srgb" and encoding == "srgb" and opts.exposure == 0 and \
        opts.tonemap != "aces"


@dataclass(frozen=True)
class AlphaPlan:
    """How alpha enters the colour comparison of one pair (see the module docstring, step 5).

    mode: 'none' (neither file has alpha), 'composite' (over bg) or 'premultiplied'.
    sides: the files that have alpha, a subset of ('a', 'b') in that order.
    where: 'srgb' (in the stored sRGB values) or 'linear' (in linear values).
    bg: the background (r, g, b), display values in [0, 1].
    """

    mode: str
    sides: tuple
    where: str
    bg: tuple

    def short(self) -> str:
        """Table text: '-', 'A on white', 'A+B on white', 'A+B premult'."""
        if self.mode == "none":
            return "-"
        who = "+".join(s.upper() for s in self.sides)
        return f"{who} on {bg_label(self.bg)}" if self.mode == "composite" else f"{who} premult"

    def sentence(self) -> str:
        """One line that says what was done (printed under the table)."""
        where = "stored sRGB" if self.where == "srgb" else "linear"
        if len(self.sides) == 1:
            x = self.sides[0].upper()
            y = "B" if x == "A" else "A"
            return (f"{x} has alpha, {y} has none: {x} composited over {bg_label(self.bg)} in "
                    f"{where} values (change with --bg)")
        if self.mode == "composite":
            return (f"both have alpha: both composited over {bg_label(self.bg)} in {where} "
                    "values (--alpha premultiplied compares premultiplied colour)")
        return f"both have alpha: premultiplied colours compared, in {where} values"

    def to_json(self) -> dict:
        return {"mode": self.mode, "has_alpha": list(self.sides),
                "bg": list(self.bg) if self.mode == "composite" else None,
                "in": None if self.mode == "none" else self.where}


def plan_alpha(has_a: bool, has_b: bool, enc_a: str, enc_b: str, space: str,
               opts: CompareOptions) -> AlphaPlan:
    """The :class:`AlphaPlan` of a colour pair whose files have alpha or not.

    One side with alpha: composite it over opts.bg. Both: opts.alpha. Compositing happens in
    the stored values when both files are sRGB-encoded and compared as stored, else in linear.
    """
    sides = tuple(s for s, has in (("a", has_a), ("b", has_b)) if has)
    mode = "none" if not sides else "composite" if len(sides) == 1 else opts.alpha
    stored = _as_stored(enc_a, space, opts) and _as_stored(enc_b, space, opts)
    return AlphaPlan(mode, sides, "srgb" if stored else "linear", tuple(opts.bg))


def colour_in_space(rgb, alpha, encoding: str, plan: AlphaPlan, space: str,
                    opts: CompareOptions) -> np.ndarray:
    """Opaque colour [H, W, C] in the comparison ``space`` from one file's stored values.

    rgb [H, W, C] as stored (PNG: straight c, sRGB; EXR: premultiplied p, linear);
    alpha [H, W] or None. Premultiplied colour: c a (PNG) or p (EXR); composite:
    premultiplied + (1 - a) bg. Example (PNG, plan.where 'srgb', white): c 0.8, a 0.25 ->
    0.2 + 0.75 = 0.95.
    """
    if alpha is None or plan.mode == "none":
        return to_space(rgb, encoding, space, opts)
    a = np.asarray(alpha, np.float32)[..., None]
    bg = np.asarray(plan.bg if rgb.shape[-1] == 3 else [np.mean(plan.bg)], np.float32)
    if plan.where == "srgb":
        premult = rgb * a
        return premult + (1 - a) * bg if plan.mode == "composite" else premult
    premult = rgb if encoding == "linear" else srgb_to_linear(rgb) * a
    if plan.mode == "composite":
        premult = premult + (1 - a) * srgb_to_linear(bg)
    return linear_to_space(premult, space, opts)


def file_type(path) -> str:
    """'exr', 'png' or 'jpg' (for .jpg and .jpeg) from a file name."""
    ext = Path(path).suffix.lower().lstrip(".")
    return "jpg" if ext == "jpeg" else ext


def pair_kind(path_a, path_b) -> str:
    """The kind of a pair: its file types, sorted and joined ('png', 'exr', 'exr+png')."""
    return "+".join(sorted({file_type(path_a), file_type(path_b)}))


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
    kind: str = ""
    alpha: AlphaPlan | None = None
    error_map: np.ndarray | None = field(default=None, repr=False)
    error_label: str = ""

    def to_json(self) -> dict:
        d = {k: v for k, v in dataclasses.asdict(self).items() if k not in ("error_map",
                                                                             "error_label")}
        d["alpha"] = None if self.alpha is None else self.alpha.to_json()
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


def has_group(token: str, ch: Channels) -> bool:
    """Whether :func:`resolve_channels` finds group ``token`` in ``ch``."""
    try:
        resolve_channels(token, ch)
    except UserError:
        return False
    return True


def compare_images(path_a, path_b, opts: CompareOptions, name: str | None = None,
                   warn=lambda msg: None, want_map: bool = False,
                   skipped: list | None = None) -> list:
    """Compare two image files: one :class:`PairResult` per channel group in opts.channels.

    ``skipped`` (a list; folder comparisons): a group that neither file has (``depth`` of a
    PNG pair beside the EXR pairs) is left out and ``(name, token)`` appended to it, instead
    of an error; a group that only one file has is still an error."""
    ca, cb = load_channels(path_a), load_channels(path_b)
    results = []
    for token in opts.channels:
        if skipped is not None and not has_group(token, ca) and not has_group(token, cb):
            skipped.append((name or Path(path_b).name, token))
            continue
        (na, colour), (nb, _) = resolve_channels(token, ca), resolve_channels(token, cb)
        a, b = _stack(ca, na), _stack(cb, nb)
        _check_sizes(a, b, ca, cb, token)
        al_a, al_b = (_colour_alpha(ca, na), _colour_alpha(cb, nb)) if colour else (None, None)
        inside = _alpha(ca, cb) > 0 if opts.mask == "alpha" else None
        finite = _finite_mask(_joined(a, al_a), _joined(b, al_b), ca, cb, token, opts, warn,
                              inside)
        valid = finite if inside is None else (inside if finite is None else inside & finite)
        if channel_group(token) == "depth":
            # depth 0 is a ray that missed (drnerf's and Mitsuba's depth): no depth to compare
            known = np.all(a > 0, axis=-1)
            valid = known if valid is None else valid & known
        if valid is not None:  # excluded pixels = 0 in both: nothing leaks into SSIM/FLIP windows
            a, b, al_a, al_b = _zero_outside(valid, (a, b, al_a, al_b))
        plan = None
        if colour:
            space = resolve_space(ca.encoding, cb.encoding, opts)
            for note in (opaque_against_transparent(al_a, al_b, opts.bg) or
                         no_alpha_against_transparent(a, b, al_a, al_b, ca.encoding,
                                                      cb.encoding, opts.bg),
                         highlights_one_side(a, b, ca.encoding, cb.encoding, valid)
                         if space == "linear" else None):
                if note:
                    warn(f"{name or Path(path_b).name}: {note}")
            plan = plan_alpha(al_a is not None, al_b is not None, ca.encoding, cb.encoding,
                              space, opts)
            a = colour_in_space(a, al_a, ca.encoding, plan, space, opts)
            b = colour_in_space(b, al_b, cb.encoding, plan, space, opts)
            peak = opts.peak or 1.0
        else:
            space = "data"
            peak = opts.peak or (1.0 if channel_group(token) == "a" else _data_peak(a, valid))
        values, emap, label = _metric_values(a, b, valid, colour, space, peak, opts, want_map)
        pixels = a.shape[0] * a.shape[1] if valid is None else int(valid.sum())
        results.append(PairResult(name or Path(path_b).name, str(path_a), str(path_b), token,
                                  na, space, float(peak), pixels,
                                  0 if finite is None else int((~finite).sum()), values,
                                  pair_kind(path_a, path_b), plan,
                                  None if emap is None else _hide(emap, valid), label))
    return results


#: ``opaque_against_transparent`` speaks when at least this share of the other side's pixels
#: is mostly transparent (alpha below ½).
TRANSPARENT_SHARE = 0.01


def opaque_against_transparent(al_a, al_b, bg) -> str | None:
    """A line when one side is opaque at every pixel and the other mostly transparent at
    :data:`TRANSPARENT_SHARE` or more of its pixels: the opaque side's background (a render
    with its environment emitter visible: Mitsuba's film then holds alpha 1 everywhere) is
    compared with the other's composited over ``bg``, which no alpha handling can match;
    else None."""
    for x, y, ax, ay in (("A", "B", al_a, al_b), ("B", "A", al_b, al_a)):
        if ax is None or ay is None or not np.all(ax >= 1.0):
            continue
        share = float(np.mean(ay < 0.5))
        if share >= TRANSPARENT_SHARE:
            return (f"{x} is opaque at every pixel, {y} transparent at {share:.0%} of its "
                    f"pixels ({y} composited over {bg_label(tuple(bg))}): if {x} shows a "
                    "background (a render with its emitters visible), render it with them "
                    "hidden (hide_emitters, as drnerf's datasets are) to compare objects")
    return None


#: ``no_alpha_against_transparent`` speaks when the side without alpha differs from the
#: background by more than this (mean absolute display value) where the other is transparent.
OFF_BACKGROUND = 0.1


def no_alpha_against_transparent(a, b, al_a, al_b, enc_a: str, enc_b: str, bg) -> str | None:
    """A line when one side has no alpha channel, the other is transparent (alpha below ½)
    at :data:`TRANSPARENT_SHARE` or more of its pixels, and there the side without alpha is
    not the background ``bg`` it is compared over (mean absolute difference of display
    values above :data:`OFF_BACKGROUND`): a Mitsuba render with its emitters visible, or a
    film of ``pixel_format`` rgb, holds a background where the other has none. A file
    already composited over ``bg`` says nothing. Else None."""
    from drnerf.io import linear_to_srgb

    for x, y, cx, ax, ay, enc in (("A", "B", a, al_a, al_b, enc_a),
                                  ("B", "A", b, al_b, al_a, enc_b)):
        if ax is not None or ay is None:
            continue
        clear = np.reshape(ay, ay.shape[:2]) < 0.5
        share = float(np.mean(clear))
        if share < TRANSPARENT_SHARE:
            continue
        shown = cx[clear][:, :3]
        if enc == "linear":
            shown = linear_to_srgb(np.clip(shown, 0.0, 1.0))
        off = float(np.mean(np.abs(shown - np.asarray(bg, np.float64)[:3])))
        if off > OFF_BACKGROUND:
            return (f"{x} has no alpha channel, {y} is transparent at {share:.0%} of its "
                    f"pixels ({y} composited over {bg_label(tuple(bg))}), and there {x} is "
                    f"not that background (mean difference {off:.2f}): if {x} is a Mitsuba "
                    "render, render it with an rgba film (pixel_format rgba) and its emitters "
                    "hidden (hide_emitters, as drnerf's datasets are) to compare objects")
    return None


#: ``highlights_one_side`` speaks when at least this share of one side's pixels exceeds 1 and
#: its peak is at least HIGHLIGHT_PEAK (a highlight, not a slightly brighter copy).
HIGHLIGHT_SHARE = 0.001
HIGHLIGHT_PEAK = 2.0


def highlights_one_side(a, b, enc_a: str, enc_b: str, valid=None) -> str | None:
    """A line when one side's linear colour exceeds 1 at :data:`HIGHLIGHT_SHARE` or more of its
    pixels, reaching :data:`HIGHLIGHT_PEAK`, and the other never exceeds 1 (a radiance field
    trained without ``--hdr`` has sigmoid colours, in [0, 1]: it renders highlights clipped,
    so the linear comparison scores the clipping); else None. ``valid``: the pixels compared
    (None: all)."""
    def above(x, enc):
        if enc != "linear":
            return None
        x = np.asarray(x, np.float64) if valid is None else np.asarray(x, np.float64)[valid]
        return x.max(axis=-1) if x.size else None

    pa, pb = above(a, enc_a), above(b, enc_b)
    if pa is None or pb is None:
        return None
    for x, y, px, py in (("A", "B", pa, pb), ("B", "A", pb, pa)):
        share = float(np.mean(px > 1.0))
        if share >= HIGHLIGHT_SHARE and float(px.max()) >= HIGHLIGHT_PEAK and \
                float(py.max()) <= 1.0:
            return (f"{x} exceeds 1 at {share:.1%} of its pixels (up to {float(px.max()):.3g}), "
                    f"{y} never (at most {float(py.max()):.3g}): a radiance field trained "
                    "without --hdr has colours in [0, 1], so the linear scores measure the "
                    "clipped highlights; compare display values with --tonemap srgb")
    return None


def _colour_alpha(ch: Channels, names: list) -> np.ndarray | None:
    """The alpha plane [H, W] that goes with colour channels ``names``, or None.

    'A' for R,G,B and Y; 'L.A' for a layer's L.R, L.G, L.B.
    """
    layer = names[0].rpartition(".")[0]
    alpha = f"{layer}.A" if layer else "A"
    return _stack(ch, names + [alpha])[..., -1] if alpha in ch.planes else None


def _zero_outside(valid: np.ndarray, arrays) -> list:
    """Each array ([H, W], [H, W, C] or None) with the pixels outside ``valid`` set to 0."""
    return [None if x is None else np.where(valid if x.ndim == 2 else valid[..., None], x, 0)
            for x in arrays]


def _joined(x: np.ndarray, alpha: np.ndarray | None) -> np.ndarray:
    """x [H, W, C] with alpha [H, W] appended as a channel (for the NaN/Inf check)."""
    return x if alpha is None else np.concatenate([x, alpha[..., None]], axis=-1)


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


def _by_key(folder: Path, by_stem: bool) -> dict:
    """``{key: {file type: relative path}}``; key: relative path, or without extension."""
    files = list_images(folder)
    if not files:
        raise UserError(f"folder '{folder}' contains no image files "
                        f"({', '.join(IMAGE_EXTENSIONS)})")
    keyed = {}
    for rel in files:
        slot = keyed.setdefault(rel.with_suffix("").as_posix() if by_stem else rel.as_posix(), {})
        if file_type(rel) in slot:
            raise UserError(f"--pair-by-stem: '{folder / slot[file_type(rel)]}' and "
                            f"'{folder / rel}' are the same stem and type (remove one)")
        slot[file_type(rel)] = rel
    return keyed


def _stem_pairs(key: str, fa: dict, fb: dict, prefer: str | None) -> list:
    """[(relative path in A, in B)] for one key, from ``{type: path}`` of each side.

    With ``prefer``: one pair, each side's file of that type (or its only file). Without:
    like with like (one pair per type both sides have); if no type is shared and each side
    has one file, those two.
    """
    if prefer is not None:
        return [(_pick(fa, prefer, key, "A"), _pick(fb, prefer, key, "B"))]
    like = sorted(set(fa) & set(fb))
    if like:
        return [(fa[t], fb[t]) for t in like]
    if len(fa) == len(fb) == 1:
        return [(next(iter(fa.values())), next(iter(fb.values())))]
    raise UserError(f"--pair-by-stem: '{key}' is {'/'.join(sorted(fa))} in A and "
                    f"{'/'.join(sorted(fb))} in B, no type in common: choose with "
                    f"--prefer {'|'.join(PREFER_TYPES)}")


def _pick(files: dict, prefer: str, key: str, side: str) -> Path:
    if prefer in files:
        return files[prefer]
    if len(files) == 1:
        return next(iter(files.values()))
    raise UserError(f"--prefer {prefer}: '{key}' in {side} has no .{prefer} file but "
                    f"{'/'.join(sorted(files))}: prefer one of those")


def _stem_hint(ka: dict, kb: dict) -> str:
    """For folders whose files pair by no relative path: how they would pair by name. When
    their names meet, --pair-by-stem; when some name has several types on a side and none in
    common with the other (a render's PNG and EXR against a capture's JPEG), --prefer; ''
    when no name meets."""
    common = set(ka) & set(kb)
    if not common:
        return ""
    several = any(not set(ka[k]) & set(kb[k]) and max(len(ka[k]), len(kb[k])) > 1
                  for k in common)
    if several:
        return (f" (they share names, not types: pair them by name with --prefer "
                f"{'|'.join(PREFER_TYPES)})")
    return " (they share names: pair them by name with --pair-by-stem)"


def find_pairs(a, b, pair_by_stem: bool = False, prefer: str | None = None):
    """Pairs to compare: ``([(name, path_a, path_b)], only_in_a, only_in_b)``.

    Two files give one pair. Two folders are paired by relative path (``sub/r_0.png``), or with
    pair_by_stem by relative path without extension: like with like when a stem has several
    types on both sides (``r_0.png`` with ``r_0.png``, ``r_0.exr`` with ``r_0.exr``), else
    ``r_0.png`` with ``r_0.exr``. ``prefer`` ('exr', 'png', 'jpg'; implies pair_by_stem): one
    pair per stem, each side's file of that type when it has several (the stem's other files
    are not reported as unpaired). The name of a pair is B's relative path.
    """
    a, b = Path(a), Path(b)
    for p in (a, b):
        if not p.exists():
            raise UserError(f"'{p}' does not exist")
    if a.is_dir() != b.is_dir():
        raise UserError(f"'{a}' and '{b}': compare two files or two folders, not one of each")
    if not a.is_dir():
        return [(b.name, a, b)], [], []
    by_stem = pair_by_stem or prefer is not None
    ka, kb = _by_key(a, by_stem), _by_key(b, by_stem)
    pairs = [(rb, ra) for k in sorted(set(ka) & set(kb))
             for ra, rb in _stem_pairs(k, ka[k], kb[k], prefer)]
    # with prefer, a paired stem's other types were left out on purpose: not unpaired
    skip_a = set(kb) if prefer is not None else set()
    skip_b = set(ka) if prefer is not None else set()
    only_a = sorted({r.as_posix() for k, f in ka.items() if k not in skip_a for r in f.values()}
                    - {ra.as_posix() for _, ra in pairs})
    only_b = sorted({r.as_posix() for k, f in kb.items() if k not in skip_b for r in f.values()}
                    - {rb.as_posix() for rb, _ in pairs})
    if not pairs:
        hint = "" if by_stem else _stem_hint(_by_key(a, True), _by_key(b, True))
        count = lambda k: sum(len(f) for f in k.values())  # noqa: E731
        raise UserError(f"no files pair up between '{a}' ({count(ka)} images) and '{b}' "
                        f"({count(kb)} images){hint}")
    return [(rb.as_posix(), a / ra, b / rb) for rb, ra in pairs], only_a, only_b


# ------------------------------------------------------------------------- aggregation, thresholds

def mean_rows(results: list, opts: CompareOptions) -> list:
    """Means over pairs, one row per channel group and kind of pair (never across kinds).

    Rows ``{'group', 'kind', 'space', 'pairs', 'values': {metric: mean or None}}``, in
    opts.channels order, kinds sorted. PSNR is the mean of per-pair PSNR (the NeRF protocol),
    so one identical pair makes it inf.
    """
    out = []
    for group in opts.channels:
        for kind in sorted({r.kind for r in results if r.group == group}):
            rows = [r for r in results if r.group == group and r.kind == kind]
            values = {m: (float(np.mean(vals)) if (vals := [r.values[m] for r in rows
                                                            if r.values[m] is not None])
                          else None) for m in opts.metrics}
            out.append({"group": group, "kind": kind, "space": rows[0].space,
                        "pairs": len(rows), "values": values})
    return out


def identical_notes(results: list, means: list) -> list:
    """One line per mean row whose PSNR is inf because some (not all) of its pairs are
    identical: how many, and the mean PSNR of the others (which inf would hide)."""
    notes = []
    for row in means:
        if row["values"].get("psnr") != math.inf:
            continue
        vals = [r.values["psnr"] for r in results if r.group == row["group"]
                and r.kind == row["kind"] and r.values.get("psnr") is not None]
        rest = [v for v in vals if not math.isinf(v)]
        if rest:
            notes.append(f"note: {len(vals) - len(rest)} of {len(vals)} {row['kind']} pair(s) "
                         f"[{row['group']}] are identical (PSNR inf), so their mean is inf; "
                         f"the other {len(rest)}: mean PSNR {np.mean(rest):.2f} dB, lowest "
                         f"{min(rest):.2f} dB")
    return notes


def parse_threshold(text: str, flag: str, valid: tuple | None = None) -> dict:
    """A threshold flag's text to ``{key: value}``; a key is ``'*'`` (every pair not named
    otherwise), a kind of pair (``png``), a channel group (``depth``) or both
    (``exr:depth``), as typed: :func:`resolve_thresholds` says which against the pairs.
    ``valid`` (lo, hi): the range every value must lie in (FLIP's [0, 1]).

    >>> parse_threshold('30', '--fail-below-psnr'), parse_threshold('png=30,exr=28', '-')
    ({'*': 30.0}, {'png': 30.0, 'exr': 28.0})
    """
    out, seen = {}, set()
    for item in (t.strip() for t in text.split(",") if t.strip()):
        key, _, value = item.rpartition("=")
        key = key.strip() or "*"
        try:
            number = float(value)
        except ValueError:
            number = math.nan
        if not math.isfinite(number) or key.lower() in seen:
            out = {}
            break
        seen.add(key.lower())
        out[key] = number
    if not out:
        raise UserError(f"{flag} '{text}': give a number (every pair) or KEY=X per kind of "
                        f"pair, channel group or both, e.g. {flag} png=30,exr=28 or "
                        f"rgb=30,depth=45 or exr:depth=45")
    if valid is not None and not all(valid[0] <= v <= valid[1] for v in out.values()):
        raise UserError(f"{flag} '{text}': every value must be in [{valid[0]:g}, {valid[1]:g}]")
    return out


def resolve_thresholds(thresholds: dict | None, kinds, tokens, flag: str) -> dict:
    """``{(kind or None, group or None): value}`` from :func:`parse_threshold`'s keys, given
    the kinds of the pairs compared and the ``--channels`` tokens. A plain key is a kind when
    a pair has that kind (any case), else a group that ``--channels`` names (``Z`` is the
    ``depth`` group); ``KIND:GROUP`` names both. UserError for a key that names neither, so a
    typo cannot check nothing."""
    if thresholds is None:
        return {}
    kinds = sorted(set(kinds))
    groups = {channel_group(t): t for t in tokens}
    out = {}

    def unknown(what: str) -> UserError:
        return UserError(f"{flag}: {what} (kinds compared: {', '.join(kinds)}; channel groups: "
                         f"{', '.join(tokens)})")

    for key, value in thresholds.items():
        if key == "*":
            out[None, None] = value
            continue
        kind, sep, group = key.partition(":")
        kind = kind.strip().lower()
        if sep:
            if kind not in kinds:
                raise unknown(f"no pair of kind {kind} here, in '{key}'")
            if channel_group(group.strip()) not in groups:
                raise unknown(f"no channel group {group.strip()} in --channels, in '{key}'")
            out[kind, channel_group(group.strip())] = value
        elif kind in kinds:
            out[kind, None] = value
        elif channel_group(key) in groups:
            out[None, channel_group(key)] = value
        else:
            raise unknown(f"no pair of kind {key} here and no channel group {key} in "
                          f"--channels")
    return out


def _matches(key: tuple, r) -> bool:
    kind, group = key
    return kind in (None, r.kind) and group in (None, channel_group(r.group))


def threshold_for(resolved: dict, r):
    """The threshold of one result row: the most specific key that names it
    (kind and group, then group, then kind, then '*'), or None."""
    g = channel_group(r.group)
    for key in ((r.kind, g), (None, g), (r.kind, None), (None, None)):
        if key in resolved:
            return resolved[key]
    return None


def check_thresholds_apply(results: list, resolved: dict) -> None:
    """UserError when a threshold (``{'psnr': ..., 'flip': ...}`` of
    :func:`resolve_thresholds`' dicts) has no value to check among the compared rows: a kind
    whose pairs kept none of the --channels, or FLIP on data channels only, would otherwise
    pass silently."""
    for metric, flag in (("psnr", "--fail-below-psnr"), ("flip", "--fail-above-flip")):
        for key in resolved.get(metric) or {}:
            rows = [r for r in results if _matches(key, r) and r.values.get(metric) is not None]
            if not rows:
                kind, group = key
                what = ("no pair" if kind is None else f"no pair of kind {kind}") + \
                    ("" if group is None else f" in channel group {group}")
                why = ("FLIP is computed for colour groups only" if metric == "flip" else
                       "none of its --channels was compared")
                raise UserError(f"{flag}: {what} has a {metric.upper()} value to check "
                                f"({why})")


def _resolved(threshold) -> dict:
    """A number (every pair) as the resolved form; a resolved dict as it is."""
    return {} if threshold is None else threshold if isinstance(threshold, dict) \
        else {(None, None): float(threshold)}


def threshold_failures(results: list, fail_below_psnr=None, fail_above_flip=None) -> list:
    """One line per pair and group whose PSNR < fail_below_psnr or FLIP > fail_above_flip.

    Each threshold: None, a number (every pair) or a dict of :func:`resolve_thresholds`
    (rows that no key names are not checked).
    """
    fails = []
    below, above = _resolved(fail_below_psnr), _resolved(fail_above_flip)
    for r in results:
        p, f = r.values.get("psnr"), r.values.get("flip")
        tp, tf = threshold_for(below, r), threshold_for(above, r)
        if tp is not None and p is not None and p < tp:
            fails.append(f"{r.name} [{r.group}, {r.kind}]: PSNR {p:.2f} dB < {tp:g}")
        if tf is not None and f is not None and f > tf:
            fails.append(f"{r.name} [{r.group}, {r.kind}]: FLIP {f:.4f} > {tf:g}")
    return fails


def format_value(metric: str, v) -> str:
    """Table text of one value: PSNR 2 decimals or 'inf', SSIM/FLIP 4, others 4 significant."""
    if v is None:
        return "-"
    if math.isinf(v):
        return "inf"
    return f"{v:.2f}" if metric == "psnr" else f"{v:.4f}" if metric in ("ssim", "flip") \
        else f"{v:.4g}"


def format_table(results: list, means: list | None, opts: CompareOptions) -> str:
    """Text table: one row per pair and group, then a mean row per group and kind (if given)."""
    head = ["pair", "kind", "channels", "space", "alpha", "peak"] + \
        [m if m != "psnr" else "psnr_dB" for m in opts.metrics]
    rows = [[r.name, r.kind, r.group, r.space, "-" if r.alpha is None else r.alpha.short(),
             f"{r.peak:.4g}"] + [format_value(m, r.values[m]) for m in opts.metrics]
            for r in results]
    for row in means or []:
        rows.append(["mean", row["kind"], row["group"], row["space"], "", ""]
                    + [format_value(m, row["values"][m]) for m in opts.metrics])
    widths = [max(len(x) for x in col) for col in zip(head, *rows)]
    line = lambda cells: "  ".join(c.ljust(w) if i < 5 else c.rjust(w)  # noqa: E731
                                   for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join([line(head)] + [line(r) for r in rows])


def alpha_notes(results: list) -> list:
    """One line per kind of pair, group and alpha handling that changed colour values."""
    seen = {}
    for r in results:
        if r.alpha is not None and r.alpha.mode != "none":
            seen.setdefault((r.kind, r.group, r.alpha), []).append(r.name)
    return [f"alpha: {len(names)} {kind} pair(s) [{group}]: {plan.sentence()}"
            for (kind, group, plan), names in seen.items()]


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


def heatmap_paths(target, results: list, is_folder: bool, pair_names=()) -> list:
    """Where each result's heatmap goes.

    Files: ``target`` itself (``OUT_<group>.png`` when several groups). Folders: ``target`` is a
    folder and each pair's map is ``target/<relative path without extension>[_<type>][_<group>]
    .png``, with ``_<type>`` (``_exr``, ``_png``) when another of ``pair_names`` (every pair's
    name) has the same stem.
    """
    target = Path(target)
    groups = len({r.group for r in results}) > 1
    stems = [Path(n).with_suffix("").as_posix() for n in pair_names]
    paths = []
    for r in results:
        tag = f"_{_safe(r.group)}" if groups else ""
        if is_folder:
            stem = Path(r.name).with_suffix("").as_posix()
            kind = f"_{file_type(r.name)}" if stems.count(stem) > 1 else ""
            paths.append(target / f"{stem}{kind}{tag}.png")
        else:
            paths.append(target.with_name(f"{target.stem}{tag}.png"))
    return paths


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
