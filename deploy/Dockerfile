# syntax=docker/dockerfile:1
# One image for every role: the entrypoint is the `magail` binary, the role is the first
# argument (`learner`, `actor`, `eval`, `launch`, ...). Build from the repository root:
#   docker build -f deploy/Dockerfile -t magail:0.1.0 .

# --- build: the official Rust toolchain image (Debian bookworm) ---------------------------
# magail-proto compiles magail.proto with protox (pure Rust), so no protoc is installed.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
# The caches keep the crate registry and incremental artefacts between builds (BuildKit);
# the binary is copied out of the cached target directory before the layer is committed.
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p magail \
    && install -m 0755 target/release/magail /usr/local/bin/magail \
    && magail --version

# --- runtime: slim Debian, non-root ---------------------------------------------------------
FROM debian:bookworm-slim
# ca-certificates follows the bookworm point release (security updates); not pinned.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends ca-certificates \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 magail \
    && useradd --system --uid 10001 --gid magail --home-dir /var/lib/magail --create-home \
       --shell /usr/sbin/nologin magail
COPY --from=build /usr/local/bin/magail /usr/local/bin/magail
USER 10001:10001
WORKDIR /var/lib/magail
# Run directories (demos, checkpoints, metrics.jsonl, eval.json) go under here.
VOLUME ["/var/lib/magail"]
# 50051: the learner's gRPC (magail.v1.Learner, grpc.health.v1, reflection).
# 9091: /metrics (Prometheus text format) of the learner or of an actor.
EXPOSE 50051 9091
ENV NO_COLOR=1
ENTRYPOINT ["magail"]
CMD ["--help"]
