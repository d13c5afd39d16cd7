"""drnerf.export and ``drnerf export``: grids, marching cubes, TSDF, colours, files, bad input.

Most tests use ``SphereModel``, a closed-form stand-in for a trained Model (the same methods:
density, query, render_camera, occupied_cells, aabb): a sphere of radius R at C whose
density is SIGMA_IN (1 + tanh((R - |x - C|) / EPS)) / 2 and whose colour is red where x > 0
and blue elsewhere; its renders are exact ray-sphere intersections.
"""
import json

import numpy as np
import pytest

from drnerf import export as ex
from drnerf.camera import Intrinsics, look_at, rays_numpy
from drnerf.cli import main
from drnerf.errors import UserError

C = np.array([0.1, -0.05, 0.0])
R = 0.6
EPS = 0.02
SIGMA_IN = 200.0
RED, BLUE = np.array([0.9, 0.1, 0.1]), np.array([0.1, 0.2, 0.9])


class SphereModel:
    aabb = np.array([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    colorspace = "srgb"

    def density(self, p):
        r = np.linalg.norm(np.asarray(p, np.float64) - C, axis=1)
        return (SIGMA_IN * 0.5 * (1.0 + np.tanh((R - r) / EPS))).astype(np.float32)

    def colour(self, p):
        return np.where(np.asarray(p)[:, :1] > 0, RED, BLUE).astype(np.float32)

    def query(self, p, d):
        return self.density(p), self.colour(p)

    def occupied_cells(self):
        return None

    def render_camera(self, c2w, K, bg=None):
        i, j = np.meshgrid(np.arange(K.width) + 0.5, np.arange(K.height) + 0.5)
        o, d = rays_numpy(c2w, K, i.ravel(), j.ravel())
        oc = o - C
        b = np.sum(oc * d, 1)
        disc = b * b - (np.sum(oc * oc, 1) - R * R)
        hit = disc > 0
        t = np.where(hit, -b - np.sqrt(np.maximum(disc, 0)), 0.0)
        a = hit.astype(np.float32)
        rgb = self.colour(o + d * t[:, None]) * a[:, None]
        shape = (K.height, K.width)
        return {"depth": t.reshape(shape).astype(np.float32), "opacity": a.reshape(shape),
                "rgb": rgb.reshape(*shape, 3)}


def sphere_cameras(n=14, size=40):
    """n cameras at radius 3 spread over the sphere (Fibonacci), looking at the origin."""
    K = Intrinsics.from_camera_angle_x(0.8, size, size)
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = np.pi * (1 + 5 ** 0.5) * k
    rho = np.sqrt(1 - z * z)
    eyes = 3.0 * np.stack([rho * np.cos(phi), rho * np.sin(phi), z], 1)
    return [(look_at(e, up=(0, 0, 1) if abs(e[2]) < 2.9 else (0, 1, 0)), K) for e in eyes]


# ----------------------------------------------------------------------------- grid and box

def test_grid_spec_by_hand():
    spec = ex.grid_spec(np.array([[0, 0, 0], [2, 1, 1.0]]), 17, memory=1 << 30)
    assert spec.spacing == pytest.approx(0.125)
    assert spec.shape == (17, 9, 9)
    np.testing.assert_allclose(spec.hi, [2, 1, 1])
    # a side that is not a whole number of voxels ends inside the box: 1.1 / 0.125 = 8.8
    short = ex.grid_spec(np.array([[0, 0, 0], [2, 1.1, 1.0]]), 17, memory=1 << 30)
    assert short.shape == (17, 9, 9)
    np.testing.assert_allclose(short.hi, [2, 1, 1])
    # flat index (i ny + j) nz + k -> lo + (i, j, k) h
    np.testing.assert_allclose(spec.points(9 * 9 + 2 * 9 + 3, 9 * 9 + 2 * 9 + 4)[0],
                               [0.125, 0.25, 0.375])


def test_grid_spec_rejects_small_and_oversized_grids():
    box = np.array([[0, 0, 0], [1, 1, 1.0]])
    with pytest.raises(UserError, match="at least 16"):
        ex.grid_spec(box, 15)
    with pytest.raises(UserError, match=r"GiB.*use --resolution \d+ or less"):
        ex.grid_spec(box, 256, memory=100 << 20)   # 256^3 * 40 B = 0.63 GiB > 100 MiB


@pytest.mark.parametrize("text, message", [
    ("0,0,0,1,1", "6 comma-separated"), ("0,0,0,1,1,x", "not all numbers"),
    ("0,0,0,1,nan,1", "not finite"), ("0,0,0,0,1,1", "empty"), ("0,2,0,1,1,1", "empty")])
def test_parse_bbox_errors(text, message):
    with pytest.raises(UserError, match=message):
        ex.parse_bbox(text, None)


def test_parse_bbox_and_auto_box():
    np.testing.assert_allclose(ex.parse_bbox("-1,-2,-3,1,2,3", None), [[-1, -2, -3], [1, 2, 3]])
    np.testing.assert_allclose(ex.auto_box([[0, 0, 0], [1, 2, 1]]),
                               [[-0.04, -0.04, -0.04], [1.04, 2.04, 1.04]])


def test_density_grid_chunks_and_mask():
    spec = ex.grid_spec(np.array([[0, 0, 0], [1, 1, 1.0]]), 16, memory=1 << 30)
    f = lambda p: p[:, 0] + 10 * p[:, 1] + 100 * p[:, 2]
    g = ex.density_grid(f, spec, chunk=1000)
    i, j, k = 3, 7, 11
    assert g[i, j, k] == pytest.approx((i + 10 * j + 100 * k) / 15, rel=1e-5)
    masked = ex.density_grid(f, spec, chunk=777, keep=lambda p: p[:, 0] < 0.5)
    assert masked[3, 7, 11] == g[3, 7, 11] and masked[12, 7, 11] == 0.0


def test_occupied_mask_from_cell_centres():
    aabb = np.array([[0, 0, 0], [1, 1, 1.0]])   # a 4^3 grid of cells 0.25 wide
    cells = np.array([[0.125, 0.125, 0.125], [0.375, 0.125, 0.125]])   # cells (0,0,0), (1,0,0)
    keep = ex.occupied_mask_fn(cells, aabb, margin_cells=0)
    p = np.array([[0.1, 0.1, 0.1], [0.3, 0.2, 0.2], [0.6, 0.1, 0.1], [0.9, 0.9, 0.9]])
    assert keep(p).tolist() == [True, True, False, False]
    keep1 = ex.occupied_mask_fn(cells, aabb, margin_cells=1)
    assert keep1(p).tolist() == [True, True, True, False]


# ----------------------------------------------------------------------------- marching cubes

def sphere_mesh(res=48):
    model = SphereModel()
    spec = ex.grid_spec(model.aabb, res, memory=1 << 30)
    sigma = ex.density_grid(model.density, spec)
    return spec, ex.mesh_from_grid(sigma, SIGMA_IN / 2, spec)


def test_marching_cubes_of_a_sphere_is_in_world_units_and_faces_point_out():
    spec, (verts, faces) = sphere_mesh()
    r = np.linalg.norm(verts - C, axis=1)
    assert np.max(np.abs(r - R)) < 0.1 * spec.spacing       # sigma = SIGMA_IN / 2 at |x - C| = R
    centres = verts[faces].mean(1)
    outward = np.sum(ex.face_normals(verts, faces) * (centres - C), 1) > 0
    assert outward.mean() == 1.0
    normals = ex.vertex_normals(verts, faces)
    cosines = np.sum(normals * (verts - C) / r[:, None], 1)
    assert np.percentile(cosines, 1) > 0.98 and np.mean(cosines) > 0.997


def test_empty_level_names_the_density_range():
    spec = ex.grid_spec(SphereModel.aabb, 16, memory=1 << 30)
    sigma = ex.density_grid(SphereModel().density, spec)
    with pytest.raises(UserError, match=r"level 1e\+04 gives an empty mesh: the density on the "
                                        r"grid spans 0 \.\. 200"):
        ex.mesh_from_grid(sigma, 1e4, spec)


def tetrahedron(offset):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]) + offset
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return v, f


