"""`drnerf dataset`: geometry checked end to end on the analytic scene, file formats, resume,
shards and bad input."""
import hashlib
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from drnerf.camera import Intrinsics, mitsuba_sensor_dict, rays_numpy
from drnerf.cli import main
from drnerf.dataset import DatasetConfig, camera_poses, generate_dataset
from drnerf.io import linear_to_srgb, read_exr
from script_module import load_script

ROOT = Path(__file__).resolve().parent.parent
ANALYTIC_XML = ROOT / "scenes" / "analytic.xml"


def _make_scenes_module():
    return load_script("make_scenes")


ANALYTIC = _make_scenes_module().ANALYTIC


# ---------------------------------------------------------------------------------------------
# float64 ray casting of the analytic scene (values from scenes/README.md)
# ---------------------------------------------------------------------------------------------

def _ray_sphere(o, d, centre, radius):
    """Nearest t > 0 of |o + t d - c| = r for unit d, inf where missed. o, d: (N, 3)."""
    oc = o - np.asarray(centre)
    b = np.sum(oc * d, axis=-1)
    disc = b * b - (np.sum(oc * oc, axis=-1) - radius**2)
    s = np.sqrt(np.maximum(disc, 0.0))
    t = np.where(-b - s > 0, -b - s, -b + s)
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _ray_box(o, d, centre, half, rot_z_deg):
    """Slab test in the box's frame (rotated by rot_z_deg about +Z): nearest t > 0 or inf."""
    c, s = math.cos(math.radians(rot_z_deg)), math.sin(math.radians(rot_z_deg))
    r = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    ol, dl = (o - np.asarray(centre)) @ r, d @ r  # R^T applied to row vectors
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-np.asarray(half) - ol) / dl, (np.asarray(half) - ol) / dl
    t_near = np.max(np.minimum(t1, t2), axis=-1)
    t_far = np.min(np.maximum(t1, t2), axis=-1)
    t = np.where(t_near > 0, t_near, t_far)
    return np.where((t_near <= t_far) & (t_far > 0), t, np.inf)


def analytic_depth(o, d):
    """(t, object id) of the nearest hit among ANALYTIC's shapes; t = inf, id = -1 if none."""
    ts = [_ray_sphere(o, d, c, r) for c, r in ANALYTIC["spheres"].values()]
    ts += [_ray_box(o, d, c, h, rz) for c, h, rz in ANALYTIC["boxes"].values()]
    ts = np.stack(ts)
    ident = np.where(np.isfinite(ts.min(axis=0)), ts.argmin(axis=0), -1)
    return ts.min(axis=0), ident


def depth_check(out: Path, pixel_offset=0.5, mirror=False):
    """Compare every view's EXR depth with ray casting from transforms_*.json.

    Interior pixels (3x3 neighbourhood on one object, or all background) must agree on the hit
    mask and, where hit, on depth. Returns (max depth error, mask disagreements, pixels checked).
    """
    worst, mask_bad, checked = 0.0, 0, 0
    for split in ("train", "val", "test"):
        meta = json.loads((out / f"transforms_{split}.json").read_text())
        for frame in meta["frames"]:
            exr = read_exr(out / (frame["file_path"] + ".exr"))
            h, w = exr["Z"].shape
            K = Intrinsics.from_camera_angle_x(meta["camera_angle_x"], w, h)
            c2w = np.array(frame["transform_matrix"])
            if mirror:
                c2w = c2w @ np.diag([-1.0, 1.0, 1.0, 1.0])
            i, j = np.meshgrid(np.arange(w), np.arange(h))
            o, d = rays_numpy(c2w, K, i.ravel() + pixel_offset, j.ravel() + pixel_offset)
            t, ident = (a.reshape(h, w) for a in analytic_depth(o, d))
            pad = np.pad(ident, 1, mode="edge")
            interior = np.all([pad[1 + a:h + 1 + a, 1 + b:w + 1 + b] == ident
                               for a in (-1, 0, 1) for b in (-1, 0, 1)], axis=0)
            hit_ref, hit_exr = np.isfinite(t), exr["Z"] > 0
            mask_bad += int(np.sum(interior & (hit_ref != hit_exr)))
            both = interior & hit_ref & hit_exr
            if both.any():
                worst = max(worst, float(np.abs(exr["Z"][both] - t[both]).max()))
            checked += int(both.sum())
    return worst, mask_bad, checked


@pytest.fixture(scope="module")
def analytic_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("analytic")
    cfg = DatasetConfig(str(ANALYTIC_XML), str(out), n_train=3, n_val=1, n_test=2, width=32,
                        height=32, spp=4, seed=3, radius=4.0, center="0,0,0", up="z")
    summary = generate_dataset(cfg, progress=False)
    assert summary["complete"] and summary["rendered"] == 6
    return cfg, out


# ---------------------------------------------------------------------------------------------
# Geometry end to end
# ---------------------------------------------------------------------------------------------

def test_committed_scenes_match_their_generator(tmp_path):
    """Every file the generator writes is committed as written, and every committed scene
    loads in Mitsuba (a duplicate id or a missing file would stop it)."""
    import mitsuba as mi

    from drnerf.dataset import load_scene

    _make_scenes_module().main(["--out", str(tmp_path)])
    names = sorted(p.name for p in tmp_path.glob("*.xml"))
    assert names == sorted(p.name for p in (ROOT / "scenes").glob("*.xml"))
    assert {"lego.xml", "street.xml", "garden.xml"} <= set(names)
    for name in names + ["meshes/cylinder.obj"]:
        assert (tmp_path / name).read_text() == (ROOT / "scenes" / name).read_text(), name
    for name in names:
        assert isinstance(load_scene(ROOT / "scenes" / name), mi.Scene), name
    new, old = (read_exr(p / "textures" / "studio.exr") for p in (tmp_path, ROOT / "scenes"))
    assert set(new) == set(old) == {"R", "G", "B"}
    for c in "RGB":
        np.testing.assert_array_equal(new[c], old[c])


def test_analytic_depth_matches_ray_casting(analytic_dataset):
    _, out = analytic_dataset
    worst, mask_bad, checked = depth_check(out)
    assert checked > 6 * 32 * 32 * 0.2  # a quarter of all pixels are interior hits
    assert mask_bad == 0
    assert worst < 1e-3


