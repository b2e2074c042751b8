"""Cancellation and idempotency: a call that is gone before fusion is not fused; a retried
(session, Frame.sequence) is fused once and answered with the first answer (duplicate=true);
sequence 0 keeps the old behaviour (every call fuses)."""
from __future__ import annotations

import threading

import grpc
import numpy as np
import pytest

from seam_helpers import INTRINSICS, build_model_dir, info, internal_failures, make_settings, start_server, \
    translation, voxels, wall_frame

from matmap.service import idempotency
from matmap.client import MatmapClient
from matmap.service.mapping_servicer import MappingServicer
from matmap.v1 import mapping_pb2


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    model_dir = build_model_dir(tmp_path_factory.mktemp("tiny_model"))
    srv, port = start_server(make_settings(model_dir, tmp_path_factory.mktemp("snapshots")))
    assert srv.wait_ready(120), srv.state.load_error
    yield srv, port
    srv.stop()


@pytest.fixture()
def client(server):
    with MatmapClient(f"127.0.0.1:{server[1]}", timeout_s=30) as c:
        yield c


def observations(client, sid) -> set:
    return set(voxels(client, sid)["observations"].tolist())


def request(client, sid, sequence, material=2, pose=None):
    rgb, depth = wall_frame(material)
    return client.frame_request(sid, rgb, depth, camera_to_world=translation() if pose is None else pose,
                                sequence=sequence)


def test_a_retried_sequence_is_fused_once_and_answered_the_same(server, client):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    first = client.mapping.IntegrateFrame(request(client, sid, 7), timeout=30)
    again = client.mapping.IntegrateFrame(request(client, sid, 7), timeout=30)
    assert first.integrated and not first.duplicate
    assert again.duplicate and again.integrated and again.sequence == 7
    assert (again.points_integrated, again.voxels_updated) == (first.points_integrated, first.voxels_updated)
    assert again.stats.voxels == first.stats.voxels
    assert observations(client, sid) == {1}  # fused once
    assert info(client, sid).stats.frames_integrated == 1
    # the client's own retry loop resends the same request: still one fusion
    rgb, depth = wall_frame(2)
    reply = client.integrate_frame(sid, rgb, depth, camera_to_world=translation(), sequence=7, retries=2)
    assert reply.duplicate and observations(client, sid) == {1}
    client.close_session(sid)


def test_a_sequence_reused_for_another_frame_is_refused_not_dropped(server, client):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    client.mapping.IntegrateFrame(request(client, sid, 3, material=2), timeout=30)
    before = voxels(client, sid)
    with pytest.raises(grpc.RpcError) as err:  # e.g. a client whose counter restarted
        client.mapping.IntegrateFrame(request(client, sid, 3, material=5), timeout=30)
    assert err.value.code() == grpc.StatusCode.ALREADY_EXISTS
    assert err.value.details().startswith("frame.sequence: sequence 3 was already used for a different frame")
    after = voxels(client, sid)
    for key in before:
        np.testing.assert_array_equal(after[key], before[key], err_msg=key)
    assert client.health() == "SERVING" and internal_failures(server[0]) == 0
    client.close_session(sid)


def test_sequence_zero_means_no_idempotency(client):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    for _ in range(2):
        reply = client.mapping.IntegrateFrame(request(client, sid, 0), timeout=30)
        assert reply.integrated and not reply.duplicate
    assert observations(client, sid) == {2}
    client.close_session(sid)


def test_duplicates_inside_a_stream_are_counted_not_fused(client):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    rgb, depth = wall_frame(4)
    frames = [(rgb, depth, translation(), s) for s in (11, 12, 12, 13, 11)]
    summary = client.integrate_frames(sid, frames)
    assert summary.frames_received == 5 and summary.frames_integrated == 3 and summary.frames_duplicate == 2
    assert [r.duplicate for r in summary.responses] == [False, False, True, False, True]
    assert observations(client, sid) == {3}
    client.close_session(sid)


def test_the_ledger_survives_a_snapshot_so_a_retry_after_resume_is_recognised(client):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    client.mapping.IntegrateFrame(request(client, sid, 21), timeout=30)
    client.close_session(sid, save=True)
    assert client.resume_session(sid) == sid  # e.g. on another pod after a drain
    reply = client.mapping.IntegrateFrame(request(client, sid, 21), timeout=30)
    assert reply.duplicate and observations(client, sid) == {1}
    assert client.mapping.IntegrateFrame(request(client, sid, 22), timeout=30).integrated
    assert observations(client, sid) == {2}
    client.close_session(sid)


