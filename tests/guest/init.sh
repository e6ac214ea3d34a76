#!/bin/busybox sh
# /init of the guest's initramfs (tests/guest/run.sh builds it): load the modules, mount the
# host's / read-only over 9p under a tmpfs overlay, mount the results share at its host path,
# and switch_root into tests/guest/inside.sh of the host's tree. Anything that fails here
# writes 120 as the exit code (when the results share is up) and powers off.
/bin/busybox --install -s /bin
export PATH=/bin
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
for arg in $(cat /proc/cmdline); do
    case "$arg" in
        rtguest_kver=*) KVER=${arg#*=} ;;
        rtguest_results=*) RESULTS=${arg#*=} ;;
        rtguest_run=*) RUN=${arg#*=} ;;
    esac
done

fail() {
    echo "guest init: $*" > /dev/console
    [ -d /results ] && { echo "guest init: $*" >> /results/guest.log; echo 120 > /results/rc; sync; }
    echo o > /proc/sysrq-trigger
    sleep 10
}

while read -r m; do  # /lib/modules/KVER/..., in load order
    insmod "$m" || echo "guest init: insmod $m failed" > /dev/console
done < /modules.order

mount_9p() { # tag dir [ro]
    mount -t 9p -o "trans=virtio,version=9p2000.L,msize=524288${3:+,$3}" "$1" "$2"
}
mkdir -p /results /mnt/lower /mnt/rw
mount_9p results /results || fail "cannot mount the results share"
mount_9p hostroot /mnt/lower ro,cache=loose || fail "cannot mount the host's root"
mount -t tmpfs -o size=70% tmpfs /mnt/rw
mkdir -p /mnt/rw/upper /mnt/rw/work
mount -t overlay overlay -o lowerdir=/mnt/lower,upperdir=/mnt/rw/upper,workdir=/mnt/rw/work \
    /newroot || fail "cannot mount the overlay"
# the modules where the host's modprobe looks for them (vcan, can_raw are already loaded)
mkdir -p "/newroot/lib/modules/$KVER" && cp -a "/lib/modules/$KVER/." "/newroot/lib/modules/$KVER/"
mkdir -p "/newroot$RESULTS" && mount --move /results "/newroot$RESULTS" \
    || fail "cannot move the results share to $RESULTS"
for d in proc sys dev; do mount --move "/$d" "/newroot/$d"; done
exec switch_root /newroot /bin/bash "$RUN" "$RESULTS"
