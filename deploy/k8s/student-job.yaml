# One student run as a Job: it resolves the headless Service (every ready teacher), re-resolves
# it every 5 s (teachers that appear are fingerprint-checked and then vote; vanished ones stop
# voting), and writes its curve, summary and checkpoints to a persistent volume. A crash or an
# eviction restarts the pod, and --resume continues from the last checkpoint with nothing lost.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: student-results
  namespace: advice
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 1Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: student
  namespace: advice
  labels:
    app.kubernetes.io/name: student
    app.kubernetes.io/part-of: policy-advice
spec:
  backoffLimit: 6
  activeDeadlineSeconds: 3600
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: student
    spec:
      restartPolicy: OnFailure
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
        - name: student
          image: policy-advice:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["student", "run"]
          args:
            - --domain=grid-world
            - --teachers-dns=teacher.advice.svc.cluster.local:50051
            - --dns-interval-ms=5000
            - --dns-wait-ms=300000
            - --student-id=k8s-student-1
            - --iterations=10
            - --steps=200
            - --out=/results/run
            - --resume
            - --status=0.0.0.0:7070
            - --quiet
          ports:
            - name: status
              containerPort: 7070
          resources:
            requests:
              cpu: 500m
              memory: 128Mi
            limits:
              memory: 1Gi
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
            claimName: student-results
