"""A matmap server for the client suite: MATMAP_CLIENT_TEST_SERVER=host:port uses a running one,
else one is started with MATMAP_SERVER_PYTHON (default: this interpreter) and the repository's
default model at a small working size. Imports only the client's dependencies."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from typing import Iterator

import numpy as np
import pytest

from client_helpers import HEIGHT, MODEL_DIR, WIDTH

from matmap.client import MatmapClient

def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="session")
def address(tmp_path_factory) -> Iterator[str]:
    given = os.environ.get("MATMAP_CLIENT_TEST_SERVER")
    if given:
        yield given
        return
    port = _free_port()
    log = tmp_path_factory.mktemp("server") / "serve.log"
    python = os.environ.get("MATMAP_SERVER_PYTHON", sys.executable)
    cmd = [python, "-m", "matmap.service.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
           "--metrics-port", "0", "--model-dir", str(MODEL_DIR),
           "--snapshot-dir", str(tmp_path_factory.mktemp("snapshots")),
           "--working-width", str(WIDTH), "--working-height", str(HEIGHT), "--intra-op-threads", "1",
           "--drain-grace-s", "1", "--drain-notice-s", "0", "--log-text"]
    with log.open("w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
    target = f"127.0.0.1:{port}"
    try:
        with MatmapClient(target) as client:
            try:
                client.wait_ready(240)
            except TimeoutError:
                pytest.fail(f"server not ready (exit {proc.poll()}):\n{log.read_text()[-3000:]}")
        yield target
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()


@pytest.fixture()
def client(address) -> Iterator[MatmapClient]:
    with MatmapClient(address, timeout_s=60) as c:
        yield c


@pytest.fixture(scope="session")
def rgb() -> np.ndarray:
    rng = np.random.default_rng(0)
    return rng.integers(0, 255, (HEIGHT, WIDTH, 3), dtype=np.uint8)


@pytest.fixture(scope="session")
def wall_depth_mm() -> np.ndarray:
    """A flat wall 1 m in front of the camera (uint16 millimetres)."""
    return np.full((HEIGHT, WIDTH), 1000, np.uint16)
