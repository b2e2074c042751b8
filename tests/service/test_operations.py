"""Operations: health transitions, metrics, auth and per-client isolation, TLS/mTLS, admission
limits, deadlines, TTL eviction, caps, configuration precedence."""
from __future__ import annotations

import shutil
import subprocess
import threading
import time
import urllib.request
from concurrent import futures
from pathlib import Path

import grpc
import pytest

from svc_fixtures import running, tiny_model_dir  # noqa: F401 (fixtures)
from svc_helpers import INTRINSICS, make_settings, start_server, translation, wall_frame
from svc_tiny_model import palette_image

from matmap.client import MatmapClient, TlsConfig
from matmap.service.config import Settings, usable_cpus
from matmap.service.inference import SegmenterEngine


class SlowEngine(SegmenterEngine):
    """The tiny model plus a fixed delay per call (stands in for a heavy network)."""

    delay_s = 0.4

    def segment(self, rgb, **kw):
        time.sleep(self.delay_s)
        return super().segment(rgb, **kw)


def slow_factory(delay_s: float):
    def factory(settings: Settings) -> SegmenterEngine:
        engine = SlowEngine(settings.model_dir, threads=1)
        engine.delay_s = delay_s
        return engine
    return factory


@pytest.fixture()
def server_factory(tiny_model_dir, tmp_path):
    started = []

    def make(engine_factory=None, wait=True, **overrides):
        model_dir = overrides.pop("model_dir", tiny_model_dir)
        settings = make_settings(model_dir, tmp_path / f"snap{len(started)}", **overrides)
        server, port = start_server(settings, engine_factory=engine_factory)
        started.append(server)
        if wait:
            assert server.wait_ready(30), server.state.load_error
        return server, port

    yield make
    for server in started:
        if not server.stopped.is_set():
            server.stop()


def test_health_not_serving_until_model_loaded_then_serving_then_draining(server_factory):
    gate = threading.Event()

    def gated(settings):
        gate.wait(20)
        return SegmenterEngine(settings.model_dir, threads=1)

    server, port = server_factory(engine_factory=gated, wait=False, drain_notice_s=2.0)
    with MatmapClient(f"127.0.0.1:{port}") as client:
        assert client.health() == "NOT_SERVING"
        assert client.health("matmap.v1.Mapping") == "NOT_SERVING"
        with pytest.raises(grpc.RpcError) as err:
            client.segment(palette_image(0, 20, 20))
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE and "not loaded" in err.value.details()
        gate.set()
        client.wait_ready(20)
        assert client.health() == "SERVING" and client.health("matmap.v1.Segmentation") == "SERVING"
        drainer = threading.Thread(target=server.drain)
        drainer.start()
        time.sleep(0.3)  # inside the drain notice window: NOT_SERVING, still answering
        assert client.health() == "NOT_SERVING"
        assert client.segment(palette_image(0, 20, 20)).labels.shape == (20, 20)
        drainer.join(10)
        assert server.stopped.is_set()
        with pytest.raises(grpc.RpcError):
            client.health()


def test_failed_model_load_stays_not_serving(server_factory, tmp_path):
    server, port = server_factory(wait=False, model_dir=tmp_path / "nothing-here")
    time.sleep(0.5)
    with MatmapClient(f"127.0.0.1:{port}") as client:
        assert client.health() == "NOT_SERVING"
        with pytest.raises(grpc.RpcError) as err:
            client.model_info()
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE and "no segmenter model" in err.value.details()


def test_metrics_exposed(server_factory):
    server, port = server_factory()
    with MatmapClient(f"127.0.0.1:{port}") as client:
        client.segment(palette_image(0, 30, 40))
        sid = client.create_session(INTRINSICS)
        rgb, depth = wall_frame(0)
        client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
        with pytest.raises(grpc.RpcError):
            client.query_box("f" * 32, [0, 0, 0], [1, 1, 1])
    text = urllib.request.urlopen(f"http://127.0.0.1:{server.metrics_port}/metrics", timeout=5).read().decode()
    assert 'matmap_requests_total{rpc="Segment"} 1.0' in text
    assert 'matmap_request_failures_total{code="NOT_FOUND",rpc="QueryRegion"} 1.0' in text
    for stage in ("decode", "inference", "integration"):
        assert f'matmap_stage_seconds_count{{stage="{stage}"}}' in text
    assert 'matmap_request_seconds_bucket{le="0.005",rpc="Segment"}' in text
    assert "matmap_active_sessions 1.0" in text
    voxels = [line for line in text.splitlines() if line.startswith("matmap_voxels ")]
    assert voxels and float(voxels[0].split()[1]) > 0
    assert "matmap_queue_depth 0.0" in text and "matmap_model_ready 1.0" in text


