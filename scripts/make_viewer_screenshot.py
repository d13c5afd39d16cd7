"""Screenshot of `drnerf view RUN` in headless Chromium (the README's docs/viewer.png).

    python scripts/make_viewer_screenshot.py RUN --out docs/viewer.png [--wait 40] [--rays]

Starts `drnerf view RUN` on a free port, loads the page at 1280x800 with software WebGL,
optionally ticks "Rays and samples", waits ``--wait`` seconds and saves the screenshot.
Needs Debian's chromium and chromium-driver.
"""
from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("--out", required=True)
    ap.add_argument("--wait", type=float, default=40.0)
    ap.add_argument("--rays", action="store_true")
    ap.add_argument("--resolution", type=int, default=320)
    args = ap.parse_args(argv)

    import test_viewer_browser as tb
    import viewer_data
    from selenium.webdriver.common.by import By

    tb.WINDOW = (1280, 800)
    port = viewer_data.free_port()
    server = subprocess.Popen([sys.executable, "-m", "drnerf", "view", args.run, "--port",
                               str(port), "--resolution", str(args.resolution)],
                              stdout=subprocess.PIPE, text=True)
    driver = None
    try:
        url = None
        while url is None:
            line = server.stdout.readline()
            if not line:
                from drnerf.errors import UserError

                raise UserError(f"drnerf view {args.run} exited with status {server.wait()} "
                                "(its message is above)")
            if line.startswith("open http://"):
                url = line.split()[1]
        driver = tb._browser()
        driver.get(url)
        time.sleep(10.0)
        if args.rays:
            driver.find_element(By.XPATH, "//label[contains(., 'Rays and samples')]").click()
        for button in driver.find_elements(By.CSS_SELECTOR, "button.mantine-Notification-closeButton"):
            button.click()
        time.sleep(args.wait)
        driver.save_screenshot(args.out)
        print(f"wrote {args.out}")
    finally:
        if driver is not None:
            driver.quit()
        if server.poll() is None:
            server.send_signal(signal.SIGTERM)
            server.wait(timeout=30)
    return 0


if __name__ == "__main__":
    from drnerf.errors import exit_status

    raise SystemExit(exit_status(main, "make_viewer_screenshot.py"))
