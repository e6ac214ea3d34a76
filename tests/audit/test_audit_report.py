"""The report on a synthetic run: percentiles equal numpy's, timeline, PNGs."""

import numpy as np

from rtdaemon.audit import AuditTrail, read_trace, sim_truth_dtype
from rtdaemon.tools.report import build_report, write_report

N = 3000
ONSET, COLLISION = 1500, 1520


def _run(tmp_path, synth):
    # the daemon's clock, as the loop gives it to the trail: events are stamped on the same
    # clock as the cycles (the report's one time base)
    now = [0.0]
    trail = AuditTrail.create(tmp_path, "rep", trace_flush_s=0.05, clock=lambda: now[0])
    tr = trail.open_trace(synth.JOINTS, synth.THRESHOLDS_NM, 1e-3)
    sim = trail.open_stream("sim_truth", sim_truth_dtype(7, 2), period_s=1e-3)
    trail.event("start", config_hash="abc", config_path="dcra7.yaml", rt={"sched_fifo": 80})
    trail.event("arm", cycle=10)
    rng = np.random.default_rng(3)
    for k in range(N):
        now[0] = k * 1e-3
        rec = tr.next_record()
        synth.fill(rec, k, rng=rng)
        if k == COLLISION:
            rec.t_stop_sent_s[0] = rec.t_compute_done_s[0] + 5e-6
        tr.commit()
        s = sim.next_record()
        s.cycle[0] = k
        s.t_s[0] = k * 1e-3
        s.contact_active[:] = [ONSET <= k < 2000, 0]
        s.contact_force_n[:] = [40.0 * (ONSET <= k < 2000), 0.0]
        sim.commit()
        if k == COLLISION:
            trail.event(
                "collision",
                cycle=k,
                joints=[3],
                link=3,
                residual_nm=rec.residual_nm,
                thresholds_nm=synth.THRESHOLDS_NM,
            )
            trail.event("stop_sent", cycle=k)
    now[0] = N * 1e-3
    trail.event("shutdown", cycles=N)
    trail.close()
    return trail.run_dir


def test_percentiles_timeline_and_plots(tmp_path, synth):
    run_dir = _run(tmp_path, synth)
    rep = build_report(run_dir)
    trace, _ = read_trace(run_dir)
    stages = {s.key: s for s in rep.latencies}
    d = (trace["t_last_frame_s"] - trace["t_sync_s"]) * 1e6
    want = np.percentile(d, [50, 99, 99.9])
    s = stages["sync_to_last_frame"]
    assert np.allclose([s.p50_us, s.p99_us, s.p999_us, s.max_us], [*want, d.max()])
    lat = trace["lateness_s"] * 1e6
    assert np.isclose(stages["wakeup_lateness"].p99_us, np.percentile(lat, 99))
    assert stages["compute_to_stop"].n == 1 and np.isclose(stages["compute_to_stop"].max_us, 5)
    kinds = [e.kind for e in rep.timeline]
    assert kinds == [
        "start",
        "arm",
        "contact onset (sim)",
        "collision",
        "stop_sent",
        "shutdown",
        "audit_closed",
    ]
    onset = rep.timeline[2]
    assert onset.cycle == ONSET and np.isclose(onset.t_rel_s, ONSET * 1e-3)
    assert rep.detection["onset_to_collision_cycles"] == COLLISION - ONSET
    assert np.isclose(rep.detection["onset_to_collision_ms"], 20.0)
    assert not rep.notes, rep.notes

    text = write_report(run_dir)
    assert (run_dir / "report.md").read_text() == text
    for png in ("residuals.png", "contact_force.png"):
        assert (run_dir / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"{want[1]:.1f}" in text


def test_report_says_what_is_missing(tmp_path, synth):
    run_dir = _run(tmp_path, synth)
    for name in ("sim_truth.bin", "sim_truth.dtype.json"):
        (run_dir / name).unlink()
    lines = (run_dir / "events.jsonl").read_text().splitlines()
    (run_dir / "events.jsonl").write_text("\n".join(lines[:-2]) + "\n" + lines[-2][:20])
    with open(run_dir / "trace.bin", "r+b") as f:
        f.truncate(f.seek(0, 2) - 7)
    rep = build_report(run_dir)
    joined = " ".join(rep.notes)
    assert "no `shutdown` event" in joined and "unreadable line" in joined
    assert "torn last record" in joined
    assert rep.n_cycles == N - 1
    text = write_report(run_dir)
    assert "contact_force.png" not in text and (run_dir / "residuals.png").exists()


def test_report_on_empty_or_absent_dir(tmp_path):
    assert "not a directory" in build_report(tmp_path / "nope").notes[0]
    text = write_report(tmp_path)
    assert "events.jsonl is missing" in text and "no trace records" in text
