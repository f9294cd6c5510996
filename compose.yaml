# A local DMPC swarm: Zenoh router, codec server, metrics, 4 agents, the plant simulator,
# Prometheus and Grafana, each its own container.
#
#   cp .env.example .env          # then set DMPC_SWARM and GRAFANA_ADMIN_PASSWORD (required)
#   docker compose up --build     # Grafana: http://localhost:3000 (dashboard "DMPC swarm")
#   docker compose up --build --exit-code-from simulator   # one run, then stop everything
#   docker compose cp metrics:/var/lib/dmpc/runs ./runs     # the run records
#
# Optional variables (defaults in brackets): DMPC_CODEC [none], DMPC_TIMING [realtime],
# DMPC_ITERATIONS [3], DMPC_DURATION_S [60], DMPC_SEED [0], DMPC_RUNS [1; 0 = run again forever],
# DMPC_IMAGE [dmpc-agent:local].
#
# More agents: copy an agent block with the next id (agent-4 ... `--agent-id`, "4"), and set the
# formation size below (x-formation) to the new count. Every agent carries the network alias
# `agents`, which Prometheus resolves to all of them, so its configuration does not change.
#
# Checked by tests/test_deploy.py (docker compose config, health checks, every dmpc command
# parsed by the service's own settings class).

name: dmpc

# The formation size N, shared by the simulator and every agent.
x-formation: &agents "4"

# What every dmpc container shares: the image, Zenoh client settings and the health check. The
# DMPC_* variables are the services' settings (pydantic-settings, prefix DMPC_).
x-dmpc: &dmpc
  image: ${DMPC_IMAGE:-dmpc-agent:local}
  build:
    context: .
    target: runtime
  restart: "no"
  environment:
    DMPC_SWARM: ${DMPC_SWARM:?set DMPC_SWARM, the swarm name (see .env.example)}
    DMPC_MODE: client
    DMPC_CONNECT: tcp/router:7447
    DMPC_NO_MULTICAST_SCOUTING: "true"
    DMPC_METRICS_PORT: "9100"
    DMPC_LOG_LEVEL: info
  healthcheck:
    # The service is up when its Prometheus endpoint answers (python: the slim image has no curl).
    test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9100/metrics', timeout=2)"]
    interval: 5s
    timeout: 3s
    retries: 5
    start_period: 60s
    start_interval: 1s

# One agent; each agent service adds only its command (its id).
x-agent: &agent
  <<: *dmpc
  depends_on:
    router:
      condition: service_healthy
    codec-server:
      condition: service_healthy
  networks:
    default:
      aliases: [agents]
  volumes:
    - casadi-cache:/var/cache/dmpc

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    init: true
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports:
      - "7447:7447"  # robots on the LAN connect here (deploy/pi/README.md)
    healthcheck:
      # REST plugin (port 8000, inside the network only): answers once the router runs.
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/@/*/router"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 10s
      start_interval: 1s

  codec-server:
    <<: *dmpc
    command: ["dmpc", "codec-server"]
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      # The codec server has no Prometheus endpoint: healthy once its liveliness token is visible
      # through the router, i.e. the agents can reach its queryable.
      test:
        - CMD
        - python
        - -c
        - |
          import json, os, zenoh
          conf = zenoh.Config()
          conf.insert_json5("mode", '"client"')
          conf.insert_json5("connect/endpoints", json.dumps(os.environ["DMPC_CONNECT"].split(",")))
          conf.insert_json5("scouting/multicast/enabled", "false")
          with zenoh.open(conf) as session:
              replies = session.liveliness().get("dmpc/" + os.environ["DMPC_SWARM"] + "/alive/codec-server/*", timeout=3)
              alive = any(reply.ok is not None for reply in replies)
          raise SystemExit(0 if alive else 1)
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 30s
      start_interval: 1s

  metrics:
    <<: *dmpc
    command: ["dmpc", "metrics", "--out", "/var/lib/dmpc/runs"]
    depends_on:
      router:
        condition: service_healthy
    volumes:
      - runs:/var/lib/dmpc/runs

  agent-0:
    <<: *agent
    command: ["dmpc", "agent", "--agent-id", "0", "--agents", *agents, "--codec", "${DMPC_CODEC:-none}"]
  agent-1:
    <<: *agent
    command: ["dmpc", "agent", "--agent-id", "1", "--agents", *agents, "--codec", "${DMPC_CODEC:-none}"]
  agent-2:
    <<: *agent
    command: ["dmpc", "agent", "--agent-id", "2", "--agents", *agents, "--codec", "${DMPC_CODEC:-none}"]
  agent-3:
    <<: *agent
    command: ["dmpc", "agent", "--agent-id", "3", "--agents", *agents, "--codec", "${DMPC_CODEC:-none}"]

  simulator:
    <<: *dmpc
    command:
      - dmpc
      - simulator
      - --agents
      - *agents
      - --codec
      - ${DMPC_CODEC:-none}
      - --timing
      - ${DMPC_TIMING:-realtime}
      - --iterations
      - ${DMPC_ITERATIONS:-3}
      - --duration-s
      - ${DMPC_DURATION_S:-60}
      - --seed
      - ${DMPC_SEED:-0}
      - --runs
      - ${DMPC_RUNS:-1}
      - --wait-for-metrics
    depends_on:
      metrics:
        condition: service_healthy
      agent-0:
        condition: service_healthy
      agent-1:
        condition: service_healthy
      agent-2:
        condition: service_healthy
      agent-3:
        condition: service_healthy

  prometheus:
    image: prom/prometheus:v3.5.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./deploy/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./deploy/prometheus/targets:/etc/prometheus/targets:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      metrics:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 10s
      start_interval: 1s

  grafana:
    image: grafana/grafana:12.1.0
    environment:
      GF_SECURITY_ADMIN_USER: admin
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD (see .env.example)}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/dmpc/dashboards/dmpc.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./deploy/grafana/dashboards:/etc/dmpc/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      prometheus:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:3000/api/health"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 20s
      start_interval: 1s

volumes:
  casadi-cache:
  runs:
  prometheus-data:
  grafana-data:
