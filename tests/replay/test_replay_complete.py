"""`rtdaemon replay` trusts no log it has not counted: a cut BLF, a torn or short frames.bin, a
log with fewer cycles than the run's trace exit 4 with what is missing (unless
--accept-incomplete); a replay that decides otherwise than the live run exits 5."""

from __future__ import annotations

import argparse
import json
import shutil
import struct

import can
import pytest
from replay_rig import CODEC, CONFIG_DIR, add_torque

from drivers import StopReason
from rtdaemon.audit.framelog import write_blf
from rtdaemon.config import load_config
from rtdaemon.tools.logcheck import blf_objects
from rtdaemon.tools.output import EXIT_DIFFERS, EXIT_INCOMPLETE, EXIT_OK
from rtdaemon.tools.replay import cmd_replay, read_log, replay_log

CFG_PATH = CONFIG_DIR / "dcra7.yaml"


def _args(log, accept=False, json_path=None):
    return argparse.Namespace(
        log=str(log), config=str(CFG_PATH), json=json_path, accept_incomplete=accept
    )


@pytest.fixture
def tripped(record):
    """A 300-cycle run whose collision trips late, at cycle 250: the half that a cut log
    loses holds the trip."""
    rec = record(300, tamper=add_torque(3, 250, -20.0))
    assert rec.trips[0][0] == 250
    return rec


def _cut(path, fraction=0.5):
    raw = path.read_bytes()
    path.write_bytes(raw[: int(len(raw) * fraction)])


def test_half_a_blf_is_not_replayed_as_no_trip(tripped, tmp_path, capsys):
    # whole, the run and its BLF replay as the live run decided
    assert cmd_replay(_args(tripped.run_dir)) == EXIT_OK
    assert cmd_replay(_args(tripped.run_dir / "frames.blf")) == EXIT_OK
    out = capsys.readouterr().out
    assert "INCOMPLETE" not in out and "same in the replay" in out
    blf = tripped.run_dir / "frames.blf"
    header_objects = blf_objects(blf)["header_objects"]
    _cut(blf)
    out_json = tmp_path / "cut.json"
    assert cmd_replay(_args(blf, json_path=str(out_json))) == EXIT_INCOMPLETE
    err = capsys.readouterr().err
    # the JSON says what is missing, and nothing a reader could take for the run's decisions
    assert set(json.loads(out_json.read_text())) == {"log", "completeness"}
    assert not json.loads(out_json.read_text())["completeness"]["complete"]
    b = blf_objects(blf)
    assert b["objects"] == len(read_log(blf)) < header_objects
    assert f"{header_objects - b['objects']} of the {header_objects} objects" in err
    assert "truncated" in err and "torn container" in err
    # in its run directory the trace says how many cycles are gone
    assert "cycles are missing" in err and "300 trace rows" in err
    # accepted, it replays, and the live run's events show the trip the replay missed
    assert cmd_replay(_args(blf, accept=True)) == EXIT_DIFFERS
    out = capsys.readouterr().out
    assert "no trip" in out and "DIFFERENT" in out and "INCOMPLETE LOG" in out
    # a copy on its own (no run directory) still fails on its own header's counts
    alone = tmp_path / "alone.blf"
    shutil.copy(blf, alone)
    assert cmd_replay(_args(alone)) == EXIT_INCOMPLETE
    assert "objects its header counts are missing" in capsys.readouterr().err


def test_a_blf_whose_writer_never_stopped_is_incomplete(tripped, tmp_path, capsys):
    blf = tmp_path / "crashed.blf"
    raw = bytearray((tripped.run_dir / "frames.blf").read_bytes())
    # the placeholder header BLFWriter writes first: file size 144... and zero objects
    fields = list(struct.unpack_from("<4sLBBBBBBBBQQLL8H8H", raw))
    fields[10], fields[12] = 144, 0
    struct.pack_into("<4sLBBBBBBBBQQLL8H8H", raw, 0, *fields)
    blf.write_bytes(bytes(raw))
    assert cmd_replay(_args(blf)) == EXIT_INCOMPLETE
    assert "never closed" in capsys.readouterr().err


