"""Prometheus metrics of one server (own registry, so several servers can live in one test
process), served over HTTP by prometheus_client on `metrics_port`.

Names: matmap_requests_total{rpc}, matmap_request_failures_total{rpc,code},
matmap_request_seconds{rpc} (unary calls), matmap_stream_seconds{rpc} (streams, open to close),
matmap_stage_seconds{stage=decode|inference|integration|encode}, matmap_active_sessions,
matmap_voxels, matmap_queue_depth, matmap_inflight_requests, matmap_rejected_total{reason},
matmap_model_ready, matmap_build_info{version,model_id,arch}; the standard gRPC server metrics
(service/grpc_metrics.py: grpc_server_started_total, grpc_server_handled_total{grpc_code},
grpc_server_handling_seconds, grpc_server_stream_handling_seconds, ...); process_* (CPU, RSS,
open fds, start time), python_info and python_gc_* from prometheus_client's collectors.
"""
from __future__ import annotations

import threading
from contextlib import contextmanager
import time

from prometheus_client import (GC_COLLECTOR, PLATFORM_COLLECTOR, PROCESS_COLLECTOR, CollectorRegistry, Counter,
                               Gauge, Histogram, Info, start_http_server)

from matmap import __version__
from matmap.service.grpc_metrics import GrpcServerMetrics

_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
_STREAM_BUCKETS = (0.1, 0.5, 1.0, 5.0, 10.0, 30.0, 60.0, 300.0, 900.0, 3600.0, 14400.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("matmap_requests", "RPCs received", ["rpc"], registry=r)
        self.failures = Counter("matmap_request_failures", "RPCs that ended with a non-OK status",
                                ["rpc", "code"], registry=r)
        self.latency = Histogram("matmap_request_seconds", "Latency of unary RPCs", ["rpc"],
                                 buckets=_LATENCY_BUCKETS, registry=r)
        self.stream_latency = Histogram("matmap_stream_seconds", "Duration of streaming RPCs (open to close)",
                                        ["rpc"], buckets=_STREAM_BUCKETS, registry=r)
        self.stage = Histogram("matmap_stage_seconds", "Latency per processing stage", ["stage"],
                               buckets=_LATENCY_BUCKETS, registry=r)
        self.sessions = Gauge("matmap_active_sessions", "Open mapping sessions", registry=r)
        self.voxels = Gauge("matmap_voxels", "Voxels over all sessions", registry=r)
        self.queue_depth = Gauge("matmap_queue_depth", "Calls waiting for an inference slot", registry=r)
        self.inflight = Gauge("matmap_inflight_requests", "Calls holding an inference slot", registry=r)
        self.rejected = Counter("matmap_rejected", "Calls refused by admission control", ["reason"], registry=r)
        self.model_ready = Gauge("matmap_model_ready", "1 once the model is loaded and warmed", registry=r)
        self.build = Info("matmap_build", "Server version and the model it serves (model_id: sha256 prefix)",
                          registry=r)
        self.set_build()
        self.grpc = GrpcServerMetrics(r)
        # process_* (CPU seconds, RSS, fds, start time), python_info, python_gc_*: the default
        # registry's collectors, registered again on this server's own registry.
        for collector in (PROCESS_COLLECTOR, PLATFORM_COLLECTOR, GC_COLLECTOR):
            r.register(collector)
        self._http = None

    def set_build(self, model_id: str = "none", arch: str = "") -> None:
        """matmap_build_info: version always, model id and arch once the model is loaded."""
        self.build.info({"version": __version__, "model_id": model_id, "arch": arch})

    @contextmanager
    def time_stage(self, stage: str, timings: dict[str, float] | None = None):
        """Observe a stage's duration; also store it in `timings[stage + '_ms']` if given."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            elapsed = time.perf_counter() - t0
            self.stage.labels(stage).observe(elapsed)
            if timings is not None:
                timings[f"{stage}_ms"] = timings.get(f"{stage}_ms", 0.0) + elapsed * 1e3

    def serve_http(self, host: str, port: int) -> int:
        """Start the /metrics HTTP endpoint; returns the bound port (port 0 picks one)."""
        server, _thread = start_http_server(port, addr=host, registry=self.registry)
        self._http = server
        return int(server.server_port)

    def stop_http(self) -> None:
        if self._http is not None:
            server, self._http = self._http, None
            threading.Thread(target=server.shutdown, daemon=True).start()
            server.server_close()
