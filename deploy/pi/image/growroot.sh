#!/bin/sh
# Grows the partition of / to the end of its disk and the ext4 on it, online (dmpc-growroot.service, once).
set -eu
src=$(findmnt -no SOURCE /)                         # /dev/mmcblk0p2 on a Pi, /dev/vda2 in QEMU
disk=/dev/$(lsblk -no PKNAME "$src")
part=$(cat "/sys/class/block/$(basename "$src")/partition")
echo ", +" | sfdisk --quiet --no-reread --no-tell-kernel -N "$part" "$disk"
partx -u -n "$part" "$disk"
resize2fs "$src"
mkdir -p /var/lib/misc && touch /var/lib/misc/dmpc-root-grown
echo "growroot: $src now $(lsblk -bno SIZE "$src") bytes"
