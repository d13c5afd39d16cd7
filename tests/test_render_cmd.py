"""``drnerf render`` and drnerf.views: files, their values, cameras, videos, bad input."""
import json

import numpy as np
import pytest

from drnerf.camera import Intrinsics, look_at, orbit_poses
from drnerf.cli import main
from drnerf.io import read_exr, read_image, srgb_to_linear, write_png
from drnerf import views
from script_module import load_script


BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))
BG = (1.0, 1.0, 1.0)
TINY = dict(name="classic", pos_freqs=2, dir_freqs=1, depth=2, width=16, skips=(1,),
            colour_width=8, n_samples=8, n_importance=8, seed=5)


def make_dataset(root, n=2, w=10, h=8):
    """A Blender-layout test split: n views on a circle, camera_angle_x 0.8, grey RGBA PNGs."""
    (root / "test").mkdir(parents=True)
    poses = orbit_poses(n, 20.0, 3.0)
    frames = []
    for i in range(n):
        write_png(root / "test" / f"r_{i}.png", np.full((h, w, 4), 0.5, np.float32))
        frames.append({"file_path": f"./test/r_{i}", "transform_matrix": poses[i].tolist()})
    (root / "transforms_test.json").write_text(json.dumps({"camera_angle_x": 0.8,
                                                           "frames": frames}))
    return poses, Intrinsics.from_camera_angle_x(0.8, w, h)


def make_run(run_dir, data=None, colorspace="srgb", bg=BG):
    """A classic-field run (hierarchical sampling) saved at step 7; returns its Model."""
    import dataclasses

    from drnerf.bounds import SceneBounds
    from drnerf.field import MLPField, MLPFieldConfig
    from drnerf.model import Model
    from drnerf.samplers import HierarchicalSampler

    run_dir.mkdir(parents=True, exist_ok=True)
    model = Model(MLPField(MLPFieldConfig(**TINY)), HierarchicalSampler(8, 8),
                  SceneBounds(aabb=BOX), bg, colorspace)
    record = model.save(run_dir, 7)
    if data is not None:
        from drnerf.checkpoint import save_checkpoint
        model.record = dataclasses.replace(record, data=str(data))
        save_checkpoint(run_dir, model.record, model.state_arrays())
    return model


def reference(model, c2w, K, bg):
    return model.render_camera(c2w, K, bg=bg)


# ----------------------------------------------------------------------------- orbit

def test_orbit_files_match_render_camera(tmp_path):
    model = make_run(tmp_path / "run")
    out = tmp_path / "out"
    rc = main(["render", str(tmp_path / "run"), "--orbit", "3", "--radius", "3.5",
               "--elevation", "25", "--width", "16", "--height", "12", "--out", str(out),
               "--video", str(tmp_path / "orbit.gif")])
    assert rc == 0
    K = Intrinsics.from_camera_angle_x(views.DEFAULT_ANGLE_X, 200, 200)
    K = views.resize_intrinsics(K, 16, 12)
    poses = orbit_poses(3, 25.0, 3.5)
    for k in range(3):
        ref = reference(model, poses[k], K, BG)
        premult = reference(model, poses[k], K, None)
        assert ref["opacity"].max() > 0.05
        png = read_image(out / f"orbit_{k:03d}.png")
        np.testing.assert_allclose(png, np.clip(ref["rgb"], 0, 1), atol=0.5 / 255 + 1e-4)
        exr = read_exr(out / f"orbit_{k:03d}.exr")
        a = ref["opacity"]
        np.testing.assert_allclose(exr["A"], a, atol=1e-5)
        straight = premult["rgb"][..., 0] / np.maximum(a, 1e-4)
        np.testing.assert_allclose(exr["R"], srgb_to_linear(straight) * a, atol=1e-4)
        seen = a > 1e-2
        np.testing.assert_allclose(exr["Z"][seen], ref["depth"][seen], rtol=1e-4)
        opacity_png = read_image(out / "opacity" / f"orbit_{k:03d}.png")[..., 0]
        np.testing.assert_allclose(opacity_png, a, atol=0.5 / 255 + 1e-4)
        assert read_image(out / "depth" / f"orbit_{k:03d}.png").shape == (12, 16, 3)
    import imageio.v3 as iio
    frames = iio.imread(tmp_path / "orbit.gif", index=None)
    assert frames.shape[:3] == (3, 12, 16)


