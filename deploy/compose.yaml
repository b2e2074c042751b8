# matmap + Prometheus on one machine (a robot computer or a workstation).
#   docker compose -f deploy/compose.yaml up --build
# gRPC on localhost:50051, Prometheus UI on localhost:9090 (scraping matmap:9100/metrics).
# The container runs like the Kubernetes pods: non-root, read-only root filesystem, no
# capabilities, writable /tmp (tmpfs) and a snapshot volume; SIGTERM drains and snapshots.
name: matmap

services:
  matmap:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: matmap:0.1.0
    restart: unless-stopped
    ports:
      # Host loopback only: auth is off until MATMAP_AUTH_TOKEN(S) is set (docs/security.md);
      # publish "50051:50051" to reach it from robots once tokens (and TLS) are configured.
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:9100:9100"
    environment:
      MATMAP_INTRA_OP_THREADS: "2"   # = cpus below: onnxruntime ignores the quota by itself
      MATMAP_MAX_CONCURRENT_REQUESTS: "2"
      MATMAP_SNAPSHOT_DIR: /var/lib/matmap/snapshots
      MATMAP_LOG_JSON: "true"
      # The image listens on all container interfaces; explicit here too (a warning is logged
      # while no token is configured). Memory budget: 80% of mem_limit unless
      # MATMAP_MEMORY_BUDGET_BYTES says otherwise.
      MATMAP_ALLOW_INSECURE_REMOTE: "true"
      # Optional: MATMAP_AUTH_TOKEN, MATMAP_TLS_CERT_FILE / MATMAP_TLS_KEY_FILE (mount them).
    cpus: 2
    mem_limit: 6g
    read_only: true
    tmpfs:
      - /tmp:size=256m,mode=1777
    volumes:
      - snapshots:/var/lib/matmap/snapshots
    user: "10001:10001"
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true
    # Longer than MATMAP_DRAIN_GRACE_S (20 s) + writing the session snapshots.
    stop_grace_period: 60s
    # The image's HEALTHCHECK (grpc.health.v1 via deploy/healthcheck.py) applies.

  prometheus:
    image: prom/prometheus:v3.5.0
    restart: unless-stopped
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
    ports:
      - "127.0.0.1:9090:9090"
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./monitoring/alerts.yaml:/etc/prometheus/monitoring/alerts.yaml:ro
      - prometheus-data:/prometheus
    read_only: true
    cap_drop: [ALL]
    security_opt:
      - no-new-privileges:true
    depends_on:
      matmap:
        condition: service_started

volumes:
  snapshots: {}
  prometheus-data: {}
