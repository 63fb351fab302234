# Prometheus scrape configuration for deploy/compose.yaml: the learner by its service name,
# every actor replica through the compose DNS name `actor` (one A record per replica, so
# `--scale actor=N` is picked up without editing this file).
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: magail-learner
    metrics_path: /metrics
    static_configs:
      - targets: ["learner:9091"]

  - job_name: magail-actor
    metrics_path: /metrics
    dns_sd_configs:
      - names: ["actor"]
        type: A
        port: 9091
        refresh_interval: 30s