@pytest.mark.parametrize("wrong", [dict(pixel_offset=0.0), dict(mirror=True)],
                         ids=["off-by-half-pixel", "mirrored"])
def test_wrong_camera_fails_the_depth_check(analytic_dataset, wrong):
    _, out = analytic_dataset
    worst, mask_bad, _ = depth_check(out, **wrong)
    assert worst > 1e-2 and mask_bad > 0


def test_non_square_full_sphere_dataset_matches_ray_casting(tmp_path):
    assert main(["dataset", str(ANALYTIC_XML), "--out", str(tmp_path), "--train", "3", "--val", "1",
                 "--test", "1", "--width", "40", "--height", "24", "--spp", "1", "--sphere",
                 "--fov-x", "50", "--radius", "3.5", "--seed", "11", "--quiet"]) == 0
    worst, mask_bad, checked = depth_check(tmp_path)
    assert checked > 500 and mask_bad == 0 and worst < 1e-3
    tf = json.loads((tmp_path / "transforms_train.json").read_text())
    assert tf["camera_angle_x"] == pytest.approx(math.radians(50.0))
    eyes = np.array([f["transform_matrix"] for f in tf["frames"]])[:, :3, 3]
    # cameras at the radius from the box centre (0, 0, -0.05)
    np.testing.assert_allclose(np.linalg.norm(eyes - [0.0, 0.0, -0.05], axis=-1), 3.5, atol=1e-6)


def test_cameras_are_seeded_and_cover_the_sphere():
    from drnerf.framing import Framing

    framing = Framing(up=(0.0, 0.0, 1.0), center=(0.0, 0.0, 0.0), radius=4.0, near=2.0, far=6.0,
                      sphere_radius=1.0)

    def poses(**kw):
        return camera_poses(DatasetConfig("s.xml", "o", n_train=200, n_val=5, n_test=4, **kw),
                            framing)

    a, b, c = poses(seed=1), poses(seed=1), poses(seed=2)
    np.testing.assert_array_equal(a["train"], b["train"])
    assert np.abs(a["train"] - c["train"]).max() > 0.1
    assert np.abs(a["train"][:5] - a["val"]).max() > 0.1  # val views are not train views
    z_half = a["train"][:, 2, 3] / 4.0
    z_full = poses(seed=1, sphere=True)["train"][:, 2, 3] / 4.0
    # uniform on the (hemi)sphere: z = sin(elevation) uniform on [0, 1] or [-1, 1]
    assert z_half.min() >= 0 and abs(z_half.mean() - 0.5) < 0.06
    assert z_full.min() < -0.5 and abs(z_full.mean()) < 0.1
    # test orbit: 4 views, 90 degrees apart in azimuth
    np.testing.assert_allclose(a["test"][:, :2, 3] / (4.0 * math.cos(math.radians(30))),
                               [[1, 0], [0, 1], [-1, 0], [0, -1]], atol=1e-12)


def test_scene_files_load_with_shapes():
    from drnerf.dataset import load_scene

    counts = {name: len(load_scene(ROOT / "scenes" / f"{name}.xml").shapes())
              for name in ("lego", "glossy", "analytic", "community")}
    # lego: ~270 parts; its meshes are merged per material by Mitsuba's 'merge' shape
    assert counts["analytic"] == 5 and counts["glossy"] == 7 and counts["lego"] == 40
    assert counts["community"] == 5
    for name in counts:
        bbox = load_scene(ROOT / "scenes" / f"{name}.xml").bbox()
        assert np.all(np.abs(np.array(bbox.min)) <= 1.5) and np.all(np.abs(np.array(bbox.max)) <= 1.5)


# ---------------------------------------------------------------------------------------------
# Files: layout, poses, images, alpha
# ---------------------------------------------------------------------------------------------

def test_dataset_loads_back_with_matching_poses_and_images(analytic_dataset):
    from drnerf.io import srgb_to_linear
    from drnerf.loaders import load_dataset

    from drnerf.dataset import load_scene, scene_framing

    cfg, out = analytic_dataset
    poses = camera_poses(cfg, scene_framing(cfg, load_scene(cfg.scene)))
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["spp"] == 4 and meta["seed"] == 3 and (meta["width"], meta["height"]) == (32, 32)
    assert meta["scene_sha256"] == hashlib.sha256(ANALYTIC_XML.read_bytes()).hexdigest()
    assert set(meta["versions"]) == {"drnerf", "mitsuba", "drjit"}
    # near/far: radius 4 -/+ (|(1.2, 1.2, 0.6)| + 0.05) = 4 -/+ (1.8 + 0.05)
    assert (meta["near"], meta["far"]) == pytest.approx((2.15, 5.85), abs=1e-6)
    np.testing.assert_allclose(meta["aabb"], [[-1.2, -1.2, -0.6], [1.2, 1.2, 0.5]], atol=1e-6)
    for split in ("train", "val", "test"):
        tf = json.loads((out / f"transforms_{split}.json").read_text())
        assert tf["camera_angle_x"] == pytest.approx(math.radians(cfg.fov_x_deg))
        assert [f["file_path"] for f in tf["frames"]] == [f"./{split}/r_{k}" for k in range(len(poses[split]))]
        srgb = load_dataset(out, split)
        linear = load_dataset(out, split, colorspace="linear")
        np.testing.assert_array_equal(srgb.c2w, poses[split])
        assert srgb.intrinsics[0] == cfg.intrinsics and (srgb.near, srgb.far) == (meta["near"], meta["far"])
        for k in range(len(poses[split])):
            png = iio.imread(out / split / f"r_{k}.png")
            assert png.shape == (32, 32, 4) and png.dtype == np.uint8
            np.testing.assert_allclose(srgb.images[k], png / 255.0, atol=1e-6)
            # EXR (linear, unpremultiplied by the loader) and PNG (clipped to 1) hold the same picture
            seen = linear.images[k, ..., 3] > 0.2
            np.testing.assert_allclose(np.clip(linear.images[k][seen][:, :3], 0, 1),
                                       srgb_to_linear(png[seen][:, :3] / 255.0), atol=0.01)
    # train cameras on the upper hemisphere at the radius; test cameras on the 30 degree orbit
    eyes = poses["train"][:, :3, 3]
    np.testing.assert_allclose(np.linalg.norm(eyes, axis=-1), 4.0)
    assert np.all(eyes[:, 2] >= 0)
    np.testing.assert_allclose(poses["test"][:, 2, 3], 4.0 * math.sin(math.radians(30.0)))


