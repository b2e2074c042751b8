"""`matmap serve` as a real process: SIGTERM drains (in-flight stream finishes), snapshots
every session, exits 0; the snapshot loads into a fresh server."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import pytest

from svc_fixtures import tiny_model_dir  # noqa: F401 (fixtures)
from svc_helpers import INTRINSICS, make_settings, start_server, translation, wall_frame

from matmap.client import MatmapClient

REPO = Path(__file__).resolve().parents[2]


def _start(model_dir: Path, snapshot_dir: Path) -> tuple[subprocess.Popen, int, list[dict]]:
    cmd = [sys.executable, "-m", "matmap.service.cli", "serve", "--host", "127.0.0.1", "--port", "0", "--metrics-port", "0",
           "--model-dir", str(model_dir), "--snapshot-dir", str(snapshot_dir), "--working-width", "64",
           "--working-height", "48", "--drain-grace-s", "20", "--drain-notice-s", "0.2", "--log-json"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("MATMAP_")}
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    lines: list[dict] = []
    port = None
    ready = threading.Event()

    def read():
        nonlocal port
        for line in proc.stderr:
            try:
                entry = json.loads(line)
            except ValueError:
                continue
            lines.append(entry)
            if entry.get("msg") == "listening":
                port = entry["port"]
            if entry.get("msg") == "model ready":
                ready.set()
    threading.Thread(target=read, daemon=True).start()
    if not ready.wait(90):
        proc.kill()
        pytest.fail(f"server did not become ready; log: {lines[-5:]}")
    return proc, port, lines


def test_sigterm_drains_in_flight_work_and_snapshots(tiny_model_dir, tmp_path):
    snapshot_dir = tmp_path / "snapshots"
    proc, port, log_lines = _start(tiny_model_dir, snapshot_dir)
    try:
        with MatmapClient(f"127.0.0.1:{port}") as client:
            sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
            rgb, depth = wall_frame(0)
            client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
            sent = []

            def slow_frames():
                for i in range(6):
                    if i == 1:
                        proc.send_signal(signal.SIGTERM)  # mid-stream
                    sent.append(i)
                    yield rgb, depth, translation()
                    time.sleep(0.25)

            summary = client.integrate_frames(sid, slow_frames(), timeout_s=30)
            assert summary.frames_received == 6 and summary.frames_integrated == 6
            assert proc.wait(30) == 0
            with pytest.raises(grpc.RpcError):
                client.list_sessions()
    finally:
        if proc.poll() is None:
            proc.kill()
    messages = [entry.get("msg") for entry in log_lines]
    assert "draining" in messages and "stopped" in messages
    manifests = list(snapshot_dir.glob("shutdown-*.json"))
    assert len(manifests) == 1
    entries = json.loads(manifests[0].read_text())["sessions"]
    assert [e["session_id"] for e in entries] == [sid]

    # A fresh server restores the snapshot with all 7 frames.
    settings = make_settings(tiny_model_dir, snapshot_dir)
    server, new_port = start_server(settings)
    try:
        assert server.wait_ready(30)
        with MatmapClient(f"127.0.0.1:{new_port}") as client:
            restored = client.load_session(entries[0]["snapshot_id"])
            info = client.list_sessions()[0]
            assert info.session_id == restored and info.stats.frames_integrated == 7
            voxels = client.query_sphere(restored, [0, 0, 1], 0.1, return_voxels=True).voxels
            assert voxels and all(v.observations == 7 for v in voxels)
            client.close_session(restored)
            # The robot knows only its session id: it resumes under that id on the new pod.
            assert client.resume_session(sid) == sid
            info = client.list_sessions()[0]
            assert info.session_id == sid and info.stats.frames_integrated == 7
            with pytest.raises(grpc.RpcError) as missing:
                client.resume_session("0" * 32)
            assert missing.value.code() == grpc.StatusCode.NOT_FOUND
    finally:
        server.stop()
