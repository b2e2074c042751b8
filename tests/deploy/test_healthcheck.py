"""deploy/healthcheck.py (the image's HEALTHCHECK) against an in-process grpc.health.v1 server:
exit 0 only for SERVING, 1 for NOT_SERVING / nothing listening, over plain and TLS channels."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from concurrent import futures
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

SCRIPT = Path(__file__).resolve().parents[2] / "deploy" / "healthcheck.py"


def _start(credentials=None):
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    servicer = health.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(servicer, server)
    address = "127.0.0.1:0"
    port = server.add_secure_port(address, credentials) if credentials else server.add_insecure_port(address)
    server.start()
    return server, servicer, port


def _check(port: int, **extra: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MATMAP_")}
    env |= {"MATMAP_PORT": str(port), "MATMAP_HEALTHCHECK_TIMEOUT_S": "2", **extra}
    return subprocess.run([sys.executable, str(SCRIPT)], capture_output=True, text=True, env=env, timeout=60)


def test_exit_status_follows_serving_status():
    server, servicer, port = _start()
    try:
        servicer.set("", health_pb2.HealthCheckResponse.NOT_SERVING)
        result = _check(port)
        assert result.returncode == 1 and "NOT_SERVING" in result.stderr
        servicer.set("", health_pb2.HealthCheckResponse.SERVING)
        result = _check(port)
        assert result.returncode == 0 and "SERVING" in result.stdout
        # an unknown service name is NOT_FOUND, i.e. unhealthy
        result = _check(port, MATMAP_HEALTHCHECK_SERVICE="no.such.Service")
        assert result.returncode == 1 and "NOT_FOUND" in result.stderr
    finally:
        server.stop(0)
    result = _check(port)  # nothing listens any more
    assert result.returncode == 1 and "UNAVAILABLE" in result.stderr


def test_tls_server_is_checked_over_tls(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("needs the openssl command to make a test certificate")
    cert, key = tmp_path / "server.crt", tmp_path / "server.key"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
                    "-subj", "/CN=localhost", "-addext", "subjectAltName=DNS:localhost",
                    "-keyout", str(key), "-out", str(cert)], check=True, capture_output=True, timeout=60)
    credentials = grpc.ssl_server_credentials([(key.read_bytes(), cert.read_bytes())])
    server, servicer, port = _start(credentials)
    try:
        servicer.set("", health_pb2.HealthCheckResponse.SERVING)
        result = _check(port, MATMAP_TLS_CERT_FILE=str(cert), MATMAP_TLS_KEY_FILE=str(key))
        assert result.returncode == 0, result.stderr
        result = _check(port)  # plaintext against a TLS port fails
        assert result.returncode == 1
    finally:
        server.stop(0)
