# Stateless segmentation replicas: Segment, StreamSegment, GetModelInfo, health and reflection.
# Any replica answers any call, so the gateway balances them by least requests and the
# autoscaler may add and remove them freely. They hold no sessions (the gateway never sends
# Mapping calls here), so their snapshot directory is a throw-away emptyDir.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: matmap-segmentation
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap
    app.kubernetes.io/component: segmentation
    app.kubernetes.io/part-of: matmap
    app.kubernetes.io/version: "0.1.0"
  annotations:
    checkov.io/skip1: CKV_K8S_43=The image is pinned by an immutable release tag here; the release step replaces it with the registry digest (kubectl set image ...@sha256, see deploy/README.md), a digest cannot be known before the image is built.
    checkov.io/skip2: CKV_K8S_35=The server reads MATMAP_AUTH_TOKENS through pydantic-settings environment variables only; the Secret is optional and never logged. Mount-as-file needs a settings source in service/config.py (noted for the service owner).
    checkov.io/skip3: CKV_K8S_15=IfNotPresent on purpose, robots and edge nodes are often offline, and the tag is an immutable release tag (the release step pins the digest), so a cached image is the same image; Always would make every restart depend on the registry.
spec:
  # No `replicas`: the HorizontalPodAutoscaler owns it (re-applying would reset it).
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: matmap
      app.kubernetes.io/component: segmentation
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: matmap
        app.kubernetes.io/component: segmentation
        app.kubernetes.io/part-of: matmap
        app.kubernetes.io/version: "0.1.0"
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      serviceAccountName: matmap
      automountServiceAccountToken: false
      # Drain (MATMAP_DRAIN_GRACE_S) of in-flight Segment calls.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: matmap
              app.kubernetes.io/component: segmentation
      containers:
        - name: matmap
          image: registry.example.com/matmap/matmap:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["--port", "50051", "--metrics-port", "9100"]
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9100
              protocol: TCP
          env:
            # onnxruntime's pool = the CPU limit (ORT ignores container quotas by itself).
            - name: MATMAP_INTRA_OP_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: matmap
                  resource: limits.cpu
                  divisor: "1"
            - name: MATMAP_MAX_CONCURRENT_REQUESTS
              value: "2"
            - name: MATMAP_MAX_QUEUE
              value: "8"
            # Sessions never reach this pool; keep the cap minimal in case one is misrouted.
            - name: MATMAP_MAX_SESSIONS
              value: "1"
            # SIGTERM: NOT_SERVING but still serving for 10 s (the gateway's health check,
            # 2 x 5 s, and the readiness probe drop the pod), then 20 s for in-flight calls.
            - name: MATMAP_DRAIN_NOTICE_S
              value: "10"
            - name: MATMAP_DRAIN_GRACE_S
              value: "20"
            - name: MATMAP_SNAPSHOT_DIR
              value: /var/lib/matmap/snapshots
            - name: MATMAP_LOG_JSON
              value: "true"
            # The pod listens on its IP (the gateway must reach it): explicit, and logged as a
            # warning while the optional matmap-auth Secret is absent. Ingress is limited to the
            # gateway by the matmap-server NetworkPolicy (docs/security.md).
            - name: MATMAP_ALLOW_INSECURE_REMOTE
              value: "true"
            - name: MATMAP_AUTH_TOKENS
              valueFrom:
                secretKeyRef:
                  name: matmap-auth
                  key: tokens
                  optional: true
          resources:
            # requests == limits: Guaranteed QoS; with the static CPU manager the ORT threads
            # get whole cores.
            requests:
              cpu: "2"
              memory: 3Gi
              ephemeral-storage: 256Mi
            limits:
              cpu: "2"
              memory: 3Gi
              ephemeral-storage: 512Mi
          # Native gRPC probes (grpc.health.v1, numeric port; no TLS: TLS ends at the gateway).
          # NOT_SERVING until the model is loaded and warmed: the startup probe allows 5 min.
          startupProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          # Kubelet stops liveness probes once the pod terminates, so draining is not killed.
          livenessProbe:
            grpc:
              port: 50051
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            preStop:
              # Let the gateway's DNS refresh and health check drop this pod before SIGTERM.
              exec:
                command: ["/bin/sleep", "5"]
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            privileged: false
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
            seccompProfile:
              type: RuntimeDefault
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            - name: snapshots
              mountPath: /var/lib/matmap/snapshots
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
        - name: snapshots
          emptyDir:
            sizeLimit: 64Mi
