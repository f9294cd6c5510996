# Prometheus for the dmpc swarm (compose.yaml mounts it at /etc/prometheus/prometheus.yml).
# Every dmpc service serves /metrics on port 9100 (DMPC_METRICS_PORT). A control step is 0.25 s
# and a run lasts minutes, so 5 s resolution shows its course without a heavy TSDB.
#   promtool check config deploy/prometheus/prometheus.yml     (tests/test_deploy.py runs it)
global:
  scrape_interval: 5s
  scrape_timeout: 4s
  evaluation_interval: 5s
  external_labels:
    project: dmpc

# Alerts (agent down, info received below 0.9, iteration p99 over its budget); checked by promtool.
rule_files: [/etc/prometheus/alerts.yml]

scrape_configs:
  # All agents of the compose swarm: the network alias `agents` resolves to every agent
  # container, so adding agents needs no change here.
  - job_name: dmpc-agent
    dns_sd_configs:
      - names: [agents]
        type: A
        port: 9100
        refresh_interval: 15s

  # Agents elsewhere (Raspberry Pis on the LAN): one file per fleet in targets/, see
  # targets/pi.yml.example and deploy/pi/README.md.
  - job_name: dmpc-agent-remote
    file_sd_configs:
      - files: [/etc/prometheus/targets/*.yml]
        refresh_interval: 30s

  - job_name: dmpc-metrics
    static_configs:
      - targets: ["metrics:9100"]

  # The simulator is one-shot: found by DNS like the trainer, so a finished run (its container gone) or the
  # Pi-fleet mode (no `local` profile) leaves no target behind, rather than one that is down for good.
  - job_name: dmpc-simulator
    dns_sd_configs:
      - names: [simulator]
        type: A
        port: 9100
        refresh_interval: 15s

  # The live codec trainer (compose profile `trainer`): sequences recorded, losses, versions published.
  # Found by DNS, so without the profile there is no target (and no DmpcTargetDown).
  - job_name: dmpc-codec-trainer
    dns_sd_configs:
      - names: [codec-trainer]
        type: A
        port: 9100
        refresh_interval: 15s

  - job_name: prometheus
    static_configs:
      - targets: ["127.0.0.1:9090"]