def test_auth_token_and_per_client_isolation(server_factory):
    _, port = server_factory(auth_tokens={"token-a": "robot-a", "token-b": "robot-b"}, auth_token="shared")
    target = f"127.0.0.1:{port}"
    with MatmapClient(target) as anonymous, MatmapClient(target, token="wrong") as wrong, \
            MatmapClient(target, token="token-a") as a, MatmapClient(target, token="token-b") as b:
        assert anonymous.health() == "SERVING"  # health is exempt
        for who in (anonymous, wrong):
            with pytest.raises(grpc.RpcError) as err:
                who.model_info()
            assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
            with pytest.raises(grpc.RpcError) as err:  # streaming RPCs too
                list(who.stream_segment([palette_image(0, 8, 8)]))
            assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        sid = a.create_session(INTRINSICS)
        rgb, depth = wall_frame(0)
        a.integrate_frame(sid, rgb, depth, camera_to_world=translation())
        assert [s.session_id for s in a.list_sessions()] == [sid]
        assert b.list_sessions() == []
        for call in (lambda: b.query_point(sid, [0, 0, 1]), lambda: b.close_session(sid),
                     lambda: b.integrate_frame(sid, rgb, depth, camera_to_world=translation()),
                     lambda: b.save_session(sid), lambda: b.export_map(sid)):
            with pytest.raises(grpc.RpcError) as err:
                call()
            assert err.value.code() == grpc.StatusCode.NOT_FOUND  # same as a missing id: no probing
        snapshot = a.save_session(sid).snapshot_id
        with pytest.raises(grpc.RpcError) as err:
            b.load_session(snapshot)
        assert err.value.code() == grpc.StatusCode.NOT_FOUND
        assert a.query_point(sid, [0.01, 0.01, 1.01]).voxel_count == 1  # a's map untouched
        with MatmapClient(target, token="shared") as shared:
            assert shared.model_info().classes and shared.list_sessions() == []


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True)


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    if shutil.which("openssl") is None:
        pytest.skip("openssl CLI not installed (needed to make test certificates)")
    d = tmp_path_factory.mktemp("certs")
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", "/CN=matmap-test-ca", cwd=d)
    (d / "san.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    for name in ("server", "client"):
        _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
                 "-subj", f"/CN={name}", cwd=d)
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                 "-out", f"{name}.pem", "-days", "2", "-extfile", "san.ext", cwd=d)
    return d


def test_tls_and_mutual_tls(server_factory, certs):
    _, port = server_factory(tls_cert_file=certs / "server.pem", tls_key_file=certs / "server.key",
                             tls_client_ca_file=certs / "ca.pem")
    target = f"localhost:{port}"
    mtls = TlsConfig(ca_file=certs / "ca.pem", cert_file=certs / "client.pem", key_file=certs / "client.key")
    with MatmapClient(target, tls=mtls) as client:
        assert client.segment(palette_image(0, 16, 16)).labels.shape == (16, 16)
    with MatmapClient(target, tls=TlsConfig(ca_file=certs / "ca.pem"), timeout_s=3) as no_cert:
        with pytest.raises(grpc.RpcError) as err:
            no_cert.model_info()
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE
    with MatmapClient(target, timeout_s=3) as plaintext:
        with pytest.raises(grpc.RpcError):
            plaintext.model_info()


def test_tls_server_only(server_factory, certs):
    _, port = server_factory(tls_cert_file=certs / "server.pem", tls_key_file=certs / "server.key")
    with MatmapClient(f"localhost:{port}", tls=TlsConfig(ca_file=certs / "ca.pem")) as client:
        assert len(client.model_info().classes) == 23


def test_over_capacity_gets_resource_exhausted_fast(server_factory):
    delay = 1.0
    server, port = server_factory(engine_factory=slow_factory(delay), max_concurrent_requests=1, max_queue=1)
    image = palette_image(0, 20, 20)
    outcomes = []
    clients = [MatmapClient(f"127.0.0.1:{port}") for _ in range(6)]
    for c in clients:
        c.wait_ready(10)  # connected before the race starts
    start = threading.Barrier(6)

    def call(client):
        start.wait()
        t0 = time.perf_counter()
        try:
            client.segment(image)
            outcomes.append(("OK", time.perf_counter() - t0))
        except grpc.RpcError as exc:
            outcomes.append((exc.code().name, time.perf_counter() - t0))

    with futures.ThreadPoolExecutor(6) as pool:
        list(pool.map(call, clients))
    for c in clients:
        c.close()
    codes = sorted(code for code, _ in outcomes)
    assert codes.count("OK") == 2 and codes.count("RESOURCE_EXHAUSTED") == 4, outcomes
    rejected = [s for code, s in outcomes if code == "RESOURCE_EXHAUSTED"]
    accepted = [s for code, s in outcomes if code == "OK"]
    assert max(rejected) < min(accepted), outcomes  # refused before any accepted call finished
    text = urllib.request.urlopen(f"http://127.0.0.1:{server.metrics_port}/metrics", timeout=5).read().decode()
    assert 'matmap_rejected_total{reason="queue_full"} 4.0' in text


