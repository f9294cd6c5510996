# syntax=docker/dockerfile:1
# The dmpc images, linux/amd64 and linux/arm64 (Raspberry Pi 5) from one file:
#
#   docker build --target runtime -t dmpc-agent:local .                  # what compose.yaml builds
#   docker buildx build --platform linux/amd64,linux/arm64 --target runtime -t REGISTRY/dmpc-agent:0.1.0 --push .
#   deploy/pi/build.sh                                              # arm64 only, loaded or pushed
#   docker build --target trainer -t dmpc-trainer:local .          # + torch, for `dmpc train`
#   docker run --rm --user "$(id -u):$(id -g)" -e HOME=/work -e DMPC_CACHE_DIR=/work/cache \
#       -v "$PWD/build:/work" dmpc-trainer:local dmpc train build --quick --out /work/models --work /work/trainer
#
# runtime: agent, simulator, metrics and codec-server (`dmpc <service>`); no torch.
# trainer: runtime + torch (CPU wheels) + onnx + optuna for the codec-trainer.
#
# Why gcc stays in the runtime image: dmpc/compiled.py compiles the C that CasADi generates with
# gcc on first use and caches the shared objects in $DMPC_CACHE_DIR; it takes the native path only
# when a C compiler is on PATH and otherwise falls back to CasADi's virtual machine (about twice
# the time per solve), so a warm cache alone would not be used. We keep gcc AND warm the cache at
# build time for the default sizes (DMPC_WARM_SIZES, "N:H" pairs; compose.yaml runs 4:20), so the
# first iteration does not spend ~10 s (x86) to ~30 s (Pi 5) compiling. Other sizes compile once,
# on first use, into the same cache (mount a volume there to keep them across restarts).
#
# Only multi-arch base images and PyPI wheels (amd64 and arm64 exist for every pin in
# deploy/requirements-runtime.txt); nothing architecture-specific is downloaded.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

# deps: the virtual environment with the pinned runtime wheels, then the project itself.
FROM base AS deps
RUN python -m venv /opt/venv
COPY deploy/requirements-runtime.txt /tmp/requirements-runtime.txt
RUN pip install --only-binary=:all: -r /tmp/requirements-runtime.txt
WORKDIR /app
# .dockerignore lets in only pyproject.toml, README.md, dmpc/, schemas/, services/, models/.
COPY . /app
# Editable, so the code and the shipped models/ stay side by side under /app (the services look for
# models/ next to the packages); the venv and /app are copied to the same paths below.
RUN mkdir -p /app/models \
    && pip install --no-deps -e /app \
    && dmpc --help > /dev/null

# app: what every runtime container runs.
FROM base AS app
# gcc + libc headers: see the top of this file. tini: PID 1 that forwards SIGTERM to `dmpc`.
# The user is numeric (10001:10001) so a runtime can check it is not root without /etc/passwd.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev tini \
    && rm -rf /var/lib/apt/lists/* \
    && groupadd --system --gid 10001 dmpc \
    && useradd --no-log-init --system --uid 10001 --gid 10001 --create-home --home-dir /home/dmpc dmpc \
    && mkdir -p /var/cache/dmpc /var/lib/dmpc/runs \
    && chown -R dmpc:dmpc /var/cache/dmpc /var/lib/dmpc
COPY --from=deps /opt/venv /opt/venv
COPY --from=deps /app /app
WORKDIR /app
# DMPC_METRICS_PORT is also the services' --metrics-port (pydantic-settings reads DMPC_*), so the
# health check below and the Prometheus endpoint agree. Volumes mounted on /var/cache/dmpc (the
# CasADi cache) and /var/lib/dmpc/runs (run records) start with this ownership and content.
# One BLAS/ONNX thread per process, as `dmpc swarm` runs them: several agents share a machine's
# cores, and a Pi's agent keeps its latency steady.
ENV DMPC_CACHE_DIR=/var/cache/dmpc \
    DMPC_METRICS_PORT=9100 \
    OMP_NUM_THREADS=1
USER 10001:10001
ARG DMPC_WARM_SIZES="4:20"
RUN for size in ${DMPC_WARM_SIZES}; do \
        python -c "import sys; from dmpc.problem import FormationProblem; FormationProblem(int(sys.argv[1]), int(sys.argv[2]))" \
            "${size%%:*}" "${size##*:}" || exit 1; \
    done \
    && ls /var/cache/dmpc/casadi
EXPOSE 9100
# Healthy = the Prometheus endpoint answers. `dmpc codec-server` has none; compose.yaml gives it a
# Zenoh liveliness check instead.
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/metrics' % os.environ.get('DMPC_METRICS_PORT', '9100'), timeout=2)"]
ENTRYPOINT ["/usr/bin/tini", "--"]
CMD ["dmpc", "agent"]

# trainer: the codec-trainer (`dmpc train ...`) with torch. CPU wheels from PyTorch's index for
# both architectures: PyPI's torch 2.13 wheels pull the CUDA libraries (several GB), on arm64 too.
# The runtime pins stay as they are (-c). Not needed to run a swarm.
FROM app AS trainer
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
USER 0:0
COPY deploy/requirements-runtime.txt /tmp/requirements-runtime.txt
RUN pip install --only-binary=:all: --index-url "${TORCH_INDEX_URL}" -c /tmp/requirements-runtime.txt torch==2.13.0 \
    && pip install --only-binary=:all: -c /tmp/requirements-runtime.txt onnx==1.23.2 optuna==5.1.0
USER 10001:10001
CMD ["dmpc", "train", "--help"]

# runtime: the agent runtime image, last so that a plain `docker build .` gives it.
FROM app AS runtime
