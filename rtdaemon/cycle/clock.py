"""The cycle's two clocks.

* :class:`LockstepClock` — simulated time. ``now()`` is ``cycle * period``; after the daemon
  sends SYNC, :meth:`Clock.settle` lets in-process peers (the simulated drives) answer on the
  bus before the daemon collects, so every run is deterministic and as fast as the CPU allows.
  Detection delays are measured here, in simulated milliseconds, through the real bus objects.
* :class:`RealtimeClock` — ``time.monotonic``: sleep until shortly before the cycle's start,
  then spin. At start it asks for SCHED_FIFO, ``mlockall`` and a frozen, disabled garbage
  collector, and :attr:`granted` records what it got and what it did not (with the reason),
  for the start event of the audit trail.
"""

from __future__ import annotations

import abc
import ctypes
import ctypes.util
import gc
import os
import sys
import time
from collections.abc import Callable

__all__ = ["Clock", "LockstepClock", "RealtimeClock", "request_realtime"]

#: the interpreter's GIL switch interval in realtime runs, s
SWITCH_INTERVAL_S = 1e-4
MCL_CURRENT = 1  # <sys/mman.h>
MCL_FUTURE = 2


class Clock(abc.ABC):
    """When cycles start and what time it is, in seconds."""

    def __init__(self, period_s: float, peers: list[Callable[[], bool]] | None = None) -> None:
        self.period_s = float(period_s)
        self.cycle = -1
        self.granted: dict[str, object] = {}
        #: in-process peers (simulated drives) that answer on the bus when :meth:`settle` runs
        self.peers: list[Callable[[], bool]] = list(peers or [])
        #: cycles never run because their time had passed: the realtime clock counts them
        #: (:meth:`RealtimeClock.wait_next_cycle`); simulated time never skips one
        self.skipped_cycles = 0
        self._t0 = 0.0  # clock time of cycle 0

    @abc.abstractmethod
    def now(self) -> float:
        """Current time in this clock's timebase, s."""

    @abc.abstractmethod
    def wait_next_cycle(self) -> float:
        """Block until the next cycle starts; returns the wake-up lateness, s."""

    def cycle_start_s(self, cycle: int) -> float:
        return self._t0 + cycle * self.period_s

    def settle(self) -> None:
        """Let in-process peers react to what was just sent (none: a no-op).

        Each peer drains its bus and answers; repeat until nobody had anything to do, so a
        frame answered by one peer and needed by another is also delivered this cycle.
        """
        for _ in range(16):
            if not any([peer() for peer in self.peers]):
                return

    def start(self) -> None:  # noqa: B027 - lockstep time simply starts at 0
        """Set-up before the first cycle (the realtime clock asks for RT scheduling here)."""

    def close(self) -> None:  # noqa: B027
        """Undo what :meth:`start` changed in the process (gc state)."""


class LockstepClock(Clock):
    """Simulated time; peers' ``service()`` runs on :meth:`settle`."""

    def __init__(self, period_s: float, peers: list[Callable[[], bool]] | None = None) -> None:
        super().__init__(period_s, peers)
        self._t = 0.0
        self.granted = {"clock": "lockstep"}

    def now(self) -> float:
        return self._t

    def wait_next_cycle(self) -> float:
        self.cycle += 1
        self._t = self.cycle * self.period_s
        return 0.0


