"""The audit trail: structured events, per-cycle trace, raw bus log, flight recorder.

Nothing here blocks the loop: the loop's calls append to deques or copy one row; one writer
thread owns every file. See :mod:`rtdaemon.audit.trail` for the directory layout and the
SIGKILL loss bound (``audit.trace_flush_s``).
"""

from .events import read_events
from .framelog import (
    blf_status,
    frame_dtype,
    read_frames,
    records_to_messages,
    recover_blf,
)
from .recorder import read_flight
from .records import (
    RecordStream,
    default_record,
    read_meta,
    read_stream,
    read_trace,
    sim_truth_dtype,
    trace_dtype,
)
from .trail import AuditError, AuditTrail

__all__ = [
    "AuditError",
    "AuditTrail",
    "RecordStream",
    "blf_status",
    "default_record",
    "frame_dtype",
    "read_events",
    "read_flight",
    "read_frames",
    "read_meta",
    "read_stream",
    "read_trace",
    "records_to_messages",
    "recover_blf",
    "sim_truth_dtype",
    "trace_dtype",
]
