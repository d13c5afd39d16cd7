"""``drnerf compare A B``: metrics, heatmaps and a CI exit status for two renders or folders.

Exit status: 0 all thresholds hold, 1 a threshold failed (each failure named on stderr),
2 bad input (one line on stderr). A is the reference, B the test.
"""
from __future__ import annotations

import sys

HELP = "Compare two renders or folders of renders (PSNR, SSIM, FLIP, MSE, relMSE, ...)"


def _csv(text: str) -> tuple:
    return tuple(t.strip() for t in text.split(",") if t.strip())


def add_arguments(parser) -> None:
    parser.add_argument("a", metavar="A", help="reference image (EXR, PNG, JPEG) or folder")
    parser.add_argument("b", metavar="B", help="test image or folder (paired with A)")
    parser.add_argument("--metrics", type=_csv, default=None,
                        help="comma list of psnr,ssim,flip,mse,rmse,mae,relmse,smape "
                             "(default psnr,ssim,flip,mae,relmse)")
    parser.add_argument("--channels", type=_csv, default=("rgb",),
                        help="comma list of channel groups, each compared on its own: rgb, a, "
                             "depth, an EXR channel name (Z) or layer (view -> view.R,G,B) "
                             "(default rgb)")
    parser.add_argument("--exposure", type=float, default=0.0, metavar="EV",
                        help="scale linear colour by 2^EV in both images before the metrics")
    parser.add_argument("--tonemap", default="none", choices=["none", "srgb", "aces"],
                        help="map linear colour to display values first: srgb (clip + sRGB "
                             "curve) or aces (Narkowicz filmic + sRGB); implies --space srgb")
    parser.add_argument("--space", default="auto", choices=["auto", "srgb", "linear"],
                        help="colour space of the comparison: auto = srgb when both files are "
                             "PNG/JPEG (LDR metrics), else linear (HDR metrics; PNG decoded)")
    parser.add_argument("--peak", type=float, default=None, metavar="P",
                        help="PSNR/SSIM peak value (default 1 for colour and alpha, "
                             "max |A| for depth and other data channels)")
    parser.add_argument("--mask", choices=["alpha"], default=None,
                        help="only pixels where the alpha of A (or of B) is > 0")
    parser.add_argument("--bg", default="white", metavar="white|black|R,G,B",
                        help="background for alpha (display values in [0, 1]): a file with "
                             "alpha paired with one without is composited over it, and so are "
                             "both under --alpha composite (default white)")
    parser.add_argument("--alpha", choices=["composite", "premultiplied"], default="composite",
                        help="when both files have alpha: composite both over --bg (default) "
                             "or compare premultiplied colour (PNG c*a, EXR as stored)")
    parser.add_argument("--nan-policy", choices=["fail", "exclude"], default="fail",
                        help="NaN/Inf pixels: fail (exit 2, default) or exclude them from the "
                             "metrics with a warning")
    parser.add_argument("--pair-by-stem", action="store_true",
                        help="pair folder files by relative path without extension "
                             "(r_0.png with r_0.exr); a stem with several types on both sides "
                             "pairs like with like (png with png, exr with exr)")
    parser.add_argument("--prefer", choices=["exr", "png", "jpg"], default=None,
                        help="pair by stem (implies --pair-by-stem), one pair per stem: each "
                             "side's file of this type when it has several")
    parser.add_argument("--heatmap", default=None, metavar="OUT",
                        help="write a false-colour error image (FLIP map, else |B - A|) with a "
                             "colour bar: OUT.png for two files, a folder for two folders")
    parser.add_argument("--json", default=None, metavar="OUT.json",
                        help="also write every number as JSON (PSNR inf as the string \"inf\")")
    parser.add_argument("--fail-below-psnr", default=None, metavar="X|KEY=X,...",
                        help="exit 1 if a pair's PSNR is below X dB; per kind of pair "
                             "(png=30,exr=28; kinds: png, exr, jpg, exr+png, ...), per channel "
                             "group (rgb=30,depth=45) or both (exr:depth=45); the most "
                             "specific key applies (adds psnr to metrics)")
    parser.add_argument("--fail-above-flip", default=None, metavar="Y|KEY=Y,...",
                        help="exit 1 if a pair's mean FLIP (in [0, 1]) is above Y, or per key "
                             "as for --fail-below-psnr (adds flip to metrics)")
    parser.add_argument("--fail-on-unpaired", action="store_true",
                        help="exit 1 if a folder file has no partner")


