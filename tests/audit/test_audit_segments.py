"""Segments: rollover by size and by time, a finished BLF per closed segment that holds exactly
that segment's frames, the index, the reader across segments, the config keys."""

import json
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest
import yaml

from rtdaemon.audit import (
    AuditTrail,
    open_run,
    read_events,
    read_frames,
    read_trace,
    recover_blf,
)
from rtdaemon.audit.blf import write_blf_records
from rtdaemon.audit.framelog import (
    BRS,
    ESI,
    EXTENDED,
    FD,
    REMOTE,
    RX,
    frame_dtype,
    records_to_messages,
)
from rtdaemon.audit.records import read_stream
from rtdaemon.config import ConfigError, load_config

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
FRAMES_PER_CYCLE = 4


def _run(trail, synth, cycles, *, trip_at=None, pause_every=500, pause_s=0.06, t0=1.7e9):
    tr = trail.trace
    for k in range(cycles):
        synth.fill(tr.next_record(), k)
        tr.commit()
        for j in range(FRAMES_PER_CYCLE):
            trail.frame(
                can.Message(
                    timestamp=t0 + k * 1e-3 + j * 1e-5,
                    arbitration_id=0x100 + j,
                    data=[k % 256] * 8,
                    is_rx=j != 0,
                )
            )
        if k == trip_at:
            trail.event("collision", cycle=k, link=3)
            trail.dump("collision", k)
        if k % pause_every == pause_every - 1:
            time.sleep(pause_s)  # let the writer tick (and roll over) mid-run


def _closed(run_dir):
    return sorted((run_dir / "segments").iterdir())


@pytest.fixture
def seg_trail(tmp_path, synth):
    t = AuditTrail.create(
        tmp_path, "seg", trace_flush_s=0.05, flight_recorder_cycles=200, segment_max_bytes=150_000
    )
    t.open_trace(synth.JOINTS, synth.THRESHOLDS_NM, 1e-3)
    yield t
    t.close()


def test_rollover_by_size_each_segment_blf_complete(seg_trail, synth):
    n = 6000
    _run(seg_trail, synth, n, trip_at=3000)
    seg_trail.close()
    run = seg_trail.run_dir
    closed = _closed(run)
    assert len(closed) >= 3
    all_frames = []
    for seg in [*closed, run]:
        fr, _ = read_stream(seg, "frames")
        blf = list(can.BLFReader(seg / "frames.blf"))
        assert len(blf) == len(fr), seg
        assert len(fr) or seg == run  # the top level may be empty: the last tick rolled over
        assert [m.arbitration_id for m in blf] == list(
            fr["arbitration_id"][np.argsort(fr["t_s"], kind="stable")]
        )
        all_frames.append(fr)
        trace, _ = read_stream(seg, "trace")
        # the size is checked at every writer tick: a closed segment is over the limit by what
        # one tick wrote (a burst of 500 cycles here is ~160 kB; a loaded box may merge two)
        if seg != run:
            size = (seg / "trace.bin").stat().st_size + (seg / "frames.bin").stat().st_size
            assert 150_000 <= size < 4 * 150_000
    # nothing lost or duplicated across segments; the reader puts them back in order
    joined = np.concatenate(all_frames)
    assert len(joined) == n * FRAMES_PER_CYCLE == len(read_frames(run))
    assert np.array_equal(read_frames(run), joined)
    trace, meta = read_trace(run)
    assert np.array_equal(trace["cycle"], np.arange(n)) and meta["segments"] == len(closed) + 1


