#!/usr/bin/env bash
# Makes this machine able to build and run the dmpc images without any image registry:
#
#   deploy/offline/engine.sh              # idempotent; `make images` and `make e2e` call it first
#   deploy/offline/engine.sh --emulation  # debootstrap and arm64 emulation only (`make pi-image`)
#   deploy/offline/engine.sh --check      # only: are the running engine and compose new enough (exit 1 with why)
#
# - a Docker engine with the compose v2 plugin and buildx: used as found, else Debian packages
#   (docker.io 26, docker-compose 2.26, docker-buildx 0.13 from trixie, pinned so that nothing else
#   on the machine moves to trixie; they run on bookworm's glibc);
# - debootstrap, for base images made from Debian packages (deploy/offline/base-image.sh);
# - arm64 emulation: trixie's qemu-user 10 registered with binfmt_misc (flags PF). Bookworm's
#   qemu-user-static 7.2 segfaults when onnxruntime is imported in an arm64 container.
# - dockerd started in the background when none answers (log: /var/log/dmpc-dockerd.log).
# The Debian mirror is the one already configured for apt on this machine; no host name is written
# here. Needs root for the installs; does nothing that is already in place.
set -euo pipefail

log() { echo "engine.sh: $*" >&2; }
need_root() { [[ $(id -u) -eq 0 ]] || { log "needs root to $1"; exit 1; }; }

apt_updated=0
apt_install() {
    need_root "install $*"
    if [[ $apt_updated -eq 0 ]]; then apt-get update -qq; apt_updated=1; fi
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "$@" >/dev/null
}

