"""The flight recorder: the last N cycles of trace records and raw frames, dumped on a fault.

The trace on disk already holds every cycle; a dump exists so the seconds before a trip are
in one self-contained file even if the trace was lost, rotated or is hours long.

The records need no memory of their own: the trace's ring always holds the last
``flight_recorder_cycles`` committed rows (see :mod:`.records`). Frames are kept as references
in a bounded deque, ``frames_per_cycle`` per cycle (the loop already owns the Messages).

:meth:`FlightRecorder.dump` runs in the loop thread: an O(N) copy of the rows and of the frame
references, appended to a queue; the writer converts and writes
``flight_<cycle>_<reason>.npz`` (to a temporary name, then renamed, so a crash never leaves a
half-written dump under the final name).
"""

from __future__ import annotations

import collections
import json
import os
import re
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from .framelog import messages_to_records
from .records import RecordStream


class FlightRecorder:
    """Ring of recent frames plus the dump queue; rows come from the trace stream's ring."""

    def __init__(
        self, run_dir: Path, cycles: int, frames_per_cycle: int, frame_dtype: np.dtype
    ) -> None:
        self.run_dir = run_dir
        self.cycles = int(cycles)
        self.frame_dtype = frame_dtype
        self.frames: collections.deque[can.Message] = collections.deque(
            maxlen=self.cycles * frames_per_cycle
        )
        self.trace: RecordStream | None = None
        self._pending: collections.deque[tuple[Any, ...]] = collections.deque()
        self.dumps_written = 0
        self.dumps_failed = 0  # dropped because they could not be converted (not the disk)

    def dump(self, reason: str, cycle: int) -> None:
        """Loop thread: snapshot the last N cycles for the writer. No disk I/O, O(N)."""
        records = self.trace.last_rows(self.cycles) if self.trace is not None else None
        self._pending.append((reason, cycle, time.monotonic(), records, list(self.frames)))

    @property
    def pending(self) -> int:
        """Dumps queued and not yet written."""
        return len(self._pending)

    def write_next(self) -> dict[str, Any] | None:
        """Writer thread: write the oldest queued dump; its event fields, or None if none.

        A dump the disk refuses (``OSError``) leaves no file behind and stays queued, first,
        for the next call; the error is raised.
        """
        try:
            item = self._pending[0]
        except IndexError:
            return None
        try:
            info = self._write_one(*item)
        except OSError:
            raise  # the disk: keep the dump for the next try
        except Exception:
            self._pending.popleft()  # the dump itself is bad: retrying cannot help
            self.dumps_failed += 1
            raise
        self._pending.popleft()
        return info

    def write_pending(self) -> list[dict[str, Any]]:
        """Writer thread: write every queued dump; returns event fields for each file written."""
        written = []
        while (info := self.write_next()) is not None:
            written.append(info)
        return written

    def _write_one(
        self,
        reason: str,
        cycle: int,
        t_mono: float,
        records: Any,
        frames: list[can.Message] | np.ndarray,
    ) -> dict[str, Any]:
        safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(reason))[:64] or "unknown"
        path = self.run_dir / f"flight_{int(cycle)}_{safe}.npz"
        # frame records already (the writer process takes them from the shared frame ring)
        fr = (
            frames
            if isinstance(frames, np.ndarray)
            else messages_to_records(frames, self.frame_dtype)
        )
        meta = {
            "reason": str(reason),
            "cycle": int(cycle),
            "t_mono_s": t_mono,
            "n_records": 0 if records is None else len(records),
            "n_frames": len(fr),
        }
        tmp = path.with_suffix(".tmp")
        try:
            with open(tmp, "wb") as f:
                np.savez(
                    f,
                    records=records if records is not None else np.zeros(0),
                    frame_t_s=fr["t_s"],
                    frame_id=fr["arbitration_id"],
                    frame_dlc=fr["dlc"],
                    frame_data=fr["data"],
                    frame_flags=fr["flags"],
                    frame_channel=fr["channel"],
                    meta=np.array(json.dumps(meta)),
                )
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        self.dumps_written += 1
        return {"file": path.name, **meta}


def read_flight(path: str | Path) -> dict[str, Any]:
    """A flight dump as a dict of arrays, plus its ``meta`` dict."""
    with np.load(path, allow_pickle=False) as z:
        out: dict[str, Any] = {k: z[k] for k in z.files if k != "meta"}
        out["meta"] = json.loads(str(z["meta"]))
    return out
