"""The batch path (rtdaemon.fieldbus.batch.BatchCollector) gives the reference's results.

Random cycles, valid and corrupted (dropped, repeated, duplicated, superseding, counter jumps,
counter 15, bit flips, wrong lengths, payloads that are not bytes, implausible values, foreign
frames, heartbeats, payloads, error and own frames, shuffled, flushed at random points), are
fed frame by frame to the reference FrameCollector and gathered by the BatchCollector; after
every cycle everything a decision or the audit reads must be equal: values, every rejection
with its reason and the order the counter met them, counters, freshness, and the E2E
receivers' state. For the shipped frame set (classical and FD) and generated ones of 1..16
joints.
"""

from __future__ import annotations

import math
import random
import types
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import FrameCodec
from drivers.codec import default_codec
from drivers.e2e import e2e_p01_crc
from drivers.frameset import compile_dbc_bytes
from drivers.frameset_gen import generate_dbc
from rtdaemon.core.plausibility import PlausibilityBounds
from rtdaemon.fieldbus.batch import BatchCollector
from rtdaemon.fieldbus.collect import FrameCollector

PERIOD_S = 0.001
CYCLES = 150


class _Joint:
    torque_sensor_range_nm = 300.0
    gear_ratio = 100.0
    max_velocity_rad_s = 2.0
    position_min_rad = -2.9
    position_max_rad = 2.9


def _generated(n: int) -> FrameCodec:
    text = generate_dbc(f"arm{n}", [_Joint()] * n)
    return FrameCodec(compile_dbc_bytes(text.encode("ascii"), Path("<generated>")))


def _bounds(n: int, torque_range_nm: float) -> PlausibilityBounds:
    return PlausibilityBounds(
        torque_nm=(torque_range_nm,) * n,
        jump_motor_rad=(0.05,) * n,
        velocity_motor_rad_s=(0.2,) * n,
        gear_ratio=(100.0,) * n,
        stiffness_nm_rad=(1e4,) * n,
        period_s=PERIOD_S,
    )


def _with_counter_15(can_id: int, data: bytes) -> bytes:
    """A frame whose alive counter is 15 and whose CRC is right (the codec's BAD_COUNTER)."""
    b = bytearray(data)
    b[-2] |= 0x0F
    b[-1] = e2e_p01_crc(can_id, bytes(b[:-1]))
    return bytes(b)


class _Arm:
    """Senders of the sources: motor positions that move, torques, counters per id."""

    def __init__(self, codec: FrameCodec, fd: bool, rng: random.Random) -> None:
        self.codec, self.fd, self.rng = codec, fd, rng
        n = codec.n_joints
        self.pos = [rng.uniform(-1, 1) for _ in range(n)]
        self.vel = [0.0] * n
        self.counter = 0
        self.previous: list[tuple[int, bytes]] = []

    def frames(self) -> list[tuple[int, bytes]]:
        c, rng = self.codec, self.rng
        n = c.n_joints
        out = []
        for j in range(n):
            self.vel[j] = max(-9.0, min(9.0, self.vel[j] + rng.uniform(-1, 1)))
            self.pos[j] += self.vel[j] * PERIOD_S
            out.append(
                (
                    c.encoder_ids[j],
                    c.encode_encoder(
                        j, self.pos[j], self.vel[j], rng.choice((0, 0, 0, 1)), self.counter
                    ),
                )
            )
        torques = [rng.uniform(-250, 250) for _ in range(n)]
        if rng.random() < 0.05:  # a torque beyond the bounds' 280 N m (and in the frame's range)
            torques[rng.randrange(n)] = rng.choice((-1, 1)) * rng.uniform(281, 320)
        out += list(c.encode_torques(torques, rng.choice((0, 0, 1)), self.counter, fd=self.fd))
        self.counter = (self.counter + 1) % 15
        return out


