"""One job at a time on a thread of its own, below the loop's priority: work too long for a cycle.

The loop's cycle must never stall: a millisecond period leaves no room for tens of ms of
numpy (the decisions after a collision trip, :mod:`rtdaemon.cycle.identify`). :class:`Offload`
runs such a job on a daemon thread while the loop goes on cycling. The loop's share is
allocation-free and tiny: it fills the job's preallocated inputs, :meth:`Offload.submit`
(two flag operations), and asks :attr:`Offload.done` each cycle (a flag read: no lock, no
wait); in simulated (lockstep) time it :meth:`Offload.wait`\\ s for the result instead, so a
run stays deterministic. One job is in flight at most: the caller submits again only after
:meth:`Offload.collect`.

**The GIL, and why the worker is SCHED_FIFO just below the loop.** The worker's Python shares
the interpreter lock with the loop. The realtime clock sets the switch interval to 100 µs
(:data:`rtdaemon.cycle.clock.SWITCH_INTERVAL_S`), so a loop that wants the lock while the
worker computes gets it within that interval plus the single C call the worker is in (a
Pinocchio or numpy call) -- *while the worker is on a CPU*. A worker preempted while it holds
the lock keeps the SCHED_FIFO loop waiting until it runs again: a priority inversion, the GIL
being a lock without priority inheritance. Measured: at SCHED_OTHER (``benchmarks/
identify_worker_priority.py``, a 1 ms SCHED_FIFO stand-in for the loop, load 5.4: at worst
0.6-3.3 ms late beside a nice-0 worker, 0.7-40 ms beside a nice -20 one), and at SCHED_FIFO 10
on the two-process pair, whose simulated drives run at SCHED_FIFO 70: one run of three stalled
the loop 350 ms (``benchmarks/trip_followup_timing.py``). So a worker made by a SCHED_FIFO
thread (the loop in production: a thread inherits its creator's policy on Linux) sets itself to
:func:`worker_fifo_priority`, one below the loop: the priority the lock's holder would inherit
if the GIL had inheritance. Nothing but the loop preempts it then, and the loop, when it does,
sleeps on the lock and lets the worker run to its next switch. The cost is the other realtime
work's (the audit writer's boost, a controller below the loop): it waits behind one bounded
decision (tens of ms, once per trip) on one CPU. A worker made by an ordinary thread
(lockstep, tests, a daemon refused SCHED_FIFO) stays SCHED_OTHER and asks for nice
:data:`WORKER_NICE`. Where a request is refused it runs as created; :attr:`Offload.policy`,
:attr:`Offload.priority` and :attr:`Offload.nice` say what it got, read inside it.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable

__all__ = ["Offload", "normal_priority", "worker_fifo_priority", "WORKER_NICE"]

#: how long :meth:`Offload.close` waits for a job still running, s
CLOSE_TIMEOUT_S = 1.0
#: the worker's nice value at SCHED_OTHER (module docstring, the GIL)
WORKER_NICE = -20


def worker_fifo_priority(loop_priority: int) -> int | None:
    """The worker's SCHED_FIFO priority beside a loop at ``loop_priority``: one below it
    (module docstring); None when the loop is at 1 (the worker then stays SCHED_OTHER)."""
    prio = int(loop_priority) - 1
    return prio if prio >= 1 else None


def below_the_loop() -> tuple[int | None, int | None, int | None]:
    """Set the calling (worker) thread's priority from what it inherited (module docstring):
    SCHED_FIFO :func:`worker_fifo_priority` under a SCHED_FIFO creator, else SCHED_OTHER at
    :data:`WORKER_NICE`. Its policy, SCHED_FIFO priority and nice afterwards (None: the OS
    cannot say)."""
    try:
        inherited = os.sched_getscheduler(0)
        loop_priority = os.sched_getparam(0).sched_priority
    except (OSError, AttributeError):
        inherited, loop_priority = None, 0
    prio = worker_fifo_priority(loop_priority) if inherited == os.SCHED_FIFO else None
    if prio is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
        except (OSError, AttributeError):
            prio = None  # refused: an ordinary thread, below
    if prio is None:
        policy, nice = normal_priority()
    else:
        policy, nice = os.SCHED_FIFO, None
    try:
        got = os.sched_getparam(0).sched_priority
    except (OSError, AttributeError):
        got = None
    return policy, got, nice


def normal_priority(nice: int = WORKER_NICE) -> tuple[int | None, int | None]:
    """Put the calling thread at SCHED_OTHER (where it inherited a realtime policy) and at
    ``nice``; its policy and nice value afterwards, None where the OS cannot say."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass  # refused or not on this OS: it runs as created
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, nice)  # Linux: PRIO_PROCESS of a tid, that thread
    except (OSError, AttributeError):
        pass  # raising the priority needs CAP_SYS_NICE: it keeps what it inherited
    try:
        policy: int | None = os.sched_getscheduler(0)
    except (OSError, AttributeError):
        policy = None
    try:
        got: int | None = os.getpriority(os.PRIO_PROCESS, tid)
    except (OSError, AttributeError):
        got = None
    return policy, got


