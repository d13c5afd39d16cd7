"""Training a radiance field on a multi-view dataset, and evaluating a trained run.

One optimizer step (every quantity a Dr.Jit array, one kernel set reused every step):

1. draw R pixels uniformly over *all* training images: flat index q in [0, n H W),
   image q // (H W), pixel (q mod W + 1/2, (q // W) mod H + 1/2);
2. rays through them (:func:`drnerf.camera.rays_for_pixels`), ground truth gathered from one
   flat array of every training pixel; background b per ray (white, black, or uniform random;
   the target is composited on the same b: C_gt = c a + b (1 - a));
3. render with the :class:`drnerf.model.Model` (its sampler and the one integral), loss
   L = mean ||C - C_gt||² (+ the coarse network's term for hierarchical sampling);
4. Adam step with the learning rate η_k = η_0 γ^p, p = k / iters (or elapsed / max_time,
   whichever is larger, with ``--max-time``) and γ = ``lr_final``.

Random numbers come from (seed, step) (:func:`drnerf.rng.step_key`) through opaque kernel
inputs: nothing recompiles per step. A checkpoint holds every piece of training state (step,
the clock of the learning-rate schedule, the model's parameters and sampler state, the
batch-size controller, Adam's moments and step counts), so a resumed run repeats an
uninterrupted one: bitwise with one Dr.Jit thread (``DRNERF_THREADS=1``); with more threads,
floating-point sums split over threads add up in a varying order, and two uninterrupted runs
differ by as much.

Outputs in the run folder: ``config.json`` (resolved config), ``checkpoint.npz`` +
``checkpoint.json`` (periodic, atomic; also on Ctrl-C / SIGTERM), ``metrics.jsonl`` (one line
per validation), ``psnr.png``, ``train.log``. A NaN loss stops with :class:`TrainingDiverged`
and leaves the last good checkpoint in place. ``drnerf eval`` → :func:`evaluate_run`.
"""
from __future__ import annotations

import dataclasses
import json
import math
import re
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drnerf.bounds import DEFAULT_AABB, SceneBounds, is_box
from drnerf.config import check_config
from drnerf.errors import UserError

#: Default Adam settings per field config: (lr, (beta_1, beta_2), eps). The classic one is the
#: paper's; the hash-grid ones are instant-NGP's (drnerf.hashgrid.ADAM, tuned on lego 100x100).
DEFAULT_ADAM = {"classic": (5e-4, (0.9, 0.999), 1e-8), "mlp": (1e-2, (0.9, 0.999), 1e-8),
                "fast": (3e-2, (0.9, 0.99), 1e-15), "hashgrid": (3e-2, (0.9, 0.99), 1e-15)}
#: Default training background per field config (TrainConfig.bg), else white. A random
#: background per ray makes the field learn opacity, not only the colour over white (empty
#: space that renders white is wrong against a random colour): on lego 100x100, 500 steps of
#: fast gave test PSNR 27.03 dB with it against 25.04 dB on white (seed 1: 27.11 vs 25.45);
#: over 4800 steps it gave 31.09 dB against 31.45 on white (a short-run lever).
DEFAULT_BG = {"fast": "random"}
#: Rays per backward pass (``TrainConfig.chunk_rays``) per field config. A step of the
#: classic field's 1024 rays (64 coarse + 192 fine samples each) took 5.75 GB in one pass and
#: 1.86 GB in chunks of 256 (``scripts/bench_memory.py``, lego 100x100).
DEFAULT_CHUNK_RAYS = {"classic": 256}
#: Default learning rate per field config.
DEFAULT_LR = {name: adam[0] for name, adam in DEFAULT_ADAM.items()}
#: Coarse-to-fine steps of --pose-refine on hash-grid fields (lego 100x100, 2° / 0.1 noise,
#: 700 steps: mean rotation error 0.95° with it, 1.99° without at the same pose rate 5e-3).
DEFAULT_POSE_C2F = 400


class TrainingDiverged(UserError):
    """The loss became NaN or infinite; the last good checkpoint is kept."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run (saved as ``RUN/config.json``)."""

    #: Field registry name (``drnerf.field.FIELDS``): fast (hash grid) | hashgrid | classic | mlp.
    field: str = "fast"
    #: Optimizer steps.
    iters: int = 2000
    #: Rays per step; for samplers that adapt it (the occupancy grid's), the first step's at
    #: most (it starts at the rays its target of samples asks for).
    batch_rays: int = 1024
    #: Initial Adam learning rate (None: DEFAULT_LR of the field).
    lr: float | None = None
    #: Learning rate at the end as a fraction of the initial one (exponential decay).
    lr_final: float = 0.1
    #: First steps over which η ramps up linearly, η_k · min(1, (k + 1) / lr_warmup); 0: off.
    lr_warmup: int = 0
    #: Weight λ of the L2 penalty λ Σ w² on the MLP weights (every parameter but the hash
    #: table), added to the loss; 0: off.
    mlp_l2: float = 0.0
    #: Weight λ of the distortion loss (:func:`drnerf.render.distortion_loss`, the mean over
    #: the step's rays), which pulls each ray's weights together into a thin surface; 0: off.
    distortion: float = 0.0
    #: Steps over which η decays by ``lr_final``; 0: over the whole run (``iters``, or
    #: ``max_time`` when that comes first). The paper's classic schedule is 250000 (5e-4 → 5e-5
    #: over 250k steps); it was worse for short runs: 1,000 classic steps of 128 rays on lego
    #: 100x100 gave val PSNR 18.10 dB at step 500 with it (and precrop) against 18.85 dB
    #: decaying over the run, so no config uses it by default.
    lr_decay_steps: int = 0
    #: First steps drawing rays from the image centres only. The NeRF paper's code does 500
    #: steps at half the width and height for its Blender scenes; it did not help the short
    #: runs above, so the default is 0.
    precrop_iters: int = 0
    #: Width and height of that central crop as a fraction of the image's.
    precrop_frac: float = 0.5
    #: Adam β1, β2, ε (None: DEFAULT_ADAM of the field).
    betas: tuple | None = None
    eps: float | None = None
    #: Training background: white | black | random (a uniform random colour per ray; the
    #: field must then get alpha right, not just the colour over white). None: DEFAULT_BG of
    #: the field.
    bg: str | None = None
    #: Training rays through a uniform random point of their pixel (True) or its centre.
    #: The ground truth is the pixel's box-filtered average, which random points estimate.
    pixel_jitter: bool = False
    #: Rays per pixel side s: each training pixel is predicted as the mean of s x s rays
    #: through the centres of its sub-pixels (with ``pixel_jitter``: uniform points of them),
    #: the box filter the ground truth was rendered with. 1: one ray per pixel.
    supersample: int = 1
    #: Fraction of each step's rays drawn in proportion to their pixel's squared error when it
    #: was last drawn (instant-NGP's error map; never-drawn pixels count as error 1); the
    #: rest are uniform over all pixels. 0: all uniform.
    error_rays: float = 0.0
    #: Seed of the weights and of every random number of the run.
    seed: int = 0
    #: Image downscale factor (1, 2, 4, 8; area filter).
    downscale: int = 1
    #: 'srgb' (PNG) or 'linear' (drnerf EXR).
    colorspace: str = "srgb"
    #: Validation every this many steps (0: only at the end).
    val_every: int = 500
    #: Number of validation views rendered each time.
    val_views: int = 4
    #: Checkpoint every this many steps (0: only at the end / on interrupt).
    ckpt_every: int = 500
    #: Stop after this many seconds of training (compilation included, validation excluded).
    max_time: float | None = None
    #: Learn an SE(3) correction of every training pose jointly with the field
    #: (:class:`drnerf.poses.PoseCorrections`); refined poses go to transforms_train_refined.json.
    pose_refine: bool = False
    #: Initial Adam learning rate of the pose corrections (radians and scene units per step);
    #: None: :data:`POSE_LR` for the capture (:func:`pose_lr_for`).
    pose_lr: float | None = None
    #: The pose learning rate at the end of the run, as a fraction of ``pose_lr``: it decays
    #: exponentially over the run's progress, as the field's does to ``lr_final``.
    pose_lr_final: float = 0.1
    #: Weight of the penalty mean_k |ξ_k|² that keeps the corrected cameras in the dataset's frame.
    pose_reg: float = 1e-4
    #: First steps that train the field only (the poses wait for a blurry scene).
    pose_warmup: int = 100
    #: With --pose-refine and a hash-grid field: the finer hash levels fade in over this many
    #: first steps (coarse-to-fine, :func:`drnerf.poses.c2f_level_weights`); 0: off; None:
    #: 400 for hash-grid fields, off for others.
    pose_c2f: int | None = None
    #: What a pose correction's rotation turns the camera about: 'camera' (its centre),
    #: 'scene' (the point on its optical axis at the scene centre's distance) or 'auto':
    #: 'camera' when the training cameras all look one way (a forward-facing capture), else
    #: 'scene'. On lego 100x100 (2° / 0.1 noise, 700 steps) 'scene' gave mean rotation error
    #: 0.85° (median 0.69°, test PSNR 21.9 dB) against 0.95° (0.92°, 19.8 dB), with a few
    #: cameras worse (max 6.3° vs 2.2°). On two forward-facing captures (1°, 1500 steps)
    #: 'camera' gave 26.80 and 28.42 dB against 'scene''s 24.36 and 26.99 (README, Camera poses).
    pose_pivot: str = "auto"
    #: A learned environment map behind the field (:mod:`drnerf.environment`): 'auto' (when
    #: every training pixel is opaque), 'on' or 'off'.
    environment: str = "auto"
    #: Train the field in the normalised device coordinates of the cameras' mean pose
    #: (:mod:`drnerf.ndc`, the original paper's forward-facing scenes): 'auto' (a forward-facing
    #: capture with depth bounds, e.g. LLFF data), 'on' or 'off'.
    ndc: str = "auto"
    #: Contract all of space about the scene box (:mod:`drnerf.contraction`, mip-NeRF 360's
    #: answer to captures without bounds: a garden, a street, a floor to the horizon), so
    #: the field holds content at any distance: 'auto' (a capture of cameras around
    #: something whose box drnerf had to guess, opaque at every pixel and not on a plain
    #: backdrop: a real 360 capture), 'on' or 'off'. Occupancy-grid fields only; excludes
    #: NDC and the environment map (the contracted shell holds the background).
    contract: str = "auto"
    #: Weight of the depth loss: the mean over training rays of ((D - z) / z)², D the ray's
    #: rendered depth, z the dataset's own (the EXR depth ``drnerf dataset`` writes beside
    #: each image), over the rays where both are known. 0: off.
    depth_loss: float = 0.0
    #: The scene box ``[[x0, y0, z0], [x1, y1, z1]]`` to train in (and to contract about),
    #: in place of the dataset's own or guessed box; None: the dataset's.
    box: tuple | None = None
    #: Rays rendered per backward pass: a step of more rays renders them in chunks of this
    #: many and adds up the chunks' gradients, each chunk's loss weighted by its share of
    #: the batch (:meth:`Trainer.train_step`), so its memory is that of one chunk. The
    #: gradient is the whole batch's; a mean over some of the rays only (the depth loss's)
    #: is taken per chunk. Each chunk draws its own sample jitter. None:
    #: DEFAULT_CHUNK_RAYS of the field (the whole batch where it names none); 0: the whole
    #: batch at once. Samplers with a sample budget (the occupancy grid's) always render
    #: the whole batch.
    chunk_rays: int | None = None
    #: Colours above 1 (``--hdr``, linear data with highlights): the field's colour through
    #: exp instead of a sigmoid, and the colour loss relative to the radiance,
    #: mean ((pred - target) / (detach(pred) + HDR_LOSS_EPS))² (:func:`relative_mse_loss`,
    #: after RawNeRF), which keeps a few bright pixels from outweighing the rest.
    hdr: bool = False

    def __post_init__(self):
        default_adam = DEFAULT_ADAM.get(self.field, (1e-3, (0.9, 0.999), 1e-8))
        if self.betas is None:
            object.__setattr__(self, "betas", default_adam[1])
        if self.eps is None:
            object.__setattr__(self, "eps", default_adam[2])
        if self.bg is None:
            object.__setattr__(self, "bg", DEFAULT_BG.get(self.field, "white"))
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        checks = [
            (self.iters >= 1, "iters must be >= 1"),
            (0 <= self.seed < 2 ** 32, f"seed must be in [0, 2^32), got {self.seed}"),
            (self.batch_rays >= 1, "batch-rays must be >= 1"),
            (self.lr is None or (math.isfinite(self.lr) and self.lr > 0), "lr must be > 0"),
            (0 < self.lr_final <= 1, "lr_final must be in (0, 1]"),
            (self.lr_decay_steps >= 0, "lr_decay_steps must be >= 0"),
            (self.lr_warmup >= 0, "lr_warmup must be >= 0"),
            (math.isfinite(self.mlp_l2) and self.mlp_l2 >= 0, "mlp_l2 must be >= 0"),
            (math.isfinite(self.distortion) and self.distortion >= 0,
             "distortion must be >= 0"),
            (math.isfinite(self.depth_loss) and self.depth_loss >= 0,
             "depth-loss must be >= 0"),
            (self.precrop_iters >= 0, "precrop_iters must be >= 0"),
            (0 <= self.error_rays <= 1, "error_rays must be in [0, 1]"),
            (1 <= self.supersample <= 8, "supersample must be 1..8"),
            (self.chunk_rays is None or self.chunk_rays >= 0, "chunk-rays must be >= 0"),
            (not self.hdr or self.colorspace == "linear",
             "--hdr learns linear radiance above 1: it needs --colorspace linear (a drnerf "
             "dataset's EXRs)"),
            (len(self.betas) == 2 and all(0 <= b < 1 for b in self.betas),
             "betas must be two numbers in [0, 1)"),
            (math.isfinite(self.eps) and self.eps > 0, "eps must be > 0"),
            (0 < self.precrop_frac <= 1, "precrop_frac must be in (0, 1]"),
            (self.bg in ("white", "black", "random"), "bg must be white, black or random"),
            (self.downscale in (1, 2, 4, 8), "downscale must be 1, 2, 4 or 8"),
            (self.colorspace in ("srgb", "linear"), "colorspace must be srgb or linear"),
            (self.val_every >= 0 and self.ckpt_every >= 0, "val/ckpt intervals must be >= 0"),
            (self.val_views >= 1, "val_views must be >= 1"),
            (self.max_time is None or self.max_time > 0, "max-time must be > 0 seconds"),
            (self.pose_lr is None or (math.isfinite(self.pose_lr) and self.pose_lr > 0),
             "pose-lr must be > 0"),
            (0 < self.pose_lr_final <= 1, "pose-lr-final must be in (0, 1]"),
            (math.isfinite(self.pose_reg) and self.pose_reg >= 0, "pose-reg must be >= 0"),
            (self.pose_warmup >= 0, "pose-warmup must be >= 0"),
            (self.pose_c2f is None or self.pose_c2f >= 0, "pose-c2f must be >= 0"),
            (self.pose_pivot in ("auto", "camera", "scene"),
             "pose-pivot must be auto, camera or scene"),
            (self.environment in ("auto", "on", "off"), "environment must be auto, on or off"),
            (self.ndc in ("auto", "on", "off"), "ndc must be auto, on or off"),
            (self.contract in ("auto", "on", "off"), "contract must be auto, on or off"),
            (self.box is None or is_box(self.box), "box must be [[x0, y0, z0], [x1, y1, z1]] "
                                                    "with finite min < max"),
        ]
        check_config(checks, "train config")

    @property
    def learning_rate(self) -> float:
        return self.lr if self.lr is not None else DEFAULT_LR.get(self.field, 1e-3)

    @property
    def rays_per_pass(self) -> int:
        """Rays per backward pass (``chunk_rays`` resolved); 0: the whole batch."""
        if self.chunk_rays is not None:
            return int(self.chunk_rays)
        return DEFAULT_CHUNK_RAYS.get(self.field, 0)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """The config a run recorded (``checkpoint.json``'s ``train``); UserError for a value
        of the wrong kind (a file edited by hand)."""
        names = {f.name for f in dataclasses.fields(cls)}
        try:
            return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()
                          if k in names})
        except (TypeError, ValueError) as exc:
            raise UserError(f"the run's recorded training settings are damaged ({exc}): "
                            "train the run again") from None