def test_remove_small_components_by_hand():
    (v1, f1), (v2, f2) = tetrahedron(0), tetrahedron(5)
    verts, faces = np.concatenate([v1, v2]), np.concatenate([f1, f2 + 4])
    v, f, removed = ex.remove_small_components(verts, faces, 0.4)
    assert (len(v), len(f), removed) == (8, 8, 0)
    v, f, removed = ex.remove_small_components(verts, faces, 0.6)
    assert (len(v), len(f), removed) == (0, 0, 2)
    # a big sphere and a small one: only the small one goes
    spec, (sv, sf) = sphere_mesh(32)
    tv, tf = tetrahedron(3)
    v, f, removed = ex.remove_small_components(np.concatenate([sv, tv]),
                                               np.concatenate([sf, tf + len(sv)]), 0.01)
    assert removed == 1 and len(v) == len(sv) and np.array_equal(f, sf)


# ----------------------------------------------------------------------------- colours

def test_composite_colours_by_hand():
    c = np.array([[[1, 0, 0], [0, 1, 0], [0, 0, 1.0]]])
    # sigma delta = ln 2: alpha = 1/2 each; w = (1/2, 1/4, 1/8)
    C_, A = ex.composite_colours(np.full((1, 3), np.log(2.0)), c, 1.0)
    np.testing.assert_allclose(C_, [[0.5, 0.25, 0.125]])
    np.testing.assert_allclose(A, [0.875])
    C_, A = ex.composite_colours(np.array([[0.0, np.inf, 5.0]]), c, 0.1)
    np.testing.assert_allclose(C_, [[0, 1, 0]])


