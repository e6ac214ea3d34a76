"""rtdaemon report as an assessor reads it, on synthetic runs written the way the loop writes
them (events stamped on the daemon's clock, a trace, simulator ground truth, the bus log): the
summary first and complete, every trip in full with the STOP frame's bus time, the timeline in
one time base and in time order, nothing cut short, every trip kind marked on the plots (the
data behind them, not pixels), contact and observer names, the HTML self-contained, and the
CLI's refusals of what is not a run directory."""

from __future__ import annotations

import base64
import os
import re
import time
from pathlib import Path

import can
import numpy as np
import pytest

from drivers import StopReason
from drivers.codec import codec_for_dbc
from rtdaemon.audit import AuditTrail, sim_truth_dtype
from rtdaemon.audit.reader import open_run
from rtdaemon.config import SHIPPED_CONFIG_DIR
from rtdaemon.identity import file_sha256
from rtdaemon.tools import report as rp
from rtdaemon.tools.cli import main
from rtdaemon.tools.output import EXIT_BAD_INPUT, EXIT_OK

JOINTS = [f"j{i + 1}" for i in range(7)]
THRESHOLDS_NM = [15.0, 15.0, 8.0, 8.0, 3.0, 3.0, 3.0]
PERIOD_S = 1e-3
N = 1200
ONSET, TRIP = 700, 706
DBC = SHIPPED_CONFIG_DIR / "dcra7.dbc"
#: residuals at the trip cycle with more digits than a shortened cell would keep
TRIP_RES = [0.123456, -1.5, 9.876543, 2.25, -0.5, 0.75, 0.0625]
T0_S = 500.0  # the daemon clock at the start event: times are said from here


def _start_fields() -> dict:
    return {
        "config_sha256": "c" * 64,
        "config_path": "/etc/rtdaemon/dcra7.yaml",
        "robot": "dcra7",
        "n_joints": 7,
        "period_s": PERIOD_S,
        "clock": "lockstep",
        "granted_rt": {
            "clock": "realtime",
            "sched_fifo": 80,
            "mlockall": True,
            "cpu_affinity": [1],
            "cpus_online": 2,
            "sched_policy": "SCHED_FIFO",
            "sched_priority": 80,
        },
        "audit_writer": {"writer_sched_fifo": 70},
        "observer": "MESO",
        "shadow_observer": "GM",
        "thresholds_nm": THRESHOLDS_NM,
        "software": {
            "rtdaemon_version": "9.8.7",
            "git_commit": "f" * 40,
            "config": {"path": "/etc/rtdaemon/dcra7.yaml", "sha256": "c" * 64},
            "urdf": {"path": "/etc/rtdaemon/dcra7.urdf", "sha256": "d" * 64},
            "frame_set": {"path": str(DBC), "sha256": file_sha256(DBC)},
        },
    }


