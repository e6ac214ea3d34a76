#!/usr/bin/env bash
# Run a command inside a qemu guest that boots Debian's own kernel, which has SocketCAN (vcan,
# can-raw) where the host's kernel may have none. The host's root filesystem is the guest's,
# read-only under a tmpfs overlay, so the host's Python and the project's venv run unchanged
# inside; the guest sets up vcan0 with the CAN FD MTU (72) and runs the command in the current
# directory. This script exits with the command's exit code in the guest.
#
#   tests/guest/run.sh [--timeout-s S] [--results DIR] -- COMMAND [ARG...]
#   tests/guest/run.sh -- .venv/bin/pytest -q -p no:cacheprovider -m vcan tests/vcan
#
# What it does, each step bounded in time (a step that runs out says which one, exit 124):
#   1. installs qemu-system-x86, busybox-static and kmod from Debian's registry if missing
#      (apt-get, --no-install-recommends; root only);
#   2. fetches the kernel package linux-image-amd64 depends on (apt-get download; nothing is
#      installed) and keeps its vmlinuz and the modules the guest needs, in a cache keyed by the
#      kernel version: ${RTDAEMON_GUEST_CACHE:-${XDG_CACHE_HOME:-~/.cache}/rtdaemon-guest}/KVER;
#   3. builds the initramfs (static busybox, those modules, tests/guest/init.sh as /init), once
#      per kernel version and init script;
#   4. boots qemu (TCG: no KVM needed; no network device; host / read-only over 9p; DIR, the
#      results share, writable, mounted at the same path inside) and waits for it to power off.
#
# Exit codes: the command's own; 120 the guest set-up failed inside (see DIR/guest.log);
# 121 the guest powered off without writing an exit code (a panic, qemu killed); 124 a step or
# the guest ran out of time; 125 this host cannot run the guest (not root and tools missing,
# Debian's registry unreachable): the message says which. RTDAEMON_GUEST_OFFLINE=1 uses the
# newest cached kernel without asking the registry.
set -uo pipefail

HERE=$(cd "$(dirname "$0")" && pwd)
TIMEOUT_S=600
RESULTS=""
while [ $# -gt 0 ]; do
    case "$1" in
        --timeout-s) TIMEOUT_S=$2; shift 2 ;;
        --results) RESULTS=$2; shift 2 ;;
        --) shift; break ;;
        *) echo "usage: $0 [--timeout-s S] [--results DIR] -- COMMAND [ARG...]" >&2; exit 2 ;;
    esac
