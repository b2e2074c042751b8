# Session snapshots (SIGTERM drains and snapshots every session here; LoadSession reads them).
# The base claims a plain ReadWriteOnce volume of the cluster's default class; the overlays set
# what their site needs: edge a node-local volume, cluster a ReadWriteMany class shared by
# every mapping replica.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: matmap-snapshots
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap
    app.kubernetes.io/part-of: matmap
spec:
  accessModes: ["ReadWriteOnce"]
  volumeMode: Filesystem
  resources:
    requests:
      storage: 50Gi