#: The step count of a run bounded by ``--max-time`` alone (no ``--iters``).
TIME_ONLY_STEPS = 10 ** 9


def lr_at(config: TrainConfig, step: int, elapsed: float) -> float:
    """η = w_k η_0 γ^p with γ = ``lr_final``, the warm-up factor
    w_k = min(1, (step + 1) / lr_warmup) (1 without warm-up) and

    - p = step / lr_decay_steps when ``lr_decay_steps`` > 0 (a fixed horizon, as the paper's
      classic schedule; p may pass 1 in a longer run, the decay goes on);
    - else p = min(1, max(step / iters, elapsed / max_time)): the decay fitted to the run.

    Example: η_0 = 1e-3, γ = 0.1, iters = 100: step 50 → 3.16e-4; with lr_warmup = 10,
    step 4 → 0.5 · 1e-3 · 0.1^0.04 = 4.56e-4."""
    from drnerf.optim import exponential_decay

    warm = min(1.0, (step + 1) / config.lr_warmup) if config.lr_warmup else 1.0
    return warm * exponential_decay(config.learning_rate, config.lr_final,
                                    schedule_progress(config, step, elapsed))


def schedule_progress(config: TrainConfig, step: int, elapsed: float) -> float:
    """The p of :func:`lr_at`'s decay: step / lr_decay_steps with a fixed horizon, else the
    run's progress min(1, max(step / iters, elapsed / max_time))."""
    if config.lr_decay_steps:
        return step / config.lr_decay_steps
    p = step / config.iters
    if config.max_time:
        p = max(p, elapsed / config.max_time)
    return min(1.0, p)


def pose_lr_scale(config: TrainConfig, step: int, elapsed: float) -> float:
    """The pose learning rate's factor at a step: ``pose_lr_final`` ** p (p of
    :func:`schedule_progress`); the field's warm-up does not apply to the poses, which wait
    ``pose_warmup`` steps instead."""
    return config.pose_lr_final ** schedule_progress(config, step, elapsed)


#: The pose learning rate by capture: cameras around a scene, and cameras that all look one
#: way (a forward-facing capture). There each camera's few rays per step make a noisy pose
#: gradient, and Adam, which steps about its rate whatever the gradient's size, walked exact
#: poses of such a capture 0.5 degrees off at 5e-3 (with the field frozen at its converged
#: state too: 1.4 degrees within 50 steps, against 0.23 at 1e-3); the lower rate keeps them
#: and corrects noisy ones better. Cameras around a scene keep the larger rate, which they
#: need to correct 2 degrees in time (docs/benchmarks.md).
POSE_LR = {"around": 5e-3, "one way": 1e-3}


def pose_lr_for(config: TrainConfig, train_ds) -> float:
    """The initial pose learning rate of a ``--pose-refine`` run: ``--pose-lr`` if given,
    else :data:`POSE_LR` of the capture (:func:`cameras_look_one_way`)."""
    if config.pose_lr is not None:
        return config.pose_lr
    return POSE_LR["one way" if cameras_look_one_way(train_ds) else "around"]


def l2_penalty(params: dict, weight: float, skip=None):
    """λ Σ_k Σ_i w_ki² over the parameters ``params`` ({name: mi.TensorXf}) not named in
    ``skip`` (default: the hash table, :data:`drnerf.hashgrid.TABLE_KEY`) → mi.Float[1]
    (differentiable; its gradient is 2 λ w). Example: λ = 0.5, w = (1, 2), (3,) → 7."""
    import drjit as dr

    from drnerf.hashgrid import TABLE_KEY

    skip = (TABLE_KEY,) if skip is None else skip
    total = 0.0
    for name, v in params.items():
        if name not in skip:
            total = total + dr.sum(dr.square(v.array))
    return total * weight


class RaysPerStep:
    """Rays per step that keep the evaluated samples per step near ``target_samples``
    (instant-NGP's sample-count batching), for samplers that cull.

    After a step whose R rays evaluated N samples: s ← 0.7 s + 0.3 N / R (a running average
    of samples per ray, starting at the sampler's candidates per ray), and the next step takes
    R' = h · target / max(s, 1/4) rays, rounded up to :func:`drnerf.occupancy.bucket_size`
    (few kernel shapes) and at most 2^16. ``headroom`` h > 1 asks for more rays than the
    target needs on average, for a sampler that fills a fixed budget and drops the rays that
    do not fit (R then counts the rays that fit). ``samples_per_ray`` is its whole state.
    """

    def __init__(self, target_samples: int, samples_per_ray: float, headroom: float = 1.0):
        self.target_samples = int(target_samples)
        self.samples_per_ray = float(samples_per_ray)
        self.headroom = float(headroom)

    def next_rays(self, n_rays: int, n_evaluated: int) -> int:
        per_ray = max(n_evaluated, 1) / max(n_rays, 1)
        self.samples_per_ray = 0.7 * self.samples_per_ray + 0.3 * per_ray
        return self.first_rays()

    def first_rays(self) -> int:
        """h · target / max(s, 1/4) rays for the current running average s, on the bucket
        ladder, at most 2^16. Example: target 2^14, h = 1, s = 128 (nothing culled yet) → 256
        (the ladder's smallest, for 128)."""
        from drnerf.occupancy import bucket_size

        want = self.headroom * self.target_samples / max(self.samples_per_ray, 0.25)
        return int(min(bucket_size(int(want), 256), 1 << 16))


# --------------------------------------------------------------------------------------------
# Training data on the device
# --------------------------------------------------------------------------------------------

#: Checkpoint name of the per-pixel error map (runs with ``error_rays`` > 0).
ERROR_MAP_KEY = "batcher/error"


