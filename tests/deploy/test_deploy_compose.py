"""deploy/compose.yaml + deploy/prometheus.yml: Prometheus scrapes the port and path the
server really serves metrics on, and the container runs as the Kubernetes pods do."""
from __future__ import annotations

from pathlib import Path

import yaml

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def _compose() -> dict:
    return yaml.safe_load((DEPLOY / "compose.yaml").read_text())


def test_prometheus_scrapes_matmap_metrics_port():
    compose = _compose()
    prometheus = yaml.safe_load((DEPLOY / "prometheus.yml").read_text())
    (job,) = [j for j in prometheus["scrape_configs"] if j["job_name"] == "matmap"]
    targets = [t for sc in job["static_configs"] for t in sc["targets"]]
    assert targets == ["matmap:9100"] and job["metrics_path"] == "/metrics"
    host, port = targets[0].split(":")
    assert host in compose["services"]
    # the image's MATMAP_METRICS_PORT, not overridden in compose
    assert "MATMAP_METRICS_PORT" not in compose["services"]["matmap"].get("environment", {})
    assert f"MATMAP_METRICS_PORT={port}" in (DEPLOY / "Dockerfile").read_text().replace(" ", "")
    volumes = compose["services"]["prometheus"]["volumes"]
    assert "./prometheus.yml:/etc/prometheus/prometheus.yml:ro" in volumes
    assert "--config.file=/etc/prometheus/prometheus.yml" in compose["services"]["prometheus"]["command"]


def test_compose_matmap_service_is_hardened_and_builds_the_dockerfile():
    svc = _compose()["services"]["matmap"]
    assert svc["build"] == {"context": "..", "dockerfile": "deploy/Dockerfile"}
    assert svc["read_only"] is True and svc["cap_drop"] == ["ALL"]
    assert "no-new-privileges:true" in svc["security_opt"]
    assert svc["user"] == "10001:10001"
    assert any(t.startswith("/tmp") for t in svc["tmpfs"])
    assert any(v.endswith(":/var/lib/matmap/snapshots") for v in svc["volumes"])
    assert int(svc["environment"]["MATMAP_INTRA_OP_THREADS"]) == svc["cpus"]
    # auth is off by default: gRPC published on the host's loopback only, and the container's
    # all-interfaces bind is explicit (the server logs a warning while no token is set)
    assert "127.0.0.1:50051:50051" in svc["ports"] and "50051:50051" not in svc["ports"]
    assert svc["environment"]["MATMAP_ALLOW_INSECURE_REMOTE"] == "true"
    from matmap.service.config import Settings

    fields = Settings.model_fields
    drain_s = fields["drain_notice_s"].default + fields["drain_grace_s"].default
    assert int(svc["stop_grace_period"].rstrip("s")) >= drain_s + 10  # + time to write snapshots
    for name, service in _compose()["services"].items():
        image = service["image"]
        assert ":" in image and not image.endswith(":latest"), name
