# The dmpc images, linux/amd64 and linux/arm64 (Raspberry Pi 5) from one file. BuildKit builds only
# the stages a target needs (the legacy builder would also build `trainer`):
#
#   make images                                     # both architectures, offline-capable (deploy/images.sh)
#   docker buildx build --target runtime -t dmpc-agent:local .              # what compose.yaml builds
#   docker buildx build --platform linux/amd64,linux/arm64 --target runtime -t REGISTRY/dmpc-agent:0.1.0 --push .
#   docker buildx build --target trainer -t dmpc-trainer:local .           # + torch: dmpc codec-trainer, dmpc train
#   deploy/images.sh --arch amd64 --trainer                                 # the same, torch from a local wheel if any
#
# runtime: agent, simulator, metrics, codec-server and router (`dmpc <service>`); no torch, no gcc.
# trainer: runtime + gcc + torch (CPU wheels) + onnx + optuna for the codec trainer (compose profile `trainer`).
#
# PYTHON_IMAGE is any Debian bookworm image with Python 3.11: the official python:3.11-slim-bookworm,
# or, where no registry answers, dmpc-base:bookworm-<arch> made from Debian packages
# (deploy/offline/base-image.sh). pip reaches its index through a TLS proxy on some sites: pass the
# CA bundle as the build secret `pip_cert` (`--secret id=pip_cert,src=FILE`); it is never stored in
# a layer. No `# syntax=` line: that would make BuildKit fetch a frontend image from a registry.
#
# The compiled CasADi kernels (dmpc/compiled.py) for the formation sizes in DMPC_WARM_SIZES ("N:H"
# pairs; compose.yaml runs 4:20) are built in the `kernels` stage with gcc and copied into the image,
# which then needs no compiler: a kernel cached for the image's machine is loaded as it is. Other
# sizes run in CasADi's virtual machine (about 2x the time per solve; the agent logs it once);
# add them to DMPC_WARM_SIZES at build time.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    DMPC_CACHE_DIR=/var/cache/dmpc

# wheels: the virtual environment with the pinned runtime wheels.
FROM base AS wheels
RUN python3 -m venv /opt/venv
COPY deploy/requirements-runtime.txt /tmp/requirements-runtime.txt
RUN --mount=type=secret,id=pip_cert \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
    && pip install -q --only-binary=:all: -r /tmp/requirements-runtime.txt setuptools==84.2.1

# deps: the project itself, then the venv pruned of what the runtime never loads
# (deploy/prune-venv.sh says what and how much).
FROM wheels AS deps
WORKDIR /app
# .dockerignore lets in only pyproject.toml, README.md, dmpc/, schemas/, services/, commands/, training/,
# models/ and the two deploy files used here.
COPY . /app
# Editable, so the code and the shipped models/ stay side by side under /app (the services look for
# models/ next to the packages); the venv and /app are copied to the same paths below.
RUN mkdir -p /app/models \
    && pip install -q --no-deps --no-build-isolation -e /app \
    && sh /app/deploy/prune-venv.sh /opt/venv \
    && dmpc codecs > /dev/null

# kernels: the CasADi kernels of the default sizes, compiled here so the runtime needs no gcc. Only
# dmpc/ goes in, so a change elsewhere does not compile them again (minutes under arm64 emulation).
FROM wheels AS kernels
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
COPY dmpc /src/dmpc
ARG DMPC_WARM_SIZES="4:20"
RUN for size in ${DMPC_WARM_SIZES}; do \
        PYTHONPATH=/src python -c "import sys; from dmpc import compiled, problem; compiled.configure(compiled.BuildCache(folder=sys.argv[3])); problem.warm_up(int(sys.argv[1]), int(sys.argv[2]), agent_only=True)" \
            "${size%%:*}" "${size##*:}" "${DMPC_CACHE_DIR}" || exit 1; \
    done \
    && ls -l /var/cache/dmpc/casadi

