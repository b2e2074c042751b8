"""Snapshots are untrusted input: pointers may only name snapshot ids, files are size-checked
before they are read, every metadata and header field is checked against the data and the
server's limits (FAILED_PRECONDITION naming the problem), crash leftovers are removed at
start-up, and a read-only or full snapshot folder is a clear FAILED_PRECONDITION /
UNAVAILABLE that leaves the session open and unchanged."""
from __future__ import annotations

import errno
import hashlib
import json
import os
import resource
import struct
import time

import grpc
import numpy as np
import pytest

from seam_helpers import INTRINSICS, build_model_dir, info, internal_failures, make_settings, start_server, \
    translation, voxels, wall_frame

from matmap.mapper import persistence
from matmap.service import snapshots
from matmap.client import MatmapClient


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    return build_model_dir(tmp_path_factory.mktemp("tiny_model"))


@pytest.fixture(scope="module")
def server(model_dir, tmp_path_factory):
    srv, port = start_server(make_settings(model_dir, tmp_path_factory.mktemp("work") / "snapshots"))
    assert srv.wait_ready(120), srv.state.load_error
    yield srv, port
    srv.stop()


@pytest.fixture()
def client(server):
    with MatmapClient(f"127.0.0.1:{server[1]}", timeout_s=30) as c:
        yield c


@pytest.fixture()
def folder(server):
    return server[0].state.sessions.snapshot_dir


def saved_session(client, frames: int = 1) -> tuple[str, str]:
    """(session id, snapshot id) of a closed, saved session with `frames` wall frames."""
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    rgb, depth = wall_frame(2)
    for _ in range(frames):
        client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
    return sid, client.close_session(sid, save=True)


def pointer_of(folder, sid):
    (path,) = folder.glob(f"latest/**/{sid}.json")
    return path


def refused(client, call, text: str, code=grpc.StatusCode.FAILED_PRECONDITION) -> str:
    sessions_before = {s.session_id for s in client.list_sessions()}
    with pytest.raises(grpc.RpcError) as err:
        call()
    assert err.value.code() == code, err.value.details()
    assert text in err.value.details(), err.value.details()
    assert {s.session_id for s in client.list_sessions()} == sessions_before  # nothing half-loaded
    assert client.health() == "SERVING"
    return err.value.details()


# ---------------------------------------------------------------------------------- pointers
def test_a_pointer_cannot_lead_outside_the_snapshot_folder(server, client, folder):
    victim_sid, victim_snapshot = saved_session(client)
    sid, _ = saved_session(client)
    outside = folder.parent / "outside"
    outside.mkdir(exist_ok=True)
    # a complete, valid snapshot of this very owner and session, planted outside the folder
    meta = json.loads((folder / f"{victim_snapshot}.json").read_text())
    meta["session_id"] = sid
    (outside / "evil.json").write_text(json.dumps(meta))
    (outside / "evil.map").write_bytes((folder / f"{victim_snapshot}.map").read_bytes())
    pointer_of(folder, sid).write_text(json.dumps({"snapshot_id": "../outside/evil"}))
    refused(client, lambda: client.resume_session(sid), "not a snapshot id")  # it loaded evil.map before
    assert internal_failures(server[0]) == 0


def test_a_symlinked_pointer_is_refused(client, folder, tmp_path):
    sid, snapshot = saved_session(client)
    target = tmp_path / "pointer.json"
    target.write_text(json.dumps({"snapshot_id": snapshot}))
    pointer = pointer_of(folder, sid)
    pointer.unlink()
    os.symlink(target, pointer)
    refused(client, lambda: client.resume_session(sid), "symbolic link")


def test_a_pointer_to_another_sessions_snapshot_is_refused(client, folder):
    sid, _ = saved_session(client)
    _, other_snapshot = saved_session(client)
    pointer_of(folder, sid).write_text(json.dumps({"snapshot_id": other_snapshot}))
    refused(client, lambda: client.resume_session(sid), "of another session")


@pytest.mark.parametrize("content,text", [
    (b"{not json", "not JSON"),
    (b"[1, 2]", "not a snapshot id"),
    (b"x" * 5000, "over the 4096-byte limit; not read"),
    (b"[" * 4000, "not JSON"),   # nested past Python's stack: was a RecursionError (INTERNAL)
])
def test_malformed_pointers_are_failed_precondition(client, folder, content, text):
    sid, _ = saved_session(client)
    pointer_of(folder, sid).write_bytes(content)
    refused(client, lambda: client.resume_session(sid), text)


