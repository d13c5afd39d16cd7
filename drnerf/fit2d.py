"""A 2D neural field: an MLP that maps pixel coordinates (x, y) to colour.

The first exercise of a NeRF course, and the cleanest way to see why positional encoding
matters: a ReLU MLP fed raw coordinates only learns a blurry image (spectral bias), while the
same MLP fed gamma(x) = (x, sin(2^k pi x), cos(2^k pi x))_{k<L} reproduces fine detail.

Model (tensor-mode ``drjit.nn``, one column per pixel)::

    x = pixel centre in [-1, 1] (longer side; aspect kept)      TensorXf[2, N]
    gamma(x)  positional | Fourier features | identity           TensorXf[C_in, N]
    depth x (Linear(width) + ReLU), then Linear(C) + sigmoid     TensorXf[C, N]

Training: Adam (``drjit.opt``) on the MSE of random pixel batches (uniform with replacement,
seeded PCG32, a new opaque seed per step so no kernel is recompiled), learning rate decaying
exponentially from ``lr`` to ``lr * lr_decay``. PSNR is evaluated over the whole image.

Colour handling (see :func:`load_target`):

- PNG/JPEG are fitted as stored (sRGB-encoded values in [0, 1]); PSNR with peak 1.
- EXR is fitted in linear space: values are clipped at 0 and divided by the image's peak
  (its maximum value), the network fits ``value / peak`` in [0, 1], and PSNR is reported on
  the linear values with that peak (``psnr_peak`` in metrics.json).
- An alpha channel is composited onto white (PNG/JPEG straight alpha: ``c a + (1 - a)``;
  EXR premultiplied alpha: ``c + (1 - a)``), as in the NeRF-synthetic protocol.
- Grayscale is fitted as one channel (the network has one output) and written as grayscale.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from drnerf.errors import UserError
from drnerf.field import sigmoid
from drnerf.io import write_json
from drnerf.metrics import psnr, psnr_from_mse
from drnerf.optim import exponential_decay

ENCODINGS = ("positional", "fourier", "none")
#: Snapshot iterations used when none are given (those <= iters are kept, plus the last one).
DEFAULT_SNAPSHOTS = (1, 50, 250, 1000, 2500, 5000, 10000)
#: Pixels per network evaluation when predicting a whole image (bounds memory).
PREDICT_CHUNK = 1 << 17


def default_image_path() -> Path:
    """The bundled 256x256 procedural image (made by scripts/make_fit2d_image.py)."""
    return Path(__file__).resolve().parent / "data" / "fit2d_default.png"


# --------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Fit2DConfig:
    """Everything that defines a fit2d run; saved as config.json beside its outputs."""

    encoding: str = "positional"
    """Input encoding: 'positional' (NeRF gamma), 'fourier' (Gaussian features) or 'none'."""
    n_freqs: int = 6
    """L, octaves of the positional encoding: sin/cos(2^k pi x) for k = 0..L-1."""
    fourier_scale: float = 10.0
    """sigma of the Gaussian Fourier matrix B ~ N(0, sigma^2) (cycles per unit of x)."""
    fourier_features: int = 256
    """M, rows of B: the encoding has 2M features."""
    width: int = 256
    """Hidden layer width."""
    depth: int = 4
    """Hidden layers (each Linear(width) + ReLU); an output Linear + sigmoid follows."""
    lr: float = 1e-2
    """Adam learning rate at the first step."""
    lr_decay: float = 0.1
    """Final learning rate is lr * lr_decay (exponential decay; 1 keeps lr constant)."""
    lr_warmup: int = 50
    """First iterations over which the rate ramps up linearly, lr * min(1, it / lr_warmup):
    Adam's first steps move every weight by about lr whatever its gradient, and at the full
    rate a 256-wide network could be thrown into a constant output whose sigmoid is flat (a
    gray 128x96 image: 4.11 dB from iteration 2 on, 38.8 dB with the ramp). 0: off."""
    iters: int = 2000
    """Training steps."""
    batch: int = 10000
    """Random pixels per step."""
    seed: int = 0
    """Seed of the weight initialisation, the pixel batches and the Fourier matrix."""
    snapshots: tuple = ()
    """Iterations (1..iters) at which the whole image is predicted; () = the defaults."""
    eval_every: int = 0
    """Full-image PSNR every this many steps for the curve; 0 = about 50 points per run."""

    def __post_init__(self):
        if self.encoding not in ENCODINGS:
            raise UserError(f"--encoding {self.encoding!r}: choose one of {', '.join(ENCODINGS)}")
        _require(self.iters >= 1, f"--iters {self.iters}: need at least 1 iteration")
        _require(self.width >= 1, f"--width {self.width}: must be >= 1")
        _require(self.depth >= 0, f"--depth {self.depth}: must be >= 0")
        _require(self.batch >= 1, f"--batch {self.batch}: must be >= 1")
        _require(0 <= self.n_freqs <= MAX_FREQS,
                 f"--frequencies {self.n_freqs}: must be in [0, {MAX_FREQS}] (sin(2^k pi x) "
                 f"of a float32 x in [-1, 1] is rounding noise beyond k = {MAX_FREQS - 1})")
        _require(self.fourier_features >= 1,
                 f"--fourier-features {self.fourier_features}: must be >= 1")
        _require(math.isfinite(self.fourier_scale) and self.fourier_scale > 0,
                 f"--fourier-scale {self.fourier_scale}: must be > 0")
        _require(math.isfinite(self.lr) and self.lr > 0, f"--lr {self.lr}: must be > 0")
        _require(math.isfinite(self.lr_decay) and 0 < self.lr_decay <= 1,
                 f"--lr-decay {self.lr_decay}: must be in (0, 1]")
        _require(self.lr_warmup >= 0, f"--lr-warmup {self.lr_warmup}: must be >= 0")
        _require(0 <= self.seed < 2**32, f"--seed {self.seed}: must be in [0, 2^32)")
        _require(self.eval_every >= 0, f"--eval-every {self.eval_every}: must be >= 0")
        bad = [s for s in self.snapshots if not 1 <= int(s) <= self.iters]
        _require(not bad, f"--snapshots {','.join(map(str, bad))}: each must be in 1..{self.iters}"
                          f" (--iters {self.iters})")
        object.__setattr__(self, "snapshots", tuple(sorted({int(s) for s in self.snapshots})))

    def snapshot_iters(self) -> tuple:
        """The resolved snapshot iterations: given ones, or the defaults <= iters; + the last."""
        base = self.snapshots or tuple(s for s in DEFAULT_SNAPSHOTS if s <= self.iters)
        return tuple(sorted(set(base) | {self.iters}))

    def eval_interval(self) -> int:
        """Steps between full-image PSNR evaluations for the curve."""
        return self.eval_every or max(1, self.iters // 50)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["snapshots"] = list(self.snapshot_iters())
        d["eval_every"] = self.eval_interval()
        return d


#: The most positional-encoding frequencies: the phase 2^k pi x of a float32 x has an error of
#: about 2^(k-24) pi (0.1 radian at k = 19), so higher ones encode the rounding, not x.
MAX_FREQS = 20


def _require(ok: bool, message: str) -> None:
    if not ok:
        raise UserError(message)


# --------------------------------------------------------------------------------------------
# Target image
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Target:
    """The image to fit, in fit space: ``pixels`` float32 [H, W, C] in [0, 1], C in {1, 3}.

    ``linear``: EXR input (pixels are linear / ``peak``); else sRGB-encoded values (peak 1).
    """

    pixels: np.ndarray
    peak: float
    linear: bool
    source: str
    notes: tuple = field(default=())

    @property
    def shape(self) -> tuple:
        return self.pixels.shape


def load_target(path) -> Target:
    """Read an image file and bring it into fit space (see the module docstring).

    Raises UserError for a missing, unreadable or non-image file, an image with zero size,
    non-finite values, or an unsupported channel count.
    """
    from drnerf.io import (HDR_EXTENSIONS, exr_image_channels, image_from_exr_channels,
                           read_exr, read_image)

    path = Path(path)
    if path.suffix.lower() not in HDR_EXTENSIONS:
        return target_from_array(read_image(path), linear=False, source=str(path))
    channels = read_exr(path)
    target = target_from_array(image_from_exr_channels(channels, path), linear=True,
                               source=str(path))
    order = exr_image_channels(channels)
    if order[0] not in ("R", "Y"):
        what = {1: "gray", 2: "gray + alpha", 3: "RGB", 4: "RGBA"}[len(order)]
        note = (f"the EXR has no R, G, B or Y channel: its channel{'s' if len(order) > 1 else ''}"
                f" {', '.join(order)} fitted as {what}")
        target = dataclasses.replace(target, notes=(note,) + target.notes)
    return target


def target_from_array(img: np.ndarray, linear: bool, source: str = "<array>") -> Target:
    """A Target from an image array [H, W, C] (C = 1..4; alpha last for C = 2 or 4).

    ``linear=True``: linear values (EXR, premultiplied alpha), normalised by their maximum;
    else values in [0, 1] as stored (straight alpha). Alpha is composited onto white.
    """
    img = np.asarray(img, dtype=np.float64)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[0] == 0 or img.shape[1] == 0:
        raise UserError(f"image '{source}' has zero size {img.shape[:2]}: nothing to fit")
    if not np.all(np.isfinite(img)):
        raise UserError(f"image '{source}' contains NaN or infinite values: fix or clamp them")
    notes = []
    c = img.shape[-1]
    if c not in (1, 2, 3, 4):
        raise UserError(f"image '{source}' has {c} channels: expected 1 (gray), 2 (gray+alpha), "
                        "3 (RGB) or 4 (RGBA)")
    if c in (2, 4):
        colour, a = img[..., :-1], np.clip(img[..., -1:], 0.0, 1.0)
        img = colour + (1.0 - a) if linear else colour * a + (1.0 - a)
        notes.append("alpha composited onto white")
    peak = 1.0
    if linear:
        if np.any(img < 0):
            notes.append("negative values clipped to 0")
        img = np.maximum(img, 0.0)
        peak = float(img.max()) if img.max() > 0 else 1.0
        img = img / peak
    else:
        img = np.clip(img, 0.0, 1.0)
    return Target(img.astype(np.float32), peak, linear, source, tuple(notes))


# --------------------------------------------------------------------------------------------
# Model: coordinates -> encoding -> MLP
# --------------------------------------------------------------------------------------------


def pixel_coordinates(idx, height: int, width: int):
    """Pixel centres of flat pixel indices as a ``TensorXf[2, N]`` (rows x, y).

    idx: ``mi.UInt32`` of width N, ``idx = j * width + i`` (row j = 0 at the top).
    ``x = (i + 0.5 - width / 2) * 2 / S``, ``y = (j + 0.5 - height / 2) * 2 / S``, S = the
    longer side, so the longer side spans [-1, 1]. Example (4x4): pixel 0 -> (-0.75, -0.75).
    """
    import drjit as dr
    import mitsuba as mi

    from drnerf.encoding import tensor_from_arrays

    s = 2.0 / max(height, width)
    i, j = mi.Float(idx % width), mi.Float(idx // width)
    return tensor_from_arrays([dr.fma(i, s, (0.5 - width / 2) * s),
                               dr.fma(j, s, (0.5 - height / 2) * s)])


def encoding_dim(cfg: Fit2DConfig) -> int:
    """Rows of :func:`encode` for 2-D input: 2(1 + 2L), 2M or 2."""
    if cfg.encoding == "positional":
        from drnerf.encoding import positional_encoding_dim
        return positional_encoding_dim(2, cfg.n_freqs)
    return 2 * cfg.fourier_features if cfg.encoding == "fourier" else 2


def fourier_matrix(cfg: Fit2DConfig):
    """B [M, 2] float64 for the 'fourier' encoding (seeded by cfg.seed), else None."""
    if cfg.encoding != "fourier":
        return None
    from drnerf.encoding import gaussian_fourier_matrix
    return gaussian_fourier_matrix(cfg.fourier_features, 2, cfg.fourier_scale, seed=cfg.seed)


def encode(cfg: Fit2DConfig, x, B=None):
    """gamma(x): ``TensorXf[2, N]`` -> ``TensorXf[encoding_dim(cfg), N]``."""
    from drnerf.encoding import fourier_features, positional_encoding

    if cfg.encoding == "positional":
        return positional_encoding(x, cfg.n_freqs)
    if cfg.encoding == "fourier":
        return fourier_features(x, B)
    return x


def make_network(cfg: Fit2DConfig, n_in: int, n_out: int):
    """``depth`` x (Linear(width) + ReLU) + Linear(n_out), weights drawn from ``cfg.seed``.

    The sigmoid is applied by :func:`sigmoid` outside the module. Returns an allocated
    tensor-mode ``drjit.nn.Sequential`` (weights ``mi.TensorXf``).
    """
    import drjit as dr
    import mitsuba as mi
    from drjit import nn

    layers = []
    for _ in range(cfg.depth):
        layers += [nn.Linear(-1, cfg.width), nn.ReLU()]
    layers.append(nn.Linear(-1, n_out))
    return nn.Sequential(*layers).alloc(mi.TensorXf, n_in, rng=dr.rng(seed=cfg.seed))


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


def learning_rate_at(cfg: Fit2DConfig, it: int) -> float:
    """Exponential decay over the run, lr * lr_decay^((it - 1) / (iters - 1)), it = 1..iters,
    times the warm-up min(1, it / lr_warmup).

    Example: lr 1e-2, lr_decay 0.1, iters 3, no warm-up -> 1e-2, 3.16e-3, 1e-3; with
    lr_warmup 2: 5e-3, 3.16e-3, 1e-3.
    """
    warm = min(1.0, it / cfg.lr_warmup) if cfg.lr_warmup else 1.0
    return warm * exponential_decay(cfg.lr, cfg.lr_decay, (it - 1) / max(cfg.iters - 1, 1))


def _step_seed(seed: int, it: int) -> int:
    """A 64-bit PCG32 initial state for step ``it`` of a run seeded with ``seed``."""
    return (seed * 0x9E3779B97F4A7C15 + it * 0xBF58476D1CE4E5B9 + 1) % (1 << 64)


class Fit2DTrainer:
    """Network, optimizer and target of one fit; ``step(it)`` trains on one random batch."""

    def __init__(self, target: Target, cfg: Fit2DConfig):
        import drjit as dr
        import mitsuba as mi
        from drjit.opt import Adam

        self.cfg, self.target = cfg, target
        self.height, self.width, self.channels = target.shape
        self.n_pixels = self.height * self.width
        self.B = fourier_matrix(cfg)
        self.net = make_network(cfg, encoding_dim(cfg), self.channels)
        self.opt = Adam(lr=cfg.lr)
        self.opt.update(self.net)
        # colour channels as flat arrays (channel-major) for gathers by pixel index
        self.values = mi.Float(np.ascontiguousarray(target.pixels.transpose(2, 0, 1)).ravel())
        dr.eval(self.values)

    def forward(self, idx):
        """Predicted colours of pixels idx (``mi.UInt32[N]``): ``TensorXf[C, N]`` in (0, 1)."""
        x = pixel_coordinates(idx, self.height, self.width)
        return sigmoid(self.net(encode(self.cfg, x, self.B)))

    def target_of(self, idx):
        """Target colours of pixels idx as ``TensorXf[C, N]``."""
        import drjit as dr
        import mitsuba as mi

        n = dr.width(idx)
        rows = [dr.gather(mi.Float, self.values, idx + c * self.n_pixels)
                for c in range(self.channels)]
        return mi.TensorXf(dr.concat(rows) if len(rows) > 1 else rows[0], shape=(len(rows), n))

    def step(self, it: int) -> float:
        """One Adam step on ``batch`` random pixels; returns the batch MSE (before the step)."""
        import drjit as dr
        import mitsuba as mi

        self.opt.set_learning_rate(learning_rate_at(self.cfg, it))
        self.net.update(self.opt)
        rng = mi.PCG32(self.cfg.batch, dr.opaque(mi.UInt64, _step_seed(self.cfg.seed, it)))
        idx = rng.next_uint32_bounded(self.n_pixels)
        loss = dr.mean(dr.square(self.forward(idx) - self.target_of(idx)), axis=None)
        dr.backward(loss)
        dr.schedule(loss)
        self.opt.step()
        return float(loss.array[0])

    def predict(self) -> np.ndarray:
        """The whole image predicted by the current weights: float32 [H, W, C] in [0, 1]."""
        import drjit as dr
        import mitsuba as mi

        self.net.update(self.opt)
        out = np.empty((self.channels, self.n_pixels), np.float32)
        with dr.suspend_grad():
            for start in range(0, self.n_pixels, PREDICT_CHUNK):
                n = min(PREDICT_CHUNK, self.n_pixels - start)
                idx = dr.arange(mi.UInt32, n) + dr.opaque(mi.UInt32, start)
                out[:, start:start + n] = self.forward(idx).numpy()
        return out.reshape(self.channels, self.height, self.width).transpose(1, 2, 0)


@dataclass
class Fit2DResult:
    """What :func:`fit_image` produces; images are float32 [H, W, C] in fit space [0, 1]."""

    reconstruction: np.ndarray
    snapshots: dict                  # iteration -> image
    snapshot_psnr: dict              # iteration -> PSNR (dB) over the whole image
    curve_iters: list                # iterations of the full-image PSNR curve
    curve_psnr: list
    batch_psnr: np.ndarray           # [iters] PSNR of each step's batch (before its update)
    psnr: float                      # final PSNR over the whole image
    wall_time_s: float               # training loop, including evaluations
    train_time_s: float              # steps only (no evaluations)
    compile_time_s: float            # the first step (tracing + kernel compilation)

    @property
    def its_per_s(self) -> float:
        """Steady-state steps per second (steps 2..iters; first step = compilation)."""
        n = len(self.batch_psnr) - 1
        steady = self.train_time_s - self.compile_time_s
        return n / steady if n > 0 and steady > 0 else len(self.batch_psnr) / self.train_time_s


def fit_image(target: Target, cfg: Fit2DConfig, progress: bool = False) -> Fit2DResult:
    """Train a 2D neural field on ``target``; PSNRs are on the fit-space values (peak 1).

    Full-image PSNR is computed every ``cfg.eval_interval()`` steps and at each snapshot.
    """
    trainer = Fit2DTrainer(target, cfg)
    snaps, every = set(cfg.snapshot_iters()), cfg.eval_interval()
    snapshots, snapshot_psnr, curve_iters, curve_psnr = {}, {}, [], []
    batch_mse = np.empty(cfg.iters)
    bar = _progress_bar(cfg.iters, progress)
    t0 = time.perf_counter()
    train_time = compile_time = 0.0
    for it in range(1, cfg.iters + 1):
        ts = time.perf_counter()
        batch_mse[it - 1] = trainer.step(it)
        dt = time.perf_counter() - ts
        train_time += dt
        compile_time = dt if it == 1 else compile_time
        if it in snaps or it % every == 0:
            img = trainer.predict()
            p = psnr(img, target.pixels)
            curve_iters.append(it)
            curve_psnr.append(p)
            if it in snaps:
                snapshots[it], snapshot_psnr[it] = img, p
        if bar is not None:
            bar.update(1)
            if it % 10 == 0 or it == cfg.iters:
                bar.set_postfix(loss=f"{batch_mse[it - 1]:.2e}",
                                psnr=f"{_mse_to_psnr(batch_mse[it - 1]):.2f}")
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    return Fit2DResult(snapshots[cfg.iters], snapshots, snapshot_psnr, curve_iters, curve_psnr,
                       _mse_to_psnr(batch_mse), snapshot_psnr[cfg.iters], wall, train_time,
                       compile_time)


def _mse_to_psnr(mse):
    """PSNR (peak 1) of one MSE or an array of them (floored at 1e-30: finite)."""
    return np.vectorize(lambda m: psnr_from_mse(max(float(m), 1e-30)))(mse)


def _progress_bar(total: int, enabled: bool):
    from drnerf.io import show_progress

    if not show_progress(enabled):
        return None
    from tqdm import tqdm
    return tqdm(total=total, desc="fit2d", unit="it", dynamic_ncols=True)


# --------------------------------------------------------------------------------------------
# Outputs
# --------------------------------------------------------------------------------------------

OUTPUT_FILES = ("reconstruction.png", "snapshots.png", "psnr_curve.png", "metrics.json",
                "config.json")


def display_image(img: np.ndarray, target: Target) -> np.ndarray:
    """A fit-space image [H, W, C] as displayable sRGB values in [0, 1] (linear -> sRGB)."""
    if not target.linear:
        return np.clip(img, 0.0, 1.0)
    from drnerf.io import linear_to_srgb
    return np.clip(linear_to_srgb(np.clip(img * target.peak, 0.0, 1.0)), 0.0, 1.0)


def metrics_dict(target: Target, cfg: Fit2DConfig, result: Fit2DResult) -> dict:
    """The content of metrics.json (PSNRs on the fitted values: sRGB or linear / peak)."""
    return {
        "image": target.source,
        "size": [int(target.shape[1]), int(target.shape[0])],
        "channels": int(target.shape[2]),
        "colorspace": "linear" if target.linear else "srgb",
        "psnr_peak": target.peak,
        "psnr_note": ("PSNR on linear values with the image's maximum as the peak" if target.linear
                      else "PSNR on the stored (sRGB-encoded) values in [0, 1], peak 1"),
        "input_notes": list(target.notes),
        "psnr": result.psnr,
        "snapshot_psnr": {str(k): v for k, v in sorted(result.snapshot_psnr.items())},
        "curve": {"iteration": result.curve_iters, "psnr": result.curve_psnr},
        "final_batch_psnr": float(result.batch_psnr[-1]),
        "iterations": cfg.iters,
        "wall_time_s": result.wall_time_s,
        "train_time_s": result.train_time_s,
        "first_step_s": result.compile_time_s,
        "iterations_per_s": result.its_per_s,
    }


def write_outputs(out_dir, target: Target, cfg: Fit2DConfig, result: Fit2DResult) -> list:
    """Write every output into the existing folder ``out_dir`` (each file atomically).

    Files: reconstruction.png (+ reconstruction.exr, linear, for EXR input), snapshots.png,
    psnr_curve.png, metrics.json, config.json. Returns the written paths.
    """
    from drnerf.io import write_exr, write_png

    out = Path(out_dir)
    paths = [out / name for name in OUTPUT_FILES]
    write_png(paths[0], display_image(result.reconstruction, target))
    if target.linear:
        lin = result.reconstruction * target.peak
        names = ["R", "G", "B"] if lin.shape[-1] == 3 else ["Y"]
        paths.append(out / "reconstruction.exr")
        write_exr(paths[-1], {n: lin[..., k] for k, n in enumerate(names)}, half=False)
    _plot_snapshots(paths[1], target, result)
    _plot_curve(paths[2], result)
    write_json(paths[3], metrics_dict(target, cfg, result))
    write_json(paths[4], {**cfg.to_json(), "image": target.source})
    return paths


def _savefig(fig, path: Path) -> None:
    import matplotlib.pyplot as plt

    from drnerf.io import atomic_output
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def _plot_snapshots(path: Path, target: Target, result: Fit2DResult) -> None:
    """Target and every snapshot side by side, titled with iteration and PSNR."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    items = [("target", target.pixels)] + [
        (f"iter {k}: {result.snapshot_psnr[k]:.2f} dB", img)
        for k, img in sorted(result.snapshots.items())]
    fig, axes = plt.subplots(1, len(items), figsize=(2.4 * len(items), 2.7), squeeze=False)
    for ax, (title, img) in zip(axes[0], items):
        shown = display_image(img, target)
        ax.imshow(shown[..., 0] if shown.shape[-1] == 1 else shown, cmap="gray",
                  vmin=0, vmax=1, interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    _savefig(fig, path)


def _plot_curve(path: Path, result: Fit2DResult) -> None:
    """PSNR of each training batch (thin) and over the whole image (markers)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    its = np.arange(1, len(result.batch_psnr) + 1)
    ax.plot(its, result.batch_psnr, lw=0.6, alpha=0.5, label="training batch")
    ax.plot(result.curve_iters, result.curve_psnr, "o-", ms=2.5, label="whole image")
    ax.set_xlabel("iteration")
    ax.set_ylabel("PSNR (dB)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    _savefig(fig, path)
