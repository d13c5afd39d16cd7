"""The ``nerf`` Mitsuba integrator: primal images, AOVs, sensor conversion, both AD modes.

The field here is analytic (a Gaussian density blob with an affine-sigmoid colour whose
coefficients are trainable tensors), so every expected value has an independent float64
numpy formula. Sensors use a non-jittered 1-spp stratified sampler and a box filter: pixel
centres, no dependence on mi.render's seed (its backward pass re-renders with another seed),
so central finite differences of mi.render agree with its derivatives.
"""
import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from drnerf import integrator as nerf_plugin
from drnerf.camera import Intrinsics, image_rays, look_at, mitsuba_sensor_dict, rays_numpy
from drnerf.bounds import SceneBounds
from drnerf.model import Model
from drnerf.render import render_rays
from drnerf.samplers import StratifiedSampler
from drnerf.sampling import near_far_from_aabb, stratified_samples

W, H, S = 16, 12, 24
BOX = ((-1.2, -1.2, -1.2), (1.2, 1.2, 1.2))
BG = (0.2, 0.3, 0.4)
BLOB_WIDTH = 0.5


def blob_model(field=None, bg=(1.0, 1.0, 1.0)):
    """BlobField with S midpoint samples inside BOX."""
    return Model(field or BlobField(), StratifiedSampler(S), SceneBounds(aabb=BOX), bg)
A0 = np.array([[1.0, 0.0, 0.0, 0.2], [0.0, 1.0, 0.0, -0.1], [0.0, 0.0, 1.0, 0.3]], np.float32)


class BlobField:
    """sigma(x) = s0 exp(-|x|^2 / (2 w^2)), rgb(x) = sigmoid(A [x; 1]) (Field protocol).

    params: 'blob.s0' TensorXf[1] (dotted on purpose: the plugin must map it for Mitsuba),
    'colour' TensorXf[3, 4].
    """

    def __init__(self, s0=4.0, A=A0):
        self._p = {"blob.s0": mi.TensorXf(np.array([s0], np.float32)),
                   "colour": mi.TensorXf(np.asarray(A, np.float32))}

    @property
    def params(self):
        return dict(self._p)

    def load_params(self, params):
        for k in self._p:
            if k in params:
                self._p[k] = params[k]

    def __call__(self, x, d):
        s0 = dr.gather(mi.Float, self._p["blob.s0"].array, 0)
        sigma = s0 * dr.exp(-dr.squared_norm(x) / (2 * BLOB_WIDTH ** 2))
        a = self._p["colour"].array

        def row(r):
            g = [dr.gather(mi.Float, a, 4 * r + c) for c in range(4)]
            return dr.rcp(1 + dr.exp(-(g[0] * x.x + g[1] * x.y + g[2] * x.z + g[3])))

        return sigma, mi.Color3f(row(0), row(1), row(2))


def blob_numpy(x, s0=4.0, A=A0):
    """float64 reference of BlobField: x [N, 3] -> sigma [N], rgb [N, 3]."""
    sigma = s0 * np.exp(-np.sum(x ** 2, -1) / (2 * BLOB_WIDTH ** 2))
    rgb = 1 / (1 + np.exp(-(x @ A[:, :3].T.astype(np.float64) + A[:, 3])))
    return sigma, rgb


def reference_image(c2w, K, bg=BG, s0=4.0, A=A0):
    """float64 numpy NeRF quadrature at pixel centres: [H, W, 5] = R, G, B, depth, opacity."""
    j, i = np.mgrid[0:K.height, 0:K.width]
    o, d = rays_numpy(c2w, K, i + 0.5, j + 0.5)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    lo, hi = np.array(BOX[0]), np.array(BOX[1])
    with np.errstate(divide="ignore"):
        t0, t1 = (lo - o) / d, (hi - o) / d
    near = np.maximum(np.minimum(t0, t1).max(-1), 0.0)
    far = np.maximum(t0, t1).min(-1)
    far = np.where(far > near, far, near)
    h = (far - near) / S
    t = near[:, None] + (np.arange(S) + 0.5) * h[:, None]                   # [R, S] midpoints
    sigma, rgb = blob_numpy(o[:, None] + t[..., None] * d[:, None], s0, A)
    delta = np.concatenate([np.diff(t, axis=1), (far[:, None] - t[:, -1:])], axis=1)
    tau = sigma * delta
    T = np.exp(-(np.cumsum(tau, axis=1) - tau))
    w = T * (1 - np.exp(-tau))
    op = w.sum(1)
    col = (w[..., None] * rgb).sum(1) + (1 - op)[:, None] * np.asarray(bg)
    depth = (w * t).sum(1) / np.maximum(op, 1e-10)
    return np.concatenate([col, depth[:, None], op[:, None]], -1).reshape(K.height, K.width, 5)


