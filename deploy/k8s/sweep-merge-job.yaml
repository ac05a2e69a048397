# Combine the shards of the sweep (run after job/sweep has completed).
apiVersion: batch/v1
kind: Job
metadata:
  name: sweep-merge
  namespace: advice
  labels:
    app.kubernetes.io/name: sweep-merge
    app.kubernetes.io/part-of: policy-advice
spec:
  backoffLimit: 2
  template:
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
        - name: merge
          image: policy-advice:0.1.0
          imagePullPolicy: IfNotPresent
          # The shard files are named by the sweep Job; a shell expands the glob.
          command: ["/bin/sh", "-c"]
          args:
            - experiment merge /results/sweep-shard-*-of-8.csv --out /results/merged.csv
          resources:
            requests:
              cpu: 500m
              memory: 256Mi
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
