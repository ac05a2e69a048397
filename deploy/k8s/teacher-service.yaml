# Headless Service in front of every teacher pod: the StatefulSet's ten and the replicated
# teacher's Deployment (teacher-replicated-deployment.yaml), selected by their common
# component label. Its DNS name
# teacher.advice.svc.cluster.local resolves to one A record per *ready* teacher pod (and
# teacher-N.teacher.advice.svc.cluster.local to each pod), which is what the student resolves
# with --teachers-dns. A pod failing its readiness probe (or draining after SIGTERM, when the
# teacher marks itself NOT_SERVING) drops out of the answer, so the student stops asking it.
# The replicated teacher's three pods answer Describe with one teacher id, so the student
# counts them as one vote (eleven logical teachers in all) and fails over between them.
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
    app.kubernetes.io/component: teacher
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
