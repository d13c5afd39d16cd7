"""End to end in a real browser: ``drnerf view`` on a tiny run, headless Chromium (software
WebGL), a screenshot once the scene is drawn, frustums and the live render checked in its
pixels, then the server stopped by its process id.

Needs Debian's ``chromium`` and ``chromium-driver`` (``.ci/run`` installs them); without them
the test is skipped with that reason, except under CI (``CI`` set), where it fails.
"""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drnerf.viewer.app import SPLIT_COLOURS

import viewer_data

WINDOW = (960, 720)
TIMEOUT_S = 90.0


def _browser():
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    chromium, driver = shutil.which("chromium"), shutil.which("chromedriver")
    if chromium is None or driver is None:
        msg = "needs Debian's chromium and chromium-driver (apt-get install chromium chromium-driver)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                f"--window-size={WINDOW[0]},{WINDOW[1]}"):
        opts.add_argument(arg)
    return webdriver.Chrome(service=Service(driver), options=opts)


def _near(img: np.ndarray, rgb, tol: float = 40.0) -> np.ndarray:
    return np.linalg.norm(img[..., :3].astype(np.float64) - np.asarray(rgb), axis=-1) < tol


def _scene_stats(png_path: Path) -> dict:
    """Pixel statistics of the 3D canvas (the left 70 % of the page; the control panel sits
    at the right)."""
    import imageio.v3 as iio

    img = iio.imread(png_path)[..., :3]
    canvas = img[:, : int(0.7 * img.shape[1])]
    h, w = canvas.shape[:2]
    centre = canvas[h // 3: 2 * h // 3, w // 3: 2 * w // 3].astype(np.float64)
    return {"dark": float(np.mean(canvas.max(axis=-1) < 40)),
            "train": int(_near(canvas, SPLIT_COLOURS["train"]).sum()),
            "test": int(_near(canvas, SPLIT_COLOURS["test"]).sum()),
            "centre_std": float(centre.std()),
            "centre_bright": float(np.mean(centre.max(axis=-1) > 60))}


def _drawn(s: dict) -> bool:
    return s["dark"] > 0.3 and s["train"] > 30 and s["test"] > 30 and s["centre_bright"] > 0.01


@pytest.mark.slow
def test_view_in_headless_chromium(tmp_path):
    data, run = tmp_path / "data", tmp_path / "run"
    viewer_data.make_dataset(data)
    viewer_data.make_run(run, data, bg=(0.0, 0.0, 0.0))     # black: the render covers white
    port = viewer_data.free_port()
    server = subprocess.Popen([sys.executable, "-m", "drnerf", "view", str(run), "--port",
                               str(port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                              text=True)
    browser, shot, stats = None, tmp_path / "screenshot.png", {}
    try:
        deadline = time.monotonic() + TIMEOUT_S
        url = None
        while url is None and time.monotonic() < deadline:       # the server prints its URL
            line = server.stdout.readline()
            assert line, "drnerf view exited before printing its URL"
            if line.startswith("open http://"):
                url = line.split()[1]
        assert url == f"http://127.0.0.1:{port}"
        browser = _browser()
        browser.get(url)
        while time.monotonic() < deadline:
            time.sleep(2.0)
            browser.save_screenshot(str(shot))
            stats = _scene_stats(shot)
            if _drawn(stats):
                break
        out_copy = os.environ.get("DRNERF_VIEWER_SCREENSHOT")
        if out_copy:
            shutil.copy(shot, out_copy)
        assert _drawn(stats), f"scene not drawn within {TIMEOUT_S:.0f} s: {stats}"
        assert stats["centre_std"] > 5.0, stats
        # the camera-path buttons: two keyframes of this view, then save (the server prints
        # where the file went)
        from selenium.webdriver.common.by import By

        def click(label):
            button = browser.find_element(By.XPATH, f"//button[normalize-space()='{label}']")
            browser.execute_script("arguments[0].scrollIntoView(true);", button)
            button.click()
            time.sleep(1.0)

        for label in ("Add keyframe", "Add keyframe", "Save camera path"):
            click(label)
        while time.monotonic() < deadline and not list((run / "views").glob("camera_path_*.json")):
            time.sleep(0.5)
    finally:
        if browser is not None:
            browser.quit()
        os.kill(server.pid, signal.SIGTERM)
        try:
            rest, _ = server.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            rest, _ = server.communicate()
    assert server.returncode == 0, rest
    assert "drnerf view: stopped" in rest
    (path,) = (run / "views").glob("camera_path_*.json")
    assert f"saved camera path {path} (120 frames)" in rest, rest
    doc = json.loads(path.read_text())
    assert len(doc["camera_path"]) == 120 and len(doc["keyframes"]) == 2
