#!/bin/busybox sh
# /init of the vcan-vm-test initramfs (busybox sh, PID 1).
# Loads the modules, mounts the host's root read-only and the writable output
# share over virtio-9p, creates vcan0, then chroots into the host root and runs
# the test script (rig.test=, scripts/vm/guest-test.sh) there. Always ends with a VCAN-VM-RESULT line on the
# console and powers off.
/bin/busybox --install -s /bin
export PATH=/bin

result() {
    echo "VCAN-VM-RESULT: $*"
    sync
    poweroff -f
}

mount -t proc proc /proc
mount -t sysfs sysfs /sys
mount -t devtmpfs devtmpfs /dev
echo "guest: kernel $(uname -r) up at $(cut -d' ' -f1 /proc/uptime) s"

for arg in $(cat /proc/cmdline); do
    case "$arg" in
    rig.root=*) RIG_ROOT=${arg#rig.root=} ;;
    rig.venv=*) RIG_VENV=${arg#rig.venv=} ;;
    rig.out=*) RIG_OUT=${arg#rig.out=} ;;
    rig.test=*) RIG_TEST=${arg#rig.test=} ;;
    rig.deadline=*) RIG_DEADLINE=${arg#rig.deadline=} ;;
    esac
done
[ -n "$RIG_ROOT" ] && [ -n "$RIG_VENV" ] && [ -n "$RIG_OUT" ] && [ -n "$RIG_TEST" ] \
    || result "FAIL rig.root, rig.venv, rig.out or rig.test missing on the kernel command line"

while read -r ko; do
    insmod "/lib/modules/$ko" || result "FAIL insmod $ko"
done </lib/modules/order

NEW=/newroot
# The virtio devices appear asynchronously after virtio_pci binds.
tries=0
until mount -t 9p -o trans=virtio,version=9p2000.L,ro,cache=loose,msize=512000 hostroot $NEW 2>/dev/null; do
    tries=$((tries + 1))
    [ $tries -lt 50 ] || result "FAIL cannot mount the host root over 9p"
    usleep 100000
done
mount -t 9p -o trans=virtio,version=9p2000.L,rw,msize=512000 out "$NEW$RIG_OUT" || result "FAIL cannot mount the output share at $RIG_OUT"
mount -t proc proc $NEW/proc
mount -t sysfs sysfs $NEW/sys
mount -t devtmpfs devtmpfs $NEW/dev
mkdir -p $NEW/dev/shm $NEW/dev/pts
mount -t tmpfs tmpfs $NEW/dev/shm
mount -t devpts devpts $NEW/dev/pts
# What udev would add: bash's process substitution needs /dev/fd.
ln -sf /proc/self/fd $NEW/dev/fd
ln -sf /proc/self/fd/0 $NEW/dev/stdin
ln -sf /proc/self/fd/1 $NEW/dev/stdout
ln -sf /proc/self/fd/2 $NEW/dev/stderr
mount -t tmpfs tmpfs $NEW/run
# Scratch space; the project itself may live under /tmp (CI clones anywhere).
case "$RIG_ROOT/" in
/tmp/*) SCRATCH=/run/scratch ;;
*) mount -t tmpfs tmpfs $NEW/tmp && SCRATCH=/tmp ;;
esac

# vcan0 carries the rig; vcan1 the probes and the canplayer check.
for dev in vcan0 vcan1; do
    ip link add dev $dev type vcan || result "FAIL ip link add $dev type vcan"
    ip link set $dev up || result "FAIL ip link set $dev up"
done
echo "guest: modules loaded, 9p mounted, vcan0 and vcan1 up at $(cut -d' ' -f1 /proc/uptime) s"

chroot $NEW /usr/bin/env -i PATH=/usr/local/bin:/usr/bin:/bin:/usr/sbin:/sbin \
    HOME="$SCRATCH/home" TMPDIR="$SCRATCH" RIG_ROOT="$RIG_ROOT" RIG_VENV="$RIG_VENV" RIG_OUT="$RIG_OUT" RIG_DEADLINE="${RIG_DEADLINE:-270}" \
    /bin/bash "$RIG_TEST" </dev/console >/dev/console 2>&1
rc=$?
if [ -f "$NEW$RIG_OUT/result" ]; then
    result "$(cat "$NEW$RIG_OUT/result")"
fi
result "FAIL guest-test.sh exited $rc without a result"
