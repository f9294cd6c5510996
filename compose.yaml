# A local DMPC swarm: Zenoh router, codec server, metrics, N agents, the plant simulator,
# Prometheus and Grafana, each its own container.
#
#   cp .env.example .env          # then set DMPC_SWARM and GRAFANA_ADMIN_PASSWORD (required)
#   make secrets                  # the swarm's credentials in ./secrets (dmpc secure init; once)
#   docker compose up --build     # Grafana: http://localhost:3000 (dashboard "DMPC swarm")
#   docker compose cp metrics:/var/lib/dmpc/runs ./runs     # the run records
#
# Secured by default: the router listens with TLS and requires each client's certificate and password,
# and its access-control policy lets each service put only its own keys (schemas/policy.py); agents
# accept only codec bundles signed by the swarm's key. Each container gets only its own credentials, as
# compose secrets from DMPC_SECRETS (default ./secrets). For loopback experiments without credentials:
#   docker compose -f compose.yaml -f deploy/insecure.yaml up        (every service logs that it is insecure)
#
# Without an image registry (robot labs offline, air-gapped sites): `make images`, then
#   docker compose -f compose.yaml -f deploy/offline/compose.yaml up
# (deploy/offline/compose.yaml replaces only the three third-party images).
#
# Profiles: the router side (router, codec-server, metrics, prometheus, grafana) always runs; the
# local agents and the simulator are the profile `local`, which .env.example turns on
# (COMPOSE_PROFILES=local); the live codec trainer is the profile `trainer` (COMPOSE_PROFILES=local,trainer). For a Raspberry Pi fleet leave it off and start the simulator when the
# Pis are up: `docker compose run --rm simulator` (deploy/pi/README.md).
#
# Optional variables (defaults in brackets): DMPC_AGENTS [4], DMPC_CODEC [none], DMPC_TIMING
# [realtime], DMPC_ITERATIONS [3], DMPC_DURATION_S [60], DMPC_SEED [0], DMPC_RUNS [1; 0 = run again
# forever], DMPC_START_TIMEOUT_S [120], DMPC_IMAGE [dmpc-agent:local], DMPC_SECRETS [./secrets]; for the
# trainer: DMPC_SAMPLE_EVERY [0], DMPC_TRAINER_CODEC [shred], DMPC_TRAIN_EVERY [1], DMPC_TRAINER_EPOCHS [20],
# DMPC_MAX_LOSS_RATIO [1], DMPC_TRAINER_IMAGE [dmpc-trainer:local].
#
# More agents: one more agent block below (agent-4 with "--agent-id", "4", and its secret zenoh-agent-4),
# DMPC_AGENTS=5 in .env, and credentials for 5 agents (make secrets AGENTS=5).
# Every agent carries the network alias `agents`, which Prometheus resolves to all of them.
#
# Tested by running it: `make e2e` (deploy/offline/e2e.py) builds the images, runs a swarm, and reads
# the run record, Prometheus and every dashboard query from outside the containers.

name: dmpc

# Container logs are capped (SD cards, long-running labs): 3 files of 10 MB per container.
x-logging: &logging
  driver: json-file
  options:
    max-size: "10m"
    max-file: "3"

# What every dmpc container shares: the image, Zenoh client settings and the health check. The
# DMPC_* variables are the services' settings (pydantic-settings, prefix DMPC_).
x-dmpc: &dmpc
  image: ${DMPC_IMAGE:-dmpc-agent:local}
  build:
    context: .
    target: runtime
  restart: unless-stopped
  logging: *logging
  environment: &dmpc-env
    DMPC_SWARM: ${DMPC_SWARM:?set DMPC_SWARM, the swarm name (see .env.example)}
    DMPC_MODE: client
    DMPC_CONNECT: tls/router:7447
    DMPC_ZENOH_CONFIG: /run/secrets/zenoh.json5  # this service's certificate, key and password
    DMPC_NO_MULTICAST_SCOUTING: "true"
    DMPC_METRICS_PORT: "9100"
    DMPC_LOG_LEVEL: info
  healthcheck:
    test: ["CMD", "dmpc", "health", "metrics"]
    interval: 5s
    timeout: 3s
    retries: 5
    start_period: 60s

# The swarm's public codec-signing key: agents refuse bundles it did not sign.
x-codec-key: &codec-key
  source: codec-public-key
  target: codec-signing.pub

