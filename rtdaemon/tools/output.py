"""What every tool shares with the terminal: exit codes and JSON files.

Exit codes: 0 success (``rtdaemon run``: a clean stop with nothing latched), 1 the command ran
but its check failed (a config that does not fit, a demo whose expectations were not met, a
re-arm the daemon refused), 2 bad input (config, scenario, arguments, an unusable audit
directory, a control socket that does not answer), 3 ``rtdaemon run`` ended latched (STOPPED by
a trip or a latched start: the next start comes up latched until a re-arm), 4 ``rtdaemon
replay``: the log is not whole (a cut BLF, a torn frames.bin, fewer cycles than the run's
trace; not replayed unless ``--accept-incomplete``), 5 ``rtdaemon replay``: the replay decided
otherwise than the live run (first trip's cycle, reason, joints or STOP bytes).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from rtdaemon.jsonsafe import json_default, plain

__all__ = ["EXIT_OK", "EXIT_CHECK_FAILED", "EXIT_BAD_INPUT", "EXIT_LATCHED", "EXIT_INCOMPLETE",
           "EXIT_DIFFERS", "write_json"]

EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT, EXIT_LATCHED = 0, 1, 2, 3
EXIT_INCOMPLETE, EXIT_DIFFERS = 4, 5


def write_json(path: str | Path, data: Any) -> None:
    """``data`` as JSON to ``path`` ("-": stdout); NaN is refused, never written as a token."""
    text = json.dumps(plain(data, drop_private=True), indent=2, default=json_default,
                      allow_nan=False)
    if str(path) == "-":
        print(text)
    else:
        Path(path).write_text(text + "\n")