def _run(
    parent: Path,
    *,
    fault: str | None = None,
    name: str = "rep",
    segment_max_bytes: int | None = None,
) -> Path:
    """1200 cycles; a contact on the forearm from ONSET; at TRIP a collision on joint 3 (or,
    with ``fault``, a fault of that code and no crossing); STOP sent the same cycle; the
    simulator's episode summary emitted at the end with the onset's cycle (as sim_bus does)."""
    now = [T0_S]
    seg = {} if segment_max_bytes is None else {"segment_max_bytes": segment_max_bytes}
    trail = AuditTrail.create(parent, name, trace_flush_s=0.05, clock=lambda: now[0], **seg)
    tr = trail.open_trace(
        JOINTS,
        THRESHOLDS_NM,
        PERIOD_S,
        extra_fields=(("t_cycle_s", "<f8"),),
        meta={"observer": "MESO", "shadow_observer": "GM"},
    )
    sim = trail.open_stream(
        "sim_truth",
        sim_truth_dtype(7, 2),
        period_s=PERIOD_S,
        meta={"contact_names": ["forearm", "elbow"]},
    )
    codec = codec_for_dbc(DBC)
    trail.event("start", **_start_fields())
    for k in range(N):
        now[0] = T0_S + k * PERIOD_S
        rec = tr.next_record()
        rec.cycle[0] = k
        rec.t_cycle_s[0] = now[0]
        rec.t_sync_s[0] = now[0]
        rec.t_last_frame_s[0] = now[0] + 1e-4
        rec.t_compute_done_s[0] = now[0] + 1.5e-4
        rec.state[0] = 1 if k < TRIP else 2
        rec.residual_nm[:] = 0.1 * np.sin(k / 30.0 + np.arange(7))
        rec.collision_threshold_nm[:] = THRESHOLDS_NM
        rec.shadow_residual_nm[:] = 0.5 * rec.residual_nm
        if k == TRIP:
            rec.residual_nm[:] = TRIP_RES
            rec.t_stop_sent_s[0] = rec.t_compute_done_s[0] + 2e-5
        tr.commit()
        if segment_max_bytes is not None and k % 100 == 0:
            time.sleep(0.06)  # writer ticks in between: rollovers
        s = sim.next_record()
        s.cycle[0] = k
        s.t_s[0] = k * PERIOD_S
        s.contact_active[:] = [ONSET <= k < 900, 0]
        s.contact_force_n[:] = [50.0 * (ONSET <= k < 900), 0.0]
        sim.commit()
        if k == 0:
            trail.event("arm", cycle=0, on_time_cycles=1)
        if k == TRIP:
            if fault is None:
                trail.event(
                    "collision",
                    cycle=k,
                    t_s=now[0],
                    joints=[3],
                    joints_active=[3],
                    link=3,
                    link_note="contact on link 3, or on a later link with the "
                    "force through the axes of joints 4..7",
                    residual_nm=TRIP_RES,
                    threshold_nm=THRESHOLDS_NM,
                    shadow_residual_nm=[0.5 * x for x in TRIP_RES],
                )
                reason, mask = "COLLISION", 0b100
            else:
                trail.event(
                    "fault",
                    cycle=k,
                    t_s=now[0],
                    code=fault,
                    reason_code=int(StopReason.DEADLINE_MISS),
                    misses=6,
                    window_cycles=1000,
                )
                reason, mask = "DEADLINE_MISS", 0
            trail.event(
                "stop_sent",
                cycle=k,
                t_s=now[0],
                reason=reason,
                joint_mask=mask,
                trip_cycle=k,
                lag_cycles=0,
            )
            stop = codec.encode_stop(int(StopReason[reason]), mask, k, 3)
            trail.frame(
                can.Message(
                    timestamp=1.8e9 + k * 1e-3,
                    arbitration_id=codec.stop_id,
                    data=stop,
                    is_extended_id=False,
                    is_rx=False,
                    check=False,
                )
            )
    # the simulator's summary of the episode comes last, with the onset's cycle
    trail.event("contact", cycle=ONSET, episode=0, contact="forearm", peak_force_n=50.0)
    now[0] = T0_S + N * PERIOD_S
    trail.event("shutdown", cycles=N, state="STOPPED", latched=True, fault_onsets={})
    trail.close()
    return trail.run_dir


@pytest.fixture(scope="module")
def coll_run(tmp_path_factory):
    run_dir = _run(tmp_path_factory.mktemp("coll"))
    text = rp.write_report(run_dir)
    return run_dir, rp.build_report(run_dir), text


def test_summary_first_and_complete(coll_run):
    run_dir, rep, text = coll_run
    summary = text.split("## Summary", 1)[1].split("\n## ", 1)[0]
    assert text.index("## Summary") < text.index("## Trips") < text.index("## Timeline")
    for want in (
        "robot dcra7",
        "MESO decides",
        "GM runs beside it",
        "rtdaemon 9.8.7",
        "f" * 40,
        "c" * 64,
        "d" * 64,
        file_sha256(DBC),
        "scheduler: SCHED_FIFO priority 80",
        "mlockall granted",
        "CPU affinity: [1] of 2 online",
        "audit writer: SCHED_FIFO 70",
        "trip 1: COLLISION, joints [3], link 3 at cycle 706",
        "audit completeness: complete",
        "faults: none",
        f"{N} cycles traced",
        "clock realtime",
    ):
        assert want in summary, want


