# Voluntary disruptions (node drains, upgrades) take at most three teachers at a time: the
# student keeps a majority to vote with.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: teacher
  namespace: advice
spec:
  minAvailable: 7
  selector:
    matchLabels:
      app.kubernetes.io/name: teacher
