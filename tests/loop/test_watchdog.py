"""systemd: READY=1 after start, WATCHDOG=1 only from loop progress (no timer thread), so a
loop that stops cycling stops pinging and systemd kills it."""

import os
import socket
import time

import pytest

from rtdaemon.cycle.sd_notify import Notifier


@pytest.fixture
def notify_socket(tmp_path, monkeypatch):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.setblocking(False)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.setenv("WATCHDOG_USEC", "20000")  # 20 ms: ping every 10 ms of progress
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    yield sock
    sock.close()


def _drain(sock):
    out = []
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except BlockingIOError:
            return out


def test_pings_come_from_loop_progress_only(notify_socket, rig):
    r = rig(notifier=Notifier())
    msgs = _drain(notify_socket)
    assert any(m.startswith("READY=1") for m in msgs)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.15:
        r.run(10)
    pings = [m for m in _drain(notify_socket) if m == "WATCHDOG=1"]
    assert len(pings) >= 5
    # the loop hangs (no cycles): no thread keeps pinging behind its back
    time.sleep(0.15)
    assert [m for m in _drain(notify_socket) if m == "WATCHDOG=1"] == []
    r.run(10)
    assert "WATCHDOG=1" in _drain(notify_socket)


def test_a_full_notify_queue_never_blocks_the_loop(notify_socket):
    n = Notifier()
    t0 = time.monotonic()
    for _ in range(2000):  # far more than the socket's queue holds, nobody reading
        n.watchdog()
    assert time.monotonic() - t0 < 1.0
