"""systemd ``sd_notify`` over ``$NOTIFY_SOCKET``, without a library (it is one datagram).

The watchdog is pinged by the loop itself, every ``WATCHDOG_USEC / 2`` of loop progress, never
from a timer thread: a hung loop then stops the pings and systemd kills and restarts the
service. Outside systemd (no ``$NOTIFY_SOCKET``) every call is a no-op.
"""

from __future__ import annotations

import os
import socket

__all__ = ["Notifier"]


class Notifier:
    def __init__(self) -> None:
        addr = os.environ.get("NOTIFY_SOCKET")
        self._sock: socket.socket | None = None
        self._addr: str | None = None
        if addr:
            if addr.startswith("@"):
                addr = "\0" + addr[1:]  # abstract namespace
            self._addr = addr
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            # Never block the loop on systemd: a full notify queue drops the message (the next
            # ping follows within half the watchdog time) instead of stalling the cycle.
            self._sock.setblocking(False)
        usec = os.environ.get("WATCHDOG_USEC")
        pid = os.environ.get("WATCHDOG_PID")
        watched = usec is not None and (pid is None or int(pid) == os.getpid())
        #: ping at least this often (half the watchdog timeout), or None without a watchdog
        self.watchdog_interval_s: float | None = int(usec) / 2e6 if watched and usec else None

    @property
    def active(self) -> bool:
        return self._sock is not None

    def notify(self, state: str) -> None:
        if self._sock is None or self._addr is None:
            return
        try:
            self._sock.sendto(state.encode(), self._addr)
        except OSError:
            pass  # queue full (BlockingIOError) or systemd gone: the loop must not wait

    def ready(self, status: str = "") -> None:
        self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> None:
        self.notify("WATCHDOG=1")

    def stopping(self) -> None:
        self.notify("STOPPING=1")

    def status(self, text: str) -> None:
        self.notify(f"STATUS={text}")
