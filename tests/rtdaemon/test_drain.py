"""The drain batch by batch (``recv_many``) gives what it gives frame by frame (``recv``).

Two receivers on one in-process channel get the same frames; one is drained with the bus's
``recv`` (one frame per call), the other with its ``recv_many`` (everything queued in one call).
Whatever was queued (sources, error frames, the daemon's own echoes, a flood beyond the budget,
a transport that raises), both drains hand the same frames in the same order to the same
callbacks, log the same frames, stop at the same bound and leave the same frames queued.
"""

from __future__ import annotations

import math
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.inprocess import InProcessBus
from drivers.socketcan_batch import receive_many_function
from rtdaemon.fieldbus.drain import DrainResult, drain
from rtdaemon.fieldbus.interface import MAX_BUS_EXCEPTIONS_PER_CYCLE, ReadWindow

SOURCES = (0x101, 0x102, 0x103)


class _Evidence:
    def __init__(self) -> None:
        self.receive_errors: list[str] = []
        self.frames_over_budget = 0


class _Book:
    """Counts the sources answered (what the drain asks to stop early outside lockstep)."""

    def __init__(self) -> None:
        self.n_sources = len(SOURCES)
        self.got: set[int] = set()

    @property
    def n_got(self) -> int:
        return len(self.got)


class _Sink:
    """The profile's side: what the drain handed over, in order."""

    def __init__(self, book: _Book) -> None:
        self.book = book
        self.seen: list[tuple[str, int, bytes, float]] = []
        self.logged: list[tuple[int, bytes]] = []
        self.flushes = 0

    def accept(self, msg: can.Message, t_rx: float) -> bool:
        self.seen.append(("accept", msg.arbitration_id, bytes(msg.data), t_rx))
        return False

    def accept_data(self, can_id: int, data: Any, t_rx: float) -> bool:
        self.seen.append(("data", can_id, bytes(data), t_rx))
        if can_id in SOURCES:
            self.book.got.add(can_id)
            return True
        return False

    def log(self, msg: can.Message) -> None:
        self.logged.append((msg.arbitration_id, bytes(msg.data)))

    def log_many(self, msgs: list[can.Message]) -> None:
        for m in msgs:
            self.log(m)

    def flush(self) -> bool:
        self.flushes += 1
        return False


frames = st.lists(
    st.tuples(
        st.sampled_from(SOURCES + (0x080, 0x701, 0x7FF)),
        st.binary(min_size=0, max_size=8),
        st.sampled_from(("rx", "rx", "rx", "error", "own")),
    ),
    max_size=40,
)


def _drain(bus: InProcessBus, batch: bool, budget: int, lockstep: bool, t: list[float]):
    book = _Book()
    sink = _Sink(book)
    ev = _Evidence()
    window = ReadWindow(now=lambda: t[0])
    window.lockstep = lockstep
    window.deadline_s = t[0]  # outside lockstep: no waiting for frames still to come
    window.read_until_s = t[0] + 1.0
    out = drain(
        bus.recv,
        ev,
        window,
        budget,
        book,
        sink.accept,
        sink.log,
        DrainResult(),
        sink.flush,
        sink.accept_data,
        bus.recv_many if batch else None,
        sink.log_many if batch else None,
    )
    return sink, ev, out


