# One logical teacher scaled out: three stateless replicas (a Deployment: no volume, any pod is
# like any other) over one shared PostgreSQL ledger, whose URL comes from the ledger-db Secret.
# They all report the teacher id grid-world-optimal-shared in Describe, so a student counts one
# vote for them and fails over between them; budgets are the database's, exact across replicas.
# Readiness (advice.v1.Teacher) turns NOT_SERVING while the database cannot record charges, so
# the headless Service `teacher` drops such a pod from its DNS answer; liveness ("") does not,
# so a database outage does not restart the pods. Scale with `kubectl scale --replicas`.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: teacher-replicated
  namespace: advice
  labels:
    app.kubernetes.io/name: teacher-replicated
    app.kubernetes.io/component: teacher
    app.kubernetes.io/part-of: policy-advice
spec:
  replicas: 3
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 1
      maxSurge: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: teacher-replicated
  template:
    metadata:
      labels:
        app.kubernetes.io/name: teacher-replicated
        app.kubernetes.io/component: teacher
        app.kubernetes.io/part-of: policy-advice
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
    spec:
      # SIGTERM: stop accepting, drain in-flight calls (--shutdown-grace-secs 10); charges are committed before replies.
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
              valueFrom:
                secretKeyRef:
                  name: ledger-db
                  key: url
            - name: TEACHER_TEACHER_ID
              value: grid-world-optimal-shared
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
