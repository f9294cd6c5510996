#!/usr/bin/env bash
# Builds the agent runtime image for Raspberry Pi 5 (linux/arm64, Dockerfile target `runtime`).
#
#   deploy/pi/build.sh                          # -> build/dmpc-arm64.tar, for `docker load` on each Pi
#   deploy/pi/build.sh --push REGISTRY/dmpc-agent:0.1.0   # or push to a registry the Pis can pull from
#
# On an x86 machine buildx emulates arm64 with QEMU; install it once with
#   docker run --privileged --rm tonistiigi/binfmt --install arm64
# (building on a Pi 5 itself needs nothing extra and is faster). Variables: DMPC_IMAGE (tag,
# default dmpc-agent:0.1.0-arm64), DMPC_WARM_SIZES (CasADi sizes "N:H ..." compiled into the image,
# default "4:20"; add your fleet's N).
set -euo pipefail
cd "$(dirname "$0")/../.."

image="${DMPC_IMAGE:-dmpc-agent:0.1.0-arm64}"
warm="${DMPC_WARM_SIZES:-4:20}"
output=(--output "type=docker,dest=build/dmpc-arm64.tar")
if [[ "${1:-}" == "--push" ]]; then
    image="${2:?usage: deploy/pi/build.sh [--push REGISTRY/IMAGE:TAG]}"
    output=(--push)
elif [[ $# -gt 0 ]]; then
    echo "usage: deploy/pi/build.sh [--push REGISTRY/IMAGE:TAG]" >&2
    exit 2
fi

mkdir -p build
docker buildx build \
    --platform linux/arm64 \
    --target runtime \
    --build-arg "DMPC_WARM_SIZES=${warm}" \
    --tag "${image}" \
    "${output[@]}" \
    .
if [[ "${output[0]}" == "--output" ]]; then
    echo "built ${image} -> build/dmpc-arm64.tar; on each Pi: docker load -i dmpc-arm64.tar" >&2
else
    echo "pushed ${image}" >&2
fi
