"""The audit trail: structured events, per-cycle trace, raw bus log, flight recorder.

Nothing here blocks the loop: the loop's calls append to deques or copy one row; one writer
thread owns every file (or one writer process, :mod:`rtdaemon.audit.proctrail`). See
:mod:`rtdaemon.audit.trail` for the directory layout and the SIGKILL loss bound
(``audit.trace_flush_s``), :mod:`rtdaemon.audit.segments` for segments, the index and
retention.

``read_trace``, ``read_stream`` and ``read_frames`` here read a whole run, every segment
(:mod:`rtdaemon.audit.reader`; :func:`open_run` reads a cycle range); the functions of the same
name in :mod:`.records` and :mod:`.framelog` read one directory (one segment).
"""

from .events import read_events
from .framelog import (
    blf_status,
    frame_dtype,
    records_to_messages,
    recover_blf,
)
from .proctrail import ProcessAuditTrail  # also makes audit.writer: process available
from .reader import RunReader, open_run
from .reader import read_run_frames as read_frames
from .reader import read_run_stream as read_stream
from .reader import read_run_trace as read_trace
from .recorder import read_flight
from .records import (
    RecordStream,
    default_record,
    read_meta,
    sim_truth_dtype,
    trace_dtype,
)
from .trail import AuditError, AuditTrail

__all__ = [
    "AuditError",
    "AuditTrail",
    "ProcessAuditTrail",
    "RecordStream",
    "RunReader",
    "blf_status",
    "default_record",
    "frame_dtype",
    "open_run",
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
