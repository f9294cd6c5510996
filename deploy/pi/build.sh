#!/usr/bin/env bash
# Builds the agent runtime image for Raspberry Pi 5 (linux/arm64) and saves it for the Pis:
#
#   deploy/pi/build.sh          # -> build/dmpc-agent-<version>-arm64.tar (`dmpc fleet deploy` loads it onto each Pi)
#
# deploy/images.sh does the build: offline-capable (Debian-package base when no registry answers),
# arm64 under qemu-user on an x86 machine (installed and registered by deploy/offline/engine.sh; root).
# DMPC_WARM_SIZES ("N:H ...", default "4:20") are the formation sizes whose CasADi kernels are
# precompiled into the image; put your fleet's N there. With a registry the Pis can reach, push instead:
#   docker tag dmpc-agent:<version>-arm64 REGISTRY/dmpc-agent:<version>-arm64 && docker push REGISTRY/dmpc-agent:<version>-arm64
set -euo pipefail
cd "$(dirname "$0")/../.."
[[ $# -eq 0 ]] || { echo "usage: deploy/pi/build.sh   (variables: DMPC_WARM_SIZES)" >&2; exit 2; }

deploy/images.sh --arch arm64 >&2
version=$(sed -n 's/^version = "\(.*\)"/\1/p' pyproject.toml)
image="dmpc-agent:${version}-arm64"
mkdir -p build
docker save -o "build/dmpc-agent-${version}-arm64.tar" "$image"
echo "built $image -> build/dmpc-agent-${version}-arm64.tar ($(du -h "build/dmpc-agent-${version}-arm64.tar" | cut -f1))" >&2
