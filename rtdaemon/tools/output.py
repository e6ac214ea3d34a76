"""What every tool shares with the terminal: exit codes and JSON files.

Exit codes: 0 success (``rtdaemon run``: a clean stop with nothing latched), 1 the command ran
but its check failed (a config that does not fit, a demo whose expectations were not met, a
re-arm the daemon refused), 2 bad input (config, scenario, arguments, an unusable audit
directory, a control socket that does not answer), 3 ``rtdaemon run`` ended latched (STOPPED by
a trip or a latched start: the next start comes up latched until a re-arm), 4 ``rtdaemon
replay``: the log is not whole (a cut BLF, a torn frames.bin, fewer cycles than the run's
trace; not replayed unless ``--accept-incomplete``), 5 ``rtdaemon replay``: the replay decided
otherwise than the live run (first trip's cycle, reason, joints or STOP bytes), 141 stdout's
reader went away (``| head``; 128 + SIGPIPE, as a shell reports it; nothing on stderr).
"""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

from rtdaemon.jsonsafe import json_default, plain

__all__ = [
    "EXIT_OK",
    "EXIT_CHECK_FAILED",
    "EXIT_BAD_INPUT",
    "EXIT_LATCHED",
    "EXIT_INCOMPLETE",
    "EXIT_DIFFERS",
    "json_on_stdout",
    "write_json",
]

EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT, EXIT_LATCHED = 0, 1, 2, 3
EXIT_INCOMPLETE, EXIT_DIFFERS = 4, 5


#: the real stdout while :func:`json_on_stdout` sends text to stderr (innermost last)
_JSON_STDOUT: list[TextIO] = []


@contextlib.contextmanager
def json_on_stdout(json_path: object) -> Iterator[None]:
    """With ``--json -``, stdout carries the JSON alone: whatever the command prints meanwhile
    (tables, progress, "JSON: -") goes to stderr, and :func:`write_json` to the real stdout.
    Any other ``json_path`` (a file, None): nothing changes."""
    if json_path is None or str(json_path) != "-":
        yield
        return
    _JSON_STDOUT.append(sys.stdout)
    try:
        with contextlib.redirect_stdout(sys.stderr):
            yield
    finally:
        _JSON_STDOUT.pop()


def write_json(path: str | Path, data: Any) -> None:
    """``data`` as JSON to ``path`` ("-": stdout); NaN is refused, never written as a token."""
    text = json.dumps(
        plain(data, drop_private=True), indent=2, default=json_default, allow_nan=False
    )
    if str(path) == "-":
        out = _JSON_STDOUT[-1] if _JSON_STDOUT else sys.stdout
        out.write(text + "\n")
        out.flush()
    else:
        Path(path).write_text(text + "\n")