done
[ $# -gt 0 ] || { echo "usage: $0 [--timeout-s S] [--results DIR] -- COMMAND [ARG...]" >&2; exit 2; }

CACHE=${RTDAEMON_GUEST_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/rtdaemon-guest}
#: the modules the guest loads, with their dependencies (modprobe --show-depends): the 9p
#: transport for the shares, overlayfs for a writable root, vcan and raw CAN sockets
MODULES="virtio_pci 9pnet_virtio 9p overlay vcan can_raw"
PACKAGES="qemu-system-x86 busybox-static kmod"

say() { echo "guest: $*" >&2; }
cannot() { say "cannot run the guest here: $*"; exit 125; }
bounded() { # bounded NAME SECONDS COMMAND...: a step under a time bound that names itself
    local name=$1 limit=$2 rc
    shift 2
    timeout --kill-after=10 "$limit" "$@"
    rc=$?
    if [ "$rc" -eq 124 ] || [ "$rc" -eq 137 ]; then
        say "step '$name' did not finish within ${limit} s"; exit 124
    fi
    return "$rc"
}

# --- 1. host tools
missing=()
command -v qemu-system-x86_64 >/dev/null || missing+=(qemu-system-x86)
[ -x /bin/busybox ] && /bin/busybox --list 2>/dev/null | grep -qx cpio || missing+=(busybox-static)
command -v depmod >/dev/null && command -v modprobe >/dev/null || missing+=(kmod)
apt_updated=0
apt_update() {
    [ "$apt_updated" = 1 ] && return 0
    bounded "apt-get update" 180 apt-get update -qq >/dev/null \
        || cannot "apt-get update failed (is Debian's registry reachable?)"
    apt_updated=1
}
if [ "${#missing[@]}" -gt 0 ]; then
    [ "$(id -u)" = 0 ] || cannot "missing ${missing[*]} and not root to install them"
    command -v apt-get >/dev/null || cannot "missing ${missing[*]} and no apt-get"
    apt_update
    say "installing ${missing[*]}"
    DEBIAN_FRONTEND=noninteractive bounded "apt-get install" 600 \
        apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null \
        || cannot "apt-get install ${missing[*]} failed"
fi
# the initramfs has no C library: its busybox must be the static one (ldd fails on it)
if ldd /bin/busybox >/dev/null 2>&1; then
    cannot "/bin/busybox is not statically linked (install busybox-static)"
fi

# --- 2. the kernel: the version linux-image-amd64 depends on now, else the newest cached
kver=""
if [ "${RTDAEMON_GUEST_OFFLINE:-0}" != 1 ] && command -v apt-cache >/dev/null; then
    dep() { apt-cache depends linux-image-amd64 2>/dev/null | awk '/Depends: linux-image-[0-9]/ {print $2; exit}'; }
    pkg=$(dep)
    if [ -z "$pkg" ] && [ "$(id -u)" = 0 ]; then apt_update; pkg=$(dep); fi
    kver=${pkg#linux-image-}
fi
if [ -z "$kver" ]; then
    kver=$(ls -1 "$CACHE" 2>/dev/null | grep -E '^[0-9]' | sort -V | tail -1)
    [ -n "$kver" ] || cannot "no kernel version from apt-cache (linux-image-amd64) and none cached in $CACHE"
    say "using the cached kernel $kver"
fi
kdir=$CACHE/$kver
if [ ! -f "$kdir/vmlinuz" ] || [ ! -f "$kdir/modules/lib/modules/$kver/modules.dep" ]; then
    say "fetching linux-image-$kver (cached in $kdir afterwards)"
    scratch=$(mktemp -d "${TMPDIR:-/tmp}/rtdaemon-guest-kernel.XXXXXX")
    trap 'rm -rf "$scratch"' EXIT
    ( cd "$scratch" && bounded "apt-get download linux-image-$kver" 600 \
        apt-get download -qq -o APT::Sandbox::User=root "linux-image-$kver" ) || cannot "apt-get download linux-image-$kver failed"
    bounded "unpack the kernel package" 300 dpkg-deb -x "$scratch"/linux-image-*.deb "$scratch/root" \
        || cannot "dpkg-deb -x failed"
    src=$scratch/root/lib/modules/$kver
    [ -d "$src" ] || src=$scratch/root/usr/lib/modules/$kver
    # the package ships no modules.dep (its postinst makes it): make it in the scratch tree
    bounded "depmod (the package)" 120 depmod -b "$scratch/root" "$kver" \
        || cannot "depmod of linux-image-$kver failed"
    # the module files of the closure, in load order (builtin ones print no path)
    order=$(for m in $MODULES; do
        timeout 60 modprobe -d "$scratch/root" -S "$kver" --show-depends "$m" \
            | awk '$1 == "insmod" {print $2}'
    done | awk '!seen[$0]++')
    [ -n "$order" ] || cannot "no module closure for $MODULES in linux-image-$kver"
    rm -rf "$kdir.new" && mkdir -p "$kdir.new/modules/lib/modules/$kver"
    : > "$kdir.new/modules.order"
    for f in $order; do
        rel=${f#"$scratch/root"}
        rel=${rel#/usr}
        dst="$kdir.new/modules$rel"
        mkdir -p "$(dirname "$dst")"
        case "$f" in  # busybox insmod reads plain .ko: decompress here, once
            *.xz) xz -dc "$f" > "${dst%.xz}"; rel=${rel%.xz} ;;
            *.zst) zstd -qdc "$f" > "${dst%.zst}"; rel=${rel%.zst} ;;
            *) cp "$f" "$dst" ;;
        esac
        echo "$rel" >> "$kdir.new/modules.order"
    done
    for f in modules.builtin modules.builtin.modinfo; do  # depmod wants them
        [ -f "$src/$f" ] && cp "$src/$f" "$kdir.new/modules/lib/modules/$kver/"
    done
    bounded "depmod (the guest's modules)" 120 depmod -b "$kdir.new/modules" "$kver" \
        || cannot "depmod failed"
    cp "$scratch"/root/boot/vmlinuz-"$kver" "$kdir.new/vmlinuz"
    rm -rf "$kdir" && mv "$kdir.new" "$kdir"
    rm -rf "$scratch"; trap - EXIT
fi

# --- 3. the initramfs, rebuilt when the init script changes
initrd=$kdir/initrd-$(sha256sum "$HERE/init.sh" | cut -c1-12).cpio.gz
if [ ! -f "$initrd" ]; then
    say "building $initrd"
    rm -f "$kdir"/initrd-*.cpio.gz  # those of earlier init scripts
    ir=$(mktemp -d "${TMPDIR:-/tmp}/rtdaemon-guest-initrd.XXXXXX")
    mkdir -p "$ir"/{bin,dev,proc,sys,mnt,newroot}
    cp /bin/busybox "$ir/bin/busybox"
    cp -a "$kdir/modules/lib" "$ir/lib"
    cp "$kdir/modules.order" "$ir/modules.order"
    cp "$HERE/init.sh" "$ir/init" && chmod 755 "$ir/init"
    bounded "build the initramfs" 120 bash -c \
        'cd "$1" && find . | /bin/busybox cpio -o -H newc 2>/dev/null | gzip -1' _ "$ir" \
        > "$initrd.tmp" && mv "$initrd.tmp" "$initrd" || cannot "building the initramfs failed"
    rm -rf "$ir"
fi

# --- 4. the guest
if [ -z "$RESULTS" ]; then
    RESULTS=$(mktemp -d "${TMPDIR:-/tmp}/rtdaemon-guest-results.XXXXXX")
fi
mkdir -p "$RESULTS" && RESULTS=$(cd "$RESULTS" && pwd)
rm -f "$RESULTS/rc"
# the command, quoted for bash, and where it runs
{
    printf 'cd %q || exit 120\n' "$PWD"
    printf 'exec'; printf ' %q' "$@"; printf '\n'
} > "$RESULTS/cmd.sh"
cpus=$(nproc 2>/dev/null || echo 1)
[ "$cpus" -ge 2 ] && smp=2 || smp=1
say "booting linux $kver (qemu TCG, ${smp} CPUs), results in $RESULTS"
timeout --kill-after=10 "$TIMEOUT_S" qemu-system-x86_64 \
    -accel tcg -cpu max -m 1024 -smp "$smp" -nographic -no-reboot -nic none \
    -kernel "$kdir/vmlinuz" -initrd "$initrd" \
    -virtfs local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap \
    -virtfs "local,path=$RESULTS,mount_tag=results,security_model=none,multidevs=remap" \
    -append "console=ttyS0 quiet panic=-1 rtguest_kver=$kver rtguest_results=$RESULTS rtguest_run=$HERE/inside.sh" \
    </dev/null
qrc=$?
if [ "$qrc" -eq 124 ] || [ "$qrc" -eq 137 ]; then
    say "the guest did not power off within ${TIMEOUT_S} s (killed)"; exit 124
fi
if [ ! -s "$RESULTS/rc" ]; then
    say "the guest powered off without an exit code (qemu exit ${qrc}); see $RESULTS/guest.log"
    exit 121
fi
rc=$(cat "$RESULTS/rc")
say "the guest's command exited ${rc}"
exit "$rc"
