"""Study: where a trained run's test error lies — silhouettes against the rest.

For every view of a split, render the run (white background, clipped, as ``drnerf eval``
scores) and split the squared error between two pixel sets of the ground truth:

- ``edge``: partial coverage, alpha in (0.02, 0.98) — pixels a silhouette crosses, whose
  box-filtered ground truth mixes object and background;
- ``texture``: the 10 % of pixels with the largest ground-truth gradient (central differences
  of the grey value), i.e. edges of any kind, silhouettes included.

For each set: the share of pixels, the share of the summed squared error, its own PSNR and
the PSNR of the rest (what the run would score if that set were perfect). Then how hard the
rendered silhouettes are: of the pixels whose ground-truth alpha lies in each band of
``ALPHA_BANDS``, the mean rendered opacity and the share rendered almost empty (< 0.02) or
almost opaque (> 0.98); a field that renders each pixel's coverage has neither.

    python scripts/study_errors.py RUN [--data DATA] [--split test] [--supersample 1]
"""
from __future__ import annotations

import argparse
import json

import numpy as np

#: Ground-truth alpha strictly inside this interval marks a partially covered pixel.
EDGE_ALPHA = (0.02, 0.98)
#: Fraction of pixels (largest ground-truth gradient) in the ``texture`` set.
TEXTURE_FRACTION = 0.10


def pixel_sets(gt_rgb: np.ndarray, alpha: np.ndarray) -> dict:
    """Boolean [H, W] masks ``edge`` and ``texture`` of one view (see the module docstring);
    gt_rgb [H, W, 3] composited, alpha [H, W] straight."""
    edge = (alpha > EDGE_ALPHA[0]) & (alpha < EDGE_ALPHA[1])
    gy, gx = np.gradient(gt_rgb.mean(-1).astype(np.float64))
    g = np.hypot(gx, gy)
    k = max(1, int(round(TEXTURE_FRACTION * g.size)))
    texture = np.zeros(g.size, bool)
    texture[np.argsort(g.ravel(), kind="stable")[-k:]] = True
    return {"edge": edge, "texture": texture.reshape(g.shape)}


#: Bands of ground-truth alpha (partly covered pixels, ``EDGE_ALPHA`` split in five) for
#: :func:`edge_opacity`.
ALPHA_BANDS = ((EDGE_ALPHA[0], 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 0.8), (0.8, EDGE_ALPHA[1]))


def edge_opacity(alphas: list, opacities: list) -> list:
    """Per band (lo, hi) of ``ALPHA_BANDS``, over the pixels of all views with lo < alpha <
    hi: ``{'band', 'pixels' (count), 'mean' (rendered opacity), 'empty' (share below
    ``EDGE_ALPHA[0]`` = 0.02), 'opaque' (share above ``EDGE_ALPHA[1]`` = 0.98)}``: a pixel
    rendered as one the edge set leaves out; None for the three shares of an empty band.
    alphas: ground-truth alpha maps, opacities: rendered opacity maps, [H, W] each."""
    empty, opaque = EDGE_ALPHA
    a = np.concatenate([x.ravel() for x in alphas]).astype(np.float64)
    o = np.concatenate([x.ravel() for x in opacities]).astype(np.float64)
    out = []
    for lo, hi in ALPHA_BANDS:
        v = o[(a > lo) & (a < hi)]
        n = int(v.size)
        out.append({"band": [lo, hi], "pixels": n,
                    "mean": float(v.mean()) if n else None,
                    "empty": float((v < empty).mean()) if n else None,
                    "opaque": float((v > opaque).mean()) if n else None})
    return out


def error_breakdown(errors: list, masks: list) -> dict:
    """errors: per-view squared-error maps [H, W] (mean over channels); masks: per-view dicts
    of boolean maps (:func:`pixel_sets`). Returns ``{'psnr': all pixels, name: {'pixels':
    share, 'error': share of Σ e, 'psnr': of the set, 'psnr_rest': of the other pixels}}``
    over all views pooled (PSNR of the mean squared error, peak 1)."""
    e = np.concatenate([x.ravel() for x in errors]).astype(np.float64)

    def db(m):
        return float(-10.0 * np.log10(max(m, 1e-20)))

    out = {"psnr": db(e.mean())}
    for name in masks[0]:
        m = np.concatenate([x[name].ravel() for x in masks])
        rest = e[~m]
        out[name] = {"pixels": float(m.mean()), "error": float(e[m].sum() / max(e.sum(), 1e-30)),
                     "psnr": db(e[m].mean()) if m.any() else None,
                     "psnr_rest": db(rest.mean()) if rest.size else None}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", help="trained run folder")
    p.add_argument("--data", default=None, help="dataset (default: the run's)")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("--supersample", type=int, default=1, help="rays per pixel side (1)")
    p.add_argument("--json", default=None, help="also write the result here")
    args = p.parse_args(argv)

    from drnerf.backend import set_variant

    set_variant()
    from drnerf.loaders import load_dataset
    from drnerf.model import load_model

    model = load_model(args.run)
    ds = load_dataset(args.data or model.record.data, args.split)
    gt = np.clip(ds.composited((1.0, 1.0, 1.0)), 0.0, 1.0)
    errors, masks, alphas, opacities = [], [], [], []
    for i in range(len(ds)):
        out = model.render_camera(ds.c2w[i], ds.intrinsics[i], bg=(1.0, 1.0, 1.0),
                                  supersample=args.supersample)
        errors.append(((np.clip(out["rgb"], 0.0, 1.0) - gt[i]) ** 2).mean(-1))
        rgba = ds.images[i]
        alpha = rgba[..., 3] if rgba.shape[-1] == 4 else np.ones(rgba.shape[:2], np.float32)
        masks.append(pixel_sets(gt[i], alpha))
        alphas.append(alpha)
        opacities.append(out["opacity"])
    res = error_breakdown(errors, masks)
    res["edge_opacity"] = edge_opacity(alphas, opacities)
    print(f"{args.split}: {len(ds)} views, PSNR {res['psnr']:.2f} dB "
          f"(supersample {args.supersample})")
    def db(v):
        return "-" if v is None else f"{v:.2f}"

    for name in masks[0]:
        r = res[name]
        print(f"  {name:8s} {100 * r['pixels']:5.1f} % of pixels, {100 * r['error']:5.1f} % of "
              f"the squared error; PSNR there {db(r['psnr'])} dB, elsewhere "
              f"{db(r['psnr_rest'])} dB")
    print("  rendered opacity where the ground-truth alpha is partial:")
    for r in res["edge_opacity"]:
        lo, hi = r["band"]
        if r["pixels"]:
            print(f"    alpha in ({lo:.2f}, {hi:.2f}): {r['pixels']:6d} pixels, mean opacity "
                  f"{r['mean']:.3f}, {100 * r['empty']:5.1f} % below {EDGE_ALPHA[0]:g}, "
                  f"{100 * r['opaque']:5.1f} % above {EDGE_ALPHA[1]:g}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"split": args.split, "supersample": args.supersample, **res}, f, indent=1)
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "study_errors.py"))
