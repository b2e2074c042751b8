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