def test_png_alpha_is_straight_and_background_transparent(analytic_dataset):
    _, out = analytic_dataset
    partial_seen = 0
    for k in range(3):
        png = iio.imread(out / "train" / f"r_{k}.png").astype(np.float64) / 255.0
        exr = read_exr(out / "train" / f"r_{k}.exr")
        a = exr["A"].astype(np.float64)
        rgb = np.stack([exr[c] for c in "RGB"], axis=-1).astype(np.float64)
        np.testing.assert_allclose(png[..., 3], a, atol=0.5 / 255 + 1e-3)
        seen = a > 0.2
        straight = linear_to_srgb(np.clip(rgb / np.maximum(a, 1e-12)[..., None], 0, 1))
        np.testing.assert_allclose(png[..., :3][seen], straight[seen], atol=2.5 / 255)
        # at partly covered pixels a premultiplied PNG would be visibly darker
        partial = (a > 0.2) & (a < 0.8)
        premult = linear_to_srgb(np.clip(rgb, 0, 1))
        if partial.any():
            assert np.abs(png[..., :3][partial] - premult[partial]).max() > 0.05
        partial_seen += int(partial.sum())
        # pixels whose 3x3 neighbourhood of centres all miss are fully transparent
        pad = np.pad(exr["Z"] == 0, 1, mode="edge")
        empty = np.all([pad[1 + u:33 + u, 1 + v:33 + v] for u in (-1, 0, 1) for v in (-1, 0, 1)], axis=0)
        assert empty.sum() > 100 and np.all(png[..., 3][empty] == 0)
        assert png[0, 0, 3] == 0.0 and exr["Z"][0, 0] == 0.0  # corner: background
    assert partial_seen > 0


def test_exr_normals_are_unit_where_hit(analytic_dataset):
    _, out = analytic_dataset
    exr = read_exr(out / "test" / "r_0.exr")
    n = np.stack([exr[f"N.{c}"] for c in "XYZ"], axis=-1)
    hit = exr["Z"] > 0
    np.testing.assert_allclose(np.linalg.norm(n[hit], axis=-1), 1.0, atol=2e-3)
    assert np.all(n[~hit] == 0)
    # the base's top face (z = -0.5) is seen from above on the 30 degree orbit: normal +Z
    assert np.sum(n[hit][:, 2] > 0.999) > 20


# ---------------------------------------------------------------------------------------------
# Resume, shards, settings
# ---------------------------------------------------------------------------------------------

ARGS = ["--train", "6", "--val", "1", "--test", "1", "--res", "32", "--spp", "1024", "--seed", "5",
        "--radius", "4", "--center", "0,0,0", "--quiet"]


def _files(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and not p.name.startswith(".")}


@pytest.fixture(scope="module")
def reference_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("reference")
    assert main(["dataset", str(ANALYTIC_XML), "--out", str(out)] + ARGS) == 0
    return out