def camera(eye=(2.5, 1.0, 1.5)):
    return look_at(np.array(eye, float), np.zeros(3)), Intrinsics.from_camera_angle_x(0.8, W, H)


def sensor_dict(c2w, K, near_clip=0.01):
    sd = mitsuba_sensor_dict(c2w, K, near_clip=near_clip)
    sd["sampler"] = {"type": "stratified", "sample_count": 1, "jitter": False}
    return sd


def make_scene(field, c2w, K, near_clip=0.01, **props):
    props.setdefault("bg", list(BG))
    integ = nerf_plugin.nerf_integrator(blob_model(field), **props)
    return mi.load_dict({"type": "scene", "integrator": integ,
                         "sensor": sensor_dict(c2w, K, near_clip)})


# ------------------------------------------------------------------------------ primal

def test_plugin_image_equals_render_rays_on_camera_rays():
    c2w, K = camera()
    field = BlobField()
    img = np.array(mi.render(make_scene(field, c2w, K)))
    assert img.shape == (H, W, 5)

    o, d = image_rays(c2w, K)
    near, far, hit = near_far_from_aabb(o, d, *BOX)
    out = render_rays(field, o, d, stratified_samples(near, far, S, mode="mid"), far, S,
                      mi.Color3f(BG))
    direct = np.stack([np.array(out["rgb"][c]) for c in range(3)]
                      + [np.array(out["depth_normalized"]), np.array(out["opacity"])], -1)
    np.testing.assert_allclose(img, direct.reshape(H, W, 5), atol=1e-4)


def test_plugin_matches_float64_reference_and_depth_is_from_camera_centre():
    c2w, K = camera()
    ref = reference_image(c2w, K)
    assert 0.5 < ref[..., 4].max() < 0.999 and ref[..., 4].min() < 0.1   # a non-trivial view
    for near_clip in (0.01, 0.7):   # Mitsuba starts rays at the near plane; depth must not move
        img = np.array(mi.render(make_scene(BlobField(), c2w, K, near_clip=near_clip)))
        np.testing.assert_allclose(img[..., :3], ref[..., :3], atol=1e-4)
        np.testing.assert_allclose(img[..., 4], ref[..., 4], atol=1e-4)
        seen = ref[..., 4] > 1e-2
        np.testing.assert_allclose(img[..., 3][seen], ref[..., 3][seen], atol=2e-3)


def test_background_override_and_rays_that_miss():
    c2w, K = camera(eye=(0.0, -6.0, 0.0))
    K = Intrinsics.from_camera_angle_x(1.2, W, H)         # wide: corners miss the box
    for bg, expect in (("black", (0, 0, 0)), (0.5, (0.5,) * 3), ([1, 0, 0.25], (1, 0, 0.25))):
        img = np.array(mi.render(make_scene(BlobField(), c2w, K, bg=bg)))
        ref = reference_image(c2w, K, bg=expect)
        np.testing.assert_allclose(img[..., :3], ref[..., :3], atol=1e-4)
        np.testing.assert_allclose(img[0, 0, :3], expect, atol=1e-6)   # corner ray misses
        assert img[0, 0, 4] == 0.0


def test_bg_from_the_model_when_no_property():
    c2w, K = camera()
    integ = nerf_plugin.nerf_integrator(blob_model(bg=(0.0, 0.0, 0.0)))
    assert integ.model.bg == (0.0, 0.0, 0.0)
    img = np.array(mi.render(mi.load_dict({"type": "scene", "integrator": integ,
                                           "sensor": sensor_dict(c2w, K)})))
    np.testing.assert_allclose(img[..., :3], reference_image(c2w, K, bg=(0, 0, 0))[..., :3],
                               atol=1e-4)


