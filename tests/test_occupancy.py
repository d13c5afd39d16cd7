"""Tests of drnerf.occupancy: bit packing, buckets, compaction, grid refresh, culling and early
termination against plain rendering, kernel reuse, and a short training run."""
import dataclasses
import json
import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from drnerf.errors import UserError
from drnerf.bounds import SceneBounds
from drnerf.model import Model
from drnerf.occupancy import (OccupancyConfig, OccupancyGrid, OccupancySampler, bucket_size,
                              compact_indices, fit_to_budget, gather_samples, pack_bits)
from drnerf.samplers import StratifiedSampler

BOX = ((-1.0, -1.0, -1.0), (1.0, 1.0, 1.0))


class Balls:
    """Analytic test field: balls of constant density ``sigma0`` and constant colours."""

    def __init__(self, centers, radii, colors, sigma0=40.0):
        self.centers, self.radii, self.colors, self.sigma0 = centers, radii, colors, sigma0

    def _masks(self, p):
        return [dr.squared_norm(p - mi.ScalarPoint3f(c)) < r * r
                for c, r in zip(self.centers, self.radii)]

    def density(self, p):
        s = dr.zeros(mi.Float, dr.width(p))
        for m in self._masks(p):
            s = dr.select(m, self.sigma0, s)
        return s

    def __call__(self, p, d):
        s, rgb = dr.zeros(mi.Float, dr.width(p)), dr.zeros(mi.Color3f, dr.width(p))
        for m, col in zip(self._masks(p), self.colors):
            s = dr.select(m, self.sigma0, s)
            rgb = dr.select(m, mi.Color3f(*col), rgb)
        return s, rgb


def balls():
    return Balls([(-0.4, 0.0, 0.0), (0.35, 0.35, 0.2), (0.2, -0.45, -0.3)], [0.4, 0.25, 0.3],
                 [(0.9, 0.2, 0.1), (0.1, 0.8, 0.2), (0.2, 0.3, 0.9)])


def camera_rays(eye, width):
    from drnerf.camera import Intrinsics, image_rays, look_at

    K = Intrinsics.from_camera_angle_x(0.8, width, width)
    return image_rays(look_at(np.array(eye, float)), K)


def near_far(o, d):
    from drnerf.sampling import near_far as nf

    return nf(o, d, SceneBounds(aabb=BOX))


def render(field, sampler, o, d, bg=(1.0, 1.0, 1.0)):
    """Model.render_rays with bin midpoints inside BOX."""
    return Model(field, sampler, SceneBounds(aabb=BOX), bg).render_rays(o, d, None)


def render_plain(field, o, d, S, bg=(1.0, 1.0, 1.0)):
    """Reference: every candidate evaluated (no grid, no termination), bin midpoints."""
    return render(field, StratifiedSampler(S), o, d, bg)


# ------------------------------------------------------------------------------------------
# Small pieces
# ------------------------------------------------------------------------------------------

def test_pack_bits_hand_example_and_lookup():
    occ = np.zeros(64, bool)
    occ[[0, 2, 33]] = True
    words = pack_bits(mi.Bool(occ)).numpy()
    assert list(words) == [5, 2]                      # bits 0 and 2; bit 1 of word 1
    grid = OccupancyGrid(*BOX, resolution=4)         # 64 cells of size 0.5
    grid.bits = mi.UInt32(words)
    # cell c = (ix * 4 + iy) * 4 + iz: c = 0 → (0,0,0), c = 2 → (0,0,2), c = 33 → (2,0,1)
    pts = mi.Point3f([-0.9, -0.9, 0.2, -0.9, 5.0], [-0.9, -0.9, -0.8, -0.9, 0.0],
                     [-0.9, 0.2, -0.3, -0.3, 0.0])
    assert list(grid.occupied(pts).numpy()) == [True, True, True, False, False]


def test_bucket_ladder():
    assert [bucket_size(n) for n in (1, 1000, 1024, 1025, 1100, 5000, 65536, 65537)] == \
        [1024, 1024, 1024, 1280, 1280, 5120, 65536, 81920]
    for n in range(1000, 300000, 777):
        b = bucket_size(n)
        assert n <= b <= 1.25 * n + 256 and b % 256 == 0


def test_compact_indices_positions_and_padding():
    idx, valid, n = compact_indices(mi.Bool([False, True, True, False, True]))
    assert n == 3 and dr.width(idx) == 1024
    assert list(idx.numpy()[:5]) == [1, 2, 4, 4, 4]
    assert list(valid.numpy()[:5]) == [True, True, True, False, False]
    idx, valid, n = compact_indices(mi.Bool([False, False]))
    assert n == 0 and not dr.any(valid)


