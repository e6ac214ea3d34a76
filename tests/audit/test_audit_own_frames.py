"""The daemon's own frames in the log: RX flag and channel kept, BLF in time order, playable."""

import subprocess
import sys
import time

import can
import numpy as np

from rtdaemon.audit import AuditTrail, read_frames, records_to_messages
from rtdaemon.audit.framelog import RX

T0 = 1.7e9
PERIOD = 2e-3
N_CYCLES = 60


def _handover(channel):
    """Frames in the order a loop hands them over: SYNC (sent), the drives' answers, and a
    heartbeat received before the SYNC but read after it, so not in time order."""
    out = []
    for k in range(N_CYCLES):
        t = T0 + k * PERIOD
        out.append(
            can.Message(
                timestamp=t + 2e-5, arbitration_id=0x080, data=b"", is_rx=False, channel=channel
            )
        )  # SYNC, stamped after send()
        out.append(
            can.Message(
                timestamp=t - 1e-4, arbitration_id=0x701, data=b"\x05", is_rx=True, channel=channel
            )
        )  # heartbeat, read late
        for j in range(3):
            out.append(
                can.Message(
                    timestamp=t + 1e-4 * (j + 2),
                    arbitration_id=0x181 + j,
                    data=bytes([k % 256, j] * 4),
                    is_rx=True,
                    channel=channel,
                )
            )
        if k == 0:  # two frames of one timestamp: the BLF keeps their hand-over order
            for can_id in (0x301, 0x300):
                out.append(
                    can.Message(
                        timestamp=t + 7e-4,
                        arbitration_id=can_id,
                        data=b"\0",
                        is_rx=True,
                        channel=channel,
                    )
                )
        if k % 10 == 9:
            out.append(
                can.Message(
                    timestamp=t + 6e-4,
                    arbitration_id=0x77F,
                    data=b"\x05\x01",
                    is_rx=False,
                    channel=channel,
                )
            )  # the daemon's heartbeat
    out.append(
        can.Message(
            timestamp=T0 + N_CYCLES * PERIOD,
            arbitration_id=0x001,
            data=b"\x01\x00\x00",
            is_rx=False,
            channel=channel,
        )
    )  # STOP
    return out


def _key(m):
    return (round(m.timestamp, 5), m.arbitration_id, bytes(m.data), m.is_rx)


def test_own_frames_keep_direction_and_channel_and_blf_is_time_ordered(tmp_path):
    msgs = _handover("can1")  # socketcan-style name: channel2int -> 1
    trail = AuditTrail.create(tmp_path, "own", trace_flush_s=0.05)
    for m in msgs:
        trail.frame(m)
    trail.close()

    rec = read_frames(trail.run_dir)  # frames.bin: the order the loop handed them over
    assert len(rec) == len(msgs)
    assert np.array_equal(rec["flags"] & RX != 0, [m.is_rx for m in msgs])
    assert set(rec["channel"]) == {1}
    back = list(records_to_messages(rec))
    assert [m.is_rx for m in back] == [m.is_rx for m in msgs]
    assert {m.channel for m in back} == {1}

    blf = list(can.BLFReader(trail.run_dir / "frames.blf"))
    t = np.array([m.timestamp for m in blf])
    assert np.all(np.diff(t) >= 0), "BLF time line goes backwards"
    assert sorted(_key(m) for m in blf) == sorted(_key(m) for m in msgs)
    assert {m.channel for m in blf} == {1}  # the same channel for sent and received
    sent = [m for m in blf if not m.is_rx]
    assert len(sent) == N_CYCLES + N_CYCLES // 10 + 1
    assert {m.arbitration_id for m in sent} == {0x080, 0x77F, 0x001}
    # the heartbeat read late goes before the SYNC; equal timestamps keep their order
    assert [m.arbitration_id for m in blf[:2]] == [0x701, 0x080]
    ids = [m.arbitration_id for m in blf]
    assert ids.index(0x301) + 1 == ids.index(0x300)


def test_blf_plays_through_as_recorded(tmp_path):
    msgs = _handover(0)
    trail = AuditTrail.create(tmp_path, "play", trace_flush_s=0.05)
    for m in msgs:
        trail.frame(m)
    trail.close()
    path = trail.run_dir / "frames.blf"

    # python-can's player, as an operator runs it
    out = subprocess.run(
        [sys.executable, "-m", "can.player", "-i", "virtual", "-c", "p", str(path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr

    # and in-process, to see what it sends: every frame, in time order, at the recorded pace
    span = max(m.timestamp for m in msgs) - min(m.timestamp for m in msgs)
    with (
        can.Bus(interface="virtual", channel="play", receive_own_messages=False) as tx,
        can.Bus(interface="virtual", channel="play") as rx,
    ):
        t_start = time.monotonic()
        with can.LogReader(path) as reader:
            for m in can.MessageSync(reader, timestamps=True, gap=0.0):
                tx.send(m)
        took = time.monotonic() - t_start
        got = []
        while (m := rx.recv(0.2)) is not None:
            got.append(m)
    assert len(got) == len(msgs)
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in sorted(msgs, key=lambda m: m.timestamp)
    ]
    assert took >= 0.8 * span, (took, span)
