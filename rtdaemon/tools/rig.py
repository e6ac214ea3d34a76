"""The daemon and a simulated arm in one process, on a private python-can ``virtual`` channel.

The test rig of ``simulate``, the benchmarks, the soak and the loop / fault / replay / fuzz
tests, written once::

    daemon  ── bus_daemon ──┐                       ┌── bus_sim ── node (the drives)
    (CycleLoop)             └── virtual channel ────┤
                                                    └── bus_sniffer (optional, sees the wire)

* the drives (:attr:`Rig.node`): a :class:`sim_bus.node.SimNode` running ``scenario``, or
  else a :class:`sim_bus.responder.HoldingArm` holding ``hold_q`` (with ``tamper``), or
  whatever ``responder(cfg, bus_sim)`` makes (anything with ``service() -> bool``);
* the clock (:attr:`Rig.clock`): as the config says (lockstep, or realtime with the config's
  spin and priority), with the drives' ``service`` and then each of ``peers`` as in-process
  peers: they answer on the bus when the clock settles, after SYNC went out. ``clock`` (a
  factory ``(period_s, peers) -> Clock``, e.g. a :class:`LockstepClock` subclass) replaces it;
* the audit trail (:attr:`Rig.trail`): :meth:`AuditTrail.from_config` under ``audit_parent``
  with the loop's trace columns and the rig's clock stamped on events; ``None`` with
  ``audit=False``;
* the loop (:attr:`Rig.loop`): ``CycleLoop(cfg, bus, clock, trail, ...)`` where ``bus`` is
  ``bus_daemon``, or what ``wrap_bus(bus_daemon)`` returns (a tap that records or fails sends).

The rig only wires: it touches the loop through its public API. :meth:`run` starts the loop
on first use (:meth:`start` to do it earlier, e.g. to log an event before cycle 0);
:meth:`close` (or leaving the ``with`` block) writes the shutdown event, closes the trail and
shuts every bus down, once.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np

from drivers import FrameCodec, StopReason, open_bus
from rtdaemon.audit import AuditTrail
from rtdaemon.config import Config, frame_codec
from rtdaemon.cycle.clock import Clock, LockstepClock, RealtimeClock
from rtdaemon.cycle.loop import TRACE_EXTRA_FIELDS, CycleLoop

if TYPE_CHECKING:
    import can

    from rtdaemon.cycle.sd_notify import Notifier
    from sim_bus.responder import Tamper
    from sim_bus.scenario import Scenario

__all__ = ["Rig", "Responder", "default_clock", "holding_pose"]

_channels = itertools.count()

Peer = Callable[[], bool]
ClockFactory = Callable[[float, list[Peer]], Clock]


class Responder(Protocol):
    """The simulated drives: answer what is on their bus; ``True`` if they did anything."""

    def service(self) -> bool: ...


def holding_pose(cfg: Config) -> np.ndarray:
    """Mid-range + 0.3 rad on every joint: gravity loads every joint, no limit is near."""
    return (cfg.joint_array("position_min_rad") + cfg.joint_array("position_max_rad")) / 2 + 0.3


def default_clock(cfg: Config) -> ClockFactory:
    """The clock the config asks for, as a factory of the rig's clock."""
    if cfg.cycle.clock == "lockstep":
        return LockstepClock
    c = cfg.cycle
    return lambda period_s, peers: RealtimeClock(period_s, c.spin_s, c.rt_priority, peers=peers)


