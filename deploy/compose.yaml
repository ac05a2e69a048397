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
  student-data: {}