class RayBatcher:
    """All training pixels in one Dr.Jit array and the cameras, to draw random rays from.

    ``rgba``: ``mi.Vector4f`` of width n H W (straight alpha), index (c H + j) W + i.
    """

    def __init__(self, dataset):
        import drjit as dr
        import mitsuba as mi

        from drnerf.camera import CameraArrays

        n, H, W, _ = dataset.images.shape
        self.n, self.H, self.W = n, H, W
        flat = dataset.images.reshape(-1, 4).T
        self.rgba = mi.Vector4f(*[mi.Float(np.ascontiguousarray(flat[c])) for c in range(4)])
        #: The views' depth (``mi.Float`` of width n H W, 0 where unknown), or None.
        self.depth = None if getattr(dataset, "depth", None) is None else \
            mi.Float(np.ascontiguousarray(dataset.depth.reshape(-1), np.float32))
        self.cams = CameraArrays.from_numpy(dataset.c2w, dataset.intrinsics)
        #: ``[n, H, W]`` bool, the pixels rays are drawn from (the dataset's masks), or None
        #: for all of them.
        self.masks = getattr(dataset, "masks", None)
        self._kept = {}                 # crop window -> flat indices of the pixels kept
        #: Squared error of each pixel when last drawn (error-proportional rays), or None.
        self.error = None
        #: Flat pixel indices of the last :meth:`sample`'s rays.
        self.last_pixels = None
        dr.eval(self.rgba)

    def enable_error_map(self, values=None) -> None:
        """Start (or restore, ``values``) the per-pixel error map; unseen pixels count 1."""
        import drjit as dr
        import mitsuba as mi

        n = self.n * self.H * self.W
        if values is None and self.masks is not None:        # a masked pixel is never drawn
            values = self.masks.reshape(-1).astype(np.float32)
        self.error = dr.full(mi.Float, 1.0, n) if values is None else \
            mi.Float(np.asarray(values, np.float32).ravel())
        dr.eval(self.error)

    def kept_pixels(self, x0: int, y0: int, w: int, h: int):
        """``mi.UInt32`` flat indices (c H + j) W + i of the pixels the masks keep inside the
        crop window (all the kept pixels when the window keeps none)."""
        import mitsuba as mi

        key = (x0, y0, w, h)
        if key not in self._kept:
            inside = np.zeros_like(self.masks)
            inside[:, y0:y0 + h, x0:x0 + w] = self.masks[:, y0:y0 + h, x0:x0 + w]
            if not inside.any():
                inside = self.masks
            self._kept[key] = mi.UInt32(np.flatnonzero(inside.reshape(-1)).astype(np.uint32))
        return self._kept[key]

    def record_errors(self, errors, active=None, pixels=None) -> None:
        """Store each ray's squared error (``mi.Float[R]``, detached) at its pixel; a pixel
        drawn twice in the step keeps the larger error (a maximum, so the result does not
        depend on the order in which threads write). ``active`` (``mi.Bool[R]``): only the
        rays where it is True (the others were not rendered). ``pixels``: the rays' pixel
        indices (default: the last batch's, :attr:`last_pixels`)."""
        import drjit as dr

        if self.error is not None:
            on = True if active is None else active
            pixels = self.last_pixels if pixels is None else pixels
            dr.scatter(self.error, 0.0, pixels, on)
            # evaluated before the maximum: Dr.Jit 1.5 on LLVM expands a scatter_reduce into
            # per-thread copies of the target taken before a pending scatter to it runs,
            # which undid the reset
            dr.eval(self.error)
            dr.scatter_reduce(dr.ReduceOp.Max, self.error, dr.detach(errors), pixels, on)

    def crop_window(self, frac: float) -> tuple:
        """The central crop ``(x0, y0, w, h)`` in pixels covering ``frac`` of the width and
        height (at least one pixel; the whole image for frac = 1)."""
        w = max(1, min(self.W, int(round(self.W * frac))))
        h = max(1, min(self.H, int(round(self.H * frac))))
        return (self.W - w) // 2, (self.H - h) // 2, w, h

    def sample(self, key: int, n_rays: int, bg: str, crop: float = 1.0, jitter: bool = False,
               cams=None, error_rays: float = 0.0, supersample: int = 1):
        """R random rays: ``(o mi.Point3f[R], d mi.Vector3f[R], target mi.Color3f[R],
        bg mi.Color3f[R or 1])``, the target composited over bg. ``crop`` < 1: pixels only from
        the central :meth:`crop_window` of each image (uniform over those pixels). ``jitter``:
        through (i + u, j + v), u, v uniform in [0, 1), instead of the centre (i + ½, j + ½).
        ``cams``: cameras to use instead of the dataset's (e.g. pose-corrected ones, under AD).
        ``error_rays``: that fraction of the pixels drawn in proportion to the error map
        (:meth:`enable_error_map`), spread evenly through the batch (f = ½: every second).
        ``supersample`` s > 1: R pixels, s² rays each (o, d and a random bg have width R s²,
        ray k s² + m belongs to pixel k; the target has width R); the pixel's prediction is
        the mean of its rays (:func:`pixel_means`)."""
        import drjit as dr
        import mitsuba as mi

        from drnerf.camera import rays_for_pixels, subpixel_positions
        from drnerf.rng import uniform, uniform_index

        x0, y0, w, h = self.crop_window(crop)
        if self.masks is None:
            r = uniform_index(key, n_rays, 10, self.n * w * h)   # flat index into the n crops
        else:                   # one of the pixels the masks keep (in the crop), uniformly
            kept = self.kept_pixels(x0, y0, w, h)
            r = dr.gather(mi.UInt32, kept, uniform_index(key, n_rays, 10, dr.width(kept)))
            x0, y0, w, h = 0, 0, self.W, self.H               # r indexes the whole images
        if error_rays > 0 and crop >= 1.0 and self.error is not None:
            dist = mi.DiscreteDistribution(self.error)
            by_error = dist.sample(uniform(key, n_rays, 16))
            # ray k comes from the map when ⌊(k + 1) f⌋ > ⌊k f⌋: spread evenly over the
            # batch, so a sample budget that drops the last rays drops both kinds alike
            kf = mi.Float(dr.arange(mi.UInt32, n_rays)) * float(error_rays)
            r = dr.select(dr.floor(kf + float(error_rays)) > dr.floor(kf), by_error, r)
        cam = r // (w * h)
        rest = r - cam * (w * h)
        i, j = rest % w + x0, rest // w + y0
        q = (cam * self.H + j) * self.W + i                   # = r for the whole image
        self.last_pixels = q
        c = dr.gather(mi.Vector4f, self.rgba, q)
        if bg == "random":
            b = mi.Color3f(uniform(key, n_rays, 11), uniform(key, n_rays, 12),
                           uniform(key, n_rays, 13))
        else:
            b = mi.Color3f(1.0 if bg == "white" else 0.0)
        a = c.w
        target = mi.Color3f(c.x, c.y, c.z) * a + b * (1.0 - a)
        s = int(supersample)
        n_sub, sub = n_rays, 0            # one ray per pixel: its only sub-pixel, the pixel
        if s > 1:       # s x s rays per pixel: sub-pixel (a, b) of pixel k is ray k s² + b s + a
            n_sub = n_rays * s * s
            k = dr.arange(mi.UInt32, n_sub)
            pix, sub = k // (s * s), k % (s * s)
            cam, i, j = (dr.gather(mi.UInt32, v, pix) for v in (cam, i, j))
            if bg == "random":
                b = dr.gather(mi.Color3f, b, pix)
        px, py = subpixel_positions(i, j, sub, s, uniform(key, n_sub, 14) if jitter else 0.5,
                                    uniform(key, n_sub, 15) if jitter else 0.5)
        o, d = rays_for_pixels(self.cams if cams is None else cams, cam, px, py)
        return o, d, target, b


def pixel_means(rgb, s: int):
    """Mean of each pixel's s² consecutive rays: ``mi.Color3f[R s²]`` → ``mi.Color3f[R]``
    (or ``mi.Float``; differentiable; s = 1 returns ``rgb``)."""
    import drjit as dr
    import mitsuba as mi

    if s == 1:
        return rgb
    n = dr.width(rgb) // (s * s)
    first = dr.arange(mi.UInt32, n) * (s * s)
    total = dr.gather(type(rgb), rgb, first)
    for m in range(1, s * s):
        total = total + dr.gather(type(rgb), rgb, first + m)
    return total * (1.0 / (s * s))


def mse_loss(pred, target, mask=None):
    """mean over rays and channels of (pred - target)²; pred, target ``mi.Color3f[R]`` →
    mi.Float[1]. ``mask`` (``mi.Bool[R]``): the mean over the rays where it is True only (0
    when there are none)."""
    import drjit as dr

    return masked_mean(dr.squared_norm(pred - target), mask) * (1.0 / 3.0)


#: ε of :func:`relative_mse_loss`: errors on radiance well below it weigh as absolute ones.
HDR_LOSS_EPS = 0.05


def relative_mse_loss(pred, target, mask=None):
    """mean over rays and channels of ((pred - target) / (detach(pred) + HDR_LOSS_EPS))²: the
    colour loss of ``--hdr`` (RawNeRF's weighting: its gradient is that of the squared error
    of a log-like tone curve, so a highlight of 40 weighs about as much as a pixel of 0.4);
    pred, target ``mi.Color3f[R]`` → mi.Float[1], ``mask`` as :func:`mse_loss`."""
    import drjit as dr

    w = dr.rcp(dr.detach(pred) + HDR_LOSS_EPS)
    return masked_mean(dr.squared_norm((pred - target) * w), mask) * (1.0 / 3.0)


def masked_mean(values, mask=None):
    """Mean of ``values`` (``mi.Float[R]``) over the rays where ``mask`` (``mi.Bool[R]``, or
    None: all) is True, as mi.Float[1]; 0 when there are none."""
    import drjit as dr
    import mitsuba as mi

    if mask is None:
        return dr.mean(values)
    n = dr.maximum(mi.Float(dr.count(mask)), 1.0)
    return dr.sum(dr.select(mask, values, 0.0)) / n


def depth_loss(depth, target, mask=None):
    """mean of ((D - z) / z)² over the rays with a rendered depth D > 0 (``depth``; 0 where
    the ray's opacity is too small to have one, :func:`drnerf.render.normalized_depth`), a
    known depth z > 0 (``target``) and, when given, ``mask``; all ``mi.Float[R]`` (mask
    ``mi.Bool[R]``) → mi.Float[1], 0 when no ray qualifies. Relative, so its weight means
    the same in any unit of length. Example: D = (3, 2, 5), z = (2, 2, 0) gives
    (0.25 + 0) / 2 = 0.125 (the third ray has no known depth)."""
    import drjit as dr

    known = (target > 0) & (depth > 0)
    if mask is not None:
        known &= mask
    z = dr.select(known, target, 1.0)
    return masked_mean(dr.square((depth - z) / z), known)


def pixel_mask(ray_mask, s: int):
    """Pixels all of whose s x s rays are in ``ray_mask`` (``mi.Bool[R s²]``, ray k s² + m of
    pixel k; a prefix of the rays when it comes from a sample budget) → ``mi.Bool[R]``."""
    import drjit as dr
    import mitsuba as mi

    if s == 1:
        return ray_mask
    return dr.block_sum(mi.UInt32(ray_mask), s * s) == s * s


# --------------------------------------------------------------------------------------------
# The trainer
# --------------------------------------------------------------------------------------------

