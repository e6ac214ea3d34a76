"""One cycle's read of a CAN receive queue, for every profile on python-can (native, cia402).

:func:`drain` is the loop both CAN profiles' :meth:`~rtdaemon.fieldbus.interface.Fieldbus.read`
run; what a frame *means* is the profile's ``accept(msg, t_rx_s) -> fresh``. The bounds are the
same for every profile:

* waiting for frames still to come ends at ``window.deadline_s`` (or at once in lockstep, or as
  soon as every source answered);
* frames already queued are all read, even once the cycle's set is complete (after a hiccup the
  daemon catches up in one cycle instead of staying a cycle behind), until ``window.read_until_s``
  (a whole period of reading: a timing matter, the cycle overruns) or ``budget`` frames (a flood:
  the rest is left unread and ``ev.frames_over_budget`` says how many were read);
* a receive that raises is evidence (``ev.receive_errors``), at most
  :data:`~rtdaemon.fieldbus.interface.MAX_BUS_EXCEPTIONS_PER_CYCLE` of them per cycle.

A profile that checks its frames in batches (the native one's
:class:`~rtdaemon.fieldbus.batch.BatchCollector`) gives ``flush``: ``accept`` then only gathers,
and ``flush() -> fresh`` checks what was gathered. It is called whenever the queue is empty,
before "every source answered" is asked (so it is asked of checked frames, as without a
batch), and once at the end.

A transport that hands over what is queued in one call (``recv_many(max_frames)``: the
in-process bus, the ``recvmmsg`` batch; :func:`drivers.socketcan_batch.receive_many_function`)
is drained batch by batch (:func:`drain` with ``recv_many``): one receive, one clock reading and
one log call (``log_many``) per batch instead of per frame. Every frame of a batch gets the
time the batch was read, which is when the daemon saw each of them: they were all queued then.
The bounds are the same, looked at after each batch, and a batch never holds more than what is
left of the budget, so the results are the per-frame drain's (``tests/rtdaemon/test_drain.py``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from rtdaemon.fieldbus.interface import (
    MAX_BUS_EXCEPTIONS_PER_CYCLE,
    ReadEvidence,
    ReadWindow,
    SourceBook,
)

__all__ = ["DrainResult", "drain", "error_text"]


def error_text(exc: BaseException) -> str:
    """An exception as evidence: ``Type: message``, at most 300 characters."""
    return f"{type(exc).__name__}: {exc}"[:300]


class DrainResult:
    """What one :func:`drain` saw besides the frames (reused: one per fieldbus)."""

    __slots__ = ("t_last_fresh", "wait_s", "receive_errors", "frames_read")

    def __init__(self) -> None:
        #: perf_counter time of the last fresh frame (NaN: none)
        self.t_last_fresh = float("nan")
        #: time spent polling an empty queue for frames still to come: waiting, not work
        self.wait_s = 0.0
        #: receives that raised
        self.receive_errors = 0
        #: frames read (each handed to ``accept``)
        self.frames_read = 0


def drain(
    recv: Callable[[float], Any],
    ev: ReadEvidence,
    window: ReadWindow,
    budget: int,
    book: SourceBook,
    accept: Callable[[Any, float], bool],
    log: Callable[[Any], None] | None,
    out: DrainResult,
    flush: Callable[[], bool] | None = None,
    accept_data: Callable[[int, Any, float], bool] | None = None,
    recv_many: Callable[[int], list[Any]] | None = None,
    log_many: Callable[[list[Any]], None] | None = None,
    accept_many: Callable[[list[Any], int, float], int] | None = None,
) -> DrainResult:
    """Read the queue behind ``recv`` into ``accept`` within the cycle's bounds (see the
    module docstring); every frame read is handed to ``log`` first (the audit's raw log).
    ``flush``: the batch check of what ``accept`` gathered (see the module docstring).
    ``accept_data(can_id, data, t_rx_s)``: what ``accept`` does with a received frame that is
    neither an error frame nor a local one (``is_rx``), called for those instead of it: one
    Python call fewer per frame (~0.3 µs); error and local frames still go to ``accept``.
    ``recv_many`` (with ``log_many``, the log of a batch): the transport's batch receive, used
    instead of ``recv`` (see the module docstring). ``accept_many(msgs, start, t_rx_s)``:
    ``accept_data`` over ``msgs[start:]`` in one call, up to the first error or local frame
    (which goes to ``accept``), returning 2 * where it stopped + (any was fresh): the batch
    collector's compiled gather."""
    if recv_many is None:
        recv_many = _one_at_a_time(recv)
    now = window.now
    perf = time.perf_counter
    lockstep = window.lockstep
    deadline = window.deadline_s
    read_until = window.read_until_s
    errors = ev.receive_errors
    n_read = 0
    n_errors = 0
    t_last = float("nan")
    idle_since: float | None = None
    wait = 0.0
    while True:
        try:
            msgs = recv_many(budget - n_read)
        except Exception as exc:  # noqa: BLE001 - anything from the bus is evidence, not a crash
            n_errors += 1
            errors.append(error_text(exc))
            if len(errors) >= MAX_BUS_EXCEPTIONS_PER_CYCLE:
                break
            continue
        if not msgs:
            if flush is not None and flush():
                t_last = perf()
            if lockstep or book.n_got == book.n_sources:
                break
            t_now = now()
            if t_now >= deadline:
                break
            if idle_since is None:
                idle_since = t_now
            continue
        t_rx = now()
        if idle_since is not None:
            wait += t_rx - idle_since
            idle_since = None
        n_read += len(msgs)
        if log_many is not None:
            log_many(msgs)
        elif log is not None:
            for msg in msgs:
                log(msg)
        if accept_many is not None:
            i, end = 0, len(msgs)
            while i < end:
                r = accept_many(msgs, i, t_rx)
                if r & 1:
                    t_last = perf()
                i = r >> 1
                if i < end:  # an error frame or one of this host's: the profile's accept
                    if accept(msgs[i], t_rx):
                        t_last = perf()
                    i += 1
        else:
            for msg in msgs:
                if accept_data is None or msg.is_error_frame or not msg.is_rx:
                    if accept(msg, t_rx):
                        t_last = perf()
                elif accept_data(msg.arbitration_id, msg.data, t_rx):
                    t_last = perf()
        if n_read >= budget:
            # a flood: what the bus cannot carry in a period is not read in this one (a batch
            # never holds more than what is left of the budget)
            ev.frames_over_budget = n_read
            break
        if not lockstep and t_rx >= read_until:
            # a whole period spent reading: a timing matter (this cycle overruns, and the
            # next one counts the miss), not an integrity one; only the count is a flood
            break
    if flush is not None and flush():
        t_last = perf()
    if idle_since is not None:
        wait += now() - idle_since
    out.t_last_fresh = t_last
    out.wait_s = wait
    out.receive_errors = n_errors
    out.frames_read = n_read
    return out


def _one_at_a_time(recv: Callable[[float], Any]) -> Callable[[int], list[Any]]:
    """A batch receive of at most one frame over ``recv(0)``: the transports without one."""

    def many(max_frames: int) -> list[Any]:
        msg = recv(0)
        return [] if msg is None else [msg]

    return many