def test_chunked_primal_equals_one_piece_and_aov_selection():
    c2w, K = camera()
    one = np.array(mi.render(make_scene(BlobField(), c2w, K)))
    chunked = np.array(mi.render(make_scene(BlobField(), c2w, K, chunk_samples=37 * S)))
    np.testing.assert_allclose(chunked, one, atol=1e-6)
    rgb_only = np.array(mi.render(make_scene(BlobField(), c2w, K, aovs="")))
    assert rgb_only.shape == (H, W, 3)
    np.testing.assert_allclose(rgb_only, one[..., :3], atol=1e-6)
    opacity = np.array(mi.render(make_scene(BlobField(), c2w, K, aovs="opacity")))
    np.testing.assert_allclose(opacity[..., 3], one[..., 4], atol=1e-6)


def test_bad_properties_raise():
    with pytest.raises(Exception, match="unknown AOV"):
        mi.load_dict({"type": "nerf", "aovs": "depth,normals"})
    with pytest.raises(Exception, match="background"):
        mi.load_dict({"type": "nerf", "bg": "purple"})
    for key in ("chunk_samples", "n_samples"):          # refused as the scene loads
        with pytest.raises(Exception, match=f"{key} must be >= 1, got 0"):
            mi.load_dict({"type": "nerf", key: 0})
    c2w, K = camera()
    empty = mi.load_dict({"type": "scene", "integrator": {"type": "nerf"},
                          "sensor": sensor_dict(c2w, K)})
    with pytest.raises(RuntimeError) as info:
        mi.render(empty)
    assert "no field to render" in str(info.value.__cause__)


def test_register_is_idempotent():
    nerf_plugin.register()
    nerf_plugin.register()
    integ = nerf_plugin.nerf_integrator(blob_model(), n_samples=7)
    assert integ.model.sampler.n_samples == 7
    assert isinstance(integ, nerf_plugin.integrator_class())


def test_xml_properties_reach_the_model():
    integ = mi.load_string("""<integrator version="3.0.0" type="nerf">
        <rgb name="bg" value="0.1, 0.2, 0.3"/><integer name="n_samples" value="5"/>
        <string name="aovs" value="opacity"/></integrator>""")
    integ.set_model(blob_model())
    np.testing.assert_allclose(integ.model.bg, (0.1, 0.2, 0.3))
    assert integ.model.sampler.n_samples == 5 and integ.aov_names() == ["opacity"]
    assert "n_samples" in str(integ.model.sampler.to_dict())


# ------------------------------------------------------------------------------ derivatives

def _weights(rng):
    return rng.uniform(0.0, 1.0, size=(H, W, 5)).astype(np.float32)


def test_reverse_mode_reaches_field_params_and_matches_finite_differences(rng):
    c2w, K = camera()
    field = BlobField()
    scene = make_scene(field, c2w, K)
    params = mi.traverse(scene)
    assert {"integrator.blob/s0", "integrator.colour"} <= set(params.keys())
    wts = mi.TensorXf(_weights(rng))

    def loss(img):
        return dr.sum(img * wts, axis=None)

    keys = ["integrator.blob/s0", "integrator.colour"]
    base = {k: np.array(params[k]) for k in keys}
    opt = mi.ad.Adam(lr=0.1)   # the optimizer route: params.update(opt) then mi.render
    for k in keys:
        opt[k] = params[k]
    params.update(opt)
    dr.backward(loss(mi.render(scene, params)))
    grads = {k: np.array(dr.grad(opt[k])) for k in keys}

    eps = 1e-2
    for k in keys:
        fd = np.zeros_like(base[k])
        for idx in np.ndindex(base[k].shape):
            vals = []
            for sign in (1, -1):
                value = base[k].copy()
                value[idx] += sign * eps
                params[k] = mi.TensorXf(value)
                params.update()
                vals.append(float(loss(mi.render(scene, params)).array[0]))
            fd[idx] = (vals[0] - vals[1]) / (2 * eps)
        params[k] = mi.TensorXf(base[k])
        params.update()
        assert np.abs(fd).max() > 1e-1
        np.testing.assert_allclose(grads[k], fd, rtol=5e-3, atol=5e-3 * np.abs(fd).max())