def _corrupt(
    rng: random.Random, codec: FrameCodec, can_id: int, data: bytes, arm: _Arm
) -> list[tuple[int, object]]:
    """One source frame as it reaches the daemon: mostly as sent, else one fault."""
    r = rng.random()
    if r < 0.80:
        return [(can_id, bytearray(data))]
    kind = rng.randrange(11)
    if kind == 0:
        return []  # lost
    if kind == 1:
        return [(can_id, bytearray(data)), (can_id, bytearray(data))]  # duplicated
    if kind == 2:
        b = bytearray(data)
        b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        return [(can_id, b)]
    if kind == 3:
        return [(can_id, bytearray(data[:-1]))]  # too short
    if kind == 4:
        return [(can_id, bytearray(data) + b"\x00")]  # too long
    if kind == 5:
        return [(can_id, bytearray(_with_counter_15(can_id, data)))]
    if kind == 6:
        return [(can_id, list(data))]  # not bytes
    if kind == 7:
        return [(can_id, memoryview(bytes(data)))]  # a buffer, not a bytearray
    if kind == 8:  # last cycle's frame of this id again (a repeated counter)
        old = [d for i, d in arm.previous if i == can_id]
        return [(can_id, bytearray(old[0]))] if old else [(can_id, bytearray(data))]
    if kind == 9 and can_id in codec.encoder_ids:  # a value no joint produces
        j = codec.encoder_ids.index(can_id)
        d = codec.decode(can_id, data)
        pos, vel = d.values
        bad = (pos + rng.choice((-1, 1)) * 0.5, vel) if rng.random() < 0.5 else (pos, vel + 5.0)
        frame = codec.encode_encoder(j, *bad, d.status_nibble, d.alive_counter, allow_clipping=True)
        return [(can_id, bytearray(frame))]
    if kind == 10:  # the frame before it again, then this one: a backlog caught up
        old = [d for i, d in arm.previous if i == can_id]
        return [(can_id, bytearray(old[0])), (can_id, bytearray(data))] if old else []
    return [(can_id, bytearray(data))]


def _others(rng: random.Random, codec: FrameCodec, fd: bool) -> list[tuple]:
    """Frames besides the sources: heartbeats, PAYLOAD, a foreign master, unknown ids,
    error frames, own frames."""
    out: list[tuple] = []
    for _ in range(rng.choice((0, 0, 0, 1, 2))):
        kind = rng.randrange(9)
        c = rng.randrange(15)
        if kind == 0:
            node = rng.choice(list(codec.heartbeat_ids))
            out.append(
                (
                    "frame",
                    codec.heartbeat_ids[node],
                    codec.encode_heartbeat(node, rng.choice((5, 5, 127, 0)), c),
                )
            )
        elif kind == 1 and codec.payload_id is not None:
            msg = codec.encode_payload(rng.uniform(0, 5), (0.01, 0.0, 0.05), c)
            out.append(("frame", msg.arbitration_id, bytes(msg.data)))
        elif kind == 2:
            out.append(("frame", codec.sync_id, codec.encode_sync(rng.randrange(65536), c)))
        elif kind == 3:
            out.append(("frame", 0x555, bytes(8)))
        elif kind == 4:  # the other frame set's torque frame
            other = codec.torque_ids[0] if fd else codec.torque_fd_id
            out.append(("frame", other, bytes(codec.layout_of(other).length)))  # type: ignore[union-attr]
        elif kind == 5:
            out.append(("error", 0x20000004, bytes(8)))
        elif kind == 6:
            out.append(("own", rng.choice((codec.sync_id, codec.encoder_ids[0]))))
        elif kind == 7:
            out.append(("frame", codec.stop_id, codec.encode_stop(1, 1, 0, c)))
        else:
            node = codec.daemon_node_id
            out.append(("frame", codec.heartbeat_ids[node], codec.encode_heartbeat(node, 5, c)))
    return out


def _cycle_events(rng: random.Random, codec: FrameCodec, fd: bool, arm: _Arm) -> list[tuple]:
    sent = arm.frames()
    events: list[tuple] = []
    for can_id, data in sent:
        events += [("frame", i, d) for i, d in _corrupt(rng, codec, can_id, data, arm)]
    events += _others(rng, codec, fd)
    if rng.random() < 0.3:
        rng.shuffle(events)
    arm.previous = sent
    return events


def _feed(collector: FrameCollector, events: list[tuple], rng: random.Random | None) -> None:
    collector.begin_cycle()
    for k, ev in enumerate(events):
        t = 100.0 + k * 1e-5
        if ev[0] == "error":
            collector.accept_error_frame(ev[1], ev[2])
        elif ev[0] == "own":
            collector.accept_own_frame(ev[1])
        elif rng is None:
            collector.accept(ev[1], ev[2], t)
        else:
            assert isinstance(collector, BatchCollector)
            if rng.random() < 0.1:
                collector.accept(ev[1], ev[2], t)  # one at a time, on the batch's state
            else:
                collector.gather(ev[1], ev[2], t)
            if rng.random() < 0.15:
                collector.flush()  # the drain flushes whenever the queue is empty
    collector.end_cycle()


