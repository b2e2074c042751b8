# Segmentation is stateless: scale quickly on CPU (onnxruntime keeps its threads busy, so CPU
# tracks load). Mapping replicas hold sessions: every change of the replica set moves about
# 1/N of the sessions on the hash ring (each then reloads its snapshot), so scale up one pod
# at a time and scale down slowly.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: matmap-segmentation
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap
    app.kubernetes.io/component: segmentation
    app.kubernetes.io/part-of: matmap
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: matmap-segmentation
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
      policies:
        - type: Percent
          value: 100
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: matmap-mapping
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap
    app.kubernetes.io/component: mapping
    app.kubernetes.io/part-of: matmap
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: matmap-mapping
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
    - type: Resource
      resource:
        name: memory
        target:
          type: Utilization
          averageUtilization: 75
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 60
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
    scaleDown:
      stabilizationWindowSeconds: 1800
      policies:
        - type: Pods
          value: 1
          periodSeconds: 600