def test_gather_samples_from_rays_equals_gathering_the_stored_samples():
    """Samples chosen by index and computed from their rays (o_r + t d_r, r = index // S)
    are bit for bit those gathered from the stored R S points, also for one broadcast ray."""
    rng = np.random.default_rng(3)
    R, S = 7, 5
    for width in (R, 1):
        o = mi.Point3f(*[mi.Float(rng.normal(size=width).astype(np.float32)) for _ in range(3)])
        d = mi.Vector3f(*[mi.Float(rng.normal(size=width).astype(np.float32)) for _ in range(3)])
        t = mi.Float(rng.uniform(2, 6, R * S).astype(np.float32))
        dirs = dr.repeat(d, S) if width == R else d + dr.zeros(mi.Vector3f, R * S)
        points = mi.Point3f(dr.fma(dirs, t, dr.repeat(o, S) if width == R
                                   else o + dr.zeros(mi.Point3f, R * S)))
        dr.eval(points, dirs)
        idx = mi.UInt32([0, 4, 5, 17, 34, 34])
        ref_p, ref_d = gather_samples(points, dirs, idx)
        got_p, got_d = gather_samples(points, dirs, idx, rays=(o, d, t, S))
        assert dr.width(got_p) == 6 and dr.width(got_d) == 6
        for a, b in ((ref_p, got_p), (ref_d, got_d)):
            np.testing.assert_array_equal(np.asarray(a.numpy()), np.asarray(b.numpy()))
        # sample 17 is sample 2 of ray 3
        r = 3 if width == R else 0
        want = o.numpy()[:, r] + t.numpy()[17] * d.numpy()[:, r]
        np.testing.assert_allclose(np.asarray(got_p.numpy())[:, 3], want, rtol=1e-6)


def test_compact_indices_refuses_a_padded_size_below_the_count():
    with pytest.raises(ValueError, match="do not fit"):
        compact_indices(mi.Bool([True, True, True]), 2)


def test_fit_to_budget_hand_example_and_numpy_reference():
    """Whole rays in order while their kept samples fit: S = 2, keep (T T, T F, T T), P = 3
    keeps rays 0 and 1; a random mask against the cumulative count in numpy."""
    keep, ok = fit_to_budget(mi.Bool([True, True, True, False, True, True]), 2, 3)
    assert ok.numpy().tolist() == [True, True, False]
    assert keep.numpy().tolist() == [True, True, True, False, False, False]
    rng = np.random.default_rng(0)
    m = rng.random(300 * 16) < 0.3
    keep, ok = fit_to_budget(mi.Bool(m), 16, 700)
    cum = np.cumsum(m.reshape(300, 16).sum(1))
    np.testing.assert_array_equal(ok.numpy(), cum <= 700)
    np.testing.assert_array_equal(keep.numpy(), m & np.repeat(cum <= 700, 16))
    assert 0 < np.sum(cum <= 700) < 300 and keep.numpy().sum() <= 700


def test_config_validation():
    with pytest.raises(UserError, match="power of two"):
        OccupancyConfig(resolution=100)
    with pytest.raises(UserError, match="decay"):
        OccupancyConfig(decay=0.0)


# ------------------------------------------------------------------------------------------
# Grid refresh
# ------------------------------------------------------------------------------------------

def test_update_rule_ema_of_max_density():
    grid = OccupancyGrid(*BOX, resolution=8)
    const = lambda c: (lambda p: dr.zeros(mi.Float, dr.width(p)) + c)   # noqa: E731
    assert grid.occupied_fraction() == 1.0                              # conservative start
    grid.update(const(2.0), sigma_min=0.5, decay=0.9)                   # all cells visited
    np.testing.assert_allclose(grid.density.numpy(), 2.0)
    grid.update(const(1.0), sigma_min=0.5, decay=0.9)                   # max(0.9·2, 1) = 1.8
    np.testing.assert_allclose(grid.density.numpy(), 1.8, rtol=1e-6)
    for _ in range(6):                                                  # 1.8·0.9^k vs 0.5
        grid.update(const(0.0), sigma_min=0.5, decay=0.9)
    assert grid.occupied_fraction() == 1.0                              # 1.8·0.9^6 = 0.957
    for _ in range(7):
        grid.update(const(0.0), sigma_min=0.5, decay=0.9)
    assert grid.occupied_fraction() == 0.0                              # 1.8·0.9^13 = 0.458


def test_refresh_schedule_switches_to_the_late_phase():
    """Every 2 steps over 1024 cells from step 4, every 4 over 256 from step 10; the late
    decay per refresh is λ^(256/1024), so a cell decays by λ^32 between two visits in both
    phases (32^3 cells: a visit every 32 early refreshes, every 128 late ones)."""
    cfg = OccupancyConfig(resolution=32, warmup_steps=4, update_every=2, cells_per_update=1024,
                          decay=0.81, late_start=10, late_update_every=4,
                          late_cells_per_update=256)
    est = OccupancySampler(*BOX, cfg)
    due = {s: est.refresh_schedule(s) for s in range(24)}
    assert [s for s, v in due.items() if v] == [4, 6, 8, 10, 14, 18, 22]
    assert due[8] == (1024, 0.81)
    assert due[10][0] == due[22][0] == 256
    assert due[14][1] == pytest.approx(0.81 ** 0.25) == pytest.approx(0.948683, abs=1e-6)
    assert due[14][1] ** 128 == pytest.approx(0.81 ** 32)
    single = OccupancySampler(*BOX, dataclasses.replace(cfg, late_start=0))
    assert [s for s in range(24) if single.refresh_schedule(s)] == list(range(4, 24, 2))
    field = balls()
    assert est.update(14, field) and not est.update(16, field)
    assert est.grid.n_updates == 1
    with pytest.raises(UserError, match="late_start"):
        OccupancyConfig(warmup_steps=16, late_start=8)