def _same_float_lists(a, b) -> bool:
    return all((x == y) or (math.isnan(x) and math.isnan(y)) for x, y in zip(a, b, strict=True))


def _assert_same(ref: FrameCollector, bat: BatchCollector, where: str) -> None:
    for name in ("motor_position_rad", "motor_velocity_rad_s", "torque_nm"):
        assert np.array_equal(getattr(ref, name), getattr(bat, name), equal_nan=True), (where, name)
    for name in ("drive_status", "daq_status", "rejected_per_source", "ever_got"):
        assert np.array_equal(getattr(ref, name), getattr(bat, name)), (where, name)
    assert list(ref.rejected.items()) == list(bat.rejected.items()), where  # order too
    for name in (
        "rejected_this_cycle",
        "accepted",
        "superseded",
        "last_rejection",
        "n_got",
        "all_ever_got",
        "status_alarm",
        "implausible",
        "heartbeat_state",
        "heartbeat_alarm",
        "payload_announced",
        "payload_frames",
        "own_echoes",
        "error_frames",
        "bus_error",
        "complete",
    ):
        assert getattr(ref, name) == getattr(bat, name), (where, name)
    assert list(ref.got) == list(bat.got), where
    assert _same_float_lists(ref._t_rx, bat._t_rx), where
    assert _same_float_lists(ref._prev_pos, [bat.previous_position(j) for j in range(ref.n)]), where
    for s in range(ref.n_sources):
        r, b = ref._receivers[s], bat.receiver(s)
        for f in (
            "wait_for_first_data",
            "last_valid_counter",
            "max_delta_counter",
            "no_new_or_repeated_data_counter",
        ):
            assert getattr(r, f) == getattr(b, f), (where, s, f)


class _CountingKernel:
    """The compiled kernel, its flushes counted: booked (the clean case) or declined."""

    def __init__(self, kernel) -> None:
        self.kernel = kernel
        self.booked = 0
        self.declined = 0

    def flush(self) -> int:
        result = self.kernel.flush()
        if result >= 0:
            self.booked += 1
        else:
            self.declined += 1
        return result


def _run(
    codec: FrameCodec,
    fd: bool,
    seed: int,
    kernels: str = "compiled",
    cycles: int = CYCLES,
    check_both: bool = False,
) -> dict[str, int]:
    """``check_both``: the batch with the kernel and without it, each against the reference
    (and ``kernels`` ignored)."""
    rng = random.Random(seed)
    n = codec.n_joints
    bounds = _bounds(n, 280.0) if rng.random() < 0.8 else None
    ref = FrameCollector(codec, n, fd=fd, plausibility=bounds)
    batches = []
    for k in ("compiled", "python") if check_both else (kernels,):
        bat = BatchCollector(codec, n, fd=fd, plausibility=bounds, kernels=k)
        assert bat.kernel_path == k
        if bat._kernel is not None:
            bat._kernel = _CountingKernel(bat._kernel)
        # the same split into gathers, accepts and flushes for every batch
        batches.append((bat, random.Random(seed + 1)))
    arm = _Arm(codec, fd, rng)
    for cycle in range(cycles):
        events = _cycle_events(rng, codec, fd, arm)
        forget = rng.random() < 0.02
        if forget:
            ref.forget_previous()
        _feed(ref, events, None)
        for bat, feed_rng in batches:
            if forget:
                bat.forget_previous()
            _feed(bat, events, feed_rng)
            _assert_same(ref, bat, f"seed {seed} cycle {cycle} {bat.kernel_path}")
    out = dict(ref.rejected)
    for bat, _ in batches:
        if bat._kernel is not None:
            out["kernel booked"] = bat._kernel.booked
            out["kernel declined"] = bat._kernel.declined
    return out


KERNELS = ["compiled", "python"]


