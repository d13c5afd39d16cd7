"""The viewer during training: an object the trainer calls between optimizer steps.

    viewer = TrainingViewer.start(host, port, data, run_dir)
    trainer.viewer = viewer          # the trainer calls viewer.on_step(step, model, stats)
    ...                              # after each step, viewer.on_validation(step, psnr)
    viewer.close()

Ownership: every call comes from the training thread, between two steps, and the viewer only
reads the model (renders without gradients, through
:func:`drnerf.viewer.app.free_camera_view`: a shallow copy of the sampler, so that its
bookkeeping attributes are not touched). The browser's requests are served from
:meth:`on_step` only while the viewer's share of the time stays under ``budget``
(viewer seconds <= budget x training seconds), and a still view re-renders at most every
``DEFAULT_REFRESH_S`` seconds; with no browser connected :meth:`on_step` records the PSNR and
returns. The viewer draws the dataset's cameras in the dataset's frame; while poses are refined
the field lives in a frame of its own, so each served step sets the dataset-to-field
similarity of that moment on the viewer's copy of the model (never on the trainer's).
"""
from __future__ import annotations

import math
import time

import numpy as np

#: Largest share of the training thread's time the viewer may take.
DEFAULT_BUDGET = 0.05
#: A still view follows the training at most this often (seconds; a control in the panel).
#: Each new image also costs the browser: headless Chromium with software WebGL used about
#: 0.25 CPU s per image on top of 0.11 CPU s per second idle (scripts/bench_viewer.py
#: --browser-cost, 2 loaded cores).
DEFAULT_REFRESH_S = 5.0
#: The PSNR curve is sent to the browser at most this often (seconds).
PLOT_EVERY_S = 1.0
#: Points of the PSNR curve (a running mean of the training PSNR).
PLOT_POINTS = 400


def running_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last ``window`` values at each index (fewer at the start).
    Example: (1, 2, 3, 4), window 2 -> (1, 1.5, 2.5, 3.5)."""
    v = np.asarray(values, np.float64)
    c = np.concatenate([[0.0], np.cumsum(v)])
    i = np.arange(1, len(v) + 1)
    lo = np.maximum(0, i - int(window))
    return (c[i] - c[lo]) / (i - lo)


class TrainingViewer:
    """Live render and PSNR curve of a training run (see the module docstring)."""

    def __init__(self, viewer, run_dir=None, budget: float = DEFAULT_BUDGET):
        self.viewer, self.run_dir, self.budget = viewer, run_dir, float(budget)
        self.steps, self.psnr, self.val = [], [], []
        self.train_s = self.viewer_s = 0.0
        self._left = None                       # when on_step last returned
        self._plot_at = 0.0
        self._model = None
        self._plot = None

    @classmethod
    def start(cls, host: str, port: int, data, run_dir, downscale: int = 1,
              budget: float = DEFAULT_BUDGET) -> "TrainingViewer":
        """A viewer showing ``data``'s cameras; the model appears with the first step."""
        from drnerf.viewer.app import Viewer, load_splits

        viewer = Viewer(host, port, title="drnerf train")
        splits = load_splits(data, downscale)
        viewer.show_dataset(splits)
        self = cls(viewer, run_dir, budget)
        self.height = max(64, min(400, next(iter(splits.values())).height)) if splits else 200
        return self

    @property
    def url(self) -> str:
        return self.viewer.url

    def on_step(self, step: int, model, stats: dict, frame=None) -> None:
        """After optimizer step ``step``: record stats['psnr']; serve the browsers if the time
        budget allows. ``frame``: None, or a function giving the
        :class:`drnerf.poses.Similarity` from the dataset's frame (the viewer's cameras) to
        the field's now (a pose-refined run); the viewer's own view of the model renders
        through it, the trainer's model is not touched."""
        now = time.perf_counter()
        if self._left is not None:
            self.train_s += now - self._left
        self.steps.append(int(step))
        self.psnr.append(float(stats.get("psnr", np.nan)))
        if self._model is None:
            self._attach(model)
        if self.viewer.n_clients and self._within_budget():
            self.viewer.model.frame = None if frame is None else frame()
            self.viewer.set_version(step)
            self.viewer.poll()
            self._update_plot(step)
        self._left = time.perf_counter()
        self.viewer_s += self._left - now

    def _within_budget(self) -> bool:
        """viewer seconds <= budget x training seconds (always for an infinite budget)."""
        return math.isinf(self.budget) or self.viewer_s <= self.budget * self.train_s

    def on_validation(self, step: int, val_psnr: float) -> None:
        """After a validation: add it to the panel's text."""
        self.val.append((int(step), float(val_psnr)))
        if self._plot is not None:
            self._text.content = self._summary()

    def _attach(self, model) -> None:
        self._model = model
        out = None if self.run_dir is None else self.run_dir / "views"
        gui = self.viewer.server.gui
        self._text = gui.add_markdown(self._summary())
        self._plot = self._make_plot(gui)
        self.viewer.attach_model(model, out, height=getattr(self, "height", 200),
                                 refresh_s=DEFAULT_REFRESH_S)

    def _summary(self) -> str:
        step = self.steps[-1] if self.steps else 0
        val = f"; validation PSNR {self.val[-1][1]:.2f} dB at step {self.val[-1][0]}" \
            if self.val else ""
        return f"**training**: step {step}{val}"

    def _make_plot(self, gui):
        from viser import uplot

        x, y = self._curve()
        return gui.add_uplot((x, y), (uplot.Series(label="step"),
                                      uplot.Series(label="train PSNR (dB)", stroke="#d04020",
                                                   width=2)),
                             title="training PSNR", aspect=1.6)

    def _curve(self) -> tuple:
        n = len(self.psnr)
        if n == 0:
            return np.zeros(1), np.zeros(1)
        y = running_mean(np.nan_to_num(np.asarray(self.psnr), nan=0.0), max(1, n // 50))
        idx = np.unique(np.linspace(0, n - 1, min(n, PLOT_POINTS)).round().astype(int))
        return np.asarray(self.steps, np.float64)[idx], y[idx]

    def _update_plot(self, step: int) -> None:
        if time.monotonic() - self._plot_at < PLOT_EVERY_S:
            return
        self._plot_at = time.monotonic()
        self._plot.data = self._curve()
        self._text.content = self._summary()

    def close(self) -> None:
        self.viewer.close()
