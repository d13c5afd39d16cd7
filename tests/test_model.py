"""drnerf.model (the Model), drnerf.checkpoint (the run record) and exact resume.

The version-1 fixtures in tests/fixtures were written by drnerf before the run record existed
(tests/fixtures/make_legacy_v1.py), together with the pixels that code rendered from them.
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from drnerf.camera import Intrinsics
from drnerf.cli import main
from drnerf.errors import UserError
from drnerf.model import load_model
from drnerf.train import TrainConfig, build_trainer, lr_at

from test_train import write_sphere_dataset

FIXTURES = Path(__file__).parent / "fixtures"


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    return write_sphere_dataset(tmp_path_factory.mktemp("sphere"), n_train=8, n_test=1, size=12)


# ------------------------------------------------------------------ version-1 checkpoints

@pytest.mark.parametrize("name", ["mlp", "hashgrid"])
def test_version_1_checkpoints_load_and_render_as_before(name):
    expected = json.loads((FIXTURES / "legacy_v1.json").read_text())
    model = load_model(FIXTURES / f"legacy_v1_{name}")
    assert model.record.step == 24 and model.record.version == 2
    assert model.record.train["seed"] == 3 and model.bg == (1.0, 1.0, 1.0)
    if name == "hashgrid":
        assert model.sampler.type == "occupancy" and model.sampler.grid.n_updates == 1
        assert model.field.config.occupancy.resolution == 16
        assert model.occupied_cells().shape[1] == 3
    K = Intrinsics(*expected["K"][:4], *expected["K"][4:])
    out = model.render_camera(np.array(expected["c2w"]), K, bg=None)
    for k in ("rgb", "opacity", "depth"):
        np.testing.assert_allclose(out[k], np.array(expected[name][k]), atol=2e-6)
    assert out["opacity"].max() > 0.05


def test_version_1_run_resumes(sphere, tmp_path):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(FIXTURES / "legacy_v1_mlp", run)
    trainer = build_trainer(sphere, run, resume=True, overrides={"iters": 26}, progress=False)
    assert trainer.step == 24 and trainer.n_rays == 64
    assert trainer.run()["step"] == 26
    assert json.loads((run / "checkpoint.json").read_text())["version"] == 2


def test_newer_or_unknown_version_is_one_line_and_exit_2(tmp_path, capsys):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(FIXTURES / "legacy_v1_mlp", run)
    meta = json.loads((run / "checkpoint.json").read_text())
    for version, message in ((3, "newer"), ("x", "unknown format version")):
        (run / "checkpoint.json").write_text(json.dumps({**meta, "version": version}))
        with pytest.raises(UserError, match=message):
            load_model(run)
        assert main(["eval", str(run)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0]


# ------------------------------------------------------------------ point queries

def test_density_and_query_equal_the_field_across_chunks(monkeypatch, rng):
    import drnerf.model as M

    model = load_model(FIXTURES / "legacy_v1_hashgrid")
    p = rng.uniform(-1, 1, (1000, 3)).astype(np.float32)
    d = rng.normal(size=(1000, 3))
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    with dr.suspend_grad():
        sigma, rgb = model.field(mi.Point3f(*p.T), mi.Vector3f(*d.T))
    monkeypatch.setattr(M, "QUERY_CHUNK", 300)                   # 4 chunks, a ragged end
    s2, c2 = model.query(p, d)
    np.testing.assert_allclose(s2, sigma.numpy(), rtol=1e-5)
    np.testing.assert_allclose(c2, np.asarray(rgb.numpy()).T, rtol=1e-5)
    np.testing.assert_allclose(model.density(p), sigma.numpy(), rtol=1e-5)
    np.testing.assert_allclose(model.aabb, [[-1.5] * 3, [1.5] * 3])


# ------------------------------------------------------------------ the optimizer's state

def test_adam_state_round_trip_takes_the_same_next_step():
    from drnerf.optim import adam_state_arrays, check_adam_layout, load_adam_state, make_adam

    def step(opt, g):
        x = opt["x"]
        dr.backward(dr.sum(x * mi.TensorXf(g)))
        opt.step()

    g = np.array([0.5, -1.0, 2.0], np.float32)
    a = make_adam({"x": mi.TensorXf(np.array([1.0, 2.0, 3.0], np.float32))}, 0.1, (0.9, 0.99),
                  1e-8)
    step(a, g)
    b = make_adam({"x": mi.TensorXf(a["x"].numpy())}, 0.1, (0.9, 0.99), 1e-8)
    load_adam_state(b, adam_state_arrays(a))
    step(a, 2 * g)
    step(b, 2 * g)
    np.testing.assert_array_equal(a["x"].numpy(), b["x"].numpy())
    assert adam_state_arrays(b)["x/t"][0] == 2
    a.state["x"] = a.state["x"][:3]                      # another layout: refused, one line
    with pytest.raises(UserError, match="Dr.Jit's optimizer changed"):
        check_adam_layout(a)


# ------------------------------------------------------------------ exact resume, in process

def _fast_config(**kw):
    return TrainConfig(**{**dict(field="fast", iters=40, batch_rays=64, val_every=0,
                                 ckpt_every=0, seed=5), **kw})


def _trainer_state(t) -> dict:
    """Every piece of a trainer's state as numpy / Python values."""
    from drnerf.optim import adam_state_arrays

    t.model.field.load_params(t.opt)
    out = {f"model/{k}": np.asarray(v) for k, v in t.model.state_arrays().items()}
    out.update({f"opt/{k}": v for k, v in adam_state_arrays(t.opt).items()})
    out.update(step=t.step, elapsed=t.elapsed, n_rays=t.n_rays,
               samples_per_ray=t.rays_per_step.samples_per_ray,
               lr=lr_at(t.config, t.step, t.elapsed), train_state=t.train_state())
    return out


