"""``drnerf export RUN``: a mesh, a point cloud and/or a Mitsuba scene of a trained run."""
from __future__ import annotations

HELP = ("Export geometry of a trained run: a coloured mesh (PLY), a point cloud (PLY) and a "
        "Mitsuba scene of the mesh")


def add_arguments(p) -> None:
    p.add_argument("run", help="run folder written by 'drnerf train'")
    p.add_argument("--mesh", default=None, metavar="OUT.ply", help="write the mesh here (PLY with vertex colours)")
    p.add_argument("--pointcloud", default=None, metavar="OUT.ply",
                   help="write a point cloud here (PLY): expected-depth points of the training "
                        "views' pixels with opacity >= 0.9, with their rendered colours")
    p.add_argument("--mitsuba", default=None, metavar="OUT.xml",
                   help="write a Mitsuba scene (XML) holding the --mesh, its vertex colours as "
                        "a diffuse mesh_attribute texture")
    p.add_argument("--resolution", type=int, default=256,
                   help="grid samples along the longest side of the box (default 256, min 16)")
    p.add_argument("--surface", default="tsdf", choices=["tsdf", "density", "carve"],
                   help="tsdf (default): fuse the training views' rendered depths; density: "
                        "the field's density at --level; carve: the density with the space in "
                        "front of the rendered depths emptied and the hidden space filled")
    p.add_argument("--level", default="auto", metavar="auto|SIGMA",
                   help="density level for --surface density/carve: auto (the median density "
                        "at the training views' rendered surface points) or a number")
    p.add_argument("--bbox", default="auto", metavar="auto|x0,y0,z0,x1,y1,z1",
                   help="box in world units (default auto: the run's scene box grown by 2%% of "
                        "its longest side); write --bbox=-1,... when it starts with a minus")
    p.add_argument("--keep-floaters", action="store_true",
                   help="keep small disconnected pieces (default: drop components with fewer "
                        "than --min-component of the faces)")
    p.add_argument("--min-component", type=float, default=0.005,
                   help="floater size limit, fraction of the mesh's faces (default 0.005)")
    p.add_argument("--points", type=int, default=1_000_000,
                   help="points in the --pointcloud (default 1000000; fewer if fewer pixels "
                        "are opaque)")
    p.add_argument("--views", type=int, default=50,
                   help="render at most this many training views, spread evenly, at most 200 "
                        "pixels wide (default 50; 0: all)")
    p.add_argument("--data", default=None,
                   help="the training dataset (default: the one the run was trained on)")
    p.add_argument("--frame", choices=["run", "data"], default="run",
                   help="the world frame of the mesh and points: run (default: the run's, that "
                        "of its dataset as loaded) or data (that of the dataset's files: for "
                        "LLFF and COLMAP captures, which drnerf puts upright, COLMAP's own "
                        "frame, where its point cloud lies); --bbox is then in that frame too")
    p.add_argument("--quiet", "--no-progress", action="store_true", dest="quiet",
                   help="no progress bar")


def _level(text: str):
    from drnerf.errors import UserError

    if str(text).strip().lower() == "auto":
        return None
    try:
        return float(text)
    except ValueError:
        raise UserError(f"--level must be auto or a number, got {text!r}") from None


