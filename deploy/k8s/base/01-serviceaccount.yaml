# matmap and Envoy never talk to the Kubernetes API: no token is mounted into their pods.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: matmap
  namespace: matmap
  labels:
    app.kubernetes.io/part-of: matmap
automountServiceAccountToken: false