@pytest.mark.parametrize("kernels", KERNELS)
@pytest.mark.parametrize("fd", [True, False], ids=["fd", "classical"])
@pytest.mark.parametrize("seed", range(12))
def test_batch_equals_reference_dcra7(fd: bool, seed: int, kernels: str) -> None:
    seen = _run(default_codec(), fd, seed, kernels)
    if kernels == "compiled":
        # the comparison covers both halves: cycles the kernel booked, cycles it declined
        assert seen["kernel booked"] > 0 and seen["kernel declined"] > 0, seen


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), fd=st.booleans(), joints=st.sampled_from([0, 1, 3, 9]))
def test_reference_batch_compiled_and_batch_python_agree(seed: int, fd: bool, joints: int) -> None:
    """Random valid and corrupted cycles (hypothesis draws the seed, the frame set, its
    joints: 0 is the shipped dcra7): the reference, the batch with the kernel and the batch
    without it, compared after every cycle."""
    codec = default_codec() if joints == 0 else _generated(joints)
    _run(codec, fd, seed, cycles=40, check_both=True)


@pytest.mark.parametrize("kernels", KERNELS)
@pytest.mark.parametrize("n", [1, 2, 3, 9, 16])
@pytest.mark.parametrize("fd", [True, False], ids=["fd", "classical"])
def test_batch_equals_reference_generated(n: int, fd: bool, kernels: str) -> None:
    for seed in range(3):
        _run(_generated(n), fd, 1000 * n + seed, kernels)


def test_the_random_cycles_reach_every_rejection() -> None:
    """The comparison above is only as good as the cases it meets: every reason occurs."""
    seen: dict[str, int] = {}
    for seed in range(6):
        for fd in (True, False):
            for reason, count in _run(default_codec(), fd, 500 + seed, "python").items():
                seen[reason] = seen.get(reason, 0) + count
    assert set(seen) >= {
        "unknown_id",
        "wrong_length",
        "bad_crc",
        "bad_counter",
        "not_bytes",
        "counter_repeated",
        "counter_jump",
        "duplicate_in_cycle",
        "foreign_master_frame",
        "error_frame",
        "own_frame",
        "implausible",
    }, seen


@pytest.mark.parametrize("kernels", KERNELS)
def test_a_clean_cycle_is_booked_without_the_reference(kernels: str) -> None:
    """A clean cycle never reaches the per-frame decoder (the batch does all of it)."""
    codec = default_codec()
    bat = BatchCollector(codec, codec.n_joints, fd=True, kernels=kernels)
    calls = []
    bat._decode = lambda *a: calls.append(a)  # type: ignore[method-assign]
    arm = _Arm(codec, True, random.Random(3))
    for _ in range(5):
        bat.begin_cycle()
        for can_id, data in arm.frames():
            bat.gather(can_id, bytearray(data), 1.0)
        bat.end_cycle()
        assert bat.complete
    assert calls == []
    assert bat.accepted == 5 * bat.n_sources


# ---------------------------------------------------------------- through the drain


def _fieldbus(codec: FrameCodec, channel: str, batch: bool | None, kernels: str = "auto"):
    from drivers.bus import open_bus
    from rtdaemon.fieldbus.native import NativeFieldbus

    return NativeFieldbus(
        open_bus("inprocess", channel, fd=True), codec, fd=True, batch=batch, kernels=kernels
    )


def test_the_batch_is_the_default_from_BATCH_MIN_SOURCES_sources_without_the_kernel():
    from rtdaemon.fieldbus.native import BATCH_MIN_SOURCES

    small = _fieldbus(default_codec(), "batch-default-7", None, "python")
    big = _fieldbus(_generated(16), "batch-default-16", None, "python")
    forced = _fieldbus(default_codec(), "batch-forced-7", True, "python")
    try:
        assert small.collector.n_sources < BATCH_MIN_SOURCES <= big.collector.n_sources
        assert type(small.collector) is FrameCollector
        assert small.describe()["frame_check"] == "per frame"
        assert isinstance(big.collector, BatchCollector)
        assert big.collector.kernel_path == "python"
        assert isinstance(forced.collector, BatchCollector)
        assert forced.describe()["frame_check"] == "batch"
    finally:
        for fb in (small, big, forced):
            fb.shutdown()


