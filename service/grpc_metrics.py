"""Standard gRPC server metrics (the names of go-grpc-prometheus / py-grpc-prometheus), for every
RPC type, unary and streaming alike.

Why not py-grpc-prometheus 0.8.0: it runs with grpcio 1.85, but measured on a bidi stream it
records only msg_received/msg_sent: no grpc_server_started_total, grpc_server_handled_total or
handling time for any response-streaming RPC (StreamSegment, health Watch), and it reads the
private `context._state`. This interceptor records all four types through the public
`ServicerContext.code()`.

  grpc_server_started_total{grpc_type,grpc_service,grpc_method}
  grpc_server_handled_total{grpc_type,grpc_service,grpc_method,grpc_code}
  grpc_server_msg_received_total / grpc_server_msg_sent_total{grpc_type,grpc_service,grpc_method}
  grpc_server_handling_seconds{...}         unary RPCs only (latency buckets)
  grpc_server_stream_handling_seconds{...}  streaming RPCs only (a stream lasts seconds to hours)
grpc_type is unary | client_stream | server_stream | bidi_stream.
"""
from __future__ import annotations

import time
from typing import Callable, Iterator

import grpc
from prometheus_client import CollectorRegistry, Counter, Histogram

UNARY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
STREAM_BUCKETS = (0.1, 0.5, 1.0, 5.0, 10.0, 30.0, 60.0, 300.0, 900.0, 3600.0, 14400.0)
_LABELS = ("grpc_type", "grpc_service", "grpc_method")


class GrpcServerMetrics:
    def __init__(self, registry: CollectorRegistry) -> None:
        r = registry
        self.started = Counter("grpc_server_started", "RPCs started on the server", _LABELS, registry=r)
        self.handled = Counter("grpc_server_handled", "RPCs completed on the server, by status code",
                               _LABELS + ("grpc_code",), registry=r)
        self.received = Counter("grpc_server_msg_received", "Messages received from clients", _LABELS, registry=r)
        self.sent = Counter("grpc_server_msg_sent", "Messages sent to clients", _LABELS, registry=r)
        self.unary_seconds = Histogram("grpc_server_handling_seconds", "Handling time of unary RPCs",
                                       _LABELS, buckets=UNARY_BUCKETS, registry=r)
        self.stream_seconds = Histogram("grpc_server_stream_handling_seconds",
                                        "Duration of streaming RPCs (open to close)", _LABELS,
                                        buckets=STREAM_BUCKETS, registry=r)


def _grpc_type(request_streaming: bool, response_streaming: bool) -> str:
    if request_streaming and response_streaming:
        return "bidi_stream"
    return "client_stream" if request_streaming else "server_stream" if response_streaming else "unary"


def _code(context: grpc.ServicerContext, default: grpc.StatusCode) -> str:
    code = context.code()
    return (code if isinstance(code, grpc.StatusCode) else default).name


class GrpcMetricsInterceptor(grpc.ServerInterceptor):
    """Outermost interceptor: it also counts calls an inner interceptor (auth) refuses."""

    def __init__(self, metrics: GrpcServerMetrics) -> None:
        self.m = metrics

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        if handler is None:
            return None  # unknown method: grpc answers UNIMPLEMENTED, no per-method series
        service, _, method = handler_call_details.method[1:].rpartition("/")  # "/pkg.Service/Method"
        labels = (_grpc_type(handler.request_streaming, handler.response_streaming), service, method)
        for attr in ("unary_unary", "unary_stream", "stream_unary", "stream_stream"):
            behavior = getattr(handler, attr)
            if behavior is not None:
                wrap = self._wrap_streaming if handler.response_streaming else self._wrap_unary_response
                return handler._replace(**{attr: wrap(behavior, labels, handler.request_streaming)})
        return handler

    def _count_requests(self, requests: Iterator, labels: tuple[str, ...]) -> Iterator:
        received = self.m.received.labels(*labels)
        for request in requests:
            received.inc()
            yield request

    def _prepare(self, request, labels, request_streaming):
        self.m.started.labels(*labels).inc()
        if request_streaming:
            return self._count_requests(request, labels)
        self.m.received.labels(*labels).inc()
        return request

    def _wrap_unary_response(self, behavior: Callable, labels, request_streaming: bool) -> Callable:
        histogram = self.m.stream_seconds if request_streaming else self.m.unary_seconds

        def wrapped(request, context):
            request = self._prepare(request, labels, request_streaming)
            t0 = time.perf_counter()
            code = "UNKNOWN"
            try:
                response = behavior(request, context)
                code = _code(context, grpc.StatusCode.OK)
                if code == "OK":
                    self.m.sent.labels(*labels).inc()
                return response
            except BaseException:
                code = _code(context, grpc.StatusCode.UNKNOWN)
                raise
            finally:
                self.m.handled.labels(*labels, code).inc()
                histogram.labels(*labels).observe(time.perf_counter() - t0)
        return wrapped

    def _wrap_streaming(self, behavior: Callable, labels, request_streaming: bool) -> Callable:
        def wrapped(request, context):
            request = self._prepare(request, labels, request_streaming)
            t0 = time.perf_counter()
            code = "UNKNOWN"
            sent = self.m.sent.labels(*labels)
            try:
                for response in behavior(request, context):
                    sent.inc()
                    yield response
                code = _code(context, grpc.StatusCode.OK)
            except GeneratorExit:  # grpc stopped reading: the client went away
                code = _code(context, grpc.StatusCode.CANCELLED)
                raise
            except BaseException:
                code = _code(context, grpc.StatusCode.UNKNOWN)
                raise
            finally:
                self.m.handled.labels(*labels, code).inc()
                self.m.stream_seconds.labels(*labels).observe(time.perf_counter() - t0)
        return wrapped