def test_trip_in_full(coll_run):
    run_dir, rep, text = coll_run
    assert len(rep.trips) == 1
    trip = rep.trips[0]
    assert (trip.kind, trip.cycle, trip.onset_cycle, trip.stop_cycle) == (
        "COLLISION",
        TRIP,
        ONSET,
        TRIP,
    )
    assert trip.onset_contact == "forearm"
    section = text.split("### Trip 1:", 1)[1].split("\n## ", 1)[0]
    assert "onset -> detection | 6 cycles = 6.000 ms" in section
    assert "detection -> STOP sent | 0 cycles = 0.000 ms" in section
    assert (
        "link | 3: contact on link 3, or on a later link with the force through the axes "
        "of joints 4..7" in section
    )
    # every joint's residual and threshold at the trip cycle, not only the tripping one
    for j, (r, t) in enumerate(zip(TRIP_RES, THRESHOLDS_NM, strict=True)):
        assert f"| j{j + 1} | {r:+.4f} | {0.5 * r:+.4f} | {t:.4f} |" in section, j
    # the STOP frame as it went on the bus
    sf = trip.stop_frame
    assert sf is not None and sf["t_s"] == pytest.approx(1.8e9 + TRIP * 1e-3)
    assert sf["reason"] == "COLLISION" and sf["joint_mask"] == 0b100
    assert f"t = {1.8e9 + TRIP * 1e-3:.6f} s" in section and "id 0x010" in section
    assert f"![trip 1 zoomed](trip_1_cycle_{TRIP}.png)" in section
    assert (run_dir / f"trip_1_cycle_{TRIP}.png").exists()


def test_trip_plot_marks_onset_detection_and_stop(coll_run):
    run_dir, rep, _ = coll_run
    trip = rep.trips[0]
    lo, hi, marks = rp.trip_window(rep, trip)
    kinds = {m.kind: m for m in marks}
    assert set(kinds) == {"onset", "trip", "stop"}
    assert kinds["onset"].t_rel_s == pytest.approx(ONSET * PERIOD_S)
    assert kinds["trip"].t_rel_s == pytest.approx(TRIP * PERIOD_S)
    # zoomed: onset and detection 6 ms apart are far apart on a window of ~0.1 s
    assert lo < ONSET * PERIOD_S and hi > TRIP * PERIOD_S and hi - lo < 0.2
    assert "onset forearm" in kinds["onset"].label
    written = rp.build_report(run_dir)
    rp.plot_trip(written, written.trips[0], run_dir / "again.png")
    assert [m.kind for m in written.plot_marks["again.png"]] == ["onset", "trip", "stop"]


def test_timeline_one_base_in_order_never_cut(coll_run):
    run_dir, rep, text = coll_run
    times = [e.t_rel_s for e in rep.timeline]
    assert all(t is not None for t in times)
    assert times == sorted(times)
    kinds = [e.kind for e in rep.timeline]
    # the simulator's summary (emitted last) sits at its onset's cycle, after the onset itself
    assert (
        kinds.index("contact onset (sim)")
        < kinds.index("contact")
        < kinds.index("collision")
        < kinds.index("shutdown")
    )
    start = rep.timeline[0]
    assert start.kind == "start" and start.t_rel_s == 0.0
    coll = next(e for e in rep.timeline if e.kind == "collision")
    assert coll.t_rel_s == pytest.approx(TRIP * PERIOD_S)
    assert "t_s=0.706000 (from start)" in coll.detail  # not the raw clock's 500.706
    shut = next(e for e in rep.timeline if e.kind == "shutdown")
    assert shut.t_rel_s == pytest.approx(N * PERIOD_S)
    assert "…" not in text and "..." not in text
    assert "0.123456" in coll.detail and "9.87654" in coll.detail
    onset = next(e for e in rep.timeline if e.kind == "contact onset (sim)")
    assert onset.detail.startswith("forearm") and "contact 0" not in text


def test_overview_plot_names_observers_and_contacts(coll_run):
    run_dir, rep, _ = coll_run
    written = rp.build_report(run_dir)
    rp.plot_residuals(written, run_dir / "r.png")
    marks = written.plot_marks["r.png"]
    assert [m.label for m in marks if m.kind == "trip"] == ["trip: COLLISION"]
    assert any(m.kind == "onset" and m.label == "onset forearm" for m in marks)
    span = next(m for m in marks if m.kind == "stopped_span")
    assert span.t_rel_s == pytest.approx(TRIP * PERIOD_S)
    assert (written.primary_name, written.shadow_name) == ("MESO", "GM")
    assert written.contact_name(0) == "forearm" and written.contact_name(1) == "elbow"


