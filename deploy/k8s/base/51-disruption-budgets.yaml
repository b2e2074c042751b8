# Voluntary disruptions (node drains, cluster upgrades) take one replica of each pool at a
# time; an evicted mapping replica drains and snapshots its sessions first (SIGTERM).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: matmap-mapping
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap
    app.kubernetes.io/component: mapping
    app.kubernetes.io/part-of: matmap
spec:
  maxUnavailable: 1
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: matmap
      app.kubernetes.io/component: mapping
