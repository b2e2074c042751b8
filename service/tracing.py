"""Optional OpenTelemetry tracing of every RPC (the `otel` extra), configured only by the standard
OTEL_* environment variables: off unless OTEL_EXPORTER_OTLP_ENDPOINT or
OTEL_EXPORTER_OTLP_TRACES_ENDPOINT is set (and OTEL_SDK_DISABLED / OTEL_TRACES_EXPORTER=none do
not turn it off). The OTLP exporter itself reads the rest (headers, protocol, certificates,
OTEL_SERVICE_NAME, OTEL_RESOURCE_ATTRIBUTES). Nothing of opentelemetry is imported otherwise.
"""
from __future__ import annotations

import logging
import os
from typing import Mapping, Optional

log = logging.getLogger(__name__)

ENDPOINT_VARS = ("OTEL_EXPORTER_OTLP_ENDPOINT", "OTEL_EXPORTER_OTLP_TRACES_ENDPOINT")


def enabled(env: Mapping[str, str] = os.environ) -> bool:
    if env.get("OTEL_SDK_DISABLED", "").strip().lower() == "true":
        return False
    if env.get("OTEL_TRACES_EXPORTER", "").strip().lower() == "none":
        return False
    return any(env.get(name, "").strip() for name in ENDPOINT_VARS)


def _make_provider(env: Mapping[str, str]):
    """A TracerProvider exporting over OTLP (gRPC, or HTTP when OTEL_EXPORTER_OTLP_PROTOCOL says so)."""
    from opentelemetry.sdk.resources import Resource
    from opentelemetry.sdk.trace import TracerProvider
    from opentelemetry.sdk.trace.export import BatchSpanProcessor

    protocol = (env.get("OTEL_EXPORTER_OTLP_TRACES_PROTOCOL") or env.get("OTEL_EXPORTER_OTLP_PROTOCOL") or "grpc")
    if protocol.startswith("http"):
        from opentelemetry.exporter.otlp.proto.http.trace_exporter import OTLPSpanExporter
    else:
        from opentelemetry.exporter.otlp.proto.grpc.trace_exporter import OTLPSpanExporter
    # Resource.create() merges OTEL_SERVICE_NAME / OTEL_RESOURCE_ATTRIBUTES over this default.
    resource = Resource.create({"service.name": env.get("OTEL_SERVICE_NAME") or "matmap"})
    provider = TracerProvider(resource=resource)
    provider.add_span_processor(BatchSpanProcessor(OTLPSpanExporter()))
    return provider


def _record_status(context) -> None:
    """Put the call's status on the active (server) span: opentelemetry-instrumentation-grpc
    0.66 records context.abort() but not abort_with_status(), which service.errors uses for
    rich error details, so a NOT_FOUND span read OK without this."""
    import grpc
    from opentelemetry import trace
    from opentelemetry.semconv.trace import SpanAttributes
    from opentelemetry.trace import Status, StatusCode

    raw = getattr(context, "_servicer_context", context)
    code = raw.code() if hasattr(raw, "code") else None
    if isinstance(code, grpc.StatusCode) and code != grpc.StatusCode.OK:
        span = trace.get_current_span()
        span.set_attribute(SpanAttributes.RPC_GRPC_STATUS_CODE, code.value[0])
        span.set_status(Status(StatusCode.ERROR, f"{code.name}: {raw.details() or ''}"))


class _StatusInterceptor:
    """Inside the OpenTelemetry interceptor: after a handler ends in an error, _record_status."""

    def __new__(cls):
        import grpc

        class Interceptor(grpc.ServerInterceptor):
            def intercept_service(self, continuation, details):
                handler = continuation(details)
                if handler is None:
                    return None
                for attr in ("unary_unary", "unary_stream", "stream_unary", "stream_stream"):
                    behavior = getattr(handler, attr)
                    if behavior is not None:
                        wrap = _wrap_stream if handler.response_streaming else _wrap_unary
                        return handler._replace(**{attr: wrap(behavior)})
                return handler

        return Interceptor()


def _wrap_unary(behavior):
    def wrapped(request, context):
        try:
            return behavior(request, context)
        except BaseException:
            _record_status(context)
            raise
    return wrapped


def _wrap_stream(behavior):
    def wrapped(request, context):
        try:
            yield from behavior(request, context)
        except BaseException:
            _record_status(context)
            raise
    return wrapped


def server_interceptors(env: Mapping[str, str] = os.environ) -> list:
    """[OpenTelemetry's server interceptor, the status recorder] when tracing is configured."""
    otel = server_interceptor(env)
    return [] if otel is None else [otel, _StatusInterceptor()]


def server_interceptor(env: Mapping[str, str] = os.environ) -> Optional[object]:
    """The OpenTelemetry gRPC server interceptor when tracing is configured, else None. A
    configured endpoint without the extra installed logs one warning and serves untraced."""
    if not enabled(env):
        return None
    try:
        from opentelemetry.instrumentation.grpc import server_interceptor as otel_interceptor
        provider = _make_provider(env)
    except ImportError as exc:
        log.warning("OTEL_* tracing configured but the otel extra is not installed: serving untraced",
                    extra={"fields": {"error": str(exc), "fix": "pip install 'matmap[otel]'"}})
        return None
    log.info("tracing on", extra={"fields": {"endpoint": next(env[n] for n in ENDPOINT_VARS if env.get(n))}})
    return otel_interceptor(tracer_provider=provider)