# ---------------------------------------------------------------------------------- metadata
def _edit_meta(folder, snapshot, edit) -> None:
    path = folder / f"{snapshot}.json"
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))


@pytest.mark.parametrize("edit,text", [
    (lambda m: m.update(owner=7), "metadata field owner must be a string"),
    (lambda m: m.update(bytes="many"), "metadata field bytes must be an integer"),
    (lambda m: m.update(sha256="abc"), "metadata field sha256"),
    (lambda m: m.update(classes="wood"), "metadata field classes"),
    (lambda m: m.update(last_pose=[2.0] * 16), "last_pose"),
    (lambda m: m.update(session_id="../x"), "metadata field session_id"),
    (lambda m: m["config"].update(voxelSizeM=5.0), "not valid on this server: config.voxel_size_m"),
    (lambda m: m["config"].update(maxVoxels="999999999999"), "not valid on this server: config.max_voxels"),
    (lambda m: m["config"].update(intrinsics={"width": 80, "height": 60, "fx": 1e-300, "fy": 70, "cx": 40,
                                              "cy": 30}), "config.intrinsics.fx"),
    (lambda m: m.update(config={"voxelSizeM": "thick"}), "not a SessionConfig"),
    (lambda m: m.update(ledger={"frames": "lots"}), "frame ledger"),
    (lambda m: m.update(ledger={"frames": [[1, "a", "!!"]]}), "undecodable response"),
])
def test_every_metadata_field_is_checked(server, client, folder, edit, text):
    _, snapshot = saved_session(client)
    _edit_meta(folder, snapshot, edit)
    refused(client, lambda: client.load_session(snapshot), text)
    assert internal_failures(server[0]) == 0


def _rewrite_map(folder, snapshot, edit_header=None, edit_payload=None) -> None:
    """Edit the map file's header/payload with a valid checksum, and record its new size and
    SHA-256 in the metadata: an attacker who writes files can do both."""
    path = folder / f"{snapshot}.map"
    data = path.read_bytes()
    start = len(persistence.MAGIC) + 8
    version, hdr_len = struct.unpack_from("<II", data, len(persistence.MAGIC))
    header = json.loads(data[start:start + hdr_len])
    payload = bytearray(data[start + hdr_len:-32])
    if edit_header:
        edit_header(header)
    if edit_payload:
        edit_payload(header, payload)
    hdr = json.dumps(header).encode()
    body = persistence.MAGIC + struct.pack("<II", version, len(hdr)) + hdr + bytes(payload)
    data = body + hashlib.sha256(body).digest()
    path.write_bytes(data)
    _edit_meta(folder, snapshot, lambda m: m.update(bytes=len(data), sha256=hashlib.sha256(data).hexdigest()))


def _swap_first_two_keys(header, payload):
    spec = next(s for s in header["arrays"] if s["name"] == "yz")
    pair = np.frombuffer(payload, np.uint32, count=2, offset=spec["offset"]).copy()
    payload[spec["offset"]:spec["offset"] + 8] = pair[::-1].tobytes()


@pytest.mark.parametrize("header_edit,payload_edit,text", [
    (lambda h: h.update(voxel_size_m=0.1), None, "voxel_size_m = 0.1, its metadata 0.05"),
    (lambda h: h.update(max_voxels=10 ** 12), None, "max_voxels = 1000000000000"),
    (lambda h: h.update(class_names=["a", "b"]), None, "arrays have inconsistent shapes"),
    (None, _swap_first_two_keys, "not strictly increasing"),
    (lambda h: next(s for s in h["arrays"] if s["name"] == "count").update(nbytes=10 ** 9), None, "nbytes/offset"),
])
def test_map_headers_are_checked_against_the_data_and_the_metadata(server, client, folder, header_edit,
                                                                   payload_edit, text):
    _, snapshot = saved_session(client, frames=2)
    _rewrite_map(folder, snapshot, header_edit, payload_edit)
    refused(client, lambda: client.load_session(snapshot), text)
    assert internal_failures(server[0]) == 0


