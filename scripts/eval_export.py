"""Accuracy of ``drnerf export`` meshes: analytic scene distances, object colours, silhouettes.

    python scripts/eval_export.py analytic MESH.ply --data DATA      # the analytic scene
    python scripts/eval_export.py silhouette SCENE.xml --data DATA    # a Mitsuba scene of the
                                                                      # mesh vs test alpha

``analytic``: the 90th-percentile distance from the mesh's vertices to the true surfaces
(accuracy) and from points on the true visible surfaces to the mesh's vertices
(completeness), both in world units and as a fraction of the scene box diagonal; and the
fraction of vertices whose colour names the right object: each vertex colour gets the
object label of its nearest ground-truth pixel colour (pixels of the training views,
labelled by the nearest shape of their ground-truth depth point), compared with the shape
nearest to the vertex. The shapes are those of scenes/README.md (scripts/make_scenes.py).

``silhouette``: renders the scene (e.g. ``drnerf export --mitsuba``) from the dataset's test
cameras with Mitsuba and reports the IoU of alpha >= 0.5 against the ground-truth alpha >= 0.5.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_scenes import ANALYTIC  # noqa: E402


def shape_sdfs(p: np.ndarray) -> np.ndarray:
    """Signed distances (N, S) of points (N, 3) to each analytic shape (negative inside)."""
    out = []
    for c, r in ANALYTIC["spheres"].values():
        out.append(np.linalg.norm(p - np.asarray(c), axis=1) - r)
    for c, h, rz in ANALYTIC["boxes"].values():
        a = np.radians(rz)
        q = p - np.asarray(c)
        # rotate into the box frame (inverse rotation about +Z)
        x = np.cos(a) * q[:, 0] + np.sin(a) * q[:, 1]
        y = -np.sin(a) * q[:, 0] + np.cos(a) * q[:, 1]
        d = np.abs(np.stack([x, y, q[:, 2]], 1)) - np.asarray(h)
        out.append(np.linalg.norm(np.maximum(d, 0), axis=1) + np.minimum(d.max(1), 0))
    return np.stack(out, 1)


def surface_samples(n_per: int, rng) -> np.ndarray:
    """Points on the shapes' surfaces that lie outside every other shape (visible union)."""
    pts = []
    for c, r in ANALYTIC["spheres"].values():
        v = rng.normal(size=(n_per, 3))
        pts.append(np.asarray(c) + r * v / np.linalg.norm(v, axis=1, keepdims=True))
    for c, h, rz in ANALYTIC["boxes"].values():
        h = np.asarray(h)
        areas = np.array([h[1] * h[2], h[0] * h[2], h[0] * h[1]])
        axis = rng.choice(3, n_per, p=areas / areas.sum())
        u = rng.uniform(-1, 1, (n_per, 3))
        u[np.arange(n_per), axis] = rng.choice([-1.0, 1.0], n_per)
        q = u * h
        a = np.radians(rz)
        x = np.cos(a) * q[:, 0] - np.sin(a) * q[:, 1]
        y = np.sin(a) * q[:, 0] + np.cos(a) * q[:, 1]
        pts.append(np.stack([x, y, q[:, 2]], 1) + np.asarray(c))
    p = np.concatenate(pts)
    return p[shape_sdfs(p).min(1) > -1e-3]


def gt_colour_labels(data: Path, n_max: int = 200_000):
    """(rgb (N, 3) sRGB, label (N,)) of ground-truth training pixels with a depth."""
    from drnerf.camera import rays_numpy
    from drnerf.io import read_exr, read_image

    meta = json.loads((data / "transforms_train.json").read_text())
    from drnerf.camera import Intrinsics
    cols, labs = [], []
    for fr in meta["frames"][::4]:
        stem = data / fr["file_path"]
        exr = read_exr(stem.with_suffix(".exr"))
        img = read_image(stem.with_suffix(".png"))
        H, W = exr["Z"].shape
        K = Intrinsics.from_camera_angle_x(meta["camera_angle_x"], W, H)
        j, i = np.nonzero((exr["Z"] > 0) & (img[..., 3] > 0.99))
        o, d = rays_numpy(np.asarray(fr["transform_matrix"]), K, i + 0.5, j + 0.5)
        p = o + d * exr["Z"][j, i, None]
        labs.append(np.abs(shape_sdfs(p)).argmin(1))
        cols.append(img[j, i, :3])
    rgb, lab = np.concatenate(cols), np.concatenate(labs)
    return rgb[:n_max], lab[:n_max]


def analytic(args) -> dict:
    from scipy.spatial import cKDTree

    from drnerf.export import read_ply

    mesh = read_ply(args.mesh)
    v = mesh["verts"]
    lo, hi = np.array([-1.2, -1.2, -0.6]), np.array([1.2, 1.2, 0.5])
    diag = float(np.linalg.norm(hi - lo))
    sdf = shape_sdfs(v)
    acc = np.abs(sdf.min(1))
    surf = surface_samples(20000, np.random.default_rng(0))
    comp = cKDTree(v).query(surf)[0]
    res = {"vertices": len(v), "faces": 0 if mesh["faces"] is None else len(mesh["faces"]),
           "diag": diag, "accuracy_p90": float(np.percentile(acc, 90)),
           "completeness_p90": float(np.percentile(comp, 90))}
    res["accuracy_p90_frac"] = res["accuracy_p90"] / diag
    res["completeness_p90_frac"] = res["completeness_p90"] / diag
    if mesh["rgb"] is not None:
        rgb, lab = gt_colour_labels(Path(args.data))
        colour_label = lab[cKDTree(rgb).query(mesh["rgb"] / 255.0)[1]]
        res["colour_right_object"] = float(np.mean(colour_label == np.abs(sdf).argmin(1)))
    return res


def silhouette(args) -> dict:
    from drnerf.backend import set_variant
    set_variant(None)
    from drnerf.dataset import ViewRenderer, load_scene
    from drnerf.loaders import load_dataset

    ds = load_dataset(args.data, "test")
    scene = load_scene(args.scene)
    renderer = ViewRenderer(scene, ds.intrinsics[0], args.spp, 8)
    ious = []
    out = Path(args.out) if args.out else None
    for k in range(len(ds)):
        rgba = renderer.render(ds.c2w[k], seed=k)["rgba"]
        a, g = rgba[..., 3] >= 0.5, ds.images[k, ..., 3] >= 0.5
        ious.append(float((a & g).sum() / max((a | g).sum(), 1)))
        if out is not None:
            from drnerf.dataset import straight_alpha_srgb
            from drnerf.io import write_png
            out.mkdir(parents=True, exist_ok=True)
            write_png(out / f"{Path(ds.names[k]).stem}.png", straight_alpha_srgb(rgba))
    return {"views": len(ious), "iou_mean": float(np.mean(ious)), "iou_min": float(np.min(ious))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="what", required=True)
    a = sub.add_parser("analytic")
    a.add_argument("mesh")
    a.add_argument("--data", required=True)
    s = sub.add_parser("silhouette")
    s.add_argument("scene")
    s.add_argument("--data", required=True)
    s.add_argument("--spp", type=int, default=16)
    s.add_argument("--out", default=None, help="write the renders (PNG) here")
    args = ap.parse_args()
    res = analytic(args) if args.what == "analytic" else silhouette(args)
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "eval_export.py"))
