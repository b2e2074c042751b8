# Everything of matmap lives in its own namespace (not `default`).
apiVersion: v1
kind: Namespace
metadata:
  name: matmap
  labels:
    app.kubernetes.io/part-of: matmap
    # Pod Security Admission: the pods here meet the `restricted` profile.
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/enforce-version: latest