def test_killed_run_resumes_to_identical_files(reference_dataset, tmp_path, capsys):
    out = tmp_path / "ds"
    proc = subprocess.Popen([sys.executable, "-m", "drnerf", "dataset", str(ANALYTIC_XML), "--out",
                             str(out)] + ARGS, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 60
        while not (out / "train" / "r_0.png").exists() and proc.poll() is None and time.time() < deadline:
            time.sleep(0.005)
        proc.kill()
    finally:
        proc.wait()
    done = len(list(out.glob("*/r_*.png")))
    assert 1 <= done < 8, "the kill should land mid-run"
    assert not list(out.glob("transforms_*.json")) and not (out / "dataset.json").exists()
    # training on the unfinished folder says what it is and how to finish it
    assert main(["train", str(out), "--out", str(tmp_path / "run")]) == 2
    assert "is a drnerf dataset that is not finished" in capsys.readouterr().err
    assert main(["dataset", str(ANALYTIC_XML), "--out", str(out)] + ARGS) == 0
    assert _files(out) == _files(reference_dataset)


def test_shards_complete_the_same_dataset(reference_dataset, tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["dataset", str(ANALYTIC_XML), "--out", str(out), "--shard", "1/3"] + ARGS) == 0
    assert sorted(p.relative_to(out).as_posix() for p in out.glob("*/r_*.png")) == \
        ["test/r_0.png", "train/r_1.png", "train/r_4.png"]  # global views 1, 4, 7
    assert not (out / "transforms_train.json").exists()
    assert "still missing" in capsys.readouterr().err
    for shard in ("0/3", "2/3"):
        assert main(["dataset", str(ANALYTIC_XML), "--out", str(out), "--shard", shard] + ARGS) == 0
    assert _files(out) == _files(reference_dataset)
    # a finished dataset re-runs as a no-op
    assert main(["dataset", str(ANALYTIC_XML), "--out", str(out)] + ARGS) == 0
    assert "rendered 0 views, skipped 8" in capsys.readouterr().out


def test_rerun_removes_temp_files_a_killed_run_left(reference_dataset, tmp_path):
    out = tmp_path / "ds"
    stale = [out / "train" / ".r_2.k3j4.tmp.exr", out / "test" / ".r_0.x9.tmp.png"]
    (out / "train").mkdir(parents=True)
    (out / "test").mkdir()
    for f in stale:
        f.write_bytes(b"half-written")
    assert main(["dataset", str(ANALYTIC_XML), "--out", str(out)] + ARGS) == 0
    assert not any(f.exists() for f in stale)
    assert _files(out) == _files(reference_dataset)


def test_resume_with_other_settings_is_refused(reference_dataset, capsys):
    changed = [a if a != "1024" else "512" for a in ARGS]
    assert main(["dataset", str(ANALYTIC_XML), "--out", str(reference_dataset)] + changed) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "other settings (spp differ)" in err


def test_test_split_renders_with_its_own_samples(tmp_path, capsys):
    """--test-spp N: the test views are the ones --spp N renders (same seeds), the training and
    validation views those of --spp; dataset.json records both; resuming without it is refused."""
    base = ["--train", "1", "--val", "1", "--test", "1", "--res", "16", "--seed", "5",
            "--radius", "4", "--center", "0,0,0", "--quiet"]
    runs = {"mixed": ["--spp", "4", "--test-spp", "64"], "high": ["--spp", "64"],
            "low": ["--spp", "4"]}
    for name, extra in runs.items():
        assert main(["dataset", str(ANALYTIC_XML), "--out", str(tmp_path / name)]
                    + base + extra) == 0
    f = {name: _files(tmp_path / name) for name in runs}
    for ext in ("png", "exr"):
        assert f["mixed"][f"test/r_0.{ext}"] == f["high"][f"test/r_0.{ext}"]
        assert f["mixed"][f"test/r_0.{ext}"] != f["low"][f"test/r_0.{ext}"]
        for view in ("train/r_0", "val/r_0"):
            assert f["mixed"][f"{view}.{ext}"] == f["low"][f"{view}.{ext}"]
    meta = {name: json.loads(f[name]["dataset.json"]) for name in runs}
    assert (meta["mixed"]["spp"], meta["mixed"]["test_spp"]) == (4, 64)
    assert (meta["low"]["spp"], meta["low"]["test_spp"]) == (4, 4)
    capsys.readouterr()
    assert main(["dataset", str(ANALYTIC_XML), "--out", str(tmp_path / "mixed")]
                + base + ["--spp", "4"]) == 2
    assert "other settings (test_spp differ)" in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------
# Bad input: one line, exit status 2
# ---------------------------------------------------------------------------------------------

def _bad(tmp_path, capsys, argv, expect):
    assert main(["dataset"] + argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("drnerf: error:"), err
    assert expect in err, err
    return err


def test_bad_scene_files(tmp_path, capsys):
    out = ["--out", str(tmp_path / "o")]
    _bad(tmp_path, capsys, [str(tmp_path / "nope.xml")] + out, "does not exist")
    broken = tmp_path / "broken.xml"
    broken.write_text('<scene version="3.0.0">\n  <shape type="sphere">\n</scene>\n')
    err = _bad(tmp_path, capsys, [str(broken)] + out, "Mitsuba cannot load scene")
    assert len(err) < 400
    empty = tmp_path / "empty.xml"
    empty.write_text('<scene version="3.0.0"><emitter type="constant"/></scene>')
    _bad(tmp_path, capsys, [str(empty)] + out, "has no shapes")
    zero = tmp_path / "zero.xml"        # Mitsuba loads a film of width 0 without a word
    zero.write_text('<scene version="3.0.0"><default name="w" value="0"/><shape type="sphere"/>'
                    '<emitter type="constant"/><sensor type="perspective">'
                    '<float name="fov" value="45"/><film type="hdrfilm">'
                    '<integer name="width" value="$w"/><integer name="height" value="180"/>'
                    '</film></sensor></scene>')
    _bad(tmp_path, capsys, [str(zero)] + out, "sensor 0's film is 0x180 pixels; give its film a "
                                              "width and a height of at least 1")
    assert not (tmp_path / "o").exists()
    lamp = tmp_path / "lamp.xml"         # the only shape is an area light: hidden, see-through
    lamp.write_text('<scene version="3.0.0"><shape type="rectangle"><emitter type="area"/>'
                    '</shape></scene>')
    _bad(tmp_path, capsys, [str(lamp)] + out, "no shape of it can be seen: the shapes that emit "
                                              "light are hidden from camera rays")
    ghost = tmp_path / "ghost.xml"       # a null BSDF with no medium inside
    ghost.write_text('<scene version="3.0.0"><emitter type="constant"/><shape type="sphere">'
                     '<bsdf type="null"/></shape></scene>')
    _bad(tmp_path, capsys, [str(ghost)] + out, "no shape of it can be seen: a null BSDF without "
                                               "a medium lets every ray through")
    assert not (tmp_path / "o").exists()
    assert main(["dataset", str(lamp), "--show-emitters", "--res", "8", "--train", "1", "--val",
                 "1", "--test", "1", "--spp", "1", "--quiet"] + out) == 0


@pytest.mark.parametrize("argv,expect", [
    (["--res", "0"], "--width/--res must be a positive integer"),
    (["--width", "-3"], "--width/--res must be a positive integer"),
    (["--spp", "0"], "--spp must be a positive integer"),
    (["--train", "0"], "--train must be a positive integer"),
    (["--test", "-1"], "--test must be a positive integer"),
    (["--fov-x", "180"], "--fov-x"),
    (["--radius", "0"], "--radius must be auto or a positive distance"),
    (["--radius", "far"], "--radius must be auto or a positive distance"),
    (["--up", "w"], "--up must be auto, x, y, z, -x, -y or -z"),
    (["--up", "+-y"], "--up must be auto"),
    (["--center", "1,2"], "--center must be auto or three numbers"),
    (["--center", "1,2,nan"], "--center must be auto or three numbers"),
    (["--fill", "1"], "--fill must be between 0 and 1"),
    (["--test-spp", "0"], "--test-spp must be a positive integer"),
    (["--poses", "missing.json"], "--poses file 'missing.json' does not exist"),
    (["--poses", "cams.json", "--train", "4", "--val", "1"],
     "--train 4 --val 1: with --poses the dataset is the file's cameras alone"),
    (["--shard", "2/2"], "--shard"),
    (["--shard", "x"], "--shard must look like I/N"),
    (["--res", "32", "--width", "16"], "either --res or --width/--height"),
    (["--sphere", "--hemisphere"], "not allowed with argument"),
    (["--test", "100000000000"], "--test 100000000000: at most 100000 views per split"),
    (["--width", "100000", "--height", "100000", "--train", "1", "--val", "1", "--test", "1"],
     "rendering a 100000x100000 view needs about"),
])
def test_bad_numbers(tmp_path, capsys, argv, expect):
    _bad(tmp_path, capsys, [str(ANALYTIC_XML), "--out", str(tmp_path / "o")] + argv, expect)
    assert not (tmp_path / "o").exists()


def test_unwritable_out_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    _bad(tmp_path, capsys, [str(ANALYTIC_XML), "--out", str(blocker / "ds")], "cannot write to output folder")


# ---------------------------------------------------------------------------------------------
# The glossy scene is view dependent, the analytic one is not
# ---------------------------------------------------------------------------------------------

def _view_change(xml: Path, spp: int = 64) -> float:
    """Mean |rgb| change of surface points seen from two cameras 60 degrees apart.

    Points hit at view A's pixel centres are projected into view B; where B sees the same
    point (depth agrees within 1e-2) the straight-alpha linear colours are compared.
    """
    from drnerf.camera import spherical_pose
    from drnerf.dataset import ViewRenderer, load_scene

    K = Intrinsics.from_camera_angle_x(0.7, 48, 48)
    renderer = ViewRenderer(load_scene(xml), K, spp, max_depth=8)
    (ca, cb) = spherical_pose([0.0, 60.0], [35.0, 35.0], 4.0)
    a, b = renderer.render(ca, seed=1), renderer.render(cb, seed=2)
    i, j = np.meshgrid(np.arange(48) + 0.5, np.arange(48) + 0.5)
    o, d = rays_numpy(ca, K, i.ravel(), j.ravel())
    hit = (a["depth"].ravel() > 0) & (a["rgba"][..., 3].ravel() > 0.999)
    x = o[hit] + a["depth"].ravel()[hit, None] * d[hit]
    cam = (x - cb[:3, 3]) @ cb[:3, :3]  # GL camera coordinates in view B
    px = K.cx + K.fx * cam[:, 0] / -cam[:, 2]
    py = K.cy - K.fy * cam[:, 1] / -cam[:, 2]
    ib, jb = np.floor(px).astype(int), np.floor(py).astype(int)
    inside = (ib >= 0) & (ib < 48) & (jb >= 0) & (jb < 48)
    ib, jb, x, src = ib[inside], jb[inside], x[inside], np.flatnonzero(hit)[inside]
    visible = np.abs(b["depth"][jb, ib] - np.linalg.norm(x - cb[:3, 3], axis=-1)) < 1e-2
    visible &= b["rgba"][jb, ib, 3] > 0.999
    assert visible.sum() > 200
    rgb_a = a["rgba"][..., :3].reshape(-1, 3)[src[visible]]
    rgb_b = b["rgba"][jb[visible], ib[visible], :3]
    return float(np.mean(np.abs(np.clip(rgb_a, 0, 1) - np.clip(rgb_b, 0, 1))))


def test_glossy_scene_is_strongly_view_dependent():
    diffuse = _view_change(ANALYTIC_XML)
    glossy = _view_change(ROOT / "scenes" / "glossy.xml")
    assert glossy > 3 * diffuse and glossy > 0.05, (glossy, diffuse)


def test_a_hidden_area_light_neither_stretches_the_box_nor_leaves_depth_where_nothing_shows(
        tmp_path):
    """A ball of radius 0.5 at the origin under a one-sided area light (a rectangle at z = 2
    facing down): with emitters hidden the box is the ball's (the light is left out), and
    where the colour pass leaves a pixel empty (Mitsuba's camera rays pass through a hidden
    emitter, from either side) the EXR has no depth, though a depth pass that stops at
    emitters hits the light there."""
    from drnerf.dataset import DepthPass, load_scene

    xml = tmp_path / "lit.xml"
    xml.write_text(
        '<scene version="3.0.0"><shape type="sphere"><float name="radius" value="0.5"/>'
        '<bsdf type="diffuse"/></shape>'
        '<shape type="rectangle"><transform name="to_world"><scale value="0.4"/>'
        '<rotate x="1" angle="180"/><translate z="2"/></transform>'
        '<emitter type="area"><rgb name="radiance" value="10"/></emitter></shape>'
        '<emitter type="constant"><rgb name="radiance" value="0.3"/></emitter></scene>')
    out = tmp_path / "d"
    assert main(["dataset", str(xml), "--out", str(out), "--res", "24", "--train", "6",
                 "--val", "1", "--test", "2", "--spp", "4", "--up", "z", "--no-progress"]) == 0
    aabb = np.array(json.loads((out / "dataset.json").read_text())["aabb"])
    assert aabb[1, 2] < 1.0 and aabb[0, 2] > -1.0, aabb          # the ball's, not the light's
    meta = json.loads((out / "transforms_train.json").read_text())
    masked, scene = 0, load_scene(xml)
    for fr in meta["frames"]:
        exr = read_exr(out / (fr["file_path"] + ".exr"))
        K = Intrinsics.from_transforms({**meta, **fr}, 24, 24)
        c2w = np.array(fr["transform_matrix"])
        through, _ = DepthPass(K).render(scene, c2w)
        stopped, _ = DepthPass(K, hide_emitters=False).render(scene, c2w)
        np.testing.assert_array_equal(exr["Z"], through)
        light = through != stopped                 # rays that stop at the light if it shows
        masked += int(np.sum(light & (exr["A"] == 0) & (through == 0)))
    assert masked > 0          # some camera above the light sees its back


HIDDEN_LIGHT = """<scene version="3.0.0">
  <emitter type="constant"><rgb name="radiance" value="1"/></emitter>
  <shape type="sphere"><float name="radius" value="1"/></shape>
  <shape type="rectangle">
    <transform name="to_world"><scale value="0.5"/><rotate x="1" angle="90"/>
      <translate y="-2"/></transform>
    <emitter type="area"><rgb name="radiance" value="5"/></emitter>
  </shape>
  <shape type="sphere"><float name="radius" value="40"/><boolean name="flip_normals" value="true"/>
    <emitter type="area"><rgb name="radiance" value="0.2"/></emitter></shape>
</scene>"""


@pytest.mark.parametrize("hide", [True, False], ids=["hidden", "shown"])
def test_depth_passes_through_the_shapes_that_emit_light_while_emitters_are_hidden(hide):
    """Mitsuba's path tracer with hidden emitters sends camera rays through the shapes that
    emit light: behind a small area light the image shows the sphere, and past the sphere a
    sky dome of 40 units renders as background. The depth follows: 5 on the axis (the unit
    sphere seen from 6), 0 where a ray meets only the dome; with emitters shown, 4 (the
    light at y = -2) and 40 (the dome)."""
    import mitsuba as mi

    from drnerf.camera import look_at
    from drnerf.dataset import DepthPass

    scene = mi.load_string(HIDDEN_LIGHT)
    K = Intrinsics.from_camera_angle_x(0.6, 9, 9)
    c2w = look_at([0.0, -6.0, 0.0], [0.0, 0.0, 0.0])
    depth, _ = DepthPass(K, hide_emitters=hide).render(scene, c2w)
    rgba = np.array(mi.render(scene, sensor=mi.load_dict(mitsuba_sensor_dict(
        c2w, K, 16, {"pixel_format": "rgba"})), integrator=mi.load_dict(
        {"type": "path", "hide_emitters": hide}), spp=16))
    centre, corner = (4, 4), (0, 0)
    if hide:
        assert depth[centre] == pytest.approx(5.0, rel=1e-5) and depth[corner] == 0.0
        assert rgba[centre][3] == pytest.approx(1.0) and rgba[corner][3] == 0.0
    else:
        o, d = rays_numpy(c2w, K, np.array([0.5]), np.array([0.5]))
        dome = _ray_sphere(np.broadcast_to(o, d.shape), d, (0.0, 0.0, 0.0), 40.0)[0]
        assert depth[centre] == pytest.approx(4.0, rel=1e-5)
        assert depth[corner] == pytest.approx(dome, rel=1e-5) and rgba[corner][3] == 1.0
    # the dome's normals turned outward: from inside, a one-sided back (black), which counts
    # only where the camera rays stop at it: the rays that miss the sphere and the light
    from drnerf.dataset import dark_back_share

    outward = mi.load_string(HIDDEN_LIGHT.replace('<boolean name="flip_normals" value="true"/>',
                                                  ""))
    i, j = np.meshgrid(np.arange(9) + 0.5, np.arange(9) + 0.5)
    o, d = rays_numpy(c2w, K, i, j)
    o, d = np.broadcast_to(o, d.shape).reshape(-1, 3), d.reshape(-1, 3)
    at = o + d * ((-2.0 - o[:, 1]) / d[:, 1])[:, None]                  # the plane y = -2
    lamp = (np.abs(at[:, 0]) <= 0.5) & (np.abs(at[:, 2]) <= 0.5)
    sky = ~np.isfinite(_ray_sphere(o, d, (0.0, 0.0, 0.0), 1.0)) & ~lamp
    assert 0 < sky.sum() < 81
    assert dark_back_share(outward, c2w, K, hide) == pytest.approx(
        0.0 if hide else sky.mean(), abs=1e-9)


SEE_THROUGH = (
    '<scene version="3.0.0">'
    '<shape type="rectangle"><transform name="to_world"><scale value="3"/>'
    '<translate z="-1"/></transform><bsdf type="diffuse"/></shape>'          # the floor, z = -1
    '<shape type="rectangle"><transform name="to_world"><translate x="-1.5" z="0.5"/>'
    '</transform><bsdf type="mask"><float name="opacity" value="OPACITY"/>'
    '<bsdf type="diffuse"/></bsdf></shape>'                   # x in [-2.5, -0.5], |y| < 1, z = 0.5
    '<shape type="cube"><transform name="to_world"><scale value="0.5"/><translate x="1.5"/>'
    '</transform><bsdf type="null"/><medium type="homogeneous" name="interior">'
    '<rgb name="sigma_t" value="0.5"/></medium></shape>'                   # x in [1, 2], z <= 0.5
    '<emitter type="constant"/></scene>')


def _instanced_mask(text: str) -> str:
    """SEE_THROUGH with its masked plane placed through a shapegroup and an instance."""
    start = text.index('<shape type="rectangle"><transform name="to_world"><translate x="-1.5"')
    end = text.index("</shape>", text.index('<bsdf type="mask">')) + len("</shape>")
    return (text[:start] + '<shape type="shapegroup" id="leaf">' + text[start:end]
            + '</shape><shape type="instance"><ref id="leaf"/></shape>' + text[end:])


@pytest.mark.parametrize("opacity, instanced", [(0.2, False), (0.8, False), (0.2, True)])
def test_depth_passes_through_media_boundaries_and_mask_holes(tmp_path, opacity, instanced):
    """A camera at z = 4 looking down at a floor (z = -1) behind a masked plane (z = 0.5,
    x < -0.5) and a null-BSDF cube holding a medium (x in [1, 2]): the depth of a pixel-centre
    ray is the floor's behind the medium's boundary, and behind the mask where its opacity is
    below one half, the mask's where it is above; the normals follow (the mask also as an
    instance of a shapegroup, whose own BSDF does not show the mask's, in a scene without the
    cube). By hand: the distance
    along the ray to the plane z = z0 is (4 - z0) / cos(theta): with the cube left out the
    floor lies behind its place too."""
    from drnerf.camera import look_at
    from drnerf.dataset import DepthPass, has_media, load_scene

    xml = tmp_path / "s.xml"
    text = SEE_THROUGH.replace("OPACITY", str(opacity))
    if instanced:       # the mask alone, so that only the instance lets rays through
        text = _instanced_mask(text.split('<shape type="cube">')[0]
                               + '<emitter type="constant"/></scene>')
    xml.write_text(text)
    scene = load_scene(xml)
    assert has_media(scene) != instanced
    K = Intrinsics.from_camera_angle_x(1.2, 40, 20)
    c2w = look_at([0.0, 0.0, 4.0], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    depth, normals = DepthPass(K).render(scene, c2w)
    i, j = np.meshgrid(np.arange(K.width) + 0.5, np.arange(K.height) + 0.5)
    o, d = rays_numpy(c2w, K, i, j)
    o = np.broadcast_to(o, d.shape)
    x = o[..., 0] + d[..., 0] * (5.0 / -d[..., 2])      # where the ray meets the floor
    at = o + d * (3.5 / -d[..., 2])[..., None]          # where it meets the plane z = 0.5
    on_mask = (at[..., 0] > -2.5) & (at[..., 0] < -0.5) & (np.abs(at[..., 1]) < 1.0)
    z0 = np.where(on_mask & (opacity > 0.5), 0.5, -1.0)
    expect = (4.0 - z0) / -d[..., 2]
    inside = np.abs(x) < 2.9                             # rays that reach the floor
    np.testing.assert_allclose(depth[inside], expect[inside], rtol=2e-4)
    np.testing.assert_allclose(normals[inside][:, 2], 1.0, atol=1e-4)
    assert np.any(on_mask & inside) and np.any((x > 1.05) & (x < 1.95) & inside)


def test_a_scene_with_media_renders_them(tmp_path):
    """drnerf's path tracer leaves participating media out; a scene that holds them renders
    with volpath, and the dataset says so in one line."""
    from types import SimpleNamespace

    from drnerf.dataset import colour_integrator, has_media, load_scene, media_notes

    xml = tmp_path / "s.xml"
    xml.write_text(SEE_THROUGH.replace("OPACITY", "1"))
    plain = tmp_path / "p.xml"
    plain.write_text(SEE_THROUGH.replace("OPACITY", "1").split('<shape type="cube">')[0]
                     + '<emitter type="constant"/></scene>')
    cfg = SimpleNamespace(integrator="path", max_depth=6, show_emitters=False, scene=str(xml))
    for path, kind, notes in ((xml, "volpath", 1), (plain, "path", 0)):
        scene = load_scene(path)
        assert has_media(scene) == (kind == "volpath")
        assert mi_class(colour_integrator(cfg, scene)) == kind
        assert len(media_notes(cfg, scene)) == notes
    assert media_notes(cfg, load_scene(xml)) == [
        "the scene holds participating media: its views are rendered with Mitsuba's volpath "
        "(max_depth 6), which path would leave out"]


def mi_class(integrator) -> str:
    """The plugin name of a loaded Mitsuba integrator ('path', 'volpath')."""
    name = integrator.class_name()
    return {"PathIntegrator": "path", "VolumetricPathIntegrator": "volpath"}.get(name, name)


SPHERE_XML = """<scene version="3.0.0">
  <emitter type="constant"><rgb name="radiance" value="1"/></emitter>
  <shape type="sphere"><point name="center" x="{x}" y="{y}" z="{z}"/>
    <float name="radius" value="{r}"/></shape>
</scene>"""


@pytest.mark.parametrize("centre, radius", [((0.001, 0.0006, 0.0), 0.0006),
                                            ((2.0e4, 0.0, -1.0e4), 3000.0)],
                         ids=["millimetres", "kilometres"])
def test_a_scene_of_millimetres_or_kilometres_renders_its_depth(tmp_path, capsys, centre,
                                                                radius):
    """Mitsuba's fixed clip planes (0.01 and 10^4) would leave every image of these scenes
    empty (the cameras stand 0.005 from the millimetre sphere and 2.3e4 from the large one);
    the clips follow the scene's size, so every view sees the sphere, at the depth of float64
    ray casting, and near/far lie about it."""
    xml = tmp_path / "s.xml"
    xml.write_text(SPHERE_XML.format(x=centre[0], y=centre[1], z=centre[2], r=radius))
    out = tmp_path / "d"
    assert main(["dataset", str(xml), "--out", str(out), "--res", "16", "--train", "2",
                 "--val", "1", "--test", "1", "--spp", "1", "--quiet"]) == 0
    framing = json.loads((out / "dataset.json").read_text())["framing"]
    D, rho = framing["radius"], math.sqrt(3.0) * radius      # the box's bounding sphere
    assert framing["near"] == pytest.approx(D - rho - min(0.05, rho), rel=1e-6)
    assert framing["far"] == pytest.approx(D + rho + min(0.05, rho), rel=1e-6)
    assert 0 < framing["near"] < D - radius
    for split in ("train", "val", "test"):
        meta = json.loads((out / f"transforms_{split}.json").read_text())
        for frame in meta["frames"]:
            z = read_exr(out / (frame["file_path"] + ".exr"))["Z"]
            K = Intrinsics.from_camera_angle_x(meta["camera_angle_x"], 16, 16)
            i, j = np.meshgrid(np.arange(16) + 0.5, np.arange(16) + 0.5)
            o, d = rays_numpy(np.array(frame["transform_matrix"]), K, i, j)
            t = _ray_sphere(o.reshape(-1, 3), d.reshape(-1, 3), np.array(centre),
                            radius).reshape(16, 16)
            hit = np.isfinite(t)
            assert hit.mean() > 0.1 and np.array_equal(hit, z > 0)
            np.testing.assert_allclose(z[hit], t[hit], rtol=1e-5)


def test_a_scene_without_a_light_or_views_that_miss_it_are_refused(tmp_path, capsys):
    """No emitter: every image would be black, one line before anything is rendered. Cameras
    framed on an empty part of space: one line, and no image is kept, so running the command
    again cannot complete a dataset of empty views."""
    dark = tmp_path / "dark.xml"
    dark.write_text('<scene version="3.0.0"><shape type="sphere"/></scene>')
    assert main(["dataset", str(dark), "--out", str(tmp_path / "a"), "--res", "8",
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no emitter, so every image would be black" in err[0]
    assert not (tmp_path / "a").exists()            # the fixed scene renders into it afresh
    xml = tmp_path / "s.xml"
    xml.write_text(SPHERE_XML.format(x=0, y=0, z=0, r=1))
    args = ["dataset", str(xml), "--out", str(tmp_path / "b"), "--res", "8", "--train", "2",
            "--val", "1", "--test", "1", "--spp", "1", "--center", "50,0,0", "--quiet"]
    for _ in range(2):
        assert main(args) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "every one of the 4 rendered views is empty" in err[0]
        assert not (tmp_path / "b").exists()          # nothing kept, not even the folder
    assert main(args[:-3] + ["--quiet"]) == 0           # the fix: the same --out, framed anew
    assert (tmp_path / "b" / "transforms_test.json").is_file()


def test_the_same_defines_in_another_order_continue_a_dataset(tmp_path):
    """-D values decide the scene as Mitsuba reads them: the last value of each name. The same
    values in another order, or a name given twice whose last value is the same, continue
    the dataset; another value is refused."""
    from drnerf.dataset import params_key

    assert params_key((("b", "1"), ("a", "2"), ("b", "3"))) == [["a", "2"], ["b", "3"]]
    xml = tmp_path / "s.xml"
    xml.write_text("""<scene version="3.0.0">
  <default name="r" value="1"/><default name="q" value="1"/>
  <emitter type="constant"><rgb name="radiance" value="$q"/></emitter>
  <shape type="sphere"><float name="radius" value="$r"/></shape>
</scene>""")
    base = ["dataset", str(xml), "--out", str(tmp_path / "d"), "--res", "8", "--train", "2",
            "--val", "1", "--test", "1", "--spp", "1", "--quiet"]
    assert main(base + ["-D", "r=0.5", "-D", "q=2"]) == 0
    assert main(base + ["-D", "q=2", "-D", "r=0.5"]) == 0
    assert main(base + ["-D", "r=0.9", "-D", "q=2", "-D", "r=0.5"]) == 0
    assert main(base + ["-D", "r=0.9", "-D", "q=2"]) == 2


def test_another_scenes_dataset_given_with_data_gets_a_note(tmp_path, capsys):
    """eval, render and export --data with a dataset rendered from another scene file than
    the run's: one note naming both scenes (the numbers it gives are of a scene the run did
    not learn); the run's own dataset, or a copy of it, gets none."""
    import shutil

    for name, r in (("a", 1.0), ("b", 0.5)):
        (tmp_path / f"{name}.xml").write_text(SPHERE_XML.format(x=0, y=0, z=0, r=r))
        assert main(["dataset", str(tmp_path / f"{name}.xml"), "--out", str(tmp_path / name),
                     "--res", "12", "--train", "3", "--val", "1", "--test", "1", "--spp", "1",
                     "--quiet"]) == 0
    shutil.copytree(tmp_path / "a", tmp_path / "a_copy")
    run = tmp_path / "run"
    assert main(["train", str(tmp_path / "a"), "--out", str(run), "--config", "mlp", "--iters",
                 "2", "--val-every", "0", "--quiet"]) == 0
    capsys.readouterr()
    note = "was rendered from"
    for data, noted in (("a_copy", False), ("b", True)):
        assert main(["eval", str(run), "--data", str(tmp_path / data)]) == 0
        assert (note in capsys.readouterr().out) == noted
        assert main(["render", str(run), "--split", "test", "--data", str(tmp_path / data),
                     "--out", str(tmp_path / f"r_{data}")]) == 0
        assert (note in capsys.readouterr().out) == noted
    assert main(["export", str(run), "--data", str(tmp_path / "b"), "--mesh",
                 str(tmp_path / "m.ply"), "--views", "2", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert f"'{tmp_path / 'b'}' was rendered from '{tmp_path / 'b.xml'}', the run's dataset " \
           f"from '{tmp_path / 'a.xml'}'" in out


def test_poses_of_several_image_sizes_are_refused_before_rendering(tmp_path, capsys):
    """A split has one image size (the loaders read it so): --poses cameras of two sizes are
    one line, before the output folder exists."""
    xml = tmp_path / "s.xml"
    xml.write_text(SPHERE_XML.format(x=0, y=0, z=0, r=1))
    eye = np.eye(4)
    eye[2, 3] = 4.0
    frames = [{"transform_matrix": eye.tolist(), "fl_x": 10.0, "w": w, "h": h}
              for w, h in ((16, 12), (12, 16))]
    (tmp_path / "p.json").write_text(json.dumps({"frames": frames}))
    assert main(["dataset", str(xml), "--out", str(tmp_path / "d"), "--poses",
                 str(tmp_path / "p.json"), "--spp", "1", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "its cameras have 2 image sizes (12x16, 16x12)" in err[0]
    assert not (tmp_path / "d").exists()


def test_a_resume_on_a_dataset_of_another_scene_with_the_same_cameras_is_refused(tmp_path,
                                                                                capsys):
    """Framed by hand, two scenes give the same cameras; the run records the scene its
    dataset was rendered from, so the dataset rendered again in place from the other scene
    is refused on --resume, in one line."""
    import shutil

    frame = ["--res", "12", "--train", "3", "--val", "1", "--test", "1", "--spp", "1",
             "--radius", "4", "--center", "0,0,0", "--up", "z", "--quiet"]
    for name, r in (("a", 1.0), ("b", 0.5)):
        (tmp_path / f"{name}.xml").write_text(SPHERE_XML.format(x=0, y=0, z=0, r=r))
    data, run = tmp_path / "d", tmp_path / "run"
    assert main(["dataset", str(tmp_path / "a.xml"), "--out", str(data)] + frame) == 0
    assert main(["train", str(data), "--out", str(run), "--config", "mlp", "--iters", "2",
                 "--val-every", "0", "--quiet"]) == 0
    assert json.loads((run / "checkpoint.json").read_text())["data_views"]["scene"]
    shutil.rmtree(data)
    assert main(["dataset", str(tmp_path / "b.xml"), "--out", str(data)] + frame) == 0
    capsys.readouterr()
    assert main(["train", str(data), "--out", str(run), "--resume", "--iters", "3",
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not the dataset the run in" in err[0]


CUBE_ROOM = """<scene version="3.0.0">
  <emitter type="point"><point name="position" x="0" y="1" z="0"/></emitter>
  <shape type="cube"><transform name="to_world"><scale value="0.3"/><translate y="1"/></transform>
    BSDF</shape>
  <shape type="sphere"><point name="center" x="0" y="1" z="-5"/></shape>
  <sensor type="perspective"><float name="fov" value="45"/>
    <transform name="to_world"><lookat origin="EYE" target="0, 1, -5" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="12"/></film>
  </sensor>
</scene>"""


@pytest.mark.parametrize("bsdf, eye, share", [
    ('<bsdf type="diffuse"/>', "0, 1, 0", 1.0),
    ('<bsdf type="twosided"><bsdf type="diffuse"/></bsdf>', "0, 1, 0", 0.0),
    ('<bsdf type="diffuse"/>', "0, 1, 3", 0.0)], ids=["inside", "twosided", "outside"])
def test_a_sensor_inside_a_closed_one_sided_object_gets_a_note(tmp_path, capsys, bsdf, eye, share):
    """From inside a cube of outward normals every ray meets the back of its one-sided BSDF
    (black); a twosided BSDF shows its back, and from outside the cube (0.3 wide, at y = 1)
    the rays meet its front or the sphere behind it."""
    from drnerf.dataset import dark_back_share, load_scene
    from drnerf.scene_sensors import scene_cameras

    xml = tmp_path / "s.xml"
    xml.write_text(CUBE_ROOM.replace("BSDF", bsdf).replace("EYE", eye))
    (_, c2w, K), = scene_cameras(load_scene(xml), 16)
    assert dark_back_share(load_scene(xml), c2w, K) == pytest.approx(share)
    assert main(["dataset", str(xml), "--out", str(tmp_path / "d"), "--res", "8", "--train",
                 "2", "--val", "1", "--test", "1", "--spp", "1", "--no-progress"]) == 0
    note = ("note: 100% of the rays of the scene's first sensor meet the back of a one-sided "
            "surface first, which renders black: is the sensor inside a closed object?")
    assert (note in capsys.readouterr().out) == (share == 1.0)
