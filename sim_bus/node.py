"""The simulated drives and torque DAQ behind the frame set: answer SYNC, obey STOP.

:class:`SimNode` is everything on the robot's side of the bus: one drive per joint (encoder
frames, heartbeats, the position controller, the stop reaction), the strain-gauge DAQ (torque
frames),
the arm itself (:class:`~sim_bus.plant.FlexibleJointPlant`) and the scenario's contacts. It
never imports the daemon; it only sees frames.

One cycle, on every SYNC received (CANopen synchronous PDOs: sample on SYNC, then transmit):

1. sample the sensors at the current plant time ``t_k`` (motor encoders, differenced velocity,
   strain gauges; :mod:`sim_bus.sensors`);
2. send the n encoder frames and this cycle's torque frame(s) (one CAN FD frame, or the
   classical set: three joints per frame), as the config's frame set (``bus.dbc``,
   :func:`rtdaemon.config.frame_codec`) lays them out, each source with its own alive
   counter (0..14); drive status OPERATION_ENABLED while following, QUICK_STOP_ACTIVE from
   the moment a STOP was obeyed; DAQ status OVERRANGE while a gauge is clipped at its full
   scale, else OK;
3. run the controller on the sampled motor state and advance the plant one period
   (``cfg.cycle.period_s``) with the contacts, to ``t_k+1``; record the ground truth there.

So a STOP the daemon sends in cycle k (after the SYNC-k frames) reaches a plant that is already
at ``t_k+1``; the drives brake from the controller update of SYNC k+1 on, i.e. from ``t_k+1``.
That is the pessimistic side of a real drive, which would react within its own current loop:
the simulated arm travels one more period under the old command. A STOP is obeyed only when its
E2E CRC and counter are valid (a corrupted frame could be anything); invalid frames of any kind
are ignored and counted. The stop is IEC 60204-1 category 1 (controlled stop at the
controller's deceleration, then hold; :meth:`PidGravityController.brake`). With
``scenario.obey_stop`` false (the paper's cushion test takes no reaction) STOPs are counted and
otherwise ignored.

Heartbeats (CiA 301, state OPERATIONAL): every :data:`HEARTBEAT_PERIOD_CYCLES` cycles per node
(100 ms at 1 kHz, a typical producer heartbeat time), staggered so drive i sends in cycle
``(i - 1) mod N`` and the DAQ in cycle ``n mod N``: never n + 1 extra frames in one cycle.

Drive-side supervision of the daemon (CiA 301 heartbeat consumer, "life guarding"): the drives
never depend on the daemon to stop. They consume the daemon's heartbeat (``HEARTBEAT_DAEMON``,
produced every 10 ms, ``rtdaemon.cycle.loop.HEARTBEAT_PERIOD_S``) with a consumer time of
:data:`DAEMON_HEARTBEAT_CONSUMER_S` = 30 ms, and brake (category 1, as on STOP, whatever
``obey_stop`` says: this is the drives' own reaction, not the daemon's decision) when it expires.
For the README: *the simulated drives brake on their own when the daemon goes silent for 30 ms:
three of its 10 ms heartbeat periods, so one or two heartbeats lost to a bus error or to a cycle
the daemon skipped after a host pause do not stop the arm, while a dead or hung daemon stops it
within 30 ms (27 mm of travel at the paper's 0.9 m/s TCP speed).* As in CiA 301, monitoring
starts with the first heartbeat received. Time is counted in the node's plant time (SYNCs
answered x period), which in lockstep makes the reaction exact: the heartbeat the daemon sends at
the end of its cycle N reaches the drives before SYNC N+1, at plant time (N+1) x period, and if
it is the last one the drives brake in the controller update of SYNC N+1+30 (at 1 kHz). In
:meth:`SimNode.run_standalone` it is also counted in wall time, where the SYNCs themselves stop
when the daemon dies (and plant time with them): no daemon heartbeat, or, once the first SYNC
was seen, no SYNC (a real drive's SYNC-loss timeout, CiA 301 object 0x1006) for the same 30 ms
brakes too. :attr:`SimNode.brake_reason` and the truth summary (``heartbeat_lost_s``,
``brake_reason``) say which.

The plant's time starts at 0 with the first SYNC; SYNC k therefore reports the state at
``k * period`` — the daemon's lockstep clock's time of cycle k when it sends SYNC from cycle 0.

Bus errors: the node survives any input. python-can's ``udp_multicast`` raises
``can.CanOperationError`` from ``recv`` for a datagram it cannot unpack (not msgpack, a standard
id >= 0x800, a classical frame longer than 8 bytes); SocketCAN raises ``OSError`` (ENETDOWN)
from ``recv`` and ``send`` when the interface goes down. Every exception from ``recv`` or
``send`` is caught, counted per operation (:attr:`SimNode.bus_errors`), reported on stderr once
per onset (:data:`BUS_ERROR_QUIET_S`) and in the truth summary (``bus_errors``,
``bus_error_onsets``, ``bus_error_last``); the node keeps serving. A failed send loses that one
frame (the daemon sees it missing, as on a real bus); the plant still advances on the SYNC.

A scenario's ``plant:`` section (:mod:`sim_bus.plant_spec`) makes the arm a "true robot" that
is not the daemon's model (:mod:`sim_bus.true_arm`: link errors, a payload changed at run time,
link-side friction; sensor errors in :mod:`sim_bus.sensors`); the controller keeps the config's
model. Its ``lost_frames`` drop each per-cycle encoder or torque frame with the given
probability (not sent that cycle; the source's alive counter still advances, as for a frame
lost on the bus), counted per cycle in the ground truth. A payload with ``announce: true`` is
published as the codec's PAYLOAD frame (when the codec has ``encode_payload``): at the first
SYNC for the initial payload, at the SYNC after each announced change, then every
:data:`PAYLOAD_PERIOD_S` while announced; a change without ``announce`` stops it. A valid
SPEED_REQUEST from the daemon sets the robot controller's speed override: the trajectory's
time base runs at the requested scale (ramped at :data:`SPEED_OVERRIDE_RATE_1_S`), braking and
STOP unaffected.

Ground truth is recorded per cycle into preallocated arrays (capacity for the scenario's
duration; doubled if a run goes on longer): :meth:`truth_arrays`, :meth:`truth_summary`.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
import time
from collections import Counter
from typing import Any

import can
import numpy as np
import pinocchio as pin

from drivers import (
    DaqStatus,
    DriveStatus,
    FrameCodec,
    FrameKind,
    FrameStatus,
    NmtState,
    make_message,
    next_counter,
)
from drivers.tables import StopRelease, decode_reaction
from rtdaemon.config import Config, check_frame_set, frame_codec
from sim_bus.contact import ContactModel
from sim_bus.controller import ControlMode, PidGravityController
from sim_bus.plant import FlexibleJointPlant
from sim_bus.scenario import Scenario, ScenarioReference
from sim_bus.sensors import JointSensors
from sim_bus.true_arm import TrueArm, link_friction

__all__ = [
    "BRAKE_REASONS",
    "BUS_ERROR_QUIET_S",
    "CONTACT_FORCE_THRESHOLD_N",
    "DAEMON_HEARTBEAT_CONSUMER_S",
    "DAEMON_HEARTBEAT_PERIOD_S",
    "EPISODE_GAP_S",
    "HEARTBEAT_PERIOD_CYCLES",
    "PAYLOAD_PERIOD_S",
    "RECV_ERROR_BACKOFF_AFTER",
    "SPEED_OVERRIDE_RATE_1_S",
    "SimNode",
]

#: The robot controller's tool-data (PAYLOAD frame) period while a payload is announced: robot
#: controllers publish their tool data cyclically; 100 ms like the heartbeats.
PAYLOAD_PERIOD_S = 0.100
#: How fast the simulated robot controller moves its speed override toward a SPEED_REQUEST's
#: scale, per second (1.0 -> 0.2 in 0.4 s): controllers ramp an override rather than step the
#: trajectory's velocity (assumed; a step would be a velocity jump the drives cannot follow).
SPEED_OVERRIDE_RATE_1_S = 2.0
#: Heartbeat producer period of every node, in cycles.
HEARTBEAT_PERIOD_CYCLES = 100
#: Force above which a contact counts as pressing, for ``force_duration_ms``.
CONTACT_FORCE_THRESHOLD_N = 1.0
#: Contact gaps shorter than this (a bounce) do not end an episode.
EPISODE_GAP_S = 0.010
#: Stop category a drive applies on STOP (see module docstring).
STOP_CATEGORY = 1
#: The daemon's heartbeat producer period, s: ``rtdaemon.cycle.loop.HEARTBEAT_PERIOD_S``, restated
#: because sim_bus never imports the daemon's loop (a test checks that the two agree).
DAEMON_HEARTBEAT_PERIOD_S = 0.010
#: The drives' heartbeat consumer time for the daemon (and their SYNC-loss timeout), s: three
#: producer periods (see the module docstring).
DAEMON_HEARTBEAT_CONSUMER_S = 3 * DAEMON_HEARTBEAT_PERIOD_S
#: Why the drives brake (:attr:`SimNode.brake_reason`): a valid STOP, the daemon's heartbeat
#: missing for the consumer time, or (``run_standalone``, wall time) the SYNCs missing for it.
BRAKE_REASONS = ("stop", "daemon_heartbeat_lost", "sync_lost")
#: A bus error (any exception from ``bus.recv`` or ``bus.send``) after this long without one of
#: the same operation is a new onset: one stderr line per onset, every error counted.
BUS_ERROR_QUIET_S = 1.0
#: Consecutive failing ``recv`` calls (no frame in between) after which the node waits 1 ms
#: before each retry: a dead interface (ENETDOWN) must not spin a CPU the daemon needs, while
#: a burst of undecodable datagrams (each one a failing ``recv`` that consumed it) is still
#: drained at full speed.
RECV_ERROR_BACKOFF_AFTER = 100
#: The back-off wait, s.
RECV_ERROR_BACKOFF_S = 0.001


class SimNode:
    """The drives, the DAQ and the arm behind ``bus``; call :meth:`service` after each SYNC.

    ``heartbeat_consumer_s``: the drives' consumer time for the daemon's heartbeat (and SYNC
    loss in :meth:`run_standalone`); ``None`` switches the watch off.
    """

    def __init__(
        self,
        cfg: Config,
        scenario: Scenario,
        bus: can.BusABC | None,
        *,
        codec: FrameCodec | None = None,
        heartbeat_period_cycles: int = HEARTBEAT_PERIOD_CYCLES,
        heartbeat_consumer_s: float | None = DAEMON_HEARTBEAT_CONSUMER_S,
    ) -> None:
        self.cfg = cfg
        self.scenario = scenario
        self.bus = bus
        # the config's bus.dbc, checked against its joints (a codec given by a rig too)
        if codec is None:
            codec = frame_codec(cfg)
        else:
            check_frame_set(cfg, codec.frame_set)
        self.codec = codec
        self.n = cfg.n_joints
        self.period_s = cfg.cycle.period_s
        self.fd = cfg.bus.fd
        spec = scenario.plant
        #: the true robot (None: the config's exact arm, today's default)
        self.arm: TrueArm | None = None if spec is None else TrueArm(cfg, spec)
        if spec is None:
            self.plant = FlexibleJointPlant.from_config(cfg, scenario.initial_q_rad)
        else:
            assert self.arm is not None
            self.plant = FlexibleJointPlant.from_config(
                cfg, scenario.initial_q_rad, model=self.arm.model, link_friction=link_friction(spec)
            )
        self.sensors = JointSensors.from_config(cfg, spec)
        self.controller = PidGravityController.from_config(cfg)
        self.reference = ScenarioReference(scenario)
        self.contacts = ContactModel(
            self.plant.model, scenario.contacts, period_s=self.period_s, substep_s=cfg.sim.substep_s
        )
        self.heartbeat_period_cycles = int(heartbeat_period_cycles)
        # The TCP is the URDF's last frame (the flange), on a Data of its own.
        self._tcp_model = self.plant.model
        self._tcp_data = self._tcp_model.createData()
        self._tcp_frame = len(self._tcp_model.frames) - 1
        self.tcp_frame_name = self._tcp_model.frames[self._tcp_frame].name

        n = self.n
        self._q_d = np.zeros(n)
        self._qd_d = np.zeros(n)
        self._tau_gauge = np.zeros(n)
        self._K = self.plant.K
        self._range = cfg.joint_array("torque_sensor_range_nm")
        self._abs_gauge = np.zeros(n)
        self._clipped = np.zeros(n, dtype=bool)
        ids = self.codec
        self._encoder_ids = ids.encoder_ids[:n]
        self._encoder_alive = [0] * n
        self._torque_alive = 0
        # Lost frames (plant.lost_frames): one draw per per-cycle frame slot every cycle (n
        # encoders + the classical torque frames, also on FD, which uses the first: the draws
        # do not depend on the bus kind), from a generator of their own, so the sensor noise
        # stays draw for draw what it is without losses.
        lost = None if spec is None else spec.lost_frames
        self._loss_p = 0.0 if lost is None else lost.probability
        self._loss_rng = np.random.default_rng(0 if lost is None else lost.seed)
        slots = n + len(ids.torque_ids)
        self._loss_u = np.zeros(slots)
        self._loss_draw = np.zeros(slots, dtype=bool)
        self.frames_lost = 0  #: per-cycle frames not sent (plant.lost_frames)
        self._cycle_lost = 0
        # Payload announcement (PAYLOAD frame, when the codec has it): what the robot
        # controller publishes, and when next (every PAYLOAD_PERIOD_CYCLES while announced).
        self._payload_period = max(1, int(round(PAYLOAD_PERIOD_S / self.period_s)))
        self._announce = None
        self._announce_next = 0
        self._payload_alive = 0
        self.payload_frames_sent = 0
        if self.arm is not None and self.arm.payload.announce:
            self._announce = self.arm.payload
        self._hb_nodes = list(range(1, n + 1)) + [ids.daq_node_id]
        self._hb_ids = [ids.heartbeat_ids[node] for node in self._hb_nodes]
        self._hb_alive = [0] * len(self._hb_nodes)
        self._sync_id = ids.sync_id
        self._stop_id = ids.stop_id
        self._daemon_hb_id = ids.heartbeat_ids[ids.daemon_node_id]
        # SPEED_REQUEST (daemon -> robot controller), when the frame set has it: the
        # trajectory's time base runs at the override (ramped), never faster than programmed.
        self._speed_id = getattr(ids, "speed_request_id", None)
        self.speed_requested = 1.0  #: the last valid SPEED_REQUEST's scale
        self.speed_scale = 1.0  #: the override in force (ramped toward the request)
        self.speed_requests = 0  #: valid SPEED_REQUESTs received
        self._ref_t: float | None = None  # trajectory time once a request came (else plant t)
        if heartbeat_consumer_s is not None and not heartbeat_consumer_s > 0:
            raise ValueError(f"heartbeat_consumer_s must be > 0 or None: {heartbeat_consumer_s}")
        self.heartbeat_consumer_s = heartbeat_consumer_s
        # Plant time is the SYNC count: compare cycle counts, not accumulated float seconds, so
        # the lockstep reaction lands on an exact cycle. Rounded up: never before the time.
        self._consumer_cycles = (
            None
            if heartbeat_consumer_s is None
            else max(1, math.ceil(heartbeat_consumer_s / self.period_s - 1e-9))
        )
        self._hb_seen_cycle: int | None = None  # self.cycle when the last daemon heartbeat came
        self._hb_seen_wall: float | None = None  # time.monotonic() of the same (run_standalone)
        self._sync_seen_wall: float | None = None
        self.daemon_heartbeats = 0  #: valid daemon heartbeats received

        self.cycle = 0  #: SYNCs answered
        self.stop_category: int | None = None  #: the category the drives stop in
        self.release_asked_s: float | None = None  #: plant time a STOP asked for a release
        self.release_mode: str | None = None  #: "back_off" or "float"
        self.release_started_s: float | None = None  #: plant time the drives began it
        self.release_delta_q_rad: np.ndarray | None = None  #: back_off's joint offset
        #: the back-off's distance and duration: the config's, unless the drives were told
        #: others (CiA 402: manufacturer objects 0x2102 / 0x2103, written at start-up)
        self.back_off_m = float(cfg.reaction.back_off_m)
        self.release_time_s = float(cfg.reaction.release_time_s)
        self._last_gauge = np.zeros(self.n)  # the last sampled gauge and motor angle (link side)
        self._last_theta = np.zeros(self.n)
        self.last_sync_cycle: int | None = None
        self.stops_received = 0
        self.stop_received_s: float | None = None  #: plant time of the first valid STOP
        self.brake_applied_s: float | None = None  #: plant time the drives began to brake
        self.brake_reason: str | None = None  #: why they brake, one of :data:`BRAKE_REASONS`
        #: plant time the heartbeat (or SYNC) watch expired; None while the daemon is heard
        self.heartbeat_lost_s: float | None = None
        self.invalid_frames: Counter[str] = Counter()
        self.frames_sent = 0
        #: exceptions from the bus, by operation ("recv", "send"); see the module docstring
        self.bus_errors: Counter[str] = Counter()
        self.bus_error_onsets = 0  #: stderr reports (onsets), all operations
        self.bus_error_last: str | None = None  #: "<op>: <type>: <message>" of the latest
        self._bus_error_wall: dict[str, float] = {}  # op -> time.monotonic() of its latest
        self._recv_error_streak = 0
        self._stop_flag = threading.Event()

        m = len(scenario.contacts)
        cap = int(math.ceil(scenario.duration_s / self.period_s)) + 2
        self._cap = cap
        self._t = np.zeros(cap)
        self._tau_ext = np.zeros((cap, n))
        self._force = np.zeros((cap, m))
        self._active = np.zeros((cap, m), dtype=bool)
        self._penetration = np.zeros((cap, m))
        self._force_vec = np.zeros((cap, m, 3))
        self._point = np.zeros((cap, m, 3))
        self._brake = np.zeros(cap, dtype=bool)
        self._tcp_speed = np.zeros(cap)
        self._q = np.zeros((cap, n))
        self._link_friction = np.zeros((cap, n))
        self._payload_mass = np.zeros(cap)
        self._lost = np.zeros(cap, dtype=np.int16)
        self._thresholds = np.asarray(cfg.detection.thresholds_nm, dtype=float)
        self._isolation = cfg.detection.isolation_fraction

    # ------------------------------------------------------------------ bus side

    def service(self) -> bool:
        """Drain the bus (``recv(timeout=0)``) and handle every frame; True if any came."""
        bus = self.bus
        if bus is None:
            return False
        did = False
        while True:
            try:
                msg = bus.recv(timeout=0)
            except Exception as exc:  # noqa: BLE001  (any bus failure: count, keep serving)
                self._bus_error("recv", exc)
                if self._recv_error_streak >= RECV_ERROR_BACKOFF_AFTER:
                    return did  # a bus that only fails: try again on the next call
                continue
            self._recv_error_streak = 0
            if msg is None:
                return did
            did = True
            self.handle(msg)

    def _bus_error(self, op: str, exc: BaseException) -> None:
        """An exception from ``bus.<op>``: count it; one stderr line per onset."""
        now = time.monotonic()
        self.bus_errors[op] += 1
        if op == "recv":
            self._recv_error_streak += 1
        desc = f"{type(exc).__name__}: {exc}"
        cause = exc.__cause__ or exc.__context__
        if cause is not None:
            desc += f" ({type(cause).__name__}: {cause})"
        desc = desc.replace("\n", " ")[:300]
        self.bus_error_last = f"{op}: {desc}"
        last = self._bus_error_wall.get(op)
        self._bus_error_wall[op] = now
        if last is None or now - last >= BUS_ERROR_QUIET_S:
            self.bus_error_onsets += 1
            print(
                f"sim_bus: bus {op} error at plant t={self.plant.t_s:.3f} s (cycle "
                f"{self.cycle}): {desc}; counted ({self.bus_errors[op]} {op} error(s) so far), "
                f"still serving; repeats less than {BUS_ERROR_QUIET_S:g} s apart are only "
                "counted",
                file=sys.stderr,
                flush=True,
            )

    def _send(self, msg: can.Message) -> bool:
        """``bus.send`` that never raises: a failure is counted and the frame is lost."""
        try:
            if self.bus is None:  # a node without a bus (tests, scenario design) sends nothing
                raise can.CanOperationError("this node has no bus")
            self.bus.send(msg)
        except Exception as exc:  # noqa: BLE001  (any bus failure: count, keep serving)
            self._bus_error("send", exc)
            return False
        return True

    def handle(self, msg: can.Message) -> None:
        """One received frame: SYNC runs a cycle, a valid STOP brakes, the rest is ignored."""
        if msg.is_error_frame or msg.is_remote_frame:
            self.invalid_frames["error_or_remote"] += 1
            return
        can_id = msg.arbitration_id
        if (
            can_id != self._sync_id
            and can_id != self._stop_id
            and can_id != self._daemon_hb_id
            and (self._speed_id is None or can_id != self._speed_id)
        ):
            return  # others' frames (another node's heartbeat) are not ours
        dec = self.codec.decode(can_id, msg.data)
        if dec.status is not FrameStatus.OK:
            # A corrupted heartbeat does not prove the daemon alive: it refreshes nothing.
            self.invalid_frames[dec.status.name.lower()] += 1
            return
        if dec.kind is FrameKind.SYNC:
            self.last_sync_cycle = int(dec.values[0])
            self._sync_seen_wall = time.monotonic()
            self.on_sync()
        elif dec.kind is FrameKind.STOP:
            self.on_stop(dec.values)
        elif dec.kind is FrameKind.HEARTBEAT:
            self.on_daemon_heartbeat()
        elif dec.kind is FrameKind.SPEED_REQUEST:
            self.on_speed_request(float(dec.values[0]))

    def on_speed_request(self, scale: float) -> None:
        """A valid SPEED_REQUEST: the override moves toward ``scale`` (0..1) from the next
        cycle on (the joint mask is not used: a robot controller scales the whole path)."""
        self.speed_requests += 1
        self.speed_requested = min(max(scale, 0.0), 1.0)

    def on_daemon_heartbeat(self) -> None:
        """The daemon is alive: restart the consumer time (any NMT state counts, as in CiA 301)."""
        self.daemon_heartbeats += 1
        self._hb_seen_cycle = self.cycle
        self._hb_seen_wall = time.monotonic()

    def _heartbeat_expired(self) -> bool:
        """The consumer time has run out in plant time since the last daemon heartbeat."""
        return (
            self._consumer_cycles is not None
            and self._hb_seen_cycle is not None
            and self.cycle - self._hb_seen_cycle >= self._consumer_cycles
        )

    def _wall_expired(self, now: float) -> str | None:
        """``run_standalone``: the reason if heartbeat or SYNC has been silent for the consumer
        time in wall time (each watched only once it was first seen)."""
        limit = self.heartbeat_consumer_s
        if limit is None:
            return None
        if self._hb_seen_wall is not None and now - self._hb_seen_wall >= limit:
            return "daemon_heartbeat_lost"
        if self._sync_seen_wall is not None and now - self._sync_seen_wall >= limit:
            return "sync_lost"
        return None

    def _wall_deadline(self) -> float | None:
        """The monotonic time the earlier of the two wall watches expires, if armed."""
        limit = self.heartbeat_consumer_s
        seen = [t for t in (self._hb_seen_wall, self._sync_seen_wall) if t is not None]
        if limit is None or not seen:
            return None
        return min(seen) + limit

    def _lose_daemon(self, reason: str) -> None:
        """The watch expired: the drives brake on their own (once; the brake latches)."""
        if self.heartbeat_lost_s is None:
            self.heartbeat_lost_s = self.plant.t_s
        if self.brake_applied_s is None:
            self.controller.brake(STOP_CATEGORY)
            self.brake_applied_s = self.plant.t_s  # the next update, at this plant time
            self.brake_reason = reason

    def on_stop(self, values: tuple = ()) -> None:
        """A valid STOP: brake from the next controller update (see module docstring), in the
        category its reaction byte asks (not said: :data:`STOP_CATEGORY`); a release it asks
        is begun once, when the arm holds (:meth:`_release`)."""
        category, release = decode_reaction(int(values[3])) if len(values) > 3 else (None, None)
        self.stop_reaction(category, release)

    def stop_reaction(self, category: int | None, release: StopRelease | None = None) -> None:
        """A valid STOP, however it came (this frame set's reaction byte, a CiA 402
        controlword and release object): counted; brake in ``category`` (None:
        :data:`STOP_CATEGORY`) unless already braking, and begin ``release`` once
        (:meth:`ask_release`)."""
        self.stops_received += 1
        if self.stop_received_s is None:
            self.stop_received_s = self.plant.t_s
        if not self.scenario.obey_stop:
            return
        if self.brake_applied_s is None:
            self.stop_category = STOP_CATEGORY if category is None else category
            self.controller.brake(self.stop_category)
            self.brake_applied_s = self.plant.t_s  # the next update, at this plant time
            self.brake_reason = "stop"
        self.ask_release(release)

    def ask_release(self, release: StopRelease | None) -> None:
        """A release asked after a stop (back off, float): taken once, the first wins; the
        controller begins it when the arm holds. Hold (or None) asks nothing."""
        if not self.scenario.obey_stop or self.brake_applied_s is None:
            return
        if release in (StopRelease.BACK_OFF, StopRelease.FLOAT) and self.release_asked_s is None:
            self._release(release)

    def _release(self, release: StopRelease) -> None:
        """The robot controller's release after a clamp (:meth:`PidGravityController.release`).

        Back off: along the external torque the drives measure, ``tau_ext = g(q) - tau_gauge``
        at rest (the joint-space image ``J^T F`` of the contact force: moving the joints along
        it, the force does positive work, so the trapped body's compression falls), scaled so
        that no joint origin nor the flange moves farther than :attr:`back_off_m`
        (``reaction.back_off_m``), over :attr:`release_time_s` (``reaction.release_time_s``).
        Float: gravity-compensated and torque-free.
        """
        self.release_asked_s = self.plant.t_s
        self.release_mode = "float" if release is StopRelease.FLOAT else "back_off"
        if release is StopRelease.FLOAT:
            self.controller.release("float")
            return
        gauge = self._last_gauge
        q_est = self._last_theta - gauge / self._K
        g = pin.computeGeneralizedGravity(self._tcp_model, self._tcp_data, q_est)
        tau_ext = g - gauge
        norm = float(np.linalg.norm(tau_ext))
        if norm < 1e-9:
            return  # nothing measured to back off from: keep holding
        direction = tau_ext / norm
        pin.computeJointJacobians(self._tcp_model, self._tcp_data, q_est)
        pin.updateFramePlacements(self._tcp_model, self._tcp_data)
        reach = 0.0
        for j in range(1, self._tcp_model.njoints):
            jac = pin.getJointJacobian(
                self._tcp_model, self._tcp_data, j, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
            )
            reach = max(reach, float(np.linalg.norm(jac[:3] @ direction)))
        jac = pin.getFrameJacobian(
            self._tcp_model,
            self._tcp_data,
            self._tcp_frame,
            pin.ReferenceFrame.LOCAL_WORLD_ALIGNED,
        )
        reach = max(reach, float(np.linalg.norm(jac[:3] @ direction)))
        if reach < 1e-9:
            return
        dq = direction * (self.back_off_m / reach)
        self.release_delta_q_rad = dq
        self.controller.release("back_off", dq, self.release_time_s)

    def sample_sensors(self) -> Any:
        """The sensors at the current plant time (motor encoders, strain gauges), kept as the
        last reading a release computes its back-off from (:meth:`_release`); every profile's
        drives sample through this."""
        plant = self.plant
        tau = self._tau_gauge
        np.subtract(plant.theta, plant.q, out=tau)
        np.multiply(tau, self._K, out=tau)
        reading = self.sensors.sample(plant.t_s, plant.theta, tau)
        np.copyto(self._last_gauge, reading.joint_torque_nm)
        np.copyto(self._last_theta, reading.theta_rad)
        return reading

    def on_sync(self) -> None:
        """Sample, transmit this cycle's frames, control, advance the plant one period."""
        if self.brake_applied_s is None and self._heartbeat_expired():
            # Checked before this SYNC's frames and controller update: its frames already say
            # QUICK_STOP_ACTIVE and its update brakes, as for a STOP read before this SYNC.
            self._lose_daemon("daemon_heartbeat_lost")
        codec, bus, fd = self.codec, self.bus, self.fd
        reading = self.sample_sensors()

        braking = self.controller.mode is not ControlMode.FOLLOW or self.brake_applied_s is not None
        status = int(DriveStatus.QUICK_STOP_ACTIVE if braking else DriveStatus.OPERATION_ENABLED)
        if bus is not None:
            lose = self._loss_draw
            if self._loss_p > 0.0:
                self._loss_rng.random(out=self._loss_u)
                np.less(self._loss_u, self._loss_p, out=lose)
            pos = reading.motor_position_rad.tolist()
            vel = reading.motor_velocity_rad_s.tolist()
            alive = self._encoder_alive
            encode = codec.encode_encoder
            send = self._send
            sent = 0
            for j, can_id in enumerate(self._encoder_ids):
                # A real encoder frame saturates rather than refusing to send: clip.
                data = encode(j, pos[j], vel[j], status, alive[j], allow_clipping=True)
                # A lost frame still counted up the drive's alive counter: it was sent and
                # then lost on the bus (the daemon sees the gap).
                if lose[j]:
                    self._cycle_lost += 1
                else:
                    sent += send(make_message(can_id, data, fd=fd))
                alive[j] = next_counter(alive[j])
            gauge = reading.joint_torque_nm
            np.abs(gauge, out=self._abs_gauge)
            np.greater_equal(self._abs_gauge, self._range, out=self._clipped)
            over = bool(self._clipped.any())
            daq = int(DaqStatus.OVERRANGE if over else DaqStatus.OK)
            slot = self.n
            for can_id, data in codec.encode_torques(
                gauge.tolist(), daq, self._torque_alive, fd=fd, allow_clipping=True
            ):
                if lose[slot]:
                    self._cycle_lost += 1
                else:
                    sent += send(make_message(can_id, data, fd=fd))
                slot += 1
            self._torque_alive = next_counter(self._torque_alive)
            self.frames_sent += sent
            self._heartbeats()
            if self._announce is not None and self.cycle >= self._announce_next:
                self._send_payload()

        self.step(reading.theta_rad, reading.thetad_rad_s)

    def _send_payload(self) -> None:
        """The robot controller's cyclic tool data (PAYLOAD frame), when the codec has it."""
        encode = getattr(self.codec, "encode_payload", None)
        p = self._announce
        if encode is None or p is None:
            return
        msg = encode(p.mass_kg, p.com_m, self._payload_alive)
        if self._send(msg):
            self.payload_frames_sent += 1
            self.frames_sent += 1
        self._payload_alive = next_counter(self._payload_alive)
        self._announce_next = self.cycle + self._payload_period

    def _heartbeats(self) -> None:
        period = self.heartbeat_period_cycles
        if period <= 0:
            return
        slot = self.cycle % period
        for k in range(slot, len(self._hb_nodes), period):
            data = self.codec.encode_heartbeat(
                self._hb_nodes[k], int(NmtState.OPERATIONAL), self._hb_alive[k]
            )
            self.frames_sent += self._send(make_message(self._hb_ids[k], data, fd=self.fd))
            self._hb_alive[k] = next_counter(self._hb_alive[k])

    # ------------------------------------------------------------------ plant side

    def step(self, theta_rad: np.ndarray, thetad_rad_s: np.ndarray) -> None:
        """Control on the measured motor state, advance one period, record the truth.

        Also the whole cycle without a bus (``bus=None``: tests, scenario design): call
        :meth:`run_cycles`.
        """
        plant = self.plant
        t = plant.t_s
        if self.arm is not None:
            changed = self.arm.update(t)
            if changed is not None and self.cycle > 0:
                # announced from the next SYNC on (at once), or no longer published
                self._announce = changed if changed.announce else None
                self._announce_next = self.cycle + 1
        if self._ref_t is None and self.speed_requests:
            self._ref_t = t  # from now on the trajectory runs on its own (scaled) clock
        if self._ref_t is None:
            self.reference.sample_into(t, self._q_d, self._qd_d)
        else:
            step = SPEED_OVERRIDE_RATE_1_S * self.period_s
            self.speed_scale += min(max(self.speed_requested - self.speed_scale, -step), step)
            self.reference.sample_into(self._ref_t, self._q_d, self._qd_d)
            self._qd_d *= self.speed_scale
            self._ref_t += self.speed_scale * self.period_s
        tau_m = self.controller.update(
            self._q_d, self._qd_d, theta_rad, thetad_rad_s, self.period_s
        )
        contacts = self.contacts
        fn = contacts.begin_cycle(t, plant.q, plant.qd)
        plant.advance(tau_m, self.period_s, fn)
        contacts.end_cycle(plant.t_s, plant.q, plant.qd, stepped=fn is not None)
        self._record(t)
        self.cycle += 1

    def run_cycles(self, cycles: int) -> None:
        """Run cycles without a bus: sample, control, advance (what SYNCs would do)."""
        plant = self.plant
        for _ in range(cycles):
            tau = self._tau_gauge
            np.subtract(plant.theta, plant.q, out=tau)
            np.multiply(tau, self._K, out=tau)
            r = self.sensors.sample(plant.t_s, plant.theta, tau)
            self.step(r.theta_rad, r.thetad_rad_s)

    def _record(self, t_begin: float) -> None:
        k = self.cycle
        if k >= self._cap:
            self._grow()
        plant, c = self.plant, self.contacts
        self._t[k] = plant.t_s
        self._tau_ext[k] = c.tau_ext_nm
        self._force[k] = c.force_n
        self._active[k] = c.active
        self._penetration[k] = c.penetration_m
        self._force_vec[k] = c.force_vec_n
        self._point[k] = c.point_m
        if self.release_started_s is None and self.controller.release_started:
            self.release_started_s = t_begin
        self._brake[k] = self.controller.mode is not ControlMode.FOLLOW
        self._q[k] = plant.q
        self._link_friction[k] = plant.link_friction_nm()
        self._payload_mass[k] = 0.0 if self.arm is None else self.arm.payload.mass_kg
        self._lost[k] = self._cycle_lost
        self.frames_lost += self._cycle_lost
        self._cycle_lost = 0
        jac = pin.computeFrameJacobian(
            self._tcp_model, self._tcp_data, plant.q, self._tcp_frame, pin.LOCAL_WORLD_ALIGNED
        )
        v = jac[:3] @ plant.qd
        self._tcp_speed[k] = math.sqrt(float(v @ v))

    def _grow(self) -> None:
        # Rare (a run past the scenario's duration): double every buffer once.
        self._cap *= 2
        for name in (
            "_t",
            "_tau_ext",
            "_force",
            "_active",
            "_penetration",
            "_force_vec",
            "_point",
            "_brake",
            "_tcp_speed",
            "_q",
            "_link_friction",
            "_payload_mass",
            "_lost",
        ):
            old = getattr(self, name)
            new = np.zeros((self._cap,) + old.shape[1:], dtype=old.dtype)
            new[: old.shape[0]] = old
            setattr(self, name, new)

    # ------------------------------------------------------------------ standalone process

    def stop(self) -> None:
        """Ask :meth:`run_standalone` to return (thread-safe)."""
        self._stop_flag.set()

    def run_standalone(
        self, duration_s: float | None = None, *, recv_timeout_s: float = 0.1
    ) -> None:
        """Answer SYNCs as they come (blocking ``recv``) until the scenario's (or the given)
        duration of plant time has passed, :meth:`stop` is called, or SIGTERM/SIGINT arrives.

        Also watches the daemon in wall time (module docstring): ``recv`` waits no longer than
        the nearer watch deadline, and the watches are judged only when the receive queue is
        empty, so a node that is itself behind on its queue never blames the daemon for
        heartbeats still waiting in it.
        """
        if self.bus is None:
            raise RuntimeError("run_standalone needs a bus")
        limit = self.scenario.duration_s if duration_s is None else float(duration_s)
        previous: dict[signal.Signals, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                previous[sig] = signal.signal(sig, lambda *_: self._stop_flag.set())
        try:
            while not self._stop_flag.is_set() and self.plant.t_s < limit - 1e-12:
                timeout = recv_timeout_s
                deadline = None if self.brake_applied_s is not None else self._wall_deadline()
                if deadline is not None:
                    timeout = min(timeout, max(0.0, deadline - time.monotonic()))
                try:
                    msg = self.bus.recv(timeout=timeout)
                except Exception as exc:  # noqa: BLE001  (any bus failure: count, keep serving)
                    self._bus_error("recv", exc)
                    if self._recv_error_streak < RECV_ERROR_BACKOFF_AFTER:
                        continue  # one bad datagram, consumed: read on at once
                    # A bus that only fails: nothing heard from the daemon either, so the
                    # watches are judged (the drives brake in time); then wait a little.
                    if deadline is not None:
                        reason = self._wall_expired(time.monotonic())
                        if reason is not None:
                            self._lose_daemon(reason)
                    time.sleep(RECV_ERROR_BACKOFF_S)
                    continue
                self._recv_error_streak = 0
                if msg is not None:
                    self.handle(msg)
                elif deadline is not None:
                    reason = self._wall_expired(time.monotonic())
                    if reason is not None:
                        self._lose_daemon(reason)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    # ------------------------------------------------------------------ ground truth

    def truth_arrays(self) -> dict[str, np.ndarray]:
        """Per-cycle ground truth up to now (copies), sampled at each cycle's end state.

        ``t_s`` (cycles), ``tau_ext_nm`` (cycles x n), ``contact_force_n``,
        ``contact_active``, ``contact_penetration_m`` (cycles x contacts, scenario order),
        ``brake`` (the drives braking or holding), ``tcp_speed_m_s``, ``q_rad``,
        ``link_friction_nm`` (the true link-side friction, cycles x n: not part of
        ``tau_ext_nm``, which is the contacts' only), ``payload_mass_kg`` (the true payload),
        ``frames_lost`` (per-cycle frames not sent that cycle), ``contact_names``; per contact
        the true point (``contact_point_m``, cycles x contacts x 3, world; NaN out of reach or
        for a profile), the force on the robot (``contact_force_vec_n``, world), the joint whose
        body carries it (``contact_link``) and the kind it makes (``contact_kind``,
        :func:`sim_bus.contact.contact_kind_of`).
        """
        k = self.cycle
        return {
            "t_s": self._t[:k].copy(),
            "tau_ext_nm": self._tau_ext[:k].copy(),
            "contact_force_n": self._force[:k].copy(),
            "contact_active": self._active[:k].copy(),
            "contact_penetration_m": self._penetration[:k].copy(),
            "contact_force_vec_n": self._force_vec[:k].copy(),
            "contact_point_m": self._point[:k].copy(),
            "contact_link": np.array(self.contacts.link, dtype=int),
            "contact_kind": np.array(self.contacts.kind, dtype=str),
            "brake": self._brake[:k].copy(),
            "tcp_speed_m_s": self._tcp_speed[:k].copy(),
            "q_rad": self._q[:k].copy(),
            "link_friction_nm": self._link_friction[:k].copy(),
            "payload_mass_kg": self._payload_mass[:k].copy(),
            "frames_lost": self._lost[:k].copy(),
            "contact_names": np.array(self.contacts.names, dtype=str),
        }

    def truth_summary(self) -> dict[str, Any]:
        """What really happened, in plain JSON types (see the module docstring).

        ``truth_link`` is the highest joint (1-based) whose true ``|tau_ext|`` exceeds
        ``isolation_fraction`` (0.5) of its threshold during the first contact episode: the
        joint eq. (31) says the daemon should name. ``episodes`` lists every contact episode
        (gaps shorter than :data:`EPISODE_GAP_S` merged).
        """
        k = self.cycle
        t = self._t[:k]
        any_active = (
            np.asarray(self._active[:k].any(axis=1)) if self._active.shape[1] else np.zeros(k, bool)
        )
        episodes = _episodes(any_active, int(round(EPISODE_GAP_S / self.period_s)))
        out: dict[str, Any] = {
            "scenario": self.scenario.name,
            "cycles": int(k),
            "t_end_s": float(t[-1]) if k else 0.0,
            "contact_onset_s": None,
            "peak_force_n": 0.0,
            "force_duration_ms": 0.0,
            "tcp_speed_at_onset_m_s": None,
            "truth_link": None,
            "brake_applied_s": self.brake_applied_s,
            "brake_reason": self.brake_reason,
            "heartbeat_lost_s": self.heartbeat_lost_s,
            "daemon_heartbeats": self.daemon_heartbeats,
            "stop_received_s": self.stop_received_s,
            "stops_received": self.stops_received,
            "invalid_frames": dict(self.invalid_frames),
            "obey_stop": self.scenario.obey_stop,
            "bus_errors": {op: int(self.bus_errors[op]) for op in ("recv", "send")},
            "bus_error_onsets": self.bus_error_onsets,
            "bus_error_last": self.bus_error_last,
            "frames_lost": int(self.frames_lost),
            "payload_frames_sent": self.payload_frames_sent,
            "speed_requests": self.speed_requests,
            "speed_scale_end": self.speed_scale,
            "true_plant": self.scenario.plant is not None,
            "stop_category": self.stop_category,
            "release_mode": self.release_mode,
            "release_asked_s": self.release_asked_s,
            "release_started_s": self.release_started_s,
            "episodes": [],
        }
        force = self._force[:k].max(axis=1) if self._force.shape[1] else np.zeros(k)
        for i, (a, b) in enumerate(episodes):
            seg = force[a:b]
            which = int(np.argmax(self._force[a:b].max(axis=0)))
            ep = {
                "onset_s": float(t[a]),
                "end_s": float(t[b - 1]),
                "contact": self.contacts.names[which],
                "peak_force_n": float(seg.max()),
                "force_duration_ms": float(
                    np.count_nonzero(seg > CONTACT_FORCE_THRESHOLD_N) * self.period_s * 1e3
                ),
                "tcp_speed_at_onset_m_s": float(self._tcp_speed[a - 1 if a else 0]),
                "link": int(self.contacts.link[which]),
                "contact_kind": self.contacts.kind[which],
            }
            tau = np.abs(self._tau_ext[a:b]).max(axis=0)
            over = np.nonzero(tau > self._isolation * self._thresholds)[0]
            ep["truth_link"] = int(over[-1]) + 1 if over.size else None
            ep["peak_tau_ext_nm"] = [round(float(x), 3) for x in tau]
            out["episodes"].append(ep)
            if i == 0:
                for key in (
                    "peak_force_n",
                    "force_duration_ms",
                    "tcp_speed_at_onset_m_s",
                    "truth_link",
                ):
                    out[key] = ep[key]
                out["contact_onset_s"] = ep["onset_s"]
        return out


def _episodes(active: np.ndarray, gap_cycles: int) -> list[tuple[int, int]]:
    """[start, end) index ranges of True runs, runs separated by < gap_cycles merged."""
    idx = np.flatnonzero(active)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) > gap_cycles + 1)
    starts = np.concatenate(([idx[0]], idx[breaks + 1]))
    ends = np.concatenate((idx[breaks], [idx[-1]])) + 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))
