"""Hot-path cost of the trace: next_record() + fill of every field + commit(), 7 joints.

Run: python benchmarks/bench_audit.py [n_cycles]. The writer thread runs alongside, as in the
daemon, draining to a temporary directory; the loop here runs at full speed, not paced.
"""

import sys
import tempfile
import time

import numpy as np

from rtdaemon.audit import AuditTrail


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 100_000
    r = np.random.default_rng(0).random(7)
    with tempfile.TemporaryDirectory() as d:
        trail = AuditTrail.create(d, "bench", flight_recorder_cycles=2000)
        tr = trail.open_trace([f"j{i + 1}" for i in range(7)], [15.0] * 7, 1e-3)
        pc = time.perf_counter
        dt = np.empty(n)
        for k in range(n):
            t0 = pc()
            rec = tr.next_record()
            rec.cycle[0] = k
            rec.t_sync_s[0] = t0
            rec.t_last_frame_s[0] = t0
            rec.t_compute_done_s[0] = t0
            rec.lateness_s[0] = 1e-6
            rec.frames_ok[0] = 8
            rec.frames_bad[0] = 0
            rec.state[0] = 2
            rec.fault_code[0] = 0
            rec.residual_nm[:] = r
            rec.shadow_residual_nm[:] = r
            rec.torque_nm[:] = r
            rec.q_rad[:] = r
            rec.qd_rad_s[:] = r
            tr.commit()
            dt[k] = pc() - t0
        empty = np.empty(10_000)
        for k in range(len(empty)):
            t0 = pc()
            empty[k] = pc() - t0
        trail.close()
        stats = trail.stats()["streams"]["trace"]
    us = dt[n // 10 :] * 1e6
    print(f"trace record, 7 joints, {len(us)} cycles (after {n // 10} warm-up):")
    print(
        f"  median {np.median(us):.2f} us   p99 {np.percentile(us, 99):.2f} us   "
        f"p99.9 {np.percentile(us, 99.9):.2f} us   max {us.max():.1f} us"
    )
    print(f"  timer overhead median {np.median(empty) * 1e6:.2f} us (included above)")
    print(f"  rows written {stats['written']}, dropped {stats['dropped_rows']}")


if __name__ == "__main__":
    main()
