"""Observability of a real server: /metrics after a few RPCs of every type (standard gRPC server
metrics, process_*, build_info, unary vs stream histograms), the session id in `rpc` log lines,
and OpenTelemetry spans (in-memory exporter) when the otel extra is installed."""
from __future__ import annotations

import json
import logging
import urllib.request

import grpc
import pytest
from prometheus_client.parser import text_string_to_metric_families

from svc_fixtures import tiny_model_dir  # noqa: F401 (fixture)
from svc_helpers import INTRINSICS, make_settings, start_server, translation, wall_frame
from svc_tiny_model import palette_image

from matmap import __version__
from matmap.service import logs, tracing
from matmap.client import MatmapClient


def _samples(port: int) -> dict[str, list]:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    out: dict[str, list] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            out.setdefault(sample.name, []).append(sample)
    return out


def _value(samples, name, **labels) -> float:
    found = [s.value for s in samples.get(name, []) if labels.items() <= s.labels.items()]
    assert len(found) == 1, (name, labels, [s.labels for s in samples.get(name, [])])
    return found[0]


@pytest.fixture()
def server(tiny_model_dir, tmp_path):  # noqa: F811
    server, port = start_server(make_settings(tiny_model_dir, tmp_path / "snap"))
    assert server.wait_ready(30), server.state.load_error
    yield server, port
    server.stop()


def _traffic(port: int) -> str:
    with MatmapClient(f"127.0.0.1:{port}", timeout_s=30) as client:
        client.segment(palette_image(0, 30, 40))
        client.segment(palette_image(1, 30, 40))
        assert len(list(client.stream_segment([palette_image(0, 30, 40)] * 3))) == 3
        sid = client.create_session(INTRINSICS)
        rgb, depth = wall_frame(0)
        client.integrate_frames(sid, [(rgb, depth, translation())] * 2)
        with pytest.raises(grpc.RpcError) as err:
            client.query_box("f" * 32, [0, 0, 0], [1, 1, 1])
        assert err.value.code() == grpc.StatusCode.NOT_FOUND
        return sid


def test_standard_grpc_process_and_build_metrics(server):
    srv, port = server
    _traffic(port)
    s = _samples(srv.metrics_port)
    seg, mapping = "matmap.v1.Segmentation", "matmap.v1.Mapping"
    # unary: started, handled by code, handling-time histogram
    assert _value(s, "grpc_server_started_total", grpc_type="unary", grpc_service=seg, grpc_method="Segment") == 2
    assert _value(s, "grpc_server_handled_total", grpc_method="Segment", grpc_code="OK") == 2
    assert _value(s, "grpc_server_handled_total", grpc_service=mapping, grpc_method="QueryRegion",
                  grpc_code="NOT_FOUND") == 1
    assert _value(s, "grpc_server_handling_seconds_count", grpc_method="Segment") == 2
    # streams: counted too (py-grpc-prometheus 0.8.0 does not), with their own histogram
    assert _value(s, "grpc_server_handled_total", grpc_type="bidi_stream", grpc_method="StreamSegment",
                  grpc_code="OK") == 1
    assert _value(s, "grpc_server_msg_received_total", grpc_method="StreamSegment") == 3
    assert _value(s, "grpc_server_msg_sent_total", grpc_method="StreamSegment") == 3
    assert _value(s, "grpc_server_handled_total", grpc_type="client_stream", grpc_method="IntegrateFrames",
                  grpc_code="OK") == 1
    assert _value(s, "grpc_server_stream_handling_seconds_count", grpc_method="IntegrateFrames") == 1
    assert not [x for x in s["grpc_server_handling_seconds_count"] if x.labels["grpc_type"] != "unary"]
    assert not [x for x in s["grpc_server_stream_handling_seconds_count"] if x.labels["grpc_type"] == "unary"]
    # matmap's own histograms split the same way
    assert _value(s, "matmap_request_seconds_count", rpc="Segment") == 2
    assert _value(s, "matmap_stream_seconds_count", rpc="StreamSegment") == 1
    assert _value(s, "matmap_stream_seconds_count", rpc="IntegrateFrames") == 1
    assert not [x for x in s.get("matmap_request_seconds_count", []) if x.labels["rpc"] in ("StreamSegment", "IntegrateFrames")]
    # process and build
    assert _value(s, "process_resident_memory_bytes") > 10e6
    assert _value(s, "process_cpu_seconds_total") > 0 and _value(s, "process_open_fds") > 0
    build = _value(s, "matmap_build_info", version=__version__)
    (labels,) = [x.labels for x in s["matmap_build_info"]]
    assert build == 1 and len(labels["model_id"]) == 12 and labels["model_id"] == srv.state.engine.model_sha256[:12]