@settings(max_examples=150, deadline=None)
@given(sent=frames, budget=st.integers(1, 50), lockstep=st.booleans())
def test_batches_give_what_frames_give(sent, budget, lockstep):
    name = f"drain-{id(sent)}"
    rx_frame, rx_batch, tx = (InProcessBus(name) for _ in range(3))
    try:
        for can_id, data, kind in sent:
            msg = can.Message(
                arbitration_id=can_id,
                data=data,
                is_extended_id=False,
                is_error_frame=kind == "error",
            )
            tx.send(msg)
        # an echo of a frame the daemon sent itself: is_rx False (a SocketCAN loopback), on
        # both receivers' queues alike
        for q in (rx_frame._queue, rx_batch._queue):
            for m, (_, _, kind) in zip(q, sent, strict=True):
                m.is_rx = kind != "own"
        t = [5.0]
        a, ev_a, out_a = _drain(rx_frame, False, budget, lockstep, t)
        b, ev_b, out_b = _drain(rx_batch, True, budget, lockstep, t)
        assert b.seen == a.seen
        assert b.logged == a.logged
        assert ev_b.frames_over_budget == ev_a.frames_over_budget
        assert out_b.frames_read == out_a.frames_read == min(len(sent), budget)
        assert len(rx_batch._queue) == len(rx_frame._queue) == len(sent) - out_a.frames_read
        # a fresh frame was seen (its wall time differs between the two reads)
        assert math.isnan(out_b.t_last_fresh) == math.isnan(out_a.t_last_fresh)
    finally:
        for bus in (rx_frame, rx_batch, tx):
            bus.shutdown()


def test_a_batch_never_holds_more_than_the_budget_left():
    rx, tx = InProcessBus("drain-budget"), InProcessBus("drain-budget")
    try:
        for i in range(10):
            tx.send(can.Message(arbitration_id=SOURCES[0], data=bytes([i]), is_extended_id=False))
        asked: list[int] = []

        def many(k: int) -> list[can.Message]:
            asked.append(k)
            return rx.recv_many(min(k, 3))

        sink = _Sink(_Book())
        ev = _Evidence()
        window = ReadWindow(now=lambda: 0.0)
        window.lockstep = True
        drain(rx.recv, ev, window, 7, sink.book, sink.accept, None, DrainResult(), None,
              sink.accept_data, many, sink.log_many)  # fmt: skip
        assert asked == [7, 4, 1]
        assert ev.frames_over_budget == 7
        assert [d[0] for _, _, d, _ in sink.seen] == list(range(7))
        assert len(sink.logged) == 7
        assert len(rx._queue) == 3  # the flood's rest, left for the next cycle
    finally:
        rx.shutdown()
        tx.shutdown()


def test_a_batch_receive_that_raises_is_evidence_and_bounded():
    calls = [0]

    def many(k: int) -> list[can.Message]:
        calls[0] += 1
        raise can.CanOperationError("the transport broke")

    sink = _Sink(_Book())
    ev = _Evidence()
    window = ReadWindow(now=lambda: 0.0)
    window.lockstep = True
    out = drain(lambda t: None, ev, window, 50, sink.book, sink.accept, None, DrainResult(),
                None, sink.accept_data, many)  # fmt: skip
    assert calls[0] == MAX_BUS_EXCEPTIONS_PER_CYCLE
    assert ev.receive_errors == ["CanOperationError: the transport broke"] * calls[0]
    assert out.receive_errors == calls[0] and out.frames_read == 0


def test_the_transports_batch_receive_is_found():
    bus = InProcessBus("drain-find")
    try:
        assert receive_many_function(bus.recv, bus) == bus.recv_many
        virtual = can.Bus(interface="virtual", channel="drain-find-virtual")
        try:
            assert receive_many_function(virtual.recv, virtual) is None
        finally:
            virtual.shutdown()
    finally:
        bus.shutdown()


def test_recv_many_honours_filters_and_a_shut_bus():
    rx = InProcessBus("drain-filter", can_filters=[{"can_id": 0x101, "can_mask": 0x7FF}])
    tx = InProcessBus("drain-filter")
    try:
        for can_id in (0x100, 0x101, 0x102, 0x101):
            tx.send(can.Message(arbitration_id=can_id, is_extended_id=False))
        assert [m.arbitration_id for m in rx.recv_many(10)] == [0x101, 0x101]
        assert rx.recv_many(10) == []
    finally:
        rx.shutdown()
        tx.shutdown()
    with pytest.raises(can.CanOperationError):
        rx.recv_many(1)