def test_forward_mode_from_a_field_parameter_matches_finite_differences():
    c2w, K = camera()
    scene = make_scene(BlobField(), c2w, K)
    params = mi.traverse(scene)
    k = "integrator.blob/s0"
    dr.enable_grad(params[k])
    img = mi.render(scene, params)
    dr.forward(params[k])
    deriv = np.array(dr.grad(img))

    def render_s0(s0):
        params[k] = mi.TensorXf(np.array([s0], np.float32))
        params.update()
        return np.array(mi.render(scene, params))

    eps = 1e-2
    fd = (render_s0(4.0 + eps) - render_s0(4.0 - eps)) / (2 * eps)
    # d(opacity)/d(s0) closed form: opacity = 1 - exp(-s0 I) => d/ds0 = I exp(-s0 I)
    ref = reference_image(c2w, K)
    optical = -np.log(1 - ref[..., 4]) / 4.0
    np.testing.assert_allclose(deriv[..., 4], optical * np.exp(-4.0 * optical), atol=1e-4)
    assert np.abs(fd[..., :3]).max() > 1e-2
    np.testing.assert_allclose(deriv, fd, atol=2e-3 * np.abs(fd).max())


def test_forward_mode_from_sensor_translation_matches_finite_differences():
    c2w, K = camera()
    scene = make_scene(BlobField(), c2w, K)
    params = mi.traverse(scene)
    to_world = mi.Transform4f(params["sensor.to_world"])

    def render_at(tx):
        params["sensor.to_world"] = mi.Transform4f().translate(mi.Vector3f(tx, 0, 0)) @ to_world
        params.update()
        return mi.render(scene, params)

    tx = mi.Float(0.0)
    dr.enable_grad(tx)
    img = render_at(tx)
    dr.forward(tx)
    deriv = np.array(dr.grad(img))
    dr.disable_grad(tx)
    eps = 1e-2
    fd = (np.array(render_at(mi.Float(eps))) - np.array(render_at(mi.Float(-eps)))) / (2 * eps)
    assert np.abs(fd[..., :3]).max() > 0.1
    for c in range(5):   # colours, depth, opacity: each channel against its own scale
        # rtol: a pixel whose ray crosses a box edge has a kink (its entry face changes)
        np.testing.assert_allclose(deriv[..., c], fd[..., c], rtol=1e-2,
                                   atol=2e-3 * np.abs(fd[..., c]).max())


def test_field_of_view_derivative_forward_and_reverse_match_finite_differences():
    """d image / d x_fov: the sensor turns x_fov into its projection when parameters change,
    so the gradient enters mi.render through that matrix. Forward mode needs the gradient on
    x_fov before mi.render (dr.set_grad, then dr.forward_to the image); dr.forward(x_fov)
    after it traverses the projection before the render and gives 0, as documented. Both
    modes give the central difference of the image (and of a loss on it)."""
    c2w, K = camera()
    scene = make_scene(BlobField(), c2w, K)
    params = mi.traverse(scene)
    fov0 = float(params["sensor.x_fov"][0])

    def render_at(fov, grad_in=None):
        v = mi.Float(fov)
        if grad_in is not None:
            dr.enable_grad(v)
            dr.set_grad(v, grad_in)
        params["sensor.x_fov"] = v
        params.update()
        return v, mi.render(scene, params)

    _, img = render_at(fov0, 1.0)
    dr.forward_to(img)
    deriv = np.array(dr.grad(img))
    eps = 0.05
    fd = (np.array(render_at(fov0 + eps)[1]) - np.array(render_at(fov0 - eps)[1])) / (2 * eps)
    assert np.abs(fd[..., :3]).max() > 1e-3
    np.testing.assert_allclose(deriv[..., :3], fd[..., :3], rtol=2e-2,
                               atol=2e-2 * np.abs(fd[..., :3]).max())
    v, img = render_at(fov0, 0.0)
    dr.forward(v)                                      # after the render: no derivative
    assert not np.any(np.array(dr.grad(img)))
    v, img = render_at(fov0, 0.0)
    loss = dr.mean(dr.square(img[..., :3]), axis=None)
    dr.backward(loss)
    rev = float(dr.grad(v)[0])
    assert rev == pytest.approx(float(np.mean(2 * np.array(img)[..., :3] * deriv[..., :3])),
                                rel=1e-3)


# ------------------------------------------------------------------------------ checkpoints

TINY_CLASSIC = dict(name="classic", pos_freqs=2, dir_freqs=1, depth=2, width=16, skips=(1,),
                    colour_width=8, n_samples=8, n_importance=8, seed=3)