class _HoldBeforeFusion:
    """Patch: after segmentation, the frame waits until its call is terminated (cancelled or
    past its deadline); then fusion runs and its outcome is recorded."""

    def __init__(self, monkeypatch) -> None:
        self.entered, self.done, self.outcome = threading.Event(), threading.Event(), []
        segment, fuse = MappingServicer._segment_frame, MappingServicer.fuse_frame

        def held_segment(servicer, prepared, context, timings, *, stream=False):
            result = segment(servicer, prepared, context, timings, stream=stream)
            gone = threading.Event()
            if not context.add_callback(gone.set):  # already terminated
                gone.set()
            self.entered.set()
            assert gone.wait(30), "the call was not terminated"
            return result

        def recorded_fuse(servicer, *args, **kwargs):
            try:
                response = fuse(servicer, *args, **kwargs)
                self.outcome.append(("fused", response.integrated))
                return response
            except Exception as exc:
                self.outcome.append(("refused", type(exc).__name__))
                raise
            finally:
                self.done.set()

        monkeypatch.setattr(MappingServicer, "_segment_frame", held_segment)
        monkeypatch.setattr(MappingServicer, "fuse_frame", recorded_fuse)


def test_a_cancelled_call_is_not_fused_and_its_retry_is(server, client, monkeypatch):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    hold = _HoldBeforeFusion(monkeypatch)
    frame = request(client, sid, 31)
    future = client.mapping.IntegrateFrame.future(frame, timeout=60)
    assert hold.entered.wait(30)
    future.cancel()               # the client is gone before fusion (was fused, then retried: twice)
    assert hold.done.wait(30)
    assert hold.outcome == [("refused", "Cancelled")]
    monkeypatch.undo()
    assert len(voxels(client, sid)["labels"]) == 0 and info(client, sid).stats.frames_integrated == 0
    retry = client.mapping.IntegrateFrame(frame, timeout=30)
    assert retry.integrated and not retry.duplicate and observations(client, sid) == {1}
    assert client.health() == "SERVING" and internal_failures(server[0]) == 0
    client.close_session(sid)


def test_a_call_past_its_deadline_is_not_fused(server, client, monkeypatch):
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    hold = _HoldBeforeFusion(monkeypatch)
    with pytest.raises(grpc.RpcError) as err:
        client.mapping.IntegrateFrame(request(client, sid, 41), timeout=5.0)
    assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    if hold.entered.is_set():  # (on a very busy machine the deadline may pass before segmentation)
        assert hold.done.wait(30)
        # the client's own timer usually fires first and cancels the call: either way, not fused
        assert hold.outcome in ([("refused", "DeadlineExceeded")], [("refused", "Cancelled")])
    monkeypatch.undo()
    assert len(voxels(client, sid)["labels"]) == 0
    client.close_session(sid)


def test_a_broken_stream_resent_with_the_same_sequences_fuses_every_frame_once(client):
    """The client cannot know how many frames of a broken stream were fused; resending all of
    them with their sequences fuses exactly the missing ones."""
    sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
    rgb, depth = wall_frame(6)
    frames = [(rgb, depth, translation(), 100 + i) for i in range(6)]

    def breaks_after_four():
        for i, frame in enumerate(frames):
            if i == 4:
                raise RuntimeError("robot link lost")
            yield frame

    with pytest.raises(grpc.RpcError):
        client.integrate_frames(sid, breaks_after_four())
    # (the server may still be fusing the broken stream's last frame when the client sees the
    # error, so what it fused is read from the resend's answer, not raced for here)
    summary = client.integrate_frames(sid, frames)
    assert summary.frames_received == 6 and summary.frames_duplicate + summary.frames_integrated == 6
    assert summary.frames_duplicate <= 4  # at most the frames the broken stream delivered
    assert [r.duplicate for r in summary.responses] == [i < summary.frames_duplicate for i in range(6)]
    assert observations(client, sid) == {6} and info(client, sid).stats.frames_integrated == 6
    client.close_session(sid)


def test_ledger_window_and_its_json_round_trip():
    ledger = idempotency.FrameLedger(window=3)
    response = mapping_pb2.IntegrateFrameResponse(integrated=True, points_integrated=5, sequence=0)
    for sequence in (5, 6, 7, 8):  # 5 leaves the window
        ledger.record(sequence, f"fp{sequence}", response)
    assert len(ledger) == 3 and ledger.max_evicted == 5
    assert ledger.lookup(9, "fp9", "f") is None                       # new
    assert ledger.lookup(7, "fp7", "f").duplicate                      # remembered
    with pytest.raises(Exception, match="left this session's window"):
        ledger.lookup(5, "fp5", "f")                                   # may have been fused: refused
    with pytest.raises(Exception, match="already used for a different frame"):
        ledger.lookup(7, "other", "f")
    copy = idempotency.FrameLedger.from_json(ledger.to_json())  # (the window is the server's own)
    assert copy.to_json()["frames"] == ledger.to_json()["frames"] and copy.max_evicted == 5
    for bad in ({"frames": "x"}, {"frames": [[0, "a", ""]]}, {"frames": [[1, "a", "!!"]]},
                {"frames": [], "max_evicted": -1}, {"frames": [[i + 1, "a", ""] for i in range(300)]}):
        with pytest.raises(ValueError):
            idempotency.FrameLedger.from_json(bad)
