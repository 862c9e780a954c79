#!/bin/busybox sh
# Stage 1: /init of the tiny initramfs built by tools/vcan/guest_image.py.
# Loads the modules listed in /modules.order (virtio, 9p, CAN), mounts the host's
# root read-only over 9p and switch_roots into stage 2 (tools/vcan/guest_stage2.sh).
# Parameters arrive as environment variables from the kernel command line:
#   mrr_stage2   absolute path (on the host root) of the stage-2 script
#   mrr_repo     repository root,  mrr_results  writable results folder (own 9p share)
B=/bin/busybox
fail() {
    echo "[vcan-guest] stage 1 FAILED: $*"
    $B sync
    $B poweroff -f
    $B sleep 30
}
$B mkdir -p /proc /sys /dev /newroot
$B mount -t proc proc /proc
$B mount -t sysfs sysfs /sys
$B mount -t devtmpfs devtmpfs /dev 2>/dev/null
for m in $($B cat /modules.order); do
    $B insmod "/lib/modules/$m" || fail "insmod $m"
done
$B mount -t 9p -o ro,trans=virtio,version=9p2000.L,msize=512000,cache=loose hostroot /newroot \
    || fail "mount of the host root (9p tag hostroot)"
[ -n "$mrr_stage2" ] && [ -f "/newroot$mrr_stage2" ] || fail "stage-2 script '$mrr_stage2' not found on the host root"
$B mount --move /dev /newroot/dev || fail "move /dev"
$B mount --move /sys /newroot/sys || fail "move /sys"
$B mount --move /proc /newroot/proc || fail "move /proc"
exec $B switch_root /newroot /bin/sh "$mrr_stage2"
fail "switch_root"
