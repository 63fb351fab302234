# The learner's Service. Headless (clusterIP: None): it is the StatefulSet's governing
# service, and with one learner replica clients resolve `magail-learner` straight to the
# pod's address, so long-lived gRPC streams are not spread by a virtual IP. Only ready pods
# are published (the readiness probe is the gRPC health check).
apiVersion: v1
kind: Service
metadata:
  name: magail-learner
  labels:
    app.kubernetes.io/name: magail
    app.kubernetes.io/component: learner
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: magail
    app.kubernetes.io/component: learner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
    - name: metrics
      port: 9091
      targetPort: metrics
      protocol: TCP