def test_colours_along_normals_take_the_surface_colour():
    spec, (verts, faces) = sphere_mesh(32)
    normals = ex.vertex_normals(verts, faces)
    model = SphereModel()
    rgb = ex.colours_along_normals(model.query, verts, normals, spec.spacing)
    far_from_seam = np.abs(verts[:, 0]) > 2 * spec.spacing
    expect = model.colour(verts)
    np.testing.assert_allclose(rgb[far_from_seam], expect[far_from_seam], atol=1e-5)
    # no density anywhere: the colour at the vertex itself
    empty = lambda p, d: (np.zeros(len(p), np.float32), np.tile([0.3, 0.4, 0.5], (len(p), 1)))
    np.testing.assert_allclose(ex.colours_along_normals(empty, verts[:5], normals[:5], 0.1),
                               np.tile([0.3, 0.4, 0.5], (5, 1)), atol=1e-6)


# ----------------------------------------------------------------------------- renders, TSDF

def test_depth_points_lie_on_the_sphere():
    model = SphereModel()
    views = ex.render_depth_views(model, sphere_cameras(3, 24))
    p, rgb = ex.depth_points(views[0])
    assert len(p) > 50
    np.testing.assert_allclose(np.linalg.norm(p - C, axis=1), R, atol=1e-5)
    np.testing.assert_allclose(rgb, model.colour(p), atol=1e-6)


def test_auto_level_is_the_density_at_the_rendered_surface():
    model = SphereModel()
    views = ex.render_depth_views(model, sphere_cameras(3, 24))
    assert ex.auto_level(model.density, views) == pytest.approx(SIGMA_IN / 2, rel=1e-3)


def test_fused_tsdf_by_hand_along_one_ray():
    """One camera on +Z at distance 3 looking at the sphere: along its centre ray the fused
    value is -(z_p - r) / tau in front (clipped at -1) and unknown (1) behind."""
    model = SphereModel()
    K = Intrinsics.from_camera_angle_x(0.8, 41, 41)
    c2w = look_at((C[0], C[1], 3.0), target=C, up=(0, 1, 0))
    view = ex.render_depth_views(model, [(c2w, K)])[0]
    spec = ex.GridSpec(np.array([C[0], C[1], -1.0]), 0.05, (1, 1, 41))
    f, seen = ex.fuse_tsdf(spec, [view], tau=0.2)
    z = spec.lo[2] + 0.05 * np.arange(41)
    surface = R + C[2]                    # the top of the sphere, at distance 3 - R
    s = np.minimum(1.0, ((3 - surface) - (3 - z)) / 0.2)
    expect = np.where(s > -1, -s, 1.0)
    np.testing.assert_allclose(f[0, 0], expect, atol=2e-3)
    assert seen.all()


def test_export_mesh_tsdf_accuracy_and_colours():
    model = SphereModel()
    res = ex.export_mesh(model, sphere_cameras(), ex.MeshSettings(resolution=40),
                         memory=1 << 30)
    r = np.linalg.norm(res["verts"] - C, axis=1)
    h = 2.08 / 39
    assert np.percentile(np.abs(r - R), 90) < 0.5 * h
    assert res["removed_components"] == 0
    right = np.all(np.abs(res["rgb"] - model.colour(res["verts"])) < 1e-3, axis=1)
    assert right.mean() > 0.95


@pytest.mark.parametrize("surface", ["density", "carve"])
def test_export_mesh_density_surfaces(surface):
    model = SphereModel()
    res = ex.export_mesh(model, sphere_cameras(), ex.MeshSettings(resolution=32,
                                                                  surface=surface))
    assert res["level"] == pytest.approx(SIGMA_IN / 2, rel=1e-3)
    r = np.linalg.norm(res["verts"] - C, axis=1)
    assert np.max(np.abs(r - R)) < 0.02


