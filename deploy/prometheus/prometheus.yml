# Prometheus for one Regula site (deploy/docker-compose.yml mounts this folder at /etc/prometheus).
global:
  scrape_interval: 30s        # a tick is 9 min; 30 s sees every tick and keeps rate() windows short
  scrape_timeout: 10s
  evaluation_interval: 30s

rule_files:
  - alerts.yml                # relative to this file

scrape_configs:
  - job_name: regula
    metrics_path: /metrics
    static_configs:
      - targets: ["regula:8080"]
        labels:
          site: medium-office-chicago

  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
