"""Training (drnerf.train), `drnerf train` / `drnerf eval`, on tiny analytic datasets.

The dataset: an opaque sphere (radius 0.8 at the origin) whose colour is a smooth function of
the surface normal, rendered exactly in float64 numpy (ray-sphere intersection) from cameras on
a sphere of radius 3 (Blender layout, near/far 2/6), 16x16 pixels.
"""
import json
import math
import os
import signal
import subprocess
import sys
import time

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from drnerf.camera import Intrinsics, rays_numpy, spherical_pose
from drnerf.cli import main
from drnerf.errors import UserError
from drnerf.field import MLPField, MLPFieldConfig, register_field
from drnerf.io import write_png
from drnerf.train import TrainConfig, TrainingDiverged, build_trainer, lr_at, pose_lr_scale

#: A small MLP that trains in seconds; registered as field config 'tiny' for these tests.
TINY = MLPFieldConfig(name="tiny", pos_freqs=4, dir_freqs=2, depth=3, width=32, skips=(2,),
                      colour_width=16, density_activation="softplus", n_samples=32,
                      n_importance=0)
register_field("tiny", MLPField, TINY, MLPFieldConfig.from_dict)
TINY_HIER = MLPFieldConfig(name="tiny_hier", pos_freqs=3, dir_freqs=1, depth=2, width=16,
                           skips=(1,), colour_width=8, n_samples=8, n_importance=8)
register_field("tiny_hier", MLPField, TINY_HIER, MLPFieldConfig.from_dict)


def sphere_image(c2w, K, radius=0.8):
    """Exact RGBA render [H, W, 4] of the analytic sphere (alpha 1 on it, 0 elsewhere)."""
    i, j = np.meshgrid(np.arange(K.width) + 0.5, np.arange(K.height) + 0.5)
    o, d = rays_numpy(c2w, K, i.ravel(), j.ravel())
    b = np.sum(o * d, -1)
    disc = b * b - (np.sum(o * o, -1) - radius ** 2)
    hit = disc > 0
    p = o + (-b - np.sqrt(np.maximum(disc, 0)))[:, None] * d
    n = p / radius
    rgb = np.clip(0.5 + 0.45 * np.stack([np.sin(3 * n[:, 0]), n[:, 1], np.cos(2 * n[:, 2])], -1),
                  0, 1)
    return np.concatenate([rgb * hit[:, None], hit[:, None]], -1).reshape(K.height, K.width, 4)


def write_sphere_dataset(root, n_train=16, n_test=2, size=16, angle=0.7):
    for split, n, offset in (("train", n_train, 0.0), ("test", n_test, 17.0)):
        (root / split).mkdir(parents=True, exist_ok=True)
        frames = []
        for k in range(n):
            c2w = spherical_pose(offset + 360.0 * k / n, 20.0 + 25.0 * math.sin(1.3 * k), 3.0)
            K = Intrinsics.from_camera_angle_x(angle, size, size)
            write_png(root / split / f"r_{k}.png", sphere_image(c2w, K))
            frames.append({"file_path": f"./{split}/r_{k}", "transform_matrix": c2w.tolist()})
        (root / f"transforms_{split}.json").write_text(
            json.dumps({"camera_angle_x": angle, "frames": frames}))
    return root


@pytest.fixture(scope="module")
def sphere(tmp_path_factory):
    return write_sphere_dataset(tmp_path_factory.mktemp("sphere"))


def test_lr_schedule_is_exponential():
    cfg = TrainConfig(field="tiny", iters=100, lr=1e-3, lr_final=0.1)
    assert lr_at(cfg, 0, 0.0) == pytest.approx(1e-3)
    assert lr_at(cfg, 50, 0.0) == pytest.approx(1e-3 * 10 ** -0.5)
    assert lr_at(cfg, 100, 0.0) == pytest.approx(1e-4)
    timed = TrainConfig(field="tiny", iters=10 ** 9, lr=1e-3, lr_final=0.1, max_time=10.0)
    assert lr_at(timed, 3, 5.0) == pytest.approx(1e-3 * 10 ** -0.5)


def test_pose_lr_decays_to_its_own_final_fraction():
    """The pose rate's factor is pose_lr_final ** p over the same progress p as the field's:
    iters 100, pose_lr_final 0.01: step 0 → 1, 50 → 0.1, 100 → 0.01; the field's warm-up is
    not the poses' (lr_warmup 10: the factor at step 0 is still 1); by time, 5 s of 10 →
    0.1."""
    cfg = TrainConfig(field="tiny", iters=100, lr_final=0.1, pose_lr_final=0.01, lr_warmup=10)
    assert pose_lr_scale(cfg, 0, 0.0) == pytest.approx(1.0)
    assert pose_lr_scale(cfg, 50, 0.0) == pytest.approx(0.1)
    assert pose_lr_scale(cfg, 100, 0.0) == pytest.approx(0.01)
    assert lr_at(cfg, 50, 0.0) == pytest.approx(cfg.learning_rate * 10 ** -0.5)   # unchanged
    timed = TrainConfig(field="tiny", iters=10 ** 9, max_time=10.0, pose_lr_final=0.01)
    assert pose_lr_scale(timed, 3, 5.0) == pytest.approx(0.1)
    with pytest.raises(UserError, match="pose-lr-final"):
        TrainConfig(field="tiny", pose_lr_final=0.0)


def test_pose_lr_follows_the_capture_unless_given():
    """Cameras around a scene: 5e-3; cameras that all look one way: 1e-3; --pose-lr given
    wins over either."""
    from types import SimpleNamespace

    from drnerf.camera import look_at
    from drnerf.train import POSE_LR, pose_lr_for

    ring = np.stack([look_at([4 * np.cos(a), 4 * np.sin(a), 1.0], [0, 0, 0], [0, 0, 1])
                     for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)])
    ahead = np.stack([look_at([x, 0.1 * x, 0.0], [0, 0, -10.0], [0, 1, 0])
                      for x in np.linspace(-0.5, 0.5, 12)])
    cfg = TrainConfig(field="tiny")
    ring_ds = SimpleNamespace(c2w=ring, forward_facing=False)
    ahead_ds = SimpleNamespace(c2w=ahead, forward_facing=False)
    assert POSE_LR == {"around": 5e-3, "one way": 1e-3}
    assert pose_lr_for(cfg, ring_ds) == 5e-3 and pose_lr_for(cfg, ahead_ds) == 1e-3
    given = TrainConfig(field="tiny", pose_lr=2e-3)
    assert pose_lr_for(given, ring_ds) == pose_lr_for(given, ahead_ds) == 2e-3


def test_lr_warmup_ramps_linearly_then_decays():
    """lr_warmup=W: η_k = min(1, (k + 1) / W) η_0 0.1^(k / iters). Hand-worked, η_0 = 1e-3,
    iters 100, W 10: step 0 → 1e-4 · 0.1^0 = 1e-4; step 4 → 0.5e-3 · 0.1^0.04 = 4.5601e-4;
    step 9 → 1e-3 · 0.1^0.09 = 8.1283e-4 (ramp over); step 50 → 3.1623e-4 (as without)."""
    cfg = TrainConfig(field="tiny", iters=100, lr=1e-3, lr_final=0.1, lr_warmup=10)
    assert lr_at(cfg, 0, 0.0) == pytest.approx(1.0e-4, rel=1e-6)
    assert lr_at(cfg, 4, 0.0) == pytest.approx(4.5601e-4, rel=1e-4)
    assert lr_at(cfg, 9, 0.0) == pytest.approx(8.1283e-4, rel=1e-4)
    assert lr_at(cfg, 50, 0.0) == pytest.approx(3.1623e-4, rel=1e-4)
    with pytest.raises(UserError, match="lr_warmup"):
        TrainConfig(field="tiny", lr_warmup=-1)


