#!/bin/sh
# Stage 2: PID 1 of the QEMU guest, running on the host's root (read-only 9p).
# Sets up tmpfs mounts, mounts the writable results share, creates vcan0, runs the
# command in "$mrr_results/job.sh" (written by run_suite.py) and writes its exit code
# to "$mrr_results/rc". The host takes the result ONLY from that file.
B=/bin/busybox
log() { echo "[vcan-guest $($B cut -d" " -f1 /proc/uptime 2>/dev/null)s] $*"; }
finish() {
    $B sync
    $B poweroff -f
    $B sleep 30
}
die() { log "FAILED: $*"; finish; }

[ -n "$mrr_results" ] || die "mrr_results not set on the kernel command line"
# A tmpfs over /tmp or /run would hide a checkout (and its results folder) that lives there, as a
# CI runner's clone may: those stay the host's, read-only, and the scratch space moves to /dev/shm.
under() { case "$1/" in "$2"/*) return 0;; esac; return 1; }
covers() { under "$mrr_repo" "$1" || under "$mrr_results" "$1"; }
$B mkdir -p /dev/shm /dev/pts
$B mount -t tmpfs -o mode=1777 tmpfs /dev/shm || die "tmpfs /dev/shm"
$B mount -t devpts devpts /dev/pts 2>/dev/null
SCRATCH=/tmp
if covers /tmp; then SCRATCH=/dev/shm; else $B mount -t tmpfs -o mode=1777 tmpfs /tmp || die "tmpfs /tmp"; fi
covers /run || $B mount -t tmpfs -o mode=755 tmpfs /run || die "tmpfs /run"
$B mount -t 9p -o trans=virtio,version=9p2000.L,msize=512000 results "$mrr_results" \
    || die "mount of the results share on $mrr_results"

$B ip link set up dev lo
$B ip link add dev vcan0 type vcan || die "ip link add vcan0 type vcan"
$B ip link set up dev vcan0 || die "ip link set up vcan0"

export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
export HOME=$SCRATCH TMPDIR=$SCRATCH LANG=C.UTF-8 TERM=dumb COLUMNS=120
export PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PY_COLORS=0 MPLBACKEND=Agg
export HYPOTHESIS_STORAGE_DIRECTORY=$SCRATCH/hypothesis
export MRR_HIL_REQUIRE_VCAN=1 MRR_HIL_VCAN_GUEST=1
cd "$mrr_repo" || die "cd $mrr_repo"
# The host root must be read-only in here (QEMU readonly=on + ro mount).
if $B touch "$mrr_repo/.vcan-guest-write-probe" 2>/dev/null; then
    $B rm -f "$mrr_repo/.vcan-guest-write-probe"
    die "the host root is WRITABLE inside the guest; refusing to run"
fi
log "kernel $($B uname -r), vcan0 up, host root read-only, $($B nproc) CPUs; running: $($B cat "$mrr_results/job.sh")"
# Piped through cat so pytest sees no terminal (plain, line-oriented output).
( /bin/sh "$mrr_results/job.sh" </dev/null; echo "$?" > "$mrr_results/rc.tmp" ) 2>&1 | $B cat
if [ -f "$mrr_results/rc.tmp" ] && $B mv "$mrr_results/rc.tmp" "$mrr_results/rc"; then
    log "pytest exit code $($B cat "$mrr_results/rc")"
else
    log "could not write the exit code file"
fi
finish
