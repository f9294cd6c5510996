#!/usr/bin/env bash
# A flashable Raspberry Pi image (Pi 4; arm64) that runs one dmpc agent from boot (`make pi-image`; root):
#
#   sudo deploy/pi/image/build.sh      # -> build/dmpc-pi-<version>-arm64.img, .img.xz, .img.bmap
#   DMPC_WARM_SIZES="2:20 4:20" ...    # formation sizes N:H whose CasADi kernels are precompiled into the image
#
# Debian bookworm arm64 from Debian packages only: debootstrap under qemu-user 10 (registered for aarch64
# with binfmt_misc flags PF by deploy/offline/engine.sh --emulation), linux-image-arm64 and raspi-firmware as in
# Debian's own Raspberry Pi images (FAT partition RASPIFIRM on /boot/firmware, ext4 RASPIROOT on /), the
# agent runtime as a venv in /opt/dmpc/venv (the pins of deploy/requirements-runtime.txt, pip's CA
# bundle passed in, never kept) with the project editable in /opt/dmpc/app as in the Dockerfile, and the
# files beside this script (units, the boot-partition config, its validator). No loop devices: the
# partitions are made as files (mkfs.vfat + mtools, mkfs.ext4 -d) and written into the image laid out by
# sfdisk. Stages are cached in build/pi-image/cache by the hash of their inputs (the Debian system, the
# venv, the kernels), so a rebuild after a code change redoes only the last minutes.
# The last stdout line is one JSON object: {"image", "bytes", "xz_bytes", "bmap", "seconds", "stages"}.
set -euo pipefail
cd "$(dirname "$0")/../../.."
repo=$PWD
here=deploy/pi/image

log() { echo "pi-image: $*" >&2; }
[[ $(id -u) -eq 0 ]] || { log "needs root (debootstrap, chroot, file ownership in the image)"; exit 1; }

version=$(sed -n 's/^version = "\(.*\)"/\1/p' pyproject.toml)
warm_sizes="${DMPC_WARM_SIZES:-2:20 4:20}"
suite=bookworm
boot_mib=256
name="dmpc-pi-${version}-arm64"
out=build
work=build/pi-image
cache=$work/cache
root=$work/root
mkdir -p "$cache"
start=$SECONDS
stages=""
stage_done() { stages+="${stages:+, }\"$1\": $(( SECONDS - $2 ))"; log "$1 in $(( SECONDS - $2 )) s"; }

