"""The live view in rerun's web viewer, headless: Chromium (Debian package `chromium`, software
rendering) opens the viewer serving docs/images/redwood_livingroom_map.rrd (a `matmap map
--rerun` run) and the screenshot must show the run's labelled frame in the model's colours,
not a blank page. Skips without chromium or rerun-sdk."""
from __future__ import annotations

import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun", reason="rerun-sdk not installed (pip install '.[view]')")
import cv2  # noqa: E402

from test_live_view import _columns  # noqa: E402

RECORDING = Path(__file__).resolve().parents[2] / "docs" / "images" / "redwood_livingroom_map.rrd"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _palette() -> dict[str, tuple[int, int, int]]:
    ((context,),) = _columns(RECORDING)["/world"]["AnnotationContext:context"]
    out = {}
    for c in context:
        info = c["class_description"]["info"]
        v = info["color"]
        out[info["label"]] = ((v >> 24) & 255, (v >> 16) & 255, (v >> 8) & 255)
    return out


@pytest.mark.slow  # ~90 s: the viewer streams the recording in real time under software rendering
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium (Debian: apt-get install chromium)")
def test_web_viewer_screenshot_shows_the_labelled_frame(tmp_path):
    web, grpc_port = _free_port(), _free_port()
    server = subprocess.Popen([sys.executable, "-m", "rerun", "--serve-web", str(RECORDING),
                               "--web-viewer-port", str(web), "--port", str(grpc_port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2)
                break
            except OSError:
                assert time.monotonic() < deadline, "rerun's web viewer did not start"
                time.sleep(0.5)
        shot = tmp_path / "live_view.png"
        url = f"http://localhost:{web}/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A{grpc_port}%2Fproxy&renderer=webgl"
        subprocess.run([CHROMIUM, "--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                        "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                        "--window-size=1400,900", "--run-all-compositor-stages-before-draw",
                        "--virtual-time-budget=90000", f"--screenshot={shot}", url],
                       capture_output=True, timeout=240, check=True, cwd=tmp_path)
    finally:
        server.terminate()
        server.wait(30)
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[:2] == (900, 1400)
    pixels = image[:, :, ::-1].reshape(-1, 3).astype(int)
    assert len(np.unique(pixels, axis=0)) > 200  # not a blank page
    shown = {name for name, rgb in _palette().items()
             if (np.abs(pixels - np.array(rgb)).max(axis=1) <= 8).sum() > 2000}
    assert len(shown) >= 3, shown  # the labelled frame, in the model's material colours
