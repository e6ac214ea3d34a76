"""The SocketCAN path on a real kernel (``vcan0``): what no fake socket can show.

Run with ``pytest -m vcan`` where the kernel has SocketCAN and ``vcan0`` is up, or in the
guest (``tests/guest/run.sh -- .venv/bin/pytest -q -p no:cacheprovider -m vcan tests/vcan``);
elsewhere every test skips with the reason. Behaviour only, never timing: the loop runs in
lockstep on real sockets (``vcanrig.py`` says why that holds) with the ``noisy_host`` profile.
"""

from __future__ import annotations

import errno
import struct
import sys
from pathlib import Path

import can
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from vcanrig import (  # noqa: E402
    CAN_MTU,
    CANFD_MTU,
    CHANNEL,
    VcanRig,
    ip_link,
    link_mtu,
    socketcan_reason,
    vcan_config,
)

from drivers import make_message, open_bus  # noqa: E402
from rtdaemon.audit import read_events  # noqa: E402
from rtdaemon.cycle.loop import State, local_frames_policy  # noqa: E402
from rtdaemon.fieldbus.bus_errors import CAN_ERR, error_frame_self_test  # noqa: E402

_why = socketcan_reason()
pytestmark = [pytest.mark.vcan, pytest.mark.skipif(_why is not None, reason=str(_why))]


