"""The matmap gRPC server: servicers + health + reflection + metrics + auth + TLS + drain.

`create_server(settings) -> (MatmapServer, port)` builds and binds (port 0 picks a free port,
used by the tests); `MatmapServer.start()` starts serving and loads + warms the model in the
background: grpc.health.v1 says NOT_SERVING until then, SERVING after, NOT_SERVING again while
draining. `serve(settings)` is `matmap serve`: it installs SIGTERM/SIGINT handlers that drain
(NOT_SERVING for drain_notice_s while still serving, so balancers notice; then refuse new
calls, let in-flight calls finish within drain_grace_s, snapshot every session, exit 0; exit 1
with an ERROR log line naming the lost sessions when a snapshot or the manifest cannot be written).

Threading: grpc's synchronous server runs each call on a worker thread; onnxruntime and the
numpy-heavy mapper release the GIL, so there is no event loop to block. The pool is sized by
service.admission.worker_threads: everything the admission limits can let in (open streams,
inference and map calls running and queued) plus spare_threads, so health checks,
reflection and GetModelInfo always find a thread; grpc's own maximum_concurrent_rpcs (which
refuses every call, health included) is only a far-away backstop. Connections are bounded by
keepalive, max idle and max age (`server_options`); client streams by a read timeout
(service.streams).
"""
from __future__ import annotations

import logging
import signal
import sys
import threading
import time
from concurrent import futures
from pathlib import Path
from typing import Callable, Optional

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from matmap.client import message_size_options
from matmap.mapper.voxel_map import warm_up_kernels as warm_mapper_kernels
from matmap.v1 import mapping_pb2, mapping_pb2_grpc, segmentation_pb2, segmentation_pb2_grpc
from matmap.service import admission, budgets, heap, logs, readiness
from matmap.service import cli_errors, tracing
from matmap.service.auth import AuthInterceptor
from matmap.service.config import Settings
from matmap.service.handoff import FleetSettings
from matmap.service.inference import SegmenterEngine
from matmap.service.limiter import Limiter
from matmap.service.grpc_metrics import GrpcMetricsInterceptor
from matmap.service.metrics import Metrics
from matmap.service.mapping_servicer import MappingServicer
from matmap.service.rpc import ServiceState
from matmap.service.servicers import SegmentationServicer
from matmap.service.sessions import SessionManager
from matmap.service.snapshots import STALE_TMP_S, SnapshotLimits, clean_temp_files

log = logging.getLogger(__name__)

SERVICE_NAMES = (
    segmentation_pb2.DESCRIPTOR.services_by_name["Segmentation"].full_name,
    mapping_pb2.DESCRIPTOR.services_by_name["Mapping"].full_name,
)
EngineFactory = Callable[[Settings], SegmenterEngine]


def default_engine_factory(settings: Settings) -> SegmenterEngine:
    return SegmenterEngine(settings.model_dir, threads=settings.intra_op_threads or None,
                           spinning=settings.intra_op_spinning, stream_threads=settings.stream_inference_threads())


def server_options(settings: Settings) -> list[tuple[str, int]]:
    """Connection limits (grpc core channel arguments): pings find dead peers, idle
    connections are closed, old ones are asked to reconnect (GOAWAY) and cut after a grace."""
    ms = lambda seconds: int(seconds * 1000)  # noqa: E731
    options = message_size_options(settings.max_message_bytes) + [
        ("grpc.so_reuseport", 0),
        ("grpc.keepalive_time_ms", ms(settings.keepalive_time_s)),
        ("grpc.keepalive_timeout_ms", ms(settings.keepalive_timeout_s)),
        ("grpc.http2.max_pings_without_data", 0),
        # clients may ping every 10 s (grpc's default client keepalive is off; 10 s is generous)
        ("grpc.http2.min_ping_interval_without_data_ms", 10_000),
    ]
    if settings.max_connection_idle_s:
        options.append(("grpc.max_connection_idle_ms", ms(settings.max_connection_idle_s)))
    if settings.max_connection_age_s:
        options += [("grpc.max_connection_age_ms", ms(settings.max_connection_age_s)),
                    ("grpc.max_connection_age_grace_ms", ms(settings.max_connection_age_grace_s))]
    return options


