#!/usr/bin/env bash
# The compose swarm on an older Docker engine: Debian bookworm's docker.io (Engine 20.10, API 1.41, the oldest that
# README's "Engines" promises), unpacked into build/engine-<version> from the Debian package, not installed.
#
#   sudo deploy/offline/try-engine.sh            # after `make e2e` or `make images --trainer` built the images
#
# The usual engine is stopped meanwhile (two daemons would manage the same iptables chains and bridge) and started
# again at the end. The old one gets its own data root, exec root and socket; the images are copied into it with
# `docker save | docker load`; then `python -m tools.e2e --skip-build --skip-arm64 --skip-fleet` runs against it
# (DOCKER_HOST), with the machine's docker CLI and compose plugin. The last stdout line is e2e's JSON.
set -euo pipefail
cd "$(dirname "$0")/../.."
[[ $(id -u) -eq 0 ]] || { echo "try-engine.sh: needs root (it starts a Docker daemon)" >&2; exit 1; }

version=${ENGINE_VERSION:-20.10.24+dfsg1-1+deb12u1+b6}
dir="build/engine-${version%%+*}"
sock=/var/run/docker-old.sock
log() { echo "try-engine.sh: $*" >&2; }

if [[ ! -x "$dir/usr/sbin/dockerd" ]]; then
    mkdir -p "$dir"
    log "unpacking docker.io $version (Debian) into $dir"
    (cd "$dir" && apt-get download -qq "docker.io=$version" && dpkg-deb -x docker.io_*.deb . && rm -f docker.io_*.deb)
fi
images=(dmpc-agent:local dmpc-prometheus:local dmpc-trainer:local)
docker image inspect "${images[@]}" >/dev/null || { log "build the images first (make e2e)"; exit 1; }
log "saving ${images[*]}"
docker save -o "$dir/images.tar" "${images[@]}"

restart_usual() {
    [[ -n "${old_pid:-}" ]] && kill "$old_pid" 2>/dev/null && wait "$old_pid" 2>/dev/null || true
    rm -f "$sock"
    unset DOCKER_HOST
    log "starting the usual engine again"
    deploy/offline/engine.sh >&2
}
log "stopping the usual engine"
pkill -x dockerd || true
for _ in $(seq 60); do pgrep -x dockerd >/dev/null || break; sleep 1; done
trap restart_usual EXIT

# Its own docker-init and docker-proxy first on PATH; runc and containerd are the machine's.
PATH="$PWD/$dir/usr/sbin:$PWD/$dir/usr/bin:$PATH" "$dir/usr/sbin/dockerd" --data-root /var/lib/docker-old \
    --exec-root /var/run/docker-old --pidfile /var/run/docker-old.pid -H "unix://$sock" \
    --storage-driver overlay2 >"$dir/dockerd.log" 2>&1 &
old_pid=$!
export DOCKER_HOST="unix://$sock"
for _ in $(seq 60); do docker info >/dev/null 2>&1 && break; sleep 1; done
docker info >/dev/null 2>&1 || { tail -n 30 "$dir/dockerd.log" >&2; exit 1; }
log "running: engine $(docker version --format '{{.Server.Version}} (API {{.Server.APIVersion}})'), compose $(docker compose version --short)"
docker load -i "$dir/images.tar" >&2
rm -f "$dir/images.tar"
.venv/bin/python -m tools.e2e --skip-build --skip-arm64 --skip-fleet