@pytest.mark.parametrize("kernels", ["auto", "compiled"])
def test_with_the_kernel_the_batch_is_the_default_at_every_size(kernels: str):
    """The compiled clean case is cheaper than the per-frame path at any source count, so
    where it is chosen the batch is the default (``batch=False`` still gives the reference)."""
    small = _fieldbus(_generated(1), f"batch-kernel-1-{kernels}", None, kernels)
    dcra7 = _fieldbus(default_codec(), f"batch-kernel-7-{kernels}", None, kernels)
    refused = _fieldbus(default_codec(), f"batch-kernel-off-{kernels}", False, kernels)
    try:
        for fb in (small, dcra7):
            assert isinstance(fb.collector, BatchCollector)
            assert fb.collector.kernel_path == "compiled"
            assert fb.describe()["frame_check"] == "batch"
        assert type(refused.collector) is FrameCollector
    finally:
        for fb in (small, dcra7, refused):
            fb.shutdown()


@pytest.mark.parametrize("kernels", KERNELS)
@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "deadline"])
def test_read_through_the_drain_gives_the_reference_book(lockstep, kernels):
    """NativeFieldbus.read with the batch (flushed by the drain at each empty queue) books
    what the per-frame read books, and a complete cycle ends the wait at once."""

    from drivers.bus import open_bus

    codec = default_codec()
    rng = random.Random(7)
    ref = _fieldbus(codec, "drain-ref", False)
    bat = _fieldbus(codec, "drain-bat", True, kernels)
    senders = [open_bus("inprocess", ch, fd=True) for ch in ("drain-ref", "drain-bat")]
    arm = _Arm(codec, True, rng)
    try:
        for cycle in range(60):
            events = [e for e in _cycle_events(rng, codec, True, arm) if e[0] == "frame"]
            sent = [
                (can_id, bytes(data))
                for _, can_id, data in events
                if isinstance(data, (bytes, bytearray, memoryview))
            ]
            for bus in senders:
                for can_id, data in sent:
                    bus.send(codec_message(can_id, data))
            for fb in (ref, bat):
                _read_cycle(fb, lockstep)
                if not lockstep and fb.collector.complete:
                    # a complete cycle ends the wait at once: no time spent polling an empty
                    # queue for frames still to come (the drain counts it, not the clock)
                    assert fb._drained.wait_s == 0.0
            assert isinstance(bat.collector, BatchCollector)
            _assert_same_book(ref, bat, cycle)
    finally:
        for x in (ref, bat):
            x.shutdown()
        for b in senders:
            b.shutdown()


def _read_cycle(fb, lockstep: bool) -> None:
    """One NativeFieldbus.read of what is queued."""
    import time

    from rtdaemon.cycle.faults import CycleEvidence
    from rtdaemon.fieldbus.interface import ReadWindow

    window = ReadWindow(time.monotonic)
    window.lockstep = lockstep
    window.deadline_s = time.monotonic() + 0.02
    # every frame is queued before the read: it must read them all, whatever a host pause
    # does to the clock (a read cut at read_until by a pause left the two books a cycle
    # apart under load)
    window.read_until_s = window.deadline_s + 60.0
    fb.read(CycleEvidence(), window)


def _assert_same_book(fb_a, fb_b, cycle: int) -> None:
    """The two fieldbuses' books agree: values, rejections, counts, freshness."""
    a, b = fb_a.collector, fb_b.collector
    for name in ("motor_position_rad", "motor_velocity_rad_s", "torque_nm"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), (cycle, name)
    assert list(a.rejected.items()) == list(b.rejected.items()), cycle
    assert (a.n_got, a.accepted, a.last_rejection) == (
        b.n_got,
        b.accepted,
        b.last_rejection,
    ), cycle
    assert math.isnan(fb_a.t_last_fresh) == math.isnan(fb_b.t_last_fresh), cycle


def codec_message(can_id: int, data: bytes):
    from drivers.bus import make_message

    return make_message(can_id, data, fd=True)


def _clean_cycles(bat: BatchCollector, cycles: int) -> None:
    arm = _Arm(bat.codec, True, random.Random(5))
    for _ in range(cycles):
        bat.begin_cycle()
        for can_id, data in arm.frames():
            bat.gather(can_id, bytearray(data), 1.0)
        bat.end_cycle()
        assert bat.complete


def _refuse(*_args):
    raise AssertionError("the numpy path ran")


def _count_python_gathers(monkeypatch) -> list[int]:
    calls = []
    python_gather = BatchCollector.gather

    def counted(self, can_id, data, t_rx_s):
        calls.append(can_id)
        return python_gather(self, can_id, data, t_rx_s)

    monkeypatch.setattr(BatchCollector, "gather", counted)
    return calls


