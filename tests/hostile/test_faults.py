"""Faults around `matmap serve` as a real process: SIGKILL in the middle of a save, a file-size
limit that makes every snapshot fail (a full disk, RLIMIT_FSIZE), a shutdown manifest that
cannot be written, SIGTERM in the middle of a stream. Each time: no torn snapshot, no accepted
frame lost or fused twice, and a shutdown that cannot save exits non-zero and says why."""
from __future__ import annotations

import json
import os
import resource
import signal
import threading
import time

import grpc
import pytest

from seam_helpers import INTRINSICS, ServeProcess, build_model_dir, info, make_settings, start_server, \
    translation, voxels, wall_frame

from matmap.client import MatmapClient


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return build_model_dir(tmp_path_factory.mktemp("tiny_model"))


def fresh_server(model_dir, folder):
    srv, port = start_server(make_settings(model_dir, folder))
    assert srv.wait_ready(120), srv.state.load_error
    return srv, MatmapClient(f"127.0.0.1:{port}", timeout_s=30)


# A patch run inside the server process before `matmap serve`: once <folder>/../hang-saves
# exists, every map file written is cut in half and the write then blocks (the process is
# killed while it waits), so the kill lands in the middle of a save.
HANG_PATCH = """
import os, time
from pathlib import Path
from matmap.service import snapshots
_write = snapshots._write_file
def _write_file(tmp, data):
    trigger = Path(tmp).parent.parent / "hang-saves"
    if trigger.exists() and ".map." in Path(tmp).name:
        with open(tmp, "wb") as handle:
            handle.write(data[: len(data) // 2])
            handle.flush()
        (trigger.parent / "save-is-hanging").touch()
        time.sleep(3600)
    return _write(tmp, data)
snapshots._write_file = _write_file
"""


def test_sigkill_during_a_save_leaves_the_previous_snapshot_whole(model_dir, tmp_path):
    folder = tmp_path / "snapshots"
    server = ServeProcess(model_dir, folder, patch=HANG_PATCH)
    try:
        server.wait_ready()
        with MatmapClient(server.target, timeout_s=60) as client:
            sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
            rgb, depth = wall_frame(2)
            client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
            first = client.save_session(sid)
            client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
            (tmp_path / "hang-saves").touch()
            errors = []
            saver = threading.Thread(target=lambda: errors.append(_call(lambda: client.save_session(sid))))
            saver.start()
            deadline = time.monotonic() + 60
            while not (tmp_path / "save-is-hanging").exists():
                assert time.monotonic() < deadline and server.proc.poll() is None, server.lines[-5:]
                time.sleep(0.05)
            server.proc.send_signal(signal.SIGKILL)
            assert server.proc.wait(30) == -signal.SIGKILL
            saver.join(30)
            assert errors and errors[0] == grpc.StatusCode.UNAVAILABLE
    finally:
        server.kill()
    leftovers = list(folder.glob(".*.tmp"))
    assert leftovers, "the killed save should have left its temporary file"
    maps = sorted(p.name for p in folder.glob("*.map"))
    assert maps == [f"{first.snapshot_id}.map"]  # the torn map never took a real name
    hour_ago = time.time() - 3600
    for path in leftovers:  # the crash happened "a while ago": start-up removes its leftovers
        os.utime(path, (hour_ago, hour_ago))
    srv, client = fresh_server(model_dir, folder)
    try:
        assert not list(folder.glob(".*.tmp"))
        assert client.resume_session(sid) == sid  # the pointer still names the first, whole snapshot
        assert info(client, sid).stats.frames_integrated == 1
        assert set(voxels(client, sid)["observations"].tolist()) == {1}
    finally:
        client.close()
        srv.stop()


def _call(fn):
    try:
        fn()
        return grpc.StatusCode.OK
    except grpc.RpcError as exc:
        return exc.code()


def _limit_file_size():
    # every regular file this process writes is cut at 2 KiB (EFBIG): a full disk; logs go to a pipe
    resource.setrlimit(resource.RLIMIT_FSIZE, (2048, 2048))