def test_a_huge_map_file_is_refused_before_it_is_read(server, client, folder, monkeypatch):
    _, snapshot = saved_session(client)
    path = folder / f"{snapshot}.map"
    with path.open("r+b") as handle:  # sparse: 1.5 GiB of apparent size, almost no disk
        handle.truncate(3 << 29)
    peak_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # the metadata still claims the old size: the fstat of the opened file decides
    refused(client, lambda: client.load_session(snapshot), "over the 268435456-byte limit; not read")
    _edit_meta(folder, snapshot, lambda m: m.update(bytes=3 << 29))
    refused(client, lambda: client.load_session(snapshot), "over max_snapshot_bytes=268435456")
    grown_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - peak_before
    assert grown_kib < 200 * 1024, f"peak RSS grew by {grown_kib} KiB: the file was read"
    # a lower configured limit refuses an ordinary snapshot the same way
    _, small = saved_session(client)
    monkeypatch.setattr(server[0].state.sessions, "snapshot_limits",
                        snapshots.SnapshotLimits(max_bytes=1024, max_voxels=2_000_000))
    refused(client, lambda: client.load_session(small), "over max_snapshot_bytes=1024")


def test_a_sound_snapshot_still_loads_whole(client):
    sid, snapshot = saved_session(client, frames=3)
    restored = client.load_session(snapshot)
    assert info(client, restored).stats.frames_integrated == 3
    assert set(voxels(client, restored)["observations"].tolist()) == {3}
    client.close_session(restored)


# ---------------------------------------------------------------------------------- leftovers
def test_temp_files_of_a_crash_are_removed_at_start_up(model_dir, tmp_path):
    folder = tmp_path / "snapshots"
    (folder / "latest" / "x").mkdir(parents=True)
    old = [folder / ".abc.map.1234abcd.tmp", folder / "latest" / "x" / ".def.json.99887766.tmp"]
    fresh = folder / ".ghi.map.55aa55aa.tmp"   # may be another replica's save in progress
    keep = folder / "0123456789abcdef0123456789abcdef.map"
    for path in old + [fresh, keep]:
        path.write_bytes(b"partial")
    hour_ago = time.time() - 3600
    for path in old + [keep]:
        os.utime(path, (hour_ago, hour_ago))
    srv, _ = start_server(make_settings(model_dir, folder))
    try:
        assert not any(p.exists() for p in old)
        assert fresh.exists() and keep.exists()
    finally:
        srv.stop()


# ---------------------------------------------------------------------------------- storage faults
def _failing_write(code: int):
    def write(tmp, data):
        raise OSError(code, os.strerror(code), str(tmp))
    return write


@pytest.mark.parametrize("code,status,text", [
    (errno.EROFS, grpc.StatusCode.FAILED_PRECONDITION, "snapshot storage is not writable (Read-only file system"),
    (errno.EACCES, grpc.StatusCode.FAILED_PRECONDITION, "snapshot storage is not writable (Permission denied"),
    (errno.ENOSPC, grpc.StatusCode.UNAVAILABLE, "snapshot storage is full (No space left on device"),
    (errno.EIO, grpc.StatusCode.UNAVAILABLE, "snapshot storage failed (Input/output error"),
])
def test_a_read_only_or_full_folder_is_a_clear_status_and_the_session_stays(server, client, monkeypatch, code,
                                                                            status, text):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    rgb, depth = wall_frame(2)
    client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
    before = voxels(client, sid)
    monkeypatch.setattr(snapshots, "_write_file", _failing_write(code))
    for call in (lambda: client.save_session(sid), lambda: client.close_session(sid, save=True)):
        with pytest.raises(grpc.RpcError) as err:  # was INTERNAL "cannot write snapshot ..."
            call()
        assert err.value.code() == status and text in err.value.details()
        assert "the session is unchanged and still open" in err.value.details()
    monkeypatch.undo()
    after = voxels(client, sid)  # still open, nothing lost
    for key in before:
        np.testing.assert_array_equal(after[key], before[key], err_msg=key)
    assert client.integrate_frame(sid, rgb, depth, camera_to_world=translation()).integrated
    assert client.save_session(sid).snapshot_id  # the folder works again: so does the session
    assert client.health() == "SERVING" and internal_failures(server[0]) == 0
    client.close_session(sid)


def test_an_idle_session_whose_snapshot_fails_is_kept_not_dropped(server, client, monkeypatch):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    rgb, depth = wall_frame(2)
    client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
    sessions = server[0].state.sessions
    monkeypatch.setattr(snapshots, "_write_file", _failing_write(errno.ENOSPC))
    far_future = time.time_ns() + int(10 * sessions.session_ttl_s * 1e9)
    assert sid not in sessions.evict_idle(now_ns=far_future)  # was evicted (map lost) with only a log line
    monkeypatch.undo()
    assert info(client, sid).stats.frames_integrated == 1
    client.close_session(sid)
