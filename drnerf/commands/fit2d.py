"""``drnerf fit2d``: fit a 2D neural field (pixel coordinates -> colour) to an image."""
from __future__ import annotations

import argparse

HELP = "fit an MLP to an image (pixel coordinates -> colour) and show what positional encoding does"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("image", nargs="?", default=None,
                   help="PNG, JPEG or EXR to fit (default: the bundled 256x256 image). EXR is "
                        "fitted in linear space; alpha is composited onto white; grayscale is "
                        "fitted as one channel")
    p.add_argument("--out", required=True, help="output folder (created; files are replaced)")
    p.add_argument("--encoding", default="positional", help="positional | fourier | none "
                                                            "(default positional)")
    p.add_argument("--frequencies", "-L", type=int, default=6,
                   help="L, octaves of the positional encoding (default 6)")
    p.add_argument("--fourier-scale", type=float, default=10.0,
                   help="sigma of the Gaussian Fourier features (default 10)")
    p.add_argument("--fourier-features", type=int, default=256,
                   help="M, number of Fourier frequencies (default 256)")
    p.add_argument("--width", type=int, default=256, help="hidden layer width (default 256)")
    p.add_argument("--depth", type=int, default=4,
                   help="hidden layers, each Linear + ReLU (default 4)")
    p.add_argument("--lr", type=float, default=1e-2, help="Adam learning rate (default 1e-2)")
    p.add_argument("--lr-warmup", type=int, default=50,
                   help="iterations over which the learning rate ramps up from lr / N to lr "
                        "(default 50; 0: off)")
    p.add_argument("--lr-decay", type=float, default=0.1,
                   help="final learning rate = lr * this, exponential decay (default 0.1; "
                        "1 = constant)")
    p.add_argument("--iters", type=int, default=2000, help="training steps (default 2000)")
    p.add_argument("--batch", type=int, default=10000, help="random pixels per step "
                                                            "(default 10000)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--snapshots", default=None,
                   help="comma-separated iterations to snapshot (default 1,50,250,1000,2500,"
                        "5000,10000 up to --iters; the last iteration is always included)")
    p.add_argument("--eval-every", type=int, default=0,
                   help="full-image PSNR every N steps for the curve (default: iters/50)")
    p.add_argument("--quiet", "--no-progress", action="store_true", dest="quiet",
                   help="no progress bar")


def _parse_snapshots(text):
    from drnerf.errors import UserError

    if text is None:
        return ()
    try:
        return tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise UserError(f"--snapshots {text!r}: expected comma-separated integers such as "
                        "1,50,250,1000") from None


def run(args) -> int:
    from pathlib import Path

    from drnerf.errors import UserError
    from drnerf.fit2d import Fit2DConfig, default_image_path, fit_image, load_target, write_outputs

    cfg = Fit2DConfig(encoding=args.encoding, n_freqs=args.frequencies,
                      fourier_scale=args.fourier_scale, fourier_features=args.fourier_features,
                      width=args.width, depth=args.depth, lr=args.lr, lr_decay=args.lr_decay,
                      lr_warmup=args.lr_warmup,
                      iters=args.iters, batch=args.batch, seed=args.seed,
                      snapshots=_parse_snapshots(args.snapshots), eval_every=args.eval_every)
    target = load_target(args.image if args.image is not None else default_image_path())
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out '{out}' exists and is not a folder: choose another path")
    out.mkdir(parents=True, exist_ok=True)      # everything is validated by now
    for note in target.notes:
        print(f"fit2d: note: {note}")
    result = fit_image(target, cfg, progress=not args.quiet)
    paths = write_outputs(out, target, cfg, result)
    print(f"fit2d: PSNR {result.psnr:.2f} dB (peak {target.peak:g}) after {cfg.iters} "
          f"iterations, {result.its_per_s:.1f} it/s; wrote {len(paths)} files to {out}")
    return 0