class Rig:
    """The daemon's :class:`CycleLoop` against simulated drives on one ``virtual`` channel.

    :param scenario: the drives are a ``SimNode`` running it (default run name: its name).
    :param hold_q: otherwise a ``HoldingArm`` holding this pose (default :func:`holding_pose`),
        its frames passed through ``tamper``.
    :param responder: otherwise ``responder(cfg, bus_sim)`` makes the drives.
    :param bus_channel: the in-process channel (default: one private to this rig).
    :param transport: ``virtual`` (python-can's, the default) or ``inprocess``
        (:mod:`drivers.inprocess`: no deep copy per frame, for the cycle benchmark).
    :param receive_own_messages: for the daemon's bus.
    :param sniffer: open a third bus on the channel (:attr:`bus_sniffer`).
    :param wrap_bus: ``wrap_bus(bus_daemon)`` is the bus the loop gets (called once
        :attr:`clock` exists); shut down by :meth:`close` before ``bus_daemon``.
    :param clock: ``clock(period_s, peers)`` makes the clock (default :func:`default_clock`).
    :param peers: more in-process peers, each called as ``peer(rig)`` after the drives.
    :param audit: ``False``: no audit trail (``trail`` is ``None``).
    :param audit_parent: the trail's parent directory (default ``cfg.audit.directory``).
    :param run_name: the run directory's name (default the scenario's, else ``"rig"``).
    :param lossless: the trail's streams wait for the writer (default: in lockstep).
    :param codec, start_latched, latched_reason, notifier: for :class:`CycleLoop`.
    """

    def __init__(
        self,
        cfg: Config,
        *,
        scenario: Scenario | None = None,
        hold_q: np.ndarray | None = None,
        tamper: Tamper | None = None,
        responder: Callable[[Config, can.BusABC], Responder] | None = None,
        bus_channel: str | None = None,
        transport: Literal["virtual", "inprocess"] = "virtual",
        receive_own_messages: bool = False,
        sniffer: bool = False,
        wrap_bus: Callable[[can.BusABC], can.BusABC] | None = None,
        clock: ClockFactory | None = None,
        peers: Iterable[Callable[[Rig], bool]] = (),
        audit: bool = True,
        audit_parent: str | Path | None = None,
        run_name: str | None = None,
        lossless: bool | None = None,
        codec: FrameCodec | None = None,
        start_latched: bool | str = False,
        latched_reason: StopReason = StopReason.INTERNAL_ERROR,
        notifier: Notifier | None = None,
    ) -> None:
        self.cfg = cfg
        self.channel = bus_channel or f"rtdaemon-rig-{os.getpid()}-{next(_channels)}"
        self.bus_daemon: can.BusABC | None = None
        self.bus_sim: can.BusABC | None = None
        self.bus_sniffer: can.BusABC | None = None
        self.bus: can.BusABC | None = None  # the loop's: bus_daemon or what wrap_bus made
        self.trail: AuditTrail | None = None
        self._loop: CycleLoop | None = None  # None only while the rig is being built
        self._started = False
        self._closed = False
        fd = cfg.bus.fd
        try:
            self.bus_daemon = open_bus(
                transport, self.channel, fd=fd, receive_own_messages=receive_own_messages
            )
            self.bus_sim = bus_sim = open_bus(transport, self.channel, fd=fd)
            if sniffer:
                self.bus_sniffer = open_bus(transport, self.channel, fd=fd)
            # one codec for both sides: the config's bus.dbc unless a test gives its own
            self.codec = codec if codec is not None else frame_codec(cfg)
            self.node: Any = self._drives(bus_sim, scenario, hold_q, tamper, responder)
            extra = [(lambda p=p: p(self)) for p in peers]
            self.clock: Clock = (clock or default_clock(cfg))(
                cfg.cycle.period_s, [self.node.service, *extra]
            )
            self.bus = wrap_bus(self.bus_daemon) if wrap_bus is not None else self.bus_daemon
            if audit:
                name = run_name or (scenario.name if scenario is not None else "rig")
                self.trail = AuditTrail.from_config(
                    cfg,
                    name,
                    parent_dir=audit_parent,
                    lossless=lossless,
                    clock=self.clock.now,
                    extra_fields=TRACE_EXTRA_FIELDS,
                )
            self._loop = CycleLoop(
                cfg,
                self.bus,
                self.clock,
                self.trail,
                codec=self.codec,
                start_latched=start_latched,
                notifier=notifier,
                latched_reason=latched_reason,
            )
        except BaseException:
            self.close()
            raise

    def _drives(
        self,
        bus_sim: can.BusABC,
        scenario: Scenario | None,
        hold_q: np.ndarray | None,
        tamper: Tamper | None,
        responder: Callable[[Config, can.BusABC], Responder] | None,
    ) -> Any:
        if (
            sum(x is not None for x in (scenario, responder))
            + (hold_q is not None or tamper is not None)
            > 1
        ):
            raise ValueError("give one of scenario, hold_q/tamper, responder")
        if responder is not None:
            return responder(self.cfg, bus_sim)
        if responder is None and tamper is None and self.cfg.bus.profile == "ethercat":
            # the simulated EtherCAT line, answering on ethercat.sim_channel (a child process);
            # without a scenario it holds the holding pose (no plant integration per frame)
            from sim_bus.ecat.network import LineProcess

            if scenario is not None:
                return LineProcess(self.cfg, scenario)
            from rtdaemon.config import SHIPPED_CONFIG_DIR
            from sim_bus.scenario import load_scenario

            # the shipped scenario by path (rtdaemon.tools.simulate imports this module)
            base = load_scenario(SHIPPED_CONFIG_DIR / "scenarios" / "free_motion.yaml", self.cfg)
            q = np.degrees(holding_pose(self.cfg) if hold_q is None else hold_q)
            held = dataclasses.replace(
                base, initial_q_deg=tuple(float(v) for v in q), trajectory=(), contacts=()
            )
            return LineProcess(self.cfg, held, hold=True)
        if scenario is not None and self.cfg.bus.profile == "cia402":
            from sim_bus.cia402 import Cia402SimNode

            return Cia402SimNode(self.cfg, scenario, bus_sim, codec=self.codec)
        if scenario is not None:
            from sim_bus.node import SimNode

            return SimNode(self.cfg, scenario, bus_sim, codec=self.codec)
        from sim_bus.responder import HoldingArm

        q = holding_pose(self.cfg) if hold_q is None else hold_q
        return HoldingArm(self.cfg, bus_sim, q, codec=self.codec, tamper=tamper)

    @property
    def loop(self) -> CycleLoop:
        """The daemon's loop (a built rig always has one)."""
        assert self._loop is not None
        return self._loop

    @property
    def responder(self) -> Any:
        """The simulated drives (the same object as :attr:`node`)."""
        return self.node

    # ------------------------------------------------------------------ running

    def start(self) -> None:
        """Start the loop (clock set-up, the start event); only the first call does."""
        if not self._started:
            self._started = True
            self.loop.start()

    def run(self, n_cycles: int | None = None, duration_s: float | None = None) -> None:
        """Start if not yet started, then :meth:`CycleLoop.run`."""
        self.start()
        self.loop.run(n_cycles, duration_s)

    def close(self) -> None:
        """The loop's shutdown event, the trail closed, every bus shut down. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._loop is not None:
                self._loop.close()
        finally:
            node_close = getattr(getattr(self, "node", None), "close", None)
            if node_close is not None:
                node_close()  # drives with a process of their own (the EtherCAT line)
            if self.trail is not None:
                self.trail.close()
            buses = [self.bus] if self.bus is not self.bus_daemon else []
            buses += [self.bus_daemon, self.bus_sim, self.bus_sniffer]
            for b in buses:
                if b is not None:
                    b.shutdown()

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
