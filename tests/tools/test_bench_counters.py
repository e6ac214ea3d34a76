"""`bench realtime` reports the run's own counters (its shutdown event, what `rtdaemon status`
shows), never a second definition under the same name."""

from __future__ import annotations

from rtdaemon.audit import read_events
from rtdaemon.config import SHIPPED_CONFIG_DIR, load_config
from rtdaemon.tools.bench import realtime_run


def test_realtime_counters_are_the_shutdown_events(tmp_path):
    # 10 kHz on a shared VM: periods are skipped and cycles overrun, so the counts are not 0
    r = realtime_run(
        load_config(SHIPPED_CONFIG_DIR / "dcra7.yaml"), 0.0001, 0.3, audit_dir=tmp_path
    )
    events, _ = read_events(r["run_dir"])
    shutdown = next(e for e in events if e["event"] == "shutdown")
    assert r["deadline_misses"] == shutdown["deadline_misses"] > 0
    assert r["cycles_skipped"] == shutdown["skipped_cycles"]
    assert r["overruns"] == shutdown["overruns"]
    assert r["cycles_run"] == shutdown["cycles"]
    # a skipped period is a deadline miss: the count holds them all
    assert r["deadline_misses"] >= r["cycles_skipped"]
    # the trace's own figure has its own name
    assert r["trace_rows"] <= r["cycles_run"] and "decided_after_next_start" in r
