# Headless Services: the gateway resolves them to the individual ready pod IPs (Envoy
# STRICT_DNS), because a ClusterIP Service balances per connection and would pin every
# HTTP/2 stream of a robot to one pod. Only ready pods are published, so a replica that is
# still warming up or draining (grpc.health.v1 NOT_SERVING) receives nothing.
apiVersion: v1
kind: Service
metadata:
  name: matmap-mapping-headless
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap
    app.kubernetes.io/component: mapping
    app.kubernetes.io/part-of: matmap
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: matmap
    app.kubernetes.io/component: mapping
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
---
apiVersion: v1
kind: Service
metadata:
  name: matmap-segmentation-headless
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap
    app.kubernetes.io/component: segmentation
    app.kubernetes.io/part-of: matmap
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: matmap
    app.kubernetes.io/component: segmentation
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
---
# The one address robots use: the Envoy gateway. ClusterIP here; for robots outside the
# cluster change the type to LoadBalancer (and terminate TLS at Envoy, see deploy/README.md).
apiVersion: v1
kind: Service
metadata:
  name: matmap
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap-gateway
    app.kubernetes.io/component: gateway
    app.kubernetes.io/part-of: matmap
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: matmap-gateway
    app.kubernetes.io/component: gateway
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