class Trainer:
    """Trains a :class:`drnerf.model.Model`: Adam, training rays, validation, the run folder.

    Build with :func:`build_trainer` (new run or ``resume=True``); call :meth:`run`.

    Args:
        model: the model to train (its field's parameters go to Adam).
        config: the run's :class:`TrainConfig`.
        data: :class:`TrainingData` (training and validation views, dataset path).
        run_dir: the run folder (exists).
        opt: the optimizer over ``model.field.params`` (default: a fresh Adam of ``config``).
        step, state: the step and :class:`drnerf.checkpoint.TrainState` to start from (a
            resume: :func:`build_trainer` restores both and Adam's moments).
    """

    def __init__(self, model, config: TrainConfig, data: "TrainingData", run_dir: Path,
                 opt=None, step: int = 0, state=None, progress: bool = True, poses=None):
        from drnerf.checkpoint import TrainState
        from drnerf.optim import make_adam

        state = state or TrainState()
        self.model, self.config, self.data = model, config, data
        self.run_dir = Path(run_dir)
        self.step, self.elapsed = int(step), float(state.elapsed_s)
        self.batcher = RayBatcher(data.train)
        if config.error_rays:
            self.batcher.enable_error_map()
        self.opt = opt if opt is not None else make_adam(
            model.params, config.learning_rate, config.betas, config.eps)
        resumed = step > 0
        target = getattr(model.sampler, "target_samples", None)
        # a sampler that fills a fixed budget drops the rays that do not fit: ask for 5 %
        # more than the average needs, so that a step's budget is rarely left unfilled
        fills = getattr(getattr(model.sampler, "config", None), "fill_budget", False)
        self.rays_per_step = None if target is None else RaysPerStep(
            target, state.samples_per_ray or model.sampler.samples_per_ray,
            1.05 if fills else 1.0)
        # a sampler that adapts the rays starts at its target (at most batch_rays), so the
        # first steps' batches have the size of the later ones (one set of kernel shapes)
        first = config.batch_rays if self.rays_per_step is None else min(
            config.batch_rays, self.rays_per_step.first_rays())
        self.n_rays = int(state.n_rays or first)
        self.poses = poses        # drnerf.poses.PoseCorrections or None
        self.progress = progress
        self.last_ckpt_step = step if resumed else None
        self._data_views = None        # the training views' fingerprint, made at the first save
        self._stop = None
        #: Optional observer called between steps: ``on_step(step, model, stats)`` after each
        #: step and ``on_validation(step, val_psnr)`` (e.g. drnerf.viewer.training.TrainingViewer).
        self.viewer = None
        #: The run folder's lock (:func:`drnerf.checkpoint.lock_run`) when it holds one.
        self.lock = None
        self.history = [h for h in _read_metrics(self.run_dir / "metrics.jsonl")
                        if h.get("step", 0) <= self.step]
        if resumed:  # forget validations after the checkpoint
            (self.run_dir / "metrics.jsonl").write_text(
                "".join(json.dumps(h) + "\n" for h in self.history))

    @property
    def field(self):
        return self.model.field

    # ------------------------------------------------------------------ one step
    def train_step(self) -> dict:
        """One optimizer step; returns {'loss', 'psnr', 'rays'} (Python floats / int) and, from
        samplers that count them, 'evaluated' (samples) and 'buckets' (padded batch sizes).
        Adds its wall time to :attr:`elapsed` (the clock of ``--max-time`` and its schedule)."""
        import drjit as dr

        from drnerf.metrics import psnr_from_mse
        from drnerf.rng import step_key, sub_key

        t0 = time.perf_counter()
        cfg = self.config
        key = step_key(cfg.seed, self.step)
        self.opt.set_learning_rate(lr_at(cfg, self.step, self.elapsed))
        self.model.load_params(self.opt)
        crop = cfg.precrop_frac if self.step < cfg.precrop_iters else 1.0
        if self.poses is not None and self.poses.c2f_steps:
            set_level_weights(self.model.field, self.step, self.poses.c2f_steps)
        kw = {} if self.poses is None else {"cams": self.poses.cameras(self.batcher.cams)}
        ss = cfg.supersample
        pixels = max(1, self.n_rays // (ss * ss))
        o, d, target, b = self.batcher.sample(key, pixels, cfg.bg, crop,
                                              jitter=cfg.pixel_jitter,
                                              error_rays=cfg.error_rays, supersample=ss, **kw)
        parts = self._ray_parts(pixels)
        loss = loss_fine = 0.0
        n_used, info = None, {}
        for k, (lo, hi) in enumerate(parts):
            last = k == len(parts) - 1
            if len(parts) == 1:
                rays = (o, d, target, b, self.batcher.last_pixels, key)
            else:
                rays = self._chunk(o, d, target, b, lo, hi, ss, sub_key(key, k))
            # a chunk's rays weigh in with their share of the batch
            part, part_fine, out, used = self._loss(*rays, first=k == 0,
                                                    weight=(hi - lo) / pixels)
            if dr.grad_enabled(part):  # else no ray of this step met the field: no gradient
                # the chunks share the parameters (and, refining poses, the cameras' graph):
                # keep the graph's edges until the last chunk has gone through it
                dr.backward(part, flags=dr.ADFlag.Default if last else
                            dr.ADFlag.ClearInterior | dr.ADFlag.ClearInput)
            loss = loss + dr.detach(part)
            loss_fine = loss_fine + dr.detach(part_fine)
            if used is not None:
                n_used = dr.count(used)
            info = {name: out[name] for name in ("n_evaluated", "buckets") if name in out}
            del part, part_fine, out, used, rays     # free this chunk's graph before the next
        value, fine = float(loss.numpy()[0]), float(loss_fine.numpy()[0])
        if not math.isfinite(value):
            self.elapsed += time.perf_counter() - t0
            return {"loss": value, "psnr": float("nan"), "rays": self.n_rays}
        self.opt.step()
        if self.poses is not None:
            self.poses.step(self.step, pose_lr_scale(cfg, self.step, self.elapsed))
        rays = pixels * ss * ss
        rays_used = rays if n_used is None else int(n_used[0]) * ss * ss
        self.step += 1
        self.model.load_params(self.opt)
        self.model.update(self.step)
        if self.rays_per_step is not None and "n_evaluated" in info:
            self.n_rays = self.rays_per_step.next_rays(rays_used, info["n_evaluated"])
        self.elapsed += time.perf_counter() - t0
        stats = {"loss": value, "psnr": psnr_from_mse(max(fine, 1e-12)), "rays": rays,
                 "rays_used": rays_used}
        stats.update({k: info[k] for k in ("buckets",) if k in info})
        if "n_evaluated" in info:
            stats["evaluated"] = info["n_evaluated"]
        return stats

    def _ray_parts(self, pixels: int) -> list:
        """The [lo, hi) pixel ranges of a step's backward passes (one, or chunks of
        ``config.rays_per_pass`` rays)."""
        rays = self.config.rays_per_pass
        chunk = max(rays // self.config.supersample ** 2, 1)         # pixels per pass
        if rays <= 0 or self.rays_per_step is not None or pixels <= chunk:
            return [(0, pixels)]
        return [(lo, min(lo + chunk, pixels)) for lo in range(0, pixels, chunk)]

    def _chunk(self, o, d, target, b, lo: int, hi: int, ss: int, key: int) -> tuple:
        """Pixels [lo, hi) of a step's batch: their rays (ss² each), targets, backgrounds,
        batcher pixel indices, and the chunk's own random key."""
        import drjit as dr
        import mitsuba as mi

        pix = dr.arange(mi.UInt32, lo, hi)
        ray = dr.arange(mi.UInt32, lo * ss * ss, hi * ss * ss)
        pick = lambda v, idx: v if dr.width(v) == 1 else dr.gather(type(v), v, idx)  # noqa: E731
        return (pick(o, ray), pick(d, ray), pick(target, pix), pick(b, ray),
                pick(self.batcher.last_pixels, pix), key)

    def _loss(self, o, d, target, b, pixels, key: int, first: bool = True,
              weight: float = 1.0) -> tuple:
        """(loss, fine loss, the model's output, the pixels in the loss or None) of the rays
        o, d with targets ``target`` over ``b``, their terms times ``weight`` (a chunk's
        share of the batch); ``pixels``: their batcher indices (depth, error map).
        ``first``: also the step's terms that belong to no ray (the pose penalty, the L2
        penalty), which a chunked step adds once."""
        import drjit as dr

        cfg, ss = self.config, self.config.supersample
        out = self.model.render_rays(o, d, key, b, step=self.step,
                                     distortion=bool(cfg.distortion))
        pred = pixel_means(out["rgb"], ss)
        # a sampler with a sample budget renders only the rays that fit it (a prefix)
        used = pixel_mask(out["ray_mask"], ss) if "ray_mask" in out else None
        colour_loss = relative_mse_loss if cfg.hdr else mse_loss
        loss_fine = colour_loss(pred, target, used)
        if cfg.error_rays:
            self.batcher.record_errors(dr.squared_norm(dr.detach(pred) - target), used,
                                       pixels=pixels)
        loss = loss_fine + colour_loss(pixel_means(out["rgb_coarse"], ss), target, used) \
            if "rgb_coarse" in out else loss_fine
        if cfg.hdr:         # the step's PSNR is of the squared error, whatever the loss
            loss_fine = mse_loss(dr.detach(pred), target, used)
        if cfg.distortion:
            loss = loss + cfg.distortion * masked_mean(out["distortion"], out.get("ray_mask"))
        if cfg.depth_loss and self.batcher.depth is not None:
            rendered = pixel_mask(out["depth"] > 0, ss)      # every ray of the pixel
            loss = loss + cfg.depth_loss * depth_loss(
                pixel_means(out["depth"], ss),
                dr.gather(type(self.batcher.depth), self.batcher.depth, pixels),
                rendered if used is None else rendered & used)
        if weight != 1.0:
            loss, loss_fine = loss * weight, loss_fine * weight
        if self.poses is not None and first:
            loss = loss + self.poses.penalty()
        if cfg.mlp_l2 and first:
            loss = loss + l2_penalty(self.model.field.params, cfg.mlp_l2)
        return loss, loss_fine, out, used

    # ------------------------------------------------------------------ validation
    def validate(self) -> float:
        """Mean PSNR (dB) over the validation views, rendered on the evaluation background."""
        from drnerf.metrics import psnr_clipped

        self.model.load_params(self.opt)
        ds = self.data.val
        gt = ds.composited(self.model.bg)
        model = self.model.replace()
        model.frame = self.field_frame()       # the validation poses are the dataset's
        masks = [None] * len(ds) if ds.masks is None else ds.masks
        return float(np.mean([psnr_clipped(model.render_camera(
            ds.c2w[i], ds.intrinsics[i], bg="model")["rgb"], gt[i], masks[i])
            for i in range(len(ds))]))

    def field_frame(self):
        """With ``--pose-refine``: the :class:`drnerf.poses.Similarity` from the dataset's
        frame to the field's now (:func:`drnerf.poses.field_frame` of the given and the
        refined training poses); None otherwise."""
        if self.poses is None:
            return None
        from drnerf.poses import field_frame

        c2w = self.data.train.c2w
        return field_frame(c2w, self.poses.refined(c2w))

    # ------------------------------------------------------------------ checkpoints
    def train_state(self):
        """The :class:`drnerf.checkpoint.TrainState` of now."""
        from drnerf.checkpoint import TrainState

        return TrainState(self.elapsed, self.n_rays, None if self.rays_per_step is None
                          else self.rays_per_step.samples_per_ray)

    def record(self):
        """The :class:`drnerf.checkpoint.RunRecord` of the run at this step."""
        from drnerf.checkpoint import RunRecord

        m, ds = self.model, self.data.train
        return RunRecord(step=self.step, field=dataclasses.asdict(m.field.config),
                         sampler=m.sampler.to_dict(), bounds=m.bounds, bg=m.bg,
                         colorspace=m.colorspace, data=str(Path(self.data.path).resolve()),
                         downscale=self.config.downscale, image_size=(ds.width, ds.height),
                         train=dataclasses.asdict(self.config), train_state=self.train_state(),
                         frame=None if self.poses is None else self.field_frame().to_dict(),
                         environment=None if m.environment is None
                         else m.environment.to_dict(),
                         warp=None if m.warp is None else m.warp.to_dict(),
                         data_frame=None if ds.world_from_file is None
                         else np.asarray(ds.world_from_file).tolist(),
                         data_views=self._views_fingerprint())

    def _views_fingerprint(self) -> dict:
        """The training views' :func:`drnerf.checkpoint.views_fingerprint`, computed once (they
        do not change during a run; the scene is read from the dataset's ``dataset.json``)."""
        from drnerf.checkpoint import views_fingerprint

        if self._data_views is None:
            ds = self.data.train
            self._data_views = views_fingerprint(ds.names, ds.c2w,
                                                 dataset_scene(self.data.path))
        return self._data_views

    def state_arrays(self) -> dict:
        """Model and optimizer arrays, named as in the checkpoint (with ``--pose-refine``
        also the pose corrections and their Adam moments, ``poses/...``)."""
        from drnerf.optim import adam_state_arrays

        self.model.load_params(self.opt)
        arrays = self.model.state_arrays()
        arrays.update({f"opt/{k}": v for k, v in adam_state_arrays(self.opt).items()})
        if self.poses is not None:
            arrays.update({f"poses/{k}": v for k, v in self.poses.state_arrays().items()})
        if self.batcher.error is not None:
            arrays[ERROR_MAP_KEY] = np.asarray(self.batcher.error.numpy(), np.float32)
        return arrays

    def save(self) -> None:
        from drnerf.checkpoint import save_checkpoint

        if self.poses is not None:      # the refined poses in the dataset's frame
            from drnerf.poses import write_refined_transforms
            write_refined_transforms(self.data.train, self.run_dir / "transforms_train_refined.json",
                                     self.field_frame().inverse().poses(
                                         self.poses.refined(self.data.train.c2w)))
        save_checkpoint(self.run_dir, self.record(), self.state_arrays())
        self.last_ckpt_step = self.step

    # ------------------------------------------------------------------ the loop
    def log(self, msg: str) -> None:
        """Print a line (above the progress bar) and append it to ``RUN/train.log``."""
        from tqdm import tqdm

        tqdm.write(msg)
        sys.stdout.flush()
        with open(self.run_dir / "train.log", "a") as f:
            f.write(msg + "\n")

    def run(self, max_steps: int | None = None) -> dict:
        """Train until ``iters`` steps (or ``max_time``), validating and checkpointing.

        ``max_steps``: pause (checkpoint, status 'paused') once the step count reaches it.
        Returns {'status': 'done' | 'interrupted' | 'paused', 'step', 'val_psnr', 'elapsed_s'}.
        Ctrl-C / SIGTERM: finish the current step, write a checkpoint, return 'interrupted'.
        """
        cfg, log = self.config, self.log
        old = _install_stop_handlers(self)
        until = (f"for {cfg.max_time:g} s" if cfg.max_time and cfg.iters >= TIME_ONLY_STEPS
                 else f"to {cfg.iters}" + (f" or {cfg.max_time:g} s" if cfg.max_time else ""))
        log(f"training {cfg.field} from step {self.step} {until}"
            + (f", {self.n_rays} rays/step" if self.rays_per_step is None else
               f", rays per step fitted to {self.rays_per_step.target_samples} samples "
               f"({self.n_rays} in the first)")
            + f", lr {cfg.learning_rate:g}, bg {cfg.bg}"
            + (", refining the training poses" if self.poses is not None else ""))
        if self.step < cfg.precrop_iters:
            log(f"precrop: steps {self.step}..{cfg.precrop_iters - 1} draw rays from the central "
                f"{100 * cfg.precrop_frac:g}% of each image (--precrop-iters 0 turns it off)")
        bar = _progress_bar(self.progress, self.step, cfg, self.elapsed)
        val_psnr, stats = None, {}
        try:
            while self._continue() and (max_steps is None or self.step < max_steps):
                t0 = time.perf_counter()
                stats = self.train_step()
                dt = time.perf_counter() - t0
                if not math.isfinite(stats["loss"]):
                    self._diverged(log)
                _update_bar(bar, stats, dt, self.step, self.elapsed)
                if self.viewer is not None:     # a viewer shows the dataset's frame
                    self.viewer.on_step(self.step, self.model, stats,
                                        self.field_frame if self.poses is not None else None)
                if cfg.val_every and self.step % cfg.val_every == 0 and self._continue():
                    val_psnr = self._record(stats, log)
                if cfg.ckpt_every and self.step % cfg.ckpt_every == 0:
                    self.save()
            if self._continue() and not self._stop:          # max_steps reached
                self.save()
                return {"status": "paused", "step": self.step, "val_psnr": val_psnr,
                        "elapsed_s": self.elapsed}
            if self._stop:
                self.save()
                log(f"stopped by {self._stop} at step {self.step}; checkpoint written to "
                    f"{self.run_dir} (continue with --resume)")
                return {"status": "interrupted", "step": self.step, "val_psnr": val_psnr,
                        "elapsed_s": self.elapsed, "signal": self._stop}
            if not self.history or self.history[-1]["step"] != self.step:
                val_psnr = self._record(stats, log)
            else:
                val_psnr = self.history[-1]["val_psnr"]
            self.save()
            return {"status": "done", "step": self.step, "val_psnr": val_psnr,
                    "elapsed_s": self.elapsed}
        finally:
            if bar is not None:
                bar.close()
            _restore_handlers(old)

    def _continue(self) -> bool:
        if self._stop:
            return False
        if self.config.max_time and self.elapsed >= self.config.max_time:
            return False
        return self.step < self.config.iters

    def _diverged(self, log) -> None:
        """The loss found NaN here is the one of the weights after ``self.step`` updates, so
        a checkpoint of that step holds the weights that diverged; one of an earlier step is
        good (its weights gave the finite loss of the step after it)."""
        if self.last_ckpt_step is None:
            where = "no checkpoint was written"
        elif self.last_ckpt_step >= self.step:
            where = (f"the checkpoint in {self.run_dir} (step {self.last_ckpt_step}) holds the "
                     "weights that diverged, so resuming it diverges too")
        else:
            where = (f"the last good checkpoint (step {self.last_ckpt_step}) is kept in "
                     f"{self.run_dir}")
        msg = (f"training diverged: the loss became NaN/inf at step {self.step}; {where}; "
               "try a lower --lr")
        log(msg)
        raise TrainingDiverged(msg)

    def _record(self, stats: dict, log) -> float:
        val = self.validate()
        entry = {"step": self.step, "time_s": round(self.elapsed, 3),
                 "loss": stats.get("loss"), "train_psnr": stats.get("psnr"), "val_psnr": val,
                 "val_views": len(self.data.val), "lr": lr_at(self.config, self.step, self.elapsed)}
        self.history.append(entry)
        _append_jsonl(self.run_dir / "metrics.jsonl", entry)
        plot_psnr(self.history, self.run_dir / "psnr.png")
        if self.viewer is not None:
            self.viewer.on_validation(self.step, val)
        log(f"step {self.step}: val PSNR {val:.2f} dB ({self.data.val_note}), "
            f"{self.elapsed:.1f} s training")
        return val


# --------------------------------------------------------------------------------------------
# Helpers: logs, plots, signals, progress bar
# --------------------------------------------------------------------------------------------

def _append_jsonl(path: Path, entry: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(entry) + "\n")


def _read_metrics(path: Path) -> list:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def plot_psnr(history: list, path: Path) -> None:
    """Validation PSNR against step (and seconds) → PNG, written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from drnerf.io import atomic_output

    steps = [h["step"] for h in history]
    vals = [h["val_psnr"] for h in history]
    fig, ax = plt.subplots(figsize=(5, 3.2), dpi=100)
    ax.plot(steps, vals, "o-")
    ax.set_xlabel("step")
    ax.set_ylabel("validation PSNR (dB)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def _install_stop_handlers(trainer: Trainer):
    """Ctrl-C / SIGTERM ask the trainer to stop after its step (checkpoint written); a second
    Ctrl-C while it finishes (a long validation, say) stops at once, as Python's own would,
    losing the steps since the last checkpoint."""
    def handler(signum, _frame):
        name = signal.Signals(signum).name
        if trainer._stop == "SIGINT" and name == "SIGINT":
            raise KeyboardInterrupt
        trainer._stop = name

    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            old[sig] = signal.signal(sig, handler)
        except ValueError:  # not the main thread
            pass
    return old


def _restore_handlers(old: dict) -> None:
    for sig, h in old.items():
        signal.signal(sig, h)


def _progress_bar(enabled: bool, start: int, cfg: TrainConfig, elapsed: float = 0.0):
    """A tqdm bar: over steps (``start``/iters), or with ``max_time`` over the training clock,
    "elapsed/total s" with the time left, the step count shown after it. None when not
    ``enabled`` or standard error is not a terminal (:func:`drnerf.io.show_progress`)."""
    from drnerf.io import show_progress

    if not show_progress(enabled):
        return None
    from tqdm import tqdm

    if cfg.max_time:
        return tqdm(total=cfg.max_time, initial=min(elapsed, cfg.max_time), unit="s",
                    dynamic_ncols=True,
                    bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s [{remaining} left{postfix}]")
    return tqdm(total=cfg.iters, initial=start, unit="step", dynamic_ncols=True)


def _update_bar(bar, stats: dict, dt: float, step: int = 0, elapsed: float = 0.0) -> None:
    """Advance the bar by one step (or to ``elapsed`` seconds on a --max-time bar)."""
    if bar is None:
        return
    timed = bar.unit == "s"
    bar.update(max(0.0, min(elapsed, bar.total) - bar.n) if timed else 1)
    bar.set_postfix(({"step": step} if timed else {}) | dict(
        loss=f"{stats['loss']:.4g}", psnr=f"{stats['psnr']:.2f}",
        rays_s=f"{stats['rays'] / max(dt, 1e-9):.0f}"))


# --------------------------------------------------------------------------------------------
# Building a trainer (new run or resume)
# --------------------------------------------------------------------------------------------

def load_val_split(data, config: TrainConfig):
    """Validation views: ``val`` if the dataset has it, else the first test views (the note
    says which). Returns (dataset with at most ``val_views`` views, note)."""
    from drnerf.loaders import has_split, load_dataset

    kw = dict(downscale=config.downscale, bg=config.bg, colorspace=config.colorspace)
    for split, note in (("val", "val split"), ("test", "no val split: validating on test views"),
                        ("train", "no val/test split: validating on training views")):
        if has_split(data, split):
            ds = load_dataset(data, split, **kw)
            ds.subset(config.val_views)
            return ds, f"{note}, {len(ds)} views"
    raise UserError(f"dataset '{data}' has no images to validate on")


@dataclass
class TrainingData:
    """The views a run trains and validates on: ``train`` and ``val``
    (:class:`drnerf.loaders.Dataset`), the dataset folder ``path`` and a note saying which
    views validate."""

    train: object
    val: object
    path: Path
    val_note: str


def load_training_data(data, config: TrainConfig) -> TrainingData:
    """The training split and the validation views of ``data`` for ``config``."""
    from drnerf.loaders import depth_views, load_dataset

    train = load_dataset(data, "train", downscale=config.downscale, bg=config.bg,
                         colorspace=config.colorspace)
    if config.depth_loss:
        train.depth, missing = depth_views(train, config.downscale)
        need = ("--depth-loss needs the depth of every training view, the channel Z of the "
                "EXR beside each image as 'drnerf dataset' writes it")
        if train.depth is None:
            raise UserError(f"{need}: '{data}' ({train.format} layout) has none; train "
                            "without --depth-loss")
        if missing:
            raise UserError(f"{need}: {len(missing)} of {len(train)} training views have none, "
                            f"e.g. {missing[0][1]}: render them again (drnerf dataset SCENE "
                            "--out DATA renders the views whose files are missing)")
    val, note = load_val_split(data, config)
    return TrainingData(train, val, Path(data), note)


def _drnerf_meta(data) -> dict | None:
    """A drnerf dataset's ``dataset.json`` (None for another folder or layout)."""
    from drnerf.loaders import drnerf_meta

    return drnerf_meta(Path(data)) if data is not None and Path(data).is_dir() else None


def _scene_key(meta) -> str | None:
    """The scene a drnerf dataset was rendered from, from its ``dataset.json`` ``meta``: the
    file's sha256 and the -D values; None without a record."""
    if not meta or not meta.get("scene_sha256"):
        return None
    return f"{meta['scene_sha256']} {json.dumps(meta.get('scene_params') or {}, sort_keys=True)}"


def dataset_scene(data) -> str | None:
    """The scene a drnerf dataset folder was rendered from (:func:`_scene_key`), or None."""
    return _scene_key(_drnerf_meta(data))


def highlights_note(ds) -> str | None:
    """A line when a linear dataset's colours exceed 1 (an emitter's or a highlight's
    radiance): the field's colour is a sigmoid, in [0, 1], so it learns them clipped."""
    if ds.colorspace != "linear":
        return None
    # premultiplied: the straight colour of a faint edge pixel is its radiance over alpha
    peak = (ds.images[..., :3] * ds.images[..., 3:4]).max(axis=-1)
    share = float(np.mean(peak > 1.0))
    if share == 0.0:
        return None
    return (f"note: {share:.2%} of the training pixels exceed 1 in linear values (up to "
            f"{float(peak.max()):.3g}); the field's colours lie in [0, 1], so it learns them "
            "clipped at 1, and a linear comparison with the dataset's EXRs scores that: "
            "--hdr learns colours above 1")


def check_run_folder(run_dir, data) -> None:
    """UserError (one line) when the run folder is the dataset folder, or one of its image
    folders: the run's files would be mixed into the dataset."""
    from drnerf.views import inside_dataset

    run_dir = Path(run_dir)
    same = run_dir.resolve() == Path(data).resolve()
    holder = None if same else inside_dataset(run_dir)
    if same:
        what = "is the dataset folder"
    elif holder is not None:
        what = f"holds images of the dataset '{holder}'"
    else:
        return
    raise UserError(f"--out '{run_dir}' {what}: the run's checkpoint and logs would be mixed "
                    "into it; give the run a folder of its own (e.g. --out runs/NAME)")


def build_trainer(data, run_dir, config: TrainConfig | None = None, resume: bool = False,
                  progress: bool = True, overrides: dict | None = None,
                  model=None, lock: bool = False) -> Trainer:
    """A :class:`Trainer` for a new run (``config``; ``model``: train this model instead of
    a fresh one of ``config.field``) or continuing ``run_dir`` (``resume``: the saved config,
    with ``overrides`` such as iters / max_time applied, and every piece of saved state; on
    the run's own dataset, or on ``data`` when the recorded folder is gone).
    ``lock``: hold the run folder for this process (:func:`drnerf.checkpoint.lock_run`)
    before anything in it is written, so a second training into it is refused."""
    from drnerf.checkpoint import load_checkpoint, lock_run, same_views, views_fingerprint
    from drnerf.config import eval_background
    from drnerf.io import write_json
    from drnerf.loaders import has_depth
    from drnerf.model import model_from_checkpoint, new_model
    from drnerf.optim import load_adam_state, make_adam

    run_dir = Path(run_dir)
    ckpt = None
    if resume:
        ckpt = load_checkpoint(run_dir)
        if not isinstance(ckpt.record.train, dict):
            raise UserError(f"checkpoint in '{run_dir}' has no training config; cannot resume")
        config = dataclasses.replace(TrainConfig.from_dict(ckpt.record.train),
                                     **(overrides or {}))
        done, spent = ckpt.record.step, float(ckpt.record.train_state.elapsed_s)
        if "iters" in (overrides or {}) and config.iters <= done:
            raise UserError(f"--iters {config.iters}: the run in '{run_dir}' is at step {done} "
                            "already (--iters counts from its start): give more steps")
        if (overrides or {}).get("max_time") is not None and config.max_time <= spent:
            raise UserError(f"--max-time {config.max_time:g}: the run in '{run_dir}' has "
                            f"trained {spent:.1f} s already (--max-time counts from its "
                            "start): give more seconds")
        data = resume_data(run_dir, ckpt.record.data, data)
    config = config or TrainConfig()
    if data is None:
        raise UserError("no dataset given")
    if config.hdr and ckpt is None:
        from drnerf.model import check_hdr_field

        check_hdr_field(config.field)
    check_run_folder(run_dir, data)
    td = load_training_data(data, config)
    msgs = [f"data: {len(td.train)} training views {td.train.width}x{td.train.height} "
            f"({td.train.format}, {td.train.colorspace}); validation: {td.val_note}"]
    from drnerf.loaders import FORWARD_WITHOUT_DEPTH

    # the note asking for a box is moot when one is given
    msgs += [n for n in td.train.notes if not (n == FORWARD_WITHOUT_DEPTH and config.box)]
    bright = None if config.hdr else highlights_note(td.train)
    if bright:
        msgs.append(bright)
    if config.hdr:
        msgs.append("hdr: colours through exp (no upper bound), the colour loss relative to "
                    "the radiance")
    if td.train.depth is not None:
        known = float(np.mean(td.train.depth > 0))
        msgs.append(f"depth loss: weight {config.depth_loss:g} on the dataset's depth "
                    f"({known:.0%} of the training pixels have one)")
    elif ckpt is None and has_depth(td.train):
        msgs.append("note: the dataset holds each view's depth (its EXRs); --depth-loss 0.1 "
                    "trains on it too, which rooms and plain walls need (README, Training)")
    if td.train.format == "blender" and (Path(data) / "transforms.json").is_file():
        msgs.append("note: the transforms_<split>.json files are read; the transforms.json "
                    "beside them is not")
    # before the run folder exists: a refused --ndc on leaves nothing behind
    if ckpt is None and config.contract == "on" and "on" in (config.ndc, config.environment):
        other = "--ndc on" if config.ndc == "on" else "--environment on (the contracted " \
            "shell holds the background)"
        raise UserError(f"--contract on and {other} exclude each other: give one")
    if ckpt is None and config.box is not None and config.ndc == "on":
        raise UserError("--box and --ndc on exclude each other (NDC has its own box): give one")
    # a box given by hand is trained in: NDC only when asked for
    warp, note = (None, None) if ckpt is not None or config.contract == "on" or \
        config.box is not None else ndc_warp_for(config, td.train)
    if ckpt is not None:
        size = ckpt.record.image_size
        if size is not None and tuple(size) != (td.train.width, td.train.height):
            raise UserError(f"'{data}' has {td.train.width}x{td.train.height} training views, "
                            f"the run in '{run_dir}' was trained on {size[0]}x{size[1]}: "
                            "resume it on its own dataset")
        views = ckpt.record.data_views
        if views is not None and not same_views(views, views_fingerprint(
                td.train.names, td.train.c2w, dataset_scene(data))):
            raise UserError(f"'{data}' is not the dataset the run in '{run_dir}' was trained "
                            f"on: its {len(td.train)} training views (names, poses, scene) "
                            f"differ from the run's {views.get('count')}; resume it on its "
                            "own dataset, or train a new run")
        model = model_from_checkpoint(ckpt)
        if hasattr(model.sampler, "grid") and not ckpt.arrays_with("sampler/"):
            raise UserError(f"checkpoint in '{run_dir}' has no occupancy grid (sampler/ "
                            "arrays): the run cannot resume as it was (the grid would start "
                            "all occupied); train a new run")
        model.frame = None            # training renders the cameras in the field's frame
        step, state, opt_state = ckpt.record.step, ckpt.record.train_state, \
            ckpt.arrays_with("opt/")
        msgs.append(f"resuming from step {step}")
        if ckpt.record.data and Path(data).resolve() != Path(ckpt.record.data).resolve():
            msgs.append(f"the run's dataset '{ckpt.record.data}' is gone: resuming on "
                        f"'{data}'")
    else:
        backdrop = backdrop_for(config, td.train)
        if backdrop is not None and config.bg == "random":
            config = dataclasses.replace(config, bg=backdrop)
            td.train.bg = td.val.bg = backdrop
            msgs.append(f"background: {backdrop} (every training pixel is opaque and the image "
                        f"borders are {backdrop}, as in images composited on it)")
        if note is not None:
            msgs.append(note)
        if model is None:
            bounds = td.train.scene_bounds() if warp is None else SceneBounds(
                aabb=warp.ndc_box(td.train.c2w, td.train.intrinsics))
            given = run_box(config, td.train)
            if warp is None and given is not None:
                bounds = SceneBounds(aabb=given)
                if td.train.world_from_file is not None:
                    msgs.append(f"--box (the dataset files' frame) is {_box_text(given)} in "
                                "the run's upright frame")
            box = None if warp is not None else contract_box(config, td.train, backdrop)
            if box is not None:
                bounds = SceneBounds(aabb=box, contract=True)
                guess = ("a forward-facing capture without depth, its box guessed ahead of "
                         "the cameras" if boxed_ahead(td.train) else
                         "a capture around a guessed box")
                why = "--contract on" if config.contract == "on" else (
                    f"{guess}, about --box" if config.box is not None
                    else guess if td.train.box_guessed
                    else "the dataset's box is many times the cube its cameras look at")
                msgs.append(f"space contracted about the box {_box_text(box)}: the field "
                            f"reaches infinity, no environment map ({why}"
                            + ("" if config.contract == "on" else
                               ", opaque everywhere; --contract off for a box and an "
                               "environment map") + ")")
            model = new_model(config.field, bounds, config.seed, eval_background(config.bg),
                              config.colorspace, hdr=config.hdr)
        env = None
        if warp is not None:
            model.warp = warp
        if (warp is None or config.environment == "on") and not model.bounds.contract:
            env = environment_for(config, td.train, backdrop)
        if env is not None:
            model.environment = env
            msgs.append(f"environment: a learned {env.config.width}x{env.config.height} "
                        "environment map behind the field, up "
                        f"({', '.join(f'{v:.3g}' for v in env.config.up)}) ("
                        + ("--environment on)" if config.environment == "on" else
                           "every training pixel is opaque; --environment off to "
                           "leave it out)"))
        if warp is None and not model.bounds.contract:
            msgs += views_meeting_box(td.train, model, data)
        step, state, opt_state = 0, None, None
    check_pose_refine(config, td.train, model.field)     # before the run folder exists
    run_dir.mkdir(parents=True, exist_ok=True)
    held = lock_run(run_dir) if lock else None       # before the first write into the run
    try:
        for tmp in run_dir.glob(".checkpoint.*.tmp*") if held is not None else ():
            tmp.unlink(missing_ok=True)           # a killed save's: the lock says no one's now
        if ckpt is None:     # a new run in a used folder: nothing of the old one stays
            from drnerf.checkpoint import JSON_NAME, NPZ_NAME, PREV_NPZ_NAME

            for name in (JSON_NAME, NPZ_NAME, PREV_NPZ_NAME, "metrics.jsonl", "train.log",
                         *(p.name for p in run_dir.glob("eval_*.json"))):
                (run_dir / name).unlink(missing_ok=True)
        write_json(run_dir / "config.json", {
            "train": dataclasses.asdict(config), "field": dataclasses.asdict(model.field.config),
            "sampler": model.sampler.to_dict(), "data": str(Path(data).resolve()),
            "scene": model.bounds.to_dict(), "validation": td.val_note})
        opt = make_adam(model.params, config.learning_rate, config.betas, config.eps)
        if ckpt is not None:          # a resume restores Adam's moments, or is refused
            load_adam_state(opt, opt_state)
        poses = pose_corrections_for(config, td.train,
                                     ckpt.arrays_with("poses/") if ckpt is not None else None,
                                     model.field)
        if poses is not None and ckpt is None:
            msgs += pose_refine_notes(td.train)
        trainer = Trainer(model, config, td, run_dir, opt, step, state, progress, poses)
    except BaseException:
        if held is not None:
            held.close()
        raise
    trainer.lock = held
    if ckpt is not None and config.error_rays and ERROR_MAP_KEY in ckpt.arrays:
        trainer.batcher.enable_error_map(ckpt.arrays[ERROR_MAP_KEY])
    for m in msgs:
        trainer.log(m)
    return trainer


#: Rays per side of the grid of pixels each training view casts in :func:`views_meeting_box`.
BOX_CHECK_GRID = 8


def views_meeting_box(ds, model, data) -> list:
    """Check, before training, that the training views see the scene box of ``model`` (its
    bounds' box, else its field's: a hash grid is 0 outside it; with near/far bounds, the
    part of each ray between them): a grid of ``BOX_CHECK_GRID``² rays per view (pixel
    centres spread over the image), each tested against the box in front of its camera.
    UserError when no ray of any view meets it (the cameras look away: most often
    OpenCV/COLMAP poses read as OpenGL, or a box in another frame); a log line (in a list)
    when some views see none of it; else [] (also for a field without a box)."""
    from drnerf.camera import rays_numpy

    b, cfg = model.bounds, model.field.config
    box = b.aabb if b.aabb is not None else (
        (cfg.aabb_min, cfg.aabb_max) if hasattr(cfg, "aabb_min") else None)
    if box is None:
        return _views_looking_apart(ds, b.near, b.far)
    near, far = (0.0, np.inf) if b.aabb is not None else (b.near, b.far)
    box = np.asarray(box, np.float64).reshape(2, 3)
    g = (np.arange(BOX_CHECK_GRID) + 0.5) / BOX_CHECK_GRID
    blind = []
    for k, (c2w, K) in enumerate(zip(ds.c2w, ds.intrinsics)):
        px, py = np.meshgrid(g * K.width, g * K.height)
        o, d = rays_numpy(c2w, K, px.ravel(), py.ravel())
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (box[0] - o) / d, (box[1] - o) / d
        t_in = np.nanmax(np.minimum(t0, t1), axis=-1)
        t_out = np.nanmin(np.maximum(t0, t1), axis=-1)
        if not np.any(np.minimum(t_out, far) > np.maximum(t_in, near)) \
                and frustum_misses_box(c2w, K, box, near, far):
            blind.append(k)                 # (the grid can miss a box seen edge-on)
    if not blind:
        return []
    where = f"'{data}'"
    if len(blind) == len(ds):
        raise UserError(
            f"{where}: no training view sees the scene box {_box_text(box)}: every camera looks "
            "away from it. Poses written in OpenCV/COLMAP axes (+Z forward, +Y down) read as "
            "OpenGL/Blender ones (-Z forward, +Y up) do this: multiply each transform_matrix "
            "by diag(1, -1, -1, 1) (README, Conventions); or give the box the cameras see "
            "(--box)")
    names = ds.names if len(ds.names) == len(ds) else [f"view {k}" for k in range(len(ds))]
    guessed = "" if not getattr(ds, "box_guessed", False) or b.aabb is None else (
        "; the box is drnerf's guess from the cameras (the files give no aabb, near or far), "
        "so give the scene's with --box X0,Y0,Z0,X1,Y1,Z1 (the files' frame)")
    return [f"note: {len(blind)} of the {len(ds)} training views see nothing of the scene box "
            f"{_box_text(box)} (first: {names[blind[0]]}): their rays train only the "
            f"background{guessed}"]


def frustum_misses_box(c2w, K, box, near: float = 0.0, far: float = np.inf) -> bool:
    """Whether the view of OpenGL camera ``c2w`` with ``K`` (its image, depths along the axis
    in [near, far]) certainly misses the box (2, 3): all eight corners lie outside one plane
    of the frustum. (A box that misses the frustum only past one of its edges is taken as
    seen.) Example: a camera at the origin looking down -z sees [-1, 1] x [-1, 1] x [-3, -2]
    and misses [-1, 1] x [-1, 1] x [1, 2], which lies behind it."""
    c2w = np.asarray(c2w, np.float64)
    lo, hi = np.asarray(box, np.float64).reshape(2, 3)
    corners = np.stack(np.meshgrid(*zip(lo, hi), indexing="ij"), -1).reshape(-1, 3)
    x, y, z = (np.linalg.inv(c2w[:3, :3]) @ (corners - c2w[:3, 3]).T)
    D = -z                                                    # depth along the camera axis
    outside = [K.fx * x + K.cx * D < 0, K.fx * x + (K.cx - K.width) * D > 0,
               K.cy * D - K.fy * y < 0, (K.cy - K.height) * D - K.fy * y > 0, D < near]
    if np.isfinite(far):
        outside.append(D > far)
    return any(bool(np.all(o)) for o in outside)


def _views_looking_apart(ds, near, far) -> list:
    """For a run bounded by near/far alone (no box to check): a log line (in a list) when
    cameras that surround something (not all looking one way) look away from one another,
    every optical axis between near and far passing farther from the cameras' centroid than
    the cameras' mean distance from it; else []. Inward-looking cameras pass through it."""
    from drnerf.loaders import looks_one_way

    c2w = np.asarray(ds.c2w, np.float64)
    if near is None or far is None or len(c2w) < 3 or looks_one_way(c2w):
        return []
    o = c2w[:, :3, 3]
    d = -c2w[:, :3, 2] / np.linalg.norm(c2w[:, :3, 2], axis=1, keepdims=True)
    c = o.mean(axis=0)
    spread = float(np.mean(np.linalg.norm(o - c, axis=1)))
    t = np.clip(np.einsum("ij,ij->i", c - o, d), near, far)
    miss = np.linalg.norm(o + t[:, None] * d - c, axis=1)
    if spread == 0.0 or not np.all(miss > spread):
        return []
    return [f"note: the {len(c2w)} training cameras look away from one another: between near "
            f"{near:g} and far {far:g} no optical axis comes within {spread:.3g} (the cameras' "
            "mean distance from their centre) of their centre. Poses written in OpenCV/COLMAP "
            "axes read as OpenGL ones do this: multiply each transform_matrix by "
            "diag(1, -1, -1, 1) (README, Conventions)"]


def resume_data(run_dir, recorded, given):
    """The dataset a resumed run trains on: the one it recorded, which ``given`` may name
    again (any spelling of the same folder). Another folder is refused while the recorded
    one exists (the run would go on learning another scene); when the recorded folder is gone
    (the dataset moved), ``given`` is its new place."""
    if given is None or recorded is None:
        return recorded if given is None else given
    if Path(given).resolve() == Path(recorded).resolve():
        return recorded
    if Path(recorded).exists():
        raise UserError(f"the run in '{run_dir}' was trained on '{recorded}', not '{given}': "
                        f"resume it on its own dataset (drnerf train {recorded} --out "
                        f"{run_dir} --resume), or start a new run on '{given}'")
    return given


#: ``--ndc auto`` trains in NDC only when the training cameras' frusta span at most this many
#: times the mean camera's view in NDC (x' and y'): cameras spread far relative to the nearest
#: depth reach far outside it, and the cube's grids then spend most cells where no camera
#: looks. Measured on scenes/street.xml written as LLFF data (1500 steps): cameras within 3 %
#: of the focus distance of its sensor span 1.7 / 2.0 times the view (x' / y') and NDC gained
#: 0.56 dB; within 10 %, 8.3 / 9.2 times, and NDC lost 4.7 dB.
NDC_MAX_SPREAD = 3.0


def ndc_warp_for(config: TrainConfig, train_ds) -> tuple:
    """(the :class:`drnerf.ndc.NDCWarp` a new run trains its field in, or None; a log line
    or None). With ``ndc`` 'on', or 'auto' and a forward-facing capture (the dataset's
    ``forward_facing``, e.g. LLFF or COLMAP data whose cameras all look one way) whose cameras span at
    most :data:`NDC_MAX_SPREAD` times the mean camera's view. The reference camera is the
    training cameras' mean pose (:func:`drnerf.loaders.mean_camera`) with the first
    camera's intrinsics; the near plane lies at 0.75 × the capture's nearest depth bound, as
    the original paper's."""
    if config.ndc == "off" or (config.ndc == "auto" and not train_ds.forward_facing):
        return None, None
    if train_ds.depth_bounds is None:
        raise UserError(f"--ndc on needs depth bounds for the near plane (LLFF's "
                        f"poses_bounds.npy, a COLMAP model's 3D points or nerfstudio's "
                        f"ply_file_path point cloud); '{train_ds.path}' "
                        f"is {train_ds.format} data")
    from drnerf.loaders import mean_camera
    from drnerf.ndc import NDCWarp

    c2w = np.asarray(train_ds.c2w, np.float64)
    ref = mean_camera(c2w)
    K = train_ds.intrinsics[0]
    near, far = train_ds.depth_bounds
    warp = NDCWarp(ref, K.fx, K.fy, K.width, K.height, 0.75 * near, far)
    box = warp.ndc_box(c2w, train_ds.intrinsics, margin=0.0)
    spread = float(np.max(box[1, :2] - box[0, :2]) / 2.0)
    if config.ndc == "auto" and spread > NDC_MAX_SPREAD:
        return None, (f"NDC: not used: with the near plane at {warp.near:.4g} (0.75 x the "
                      f"nearest depth bound) the cameras' frusta span {spread:.1f} times the "
                      f"mean camera's view, more than {NDC_MAX_SPREAD:g} (cameras far apart "
                      "for that depth, or one small near bound); "
                      "training in the scene box (--ndc on to force)")
    return warp, (f"NDC: the field lives in the normalised device coordinates of the cameras' "
                  f"mean pose, near plane at depth {warp.near:.4g}, the cameras spanning "
                  f"{spread:.1f} times its view ("
                  + ("--ndc on)" if config.ndc == "on" else
                     "a forward-facing capture; --ndc off to train in its box)"))


def _box_text(box) -> str:
    """``(x0, y0, z0) - (x1, y1, z1)`` to 3 significant digits, for the log."""
    return " - ".join("(" + ", ".join(f"{v:.3g}" for v in corner) + ")" for corner in box)


def run_box(config: TrainConfig, train_ds):
    """``config.box`` (given in the frame of the dataset's files) in the run's world, float64
    (2, 3), or None: for data drnerf put upright (LLFF, COLMAP: ``world_from_file``) the
    axis-aligned box holding it there (:func:`drnerf.bounds.box_in_frame`)."""
    if config.box is None:
        return None
    from drnerf.bounds import box_in_frame

    box = np.asarray(config.box, np.float64).reshape(2, 3)
    m = getattr(train_ds, "world_from_file", None)
    return box if m is None else box_in_frame(box, m)


#: ``--contract auto`` also contracts a dataset whose own box is at least this many times the
#: cube its cameras look at (:func:`drnerf.loaders.guess_box`) along its longest side: a scene
#: on a floor or terrain to the horizon, whose box spans the floor; then about that cube.
OVERSIZED_BOX = 4.0


def contract_box(config: TrainConfig, train_ds, backdrop: str | None = None):
    """The box a new run contracts space about (:mod:`drnerf.contraction`), float64 (2, 3), or
    None for no contraction. ``contract`` 'on': ``config.box``, else the dataset's box (else
    the fields' default). 'auto': for an occupancy-grid field on a capture that is not
    forward-facing (nor do its cameras all look one way, :func:`drnerf.loaders.looks_one_way`)
    unless its box is a guess ahead of parallel cameras (:func:`drnerf.loaders.forward_box`),
    with training images opaque at every pixel and not on a plain
    ``backdrop`` (:func:`backdrop_for`), unless ``environment`` is 'on', and either

    - whose box drnerf guessed (the dataset's ``box_guessed``: cameras around something, no
      box in the files, a real 360 capture, its background at every distance beyond the
      box; or parallel cameras with nothing to bound the depth, whose box is
      :func:`drnerf.loaders.forward_box`): about ``config.box`` or that box; or
    - whose own box is :data:`OVERSIZED_BOX` times the cube its cameras look at (a floor to
      the horizon; their optical axes meet near a point), without ``config.box``: about that
      cube.

    Measured at 1500 steps (see the README): +4.6 and +10.9 dB over the box and its
    environment map on two 360 captures written from Mitsuba scenes as COLMAP data, +1.1
    and +3.4 dB on the drnerf datasets of those scenes, whose boxes span their floors."""
    from drnerf.environment import opaque_images
    from drnerf.field import make_config
    from drnerf.loaders import attention_centre, guess_box

    given = run_box(config, train_ds)
    own = given if given is not None else train_ds.aabb
    if config.contract != "auto":
        if config.contract == "off":
            return None
        return np.asarray(DEFAULT_AABB if own is None else own, np.float64).reshape(2, 3)
    c2w = np.asarray(train_ds.c2w, np.float64)
    if ((cameras_look_one_way(train_ds) and not boxed_ahead(train_ds)) or backdrop is not None
            or config.environment == "on"
            or not hasattr(make_config(config.field), "occupancy")
            or not opaque_images(train_ds.images)):
        return None
    if train_ds.box_guessed:
        return np.asarray(own, np.float64).reshape(2, 3)
    if config.box is not None:            # a box given by hand for a box of its own: kept
        return None
    if train_ds.aabb is None or attention_centre(c2w) is None:
        return None
    cube = guess_box(c2w, str(train_ds.path))
    box = np.asarray(train_ds.aabb, np.float64).reshape(2, 3)
    ratio = float(np.max(box[1] - box[0]) / np.max(cube[1] - cube[0]))
    return cube if ratio >= OVERSIZED_BOX else None


def cameras_look_one_way(train_ds) -> bool:
    """Whether the training cameras of ``train_ds`` all look one way: a capture marked
    forward-facing, or poses that :func:`drnerf.loaders.looks_one_way` finds so."""
    from drnerf.loaders import looks_one_way

    return bool(train_ds.forward_facing
                or looks_one_way(np.asarray(train_ds.c2w, np.float64)))


def boxed_ahead(train_ds) -> bool:
    """Whether the box of ``train_ds`` is drnerf's guess ahead of cameras that all look one
    way with axes about parallel (:func:`drnerf.loaders.forward_box`): a forward-facing
    capture with nothing in its files that bounds its depth."""
    from drnerf.loaders import attention_centre

    return bool(train_ds.box_guessed and cameras_look_one_way(train_ds)
                and attention_centre(np.asarray(train_ds.c2w, np.float64)) is None)


def backdrop_for(config: TrainConfig, train_ds) -> str | None:
    """With ``environment`` 'auto': 'white' or 'black' when the training images are opaque
    with borders of that colour (:func:`drnerf.environment.opaque_backdrop`, a scene
    composited onto a plain backdrop); else None. A new run on the random background trains
    on that constant one instead: a random background cannot be composited into opaque
    images, and the constant one is their exact model."""
    from drnerf.environment import opaque_backdrop

    return opaque_backdrop(train_ds.images) if config.environment == "auto" else None


def environment_for(config: TrainConfig, train_ds, backdrop: str | None = None):
    """The :class:`drnerf.environment.EnvironmentMap` a new run trains behind its field, or
    None: with ``environment`` 'on', or 'auto' and training images that are opaque at every
    pixel (nothing transparent to composite a background into: a visible environment map, a
    photograph) unless they lie on a plain ``backdrop`` (:func:`backdrop_for`). Its up axis
    is the up axis a drnerf dataset recorded (``dataset.json``'s framing), else the training
    cameras' mean image-up (world +Z if they cancel); its size
    :func:`drnerf.environment.texture_size` of the training pixels."""
    from drnerf.environment import EnvironmentConfig, EnvironmentMap, opaque_images, texture_size
    from drnerf.loaders import recorded_framing

    if config.environment == "off" or (config.environment == "auto" and (
            backdrop is not None or not opaque_images(train_ds.images))):
        return None
    framing = recorded_framing(train_ds.path) if train_ds.world_from_file is None else None
    up = np.asarray(framing.up if framing is not None else
                    np.asarray(train_ds.c2w, np.float64)[:, :3, 1].mean(axis=0), np.float64)
    if not np.linalg.norm(up) > 1e-6:
        up = np.array([0.0, 0.0, 1.0])
    w, h = texture_size(int(np.prod(train_ds.images.shape[:3])))
    return EnvironmentMap(EnvironmentConfig(w, h, tuple(up / np.linalg.norm(up))))


def set_level_weights(field, step: int, steps: int) -> None:
    """Coarse-to-fine: the field's hash levels weighted by
    :func:`drnerf.poses.c2f_level_weights` until ``steps``, then all levels (None)."""
    import drjit as dr
    import mitsuba as mi

    from drnerf.poses import c2f_level_weights

    if step >= steps:
        field.level_weights = None
        return
    w = mi.Float(c2f_level_weights(step, field.config.n_levels, steps))
    dr.make_opaque(w)
    field.level_weights = w


def check_pose_refine(config: TrainConfig, train_ds, field) -> None:
    """UserError (one line) for a ``--pose-refine`` run that cannot be: a single image, or
    ``pose_c2f`` with a field without hash levels."""
    if not config.pose_refine:
        return
    if config.pose_c2f and not hasattr(field, "level_weights"):
        raise UserError(f"--pose-c2f needs a hash-grid field (fast, hashgrid), not "
                        f"{config.field!r}")
    if len(train_ds) < 2:
        raise UserError("--pose-refine needs at least 2 training images")


def pose_refine_notes(train_ds) -> list:
    """A log line (in a list) for ``--pose-refine`` on cameras that all look one way: on two
    forward-facing captures with pose noise it helped, from exact poses it cost 2.4 dB
    (README, Camera poses); else []."""
    if not cameras_look_one_way(train_ds):
        return []
    return ["note: --pose-refine on cameras that all look one way (a forward-facing capture): "
            "the corrections turn each camera about its centre (--pose-pivot camera) at the "
            "rate 1e-3; on two such captures with 1 degree of pose noise that raised the test "
            "PSNR by 4.8 and 3.6 dB, but from exact poses it drifted by 0.17 degrees and cost "
            "2.4 dB (README, Camera poses): compare with a run without it, and for poses "
            "thought good try --pose-warmup 1000 --pose-c2f 0"]


def resolved_pose_pivot(config: TrainConfig, train_ds) -> str:
    """``config.pose_pivot`` with 'auto' resolved: 'camera' for training cameras that all look
    one way (a forward-facing capture: there a turn about a point far ahead moves the camera
    sideways much as a move does, and the refinement drifts), 'scene' otherwise."""
    if config.pose_pivot != "auto":
        return config.pose_pivot
    return "camera" if cameras_look_one_way(train_ds) else "scene"


def pose_corrections_for(config: TrainConfig, train_ds, saved: dict | None, field=None):
    """The :class:`drnerf.poses.PoseCorrections` of a ``--pose-refine`` run (None otherwise),
    restored from a checkpoint's ``poses/...`` arrays (``saved``: them without the prefix) when
    resuming; UserError for a
    dataset of a single image and for ``pose_c2f`` with a field without hash levels."""
    if not config.pose_refine:
        return None
    from drnerf.poses import PoseCorrections, scene_pivots

    check_pose_refine(config, train_ds, field)
    hash_levels = hasattr(field, "level_weights")
    pivot = None
    if resolved_pose_pivot(config, train_ds) == "scene":
        centre = np.zeros(3) if train_ds.aabb is None else np.mean(train_ds.aabb, axis=0)
        pivot = scene_pivots(train_ds.c2w, centre)
    poses = PoseCorrections(len(train_ds), pose_lr_for(config, train_ds), config.pose_reg,
                            config.pose_warmup, pivot)
    poses.c2f_steps = (config.pose_c2f if config.pose_c2f is not None
                       else DEFAULT_POSE_C2F if hash_levels else 0)
    if saved is not None:
        poses.load_state(saved)
    return poses


# --------------------------------------------------------------------------------------------
# Evaluation of a trained run
# --------------------------------------------------------------------------------------------

def eval_filename(split: str, aligned: bool = False, supersample: int = 1,
                  other_data: str | None = None) -> str:
    """``eval_<split>[_aligned][_ss<s>][_data-<name>].json``: results of different protocols,
    or on a dataset other than the run's own (``other_data``: its folder's name), never share
    a file."""
    tag = "" if other_data is None else "_data-" + (re.sub(r"[^A-Za-z0-9._-]+", "-",
                                                           other_data).strip("-") or "other")
    return (f"eval_{split}" + ("_aligned" if aligned else "")
            + (f"_ss{supersample}" if supersample > 1 else "") + tag + ".json")


def other_dataset(data, run_data) -> str | None:
    """The folder name of ``data`` when it is given and is not the run's own dataset
    (``run_data``, from its record), else None."""
    if data is None or run_data is None:
        return None
    same = Path(data).resolve() == Path(run_data).resolve()
    return None if same else (Path(data).resolve().name or "other")


def other_scene_note(data, run_data) -> str | None:
    """One line when ``data`` and the run's own dataset ``run_data`` were both rendered by
    ``drnerf dataset`` from different scene files (or -D values), by their ``dataset.json``:
    ``data``'s views then show a scene the run did not learn; None otherwise."""
    mine, theirs = _drnerf_meta(run_data), _drnerf_meta(data)
    if _scene_key(mine) is None or _scene_key(theirs) is None or \
            _scene_key(mine) == _scene_key(theirs):
        return None
    return (f"note: '{data}' was rendered from {theirs.get('scene')!r}, the run's dataset from "
            f"{mine.get('scene')!r} (another file, or other -D values): its views show a scene "
            "the run did not learn")


def evaluate_run(run_dir, data=None, split: str = "test", log=print,
                 align_poses=None, supersample: int = 1) -> dict:
    """PSNR and SSIM of every view of ``split``, rendered from the run's checkpoint.

    Protocol: one ray through each pixel centre, the run's evaluation background (white
    unless trained on black), prediction and ground truth clipped to [0, 1], metrics on the
    dataset's colour values, the dataset's poses. Writes ``RUN/eval_<split>.json`` {psnr, ssim
    (means), per_view: [{view, psnr, ssim}], poses: 'dataset', protocol, rays_per_pixel, ...}.

    ``supersample`` s > 1: each pixel is the mean of s x s rays through the centres of its
    sub-pixels (:meth:`drnerf.model.Model.render_camera`), which is what a ground truth
    rendered with a box filter holds; the result goes to ``RUN/eval_<split>_ss<s>.json``.

    ``align_poses`` (a ``--pose-refine`` run only): a transforms JSON of the training frames
    in the split's world frame (e.g. the exact poses of a ``--pose-noise`` dataset). The
    split's poses are then moved into the refined frame by
    :func:`drnerf.poses.refined_frame_similarity` first, and the result goes to
    ``RUN/eval_<split>_aligned.json`` (poses: 'aligned', with the similarity).

    ``data`` another dataset than the run's own: the name gains ``_data-<its folder name>``,
    so the run's own evaluation is kept. The file written is ``result['file']``.

    A dataset with depth (the EXR beside each image that ``drnerf dataset`` writes) also
    gets ``depth``: the median ratio of rendered to true depth and the mean relative error
    over the pixels :func:`depth_ratios` compares (and each view's median ratio).
    """
    from drnerf.io import write_json
    from drnerf.loaders import depth_views, load_dataset, load_split_by_size
    from drnerf.metrics import psnr_clipped, ssim
    from drnerf.model import load_model, moved_cameras_note

    run_dir = Path(run_dir)
    model = load_model(run_dir)
    rec = model.record
    other = other_dataset(data, rec.data)
    data = data if data is not None else rec.data
    if data is None:
        raise UserError(f"run '{run_dir}' does not record its dataset: pass --data DATA")
    note = other_scene_note(data, rec.data) if other else None
    if note:
        log(note)
    kw = dict(downscale=rec.downscale, colorspace=rec.colorspace)
    # the scene split may hold one image size per sensor's film: scored one size at a time
    groups = load_split_by_size(data, split, **kw) if split == "scene" else \
        [load_dataset(data, split, **kw)]
    poses, sim = {"poses": "dataset"}, None
    if align_poses is not None:
        from drnerf.poses import refined_frame_similarity

        sim = refined_frame_similarity(run_dir, align_poses)    # in the files' frame
        D = model.data_frame()
        poses = {"poses": "aligned", "aligned_to": str(Path(align_poses).resolve()),
                 "similarity": sim.to_dict()}
    rows, ratios, missing_names, missing_why, compared, sizes, masked = [], [], [], [], 0, [], []
    moved = has_depth = False
    with_ssim = all(min(ds.height, ds.width) >= 11 for ds in groups)   # SSIM's 11x11 window
    if not with_ssim:
        small = min(groups, key=lambda ds: min(ds.height, ds.width))
        log(f"images are {small.width}x{small.height}: too small for SSIM (11x11 window), "
            "reporting PSNR only")
    for ds in groups:
        moved = model.move_into_run_frame(ds) or moved
        gt = np.clip(ds.composited(model.bg), 0.0, 1.0)
        c2w = ds.c2w if sim is None else D @ sim.poses(np.linalg.inv(D) @ ds.c2w)
        depth, missing = depth_views(ds, rec.downscale)
        no_depth = {i for i, _ in missing}
        missing_names += [ds.names[i] for i, _ in missing]
        missing_why += [why for _, why in missing]
        has_depth = has_depth or depth is not None
        sizes.append([ds.width, ds.height])
        if ds.masks is not None:
            masked.append(ds.masks)
        for i in range(len(ds)):
            out = model.render_camera(c2w[i], ds.intrinsics[i], bg="model",
                                      supersample=supersample)
            img = np.clip(out["rgb"], 0.0, 1.0)
            mask = None if ds.masks is None else ds.masks[i]
            rows.append({"view": ds.names[i] if ds.names else str(i),
                         "psnr": psnr_clipped(img, gt[i], mask),
                         "ssim": float(ssim(img, gt[i], mask=mask)) if with_ssim else None})
            if depth is not None and i not in no_depth:
                r = depth_ratios(out["depth"], out["opacity"], depth[i])
                rows[-1]["depth_ratio"] = float(np.median(r)) if r.size else None
                ratios.append(r)
                compared += int(depth[i].size)
    if moved:
        log(moved_cameras_note(data))
    if has_depth and missing_why:
        log(f"depth: {len(missing_why)} of {len(rows)} views have none (e.g. "
            f"{missing_why[0]}); the depth is compared over the others")
    if not all(math.isfinite(r["psnr"]) or r["psnr"] == math.inf for r in rows):
        raise UserError(f"run '{run_dir}' renders NaN (at step {rec.step}): its training "
                        "diverged; train it again with a lower --lr")
    result = {"psnr": float(np.mean([r["psnr"] for r in rows])),
              "ssim": float(np.mean([r["ssim"] for r in rows])) if with_ssim else None,
              "per_view": rows,
              "split": split, "step": rec.step, "data": str(Path(data).resolve()),
              "bg": list(model.bg), "n_views": len(rows), "image_size": sizes[0],
              "downscale": rec.downscale, **poses,
              "protocol": "pixel centres" if supersample == 1 else
              f"{supersample}x{supersample} sub-pixel centres, averaged",
              "rays_per_pixel": supersample * supersample}
    if len(sizes) > 1:
        result["image_sizes"] = sizes          # one per sensor film of the scene split
    if masked:
        result["masked_out"] = {"fraction": float(1.0 - np.mean([m.mean() for m in masked])),
                                "protocol": "the pixels the dataset's masks leave out are "
                                            "not scored"}
    if has_depth:
        r = np.concatenate(ratios) if ratios else np.zeros(0)
        result["depth"] = {
            "median_ratio": float(np.median(r)) if r.size else None,
            "mean_abs_rel_error": float(np.mean(np.abs(r - 1.0))) if r.size else None,
            "pixels": int(r.size),
            "of_pixels": compared,
            "views_without_depth": missing_names,
            "protocol": "rendered depth / the dataset's EXR depth, at pixels where both are "
                        f"known and the rendered opacity is at least {DEPTH_MIN_OPACITY}"}
    result["file"] = eval_filename(split, align_poses is not None, supersample, other)
    write_json(run_dir / result["file"], result)
    return result


#: Pixels whose rendered opacity is below this have no depth to compare (:func:`depth_ratios`).
DEPTH_MIN_OPACITY = 0.5


def depth_ratios(depth, opacity, target) -> np.ndarray:
    """Rendered over true depth, D / z, at the pixels (``[H, W]`` arrays) where the true depth
    is known (z > 0), a depth was rendered (D > 0) and the rendered opacity is at least
    :data:`DEPTH_MIN_OPACITY`: a flat float64 array. Example: D = (2, 3, 0), z = (2, 2, 1),
    opacity 1 gives (1.0, 1.5)."""
    d, z = np.asarray(depth, np.float64), np.asarray(target, np.float64)
    ok = (z > 0) & (d > 0) & (np.asarray(opacity) >= DEPTH_MIN_OPACITY)
    return (d[ok] / z[ok]).ravel()


def format_depth_line(result: dict) -> str | None:
    """The line ``drnerf eval`` prints about depth, or None without the dataset's depth."""
    dep = result.get("depth")
    if not dep:
        return None
    if dep["pixels"] == 0:
        return "depth: no pixel has both a rendered and a true depth"
    return (f"depth against the dataset's: median ratio {dep['median_ratio']:.3f}, mean "
            f"relative error {dep['mean_abs_rel_error']:.3f}, over "
            f"{dep['pixels'] / dep['of_pixels']:.0%} of the pixels (rendered opacity >= "
            f"{DEPTH_MIN_OPACITY})")


def format_eval_table(result: dict) -> str:
    """The per-view table printed by ``drnerf eval``."""
    width = max([len(r["view"]) for r in result["per_view"]] + [4])
    lines = [f"{'view':<{width}}  {'PSNR':>7}  {'SSIM':>6}"]
    fmt = lambda v: f"{v:6.4f}" if v is not None else f"{'n/a':>6}"
    lines += [f"{r['view']:<{width}}  {r['psnr']:7.2f}  {fmt(r['ssim'])}" for r in result["per_view"]]
    lines.append(f"{'mean':<{width}}  {result['psnr']:7.2f}  {fmt(result['ssim'])}")
    return "\n".join(lines)
