# The gateway: Envoy in front of both pools, the one gRPC address of matmap.
#   /matmap.v1.Mapping/*  -> mapping pool, RING_HASH on the `x-matmap-session` header: every
#                            call of one session reaches the same replica (the client library
#                            sends the header on every Mapping call, CreateSession included,
#                            with the session id it chose), so sessions stay sticky across
#                            connections, robots and gateway replicas.
#   everything else       -> segmentation pool, LEAST_REQUEST per call (not per connection).
# Both clusters resolve the headless Services to pod IPs and health-check each pod with
# grpc.health.v1, so warming-up or draining pods leave the ring within seconds; the ring then
# remaps only that pod's sessions. Plain HTTP/2 (h2c) inside the cluster; terminate TLS here
# for robots outside it (deploy/README.md).
apiVersion: v1
kind: ConfigMap
metadata:
  name: matmap-gateway
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap-gateway
    app.kubernetes.io/component: gateway
    app.kubernetes.io/part-of: matmap
data:
  envoy.yaml: |
    admin:
      address:
        socket_address: {address: 127.0.0.1, port_value: 9901}
    static_resources:
      listeners:
        - name: grpc
          address:
            socket_address: {address: 0.0.0.0, port_value: 8080}
          filter_chains:
            - filters:
                - name: envoy.filters.network.http_connection_manager
                  typed_config:
                    "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                    stat_prefix: matmap
                    codec_type: AUTO
                    use_remote_address: true
                    # Streams (StreamSegment, IntegrateFrames, ExportMap) may run for hours;
                    # a stream that sends nothing for 5 minutes is dropped.
                    stream_idle_timeout: 300s
                    request_timeout: 0s
                    http2_protocol_options:
                      max_concurrent_streams: 128
                      initial_stream_window_size: 4194304
                      initial_connection_window_size: 16777216
                    route_config:
                      name: matmap
                      virtual_hosts:
                        - name: matmap
                          domains: ["*"]
                          # Buffer a whole frame (540x960 RGB-D is ~2.6 MiB) so it can be retried.
                          per_request_buffer_limit_bytes: 8388608
                          routes:
                            - match: {prefix: "/matmap.v1.Mapping/"}
                              route:
                                cluster: mapping
                                timeout: 0s
                                max_stream_duration: {grpc_timeout_header_max: 0s}
                                hash_policy:
                                  - header: {header_name: x-matmap-session}
                                    terminal: true
                                # UNAVAILABLE comes from a replica that is shutting down, or that
                                # no longer holds the session (handed over, lease lost) and did
                                # not fuse the frame; retrying is safe (frames carry sequences).
                                # With MATMAP_FLEET=1 the replica that gets a session it does not
                                # hold takes it over from the shared snapshots itself (lease +
                                # fencing epoch, docs/fleet.md): no NOT_FOUND, no client resume.
                                # Same behaviour as deploy/haproxy (tests/fleet runs that one).
                                retry_policy:
                                  retry_on: "connect-failure,refused-stream,unavailable"
                                  num_retries: 3
                                  retry_back_off: {base_interval: 0.1s, max_interval: 1s}
                                  retry_host_predicate:
                                    - name: envoy.retry_host_predicates.previous_hosts
                                      typed_config:
                                        "@type": type.googleapis.com/envoy.extensions.retry.host.previous_hosts.v3.PreviousHostsPredicate
                                  host_selection_retry_max_attempts: 3
                            - match: {prefix: "/"}
                              route:
                                cluster: segmentation
                                timeout: 0s
                                max_stream_duration: {grpc_timeout_header_max: 0s}
                                retry_policy:
                                  retry_on: "connect-failure,refused-stream,unavailable,resource-exhausted"
                                  num_retries: 2
                                  retry_host_predicate:
                                    - name: envoy.retry_host_predicates.previous_hosts
                                      typed_config:
                                        "@type": type.googleapis.com/envoy.extensions.retry.host.previous_hosts.v3.PreviousHostsPredicate
                                  host_selection_retry_max_attempts: 3
                    http_filters:
                      - name: envoy.filters.http.router
                        typed_config:
                          "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
        # Probes and Prometheus: /ready (Envoy's own state) and /stats/prometheus (admin).
        - name: ops
          address:
            socket_address: {address: 0.0.0.0, port_value: 9902}
          filter_chains:
            - filters:
                - name: envoy.filters.network.http_connection_manager
                  typed_config:
                    "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
                    stat_prefix: ops
                    codec_type: AUTO
                    route_config:
                      name: ops
                      virtual_hosts:
                        - name: ops
                          domains: ["*"]
                          routes:
                            - match: {path: "/stats/prometheus"}
                              route: {cluster: admin}
                    http_filters:
                      - name: envoy.filters.http.health_check
                        typed_config:
                          "@type": type.googleapis.com/envoy.extensions.filters.http.health_check.v3.HealthCheck
                          pass_through_mode: false
                          headers:
                            - name: ":path"
                              string_match: {exact: "/ready"}
                      - name: envoy.filters.http.router
                        typed_config:
                          "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router
      clusters:
        - name: mapping
          type: STRICT_DNS
          dns_lookup_family: V4_ONLY
          dns_refresh_rate: 5s
          respect_dns_ttl: false
          connect_timeout: 2s
          lb_policy: RING_HASH
          ring_hash_lb_config:
            minimum_ring_size: 4096
            maximum_ring_size: 65536
          common_lb_config:
            # Never route sessions to unhealthy (draining) hosts, even if most are unhealthy.
            healthy_panic_threshold: {value: 0.0}
          typed_extension_protocol_options:
            envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
              "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
              explicit_http_config:
                http2_protocol_options:
                  initial_stream_window_size: 4194304
                  initial_connection_window_size: 16777216
          health_checks:
            - timeout: 2s
              interval: 5s
              unhealthy_threshold: 2
              healthy_threshold: 1
              no_traffic_interval: 5s
              grpc_health_check: {}
          load_assignment:
            cluster_name: mapping
            endpoints:
              - lb_endpoints:
                  - endpoint:
                      address:
                        socket_address:
                          # Short names: resolved in the pod's own namespace (DNS search path), so
                          # kustomize `namespace:` alone moves the whole deployment.
                          address: matmap-mapping-headless
                          port_value: 50051
        - name: segmentation
          type: STRICT_DNS
          dns_lookup_family: V4_ONLY
          dns_refresh_rate: 5s
          respect_dns_ttl: false
          connect_timeout: 2s
          lb_policy: LEAST_REQUEST
          typed_extension_protocol_options:
            envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
              "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
              explicit_http_config:
                http2_protocol_options:
                  initial_stream_window_size: 4194304
                  initial_connection_window_size: 16777216
          health_checks:
            - timeout: 2s
              interval: 5s
              unhealthy_threshold: 2
              healthy_threshold: 1
              no_traffic_interval: 5s
              grpc_health_check: {}
          load_assignment:
            cluster_name: segmentation
            endpoints:
              - lb_endpoints:
                  - endpoint:
                      address:
                        socket_address:
                          address: matmap-segmentation-headless
                          port_value: 50051
        - name: admin
          type: STATIC
          connect_timeout: 1s
          load_assignment:
            cluster_name: admin
            endpoints:
              - lb_endpoints:
                  - endpoint:
                      address:
                        socket_address: {address: 127.0.0.1, port_value: 9901}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: matmap-gateway
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap-gateway
    app.kubernetes.io/component: gateway
    app.kubernetes.io/part-of: matmap
  annotations:
    checkov.io/skip1: CKV_K8S_43=Envoy is pinned by its immutable release tag; pin the digest of your mirror at release (deploy/README.md), it is not knowable offline.
    checkov.io/skip3: CKV_K8S_15=IfNotPresent on purpose, robots and edge nodes are often offline, and the tag is an immutable release tag (the release step pins the digest), so a cached image is the same image; Always would make every restart depend on the registry.
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: matmap-gateway
      app.kubernetes.io/component: gateway
  template:
    metadata:
      labels:
        app.kubernetes.io/name: matmap-gateway
        app.kubernetes.io/component: gateway
        app.kubernetes.io/part-of: matmap
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9902"
        prometheus.io/path: /stats/prometheus
    spec:
      serviceAccountName: matmap-gateway
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 65532
        runAsGroup: 65532
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: matmap-gateway
      containers:
        - name: envoy
          image: envoyproxy/envoy:distroless-v1.37.2
          imagePullPolicy: IfNotPresent
          command: ["/usr/local/bin/envoy"]
          args: ["-c", "/etc/envoy/envoy.yaml", "--log-level", "info", "--drain-time-s", "20"]
          ports:
            - name: grpc
              containerPort: 8080
              protocol: TCP
            - name: ops
              containerPort: 9902
              protocol: TCP
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
              ephemeral-storage: 64Mi
            limits:
              cpu: "1"
              memory: 512Mi
              ephemeral-storage: 128Mi
          readinessProbe:
            httpGet:
              path: /ready
              port: 9902
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /ready
              port: 9902
            periodSeconds: 10
            failureThreshold: 3
          securityContext:
            runAsNonRoot: true
            runAsUser: 65532
            runAsGroup: 65532
            privileged: false
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
            seccompProfile:
              type: RuntimeDefault
          volumeMounts:
            - name: config
              mountPath: /etc/envoy
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: config
          configMap:
            name: matmap-gateway
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
