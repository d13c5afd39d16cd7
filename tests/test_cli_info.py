import json

import pytest

from drnerf.cli import main


def test_info_reports_versions_and_llvm(capsys):
    assert main(["info", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["mitsuba"].startswith("3.9")
    assert info["drjit"].startswith("1.5")
    assert info["variant"].endswith("_ad_rgb")
    assert info["threads"] >= 1
    if info["variant"].startswith("llvm"):
        major = int(info["libllvm"]["version"].split(".")[0])
        assert major >= 16


def test_bad_variant_exits_2_with_one_line(capsys):
    assert main(["info", "--variant", "no_such_variant"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown variant 'no_such_variant'" in err[0]


def test_a_mono_variant_is_named_for_what_it_lacks(capsys):
    """llvm_ad_mono has autodiff but no RGB: the line says so (it used to say "no autodiff");
    scalar_rgb has none."""
    assert main(["info", "--variant", "llvm_ad_mono"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not an RGB or spectral autodiff variant" in err[0]
    assert main(["info", "--variant", "scalar_rgb"]) == 2
    assert "'scalar_rgb' has no autodiff" in capsys.readouterr().err


def test_ctrl_c_inside_an_extension_module_is_an_interrupt(capsys):
    """A KeyboardInterrupt that comes back wrapped (a SystemError caused by it, as Python
    reports one raised inside an import of the variant; a RuntimeError from Dr.Jit's custom
    operations, as ``mi.render`` raises it) counts as Ctrl-C: exit 130 and one line, not a
    traceback; other errors do not."""
    from drnerf.errors import exit_status, interrupted

    def wrapped(kind, message):
        def fn():
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt as inner:
                raise kind(message) from inner
        return fn

    for kind, message in ((SystemError, "returned a result with an exception set"),
                          (RuntimeError, "drjit.custom(<mitsuba.python.util._RenderOp>): "
                                         "error while performing a custom differentiable "
                                         "operation. (see above).")):
        try:
            wrapped(kind, message)()
        except kind as exc:
            assert interrupted(exc)
        assert exit_status(wrapped(kind, message), "drnerf") == 130
        assert capsys.readouterr().err == "drnerf: interrupted\n"
    assert not interrupted(RuntimeError("no CUDA device"))

    def bug():
        raise RuntimeError("a bug")
    with pytest.raises(RuntimeError, match="a bug"):       # a bug keeps its traceback
        exit_status(bug, "drnerf")


def test_unknown_command_exits_2(capsys):
    assert main(["no-such-command"]) == 2
    assert "invalid choice" in capsys.readouterr().err


def test_info_describes_a_run(tmp_path, capsys):
    """drnerf info RUN: the record's field, steps, data, bounds and the evaluations beside it,
    as JSON and as text; a folder without a checkpoint is one line, exit status 2."""
    from test_loaders import write_blender
    import numpy as np

    write_blender(tmp_path / "data", np.random.default_rng(0), splits=("train", "test"))
    run = tmp_path / "run"
    assert main(["train", str(tmp_path / "data"), "--out", str(run), "--config", "fast",
                 "--iters", "3", "--val-every", "0", "--no-progress"]) == 0
    assert main(["eval", str(run)]) == 0
    assert f"wrote {run}/eval_test.json (step 3, 6x8 views, background" in capsys.readouterr().out
    assert main(["info", str(run), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    record = json.loads((run / "checkpoint.json").read_text())
    evaluation = json.loads((run / "eval_test.json").read_text())
    assert (info["field"], info["step"], info["image_size"]) == ("fast", 3, [6, 8])
    assert info["status"] == "finished: all 3 steps"
    assert info["hdr"] is False              # colours in [0, 1] (train --hdr: True)
    from drnerf.commands.info import run_status

    assert run_status(2, 1.0, {"iters": 3}) == "stopped at step 2 of 3 (--resume continues it)"
    assert run_status(9, 30.0, {"iters": 10 ** 9, "max_time": 30.0}) == \
        "finished: its 30 s of training"
    assert run_status(9, 12.5, {"iters": 10 ** 9, "max_time": 30.0}) == \
        "stopped at step 9 of 30 s (--resume continues it)"
    assert run_status(0, 0.0, None) == "not a training run"
    assert info["space"]["box"] == record["bounds"]["aabb"] and info["space"]["ndc"] is None
    assert info["evaluations"]["test"]["psnr"] == evaluation["psnr"]
    assert main(["info", str(run)]) == 0
    text = capsys.readouterr().out
    assert f"eval test: {evaluation['psnr']:.2f} dB at step 3" in text
    # another dataset's evaluation keeps the run's own and is named by that dataset
    import shutil

    shutil.copytree(tmp_path / "data", tmp_path / "other data")
    assert main(["eval", str(run), "--data", str(tmp_path / "other data")]) == 0
    assert f"wrote {run}/eval_test_data-other-data.json" in capsys.readouterr().out
    assert json.loads((run / "eval_test.json").read_text()) == evaluation
    assert main(["info", str(run)]) == 0
    assert (f"on {(tmp_path / 'other data').resolve()})"
            in capsys.readouterr().out.split("eval test_data-other-data:")[1].splitlines()[0])
    assert "space: near/far [2.0, 6.0]" in text            # Blender data without a box
    # a transforms.json beside the split files: the split files are read, and it says so
    (tmp_path / "data" / "transforms.json").write_text("{}")
    capsys.readouterr()
    assert main(["train", str(tmp_path / "data"), "--out", str(tmp_path / "run2"), "--config",
                 "fast", "--iters", "1", "--val-every", "0", "--no-progress"]) == 0
    assert ("note: the transforms_<split>.json files are read; the transforms.json beside "
            "them is not") in capsys.readouterr().out.splitlines()
    assert main(["info", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no checkpoint at" in err[0]
    assert main(["info", str(tmp_path / "data")]) == 2          # a dataset given for a run
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"drnerf: error: '{tmp_path / 'data'}' is a dataset, not a run: give a run "
                   f"folder, or train one first (drnerf train {tmp_path / 'data'} --out RUN)"]


def test_every_command_with_a_progress_bar_takes_both_spellings():
    """--quiet and --no-progress are one switch wherever a command shows a progress bar, so
    the flag a user learnt on one command works on the next."""
    from drnerf.cli import build_parser

    parser = build_parser()
    for command, extra in (("dataset", ["s.xml", "--out", "d"]), ("train", ["d", "--out", "r"]),
                           ("demo", []), ("export", ["r"]), ("fit2d", ["i.png", "--out", "o"])):
        for flag in ("--quiet", "--no-progress"):
            args = vars(parser.parse_args([command, *extra, flag]))
            assert [k for k, v in args.items() if v is True] == \
                [("no_progress" if command in ("train", "demo") else "quiet")], (command, flag)
            args = vars(parser.parse_args([command, *extra]))
            assert args["no_progress" if command in ("train", "demo") else "quiet"] is False


def test_values_that_start_with_a_dash_need_no_equals_sign():
    """--up -y, --center -1,0,0 and --pose-noise -1,0 are values, not options: they are read
    as --up=-y ...; a switch (no value) and the next option are left alone."""
    from drnerf.cli import build_parser, glue_dashed_values

    parser = build_parser()
    argv = ["dataset", "s.xml", "--out", "d", "--up", "-y", "--center", "-1,0,.5",
            "--quiet", "--radius", "-.5", "--seed", "-3"]
    assert glue_dashed_values(parser, argv) == [
        "dataset", "s.xml", "--out", "d", "--up=-y", "--center=-1,0,.5", "--quiet",
        "--radius=-.5", "--seed=-3"]
    args = parser.parse_args(glue_dashed_values(parser, argv))
    assert (args.up, args.center, args.quiet) == ("-y", "-1,0,.5", True)
    kept = ["train", "d", "--out", "r", "--quiet", "--iters", "5"]
    assert glue_dashed_values(parser, kept) == kept
    assert glue_dashed_values(parser, ["--version"]) == ["--version"]
