# Prometheus from Debian's package, for sites that reach no image registry (the official
# prom/prometheus image otherwise). Same paths, port, user and health check as the official image:
#
#   docker buildx build -f deploy/offline/prometheus.Dockerfile --build-arg BASE=dmpc-base:bookworm-amd64 \
#       -t dmpc-prometheus:local deploy/offline
#
# Debian bookworm packages Prometheus 2.42; compose.yaml's official image is 3.5. The dmpc
# configuration (deploy/prometheus/) is valid for both: promtool 2.42 checks it in the tests.
ARG BASE=debian:bookworm-slim
FROM ${BASE}
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends prometheus wget \
    && rm -rf /var/lib/apt/lists/* /usr/share/doc/* /usr/share/prometheus/consoles \
    && mkdir -p /prometheus /etc/prometheus \
    && chown -R nobody:nogroup /prometheus
USER 65534:65534
EXPOSE 9090
VOLUME ["/prometheus"]
WORKDIR /prometheus
ENTRYPOINT ["/usr/bin/prometheus"]
CMD ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus"]
