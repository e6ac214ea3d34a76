"""Progress of a long command on a terminal: one line on stderr, rewritten once a second.

On a terminal a 25 s ``bench realtime`` or a minute of ``demo`` that prints nothing looks
hung; in a pipe, a log or a test, progress lines would be noise mixed into the output. So a
:class:`Progress` writes only when its stream is a tty, at most once per ``interval_s``, and
``\\r`` rewrites the line in place; :meth:`Progress.done` clears it. Callers call
:meth:`Progress.update` as often as they like (a clock read and a compare when nothing is due),
but not on the hot path of a realtime loop more than every few hundred cycles.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["Progress"]


class Progress:
    """``label: done/total unit (pct %), elapsed s`` on ``stream`` while it is a terminal.

    :param total: the amount of work (cycles, scenarios, runs); None when unknown.
    :param stream: default ``sys.stderr`` (read at construction, so tests may swap it).
    :param force: write even when the stream is not a tty (tests).
    """

    def __init__(
        self,
        label: str,
        total: float | None = None,
        unit: str = "",
        *,
        stream: TextIO | None = None,
        interval_s: float = 1.0,
        force: bool = False,
    ) -> None:
        self.label = label
        self.total = total
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.enabled = force or bool(isatty and isatty())
        self.interval_s = interval_s
        self._t0 = time.monotonic()
        self._next = self._t0 + interval_s
        self._width = 0
        self.lines = 0

    def update(self, done: float, note: str = "") -> None:
        """Report ``done`` of ``total``; writes only when a line is due."""
        if not self.enabled:
            return
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + self.interval_s
        unit = f" {self.unit}" if self.unit else ""
        if self.total:
            text = (
                f"{self.label}: {done:g}/{self.total:g}{unit} "
                f"({100.0 * done / self.total:.0f} %), {now - self._t0:.0f} s"
            )
        else:
            text = f"{self.label}: {done:g}{unit}, {now - self._t0:.0f} s"
        if note:
            text += f"; {note}"
        pad = " " * max(0, self._width - len(text))
        self._width = len(text)
        self.lines += 1
        try:
            self.stream.write("\r" + text + pad)
            self.stream.flush()
        except (OSError, ValueError):  # a closed terminal: progress is not worth failing for
            self.enabled = False

    def done(self) -> None:
        """Clear the progress line (the command's own output follows on a clean line)."""
        if self.enabled and self._width:
            try:
                self.stream.write("\r" + " " * self._width + "\r")
                self.stream.flush()
            except (OSError, ValueError):
                pass
        self._width = 0
