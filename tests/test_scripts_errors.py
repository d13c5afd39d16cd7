"""Every benchmark and study script answers a wrong path the way the CLI does: one line on
stderr naming the path, exit status 2, no traceback (drnerf.errors.exit_status)."""
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

#: (script, arguments); MISSING stands for a path that does not exist.
CASES = [
    ("bench_fast", ["MISSING"]),
    ("bench_memory", ["MISSING"]),
    ("bench_protocol", ["MISSING"]),
    ("bench_speed", ["MISSING"]),
    ("bench_viewer", ["MISSING"]),
    ("bench_poses", ["refine", "MISSING"]),
    ("bench_poses", ["refine", "MISSING", "--exact", "MISSING.json"]),
    ("bench_poses", ["perturb", "MISSING", "MISSING_OUT"]),
    ("bench_poses", ["localize", "MISSING", "MISSING"]),
    ("example_camera_derivative", ["MISSING"]),
    ("make_colmap", ["MISSING", "MISSING"]),
    ("make_llff", ["MISSING", "MISSING"]),
    ("make_nerfstudio", ["MISSING", "MISSING"]),
    ("peer_relufields", ["MISSING"]),
    ("study_errors", ["MISSING"]),
    ("study_stall", ["MISSING"]),
    ("study_steps", ["MISSING"]),
]


@pytest.mark.parametrize("script,args", CASES, ids=[" ".join([s] + a[:1]) for s, a in CASES])
def test_script_reports_a_missing_path_in_one_line_with_status_2(tmp_path, script, args):
    missing = str(tmp_path / "no_such_folder")
    argv = [missing if a == "MISSING" else a for a in args]
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / f"{script}.py"), *argv],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2, res.stderr
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f"{script}.py: error: ") and "no_such_folder" in lines[0]


def test_exit_status_maps_errors_to_statuses(capsys):
    from drnerf.errors import UserError, exit_status

    assert exit_status(lambda: None, "p") == 0
    assert exit_status(lambda: 1, "p") == 1

    def bad():
        raise UserError("width -3 is not > 0: give --width 1 or more")

    def missing():
        open("/nonexistent-dir/file.json")

    def bug():
        raise RuntimeError("a bug")

    assert exit_status(bad, "p") == 2
    assert capsys.readouterr().err == "p: error: width -3 is not > 0: give --width 1 or more\n"
    assert exit_status(missing, "p") == 2
    assert capsys.readouterr().err == ("p: error: No such file or directory: "
                                       "/nonexistent-dir/file.json\n")
    with pytest.raises(RuntimeError):
        exit_status(bug, "p")
    import errno
    import os

    def read_only():              # what a write into a read-only mount raises
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), "/mnt/results/run")

    def other():
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    assert exit_status(read_only, "p") == 2
    assert capsys.readouterr().err == ("p: error: Read-only file system: /mnt/results/run "
                                       "(write elsewhere, or free space)\n")
    with pytest.raises(OSError):                  # an I/O error is not a user's mistake
        exit_status(other, "p")


#: (script, what it reads first): a dataset whose transforms are not JSON, or a run whose
#: checkpoint.json is not.
CORRUPT = [("bench_fast", "data"), ("peer_relufields", "data"), ("study_stall", "data"),
           ("bench_viewer", "data"), ("bench_speed", "run"), ("study_errors", "run"),
           ("example_camera_derivative", "run")]


@pytest.mark.parametrize("script,kind", CORRUPT, ids=[s for s, _ in CORRUPT])
def test_script_reports_a_corrupt_file_in_one_line_with_status_2(tmp_path, script, kind):
    """A file that exists but is not JSON is named in one line with status 2, as a missing
    path is."""
    folder = tmp_path / "broken"
    folder.mkdir()
    names = ([f"transforms_{s}.json" for s in ("train", "val", "test")] if kind == "data"
             else ["checkpoint.json"])
    for name in names:
        (folder / name).write_text("{not json")
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / f"{script}.py"), str(folder)],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2, res.stderr
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith(f"{script}.py: error: ") and "not valid JSON" in lines[0]
    assert str(folder) in lines[0]
