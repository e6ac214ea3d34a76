#!/usr/bin/env bash
# Isolation for the EtherCAT runs: run INSIDE `unshare -n` (a fresh network namespace) as
# `unshare -n bash netns_veth.sh CMD ARGS...`. Checks that this is not the parent namespace and
# that `lo` is the only interface, creates the veth pair ecat0 (the master's end) / ecat1 (the
# simulator's end), brings both up with IPv6 off (no neighbour-discovery chatter on the pair),
# checks that nothing else is up, then execs CMD. Nothing can leave the machine: the namespace
# has no other interface and no route. Needs PARENT_NETNS. Exit codes 90-93: the namespace is
# not what it must be (nothing was started).
: "${PARENT_NETNS:?}"

_fail() { echo "netns_veth.sh: $2" >&2; exit "$1"; }
_links() { ip -o link show | awk -F': ' '{print $2}' | sed 's/@.*//' | sort | tr '\n' ' '; }

here=$(readlink /proc/self/ns/net)
[ "$here" != "$PARENT_NETNS" ] || _fail 90 "still in the parent network namespace ($here)"
links=$(_links)
[ "$links" = "lo " ] || _fail 91 "interfaces other than lo in this namespace: $links"
sysctl -qw net.ipv6.conf.all.disable_ipv6=1 net.ipv6.conf.default.disable_ipv6=1 || true
ip link add ecat0 type veth peer name ecat1 || _fail 92 "cannot create the veth pair"
ip link set ecat0 up
ip link set ecat1 up
links=$(_links)
[ "$links" = "ecat0 ecat1 lo " ] || _fail 93 "unexpected interfaces: $links"
exec "$@"