def test_fast_state_round_trip_is_exact(sphere, tmp_path, one_thread):
    """Save after 30 steps (grid refreshed at 16 and 24), load into a fresh trainer: every
    piece of state compares equal, and the next two steps give the same losses and weights."""
    a = build_trainer(sphere, tmp_path / "run", _fast_config(), progress=False)
    for _ in range(30):
        a.train_step()
    assert a.model.sampler.grid.n_updates == 2 and a.n_rays != 64
    a.save()
    b = build_trainer(None, tmp_path / "run", resume=True, progress=False)
    sa, sb = _trainer_state(a), _trainer_state(b)
    assert sa.keys() == sb.keys() and len(sa) > 20
    for k in sa:
        np.testing.assert_array_equal(np.asarray(sb[k]), np.asarray(sa[k]), err_msg=k)
    for _ in range(2):
        assert a.train_step() == b.train_step()
    for k, v in _trainer_state(a).items():
        if k.startswith(("model/", "opt/")):
            np.testing.assert_array_equal(_trainer_state(b)[k], v, err_msg=k)


def test_fast_pose_refine_round_trip_is_exact(sphere, tmp_path, one_thread):
    """--pose-refine on a hash grid: save at step 30 (pose warm-up over at 10, coarse-to-fine
    still fading levels in until 40), resume in a fresh trainer: the corrections, their Adam
    moments and the level weights compare equal, and the next two steps give the same losses,
    weights and corrections."""
    cfg = _fast_config(pose_refine=True, pose_warmup=10, pose_c2f=40, pose_lr=0.01)
    a = build_trainer(sphere, tmp_path / "run", cfg, progress=False)
    for _ in range(30):
        a.train_step()
    a.save()
    b = build_trainer(None, tmp_path / "run", resume=True, progress=False)
    assert b.poses is not None and b.poses.c2f_steps == 40
    pa, pb = a.poses.state_arrays(), b.poses.state_arrays()
    assert pa.keys() == pb.keys() and np.abs(pa["omega"]).max() > 1e-4   # the poses moved
    for k in pa:
        np.testing.assert_array_equal(pb[k], pa[k], err_msg=k)
    sa, sb = _trainer_state(a), _trainer_state(b)
    for k in sa:
        np.testing.assert_array_equal(np.asarray(sb[k]), np.asarray(sa[k]), err_msg=k)
    for _ in range(2):
        assert a.train_step() == b.train_step()
    from drnerf.poses import c2f_level_weights

    expect = c2f_level_weights(31, a.field.config.n_levels, 40)     # set by step 31
    assert expect.min() < 1                                         # finer levels still fading
    for t in (a, b):
        np.testing.assert_allclose(t.field.level_weights.numpy(), expect, rtol=1e-6)
    for k, v in a.poses.state_arrays().items():
        np.testing.assert_array_equal(b.poses.state_arrays()[k], v, err_msg=k)
    for k, v in _trainer_state(a).items():
        if k.startswith(("model/", "opt/")):
            np.testing.assert_array_equal(_trainer_state(b)[k], v, err_msg=k)


# ------------------------------------------------------------------ exact resume, killed

def _train_cmd(data, run, iters, ckpt_every=0):
    return [sys.executable, "-m", "drnerf", "train", str(data), "--out", str(run), "--config",
            "fast", "--iters", str(iters), "--batch-rays", "64", "--seed", "5", "--val-every",
            "0", "--ckpt-every", str(ckpt_every), "--no-progress"]


def _env(threads):
    return dict(os.environ, PYTHONUNBUFFERED="1", DRNERF_THREADS=str(threads))


def _weights(run):
    with np.load(run / "checkpoint.npz") as z:
        return {k: z[k] for k in z.files if not k.startswith("__")}


def _distance(a, b):
    """Largest relative L2 difference over the arrays of two checkpoints."""
    return max(np.linalg.norm(a[k] - b[k]) / max(np.linalg.norm(a[k]), 1e-30) for k in a)


