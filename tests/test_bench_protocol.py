"""scripts/bench_protocol.py: the pixel-centre reference against a dataset's box filter."""
import json
from pathlib import Path

import numpy as np
import pytest

from drnerf.cli import main
from script_module import load_script

ROOT = Path(__file__).resolve().parent.parent


def _bench():
    return load_script("bench_protocol")


@pytest.fixture(scope="module")
def tiny_lego(tmp_path_factory):
    out = tmp_path_factory.mktemp("lego8")
    assert main(["dataset", str(ROOT / "scenes" / "lego.xml"), "--out", str(out), "--res", "8",
                 "--train", "1", "--val", "1", "--test", "2", "--spp", "4", "--quiet"]) == 0
    return out


def test_display_values_are_the_datasets_png_over_white(tiny_lego):
    """to_display of a view's premultiplied linear EXR is its straight-alpha sRGB PNG
    composited on white (what drnerf eval scores against), within 8-bit rounding."""
    from drnerf.io import read_exr, read_image

    exr = read_exr(tiny_lego / "test" / "r_0.exr")
    rgba = np.stack([exr[c] for c in "RGBA"], axis=-1).astype(np.float64)
    png = read_image(tiny_lego / "test" / "r_0.png").astype(np.float64)
    want = png[..., :3] * png[..., 3:] + (1.0 - png[..., 3:])
    assert rgba[..., 3].min() < 0.5 < rgba[..., 3].max()        # object and background
    np.testing.assert_allclose(_bench().to_display(rgba), want, atol=1.01 / 255)


def test_factor_one_scores_centre_and_box_alike(tiny_lego, tmp_path, capsys):
    """With one sub-pixel the centre sample is the box average: both scores are the same
    number, that of a fresh render against the ground truth (finite: the noise differs)."""
    out = tmp_path / "r.json"
    assert _bench().main([str(tiny_lego), "--factor", "1", "--spp", "4", "--views", "2",
                          "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert len(r["per_view"]) == 2 and np.isfinite(r["centre_psnr"])
    assert r["centre_psnr"] == pytest.approx(r["box_psnr"], abs=1e-9)
    assert "perfect point sample at the pixel centre" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        _bench().main([str(tiny_lego), "--factor", "2"])