def test_l2_penalty_value_and_gradient_skip_the_table():
    """λ Σ w² over every parameter but the hash table: λ = 0.5, w = (1, 2) and (3,) → 7;
    gradient 2 λ w = (1, 2), (3,); the table (10, 10) gets none."""
    from drnerf.hashgrid import TABLE_KEY
    from drnerf.train import l2_penalty

    params = {"a": mi.TensorXf([1.0, 2.0]), "b": mi.TensorXf([3.0]),
              TABLE_KEY: mi.TensorXf([10.0, 10.0])}
    for v in params.values():
        dr.enable_grad(v)
    pen = l2_penalty(params, 0.5)
    dr.backward(pen)
    assert pen.numpy()[0] == pytest.approx(7.0)
    assert np.allclose(dr.grad(params["a"]).numpy(), [1.0, 2.0])
    assert np.allclose(dr.grad(params["b"]).numpy(), [3.0])
    assert np.allclose(dr.grad(params[TABLE_KEY]).numpy(), [0.0, 0.0])
    with pytest.raises(UserError, match="mlp_l2"):
        TrainConfig(field="tiny", mlp_l2=-1.0)
    with pytest.raises(UserError, match="distortion"):
        TrainConfig(field="tiny", distortion=-0.01)


def test_lr_decay_horizon_in_steps():
    """lr_decay_steps=K: η_0 · 0.1^(k / K) whatever --iters or --max-time say, going on past K
    (the paper's classic schedule is K = 250000); 0 (the default): the decay fitted to the run."""
    cfg = TrainConfig(field="classic", iters=1000, lr_decay_steps=250_000)
    assert lr_at(cfg, 1000, 0.0) == pytest.approx(5e-4 * 0.1 ** (1000 / 250_000))
    assert lr_at(cfg, 500_000, 0.0) == pytest.approx(5e-6)
    timed = TrainConfig(field="classic", iters=10 ** 9, max_time=10.0, lr_decay_steps=250_000)
    assert lr_at(timed, 10, 9.0) == pytest.approx(5e-4 * 0.1 ** (10 / 250_000))
    fitted = TrainConfig(field="classic", iters=1000)
    assert fitted.lr_decay_steps == 0
    assert lr_at(fitted, 1000, 0.0) == pytest.approx(5e-5)
    with pytest.raises(UserError, match="lr_decay_steps"):
        TrainConfig(field="fast", lr_decay_steps=-1)
    with pytest.raises(UserError, match="betas"):
        TrainConfig(field="fast", betas=(0.9, 1.5))
    with pytest.raises(UserError, match="eps"):
        TrainConfig(field="fast", eps=0.0)


def test_cli_flags_reach_the_train_config():
    import argparse

    from drnerf.commands import train as train_cmd

    parser = argparse.ArgumentParser()
    train_cmd.add_arguments(parser)
    args = parser.parse_args(["DATA", "--out", "RUN", "--config", "classic", "--lr-final", "0.5",
                              "--lr-decay-steps", "100", "--betas", "0.8", "0.95", "--eps",
                              "1e-6", "--val-views", "2", "--batch-rays", "64",
                              "--lr-warmup", "20", "--mlp-l2", "1e-6",
                              "--distortion", "0.004"])
    cfg = train_cmd.config_from_args(args)
    assert (cfg.field, cfg.lr_final, cfg.lr_decay_steps) == ("classic", 0.5, 100)
    assert (cfg.betas, cfg.eps, cfg.val_views, cfg.batch_rays) == ((0.8, 0.95), 1e-6, 2, 64)
    assert (cfg.lr_warmup, cfg.mlp_l2, cfg.distortion) == (20, 1e-6, 0.004)
    assert lr_at(cfg, 100, 0.0) == pytest.approx(5e-4 * 0.5)
    defaults = train_cmd.config_from_args(parser.parse_args(["DATA", "--out", "RUN"]))
    assert defaults == TrainConfig()


def test_training_reaches_psnr_on_held_out_views(sphere, tmp_path):
    """250 steps of the tiny field reach > 21.5 dB on the two held-out test views.

    Chosen by experiment (seed 0, 16x16): the correct trainer gives ~23.4 dB; the best constant
    colour gives 11.2 dB; a trainer whose rays come from the wrong camera (pixel of image c,
    ray of camera c+1) reaches only 19.5 dB.
    """
    cfg = TrainConfig(field="tiny", iters=250, batch_rays=256, lr=1e-2, val_every=0,
                      ckpt_every=0)
    trainer = build_trainer(sphere, tmp_path / "run", cfg, progress=False)
    result = trainer.run()
    assert result["status"] == "done" and result["step"] == 250
    assert result["val_psnr"] > 21.5
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert json.loads(lines[-1])["val_psnr"] == pytest.approx(result["val_psnr"])
    assert (tmp_path / "run" / "psnr.png").stat().st_size > 0
    assert "no val split: validating on test views" in (tmp_path / "run" / "train.log").read_text()
    # drnerf eval renders every test view from the checkpoint: same PSNR as the validation
    assert main(["eval", str(tmp_path / "run")]) == 0
    ev = json.loads((tmp_path / "run" / "eval_test.json").read_text())
    assert ev["psnr"] == pytest.approx(result["val_psnr"], abs=1e-3)
    assert len(ev["per_view"]) == 2 and 0 < ev["ssim"] <= 1


def _params(trainer):
    return {k: np.asarray(v.numpy()) for k, v in trainer.field.params.items()}


