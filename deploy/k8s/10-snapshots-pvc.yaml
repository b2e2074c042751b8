# Session snapshots shared by every mapping replica. ReadWriteMany, so that the replica a
# session moves to (scale-out, pod loss, rollout) can LoadSession what the old one saved.
# Needs an RWX storage class (NFS, CephFS, AWS EFS, Azure Files, GCP Filestore): set
# storageClassName to yours; the cluster default is often RWO only.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: matmap-snapshots
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap
    app.kubernetes.io/part-of: matmap
spec:
  accessModes: ["ReadWriteMany"]
  volumeMode: Filesystem
  resources:
    requests:
      storage: 50Gi
