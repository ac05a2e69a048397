# Ten teachers and one student on one Docker host (or a Swarm-less multi-host Docker with an
# overlay network). From the repository root:
#   docker compose -p policy-advice -f deploy/compose.yaml up --build   # build the image, run everything
#   docker compose -f deploy/compose.yaml logs -f student
#   docker compose -f deploy/compose.yaml run --rm student student status --addr 127.0.0.1:7070
# Each teacher keeps its ledger in its own named volume; the student finds all ten through the
# network alias `teachers`, which Docker's DNS resolves to every teacher container
# (--teachers-dns teachers:50051), so a teacher that is stopped drops out and one that is
# started comes back. The teachers' health check is the gRPC health service (`teacher health`).
# With podman-compose (no registry, no systemd: health conditions are ignored) start the teachers,
# poll `teacher health`, then the student: deploy/README.md, deploy/container-test.sh.
#
# Profile `replicated` (README "Across hosts"): one more logical teacher as three stateless
# replicas (replica-1..3) over one shared PostgreSQL ledger (ledger-db). They share the teacher
# id `grid-world-optimal-shared`, so a student that finds all three (network alias
# `replicated-teacher`) counts one vote and fails over between them:
#   docker compose -f deploy/compose.yaml --profile replicated up -d ledger-db replica-1 replica-2 replica-3
# The database password is LEDGER_DB_PASSWORD from the environment (a default for a local try-out).

x-teacher: &teacher
  image: policy-advice:0.1.0
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  command: ["teacher", "serve"]
  environment: &teacher-env
    TEACHER_DOMAIN: grid-world
    TEACHER_POLICY: optimal
    TEACHER_LISTEN: 0.0.0.0:50051
    TEACHER_LEDGER: /data/ledger.redb
    TEACHER_BUDGET: states
    TEACHER_METRICS: 0.0.0.0:9464
    TEACHER_LOG: info
  networks:
    advice:
      aliases: [teachers]
  healthcheck:
    test: ["CMD", "teacher", "health", "--addr", "http://127.0.0.1:50051", "--timeout-secs", "2"]
    interval: 5s
    timeout: 3s
    retries: 3
    start_period: 10s
  restart: unless-stopped
  stop_signal: SIGTERM
  stop_grace_period: 15s
  read_only: true
  security_opt: ["no-new-privileges:true"]
  cap_drop: [ALL]

services:
  teacher-1:
    <<: *teacher
    hostname: teacher-1
    volumes:
      - ledger-1:/data
  teacher-2:
    <<: *teacher
    hostname: teacher-2
    volumes:
      - ledger-2:/data
  teacher-3:
    <<: *teacher
    hostname: teacher-3
    volumes:
      - ledger-3:/data
  teacher-4:
    <<: *teacher
    hostname: teacher-4
    volumes:
      - ledger-4:/data
  teacher-5:
    <<: *teacher
    hostname: teacher-5
    volumes:
      - ledger-5:/data
  teacher-6:
    <<: *teacher
    hostname: teacher-6
    volumes:
      - ledger-6:/data
  teacher-7:
    <<: *teacher
    hostname: teacher-7
    volumes:
      - ledger-7:/data
  teacher-8:
    <<: *teacher
    hostname: teacher-8
    volumes:
      - ledger-8:/data
  teacher-9:
    <<: *teacher
    hostname: teacher-9
    volumes:
      - ledger-9:/data
  teacher-10:
    <<: *teacher
    hostname: teacher-10
    volumes:
      - ledger-10:/data
  ledger-db:
    profiles: [replicated]
    image: docker.io/library/postgres:16-bookworm
    environment:
      POSTGRES_USER: teacher
      POSTGRES_PASSWORD: ${LEDGER_DB_PASSWORD:-change-me}
      POSTGRES_DB: ledger
    networks: [advice]
    volumes:
      - ledger-db:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "teacher", "-d", "ledger"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 10s
    restart: unless-stopped
    stop_grace_period: 30s
  replica-1: &replica
    <<: *teacher
    profiles: [replicated]
    hostname: replica-1
    environment:
      <<: *teacher-env
      TEACHER_LEDGER: postgres://teacher:${LEDGER_DB_PASSWORD:-change-me}@ledger-db:5432/ledger
      TEACHER_TEACHER_ID: grid-world-optimal-shared
    networks:
      advice:
        aliases: [replicated-teacher]
    depends_on:
      ledger-db:
        condition: service_healthy
  replica-2:
    <<: *replica
    hostname: replica-2
  replica-3:
    <<: *replica
    hostname: replica-3
  student:
    image: policy-advice:0.1.0
    command:
      - student
      - run
      - --domain=grid-world
      - --teachers-dns=teachers:50051
      - --dns-interval-ms=5000
      - --student-id=compose-student-1
      - --iterations=10
      - --steps=200
      - --out=/data/run
      - --resume
      - --status=0.0.0.0:7070
      - --quiet
    networks: [advice]
    volumes:
      - student-data:/data
    ports:
      # STUDENT_STATUS_PUBLISH=127.0.0.1: lets podman/docker pick the host port (the tests do).
      - "${STUDENT_STATUS_PUBLISH:-127.0.0.1:7070}:7070"
    depends_on:
      teacher-1:
        condition: service_healthy
      teacher-2:
        condition: service_healthy
      teacher-3:
        condition: service_healthy
      teacher-4:
        condition: service_healthy
      teacher-5:
        condition: service_healthy
      teacher-6:
        condition: service_healthy
      teacher-7:
        condition: service_healthy
      teacher-8:
        condition: service_healthy
      teacher-9:
        condition: service_healthy
      teacher-10:
        condition: service_healthy
    restart: on-failure
    read_only: true
    security_opt: ["no-new-privileges:true"]
    cap_drop: [ALL]

networks:
  advice: {}

volumes:
  ledger-1: {}
  ledger-2: {}
  ledger-3: {}
  ledger-4: {}
  ledger-5: {}
  ledger-6: {}
  ledger-7: {}
  ledger-8: {}
  ledger-9: {}
  ledger-10: {}
  ledger-db: {}
  student-data: {}
