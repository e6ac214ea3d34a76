"""The one fieldbus interface the cycle talks to, whatever the profile on the wire.

In the spirit of ros2_control's hardware interface (read → update → write): the loop
(:mod:`rtdaemon.cycle.loop`) owns the cycle and the decisions; a *profile* owns the wire. Per
cycle the loop calls

1. :meth:`Fieldbus.begin_cycle` — the cycle's start on the wire: SYNC on CAN (native, cia402),
   nothing or the process-data send on EtherCAT;
2. :meth:`Fieldbus.read` — the cycle's inputs into :attr:`Fieldbus.book`: one sample of θ, θ̇, τ
   per joint and the status and integrity evidence of every source, checked but not judged;
3. (the loop computes and decides);
4. :meth:`Fieldbus.write_stop` (every cycle while STOPPED), :meth:`Fieldbus.write_heartbeat`
   (the daemon's own life sign), optionally :meth:`Fieldbus.send_speed_request`;

and, around the run, :meth:`Fieldbus.start` (bring the devices to operation) and
:meth:`Fieldbus.shutdown`. Nothing a profile's transport raises leaves these methods: a receive
that raises is an error text in :attr:`CycleEvidence.receive_errors`, a refused send returns
False with :attr:`Fieldbus.last_send_error` set. The fault judge
(:mod:`rtdaemon.cycle.faults`) reads :attr:`Fieldbus.book` (a :class:`SourceBook`) and the
evidence; it never sees a frame, an SDO or a datagram.

Profiles (``bus.profile`` in the config, :func:`rtdaemon.fieldbus.open_fieldbus`):

* ``native`` (:mod:`rtdaemon.fieldbus.native`): this project's DBC frame set on python-can;
* ``cia402``: CANopen CiA 301 / CiA 402 drives and a torque DAQ, configured through ``canopen``;
* ``ethercat``: an EtherCAT master (pysoem), CiA 402 over CoE, one process-data exchange per
  cycle.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from rtdaemon.core.plausibility import PlausibilityBounds
    from rtdaemon.fieldbus.bus_errors import ErrorFrame

__all__ = [
    "Fieldbus",
    "MAX_BUS_EXCEPTIONS_PER_CYCLE",
    "ReadEvidence",
    "ReadWindow",
    "SourceBook",
    "StartReport",
]

#: at most this many transport exceptions are taken in one cycle's read; the first trips
MAX_BUS_EXCEPTIONS_PER_CYCLE = 8


class ReadEvidence(Protocol):
    """What a read adds to the cycle's evidence (:class:`rtdaemon.cycle.faults.CycleEvidence`
    is one): the transport's exceptions as text, a flood's size."""

    #: exceptions the transport raised on receive this cycle (``Type: message``), at most
    #: :data:`MAX_BUS_EXCEPTIONS_PER_CYCLE`
    receive_errors: list[str]
    #: inputs read this cycle beyond the profile's budget (a flood), else 0
    frames_over_budget: int


class SourceBook(Protocol):
    """One cycle's inputs and the evidence about them, as the fault judge and the loop read it.

    A *source* is what must answer every cycle (a drive's encoder PDO, the DAQ's torque frame,
    an EtherCAT subdevice's input image): ``n_sources`` of them, named ``source_names``.
    Values land in the arrays (views of the θ→q estimator's buffers), only from inputs that
    passed every check; a rejected input never updates a value and is counted by reason in
    ``rejected`` (the reasons of :class:`rtdaemon.fieldbus.collect.Rejection`, and a profile's
    own). ``drive_status`` holds :class:`drivers.DriveStatus` codes (a profile with a CiA 402
    statusword condenses it into them), ``heartbeat_state`` the CiA 301 NMT state per node.
    """

    n: int
    n_sources: int
    source_names: list[str]
    # --- the sample
    motor_position_rad: np.ndarray
    motor_velocity_rad_s: np.ndarray
    torque_nm: np.ndarray
    drive_status: np.ndarray
    daq_status: np.ndarray
    payload_announced: Any
    # --- freshness
    n_got: int
    ever_got: np.ndarray
    all_ever_got: bool
    # --- integrity evidence
    status_alarm: bool
    rejected: Counter[str]
    rejected_this_cycle: int
    last_rejection: tuple[str, int] | None
    accepted: int
    heartbeat_state: dict[int, int]
    heartbeat_t_rx_s: dict[int, float]
    heartbeat_news: bool
    heartbeat_alarm: tuple[int, int] | None
    bus_error: ErrorFrame | None
    error_frames: int
    error_classes: Counter[str]
    own_echoes: int
    implausible: tuple[int, str, float] | None
    plausibility: PlausibilityBounds | None
    #: the first fault of this cycle only the profile can see, judged as it says:
    #: ``(FaultCode member name, detail fields)`` — an EMCY (``DRIVE_FAULT`` with the error
    #: code and its name), a quick stop not confirmed in time, a wrong working counter
    #: (``BUS_ERROR`` with expected and actual), a subdevice leaving OP, an SDO abort at
    #: start-up. Cleared by :meth:`begin_cycle`; None for none.
    profile_fault: tuple[str, dict[str, Any]] | None

    @property
    def complete(self) -> bool: ...

    @property
    def got(self) -> np.ndarray: ...

    @property
    def t_rx_s(self) -> np.ndarray: ...

    def begin_cycle(self) -> None: ...

    def end_cycle(self) -> None: ...

    def forget_previous(self) -> None: ...


class ReadWindow:
    """When one cycle's :meth:`Fieldbus.read` may wait and until when it may read (clock
    times, s): the loop's bounds, the profile's loop. How many inputs one read takes at most
    is the profile's (a flood beyond it is left unread and reported in
    ``ev.frames_over_budget``)."""

    __slots__ = ("now", "deadline_s", "read_until_s", "lockstep")

    def __init__(self, now: Callable[[], float] = time.monotonic) -> None:
        #: the cycle clock's time (simulated in lockstep): receive times and the bounds below
        self.now = now
        #: waiting for inputs still to come ends here (the collection deadline)
        self.deadline_s = 0.0
        #: reading inputs already queued ends here (one period after the read began)
        self.read_until_s = 0.0
        #: lockstep: everything due is already queued; never wait
        self.lockstep = False


class StartReport:
    """What :meth:`Fieldbus.start` found: ``ok`` False refuses to arm (the daemon runs,
    STOPPED, saying ``why``); ``fields`` go into the start event."""

    __slots__ = ("ok", "why", "fault_code", "fields")

    def __init__(
        self,
        ok: bool = True,
        why: str = "",
        fields: dict[str, Any] | None = None,
        *,
        fault_code: str = "DRIVE_FAULT",
    ) -> None:
        self.ok = ok
        self.why = why
        #: how a failure is judged (a :class:`rtdaemon.cycle.faults.FaultCode` member name):
        #: DRIVE_FAULT for a device that refused (SDO abort, wrong identity, not operational),
        #: BUS_ERROR for a transport that did not come up
        self.fault_code = fault_code
        self.fields: dict[str, Any] = fields or {}


@runtime_checkable
class Fieldbus(Protocol):
    """A profile's side of the cycle (see the module docstring)."""

    #: the config's ``bus.profile`` this implements
    profile: str

    @property
    def book(self) -> SourceBook:
        """The cycle's inputs and their evidence."""
        ...

    #: the nodes whose heartbeats the judge consumes (drives, DAQ); () when the profile's
    #: life signs are judged otherwise (EtherCAT: the working counter, AL status)
    node_ids: tuple[int, ...]
    #: the last refused send: (identifier, error text); the loop clears it once reported
    last_send_error: tuple[int, str] | None
    #: refused sends so far
    send_failures: int
    #: wall time the last read spent waiting for inputs still to come, s (not work)
    last_wait_s: float
    #: whether that wait burns this thread's CPU (True: the CAN drains poll an empty queue;
    #: False: EtherCAT's exchange blocks in the kernel). The trace's ``cpu_us`` subtracts the
    #: wait only when it spins; subtracting a blocking wait made it negative on ethercat.
    wait_spins: bool
    #: perf_counter time of the last fresh input of the last read (NaN: none)
    t_last_fresh: float

    def start(self) -> StartReport:
        """Bring the devices to operation (configuration, identity checks, state machines)."""
        ...

    def self_test(self) -> tuple[bool, str]:
        """The transport's own start-up check (error frames enabled on SocketCAN)."""
        ...

    def begin_cycle(self, cycle: int) -> bool:
        """The cycle's start on the wire; False when the transport refused it."""
        ...

    def read(self, ev: ReadEvidence, window: ReadWindow) -> None:
        """The cycle's inputs into :attr:`book` (begin_cycle .. end_cycle of the book)."""
        ...

    def write_stop(self, reason_code: int, joint_mask: int, trip_cycle: int) -> bool:
        """STOP with a reason (:class:`drivers.StopReason`) and the joints; False: refused."""
        ...

    def write_heartbeat(self, nmt_state: int) -> bool:
        """The daemon's life sign in ``nmt_state``; False: refused."""
        ...

    # Optional: ``send_speed_request(scale, joint_mask) -> bool`` to the robot controller,
    # where the profile has a path to it (native); the loop looks it up with getattr.
    # Optional: ``set_stop_reaction(reaction: int) -> None``, the reaction byte every following
    # STOP carries (drivers.tables.encode_reaction: stop category, release after a clamp), where
    # the profile can carry it (native: STOP byte 5; cia402 and ethercat: the controlword's
    # command and the manufacturer object 0x2101); the loop looks it up with getattr. A
    # profile without it sends its STOP as before and the drives apply their own stop.

    def is_stop(self, ident: int) -> bool:
        """Whether a refused send's identifier was the STOP's."""
        ...

    def drives_quick_stopped(self) -> bool:
        """Every drive confirms the quick stop this cycle (a shutdown may end)."""
        ...

    def describe(self) -> dict[str, Any]:
        """The profile's facts for the start event (interface, channel, nodes, mapping)."""
        ...

    def counters(self) -> dict[str, int]:
        """Totals for the shutdown event."""
        ...

    def shutdown(self) -> str | None:
        """Close the transport; the error text if closing raised (said, not raised)."""
        ...
