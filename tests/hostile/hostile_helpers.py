"""Helpers of the hostile-client suite: servers of the service tests (tiny model, loopback,
port 0), idle streams, polling for server-side state, and a `matmap serve` subprocess whose
peak RSS can be read (VmHWM after /proc/<pid>/clear_refs).

The service-test helpers (tests/service/svc_*.py) are reused, not copied: their folder goes on
sys.path here (plain modules, see tests/service/svc_fixtures.py on why not conftest files).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import grpc
import pytest

SERVICE_TESTS = Path(__file__).resolve().parents[1] / "service"
if str(SERVICE_TESTS) not in sys.path:
    sys.path.insert(0, str(SERVICE_TESTS))

from svc_helpers import INTRINSICS, make_settings, start_server, translation, wall_frame  # noqa: E402,F401
from svc_tiny_model import build_model_dir, palette_image  # noqa: E402,F401

from matmap.v1 import mapping_pb2, segmentation_pb2  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def wait_for(condition: Callable[[], bool], what: str, timeout_s: float = 30.0) -> None:
    """Poll until the server-side condition holds (state, not timing, is what tests assert)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.02)


def status_of(call: Callable[[], object]) -> tuple[grpc.StatusCode, str]:
    """(code, details) of a call: OK and '' when it succeeds."""
    try:
        call()
    except grpc.RpcError as exc:
        return exc.code(), exc.details() or ""
    return grpc.StatusCode.OK, ""


class IdleStreams:
    """Streams that open and send nothing (or a few messages, then nothing) until closed."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.outcomes: list[tuple[grpc.StatusCode, str]] = []
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()

    def _requests(self, first: list):
        yield from first
        self.release.wait()

    def open(self, method, count: int, first: list | None = None, **kw) -> None:
        """Open `count` streams with `method(requests, **kw)` (idle_integrate_frames / idle_stream_segment)."""
        def run():
            outcome = status_of(lambda: method(self._requests(list(first or [])), **kw))
            with self._lock:
                self.outcomes.append(outcome)
        for _ in range(count):
            thread = threading.Thread(target=run, daemon=True)
            thread.start()
            self._threads.append(thread)

    def ended(self) -> int:
        with self._lock:
            return len(self.outcomes)

    def close(self) -> None:
        self.release.set()
        for thread in self._threads:
            thread.join(30)


def idle_integrate_frames(client) -> Callable:
    return lambda requests, **kw: client.mapping.IntegrateFrames(requests, **kw)


def idle_stream_segment(client) -> Callable:
    return lambda requests, **kw: list(client.segmentation.StreamSegment(requests, **kw))


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory) -> Path:
    return build_model_dir(tmp_path_factory.mktemp("tiny_model"))


@pytest.fixture()
def server_factory(tiny_model_dir, tmp_path):
    """make(**settings) -> (server, port): started, ready servers on loopback port 0 (stopped after)."""
    started = []

    def make(engine_factory=None, wait=True, **overrides):
        settings = make_settings(overrides.pop("model_dir", tiny_model_dir), tmp_path / f"snap{len(started)}",
                                 **overrides)
        server, port = start_server(settings, engine_factory=engine_factory)
        started.append(server)
        if wait:
            assert server.wait_ready(60), server.state.load_error
        return server, port

    yield make
    for server in started:
        if not server.stopped.is_set():
            server.stop()


def health(port: int, service: str = "") -> str:
    """grpc.health.v1 Check on a fresh channel (what a probe does)."""
    from grpc_health.v1 import health_pb2, health_pb2_grpc
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        response = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=service), timeout=10)
    return health_pb2.HealthCheckResponse.ServingStatus.Name(response.status)


class ServerProcess:
    """`matmap serve` in a subprocess (JSON logs parsed), for measurements of its own memory."""

    def __init__(self, model_dir: Path, snapshot_dir: Path, env: dict[str, str] | None = None,
                 args: list[str] | None = None) -> None:
        cmd = [sys.executable, "-m", "matmap.service.cli", "serve", "--host", "127.0.0.1", "--port", "0",
               "--metrics-port", "0", "--model-dir", str(model_dir), "--snapshot-dir", str(snapshot_dir),
               "--drain-grace-s", "2", "--drain-notice-s", "0", "--log-json", *(args or [])]
        base = {k: v for k, v in os.environ.items() if not k.startswith("MATMAP_")}
        self.proc = subprocess.Popen(cmd, cwd=REPO, env={**base, **(env or {})}, stderr=subprocess.PIPE,
                                     stdout=subprocess.DEVNULL, text=True)
        self.lines: list[dict] = []
        self.port: int | None = None
        self._ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()
        if not self._ready.wait(180):
            self.stop()
            pytest.fail(f"server did not become ready; log: {self.lines[-5:]}")

    def _read(self) -> None:
        for line in self.proc.stderr:
            try:
                entry = json.loads(line)
            except ValueError:
                continue
            self.lines.append(entry)
            if entry.get("msg") == "listening":
                self.port = entry["port"]
            if entry.get("msg") in ("model ready", "model load failed"):
                self._ready.set()

    def status(self) -> dict[str, int]:
        """VmRSS and VmHWM of the server process, bytes."""
        out = {}
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith(("VmRSS:", "VmHWM:")):
                out[line.split(":")[0]] = int(line.split()[1]) * 1024
        return out

    def reset_peak(self) -> None:
        """VmHWM := the current RSS (Linux >= 4.0; our own child process)."""
        Path(f"/proc/{self.proc.pid}/clear_refs").write_text("5")

    def peak_increase(self, call: Callable[[], object]) -> tuple[int, object]:
        """(peak RSS during the call minus RSS before it, the call's outcome): the peak is reset
        first (writing 5 to /proc/<pid>/clear_refs resets VmHWM to the current RSS)."""
        before = self.status()["VmRSS"]
        self.reset_peak()
        outcome = status_of(call)
        return self.status()["VmHWM"] - before, outcome

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)


def segment_request(width: int, height: int, working: tuple[int, int] | None = None):
    from matmap.client import MatmapClient
    return MatmapClient.segment_request(palette_image(0, height, width), working_size=working)


__all__ = ["INTRINSICS", "IdleStreams", "health", "server_factory", "tiny_model_dir", "ServerProcess", "build_model_dir", "idle_integrate_frames",
           "idle_stream_segment", "make_settings", "mapping_pb2", "palette_image", "segment_request",
           "segmentation_pb2", "start_server", "status_of", "translation", "wait_for", "wall_frame"]
