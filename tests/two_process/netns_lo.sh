#!/usr/bin/env bash
# Isolation for the cross-process udp_multicast runs: run INSIDE `unshare -n` (a fresh network
# namespace). Checks that this is not the parent namespace and that `lo` is the only interface,
# brings lo up, routes 224.0.0.0/4 to lo and checks that $GROUP routes there: multicast goes out
# (and is looped back) on lo only, nothing can leave the machine.
#
# Sourced (pair.sh) it only sets the namespace up; run with arguments
# (`unshare -n bash netns_lo.sh CMD ARGS...`) it sets up, then execs CMD.
# Needs GROUP, PARENT_NETNS, LOG_DIR. Exit codes 90-93: the namespace is not what it must be
# (nothing was started).
: "${GROUP:?}" "${PARENT_NETNS:?}" "${LOG_DIR:?}"

_netns_fail() { echo "netns_lo.sh: $2" >&2; exit "$1"; }

# /sys/class/net would show the host's (sysfs is not remounted): ask netlink (`ip`), which
# answers for this namespace.
_netns_links() { ip -o link show | awk -F': ' '{print $2}' | sed 's/@.*//' | sort | tr '\n' ' '; }

here=$(readlink /proc/self/ns/net)
[ "$here" != "$PARENT_NETNS" ] || _netns_fail 90 "still in the parent network namespace ($here)"
links=$(_netns_links)
[ "$links" = "lo " ] || _netns_fail 91 "interfaces other than lo in this namespace: $links"
ip link set lo up
# A fresh namespace has no route at all; multicast goes out (and is looped back) on lo only.
ip route add 224.0.0.0/4 dev lo
route=$(ip route get "$GROUP" | head -n 1)
case "$route" in
    *" dev lo "*) ;;
    *) _netns_fail 92 "the group $GROUP does not route to lo: $route" ;;
esac
links=$(_netns_links)
[ "$links" = "lo " ] || _netns_fail 93 "interfaces other than lo in this namespace: $links"
echo "netns: $here (parent $PARENT_NETNS); links: $links; route: $route" > "$LOG_DIR/netns.txt"

if [ "$#" -gt 0 ] && [ "${BASH_SOURCE[0]}" = "$0" ]; then
    exec "$@"
fi
