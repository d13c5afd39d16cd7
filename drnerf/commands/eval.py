"""``drnerf eval RUN``: PSNR and SSIM of a trained run on a dataset split."""
from __future__ import annotations

HELP = "Evaluate a trained run: PSNR and SSIM per view and mean (RUN/eval_<split>.json)"


def add_arguments(parser) -> None:
    parser.add_argument("run", help="run folder written by 'drnerf train'")
    parser.add_argument("--data", default=None,
                        help="dataset folder (default: the one the run was trained on)")
    parser.add_argument("--split", default="test", choices=["train", "val", "test", "scene"],
                        help="split to evaluate (default test)")
    parser.add_argument("--align-poses", default=None, metavar="POSES.json",
                        help="for a --pose-refine run: first move the split's poses into the "
                             "refined frame, by the similarity that aligns the training poses "
                             "in POSES.json (e.g. DATA/transforms_train_exact.json) to the "
                             "refined ones; writes RUN/eval_<split>_aligned.json")
    parser.add_argument("--supersample", type=int, default=1, metavar="S",
                        help="average S x S rays per pixel, through the centres of its "
                             "sub-pixels (the box filter a rendered ground truth uses); "
                             "default 1: one ray through the pixel centre. S > 1 writes "
                             "RUN/eval_<split>_ssS.json")
    parser.add_argument("--json", action="store_true", help="print the result as JSON")


def run(args) -> int:
    import json

    from drnerf.config import check_supersample
    from drnerf.train import evaluate_run, format_depth_line, format_eval_table

    check_supersample(args.supersample)
    result = evaluate_run(args.run, data=args.data, split=args.split,
                          align_poses=args.align_poses, supersample=args.supersample)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(format_eval_table(result))
        line = format_depth_line(result)
        if line:
            print(line)
        sizes = " and ".join(f"{w}x{h}" for w, h in result.get("image_sizes",
                                                             [result["image_size"]]))
        print(f"wrote {args.run}/{result['file']} (step {result['step']}, {sizes} views"
              + (f" at the run's --downscale {result['downscale']}"
                 if result["downscale"] > 1 else "")
              + f", background {result['bg']}, {result['poses']} poses, {result['protocol']}"
              + (f", dataset {result['data']}" if "_data-" in result["file"] else "") + ")")
    return 0
