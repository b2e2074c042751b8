# One node (a robot, a site box): one matmap pod serving both services, no gateway, snapshots on
# a node-local volume (the `local-path` class of k3s / rancher local-path-provisioner).
#   kubectl apply -k deploy/k8s/overlays/edge
# Your registry: `kustomize edit set image registry.example.com/matmap/matmap=<yours>:<tag>`.
# imagePullPolicy is IfNotPresent everywhere: an image loaded once (`k3s ctr images import`)
# starts again with no registry in reach.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: matmap
resources:
  - ../../base
  - 30-service.yaml
images:
  - name: registry.example.com/matmap/matmap
    newTag: "0.1.0"
replicas:
  - name: matmap-mapping
    count: 1
patches:
  - target: {kind: PersistentVolumeClaim, name: matmap-snapshots}
    patch: |-
      - op: add
        path: /spec/storageClassName
        value: local-path
      - op: replace
        path: /spec/resources/requests/storage
        value: 20Gi
  # No gateway: clients connect to the pod itself (the default-deny policy stays).
  - target: {kind: NetworkPolicy, name: matmap-server}
    patch: |-
      - op: replace
        path: /spec/ingress/0
        value:
          ports:
            - port: 50051
              protocol: TCP
  # One replica on one node: replace it in place (no second 6 GiB pod during a rollout).
  - target: {kind: Deployment, name: matmap-mapping}
    patch: |-
      - op: replace
        path: /spec/strategy
        value:
          type: Recreate