def test_index_lists_segments_and_trips(seg_trail, synth):
    _run(seg_trail, synth, 5000, trip_at=2600)
    seg_trail.close()
    run = seg_trail.run_dir
    index = json.loads((run / "index.json").read_text())
    assert index["closed"] is True and index["format"] == "rtdaemon-index/1"
    segs = index["segments"]
    assert [s["dir"] for s in segs] == [f"segments/{p.name}" for p in _closed(run)] + ["."]
    cycle = 0
    for s in segs:
        d = run / s["dir"]
        tr, _ = read_stream(d, "trace")
        fr, _ = read_stream(d, "frames")
        if not len(tr):  # the top level, when the last tick rolled over
            assert s["dir"] == "." and s["cycle_first"] is None and s["frames"] == len(fr)
            continue
        assert (s["cycle_first"], s["cycle_last"]) == (cycle, int(tr["cycle"][-1]))
        cycle = s["cycle_last"] + 1
        assert s["rows"]["trace"] == len(tr) and s["frames"] == len(fr)
        assert s["blf"] is True
        assert (
            s["bytes"]
            == sum(
                p.stat().st_size
                for p in d.iterdir()
                if p.is_file()
                and p.suffix in (".bin", ".blf", ".json")
                and p.name not in ("index.json",)
            )
            or s["dir"] == "."
        )
    assert cycle == 5000
    (trip,) = index["trips"]
    assert trip["cycle"] == 2600 and trip["reason"] == "collision"
    assert trip["dump"] == "flight_2600_collision.npz" and (run / trip["dump"]).is_file()
    holder = next(s for s in segs if s["cycle_first"] <= 2600 <= s["cycle_last"])
    assert trip["segment"] == holder["dir"]
    events, _ = read_events(run)
    rolled = [e for e in events if e["event"] == "audit_segment"]
    assert [e["segment"] for e in rolled] == [s["dir"] for s in segs[:-1]]


def test_rollover_by_time(tmp_path, synth):
    t = AuditTrail.create(tmp_path, "timed", trace_flush_s=0.05, segment_max_s=0.25)
    t.open_trace(synth.JOINTS, synth.THRESHOLDS_NM, 1e-3)
    t0 = time.monotonic()
    k = 0
    while time.monotonic() - t0 < 1.2:
        synth.fill(t.trace.next_record(), k)
        t.trace.commit()
        k += 1
        time.sleep(0.001)
    t.close()
    index = json.loads((t.run_dir / "index.json").read_text())
    closed = index["segments"][:-1]
    assert len(closed) >= 3  # 1.2 s at 0.25 s a segment
    for s in closed:
        assert 0.2 < s["t_end_wall"] - s["t_start_wall"] < 0.25 + 0.2  # one tick of slack
    assert np.array_equal(read_trace(t.run_dir)[0]["cycle"], np.arange(k))


def test_reader_reads_only_the_segments_of_a_cycle_range(seg_trail, synth):
    _run(seg_trail, synth, 6000)
    seg_trail.close()
    r = open_run(seg_trail.run_dir)
    assert r.segmented and r.count("trace") == 6000 and r.count("frames") == 24000
    rows, meta = r.trace((2990, 3010))
    assert list(rows["cycle"]) == list(range(2990, 3011))
    assert meta["segments"] < len(r.segments) / 2
    assert r.trace((99_999, 100_000))[0].size == 0
    # frames of a range: at least every frame of those cycles (t0 + k ms)
    fr = r.frames((2990, 3010))
    ks = np.round((fr["t_s"] - 1.7e9) * 1e3 - 0.4).astype(int)
    assert set(range(2990, 3011)) <= set(ks.tolist()) and len(fr) < 24000
    # one segment at a time, some columns only
    parts = list(r.iter_stream("trace", ["cycle", "t_sync_s"]))
    assert len(parts) == len([s for s in r.segments if s.rows("trace")])
    assert parts[0].dtype.names == ("cycle", "t_sync_s")
    assert np.array_equal(np.concatenate([p["cycle"] for p in parts]), np.arange(6000))
    # the same run read as the old single-file layout would be (no index): same rows
    (seg_trail.run_dir / "index.json").unlink()
    assert np.array_equal(open_run(seg_trail.run_dir).trace()[0]["cycle"], np.arange(6000))


