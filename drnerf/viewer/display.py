"""What the browser shows of a rendered view: RGB over a chosen background, depth or opacity.

Input is :meth:`drnerf.model.Model.render_camera` with ``bg=None`` (premultiplied colour C,
opacity a, depth z); output uint8 sRGB ``[H, W, 3]``.
"""
from __future__ import annotations

import numpy as np

MODES = ("RGB", "depth", "opacity")


def background_in_model_space(bg_srgb_u8, colorspace: str) -> tuple:
    """A background picked as 8-bit sRGB, in the model's colour space (3 floats): c / 255 for
    an sRGB model, its linear value for a linear one (128 -> 0.2158)."""
    from drnerf.io import srgb_to_linear

    c = np.asarray(bg_srgb_u8, np.float64) / 255.0
    if colorspace == "linear":
        c = srgb_to_linear(c)
    return tuple(float(v) for v in c)


def display_image(out: dict, mode: str, bg, colorspace: str) -> np.ndarray:
    """uint8 ``[H, W, 3]``: 'RGB' = C + (1 - a) bg shown in sRGB; 'depth' = turbo colours of z
    over white (:func:`drnerf.views.depth_colormap`); 'opacity' = a as grey."""
    from drnerf.views import depth_colormap, display_rgb

    if mode == "RGB":
        img = display_rgb(out["rgb"], out["opacity"], bg, colorspace)
    elif mode == "depth":
        img = depth_colormap(out["depth"], out["opacity"])
    elif mode == "opacity":
        img = np.repeat(np.clip(out["opacity"], 0.0, 1.0)[..., None], 3, axis=-1)
    else:
        raise ValueError(f"display mode {mode!r}: expected one of {', '.join(MODES)}")
    return np.round(np.clip(img, 0.0, 1.0) * 255.0).astype(np.uint8)
