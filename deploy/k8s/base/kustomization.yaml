# matmap's Kustomize base: one matmap server (both gRPC services in one process), its account,
# snapshot volume, disruption budget and network policies. Not applied by itself: use an overlay
#   kubectl apply -k deploy/k8s/overlays/edge      # one node, no gateway, node-local volume
#   kubectl apply -k deploy/k8s/overlays/cluster   # gateway, ReadWriteMany volume, autoscaling
# Image and namespace come from the overlay's `images:` and `namespace:` (or your own overlay
# on top of ours), never from edits here. deploy/README.md.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: matmap
resources:
  - 00-namespace.yaml
  - 01-serviceaccount.yaml
  - 10-snapshots-pvc.yaml
  - 20-mapping-deployment.yaml
  - 51-disruption-budgets.yaml
  - 60-network-policies.yaml
