# Ten teachers, each a pod with its own persistent volume for its budget ledger
# (volumeClaimTemplates: teacher-N keeps ledger-teacher-N across restarts and rescheduling).
# Health: the gRPC health service the teacher serves (native `grpc` probes, Kubernetes >= 1.24).
# Readiness asks for advice.v1.Teacher, which the teacher sets NOT_SERVING as soon as it starts
# shutting down; liveness asks for the server as a whole ("").
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: teacher
  namespace: advice
  labels:
    app.kubernetes.io/name: teacher
    app.kubernetes.io/part-of: policy-advice
spec:
  serviceName: teacher
  replicas: 10
  # Teachers are independent: start and stop them all at once.
  podManagementPolicy: Parallel
  updateStrategy:
    type: RollingUpdate
  selector:
    matchLabels:
      app.kubernetes.io/name: teacher
  template:
    metadata:
      labels:
        app.kubernetes.io/name: teacher
        app.kubernetes.io/component: teacher
        app.kubernetes.io/part-of: policy-advice
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
    spec:
      # SIGTERM: stop accepting, drain in-flight calls (--shutdown-grace-secs 10), commit the ledger.
      terminationGracePeriodSeconds: 30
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
        - name: teacher
          image: policy-advice:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["teacher", "serve"]
          env:
            - name: TEACHER_DOMAIN
              value: grid-world
            - name: TEACHER_POLICY
              value: optimal
            - name: TEACHER_LISTEN
              value: 0.0.0.0:50051
            - name: TEACHER_LEDGER
              value: /data/ledger.redb
            - name: TEACHER_BUDGET
              value: states
            - name: TEACHER_METRICS
              value: 0.0.0.0:9464
            - name: TEACHER_SHUTDOWN_GRACE_SECS
              value: "10"
            - name: TEACHER_LOG
              value: info
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
            - name: metrics
              containerPort: 9464
              protocol: TCP
          startupProbe:
            grpc:
              port: 50051
              service: advice.v1.Teacher
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc:
              port: 50051
              service: advice.v1.Teacher
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            grpc:
              port: 50051
              service: ""
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          resources:
            requests:
              cpu: 100m
              memory: 64Mi
            limits:
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: ledger
              mountPath: /data
  volumeClaimTemplates:
    - metadata:
        name: ledger
        labels:
          app.kubernetes.io/name: teacher
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 1Gi
