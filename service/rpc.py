"""What every servicer shares: `ServiceState` and the `rpc` wrapper (one public module, so the
Segmentation and Mapping servicers import it instead of each other's private helpers).

Every handler is wrapped by `rpc`, the ONE place where domain errors (service.errors) become
gRPC statuses, where requests, failures and latency are counted and where one structured log
line per call is written; `time_remaining`, `check_deadline` and `stage_timings` are the small
helpers the handlers use around admission and fusion.
"""
from __future__ import annotations

import functools
import inspect
import logging
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import grpc

from matmap.v1 import segmentation_pb2
from matmap.service import admission, budgets, model_ref, streams
from matmap.service.auth import SESSION_HEADER
from matmap.service.config import Settings
from matmap.service.errors import abort as abort_with_details
from matmap.service.errors import Cancelled, DeadlineExceeded, MatmapError, Unavailable, domain_error, status_of
from matmap.service.inference import SegmenterEngine
from matmap.service.limiter import Limiter
from matmap.service.metrics import Metrics
from matmap.service.sessions import SessionManager

log = logging.getLogger("matmap.service.servicers")  # the log lines keep their logger name


@dataclass
class ServiceState:
    """What the servicers share; `engine`/`sessions` are set once the model is loaded."""

    settings: Settings
    metrics: Metrics
    limiter: Limiter
    engine: Optional[SegmenterEngine] = None
    sessions: Optional[SessionManager] = None
    load_error: str = ""
    ready: threading.Event = field(default_factory=threading.Event)
    draining: bool = False
    map_limiter: Optional[Limiter] = None           # map calls: query, export, save, load, create, close
    quotas: Optional[admission.Quotas] = None       # per-client calls and streams, open streams
    memory: Optional[budgets.MemoryLedger] = None   # set once the model is loaded (capacity after it)
    live_view: Optional[Any] = None                 # service.live_view.LiveViewPublisher (Settings.live_view)

    def client_key(self, context) -> str:
        return admission.client_key(context, self.settings.tokens)

    def require_engine(self) -> SegmenterEngine:
        if self.engine is None or not self.ready.is_set():
            raise Unavailable("model not loaded yet" + (f": {self.load_error}" if self.load_error else ""))
        return self.engine

    def require_sessions(self) -> SessionManager:
        self.require_engine()
        assert self.sessions is not None
        return self.sessions


def time_remaining(context: grpc.ServicerContext) -> float | None:
    remaining = context.time_remaining()
    return None if remaining is None or remaining > 1e7 else remaining


def check_deadline(context: grpc.ServicerContext, stage: str) -> None:
    remaining = time_remaining(context)
    if remaining is not None and remaining <= 0:
        raise DeadlineExceeded(f"deadline passed before {stage}")


def rpc(name: str) -> Callable:
    """Wrap a handler (plain or generator): status mapping, metrics, one log line."""

    def decorate(method: Callable) -> Callable:
        def finish(self, context, t0: float, exc: BaseException | None, *, abort: bool = True,
                   stream: bool = False, session: str = "") -> None:
            # A client that cancelled or whose deadline passed is logged as CANCELLED /
            # DEADLINE_EXCEEDED (what it saw), whatever the handler made of the broken call.
            if exc is None or not isinstance(exc, MatmapError):
                exc = streams.gone(context) or exc
            code, message = (grpc.StatusCode.OK, "") if exc is None else status_of(exc)
            if exc is not None:
                if domain_error(exc) is None:  # a bug (mapper typed errors are the client's)
                    log.error("unhandled error", exc_info=exc, extra={"fields": {"rpc": name}})
                self.state.metrics.failures.labels(name, code.name).inc()
            elapsed = time.perf_counter() - t0
            metrics = self.state.metrics
            (metrics.stream_latency if stream else metrics.latency).labels(name).observe(elapsed)
            fields = {"rpc": name, "code": code.name, "ms": round(elapsed * 1e3, 2), "peer": context.peer()}
            session = session or _session_header(context)
            if session:
                fields["session"] = session
            if exc is not None:
                fields["error"] = message
            log.log(logging.INFO if exc is None else logging.WARNING, "rpc", extra={"fields": fields})
            if exc is not None and abort:
                abort_with_details(context, exc)  # google.rpc.Status details (service.errors)

        def quota(self, context):
            """The per-client call (and stream) quota, held for the whole call (service.admission)."""
            quotas = self.state.quotas
            return quotas.call(name, self.state.client_key(context)) if quotas is not None else _no_quota()

        if inspect.isgeneratorfunction(method):
            @functools.wraps(method)
            def stream_wrapper(self, request, context):
                t0 = time.perf_counter()
                self.state.metrics.requests.labels(name).inc()
                try:
                    with quota(self, context):
                        for message in method(self, request, context):
                            model_ref.stamp(message, self.state.engine)  # the model id in every response
                            yield message
                except GeneratorExit:  # grpc stopped reading: the client went away mid-stream
                    finish(self, context, t0, streams.gone(context) or Cancelled("the client stopped reading"),
                           abort=False, stream=True)
                    raise
                except Exception as exc:  # noqa: BLE001 - mapped to a status in finish()
                    finish(self, context, t0, exc, stream=True)
                    return
                finish(self, context, t0, None, stream=True)
            return stream_wrapper

        @functools.wraps(method)
        def wrapper(self, request, context):
            t0 = time.perf_counter()
            self.state.metrics.requests.labels(name).inc()
            # a message is a unary request; an iterator of them a client stream (IntegrateFrames)
            stream = not hasattr(request, "DESCRIPTOR")
            session = "" if stream else str(getattr(request, "session_id", "") or "")
            try:
                with quota(self, context):
                    response = method(self, request, context)
            except Exception as exc:  # noqa: BLE001 - mapped to a status in finish()
                finish(self, context, t0, exc, stream=stream, session=session)
                return None
            finish(self, context, t0, None, stream=stream, session=session)
            model_ref.stamp(response, self.state.engine)  # the model id in every response (issue 15)
            return response
        return wrapper
    return decorate


@contextmanager
def _no_quota():
    yield


def _session_header(context: grpc.ServicerContext) -> str:
    """The session id the client library sends on every Mapping call (streams included)."""
    for key, value in context.invocation_metadata() or ():
        if key == SESSION_HEADER:
            return str(value)[:64]
    return ""


def stage_timings(values: dict[str, float], t0: float) -> segmentation_pb2.StageTimings:
    return segmentation_pb2.StageTimings(decode_ms=values.get("decode_ms", 0.0),
                                         inference_ms=values.get("inference_ms", 0.0),
                                         integration_ms=values.get("integration_ms", 0.0),
                                         total_ms=(time.perf_counter() - t0) * 1e3)