def test_mesh_settings_reject_bad_values():
    with pytest.raises(UserError, match="--level applies to --surface density or carve"):
        ex.MeshSettings(level=5.0)
    with pytest.raises(UserError, match="finite"):
        ex.MeshSettings(level=float("nan"), surface="density")
    with pytest.raises(UserError, match="choose one of"):
        ex.MeshSettings(surface="poisson")


# ----------------------------------------------------------------------------- files

def test_ply_round_trip_and_header(tmp_path):
    v, f = tetrahedron(0)
    rgb = np.array([[0, 0.5, 1], [1, 1, 1], [0.2, 0.4, 0.6], [0.001, 0.999, 0.5]])
    path = tmp_path / "t.ply"
    ex.write_ply(path, v, rgb, f)
    header = path.read_bytes().split(b"end_header")[0].decode()
    for line in ("format binary_little_endian 1.0", "element vertex 4", "property uchar red",
                 "property uchar green", "property uchar blue", "element face 4",
                 "property list uchar int vertex_indices"):
        assert line in header
    back = ex.read_ply(path)
    np.testing.assert_allclose(back["verts"], v)
    assert back["rgb"].tolist()[0] == [0, 128, 255] and back["rgb"].tolist()[3] == [0, 255, 128]
    np.testing.assert_array_equal(back["faces"], f)
    assert back["linear_rgb"] is None
    assert [p.name for p in tmp_path.iterdir()] == ["t.ply"]     # no temporary left


def test_display_and_linear_colours():
    s, lin = ex.display_and_linear(np.array([[0.5, 0.0, 1.0]]), "srgb")
    np.testing.assert_allclose(s, [[0.5, 0, 1]])
    np.testing.assert_allclose(lin, [[0.21404, 0, 1]], atol=1e-5)
    s, lin = ex.display_and_linear(np.array([[0.21404, 0.0, 1.0]]), "linear")
    np.testing.assert_allclose(s, [[0.5, 0, 1]], atol=1e-4)


def test_mitsuba_scene_renders_the_vertex_colours(tmp_path):
    """A square (two triangles) of linear colour (0.25, 0.5, 0.75) facing the camera, lit by
    the constant unit environment: a diffuse surface returns its albedo."""
    import mitsuba as mi

    from drnerf.camera import mitsuba_sensor_dict

    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    lin = np.tile([0.25, 0.5, 0.75], (4, 1))
    ex.write_ply(tmp_path / "m.ply", v, ex.display_and_linear(lin, "linear")[0], f, lin)
    (tmp_path / "m.xml").write_text(ex.mitsuba_scene_xml("m.ply"))
    scene = mi.load_file(str(tmp_path / "m.xml"))
    K = Intrinsics.from_camera_angle_x(0.3, 8, 8)
    sensor = mi.load_dict(mitsuba_sensor_dict(look_at((0, 0, 3.0), up=(0, 1, 0)), K, 64,
                                              {"pixel_format": "rgba"}))
    img = np.asarray(mi.render(scene, sensor=sensor, spp=64))
    np.testing.assert_allclose(img[..., :3].mean((0, 1)), [0.25, 0.5, 0.75], rtol=0.03)
    np.testing.assert_allclose(img[..., 3], 1.0)


# ----------------------------------------------------------------------------- the CLI

def slab_arrays(config):
    """Weights of the tiny classic field for a slab: sigma = softplus(200 relu(0.3 - z) - 5)
    (solid below z = 0.3, 0.0067 above), colour sigmoid(2, 0, -2) = (0.881, 0.5, 0.119)."""
    from drnerf.field import MLPField

    arrays = {k: np.zeros_like(v) for k, v in MLPField(config).state_arrays().items()}
    for net in ("coarse", "fine"):
        arrays[f"{net}.trunk.0.w"][0, 2] = -1.0
        arrays[f"{net}.trunk.0.b"][0] = 0.3
        arrays[f"{net}.trunk.1.w"][0, 0] = 1.0
        arrays[f"{net}.sigma.w"][0, 0] = 200.0
        arrays[f"{net}.sigma.b"][0] = -5.0
        arrays[f"{net}.rgb.b"][:] = (2.0, 0.0, -2.0)
    return arrays


