"""``drnerf localize RUN IMAGE --init POSE.json``: find an image's camera pose (see
:mod:`drnerf.localize`)."""
from __future__ import annotations

HELP = ("Find the camera pose of an image from a trained run, by differentiating mi.render "
        "with the nerf integrator w.r.t. the sensor's to_world")


def add_arguments(parser) -> None:
    parser.add_argument("run", help="run folder written by 'drnerf train'")
    parser.add_argument("image", help="the image (PNG with straight alpha, or EXR), composited "
                                      "on the run's background")
    parser.add_argument("--init", required=True,
                        help="starting pose: JSON with a 4x4 OpenGL camera-to-world (a list, "
                             "{\"transform_matrix\": ...} or a transforms file: its first frame); "
                             "its camera_angle_x / fl_x... give the intrinsics (else the run's "
                             "dataset's camera: the one of the image's name, else of its "
                             "size)")
    parser.add_argument("--method", choices=["lm", "adam"], default="lm",
                        help="optimiser: lm (Levenberg-Marquardt with the reverse-mode gradient "
                             "and the forward-mode Jacobian of mi.render, coarse to fine on "
                             "blurred images; default) or adam (Adam on the reverse-mode "
                             "gradient, image pyramid)")
    parser.add_argument("--iters", type=int, default=None,
                        help="iterations (default: 40 for lm, each a trial step, with a Jacobian "
                             "every second one; 100 for adam)")
    parser.add_argument("--lr", type=float, default=None,
                        help="adam only: initial learning rate of the correction (radians, "
                             "and for the translation a quarter of the camera's distance from "
                             "the scene; default 0.02, decaying to 5%%)")
    parser.add_argument("--max-time", type=float, default=None,
                        help="lm only: stop after this many seconds (wall clock; default: no "
                             "limit)")
    parser.add_argument("--pivot", choices=["camera", "scene"], default="camera",
                        help="the correction turns the camera about its centre (camera, default) "
                             "or about the point on its axis at the scene centre's distance "
                             "(scene)")
    parser.add_argument("--gt", default=None,
                        help="true pose (same formats as --init): print rotation and "
                             "translation errors")
    parser.add_argument("--frame", choices=["run", "data"], default="run",
                        help="the world frame of --init, --gt and the found pose: run "
                             "(default: the run's, that of its dataset as loaded) or data "
                             "(that of the dataset's files: for LLFF and COLMAP captures, "
                             "which drnerf puts upright, COLMAP's own frame in OpenGL axes)")
    parser.add_argument("--out", default=None,
                        help="write the found pose as a transforms-style JSON (default: print "
                             "only)")
    parser.add_argument("--every", type=int, default=10,
                        help="print the loss every N iterations (default 10)")


def _check_not_the_runs(out, run) -> None:
    """UserError (one line) when ``--out`` would overwrite a file of the run (its checkpoint,
    config, logs) or of the run's dataset (its transforms, dataset.json): a pose file goes
    beside them, under a name of its own."""
    from pathlib import Path

    from drnerf.checkpoint import checkpoint_paths, read_record
    from drnerf.errors import UserError

    target = Path(out).resolve()
    run_dir = checkpoint_paths(run)[0].parent.resolve()
    data = read_record(run).data
    owned = [run_dir] + ([Path(data).resolve()] if data else [])
    if target.is_file() and target.parent in owned and target.suffix == ".json":
        raise UserError(f"--out '{out}' is a file of the run or of its dataset "
                        f"('{target.parent}'): it would be overwritten; give the pose file a "
                        "name of its own")


def run(args) -> int:
    from pathlib import Path

    import numpy as np

    from drnerf.errors import UserError
    from drnerf.io import check_not_an_input, check_output_file, read_image, write_json
    from drnerf.localize import (ADAM_LR, check_memory, check_settings, intrinsics_for,
                                 load_target, localize, pose_errors, pose_json)
    from drnerf.model import load_model
    from drnerf.poses import read_pose_file

    if args.method == "lm" and args.lr is not None:
        raise UserError("--lr sets Adam's learning rate: it applies with --method adam only")
    if args.method == "adam" and args.max_time is not None:
        raise UserError("--max-time applies with --method lm only (Adam runs --iters steps)")
    if args.lr is None:
        args.lr = ADAM_LR
    if args.out:
        check_output_file(args.out, "--out")
        if Path(args.out).suffix.lower() != ".json":
            raise UserError(f"--out '{args.out}' must end in .json (the pose file written)")
        check_not_an_input(args.out, {"IMAGE": args.image, "--init": args.init,
                                      "--gt": args.gt}, "--out")
        _check_not_the_runs(args.out, args.run)
    check_settings(args.iters, args.lr, args.max_time)
    c2w_init, pose_meta = read_pose_file(args.init)
    c2w_gt = read_pose_file(args.gt)[0] if args.gt else None
    model = load_model(args.run)
    D = model.data_frame() if args.frame == "data" else np.eye(4)   # files' -> run's frame
    c2w_init = D @ c2w_init
    c2w_gt = None if c2w_gt is None else D @ c2w_gt
    h, w = read_image(args.image).shape[:2]
    check_memory(model, w, h)
    K = intrinsics_for(pose_meta, model.record.data, w, h, int(model.record.downscale or 1),
                       args.image)
    target = load_target(args.image, K, model.bg, model.record.colorspace)

    def log(it, loss):
        if it % max(1, args.every) == 0:
            print(f"iter {it:4d}  loss {loss:.6f}", flush=True)

    opts = ({"lr": args.lr} if args.method == "adam" else {"max_seconds": args.max_time})
    result = localize(model, target, c2w_init, K, iters=args.iters, method=args.method,
                      pivot=args.pivot, log=log, **opts)
    print(f"iter {len(result['loss']) - 1:4d}  loss {result['loss'][-1]:.6f}  (last)")
    if result.get("levels"):        # each level's loss is on its own (blurred) image
        print("levels, coarse to fine (a level's loss is on its own downscaled, blurred "
              "image): " + ", ".join(f"1/{f} (blur {s:g} px) {k} iterations"
                                      for f, s, k in result["levels"]))
    found = np.linalg.inv(D) @ result["c2w"]          # in the frame of --init
    print(f"localized in {result['seconds']:.1f} s; camera-to-world (OpenGL"
          f"{', the files frame' if args.frame == 'data' else ''}):")
    for row in found:
        print("  " + "  ".join(f"{v: .6f}" for v in row))
    extra = {"localize": {"method": args.method, "iters": len(result["loss"]),
                          "frame": args.frame,
                          "lr": args.lr if args.method == "adam" else None,
                          "pivot": args.pivot,
                          "loss": result["loss"],
                          "seconds": result["seconds"],
                          "moved_from_init": pose_errors(result["c2w"], c2w_init)}}
    if c2w_gt is not None:
        before, after = pose_errors(c2w_init, c2w_gt), pose_errors(result["c2w"], c2w_gt)
        extra["localize"].update(errors_before=before, errors=after)
        print(f"error vs --gt: rotation {before['rot_deg']:.3f} -> {after['rot_deg']:.3f} deg, "
              f"translation {before['trans']:.4f} -> {after['trans']:.4f}")
    if args.out:
        write_json(args.out, pose_json(found, K, args.image, extra))
        print(f"wrote {args.out}")
    return 0