def run_full_and_resumed(data, tmp_path, cfg):
    """(a trainer run through ``cfg.iters`` steps, one paused at half of them and resumed
    from its checkpoint to the end), both checked to stop where they should."""
    full = build_trainer(data, tmp_path / "full", cfg, progress=False)
    assert full.run()["status"] == "done"
    half = build_trainer(data, tmp_path / "half", cfg, progress=False)
    assert half.run(max_steps=cfg.iters // 2)["status"] == "paused"
    resumed = build_trainer(data, tmp_path / "half", resume=True, progress=False)
    assert resumed.step == cfg.iters // 2
    assert resumed.run()["step"] == cfg.iters
    return full, resumed


@pytest.mark.parametrize("field, bg", [("tiny", "random"), ("tiny_hier", "white")])
def test_resume_gives_the_uninterrupted_result(sphere, tmp_path, field, bg):
    cfg = TrainConfig(field=field, iters=8, batch_rays=64, lr=5e-3, bg=bg, val_every=0,
                      ckpt_every=0, seed=7)
    full, resumed = run_full_and_resumed(sphere, tmp_path, cfg)
    a, b = _params(full), _params(resumed)
    start = MLPField(dataclass_for(field)).state_arrays()
    for k in a:
        np.testing.assert_allclose(b[k], a[k], rtol=1e-5, atol=1e-6)
        assert not np.allclose(a[k], start[k])      # it did train


def dataclass_for(name):
    return {"tiny": TINY, "tiny_hier": TINY_HIER}[name]


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(sphere, tmp_path):
    """Weights that turn NaN after the checkpoint of step 4 (one step later, unsaved): the
    loss of step 5 is NaN, and the checkpoint of step 4, whose weights gave step 4 a finite
    loss, is kept and named good."""
    cfg = TrainConfig(field="tiny", iters=50, batch_rays=64, val_every=0, ckpt_every=2)
    trainer = build_trainer(sphere, tmp_path / "run", cfg, progress=False)
    trainer.run(max_steps=4)
    good = dict(np.load(tmp_path / "run" / "checkpoint.npz"))
    trainer.train_step()                                 # step 5, not saved
    trainer.opt["fine.rgb.b"] = mi.TensorXf(np.full(3, np.nan, np.float32))
    with pytest.raises(TrainingDiverged, match="NaN/inf at step 5; the last good checkpoint "
                                               r"\(step 4\) is kept"):
        trainer.run()
    meta = json.loads((tmp_path / "run" / "checkpoint.json").read_text())
    assert meta["step"] == 4
    after = np.load(tmp_path / "run" / "checkpoint.npz")
    for k in good:
        np.testing.assert_array_equal(after[k], good[k])
    assert "diverged" in (tmp_path / "run" / "train.log").read_text()


def test_a_checkpoint_of_the_weights_that_diverged_is_named_so(sphere, tmp_path, capsys):
    """A learning rate of 1e10 blows the weights up in the first update; its checkpoint (step
    1) holds them, the line says so (not "good"), and eval refuses the NaN images."""
    cfg = TrainConfig(field="tiny", iters=50, batch_rays=64, val_every=0, ckpt_every=1,
                      lr=1e10)
    trainer = build_trainer(sphere, tmp_path / "run", cfg, progress=False)
    with pytest.raises(TrainingDiverged, match=r"at step 1; the checkpoint in .* \(step 1\) "
                                               "holds the weights that diverged"):
        trainer.run()
    assert main(["eval", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "renders NaN (at step 1): its training diverged" in err[0]
    assert not (tmp_path / "run" / "eval_test.json").exists()


def test_a_run_bounded_by_time_alone_logs_its_time(sphere, tmp_path):
    """``--max-time`` without ``--iters``: the log names the time, not a placeholder step
    count."""
    run = tmp_path / "run"
    assert main(["train", str(sphere), "--out", str(run), "--config", "fast", "--max-time",
                 "0.5", "--batch-rays", "32", "--val-every", "0", "--no-progress"]) == 0
    (first,) = [line for line in (run / "train.log").read_text().splitlines()
                if line.startswith("training fast from step 0")]
    assert first.startswith("training fast from step 0 for 0.5 s, ") and "0000" not in first


def test_no_progress_bar_when_stderr_is_not_a_terminal(sphere, tmp_path, capsys):
    """A bar drawn into a log file is noise: with stderr redirected (here, captured) training
    and evaluation draw none, even without --no-progress."""
    run = tmp_path / "run"
    assert main(["train", str(sphere), "--out", str(run), "--config", "fast", "--iters", "3",
                 "--batch-rays", "32", "--val-every", "0"]) == 0
    assert main(["eval", str(run)]) == 0
    err = capsys.readouterr().err
    assert "%|" not in err and "step/s" not in err and "s/step" not in err, err


def test_cli_train_sigterm_writes_a_checkpoint_then_resumes(sphere, tmp_path):
    run = tmp_path / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [sys.executable, "-m", "drnerf", "train", str(sphere), "--out", str(run),
           "--config", "fast", "--iters", "100000", "--batch-rays", "32", "--val-every", "0",
           "--ckpt-every", "0", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env)
    try:
        for line in proc.stdout:
            if line.startswith("training fast from step 0"):
                break
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        rest = proc.communicate(timeout=60)[0]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 143, rest
    assert "stopped by SIGTERM" in rest
    step = json.loads((run / "checkpoint.json").read_text())["step"]
    assert main(["train", str(sphere), "--out", str(run), "--resume", "--iters", str(step + 2),
                 "--no-progress"]) == 0
    assert json.loads((run / "checkpoint.json").read_text())["step"] == step + 2
    config = json.loads((run / "config.json").read_text())
    assert config["train"]["batch_rays"] == 32 and config["field"]["name"] == "fast"
    # a second plain run into the same folder is refused; --resume cannot change the model
    assert main(["train", str(sphere), "--out", str(run)]) == 2
    assert main(["train", str(sphere), "--out", str(run), "--resume", "--lr", "1"]) == 2


def _err_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_resume_keeps_its_dataset_and_accepts_its_own_settings(sphere, tmp_path, capsys):
    """--resume on another dataset is refused while the run's own exists (it would go on
    learning another scene); a dataset that moved is resumed at its new place, with a note.
    The original command with --resume added (the same --config, --lr, --box) is accepted; a
    changed --box is refused as a changed --lr is."""
    import shutil

    data = tmp_path / "data"
    shutil.copytree(sphere, data)
    other = write_sphere_dataset(tmp_path / "other", n_train=4, n_test=1)
    run = tmp_path / "run"
    base = ["train", str(data), "--out", str(run), "--config", "fast", "--lr", "0.02",
            "--box=-1,-1,-1,1,1,1", "--val-every", "0", "--no-progress"]
    assert main(base + ["--iters", "2"]) == 0
    capsys.readouterr()
    assert main(["train", str(other), "--out", str(run), "--resume", "--iters", "3"]) == 2
    line = _err_line(capsys)
    assert f"was trained on '{data.resolve()}'" in line and "resume it on its own" in line
    assert main(base + ["--iters", "3", "--resume"]) == 0         # the same settings again
    capsys.readouterr()
    assert main(base[:4] + ["--box=-2,-1,-1,1,1,1", "--iters", "4", "--resume"]) == 2
    assert "(got --box with other values than the run's)" in _err_line(capsys)
    # a run trained at the config's own learning rate (no --lr): --lr with that value, 0.03
    # for fast, is no change; another value is
    plain = tmp_path / "plain"
    assert main(["train", str(data), "--out", str(plain), "--iters", "2", "--val-every", "0",
                 "--no-progress"]) == 0
    assert main(["train", str(data), "--out", str(plain), "--resume", "--lr", "0.03",
                 "--iters", "3", "--no-progress"]) == 0
    assert main(["train", str(data), "--out", str(plain), "--resume", "--lr", "0.02",
                 "--iters", "4", "--no-progress"]) == 2
    assert "(got --lr with other values than the run's)" in _err_line(capsys)
    moved = tmp_path / "moved"
    data.rename(moved)
    assert main(["train", str(moved), "--out", str(run), "--resume", "--iters", "4",
                 "--no-progress"]) == 0
    assert json.loads((run / "checkpoint.json").read_text())["step"] == 4
    assert f"the run's dataset '{data.resolve()}' is gone: resuming on '{moved}'" in \
        (run / "train.log").read_text()


def test_a_run_folder_is_trained_by_one_process_at_a_time(sphere, tmp_path, capsys):
    """While a process holds the run folder (as ``drnerf train`` does from before it writes
    anything there), a second ``drnerf train`` into it is refused in one line naming that
    process, before it writes anything; the viewer says the run is being trained. An --out
    that is a file, and a seed outside [0, 2^32), are one line too."""
    import os

    from drnerf.checkpoint import lock_run

    run = tmp_path / "run"
    run.mkdir()
    lock = lock_run(run)
    try:
        assert main(["train", str(sphere), "--out", str(run), "--iters", "2"]) == 2
        line = _err_line(capsys)
        assert f"is being trained by another process now (pid {os.getpid()})" in line
        assert not (run / "config.json").exists()
    finally:
        lock.close()
    assert main(["train", str(sphere), "--out", str(run), "--iters", "2", "--val-every", "0",
                 "--no-progress"]) == 0                 # the lock went with its process
    capsys.readouterr()
    lock = lock_run(run)                 # a run with a checkpoint, trained (resumed) now
    try:
        for extra in ([], ["--resume", "--iters", "4"]):
            assert main(["train", str(sphere), "--out", str(run), *extra]) == 2
            assert f"(pid {os.getpid()})" in _err_line(capsys)
    finally:
        lock.close()
    early = tmp_path / "early"             # stopped before its first checkpoint
    early.mkdir()
    (early / "config.json").write_text("{}")
    assert main(["train", str(sphere), "--out", str(early), "--resume"]) == 2
    assert "stopped before the first one" in _err_line(capsys)
    (tmp_path / "afile").write_text("")
    assert main(["train", str(sphere), "--out", str(tmp_path / "afile"), "--iters", "2"]) == 2
    assert "is a file" in _err_line(capsys)
    for seed in ("-1", str(2 ** 64)):
        assert main(["train", str(sphere), "--out", str(tmp_path / "s"), "--iters", "2",
                     "--seed", seed]) == 2
        assert "seed must be in [0, 2^32)" in _err_line(capsys)


def test_random_background_composites_the_target(sphere):
    from drnerf.loaders import load_dataset
    from drnerf.train import RayBatcher

    ds = load_dataset(sphere, "train")
    batcher = RayBatcher(ds)
    o, d, target, b = batcher.sample(key=5, n_rays=4096, bg="random")
    t, bb = np.asarray(target.numpy()).T, np.asarray(b.numpy()).T
    assert 0.45 < bb.mean() < 0.55 and bb.std() > 0.25          # uniform in [0, 1]
    # rays that miss the sphere (|o x d| > r) see exactly the background
    on, dn = np.asarray(o.numpy()).T, np.asarray(d.numpy()).T
    miss = np.linalg.norm(np.cross(on, dn), axis=1) > 0.85
    assert miss.sum() > 500
    np.testing.assert_allclose(t[miss], bb[miss], atol=1e-6)
    assert dr.width(o) == 4096


def test_steady_state_steps_compile_nothing(sphere, tmp_path):
    """Seeds, learning rates and Adam's step count enter kernels as opaque values."""
    cfg = TrainConfig(field="tiny_hier", iters=20, batch_rays=32, bg="random", val_every=0,
                      ckpt_every=0)
    trainer = build_trainer(sphere, tmp_path / "run", cfg, progress=False)
    for _ in range(3):
        trainer.train_step()
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()
        for _ in range(2):
            trainer.train_step()
        history = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    jit = [k for k in history if k["type"] == dr.KernelType.JIT]
    assert len(jit) > 10
    assert [k["hash"] for k in jit if not k["cache_hit"]] == []


def _coded_dataset(n=3, H=10, W=12):
    """Pixel (i, j) of camera c has colour (i / W, j / H, c / n), alpha 1."""
    from pathlib import Path

    from drnerf.loaders import Dataset

    j, i = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    images = np.ones((n, H, W, 4), np.float32)
    for c in range(n):
        images[c, ..., 0], images[c, ..., 1], images[c, ..., 2] = i / W, j / H, c / n
    c2w = np.stack([spherical_pose(40.0 * c, 20.0, 4.0) for c in range(n)])
    K = Intrinsics.from_camera_angle_x(0.7, W, H)
    return Dataset(images=images, c2w=c2w, intrinsics=[K] * n, near=2.0, far=6.0, aabb=None,
                   colorspace="linear", split="train", path=Path("."), format="blender")


@pytest.mark.parametrize("frac, window", [(1.0, (0, 0, 12, 10)), (0.5, (3, 2, 6, 5))])
def test_ray_batcher_draws_every_pixel_of_the_crop_window_and_its_ray(frac, window):
    """Decoding the gathered colours gives (camera, i, j): every one lies in the central window,
    every pixel of the window is drawn, and each ray is the float64 ray through that pixel."""
    from drnerf.train import RayBatcher

    ds = _coded_dataset()
    batcher = RayBatcher(ds)
    assert batcher.crop_window(frac) == window
    x0, y0, w, h = window
    o, d, target, _ = batcher.sample(1234, 20000, "white", frac)
    rgb = np.stack([np.asarray(target[k]) for k in range(3)], axis=1)
    i, j, cam = (np.rint(rgb[:, 0] * 12).astype(int), np.rint(rgb[:, 1] * 10).astype(int),
                 np.rint(rgb[:, 2] * 3).astype(int))
    assert i.min() == x0 and i.max() == x0 + w - 1 and j.min() == y0 and j.max() == y0 + h - 1
    assert len(set(zip(cam, i, j))) == 3 * w * h
    ro, rd = rays_numpy(ds.c2w[cam], ds.intrinsics[0], i + 0.5, j + 0.5)
    np.testing.assert_allclose(np.stack([np.asarray(d[k]) for k in range(3)], 1), rd, atol=1e-5)
    np.testing.assert_allclose(np.stack([np.asarray(o[k]) for k in range(3)], 1), ro, atol=1e-5)


def test_precrop_applies_to_the_first_steps_only(sphere, tmp_path):
    """With precrop_iters=2 the first two steps ask the batcher for the 0.5 crop, then 1.0."""
    cfg = TrainConfig(field="tiny", iters=4, batch_rays=16, val_every=0, ckpt_every=0,
                      precrop_iters=2, precrop_frac=0.5)
    trainer = build_trainer(sphere, tmp_path / "run", cfg, progress=False)
    crops, sample = [], trainer.batcher.sample
    trainer.batcher.sample = lambda key, n, bg, crop=1.0, **kw: crops.append(crop) or \
        sample(key, n, bg, crop, **kw)
    for _ in range(4):
        trainer.train_step()
    assert crops == [0.5, 0.5, 1.0, 1.0]
    assert TrainConfig(field="classic").precrop_iters == 0


def test_train_step_keeps_the_clock_of_the_max_time_schedule(sphere, tmp_path):
    """train_step itself advances Trainer.elapsed (callers that bypass run(), such as the
    benchmarks, get a decaying --max-time schedule too)."""
    cfg = TrainConfig(field="tiny", iters=10 ** 9, max_time=10.0, batch_rays=16, val_every=0,
                      ckpt_every=0, lr=1e-3, lr_final=0.1)
    trainer = build_trainer(sphere, tmp_path / "run", cfg, progress=False)
    t0 = time.perf_counter()
    trainer.train_step()
    wall = time.perf_counter() - t0
    assert 0 < trainer.elapsed <= wall     # the step's own wall time, nothing else
    trainer.elapsed = 5.0                  # half the budget: the next step's rate is 10^-0.5
    trainer.train_step()
    assert trainer.opt.learning_rate() == pytest.approx(1e-3 * 10 ** -0.5)
    assert trainer.elapsed > 5.0


def test_max_time_progress_bar_shows_elapsed_and_total_seconds(monkeypatch):
    """With --max-time the bar runs over the training clock: "elapsed/total s", time left,
    and the step count (a resumed run starts at its elapsed time, not at 0). (On a terminal:
    the test stands in for one.)"""
    import drnerf.io
    from drnerf.train import _progress_bar, _update_bar

    monkeypatch.setattr(drnerf.io, "show_progress", lambda enabled=True: bool(enabled))

    stats = {"loss": 0.1, "psnr": 20.0, "rays": 100}
    bar = _progress_bar(True, 5, TrainConfig(field="tiny", iters=10 ** 9, max_time=10.0), 2.0)
    try:
        assert str(bar).startswith(" 20%") and "2/10 s" in str(bar)
        _update_bar(bar, stats, 0.01, 6, 3.0)
        text = str(bar)
        assert text.startswith(" 30%") and "3/10 s [" in text and " left, step=6, " in text
        _update_bar(bar, stats, 0.01, 7, 12.0)           # the last step may overrun the budget
        assert "10/10 s" in str(bar)
    finally:
        bar.close()
    bar = _progress_bar(True, 5, TrainConfig(field="tiny", iters=100))
    try:
        _update_bar(bar, stats, 0.01, 6, 3.0)
        assert "6/100" in str(bar)
    finally:
        bar.close()


def test_pixel_jitter_draws_rays_through_uniform_points_of_their_pixel():
    """With jitter each ray, projected back through its camera, lands inside the pixel whose
    colour it carries, at a uniform sub-pixel offset (mean 1/2, variance 1/12); without, at
    the centre (the test above)."""
    from drnerf.train import RayBatcher

    ds = _coded_dataset()
    K = ds.intrinsics[0]
    o, d, target, _ = RayBatcher(ds).sample(99, 20000, "white", 1.0, jitter=True)
    rgb = np.stack([np.asarray(target[k]) for k in range(3)], axis=1)
    i, j, cam = (np.rint(rgb[:, 0] * 12), np.rint(rgb[:, 1] * 10),
                 np.rint(rgb[:, 2] * 3).astype(int))
    dw = np.stack([np.asarray(d[k], np.float64) for k in range(3)], 1)
    dc = np.einsum("nji,nj->ni", ds.c2w[cam][:, :3, :3], dw)    # R^T d: OpenGL camera frame
    px = K.cx + K.fx * dc[:, 0] / -dc[:, 2]
    py = K.cy - K.fy * dc[:, 1] / -dc[:, 2]
    u, v = px - i, py - j
    assert u.min() > -1e-4 and u.max() < 1 + 1e-4 and v.min() > -1e-4 and v.max() < 1 + 1e-4
    for w in (u, v):
        assert abs(w.mean() - 0.5) < 0.01 and abs(w.var() - 1 / 12) < 0.003
    np.testing.assert_allclose(np.stack([np.asarray(o[k]) for k in range(3)], 1),
                               ds.c2w[cam][:, :3, 3], atol=1e-5)


def _decode(target):
    """(i, j, camera) of each ray of a _coded_dataset target."""
    rgb = np.stack([np.asarray(target[k]) for k in range(3)], axis=1)
    return (np.rint(rgb[:, 0] * 12).astype(int), np.rint(rgb[:, 1] * 10).astype(int),
            np.rint(rgb[:, 2] * 3).astype(int))


def _pixel_positions(ds, cam, d):
    K = ds.intrinsics[0]
    dw = np.stack([np.asarray(d[k], np.float64) for k in range(3)], 1)
    dc = np.einsum("nji,nj->ni", ds.c2w[cam][:, :3, :3], dw)
    return K.cx + K.fx * dc[:, 0] / -dc[:, 2], K.cy - K.fy * dc[:, 1] / -dc[:, 2]


def test_supersampled_batch_has_s_squared_rays_through_each_pixels_sub_centres():
    """supersample=2: 4 rays per drawn pixel, ray 4k + 2b + a through (i + (a + ½)/2,
    j + (b + ½)/2) of pixel k's camera; the target stays one per pixel and a random
    background is shared by a pixel's rays."""
    from drnerf.train import RayBatcher

    ds = _coded_dataset()
    o, d, target, b = RayBatcher(ds).sample(5, 300, "random", 1.0, supersample=2)
    i, j, cam = _decode(target)
    assert len(i) == 300 and dr.width(d) == 1200 and dr.width(b) == 1200
    cam4 = np.repeat(cam, 4)
    px, py = _pixel_positions(ds, cam4, d)
    a, bb = np.tile([0, 1, 0, 1], 300), np.tile([0, 0, 1, 1], 300)
    np.testing.assert_allclose(px, np.repeat(i, 4) + (a + 0.5) / 2, atol=2e-4)
    np.testing.assert_allclose(py, np.repeat(j, 4) + (bb + 0.5) / 2, atol=2e-4)
    bg = np.asarray(b.x).reshape(300, 4)
    assert np.all(bg == bg[:, :1]) and bg[:, 0].std() > 0.1


def test_masked_loss_and_pixel_mask_hand_values():
    """mse_loss over the masked rays only: errors (1, 4, 9) on one channel, mask (T, F, T) →
    (1 + 9) / 2 / 3; no ray → 0. pixel_mask with 2 x 2 rays: a pixel counts when all four do."""
    import mitsuba as mi

    from drnerf.train import mse_loss, pixel_mask

    pred = mi.Color3f(mi.Float([1.0, 2.0, 3.0]), 0.0, 0.0)
    zero = mi.Color3f(0.0, 0.0, 0.0)
    assert mse_loss(pred, zero, mi.Bool([True, False, True])).numpy()[0] == pytest.approx(10 / 6)
    assert mse_loss(pred, zero).numpy()[0] == pytest.approx(14 / 9)
    assert mse_loss(pred, zero, mi.Bool([False] * 3)).numpy()[0] == 0.0
    m = mi.Bool([True] * 4 + [True, True, True, False] + [False] * 4)
    assert pixel_mask(m, 2).numpy().tolist() == [True, False, False]
    assert pixel_mask(m, 1) is m


def test_masked_mean_hand_values():
    import mitsuba as mi

    from drnerf.train import masked_mean

    v = mi.Float([1.0, 2.0, 6.0])
    assert masked_mean(v).numpy()[0] == pytest.approx(3.0)
    assert masked_mean(v, mi.Bool([True, False, True])).numpy()[0] == pytest.approx(3.5)
    assert masked_mean(v, mi.Bool([False] * 3)).numpy()[0] == 0.0


def test_pixel_means_averages_consecutive_rays_with_gradient():
    import mitsuba as mi

    from drnerf.train import pixel_means

    v = np.arange(12, dtype=np.float32) ** 2
    x = mi.Float(v)
    dr.enable_grad(x)
    m = pixel_means(mi.Color3f(x, 2 * x, x), 2)
    np.testing.assert_allclose(np.asarray(m.x), v.reshape(3, 4).mean(1), rtol=1e-6)
    dr.backward(dr.sum(m.x) + dr.sum(m.y))
    np.testing.assert_allclose(np.asarray(dr.grad(x)), np.full(12, 0.75), rtol=1e-6)


def test_error_rays_follow_the_error_map():
    """error_rays=1 with all error on two pixels draws only those two, in proportion to their
    errors (3:1); error_rays=0.5 draws every second ray from the map, the others uniformly;
    the map then holds each drawn pixel's recorded error, and only that of the active rays
    when a mask is given."""
    import mitsuba as mi

    from drnerf.train import RayBatcher

    ds = _coded_dataset()
    batcher = RayBatcher(ds)
    err = np.zeros(3 * 10 * 12, np.float32)
    p1, p2 = (1 * 10 + 4) * 12 + 7, (2 * 10 + 9) * 12 + 0   # (cam, j, i) = (1, 4, 7), (2, 9, 0)
    err[p1], err[p2] = 3.0, 1.0
    batcher.enable_error_map(err)
    _, _, target, _ = batcher.sample(3, 8000, "white", error_rays=1.0)
    i, j, cam = _decode(target)
    q = (cam * 10 + j) * 12 + i
    assert set(q) == {p1, p2} and abs(np.mean(q == p1) - 0.75) < 0.02
    _, _, target, _ = batcher.sample(4, 8000, "white", error_rays=0.5)
    i, j, cam = _decode(target)
    q = (cam * 10 + j) * 12 + i
    assert set(q[1::2]) <= {p1, p2} and len(set(q[0::2])) > 300
    batcher.record_errors(mi.Float(np.arange(8000, dtype=np.float32)))
    e = np.asarray(batcher.error.numpy())
    drawn = q[0::2]
    last = {p: k for k, p in enumerate(q)}   # a pixel drawn twice keeps its largest error
    assert all(e[p] == np.nonzero(q == p)[0].max() for p in drawn[:200])
    assert e[[p for p in range(360) if p not in last]].tolist() == \
        [0.0] * (360 - len(last))
    # only the active rays write: the inactive ones leave the map as it was
    before = np.asarray(batcher.error.numpy()).copy()
    _, _, target, _ = batcher.sample(5, 10, "white")
    i, j, cam = _decode(target)
    q = (cam * 10 + j) * 12 + i
    active = np.arange(10) < 4
    batcher.record_errors(mi.Float(np.full(10, 7.0, np.float32)), mi.Bool(active))
    e = np.asarray(batcher.error.numpy())
    assert np.all(e[q[active]] == 7.0)
    untouched = [p for p in q[~active] if p not in set(q[active])]
    np.testing.assert_array_equal(e[untouched], before[untouched])


def test_resume_with_error_rays_and_supersample_gives_the_uninterrupted_result(sphere,
                                                                               tmp_path):
    """The error map is saved with the checkpoint: a run stopped at step 4 and resumed ends
    with the weights of an uninterrupted run (1 thread: sums in a fixed order)."""
    cfg = TrainConfig(field="tiny", iters=8, batch_rays=64, lr=5e-3, bg="random",
                      val_every=0, ckpt_every=0, seed=7, error_rays=0.5, supersample=2)
    full = build_trainer(sphere, tmp_path / "full", cfg, progress=False)
    assert full.run()["status"] == "done"
    half = build_trainer(sphere, tmp_path / "half", cfg, progress=False)
    assert half.run(max_steps=4)["status"] == "paused"
    from drnerf.checkpoint import load_checkpoint
    assert "batcher/error" in load_checkpoint(tmp_path / "half").arrays
    rest = build_trainer(sphere, tmp_path / "half", resume=True, progress=False)
    assert rest.run()["status"] == "done"
    a, b = _params(full), _params(rest)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    np.testing.assert_array_equal(full.batcher.error.numpy(), rest.batcher.error.numpy())


@pytest.mark.parametrize("jitter", [False, True])
def test_batcher_rays_pass_through_their_pixels(sphere, jitter):
    """One ray per pixel: projected back into its camera (px = cx + fx (d·x) / (-d·z),
    py = cy - fy (d·y) / (-d·z)), each drawn ray passes through its pixel's centre
    (i + ½, j + ½), or with jitter through a point inside the pixel, not all at the centre."""
    from drnerf.loaders import load_dataset
    from drnerf.train import RayBatcher

    ds = load_dataset(sphere, "train")
    batcher = RayBatcher(ds)
    o, d, _, _ = batcher.sample(3, 256, "white", jitter=jitter)
    q = batcher.last_pixels.numpy().astype(np.int64)
    H, W = ds.height, ds.width
    cam, j, i = q // (H * W), (q // W) % H, q % W
    c2w, K = ds.c2w[cam], ds.intrinsics[0]
    dirs = np.asarray(d.numpy(), np.float64).T
    np.testing.assert_allclose(np.asarray(o.numpy()).T, c2w[:, :3, 3], atol=1e-5)
    x, y, z = (np.einsum("rk,rk->r", dirs, c2w[:, :3, a]) for a in range(3))
    px, py = K.cx + K.fx * x / -z, K.cy - K.fy * y / -z
    if not jitter:
        np.testing.assert_allclose(px, i + 0.5, atol=2e-3)
        np.testing.assert_allclose(py, j + 0.5, atol=2e-3)
    else:
        assert np.all((px > i - 1e-3) & (px < i + 1 + 1e-3))
        assert np.all((py > j - 1e-3) & (py < j + 1 + 1e-3))
        assert np.abs(px - i - 0.5).max() > 0.3 and np.abs(py - j - 0.5).max() > 0.3


def test_adaptive_rays_start_at_the_samplers_target():
    """2^14 samples per step at 128 candidates per ray: 128 rays wanted, the ladder's smallest
    bucket 256; after a step of 256 rays that evaluated 4096 samples (16 per ray) the running
    average is 0.7 · 128 + 0.3 · 16 = 94.4, so 2^14 / 94.4 = 173.6 → 256 again; with the
    average at 8 samples per ray, 2048 rays."""
    from drnerf.train import RaysPerStep

    rps = RaysPerStep(1 << 14, 128.0)
    assert rps.first_rays() == 256
    assert rps.next_rays(256, 4096) == 256 and rps.samples_per_ray == pytest.approx(94.4)
    rps.samples_per_ray = 8.0
    assert rps.first_rays() == 2048
    # headroom 1.05 (a sampler that drops what does not fit its budget): 1.05 · 20480 / 8 =
    # 2688 → the ladder's 3072
    assert RaysPerStep(20480, 8.0, 1.05).first_rays() == 3072


def test_a_fast_run_starts_with_the_rays_of_its_target(sphere, tmp_path):
    """The fast field's sampler adapts its rays: the first step takes what 1.05 · 20480 samples
    at 128 candidates per ray ask for (168 → 256 rays, the ladder's smallest), not batch_rays'
    1024; a field
    without it (tiny) keeps batch_rays."""
    fast = build_trainer(sphere, tmp_path / "fast", TrainConfig(field="fast", iters=1,
                                                               val_every=0, ckpt_every=0),
                         progress=False)
    assert fast.n_rays == 256 and fast.train_step()["rays"] == 256
    few = build_trainer(sphere, tmp_path / "few", TrainConfig(field="fast", iters=1,
                                                             batch_rays=64, val_every=0,
                                                             ckpt_every=0), progress=False)
    assert few.n_rays == 64
    tiny = build_trainer(sphere, tmp_path / "tiny", TrainConfig(field="tiny", iters=1,
                                                               batch_rays=100, val_every=0,
                                                               ckpt_every=0), progress=False)
    assert tiny.n_rays == 100


def loss_terms(data, tmp_path, key: str, weights) -> list:
    """loss - mse of the first step of a fresh fast trainer (same rays, same field) for each
    weight of the TrainConfig entry ``key``: what that weighted term adds to the loss."""
    extra = []
    for k, lam in enumerate(weights):
        tr = build_trainer(data, tmp_path / f"{key}{k}", TrainConfig(
            field="fast", iters=1, val_every=0, ckpt_every=0, **{key: lam}), progress=False)
        st = tr.train_step()
        extra.append(st["loss"] - 10 ** (-st["psnr"] / 10))
    return extra


def test_distortion_weight_adds_its_share_to_the_loss(sphere, tmp_path):
    """Distortion weights 0, λ and 3λ: loss - mse is 0, λ D and 3 λ D for the same D > 0 (the
    mean distortion of the step's rays that fit its budget)."""
    extra = loss_terms(sphere, tmp_path, "distortion", (0.0, 0.01, 0.03))
    assert extra[0] == pytest.approx(0.0, abs=1e-9)
    assert extra[1] > 1e-5
    assert extra[2] == pytest.approx(3 * extra[1], rel=1e-3)


def test_a_box_seen_edge_on_between_the_probe_rays_is_seen():
    """The views' check casts an 8 x 8 grid of rays; a box seen edge-on as a strip between
    two rows of them is still seen (the frustum test of its corners), and boxes behind the
    camera or beside its field of view are not. Hand-placed: a 64 x 64 camera at the origin
    looking down -z, f = 64 (so pixel row r looks along y / D = (32 - r) / 64)."""
    from drnerf.camera import Intrinsics, rays_numpy
    from drnerf.train import BOX_CHECK_GRID, frustum_misses_box

    K, c2w = Intrinsics(64.0, 64.0, 32.0, 32.0, 64, 64), np.eye(4)
    D = 5.0
    strip = [[-1.0, D * (32 - 35) / 64, -D - 0.01], [1.0, D * (32 - 29) / 64, -D + 0.01]]
    g = (np.arange(BOX_CHECK_GRID) + 0.5) / BOX_CHECK_GRID * 64    # rows 4, 12, ..., 60
    _, d = rays_numpy(c2w, K, *np.meshgrid(g, g))
    y_at = d[..., 1] * (D / -d[..., 2])
    assert not np.any((y_at > strip[0][1]) & (y_at < strip[1][1]))   # every probe ray misses
    assert not frustum_misses_box(c2w, K, strip)
    assert not frustum_misses_box(c2w, K, [[-1, -1, -3], [1, 1, -2]])
    assert frustum_misses_box(c2w, K, [[-1, -1, 1], [1, 1, 2]])                  # behind
    assert frustum_misses_box(c2w, K, [[3.0, -1, -3], [4.0, 1, -2]])             # to the right
    assert not frustum_misses_box(c2w, K, [[2.0, -1, -5], [4.0, 1, -4]])         # x/D up to 0.5
    assert frustum_misses_box(c2w, K, [[-1, -1, -30], [1, 1, -20]], far=10.0)    # beyond far


def test_cameras_that_look_away_from_the_box_are_refused_before_a_run_exists(sphere, tmp_path,
                                                                             capsys):
    """Poses written in OpenCV axes (+Z forward) and read as OpenGL ones look away from the
    scene: drnerf train refuses them in one line naming the fix, before the run folder exists;
    when only some views look away, the log names how many."""
    import shutil

    from drnerf.model import new_model
    from drnerf.loaders import load_dataset
    from drnerf.train import views_meeting_box

    bad = tmp_path / "opencv"
    shutil.copytree(sphere, bad)
    meta = json.loads((bad / "transforms_train.json").read_text())
    for fr in meta["frames"]:
        fr["transform_matrix"] = (np.array(fr["transform_matrix"])
                                  @ np.diag([1.0, -1.0, -1.0, 1.0])).tolist()
    (bad / "transforms_train.json").write_text(json.dumps(meta))
    run = tmp_path / "run"
    assert main(["train", str(bad), "--out", str(run), "--iters", "2", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no training view sees the scene box (-1.5, -1.5, -1.5) - " \
        "(1.5, 1.5, 1.5): every camera looks away from it" in err[0]
    assert "multiply each transform_matrix by diag(1, -1, -1, 1)" in err[0]
    assert not run.exists()
    # three of the sixteen turned away: trained, with a note
    meta = json.loads((sphere / "transforms_train.json").read_text())
    for k in (1, 5, 9):
        meta["frames"][k]["transform_matrix"] = (np.array(meta["frames"][k]["transform_matrix"])
                                                 @ np.diag([1.0, -1.0, -1.0, 1.0])).tolist()
    (bad / "transforms_train.json").write_text(json.dumps(meta))
    ds = load_dataset(bad, "train")
    assert views_meeting_box(ds, new_model("fast", ds.scene_bounds()), bad) == [
        "note: 3 of the 16 training views see nothing of the scene box (-1.5, -1.5, -1.5) - "
        "(1.5, 1.5, 1.5) (first: train/r_1.png): their rays train only the background"]
    ds.aabb, ds.box_guessed = np.array([[-1.5] * 3, [1.5] * 3]), True   # drnerf's guess:
    assert views_meeting_box(ds, new_model("fast", ds.scene_bounds()), bad)[0].endswith(
        "the background; the box is drnerf's guess from the cameras (the files give no aabb, "
        "near or far), so give the scene's with --box X0,Y0,Z0,X1,Y1,Z1 (the files' frame)")
    # a field without a box (classic) bounded by near/far: cameras that look away from one
    # another get a note (16 about the sphere at 3 turned outward: every optical axis between
    # near 2 and far 6 stays at least 2 beyond the cameras from their centre); inward-looking
    # ones none
    classic = new_model("classic", load_dataset(sphere, "train").scene_bounds())
    assert classic.bounds.aabb is None and (classic.bounds.near, classic.bounds.far) == (2, 6)
    assert views_meeting_box(load_dataset(sphere, "train"), classic, sphere) == []
    meta = json.loads((sphere / "transforms_train.json").read_text())
    for fr in meta["frames"]:
        fr["transform_matrix"] = (np.array(fr["transform_matrix"])
                                  @ np.diag([1.0, -1.0, -1.0, 1.0])).tolist()
    (bad / "transforms_train.json").write_text(json.dumps(meta))
    away = load_dataset(bad, "train")
    o = away.c2w[:, :3, 3]
    spread = np.mean(np.linalg.norm(o - o.mean(axis=0), axis=1))     # 2.81 (elevations vary)
    note = views_meeting_box(away, classic, bad)
    assert len(note) == 1 and note[0].startswith(
        "note: the 16 training cameras look away from one another: between near 2 and far 6 "
        f"no optical axis comes within {spread:.3g} (the cameras' mean distance from their "
        "centre)")
    # near/far bounds: a box wholly beyond far is not seen
    ds = load_dataset(sphere, "train")
    far = new_model("fast", ds.scene_bounds())
    assert views_meeting_box(ds, far, sphere) == []
    import dataclasses

    far.bounds = dataclasses.replace(far.bounds, near=0.1, far=0.3)   # 3 from its centre
    with pytest.raises(UserError, match="no training view sees the scene box"):
        views_meeting_box(ds, far, sphere)


def test_a_step_whose_rays_all_miss_the_field_is_a_step_without_gradient(sphere, tmp_path):
    """Rays that all miss the scene box leave a loss that does not depend on the weights: the
    step runs (finite loss) and, as Adam's first step from zero moments, changes nothing."""
    cfg = TrainConfig(field="fast", iters=4, val_every=0)
    trainer = build_trainer(sphere, tmp_path / "run", cfg, progress=False)
    before = {k: np.array(v) for k, v in trainer.model.field.params.items()}
    sample = trainer.batcher.sample

    def away(*args, **kwargs):
        o, d, target, b = sample(*args, **kwargs)
        return o * 10.0, mi.Vector3f(dr.normalize(o)), target, b    # far out, looking out

    trainer.batcher.sample = away
    stats = trainer.train_step()
    assert math.isfinite(stats["loss"]) and trainer.step == 1
    for k, v in trainer.model.field.params.items():
        np.testing.assert_array_equal(np.array(v), before[k])


def test_a_run_folder_that_is_the_dataset_is_refused(sphere, tmp_path, capsys):
    """--out DATA (a typo) or --out DATA/train would mix the run's files into the dataset:
    one line, nothing written."""
    import shutil

    data = tmp_path / "d"
    shutil.copytree(sphere, data)
    before = sorted(p.name for p in data.rglob("*"))
    for out, what in ((data, "is the dataset folder"),
                      (data / "train", f"holds images of the dataset '{data.resolve()}'")):
        assert main(["train", str(data), "--out", str(out), "--iters", "2",
                     "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"--out '{out}' {what}: the run's checkpoint and logs would " \
            "be mixed into it" in err[0]
    assert sorted(p.name for p in data.rglob("*")) == before


def test_a_resume_without_adams_moments_is_refused(sphere, tmp_path, capsys):
    """A checkpoint whose .npz lost the optimizer's arrays cannot resume the run it was (Adam
    would start afresh, and the run would not be the uninterrupted one): one line."""
    run = tmp_path / "run"
    assert main(["train", str(sphere), "--out", str(run), "--iters", "2", "--val-every", "0",
                 "--no-progress"]) == 0
    with np.load(run / "checkpoint.npz") as z:
        kept = {k: z[k] for k in z.files if not k.startswith("opt/")}
    assert len(kept) < len(np.load(run / "checkpoint.npz").files)
    np.savez(run / "checkpoint.npz", **kept)
    capsys.readouterr()
    assert main(["train", str(sphere), "--out", str(run), "--resume", "--iters", "4",
                 "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "checkpoint: no optimizer state for" in err[0]


def test_a_checkpoint_without_its_occupancy_grid(sphere, tmp_path, capsys):
    """A .npz that lost the grid's arrays cannot resume the run it was (one line); one that
    lost half of them does not load at all (one line naming what is missing)."""
    run = tmp_path / "run"
    assert main(["train", str(sphere), "--out", str(run), "--iters", "2", "--val-every", "0",
                 "--no-progress"]) == 0
    with np.load(run / "checkpoint.npz") as z:
        full = {k: z[k] for k in z.files}
    assert "sampler/occupancy.density" in full and "sampler/occupancy.bits" in full
    np.savez(run / "checkpoint.npz", **{k: v for k, v in full.items()
                                        if not k.startswith("sampler/")})
    capsys.readouterr()
    assert main(["train", str(sphere), "--out", str(run), "--iters", "4", "--resume",
                 "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has no occupancy grid (sampler/ arrays): the run cannot " \
        "resume as it was" in err[0], err
    np.savez(run / "checkpoint.npz", **{k: v for k, v in full.items()
                                        if k != "sampler/occupancy.bits"})
    assert main(["eval", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the occupancy grid lacks occupancy.bits" in err[0], err


def test_a_resume_on_a_dataset_with_other_views_is_refused(sphere, tmp_path, capsys):
    """The run records its training views (names and poses): the dataset moved elsewhere
    resumes; one whose views changed (rendered again in place with other cameras) is refused
    in one line, though its image size is the run's."""
    import shutil

    data, run = tmp_path / "d", tmp_path / "run"
    shutil.copytree(sphere, data)
    assert main(["train", str(data), "--out", str(run), "--iters", "2", "--val-every", "0",
                 "--no-progress"]) == 0
    rec = json.loads((run / "checkpoint.json").read_text())["data_views"]
    assert rec["count"] == 16 and len(rec["sha256"]) == 64
    moved = tmp_path / "moved"
    shutil.move(str(data), str(moved))
    assert main(["train", str(moved), "--out", str(run), "--resume", "--iters", "3",
                 "--no-progress"]) == 0
    meta = json.loads((moved / "transforms_train.json").read_text())
    meta["frames"][3]["transform_matrix"][0][3] += 0.01
    (moved / "transforms_train.json").write_text(json.dumps(meta))
    capsys.readouterr()
    assert main(["train", str(moved), "--out", str(run), "--resume", "--iters", "4",
                 "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not the dataset the run in" in err[0] and \
        "its 16 training views (names, poses, scene) differ from the run's 16" in err[0]


def test_a_second_ctrl_c_stops_at_once_and_a_resume_clears_a_killed_saves_files(sphere,
                                                                                tmp_path):
    """The first Ctrl-C asks for a stop after the step; a second one, while the trainer
    finishes (a long validation), raises KeyboardInterrupt at once; SIGTERM never does. A
    resume removes the temporary files a save killed halfway left in the locked run folder."""
    import os
    import signal
    from types import SimpleNamespace

    from drnerf.train import _install_stop_handlers, _restore_handlers

    trainer = SimpleNamespace(_stop=None)
    old = _install_stop_handlers(trainer)
    try:
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)
        assert trainer._stop == "SIGTERM"
        os.kill(os.getpid(), signal.SIGINT)
        assert trainer._stop == "SIGINT"
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    finally:
        _restore_handlers(old)
    run = tmp_path / "run"
    assert main(["train", str(sphere), "--out", str(run), "--iters", "2", "--val-every", "0",
                 "--no-progress"]) == 0
    for name in (".checkpoint.k1ll3d.tmp.npz", ".checkpoint.x9.tmp.json"):
        (run / name).write_bytes(b"half a file")
    assert main(["train", str(sphere), "--out", str(run), "--resume", "--iters", "3",
                 "--no-progress"]) == 0
    assert not list(run.glob(".checkpoint.*"))


def test_a_resume_to_a_target_the_run_has_passed_is_refused(sphere, tmp_path, capsys):
    """--iters and --max-time count from the run's start: a resume to fewer steps than it has,
    or less time than it trained, would train nothing; one line each."""
    run = tmp_path / "run"
    assert main(["train", str(sphere), "--out", str(run), "--iters", "3", "--val-every", "0",
                 "--no-progress"]) == 0
    spent = json.loads((run / "checkpoint.json").read_text())["train_state"]["elapsed_s"]
    for flags, words in ((["--iters", "2"], "--iters 2: the run in"),
                         (["--max-time", f"{spent / 2:g}"], "has trained")):
        capsys.readouterr()
        assert main(["train", str(sphere), "--out", str(run), "--resume", *flags,
                     "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0] and "counts from its start" in err[0]


def _first_step_gradients(data, run, **cfg):
    """(loss, {name: gradient as numpy}) of the first step of a fresh trainer of the
    hierarchical tiny field whose samples are the bins' midpoints (no jitter), so that any
    split of its batch into chunks renders the same samples."""
    tr = build_trainer(data, run, TrainConfig(field="tiny_hier", iters=1, batch_rays=100,
                                              val_every=0, ckpt_every=0, seed=3, **cfg),
                       progress=False)
    render = tr.model.render_rays
    tr.model.render_rays = lambda o, d, key, *a, **kw: render(o, d, None, *a, **kw)
    grads, step = {}, tr.opt.step

    def capture():
        grads.update({k: np.asarray(dr.grad(tr.opt[k]).numpy()) for k in tr.opt.keys()})
        if tr.poses is not None:        # the pose corrections' gradient, through the cameras
            grads.update({k: np.asarray(dr.grad(tr.poses.opt[k]).numpy())
                          for k in tr.poses.opt.keys()})
        step()

    tr.opt.step = capture
    return tr.train_step()["loss"], grads


@pytest.mark.parametrize("extra", [{}, {"mlp_l2": 1e-3, "error_rays": 0.5},
                                   {"pose_refine": True, "pose_reg": 1e-2},
                                   {"supersample": 2}])
def test_a_step_in_chunks_has_the_gradient_of_the_whole_batch(sphere, tmp_path, extra):
    """100 rays as one pass, and in chunks of 32 (32 + 32 + 32 + 4, each weighted by its share
    of the batch, the L2 and pose penalties added once; with 2x2 rays per pixel, 25 pixels
    in chunks of 8): the same loss and the same gradient of every parameter, the pose
    corrections' among them (their cameras' graph is shared by the chunks), to float32
    rounding."""
    whole, g_whole = _first_step_gradients(sphere, tmp_path / "whole", chunk_rays=0, **extra)
    split, g_split = _first_step_gradients(sphere, tmp_path / "split", chunk_rays=32, **extra)
    assert split == pytest.approx(whole, rel=1e-5)
    assert g_whole.keys() == g_split.keys() and len(g_whole) > 4
    for k in g_whole:
        scale = np.abs(g_whole[k]).max()
        assert scale > 0
        np.testing.assert_allclose(g_split[k], g_whole[k], rtol=0, atol=2e-5 * scale)
    # a wrong weighting (each chunk's mean unweighted) would be ~4x too large
    k0 = next(iter(g_whole))
    assert np.abs(g_split[k0]).sum() == pytest.approx(np.abs(g_whole[k0]).sum(), rel=1e-3)


def test_chunk_rays_resolves_per_config_and_reaches_the_cli():
    assert TrainConfig(field="classic").rays_per_pass == 256
    assert TrainConfig(field="fast").rays_per_pass == 0
    assert TrainConfig(field="classic", chunk_rays=0).rays_per_pass == 0
    assert TrainConfig(field="classic", chunk_rays=64).rays_per_pass == 64
    with pytest.raises(UserError, match="chunk-rays must be >= 0"):
        TrainConfig(chunk_rays=-1)
    from drnerf.cli import build_parser
    from drnerf.commands.train import config_from_args

    args = build_parser().parse_args(["train", "D", "--out", "R", "--config", "classic",
                                      "--chunk-rays", "128"])
    assert config_from_args(args).chunk_rays == 128


def test_a_linear_dataset_brighter_than_one_is_named_once():
    """highlights_note: a linear split with 2 of 32 pixels whose premultiplied colour passes 1
    (up to 6) gets a line with the share 6.25 % and the peak; a faint edge pixel whose
    straight colour is large only because its alpha is small does not count; sRGB data and
    a linear split within [0, 1] get none."""
    from types import SimpleNamespace

    from drnerf.train import highlights_note

    img = np.full((2, 4, 4, 4), 0.5, np.float32)
    img[..., 3] = 1.0
    img[0, 0, 0, :3], img[1, 2, 3, :3] = 6.0, 2.0
    img[0, 1, 1] = (8.0, 8.0, 8.0, 0.1)                  # premultiplied 0.8: not a highlight
    note = highlights_note(SimpleNamespace(colorspace="linear", images=img))
    assert note.endswith("--hdr learns colours above 1")
    assert note.startswith("note: 6.25% of the training pixels exceed 1 in linear values "
                           "(up to 6);")
    assert highlights_note(SimpleNamespace(colorspace="srgb", images=img)) is None
    assert highlights_note(SimpleNamespace(colorspace="linear",
                                           images=np.minimum(img, 1.0))) is None


def test_relative_loss_hand_values_and_gradient():
    """relative_mse_loss: pred (1, 0.5, 40), targets (0.95, 0.5, 44): the per-channel terms
    (0.05 / 1.05)², 0, (4 / 40.05)², their mean over the 3 channels; its gradient with
    respect to pred is 2 (pred - target) / (pred + ε)² / 3 (the weight detached); the bright
    channel's error of 4 weighs less than the dim one's 0.05 would at the same relative size."""
    from drnerf.train import HDR_LOSS_EPS, relative_mse_loss

    eps = HDR_LOSS_EPS
    pred = mi.Color3f(1.0, 0.5, 40.0)
    dr.enable_grad(pred)
    target = mi.Color3f(0.95, 0.5, 44.0)
    loss = relative_mse_loss(pred, target)
    p, t = np.array([1.0, 0.5, 40.0]), np.array([0.95, 0.5, 44.0])
    assert loss.numpy()[0] == pytest.approx(np.sum(((p - t) / (p + eps)) ** 2) / 3, rel=1e-5)
    dr.backward(loss)
    g = np.array([dr.grad(pred)[k].numpy()[0] for k in range(3)])
    np.testing.assert_allclose(g, 2 * (p - t) / (p + eps) ** 2 / 3, rtol=1e-5)


def test_hdr_needs_linear_colours_and_a_hash_grid_field(sphere, tmp_path, capsys):
    """--hdr without --colorspace linear, and --hdr with the classic field, are refused in
    one line naming the fix, before a run folder exists."""
    for extra, expect in ((["--hdr"], "it needs --colorspace linear"),
                          (["--hdr", "--colorspace", "linear", "--config", "classic"],
                           "--hdr needs a hash-grid field")):
        out = tmp_path / f"run{len(extra)}"
        status = main(["train", str(sphere), "--out", str(out), "--iters", "1"] + extra)
        err = capsys.readouterr().err
        assert status == 2 and err.count("\n") == 1 and expect in err, err
