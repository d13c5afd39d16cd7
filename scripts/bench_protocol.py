"""Benchmark: what the evaluation protocol costs a perfect renderer.

drnerf's datasets hold the box-filtered pixel average (Mitsuba, box filter, ``spp`` samples);
``drnerf eval`` renders one ray through each pixel centre. This script renders the dataset's
own scene with Mitsuba at F times the resolution (F odd, so that the centre of the middle
sub-pixel of each F x F block is the pixel centre) and scores against the dataset's test views:

- ``centre``: the middle sub-pixel of each block — a point sample at the pixel centre, what
  a perfect field scores under the pixel-centre protocol;
- ``box``: the mean of each F x F block — the box filter again, which measures only the two
  renders' Monte-Carlo noise.

    python scripts/bench_protocol.py DATA [--factor 5] [--spp 64] [--views 10]

DATA must be a drnerf dataset (its dataset.json names the scene file and integrator settings).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def to_display(rgba: np.ndarray) -> np.ndarray:
    """Premultiplied linear RGBA → sRGB over white, as the dataset's PNGs composite."""
    from drnerf.dataset import straight_alpha_srgb

    s = straight_alpha_srgb(rgba)
    return np.clip(s[..., :3] * s[..., 3:] + (1.0 - s[..., 3:]), 0.0, 1.0).astype(np.float32)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data")
    p.add_argument("--factor", type=int, default=5, help="sub-pixels per pixel side (odd)")
    p.add_argument("--spp", type=int, default=64, help="samples per sub-pixel")
    p.add_argument("--views", type=int, default=10, help="test views to score")
    p.add_argument("--json", default=None, help="also write the result here")
    args = p.parse_args(argv)
    if args.factor < 1 or args.factor % 2 == 0:
        p.error("--factor must be odd")

    from drnerf.backend import set_variant

    set_variant()
    from drnerf.dataset import ViewRenderer, load_scene
    from drnerf.loaders import load_dataset
    from drnerf.metrics import psnr_clipped

    info = json.loads((Path(args.data) / "dataset.json").read_text())
    if info.get("integrator", "path") != "path":
        p.error("this benchmark re-renders with drnerf's path tracer; the dataset used another")
    ds = load_dataset(args.data, "test")
    gt = np.clip(ds.composited((1.0, 1.0, 1.0)), 0.0, 1.0)
    scene = load_scene(info["scene"])
    f, h = args.factor, args.factor // 2
    rows, renderers = [], {}
    for i in range(min(args.views, len(ds))):
        K = ds.intrinsics[i]
        fine = K.scaled(1.0 / f)                 # f times the pixels, the same field of view
        if fine not in renderers:
            renderers[fine] = ViewRenderer(scene, fine, args.spp, int(info["max_depth"]))
        rgba = renderers[fine].render(ds.c2w[i], seed=1000 + i)["rgba"].astype(np.float64)
        centre = rgba[h::f, h::f]
        box = rgba.reshape(K.height, f, K.width, f, 4).mean(axis=(1, 3))
        rows.append({"view": i, "centre": psnr_clipped(to_display(centre), gt[i]),
                     "box": psnr_clipped(to_display(box), gt[i])})
        print(json.dumps({k: round(v, 2) if isinstance(v, float) else v
                          for k, v in rows[-1].items()}), flush=True)
    result = {"data": str(Path(args.data).resolve()), "factor": f, "spp": args.spp,
              "centre_psnr": float(np.mean([r["centre"] for r in rows])),
              "box_psnr": float(np.mean([r["box"] for r in rows])), "per_view": rows}
    print(f"perfect point sample at the pixel centre: {result['centre_psnr']:.2f} dB; "
          f"box-filtered re-render (noise only): {result['box_psnr']:.2f} dB "
          f"({len(rows)} test views, {f}x{f} sub-pixels at {args.spp} spp)")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "bench_protocol.py"))