def test_non_collision_trip_marked(tmp_path):
    run_dir = _run(tmp_path, fault="DEADLINE_MISS")
    text = rp.write_report(run_dir)
    rep = rp.build_report(run_dir)
    assert [t.kind for t in rep.trips] == ["DEADLINE_MISS"]
    assert rep.trips[0].stop_reason == "DEADLINE_MISS"
    assert rep.trips[0].stop_frame["reason"] == "DEADLINE_MISS"
    rp.plot_residuals(rep, run_dir / "r.png")
    marks = rep.plot_marks["r.png"]
    assert any(
        m.kind == "trip"
        and m.label == "trip: DEADLINE_MISS"
        and m.t_rel_s == pytest.approx(TRIP * PERIOD_S)
        for m in marks
    )
    assert any(m.kind == "stopped_span" for m in marks)
    assert "### Trip 1: DEADLINE_MISS at cycle 706" in text
    assert "faults: DEADLINE_MISS x1 (first cycle 706)" in text
    # the values at the trip come from the trace row when the event has none
    assert rep.trips[0].values_from == "the trace row of the trip cycle"
    assert rep.trips[0].joints[2][1] == pytest.approx(TRIP_RES[2], rel=1e-6)


def test_html_self_contained(coll_run):
    run_dir, rep, _ = coll_run
    page = (run_dir / "report.html").read_text()
    imgs = re.findall(r'<img [^>]*src="([^"]+)"', page)
    assert len(imgs) == 3  # the trip, the residuals, the contact force
    for src in imgs:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert "<h2>Summary</h2>" in page and "<table>" in page
    assert 'src="http' not in page and "<link" not in page


def test_cli_refuses_what_is_not_a_run(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["report", str(empty)]) == EXIT_BAD_INPUT
    assert "empty directory, not a run directory" in capsys.readouterr().err
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("x")
    assert main(["report", str(other)]) == EXIT_BAD_INPUT
    assert "not a run directory" in capsys.readouterr().err
    assert main(["report", str(tmp_path / "absent")]) == EXIT_BAD_INPUT
    assert "not a directory" in capsys.readouterr().err

    runs = tmp_path / "runs"
    first = _run(runs, name="a")
    second = _run(runs, name="b")
    assert main(["report", str(runs)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert first.name in err and second.name in err and "--latest" in err
    assert not (runs / "report.md").exists()
    assert main(["report", "--latest", "--quiet", str(runs)]) == EXIT_OK
    out = capsys.readouterr()
    assert out.out == "" and str(second) in out.err
    assert (second / "report.md").exists() and not (first / "report.md").exists()
    assert main(["report", str(first)]) == EXIT_OK
    assert capsys.readouterr().out.startswith(f"# rtdaemon run report: {first.name}")


def test_realtime_clock_records_the_cpu_affinity_granted():
    from rtdaemon.cycle.clock import RealtimeClock

    clock = RealtimeClock(1e-3, rt_priority=0, lock_memory=False)
    clock.start()
    clock.close()
    assert clock.granted["cpu_affinity"] == sorted(os.sched_getaffinity(0))
    # read back, whatever the process runs at (an earlier test may have left it SCHED_FIFO)
    policy = os.sched_getscheduler(0)
    assert clock.granted["sched_policy"] == next(
        n
        for n in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
        if getattr(os, n, None) == policy
    )
    assert clock.granted["sched_priority"] == os.sched_getparam(0).sched_priority
    assert clock.granted["cpus_online"] == os.cpu_count()


def test_segmented_run_reads_whole(tmp_path):
    """A run rolled over into segments: every cycle in the timeline's base, the trip's STOP
    frame found in the segment that holds it, the frame count over every segment."""
    run_dir = _run(tmp_path, segment_max_bytes=20_000)
    reader = open_run(run_dir)
    assert reader.segmented
    rep = rp.build_report(run_dir)
    assert rep.n_cycles == N and rep.first_cycle == 0 and rep.last_cycle == N - 1
    assert rep.n_frames == reader.count("frames") == 1
    trip = rep.trips[0]
    assert trip.stop_frame is not None and trip.stop_frame["cycle_mod_2_16"] == TRIP
    assert trip.onset_cycle == ONSET and not rep.notes, rep.notes
