# Default deny in the namespace, then exactly the flows matmap needs:
#   robots -> gateway:8080 (gRPC)       gateway -> matmap pods:50051 (gRPC + health checks)
#   Prometheus (namespace `monitoring`) -> matmap pods:9100, gateway:9902 (metrics)
#   gateway -> cluster DNS (to resolve the headless Services)
# matmap pods themselves open no connections (snapshots go to a mounted volume).
# Kubelet probes come from the node and are not filtered by NetworkPolicy on common CNIs.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: default-deny
  namespace: matmap
  labels:
    app.kubernetes.io/part-of: matmap
spec:
  podSelector: {}
  policyTypes: ["Ingress", "Egress"]
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: matmap-server
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap
    app.kubernetes.io/part-of: matmap
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: matmap
  policyTypes: ["Ingress", "Egress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: matmap-gateway
      ports:
        - port: 50051
          protocol: TCP
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
      ports:
        - port: 9100
          protocol: TCP
  egress: []