@pytest.fixture
def vcan_rig(tmp_path):
    made: list[VcanRig] = []

    def make(**kw) -> VcanRig:
        r = VcanRig(tmp_path / f"r{len(made)}", **kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def _events(rig: VcanRig) -> list[dict]:
    rig.close()  # the trail flushed and closed
    events, bad = read_events(rig.trail.run_dir)
    assert bad == 0
    return events


def _recv_all(bus: can.BusABC, limit: int = 10_000) -> list[can.Message]:
    out = []
    while len(out) < limit and (m := bus.recv(timeout=0)) is not None:
        out.append(m)
    return out


# --------------------------------------------------------------------------- error frames


def test_self_test_reads_the_error_filter_back_from_a_real_socket():
    """open_bus asks for every error class: the kernel says so; without the filter: refused."""
    with open_bus("socketcan", CHANNEL, fd=True) as bus:
        ok, text = error_frame_self_test(bus, "socketcan")
    assert ok, text
    assert text == "enabled (CAN_RAW_ERR_FILTER 0x1FFFFFFF)"
    with open_bus("socketcan", CHANNEL, fd=True, ignore_rx_error_frames=True) as bus:
        ok, text = error_frame_self_test(bus, "socketcan")
    assert not ok
    assert text.startswith("CAN_RAW_ERR_FILTER is 0x0:"), text


def test_loop_arms_with_the_filter_and_refuses_without(vcan_rig):
    armed = vcan_rig()
    armed.run(40)
    assert armed.loop.state is State.ARMED, armed.loop.trips
    start = next(e for e in _events(armed) if e["event"] == "start")
    assert start["self_test_passed"] is True

    refused = vcan_rig(daemon_bus_kw={"ignore_rx_error_frames": True})
    refused.run(40)
    assert refused.loop.state is not State.ARMED
    events = _events(refused)
    start = next(e for e in events if e["event"] == "start")
    assert start["self_test_passed"] is False
    assert not any(e["event"] == "armed" for e in events)


def test_error_frame_from_user_space_reaches_the_classifier(vcan_rig):
    """A bus-off error frame sent on vcan0 by another socket: the daemon's socket (filter set)
    gets it and the classifier trips BUS_ERROR; a socket without the filter never sees it."""
    sent = {}

    def inject(rig: VcanRig) -> bool:
        if rig.clock.cycle == 20 and "busoff" not in sent:
            sent["busoff"] = rig.clock.cycle
            rig.injector.send(
                can.Message(arbitration_id=int(CAN_ERR.BUSOFF), is_error_frame=True, data=bytes(8))
            )
        return False

    r = vcan_rig(injectors=(inject,))
    r.injector = r.open(fd=True)
    blind = r.open(fd=True, ignore_rx_error_frames=True)
    r.run(40)
    assert sent
    trips = r.loop.trips
    assert trips and trips[0].fault.name == "BUS_ERROR", trips
    assert trips[0].cycle == sent["busoff"]
    assert r.loop.state is State.STOPPED
    assert not any(m.is_error_frame for m in _recv_all(blind))
    assert any(m.is_error_frame for m in r.on_wire)  # the sniffer (filter set) saw it too
    faults = [e for e in _events(r) if e["event"] == "fault" and e["code"] == "BUS_ERROR"]
    assert faults and faults[0]["error_class"] == "bus_off", faults


# --------------------------------------------------------------------------- own frames


def test_own_frames_local_loopback_and_receive_own_messages():
    """What local_frames_policy says of SocketCAN, on the kernel: every frame created on this
    host is is_rx False at the other sockets (CAN_RAW_LOOPBACK, on by default); a socket with
    local_loopback off reaches none of them; only receive_own_messages gives a socket its own."""
    buses = {
        "daemon": open_bus("socketcan", CHANNEL, fd=True),
        "peer": open_bus("socketcan", CHANNEL, fd=True),
        "quiet": open_bus("socketcan", CHANNEL, fd=True, local_loopback=False),
        "own": open_bus("socketcan", CHANNEL, fd=True, receive_own_messages=True),
    }
    try:
        drop, why = local_frames_policy(buses["daemon"])
        assert drop is False and "virtual netdev" in why, why
        for name, bus in buses.items():
            bus.send(make_message(0x123, name.encode().ljust(8, b"_"), fd=True))
        got = {name: _recv_all(bus) for name, bus in buses.items()}
        payloads = {
            n: sorted(bytes(m.data).rstrip(b"_").decode() for m in ms) for n, ms in got.items()
        }
        # the quiet socket's frame reached nobody; each socket got the others' loopback copies
        assert payloads["daemon"] == ["own", "peer"]
        assert payloads["peer"] == ["daemon", "own"]
        assert payloads["quiet"] == ["daemon", "own", "peer"]
        # receive_own_messages: its own frame comes back to it, too
        assert payloads["own"] == ["daemon", "own", "peer"]
        # created on this host: MSG_DONTROUTE, python-can's is_rx False, on every socket
        assert all(not m.is_rx for ms in got.values() for m in ms)
    finally:
        for bus in buses.values():
            bus.shutdown()


def test_loop_on_vcan_decodes_local_frames_and_never_hears_its_own(vcan_rig):
    """On vcan0 the drives' frames are local too (is_rx False): the loop decodes them (the
    policy drops none there) and, its socket without receive_own_messages, never gets its own
    SYNC back (no FOREIGN_MASTER, no own echoes)."""
    r = vcan_rig()
    r.run(80)
    assert r.loop.state is State.ARMED, r.loop.trips
    c = r.loop.collector
    assert c.own_echoes == 0
    assert sum(c.rejected.values()) == 0, c.rejected
    syncs = [m for m in r.on_wire if m.arbitration_id == r.codec.sync_id]
    assert len(syncs) == 80
    assert r.arm.syncs_seen == 80
    events = _events(r)
    assert not [e for e in events if e["event"] == "fault"]


# --------------------------------------------------------------------------- MTUs


@pytest.mark.parametrize(("config", "fd"), [("dcra7.yaml", True), ("planar2.yaml", False)])
def test_frame_sets_at_the_link_mtu(vcan_rig, tmp_path, config, fd):
    """The CAN FD frame set (dcra7) and the classical one (planar2) on vcan0 at the CAN FD MTU:
    every frame on the wire is of its kind and within its size; the loop arms on both."""
    assert link_mtu() == CANFD_MTU
    cfg = vcan_config(tmp_path, config)
    assert cfg.bus.fd is fd
    r = vcan_rig(cfg=cfg)
    r.run(60)
    assert r.loop.state is State.ARMED, r.loop.trips
    assert r.on_wire
    assert all(m.is_fd is fd for m in r.on_wire)
    assert max(len(m.data) for m in r.on_wire) <= (64 if fd else 8)
    if fd:
        assert any(len(m.data) > 8 for m in r.on_wire)  # frames only CAN FD carries


def test_a_classical_link_refuses_can_fd_frames():
    """A link at the classical MTU (16) carries no CAN FD frame: the kernel refuses the send
    (EINVAL), which the loop would see as a failed send, not as silence."""
    ip_link("add", "dev", "vcan9", "type", "vcan")
    try:
        ip_link("set", "vcan9", "mtu", str(CAN_MTU), "up")
        with open_bus("socketcan", "vcan9", fd=True) as bus:
            bus.send(make_message(0x10, bytes(8), fd=False))  # classical: fine
            with pytest.raises(can.CanOperationError) as info:
                bus.send(make_message(0x10, bytes(12), fd=True))
        assert info.value.error_code == errno.EINVAL, info.value
    finally:
        ip_link("del", "dev", "vcan9")


# --------------------------------------------------------------------------- link down


def test_link_down_mid_run_trips_keeps_cycling_and_stops_again_when_it_returns(vcan_rig):
    """`ip link set vcan0 down` while ARMED: BUS_ERROR (the socket says ENETDOWN), the loop
    keeps its cycles, every STOP it tries while the link is down fails, and once the link is
    back up its STOP is on the wire again."""
    down_at, up_at, n = 20, 40, 70

    def link(rig: VcanRig) -> bool:
        c = rig.clock.cycle
        if c == down_at and not rig.link_events:
            ip_link("set", CHANNEL, "down")
            rig.link_events.append(("down", c))
        elif c == up_at and len(rig.link_events) == 1:
            ip_link("set", CHANNEL, "up")
            rig.link_events.append(("up", c))
        return False

    r = vcan_rig(injectors=(link,))
    r.link_events = []
    try:
        r.run(n)
    finally:
        ip_link("set", CHANNEL, "up")  # whatever happened, the next test has its link
    assert [k for k, _ in r.link_events] == ["down", "up"]
    loop = r.loop
    assert loop.clock.cycle == n - 1  # every cycle ran
    trips = loop.trips
    assert trips and trips[0].fault.name == "BUS_ERROR", trips
    assert down_at <= trips[0].cycle <= down_at + 1
    assert loop.state is State.STOPPED
    assert loop.fieldbus.send_failures > 0  # the STOPs (and SYNCs) of the down cycles
    stops = [m for m in r.on_wire if m.arbitration_id == r.codec.stop_id]
    assert stops, "no STOP reached vcan0 after the link came back"
    events = _events(r)
    kinds = [e["event"] for e in events]
    assert "stop_send_failed" in kinds or "bus_send_error" in kinds, kinds
    assert "bus_send_recovered" in kinds, kinds
    fault = next(e for e in events if e["event"] == "fault" and e["code"] == "BUS_ERROR")
    assert "Network is down" in str(fault) or str(errno.ENETDOWN) in str(fault), fault


# --------------------------------------------------------------------------- helpers' checks


def test_rig_sockets_are_real_socketcan(vcan_rig):
    r = vcan_rig()
    assert type(r.bus).__name__ == "SocketcanBus"
    (mask,) = struct.unpack("=I", r.daemon_socket.socket.getsockopt(101, 2, 4))
    assert mask == 0x1FFFFFFF
    # the native profile reads its socket with recvmmsg (tests/vcan/test_socketcan_batch.py)
    from drivers.socketcan_batch import BatchedRecv

    assert isinstance(r.loop.fieldbus._recv, BatchedRecv)


# --------------------------------------------------------------------------- overflow

#: asm-generic/socket.h: the option that attaches the socket's drop count to received frames
SO_RXQ_OVFL = 40


def test_kernel_drop_count_is_the_one_so_rxq_ovfl_reports():
    """A socket with a small receive buffer and a burst it cannot hold: the count the kernel
    attaches with SO_RXQ_OVFL is the count ReceiveDrops reads (SO_MEMINFO), and not zero."""
    import socket as so
    from types import SimpleNamespace

    from rtdaemon.fieldbus.bus_errors import ReceiveDrops

    rx = so.socket(so.AF_CAN, so.SOCK_RAW, so.CAN_RAW)
    try:
        rx.setsockopt(so.SOL_SOCKET, so.SO_RCVBUF, 4096)  # the kernel's minimum, doubled
        rx.setsockopt(so.SOL_SOCKET, SO_RXQ_OVFL, 1)
        rx.bind((CHANNEL,))
        drops = ReceiveDrops(SimpleNamespace(socket=rx), "socketcan")
        assert drops.readable
        rx.setblocking(False)

        def drain() -> tuple[int, int]:
            got, reported = 0, 0
            while True:
                try:
                    _, anc, _, _ = rx.recvmsg(16, so.CMSG_SPACE(4) * 4)
                except BlockingIOError:
                    return got, reported
                got += 1
                for level, kind, data in anc:
                    if (level, kind) == (so.SOL_SOCKET, SO_RXQ_OVFL):
                        reported = int.from_bytes(data[:4], "little")

        with open_bus("socketcan", CHANNEL, fd=False) as tx:
            for k in range(500):
                tx.send(make_message(0x5AB, k.to_bytes(2, "little"), fd=False))
            got, _ = drain()
            # a frame carries the count as it was when it was queued: the one after the burst
            # carries all of the burst's drops
            tx.send(make_message(0x5AB, b"end", fd=False))
            one, reported = drain()
        lost = drops.new_drops()
        assert one == 1 and got < 500 and reported > 0
        assert lost == reported == 500 - got
    finally:
        rx.close()


def test_receive_buffer_overflow_is_lost_frames_not_silence(vcan_rig):
    """A burst of 3000 frames at the daemon's socket in one cycle: the kernel drops what its
    receive buffer cannot hold; the daemon counts the drops and trips BUS_ERROR on them in
    that cycle (before: only the flood's frame budget was seen, BAD_FRAMES)."""
    burst_at = 20

    def burst(rig: VcanRig) -> bool:
        if rig.clock.cycle == burst_at and not rig.burst_sent:
            for k in range(3000):
                rig.injector.send(make_message(0x5AB, k.to_bytes(4, "little"), fd=True))
            rig.burst_sent = True
        return False

    r = vcan_rig(injectors=(burst,))
    r.burst_sent = False
    r.injector = r.open(fd=True)
    r.run(40)
    trips = r.loop.trips
    assert trips and trips[0].fault.name == "BUS_ERROR" and trips[0].cycle == burst_at, trips
    fb = r.loop.fieldbus
    assert fb.frames_dropped > 0
    events = _events(r)
    fault = next(e for e in events if e["event"] == "fault" and e["code"] == "BUS_ERROR")
    assert "receive buffer overflow" in str(fault), fault
    shutdown = next(e for e in events if e["event"] == "shutdown")
    assert shutdown["frames_dropped_by_kernel"] == fb.frames_dropped