class Offload:
    """``run()`` on a worker thread, once per :meth:`submit` (module docstring).

    ``run`` must keep its own inputs and outputs (preallocated by its owner); an exception it
    lets out is kept in :attr:`error` (the job still ends: :attr:`done`), never raised here.
    """

    def __init__(self, run: Callable[[], None], name: str) -> None:
        self._run = run
        self.name = name
        self._go = threading.Event()
        self._done = threading.Event()
        self._stopping = False
        self._thread: threading.Thread | None = None
        #: a job was submitted and not yet collected (the loop's side only)
        self.busy = False
        #: the exception the last job let out (None: it returned)
        self.error: BaseException | None = None
        #: the worker thread's scheduling policy, read inside it (None: not started, or the
        #: OS cannot say)
        self.policy: int | None = None
        #: its SCHED_FIFO priority (0 at SCHED_OTHER), read inside it (None: unknown)
        self.priority: int | None = None
        #: the worker thread's nice value, read inside it (None: not started, SCHED_FIFO, or
        #: unknown)
        self.nice: int | None = None
        self._ready = threading.Event()

    def start(self) -> None:
        """Start the worker thread (once; :meth:`submit` does it if nobody did)."""
        if self._thread is not None:
            return
        self._stopping = False
        self._thread = threading.Thread(target=self._main, name=self.name, daemon=True)
        self._thread.start()
        self._ready.wait(CLOSE_TIMEOUT_S)  # its policy is set before the first job is seen

    def submit(self) -> None:
        """The job's inputs are in place: run it. Only while not :attr:`busy`."""
        assert not self.busy, "one job at a time: collect() the last one first"
        if self._thread is None:
            self.start()
        self.error = None
        self._done.clear()
        self.busy = True
        self._go.set()

    @property
    def done(self) -> bool:
        """The submitted job has ended (non-blocking)."""
        return self.busy and self._done.is_set()

    def wait(self, timeout_s: float | None) -> bool:
        """Block until the submitted job ends, at most ``timeout_s``; whether it did."""
        return self.busy and self._done.wait(timeout_s)

    def collect(self) -> None:
        """The result was read: the next job may be submitted."""
        self.busy = False

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> bool:
        """Stop the worker; waits at most ``timeout_s`` for a job still running (a daemon
        thread: one still computing past that ends with the process). Whether it stopped."""
        thread = self._thread
        if thread is None:
            return True
        self._stopping = True
        self._go.set()
        thread.join(timeout_s)
        stopped = not thread.is_alive()
        if stopped:
            self._thread = None
        return stopped

    def _main(self) -> None:
        self.policy, self.priority, self.nice = below_the_loop()
        self._ready.set()
        while True:
            self._go.wait()
            self._go.clear()
            if self._stopping:
                return
            try:
                self._run()
            except Exception as exc:  # noqa: BLE001 - the owner turns it into an event
                self.error = exc
            self._done.set()
