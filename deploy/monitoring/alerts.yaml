# Prometheus alert rules for matmap (load with `rule_files:`; checked by `promtool check rules`
# and `promtool test rules alerts.test.yaml` in tests/deploy/test_monitoring.py). Every series
# named here is exported by the server's /metrics, except `up`, which Prometheus adds per target.
# Thresholds follow deploy/k8s: 2 CPUs and 6 GiB per mapping pod, admission queue of 8.
groups:
  - name: matmap.availability
    rules:
      - alert: MatmapTargetDown
        expr: up{job=~".*matmap.*"} == 0
        for: 2m
        labels: {severity: critical}
        annotations:
          summary: "matmap target {{ $labels.instance }} is not scraped"
          description: "Prometheus cannot reach /metrics of {{ $labels.instance }} for 2 minutes: the pod is down or its metrics port is blocked."
      - alert: MatmapModelNotReady
        expr: matmap_model_ready == 0
        for: 5m
        labels: {severity: critical}
        annotations:
          summary: "matmap {{ $labels.instance }} has no model loaded after 5 minutes"
          description: "Health stays NOT_SERVING: check the model directory (MATMAP_MODEL_DIR) and the 'model load failed' log line."
      - alert: MatmapRestarting
        expr: changes(process_start_time_seconds[30m]) > 2
        labels: {severity: warning}
        annotations:
          summary: "matmap {{ $labels.instance }} restarted {{ $value }} times in 30 minutes"
          description: "Crash loop or OOM kills: look at the pod's last state and process_resident_memory_bytes."
  - name: matmap.traffic
    rules:
      - alert: MatmapServerErrors
        expr: |
          sum by (instance) (rate(grpc_server_handled_total{grpc_code=~"INTERNAL|UNKNOWN|DATA_LOSS|UNAVAILABLE|DEADLINE_EXCEEDED"}[5m]))
            / sum by (instance) (rate(grpc_server_handled_total[5m])) > 0.05
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "{{ $value | humanizePercentage }} of RPCs on {{ $labels.instance }} end in a server-side error"
          description: "INTERNAL/UNKNOWN are bugs (the log has 'unhandled error'); UNAVAILABLE/DEADLINE_EXCEEDED mean overload or draining."
      - alert: MatmapSegmentLatencyHigh
        expr: |
          histogram_quantile(0.95, sum by (instance, le) (rate(grpc_server_handling_seconds_bucket{grpc_method="Segment"}[5m]))) > 0.5
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "Segment p95 on {{ $labels.instance }} is {{ $value | humanizeDuration }}"
          description: "The shipped model takes ~70 ms at 500x500 on 2 cores; p95 over 0.5 s means CPU starvation or oversized images."
      - alert: MatmapAdmissionRejecting
        expr: sum by (instance) (rate(matmap_rejected_total[5m])) > 1
        for: 10m
        labels: {severity: warning}
        annotations:
          summary: "matmap {{ $labels.instance }} refuses {{ $value | humanize }} calls/s (admission control)"
          description: "Queue full, memory budget or client quotas (label reason): add replicas or lower client rates."
      - alert: MatmapQueueBacklog
        expr: avg_over_time(matmap_queue_depth[10m]) > 4
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "On average {{ $value | humanize }} calls wait for an inference slot on {{ $labels.instance }}"
          description: "Sustained queueing: the pool is short of CPU (MATMAP_MAX_CONCURRENT_REQUESTS slots busy)."
  - name: matmap.resources
    rules:
      - alert: MatmapMemoryNearLimit
        expr: process_resident_memory_bytes{job=~".*matmap.*"} > 5.4e9
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "matmap {{ $labels.instance }} holds {{ $value | humanize1024 }}B, 90% of a 6 GiB limit"
          description: "Sessions and voxel maps fill memory: the memory budget refuses new sessions first; close idle ones or add mapping replicas."
