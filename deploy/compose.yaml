# The training service on one Docker host: a learner, N actors, and Prometheus.
#   export MAGAIL_TOKEN=$(openssl rand -hex 32)
#   docker compose -f deploy/compose.yaml up --build --scale actor=4
# Learner gRPC on localhost:50051, its /metrics on localhost:9091, Prometheus on
# localhost:9090. The run directory is the named volume `magail-run`.
services:
  learner:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: magail:0.1.0
    command:
      - learner
      - --preset
      - quick
      - --config
      - /etc/magail/magail.toml
      - --run-dir
      - /var/lib/magail/run
      - --listen
      - 0.0.0.0:50051
      - --metrics-addr
      - 0.0.0.0:9091
      - --resume
      - --serve-after-training
      - "86400"
    environment:
      MAGAIL_TOKEN: ${MAGAIL_TOKEN:?set MAGAIL_TOKEN to a shared secret (visible ASCII, no spaces)}
    volumes:
      - magail-run:/var/lib/magail
      # The same TOML the Kubernetes ConfigMap is generated from.
      - ./k8s/base/magail.toml:/etc/magail/magail.toml:ro
    ports:
      - "50051:50051"
      - "9091:9091"
    restart: on-failure

  # Scalable: no container name and no host ports (`--scale actor=N`). Each replica reaches
  # the learner by its service name and exposes /metrics on 9091 inside the network, where
  # Prometheus finds every replica through the DNS name `actor`.
  actor:
    # Same build as the learner (one image; BuildKit's cache makes the second one instant),
    # so `up --build` never tries to pull magail:0.1.0 from a registry.
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: magail:0.1.0
    command:
      - actor
      - --learner
      - http://learner:50051
      - --metrics-addr
      - 0.0.0.0:9091
      - --lockstep
      - "2"
      - --give-up-after
      - "600"
    environment:
      MAGAIL_TOKEN: ${MAGAIL_TOKEN:?set MAGAIL_TOKEN to a shared secret (visible ASCII, no spaces)}
    depends_on:
      - learner
    # Exit 0 (the learner's goodbye after training) stays down; a failure restarts.
    restart: on-failure

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "9090:9090"
    depends_on:
      - learner

volumes:
  magail-run:
  prometheus-data:
