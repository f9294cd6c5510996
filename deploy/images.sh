#!/usr/bin/env bash
# Builds the dmpc images, with or without an image registry (`make images`):
#
#   deploy/images.sh                     # runtime for amd64 and arm64, and the offline Prometheus
#   deploy/images.sh --arch amd64        # only some architectures (comma-separated)
#   deploy/images.sh --trainer           # also dmpc-trainer:local (torch CPU) for this machine: compose profile trainer
#   deploy/images.sh --trainer --cluster # and dmpc-cluster:local (the trainer with Dask and tools/): profile cluster
#   PYTHON_IMAGE=python:3.11-slim-bookworm deploy/images.sh     # force the official base image
#
# Tags: dmpc-agent:<version>-<arch> for each architecture, dmpc-agent:local for this machine's one
# (what compose.yaml runs), dmpc-prometheus:local (deploy/offline/prometheus.Dockerfile). The base is
# PYTHON_IMAGE when set, else the official python:3.11-slim-bookworm when a registry answers, else
# dmpc-base:bookworm-<arch> made from Debian packages (deploy/offline/base-image.sh). pip's CA bundle
# (PIP_CERT, else pip's configured `cert`, else the system bundle) goes in as a build secret, never into
# a layer. The trainer's torch comes from a local CPU wheel when TORCH_WHEELS (else pip's configured
# find-links) is a folder holding torch-2.13.0+cpu for this machine, else from PyTorch's CPU index.
# The last stdout line is one JSON object: {"images": {TAG: BYTES}, "base": ..., "seconds": T}.
set -euo pipefail
cd "$(dirname "$0")/.."

arches="amd64,arm64"
trainer=0
cluster=0
while [[ $# -gt 0 ]]; do
    case "$1" in
        --arch) arches="${2:?--arch needs a value}"; shift 2 ;;
        --trainer) trainer=1; shift ;;
        --cluster) cluster=1; trainer=1; shift ;;
        *) echo "usage: deploy/images.sh [--arch amd64,arm64] [--trainer] [--cluster]" >&2; exit 2 ;;
    esac
done
start=$SECONDS
deploy/offline/engine.sh
version=$(sed -n 's/^version = "\(.*\)"/\1/p' pyproject.toml)
host_arch=$(dpkg --print-architecture 2>/dev/null || { [[ $(uname -m) == aarch64 ]] && echo arm64 || echo amd64; })
official=python:3.11-slim-bookworm

cert="${PIP_CERT:-$(pip config get global.cert 2>/dev/null || true)}"
[[ -n "$cert" && -f "$cert" ]] || cert=/etc/ssl/certs/ca-certificates.crt
secret=()
[[ -f "$cert" ]] && secret=(--secret "id=pip_cert,src=$cert")

base_for() {  # the base image of one architecture
    if [[ -n "${PYTHON_IMAGE:-}" ]]; then echo "$PYTHON_IMAGE"; return; fi
    if docker image inspect "$official" >/dev/null 2>&1 \
        || timeout 60 docker pull -q --platform "linux/$1" "$official" >/dev/null 2>&1; then
        echo "$official"; return
    fi
    echo "images.sh: no registry answers for $official; base from Debian packages" >&2
    deploy/offline/base-image.sh "$1" >&2
    echo "dmpc-base:bookworm-$1"
}

tags=()
host_base=""
mkdir -p build
IFS=, read -r -a wanted <<< "$arches"
for arch in "${wanted[@]}"; do
    base=$(base_for "$arch")
    tag="dmpc-agent:${version}-${arch}"
    echo "images.sh: building $tag on $base" >&2
    t0=$SECONDS
    docker buildx build --load --progress=plain --platform "linux/$arch" --target runtime \
        --build-arg "PYTHON_IMAGE=$base" ${DMPC_WARM_SIZES:+--build-arg "DMPC_WARM_SIZES=$DMPC_WARM_SIZES"} \
        "${secret[@]}" -t "$tag" . > "build/images-$arch.log" 2>&1 \
        || { tail -n 40 "build/images-$arch.log" >&2; echo "images.sh: $tag failed (log build/images-$arch.log)" >&2; exit 1; }
    got=$(docker image inspect -f '{{.Architecture}}' "$tag")
    [[ "$got" == "$arch" ]] || { echo "images.sh: $tag is labelled $got" >&2; exit 1; }
    echo "images.sh: $tag in $((SECONDS - t0)) s" >&2
    rm -f "build/images-$arch.log"
    tags+=("$tag")
    if [[ "$arch" == "$host_arch" ]]; then
        host_base="$base"
        docker tag "$tag" dmpc-agent:local
        tags+=(dmpc-agent:local)
        docker buildx build --load -q -f deploy/offline/prometheus.Dockerfile --build-arg "BASE=${base/python:3.11-slim-bookworm/debian:bookworm-slim}" \
            -t dmpc-prometheus:local deploy/offline > /dev/null
        tags+=(dmpc-prometheus:local)
        if [[ $trainer == 1 ]]; then
            wheels="${TORCH_WHEELS:-$(pip config get global.find-links 2>/dev/null || true)}"
            context=()
            if compgen -G "${wheels:-/nonexistent}/torch-2.13.0+cpu-*$(uname -m).whl" > /dev/null; then
                context=(--build-context "torch_wheels=$wheels")
                echo "images.sh: dmpc-trainer:local with torch from $wheels" >&2
            fi
            t0=$SECONDS
            docker buildx build --load --progress=plain --platform "linux/$arch" --target trainer \
                --build-arg "PYTHON_IMAGE=$base" "${context[@]}" "${secret[@]}" -t dmpc-trainer:local . \
                > build/images-trainer.log 2>&1 \
                || { tail -n 40 build/images-trainer.log >&2; echo "images.sh: dmpc-trainer:local failed (log build/images-trainer.log)" >&2; exit 1; }
            echo "images.sh: dmpc-trainer:local in $((SECONDS - t0)) s" >&2
            rm -f build/images-trainer.log
            tags+=(dmpc-trainer:local)
            if [[ $cluster == 1 ]]; then
                t0=$SECONDS
                docker buildx build --load --progress=plain --platform "linux/$arch" --target cluster \
                    --build-arg "PYTHON_IMAGE=$base" "${context[@]}" --build-context tools=./tools "${secret[@]}" \
                    -t dmpc-cluster:local . > build/images-cluster.log 2>&1 \
                    || { tail -n 40 build/images-cluster.log >&2; echo "images.sh: dmpc-cluster:local failed (log build/images-cluster.log)" >&2; exit 1; }
                echo "images.sh: dmpc-cluster:local in $((SECONDS - t0)) s" >&2
                rm -f build/images-cluster.log
                tags+=(dmpc-cluster:local)
            fi
        fi
    fi
done

sizes=""
for tag in "${tags[@]}"; do
    bytes=$(docker image inspect -f '{{.Size}}' "$tag")
    echo "images.sh: $tag $((bytes / 1000000)) MB" >&2
    sizes+="${sizes:+, }\"$tag\": $bytes"
done
echo "{\"images\": {$sizes}, \"base\": \"$host_base\", \"seconds\": $((SECONDS - start))}"
