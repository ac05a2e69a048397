# Voluntary disruptions leave at least two of the replicated teacher's three replicas up; the
# student fails over between them inside a round.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: teacher-replicated
  namespace: advice
spec:
  minAvailable: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: teacher-replicated
