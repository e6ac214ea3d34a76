#!/usr/bin/env bash
# The two-process run: `python -m sim_bus` first, then `rtdaemon run`, each under `timeout`.
# tests/two_process/test_two_process.py runs this either as `unshare -n bash pair.sh` (NETNS=1:
# udp_multicast in a fresh network namespace that has nothing but `lo`) or plainly (NETNS=0:
# vcan0). Every wait is bounded; the exit codes go to $LOG_DIR/{sim,daemon}.rc.
#
# Optional hooks (tests/two_process/test_attacks.py):
#   THIRD_PLAN / THIRD_DURATION_S  a third node (third_node.py) with this JSON plan, started
#                                  with the daemon, its plan's times counted from the
#                                  daemon's first SYNC; its rc goes to third.rc, what it heard
#                                  to third.json
#   DAEMON_SIGNALS                 "T:SIG T:SIG ...": signal the daemon T s after it is up
#   DAEMON_RESTART_DURATION_S      after the daemon ended, start it again (same config and
#                                  audit dir) for this long; rc in daemon2.rc
#   SIM_DURATION_S                 the simulator's --duration-s (plant time)
#   SIM_END_GRACE_S                how long the simulator may outlive the daemon (default 5)
#   SIM_HOLD_ARGS                  run the holding drives instead of the simulated robot:
#                                  `python -m sim_bus --hold $SIM_HOLD_ARGS` (SCENARIO unused)
#
# Exit codes of this script: 0 both processes ran (their own codes are in the .rc files);
# 90-93 the namespace is not what it must be (nothing was started); 94 the simulator never
# became ready; 95 a process outlived its timeout and was killed.
set -euo pipefail
: "${PY:?}" "${RTDAEMON:?}" "${SIM_CFG:?}" "${DAEMON_CFG:?}" "${SCENARIO:?}" "${SIM_OUT:?}"
: "${AUDIT_DIR:?}" "${DURATION_S:?}" "${LOG_DIR:?}" "${NETNS:?}"
SIM_READY_TIMEOUT_S=${SIM_READY_TIMEOUT_S:-20}
PROC_TIMEOUT_S=${PROC_TIMEOUT_S:-20}

log() { echo "pair.sh: $*" >&2; }

if [ "$NETNS" = 1 ]; then
    : "${GROUP:?}" "${GROUP_HEX:?}" "${PARENT_NETNS:?}"
    # Isolation first, before anything can send (exits 90-93 if the namespace is wrong).
    # shellcheck source=netns_lo.sh
    source "$(dirname "$0")/netns_lo.sh"
fi

sim=""
daemon=""
third=""
signaller=""
cleanup() {
    for p in $signaller $third $daemon $sim; do kill -KILL "$p" 2>/dev/null || true; done
}
trap cleanup EXIT

# --- the simulator first: it answers SYNCs as they come; its plant time starts at the first.
# It stands in for drives, which answer a SYNC in hardware. On a 2-CPU machine the daemon's
# SCHED_FIFO loop thread (it spins for its frames) holds one CPU; at normal priority the
# simulator shares the other with the daemon's audit writer and answers late, its frames land
# in the next cycle. So it gets SCHED_FIFO too, below the daemon's 80, where permitted.
rt=()
if [ -n "${SIM_RT_PRIORITY:-}" ] && chrt -f "$SIM_RT_PRIORITY" true 2>/dev/null; then
    rt=(chrt -f "$SIM_RT_PRIORITY")
fi
echo "sim priority: ${rt[*]:-normal}" > "$LOG_DIR/sim_priority.txt"
if [ -n "${SIM_HOLD_ARGS:-}" ]; then
    # shellcheck disable=SC2086  (the options, split on purpose)
    sim_args=(--hold $SIM_HOLD_ARGS)
else
    sim_args=(--scenario "$SCENARIO" --heartbeat-consumer-s "${SIM_HEARTBEAT_CONSUMER_S:-0.03}")
fi
timeout --kill-after=3 "$PROC_TIMEOUT_S" \
    "${rt[@]}" "$PY" -m sim_bus --config "$SIM_CFG" "${sim_args[@]}" --out "$SIM_OUT" \
    ${SIM_DURATION_S:+--duration-s "$SIM_DURATION_S"} \
    >"$LOG_DIR/sim.out" 2>"$LOG_DIR/sim.err" &
sim=$!

# Ready = the bus is open (udp: the group is joined, /proc/net/igmp of this namespace lists it)
# and the node waits in run_standalone's recv (its main thread sleeps in select). `timeout`
# is $sim; the simulator is its only child.
ready=0
deadline=$(( $(date +%s) + SIM_READY_TIMEOUT_S ))
while [ "$(date +%s)" -lt "$deadline" ]; do
    kill -0 "$sim" 2>/dev/null || break
    child=$(cat "/proc/$sim/task/$sim/children" 2>/dev/null | awk '{print $1}')
    if [ -n "$child" ]; then
        joined=1
        if [ "$NETNS" = 1 ]; then
            grep -qi "$GROUP_HEX" /proc/net/igmp || joined=0
        fi
        wchan=$(cat "/proc/$child/wchan" 2>/dev/null || true)
        if [ "$joined" = 1 ] && [[ "$wchan" == *select* || "$wchan" == *poll* ]]; then
            ready=1; break
        fi
    fi
    sleep 0.05
