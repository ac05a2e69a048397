# An experiment sweep split into shards: an Indexed Job runs `experiment sweep --shard i/N` in
# pod i (JOB_COMPLETION_INDEX, 0..N-1), each writing its own shard to a shared volume; a second
# Job runs `experiment merge` over the shards once they are all done
# (kubectl wait --for=condition=complete job/sweep -n advice && kubectl apply -f sweep-merge-job.yaml).
# The sweep's grid (domains, teachers, methods, beta, budgets, seeds) is given in the args below;
# see `experiment sweep --help` for its flags. Shards run in parallel on several nodes, so the
# volume must be ReadWriteMany (NFS, CephFS, a cloud file store).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: sweep-results
  namespace: advice
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 5Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: sweep
  namespace: advice
  labels:
    app.kubernetes.io/name: sweep
    app.kubernetes.io/part-of: policy-advice
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 4
  backoffLimitPerIndex: 2
  maxFailedIndexes: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: sweep
    spec:
      restartPolicy: Never
      enableServiceLinks: false
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: sweep
          image: policy-advice:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["experiment", "sweep"]
          # The Job controller also sets JOB_COMPLETION_INDEX; declaring it here makes the
          # $(JOB_COMPLETION_INDEX) reference below expand on every Kubernetes version.
          env:
            - name: JOB_COMPLETION_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.annotations['batch.kubernetes.io/job-completion-index']
          args:
            - --domain=combination-lock;grid-world
            - --teachers=optimal:10;worst:10;random:10
            - --method=ours,regal,rlpa
            - --seed=0,1,2,3
            - --trials=10
            - --quiet
            - --shard=$(JOB_COMPLETION_INDEX)/8
            - --out=/results/sweep-shard-$(JOB_COMPLETION_INDEX)-of-8.csv
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
            limits:
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: results
              mountPath: /results
      volumes:
        - name: results
          persistentVolumeClaim:
            claimName: sweep-results