def test_single_segment_run_keeps_the_old_layout(trail, synth):
    _run(trail, synth, 300)
    trail.close()
    assert not (trail.run_dir / "segments").exists()
    assert (trail.run_dir / "trace.bin").is_file() and (trail.run_dir / "frames.blf").is_file()
    (seg,) = json.loads((trail.run_dir / "index.json").read_text())["segments"]
    assert seg["dir"] == "." and seg["frames"] == 1200 and seg["blf"]


@pytest.mark.parametrize("fd_share", [0.0, 0.6, 1.0])
def test_blf_is_python_cans_bytes_and_converts(tmp_path, fd_share):
    rng = np.random.default_rng(1)
    n = 20_000  # several containers
    r = np.zeros(n, frame_dtype(64))
    r["t_s"] = 1.7e9 + np.sort(rng.uniform(0, 5, n))
    r["arbitration_id"] = rng.integers(0, 0x7FF, n)
    fd = rng.random(n) < fd_share
    flags = rng.choice([0, EXTENDED, RX, RX | EXTENDED], n)
    r["flags"] = np.where(
        fd, flags | FD | rng.choice([0, BRS, ESI, BRS | ESI], n), flags | rng.choice([0, REMOTE], n)
    )
    fd_lengths = [0, 1, 7, 8, 12, 16, 20, 24, 32, 48, 64]
    r["dlc"] = np.where(fd, rng.choice(fd_lengths, n), rng.integers(0, 9, n))
    r["channel"] = rng.choice([0, 1, 0xFF], n)
    data = rng.integers(0, 256, (n, 64)).astype(np.uint8)
    data[np.arange(64)[None] >= r["dlc"][:, None]] = 0
    r["data"] = data
    write_blf_records(r, tmp_path / "fast.blf")
    with can.BLFWriter(tmp_path / "ref.blf", compression_level=1) as w:
        for m in records_to_messages(r):
            w.on_message_received(m)
    assert (tmp_path / "fast.blf").read_bytes() == (tmp_path / "ref.blf").read_bytes()
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "can.logconvert",
            str(tmp_path / "fast.blf"),
            str(tmp_path / "fast.asc"),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert len(list(can.ASCReader(tmp_path / "fast.asc"))) == n


def test_config_keys_are_checked(tmp_path):
    data = yaml.safe_load((CONFIG_DIR / "dcra7.yaml").read_text())
    data["robot"]["urdf"] = str(CONFIG_DIR / data["robot"]["urdf"])
    data["bus"]["dbc"] = str(CONFIG_DIR / data["bus"]["dbc"])
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(data))
    cfg = load_config(path)
    assert cfg.audit.segment_max_bytes == 64 << 20 and cfg.audit.segment_max_s == 600.0
    for key, value in (
        ("segment_max_bytes", 10),
        ("segment_max_s", 0.0),
        ("retention_max_age_s", -1.0),
        ("retention_trip_margin_s", "x"),
        ("retention_max_bytes", 1 << 20),
    ):
        bad = {**data, "audit": {**data.get("audit", {}), key: value}}
        path.write_text(yaml.safe_dump(bad))
        with pytest.raises(ConfigError) as info:
            load_config(path)
        assert info.value.key == f"audit.{key}" and str(path) in str(info.value)


KILLED = r"""
import sys, time
import can, numpy as np
from rtdaemon.audit import AuditTrail
trail = AuditTrail.create(sys.argv[1], "killed", trace_flush_s=0.2, segment_max_bytes=100_000)
tr = trail.open_trace([f"j{i}" for i in range(7)], [15.0] * 7, 1e-3)
print(trail.run_dir, flush=True)
t_next = time.monotonic()
k = 0
while True:
    rec = tr.next_record()
    rec.cycle[0] = k
    tr.commit()
    for j in range(4):
        trail.frame(can.Message(timestamp=1.7e9 + k * 1e-3, arbitration_id=0x80 + j,
                                data=[k % 256] * 8))
    k += 1
    t_next += 1e-3
    d = t_next - time.monotonic()
    if d > 0:
        time.sleep(d)
"""