def save_tiny_run(run_dir, bg=(0.0, 0.0, 0.0)):
    """A classic (coarse + fine, hierarchical sampling) field saved as a drnerf checkpoint."""
    from drnerf.field import MLPField, MLPFieldConfig
    from drnerf.samplers import HierarchicalSampler

    model = Model(MLPField(MLPFieldConfig(**TINY_CLASSIC)), HierarchicalSampler(8, 8),
                  SceneBounds(0.5, 8.0, BOX), bg)
    model.save(run_dir, 0)
    return model


def test_checkpoint_from_xml_renders_like_render_camera(tmp_path):
    model = save_tiny_run(tmp_path, bg=(0.0, 0.0, 0.0))
    field = model.field
    c2w, K = camera()
    ref = model.render_camera(c2w, K, bg=None)
    assert ref["opacity"].max() > 0.05          # the random field is visible

    xml = f"""<scene version="3.0.0">
        <integrator type="nerf"><string name="checkpoint" value="{tmp_path}"/></integrator>
        <sensor type="perspective">
            <float name="fov" value="{np.degrees(K.camera_angle_x)}"/>
            <string name="fov_axis" value="x"/>
            <transform name="to_world">
                <matrix value="{' '.join(str(v) for v in (c2w @ np.diag([-1, 1, -1, 1])).ravel())}"/>
            </transform>
            <sampler type="stratified"><integer name="sample_count" value="1"/>
                <boolean name="jitter" value="false"/></sampler>
            <film type="hdrfilm"><integer name="width" value="{W}"/>
                <integer name="height" value="{H}"/><rfilter type="box"/></film>
        </sensor></scene>"""
    img = np.array(mi.render(mi.load_string(xml)))
    np.testing.assert_allclose(img[..., :3], ref["rgb"], atol=1e-4)
    np.testing.assert_allclose(img[..., 4], ref["opacity"], atol=1e-4)
    seen = ref["opacity"] > 1e-2
    np.testing.assert_allclose(img[..., 3][seen], ref["depth"][seen], rtol=1e-3)

    # the same from a Python dict, with the background overridden
    scene = mi.load_dict({"type": "scene", "sensor": sensor_dict(c2w, K),
                          "integrator": {"type": "nerf", "checkpoint": str(tmp_path),
                                         "bg": "white"}})
    white = np.array(mi.render(scene))
    np.testing.assert_allclose(white[..., :3], ref["rgb"] + (1 - ref["opacity"][..., None]),
                               atol=1e-4)
    keys = set(mi.traverse(scene).keys())
    assert {f"integrator.{k.replace('.', '/')}" for k in field.params} <= keys


def test_missing_checkpoint_is_reported_by_name(tmp_path):
    with pytest.raises(Exception) as info:
        mi.load_dict({"type": "nerf", "checkpoint": str(tmp_path / "nowhere")})
    assert "no checkpoint at" in str(info.value) and "nowhere" in str(info.value)


G_OCC = 8


