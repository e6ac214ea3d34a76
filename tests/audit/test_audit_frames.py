import can
import numpy as np

from rtdaemon.audit import AuditTrail, blf_status, read_frames, records_to_messages, recover_blf

T0 = 1.7e9  # BLF stores a SYSTEMTIME start; python-can maps early epochs to zero


def _msgs():
    out = [
        can.Message(
            timestamp=T0 + k * 1e-3,
            arbitration_id=0x100 + k % 7,
            is_extended_id=False,
            data=bytes([k % 256, 1, 2, 3, 4, 5, 6, 7]),
            is_rx=k % 2 == 0,
            channel=0,
        )
        for k in range(500)
    ]
    out.append(
        can.Message(
            timestamp=T0 + 0.6,
            arbitration_id=0x080,
            is_error_frame=True,
            is_extended_id=True,
            dlc=8,
            data=bytes(8),
            channel=0,
        )
    )
    out.append(
        can.Message(
            timestamp=T0 + 0.7,
            arbitration_id=0x001,
            is_extended_id=False,
            data=b"\x01",
            is_rx=False,
            channel=0,
        )
    )  # STOP sent
    return out


def _same(a: can.Message, b: can.Message) -> None:
    assert a.arbitration_id == b.arbitration_id and bytes(a.data) == bytes(b.data)
    assert a.is_error_frame == b.is_error_frame and a.is_rx == b.is_rx
    assert abs(a.timestamp - b.timestamp) < 1e-5


def test_frames_bin_and_blf_round_trip(tmp_path):
    trail = AuditTrail.create(tmp_path, "fr", trace_flush_s=0.05)
    msgs = _msgs()
    for m in msgs:
        trail.frame(m)
    trail.close()
    rec = read_frames(trail.run_dir)
    assert len(rec) == len(msgs)
    for a, b in zip(msgs, records_to_messages(rec), strict=True):
        _same(a, b)
    assert blf_status(trail.run_dir / "frames.blf")["finished"]
    blf = list(can.BLFReader(trail.run_dir / "frames.blf"))
    assert len(blf) == len(msgs)
    assert sum(m.is_error_frame for m in blf) == 1
    for a, b in zip(msgs, blf, strict=True):
        _same(a, b)
    assert len(list(can.LogReader(trail.run_dir / "frames.blf"))) == len(msgs)


def test_unfinished_blf_is_detected_and_recovered(tmp_path):
    trail = AuditTrail.create(tmp_path, "fr", trace_flush_s=0.05)
    for m in _msgs():
        trail.frame(m)
    trail.close()
    # What a SIGKILL leaves of frames.blf: BLFWriter never stopped, so the header is the
    # placeholder and only full containers (none here) reached the file.
    path = trail.run_dir / "frames.blf"
    path.unlink()
    w = can.BLFWriter(path)
    for m in _msgs():
        w.on_message_received(m)
    w.file.flush()
    assert not blf_status(path)["finished"]
    assert list(can.BLFReader(path)) == []  # the buffered frames are gone
    out = recover_blf(trail.run_dir)
    rec = list(can.BLFReader(out))
    assert len(rec) == 502 and sum(m.is_error_frame for m in rec) == 1
    assert np.isclose(rec[0].timestamp, T0, atol=1e-3)
    w.stop()
