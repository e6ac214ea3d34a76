"""LogReplayBus: how a log is cut into cycles and released one cycle per SYNC sent; and the
`rtdaemon replay` entry function's exit codes."""

from __future__ import annotations

import argparse
import json

import can
import pytest
from replay_rig import CODEC, CONFIG_DIR, add_torque, error_frame

from drivers import make_message
from rtdaemon.tools.replay import LogReadError, LogReplayBus, cmd_replay, read_log

SYNC, STOP = CODEC.sync_id, CODEC.stop_id
DAEMON_HB = CODEC.heartbeat_ids[CODEC.daemon_node_id]
ENC1 = CODEC.encoder_ids[0]


def _m(can_id, data=b"", *, rx=True):
    msg = make_message(can_id, data, fd=True)
    msg.is_rx = rx
    return msg


def _sync(k, *, rx=True):
    return _m(SYNC, CODEC.encode_sync(k, k % 15), rx=rx)


def _enc(k):
    return _m(ENC1, CODEC.encode_encoder(0, 0.0, 0.0, 5, k % 15))


def _drain(bus):
    out = []
    while (msg := bus.recv(timeout=0)) is not None:
        out.append(msg)
    return out


def test_cycles_by_id_preamble_and_error_frames():
    early = _enc(99)
    err = error_frame()  # id 0x080 like SYNC: not a cycle boundary
    log = [
        early,
        _sync(0),
        _enc(0),
        err,
        _m(DAEMON_HB, CODEC.encode_heartbeat(127, 5, 0)),
        _sync(1),
        _enc(1),
        _m(STOP, CODEC.encode_stop(1, 1, 1, 0)),
    ]
    bus = LogReplayBus(log)
    assert isinstance(bus, can.BusABC)
    assert bus.direction == "ids" and bus.n_cycles == 2 and bus.sync_fields == [0, 1]
    assert bus.preamble_frames == 1
    assert bus.rx_cycles[0] == [early, log[2], err]  # frames before the first SYNC join cycle 0
    assert [m.arbitration_id for m in bus.tx_cycles[1]] == [SYNC, STOP]
    assert bus.recv(timeout=0) is None  # nothing before the replaying daemon's first SYNC
    bus.send(_sync(0))
    assert _drain(bus) == [early, log[2], err]
    bus.send(_m(STOP, CODEC.encode_stop(1, 1, 0, 0)))  # not a SYNC: releases nothing
    assert _drain(bus) == []
    bus.send(_sync(1))
    assert _drain(bus) == [log[6]]
    assert bus.exhausted
    bus.send(_sync(2))
    assert _drain(bus) == [] and bus.syncs_beyond_log == 1
    assert [k for k, _ in bus.sent_of_kind(SYNC)] == [0, 1, 2]
    assert [k for k, _ in bus.sent_of_kind(STOP)] == [0]
    bus.shutdown()


def test_direction_flags_keep_a_foreign_sync_as_received():
    # with direction in the log, another node's SYNC is received data (the loop counts a
    # foreign master), not a cycle boundary
    foreign = _sync(7)
    log = [_sync(0, rx=False), _enc(0), foreign, _sync(1, rx=False), _enc(1)]
    bus = LogReplayBus(log)
    assert bus.direction == "flags" and bus.n_cycles == 2
    assert bus.rx_cycles[0] == [log[1], foreign]
    ids = LogReplayBus(log, direction="ids")
    assert ids.n_cycles == 3  # without direction it would split the cycle: the documented limit
    bus.shutdown()
    ids.shutdown()
    with pytest.raises(ValueError):
        LogReplayBus(log, direction="sideways")


def test_frames_not_drained_stay_ahead_and_filters_apply():
    log = [_sync(0), _enc(0), _sync(1), _enc(1)]
    bus = LogReplayBus(log, can_filters=[{"can_id": ENC1, "can_mask": 0x7FF}])
    bus.send(_sync(0))
    bus.send(_sync(1))
    assert _drain(bus) == [log[1], log[3]]
    bus.shutdown()


def _args(log, config=CONFIG_DIR / "dcra7.yaml", json_path=None):
    return argparse.Namespace(log=str(log), config=str(config), json=json_path)


def test_cmd_replay_prints_a_summary_and_writes_json(record, tmp_path, capsys):
    rec = record(200, tamper=add_torque(3, 100, -20.0))
    out = tmp_path / "replay.json"
    assert cmd_replay(_args(rec.run_dir, json_path=str(out))) == 0
    text = capsys.readouterr().out
    assert "trip at cycle 100: COLLISION" in text and "same in the replay" in text
    data = json.loads(out.read_text())
    s = data["scenarios"][0]
    assert s["detected_cycle"] == 100 and s["link"] == 4 and s["detection_delay_ms"] is None
    assert set(s) == {
        "name",
        "contact_onset_s",
        "detected_s",
        "detection_delay_ms",
        "detected_cycle",
        "joints",
        "link",
        "stop_sent_s",
        "stop_cycle_lag",
        "peak_force_n",
        "force_duration_ms",
        "truth_link",
        "faults",
    }
    assert data["original_stops"][0]["trip_cycle"] == 100
    assert data["trips"][0]["reason"] == "COLLISION"


@pytest.mark.parametrize("what", ["garbage_blf", "missing", "empty_dir", "no_sync"])
def test_cmd_replay_exit_2_names_the_file(tmp_path, capsys, what):
    if what == "garbage_blf":
        path = tmp_path / "x.blf"
        path.write_bytes(b"LOGG" + bytes(range(256)) * 3)
    elif what == "missing":
        path = tmp_path / "nope.blf"
    elif what == "empty_dir":
        path = tmp_path / "run"
        path.mkdir()
    else:
        path = tmp_path / "no_sync.blf"
        from rtdaemon.audit.framelog import write_blf

        write_blf([_enc(0), _enc(1)], path)
    assert cmd_replay(_args(path)) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and str(path) in err and err.startswith("rtdaemon: replay:")
    if what != "no_sync":  # no_sync is readable, only has nothing to replay
        with pytest.raises(LogReadError):
            read_log(path)