def warn_if_insecure(settings: Settings) -> bool:
    """Log a warning when the server listens beyond loopback without client authentication
    (only possible with allow_insecure_remote, which the container image sets); True if so."""
    if not settings.insecure_remote:
        return False
    log.warning("insecure remote access", extra={"fields": {
        "host": settings.host, "metrics_host": settings.metrics_host,
        "why": "allow_insecure_remote is set and no client authentication is configured: any peer that "
               "reaches these ports can list, export and close every session; configure MATMAP_AUTH_TOKENS "
               "(and TLS), or keep the ports on a private network (docs/security.md)"}})
    return True


class _Background:
    """Run `fn` in a thread now; result() joins it and returns (or raises) what fn did."""

    def __init__(self, fn: Callable[[], float]) -> None:
        self._out: list = []
        self._thread = threading.Thread(target=self._run, args=(fn,), name="matmap-mapper-warmup", daemon=True)
        self._thread.start()

    def _run(self, fn) -> None:
        try:
            self._out.append((True, fn()))
        except BaseException as exc:  # noqa: BLE001 - re-raised in result()
            self._out.append((False, exc))

    def result(self) -> float:
        self._thread.join()
        ok, value = self._out[0]
        if not ok:
            raise value
        return value


class MatmapServer:
    def __init__(self, settings: Settings, *, engine_factory: Optional[EngineFactory] = None) -> None:
        self.settings = settings
        self.metrics = Metrics()
        # The memory ledger's capacity is set once the model is loaded (budget minus the RSS then).
        self.memory = budgets.MemoryLedger(0)
        self.limiter = Limiter(settings.max_concurrent_requests, settings.max_queue, self.metrics,
                               memory=self.memory)
        self.map_limiter = Limiter(settings.max_concurrent_map_requests, settings.max_map_queue, self.metrics,
                                   settings=("max_concurrent_map_requests", "max_map_queue"), memory=self.memory,
                                   publish=False)
        self.state = ServiceState(settings=settings, metrics=self.metrics, limiter=self.limiter,
                                  map_limiter=self.map_limiter, quotas=admission.Quotas(settings, self.metrics),
                                  memory=self.memory)
        if settings.live_view:  # refuse at start, not at the first frame, when rerun-sdk is missing
            from matmap.service.live_view import _rerun
            _rerun()
        self._engine_factory = engine_factory or default_engine_factory
        self.health = health.HealthServicer(experimental_non_blocking=True,
                                            experimental_thread_pool=futures.ThreadPoolExecutor(max_workers=2))
        for name in ("",) + SERVICE_NAMES:
            self.health.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        workers = admission.worker_threads(settings)
        tokens = settings.tokens
        # Outermost first: gRPC metrics (so refused calls count too), tracing (OTEL_* only), auth.
        interceptors: list = [GrpcMetricsInterceptor(self.metrics.grpc)]
        interceptors += tracing.server_interceptors()  # [] unless OTEL_* configures tracing
        if tokens:
            interceptors.append(AuthInterceptor(tokens))
        self.grpc_server = grpc.server(
            futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="matmap-rpc"),
            interceptors=interceptors,
            options=server_options(settings),
            maximum_concurrent_rpcs=4 * workers)  # backstop only: admission refuses long before
        segmentation = SegmentationServicer(self.state)
        segmentation_pb2_grpc.add_SegmentationServicer_to_server(segmentation, self.grpc_server)
        mapping_pb2_grpc.add_MappingServicer_to_server(MappingServicer(self.state, segmentation), self.grpc_server)
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.grpc_server)
        reflection.enable_server_reflection(
            SERVICE_NAMES + (health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME),
            self.grpc_server)
        address = f"{settings.host}:{settings.port}"
        if settings.tls_enabled:
            credentials = grpc.ssl_server_credentials(
                [(Path(settings.tls_key_file).read_bytes(), Path(settings.tls_cert_file).read_bytes())],
                root_certificates=Path(settings.tls_client_ca_file).read_bytes() if settings.tls_client_ca_file else None,
                require_client_auth=settings.tls_client_ca_file is not None)
            self.port = self.grpc_server.add_secure_port(address, credentials)
        else:
            self.port = self.grpc_server.add_insecure_port(address)
        if self.port == 0:
            raise RuntimeError(f"cannot bind gRPC port {address}")
        self.metrics_port: Optional[int] = None
        self.stopped = threading.Event()
        self.snapshots: dict[str, str] = {}
        self._drain_lock = threading.Lock()
        self.exit_code = 0   # serve()'s: 1 when a shutdown could not save every session
        self._sweeper_stop = threading.Event()
        # closed and evicted sessions' memory goes back to the OS (glibc keeps it otherwise: service.heap)
        self.heap = heap.Trimmer()
        self._sessions_seen = 0
        self._sessions_seen_lock = threading.Lock()

    # ------------------------------------------------------------------ lifecycle
    def start(self, *, load_in_background: bool = True) -> "MatmapServer":
        self.grpc_server.start()
        if self.settings.metrics_port:
            self.metrics_port = self.metrics.serve_http(self.settings.metrics_host, self.settings.metrics_port)
        # /readyz for HAProxy-style health checks (service.readiness; None when readiness_port is 0)
        self.readiness = readiness.serve(self.settings.metrics_host, self.settings.readiness_port, self.state)
        log.info("listening", extra={"fields": {"host": self.settings.host, "port": self.port,
                                                "metrics_host": self.settings.metrics_host,
                                                "metrics_port": self.metrics_port,
                                                "tls": self.settings.tls_enabled,
                                                "mtls": self.settings.tls_client_ca_file is not None,
                                                "auth": bool(self.settings.tokens),
                                                "threads": admission.worker_threads(self.settings)}})
        warn_if_insecure(self.settings)
        try:  # temp files of saves a crash interrupted (old enough not to be another replica's)
            clean_temp_files(Path(self.settings.snapshot_dir))
        except OSError as exc:
            log.warning("snapshot folder not cleaned", extra={"fields": {"error": str(exc)}})
        if load_in_background:
            threading.Thread(target=self._load_model, name="matmap-model-loader", daemon=True).start()
        else:
            self._load_model()
        threading.Thread(target=self._sweep, name="matmap-session-sweeper", daemon=True).start()
        return self

    def _load_model(self) -> None:
        t0 = time.perf_counter()
        try:
            # the mapper's numba kernels: ~1-3 s from the (shipped) cache, ~40 s when they must
            # compile; loaded beside the model (onnxruntime releases the GIL) so the first
            # IntegrateFrame does not pay it (health stays NOT_SERVING meanwhile)
            mapper = _Background(warm_mapper_kernels) if self.settings.warmup else None
            engine = self._engine_factory(self.settings)
            mapper_warm_s = mapper.result() if mapper is not None else 0.0
            rss_before_warmup = budgets.process_rss_bytes()  # the ORT warm-up's own growth
            warm_s = engine.warmup((self.settings.working_width, self.settings.working_height)) \
                if self.settings.warmup else 0.0
            warm_bytes = max(0, budgets.process_rss_bytes() - rss_before_warmup)
        except Exception as exc:  # stays NOT_SERVING; GetModelInfo says why
            self.state.load_error = f"{type(exc).__name__}: {exc}"
            log.exception("model load failed", extra={"fields": {"model_dir": str(self.settings.model_dir)}})
            return
        self._size_memory_budget(warm_bytes)
        self.state.sessions = SessionManager(
            engine.classes, max_sessions=self.settings.max_sessions, session_ttl_s=self.settings.session_ttl_s,
            snapshot_dir=self.settings.snapshot_dir, snapshot_on_evict=self.settings.snapshot_on_evict,
            max_sessions_per_client=self.settings.max_sessions_per_client, memory=self.memory,
            price=self._session_price, on_change=self._sessions_changed,
            snapshot_limits=SnapshotLimits(max_bytes=self.settings.max_snapshot_bytes,
                                           max_voxels=self.settings.default_max_voxels,
                                           max_pixels=self.settings.max_pixels),
            max_tsdf_blocks=self.settings.max_tsdf_blocks, fleet=FleetSettings.from_settings(self.settings))
        if self.settings.live_view:
            from matmap.service.live_view import LiveViewPublisher
            self.state.live_view = LiveViewPublisher(self.settings.live_view, engine.classes, engine.palette,
                                                     map_every_s=self.settings.live_view_map_every_s)
        self.state.engine = engine
        self.state.ready.set()
        self.metrics.model_ready.set(1)
        self.metrics.set_build(model_id=engine.model_sha256[:12], arch=engine.arch)
        if not self.state.draining:
            for name in ("",) + SERVICE_NAMES:
                self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        log.info("model ready", extra={"fields": {"load_s": round(time.perf_counter() - t0, 3),
                                                  "warmup_s": round(warm_s, 3),
                                                  "mapper_warmup_s": round(mapper_warm_s, 3), "arch": engine.arch}})

    def _size_memory_budget(self, warm_bytes: int) -> None:
        """Capacity of the memory ledger: the budget minus what the process holds with the model
        loaded and warmed (its arenas stay allocated)."""
        s = self.settings
        budget = s.memory_budget_bytes or budgets.default_memory_budget()
        baseline = budgets.process_rss_bytes()
        self.memory.capacity = max(0, budget - baseline)
        fields = {"memory_budget_bytes": budget, "baseline_rss_bytes": baseline,
                  "ledger_capacity_bytes": self.memory.capacity,
                  "warmup_rss_bytes": warm_bytes}
        log.info("memory budget", extra={"fields": fields})
        if self.memory.capacity < s.max_request_bytes:
            log.warning("memory budget below max_request_bytes", extra={"fields": {
                **fields, "max_request_bytes": s.max_request_bytes,
                "why": "calls estimated above the capacity are refused; raise memory_budget_bytes"}})

    def _sessions_changed(self) -> None:
        """SessionManager's hook after a create, load, close or eviction: when sessions went
        away, trim the heap (service.heap) once their memory is freed."""
        sessions = self.state.sessions
        count = sessions.count() if sessions is not None else 0
        with self._sessions_seen_lock:
            fewer, self._sessions_seen = count < self._sessions_seen, count
        if fewer:
            self.heap.request()

    def _session_price(self, config) -> int:
        """A session's memory reservation: its maximum size (service.budgets.session_bytes)."""
        from matmap.v1 import mapping_pb2
        k = config.intrinsics
        return budgets.session_bytes(int(config.max_voxels),
                                     tsdf_blocks=self.settings.max_tsdf_blocks if config.enable_tsdf else 0,
                                     depth_pixels=k.width * k.height,
                                     odometry=config.pose_source == mapping_pb2.POSE_SOURCE_ODOMETRY)

    def wait_ready(self, timeout_s: float | None = None) -> bool:
        return self.state.ready.wait(timeout_s)

    def _sweep(self) -> None:
        interval = max(0.05, min(30.0, self.settings.session_ttl_s / 4))
        last_clean = time.monotonic()
        while not self._sweeper_stop.wait(interval):
            sessions = self.state.sessions
            if sessions is None:
                continue
            try:
                if time.monotonic() - last_clean > STALE_TMP_S / 2:
                    last_clean = time.monotonic()
                    sessions.clean_temp_files()
                sessions.evict_idle()
                self.metrics.sessions.set(sessions.count())
                self.metrics.voxels.set(sessions.total_voxels())
            except Exception:
                log.exception("session sweep failed")

    def drain(self, grace_s: float | None = None) -> dict[str, str]:
        """Graceful shutdown: NOT_SERVING, refuse new calls, let in-flight calls finish (up to
        grace_s), snapshot every session, stop. Returns session_id -> snapshot_id.

        Always ends stopped (so the process exits), whatever fails; `exit_code` is 1 and an
        ERROR line names the sessions when a session could not be saved (its map is lost) or
        the shutdown manifest could not be written."""
        with self._drain_lock:
            if self.stopped.is_set():
                return self.snapshots
            try:
                self._drain(self.settings.drain_grace_s if grace_s is None else grace_s)
            except Exception as exc:  # noqa: BLE001 - logged; the process must still exit
                self.exit_code = 1
                log.exception("drain failed", extra={"fields": {"error": str(exc)}})
            finally:
                self._sweeper_stop.set()
                try:
                    self.metrics.stop_http()
                except Exception:  # noqa: BLE001
                    log.exception("metrics server did not stop")
                self._close_live_view()
                self.stopped.set()
            log.log(logging.INFO if self.exit_code == 0 else logging.ERROR, "stopped",
                    extra={"fields": {"snapshots": len(self.snapshots), "exit_code": self.exit_code}})
            return self.snapshots

    def _drain(self, grace_s: float) -> None:
        log.info("draining", extra={"fields": {"grace_s": grace_s, "notice_s": self.settings.drain_notice_s}})
        self.state.draining = True
        self.health.enter_graceful_shutdown()  # NOT_SERVING: balancers stop sending new calls
        time.sleep(self.settings.drain_notice_s)  # ... give them time to notice, still serving
        self.grpc_server.stop(grace_s).wait()  # refuse new calls, in-flight ones get grace_s
        self._sweeper_stop.set()
        sessions = self.state.sessions
        if sessions is None:
            return
        if not self.settings.snapshot_on_shutdown:
            if sessions.count():
                log.warning("sessions not snapshotted (snapshot_on_shutdown is off)",
                            extra={"fields": {"sessions": sessions.count()}})
            return
        self.snapshots = sessions.snapshot_all()
        failures = dict(sessions.shutdown_failures)
        if failures:
            self.exit_code = 1
            lost = sorted(sid for sid in failures if sid != "manifest")
            log.error("shutdown incomplete: sessions could not be snapshotted and are lost"
                      if lost else "shutdown incomplete: the shutdown manifest was not written",
                      extra={"fields": {"lost_sessions": lost, "saved": len(self.snapshots),
                                        "errors": failures}})

    def stop(self, grace_s: float = 0.0) -> None:
        """Stop without snapshots (tests, bench)."""
        self.state.draining = True
        self.health.enter_graceful_shutdown()
        self.grpc_server.stop(grace_s).wait()
        self._sweeper_stop.set()
        self.metrics.stop_http()
        if self.state.sessions is not None:
            self.state.sessions.stop()  # fleet agent (its leases expire)
        readiness.stop(getattr(self, "readiness", None))
        self._close_live_view()
        self.stopped.set()

    def _close_live_view(self) -> None:
        if self.state.live_view is not None:
            try:
                self.state.live_view.close()
            except Exception:  # noqa: BLE001 - a viewer problem never blocks a shutdown
                log.exception("live view did not close")


def create_server(settings: Settings, *, engine_factory: Optional[EngineFactory] = None) -> tuple[MatmapServer, int]:
    """Build and bind the server (not started); returns it and the bound gRPC port."""
    server = MatmapServer(settings, engine_factory=engine_factory)
    return server, server.port


def serve(settings: Settings) -> int:
    """`matmap serve`: run until SIGTERM/SIGINT, then drain; returns the exit code."""
    logs.configure(settings.log_level, settings.log_json)
    heap.limit_arenas(settings.malloc_arena_max)  # before grpc and onnxruntime start their threads
    server, port = create_server(settings)
    server.start()

    def on_signal(signum, _frame):
        log.info("signal", extra={"fields": {"signal": signal.Signals(signum).name}})
        threading.Thread(target=server.drain, name="matmap-drain", daemon=True).start()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    while not server.stopped.wait(0.5):
        if server.state.load_error:  # without its model the server would stay NOT_SERVING forever
            print(f"matmap: error: cannot load the model from {settings.model_dir}: {server.state.load_error}",
                  file=sys.stderr, flush=True)
            server.stop()
            return cli_errors.MODEL
    return server.exit_code
