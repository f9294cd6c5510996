# The insecure override, for experiments on one machine only: plain TCP, no client authentication, no
# access control, unsigned codecs. Every dmpc service logs a warning that it is insecure.
#   docker compose -f compose.yaml -f deploy/insecure.yaml up
#   docker compose -f compose.yaml -f deploy/offline/compose.yaml -f deploy/insecure.yaml up    # offline
# It also publishes the router's port only on 127.0.0.1, so no host on the LAN reaches the open bus.
x-plain: &plain
  DMPC_CONNECT: tcp/router:7447
  DMPC_ZENOH_CONFIG: ""
  DMPC_CODEC_PUBLIC_KEY: ""

services:
  router:
    command: ["-c", "/etc/zenoh/router.json5"]
    working_dir: /
    secrets: !reset []
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    ports: !override
      - "127.0.0.1:7447:7447"
  codec-server:
    command: ["dmpc", "codec-server"]
    environment: *plain
    secrets: !reset []
    volumes: !reset []
  metrics:
    environment: *plain
    secrets: !reset []
  simulator:
    environment: *plain
    secrets: !reset []
  codec-trainer:
    environment: {<<: *plain, DMPC_CODEC_SIGNING_KEY: ""}
    secrets: !reset []
  agent-0: {environment: *plain, secrets: !reset []}
  agent-1: {environment: *plain, secrets: !reset []}
  agent-2: {environment: *plain, secrets: !reset []}
  agent-3: {environment: *plain, secrets: !reset []}
  ros2-bridge: {environment: *plain, secrets: !reset []}  # profile ros2
