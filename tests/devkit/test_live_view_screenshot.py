"""The live view in rerun's web viewer, headless: Chromium (Debian package `chromium`, software
rendering) opens the viewer serving docs/images/redwood_livingroom_map.rrd (a `matmap map
--rerun` run), screenshots go over the DevTools protocol (websocket-client), and the screenshot
must show the drawn run (the labelled frame over the photo), not a blank or loading page. Skips without
chromium, rerun-sdk or websocket-client."""
from __future__ import annotations

import os
import shutil
import signal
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


RECORDING = Path(__file__).resolve().parents[2] / "docs" / "images" / "redwood_livingroom_map.rrd"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.slow  # 20-180 s: the viewer's wasm compiles and draws under software rendering
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium (Debian: apt-get install chromium)")
def test_web_viewer_screenshot_shows_the_labelled_frame(tmp_path):
    web, grpc_port = _free_port(), _free_port()
    server = subprocess.Popen([sys.executable, "-m", "rerun", "--serve-web", str(RECORDING),
                               "--web-viewer-port", str(web), "--port", str(grpc_port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)  # `python -m rerun` runs the viewer binary as a child
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=2)
                break
            except OSError:
                assert time.monotonic() < deadline, "rerun's web viewer did not start"
                time.sleep(0.5)
        url = f"http://localhost:{web}/?url=rerun%2Bhttp%3A%2F%2Flocalhost%3A{grpc_port}%2Fproxy&renderer=webgl"
        shot, attempt = _screenshot_when_drawn(url, tmp_path)
    finally:
        os.killpg(server.pid, signal.SIGTERM)  # the wrapper and the rerun binary it started
        server.wait(30)
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[1] == 1400 and image.shape[0] >= 600  # the window, less its frame
    pixels = image[:, :, ::-1].reshape(-1, 3).astype(int)
    # the loading page and the empty viewer have < 300 colours; the drawn run (the labelled
    # camera frame over the photo, the camera frustum) thousands
    assert _colours(shot) > 1000, attempt
    # the image pane (right of centre) shows the frame's labels (alone, or over the photo once
    # that is decoded), not the viewer's flat background
    pane = image[150:480, 660:1090].reshape(-1, 3).astype(int)
    _, counts = np.unique(pane, axis=0, return_counts=True)
    assert len(counts) >= 5 and counts.max() < 0.8 * len(pane) and pane.std() > 20


def _colours(shot: Path) -> int:
    image = cv2.imread(str(shot))
    return 0 if image is None else len(np.unique(image.reshape(-1, 3), axis=0))


def _screenshot_when_drawn(url: str, tmp_path: Path, timeout_s: float = 180.0) -> tuple[Path, int]:
    """Open `url` in headless Chromium and screenshot it over the DevTools protocol every 3 s
    (real time: the viewer's wasm compiles and the recording streams at their own pace) until
    the labelled frame is drawn or `timeout_s` passes; returns the last screenshot."""
    import base64
    import json

    websocket = pytest.importorskip("websocket", reason="websocket-client not installed (dev extra)")
    port = _free_port()
    browser = subprocess.Popen([CHROMIUM, "--headless=new", "--no-sandbox", "--disable-dev-shm-usage",
                                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                                "--window-size=1400,900", f"--remote-debugging-port={port}",
                                f"--user-data-dir={tmp_path / 'chromium'}", url],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                pages = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2).read())
                page = next(p for p in pages if p.get("type") == "page")
                break
            except (OSError, StopIteration, ValueError):
                assert time.monotonic() < deadline, "chromium's DevTools endpoint did not come up"
                time.sleep(0.5)
        ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=30, suppress_origin=True)
        try:
            attempt = 0
            while True:
                attempt += 1
                time.sleep(3)
                ws.send(json.dumps({"id": attempt, "method": "Page.captureScreenshot", "params": {"format": "png"}}))
                while True:
                    reply = json.loads(ws.recv())
                    if reply.get("id") == attempt:
                        break
                shot = tmp_path / "live_view.png"
                shot.write_bytes(base64.b64decode(reply["result"]["data"]))
                if _colours(shot) > 1000 or time.monotonic() > deadline:
                    return shot, attempt
        finally:
            ws.close()
    finally:
        os.killpg(browser.pid, signal.SIGTERM)
        browser.wait(30)
