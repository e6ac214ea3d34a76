"""The lockstep rig on a real SocketCAN link (``vcan0``): the daemon's loop, drives that hold the
arm still and a sniffer, each on its own raw CAN socket of the kernel.

Lockstep works across real sockets because the kernel delivers a frame sent on ``vcan0`` to
every other socket bound to it before ``send`` returns (vcan's echo runs the receive path
in the sender's context), so the drives find the SYNC when the clock settles and their answers
are queued on the daemon's socket before it collects. Nothing here measures time.

Where the kernel has no SocketCAN the tests skip with the reason; ``tests/guest/run.sh`` runs
them in a guest whose kernel has (README, "SocketCAN on a real kernel").
"""

from __future__ import annotations

import socket
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np
import yaml

from drivers import open_bus
from rtdaemon.config import Config, load_config
from rtdaemon.tools.rig import Rig
from sim_bus.responder import HoldingArm

ROOT = Path(__file__).resolve().parents[2]
CHANNEL = "vcan0"
#: linux/can.h: the MTU of a link that carries CAN FD frames, and of a classical one
CANFD_MTU = 72
CAN_MTU = 16
Q_HOLD = np.array([0.0, 0.5, 0.0, 1.0, 0.0, 0.3, 0.0])


def socketcan_reason(channel: str = CHANNEL) -> str | None:
    """None when raw CAN sockets work here and ``channel`` is up, else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return (
            f"kernel has no SocketCAN: socket(AF_CAN, SOCK_RAW, CAN_RAW): {exc} "
            "(run them in the guest: tests/guest/run.sh -- .venv/bin/pytest -m vcan)"
        )
    s.close()
    flags = Path(f"/sys/class/net/{channel}/flags")
    if not flags.exists():
        return f"no {channel} (ip link add dev {channel} type vcan && ip link set {channel} up)"
    if not int(flags.read_text(), 16) & 0x1:  # IFF_UP
        return f"{channel} is down (ip link set {channel} up)"
    return None


def link_mtu(channel: str = CHANNEL) -> int:
    return int(Path(f"/sys/class/net/{channel}/mtu").read_text())


def ip_link(*args: str) -> None:
    """``ip link ARGS`` (the tests run as root in the guest); raises when it fails."""
    subprocess.run(["ip", "link", *args], check=True, capture_output=True, timeout=10)


def vcan_config(tmp: Path, name: str = "dcra7.yaml", profile: str = "noisy_host") -> Config:
    """The shipped config on socketcan ``vcan0``, lockstep, with the named fault profile."""
    src = ROOT / "config" / name
    data = yaml.safe_load(src.read_text())
    data["robot"]["urdf"] = str((src.parent / data["robot"]["urdf"]).resolve())
    data["bus"]["dbc"] = str((src.parent / data["bus"]["dbc"]).resolve())
    data["bus"]["interface"] = "socketcan"
    data["bus"]["channel"] = CHANNEL
    # bitrates stay: the config checks them, the link owns them (vcan has none)
    data["cycle"]["clock"] = "lockstep"
    data.setdefault("faults", {})["profile"] = profile
    tmp.mkdir(parents=True, exist_ok=True)
    path = tmp / name
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return load_config(path)


class GuardedArm:
    """A :class:`HoldingArm` whose bus may fail (the link taken down): an exception on its
    socket is counted and the cycle's service ends, as a drive keeps running when its
    transceiver loses the bus."""

    def __init__(self, arm: HoldingArm) -> None:
        self.arm = arm
        self.bus_errors: list[str] = []

    def service(self) -> bool:
        try:
            return self.arm.service()
        except can.CanError as exc:
            self.bus_errors.append(str(exc))
            return False

    def __getattr__(self, name: str) -> Any:
        return getattr(self.arm, name)


class VcanRig(Rig):
    """The shared rig with its daemon and drives on ``vcan0`` sockets instead of ``virtual``.

    :param daemon_bus_kw: extra :func:`drivers.open_bus` arguments for the daemon's socket
        (``ignore_rx_error_frames=True``: a socket without ``CAN_RAW_ERR_FILTER``).
    :param injectors: in-process peers run every settle after the drives (``f(rig) -> bool``).
    """

    def __init__(
        self,
        tmp: Path,
        *,
        cfg: Config | None = None,
        daemon_bus_kw: dict[str, Any] | None = None,
        injectors: tuple[Callable[[VcanRig], bool], ...] = (),
    ) -> None:
        cfg = cfg or vcan_config(tmp)
        fd = cfg.bus.fd
        self.extra_buses: list[can.BusABC] = []
        self.daemon_socket = open_bus("socketcan", CHANNEL, fd=fd, **(daemon_bus_kw or {}))
        self.arm_socket = self.open(fd=fd)
        self.wire = self.open(fd=fd)  # the sniffer: every frame on vcan0
        self.on_wire: list[can.Message] = []
        self.sniffer_errors: list[str] = []
        super().__init__(
            cfg,
            responder=lambda c, _virtual: GuardedArm(
                HoldingArm(c, self.arm_socket, Q_HOLD[: c.n_joints])
            ),
            wrap_bus=lambda _virtual: self.daemon_socket,
            # the sniffer drains its socket every cycle, after the injectors: a socket's receive
            # buffer holds a few hundred frames, fewer than a run puts on the wire
            peers=(*injectors, lambda rig: rig.drain_wire()),
            audit_parent=tmp,
            run_name="vcan",
        )
        self.start()

    def open(self, **kw: Any) -> can.BusABC:
        """One more socket on vcan0, shut down with the rig."""
        kw.setdefault("fd", True)
        bus = open_bus("socketcan", CHANNEL, **kw)
        self.extra_buses.append(bus)
        return bus

    arm = property(lambda self: self.node.arm)

    def run(self, n: int | None = None, duration_s: float | None = None) -> None:
        super().run(n, duration_s)
        self.drain_wire()

    def drain_wire(self) -> bool:
        """Everything the sniffer's socket holds into :attr:`on_wire`; False (a peer that did
        nothing the others need)."""
        errors = 0
        while errors < 10:  # a socket reports a link going down once; bounded all the same
            try:
                m = self.wire.recv(timeout=0)
            except can.CanError as exc:  # the link went down under it: said, read on
                self.sniffer_errors.append(str(exc))
                errors += 1
                continue
            if m is None:
                break
            self.on_wire.append(m)
        return False

    def close(self) -> None:
        try:
            super().close()
        finally:
            for b in self.extra_buses:
                b.shutdown()
            self.extra_buses.clear()
