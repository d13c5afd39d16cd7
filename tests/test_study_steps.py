"""scripts/study_steps.py: runs paired by seed at a fixed step count, one Dr.Jit thread each,
and its answers to bad arms."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from script_module import load_script
from test_compare_run import write_ball_dataset

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "study_steps.py"


def test_arms_are_paired_by_seed_and_deterministic(tmp_path, capsys):
    """An arm that sets the default's own value trains to exactly the default's numbers (same
    seed, one thread: the pairing and the determinism the study relies on); an arm that
    changes the learning-rate decay trains to other numbers; the table reports the paired
    differences."""
    data = write_ball_dataset(tmp_path / "data")
    out = tmp_path / "study.json"
    study = load_script("study_steps")
    assert study.main([str(data), "--iters", "4", "--seeds", "0", "--jobs", "2",
                       "--arm", "same:lr_final=0.1", "--arm", "flat:lr_final=1.0,bg=white",
                       "--run-dir", str(tmp_path / "runs"), "--json", str(out)]) == 0
    res = json.loads(out.read_text())["results"]
    assert set(res) == {"default", "same", "flat"}
    assert res["same"]["0"] == res["default"]["0"]
    assert res["flat"]["0"]["centre"] != res["default"]["0"]["centre"]
    for r in res.values():
        assert r["0"]["steps"] == 4 and 5.0 < r["0"]["centre"] < 60.0
    table = capsys.readouterr().out
    assert "| same | " in table and "+0.00 (+0.00, +0.00) / +0.00 (+0.00, +0.00)" in table
    d = res["flat"]["0"]["centre"] - res["default"]["0"]["centre"]
    assert f"{d:+.2f} ({d:+.2f}, {d:+.2f})" in table


def test_overrides_go_to_training_or_to_the_field():
    study = load_script("study_steps")
    assert study.parse_arm("a:lr_final=0.3,bg=white,log2_table_size=16") == (
        "a", {"lr_final": 0.3, "bg": "white", "log2_table_size": 16})
    train, field = study.split_overrides({"lr_final": 0.3, "log2_table_size": 16,
                                          "late_start": 0})
    assert train == {"lr_final": 0.3} and field == {"log2_table_size": 16, "late_start": 0}


@pytest.mark.parametrize("arm,words", [
    ("nocolon", "NAME:KEY=VALUE"),
    ("x:no_such_key=1", "'no_such_key' is neither"),
    ("x:iters=5", "set by the study itself"),
    ("x:lr_final", "is not KEY=VALUE"),
    ("default:lr_final=0.3", "pick another"),
])
def test_a_bad_arm_is_one_line_with_status_2(tmp_path, arm, words):
    data = write_ball_dataset(tmp_path / "data")
    res = subprocess.run([sys.executable, str(SCRIPT), str(data), "--arm", arm],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1, res.stderr
    assert lines[0].startswith("study_steps.py: error: ") and words in lines[0]