def test_settings_saved_without_a_late_phase_keep_one_schedule():
    """A sampler or field config written before the late refresh schedule existed resumes
    with its one schedule (late_start 0); a new one has the late phase. One written before
    the sample budget resumes with bucketed batches (fill_budget False)."""
    from drnerf.hashgrid import HashGridConfig

    d = OccupancySampler(*BOX).to_dict()
    assert d["late_start"] == 512 and d["fill_budget"] is True
    old = {k: v for k, v in d.items() if not k.startswith("late_")}
    assert OccupancySampler.from_dict(old).config.late_start == 0
    assert OccupancySampler.from_dict(d).config == OccupancyConfig()
    assert OccupancyConfig.from_dict({}) == OccupancyConfig(late_start=0, fill_budget=False)
    no_budget = {k: v for k, v in d.items() if k != "fill_budget"}
    assert OccupancySampler.from_dict(no_budget).config == OccupancyConfig(fill_budget=False)
    with pytest.raises(UserError, match="OccupancyConfig: unknown keys"):
        OccupancyConfig.from_dict({"late_begin": 4})
    f = dataclasses.asdict(HashGridConfig())
    assert HashGridConfig.from_dict(f).occupancy.late_start == 512
    f["occupancy"] = {k: v for k, v in f["occupancy"].items() if not k.startswith("late_")}
    assert HashGridConfig.from_dict(f).occupancy.late_start == 0


def test_partial_updates_visit_every_cell_once_per_sweep():
    grid = OccupancyGrid(*BOX, resolution=16)                           # 4096 cells
    seen = np.zeros(grid.n_cells, int)
    for _ in range(8):                                                  # 8 x 512 = 4096
        seen[grid.cells_for_update(512).numpy()] += 1
        grid.n_updates += 1
    assert np.all(seen == 1)


def test_empty_region_produces_no_samples():
    field = balls()
    est = OccupancySampler(*BOX, OccupancyConfig(resolution=64, n_samples=96))
    est.grid.update(field.density, est.sigma_min, 0.95)                # every cell once
    o, d = camera_rays((2.5, -2.0, 1.5), 48)
    near, far = near_far(o, d)
    t, points, dirs = est.candidates(o, d, near, far, key=None)
    keep = est.sample(field, o, d, near, far).keep.numpy()
    p = np.asarray(points.numpy()).T[keep]
    assert len(p) > 500
    cell_diag = math.sqrt(3) * 2.0 / 64
    dist = np.min([np.linalg.norm(p - np.array(c), axis=1) - r
                   for c, r in zip(field.centers, field.radii)], axis=0)
    assert np.all(dist < cell_diag + 1e-6)      # every kept sample lies in a cell touching a ball
    total = int(np.sum(np.asarray((dr.repeat(far - near, 96) > 0).numpy())))
    assert len(p) < 0.25 * total                # and most of the box was skipped


# ------------------------------------------------------------------------------------------
# Culling and early termination do not change images
# ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("refresh", [False, True])
def test_culled_render_matches_plain_render(refresh):
    """All-occupied grid (fresh): culling + early termination change no pixel by more than
    1e-3 against evaluating every candidate. Refreshed grid: the same except where a cell's
    random probe points all missed a ball that only grazes the cell (the grid is a stochastic
    estimate, as in instant-NGP): >= 99 % of pixels within 1e-3."""
    field = balls()
    S = 96
    est = OccupancySampler(*BOX, OccupancyConfig(resolution=64, n_samples=S))
    for k in range(4 if refresh else 0):
        est.grid.update(field.density, est.sigma_min, 0.95, seed=k)
    o, d = camera_rays((0.5, -3.0, 1.0), 40)
    near, far = near_far(o, d)
    ours = render(field, est, o, d)
    ref = render_plain(field, o, d, S)
    err = np.abs(np.asarray(ours["rgb"].numpy()) - np.asarray(ref["rgb"].numpy())).max(axis=0)
    if refresh:
        assert np.mean(err <= 1e-3) >= 0.99 and err.mean() < 1e-3
    else:
        assert err.max() <= 1e-3
        assert np.abs(ours["opacity"].numpy() - ref["opacity"].numpy()).max() <= 1e-3
    evaluated, candidates = ours["n_evaluated"], int(np.sum(dr.repeat(far > near, S).numpy()))
    # termination (fresh grid) and also culling (refreshed) really skipped samples
    assert evaluated < (0.4 if refresh else 0.95) * candidates


def random_hashgrid_field():
    """A small hash-grid field in BOX whose table holds N(0, 1.5) values (a trained-looking
    mix of empty and dense space), seeded."""
    from drnerf.hashgrid import TABLE_KEY, HashGridConfig, HashGridField

    cfg = HashGridConfig(n_levels=4, log2_table_size=12, finest_resolution=64, density_hidden=16,
                         colour_hidden=16, aabb_min=BOX[0], aabb_max=BOX[1],
                         occupancy=OccupancyConfig(n_samples=64))
    field = HashGridField(cfg)
    rng = np.random.default_rng(3)
    field.load_params({TABLE_KEY: mi.TensorXf(
        rng.normal(0, 1.5, field.n_table_params).astype(np.float32))})
    return field


