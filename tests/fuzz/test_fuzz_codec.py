"""Fuzz the frame decoder and the collector with random frames: ids in and around the frame
set, payloads of 0..64 random bytes, a share with the CRC recomputed so they pass as valid.

Properties, checked on every frame:

* nothing raises out of ``FrameCodec.decode``, ``FrameCollector.accept`` or
  ``accept_error_frame``;
* every frame fed to a collector is accounted for: accepted, or rejected and counted under a
  reason (valid heartbeats of the drives and the DAQ are the one kind neither: the collector
  keeps their state);
* a rejection is the right one (unknown id, length, CRC, counter) and carries no values;
* a frame the decoder passes has the layout's number of values, finite and inside the codec's
  ranges, a Profile 1 counter (0..14) and a 4-bit status; a sample is decoded by cantools too
  and must agree.

Hypothesis draws batch seeds and the mix; numpy makes each batch of frames, so 10^5 frames
take seconds. ``RTDAEMON_FUZZ_FRAMES`` sets the total (see ``fuzz_report``).
"""

from __future__ import annotations

import math
import time
from collections import Counter

import numpy as np
from fuzz_report import FUZZ_FRAMES, write_report
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import FrameKind, FrameStatus, default_codec
from drivers.e2e import e2e_p01_crc
from rtdaemon.fieldbus.collect import FrameCollector

CODEC = default_codec()
N_JOINTS = CODEC.n_joints
BATCH = 5_000
LAYOUTS = {m.frame_id: m for m in CODEC.frame_set.messages}
KNOWN_IDS = np.array(sorted(LAYOUTS))
_LENGTH_OF = np.zeros(0x800, dtype=np.int64)
for _id, _m in LAYOUTS.items():
    _LENGTH_OF[_id] = _m.length
#: cantools cross-checks in the default run (each ~50 µs); scaled down for long runs
CANTOOLS_CHECKS = 2_000

#: Fields whose DBC range is narrower than their integer type, and which the decoder does not
#: range-check (it checks length, CRC and counter only). A valid-CRC frame can carry e.g. a
#: STOP joint_mask of 255: counted and reported, not failed (see the report's
#: ``ok_beyond_dbc_range``). SPEED_REQUEST's mask and level likewise (the daemon only sends it;
#: received, it is a foreign master whatever it carries).
BEYOND_DBC_RANGE_ALLOWED = {
    (FrameKind.STOP, "joint_mask"),
    (FrameKind.HEARTBEAT, "state"),
    (FrameKind.SPEED_REQUEST, "joint_mask"),
    (FrameKind.SPEED_REQUEST, "level"),
}

_TYPE_RANGE = {
    "b": (-(1 << 7), (1 << 7) - 1),
    "B": (0, (1 << 8) - 1),
    "h": (-(1 << 15), (1 << 15) - 1),
    "H": (0, (1 << 16) - 1),
    "i": (-(1 << 31), (1 << 31) - 1),
    "I": (0, (1 << 32) - 1),
    "q": (-(1 << 63), (1 << 63) - 1),
    "Q": (0, (1 << 64) - 1),
}


def _slot_codes(layout) -> list[str]:
    return [c for c in layout.struct.format.lstrip("<") if c != "x"]


#: per id: [(field, physical min, physical max of the integer type)]
TYPE_BOUNDS = {}
for _id, _m in LAYOUTS.items():
    codes = _slot_codes(_m)
    bounds = []
    for f in _m.values:
        lo, hi = _TYPE_RANGE[codes[f.slot]]
        a, b = lo * f.scale + f.offset, hi * f.scale + f.offset
        bounds.append((f, min(a, b), max(a, b)))
    TYPE_BOUNDS[_id] = bounds