# One agent; each agent service adds only its id and its credentials. N and the codec come from the environment.
x-agent: &agent
  <<: *dmpc
  profiles: [local]
  environment:
    <<: *dmpc-env
    DMPC_AGENTS: ${DMPC_AGENTS:-4}
    DMPC_CODEC: ${DMPC_CODEC:-none}
    DMPC_CODEC_PUBLIC_KEY: /run/secrets/codec-signing.pub
    DMPC_SAMPLE_EVERY: ${DMPC_SAMPLE_EVERY:-0}  # one raw plan in this many for the codec trainer (0: none)
  depends_on:
    router:
      condition: service_healthy
    codec-server:
      condition: service_healthy
  networks:
    default:
      aliases: [agents]

services:
  router:
    image: eclipse/zenoh:1.10.2
    # router.json5 of `dmpc secure init`: TLS with client certificates, users.txt (relative: working_dir) and the
    # access-control policy. No REST plugin: its session is local to the router, where access control does not
    # apply, so it would be a publish API on the swarm's keys without an identity. The container holds only what
    # zenohd reads.
    command: ["-c", "/run/secrets/router.json5"]
    working_dir: /run/secrets
    init: true
    restart: unless-stopped
    logging: *logging
    secrets:
      - router.json5
      - users.txt
    ports:
      - "7447:7447"  # robots on the LAN connect here (deploy/pi/README.md)
    healthcheck:
      # Healthy once the router listens on 7447 (0x1D17 in the kernel's socket table, state 0A = LISTEN): the
      # image's shell and grep (busybox in zenohd's Alpine image, Debian's in the offline router), no credentials
      # and no plugin. Tested against a real listener in tests/test_deploy.py.
      test: ["CMD-SHELL", "grep -qiE ':1D17 [0-9A-F]+:0000 0A' /proc/net/tcp /proc/net/tcp6"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 10s

  codec-server:
    <<: *dmpc
    # The shipped codecs as signed by the swarm (dmpc secure init copies and signs them into secrets/models) are
    # version 1; new versions of the live codec trainer (`dmpc codec-trainer`, README) are stored in the volume
    # codec-versions once checked, signed by the swarm's codec-signing key among the checks.
    command: ["dmpc", "codec-server", "--models", "/var/lib/dmpc/models", "--versions", "/var/lib/dmpc/codec-versions",
              "--codec-public-key", "/run/secrets/codec-signing.pub"]
    secrets:
      - source: zenoh-codec-server
        target: zenoh.json5
      - *codec-key
    volumes:
      - ${DMPC_SECRETS:-./secrets}/models:/var/lib/dmpc/models:ro
      - codec-versions:/var/lib/dmpc/codec-versions
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      # No Prometheus endpoint: healthy once its liveliness token is visible through the router, i.e.
      # the agents can reach its queryable.
      test: ["CMD", "dmpc", "health", "zenoh", "--alive", "codec-server"]
      interval: 10s
      timeout: 8s
      retries: 5
      start_period: 30s

  # The live codec trainer (profile `trainer`; image `deploy/images.sh --trainer`, with torch): records the plans
  # the agents sample (DMPC_SAMPLE_EVERY) and the plans of `none` runs, trains a new version of DMPC_TRAINER_CODEC
  # after every DMPC_TRAIN_EVERY runs (or on a `train` request), signs it with the swarm's codec-signing key and
  # uploads it to the codec server; agents take it at their next run boundary. Refuses a version whose validation
  # loss exceeds DMPC_MAX_LOSS_RATIO times its parent's.
  codec-trainer:
    <<: *dmpc
    image: ${DMPC_TRAINER_IMAGE:-dmpc-trainer:local}
    build:
      context: .
      target: trainer
    profiles: [trainer]
    command: ["dmpc", "codec-trainer", "--data", "/var/lib/dmpc/trainer"]
    environment:
      <<: *dmpc-env
      DMPC_CODEC_SIGNING_KEY: /run/secrets/codec-signing.key
      DMPC_CODEC: ${DMPC_TRAINER_CODEC:-shred}
      DMPC_TRAIN_EVERY: ${DMPC_TRAIN_EVERY:-1}
      DMPC_EPOCHS: ${DMPC_TRAINER_EPOCHS:-20}
      DMPC_MAX_LOSS_RATIO: ${DMPC_MAX_LOSS_RATIO:-1}
    secrets:
      - source: zenoh-codec-trainer
        target: zenoh.json5
      - source: codec-signing-key
        target: codec-signing.key
    volumes:
      - trainer-data:/var/lib/dmpc/trainer
    depends_on:
      codec-server:
        condition: service_healthy

  # The profile `cluster` (issue 31, docs/CLUSTER.md): a Dask scheduler and two workers, one process of one thread
  # each, for `dmpc reproduce ... --cluster tcp://localhost:8786` from the host (the client writes the records). The
  # image is the trainer's (gcc, so every formation size runs compiled kernels) with the extra `cluster` and tools/,
  # which the runtime image leaves out. They hold no credentials and never join the swarm's bus. A Dask scheduler
  # runs whatever its clients send, so its ports are published on loopback only; docs/CLUSTER.md says how to reach
  # it from other machines.
  cluster-scheduler:
    image: ${DMPC_CLUSTER_IMAGE:-dmpc-cluster:local}
    build:  # deploy/images.sh --cluster builds it too, with pip's CA bundle as a build secret
      context: .
      target: cluster
      additional_contexts:
        tools: ./tools
    profiles: [cluster]
    restart: unless-stopped
    logging: *logging
    init: true
    environment: &cluster-env
      # Dask's own diagnostics slowed, as `--cluster local:N` has them (services/common/cluster.py QUIET)
      DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL: 1s
      DASK_DISTRIBUTED__ADMIN__SYSTEM_MONITOR__INTERVAL: 5s
      DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED: "False"
    command: ["dask", "scheduler", "--port", "8786", "--dashboard-address", ":8787"]
    ports:
      - "127.0.0.1:8786:8786"  # clients
      - "127.0.0.1:8787:8787"  # /info/main/workers.html, /metrics (Prometheus), /health
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8787/health', timeout=2)"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 20s
  cluster-worker-0: &cluster-worker
    image: ${DMPC_CLUSTER_IMAGE:-dmpc-cluster:local}
    profiles: [cluster]
    restart: unless-stopped
    logging: *logging
    init: true
    environment: *cluster-env
    # No nanny (its MALLOC_TRIM_THRESHOLD_ costs our batches 12 % CPU): compose restarts a worker that dies, and the
    # scheduler gives a lost worker's tasks to the others.
    command: ["dask", "worker", "tcp://cluster-scheduler:8786", "--no-nanny", "--nthreads", "1",
              "--name", "cluster-worker-0", "--dashboard-address", ":8789"]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8789/health', timeout=2)"]
      interval: 5s
      timeout: 3s
      retries: 5
      start_period: 30s
    depends_on:
      cluster-scheduler:
        condition: service_healthy
  cluster-worker-1:
    <<: *cluster-worker
    command: ["dask", "worker", "tcp://cluster-scheduler:8786", "--no-nanny", "--nthreads", "1",
              "--name", "cluster-worker-1", "--dashboard-address", ":8789"]

  metrics:
    <<: *dmpc
    command: ["dmpc", "metrics", "--out", "/var/lib/dmpc/runs"]
    secrets:
      - source: zenoh-metrics
        target: zenoh.json5
    depends_on:
      router:
        condition: service_healthy
    volumes:
      - runs:/var/lib/dmpc/runs

  agent-0:
    <<: *agent
    command: ["dmpc", "agent", "--agent-id", "0"]
    secrets: [{source: zenoh-agent-0, target: zenoh.json5}, *codec-key]
  agent-1:
    <<: *agent
    command: ["dmpc", "agent", "--agent-id", "1"]
    secrets: [{source: zenoh-agent-1, target: zenoh.json5}, *codec-key]
  agent-2:
    <<: *agent
    command: ["dmpc", "agent", "--agent-id", "2"]
    secrets: [{source: zenoh-agent-2, target: zenoh.json5}, *codec-key]
  agent-3:
    <<: *agent
    command: ["dmpc", "agent", "--agent-id", "3"]
    secrets: [{source: zenoh-agent-3, target: zenoh.json5}, *codec-key]

  # The plant and the run: waits (up to DMPC_START_TIMEOUT_S) until all N agents are alive on the
  # router, wherever they run, so it depends on no agent container. One-shot: no restart.
  simulator:
    <<: *dmpc
    profiles: [local]
    restart: "no"
    secrets:
      - source: zenoh-simulator
        target: zenoh.json5
    command:
      - dmpc
      - simulator
      - --agents
      - ${DMPC_AGENTS:-4}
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
      - --start-timeout-s
      - ${DMPC_START_TIMEOUT_S:-120}
      - --wait-for-metrics
    depends_on:
      metrics:
        condition: service_healthy

  # The ROS 2 bridge, profile `ros2` (COMPOSE_PROFILES=local,ros2; docs/ROS2.md): mirrors the swarm's poses, applied
  # inputs, formation goal and TF onto ROS 2 topics in rmw_zenoh's wire format, on this router. A ROS 2 machine with
  # rmw_zenoh connects to port 7447 as a client and sees them (`ros2 topic list`, RViz with deploy/ros2/dmpc.rviz).
  # DMPC_ROS_DISTRO [jazzy], DMPC_ROS_DOMAIN [0; the access-control policy of `dmpc secure init` grants domain 0
  # only], DMPC_ROS_FRAME_ID [map]. Without credentials: -f deploy/insecure.yaml covers it too.
  ros2-bridge:
    <<: *dmpc
    profiles: [ros2]
    command: ["dmpc", "ros2-bridge"]
    environment:
      <<: *dmpc-env
      DMPC_ROS_DISTRO: ${DMPC_ROS_DISTRO:-jazzy}
      DMPC_ROS_DOMAIN: ${DMPC_ROS_DOMAIN:-0}
      DMPC_FRAME_ID: ${DMPC_ROS_FRAME_ID:-map}
    secrets:
      - source: zenoh-ros2-bridge
        target: zenoh.json5
    depends_on:
      router:
        condition: service_healthy

  prometheus:
    image: prom/prometheus:v3.5.0
    restart: unless-stopped
    logging: *logging
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=7d
    volumes:
      - ./deploy/prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./deploy/prometheus/alerts.yml:/etc/prometheus/alerts.yml:ro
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

  grafana:
    image: grafana/grafana:12.1.0
    restart: unless-stopped
    logging: *logging
    environment:
      GF_SECURITY_ADMIN_USER: admin
      # Grafana sets it only when the grafana-data volume is new; `make grafana-password` rotates it later.
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD (see .env.example)}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /etc/dmpc/dashboards/dmpc.json
    # Only the two provisioning folders we fill: mounting all of provisioning/ would hide the image's own
    # (empty) plugins/, alerting/, notifiers/ and access-control/, and Grafana logs an error for each at start.
    volumes:
      - ./deploy/grafana/provisioning/datasources:/etc/grafana/provisioning/datasources:ro
      - ./deploy/grafana/provisioning/dashboards:/etc/grafana/provisioning/dashboards:ro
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