def test_rpc_log_lines_carry_the_session_id(server, capsys):
    _, port = server
    logs.configure("INFO", json_lines=True)  # a handler on capsys' stderr, removed below
    try:
        sid = _traffic(port)
    finally:
        matmap_log = logging.getLogger("matmap")
        for handler in [h for h in matmap_log.handlers if getattr(h, "_matmap", False)]:
            matmap_log.removeHandler(handler)
    lines = [json.loads(line) for line in capsys.readouterr().err.splitlines() if line.startswith("{")]
    rpc = [line for line in lines if line.get("msg") == "rpc"]
    by_rpc = {}
    for line in rpc:
        by_rpc.setdefault(line["rpc"], []).append(line)
    assert by_rpc["IntegrateFrames"][0]["session"] == sid  # a client stream: from the header
    assert by_rpc["CreateSession"][0]["session"] == sid
    assert by_rpc["QueryRegion"][0]["session"] == "f" * 32 and by_rpc["QueryRegion"][0]["code"] == "NOT_FOUND"
    assert "session" not in by_rpc["Segment"][0]


def test_tracing_is_off_without_otel_variables():
    assert not tracing.enabled({})
    assert not tracing.enabled({"OTEL_EXPORTER_OTLP_ENDPOINT": "http://c:4317", "OTEL_SDK_DISABLED": "true"})
    assert not tracing.enabled({"OTEL_EXPORTER_OTLP_ENDPOINT": "http://c:4317", "OTEL_TRACES_EXPORTER": "none"})
    assert tracing.enabled({"OTEL_EXPORTER_OTLP_TRACES_ENDPOINT": "http://c:4317"})
    assert tracing.server_interceptor({}) is None


def test_otel_spans_of_rpcs(tiny_model_dir, tmp_path, monkeypatch):  # noqa: F811
    pytest.importorskip("opentelemetry.instrumentation.grpc", reason="otel extra not installed (pip install '.[otel]')")
    from opentelemetry.sdk.trace import TracerProvider
    from opentelemetry.sdk.trace.export import SimpleSpanProcessor
    from opentelemetry.sdk.trace.export.in_memory_span_exporter import InMemorySpanExporter

    exporter = InMemorySpanExporter()
    provider = TracerProvider()
    provider.add_span_processor(SimpleSpanProcessor(exporter))
    monkeypatch.setenv("OTEL_EXPORTER_OTLP_ENDPOINT", "http://127.0.0.1:1")
    monkeypatch.setattr(tracing, "_make_provider", lambda env: provider)
    srv, port = start_server(make_settings(tiny_model_dir, tmp_path / "snap"))
    try:
        assert srv.wait_ready(30), srv.state.load_error
        with MatmapClient(f"127.0.0.1:{port}", timeout_s=30) as client:
            client.segment(palette_image(0, 30, 40))
            with pytest.raises(grpc.RpcError):
                client.query_box("f" * 32, [0, 0, 0], [1, 1, 1])
    finally:
        srv.stop()
    spans = {span.name: span for span in exporter.get_finished_spans()}
    assert "/matmap.v1.Segmentation/Segment" in spans, sorted(spans)
    seg = spans["/matmap.v1.Segmentation/Segment"]
    assert seg.attributes["rpc.service"] == "matmap.v1.Segmentation" and seg.attributes["rpc.method"] == "Segment"
    assert seg.attributes["rpc.grpc.status_code"] == grpc.StatusCode.OK.value[0]
    query = spans["/matmap.v1.Mapping/QueryRegion"]
    # service.errors ends calls with abort_with_status (rich details), which the instrumentation
    # does not record by itself: service/tracing.py's status interceptor does
    assert query.attributes["rpc.grpc.status_code"] == grpc.StatusCode.NOT_FOUND.value[0]
    assert query.status.status_code.name == "ERROR" and "NOT_FOUND" in query.status.description


def _exported_names(port: int) -> set[str]:
    """Every series name /metrics can carry, also of families with no sample yet (a labelled
    counter nothing has incremented, such as matmap_rejected_total)."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    suffixes = {"counter": ("_total", "_created"), "histogram": ("_bucket", "_count", "_sum", "_created"),
                "summary": ("_count", "_sum", "_created"), "info": ("_info",)}
    names = set()
    for family in text_string_to_metric_families(text):
        names.add(family.name)
        names.update(family.name + s for s in suffixes.get(family.type, ()))
        names.update(s.name for s in family.samples)
    return names


def test_alert_rules_and_dashboard_name_only_exported_series(server):
    """deploy/monitoring must not alert on or plot a series this server does not export."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "deploy"))
    import test_monitoring as monitoring

    srv, port = server
    _traffic(port)
    exported = _exported_names(srv.metrics_port)
    prometheus_made = {"up"}  # added by Prometheus per scrape target
    named = {n for rule in monitoring.rules() for n in monitoring.metric_names(rule["expr"])}
    panel = {n for e in monitoring.dashboard_exprs() for n in monitoring.metric_names(monitoring.concrete(e))}
    assert len(named) >= 6 and len(panel) >= 12
    assert not (named | panel) - exported - prometheus_made, sorted((named | panel) - exported - prometheus_made)