def test_compiled_runs_the_clean_case_in_c(monkeypatch) -> None:
    """kernels="compiled": a clean cycle's gathers and flush are the kernel's (the Python
    gather, the numpy CRC and the E2E table step are never called); "python": they are."""
    codec = default_codec()
    python_gathers = _count_python_gathers(monkeypatch)
    bat = BatchCollector(codec, codec.n_joints, fd=True, kernels="compiled")
    assert bat.kernel_path == "compiled"
    assert isinstance(bat.gather, types.BuiltinMethodType)  # the drain calls the C gather
    bat.batch.crc_bad = _refuse  # type: ignore[method-assign]
    bat._e2e.step = _refuse  # type: ignore[method-assign]
    _clean_cycles(bat, 5)
    assert bat.accepted == 5 * bat.n_sources
    assert python_gathers == []
    assert bat.motor_position_rad.any() and bat.torque_nm.any()

    ref = BatchCollector(codec, codec.n_joints, fd=True, kernels="python")
    assert ref.kernel_path == "python"
    ref.batch.crc_bad = _refuse  # type: ignore[method-assign]
    with pytest.raises(AssertionError, match="numpy path"):
        _clean_cycles(ref, 1)


def test_compiled_hands_the_rare_frame_to_python(monkeypatch) -> None:
    """A frame the kernel's gather does not take (a memoryview, an unknown id) goes through
    the Python gather, which books it as the reference does."""
    codec = default_codec()
    python_gathers = _count_python_gathers(monkeypatch)
    bat = BatchCollector(codec, codec.n_joints, fd=True, kernels="compiled")
    bat.begin_cycle()
    assert bat.gather(0x555, bytes(8), 1.0) is False
    assert bat.rejected["unknown_id"] == 1
    arm = _Arm(codec, True, random.Random(9))
    frames = arm.frames()
    for can_id, data in frames:
        bat.gather(can_id, memoryview(data), 1.0)
    bat.end_cycle()
    assert bat.complete and bat.accepted == bat.n_sources
    assert python_gathers[0] == 0x555 and len(python_gathers) == 1 + len(frames)


def test_the_compiled_gather_of_a_batch_books_what_the_gather_per_frame_books():
    """The drain hands a batch to the kernel's ``gather_many`` (up to the first error frame or
    frame of this host, which the profile's accept takes) or frame by frame to its ``gather``:
    the same book, the same rejections, the same error-frame and own-frame counts, over cycles
    with error frames and this host's frames among the sources'."""

    from drivers.bus import open_bus

    codec = default_codec()
    rng = random.Random(11)
    many = _fieldbus(codec, "many-batch", True, "compiled")
    one = _fieldbus(codec, "many-frame", True, "compiled")
    assert many._accept_many is not None
    one._accept_many = None  # the drain's loop over the kernel's gather, frame by frame
    senders = [open_bus("inprocess", ch, fd=True) for ch in ("many-batch", "many-frame")]
    arm = _Arm(codec, True, rng)
    try:
        for cycle in range(80):
            events = [e for e in _cycle_events(rng, codec, True, arm) if e[0] == "frame"]
            sent = [
                (can_id, bytes(data))
                for _, can_id, data in events
                if isinstance(data, (bytes, bytearray, memoryview))
            ]
            kinds = [rng.choice(("rx",) * 8 + ("error", "own")) for _ in sent]
            for bus in senders:
                for (can_id, data), kind in zip(sent, kinds, strict=True):
                    msg = codec_message(can_id, data)
                    msg.is_error_frame = kind == "error"
                    bus.send(msg)
            for fb in (many, one):
                # this host's frames: is_rx False on the receiver's copy, as on SocketCAN
                for m, kind in zip(fb.bus._queue, kinds, strict=True):
                    m.is_rx = kind != "own"
                _read_cycle(fb, lockstep=True)
            _assert_same_book(many, one, cycle)
            a, b = many.collector, one.collector
            assert (a.error_frames, a.error_classes, a.own_echoes) == (
                b.error_frames,
                b.error_classes,
                b.own_echoes,
            ), cycle
        assert a.error_frames and a.accepted  # error frames and sources were there
        if many._drop_local:  # and this host's frames, refused as OWN_FRAME
            assert any("OWN" in str(reason).upper() for reason in a.rejected)
    finally:
        for x in (many, one):
            x.shutdown()
        for bus in senders:
            bus.shutdown()