class RealtimeClock(Clock):
    """Monotonic time; sleep to ``spin_s`` before the cycle start, then spin."""

    def __init__(
        self,
        period_s: float,
        spin_s: float = 2e-4,
        rt_priority: int = 80,
        lock_memory: bool = True,
        peers: list[Callable[[], bool]] | None = None,
    ) -> None:
        super().__init__(period_s, peers)
        # Spinning holds the GIL: at short periods a long spin would starve the audit writer
        # thread, so never spin more than a fifth of the period.
        self.spin_s = min(float(spin_s), 0.2 * float(period_s))
        self.rt_priority = int(rt_priority)
        self.lock_memory = lock_memory
        self._gc_was_enabled = gc.isenabled()
        self._before: tuple[int, int] | None = None
        self._switch_before = sys.getswitchinterval()

    def now(self) -> float:
        return time.monotonic()

    def start(self) -> None:
        # What the process had before, for close(): a tool or test that runs a realtime clock
        # in-process must not leave everything after it at SCHED_FIFO with memory locked.
        self._before = _scheduler_now()
        self._switch_before = sys.getswitchinterval()
        self.granted = {"clock": "realtime", **request_realtime(self.rt_priority, self.lock_memory)}
        self._t0 = time.monotonic() + self.period_s

    def wait_next_cycle(self) -> float:
        self.cycle += 1
        target = self._t0 + self.cycle * self.period_s
        now = time.monotonic()
        behind = now - target
        if behind >= self.period_s:
            # Whole periods were lost (a host pause, an overrun): do not run the stale cycles
            # back to back to catch up; skip to the one that is due now, count the skipped
            # ones, and report the lateness against it.
            lost = int(behind / self.period_s)
            self.cycle += lost
            self.skipped_cycles += lost
            target += lost * self.period_s
        ahead = target - now - self.spin_s
        if ahead > 0:
            time.sleep(ahead)
        while True:
            now = time.monotonic()
            if now >= target:
                return now - target

    def close(self) -> None:
        if self._gc_was_enabled:
            gc.enable()
        gc.unfreeze()
        sys.setswitchinterval(self._switch_before)
        if self._before is not None:
            _restore_scheduler(self._before)
        if self.granted.get("mlockall") is True:
            try:
                ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True).munlockall()
            except OSError:
                pass  # the lock then ends with the process, as it would have anyway


def _scheduler_now() -> tuple[int, int] | None:
    """This thread's scheduling policy and priority (None where the OS cannot say)."""
    try:
        return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    except (OSError, AttributeError):
        return None


def _restore_scheduler(before: tuple[int, int]) -> None:
    try:
        os.sched_setscheduler(0, before[0], os.sched_param(before[1]))
    except (OSError, AttributeError):
        pass  # not restorable here: the process keeps what it was granted, as before


def request_realtime(priority: int, lock_memory: bool = True) -> dict[str, object]:
    """Ask for SCHED_FIFO, locked memory and a quiet garbage collector; say what was granted.

    Nothing here is fatal: a daemon without SCHED_FIFO still detects, only with more jitter,
    and the start event says so (so does ``rtdaemon report``).
    """
    granted: dict[str, object] = {}
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            granted["sched_fifo"] = priority
        except (OSError, AttributeError) as exc:
            granted["sched_fifo"] = False
            granted["sched_fifo_error"] = str(exc)
    else:
        granted["sched_fifo"] = False
        granted["sched_fifo_error"] = "not requested (rt_priority 0)"
    if lock_memory:
        libc_name = ctypes.util.find_library("c")
        try:
            libc = ctypes.CDLL(libc_name, use_errno=True)
            if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
                granted["mlockall"] = True
            else:
                granted["mlockall"] = False
                granted["mlockall_error"] = os.strerror(ctypes.get_errno())
        except OSError as exc:
            granted["mlockall"] = False
            granted["mlockall_error"] = str(exc)
    # What the host actually gives this thread, read back rather than assumed (systemd's
    # CPUAffinity=, a container's cpuset or a failed request all change it): the start event
    # carries it, and the report states it as granted.
    try:
        granted["cpu_affinity"] = sorted(os.sched_getaffinity(0))
        granted["cpus_online"] = os.cpu_count()
        policy = os.sched_getscheduler(0)
        granted["sched_policy"] = {
            getattr(os, n, None): n
            for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
        }.get(policy, str(policy))
        granted["sched_priority"] = os.sched_getparam(0).sched_priority
    except (OSError, AttributeError) as exc:
        granted["cpu_affinity_error"] = str(exc)
    # Collect once, then freeze what exists into the permanent generation and stop the
    # collector: a gen-2 collection in the loop would cost milliseconds. The loop allocates
    # (almost) nothing per cycle, so memory stays flat (the soak test checks it).
    gc.collect()
    gc.freeze()
    gc.disable()
    granted["gc"] = "frozen+disabled"
    # The loop shares the GIL with the audit writer thread. CPython hands the GIL over only
    # every switch interval (5 ms by default): a cycle could wait that long for it. 100 µs
    # bounds the wait at a small cost in switching.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    granted["switch_interval_s"] = SWITCH_INTERVAL_S
    return granted
