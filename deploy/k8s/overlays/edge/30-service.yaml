# Edge: no gateway. The one matmap pod serves Segmentation and Mapping; clients on the robot
# reach it at matmap.<namespace>:50051 (or `kubectl port-forward svc/matmap 50051`).
apiVersion: v1
kind: Service
metadata:
  name: matmap
  namespace: matmap
  labels:
    app.kubernetes.io/name: matmap
    app.kubernetes.io/component: mapping
    app.kubernetes.io/part-of: matmap
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: matmap
    app.kubernetes.io/component: mapping
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
