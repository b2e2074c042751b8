"""Idle, slow, long, cancelled and expired streams (issue 13, part A).

Defects reproduced: ~44 streams that open and never send exhausted grpc's
maximum_concurrent_rpcs, so every call, grpc.health included, got RESOURCE_EXHAUSTED; no read
timeout existed; the client's default 60 s deadline ended every longer IntegrateFrames
stream; the server logged an expired stream as an unhandled INTERNAL and a cancelled one as OK.
"""
from __future__ import annotations

import logging
import threading
import time

import grpc
import pytest

from hostile_helpers import (INTRINSICS, IdleStreams, health, idle_integrate_frames, idle_stream_segment,
                             palette_image, server_factory, status_of, tiny_model_dir, translation, wait_for,
                             wall_frame)  # noqa: F401 (fixtures)

from matmap.client import MatmapClient

BRICK = 1  # MINC class index of the palette colour the tiny model labels as brick


def _serving_and_segmenting(port: int) -> None:
    """What a probe and a well-behaved robot must still get."""
    assert health(port) == "SERVING"
    assert health(port, "matmap.v1.Segmentation") == "SERVING"
    with MatmapClient(f"127.0.0.1:{port}", timeout_s=20) as robot:
        labels = robot.segment(palette_image(BRICK, 24, 32)).labels
        assert labels.shape == (24, 32) and (labels == BRICK).all()
        assert len(robot.model_info().classes) == 23


def test_64_idle_streams_keep_health_serving_and_segment_working(server_factory):
    """Acceptance: 64 idle streams open (default limits): health stays SERVING, Segment succeeds.
    One client may hold max_streams_per_client of them; the rest are refused at once, naming it."""
    server, port = server_factory()
    per_client = server.settings.max_streams_per_client
    idle = IdleStreams()
    with MatmapClient(f"127.0.0.1:{port}") as attacker:
        try:
            idle.open(idle_integrate_frames(attacker), 32)
            idle.open(idle_stream_segment(attacker), 32)
            wait_for(lambda: idle.ended() == 64 - per_client, "the streams over the quota to be refused")
            assert server.state.quotas.open_streams == per_client
            for code, details in idle.outcomes:
                assert code == grpc.StatusCode.RESOURCE_EXHAUSTED, details
                assert "max_streams_per_client" in details
            _serving_and_segmenting(port)
        finally:
            idle.close()
    wait_for(lambda: server.state.quotas.open_streams == 0, "the held streams to end")
    # the held streams were never cut: they ended normally when their client finished them
    assert [code for code, _ in idle.outcomes].count(grpc.StatusCode.OK) == per_client


def test_64_admitted_idle_streams_still_leave_threads_for_health_and_segment(server_factory):
    """The same 64 idle streams, all admitted (limits raised to 64): the thread pool is sized from
    the limits, so health, GetModelInfo and Segment still find a thread; stream 65 is refused."""
    server, port = server_factory(max_open_streams=64, max_streams_per_client=65)
    idle = IdleStreams()
    with MatmapClient(f"127.0.0.1:{port}") as attacker:
        try:
            idle.open(idle_integrate_frames(attacker), 32)
            idle.open(idle_stream_segment(attacker), 32)
            wait_for(lambda: server.state.quotas.open_streams == 64, "64 open streams")
            _serving_and_segmenting(port)
            code, details = status_of(lambda: list(attacker.segmentation.StreamSegment(iter([]), timeout=10)))
            assert code == grpc.StatusCode.RESOURCE_EXHAUSTED and "max_open_streams=64" in details
            assert idle.ended() == 0  # nothing admitted was cut
        finally:
            idle.close()
    wait_for(lambda: server.state.quotas.open_streams == 0, "the streams to end")
    assert all(code == grpc.StatusCode.OK for code, _ in idle.outcomes)