def make_slab_run(tmp_path):
    """A run of the slab field with a 4-view training split (cameras at elevation 20 deg)."""
    from test_render_cmd import BOX, TINY, make_dataset

    import dataclasses

    from drnerf.bounds import SceneBounds
    from drnerf.checkpoint import save_checkpoint
    from drnerf.field import MLPField, MLPFieldConfig
    from drnerf.model import Model
    from drnerf.samplers import HierarchicalSampler

    data = tmp_path / "data"
    make_dataset(data, n=4, w=16, h=16)
    (data / "train").symlink_to(data / "test")
    meta = json.loads((data / "transforms_test.json").read_text())
    for fr in meta["frames"]:
        fr["file_path"] = fr["file_path"].replace("test", "train")
    (data / "transforms_train.json").write_text(json.dumps(meta))
    config = MLPFieldConfig(**{**TINY, "n_samples": 32, "n_importance": 32})
    field = MLPField(config, slab_arrays(config))
    model = Model(field, HierarchicalSampler(32, 32), SceneBounds(aabb=BOX), (1.0, 1.0, 1.0))
    run = tmp_path / "run"
    run.mkdir()
    record = dataclasses.replace(model.save(run, 1), data=str(data))
    save_checkpoint(run, record, model.state_arrays())
    return run


def test_cli_writes_mesh_mitsuba_scene_and_pointcloud(tmp_path, capsys):
    import mitsuba as mi

    run = make_slab_run(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    code = main(["export", str(run), "--mesh", str(out / "m.ply"), "--mitsuba",
                 str(out / "m.xml"), "--pointcloud", str(out / "p.ply"), "--points", "50",
                 "--resolution", "24", "--quiet"])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "wrote" in text and "floaters removed" in text
    # the TSDF surface is the rendered one: compare the top face with the expected-depth points
    # of the training views (this soft slab renders its top at z ~ 0.23, not at 0.3)
    from drnerf.model import load_model
    model = load_model(run)
    views = ex.render_depth_views(model, ex.training_cameras(model))
    p = np.concatenate([ex.depth_points(v)[0] for v in views])
    mesh = ex.read_ply(out / "m.ply")
    inner = lambda x: x[np.all(np.abs(x[:, :2]) < 0.8, axis=1) & (x[:, 2] > 0), 2]
    h = 2.08 / 23
    assert len(inner(mesh["verts"])) > 50 and len(inner(p)) > 50
    assert abs(np.median(inner(mesh["verts"])) - np.median(inner(p))) < 0.25 * h
    assert np.percentile(np.abs(inner(mesh["verts"]) - np.median(inner(p))), 90) < 0.5 * h
    np.testing.assert_array_equal(mesh["rgb"][0], [225, 128, 30])   # 255 sigmoid(2, 0, -2)
    pc = ex.read_ply(out / "p.ply")
    assert pc["faces"] is None and len(pc["verts"]) == 50
    np.testing.assert_array_equal(pc["rgb"][0], [225, 128, 30])
    scene = mi.load_file(str(out / "m.xml"))
    # its sensor is the first training view: the same film size and eye
    (c2w0, K0), = ex.training_cameras(model, max_views=1)
    assert "with the first training view as its sensor" in text
    assert tuple(scene.sensors()[0].film().size()) == (K0.width, K0.height)
    eye = np.asarray(scene.sensors()[0].world_transform().matrix, np.float64)[:3, 3]
    np.testing.assert_allclose(eye.ravel(), c2w0[:3, 3], atol=1e-5)
    params = mi.traverse(scene)
    key = next(k for k in params.keys() if k.endswith("vertex_linear_color"))
    np.testing.assert_allclose(np.asarray(params[key]).reshape(-1, 3), mesh["linear_rgb"],
                               rtol=1e-6)


def test_cli_density_surface_at_a_given_level(tmp_path, capsys):
    run = make_slab_run(tmp_path)
    code = main(["export", str(run), "--mesh", str(tmp_path / "m.ply"), "--surface", "density",
                 "--level", "55", "--resolution", "24", "--quiet"])
    assert code == 0, capsys.readouterr().err
    assert "level 55" in capsys.readouterr().out
    v = ex.read_ply(tmp_path / "m.ply")["verts"]
    inner = np.all(np.abs(v[:, :2]) < 0.9, axis=1)    # away from the box sides
    # softplus(200 (0.3 - z) - 5) = 55 at z = 0.3 - (5 + ln(e^55 - 1)) / 200 = 0.0
    np.testing.assert_allclose(v[inner, 2], 0.0, atol=0.01)


@pytest.mark.parametrize("extra, message", [
    (["--resolution", "8"], "at least 16"),
    (["--bbox", "0,0,0,0,1,1"], "box is empty"),
    (["--bbox=-1,-1,-1,-2,1,1"], "box is empty"),
    (["--bbox", "0,0,0,inf,1,1"], "not finite"),
    (["--surface", "density", "--level", "1e9"], "gives an empty mesh: the density on the grid "
                                                 "spans"),
    (["--level", "5"], "--level applies to --surface density or carve"),
    (["--views", "-1"], "--views must be positive"),
    (["--bbox", "5,5,5,6,6,6"], "--bbox (5, 5, 5) - (6, 6, 6) lies outside the run's box"),
    (["--bbox=-0.5,-0.5,0.6,0.5,0.5,0.9"], "no training view sees a surface in the box"),
    (["--pointcloud", "p.ply", "--points", "0"], "--points must be positive"),
    (["--data", "/nonexistent_data"], "is not there: give it with --data"),
    (["--level", "abc"], "auto or a number"),
    (["--mitsuba", "x.xml", "--mesh", "/nonexistent_dir/m.ply"], "does not exist"),
    (["--mesh", "m.txt"], "--mesh 'm.txt': give a file name ending in .ply"),
    (["--pointcloud", "p.xyz"], "--pointcloud 'p.xyz': give a file name ending in .ply"),
    (["--mitsuba", "s.txt"], "--mitsuba 's.txt': give a file name ending in .xml"),
    (["--mesh", "same.ply", "--pointcloud", "./same.ply"], "name the same file"),
])
def test_cli_bad_input_exits_2_with_one_line(tmp_path, capsys, extra, message):
    run = make_slab_run(tmp_path)
    args = ["export", str(run), "--resolution", "16", "--quiet"]
    if "--mesh" not in extra:
        args += ["--mesh", str(tmp_path / "m.ply")]
    assert main(args + extra) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "m.ply").exists()


