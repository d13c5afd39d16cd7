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
    parser.add_argument("--nan-policy", choices=["fail", "exclude"], default="fail",
                        help="NaN/Inf pixels: fail (exit 2, default) or exclude them from the "
                             "metrics with a warning")
    parser.add_argument("--pair-by-stem", action="store_true",
                        help="pair folder files by relative path without extension "
                             "(r_0.png with r_0.exr)")
    parser.add_argument("--heatmap", default=None, metavar="OUT",
                        help="write a false-colour error image (FLIP map, else |B - A|) with a "
                             "colour bar: OUT.png for two files, a folder for two folders")
    parser.add_argument("--json", default=None, metavar="OUT.json",
                        help="also write every number as JSON (PSNR inf as the string \"inf\")")
    parser.add_argument("--fail-below-psnr", type=float, default=None, metavar="X",
                        help="exit 1 if any pair's PSNR is below X dB")
    parser.add_argument("--fail-above-flip", type=float, default=None, metavar="Y",
                        help="exit 1 if any pair's mean FLIP is above Y (adds flip to metrics)")
    parser.add_argument("--fail-on-unpaired", action="store_true",
                        help="exit 1 if a folder file has no partner")


def _options(args):
    from drnerf.compare import DEFAULT_METRICS, CompareOptions

    metrics = list(args.metrics or DEFAULT_METRICS)
    for needed, flag in (("psnr", args.fail_below_psnr), ("flip", args.fail_above_flip)):
        if flag is not None and needed not in metrics:
            metrics.append(needed)
    return CompareOptions(metrics=tuple(metrics), channels=tuple(args.channels),
                          exposure=args.exposure, tonemap=args.tonemap, space=args.space,
                          peak=args.peak, mask=args.mask, nan_policy=args.nan_policy)


def _check_outputs(args, is_folder: bool) -> None:
    from pathlib import Path

    from drnerf.errors import UserError

    if args.json and not Path(args.json).resolve().parent.is_dir():
        raise UserError(f"--json '{args.json}': folder does not exist")
    if args.heatmap:
        h = Path(args.heatmap)
        if is_folder and h.exists() and not h.is_dir():
            raise UserError(f"--heatmap '{h}' is a file; comparing folders needs a folder")
        if not is_folder and h.suffix.lower() != ".png":
            raise UserError(f"--heatmap '{h}' must end in .png")
        if not is_folder and not h.resolve().parent.is_dir():
            raise UserError(f"--heatmap '{h}': folder does not exist")


def _compare_all(args, opts, pairs, warn):
    from drnerf import compare as C

    is_folder = _is_folder(args)
    results = []
    for name, pa, pb in pairs:
        rows = C.compare_images(pa, pb, opts, name=name, warn=warn,
                                want_map=bool(args.heatmap))
        if args.heatmap:
            for r, path in zip(rows, C.heatmap_paths(args.heatmap, rows, is_folder)):
                path.parent.mkdir(parents=True, exist_ok=True)
                C.write_heatmap(path, r.error_map, f"{r.name} [{r.group}]: A={r.a}  B={r.b}",
                                r.error_label)
                r.error_map = None
        results.extend(rows)
    return results


def _is_folder(args) -> bool:
    from pathlib import Path

    return Path(args.a).is_dir()


def _write_json(path, args, opts, results, means, unpaired, failures) -> None:
    import dataclasses

    from drnerf.compare import json_number
    from drnerf.io import write_json

    doc = {"a": args.a, "b": args.b, "reference": "a", "options": dataclasses.asdict(opts),
           "pairs": [r.to_json() for r in results],
           "mean": {g: {m: json_number(v) for m, v in vals.items()} for g, vals in means.items()},
           "unpaired": unpaired,
           "thresholds": {"fail_below_psnr": args.fail_below_psnr,
                          "fail_above_flip": args.fail_above_flip},
           "failures": failures, "passed": not failures}
    write_json(path, doc, allow_nan=False)


def run(args) -> int:
    from drnerf import compare as C

    opts = _options(args)
    pairs, only_a, only_b = C.find_pairs(args.a, args.b, args.pair_by_stem)
    _check_outputs(args, _is_folder(args))
    warn = lambda msg: print(f"drnerf: warning: {msg}", file=sys.stderr)  # noqa: E731
    for label, files in (("A", only_a), ("B", only_b)):
        for f in files:
            warn(f"unpaired: only in {label}: {f}")
    results = _compare_all(args, opts, pairs, warn)
    means = C.mean_rows(results, opts) if _is_folder(args) else {}
    print(C.format_table(results, means, opts))
    failures = C.threshold_failures(results, args.fail_below_psnr, args.fail_above_flip)
    if args.fail_on_unpaired and (only_a or only_b):
        failures.append(f"{len(only_a) + len(only_b)} unpaired file(s)")
    if args.json:
        _write_json(args.json, args, opts, results, means,
                    {"only_in_a": only_a, "only_in_b": only_b}, failures)
    for f in failures:
        print(f"drnerf: threshold failed: {f}", file=sys.stderr)
    return 1 if failures else 0
