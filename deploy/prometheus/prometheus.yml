# Prometheus scrape config for a DVAC-rs cluster. Every process serves Prometheus text on
# GET /metrics: the learner on --metrics-addr (default 127.0.0.1:9100), each actor on its own
# --metrics-addr (its first stdout line says where). Adjust the targets to your deployment, then:
#   prometheus --config.file=deploy/prometheus/prometheus.yml
global:
  scrape_interval: 5s
  evaluation_interval: 15s

rule_files:
  - alerts.yml

scrape_configs:
  - job_name: dvac-learner
    static_configs:
      - targets: ["127.0.0.1:9100"]
  - job_name: dvac-actor
    # Give actors fixed ports (dvac-actor run --metrics-addr 127.0.0.1:9201, …) to list them here.
    static_configs:
      - targets: ["127.0.0.1:9201", "127.0.0.1:9202"]
  - job_name: dvac-eval-watch
    # The evaluation curve's process (dvac-eval watch): give it a fixed port with
    # [eval] curve_metrics_addr = "127.0.0.1:9103" (or watch --metrics-addr) to scrape it.
    static_configs:
      - targets: ["127.0.0.1:9103"]