def test_cli_needs_an_output(tmp_path, capsys):
    run = make_slab_run(tmp_path)
    assert main(["export", str(run)]) == 2
    assert "nothing to export" in capsys.readouterr().err
    assert main(["export", str(run), "--mitsuba", str(tmp_path / "a.xml")]) == 2
    assert "--mitsuba needs --mesh" in capsys.readouterr().err


def test_mitsuba_scene_with_a_camera_renders_as_it_is_through_that_camera(tmp_path):
    """mitsuba_scene_xml(camera=(c2w, K)), K with an off-centre principal point and a scaled
    c2w: the file loads with its sensor and renders without one given (the square's albedo,
    alpha 1 where it covers the image), and the sensor's rays are those of
    mitsuba_sensor_dict for the unscaled camera, to float32 rounding."""
    import mitsuba as mi

    from drnerf.camera import mitsuba_sensor_dict

    v = np.array([[-3, -3, 0], [3, -3, 0], [3, 3, 0], [-3, 3, 0.0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    lin = np.tile([0.25, 0.5, 0.75], (4, 1))
    ex.write_ply(tmp_path / "m.ply", v, ex.display_and_linear(lin, "linear")[0], f, lin)
    c2w = look_at((0.4, -0.3, 3.0), target=(0.1, 0.2, 0.0), up=(0, 1, 0))
    K = Intrinsics(9.0, 9.0, 4.0, 3.5, 10, 8)
    scaled = c2w.copy()
    scaled[:3, :3] *= 2.5
    (tmp_path / "m.xml").write_text(ex.mitsuba_scene_xml("m.ply", camera=(scaled, K)))
    scene = mi.load_file(str(tmp_path / "m.xml"))
    assert len(scene.sensors()) == 1
    img = np.asarray(mi.render(scene, spp=16))
    assert img.shape == (8, 10, 4)
    np.testing.assert_allclose(img[..., :3].mean((0, 1)), [0.25, 0.5, 0.75], rtol=0.03)
    np.testing.assert_allclose(img[..., 3], 1.0)
    ref = mi.load_dict(mitsuba_sensor_dict(c2w, K))
    for s in (scene.sensors()[0], ref):
        assert tuple(s.film().size()) == (10, 8)
    pos = mi.Point2f([0.1, 0.5, 0.9, 0.3], [0.2, 0.5, 0.7, 0.95])
    rays = [s.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))[0] for s in
            (scene.sensors()[0], ref)]
    for a, b in ((rays[0].o, rays[1].o), (rays[0].d, rays[1].d)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-6)
