import json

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


def test_unknown_command_exits_2(capsys):
    assert main(["no-such-command"]) == 2
    assert "invalid choice" in capsys.readouterr().err
