"""Secure by default, per-client quotas, tenant isolation (issue 13, part A).

Defects reproduced: gRPC and metrics bound all interfaces with auth off (any peer could list,
export and close any robot's session); the session cap was global (one client could take
every slot); another tenant's live session id answered ALREADY_EXISTS (ids could be probed).
"""
from __future__ import annotations

import logging
import subprocess
import sys
import threading

import grpc
import pytest

from hostile_helpers import (INTRINSICS, REPO, IdleStreams, health, idle_stream_segment, palette_image,
                             server_factory, status_of, tiny_model_dir, translation, wait_for,
                             wall_frame)  # noqa: F401 (fixtures)

from matmap.client import MatmapClient
from matmap.service.config import Settings
from matmap.service.server import warn_if_insecure

BRICK, METAL = 1, 11
RE = grpc.StatusCode.RESOURCE_EXHAUSTED
TOKENS = {"token-a": "robot-a", "token-b": "robot-b"}


def test_no_credentials_means_loopback_only(tmp_path, caplog):
    assert Settings().host == "127.0.0.1" and Settings().metrics_host == "127.0.0.1"
    for field in ("host", "metrics_host"):
        with pytest.raises(ValueError, match="allow_insecure_remote") as err:
            Settings(**{field: "0.0.0.0"})
        assert field in str(err.value)
    assert not Settings(host="0.0.0.0", metrics_host="0.0.0.0", auth_tokens=TOKENS).insecure_remote
    insecure = Settings(host="0.0.0.0", allow_insecure_remote=True)
    with caplog.at_level(logging.WARNING, logger="matmap.service.server"):
        assert warn_if_insecure(insecure)
        assert not warn_if_insecure(Settings())
    assert [r.getMessage() for r in caplog.records] == ["insecure remote access"]


def test_matmap_serve_refuses_a_remote_bind_without_credentials(tmp_path):
    env = {"PATH": "/usr/bin:/bin", "HOME": str(tmp_path)}
    result = subprocess.run([sys.executable, "-m", "matmap.service.cli", "serve", "--host", "0.0.0.0", "--port", "0"],
                            cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2 and "--allow-insecure-remote" in result.stderr, result.stderr[-2000:]


def test_another_tenants_session_id_is_indistinguishable_from_a_free_one(server_factory):
    _, port = server_factory(auth_tokens=TOKENS)
    target = f"127.0.0.1:{port}"
    brick, metal = wall_frame(BRICK), wall_frame(METAL)
    with MatmapClient(target, token="token-a") as a, MatmapClient(target, token="token-b") as b:
        sid = a.create_session(INTRINSICS, voxel_size_m=0.05)
        a.integrate_frame(sid, *brick, camera_to_world=translation())
        free = "0123456789abcdef0123456789abcdef"
        for probe in (sid, free):  # b cannot tell a's live id from a free one
            assert status_of(lambda: b.query_point(probe, [0, 0, 1.01]))[0] == grpc.StatusCode.NOT_FOUND
        assert b.create_session(INTRINSICS, voxel_size_m=0.05, session_id=sid) == sid  # not ALREADY_EXISTS
        b.integrate_frame(sid, *metal, camera_to_world=translation())
        assert a.query_point(sid, [0.01, 0.01, 1.01]).dominant_class == BRICK  # a's map is a's
        assert b.query_point(sid, [0.01, 0.01, 1.01]).dominant_class == METAL
        assert status_of(lambda: a.create_session(INTRINSICS, session_id=sid))[0] == grpc.StatusCode.ALREADY_EXISTS
        # snapshots and resume are per tenant as well
        a.save_session(sid)
        b.save_session(sid)
        a.close_session(sid)
        b.close_session(sid)
        assert a.resume_session(sid) == sid and b.resume_session(sid) == sid
        assert a.query_point(sid, [0.01, 0.01, 1.01]).dominant_class == BRICK
        assert b.query_point(sid, [0.01, 0.01, 1.01]).dominant_class == METAL


def test_one_client_cannot_take_every_session(server_factory):
    _, port = server_factory(auth_tokens=TOKENS, max_sessions=8, max_sessions_per_client=2)
    target = f"127.0.0.1:{port}"
    with MatmapClient(target, token="token-a") as a, MatmapClient(target, token="token-b") as b:
        first = a.create_session(INTRINSICS)
        a.create_session(INTRINSICS)
        code, details = status_of(lambda: a.create_session(INTRINSICS))
        assert code == RE and "max_sessions_per_client=2" in details, details
        assert b.create_session(INTRINSICS)  # another client still gets sessions
        a.close_session(first)
        assert a.create_session(INTRINSICS)
        assert len(a.list_sessions()) == 2 and len(b.list_sessions()) == 1
    assert health(port) == "SERVING"


def test_call_and_stream_quotas_are_per_authenticated_client(server_factory):
    server, port = server_factory(auth_tokens=TOKENS, max_streams_per_client=2, max_calls_per_client=1)
    target = f"127.0.0.1:{port}"
    idle = IdleStreams()
    with MatmapClient(target, token="token-a") as a, MatmapClient(target, token="token-b") as b:
        auth_a = [("authorization", "Bearer token-a")]
        try:
            idle.open(idle_stream_segment(a), 2, metadata=auth_a)
            wait_for(lambda: server.state.quotas.open_streams == 2, "a's two streams")
            code, details = status_of(lambda: list(a.segmentation.StreamSegment(iter([]), metadata=auth_a, timeout=10)))
            assert code == RE and "client:robot-a" in details and "max_streams_per_client=2" in details, details
            assert list(b.stream_segment([palette_image(BRICK, 8, 8)]))[0].labels.shape == (8, 8)
            # a's open streams do not count against its unary calls
            assert a.segment(palette_image(BRICK, 8, 8)).labels.shape == (8, 8)
            sid = a.create_session(INTRINSICS, voxel_size_m=0.05)
            session = server.state.sessions.get(sid, "robot-a")
            answers = []
            with session.lock:  # a's query is in flight (waiting for the session)
                thread = threading.Thread(target=lambda: answers.append(a.query_point(sid, [0, 0, 1])))
                thread.start()
                wait_for(lambda: server.state.quotas.in_flight("client:robot-a") == 1, "a's call in flight")
                code, details = status_of(lambda: a.segment(palette_image(BRICK, 8, 8)))
                assert code == RE and "max_calls_per_client=1" in details, details
                assert b.segment(palette_image(BRICK, 8, 8)).labels.shape == (8, 8)
            thread.join(20)
            assert answers and answers[0].voxel_count == 0
        finally:
            idle.close()
    assert health(port) == "SERVING"


def test_without_auth_quotas_are_keyed_on_the_peer_address(server_factory):
    _, port = server_factory(max_sessions_per_client=1)
    with MatmapClient(f"127.0.0.1:{port}") as client:
        client.create_session(INTRINSICS)
        code, details = status_of(lambda: client.create_session(INTRINSICS))
        assert code == RE and "max_sessions_per_client=1" in details and "peer:ipv4:127.0.0.1" in details, details