def make_batch(seed: int, valid_share: float, n: int = BATCH) -> tuple[list, list, np.ndarray]:
    """``n`` random frames: (ids, payloads, is_error_frame flags)."""
    rng = np.random.default_rng(seed)
    pick = rng.random(n)
    ids = np.where(
        pick < 0.6,
        rng.choice(KNOWN_IDS, n),
        np.where(
            pick < 0.75,
            rng.choice(KNOWN_IDS, n) + rng.integers(-2, 3, n),
            np.where(pick < 0.97, rng.integers(0, 0x800, n), rng.integers(0x800, 1 << 29, n)),
        ),
    )
    ids = np.clip(ids, 0, None)
    true_len = np.where(ids < 0x800, _LENGTH_OF[np.minimum(ids, 0x7FF)], 0)
    r = rng.random(n)
    lengths = np.where(
        (true_len > 0) & (r < 0.5),
        true_len,
        np.where(
            (true_len > 0) & (r < 0.6),
            np.clip(true_len + rng.choice([-1, 1], n), 0, 64),
            rng.integers(0, 65, n),
        ),
    )
    fix_crc = (true_len > 0) & (lengths == true_len) & (rng.random(n) < valid_share)
    kind = rng.random(n)  # payload type: bytes, bytearray, memoryview, not bytes at all
    blob = rng.integers(0, 256, n * 64, dtype=np.uint8).tobytes()
    payloads = []
    for i in range(n):
        length = int(lengths[i])
        data = blob[i * 64 : i * 64 + length]
        if fix_crc[i]:
            cid = int(ids[i])
            data = data[:-1] + bytes([e2e_p01_crc(cid, data[:-1])])
        k = kind[i]
        if k < 0.9:
            payloads.append(data)
        elif k < 0.95:
            payloads.append(bytearray(data))
        elif k < 0.99:
            payloads.append(memoryview(data))
        else:  # a caller bug, never on the wire: str or out-of-range ints
            payloads.append("x" * length if k < 0.995 else [300] * length)
    error_frames = rng.random(n) < 0.01
    return [int(i) for i in ids], payloads, error_frames


class Tally:
    def __init__(self) -> None:
        self.frames = 0
        self.escaped = 0
        self.status = Counter()
        self.accepted = 0
        self.rejected = Counter()
        self.ok_beyond_dbc_range = Counter()
        self.reserved_nibble_nonzero = 0
        self.cantools_checked = 0
        self.batches = 0


def _check_decoded(d, cid: int, data, tally: Tally) -> None:
    layout = LAYOUTS.get(cid)
    st_ = d.status
    if st_ is FrameStatus.UNKNOWN_ID:
        assert layout is None and d.kind is None and d.values == ()
        return
    assert layout is not None, (cid, d)
    if st_ is not FrameStatus.OK:
        assert d.values == () and d.alive_counter == -1 and d.status_nibble == -1
        if st_ is FrameStatus.WRONG_LENGTH:
            assert len(data) != layout.length
        elif st_ is FrameStatus.BAD_CRC:
            assert len(data) == layout.length
        elif st_ is FrameStatus.BAD_COUNTER:
            assert bytes(data)[-2] & 0x0F == 0x0F
        return
    assert isinstance(data, (bytes, bytearray, memoryview)) and len(data) == layout.length
    assert d.kind is layout.kind and d.index == layout.index
    assert len(d.values) == len(layout.values)
    assert 0 <= d.alive_counter <= 14
    assert 0 <= d.status_nibble <= 15
    if layout.status_signal is None and d.status_nibble:
        # Decoded's docstring says 0 where the nibble is reserved; the decoder passes it on
        tally.reserved_nibble_nonzero += 1
    for v, (f, lo, hi) in zip(d.values, TYPE_BOUNDS[cid], strict=True):
        assert math.isfinite(v), (layout.name, f.name, v)
        assert lo - 1e-9 <= v <= hi + 1e-9, (layout.name, f.name, v)
        if not f.minimum - 1e-9 <= v <= f.maximum + 1e-9:
            assert (layout.kind, f.name) in BEYOND_DBC_RANGE_ALLOWED, (layout.name, f.name, v)
            tally.ok_beyond_dbc_range[f"{layout.kind.name}.{f.name}"] += 1


def _cantools_agrees(d, cid: int, data) -> None:
    layout = LAYOUTS[cid]
    ref = CODEC.frame_set.database.decode_message(
        cid, bytes(data), decode_choices=False, scaling=True
    )
    for v, f in zip(d.values, layout.values, strict=True):
        assert math.isclose(v, ref[f.name], rel_tol=1e-12, abs_tol=1e-12), (f.name, v, ref)
    assert ref["alive_counter"] == d.alive_counter
    if layout.status_signal is not None:
        assert ref[layout.status_signal] == d.status_nibble


