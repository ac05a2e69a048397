# syntax=docker/dockerfile:1
# Multi-stage image with the three binaries (teacher, student, experiment).
#   docker build -f deploy/Dockerfile -t policy-advice:0.1.0 .      (from the repository root)
# Stage 1 builds with the Rust toolchain (protoc is vendored: nothing else is needed);
# stage 2 is a slim Debian with the binaries only, running as an unprivileged user.
# Without a registry (deploy/build-image.sh): podman build --pull=never
#   --build-context builder=DIR (DIR/out holds prebuilt release binaries; it replaces stage 1)
#   --build-arg RUNTIME_BASE=localhost/debian:bookworm-slim (a debootstrap image, deploy/base-image.sh)

ARG RUST_VERSION=1.95
# The runtime base: any Debian bookworm (glibc 2.36) image.
ARG RUNTIME_BASE=debian:bookworm-slim
FROM rust:${RUST_VERSION}-slim-bookworm AS builder
WORKDIR /src
# Dependencies first, so that a source change does not rebuild them: build a stub crate with the
# real manifest and lock file, then throw the stub away.
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
RUN mkdir -p src bin benches \
 && echo '' > src/lib.rs \
 && for b in teacher student experiment; do echo 'fn main() {}' > bin/$b.rs; done \
 && echo 'fn main() {}' > benches/solver.rs \
 && cargo build --release --locked --bins \
 && rm -rf src bin benches
COPY src src
COPY bin bin
COPY benches benches
COPY maps maps
COPY assets assets
# Touch the sources so cargo sees them as newer than the stub build.
RUN find src bin -name '*.rs' -exec touch {} + \
 && cargo build --release --locked --bins \
 && mkdir /out \
 && cp target/release/teacher target/release/student target/release/experiment /out/ \
 && strip --strip-debug /out/*

FROM ${RUNTIME_BASE} AS runtime
# A fixed, unprivileged uid/gid (10001) so that volumes can be prepared for it.
RUN groupadd --system --gid 10001 advice \
 && useradd --system --uid 10001 --gid advice --home-dir /data --shell /usr/sbin/nologin advice \
 && mkdir -p /data \
 && chown advice:advice /data
COPY --from=builder /out/ /usr/local/bin/
COPY maps /usr/share/policy-advice/maps
USER 10001:10001
WORKDIR /data
VOLUME ["/data"]
# gRPC (teacher), Prometheus metrics (teacher), status (student).
EXPOSE 50051 9464 7070
ENV TEACHER_LISTEN=0.0.0.0:50051 \
    TEACHER_LEDGER=/data/ledger.redb \
    STUDENT_OUT=/data/student
# The teacher by default; `docker run IMAGE student run ...` or `experiment ...` run the others.
CMD ["teacher", "serve"]
