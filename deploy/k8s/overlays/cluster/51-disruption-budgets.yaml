# Voluntary disruptions take one replica of each pool at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: matmap-segmentation
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap
    app.kubernetes.io/component: segmentation
    app.kubernetes.io/part-of: matmap
spec:
  maxUnavailable: 1
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: matmap
      app.kubernetes.io/component: segmentation
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: matmap-gateway
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap-gateway
    app.kubernetes.io/component: gateway
    app.kubernetes.io/part-of: matmap
spec:
  maxUnavailable: 1
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: matmap-gateway
      app.kubernetes.io/component: gateway
