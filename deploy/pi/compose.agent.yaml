# One DMPC agent on a Raspberry Pi 5, talking to the swarm's router on the LAN.
#
#   cp agent.env.example .env     # set DMPC_AGENT_ID, DMPC_AGENTS, DMPC_ROUTER, DMPC_SWARM
#   # beside it: zenoh.json5 (secrets/clients/agent-<id>.json5) and codec-signing.pub, readable by uid 10001:
#   sudo chown 10001 zenoh.json5 codec-signing.pub && chmod 0400 zenoh.json5
#   docker compose -f compose.agent.yaml up -d
#
# (`dmpc fleet deploy` on the laptop starts the same container on every Pi without this file: see
# README.md beside it.) Host networking: Zenoh and the Prometheus endpoint (port 9100) sit directly on
# the Pi's address, and the laptop's Prometheus scrapes <pi>:9100 (deploy/prometheus/targets/).
# `restart: unless-stopped` and Docker's own unit bring the agent back after a reboot. Logs are capped
# (3 x 10 MB) to spare the SD card.
name: dmpc-pi

services:
  agent:
    image: ${DMPC_IMAGE:-dmpc-agent:0.1.0-arm64}
    network_mode: host
    restart: unless-stopped
    logging:
      driver: json-file
      options:
        max-size: "10m"
        max-file: "3"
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
      DMPC_CONNECT: ${DMPC_ROUTER:?set DMPC_ROUTER, the router endpoint, e.g. tls/192.168.1.10:7447}
      DMPC_ZENOH_CONFIG: /run/dmpc/zenoh.json5           # this robot's certificate, key and password
      DMPC_CODEC_PUBLIC_KEY: /run/dmpc/codec-signing.pub  # codecs must be signed by the swarm
      DMPC_NO_MULTICAST_SCOUTING: "true"
      DMPC_METRICS_PORT: "9100"
      DMPC_LOG_LEVEL: info
      DMPC_SAMPLE_EVERY: ${DMPC_SAMPLE_EVERY:-0}           # one raw plan in this many to the live codec trainer
    volumes:
      - ./zenoh.json5:/run/dmpc/zenoh.json5:ro
      - ./codec-signing.pub:/run/dmpc/codec-signing.pub:ro
    healthcheck:
      test: ["CMD", "dmpc", "health", "metrics"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 120s