def test_a_blf_with_non_frame_objects_is_complete(tmp_path):
    """Every object counts against the header, not only CAN frames (a text event here)."""
    path = tmp_path / "with_text.blf"
    with can.BLFWriter(path) as w:
        w.on_message_received(can.Message(arbitration_id=1, data=b"\x01"))
        w.log_event("operator note", timestamp=1.0)
        w.on_message_received(can.Message(arbitration_id=2, data=b"\x02"))
    b = blf_objects(path)
    assert b["header_objects"] == b["objects"] == 3 and b["finished"]


def test_a_torn_or_short_frames_bin_is_incomplete(tripped, capsys):
    frames = tripped.run_dir / "frames.bin"
    whole = frames.read_bytes()
    frames.write_bytes(whole + b"\x00" * 5)
    assert cmd_replay(_args(tripped.run_dir)) == EXIT_INCOMPLETE
    assert "frames.bin: a torn last record (5 of" in capsys.readouterr().err
    n = len(read_log(tripped.run_dir))
    itemsize = len(whole) // n
    frames.write_bytes(whole[: itemsize * (n - 100)])
    assert cmd_replay(_args(tripped.run_dir)) == EXIT_INCOMPLETE
    err = capsys.readouterr().err
    assert f"frames.bin: 100 of the {n} frames the live run wrote (audit_closed)" in err
    result = replay_log(tripped.run_dir, load_config(CFG_PATH))
    assert not result["completeness"]["complete"]
    assert result["completeness"]["facts"]["frames_bin"]["records"] == n - 100


def test_a_replay_that_decides_otherwise_exits_5(tripped, tmp_path, capsys):
    """The recorded STOP says E2E_FAULT; the replay trips on the collision: exit 5, both
    named. The log is whole, so only the decision differs."""
    msgs = read_log(tripped.run_dir)
    for m in msgs:
        if m.arbitration_id == CODEC.stop_id:
            d = CODEC.decode(m.arbitration_id, m.data)
            _, mask, field = (int(v) for v in d.values[:3])  # [3]: the reaction byte
            m.data = bytearray(
                CODEC.encode_stop(int(StopReason.E2E_FAULT), mask, field, d.alive_counter)
            )
    log = tmp_path / "edited.blf"
    write_blf(msgs, log)
    assert cmd_replay(_args(log)) == EXIT_DIFFERS
    out = capsys.readouterr().out
    assert "DIFFERENT" in out and "E2E_FAULT" in out and "first STOP frame" in out


def test_a_segmented_run_is_whole_and_a_torn_segment_is_not(record, capsys):
    """Every segment's frames.bin counts: the top level holds only the newest segment, which
    alone was called 'frames missing' and not replayed (exit 4) for a whole segmented run."""
    import dataclasses

    from rtdaemon.audit.reader import open_run
    from rtdaemon.config import replace

    base = load_config(CFG_PATH)
    cfg = replace(base, audit=dataclasses.replace(base.audit, segment_max_bytes=1 << 16))
    rec = record(300, tamper=add_torque(3, 250, -20.0), cfg=cfg, pause_every_cycles=50)
    run = open_run(rec.run_dir)
    assert run.segmented, "the run did not roll over: the test needs smaller segments"
    assert cmd_replay(_args(rec.run_dir)) == EXIT_OK
    assert "same in the replay" in capsys.readouterr().out
    closed = next(s for s in run.segments if s.name != ".")
    frames = closed.path / "frames.bin"
    frames.write_bytes(frames.read_bytes()[:-3])
    assert cmd_replay(_args(rec.run_dir)) == EXIT_INCOMPLETE
    err = capsys.readouterr().err
    assert f"{closed.name}/frames.bin: a torn last record" in err
