"""service.readiness: /readyz follows the server's state (the HAProxy health check reads it)."""
from __future__ import annotations

import threading
import urllib.error
import urllib.request

from matmap.devkit.fleet import free_port
from matmap.service import readiness


class State:
    def __init__(self) -> None:
        self.ready = threading.Event()
        self.draining = False


def get(port: int, path: str) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def test_readyz_is_503_while_loading_200_when_ready_503_while_draining():
    state = State()
    port = free_port()
    server = readiness.serve("127.0.0.1", port, state)
    try:
        assert get(port, "/readyz") == (503, b"loading\n")
        assert get(port, "/livez") == (200, b"alive\n")
        state.ready.set()
        assert get(port, "/readyz") == (200, b"ready\n")
        state.draining = True
        assert get(port, "/readyz") == (503, b"draining\n")
        assert get(port, "/metrics")[0] == 404
    finally:
        readiness.stop(server)


def test_off_without_a_port():
    assert readiness.serve("127.0.0.1", 0, State()) is None
