#!/bin/bash
# PID 1 of the guest after switch_root (tests/guest/init.sh): the host's own tree, read-only
# under a tmpfs overlay. Mount what Python needs, set up vcan0 at the CAN FD MTU, run the
# command tests/guest/run.sh wrote ($1/cmd.sh), write its exit code to $1/rc, power off.
RESULTS=$1
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
export HOME=/root LANG=C.UTF-8 RTDAEMON_GUEST=1
LOG=$RESULTS/guest.log

poweroff_now() {
    sync
    echo o > /proc/sysrq-trigger
    sleep 30
}
setup_failed() {
    echo "guest: $*" | tee -a "$LOG" > /dev/console
    echo 120 > "$RESULTS/rc"
    poweroff_now
}

mount -t tmpfs tmpfs /run
mkdir -p /dev/shm /dev/pts
mount -t tmpfs -o mode=1777 tmpfs /dev/shm  # Python's multiprocessing needs it
mount -t devpts devpts /dev/pts
hostname rtdaemon-guest
ip link set lo up

{
    echo "kernel $(uname -r), $(nproc) CPUs"
    ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 up
} >> "$LOG" 2>&1 || setup_failed "cannot set up vcan0 (see $LOG)"
ip -details link show vcan0 >> "$LOG" 2>&1

bash "$RESULTS/cmd.sh" < /dev/null > /dev/console 2>&1
echo $? > "$RESULTS/rc"
poweroff_now