def tiny_hashgrid_run():
    """A tiny hash-grid field and an occupancy sampler whose grid marks x > 0 empty."""
    import drjit as dr
    from drnerf.hashgrid import HashGridConfig, HashGridField
    from drnerf.occupancy import OccupancyConfig, OccupancySampler, pack_bits

    cfg = HashGridConfig(n_levels=2, log2_table_size=10, base_resolution=4,
                         finest_resolution=8, density_hidden=8, geo_features=4,
                         colour_hidden=8, colour_layers=1, sh_degree=2,
                         occupancy=OccupancyConfig(resolution=G_OCC, n_samples=16),
                         target_samples=1024, aabb_min=BOX[0], aabb_max=BOX[1], seed=1)
    est = OccupancySampler(BOX[0], BOX[1], OccupancyConfig(resolution=G_OCC, n_samples=16))
    ix = np.arange(G_OCC ** 3) // (G_OCC * G_OCC)            # cell c = (ix G + iy) G + iz
    est.grid.bits = pack_bits(mi.Bool(ix < G_OCC // 2))
    dr.eval(est.grid.bits)
    return HashGridField(cfg), est


def test_checkpointed_occupancy_grid_is_used_by_the_plugin(tmp_path):
    """A hash-grid run whose occupancy grid marks the x > 0 half empty: mi.render equals
    Model.render_camera with that sampler, and differs from the all-occupied render."""
    from drnerf.occupancy import OccupancyConfig, OccupancySampler

    field, est = tiny_hashgrid_run()
    full = OccupancySampler(BOX[0], BOX[1], OccupancyConfig(resolution=G_OCC, n_samples=16))
    model = Model(field, est, SceneBounds(aabb=BOX))
    model.save(tmp_path, 3)

    c2w, K = camera(eye=(0.3, -3.0, 0.8))
    ref = model.render_camera(c2w, K, bg="model")
    unculled = model.replace(sampler=full).render_camera(c2w, K, bg="model")
    scene = mi.load_dict({"type": "scene", "sensor": sensor_dict(c2w, K),
                          "integrator": {"type": "nerf", "checkpoint": str(tmp_path)}})
    img = np.array(mi.render(scene))
    assert np.abs(ref["rgb"] - unculled["rgb"]).max() > 1e-2   # the grid culls something here
    np.testing.assert_allclose(img[..., :3], ref["rgb"], atol=1e-4)
    np.testing.assert_allclose(img[..., 4], ref["opacity"], atol=1e-4)


def test_reverse_mode_through_occupancy_equals_the_direct_ray_path(rng):
    """Two code paths, one gradient: dr.backward through mi.render (plugin) and through
    Model.render_rays on camera.image_rays give the same hash-table and MLP gradients."""
    field, est = tiny_hashgrid_run()
    c2w, K = camera(eye=(0.3, -3.0, 0.8))
    wts = rng.uniform(size=(H, W, 3)).astype(np.float32)
    integ = nerf_plugin.nerf_integrator(Model(field, est, SceneBounds(aabb=BOX)), aovs="")
    scene = mi.load_dict({"type": "scene", "integrator": integ, "sensor": sensor_dict(c2w, K)})
    params = mi.traverse(scene)
    keys = [k for k in params.keys() if k.startswith("integrator.")]
    assert "integrator.hash/table" in keys
    for k in keys:
        dr.enable_grad(params[k])
    params.update()
    dr.backward(dr.sum(mi.render(scene, params) * mi.TensorXf(wts), axis=None))
    plugin = {k: np.array(dr.grad(params[k])) for k in keys}

    direct_field, _ = tiny_hashgrid_run()
    p = direct_field.params
    for v in p.values():
        dr.enable_grad(v)
    direct_field.load_params(p)
    o, d = image_rays(c2w, K)
    out = Model(direct_field, est, SceneBounds(aabb=BOX)).render_rays(o, d)
    w = wts.reshape(-1, 3)
    loss = dr.sum(dr.sum(out["rgb"] * mi.Color3f(w[:, 0], w[:, 1], w[:, 2])))
    dr.backward(loss)
    assert np.abs(plugin["integrator.hash/table"]).max() > 1e-4
    for k in keys:
        ref = np.array(dr.grad(p[k[len("integrator."):].replace("/", ".")]))
        np.testing.assert_allclose(plugin[k], ref, rtol=1e-3, atol=1e-5 * np.abs(ref).max())


def test_a_learned_environment_shows_behind_the_field_through_mi_render(rng):
    """With an environment map the plugin's image is the premultiplied field colour plus
    (1 - opacity) E(d), and every pixel is opaque, also where the rays miss the box."""
    from drnerf.environment import EnvironmentConfig, EnvironmentMap
    from test_environment import lookup_numpy

    c2w, K = camera(eye=(0.0, -6.0, 0.0))
    K = Intrinsics.from_camera_angle_x(1.2, W, H)         # wide: corners miss the box
    cfg = EnvironmentConfig(16, 8, (0.0, 0.0, 1.0))
    tex = rng.uniform(size=(8, 16, 3))
    model = blob_model()
    model.environment = EnvironmentMap(cfg, tex)
    integ = nerf_plugin.nerf_integrator(model)
    img = np.array(mi.render(mi.load_dict({"type": "scene", "integrator": integ,
                                           "sensor": sensor_dict(c2w, K)})))
    ref = reference_image(c2w, K, bg=(0.0, 0.0, 0.0))
    j, i = np.mgrid[0:K.height, 0:K.width]
    d = rays_numpy(c2w, K, i + 0.5, j + 0.5)[1].reshape(-1, 3)
    E = lookup_numpy(tex, cfg, d).reshape(K.height, K.width, 3)
    want = ref[..., :3] + (1.0 - ref[..., 4:5]) * E
    assert ref[0, 0, 4] == 0.0 and ref[..., 4].max() > 0.5
    np.testing.assert_allclose(img[..., :3], want, atol=2e-4)
    np.testing.assert_allclose(img[..., 4], 1.0)