def test_split_views_use_the_dataset_cameras_and_resize(tmp_path):
    poses, K = make_dataset(tmp_path / "data")
    model = make_run(tmp_path / "run", data=tmp_path / "data")
    out = tmp_path / "out"
    assert main(["render", str(tmp_path / "run"), "--split", "test", "--out", str(out)]) == 0
    for i in range(2):
        ref = reference(model, poses[i], K, BG)
        np.testing.assert_allclose(read_image(out / f"r_{i}.png"),
                                   np.clip(ref["rgb"], 0, 1), atol=0.5 / 255 + 1e-4)
    small = tmp_path / "small"
    assert main(["render", str(tmp_path / "run"), "--out", str(small), "--width", "5",
                 "--limit", "1", "--chunk-samples", "64"]) == 0
    assert sorted(p.relative_to(small).as_posix() for p in small.rglob("*.png")) == [
        "depth/r_0.png", "opacity/r_0.png", "r_0.png"]
    ref = reference(model, poses[0], views.resize_intrinsics(K, 5), BG)
    assert ref["rgb"].shape == (4, 5, 3)
    np.testing.assert_allclose(read_image(small / "r_0.png"), np.clip(ref["rgb"], 0, 1),
                               atol=0.5 / 255 + 1e-4)


def test_impossible_size_is_refused_before_allocating(tmp_path, capsys):
    """100000 x 100000 pixels would need ~200 GB for the image alone: one line, status 2,
    nothing written."""
    make_run(tmp_path / "run")
    out = tmp_path / "out"
    assert main(["render", str(tmp_path / "run"), "--orbit", "3", "--width", "100000",
                 "--height", "100000", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "100000x100000" in err[0] and "GiB" in err[0]
    assert not out.exists() or not any(out.rglob("*.png"))
    from drnerf.errors import UserError
    with pytest.raises(UserError, match="GiB"):
        make_run(tmp_path / "r2").render_camera(np.eye(4), Intrinsics(1e5, 1e5, 5e4, 5e4,
                                                                       100000, 100000))


def test_mp4_video(tmp_path):
    make_run(tmp_path / "run")
    video = tmp_path / "v.mp4"
    assert main(["render", str(tmp_path / "run"), "--orbit", "4", "--width", "15",
                 "--height", "9", "--out", str(tmp_path / "out"), "--video", str(video)]) == 0
    import imageio.v2 as iio2
    with iio2.get_reader(video, format="FFMPEG") as reader:
        assert reader.count_frames() == 4
        assert reader.get_data(0).shape == (10, 16, 3)     # padded to even sizes for H.264


def test_a_video_in_the_new_output_folder_and_a_note_on_earlier_views(tmp_path, capsys):
    """--video may sit in the --out folder the render creates; rendering fewer views into a
    folder of an earlier render names the views it did not write (compare would pair them)."""
    make_run(tmp_path / "run")
    out = tmp_path / "new"
    assert main(["render", str(tmp_path / "run"), "--orbit", "3", "--width", "6", "--out",
                 str(out), "--video", str(out / "o.gif")]) == 0
    assert (out / "o.gif").is_file() and (out / "orbit_002.png").is_file()
    assert "also holds" not in capsys.readouterr().out
    assert main(["render", str(tmp_path / "run"), "--orbit", "1", "--width", "6", "--out",
                 str(out)]) == 0
    assert (f"note: '{out}' also holds 2 view(s) this render did not write (orbit_001, "
            "orbit_002), from an earlier render; drnerf compare of the folder pairs them "
            "too") in capsys.readouterr().out.splitlines()
    _one_line(capsys, ["render", str(tmp_path / "run"), "--orbit", "1", "--out",
                       str(out / "o.gif")], "is a file: give a folder for the rendered views")
    _one_line(capsys, ["render", str(tmp_path / "run"), "--orbit", "1", "--out",
                       str(tmp_path / "n2"), "--video", str(tmp_path / "n3" / "o.gif")],
              "does not exist")


def _one_line(capsys, argv, message):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1, err


# ----------------------------------------------------------------------------- bad input

def test_a_render_never_overwrites_a_datasets_images(tmp_path, capsys):
    """--out DATA/test (the folder the dataset's frames name, its ground truth) is refused in
    one line and leaves the images as they were, also when the frames live in DATA itself; a
    folder of renders inside the dataset is fine, a second time too."""
    data = tmp_path / "data"
    make_dataset(data)
    make_run(tmp_path / "run", data=data)
    before = (data / "test" / "r_0.png").read_bytes()
    assert main(["render", str(tmp_path / "run"), "--split", "test",
                 "--out", str(data / "test")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "would overwrite its ground truth" in err[0]
    assert (data / "test" / "r_0.png").read_bytes() == before
    for _ in range(2):
        assert main(["render", str(tmp_path / "run"), "--split", "test",
                     "--out", str(data / "renders")]) == 0
    assert (data / "renders" / "r_0.png").is_file()
    flat = tmp_path / "flat"                     # frames at the top: ./r_0 beside the JSON
    flat.mkdir()
    write_png(flat / "r_0.png", np.full((8, 10, 4), 0.5, np.float32))
    (flat / "transforms_test.json").write_text(json.dumps({"camera_angle_x": 0.8, "frames": [
        {"file_path": "./r_0", "transform_matrix": np.eye(4).tolist()}]}))
    assert main(["render", str(tmp_path / "run"), "--split", "test", "--data", str(data),
                 "--out", str(flat)]) == 2
    assert "would overwrite its ground truth" in capsys.readouterr().err


def test_mask_and_depth_folders_are_the_datasets_too(tmp_path):
    """The folders a nerfstudio frame's mask_path and depth_file_path name, and masks/ beside
    a COLMAP model, hold the dataset's files as its images do; a folder the frames do not
    name does not."""
    ns = tmp_path / "ns"
    for sub in ("images", "masks", "depths", "renders"):
        (ns / sub).mkdir(parents=True)
        write_png(ns / sub / "a.png", np.full((4, 4, 3), 0.5, np.float32))
    (ns / "transforms.json").write_text(json.dumps({"frames": [
        {"file_path": "images/a.png", "mask_path": "masks/a.png",
         "depth_file_path": "depths/a.png", "transform_matrix": np.eye(4).tolist()}]}))
    for sub in ("images", "masks", "depths"):
        assert views.inside_dataset(ns / sub) == ns.resolve()
    assert views.inside_dataset(ns / "renders") is None
    cm = tmp_path / "colmap"
    (cm / "sparse" / "0").mkdir(parents=True)
    (cm / "masks").mkdir()
    write_png(cm / "masks" / "a.png", np.full((4, 4, 3), 1.0, np.float32))
    assert views.inside_dataset(cm / "masks") == cm.resolve()


@pytest.mark.parametrize("extra, message", [
    (["--video", "clip.avi"], "mp4 or .gif"),
    (["--orbit", "0"], "positive number of frames"),
    (["--orbit", "2", "--width", "0"], "--width must be a positive"),
    (["--split", "test"], "not found"),
    (["--split", "test", "--orbit", "3"], "give one of --split, --orbit and --poses"),
    (["--orbit", "2", "--elevation", "90"], "--elevation"),
    (["--orbit", "100000000"], "at most 100000 frames"),
    (["--orbit", "2", "--radius", "inf"], "--radius must be a positive distance"),
    (["--orbit", "2", "--fps", "0"], "--fps must be a positive"),
    (["--orbit", "2", "--fps", "nan", "--video", "v.gif"], "--fps must be a positive"),
    (["--orbit", "2", "--n-samples", "100000000"], "--n-samples must be in [1, 65536]"),
    (["--orbit", "2", "-D", "spp=4"], "-D sets a parameter of the --scene file"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, extra, message):
    make_run(tmp_path / "run", data=tmp_path / "missing")
    out = tmp_path / "out"
    rc = main(["render", str(tmp_path / "run"), "--out", str(out)] + extra)
    err = capsys.readouterr().err
    assert rc == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not out.exists() or not any(out.iterdir())


def test_refusals_of_the_output_come_before_any_frame_or_line(tmp_path, capsys):
    """A --video that is a folder is refused before a frame is rendered, and a refused --out
    prints only its error (no "rendering ..." line before it)."""
    make_run(tmp_path / "run", data=tmp_path / "missing")
    (tmp_path / "v.mp4").mkdir()
    out = tmp_path / "out"
    assert main(["render", str(tmp_path / "run"), "--orbit", "2", "--out", str(out),
                 "--video", str(tmp_path / "v.mp4")]) == 2
    got = capsys.readouterr()
    assert "is a folder: give the video's file name" in got.err and not out.exists()
    (tmp_path / "file").write_text("x")
    assert main(["render", str(tmp_path / "run"), "--orbit", "2", "--out",
                 str(tmp_path / "file")]) == 2
    got = capsys.readouterr()
    assert "rendering" not in got.out and len(got.err.strip().splitlines()) == 1
    assert "is a file" in got.err


def test_missing_run_exits_2(tmp_path, capsys):
    assert main(["render", str(tmp_path / "nope"), "--orbit", "2", "--out", str(tmp_path)]) == 2
    assert "no checkpoint" in capsys.readouterr().err


# ----------------------------------------------------------------------------- helpers

def test_colour_conversions_by_hand():
    rgb = np.array([[[0.25, 0.25, 0.25]]], np.float32)   # premultiplied, a = 0.5
    a = np.array([[0.5]], np.float32)
    # sRGB run: straight 0.5 -> linear 0.214041 -> premultiplied 0.107021
    np.testing.assert_allclose(views.linear_premultiplied(rgb, a, "srgb"), 0.107021, atol=1e-5)
    np.testing.assert_allclose(views.linear_premultiplied(rgb, a, "linear"), 0.25)
    # display: 0.25 + (1 - 0.5) * 1 = 0.75; a linear run is then sRGB-encoded: 0.880825
    np.testing.assert_allclose(views.display_rgb(rgb, a, BG, "srgb"), 0.75, atol=1e-6)
    np.testing.assert_allclose(views.display_rgb(rgb, a, BG, "linear"), 0.880825, atol=1e-5)
    np.testing.assert_allclose(views.display_rgb(rgb, a, (0, 0, 0), "srgb"), 0.25, atol=1e-6)


def test_depth_colormap_range_and_background():
    depth = np.array([[2.0, 3.0, 4.0, 9.0]], np.float32)
    opacity = np.array([[1.0, 1.0, 1.0, 0.0]], np.float32)
    img = views.depth_colormap(depth, opacity, lo=2.0, hi=4.0)
    from matplotlib import colormaps
    turbo = colormaps["turbo"]
    np.testing.assert_allclose(img[0, 0], turbo(0.0)[:3], atol=1e-6)
    np.testing.assert_allclose(img[0, 1], turbo(0.5)[:3], atol=1e-6)
    np.testing.assert_allclose(img[0, 2], turbo(1.0)[:3], atol=1e-6)
    np.testing.assert_allclose(img[0, 3], (1.0, 1.0, 1.0))           # empty pixel: white


def test_resize_intrinsics_by_hand():
    K = Intrinsics(50.0, 50.0, 50.0, 40.0, 100, 80)
    assert views.resize_intrinsics(K, 50) == Intrinsics(25.0, 25.0, 25.0, 20.0, 50, 40)
    assert views.resize_intrinsics(K, height=20) == Intrinsics(12.5, 12.5, 12.5, 10.0, 25, 20)
    assert views.resize_intrinsics(K) is K
    # another aspect keeps square pixels and the horizontal field of view (no stretching);
    # the principal point keeps its place
    assert views.resize_intrinsics(K, 200, 80) == Intrinsics(100.0, 100.0, 100.0, 40.0, 200, 80)
    assert views.resize_intrinsics(K, 100, 160) == Intrinsics(50.0, 50.0, 50.0, 80.0, 100, 160)
    # a rounded side: the focal lengths follow the given one, so the pixels stay square
    K2 = views.resize_intrinsics(K, 33)
    assert (K2.width, K2.height) == (33, 26) and K2.fx == K2.fy == 16.5
    assert views.resize_intrinsics(K, height=27).fx == views.resize_intrinsics(K, height=27).fy


def test_orbit_views_look_at_the_target():
    K = Intrinsics.from_camera_angle_x(0.8, 8, 8)
    vs = views.orbit_views(4, 30.0, 2.0, K, target=(0.5, 0, 0))
    for v in vs:
        centre = v.c2w[:3, 3]
        np.testing.assert_allclose(np.linalg.norm(centre - [0.5, 0, 0]), 2.0)
        np.testing.assert_allclose(-v.c2w[:3, 2], ([0.5, 0, 0] - centre) / 2.0, atol=1e-12)
        np.testing.assert_allclose(np.degrees(np.arcsin((centre[2]) / 2.0)), 30.0)
    np.testing.assert_allclose(vs[0].c2w, look_at(vs[0].c2w[:3, 3], (0.5, 0, 0)))


# ----------------------------------------------------------------------------- example script

def test_example_camera_derivative_matches_finite_differences(tmp_path):
    """scripts/example_camera_derivative.py on a tiny box-bounded hash-grid run."""
    from drnerf.bounds import SceneBounds
    from drnerf.hashgrid import HashGridConfig, HashGridField
    from drnerf.model import Model
    from drnerf.occupancy import OccupancyConfig

    example = load_script("example_camera_derivative")

    cfg = HashGridConfig(n_levels=2, log2_table_size=10, base_resolution=4,
                         finest_resolution=8, density_hidden=8, geo_features=4,
                         colour_hidden=8, colour_layers=1, sh_degree=2,
                         occupancy=OccupancyConfig(resolution=8, n_samples=32),
                         target_samples=1024, aabb_min=BOX[0], aabb_max=BOX[1], seed=2)
    Model(HashGridField(cfg), None, SceneBounds(aabb=BOX)).save(tmp_path, 1)
    args = example.parse_args([str(tmp_path), "--res", "16", "--radius", "3.0"])
    res = example.camera_derivative(tmp_path, tmp_path, args)
    assert res["rel_error"] < 0.02
    from drnerf.io import read_exr
    exr = read_exr(tmp_path / "dI_dx.exr")
    np.testing.assert_allclose(exr["R"], res["deriv"][..., 0])
    assert np.abs(exr["R"]).max() > 1e-3
    assert read_image(tmp_path / "dI_dx.png").shape == (16, 16, 3)
    assert read_image(tmp_path / "render.png").shape == (16, 16, 3)


# ----------------------------------------------------------------------------- demo

def test_demo_bad_input_exits_2(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--res", "4"]) == 2
    assert "--res" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path), "--scene", str(tmp_path / "none.xml")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path), "--max-time", "0"]) == 2
    assert main(["demo", "--out", str(tmp_path), "--frames", "100000000"]) == 2
    assert "--frames must be in [1, 100000]" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_an_interrupted_demo_stops_with_its_run_kept(tmp_path, capsys, monkeypatch):
    """Ctrl-C during the demo's training: the checkpoint is written, the demo says where the
    run is and how to go on, and exits 130 without evaluating; the next demo into the same
    folder trains a new run (nothing of the old checkpoint stays) and evaluates it."""
    from drnerf.train import Trainer

    xml = tmp_path / "ball.xml"
    xml.write_text('<scene version="3.0.0"><emitter type="constant"/><shape type="sphere">'
                   '<bsdf type="diffuse"/></shape></scene>')
    original = Trainer.run

    def interrupted(self, *a, **kw):
        self._stop = "SIGINT"                  # as the SIGINT handler sets it
        return original(self, *a, **kw)

    monkeypatch.setattr(Trainer, "run", interrupted)
    out = tmp_path / "demo"
    args = ["demo", "--scene", str(xml), "--out", str(out), "--res", "8", "--spp", "1",
            "--iters", "3", "--frames", "1", "--no-progress"]
    assert main(args) == 130
    text = capsys.readouterr().out
    assert f"demo interrupted at step 0: the run is in {out / 'run'}" in text
    assert (out / "run" / "checkpoint.json").is_file()
    assert not (out / "run" / "eval_test.json").exists() and not (out / "demo.json").exists()
    monkeypatch.setattr(Trainer, "run", original)
    assert main(args) == 0
    assert json.loads((out / "run" / "checkpoint.json").read_text())["step"] == 3
    assert json.loads((out / "run" / "eval_test.json").read_text())["step"] == 3


@pytest.mark.slow
def test_demo_end_to_end_tiny(tmp_path):
    """The whole demo at 16x16 with a few seconds of training (about a minute on 2 cores)."""
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--res", "16", "--spp", "4", "--max-time", "8",
               "--frames", "2", "--no-progress"])
    assert rc == 0
    summary = json.loads((out / "demo.json").read_text())
    evaluation = json.loads((out / "run" / "eval_test.json").read_text())
    assert summary["test_psnr"] == evaluation["psnr"] and evaluation["n_views"] == 10
    # better than the best constant image (every pixel the mean test colour), which an
    # untrained field cannot beat
    from drnerf.loaders import load_dataset
    from drnerf.metrics import psnr
    gt = np.clip(load_dataset(out / "data" / "lego_16px", "test").composited((1.0, 1.0, 1.0)),
                 0, 1)
    constant = psnr(gt, np.broadcast_to(gt.mean(axis=(0, 1, 2)), gt.shape))
    assert summary["test_psnr"] > constant + 1.0, (summary["test_psnr"], constant)
    assert (out / "orbit.mp4").is_file() and (out / "orbit" / "orbit_001.exr").is_file()
    assert (out / "data" / "lego_16px" / "transforms_train.json").is_file()
    # the cached dataset is reused by a second run
    rc = main(["demo", "--out", str(out), "--res", "16", "--spp", "4", "--iters", "2",
               "--frames", "1", "--no-progress"])
    assert rc == 0 and json.loads((out / "demo.json").read_text())["timings_s"]["dataset_s"] < 5


def test_no_background_writes_straight_alpha_rgba(tmp_path):
    model = make_run(tmp_path / "run")
    out = tmp_path / "out"
    assert main(["render", str(tmp_path / "run"), "--orbit", "1", "--width", "8", "--height",
                 "8", "--bg", "none", "--out", str(out)]) == 0
    png = read_image(out / "orbit_000.png")
    K = views.resize_intrinsics(Intrinsics.from_camera_angle_x(views.DEFAULT_ANGLE_X, 200, 200), 8, 8)
    ref = reference(model, orbit_poses(1, 30.0, 4.0)[0], K, None)
    a = ref["opacity"]
    np.testing.assert_allclose(png[..., 3], a, atol=0.5 / 255 + 1e-4)
    seen = a > 0.2
    assert seen.sum() >= 4
    straight = ref["rgb"] / np.maximum(a, 1e-4)[..., None]
    np.testing.assert_allclose(png[..., :3][seen], np.clip(straight, 0, 1)[seen], atol=0.5 / 255 + 1e-4)


def test_an_orbit_whose_dataset_is_gone_says_so(tmp_path, capsys):
    """The run records a dataset folder that no longer exists: the orbit falls back to +Z
    about the box's centre and one line says why."""
    make_run(tmp_path / "run", data=tmp_path / "gone")
    assert main(["render", str(tmp_path / "run"), "--orbit", "1", "--width", "8", "--height",
                 "8", "--out", str(tmp_path / "out")]) == 0
    out = capsys.readouterr().out
    assert f"note: the run's dataset '{tmp_path / 'gone'}' was not found" in out


def test_orbit_without_recorded_framing_keeps_the_z_up_defaults(tmp_path):
    """A dataset with no dataset.json: up +Z, target the box centre, radius the mean camera
    distance (3, make_dataset's circle); passing that up changes no bit of the poses."""
    from drnerf.bounds import SceneBounds
    from drnerf.loaders import load_dataset

    poses, K = make_dataset(tmp_path / "data", n=3)
    d = views.orbit_defaults(load_dataset(tmp_path / "data", "test"), SceneBounds(aabb=BOX))
    np.testing.assert_array_equal(d["up"], [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(d["target"], [0.0, 0.0, 0.0])
    assert d["radius"] == pytest.approx(3.0, rel=1e-12) and d["K"] == K
    with_up = views.orbit_views(5, 30.0, d["radius"], K, d["target"], d["up"])
    without = views.orbit_views(5, 30.0, d["radius"], K, d["target"])
    for a, b in zip(with_up, without):
        assert np.array_equal(a.c2w, b.c2w)
    np.testing.assert_array_equal(without[0].c2w, orbit_poses(5, 30.0, d["radius"])[0])
    no_data = views.orbit_defaults(None, None)
    assert no_data["radius"] == 4.0 and no_data["K"].width == 200
    np.testing.assert_array_equal(no_data["up"], [0.0, 0.0, 1.0])


def test_corrupt_recorded_framing_is_one_line(tmp_path):
    from drnerf.errors import UserError
    from drnerf.loaders import load_dataset

    make_dataset(tmp_path / "data", n=2)
    (tmp_path / "data" / "dataset.json").write_text(json.dumps(
        {"format": "drnerf-dataset/1", "framing": {"up": [0, 0, 0], "center": [0, 0, 0],
                                                    "radius": 2, "near": 1, "far": 3,
                                                    "sphere_radius": 1}}))
    with pytest.raises(UserError, match="non-zero up"):
        views.orbit_defaults(load_dataset(tmp_path / "data", "test"))


def test_a_plugins_own_error_is_the_line_mitsuba_reports():
    """Mitsuba wraps an exception raised in a Python plugin's constructor with its traceback;
    the user gets the exception's own line. A message without one is squashed to a line."""
    from drnerf.scene_sensors import plugin_error

    text = ('[xml.cpp] failed to instantiate unknown plugin of type "nerf": Traceback (most '
            'recent call last):\n  File "integrator.py", line 80, in __init__\n    raise '
            "ValueError(...)\nValueError: integrator 'nerf': needs an RGB variant (e.g. "
            "llvm_ad_rgb), the active one is llvm_ad_spectral\n")
    assert plugin_error(text) == ("integrator 'nerf': needs an RGB variant (e.g. llvm_ad_rgb), "
                                  "the active one is llvm_ad_spectral")
    assert plugin_error("a  plain\nmessage " + "x" * 300) == ("a plain message " + "x" * 300)[:200]