def test_sigkill_leaves_closed_segments_valid_and_the_open_one_readable(tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-c", KILLED, str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    try:
        run_dir = Path(proc.stdout.readline().strip())
        time.sleep(2.5)  # ~0.3 s a segment at 1 kHz
        proc.kill()
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    closed = _closed(run_dir)
    assert len(closed) >= 3
    for i, seg in enumerate(closed):
        fr, meta = read_stream(seg, "frames")
        assert meta["torn_bytes"] == 0 and len(fr)
        if not (seg / "frames.blf").exists():
            # only the newest closed segment may still have been converting at the kill
            assert i == len(closed) - 1 and not any(seg.glob("*.blf"))
            continue
        assert len(list(can.BLFReader(seg / "frames.blf"))) == len(fr)
    # the reader: every cycle once, in order, across the closed segments and the open one
    r = open_run(run_dir)
    trace, _ = r.trace()
    assert len(trace) > 1500 and np.array_equal(trace["cycle"], np.arange(len(trace)))
    # The frames: a gap-free prefix of what was logged (4 a cycle, in order), within the
    # SIGKILL bound of the trace: each stream keeps all but its last trace_flush_s (0.2 s,
    # 200 cycles here), and the writer drains them one after the other, so at a kill between
    # the two writes the frames lag the trace by one drain (2 cycles under CI's load, where
    # the old bound of one cycle failed)
    frames = r.frames()
    n = len(frames)
    assert n >= 4 * (len(trace) - 200), (n, len(trace))
    k = np.arange(n) // 4
    assert np.allclose(frames["t_s"], 1.7e9 + k * 1e-3, rtol=0, atol=1e-6)
    assert np.array_equal(frames["arbitration_id"], 0x80 + np.arange(n) % 4)
    index = json.loads((run_dir / "index.json").read_text())
    assert index["closed"] is False and len(index["segments"]) >= len(closed)
    # what the report runs on such a directory: every closed segment then has its BLF
    recover_blf(run_dir)
    for seg in closed:
        assert len(list(can.BLFReader(seg / "frames.blf"))) == len(read_stream(seg, "frames")[0])
    assert len(list(can.BLFReader(run_dir / "frames.recovered.blf"))) == len(
        read_stream(run_dir, "frames")[0]
    )


def test_rollovers_in_a_paced_run_lose_nothing(tmp_path, synth):
    # 1 kHz with 8 frames a cycle, a segment every ~0.15 s: the rollovers and the BLFs built
    # between ticks must not make the loop's rings or the frame queue overflow.
    t = AuditTrail.create(tmp_path, "paced", trace_flush_s=0.2, segment_max_bytes=100_000)
    tr = t.open_trace(synth.JOINTS, synth.THRESHOLDS_NM, 1e-3)
    t_next = time.monotonic()
    for k in range(1500):
        synth.fill(tr.next_record(), k)
        tr.commit()
        for j in range(8):
            t.frame(can.Message(timestamp=1.7e9 + k * 1e-3, arbitration_id=0x100 + j, data=[j] * 8))
        t_next += 1e-3
        d = t_next - time.monotonic()
        if d > 0:
            time.sleep(d)
    t.close()
    stats = t.stats()
    # rollovers did happen mid-run (~7 segments' worth of bytes; how many the writer thread
    # closes depends on how far it falls behind the loop: 2 under a load of 8, 4+ when quiet)
    assert stats["segments_closed"] >= 2, stats
    assert stats["complete"], stats
    assert open_run(t.run_dir).count("frames") == 12_000


def test_report_reads_every_segment(seg_trail, synth):
    from rtdaemon.tools.report import build_report

    _run(seg_trail, synth, 4000)
    seg_trail.event("shutdown", cycles=4000)
    seg_trail.close()
    assert len(_closed(seg_trail.run_dir)) >= 2
    rep = build_report(seg_trail.run_dir)
    assert rep.n_cycles == 4000 and rep.n_frames == 4000 * FRAMES_PER_CYCLE