def test_a_full_disk_refuses_saves_clearly_and_a_sigterm_that_cannot_save_exits_non_zero(model_dir, tmp_path):
    folder = tmp_path / "snapshots"
    server = ServeProcess(model_dir, folder, preexec=_limit_file_size)
    try:
        server.wait_ready()
        with MatmapClient(server.target, timeout_s=60) as client:
            sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
            rgb, depth = wall_frame(2)
            client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
            with pytest.raises(grpc.RpcError) as err:  # was INTERNAL "internal error (OSError)"-like
                client.save_session(sid)
            assert err.value.code() == grpc.StatusCode.UNAVAILABLE
            assert "snapshot storage is full (File too large" in err.value.details()
            assert client.health() == "SERVING" and info(client, sid).stats.frames_integrated == 1
        server.proc.send_signal(signal.SIGTERM)
        code = server.proc.wait(60)
    finally:
        server.kill()
    assert code == 1  # was 0 with the session silently lost
    errors = [e for e in server.lines if e.get("level") == "ERROR"]
    incomplete = [e for e in errors if e.get("msg", "").startswith("shutdown incomplete")]
    assert incomplete and incomplete[0]["lost_sessions"] == [sid]
    assert any(e.get("msg") == "stopped" and e.get("exit_code") == 1 for e in server.lines)
    assert not list(folder.glob("*.map"))  # no torn file under a real name


MANIFEST_PATCH = """
import errno, os
from pathlib import Path
from matmap.service import snapshots
_write = snapshots._write_file
def _write_file(tmp, data):
    if Path(tmp).name.startswith(".shutdown-"):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(tmp))
    return _write(tmp, data)
snapshots._write_file = _write_file
"""


def test_a_manifest_that_cannot_be_written_does_not_kill_the_drain(model_dir, tmp_path):
    folder = tmp_path / "snapshots"
    server = ServeProcess(model_dir, folder, patch=MANIFEST_PATCH)
    try:
        server.wait_ready()
        with MatmapClient(server.target, timeout_s=60) as client:
            sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
            rgb, depth = wall_frame(2)
            client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
        server.proc.send_signal(signal.SIGTERM)
        code = server.proc.wait(60)  # the drain thread died and the process never exited before
    finally:
        server.kill()
    assert code == 1
    assert "shutdown incomplete: the shutdown manifest was not written" in server.messages("ERROR")
    assert not list(folder.glob("shutdown-*.json"))
    srv, client = fresh_server(model_dir, folder)  # the session itself was saved
    try:
        assert client.resume_session(sid) == sid and info(client, sid).stats.frames_integrated == 1
    finally:
        client.close()
        srv.stop()


def test_sigterm_mid_stream_loses_no_accepted_frame_and_a_resend_fuses_the_rest_once(model_dir, tmp_path):
    """The drain grace (1 s) ends a slow stream midway: the frames fused before are in the
    shutdown snapshot with their sequences, so the robot resumes on a new server, resends the
    whole stream, and every frame ends fused exactly once."""
    folder = tmp_path / "snapshots"
    server = ServeProcess(model_dir, folder, drain_grace_s=1.0)
    rgb, depth = wall_frame(5)
    frames = [(rgb, depth, translation(), 1000 + i) for i in range(12)]
    try:
        server.wait_ready()
        with MatmapClient(server.target, timeout_s=60) as client:
            sid = client.create_session(INTRINSICS, voxel_size_m=0.05)

            def slow():
                for i, frame in enumerate(frames):
                    if i == 2:
                        server.proc.send_signal(signal.SIGTERM)
                    yield frame
                    time.sleep(0.3)

            outcome = _call(lambda: client.integrate_frames(sid, slow()))
        code = server.proc.wait(60)
    finally:
        server.kill()
    assert code == 0  # everything that was accepted was saved
    (manifest,) = folder.glob("shutdown-*.json")
    assert [e["session_id"] for e in json.loads(manifest.read_text())["sessions"]] == [sid]
    srv, client = fresh_server(model_dir, folder)
    try:
        assert client.resume_session(sid) == sid
        saved = info(client, sid).stats.frames_integrated
        assert outcome != grpc.StatusCode.OK or saved == len(frames)
        summary = client.integrate_frames(sid, frames)
        assert summary.frames_duplicate == saved and summary.frames_integrated == len(frames) - saved
        assert info(client, sid).stats.frames_integrated == len(frames)
        assert set(voxels(client, sid)["observations"].tolist()) == {len(frames)}
    finally:
        client.close()
        srv.stop()