def test_deadline_exceeded_leaves_map_unchanged(server_factory):
    delay = 0.8
    _, port = server_factory(engine_factory=slow_factory(delay))
    with MatmapClient(f"127.0.0.1:{port}") as client:
        sid = client.create_session(INTRINSICS)
        rgb, depth = wall_frame(0)
        with pytest.raises(grpc.RpcError) as err:
            client.integrate_frame(sid, rgb, depth, camera_to_world=translation(), timeout_s=0.3)
        assert err.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        time.sleep(delay + 0.3)  # the server finished inference, saw the deadline, did not integrate
        info = client.list_sessions()[0]
        assert info.stats.frames_integrated == 0 and info.stats.voxels == 0


def test_idle_sessions_are_snapshotted_and_evicted(server_factory):
    server, port = server_factory(session_ttl_s=0.3)
    with MatmapClient(f"127.0.0.1:{port}") as client:
        sid = client.create_session(INTRINSICS)
        rgb, depth = wall_frame(0)
        client.integrate_frame(sid, rgb, depth, camera_to_world=translation())
        deadline = time.time() + 10
        while client.list_sessions() and time.time() < deadline:
            time.sleep(0.1)
        assert client.list_sessions() == []
        snapshots = list(Path(server.settings.snapshot_dir).glob("*.json"))
        assert len(snapshots) == 1
        restored = client.load_session(snapshots[0].stem)
        assert client.query_point(restored, [0.01, 0.01, 1.01]).dominant_class_name == "brick"


def test_session_limit_and_voxel_cap(server_factory):
    _, port = server_factory(max_sessions=2)
    with MatmapClient(f"127.0.0.1:{port}") as client:
        capped = client.create_session(INTRINSICS, voxel_size_m=0.01, max_voxels=100)
        client.create_session(INTRINSICS)
        with pytest.raises(grpc.RpcError) as err:
            client.create_session(INTRINSICS)
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        rgb, depth = wall_frame(0)
        response = client.integrate_frame(capped, rgb, depth, camera_to_world=translation())
        assert response.integrated and 0 < response.stats.voxels <= 100


def test_concurrent_frames_of_one_session_all_integrate(server_factory):
    """Per-session locking: parallel IntegrateFrame calls of one session lose no update."""
    _, port = server_factory(max_concurrent_requests=4)
    with MatmapClient(f"127.0.0.1:{port}") as client:
        sid = client.create_session(INTRINSICS, voxel_size_m=0.05)
        rgb, depth = wall_frame(0)
        with futures.ThreadPoolExecutor(4) as pool:
            list(pool.map(lambda _: client.integrate_frame(sid, rgb, depth, camera_to_world=translation()), range(8)))
        info = client.list_sessions()[0]
        assert info.stats.frames_integrated == 8
        voxels = client.query_sphere(sid, [0, 0, 1], 0.1, return_voxels=True).voxels
        assert voxels and all(v.observations == 8 for v in voxels)


def test_settings_precedence_cli_over_env_over_defaults(monkeypatch, tmp_path):
    monkeypatch.setenv("MATMAP_PORT", "6000")
    monkeypatch.setenv("MATMAP_MAX_QUEUE", "3")
    monkeypatch.setenv("MATMAP_AUTH_TOKENS", '{"t1": "robot-1"}')
    settings = Settings.with_overrides(port=7000, max_queue=None, model_dir=tmp_path)
    assert settings.port == 7000            # flag beats env
    assert settings.max_queue == 3          # env beats default
    assert settings.max_sessions == 64      # default
    assert settings.tokens == {"t1": "robot-1"} and settings.model_dir == tmp_path
    with pytest.raises(ValueError, match="tls_key_file"):
        Settings(tls_cert_file=tmp_path / "x.pem")
    tokens_file = tmp_path / "tokens.json"
    tokens_file.write_text('{"t2": "robot-2"}')
    monkeypatch.setenv("MATMAP_AUTH_TOKENS_FILE", str(tokens_file))
    assert Settings.with_overrides(auth_token="t3").tokens == {"t1": "robot-1", "t2": "robot-2", "t3": "default"}
    tokens_file.write_text('["not", "a", "map"]')
    with pytest.raises(ValueError, match="auth_tokens_file"):
        Settings()


def test_usable_cpus_respects_affinity():
    import os
    assert 1 <= usable_cpus() <= len(os.sched_getaffinity(0))


def test_server_reflection_lists_the_services(running):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
    _, port = running
    with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
        stub = reflection_pb2_grpc.ServerReflectionStub(channel)
        request = reflection_pb2.ServerReflectionRequest(list_services="")
        response = next(iter(stub.ServerReflectionInfo(iter([request]), timeout=5)))
    names = {s.name for s in response.list_services_response.service}
    assert {"matmap.v1.Segmentation", "matmap.v1.Mapping", "grpc.health.v1.Health"} <= names
