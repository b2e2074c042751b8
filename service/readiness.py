"""HTTP readiness for load balancers: GET /readyz is 200 while this replica should get calls,
503 while the model loads or the server drains.

Why HTTP beside gRPC health: HAProxy (deploy/haproxy) and most L7 balancers check HTTP, not
grpc.health.v1; the answer follows the same state (ServiceState.ready and .draining), so a
draining replica leaves the balancer's pool during drain_notice_s while it still serves.
GET /livez is 200 while the process answers. Off unless readiness_port is set.
"""
from __future__ import annotations

import logging
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Optional

log = logging.getLogger(__name__)


def status(state: Any) -> tuple[int, bytes]:
    """(HTTP status, body) of /readyz for a ServiceState."""
    if getattr(state, "draining", False):
        return 503, b"draining\n"
    if not state.ready.is_set():
        return 503, b"loading\n"
    return 200, b"ready\n"


def serve(host: str, port: int, state: Any) -> Optional[ThreadingHTTPServer]:
    """Start the endpoint on a daemon thread (port 0: off, returns None)."""
    if not port:
        return None

    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - http.server's name
            if self.path.split("?")[0] == "/readyz":
                code, body = status(state)
            elif self.path.split("?")[0] == "/livez":
                code, body = 200, b"alive\n"
            else:
                code, body = 404, b"not found\n"
            self.send_response(code)
            self.send_header("Content-Type", "text/plain")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args) -> None:  # health checks every few hundred ms: no access log
            pass

    server = ThreadingHTTPServer((host, port), Handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, name="matmap-readiness", daemon=True).start()
    log.info("readiness endpoint", extra={"fields": {"host": host, "port": server.server_port, "path": "/readyz"}})
    return server


def stop(server: Optional[ThreadingHTTPServer]) -> None:
    if server is not None:
        threading.Thread(target=server.shutdown, daemon=True).start()
        server.server_close()