def _wait_for_step(proc, run, step, sig):
    """Send ``sig`` once ``run``'s checkpoint reaches ``step``; returns the output."""
    deadline = time.time() + 400
    while proc.poll() is None:
        assert time.time() < deadline, f"no checkpoint of step {step} in {run} after 400 s"
        try:
            if json.loads((run / "checkpoint.json").read_text())["step"] >= step:
                break
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    assert proc.poll() is None, proc.communicate()[0]
    proc.send_signal(sig)
    return proc.communicate(timeout=120)[0]


@pytest.mark.slow
def test_fast_resume_after_sigterm_and_sigkill_equals_an_uninterrupted_run(sphere, tmp_path):
    """The default config, 120 steps, one Dr.Jit thread. The floor: two uninterrupted runs
    with the same seed, measured here (0: one thread sums in a fixed order). A run stopped by
    SIGTERM and resumed, and one killed by SIGKILL and resumed from its last periodic
    checkpoint, end exactly as far from the uninterrupted run as that floor."""
    N = 120
    ref, ref2 = tmp_path / "ref", tmp_path / "ref2"
    for run in (ref, ref2):
        subprocess.run(_train_cmd(sphere, run, N), env=_env(1), check=True,
                       capture_output=True)
    floor = _distance(_weights(ref), _weights(ref2))
    assert floor == 0.0

    term = tmp_path / "term"
    proc = subprocess.Popen(_train_cmd(sphere, term, N, ckpt_every=20), env=_env(1),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out = _wait_for_step(proc, term, 20, signal.SIGTERM)
    assert (term / "checkpoint.json").is_file(), (proc.returncode, out)
    stopped = json.loads((term / "checkpoint.json").read_text())["step"]
    assert proc.returncode == 143 and "stopped by SIGTERM" in out and 20 <= stopped < N

    kill = tmp_path / "kill"
    proc = subprocess.Popen(_train_cmd(sphere, kill, N, ckpt_every=20), env=_env(1),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    _wait_for_step(proc, kill, 40, signal.SIGKILL)
    killed = json.loads((kill / "checkpoint.json").read_text())["step"]
    assert proc.returncode == -signal.SIGKILL and killed % 20 == 0 and killed < N

    for run in (term, kill):
        subprocess.run([sys.executable, "-m", "drnerf", "train", str(sphere), "--out", str(run),
                        "--resume", "--no-progress"], env=_env(1), check=True,
                       capture_output=True)
        assert json.loads((run / "checkpoint.json").read_text())["step"] == N
        assert _distance(_weights(ref), _weights(run)) <= floor
    rec = json.loads((ref / "checkpoint.json").read_text())
    assert rec["train_state"]["samples_per_ray"] > 0 and rec["version"] == 2


# ------------------------------------------------------------------ module layering

def _drnerf_imports(path):
    """drnerf modules a file imports anywhere (top level or inside functions)."""
    import ast

    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("drnerf"):
            names.add(node.module)
            if node.module == "drnerf":       # from drnerf import metrics
                names.update(f"drnerf.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names if a.name.startswith("drnerf"))
    return names


def _import_graph():
    """{module: drnerf modules it imports} for every .py file of the package (subpackages
    included), module names like 'drnerf.commands.render'."""
    root = Path(__file__).parent.parent / "drnerf"
    graph = {}
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        name = ".".join(("drnerf",) + (parts[:-1] if parts[-1] == "__init__" else parts))
        graph[name] = _drnerf_imports(path) - {"drnerf"}
    return graph


def _reach(graph, module):
    seen, todo = set(), [module]
    while todo:
        for m in graph.get(todo.pop(), ()):
            if m not in seen:
                seen.add(m)
                todo.append(m)
    return seen


def test_core_modules_import_no_workflow_and_loaders_no_rendering():
    """camera, encoding, sampling, render, bounds, rng, framing and contraction reach (through every import,
    lazy ones included) only each other and errors; the dataset loaders reach only the data
    layer (file formats, COLMAP's among them, colour conversions, cameras, bounds, framing), so no rendering code
    and no workflow: every other module of the package, present or added later, counts as
    one."""
    graph = _import_graph()
    core = {f"drnerf.{m}" for m in ("camera", "encoding", "sampling", "render", "bounds",
                                     "rng", "framing", "contraction")}
    assert core <= set(graph) and "drnerf.export" in graph and "drnerf.commands.export" in graph
    for name in core:
        assert _reach(graph, name) <= core | {"drnerf.errors"}, (name, _reach(graph, name))
    data_layer = core | {f"drnerf.{m}" for m in ("errors", "io", "config", "colmap")}
    assert _reach(graph, "drnerf.loaders") <= data_layer, _reach(graph, "drnerf.loaders")
    # the check can fail: the dataset module renders with Mitsuba and reaches workflows
    assert _reach(graph, "drnerf.dataset") - data_layer
