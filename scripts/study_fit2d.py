"""Positional-encoding study for the 2D neural field (``drnerf fit2d``).

Trains the same MLP on one image with no encoding and with positional encoding of
L in {2, 4, 6, 10} octaves, for two width/depth settings, and writes into ``--out``:

- ``table.md``: final PSNR over the whole image, the iteration where 30 dB was first reached
  on the full-image curve, and steady-state iterations/s, per encoding and setting;
- ``study.png``: one figure with the reconstructions (one row per setting) and the
  full-image PSNR curves;
- ``results.json``: every number of the table plus the curves.

Usage: python scripts/study_fit2d.py [--iters 1000] [--settings 4x256,2x64] [--batch 10000]
       [--frequencies none,2,4,6,10] [--image PATH] [--out study_fit2d] [--threads N]
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def parse_settings(text: str) -> list:
    """'4x256,2x64' -> [(4, 256), (2, 64)] as (depth, width)."""
    out = []
    for item in text.split(","):
        d, w = item.lower().split("x")
        out.append((int(d), int(w)))
    return out


def run_study(target, settings, freqs, iters, batch, seed, eval_every):
    """Fit every (setting, encoding); returns a list of result dicts (images included)."""
    from drnerf.fit2d import Fit2DConfig, fit_image

    rows = []
    for depth, width in settings:
        for L in freqs:
            enc = dict(encoding="none") if L is None else dict(n_freqs=L)
            cfg = Fit2DConfig(**enc, width=width, depth=depth, iters=iters, batch=batch,
                              seed=seed, snapshots=(iters,), eval_every=eval_every)
            t0 = time.perf_counter()
            r = fit_image(target, cfg)
            reached = next((i for i, p in zip(r.curve_iters, r.curve_psnr) if p >= 30.0), None)
            rows.append(dict(depth=depth, width=width, L=L, psnr=r.psnr,
                             best_psnr=max(r.curve_psnr), iter_30db=reached,
                             its_per_s=r.its_per_s, wall_s=time.perf_counter() - t0,
                             curve_iters=r.curve_iters, curve_psnr=r.curve_psnr,
                             image=r.reconstruction))
            print(f"{depth}x{width} {'none' if L is None else f'L={L}':>6}: "
                  f"{r.psnr:6.2f} dB, {r.its_per_s:6.1f} it/s, {rows[-1]['wall_s']:.0f} s",
                  flush=True)
    return rows


def markdown_table(rows, settings, freqs, iters, batch) -> str:
    head = "| encoding | " + " | ".join(
        f"{d}x{w}: PSNR (dB) | {d}x{w}: 30 dB at | {d}x{w}: it/s" for d, w in settings) + " |"
    lines = [f"PSNR over the whole image after {iters} iterations, batch {batch}, "
             "Adam 1e-2 decaying to 1e-3; '30 dB at' = first curve point >= 30 dB "
             "(curve every iters/50).", "", head,
             "|" + "---|" * (1 + 3 * len(settings))]
    for L in freqs:
        cells = ["none" if L is None else f"positional L={L}"]
        for d, w in settings:
            r = next(r for r in rows if r["L"] == L and (r["depth"], r["width"]) == (d, w))
            cells += [f"{r['psnr']:.2f}", str(r["iter_30db"] or "—"), f"{r['its_per_s']:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_study(path: Path, target, rows, settings, freqs) -> None:
    """Reconstructions (one row per setting, target first) above the PSNR curves."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from drnerf.fit2d import display_image

    n_col = len(freqs) + 1
    fig = plt.figure(figsize=(2.3 * n_col, 2.5 * len(settings) + 3.2))
    grid = fig.add_gridspec(len(settings) + 1, n_col, height_ratios=[1] * len(settings) + [1.3])
    for s, (d, w) in enumerate(settings):
        ax = fig.add_subplot(grid[s, 0])
        ax.imshow(display_image(target.pixels, target))
        ax.set_title("target" if s == 0 else "", fontsize=9)
        ax.set_ylabel(f"{d}x{w}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        for k, L in enumerate(freqs):
            r = next(r for r in rows if r["L"] == L and (r["depth"], r["width"]) == (d, w))
            ax = fig.add_subplot(grid[s, k + 1])
            ax.imshow(display_image(r["image"], target))
            ax.set_title(f"{'none' if L is None else f'L={L}'}: {r['psnr']:.1f} dB", fontsize=9)
            ax.axis("off")
    for s, (d, w) in enumerate(settings):
        ax = fig.add_subplot(grid[-1, s * n_col // len(settings):(s + 1) * n_col // len(settings)])
        for L in freqs:
            r = next(r for r in rows if r["L"] == L and (r["depth"], r["width"]) == (d, w))
            ax.plot(r["curve_iters"], r["curve_psnr"], label="none" if L is None else f"L={L}")
        ax.axhline(30.0, color="k", lw=0.6, ls="--")
        ax.set_title(f"{d}x{w}: PSNR over the whole image", fontsize=9)
        ax.set_xlabel("iteration")
        ax.set_ylabel("PSNR (dB)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=1000, help="steps per fit (default 1000)")
    ap.add_argument("--settings", default="4x256,2x64",
                    help="depth x width settings, comma-separated (default 4x256,2x64)")
    ap.add_argument("--frequencies", default="none,2,4,6,10",
                    help="'none' and/or L values, comma-separated (default none,2,4,6,10)")
    ap.add_argument("--batch", type=int, default=10000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-every", type=int, default=0, help="curve interval (default iters/50)")
    ap.add_argument("--image", default=None, help="image to fit (default: the bundled one)")
    ap.add_argument("--out", default="study_fit2d", help="output folder (default study_fit2d)")
    ap.add_argument("--threads", type=int, default=0, help="Dr.Jit threads (default all)")
    args = ap.parse_args()

    import drnerf  # noqa: F401
    from drnerf.backend import set_variant
    set_variant()
    import drjit as dr

    from drnerf.fit2d import default_image_path, load_target
    from drnerf.io import atomic_output

    if args.threads:
        dr.set_thread_count(args.threads)
    settings = parse_settings(args.settings)
    freqs = [None if f.strip() == "none" else int(f) for f in args.frequencies.split(",")]
    target = load_target(args.image or default_image_path())
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = run_study(target, settings, freqs, args.iters, args.batch, args.seed, args.eval_every)
    table = markdown_table(rows, settings, freqs, args.iters, args.batch)
    with atomic_output(out / "table.md") as tmp:
        tmp.write_text(table)
    with atomic_output(out / "results.json") as tmp:
        tmp.write_text(json.dumps({"args": vars(args), "rows": [
            {k: v for k, v in r.items() if k != "image"} for r in rows]}, indent=1))
    with atomic_output(out / "study.png") as tmp:
        plot_study(tmp, target, rows, settings, freqs)
    print(table)


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "study_fit2d.py"))
