"""Container HEALTHCHECK: ask matmap's grpc.health.v1 service whether it is SERVING.

Runs inside the image with the image's own venv (grpcio + grpcio-health-checking are runtime
dependencies), so the image needs no grpc_health_probe binary. Exit status 0 = SERVING,
1 = anything else (NOT_SERVING while the model loads or the server drains, unreachable,
deadline exceeded), as Docker's HEALTHCHECK expects.

Environment (the server's own variables where they exist):
  MATMAP_PORT                    gRPC port (default 50051)
  MATMAP_HEALTHCHECK_HOST        host to dial (default 127.0.0.1)
  MATMAP_HEALTHCHECK_SERVICE     service name to check ("" = the whole server)
  MATMAP_HEALTHCHECK_TIMEOUT_S   deadline of the call in seconds (default 3)
  MATMAP_TLS_CERT_FILE           when set the server speaks TLS: dial with TLS, trusting
                                 MATMAP_HEALTHCHECK_CA_FILE (default: the server certificate,
                                 right for a self-signed one), name MATMAP_HEALTHCHECK_SERVER_NAME
                                 (default localhost); for mutual TLS also
                                 MATMAP_HEALTHCHECK_CLIENT_CERT_FILE / _CLIENT_KEY_FILE.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def _channel(target: str) -> grpc.Channel:
    server_cert = os.environ.get("MATMAP_TLS_CERT_FILE")
    if not server_cert:
        return grpc.insecure_channel(target)
    ca_file = os.environ.get("MATMAP_HEALTHCHECK_CA_FILE", server_cert)
    client_cert = os.environ.get("MATMAP_HEALTHCHECK_CLIENT_CERT_FILE")
    client_key = os.environ.get("MATMAP_HEALTHCHECK_CLIENT_KEY_FILE")
    credentials = grpc.ssl_channel_credentials(
        root_certificates=Path(ca_file).read_bytes(),
        private_key=Path(client_key).read_bytes() if client_key else None,
        certificate_chain=Path(client_cert).read_bytes() if client_cert else None,
    )
    name = os.environ.get("MATMAP_HEALTHCHECK_SERVER_NAME", "localhost")
    return grpc.secure_channel(target, credentials,
                               options=[("grpc.ssl_target_name_override", name)])


def check() -> int:
    host = os.environ.get("MATMAP_HEALTHCHECK_HOST", "127.0.0.1")
    port = int(os.environ.get("MATMAP_PORT", "50051"))
    service = os.environ.get("MATMAP_HEALTHCHECK_SERVICE", "")
    timeout_s = float(os.environ.get("MATMAP_HEALTHCHECK_TIMEOUT_S", "3"))
    target = f"{host}:{port}"
    try:
        with _channel(target) as channel:
            reply = health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest(service=service), timeout=timeout_s)
    except grpc.RpcError as exc:
        print(f"unhealthy: {target}: {exc.code().name}: {exc.details()}", file=sys.stderr)
        return 1
    status = health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)
    if reply.status != health_pb2.HealthCheckResponse.SERVING:
        print(f"unhealthy: {target}: {status}", file=sys.stderr)
        return 1
    print(f"healthy: {target}: {status}")
    return 0


if __name__ == "__main__":
    raise SystemExit(check())