def _options(args):
    from drnerf.compare import DEFAULT_METRICS, CompareOptions, parse_bg

    metrics = list(args.metrics or DEFAULT_METRICS)
    for needed, flag in (("psnr", args.fail_below_psnr), ("flip", args.fail_above_flip)):
        if flag is not None and needed not in metrics:
            metrics.append(needed)
    return CompareOptions(metrics=tuple(metrics), channels=tuple(args.channels),
                          exposure=args.exposure, tonemap=args.tonemap, space=args.space,
                          peak=args.peak, mask=args.mask, nan_policy=args.nan_policy,
                          alpha=args.alpha, bg=parse_bg(args.bg))


def _thresholds(args) -> dict:
    """{'psnr': {kind: X} or None, 'flip': ...} from the threshold flags."""
    from drnerf.compare import parse_threshold

    return {m: None if text is None else parse_threshold(text, flag, valid)
            for m, text, flag, valid in (
                ("psnr", args.fail_below_psnr, "--fail-below-psnr", None),
                ("flip", args.fail_above_flip, "--fail-above-flip", (0.0, 1.0)))}


def _check_outputs(args, is_folder: bool) -> None:
    from pathlib import Path

    from drnerf.errors import UserError
    from drnerf.io import check_not_an_input, check_output_file

    inputs = {"A": args.a, "B": args.b}
    if args.json:
        check_output_file(args.json, "--json")
        if Path(args.json).suffix.lower() != ".json":
            raise UserError(f"--json '{args.json}' must end in .json")
        check_not_an_input(args.json, inputs, "--json")
    if args.heatmap:
        from drnerf.io import IMAGE_EXTENSIONS

        check_not_an_input(args.heatmap, inputs, "--heatmap", folder=is_folder)
        h = Path(args.heatmap)
        if is_folder and h.exists() and not h.is_dir():
            raise UserError(f"--heatmap '{h}' is a file; comparing folders needs a folder")
        if is_folder and not h.exists() and h.suffix.lower() in IMAGE_EXTENSIONS:
            raise UserError(f"--heatmap '{h}' names an image, but comparing folders writes a "
                            "folder of heatmaps (one per pair): give a folder name")
        if not is_folder and h.suffix.lower() != ".png":
            raise UserError(f"--heatmap '{h}' must end in .png")
        if not is_folder and not h.resolve().parent.is_dir():
            raise UserError(f"--heatmap '{h}': folder does not exist")


def _compare_all(args, opts, pairs, warn):
    from pathlib import Path

    from drnerf import compare as C
    from drnerf.errors import UserError

    is_folder = _is_folder(args)
    names = [n for n, _, _ in pairs]
    results, skipped = [], [] if is_folder else None
    for name, pa, pb in pairs:
        rows = C.compare_images(pa, pb, opts, name=name, warn=warn,
                                want_map=bool(args.heatmap), skipped=skipped)
        if args.heatmap:
            for r, path in zip(rows, C.heatmap_paths(args.heatmap, rows, is_folder, names)):
                path.parent.mkdir(parents=True, exist_ok=True)
                C.write_heatmap(path, r.error_map, f"{r.name} [{r.group}]: A={r.a}  B={r.b}",
                                r.error_label)
                r.error_map = None
        results.extend(rows)
    for token in dict.fromkeys(t for _, t in skipped or ()):
        left = [n for n, t in skipped if t == token]
        if not any(r.group == token for r in results):
            raise UserError(f"no pair of files has channel(s) for '{token}' (e.g. "
                            f"'{left[0]}'); choose with --channels")
        kinds = sorted({Path(n).suffix.lstrip('.').upper() or "other" for n in left})
        warn(f"'{token}' left out of {len(left)} pair(s) whose files have no such channel "
             f"({', '.join(kinds)}; e.g. {left[0]})")
    return results, [{"name": n, "group": t} for n, t in skipped or ()]


