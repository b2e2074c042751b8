"""Lease and fencing rules (service.lease, service.handoff) by value: who may claim, who may
write, which snapshot is the newest; then the same rules through two in-process replicas
that share one snapshot folder (handoff on a miss, a stale owner refused)."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import grpc
import pytest

SERVICE_TESTS = Path(__file__).resolve().parents[1] / "service"
if str(SERVICE_TESTS) not in sys.path:
    sys.path.insert(0, str(SERVICE_TESTS))

from svc_fixtures import tiny_model_dir  # noqa: E402,F401 (fixture)
from svc_helpers import INTRINSICS, make_settings, start_server, translation, wall_frame  # noqa: E402

from matmap.service import lease as leases  # noqa: E402
from matmap.service.auth import ANONYMOUS  # noqa: E402
from matmap.client import MatmapClient  # noqa: E402
from matmap.service.lease import LeaseRecord, LeaseStore  # noqa: E402

NOW = 1_000_000_000_000


def rec(epoch: int, holder: str = "a", expires: int = NOW + 10, **kw) -> LeaseRecord:
    return LeaseRecord(epoch, holder, expires, **kw)


# ------------------------------------------------------------------------------ pure rules
@pytest.mark.parametrize("top,me,expected", [
    (None, "b", True),                                  # never leased
    (rec(3, expires=NOW + 1), "b", False),              # live holder: ask it to hand over
    (rec(3, expires=NOW - 1), "b", True),               # expired: its holder stopped earlier
    (rec(3, expires=NOW + 1, released=True), "b", True),  # handed over / drained / evicted
    (rec(3, holder="b", expires=NOW + 1), "b", True),   # my own record (I dropped a lapsed copy)
    (rec(3, expires=NOW), "b", False),                  # expiry is exclusive: at the instant it still holds
])
def test_who_may_claim(top, me, expected):
    assert leases.claimable(top, NOW, me) is expected


@pytest.mark.parametrize("mine,highest,expected", [(4, 4, True), (4, 5, False), (1, 9, False)])
def test_only_the_highest_epoch_writes(mine, highest, expected):
    assert leases.may_write(mine, highest) is expected


def test_the_holder_stops_a_quarter_ttl_before_others_may_claim():
    assert leases.valid_for_s(10.0) == 7.5
    assert leases.valid_for_s(4.0) == 3.0


def test_newest_snapshot_is_that_of_the_highest_epoch_naming_one():
    a, b = "a" * 32, "b" * 32
    assert leases.latest_snapshot([rec(1, snapshot_id=a), rec(2, snapshot_id=b)]) == b
    assert leases.latest_snapshot([rec(2, snapshot_id=b), rec(1, snapshot_id=a)]) == b   # order-free
    assert leases.latest_snapshot([rec(1, snapshot_id=a), rec(2)]) == a  # a claim that wrote nothing yet
    assert leases.latest_snapshot([]) == ""


def test_renewal_moves_only_the_expiry():
    r = rec(2, snapshot_id="c" * 32)
    r2 = leases.renewed(r, NOW, 5.0, snapshot_id="d" * 32)
    assert (r2.epoch, r2.holder, r2.expires_unix_ns, r2.snapshot_id) == (2, "a", NOW + 5_000_000_000, "d" * 32)


# ------------------------------------------------------------------------------ the store
def test_each_epoch_is_claimed_exactly_once(tmp_path):
    store = LeaseStore(tmp_path)
    folder = store.folder("0" * 32, "robot")
    assert store.claim(folder, rec(1, "a")) is True
    assert store.claim(folder, rec(1, "b")) is False          # the loser learns it lost
    assert store.read(folder, 1).holder == "a"                # and the winner's record is intact
    assert store.claim(folder, rec(2, "b")) is True
    assert store.epochs(folder) == ([1, 2], False)
    store.request_handoff(folder, "c", 2)
    assert store.epochs(folder) == ([1, 2], True)
    assert not list(folder.glob(".*.tmp"))                    # no temp file left by the claims


def test_owners_have_separate_lease_namespaces(tmp_path):
    store = LeaseStore(tmp_path)
    assert store.folder("0" * 32, "robot-1") != store.folder("0" * 32, "robot-2")


@pytest.mark.parametrize("content,text", [
    (b"not json", "malformed"),
    (json.dumps({"epoch": 2, "holder": "a", "expires_unix_ns": 1}).encode(), "says epoch 2"),
    (json.dumps({"epoch": 1, "holder": "a", "expires_unix_ns": 1, "snapshot_id": "../x"}).encode(), "not a snapshot id"),
])
def test_a_tampered_record_is_refused(tmp_path, content, text):
    store = LeaseStore(tmp_path)
    folder = store.folder("0" * 32, "robot")
    folder.mkdir(parents=True)
    (folder / f"{1:016d}.json").write_bytes(content)
    with pytest.raises(Exception) as err:
        store.read(folder, 1)
    assert text in str(err.value)


# ------------------------------------------------------------------------------ two replicas
def fleet_settings(model_dir, snapshot_dir, name, **kw):
    return make_settings(model_dir, snapshot_dir, fleet=True, replica_id=name, lease_ttl_s=3.0, fleet_poll_s=0.05,
                         handoff_wait_s=3.0, write_behind_frames=3, write_behind_s=30.0, **kw)


@pytest.fixture()
def two(tiny_model_dir, tmp_path):
    folder = tmp_path / "shared"
    servers = [start_server(fleet_settings(tiny_model_dir, folder, name)) for name in ("a", "b")]
    for server, _ in servers:
        assert server.wait_ready(240), server.state.load_error
    yield folder, servers
    for server, _ in servers:
        server.stop()


def snapshot_metas(folder: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in folder.glob("*.json") if not p.name.startswith("shutdown-")]


def test_a_replica_takes_over_a_session_it_does_not_hold(two):
    folder, ((a, port_a), (b, port_b)) = two
    rgb, depth = wall_frame(1)
    with MatmapClient(f"127.0.0.1:{port_a}", timeout_s=30) as ca, MatmapClient(f"127.0.0.1:{port_b}", timeout_s=30) as cb:
        sid = ca.create_session(INTRINSICS, voxel_size_m=0.05)
        for _ in range(4):  # 3 written behind + 1 only in a's memory
            ca.integrate_frame(sid, rgb, depth, camera_to_world=translation())
        # b has never seen it: it asks a to hand over (a is alive), loads, answers; same id and counters
        answer = cb.integrate_frame(sid, rgb, depth, camera_to_world=translation())
        assert answer.stats.frames_received == 5 and answer.stats.frames_integrated == 5
        assert a.state.sessions.count() == 0 and b.state.sessions.count() == 1
        voxels = cb.query_sphere(sid, [0, 0, 1], 0.1, return_voxels=True).voxels
        assert voxels and all(v.observations == 5 for v in voxels)
        # and back: a takes it from b the same way (the ring moved again)
        assert ca.integrate_frame(sid, rgb, depth, camera_to_world=translation()).stats.frames_received == 6
    store = LeaseStore(folder)
    lease_folder = store.folder(sid, ANONYMOUS)
    epochs, handoff = store.epochs(lease_folder)
    assert epochs == [1, 2, 3] and not handoff
    assert [store.read(lease_folder, e).holder for e in epochs] == ["a", "b", "a"]
    assert all(store.read(lease_folder, e).released for e in epochs[:-1])
    writers = {}
    for meta in snapshot_metas(folder):
        writers.setdefault(meta["epoch"], set()).add(meta["writer"])
    assert all(len(w) == 1 for w in writers.values())  # one writer per epoch


def test_a_closed_session_is_not_resurrected_by_a_miss(two):
    _, ((_, port_a), (_, port_b)) = two
    with MatmapClient(f"127.0.0.1:{port_a}", timeout_s=30) as ca, MatmapClient(f"127.0.0.1:{port_b}", timeout_s=30) as cb:
        sid = ca.create_session(INTRINSICS, voxel_size_m=0.05)
        ca.close_session(sid)
        with pytest.raises(grpc.RpcError) as err:
            cb.query_sphere(sid, [0, 0, 1], 0.1)
        assert err.value.code() == grpc.StatusCode.NOT_FOUND
        with pytest.raises(grpc.RpcError) as err:
            cb.query_sphere("f" * 32, [0, 0, 1], 0.1)  # never existed
        assert err.value.code() == grpc.StatusCode.NOT_FOUND


def test_a_stale_owner_can_never_overwrite_a_newer_snapshot(two):
    from matmap.service.handoff import LeaseLost
    folder, ((a, port_a), _) = two
    rgb, depth = wall_frame(1)
    with MatmapClient(f"127.0.0.1:{port_a}", timeout_s=30) as ca:
        sid = ca.create_session(INTRINSICS, voxel_size_m=0.05)
        ca.integrate_frame(sid, rgb, depth, camera_to_world=translation())
    sessions = a.state.sessions
    session = sessions.get(sid, ANONYMOUS)
    sessions.fleet.agent.stop()    # a's loop would notice the newer epoch and drop first: here the write is fenced
    sessions.fleet.renew(session)  # a still believes it holds a valid lease
    store = LeaseStore(folder)
    lease_folder = store.folder(sid, ANONYMOUS)
    (epoch,), _ = store.epochs(lease_folder)
    newer = "e" * 32
    # another replica claims the next epoch (as after a stall of a longer than its TTL)
    assert store.claim(lease_folder, LeaseRecord(epoch + 1, "intruder", time.time_ns() + 10**10, snapshot_id=newer))
    before = {p.name for p in folder.glob("*.map")}
    with pytest.raises(LeaseLost) as err:
        sessions.save(session)
    assert "lost its lease" in str(err.value)
    assert {p.name for p in folder.glob("*.map")} == before          # its refused files were deleted
    assert store.read(lease_folder, epoch + 1).snapshot_id == newer  # the newer record is untouched
    assert store.read(lease_folder, epoch).snapshot_id != newer
    assert sessions.count() == 0                                     # and it dropped its copy
    with pytest.raises(Exception):
        session.check_open()                                         # a frame still in flight is refused


def test_an_id_in_use_in_the_fleet_cannot_be_created_again(two):
    _, ((a, port_a), (_, port_b)) = two
    with MatmapClient(f"127.0.0.1:{port_a}", timeout_s=30) as ca, MatmapClient(f"127.0.0.1:{port_b}", timeout_s=30) as cb:
        sid = ca.create_session(INTRINSICS, voxel_size_m=0.05)
        with pytest.raises(grpc.RpcError) as err:
            cb.create_session(INTRINSICS, voxel_size_m=0.05, session_id=sid)   # held by a
        assert err.value.code() == grpc.StatusCode.ALREADY_EXISTS
        a.state.sessions.snapshot_all()                                         # a drains: released, not closed
        with pytest.raises(grpc.RpcError) as err:
            cb.create_session(INTRINSICS, voxel_size_m=0.05, session_id=sid)
        assert err.value.code() == grpc.StatusCode.ALREADY_EXISTS and "released" in err.value.details()
        assert cb.query_sphere(sid, [0, 0, 1], 0.1).voxel_count == 0           # a call resumes it instead
        cb.close_session(sid)
        assert cb.create_session(INTRINSICS, voxel_size_m=0.05, session_id=sid) == sid  # closed: free again


def test_a_stream_survives_its_session_moving_away_with_a_resend(two):
    """A stream is pinned to one replica; when another takes the session over mid-stream, the
    stream's frames either take it back or end UNAVAILABLE; resending every frame with the same
    sequences leaves each fused exactly once."""
    _, ((a, port_a), (b, port_b)) = two
    rgb, depth = wall_frame(2)
    with MatmapClient(f"127.0.0.1:{port_a}", timeout_s=30) as ca, MatmapClient(f"127.0.0.1:{port_b}", timeout_s=30) as cb:
        sid = ca.create_session(INTRINSICS, voxel_size_m=0.05)
        items = [(rgb, depth, translation(), ca.next_sequence(sid)) for _ in range(8)]

        def slow():
            for i, item in enumerate(items):
                if i == 3:  # the ring moved: b gets a call of the session
                    assert cb.query_sphere(sid, [0, 0, 1], 0.1).voxel_count > 0
                yield item
                time.sleep(0.05)
        try:
            ca.integrate_frames(sid, slow())
        except grpc.RpcError as exc:
            assert exc.code() == grpc.StatusCode.UNAVAILABLE, exc
        summary = cb.integrate_frames(sid, iter(items))   # the resend, same sequences, to the ring's owner
        assert summary.frames_received == 8
        info = cb.query_sphere(sid, [0, 0, 1], 0.1, return_voxels=True)
        assert info.voxels and all(v.observations == 8 for v in info.voxels)
        assert b.state.sessions.count() == 1 and a.state.sessions.count() == 0


def test_a_lapsed_lease_nobody_took_is_reclaimed_with_the_copy_in_memory(two):
    _, ((a, port_a), _) = two
    rgb, depth = wall_frame(1)
    with MatmapClient(f"127.0.0.1:{port_a}", timeout_s=30) as ca:
        sid = ca.create_session(INTRINSICS, voxel_size_m=0.05)
        ca.integrate_frame(sid, rgb, depth, camera_to_world=translation())
        sessions = a.state.sessions
        sessions.fleet.agent.stop()
        session = sessions.get(sid, ANONYMOUS)
        epoch = session.lease.epoch
        session.lease_valid_until = 0.0          # renewals were late (a stall): lapsed here, nobody claimed
        answer = ca.integrate_frame(sid, rgb, depth, camera_to_world=translation())
        assert answer.stats.frames_received == 2 and session.lease.epoch == epoch + 1  # same copy, next epoch
        # lapsed again, and this time another replica claimed first: the copy is dropped, the frame refused
        store = LeaseStore(sessions.snapshot_dir)
        assert store.claim(session.lease_folder, LeaseRecord(epoch + 2, "intruder", time.time_ns() + 10**10))
        session.lease_valid_until = 0.0
        with MatmapClient(f"127.0.0.1:{port_a}", timeout_s=30, retry=None) as once:  # no gRPC-level retry
            with pytest.raises(grpc.RpcError) as err:
                once.query_sphere(sid, [0, 0, 1], 0.1)  # the miss path waits for the intruder: UNAVAILABLE
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE
        assert session.moved and sessions.count() == 0


def test_a_symlinked_or_garbage_handoff_request_is_no_request(tmp_path):
    from matmap.service.handoff import Fleet
    store = LeaseStore(tmp_path)
    folder = store.folder("0" * 32, "robot")
    folder.mkdir(parents=True)
    outside = tmp_path / "outside.json"
    outside.write_text(json.dumps({"epoch": 1}))
    (folder / leases.HANDOFF_NAME).symlink_to(outside)
    assert Fleet.handoff_epoch(None, folder) == -1
    (folder / leases.HANDOFF_NAME).unlink()
    (folder / leases.HANDOFF_NAME).write_bytes(b"[[[" * 5000)
    assert Fleet.handoff_epoch(None, folder) == -1
    store.request_handoff(folder, "b", 7)
    assert Fleet.handoff_epoch(None, folder) == 7