# `make secrets` (dmpc secure init) writes them; each container mounts only its own, read-only.
secrets:
  router.json5:
    file: ${DMPC_SECRETS:-./secrets}/router.json5
  users.txt:
    file: ${DMPC_SECRETS:-./secrets}/users.txt
  codec-public-key:
    file: ${DMPC_SECRETS:-./secrets}/codec-signing.pub
  codec-signing-key:  # the trainer's only: it signs new codec versions
    file: ${DMPC_SECRETS:-./secrets}/codec-signing.key
  zenoh-codec-server:
    file: ${DMPC_SECRETS:-./secrets}/clients/codec-server.json5
  zenoh-metrics:
    file: ${DMPC_SECRETS:-./secrets}/clients/metrics.json5
  zenoh-codec-trainer:
    file: ${DMPC_SECRETS:-./secrets}/clients/codec-trainer.json5
  zenoh-simulator:
    file: ${DMPC_SECRETS:-./secrets}/clients/simulator.json5
  zenoh-agent-0:
    file: ${DMPC_SECRETS:-./secrets}/clients/agent-0.json5
  zenoh-agent-1:
    file: ${DMPC_SECRETS:-./secrets}/clients/agent-1.json5
  zenoh-agent-2:
    file: ${DMPC_SECRETS:-./secrets}/clients/agent-2.json5
  zenoh-agent-3:
    file: ${DMPC_SECRETS:-./secrets}/clients/agent-3.json5
  zenoh-ros2-bridge:  # profile ros2
    file: ${DMPC_SECRETS:-./secrets}/clients/ros2-bridge.json5

volumes:
  runs:
  codec-versions:
  trainer-data:
  prometheus-data:
  grafana-data:
