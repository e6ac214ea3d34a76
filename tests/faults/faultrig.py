"""A lockstep rig for fault injection: the daemon, drives that hold the arm still, and a
sniffer on the same private virtual channel that sees what actually went out on the bus."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers import default_codec
from rtdaemon.config import Config, load_config
from rtdaemon.cycle.clock import LockstepClock
from rtdaemon.tools.rig import Rig
from sim_bus.responder import Tamper

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
CODEC = default_codec()
Q_HOLD = np.array([0.0, 0.5, 0.0, 1.0, 0.0, 0.3, 0.0])


class TapBus(can.BusABC):
    """The daemon's bus: records the cycle of every frame the bus accepted, and raises in
    ``send`` (interface down, buffer full) when ``fail`` says so."""

    def __init__(
        self,
        inner: can.BusABC,
        fail: Callable[[can.Message], bool] | None = None,
        fail_recv: Callable[[], bool] | None = None,
    ) -> None:
        self.inner = inner
        self.fail = fail
        self.fail_recv = fail_recv
        self.clock: LockstepClock | None = None
        self.sent: list[tuple[int, can.Message]] = []
        self._can_protocol = inner.protocol
        super().__init__("tap")
        self.channel = "tap"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail is not None and self.fail(msg):
            raise can.CanOperationError("Transmit buffer full (injected)")
        self.inner.send(msg, timeout)
        self.sent.append((self.clock.cycle if self.clock is not None else -1, msg))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.fail_recv is not None and self.fail_recv():
            # what python-can's udp_multicast raises for a datagram it cannot unpack
            raise can.CanOperationError("could not unpack received message (injected)")
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        super().shutdown()  # the rig shuts the inner bus down itself


class FakeErrFilterSocket:
    """What ``getsockopt(SOL_CAN_RAW, CAN_RAW_ERR_FILTER)`` returns on a socket without
    error frames (python-can only logs when it cannot set the option)."""

    def __init__(self, mask: int) -> None:
        self.mask = mask

    def getsockopt(self, level: int, option: int, size: int) -> bytes:
        if (level, option) != (101, 2):
            # what a kernel without the option says (the daemon also asks SO_MEMINFO for the
            # receive drops; this fake has none to report)
            raise OSError(92, "Protocol not available")
        return self.mask.to_bytes(4, "little")


class SocketcanBus(TapBus):
    """A stand-in named like python-can's class, so the daemon runs its socketcan self-test;
    its socket reports the error filter ``mask``."""

    def __init__(self, inner: can.BusABC, mask: int) -> None:
        super().__init__(inner)
        self.socket = FakeErrFilterSocket(mask)


class FaultRig(Rig):
    """The shared rig (:class:`rtdaemon.tools.rig.Rig`) holding ``Q_HOLD``, with a sniffer and
    (``tap``) a :class:`TapBus` between the loop and its bus. ``injectors`` run as in-process
    peers every settle, after the drives answered; ``setup`` runs before the loop starts."""

    def __init__(
        self,
        tmp_path: Path,
        *,
        tamper: Tamper | None = None,
        cfg: Config | None = None,
        clock: type[LockstepClock] = LockstepClock,
        clock_kw: dict | None = None,
        fail_send: Callable[[FaultRig, can.Message], bool] | None = None,
        fail_recv: Callable[[FaultRig], bool] | None = None,
        start_latched: bool | str = False,
        receive_own_messages: bool = False,
        err_filter_mask: int | None = None,
        tap: bool = True,
        injectors: tuple[Callable[[FaultRig], bool], ...] = (),
        setup: Callable[[FaultRig], None] | None = None,
    ) -> None:
        self.tap: TapBus | None = None

        def wrap(raw: can.BusABC) -> can.BusABC:
            if err_filter_mask is not None:
                self.tap = SocketcanBus(raw, err_filter_mask)
            elif tap:
                self.tap = TapBus(
                    raw,
                    None if fail_send is None else (lambda m: fail_send(self, m)),
                    None if fail_recv is None else (lambda: fail_recv(self)),
                )
            if self.tap is None:
                return raw
            self.tap.clock = self.clock
            return self.tap

        super().__init__(
            cfg or load_config(CONFIG_DIR / "dcra7.yaml"),
            hold_q=Q_HOLD,
            tamper=tamper,
            receive_own_messages=receive_own_messages,
            sniffer=True,
            wrap_bus=wrap,
            clock=lambda period_s, peers: clock(period_s, peers, **(clock_kw or {})),
            peers=injectors,
            audit_parent=tmp_path,
            run_name="fault",
            start_latched=start_latched,
        )
        self.on_bus: list[can.Message] = []
        if setup is not None:
            setup(self)
        self.start()

    # the names the fault tests use
    arm = property(lambda self: self.node)
    arm_bus = property(lambda self: self.bus_sim)
    raw_daemon_bus = property(lambda self: self.bus_daemon)
    daemon_bus = property(lambda self: self.bus)
    sniffer = property(lambda self: self.bus_sniffer)

    def run(self, n: int) -> None:
        super().run(n)
        self.drain_sniffer()

    def drain_sniffer(self) -> None:
        while (m := self.sniffer.recv(timeout=0)) is not None:
            self.on_bus.append(m)

    def stops_sent(self) -> list[tuple[int, int, int]]:
        """``(cycle it went out in, reason_code, trip cycle field)`` of every STOP the bus took."""
        assert self.tap is not None
        out = []
        for cycle, m in self.tap.sent:
            if m.arbitration_id == CODEC.stop_id:
                d = CODEC.decode(m.arbitration_id, m.data)
                out.append((cycle, int(d.values[0]), int(d.values[2])))
        return out

    def stops_on_bus(self) -> list[bytes]:
        """Payloads of the STOP frames the sniffer saw on the channel."""
        return [
            bytes(m.data)
            for m in self.on_bus
            if m.arbitration_id == CODEC.stop_id and not m.is_error_frame
        ]

    def daemon_frames_after(self, cycle: int) -> int:
        """Frames the daemon got onto the bus after ``cycle``."""
        assert self.tap is not None
        return sum(1 for c, _ in self.tap.sent if c > cycle)


def raise_in_residual_step(rig: Any, when: Any, error: BaseException) -> None:
    """From when ``when()`` is true, the residual pipeline's step raises ``error`` inside
    the computation that runs: the primary observer's step on the Python reference, the
    kernel's step where the compiled kernel runs (it does not call the observer's Python
    step; a C method cannot be replaced in place, so a stand-in object carries it)."""
    pipe = rig.loop.pipeline
    kernel = getattr(pipe, "_kernel", None)
    if kernel is None:
        ob = rig.loop.primary
        orig = ob.step

        def step(*a: Any) -> Any:
            if when():
                raise error
            return orig(*a)

        ob.step = step
        return
    kernel_step = kernel.step

    class _Kernel:
        def step(self, *a: Any) -> Any:
            if when():
                raise error
            return kernel_step(*a)

    pipe._kernel = _Kernel()
