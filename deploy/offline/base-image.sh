#!/usr/bin/env bash
# A Python base image from Debian packages, for machines that reach no image registry:
#
#   deploy/offline/base-image.sh amd64      # -> image dmpc-base:bookworm-amd64
#   deploy/offline/base-image.sh arm64      # -> image dmpc-base:bookworm-arm64 (under qemu-user)
#
# debootstrap --variant=minbase bookworm with python3 and python3-venv (Python 3.11, the version the
# official python:3.11-slim-bookworm base has), docs, man pages and apt lists removed, then
# `docker import --platform linux/ARCH`. The Dockerfile builds on it as PYTHON_IMAGE. The mirror is
# the one configured for apt on this machine. An existing image of that name is kept (pass
# --rebuild to make it anew). Needs root, debootstrap and, for a foreign ARCH, binfmt_misc with
# qemu-user (deploy/offline/engine.sh sets both up).
set -euo pipefail

arch="${1:?usage: base-image.sh amd64|arm64 [--rebuild]}"
image="dmpc-base:bookworm-${arch}"
if [[ "${2:-}" != "--rebuild" ]] && docker image inspect "$image" >/dev/null 2>&1; then
    echo "base-image.sh: $image exists (--rebuild to make it anew)" >&2
    exit 0
fi
mirror=$(grep -hsE '^URIs:' /etc/apt/sources.list.d/debian.sources /etc/apt/sources.list.d/*.sources \
         | awk '{print $2}' | grep -v -- '-security' | head -n1 || true)
[[ -n "$mirror" ]] || mirror=$(grep -hsE '^deb ' /etc/apt/sources.list | awk '{print $2}' | head -n1)
[[ -n "$mirror" ]] || { echo "base-image.sh: no Debian mirror in the apt sources" >&2; exit 1; }

root=$(mktemp -d /var/tmp/dmpc-base-XXXXXX)
trap 'rm -rf "$root"' EXIT
start=$SECONDS
echo "base-image.sh: debootstrap bookworm ($arch) into $root" >&2
debootstrap --variant=minbase --arch="$arch" --include=python3,python3-venv,ca-certificates \
    bookworm "$root" "$mirror" > "$root.log" 2>&1 || { tail -n 30 "$root.log" >&2; exit 1; }
rm -f "$root.log"
# What a container never reads: package caches, docs, man pages, translations.
rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* \
       "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/info/* "$root"/usr/share/locale/*
# apt inside the image uses the same mirror as this machine.
echo "deb $mirror bookworm main" > "$root/etc/apt/sources.list"
tar -C "$root" -c . | docker import --platform "linux/${arch}" \
    --change 'ENV LANG=C.UTF-8' --change 'CMD ["python3"]' - "$image" > /dev/null
got=$(docker image inspect -f '{{.Architecture}}' "$image")
[[ "$got" == "$arch" ]] || { echo "base-image.sh: $image is labelled $got, not $arch" >&2; exit 1; }
echo "base-image.sh: $image ($(docker image inspect -f '{{.Size}}' "$image") bytes) in $((SECONDS - start)) s" >&2