def run(args) -> int:
    from pathlib import Path

    from drnerf import export as ex
    from drnerf.errors import UserError
    from drnerf.io import check_output_file
    from drnerf.model import load_model

    if args.mitsuba and not args.mesh:
        raise UserError("--mitsuba needs --mesh OUT.ply (the scene references the mesh file)")
    if not (args.mesh or args.pointcloud):
        raise UserError("nothing to export: give --mesh OUT.ply and/or --pointcloud OUT.ply")
    for flag, path, suffix in (("--mesh", args.mesh, ".ply"),
                               ("--pointcloud", args.pointcloud, ".ply"),
                               ("--mitsuba", args.mitsuba, ".xml")):
        if path:
            if Path(path).suffix.lower() != suffix:
                raise UserError(f"{flag} '{path}': give a file name ending in {suffix}")
            check_output_file(path)
    if args.mesh and args.pointcloud and Path(args.mesh).resolve() == \
            Path(args.pointcloud).resolve():
        raise UserError(f"--mesh and --pointcloud name the same file '{args.mesh}': give two")
    level = _level(args.level)
    if args.pointcloud and args.points < 1:
        raise UserError(f"--points must be positive, got {args.points}")
    settings = ex.MeshSettings(
        resolution=args.resolution, level=level, surface=args.surface,
        bbox=None if str(args.bbox).strip().lower() == "auto" else ex.parse_bbox(args.bbox, None),
        min_component=0.0 if args.keep_floaters else args.min_component)
    model = load_model(args.run)
    if settings.bbox is not None and args.frame == "data":      # given in the files' frame
        import dataclasses

        from drnerf.bounds import box_in_frame

        settings = dataclasses.replace(settings, bbox=box_in_frame(settings.bbox,
                                                                   model.data_frame()))
    box = ex.auto_box(model.aabb) if settings.bbox is None else settings.bbox
    ex.grid_spec(box, settings.resolution)
    if settings.bbox is not None:
        ex.check_box_meets_field(box, model)
    needs_views = args.pointcloud or settings.surface != "density" or settings.level is None
    if needs_views and args.data is not None:
        from drnerf.train import other_scene_note

        note = other_scene_note(args.data, model.record.data)
        if note:
            print(note)
    cameras = ex.training_cameras(model, args.data, args.views or None) if needs_views else []
    progress = not args.quiet
    if args.mesh:
        _write_mesh(args, model, cameras, settings, progress)
    if args.pointcloud:
        pc = ex.export_pointcloud(model, cameras, args.points, progress)
        ex.write_ply(args.pointcloud, _in_frame(args, model, pc["points"]),
                     ex.display_and_linear(pc["rgb"], model.colorspace)[0])
        print(f"wrote {args.pointcloud}: {len(pc['points'])} points (of {pc['total']} opaque "
              "training pixels)")
    return 0


def _in_frame(args, model, points):
    """``points`` (n, 3) of the run's world in the frame ``--frame`` asks for."""
    import numpy as np

    if args.frame == "run":
        return points
    m = np.linalg.inv(model.data_frame())
    return (np.asarray(points, np.float64) @ m[:3, :3].T + m[:3, 3]).astype(np.float32)


def _write_mesh(args, model, cameras, settings, progress: bool) -> None:
    """--mesh (and --mitsuba): build, write and report the mesh."""
    import os
    from pathlib import Path

    import numpy as np

    from drnerf import export as ex
    from drnerf.io import atomic_output

    res = ex.export_mesh(model, cameras, settings, progress)
    srgb, linear = ex.display_and_linear(res["rgb"], model.colorspace)
    ex.write_ply(args.mesh, _in_frame(args, model, res["verts"]), srgb, res["faces"],
                 linear if args.mitsuba else None)
    t = res["timings"]
    print(f"wrote {args.mesh}: {len(res['verts'])} vertices, {len(res['faces'])} faces "
          f"({settings.surface}, grid {'x'.join(map(str, res['grid']))}"
          + (f", level {res['level']:.4g}" if settings.surface != "tsdf" else "")
          + f", {res['removed_components']} floaters removed, {t['total_s']:.1f} s)")
    if args.mitsuba:
        rel = os.path.relpath(Path(args.mesh).resolve(), Path(args.mitsuba).resolve().parent)
        camera = None
        if cameras:             # the first training view, in the frame the mesh is written in
            c2w, K = cameras[0]
            if args.frame != "run":
                c2w = np.linalg.inv(model.data_frame()) @ np.asarray(c2w, np.float64)
            camera = (c2w, K)
        with atomic_output(args.mitsuba) as tmp:
            Path(tmp).write_text(ex.mitsuba_scene_xml(rel, camera=camera))
        seen = "" if camera is None else ", with the first training view as its sensor"
        print(f"wrote {args.mitsuba} (Mitsuba scene of {rel}{seen})")
