# A cluster: an Envoy gateway in front of a sticky mapping pool and a stateless segmentation
# pool, both autoscaled, snapshots on a ReadWriteMany volume every mapping replica mounts.
#   kubectl apply -k deploy/k8s/overlays/cluster
# Your registry: `kustomize edit set image registry.example.com/matmap/matmap=<yours>:<tag>`
# (or an overlay of your own with this directory as its resource). RWX class: a patch of
# matmap-snapshots' storageClassName in your overlay (NFS, CephFS, EFS, Azure Files, Filestore).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: matmap
resources:
  - ../../base
  - 01-gateway-serviceaccount.yaml
  - 21-segmentation-deployment.yaml
  - 30-services.yaml
  - 40-gateway-envoy.yaml
  - 50-autoscaling.yaml
  - 51-disruption-budgets.yaml
  - 60-gateway-network-policy.yaml
images:
  - name: registry.example.com/matmap/matmap
    newTag: "0.1.0"
  - name: envoyproxy/envoy
    newTag: distroless-v1.37.2
patches:
  # Fleet mode (docs/fleet.md): the replica a session's requests reach takes it over from the
  # shared volume (lease with a fencing epoch, write-behind), so scale-out, pod loss and rollouts
  # never show a robot NOT_FOUND. Needs the ReadWriteMany volume below.
  - target: {kind: Deployment, name: matmap-mapping}
    patch: |-
      - op: add
        path: /spec/template/spec/containers/0/env/-
        value: {name: MATMAP_FLEET, value: "true"}
  # The replica a session moves to (scale-out, pod loss, rollout) must read what the old one saved.
  - target: {kind: PersistentVolumeClaim, name: matmap-snapshots}
    patch: |-
      - op: replace
        path: /spec/accessModes
        value: ["ReadWriteMany"]
