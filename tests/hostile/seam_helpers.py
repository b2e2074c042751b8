"""Helpers of the error-seam / idempotency / snapshot / fault tests (issue 13 part B).

A plain module (not a conftest: tests/test_no_torch.py imports the root conftest by name).
It reuses the service tests' tiny model and server helpers from tests/service.
"""
from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

SERVICE_TESTS = Path(__file__).resolve().parents[1] / "service"
if str(SERVICE_TESTS) not in sys.path:
    sys.path.insert(0, str(SERVICE_TESTS))

from svc_helpers import INTRINSICS, make_settings, start_server, translation, wall_frame  # noqa: E402,F401
from svc_tiny_model import build_model_dir  # noqa: E402,F401

REPO = Path(__file__).resolve().parents[2]


def internal_failures(server) -> float:
    """How many calls this server answered with INTERNAL (must stay 0: INTERNAL = a bug)."""
    total = 0.0
    for metric in server.metrics.registry.collect():
        for sample in metric.samples:
            if sample.name == "matmap_request_failures_total" and sample.labels.get("code") == "INTERNAL":
                total += sample.value
    return total


def voxels(client, sid) -> dict:
    """The session's voxels (VOXELS_NPZ export) as numpy arrays."""
    data = np.load(io.BytesIO(client.export_map(sid, "voxels_npz")))
    return {key: data[key].copy() for key in data.files}


def info(client, sid):
    return next(s for s in client.list_sessions() if s.session_id == sid)


class ServeProcess:
    """`matmap serve` in a subprocess (its own log lines parsed), optionally with Python code
    run first (a fault-injection patch) and resource limits (preexec)."""

    def __init__(self, model_dir: Path, snapshot_dir: Path, *, patch: str = "", preexec=None,
                 extra_args: tuple[str, ...] = (), drain_grace_s: float = 20.0) -> None:
        args = ["serve", "--host", "127.0.0.1", "--port", "0", "--metrics-port", "0", "--model-dir", str(model_dir),
                "--snapshot-dir", str(snapshot_dir), "--working-width", "64", "--working-height", "48",
                "--drain-grace-s", str(drain_grace_s), "--drain-notice-s", "0.1", "--log-json", *extra_args]
        code = f"{patch}\nimport sys\nfrom matmap.service.cli import app\nsys.argv = ['matmap', *{args!r}]\napp()\n"
        env = {k: v for k, v in os.environ.items() if not k.startswith("MATMAP_")}
        self.proc = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, env=env, stderr=subprocess.PIPE,
                                     stdout=subprocess.DEVNULL, text=True, preexec_fn=preexec)
        self.lines: list[dict] = []
        self.port = None
        self._ready = threading.Event()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            try:
                entry = json.loads(line)
            except ValueError:
                continue
            self.lines.append(entry)
            if entry.get("msg") == "listening":
                self.port = entry["port"]
            if entry.get("msg") == "model ready":
                self._ready.set()

    def wait_ready(self, timeout_s: float = 120) -> None:
        if not self._ready.wait(timeout_s):
            self.kill()
            raise AssertionError(f"server not ready; log: {self.lines[-5:]}")

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"

    def messages(self, level: str | None = None) -> list[str]:
        return [e.get("msg", "") for e in self.lines if level is None or e.get("level") == level]

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)
