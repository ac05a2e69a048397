# The shared ledger database's stable name, ledger-db.advice.svc.cluster.local:5432.
apiVersion: v1
kind: Service
metadata:
  name: ledger-db
  namespace: advice
  labels:
    app.kubernetes.io/name: ledger-db
    app.kubernetes.io/part-of: policy-advice
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: ledger-db
  ports:
    - name: postgres
      port: 5432
      targetPort: postgres
      protocol: TCP