def _is_folder(args) -> bool:
    from pathlib import Path

    return Path(args.a).is_dir()


def _write_json(path, args, opts, results, means, unpaired, thresholds, failures,
                left_out=()) -> None:
    import dataclasses

    from drnerf.compare import json_number
    from drnerf.io import write_json

    doc = {"a": args.a, "b": args.b, "reference": "a", "options": dataclasses.asdict(opts),
           "pairs": [r.to_json() for r in results],
           "means": [{**row, "values": {m: json_number(v) for m, v in row["values"].items()}}
                     for row in means],
           "unpaired": unpaired,
           "left_out": list(left_out),
           "thresholds": {"fail_below_psnr": thresholds["psnr"],
                          "fail_above_flip": thresholds["flip"]},
           "failures": failures, "passed": not failures}
    write_json(path, doc, allow_nan=False)


def _top_folder(f: str) -> str | None:
    """The first folder of a relative path (``depth/r_0.png`` → ``depth``), None at the top."""
    from pathlib import PurePosixPath

    parts = PurePosixPath(f).parts
    return parts[0] if len(parts) > 1 else None


def _top_folders(files) -> set:
    return {t for t in map(_top_folder, files) if t is not None}


def _warn_unpaired(warn, only_a, only_b, folders_a=(), folders_b=(), shown: int = 5) -> None:
    """Unpaired files on stderr. The files of a subfolder that the other side does not have
    at all (``drnerf render``'s ``depth/`` and ``opacity/`` beside a dataset split) make one
    line per side; every other file one warning, at most ``shown`` per side, then a count."""
    for label, other, files, theirs in (("A", "B", only_a, folders_b),
                                        ("B", "A", only_b, folders_a)):
        alone = _top_folders(files) - set(theirs)
        inside = [f for f in files if _top_folder(f) in alone]
        if alone:
            warn(f"unpaired: only in {label}: {', '.join(d + '/' for d in sorted(alone))} "
                 f"({len(inside)} image{'s' if len(inside) != 1 else ''}; {other} has no such "
                 f"folder)")
        rest = [f for f in files if _top_folder(f) not in alone]
        for f in rest[:shown]:
            warn(f"unpaired: only in {label}: {f}")
        if len(rest) > shown:
            warn(f"unpaired: {len(rest) - shown} more only in {label} (all listed in --json)")


def run(args) -> int:
    from pathlib import Path

    from drnerf import compare as C

    opts = _options(args)
    thresholds = _thresholds(args)
    pairs, only_a, only_b = C.find_pairs(args.a, args.b, args.pair_by_stem, args.prefer)
    kinds = {C.pair_kind(pa, pb) for _, pa, pb in pairs}
    resolved = {m: C.resolve_thresholds(thresholds[m], kinds, opts.channels, flag)
                for m, flag in (("psnr", "--fail-below-psnr"), ("flip", "--fail-above-flip"))}
    _check_outputs(args, _is_folder(args))
    warn = lambda msg: print(f"drnerf: warning: {msg}", file=sys.stderr)  # noqa: E731
    folders = [_top_folders(p.as_posix() for p in C.list_images(Path(x))) if Path(x).is_dir() else set()
               for x in (args.a, args.b)]
    _warn_unpaired(warn, only_a, only_b, *folders)
    results, left_out = _compare_all(args, opts, pairs, warn)
    C.check_thresholds_apply(results, resolved)
    means = C.mean_rows(results, opts) if _is_folder(args) else []
    print(C.format_table(results, means, opts))
    for note in C.alpha_notes(results) + C.identical_notes(results, means):
        print(note)
    failures = C.threshold_failures(results, resolved["psnr"], resolved["flip"])
    if args.fail_on_unpaired and (only_a or only_b):
        failures.append(f"{len(only_a) + len(only_b)} unpaired file(s)")
    if args.json:
        _write_json(args.json, args, opts, results, means,
                    {"only_in_a": only_a, "only_in_b": only_b}, thresholds, failures,
                    left_out)
    for f in failures:
        print(f"drnerf: threshold failed: {f}", file=sys.stderr)
    return 1 if failures else 0
