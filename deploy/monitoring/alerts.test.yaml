# promtool unit tests of alerts.yaml: `promtool test rules alerts.test.yaml`.
rule_files: [alerts.yaml]
evaluation_interval: 1m
tests:
  - interval: 1m
    input_series:
      - series: 'grpc_server_handled_total{instance="a",job="matmap",grpc_code="OK",grpc_method="Segment"}'
        values: '0+90x20'
      - series: 'grpc_server_handled_total{instance="a",job="matmap",grpc_code="INTERNAL",grpc_method="Segment"}'
        values: '0+10x20'
      - series: 'matmap_model_ready{instance="b",job="matmap"}'
        values: '0x10'
      - series: 'process_resident_memory_bytes{instance="a",job="matmap"}'
        values: '1e9x20'
    alert_rule_test:
      - eval_time: 16m
        alertname: MatmapServerErrors
        exp_alerts:
          - exp_labels: {severity: warning, instance: a}
            exp_annotations:
              summary: "10% of RPCs on a end in a server-side error"
              description: "INTERNAL/UNKNOWN are bugs (the log has 'unhandled error'); UNAVAILABLE/DEADLINE_EXCEEDED mean overload or draining."
      - eval_time: 6m
        alertname: MatmapModelNotReady
        exp_alerts:
          - exp_labels: {severity: critical, instance: b, job: matmap}
            exp_annotations:
              summary: "matmap b has no model loaded after 5 minutes"
              description: "Health stays NOT_SERVING: check the model directory (MATMAP_MODEL_DIR) and the 'model load failed' log line."
      - eval_time: 16m
        alertname: MatmapMemoryNearLimit
        exp_alerts: []
