apiVersion: v1
kind: ServiceAccount
metadata:
  name: matmap-gateway
  namespace: matmap
  labels:
    app.kubernetes.io/part-of: matmap
    app.kubernetes.io/component: gateway
automountServiceAccountToken: false
