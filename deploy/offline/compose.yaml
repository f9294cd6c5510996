# The offline override: compose.yaml with its three third-party images replaced by local equivalents,
# for sites that reach no image registry (and for `make e2e` on this project's machines). Everything
# of ours is the same image as without it.
#
#   make images                   # dmpc-agent:local and dmpc-prometheus:local, from Debian packages if need be
#   docker compose -f compose.yaml -f deploy/offline/compose.yaml up
#
# - router: our image running `dmpc router` (a Zenoh router in a Python process) from the same
#   router.json5 of `dmpc secure init` (deploy/insecure.yaml: deploy/zenoh/router.json5), with compose.yaml's
#   health check (the listening port, from the kernel's socket table).
# - prometheus: Debian's prometheus package (2.42; the official image is 3.5), same config and paths.
# - grafana: no Grafana image or package can be had offline. The service is replaced by one that says
#   so and then checks every query of the dashboard against Prometheus every 30 s, logging which
#   panels have data (`dmpc dashboard check`); deploy/grafana/ still provisions a real Grafana.
services:
  router:
    image: ${DMPC_IMAGE:-dmpc-agent:local}
    init: false  # the image's tini is PID 1
    # compose.yaml's command (-c FILE, as zenohd takes it) goes to `dmpc router`, which takes -c too.
    entrypoint: ["/usr/bin/tini", "--", "dmpc", "router"]

  prometheus:
    image: ${DMPC_PROMETHEUS_IMAGE:-dmpc-prometheus:local}
    build:
      context: deploy/offline
      dockerfile: prometheus.Dockerfile

  grafana:
    image: ${DMPC_IMAGE:-dmpc-agent:local}
    command: ["dmpc", "dashboard", "check", "--prometheus", "http://prometheus:9090",
              "--dashboard", "/etc/dmpc/dashboards/dmpc.json", "--watch-s", "30", "--offline-note"]
    ports: !reset []
    volumes: !override
      - ./deploy/grafana/dashboards:/etc/dmpc/dashboards:ro
    healthcheck:
      disable: true