def test_hashgrid_field_culled_render_and_gradients_match():
    """A trained-looking hash-grid field, all-occupied grid: images and parameter gradients
    with compaction + termination match the plain render."""
    field = random_hashgrid_field()
    est = field.make_sampler()
    o, d = camera_rays((0.0, -3.0, 0.5), 24)
    images, grads = [], []
    for run in (lambda: render(field, est, o, d)["rgb"],
                lambda: render_plain(field, o, d, 64)["rgb"]):
        w = dr.detach(field.params["colour.layers.4.weights"])
        dr.enable_grad(w)
        field.load_params({"colour.layers.4.weights": w})
        rgb = run()
        dr.backward(dr.sum(dr.sum(rgb)))
        images.append(np.asarray(rgb.numpy()))
        grads.append(np.asarray(dr.grad(w).numpy()))
    assert np.abs(images[0] - images[1]).max() <= 1e-3
    np.testing.assert_allclose(grads[0], grads[1], rtol=2e-3, atol=1e-3)


def test_ray_gradients_match_without_parameter_gradients():
    """Derivatives with respect to the rays (a camera pose) while the field's parameters are
    not differentiated, as in localisation: the culled, terminated render gives the plain
    render's gradient (the one-pass render's values are detached, so it must not be used)."""
    field = random_hashgrid_field()
    assert not any(dr.grad_enabled(v) for v in field.params.values())
    est = field.make_sampler()
    o, d = camera_rays((0.0, -3.0, 0.5), 24)
    grads = []
    for run in (lambda o_: render(field, est, o_, d)["rgb"],
                lambda o_: render_plain(field, o_, d, 64)["rgb"]):
        shift = mi.Vector3f(0.0, 0.0, 0.0)
        dr.enable_grad(shift)
        rgb = run(o + shift)
        dr.backward(dr.sum(rgb.x + 2 * rgb.y + 3 * rgb.z))
        grads.append(np.asarray(dr.grad(shift)).ravel())
    assert np.abs(grads[1]).max() > 1.0                  # the rays' derivative is not ~0
    np.testing.assert_allclose(grads[0], grads[1], rtol=2e-3, atol=1e-2)


@pytest.mark.parametrize("step", [0, 1000])          # before and after early termination
def test_sample_budget_keeps_whole_rays_and_their_colours(step):
    """Training with gradients and a budget of P samples: the rays that fit (a prefix, the
    next ray would overflow P) render exactly as without a budget, the others render no
    sample; the field is evaluated on a batch of exactly P."""
    field = random_hashgrid_field()
    o, d = camera_rays((0.0, -3.0, 0.5), 24)
    P = 3000
    cfg = field.config.occupancy
    out = {}
    for fill in (True, False):
        est = OccupancySampler(*BOX, dataclasses.replace(cfg, fill_budget=fill),
                               target_samples=P)
        w = dr.detach(field.params["colour.layers.4.weights"])
        dr.enable_grad(w)
        field.load_params({"colour.layers.4.weights": w})
        model = Model(field, est, SceneBounds(aabb=BOX))
        s = est.sample(field, *_field_rays(model, o, d), key=5, step=step)
        out[fill] = (model.render_rays(o, d, 5, step=step), s)
    (a, sa), (b, sb) = out[True], out[False]
    ok = a["ray_mask"].numpy()
    assert "ray_mask" not in b and sa.n_pad == P and sb.n_pad is None
    counts = sb.keep.numpy().reshape(-1, 64).sum(1)
    n_ok = int(ok.sum())
    assert ok[:n_ok].all() and not ok[n_ok:].any()            # a prefix
    assert counts[:n_ok].sum() <= P < counts[:n_ok + 1].sum()  # the next ray would overflow
    assert a["n_evaluated"] == counts[:n_ok].sum()
    ra, rb = np.asarray(a["rgb"].numpy()), np.asarray(b["rgb"].numpy())
    np.testing.assert_allclose(ra[:, :n_ok], rb[:, :n_ok], atol=1e-5)
    assert np.all(a["opacity"].numpy()[n_ok:] == 0)


def _field_rays(model, o, d):
    """(o, d, near, far) as Model.render_rays hands them to its sampler."""
    from drnerf.sampling import near_far as nf

    near, far = nf(o, d, model.bounds)
    return o, d, near, far


# ------------------------------------------------------------------------------------------
# The segment-marching renderer (inference)
# ------------------------------------------------------------------------------------------

def culled_hashgrid_field():
    """:func:`random_hashgrid_field` made denser (density logit + 2.5: most rays turn opaque)
    and its sampler, whose grid (one full refresh at σ_min = 12) culls about a quarter of the
    cells."""
    field = random_hashgrid_field()
    b = field.params["density.layers.2.bias"].numpy()
    b[0] += 2.5
    field.load_params({"density.layers.2.bias": mi.TensorXf(b)})
    est = field.make_sampler()
    est.grid.update(field.density, 12.0, 0.95, seed=0)
    assert 0.5 < est.grid.occupied_fraction() < 0.9
    return field, est