def run_batch(seed: int, valid_share: float, tally: Tally, cantools_budget: int) -> None:
    ids, payloads, error_frames = make_batch(seed, valid_share)
    rng = np.random.default_rng(seed ^ 0x5EED)
    # two collectors: the CAN FD frame set and the classical one (3 torque frames)
    collectors = [
        FrameCollector(CODEC, N_JOINTS, fd=True),
        FrameCollector(CODEC, N_JOINTS, fd=False),
    ]
    cycle_ends = set(np.cumsum(rng.integers(1, 20, len(ids))).tolist())
    decode = CODEC.decode
    fed = 0
    heartbeats = 0
    errors = 0
    checked = 0
    for c in collectors:
        c.begin_cycle()
    for i, (cid, data) in enumerate(zip(ids, payloads, strict=True)):
        if error_frames[i]:
            errors += 1
            for c in collectors:
                try:
                    c.accept_error_frame(cid)
                except Exception:  # noqa: BLE001 - counting is the point
                    tally.escaped += 1
            continue
        try:
            d = decode(cid, data)
        except Exception:  # noqa: BLE001
            tally.escaped += 1
            continue
        tally.status[d.status.name] += 1
        _check_decoded(d, cid, data, tally)
        if d.status is FrameStatus.OK:
            if d.kind is FrameKind.HEARTBEAT and d.index != CODEC.daemon_node_id:
                # (the daemon's own heartbeat from another node is a foreign master: rejected)
                heartbeats += 1
            if checked < cantools_budget:
                _cantools_agrees(d, cid, data)
                checked += 1
        fed += 1
        for c in collectors:
            try:
                c.accept(cid, data, i * 1e-4)
            except Exception:  # noqa: BLE001
                tally.escaped += 1
        if i in cycle_ends:
            for c in collectors:
                c.end_cycle()
                c.begin_cycle()
    for c in collectors:
        rejected = sum(c.rejected.values())
        assert c.accepted + rejected + heartbeats == fed + errors, (
            c.accepted,
            dict(c.rejected),
            heartbeats,
            fed,
            errors,
        )
        assert c.rejected["error_frame"] == errors
        tally.accepted += c.accepted
        tally.rejected.update(c.rejected)
    tally.frames += len(ids)
    tally.cantools_checked += checked
    tally.batches += 1


def test_random_frames_never_raise_and_are_all_counted():
    tally = Tally()
    n_batches = max(1, -(-FUZZ_FRAMES // BATCH))
    budget = max(1, CANTOOLS_CHECKS // n_batches)
    t0 = time.perf_counter()

    @settings(
        max_examples=n_batches,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow],
    )
    @given(seed=st.integers(0, 2**63 - 1), valid_share=st.floats(0.05, 0.95))
    def batch(seed, valid_share):
        run_batch(seed, valid_share, tally, budget)

    batch()
    k = 0
    while tally.frames < FUZZ_FRAMES:  # Hypothesis may run fewer examples than asked
        run_batch(k, 0.5, tally, budget)
        k += 1
    elapsed = time.perf_counter() - t0
    assert tally.escaped == 0
    assert tally.frames >= FUZZ_FRAMES
    # the mix reached every verdict, and a real share passed as valid
    assert set(tally.status) >= {s.name for s in FrameStatus}
    assert tally.status["OK"] > tally.frames // 20
    assert tally.accepted > 0 and tally.cantools_checked > 0
    write_report(
        "codec_collector",
        {
            "frames_tried": tally.frames,
            "exceptions_escaped": tally.escaped,
            "batches": tally.batches,
            "seconds": round(elapsed, 2),
            "frames_per_s": round(tally.frames / elapsed),
            "decoder_status": dict(tally.status),
            "collector_accepted": tally.accepted,
            "collector_rejected": dict(tally.rejected),
            "cantools_cross_checked": tally.cantools_checked,
            "ok_beyond_dbc_range": dict(tally.ok_beyond_dbc_range),
            "ok_with_reserved_nibble_nonzero": tally.reserved_nibble_nonzero,
        },
    )


def test_every_frame_kind_with_a_valid_crc_decodes_in_range():
    # Not left to chance: for every id of the frame set, many random payloads with a valid
    # CRC and a valid counter, through the decoder and cantools.
    rng = np.random.default_rng(7)
    tally = Tally()
    for cid, layout in LAYOUTS.items():
        for _ in range(200):
            body = bytearray(rng.integers(0, 256, layout.length - 1, dtype=np.uint8).tobytes())
            body[-1] = (body[-1] & 0xF0) | int(rng.integers(0, 15))
            data = bytes(body) + bytes([e2e_p01_crc(cid, bytes(body))])
            d = CODEC.decode(cid, data)
            assert d.status is FrameStatus.OK, (layout.name, d)
            _check_decoded(d, cid, data, tally)
            _cantools_agrees(d, cid, data)