done
if [ "$ready" != 1 ]; then
    log "simulator not ready after ${SIM_READY_TIMEOUT_S}s"; exit 94
fi
date +%s.%N > "$LOG_DIR/sim_ready.t"

# --- then the daemon, for a fixed duration on its realtime clock.
start_daemon() {  # $1: duration, $2: log name
    env -u RUNTIME_DIRECTORY -u NOTIFY_SOCKET -u WATCHDOG_USEC \
        timeout --kill-after=3 "$PROC_TIMEOUT_S" \
        "$RTDAEMON" run --config "$DAEMON_CFG" --duration-s "$1" --audit-dir "$AUDIT_DIR" \
        >"$LOG_DIR/$2.out" 2>"$LOG_DIR/$2.err" &
    daemon=$!
}
start_daemon "$DURATION_S" daemon
date +%s.%N > "$LOG_DIR/daemon_start.t"

if [ -n "${THIRD_PLAN:-}" ]; then
    # SCHED_FIFO below the simulator: at normal priority the daemon's spinning loop and the
    # simulator leave it no CPU on a 2-CPU machine (a 20 kHz flood came out at 500 Hz)
    third_rt=()
    if [ -n "${THIRD_RT_PRIORITY:-}" ] && chrt -f "$THIRD_RT_PRIORITY" true 2>/dev/null; then
        third_rt=(chrt -f "$THIRD_RT_PRIORITY")
    fi
    timeout --kill-after=3 "$PROC_TIMEOUT_S" "${third_rt[@]}" "$PY" "$(dirname "$0")/third_node.py" \
        --group "$GROUP" --duration-s "${THIRD_DURATION_S:?}" --out "$LOG_DIR/third.json" \
        --wait-first-sync 15 --plan "$THIRD_PLAN" >"$LOG_DIR/third.out" 2>"$LOG_DIR/third.err" &
    third=$!
fi

if [ -n "${DAEMON_SIGNALS:-}" ]; then
    # `timeout` relays TERM/HUP/INT to its child, but not KILL: signal the daemon itself.
    (
        # times count from the daemon being up (its run directory's events.jsonl exists), not
        # from its exec: a signal before its handlers are installed would just kill it
        for _ in $(seq 1 300); do
            compgen -G "$AUDIT_DIR/*/events.jsonl" >/dev/null && break; sleep 0.05
        done
        t0=$(date +%s.%N)
        for spec in $DAEMON_SIGNALS; do
            at=${spec%%:*}; sig=${spec#*:}
            now=$(date +%s.%N)
            wait_s=$(awk -v a="$at" -v t0="$t0" -v n="$now" 'BEGIN { w = t0 + a - n; print (w > 0 ? w : 0) }')
            sleep "$wait_s"
            child=$(cat "/proc/$daemon/task/$daemon/children" 2>/dev/null | awk '{print $1}')
            if [ -n "$child" ]; then
                t_sig=$(date +%s.%N)  # taken before the kill: the daemon may be done at once
                kill -"$sig" "$child" 2>/dev/null && echo "$t_sig $sig $child" \
                    >> "$LOG_DIR/signals.txt"
            fi
        done
    ) &
    signaller=$!
fi

set +e
wait "$daemon"; echo $? > "$LOG_DIR/daemon.rc"
if [ -n "${DAEMON_RESTART_DURATION_S:-}" ]; then
    date +%s.%N > "$LOG_DIR/daemon2_start.t"
    start_daemon "$DAEMON_RESTART_DURATION_S" daemon2
    wait "$daemon"; echo $? > "$LOG_DIR/daemon2.rc"
fi
if [ -n "$third" ]; then wait "$third"; echo $? > "$LOG_DIR/third.rc"; fi
if [ -n "$signaller" ]; then wait "$signaller" 2>/dev/null; fi
# The simulator stops by itself after the scenario's plant time (one SYNC per cycle); if the
# daemon sent fewer SYNCs than that, SIGTERM ends it (it still writes its summary).
grace=$(awk -v g="${SIM_END_GRACE_S:-5}" 'BEGIN { print int(g / 0.05) }')
for _ in $(seq 1 "$grace"); do kill -0 "$sim" 2>/dev/null || break; sleep 0.05; done
if kill -0 "$sim" 2>/dev/null; then
    log "simulator still running ${SIM_END_GRACE_S:-5} s after the daemon ended: SIGTERM"
    kill -TERM "$(cat "/proc/$sim/task/$sim/children" 2>/dev/null)" 2>/dev/null
fi
wait "$sim"; echo $? > "$LOG_DIR/sim.rc"
set -e
first_rc=$(cat "$LOG_DIR/daemon.rc")
case " ${DAEMON_SIGNALS:-} " in *:KILL\ *) first_rc=0 ;; esac  # killed on purpose: 137 expected
for rc in "$first_rc" "$(cat "$LOG_DIR/sim.rc")" \
          "$(cat "$LOG_DIR/daemon2.rc" 2>/dev/null)" "$(cat "$LOG_DIR/third.rc" 2>/dev/null)"; do
    if [ "$rc" = 124 ] || [ "$rc" = 137 ]; then exit 95; fi
done
exit 0
