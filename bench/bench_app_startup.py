"""App start-up: seconds from launching ``python app.py`` on the shipped defaults (model
``models/npmp.pt`` on ``assets/references.h5``) to the first humanoid drawn in a headless
Chromium tab.

    python bench/bench_app_startup.py [--repeats 3] [--port 8097] [--screenshot OUT.png]

Target (web-app issue): <= 10 s on this 2-core machine. Chromium is launched before the clock
starts (it is the user's browser, not the app); the clock then runs over the app's process
start, its imports and loading, the tab's page load and the first frame in which the 3D view
shows the humanoid. "Drawn" is judged from screenshots of the 3D view: at least
``_MIN_BODY_PIXELS`` pixels of the humanoid's own material colour (a brown, its material's
``rgba`` under the scene's lights), which neither the grid, the blue reference ghost nor the
latent map's tracks have.
Reports each repeat, the median, and the app's own log of where its time went.
"""

from __future__ import annotations

import argparse
import os
import socket
import statistics
import subprocess
import sys
import time
from io import BytesIO
from pathlib import Path

import numpy as np

REPO_ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run",
]
VIEWPORT = {"width": 1280, "height": 720}
SCENE_REGION = {"x": 0, "y": 0, "width": 900, "height": 720}
"""The 3D view left of the GUI panel."""
_MIN_BODY_PIXELS = 300
_NOTIFICATION_BOX = (330, 170)
"""(width, height) px of the top-left corner where viser stacks notifications; not looked at."""
_TIMEOUT_S = 120.0
_POLL_S = 0.1


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _listening(port: int) -> bool:
    """Whether the app answers HTTP (a bare TCP probe would make viser log a bad handshake)."""
    import urllib.request

    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=0.5):
            return True
    except OSError:
        return False


def body_pixels(png: bytes) -> int:
    """Pixels of the humanoid's shaded brown: hue 5-40 degrees, saturation 0.08-0.8.

    The orange of viser's notification bar is far more saturated, the latent map's tracks and
    the ghost have other hues, the grid is grey (saturation ~0)."""
    from PIL import Image

    hsv = np.asarray(Image.open(BytesIO(png)).convert("HSV"), dtype=float)
    hue_deg, saturation, value = hsv[..., 0] * 360.0 / 255.0, hsv[..., 1] / 255.0, hsv[..., 2] / 255.0
    brown = (hue_deg >= 5.0) & (hue_deg <= 40.0) & (saturation >= 0.08) & (saturation <= 0.8) & (value >= 0.2) & (value <= 0.9)
    brown[:_NOTIFICATION_BOX[1], :_NOTIFICATION_BOX[0]] = False
    return int(brown.sum())


def measure_once(browser, port: int, screenshot: Path | None) -> tuple[float, str]:
    """Seconds from the app's launch to the humanoid on screen; and the app's output."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    started = time.perf_counter()
    app = subprocess.Popen(
        [sys.executable, "app.py", "--port", str(port)], cwd=REPO_ROOT, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    page = browser.new_page(viewport=VIEWPORT)
    try:
        url = f"http://127.0.0.1:{port}"
        # The server listens once the app has loaded everything; polling it over plain HTTP
        # (not with page.goto) keeps Chromium's retry back-off out of the measurement.
        while not _listening(port):
            if time.perf_counter() - started > _TIMEOUT_S or app.poll() is not None:
                raise RuntimeError(f"the app did not serve {url} (exit code {app.poll()})")
            time.sleep(_POLL_S / 4)
        page.goto(url, wait_until="commit")
        served = time.perf_counter() - started
        while True:
            try:
                png = page.screenshot(clip=SCENE_REGION)
            except Exception:  # Chromium under heavy load now and then fails one capture
                png = b""
            if png and body_pixels(png) >= _MIN_BODY_PIXELS:
                elapsed = time.perf_counter() - started
                break
            if time.perf_counter() - started > _TIMEOUT_S:
                raise RuntimeError("no humanoid on screen in time")
            time.sleep(_POLL_S)
        if screenshot is not None:
            screenshot.write_bytes(png)
    finally:
        page.close()
        app.terminate()
        output, _ = app.communicate(timeout=30)
    return elapsed, f"served after {served:.2f} s\n{output}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--port", type=int, default=0, help="0: a free port")
    parser.add_argument("--screenshot", type=Path, default=None, help="save the first-humanoid frame")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    times = []
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            for repeat in range(args.repeats):
                seconds, log = measure_once(browser, args.port or free_port(), args.screenshot)
                times.append(seconds)
                print(f"repeat {repeat + 1}: first humanoid after {seconds:.2f} s")
                for line in log.strip().splitlines():
                    print(f"    {line}")
        finally:
            browser.close()
    print(f"median {statistics.median(times):.2f} s over {len(times)} repeats (target <= 10 s)")


if __name__ == "__main__":
    main()
