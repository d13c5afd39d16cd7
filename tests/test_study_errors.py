"""scripts/study_errors.py: the squared error split between silhouettes and the rest."""
import json
import math

import numpy as np
import pytest

from drnerf.cli import main
from test_compare_run import write_ball_dataset
from script_module import load_script


def _study():
    return load_script("study_errors")


def test_pixel_sets_hand_worked():
    """A 4x4 grey image, 1 at (1, 1), else 0: central differences (one-sided at the border)
    give |∇| = 1 at (1, 0) and (0, 1), 0.5 at (1, 2) and (2, 1), 0 elsewhere; the top 10 %
    (round(1.6) = 2 pixels) are (1, 0) and (0, 1). Edge: alpha strictly inside (0.02, 0.98)."""
    study = _study()
    gt = np.zeros((4, 4, 3))
    gt[1, 1] = 1.0
    alpha = np.array([[0.0, 0.5, 1.0, 0.98], [0.02, 0.03, 1.0, 1.0],
                      [0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 0.97]])
    sets = study.pixel_sets(gt, alpha)
    assert sorted(zip(*np.nonzero(sets["texture"]))) == [(0, 1), (1, 0)]
    assert sorted(zip(*np.nonzero(sets["edge"]))) == [(0, 1), (1, 1), (3, 3)]


def test_error_breakdown_hand_worked():
    """Two 2x2 views, squared errors (0.01, 0, 0, 0) and (0, 0.01, 0, 0.02), the edge set one
    pixel of each holding 0.01: all 8 pixels mean 0.005 → 23.0103 dB; the edge set 25 % of
    the pixels, 50 % of the error, mean 0.01 → 20 dB; the other 6 pixels 0.02 / 6 → 24.7712 dB."""
    study = _study()
    errors = [np.array([[0.01, 0.0], [0.0, 0.0]]), np.array([[0.0, 0.01], [0.0, 0.02]])]
    masks = [{"edge": np.array([[True, False], [False, False]])},
             {"edge": np.array([[False, True], [False, False]])}]
    r = study.error_breakdown(errors, masks)
    assert r["psnr"] == pytest.approx(-10 * math.log10(0.005))
    assert (r["edge"]["pixels"], r["edge"]["error"]) == (pytest.approx(0.25), pytest.approx(0.5))
    assert r["edge"]["psnr"] == pytest.approx(20.0)
    assert r["edge"]["psnr_rest"] == pytest.approx(24.7712, abs=1e-4)


def test_edge_opacity_hand_worked():
    """Ground-truth alphas 0.1, 0.3, 0.3, 0.9, 0.5 and 1.0 rendered as 0.0, 0.01, 0.5, 0.99,
    0.5 and 0.2: band (0.02, 0.2) holds 1 pixel (empty); (0.2, 0.4) 2 pixels, mean 0.255,
    half empty; (0.4, 0.6) 1 pixel at 0.5; (0.8, 0.98) 1 pixel, opaque; (0.6, 0.8) none;
    alpha 1.0 lies in no band."""
    study = _study()
    alphas = [np.array([[0.1, 0.3], [0.3, 0.9]]), np.array([[0.5, 1.0]])]
    opacities = [np.array([[0.0, 0.01], [0.5, 0.99]]), np.array([[0.5, 0.2]])]
    r = study.edge_opacity(alphas, opacities)
    assert [b["pixels"] for b in r] == [1, 2, 1, 0, 1]
    assert (r[0]["empty"], r[0]["opaque"]) == (1.0, 0.0)
    assert r[1]["mean"] == pytest.approx(0.255) and r[1]["empty"] == 0.5
    assert r[2]["mean"] == pytest.approx(0.5) and (r[2]["empty"], r[2]["opaque"]) == (0.0, 0.0)
    assert r[3]["mean"] is None and r[3]["empty"] is None
    assert (r[4]["empty"], r[4]["opaque"]) == (0.0, 1.0)


def test_study_of_a_tiny_run_pools_evals_per_view_errors(tmp_path, capsys):
    """On a tiny trained run the pooled PSNR is -10 log10 of the mean of drnerf eval's
    per-view MSEs (the views have equal size), and the edge and texture shares are fractions."""
    study = _study()
    data, run = write_ball_dataset(tmp_path / "data"), tmp_path / "run"
    assert main(["train", str(data), "--out", str(run), "--config", "tiny_compare", "--iters",
                 "30", "--batch-rays", "128", "--lr", "1e-2", "--val-every", "0",
                 "--ckpt-every", "0", "--no-progress"]) == 0
    assert main(["eval", str(run)]) == 0
    ev = json.loads((run / "eval_test.json").read_text())
    capsys.readouterr()
    assert study.main([str(run), "--json", str(tmp_path / "s.json")]) == 0
    res = json.loads((tmp_path / "s.json").read_text())
    mses = [10 ** (-row["psnr"] / 10) for row in ev["per_view"]]
    assert res["psnr"] == pytest.approx(-10 * math.log10(np.mean(mses)), abs=1e-3)
    for name in ("edge", "texture"):
        assert 0 < res[name]["pixels"] < 1 and 0 < res[name]["error"] < 1
    assert res["texture"]["pixels"] == pytest.approx(0.10, abs=0.01)
    bands = res["edge_opacity"]
    assert [b["band"] for b in bands] == [list(b) for b in study.ALPHA_BANDS]
    assert sum(b["pixels"] for b in bands) > 0
    assert "PSNR" in capsys.readouterr().out

