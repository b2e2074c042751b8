# Prometheus for deploy/compose.yaml: scrapes matmap's metrics endpoint (prometheus_client on
# MATMAP_METRICS_PORT, 9100). In Kubernetes use the pods' prometheus.io/* annotations
# (deploy/k8s) or a PodMonitor instead.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

# matmap's alert rules (deploy/monitoring; relative to this file, mounted beside it in compose)
rule_files:
  - monitoring/alerts.yaml

scrape_configs:
  - job_name: matmap
    metrics_path: /metrics
    static_configs:
      - targets: ["matmap:9100"]
        labels:
          deployment: compose
  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