debian_mirror() {
    # The URI of the configured Debian archive (deb822 or one-line sources).
    local uri
    uri=$(grep -hsE '^URIs:' /etc/apt/sources.list.d/*.sources | awk '{print $2}' | grep -v -- '-security' | head -n1 || true)
    if [[ -z "$uri" ]]; then
        uri=$(grep -hsE '^deb ' /etc/apt/sources.list /etc/apt/sources.list.d/*.list | awk '{print $2}' | grep -v -- '-security' | head -n1 || true)
    fi
    [[ -n "$uri" ]] || { log "no Debian mirror found in the apt sources"; exit 1; }
    echo "$uri"
}

add_trixie() {
    [[ -f /etc/apt/sources.list.d/dmpc-trixie.sources ]] && return 0
    need_root "add the trixie apt source"
    log "adding Debian trixie as a pinned apt source (priority 100: only what is asked for by -t trixie)"
    cat > /etc/apt/sources.list.d/dmpc-trixie.sources <<SRC
Types: deb
URIs: $(debian_mirror)
Suites: trixie
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
    printf 'Package: *\nPin: release n=trixie\nPin-Priority: 100\n' > /etc/apt/preferences.d/dmpc-trixie
    apt_updated=0
}

engine_packages() {
    # A docker CLI alone (no dockerd) is not enough; compose and buildx must be plugins of it.
    if command -v dockerd >/dev/null && docker compose version >/dev/null 2>&1 && docker buildx version >/dev/null 2>&1; then
        return 0
    fi
    add_trixie
    log "installing docker.io, docker-compose, docker-buildx from trixie"
    apt_install -t trixie docker.io docker-compose docker-buildx
    # An older client elsewhere on PATH (e.g. /usr/local/bin/docker) would not find the plugins.
    mkdir -p /usr/local/lib/docker/cli-plugins
    ln -sf /usr/libexec/docker/cli-plugins/docker-compose /usr/local/lib/docker/cli-plugins/docker-compose
    ln -sf /usr/libexec/docker/cli-plugins/docker-buildx /usr/local/lib/docker/cli-plugins/docker-buildx
}

tools() {
    command -v debootstrap >/dev/null || { log "installing debootstrap"; apt_install debootstrap; }
    if [[ ! -x /usr/bin/qemu-aarch64 ]] || ! /usr/bin/qemu-aarch64 --version | grep -qE 'version (9|1[0-9])\.'; then
        add_trixie
        log "installing qemu-user 10 from trixie (arm64 emulation)"
        apt_install -t trixie qemu-user
    fi
}

binfmt() {
    [[ -d /proc/sys/fs/binfmt_misc ]] || return 0
    mountpoint -q /proc/sys/fs/binfmt_misc || mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc
    [[ -e /proc/sys/fs/binfmt_misc/qemu-aarch64 ]] && return 0
    need_root "register qemu-aarch64"
    log "registering /usr/bin/qemu-aarch64 for arm64 binaries (flags PF)"
    local magic='\x7fELF\x02\x01\x01\x00\x00\x00\x00\x00\x00\x00\x00\x00\x02\x00\xb7\x00'
    local mask='\xff\xff\xff\xff\xff\xff\xff\x00\xff\xff\xff\xff\xff\xff\xff\xff\xfe\xff\xff\xff'
    echo ":qemu-aarch64:M::${magic}:${mask}:/usr/bin/qemu-aarch64:PF" > /proc/sys/fs/binfmt_misc/register
}

daemon() {
    docker info >/dev/null 2>&1 && return 0
    need_root "start dockerd"
    log "starting dockerd (log /var/log/dmpc-dockerd.log)"
    # setsid: the daemon outlives this script and is not killed with make's process group.
    setsid dockerd --storage-driver=overlay2 >/var/log/dmpc-dockerd.log 2>&1 < /dev/null &
    for _ in $(seq 60); do
        docker info >/dev/null 2>&1 && return 0
        sleep 1
    done
    log "dockerd did not answer within 60 s; see /var/log/dmpc-dockerd.log"
    tail -n 20 /var/log/dmpc-dockerd.log >&2
    exit 1
}

# The oldest engine and compose that run compose.yaml and its overrides (README, "Engines"; commands/fleet.py holds
# the same engine minimum for `dmpc fleet`): Engine 20.10 (API 1.41) was tried here with our files; the offline and
# insecure overrides use the merge tags !reset and !override, which Compose reads from 2.24.4 on.
MIN_ENGINE_API=1.41
MIN_COMPOSE=2.24.4

version_ge() {  # version_ge A B: A >= B, dotted numbers
    [[ "$(printf '%s\n%s\n' "$2" "$1" | sort -V | head -n1)" == "$2" ]]
}

check_versions() {
    local api compose
    api=$(docker version --format '{{.Server.APIVersion}}' 2>/dev/null || true)
    compose=$(docker compose version --short 2>/dev/null | sed 's/^v//' || true)
    if [[ -z "$api" ]]; then
        log "no Docker engine answers at ${DOCKER_HOST:-unix:///var/run/docker.sock}"
        exit 1
    fi
    if ! version_ge "$api" "$MIN_ENGINE_API"; then
        log "the Docker engine $(docker version --format '{{.Server.Version}}' 2>/dev/null) speaks API $api; compose.yaml needs API $MIN_ENGINE_API (Engine 20.10) or later"
        exit 1
    fi
    if [[ -z "$compose" ]] || ! version_ge "$compose" "$MIN_COMPOSE"; then
        log "docker compose is ${compose:-missing}; compose.yaml and its overrides need Compose $MIN_COMPOSE or later (the compose v2 plugin)"
        exit 1
    fi
}

if [[ ${1:-} == --check ]]; then
    check_versions
    exit 0
fi
if [[ ${1:-} == --emulation ]]; then
    tools
    binfmt
    log "ready: $(/usr/bin/qemu-aarch64 --version | head -n1)"
    exit 0
fi
[[ $# -eq 0 ]] || { log "unknown argument $1 (known: --emulation, --check)"; exit 2; }
engine_packages
tools
binfmt
daemon
check_versions
log "ready: $(docker version --format 'engine {{.Server.Version}}'), $(docker compose version --short | sed 's/^/compose /'), $(/usr/bin/qemu-aarch64 --version | head -n1)"
