"""Render a trained NeRF from a new Mitsuba sensor and its derivative w.r.t. camera x-translation.

    python scripts/example_camera_derivative.py [RUN] [--out DIR] [--res 128]

RUN is a drnerf run folder (``drnerf train`` / ``drnerf demo``, e.g. runs/demo/run). Without
it, a tiny NeRF is trained first on a small dataset of ``scenes/analytic.xml`` (``--train-time``
seconds, default 60; a short run gives a blurry field, the derivative is still exact). Writes into DIR (default ``runs/camera_derivative``):

    render.png       the image mi.render makes with the ``nerf`` integrator (sRGB over the bg)
    dI_dx.exr        dI/dx: R, G, B, depth and opacity derivatives (float32, per world unit)
    dI_dx.png        false colour of the mean RGB derivative (blue < 0 < red, white = 0;
                     the scale is printed)

x is the camera's own right axis (image +x, c2w[:3, 0] in drnerf's OpenGL convention; note
that Mitsuba's camera +X points to the image's *left*). The derivative comes from forward-mode
AD through mi.render: dr.forward from the translation t in
``params['sensor.to_world'] = translate(t * right) @ to_world``. The script also checks it
against a central finite difference of two more renders and prints the relative error
(on the demo's trained lego at 64x64: 20% over the image, 2.8% median per pixel at eps 1e-3;
0.3% median at eps 1e-4 — the finite difference converges to the AD derivative).
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import drnerf  # noqa: F401  (chooses libLLVM before drjit loads)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", nargs="?", default=None,
                   help="trained run folder (default: train a tiny one first)")
    p.add_argument("--out", default="runs/camera_derivative", help="output folder")
    p.add_argument("--res", type=int, default=128, help="square image size (default 128)")
    p.add_argument("--azimuth", type=float, default=35.0, help="camera azimuth in degrees")
    p.add_argument("--elevation", type=float, default=25.0, help="camera elevation in degrees")
    p.add_argument("--radius", type=float, default=None,
                   help="camera distance from the scene centre (default: the dataset's)")
    p.add_argument("--train-time", type=float, default=60.0,
                   help="seconds of training for the tiny run made when RUN is not given")
    p.add_argument("--eps", type=float, default=1e-3,
                   help="finite-difference step for the check (world units, default 1e-3; a "
                        "trained NeRF's surfaces are sharp, so larger steps leave the linear "
                        "regime)")
    return p.parse_args(argv)


def train_tiny_run(out: Path, seconds: float) -> Path:
    """A small dataset of scenes/analytic.xml (cached in out/tiny_data) and a short training."""
    from drnerf.dataset import DatasetConfig, generate_dataset
    from drnerf.train import TrainConfig, build_trainer

    scene = Path(drnerf.__file__).parent.parent / "scenes" / "analytic.xml"
    data, run = out / "tiny_data", out / "tiny_run"
    print(f"no run given: rendering a small dataset of {scene.name} into {data}, training {run}")
    generate_dataset(DatasetConfig(scene=str(scene), out=str(data), n_train=40, n_val=2,
                                   n_test=4, width=48, height=48, spp=32), progress=False)
    config = TrainConfig(field="hashgrid", iters=100_000, max_time=seconds, val_every=0,
                         ckpt_every=0)
    build_trainer(data, run, config, progress=False).run()
    return run


def new_sensor(model, args):
    """A Mitsuba sensor dict (pixel centres, box filter, no jitter) and its OpenGL c2w,
    looking at the centre of the model's scene box."""
    from drnerf.camera import Intrinsics, mitsuba_sensor_dict, spherical_pose

    target = model.aabb.mean(axis=0)
    radius = args.radius or 4.0
    c2w = spherical_pose(args.azimuth, args.elevation, radius, target)
    K = Intrinsics.from_camera_angle_x(0.6911112070083618, args.res, args.res)
    sensor = mitsuba_sensor_dict(c2w, K)
    # Deterministic pixel centres: mi.render's derivative pass uses another seed.
    sensor["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    return sensor, c2w


def render_with_derivative(run: Path, sensor: dict, c2w: np.ndarray):
    """(image [H, W, C], dI/dx [H, W, C], render function of the translation t) via mi.render."""
    import drjit as dr
    import mitsuba as mi

    scene = mi.load_dict({"type": "scene", "sensor": sensor,
                          "integrator": {"type": "nerf", "checkpoint": str(run)}})
    params = mi.traverse(scene)
    to_world = mi.Transform4f(params["sensor.to_world"])
    right = mi.Vector3f(*[float(v) for v in c2w[:3, 0]])   # the camera's image-right axis

    def render(t):
        params["sensor.to_world"] = mi.Transform4f().translate(right * t) @ to_world
        params.update()
        return mi.render(scene, params)

    t = mi.Float(0.0)
    dr.enable_grad(t)
    image = render(t)
    dr.forward(t)
    deriv = np.array(dr.grad(image))
    dr.disable_grad(t)
    return np.array(image), deriv, lambda v: np.array(render(mi.Float(v)))


def false_colour(x: np.ndarray) -> tuple:
    """Signed values [H, W] -> RGB [H, W, 3] with coolwarm, symmetric: ±(99th pct of |x|)."""
    from matplotlib import colormaps

    scale = float(np.percentile(np.abs(x), 99)) or 1.0
    return colormaps["coolwarm"](np.clip(0.5 + 0.5 * x / scale, 0, 1))[..., :3], scale


def camera_derivative(run: Path, out: Path, args) -> dict:
    """Write render.png, dI_dx.exr, dI_dx.png for ``run`` into ``out``; returns
    {'scale': false-colour scale, 'rel_error': mean |AD - FD| / mean |FD| over RGB}."""
    from drnerf.io import linear_to_srgb, write_exr, write_png
    from drnerf.model import load_model

    model = load_model(run)
    if args.radius is None and model.record.data:
        dataset_json = Path(model.record.data) / "dataset.json"
        if dataset_json.is_file():
            import json
            args.radius = float(json.loads(dataset_json.read_text()).get("radius", 4.0))
    sensor, c2w = new_sensor(model, args)
    image, deriv, render = render_with_derivative(run, sensor, c2w)

    rgb = image[..., :3]
    if model.colorspace == "linear":
        rgb = linear_to_srgb(np.clip(rgb, 0, None))
    write_png(out / "render.png", rgb)
    names = ["R", "G", "B", "depth", "opacity"][: deriv.shape[-1]]
    write_exr(out / "dI_dx.exr", {n: deriv[..., i] for i, n in enumerate(names)}, half=False)
    colour, scale = false_colour(deriv[..., :3].mean(axis=-1))
    write_png(out / "dI_dx.png", colour)

    fd = (render(args.eps) - render(-args.eps)) / (2 * args.eps)
    diff = np.abs(fd[..., :3] - deriv[..., :3])
    err = diff.mean() / max(np.abs(fd[..., :3]).mean(), 1e-12)
    per_pixel = diff.mean(-1) / (np.abs(fd[..., :3]).mean(-1) + 1e-3)
    return {"scale": scale, "rel_error": float(err), "median_pixel_error": float(np.median(per_pixel)),
            "deriv": deriv, "fd": fd}


def main(argv=None) -> int:
    from drnerf.backend import set_variant

    args = parse_args(argv)
    set_variant()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run = Path(args.run) if args.run else train_tiny_run(out, args.train_time)
    res = camera_derivative(run, out, args)
    print(f"wrote {out / 'render.png'}, {out / 'dI_dx.exr'}, {out / 'dI_dx.png'} "
          f"(false colour: ±{res['scale']:.3g} per unit of x)")
    print(f"forward-mode AD vs central differences (eps {args.eps}): relative error "
          f"{res['rel_error']:.2e} over the image, median per pixel "
          f"{res['median_pixel_error']:.2e} (differences are largest where samples cross "
          "the occupancy grid's cells or a sharp surface between the two renders)")
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "example_camera_derivative.py"))
