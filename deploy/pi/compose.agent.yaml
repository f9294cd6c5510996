# One DMPC agent on a Raspberry Pi 5, talking to the swarm's router on the LAN.
#
#   cp agent.env.example .env     # set DMPC_AGENT_ID, DMPC_AGENTS, DMPC_ROUTER, DMPC_SWARM
#   docker compose -f compose.agent.yaml up -d
#
# Host networking: Zenoh and the Prometheus endpoint (port 9100) sit directly on the Pi's
# address, with no port mapping, and the laptop's Prometheus scrapes <pi>:9100
# (deploy/prometheus/targets/). `restart: unless-stopped` and Docker's own unit bring the agent
# back after a reboot; no extra systemd unit is needed. See README.md beside this file.
name: dmpc-pi

services:
  agent:
    image: ${DMPC_IMAGE:-dmpc-agent:0.1.0-arm64}
    network_mode: host
    restart: unless-stopped
    command:
      - dmpc
      - agent
      - --agent-id
      - ${DMPC_AGENT_ID:?set DMPC_AGENT_ID, this robot's index 0..N-1}
      - --agents
      - ${DMPC_AGENTS:?set DMPC_AGENTS, the formation size N}
      - --codec
      - ${DMPC_CODEC:-none}
    environment:
      DMPC_SWARM: ${DMPC_SWARM:?set DMPC_SWARM, the same swarm name as the router side}
      DMPC_MODE: client
      DMPC_CONNECT: ${DMPC_ROUTER:?set DMPC_ROUTER, the router endpoint, e.g. tcp/192.168.1.10:7447}
      DMPC_NO_MULTICAST_SCOUTING: "true"
      DMPC_METRICS_PORT: "9100"
      DMPC_LOG_LEVEL: info
    volumes:
      - casadi-cache:/var/cache/dmpc   # sizes other than the image's warm ones compile once
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:9100/metrics', timeout=2)"]
      interval: 10s
      timeout: 3s
      retries: 5
      start_period: 120s
      start_interval: 2s

volumes:
  casadi-cache:
