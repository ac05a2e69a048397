# Headless Service in front of the teacher StatefulSet. Its DNS name
# teacher.advice.svc.cluster.local resolves to one A record per *ready* teacher pod (and
# teacher-N.teacher.advice.svc.cluster.local to each pod), which is what the student resolves
# with --teachers-dns. A pod failing its readiness probe (or draining after SIGTERM, when the
# teacher marks itself NOT_SERVING) drops out of the answer, so the student stops asking it.
apiVersion: v1
kind: Service
metadata:
  name: teacher
  namespace: advice
  labels:
    app.kubernetes.io/name: teacher
    app.kubernetes.io/part-of: policy-advice
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: teacher
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: grpc
    - name: metrics
      port: 9464
      targetPort: metrics
      protocol: TCP