@pytest.mark.parametrize("n_segments", [1, 3, 8, 64])
def test_marched_render_equals_sample_and_render_rays(n_segments):
    """OccupancySampler.render (segments of candidates, rays compacted, the quadrature summed
    per ray) gives Model.render_rays' culled and terminated image (the same samples, weights
    and cut-off T_min): rgb and opacity within 2e-6, depth within 2e-5 (float rounding: the
    optical depths are summed in another order), for segment counts that do (1, 8, 64) and do
    not (3) divide S = 64, on a culling grid. With one segment it evaluates every kept
    candidate; with at least render_rays' segments (render_segments, 8), no more than it does."""
    field, est = culled_hashgrid_field()
    o, d = camera_rays((0.3, -3.0, 0.8), 32)
    near, far = near_far(o, d)
    with dr.suspend_grad():
        ref = render(field, est, o, d)
        ours = est.render(field, o, d, near, far, mi.Color3f(1.0, 1.0, 1.0), n_segments)
    rgb_ref, rgb = np.asarray(ref["rgb"].numpy()), np.asarray(ours["rgb"].numpy())
    assert np.abs(rgb - rgb_ref).max() <= 2e-6
    assert np.abs(ours["opacity"].numpy() - ref["opacity"].numpy()).max() <= 2e-6
    assert np.abs(ours["depth"].numpy() - ref["depth"].numpy()).max() <= 2e-5
    opacity = ref["opacity"].numpy()
    assert opacity.max() > 0.9 and opacity.min() < 0.1      # opaque and empty pixels both
    t, points, _ = est.candidates(o, d, near, far, None)
    kept = int(dr.count(est.candidate_mask(t, far, points))[0])
    if n_segments == 1:                  # one segment: every kept candidate, nothing stops
        assert ours["n_evaluated"] == kept
    if n_segments >= est.render_segments:          # as fine a march as render_rays' or finer
        assert ours["n_evaluated"] <= ref["n_evaluated"] < kept


def test_termination_segments_change_cost_only():
    """The marching pass of training (gradients on) keeps the same samples whatever its
    number of segments: a sample is alive iff its transmittance, which only the samples
    before it decide, is >= T_min. Kept masks are equal, and the render with gradients and
    its parameter gradient agree within float rounding; fewer segments only evaluate more
    samples in the density-only pass."""
    import dataclasses

    field, est = culled_hashgrid_field()
    o, d = camera_rays((0.3, -3.0, 0.8), 24)
    near, far = near_far(o, d)
    runs = []
    for n_seg in (1, 2, 4, 7):
        est.config = dataclasses.replace(est.config, termination_segments=n_seg)
        w = dr.detach(field.params["colour.layers.4.weights"])
        dr.enable_grad(w)
        field.load_params({"colour.layers.4.weights": w})
        s = est.sample(field, o, d, near, far, key=None, step=None)
        rgb = render(field, est, o, d)["rgb"]
        dr.backward(dr.sum(dr.sum(rgb)))
        runs.append((s.keep.numpy(), s.n_marched, np.asarray(rgb.numpy()),
                     np.asarray(dr.grad(w).numpy())))
    keep0, marched0, rgb0, grad0 = runs[0]
    assert 0 < keep0.sum() < marched0                  # termination drops marched samples
    for keep, marched, rgb, grad in runs[1:]:
        np.testing.assert_array_equal(keep, keep0)
        assert marched <= marched0
        np.testing.assert_allclose(rgb, rgb0, atol=1e-6)
        np.testing.assert_allclose(grad, grad0, rtol=1e-5, atol=1e-6)
    assert runs[-1][1] < marched0                      # more segments march fewer samples