# app: what every runtime container runs.
FROM base AS app
# tini: PID 1 that forwards SIGTERM to `dmpc`. The user is numeric (10001:10001) so a runtime can
# check it is not root without /etc/passwd.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends tini \
    && rm -rf /var/lib/apt/lists/* /var/cache/apt/*.bin \
    && groupadd --system --gid 10001 dmpc \
    && useradd --no-log-init --system --uid 10001 --gid 10001 --create-home --home-dir /home/dmpc dmpc \
    && mkdir -p /var/cache/dmpc /var/lib/dmpc/runs /var/lib/dmpc/codec-versions \
    && chown -R dmpc:dmpc /var/cache/dmpc /var/lib/dmpc
COPY --from=deps /opt/venv /opt/venv
COPY --from=deps /app /app
COPY --from=kernels --chown=10001:10001 /var/cache/dmpc/casadi /var/cache/dmpc/casadi
WORKDIR /app
# DMPC_METRICS_PORT is also the services' --metrics-port (pydantic-settings reads DMPC_*), so the
# health check below and the Prometheus endpoint agree. A volume mounted on /var/lib/dmpc/runs (run
# records) starts with this ownership. One BLAS/ONNX thread per process, as `dmpc swarm` runs them:
# several agents share a machine's cores, and a Pi's agent keeps its latency steady.
ENV DMPC_METRICS_PORT=9100 \
    OMP_NUM_THREADS=1
USER 10001:10001
EXPOSE 9100
# Healthy = the Prometheus endpoint answers. compose.yaml gives the codec server and the router
# checks of their own.
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["dmpc", "health", "metrics"]
ENTRYPOINT ["/usr/bin/tini", "--"]
CMD ["dmpc", "agent"]

# torch_wheels: a folder with a CPU wheel of torch 2.13.0, when PyTorch's index cannot be reached (offline sites,
# this project's machines): `--build-context torch_wheels=DIR` (deploy/images.sh --trainer finds one). Empty
# otherwise, and the trainer takes torch from TORCH_INDEX_URL.
FROM scratch AS torch_wheels

# trainer: the codec trainer (`dmpc codec-trainer`, `dmpc train ...`) with torch, and gcc for the kernels
# of the recording's sizes. CPU wheels only: PyPI's torch 2.13 wheels for x86_64 pull the CUDA
# libraries (several GB). The runtime pins stay as they are (-c). Not needed to run a swarm.
FROM app AS trainer
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
USER 0:0
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
COPY deploy/requirements-runtime.txt /tmp/requirements-runtime.txt
# torch_from is two words on purpose (SC2086).
# hadolint ignore=SC2086
RUN --mount=type=secret,id=pip_cert --mount=type=bind,from=torch_wheels,target=/wheels \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
    && python -m ensurepip > /dev/null \
    && if ls /wheels/torch-2.13.0+cpu-*.whl > /dev/null 2>&1; then torch_from="--find-links /wheels"; \
       else torch_from="--index-url ${TORCH_INDEX_URL}"; fi \
    && python -m pip install -q --only-binary=:all: ${torch_from} -c /tmp/requirements-runtime.txt torch==2.13.0 \
    && python -m pip install -q --only-binary=:all: -c /tmp/requirements-runtime.txt onnx==1.23.2 optuna==5.1.0 \
    && python -c "import torch; assert not torch.version.cuda, torch.__version__" \
    && mkdir -p /var/lib/dmpc/trainer && chown 10001:10001 /var/lib/dmpc/trainer
USER 10001:10001
CMD ["dmpc", "codec-trainer", "--help"]

# tools: the offline tools (tools/reproduce for the cluster's workers), not in the runtime's context:
# `--build-context tools=./tools` (deploy/images.sh --cluster, compose's profile cluster).
FROM scratch AS tools

# cluster: a Dask scheduler or worker for `dmpc reproduce --cluster` (issue 31, docs/CLUSTER.md): the trainer
# (gcc for every formation size's kernels) with the extra `cluster` and tools/ beside the app.
FROM trainer AS cluster
USER 0:0
RUN --mount=type=secret,id=pip_cert \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
    && python -m pip install -q --only-binary=:all: -c /tmp/requirements-runtime.txt dask==2026.11.0 distributed==2026.11.0
COPY --from=tools --chown=10001:10001 . /app/tools
ENV PYTHONPATH=/app
USER 10001:10001
CMD ["dask", "scheduler", "--port", "8786"]

# runtime: the agent runtime image, last so that a plain `docker build .` gives it.
FROM app AS runtime
