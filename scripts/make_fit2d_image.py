"""Generate drnerf/data/fit2d_default.png, the bundled image of ``drnerf fit2d``.

A procedural 256x256 RGB picture (numpy only, no downloaded pixels) with detail at several
scales: a smooth colour gradient, soft colour blobs, a radial chirp (rings whose frequency
grows outwards), a checkerboard, oriented stripes and soft-edged discs. The whole picture is
blurred with a Gaussian of ``sigma`` pixels so that its spectrum ends near the highest
frequency that L = 6 positional encoding represents on coordinates in [-1, 1]
(2^5 cycles per half-width, an 8-pixel period at 256 pixels). No encoding cannot fit the
rings, stripes and checks; L = 6 can.

Usage: python scripts/make_fit2d_image.py [--out drnerf/data/fit2d_default.png]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

SIZE = 256


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur of img [H, W, C] with reflected borders."""
    r = int(np.ceil(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    pad = np.pad(img, ((r, r), (r, r), (0, 0)), mode="reflect")
    rows = sum(k[i] * pad[i:i + img.shape[0]] for i in range(2 * r + 1))
    return sum(k[i] * rows[:, i:i + img.shape[1]] for i in range(2 * r + 1))


def _over(img: np.ndarray, colour, alpha: np.ndarray) -> np.ndarray:
    """Composite a flat colour with coverage alpha [H, W] over img [H, W, 3]."""
    a = alpha[..., None]
    return img * (1 - a) + np.asarray(colour, float) * a


def make_image(size: int = SIZE, sigma: float = 1.0) -> np.ndarray:
    """The default fit2d image: float64 [size, size, 3] in [0, 1] (sRGB values)."""
    s = (np.arange(size) + 0.5) / size * 2 - 1            # pixel centres in [-1, 1]
    x, y = np.meshgrid(s, -s)                              # y up
    img = np.stack([0.55 + 0.35 * x, 0.35 + 0.25 * y, 0.75 - 0.3 * x * y], -1)
    for cx, cy, r, col in [(-0.6, 0.55, 0.35, (0.95, 0.75, 0.2)), (0.5, -0.5, 0.4, (0.2, 0.7, 0.4)),
                           (0.65, 0.6, 0.25, (0.9, 0.3, 0.5))]:
        img = _over(img, col, 0.8 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / r ** 2))
    # radial chirp centred left of the middle: period shrinks from ~40 px to ~9 px
    rr = np.hypot(x + 0.35, y + 0.1)
    rings = 0.5 + 0.5 * np.cos(2 * np.pi * (3 * rr + 9 * rr ** 2))
    img = _over(img, (0.1, 0.15, 0.45), rings * _smoothstep(0.62, 0.55, rr))
    # checkerboard patch (16 px cells) top right
    cb = ((np.floor((x + 1) * 8) + np.floor((y + 1) * 8)) % 2).astype(float)
    patch = _smoothstep(0.02, 0.0, np.maximum(np.abs(x - 0.55), np.abs(y - 0.55)) - 0.33)
    img = _over(img, (0.98, 0.96, 0.9), cb * patch)
    img = _over(img, (0.15, 0.1, 0.1), (1 - cb) * patch)
    # oriented stripes (12 px period) in a bottom-right disc
    u = (x - 0.5) * np.cos(0.6) + (y + 0.5) * np.sin(0.6)
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * u * size / 2 / 12)
    disc = _smoothstep(0.36, 0.33, np.hypot(x - 0.5, y + 0.5))
    img = _over(img, (0.95, 0.45, 0.1), stripes * disc)
    # small soft discs of several colours along the bottom-left
    g = np.random.default_rng(7)
    for _ in range(14):
        cx, cy = g.uniform(-0.95, 0.1), g.uniform(-0.95, -0.6)
        r = g.uniform(0.03, 0.09)
        coverage = _smoothstep(r, r - 0.02, np.hypot(x - cx, y - cy))
        img = _over(img, g.uniform(0.05, 1.0, 3), coverage)
    return np.clip(_gaussian_blur(img, sigma), 0.0, 1.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parents[1]
                                         / "drnerf" / "data" / "fit2d_default.png"))
    ap.add_argument("--sigma", type=float, default=1.0, help="blur in pixels (default 1.0)")
    args = ap.parse_args()
    import imageio.v3 as iio
    img8 = np.round(make_image(sigma=args.sigma) * 255).astype(np.uint8)
    iio.imwrite(args.out, img8)
    print(f"wrote {args.out} ({img8.shape[1]}x{img8.shape[0]})")


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "make_fit2d_image.py"))
