"""Pose benchmarks: refined training poses against the exact ones, and localisation of test views.

    # errors of the noisy and the refined training poses (dataset made with --pose-noise)
    python scripts/bench_poses.py refine DATA RUN [RUN2 ...]
    # any capture (LLFF, COLMAP, nerfstudio): the exact poses in a transforms-style JSON
    python scripts/bench_poses.py refine DATA RUN [RUN2 ...] --exact EXACT.json
    # an LLFF or COLMAP capture with noisy training poses (the held-out every 8th kept exact)
    python scripts/bench_poses.py perturb CAPTURE NOISY --deg 1 --units 0.03 [--seed 7]
    # localise test views from poses perturbed by DEG degrees and UNITS units
    python scripts/bench_poses.py localize RUN DATA [--views 10] [--deg 5] [--units 0.2]
                                  [--method lm|adam] [--iters N] [--max-time 55] [--lr 0.02] [--first 0]
                                  [--pivot camera] [--set JSON]
                                  [--json OUT.json]
    # test PSNR of an exact-pose run at test poses in the best frame the noisy poses allow
    python scripts/bench_poses.py floor RUN DATA

``refine`` prints mean / max rotation (degrees) and translation errors, raw and after a
similarity alignment of the camera centres (Umeyama), of the noisy poses, of the best poses
that keep the noisy poses' world frame (the exact corrections less their common motion: the
images cannot tell a motion of the whole world, so this is the floor of the unaligned error),
and of each run's refined poses. ``localize`` perturbs each test pose
with seed = view index, runs :func:`drnerf.localize.localize` and reports the errors before
and after, the time, and how many views reach ≤ 0.5° and ≤ 0.02 units.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _poses(path: Path) -> np.ndarray:
    return np.array([f["transform_matrix"] for f in json.loads(path.read_text())["frames"]])


def best_in_given_frame(noisy: np.ndarray, exact: np.ndarray) -> np.ndarray:
    """The poses a perfect ``--pose-refine`` run writes: the exact poses in the frame of the
    noisy ones (drnerf.poses.field_frame), since no image tells a motion of the whole world
    apart. The floor of the error without alignment."""
    from drnerf.poses import field_frame

    return field_frame(noisy, exact).inverse().poses(exact)


def _capture_poses(args):
    """(given, exact, [refined per run]) of the training frames of any capture: the given
    ones as drnerf loads them, in the files' frame; the exact ones from ``--exact`` and the
    refined from each run, matched by frame name (drnerf.poses.frame_key)."""
    from drnerf.backend import set_variant

    set_variant()
    from drnerf.errors import UserError
    from drnerf.loaders import load_dataset
    from drnerf.poses import frame_key, frame_poses

    ds = load_dataset(args.data, "train")
    keys = [frame_key(n) for n in ds.names]
    given = ds.files_c2w()
    exact = frame_poses(args.exact, "exact poses")
    refined = [frame_poses(Path(run) / "transforms_train_refined.json", "refined poses")
               for run in args.runs]
    for what, poses in (("exact poses", exact), *(("refined poses", r) for r in refined)):
        missing = [k for k in keys if k not in poses]
        if missing:
            raise UserError(f"{what}: no frame {missing[0]!r} ({len(missing)} of the "
                            f"{len(keys)} training views missing)")
    return given, np.array([exact[k] for k in keys]), [np.array([r[k] for k in keys])
                                                        for r in refined]


def refine(args) -> None:
    from drnerf.poses import pose_error_summary

    data = Path(args.data)
    if args.exact:
        noisy, exact, refined = _capture_poses(args)
    else:
        exact = _poses(data / "transforms_train_exact.json")
        noisy = _poses(data / "transforms_train.json")
        refined = [_poses(Path(run) / "transforms_train_refined.json") for run in args.runs]
    rows = [("given (noisy)", noisy), ("best in the given frame", best_in_given_frame(noisy, exact))]
    rows += list(zip(args.runs, refined))
    print(f"{'poses':<40} {'rot mean':>9} {'rot max':>8} {'t mean':>8} {'t max':>8}  aligned")
    for name, poses in rows:
        for align in (False, True):
            s = pose_error_summary(poses, exact, align=align)
            print(f"{name:<40} {s['rot_mean_deg']:9.4f} {s['rot_max_deg']:8.4f} "
                  f"{s['trans_mean']:8.5f} {s['trans_max']:8.5f}  {align}")


def perturb(args) -> None:
    """NOISY: a copy of the LLFF or COLMAP capture CAPTURE with every training image's pose
    (drnerf's train split: all but the held-out every 8th by name) turned by exactly --deg
    about a random axis through its centre and moved by exactly --units
    (:func:`drnerf.poses.perturb_poses`), and NOISY/exact_train.json: the exact training
    poses, OpenGL camera-to-world in the files' frame, by view name (for ``refine --exact``
    and ``drnerf eval --align-poses``)."""
    from drnerf.backend import set_variant

    set_variant()
    from drnerf.camera import GL_TO_OPENCV
    from drnerf.colmap import Image, find_model, read_model, rotation_to_quaternion, write_model
    from drnerf.errors import UserError
    from drnerf.io import write_json
    from drnerf.loaders import detect_format, load_dataset
    from drnerf.poses import perturb_poses

    src, out = Path(args.capture), Path(args.out)
    if out.exists():
        raise UserError(f"{out} already exists: choose a new folder")
    fmt = detect_format(src)
    if fmt not in ("llff", "colmap"):
        raise UserError(f"'{src}' is {fmt} data: perturb takes an LLFF or COLMAP capture")
    ds = load_dataset(src, "train")
    exact = ds.files_c2w()
    noisy = dict(zip(ds.names, perturb_poses(exact, args.deg, args.units,
                                             np.random.default_rng(args.seed))))
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    if fmt == "llff":       # rows in the order of the sorted images, as the loader reads them
        from drnerf.loaders import llff_images

        rows = np.load(src / "poses_bounds.npy")
        files, _ = llff_images(src, 1, len(rows), str(src))
        P = rows[:, :15].reshape(-1, 3, 5)
        for k, f in enumerate(files):
            name = str(Path(f).relative_to(src)).replace("\\", "/")
            if name in noisy:           # a world-side move: the LLFF axes turn alike
                m = noisy[name] @ np.linalg.inv(exact[ds.names.index(name)])
                P[k, :, :4] = m[:3, :3] @ P[k, :, :4] + np.c_[np.zeros((3, 3)), m[:3, 3]]
        rows[:, :15] = P.reshape(-1, 15)
        np.save(tmp / "poses_bounds.npy", rows)
    else:
        model = find_model(tmp)
        cams, images, points = read_model(model)
        moved = []
        for im in images.values():
            name = f"images/{im.name}"
            if name in noisy:
                w2c = np.linalg.inv(noisy[name] @ GL_TO_OPENCV)
                im = Image(im.id, rotation_to_quaternion(w2c[:3, :3]), w2c[:3, 3].copy(),
                           im.camera_id, im.name, im.point3d_ids)
            moved.append(im)
        text = (model / "images.txt").is_file() and not (model / "images.bin").is_file()
        for f in model.iterdir():
            f.unlink()
        write_model(model, list(cams.values()), moved, points, text=text)
    write_json(tmp / "exact_train.json", {"frames": [
        {"file_path": n, "transform_matrix": m.tolist()} for n, m in zip(ds.names, exact)]})
    tmp.rename(out)
    print(f"{out}: {len(noisy)} training poses turned {args.deg:g} deg and moved "
          f"{args.units:g}; exact ones in {out / 'exact_train.json'}")


def localize_views(args) -> None:
    from drnerf.backend import set_variant

    set_variant()
    from drnerf.camera import Intrinsics
    from drnerf.io import read_image
    from drnerf.localize import load_target, localize, pose_errors
    from drnerf.model import load_model
    from drnerf.poses import perturb_poses

    data = Path(args.data)
    meta = json.loads((data / "transforms_test.json").read_text())
    model = load_model(args.run)
    rows = []
    for k, frame in list(enumerate(meta["frames"]))[args.first:args.first + args.views]:
        gt = np.array(frame["transform_matrix"])
        init = perturb_poses(gt, args.deg, args.units, np.random.default_rng(k))[0]
        image = data / (frame["file_path"] + ".png")
        h, w = read_image(image).shape[:2]
        K = Intrinsics.from_camera_angle_x(meta["camera_angle_x"], w, h)
        opts = {"lr": args.lr} if args.method == "adam" else {"max_seconds": args.max_time}
        if args.set:
            opts.update(json.loads(args.set))
        res = localize(model, load_target(image, K, model.bg), init, K, iters=args.iters,
                       method=args.method, pivot=args.pivot, **opts)
        err = pose_errors(res["c2w"], gt)
        ok = err["rot_deg"] <= 0.5 and err["trans"] <= 0.02 and res["seconds"] <= 60
        rows.append({"view": k, **err, "seconds": res["seconds"], "cpu_s": res["cpu_seconds"],
                     "ok": ok,
                     "loss_first": res["loss"][0], "loss_last": res["loss"][-1]})
        print(f"view {k}: {args.deg:g} deg / {args.units:g} -> {err['rot_deg']:.3f} deg / "
              f"{err['trans']:.4f} in {res['seconds']:.1f} s ({res['cpu_seconds']:.1f} s CPU), loss {res['loss'][0]:.5f} -> "
              f"{res['loss'][-1]:.5f} {'ok' if ok else 'MISS'}", flush=True)
    n_ok = sum(r["ok"] for r in rows)
    n_pose = sum(r["rot_deg"] <= 0.5 and r["trans"] <= 0.02 for r in rows)
    print(f"{n_ok}/{len(rows)} views within 0.5 deg, 0.02 units and 60 s ({n_pose}/{len(rows)} "
          f"within the pose bounds at any time); median {np.median([r['seconds'] for r in rows]):.1f}"
          f" s wall, {np.median([r['cpu_s'] for r in rows]):.1f} s CPU")
    if args.json:
        Path(args.json).write_text(json.dumps({"settings": vars(args), "views": rows}, indent=2))


def frame_floor(args) -> None:
    """Test PSNR of a run trained on the exact poses, rendered at the test poses moved by the
    offset between the noisy poses' frame and the exact one (drnerf.poses.field_frame): what a
    pose refinement that finds every camera exactly scores at the dataset's test poses."""
    from drnerf.backend import set_variant

    set_variant()
    from drnerf.poses import field_frame
    from drnerf.train import evaluate_run

    data = Path(args.data)
    exact = _poses(data / "transforms_train_exact.json")
    sim = field_frame(_poses(data / "transforms_train.json"), exact)
    print(f"frame offset: scale {sim.s:.5f}, rotation "
          f"{np.degrees(np.arccos(np.clip((np.trace(sim.R) - 1) / 2, -1, 1))):.4f} deg, "
          f"translation {np.linalg.norm(sim.t):.5f}")
    test = data / "transforms_test.json"
    meta = json.loads(test.read_text())
    moved = sim.poses([f["transform_matrix"] for f in meta["frames"]])
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    shutil.copytree(data, out, ignore=shutil.ignore_patterns("train", "val"))
    for f, m in zip(meta["frames"], moved):
        f["transform_matrix"] = m.tolist()
    (out / "transforms_test.json").write_text(json.dumps(meta))
    for name, folder in (("exact test poses", data), ("test poses in the best frame", out)):
        res = evaluate_run(args.run, data=folder, split="test", log=lambda m: None)
        print(f"{name}: {res['psnr']:.2f} dB")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="mode", required=True)
    r = sub.add_parser("refine")
    r.add_argument("data")
    r.add_argument("runs", nargs="*")
    r.add_argument("--exact", default=None, metavar="EXACT.json",
                   help="the exact training poses (files' frame, frames by file_path), for a "
                        "capture without transforms_train_exact.json")
    n = sub.add_parser("perturb")
    n.add_argument("capture")
    n.add_argument("out")
    n.add_argument("--deg", type=float, default=1.0)
    n.add_argument("--units", type=float, default=0.03)
    n.add_argument("--seed", type=int, default=7)
    q = sub.add_parser("localize")
    q.add_argument("run")
    q.add_argument("data")
    q.add_argument("--views", type=int, default=10)
    q.add_argument("--first", type=int, default=0, help="first test view")
    q.add_argument("--pivot", choices=["camera", "scene"], default="camera")
    q.add_argument("--deg", type=float, default=5.0)
    q.add_argument("--units", type=float, default=0.2)
    q.add_argument("--method", choices=["lm", "adam"], default="lm")
    q.add_argument("--iters", type=int, default=None, help="default: the method's")
    q.add_argument("--max-time", type=float, default=55.0,
                   help="lm: wall-clock budget per view in seconds (default 55; the target is 60)")
    q.add_argument("--set", default=None,
                   help="more keyword arguments of the method, as JSON (e.g. '{\"refresh\": 2}')")
    q.add_argument("--lr", type=float, default=0.02)
    q.add_argument("--json", default=None)
    f = sub.add_parser("floor")
    f.add_argument("run", help="a run trained on DATA's exact training poses")
    f.add_argument("data", help="a dataset made with --pose-noise")
    f.add_argument("--out", default="/tmp/drnerf_frame_floor")
    args = p.parse_args()
    {"refine": refine, "perturb": perturb, "localize": localize_views,
     "floor": frame_floor}[args.mode](args)


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "bench_poses.py"))
