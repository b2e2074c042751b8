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
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: matmap-gateway
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap-gateway
    app.kubernetes.io/part-of: matmap
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: matmap-gateway
  policyTypes: ["Ingress", "Egress"]
  ingress:
    # Robots: from anywhere the Service is reachable (narrow with ipBlock to the robots' CIDR).
    - ports:
        - port: 8080
          protocol: TCP
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: monitoring
      ports:
        - port: 9902
          protocol: TCP
  egress:
    - to:
        - podSelector:
            matchLabels:
              app.kubernetes.io/name: matmap
      ports:
        - port: 50051
          protocol: TCP
    - to:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: kube-system
          podSelector:
            matchLabels:
              k8s-app: kube-dns
      ports:
        - port: 53
          protocol: UDP
        - port: 53
          protocol: TCP