def test_segment_samples_are_the_midpoint_candidates_and_their_deltas():
    """The marcher's t_i and δ_i (computed per sample from near, far) are exactly
    stratified_samples' midpoints and deltas_from_t's intervals (δ_{S-1} = far - t_{S-1})."""
    from drnerf.render import deltas_from_t
    from drnerf.sampling import stratified_samples

    S = 8
    est = OccupancySampler(*BOX, OccupancyConfig(resolution=16, n_samples=S))
    near, far = mi.Float(0.5, 2.0, 1.0), mi.Float(3.5, 2.25, 7.0)
    t_ref = stratified_samples(near, far, S)
    delta_ref = deltas_from_t(t_ref, far, S)
    j = dr.arange(mi.UInt32, 3 * S)
    t, delta, _ = est._segment_t(near, far, j // S, j % S)
    np.testing.assert_array_equal(t.numpy(), t_ref.numpy())
    np.testing.assert_array_equal(delta.numpy(), delta_ref.numpy())
    assert delta.numpy()[S - 1] == np.float32(3.5) - t_ref.numpy()[S - 1]   # 0.1875, not 0.375


@pytest.mark.parametrize("t_min", [1e-4, 1e-3])
def test_marched_render_of_analytic_balls_and_missing_rays(t_min):
    """Balls (opaque, T falls below T_min inside them): the marched render equals the plain
    render (every candidate, no termination) within T_min on a fresh all-occupied grid (the
    samples it drops hold the weight T left at the cut-off, below T_min, so a pixel moves by at
    most T_min |c - bg| <= T_min), and rays that miss the box are pure background (opacity 0,
    depth 0). 1e-3 is the fast config's cut-off."""
    field = balls()
    S = 96
    est = OccupancySampler(*BOX, OccupancyConfig(resolution=64, n_samples=S,
                                                 min_transmittance=t_min))
    o, d = camera_rays((0.5, -3.0, 1.0), 40)
    k = np.linspace(-3.0, 3.0, 16)
    o_miss = np.stack([np.full(16, 2.5), k, 0.3 * k])   # x = 2.5 > 1 moving along y: misses
    d_miss = np.tile([[0.0], [1.0], [0.0]], (1, 16))
    o = mi.Point3f(np.concatenate([np.asarray(o.numpy()), o_miss], axis=1).astype(np.float32))
    d = mi.Vector3f(np.concatenate([np.asarray(d.numpy()), d_miss], axis=1).astype(np.float32))
    near, far = near_far(o, d)
    with dr.suspend_grad():
        ours = est.render(field, o, d, near, far, mi.Color3f(0.2, 0.4, 0.6))
    ref = render_plain(field, o, d, S, bg=(0.2, 0.4, 0.6))
    err = np.abs(np.asarray(ours["rgb"].numpy()) - np.asarray(ref["rgb"].numpy())).max()
    assert err <= t_min + 2e-6
    miss = ~(far > near).numpy()
    assert miss.sum() >= 16
    np.testing.assert_array_equal(ours["opacity"].numpy()[miss], 0.0)
    np.testing.assert_array_equal(ours["depth"].numpy()[miss], 0.0)
    np.testing.assert_allclose(np.asarray(ours["rgb"].numpy())[:, miss].T,
                               np.tile([0.2, 0.4, 0.6], (miss.sum(), 1)), atol=1e-7)
    hit_pixels = (ref["opacity"].numpy() > 0.99).sum()
    assert hit_pixels > 100                           # the balls are really in the image


def test_marched_render_of_another_view_compiles_nothing():
    """Segments share kernels (the segment start is opaque) and batch sizes are not padded,
    yet a second view, with other ray and sample counts in every segment, compiles no kernel:
    Dr.Jit kernels do not depend on array sizes."""
    from drnerf.camera import Intrinsics, look_at

    field, est = culled_hashgrid_field()
    model = Model(field, est, SceneBounds(aabb=BOX), (1.0, 1.0, 1.0))
    K = Intrinsics.from_camera_angle_x(0.8, 24, 20)
    model.render_camera(look_at(np.array((0.3, -3.0, 0.8))), K)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history_clear()
    try:
        img = model.render_camera(look_at(np.array((-2.5, 1.0, -1.5))), K)
        history = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    jit = [k for k in history if k["type"] == dr.KernelType.JIT]
    assert len(jit) > 10 and 0.05 < img["opacity"].mean() < 0.95
    assert [k for k in jit if not k["cache_hit"] or k["cache_disk"]] == []


def test_render_camera_uses_the_marched_renderer_and_matches_render_rays():
    """Model.render_camera (chunks of the marched renderer, here 5 chunks) and
    Model.render_rays_chunked equal Model.render_rays over the same pixel-centre rays within
    2e-6 (rgb, opacity) and 2e-5 (depth)."""
    from drnerf.camera import Intrinsics, image_rays, look_at

    field, est = culled_hashgrid_field()
    model = Model(field, est, SceneBounds(aabb=BOX), (1.0, 1.0, 1.0))
    K = Intrinsics.from_camera_angle_x(0.8, 20, 16)
    c2w = look_at(np.array((0.3, -3.0, 0.8)))
    chunk = 64 * est.render_samples_per_ray                 # 64 rays a chunk: 5 chunks
    img = model.render_camera(c2w, K, bg="model", chunk_samples=chunk)
    o, d = image_rays(c2w, K)
    with dr.suspend_grad():
        ref = model.render_rays(o, d, None)
        chunked = model.render_rays_chunked(o, d, chunk_samples=chunk)
    rgb_ref = np.asarray(ref["rgb"].numpy()).T.reshape(16, 20, 3)
    assert np.abs(img["rgb"] - rgb_ref).max() <= 2e-6
    assert np.abs(img["opacity"] - ref["opacity"].numpy().reshape(16, 20)).max() <= 2e-6
    assert np.abs(img["depth"] - ref["depth"].numpy().reshape(16, 20)).max() <= 2e-5
    assert np.abs(np.asarray(chunked["rgb"].numpy()) - np.asarray(ref["rgb"].numpy())).max() \
        <= 2e-6
    np.testing.assert_array_equal(chunked["hit"].numpy(), ref["hit"].numpy())


# ------------------------------------------------------------------------------------------
# Persistence
# ------------------------------------------------------------------------------------------

def test_sampler_round_trip_keeps_grid_and_refresh_counter():
    from drnerf.samplers import sampler_from_dict

    field = balls()
    est = OccupancySampler(*BOX, OccupancyConfig(resolution=32, n_samples=64))
    est.grid.update(field.density, est.sigma_min, 0.95, count=1000)
    est.grid.update(field.density, est.sigma_min, 0.95, count=1000)
    back = sampler_from_dict(json.loads(json.dumps(est.to_dict())))
    assert isinstance(back, OccupancySampler) and back.config == est.config
    back.load_state(est.state_arrays())
    np.testing.assert_array_equal(back.grid.bits.numpy(), est.grid.bits.numpy())
    np.testing.assert_array_equal(back.grid.density.numpy(), est.grid.density.numpy())
    assert back.grid.n_updates == est.grid.n_updates == 2
    np.testing.assert_array_equal(back.grid.cells_for_update(1000).numpy(),
                                  est.grid.cells_for_update(1000).numpy())
    with pytest.raises(UserError, match="cells"):
        OccupancySampler(*BOX, OccupancyConfig(resolution=16)).load_state(est.state_arrays())


# ------------------------------------------------------------------------------------------
# Training through drnerf.train.Trainer: kernel reuse and a PSNR a broken culling cannot reach
# ------------------------------------------------------------------------------------------

def balls_dataset(n, width, seed):
    """In-memory Blender-like dataset of :func:`balls` (straight alpha, 256 samples/ray)."""
    from pathlib import Path

    from drnerf.camera import Intrinsics, image_rays, spherical_pose
    from drnerf.loaders import Dataset

    field, rng = balls(), np.random.default_rng(seed)
    c2w = spherical_pose(rng.uniform(0, 360, n), rng.uniform(-20, 60, n), 3.2)
    K = Intrinsics.from_camera_angle_x(0.8, width, width)
    images = []
    for k in range(n):
        o, d = image_rays(c2w[k], K)
        r = render_plain(field, o, d, 256, bg=None)
        a = np.asarray(r["opacity"].numpy())
        rgb = np.asarray(r["rgb"].numpy()).T / np.maximum(a, 1e-6)[:, None]
        images.append(np.concatenate([rgb, a[:, None]], 1).reshape(width, width, 4))
    return Dataset(np.stack(images).astype(np.float32), c2w, [K] * n, None, None,
                   np.array(BOX), "srgb", "train", Path("."), "memory")


class MirroredGrid(OccupancyGrid):
    """A deliberately broken grid: looks up the cell of -p instead of p."""

    def occupied(self, points):
        return super().occupied(-points)


def tiny_trainer(tmp_path, iters, grid_cls=OccupancyGrid, width=16, target=1 << 12):
    from drnerf.hashgrid import HashGridConfig, HashGridField
    from drnerf.train import TrainConfig, Trainer, TrainingData

    cfg = HashGridConfig(n_levels=8, log2_table_size=14, base_resolution=8,
                         finest_resolution=128, density_hidden=32, colour_hidden=32,
                         aabb_min=BOX[0], aabb_max=BOX[1], target_samples=target,
                         occupancy=OccupancyConfig(n_samples=64))
    est = OccupancySampler(*BOX, OccupancyConfig(resolution=32, n_samples=64, warmup_steps=16,
                                                   update_every=8, cells_per_update=1 << 15,
                                                   decay=0.8, termination_start=8),
                              target_samples=target)
    est.grid = grid_cls(*BOX, 32)
    tc = TrainConfig(field="hashgrid", iters=iters, batch_rays=256, lr=2e-2, val_every=0,
                     ckpt_every=0, betas=(0.9, 0.99))
    data = TrainingData(balls_dataset(20, width, 0), balls_dataset(3, width, 1), tmp_path,
                        "test views")
    model = Model(HashGridField(cfg), est, SceneBounds(aabb=BOX))
    return Trainer(model, tc, data, tmp_path, progress=False)


def test_steady_state_steps_compile_nothing(tmp_path):
    """Seeds, counts and learning rates are opaque and sizes bucketed: a step whose shapes
    (rays, compacted buckets, grid refresh or not) were seen before compiles no kernel."""
    trainer = tiny_trainer(tmp_path, 40)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    dr.kernel_history_clear()
    seen, repeats = set(), 0
    try:
        for _ in range(40):
            rays, step = trainer.n_rays, trainer.step + 1
            stats = trainer.train_step()
            history = dr.kernel_history()
            compiled = sum(1 for k in history if k["type"] == dr.KernelType.JIT
                           and (not k["cache_hit"] or k["cache_disk"]))
            refresh = step >= 16 and (step - 16) % 8 == 0
            shape = (rays, stats.get("buckets", ()), bucket_size(stats["evaluated"]), refresh)
            if shape in seen:
                repeats += 1
                assert compiled == 0, (step, shape)
            seen.add(shape)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert repeats >= 20          # most steps reuse an earlier step's kernels


def test_training_steps_evaluate_the_budget_in_one_batch_shape(tmp_path):
    """With the sample budget every training evaluation of the field has the budget's width
    (one set of kernel shapes) while the ray count adapts; steps drop the rays that do not
    fit (fewer rays used than drawn) and the controller asks for 5 % more than it needs."""
    from drnerf.hashgrid import HashGridField

    widths = []

    class Recording(HashGridField):
        def __call__(self, points, dirs):
            if not self._inference():
                widths.append(dr.width(points))
            return super().__call__(points, dirs)

    trainer = tiny_trainer(tmp_path, 40, target=1 << 14)
    trainer.model.field.__class__ = Recording
    assert trainer.rays_per_step.headroom == 1.05
    rays, cut = set(), 0
    for _ in range(40):
        stats = trainer.train_step()
        rays.add(stats["rays"])
        assert stats["evaluated"] <= 1 << 14 and stats["rays_used"] <= stats["rays"]
        cut += stats["rays_used"] < stats["rays"]
    assert set(widths) == {1 << 14} and len(widths) == 40
    assert len(rays) >= 2 and cut >= 10


def test_short_training_reaches_psnr_that_broken_culling_cannot(tmp_path):
    """200 steps on 20 views of 16x16: >= 21 dB test PSNR. Chosen by experiment: the correct
    sampler reaches 22.2 dB; with the grid looked up at -p (MirroredGrid, otherwise the same
    run) 17.3 dB, and that run plateaus there (17.2 dB at 130 steps already); 21 dB leaves
    > 1 dB of margin on both sides."""
    ok = tiny_trainer(tmp_path / "ok", 200)
    for _ in range(200):
        ok.train_step()
    good = ok.validate()
    broken = tiny_trainer(tmp_path / "broken", 200, grid_cls=MirroredGrid)
    for _ in range(200):
        broken.train_step()
    bad = broken.validate()
    assert good >= 21.0 > bad, (good, bad)
    assert ok.model.sampler.grid.occupied_fraction() < 0.3   # the grid really culls


def test_checkpoint_round_trip_keeps_grid_and_renders_the_same(tmp_path):
    """Model.save / load_model restore the hash-grid field and its occupancy sampler: the
    reloaded run renders the same pixels."""
    from drnerf.hashgrid import TABLE_KEY, HashGridConfig, HashGridField
    from drnerf.model import load_model

    cfg = HashGridConfig(n_levels=4, log2_table_size=12, finest_resolution=64, density_hidden=16,
                         colour_hidden=16, aabb_min=BOX[0], aabb_max=BOX[1],
                         occupancy=OccupancyConfig(n_samples=48, resolution=32))
    field = HashGridField(cfg)
    field.load_params({TABLE_KEY: mi.TensorXf(
        np.random.default_rng(5).normal(0, 1.5, field.n_table_params).astype(np.float32))})
    bias = np.zeros(16, np.float32)
    bias[0] = -3.0                                  # σ = e^(g_0 - 3): parts of the box empty
    field.load_params({"density.layers.2.bias": mi.TensorXf(bias)})
    model = Model(field, None, SceneBounds(aabb=BOX))
    est = model.sampler
    est.grid.update(field.density, est.sigma_min, 0.95)
    assert est.grid.occupied_fraction() < 1.0
    model.save(tmp_path, 7)
    loaded = load_model(tmp_path)
    assert isinstance(loaded.sampler, OccupancySampler) and loaded.record.step == 7
    np.testing.assert_array_equal(loaded.sampler.grid.bits.numpy(), est.grid.bits.numpy())
    cells = loaded.occupied_cells()
    assert len(cells) == round(est.grid.occupied_fraction() * 32 ** 3)
    assert np.all(loaded.density(cells[:50]) >= 0)
    o, d = camera_rays((0.0, -3.0, 0.5), 16)
    with dr.suspend_grad():
        a = model.render_rays(o, d)["rgb"].numpy()
        b = loaded.render_rays(o, d)["rgb"].numpy()
    np.testing.assert_array_equal(a, b)


def colour_spread_after_training(tmp_path, seed, steps=80, **overrides):
    """Train the fast config's recipe (its Adam: lr 3e-2, betas (0.9, 0.99), eps 1e-15) on a
    small version of the field for ``steps`` steps on 20 views of 16x16 :func:`balls` (13 %
    of the pixels covered); return the smallest per-channel standard deviation of the colour
    at 20k random points with σ > 1 (inside the balls)."""
    from drnerf.hashgrid import HashGridConfig, HashGridField
    from drnerf.train import TrainConfig, Trainer, TrainingData

    cfg = HashGridConfig(n_levels=8, log2_table_size=14, base_resolution=8,
                         finest_resolution=128, density_hidden=32, colour_hidden=32,
                         aabb_min=BOX[0], aabb_max=BOX[1], target_samples=1 << 12,
                         occupancy=OccupancyConfig(n_samples=64), seed=seed, **overrides)
    est = OccupancySampler(*BOX, OccupancyConfig(resolution=32, n_samples=64, warmup_steps=16,
                                                   update_every=8, cells_per_update=1 << 15,
                                                   termination_start=8),
                             target_samples=1 << 12)
    tc = TrainConfig(field="fast", iters=1000, batch_rays=256, val_every=0, ckpt_every=0,
                     seed=seed)
    data = TrainingData(balls_dataset(20, 16, 0), balls_dataset(1, 16, 1), tmp_path,
                        "test views")
    model = Model(HashGridField(cfg), est, SceneBounds(aabb=BOX))
    trainer = Trainer(model, tc, data, tmp_path, progress=False)
    for _ in range(steps):
        trainer.train_step()
    trainer.field.load_params(trainer.opt)
    p = np.random.default_rng(0).uniform(BOX[0], BOX[1], (20000, 3)).astype(np.float32)
    with dr.suspend_grad():
        sigma, rgb = trainer.field(mi.Point3f(*[mi.Float(p[:, k]) for k in range(3)]),
                                   mi.Vector3f(0, 0, 1))
    inside = sigma.numpy() > 1
    assert inside.sum() > 500                   # the geometry did train
    return float(np.min(rgb.numpy().T[inside].std(axis=0)))


@pytest.mark.parametrize("seed", [1, 2])
def test_colour_mlp_does_not_collapse_early(tmp_path, seed):
    """The 20 dB stall on thin objects: the colour MLP died (every hidden unit of its first
    layer negative for every input) within ~50 steps, so the image kept one flat colour while
    the geometry trained. Measured with this helper after 80 steps, seeds 0-4: ReLU hidden
    units gave a smallest channel spread of 0.13, 0.008, 0.000, 0.010, 0.35 (three dead),
    leaky ReLU (the default) 0.29, 0.23, 0.14, 0.27, 0.28."""
    assert colour_spread_after_training(tmp_path, seed) > 0.05

