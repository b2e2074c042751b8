# The gateway: robots -> 8080, Prometheus -> 9902; out: matmap pods :50051 and cluster DNS.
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
