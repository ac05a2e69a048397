# The shared ledger's credentials: the PostgreSQL password (for the ledger-db StatefulSet) and
# the ledger URL the replicated teacher reads (TEACHER_LEDGER). Replace both before applying:
#   kubectl -n advice create secret generic ledger-db --dry-run=client -o yaml \
#     --from-literal=password=... --from-literal=url=postgres://teacher:...@ledger-db:5432/ledger
# To use an external database instead of ledger-db, put its URL here and leave ledger-db out.
apiVersion: v1
kind: Secret
metadata:
  name: ledger-db
  namespace: advice
  labels:
    app.kubernetes.io/name: ledger-db
    app.kubernetes.io/part-of: policy-advice
type: Opaque
stringData:
  password: change-me
  url: postgres://teacher:change-me@ledger-db.advice.svc.cluster.local:5432/ledger