# --- host tools (Debian packages; qemu-user 10 as in deploy/offline/engine.sh) -------------------------
need=()
command -v debootstrap >/dev/null || need+=(debootstrap)
command -v mkfs.vfat >/dev/null || need+=(dosfstools)
command -v mcopy >/dev/null || need+=(mtools)
command -v sfdisk >/dev/null || need+=(fdisk)
command -v xz >/dev/null || need+=(xz-utils)
command -v bmaptool >/dev/null || need+=(bmap-tools)
if [[ ${#need[@]} -gt 0 ]]; then
    log "installing ${need[*]}"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
fi
# arm64 emulation (trixie's qemu-user 10, binfmt_misc flags PF) and debootstrap, installed if missing.
[[ $(uname -m) == aarch64 ]] || deploy/offline/engine.sh --emulation
mirror=$(grep -hsE '^URIs:' /etc/apt/sources.list.d/*.sources | awk '{print $2}' | grep -v -- '-security' | head -n1 || true)
[[ -n "$mirror" ]] || mirror=$(grep -hsE '^deb ' /etc/apt/sources.list | awk '{print $2}' | grep -v -- '-security' | head -n1 || true)
[[ -n "$mirror" ]] || { log "no Debian mirror in the apt sources"; exit 1; }

# --- chroot helpers ----------------------------------------------------------------------------------
mounted=()
mount_chroot() {
    mount -t proc proc "$root/proc"; mounted+=("$root/proc")
    mount --rbind /sys "$root/sys"; mount --make-rslave "$root/sys"; mounted+=("$root/sys")
    mount --rbind /dev "$root/dev"; mount --make-rslave "$root/dev"; mounted+=("$root/dev")
    mount -t tmpfs tmpfs "$root/tmp"; mounted+=("$root/tmp")
}
umount_chroot() {
    local m
    for (( k=${#mounted[@]}-1; k>=0; k-- )); do m=${mounted[k]}; umount -R "$m" 2>/dev/null || umount -lR "$m" || true; done
    mounted=()
}
trap umount_chroot EXIT
# A clean environment in the chroot: the host's pip settings (find-links, constraints) name host paths.
in_root() { chroot "$root" /usr/bin/env -i PATH=/usr/sbin:/usr/bin:/sbin:/bin HOME=/root LANG=C.UTF-8 \
            DEBIAN_FRONTEND=noninteractive "$@"; }
save_stage() { tar -C "$root" --xattrs --xattrs-include='*' --acls --numeric-owner -cf "$1.part" . && mv "$1.part" "$1"; }
load_stage() { rm -rf "$root"; mkdir -p "$root"; tar -C "$root" --xattrs --xattrs-include='*' --acls --numeric-owner -xf "$1"; }
key_of() { cat "$@" | sha256sum | cut -c1-16; }
# Succeeds, saying so, when stage $1's tar $2 is cached. A stage's own commands stay in the caller's `if` body:
# errexit holds there, and not in a function called as an `if` condition.
cached() { [[ -f $2 ]] && log "$1 from the cache ($2)"; }

# --- stage 1: the Debian system (debootstrap, kernel, Pi firmware, Wi-Fi, ssh, time sync) --------------
packages=systemd-sysv,udev,kmod,dbus,netbase,procps,iproute2,iputils-ping,less,ca-certificates,python3,python3-venv
packages+=,openssh-server,systemd-timesyncd,systemd-resolved,wpasupplicant,iw,wireless-regdb,fdisk,e2fsprogs,dosfstools
firmware_packages=(linux-image-arm64 raspi-firmware firmware-brcm80211)
system_key=$(echo "$suite $mirror $packages ${firmware_packages[*]}" | sha256sum | cut -c1-16)
system_tar=$cache/system-$system_key.tar
t0=$SECONDS
if ! cached "Debian system" "$system_tar"; then
    # An interrupted build starts again after a finished debootstrap (the marker names what it bootstrapped).
    if [[ ! -f "$work/debootstrapped-$system_key" ]]; then
        rm -rf "$root"; mkdir -p "$root"
        log "debootstrap $suite arm64 into $root (under qemu-user; about 10 minutes)"
        nice -n 5 debootstrap --arch=arm64 --variant=minbase --components=main,non-free-firmware --include="$packages" \
            "$suite" "$root" "$mirror" > "$work/debootstrap.log" 2>&1 || { tail -n 30 "$work/debootstrap.log" >&2; exit 1; }
        touch "$work/debootstrapped-$system_key"
    fi
    cat > "$root/etc/apt/sources.list" <<SRC
deb $mirror $suite main non-free-firmware
deb $mirror $suite-updates main non-free-firmware
deb ${mirror%/debian*}/debian-security $suite-security main non-free-firmware
SRC
    printf '#!/bin/sh\nexit 101\n' > "$root/usr/sbin/policy-rc.d"; chmod 755 "$root/usr/sbin/policy-rc.d"  # no daemons in the chroot
    rm -f "$root/etc/resolv.conf"; cp /etc/resolv.conf "$root/etc/resolv.conf"  # systemd-resolved left a link to /run
    mkdir -p "$root/boot/firmware"
    mount_chroot
    log "kernel, Raspberry Pi firmware, Wi-Fi firmware (the initramfs under qemu-user: about 15 minutes)"
    # One initramfs, made by the kernel's postinst; raspi-firmware's trigger would make it a second time.
    { in_root apt-get update -qq && in_root apt-get install -y -qq --no-install-recommends initramfs-tools \
        && sed -i 's/^update_initramfs=.*/update_initramfs=no/' "$root/etc/initramfs-tools/update-initramfs.conf" \
        && in_root apt-get install -y -qq --no-install-recommends "${firmware_packages[@]}"; } > "$work/apt.log" 2>&1 \
        || { tail -n 30 "$work/apt.log" >&2; exit 1; }
    sed -i 's/^update_initramfs=.*/update_initramfs=yes/' "$root/etc/initramfs-tools/update-initramfs.conf"
    in_root apt-get clean
    umount_chroot
    # What a robot never reads; the packages' copyright files stay (the image is handed on).
    find "$root/usr/share/doc" -mindepth 1 ! -type d ! -name copyright -delete
    rm -rf "$root"/var/lib/apt/lists/* "$root"/usr/share/man/* "$root"/usr/share/info/* \
           "$root"/usr/share/locale/* "$root"/var/cache/apt/*.bin "$root"/var/log/*.log
    save_stage "$system_tar"
    rm -f "$work/debootstrapped-$system_key"
fi
stage_done system "$t0"

# --- stage 2: the agent runtime venv (pinned wheels) and the compiled CasADi kernels -------------------
cert="${PIP_CERT:-$(pip config get global.cert 2>/dev/null || true)}"
[[ -n "$cert" && -f "$cert" ]] || cert=/etc/ssl/certs/ca-certificates.crt
venv_key=$(echo "$system_key $(key_of deploy/requirements-runtime.txt deploy/prune-venv.sh)" | sha256sum | cut -c1-16)
venv_tar=$cache/venv-$venv_key.tar
t0=$SECONDS
if ! cached venv "$venv_tar"; then
    load_stage "$system_tar"
    mount_chroot
    [[ -f "$cert" ]] && cp "$cert" "$root/tmp/pip-cert.pem"
    cp deploy/requirements-runtime.txt "$root/tmp/requirements-runtime.txt"
    log "venv /opt/dmpc/venv: pip install of deploy/requirements-runtime.txt (arm64 wheels, under qemu-user)"
    in_root python3 -m venv /opt/dmpc/venv
    in_root ${cert:+PIP_CERT=/tmp/pip-cert.pem} PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
        /opt/dmpc/venv/bin/pip install -q --only-binary=:all: -r /tmp/requirements-runtime.txt setuptools==84.2.1 \
        > "$work/pip.log" 2>&1 || { tail -n 30 "$work/pip.log" >&2; exit 1; }
    umount_chroot
    find "$root/opt/dmpc/venv" -name __pycache__ -prune -exec rm -rf {} +
    save_stage "$venv_tar"
fi
stage_done venv "$t0"

# The kernels depend on dmpc/ only (as in the Dockerfile's `kernels` stage); gcc is in the chroot for them alone.
kernels_key=$(echo "$venv_key $warm_sizes $(find dmpc -name '*.py' -print0 | sort -z | xargs -0 cat | sha256sum)" | sha256sum | cut -c1-16)
kernels_tar=$cache/kernels-$kernels_key.tar
t0=$SECONDS
if ! cached "CasADi kernels" "$kernels_tar"; then
    load_stage "$venv_tar"
    mount_chroot
    log "compiling the CasADi kernels for $warm_sizes (gcc under qemu-user; minutes)"
    { in_root apt-get update -qq && in_root apt-get install -y -qq --no-install-recommends gcc libc6-dev; } > "$work/gcc.log" 2>&1 \
        || { tail -n 30 "$work/gcc.log" >&2; exit 1; }
    mkdir -p "$root/tmp/src" && cp -r dmpc "$root/tmp/src/dmpc"
    for size in $warm_sizes; do
        in_root PYTHONPATH=/tmp/src /opt/dmpc/venv/bin/python -c \
            "import sys; from dmpc import compiled, problem; compiled.configure(compiled.BuildCache(folder=sys.argv[3])); problem.warm_up(int(sys.argv[1]), int(sys.argv[2]), agent_only=True)" \
            "${size%%:*}" "${size##*:}" /tmp/kernels >> "$work/gcc.log" 2>&1 || { tail -n 30 "$work/gcc.log" >&2; exit 1; }
    done
    tar -C "$root/tmp/kernels" -cf "$kernels_tar.part" casadi && mv "$kernels_tar.part" "$kernels_tar"
    umount_chroot
fi
stage_done kernels "$t0"

# --- stage 3: the project, the units and the configuration (seconds) ----------------------------------
t0=$SECONDS
load_stage "$venv_tar"
app=$root/opt/dmpc/app
mkdir -p "$app"
cp -r pyproject.toml README.md dmpc schemas services commands training models "$app/"
mkdir -p "$app/tools" && cp tools/__init__.py "$app/tools/"  # a package of pyproject's list; the runtime never loads it
find "$app" -name __pycache__ -prune -exec rm -rf {} +
mount_chroot
# Debian's raspi images: root by label; the console on the Pi's serial pins and on HDMI (the last one shows the boot).
# raspi-firmware's hook then writes config.txt and cmdline.txt and copies the kernel, initrd and device trees.
sed -i -e 's|^#\?ROOTPART=.*|ROOTPART=LABEL=RASPIROOT|' -e 's|^#\?CONSOLES=.*|CONSOLES="ttyS1,115200 tty0"|' \
    "$root/etc/default/raspi-firmware"
in_root DEB_MAINT_PARAMS=configure /etc/kernel/postinst.d/z50-raspi-firmware > "$work/firmware.log" 2>&1 \
    || { cat "$work/firmware.log" >&2; exit 1; }
grep -q 'root=LABEL=RASPIROOT' "$root/boot/firmware/cmdline.txt" || { log "cmdline.txt: $(cat "$root/boot/firmware/cmdline.txt")"; exit 1; }
cp deploy/prune-venv.sh "$root/tmp/prune-venv.sh"
# Editable as in the Dockerfile (models/ beside the packages), then pruned of what the runtime never loads.
{ in_root /opt/dmpc/venv/bin/pip install -q --no-deps --no-build-isolation --no-index -e /opt/dmpc/app \
    && in_root sh /tmp/prune-venv.sh /opt/dmpc/venv \
    && in_root /opt/dmpc/venv/bin/python -m compileall -q -j 2 /opt/dmpc/venv/lib /opt/dmpc/app; } > "$work/app.log" 2>&1 || { tail -n 30 "$work/app.log" >&2; exit 1; }
umount_chroot
mkdir -p "$root/var/cache/dmpc"
tar -C "$root/var/cache/dmpc" -xf "$kernels_tar"

# The agent's user (numeric like the container's, 10001), the boot-time config, the units.
chroot "$root" /usr/sbin/groupadd --system --gid 10001 dmpc
chroot "$root" /usr/sbin/useradd --no-log-init --system --uid 10001 --gid 10001 --home-dir /var/lib/dmpc --shell /usr/sbin/nologin dmpc
mkdir -p "$root/var/lib/dmpc/runs"
chown -R 10001:10001 "$root/var/lib/dmpc" "$root/var/cache/dmpc"
install -D -m 0755 $here/dmpc_config.py "$root/usr/local/lib/dmpc/dmpc_config.py"
install -D -m 0755 $here/growroot.sh "$root/usr/local/lib/dmpc/growroot.sh"
install -m 0644 $here/dmpc-config.service $here/dmpc-agent.service $here/dmpc-growroot.service "$root/etc/systemd/system/"
install -D -m 0644 $here/journald.conf "$root/etc/systemd/journald.conf.d/50-dmpc.conf"
install -D -m 0644 $here/sshd.conf "$root/etc/ssh/sshd_config.d/50-dmpc.conf"
install -D -m 0644 $here/ssh-hostkeys.conf "$root/etc/systemd/system/ssh.service.d/50-hostkeys.conf"
install -D -m 0644 $here/wait-online.conf "$root/etc/systemd/system/systemd-networkd-wait-online.service.d/50-any.conf"
install -D -m 0644 $here/wired.network "$root/etc/systemd/network/50-wired.network"
install -D -m 0644 $here/wireless.network "$root/etc/systemd/network/50-wireless.network"
install -D -m 0644 $here/wpa_supplicant.conf "$root/etc/systemd/system/wpa_supplicant@wlan0.service.d/50-dmpc.conf"
# wpa_supplicant starts when a Wi-Fi device appears (not at multi-user, which would wait for one that a board lacks).
mkdir -p "$root/etc/systemd/system/sys-subsystem-net-devices-wlan0.device.wants"
ln -sf /lib/systemd/system/wpa_supplicant@.service \
    "$root/etc/systemd/system/sys-subsystem-net-devices-wlan0.device.wants/wpa_supplicant@wlan0.service"
cat > "$root/etc/fstab" <<'FSTAB'
LABEL=RASPIROOT /              ext4 rw,noatime,commit=60 0 1
LABEL=RASPIFIRM /boot/firmware vfat rw,noatime,umask=0077 0 2
FSTAB
echo robot > "$root/etc/hostname"
printf '127.0.0.1\tlocalhost\n127.0.1.1\trobot\n::1\t\tlocalhost ip6-localhost ip6-loopback\n' > "$root/etc/hosts"
ln -sf /run/systemd/resolve/stub-resolv.conf "$root/etc/resolv.conf"
# Every robot gets its own identity on its first boot: machine id (empty file: systemd makes one), ssh host keys.
: > "$root/etc/machine-id"; rm -f "$root/var/lib/dbus/machine-id" "$root"/etc/ssh/ssh_host_*
rm -f "$root/usr/sbin/policy-rc.d"
# The root account has no password: ssh with the key from the boot partition, or the console of a Pi at hand.
chroot "$root" /usr/bin/passwd -d root > /dev/null
chroot "$root" /usr/bin/systemctl enable -q systemd-networkd systemd-resolved systemd-timesyncd ssh \
    dmpc-growroot.service dmpc-config.service dmpc-agent.service
chroot "$root" /usr/bin/systemctl set-default -q multi-user.target
chroot "$root" /usr/bin/systemctl disable -q wpa_supplicant.service 2>/dev/null || true  # the D-Bus one: unused
chroot "$root" /usr/bin/systemctl mask -q apt-daily.timer apt-daily-upgrade.timer e2scrub_reap.service 2>/dev/null || true
install -m 0644 $here/dmpc-agent.env.example "$root/boot/firmware/dmpc-agent.env"
printf '# one public key a line: installed for root at every boot (ssh root@<robot>)\n' > "$root/boot/firmware/authorized_keys"
echo "dmpc-pi $version $(git -C "$repo" rev-parse --short HEAD 2>/dev/null || echo unknown) $(date -u +%Y-%m-%dT%H:%MZ)" > "$root/etc/dmpc-release"
stage_done config "$t0"

# --- stage 4: the partitions as files, then the image (no loop devices) --------------------------------
t0=$SECONDS
rm -f "$out/$name".img*
fat=$work/boot.fat
ext=$work/root.ext4
rm -f "$fat" "$ext"
mkfs.vfat -F 32 -n RASPIFIRM -C "$fat" $(( boot_mib * 1024 )) > /dev/null
mcopy -s -Q -i "$fat" "$root"/boot/firmware/* ::/
find "$root/boot/firmware" -mindepth 1 -delete
used_mib=$(du -s --block-size=1M "$root" | cut -f1)
root_mib=$(( used_mib * 13 / 10 + 256 ))  # room for the journal and logs; the first boot grows it to the card
mkfs.ext4 -q -L RASPIROOT -d "$root" -E root_owner=0:0 "$ext" "${root_mib}M" 2>&1 | grep -v '^Creating regular file' >&2 || true
[[ -s "$ext" ]] || { log "mkfs.ext4 failed"; exit 1; }
img=$out/$name.img
total_mib=$(( 4 + boot_mib + root_mib ))
truncate -s "${total_mib}M" "$img"
sfdisk -q "$img" <<LAYOUT
label: dos
start=4MiB, size=${boot_mib}MiB, type=c, bootable
start=$(( 4 + boot_mib ))MiB, size=${root_mib}MiB, type=83
LAYOUT
dd if="$fat" of="$img" bs=1M seek=4 conv=notrunc,sparse status=none
dd if="$ext" of="$img" bs=1M seek=$(( 4 + boot_mib )) conv=notrunc,sparse status=none
rm -f "$fat" "$ext"
stage_done image "$t0"

t0=$SECONDS
bmaptool -q create -o "$out/$name.img.bmap" "$img"
nice -n 5 xz -T2 -6 -k -f "$img"
stage_done compress "$t0"
bytes=$(stat -c %s "$img")
xz_bytes=$(stat -c %s "$img.xz")
log "$img: $((bytes / 1000000)) MB ($(( $(du -k "$img" | cut -f1) / 1000 )) MB allocated), $img.xz: $((xz_bytes / 1000000)) MB"
echo "{\"image\": \"$img\", \"bytes\": $bytes, \"xz_bytes\": $xz_bytes, \"bmap\": \"$out/$name.img.bmap\", \"root_mib\": $root_mib, \"seconds\": $(( SECONDS - start )), \"stages\": {$stages}}"