def test_idle_stream_ends_after_the_read_timeout_and_keeps_its_frames(server_factory):
    server, port = server_factory(stream_read_timeout_s=0.5)
    rgb, depth = wall_frame(BRICK)
    with MatmapClient(f"127.0.0.1:{port}") as client:
        sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
        frames = [client.frame_request(sid, rgb, depth, camera_to_world=translation(x=0.01 * i), sequence=i + 1)
                  for i in range(2)]
        idle = IdleStreams()
        try:
            idle.open(idle_integrate_frames(client), 1, first=frames, metadata=[("x-matmap-session", sid)])
            idle.open(idle_stream_segment(client), 1)
            wait_for(lambda: idle.ended() == 2, "the read timeout to end both streams")
        finally:
            idle.close()
        for code, details in idle.outcomes:
            assert code == grpc.StatusCode.DEADLINE_EXCEEDED and "stream_read_timeout_s" in details, details
        assert any("2 earlier frames stay integrated" in details for _, details in idle.outcomes)
        info = client.list_sessions()[0]
        assert info.stats.frames_integrated == 2 and info.stats.voxels > 0  # accepted frames are not lost
        assert server.state.quotas.open_streams == 0
    _serving_and_segmenting(port)


def test_a_stream_longer_than_the_clients_default_deadline_completes(server_factory):
    """The client's timeout_s is a per-call deadline for unary calls only; streams get none."""
    server, port = server_factory()
    rgb, depth = wall_frame(BRICK)

    def slow_frames():
        for i in range(4):
            time.sleep(0.3)  # 1.2 s of stream against a 0.5 s default deadline
            yield rgb, depth, translation(x=0.01 * i)

    with MatmapClient(f"127.0.0.1:{port}", timeout_s=0.5) as client:
        sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
        summary = client.integrate_frames(sid, slow_frames())
        assert summary.frames_received == summary.frames_integrated == 4
        assert len(client.export_map(sid)) > 0
        code, _ = status_of(lambda: client.integrate_frames(sid, slow_frames(), timeout_s=0.4))
        assert code == grpc.StatusCode.DEADLINE_EXCEEDED  # an explicit deadline still applies


def _rpc_records(caplog, rpc: str) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.getMessage() == "rpc" and getattr(r, "fields", {}).get("rpc") == rpc]


def test_cancelled_and_expired_streams_are_logged_as_such_not_ok_or_internal(server_factory, caplog):
    caplog.set_level(logging.INFO, logger="service")
    server, port = server_factory()
    rgb, depth = wall_frame(BRICK)
    with MatmapClient(f"127.0.0.1:{port}") as client:
        sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
        release = threading.Event()

        def one_then_wait():
            yield client.frame_request(sid, rgb, depth, camera_to_world=translation(), sequence=1)
            release.wait(30)

        call = client.mapping.IntegrateFrames.future(one_then_wait(), metadata=[("x-matmap-session", sid)])
        wait_for(lambda: server.state.quotas.open_streams == 1, "the stream to open")
        call.cancel()
        wait_for(lambda: _rpc_records(caplog, "IntegrateFrames"), "the server's log line of the cancelled stream")
        code, _ = status_of(lambda: client.integrate_frames(
            sid, ((rgb, depth, translation()) for _ in iter(release.wait, True)), timeout_s=0.5))
        assert code == grpc.StatusCode.DEADLINE_EXCEEDED
        wait_for(lambda: len(_rpc_records(caplog, "IntegrateFrames")) == 2, "the expired stream's log line")
        release.set()
        fine = client.create_session(INTRINSICS, voxel_size_m=0.01)  # ~4800 voxels: a 134 kB PLY
        client.integrate_frame(fine, rgb, depth, camera_to_world=translation())
        chunks = client.mapping.ExportMap(client_export_request(fine), metadata=[("x-matmap-session", fine)])
        next(chunks)
        chunks.cancel()
        wait_for(lambda: any(r.fields["code"] == "CANCELLED" for r in _rpc_records(caplog, "ExportMap")),
                 "the cancelled export's log line")
    codes = [r.fields["code"] for r in _rpc_records(caplog, "IntegrateFrames")]
    assert codes == ["CANCELLED", "DEADLINE_EXCEEDED"]
    assert not [r for r in caplog.records if r.getMessage() == "unhandled error"]
    assert server.state.quotas.open_streams == 0
    _serving_and_segmenting(port)


def client_export_request(sid: str):
    from matmap.v1 import mapping_pb2
    return mapping_pb2.ExportMapRequest(session_id=sid, format=mapping_pb2.EXPORT_FORMAT_POINTS_PLY, chunk_bytes=1024)
