# kubectl apply -k deploy/k8s   (the sweep Jobs are applied on their own, see README)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - namespace.yaml
  - teacher-service.yaml
  - teacher-statefulset.yaml
  - teacher-pdb.yaml
  - ledger-db-secret.yaml
  - ledger-db-service.yaml
  - ledger-db-statefulset.yaml
  - teacher-replicated-deployment.yaml
  - teacher-replicated-pdb.yaml
  - student-job.yaml
