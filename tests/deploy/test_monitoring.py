"""deploy/monitoring: the alert rules and the Grafana dashboard load in their validators.

promtool (Debian package `prometheus`) checks the rules, runs their unit tests, and checks the
PromQL of every dashboard panel (as recording rules); without promtool those tests skip and the
structure tests below still run. Which series they name is checked against a live server's
/metrics in tests/service/test_observability.py.
"""
from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

MONITORING = Path(__file__).resolve().parents[2] / "deploy" / "monitoring"
RULES = MONITORING / "alerts.yaml"
DASHBOARD = MONITORING / "grafana-dashboard.json"
GRAFANA_VARS = {"$__rate_interval": "5m", "$__interval": "1m", "$instance": ".*"}


def rules() -> list[dict]:
    return [rule for group in yaml.safe_load(RULES.read_text())["groups"] for rule in group["rules"]]


def dashboard() -> dict:
    return json.loads(DASHBOARD.read_text())


def dashboard_exprs() -> list[str]:
    return [t["expr"] for p in dashboard()["panels"] for t in p["targets"]]


def concrete(expr: str) -> str:
    """A panel's PromQL with Grafana's variables replaced by what they expand to."""
    for var, value in GRAFANA_VARS.items():
        expr = expr.replace(var, value)
    return expr


_KEYWORDS = {"and", "or", "unless", "bool", "offset", "by", "without", "on", "ignoring", "group_left",
             "group_right", "inf", "nan"}


def metric_names(expr: str) -> set[str]:
    """Series names a PromQL expression reads (not functions, labels, keywords or numbers)."""
    e = re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)
    e = re.sub(r"\{[^}]*\}", " ", e)
    e = re.sub(r"\[[^\]]*\]", " ", e)
    e = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", " ", e)
    names = set()
    for m in re.finditer(r"(?<![\w.])[a-zA-Z_:][a-zA-Z0-9_:]*", e):
        if e[m.end():].lstrip().startswith("(") or m.group().lower() in _KEYWORDS:
            continue
        names.add(m.group())
    return names


def test_metric_names_parser():
    assert metric_names('histogram_quantile(0.95, sum by (le, x) (rate(a_bucket{m="x(y)"}[5m]))) > 5.4e9') == {"a_bucket"}
    assert metric_names("b / on (i) group_left c and d offset 5m") == {"b", "c", "d"}


def test_rules_structure():
    found = rules()
    assert len(found) >= 8
    names = [r["alert"] for r in found]
    assert len(names) == len(set(names))
    for rule in found:
        assert rule["labels"]["severity"] in {"critical", "warning"}, rule["alert"]
        assert rule["annotations"]["summary"] and len(rule["annotations"]["description"]) > 30
        assert metric_names(rule["expr"]), rule["alert"]


def test_dashboard_structure():
    d = dashboard()
    assert d["uid"] and d["schemaVersion"] >= 36 and d["title"] == "matmap"
    ids = [p["id"] for p in d["panels"]]
    assert len(ids) == len(set(ids)) >= 10
    variables = {v["name"]: v for v in d["templating"]["list"]}
    assert variables["datasource"]["type"] == "datasource" and variables["datasource"]["query"] == "prometheus"
    for panel in d["panels"]:
        assert panel["datasource"]["uid"] == "${datasource}", panel["title"]
        assert {"h", "w", "x", "y"} <= panel["gridPos"].keys() and panel["targets"], panel["title"]
        for target in panel["targets"]:
            assert target["refId"] and metric_names(concrete(target["expr"])), target
    # what the standard gRPC metrics are for: rates by code, unary and stream latency apart
    exprs = " ".join(dashboard_exprs())
    for name in ("grpc_server_handled_total", "grpc_server_handling_seconds_bucket",
                 "grpc_server_stream_handling_seconds_bucket", "process_resident_memory_bytes", "matmap_build_info"):
        assert name in exprs


def _promtool() -> str:
    exe = shutil.which("promtool")
    if exe is None:
        pytest.skip("promtool not installed (Debian: apt-get install prometheus); structure tests still ran")
    return exe


def test_promtool_check_rules():
    result = subprocess.run([_promtool(), "check", "rules", str(RULES)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and f"SUCCESS: {len(rules())} rules found" in result.stdout, result.stdout + result.stderr


def test_promtool_rule_unit_tests():
    result = subprocess.run([_promtool(), "test", "rules", str(MONITORING / "alerts.test.yaml")],
                            capture_output=True, text=True, timeout=60, cwd=MONITORING)
    assert result.returncode == 0 and "SUCCESS" in result.stdout + result.stderr, result.stdout + result.stderr


def test_promtool_parses_every_dashboard_query(tmp_path):
    exprs = dashboard_exprs()
    recording = {"groups": [{"name": "dashboard", "rules": [
        {"record": f"dashboard:panel_query_{i}", "expr": concrete(e)} for i, e in enumerate(exprs)]}]}
    path = tmp_path / "dashboard-rules.yaml"
    path.write_text(yaml.safe_dump(recording))
    result = subprocess.run([_promtool(), "check", "rules", str(path)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and f"SUCCESS: {len(exprs)} rules found" in result.stdout, result.stdout + result.stderr


def test_compose_prometheus_loads_the_rules():
    config = MONITORING.parent / "prometheus.yml"
    assert yaml.safe_load(config.read_text())["rule_files"] == ["monitoring/alerts.yaml"]
    compose = yaml.safe_load((MONITORING.parent / "compose.yaml").read_text())
    assert "./monitoring/alerts.yaml:/etc/prometheus/monitoring/alerts.yaml:ro" in compose["services"]["prometheus"]["volumes"]
    result = subprocess.run([_promtool(), "check", "config", str(config)], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0 and f"SUCCESS: {len(rules())} rules found" in result.stdout, result.stdout + result.stderr
