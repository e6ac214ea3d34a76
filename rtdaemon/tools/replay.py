"""Replay a recorded bus log through the daemon's own cycle and reproduce its decisions.

A log (a run directory's ``frames.bin``, a ``.blf``, or anything ``can.LogReader`` reads) is
played into an unchanged :class:`~rtdaemon.cycle.loop.CycleLoop` on a :class:`LogReplayBus` under a
:class:`~rtdaemon.cycle.clock.LockstepClock`: the same collector, fault monitor, θ→q, observers and
detector as the live run, so a lockstep-recorded run trips in the same cycle with the same
joints and link, and sends byte-identical STOP frames.

How cycles are delimited. The daemon's own frames (SYNC, STOP, its heartbeat) are told from
the others by direction when the log has it (any non-error frame with ``is_rx`` False), else by
identifier: the daemon's trail logs the frames it sent with python-can's default ``is_rx=True``
(``frames.bin`` and its BLF have no direction), so for the daemon's own logs the ids decide.
Error frames are never the daemon's own: a SocketCAN error frame's id is its error class, and
``CAN_ERR_BUSERROR`` is 0x080, the SYNC id. Recorded cycle *k* is everything from the *k*-th
daemon SYNC up to the next one; its received frames (error frames included: ``can.player``
skips them by default, the replay keeps them and the loop counts them) are released when the
replaying daemon sends its *k*-th SYNC. Received frames before the first SYNC join cycle 0.

Cycles map by order, not by value: a SYNC's cycle field is the live cycle modulo 2^16, and a
realtime run that skipped cycles after an overrun has gaps in it, while the replaying daemon
numbers its cycles 0, 1, 2, ... . Every cycle number this module reports is an order index into
the log's SYNCs; ``original_stops`` gives the STOP frames' own 16-bit cycle fields too, and maps
each back to the order index of the SYNC it names.

Limits (also in the result's ``notes``):

* Time is simulated: receive times are ``cycle * period``, lateness is zero. Data faults (CRC,
  length, counter, missing and duplicate frames, error frames, drive and DAQ status, foreign
  master frames in a log with direction) reproduce; timing faults of a realtime run
  (DEADLINE_MISS, STALE_DATA from late frames) do not.
* A frame that arrived after a live cycle's collection deadline is logged in the next cycle,
  and the replay delivers it there too, as the live run saw it. Frames the trail dropped
  (``frames_dropped`` in the shutdown event) are missing from the log: the replay sees a
  missing frame where the live run did not, so it reports the count as a warning.
* Operator re-arms are not replayed: after its first trip the replay stays latched.
* A log without direction cannot tell a foreign master's SYNC or STOP from the daemon's own:
  both delimit cycles. (The daemon marking its sent frames ``is_rx=False`` would lift this.)
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Literal

import can
import numpy as np

from drivers import FrameCodec, FrameStatus, StopReason, default_codec
from rtdaemon.audit import AuditTrail
from rtdaemon.config import Config, frame_codec
from rtdaemon.cycle.clock import LockstepClock
from rtdaemon.cycle.faults import FaultCode
from rtdaemon.cycle.loop import TRACE_EXTRA_FIELDS, CycleLoop
from rtdaemon.tools.logcheck import check_log

__all__ = [
    "IncompleteLogError",
    "LogReadError",
    "LogReplayBus",
    "ReplayRun",
    "add_replay_parser",
    "cmd_replay",
    "read_log",
    "replay_log",
    "run_replay",
]

Direction = Literal["auto", "flags", "ids"]

#: run-directory files read, in order of preference (frames.bin is the authoritative log)
_RUN_DIR_LOGS = ("frames.bin", "frames.blf", "frames.recovered.blf")


class IncompleteLogError(ValueError):
    """A log that is not whole (:func:`rtdaemon.tools.logcheck.check_log`), not replayed."""

    def __init__(self, path: str | Path, completeness: dict[str, Any]) -> None:
        super().__init__(f"{path}: the log is not whole: " + "; ".join(completeness["missing"]))
        self.path = Path(path)
        self.completeness = completeness


class LogReadError(ValueError):
    """A log that cannot be read or holds no cycle of this frame set; names the file."""

    def __init__(self, path: str | Path, why: str) -> None:
        super().__init__(f"{path}: {why}")
        self.path = Path(path)
        self.why = why


def read_log(path: str | Path) -> list[can.Message]:
    """Every frame of a run directory (``frames.bin``, else its BLF) or of a log file.

    :raises LogReadError: missing, unreadable or corrupt file (the reader's error is chained).
    """
    path = Path(path)
    msgs = _read_any(path)
    if not msgs:
        raise LogReadError(path, "no frames in this log (empty, or not a CAN log)")
    return msgs


def _read_any(path: Path) -> list[can.Message]:
    try:
        if path.is_dir():
            if (path / "frames.bin").exists():
                from rtdaemon.audit import read_frames, records_to_messages

                return list(records_to_messages(read_frames(path)))
            for name in _RUN_DIR_LOGS[1:]:
                if (path / name).exists():
                    return _read_file(path / name)
            raise LogReadError(path, f"no {' / '.join(_RUN_DIR_LOGS)} in this directory")
        if not path.exists():
            raise LogReadError(path, "no such file")
        return _read_file(path)
    except LogReadError:
        raise
    except Exception as exc:  # readers raise OSError, BLFParseError, struct.error, ValueError...
        raise LogReadError(path, f"unreadable log ({type(exc).__name__}: {exc})") from exc


def _read_file(path: Path) -> list[can.Message]:
    # BLFReader directly for .blf (the common case); LogReader picks asc/csv/log/trc/mf4 by suffix
    reader = can.BLFReader(path) if path.suffix.lower() == ".blf" else can.LogReader(path)
    try:
        return list(reader)
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()


class LogReplayBus(can.BusABC):
    """A bus that answers the replaying daemon's SYNCs with a recorded log's cycles.

    :param messages: the log, in recorded order.
    :param direction: ``"flags"``: a frame is the daemon's own iff ``is_rx`` is False;
        ``"ids"``: iff its id is the SYNC, STOP or daemon heartbeat id; ``"auto"``: flags when
        any non-error frame of the log has ``is_rx`` False, else ids (see the module docstring).
    :ivar rx_cycles: received frames of each recorded cycle, released one cycle per SYNC sent.
    :ivar tx_cycles: the daemon's own frames of each recorded cycle (for comparison).
    :ivar sync_fields: each recorded SYNC's 16-bit cycle field, by order.
    :ivar sent: ``(cycle index, message)`` for every frame the replaying daemon sent; the index
        is the recorded cycle its last SYNC released (-1 before its first SYNC).
    """

    #: a profile that configures devices at start-up (cia402) skips that on a replay: the
    #: recorded run did it, and its log starts at the first SYNC
    replay = True

    def __init__(
        self,
        messages: Iterable[can.Message],
        *,
        codec: FrameCodec | None = None,
        direction: Direction = "auto",
        channel: str = "replay",
        can_filters: can.typechecking.CanFilters | None = None,
        own_ids: frozenset[int] | None = None,
        stop_ids: frozenset[int] | None = None,
        **kwargs: object,
    ) -> None:
        self.codec = codec or default_codec()
        msgs = list(messages)
        c = self.codec
        self.daemon_ids = frozenset({c.sync_id, c.stop_id, c.heartbeat_ids[c.daemon_node_id]})
        #: the STOP's identifiers (the native frame set's STOP; the profile's, see for_profile)
        self.stop_ids: frozenset[int] = frozenset({c.stop_id})
        if own_ids is not None:
            self.daemon_ids = own_ids
        if stop_ids is not None:
            self.stop_ids = stop_ids
        if direction == "auto":
            direction = (
                "flags" if any(not m.is_rx and not m.is_error_frame for m in msgs) else "ids"
            )
        if direction not in ("flags", "ids"):
            raise ValueError(f"direction must be 'auto', 'flags' or 'ids', got {direction!r}")
        self.direction: Direction = direction
        self.rx_cycles: list[list[can.Message]] = []
        self.tx_cycles: list[list[can.Message]] = []
        self.sync_fields: list[int | None] = []
        preamble: list[can.Message] = []
        for m in msgs:
            if self.is_daemon_frame(m):
                if m.arbitration_id == c.sync_id:
                    # a CiA 301 SYNC (0 or 1 byte) decodes as no cycle field: None
                    d = c.decode(m.arbitration_id, m.data)
                    self.sync_fields.append(
                        int(d.values[0]) if d.status is FrameStatus.OK else None
                    )
                    self.rx_cycles.append([])
                    self.tx_cycles.append([])
                if self.tx_cycles:
                    self.tx_cycles[-1].append(m)
                # the daemon's STOP / heartbeat before its first SYNC: nothing to release
            elif self.rx_cycles:
                self.rx_cycles[-1].append(m)
            else:
                preamble.append(m)
        if self.rx_cycles:
            self.rx_cycles[0][:0] = preamble
        self.preamble_frames = len(preamble)
        self.n_frames = len(msgs)
        self.sent: list[tuple[int, can.Message]] = []
        self.syncs_sent = 0
        #: SYNCs the replaying daemon sent after the log's last cycle (released nothing)
        self.syncs_beyond_log = 0
        self.frames_released = 0
        self._queue: collections.deque[can.Message] = collections.deque()
        self.channel_info = f"replay of {len(self.rx_cycles)} recorded cycles"
        self._can_protocol = (
            can.CanProtocol.CAN_FD if any(m.is_fd for m in msgs) else can.CanProtocol.CAN_20
        )
        super().__init__(channel, can_filters=can_filters, **kwargs)
        self.channel = channel

    @property
    def n_cycles(self) -> int:
        """Recorded cycles (daemon SYNCs in the log)."""
        return len(self.rx_cycles)

    @property
    def exhausted(self) -> bool:
        """Every recorded cycle has been released."""
        return self.syncs_sent >= len(self.rx_cycles)

    def is_daemon_frame(self, msg: can.Message) -> bool:
        """Whether ``msg`` was sent by the recording daemon (decides the cycle boundaries)."""
        if msg.is_error_frame or msg.is_remote_frame:
            return False
        if self.direction == "flags":
            return not msg.is_rx
        return not msg.is_extended_id and msg.arbitration_id in self.daemon_ids

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if (
            msg.arbitration_id == self.codec.sync_id
            and not msg.is_error_frame
            and not msg.is_remote_frame
        ):
            k = self.syncs_sent
            self.syncs_sent += 1
            if k < len(self.rx_cycles):
                frames = self.rx_cycles[k]
                # frames the loop did not drain stay ahead of these, as late frames on a bus do
                self._queue.extend(frames)
                self.frames_released += len(frames)
            else:
                self.syncs_beyond_log += 1
        self.sent.append((self.syncs_sent - 1, msg))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # Never blocks: in lockstep everything of a cycle is released at its SYNC.
        if self._queue:
            return self._queue.popleft(), False
        return None, False

    def sent_of_kind(self, can_id: int) -> list[tuple[int, can.Message]]:
        """``(cycle index, message)`` of the replaying daemon's frames with ``can_id``."""
        return [(k, m) for k, m in self.sent if m.arbitration_id == can_id]

    def recorded_of_kind(self, can_id: int) -> list[tuple[int, can.Message]]:
        """``(cycle index, message)`` of the recorded daemon's frames with ``can_id``."""
        return [
            (k, m) for k, tx in enumerate(self.tx_cycles) for m in tx if m.arbitration_id == can_id
        ]


@dataclasses.dataclass
class ReplayRun:
    """A finished replay: the loop and bus (for tests and tools) and the JSON result."""

    loop: CycleLoop
    bus: LogReplayBus
    result: dict[str, Any]
    run_dir: Path | None = None


def _joints(mask: int) -> list[int]:
    return [j + 1 for j in range(16) if mask >> j & 1]


def _reason_name(code: int) -> str:
    try:
        return StopReason(code).name
    except ValueError:
        return f"UNKNOWN_{code}"


def original_stops(bus: LogReplayBus) -> list[dict[str, Any]]:
    """The recorded STOP frames, one entry per run of identical (cycle field, reason, mask).

    ``trip_cycle`` is the order index of the latest recorded SYNC at or before the STOP whose
    cycle field equals the STOP's (the cycle the decision was taken in), or None.
    """
    codec = bus.codec
    out: list[dict[str, Any]] = []
    if bus.stop_ids != {codec.stop_id}:
        return _profile_stops(bus)
    for k, msg in bus.recorded_of_kind(codec.stop_id):
        d = codec.decode(msg.arbitration_id, msg.data)
        if d.status is not FrameStatus.OK:
            key: tuple = ("invalid", d.status.name)
        else:
            # (reason, mask, cycle field); a 4th value, the reaction byte (drivers.tables),
            # changes within one trip (the release asked once the kind is known): listed
            key = tuple(int(v) for v in d.values[:3])
        reaction = int(d.values[3]) if d.status is FrameStatus.OK and len(d.values) > 3 else None
        if out and out[-1]["_key"] == key:
            out[-1]["count"] += 1
            out[-1]["last_log_cycle"] = k
            seen = out[-1].get("reactions")
            if reaction is not None and seen is not None and (not seen or seen[-1] != reaction):
                seen.append(reaction)
            continue
        entry: dict[str, Any] = {"_key": key, "first_log_cycle": k, "last_log_cycle": k, "count": 1}
        if key[0] == "invalid":
            entry.update(valid=False, status=d.status.name)
        else:
            reason, mask, field = key
            trip = next((j for j in range(k, -1, -1) if bus.sync_fields[j] == field), None)
            entry.update(
                valid=True,
                cycle_field=field,
                trip_cycle=trip,
                reason=_reason_name(reason),
                reason_code=reason,
                joint_mask=mask,
                joints=_joints(mask),
                reactions=[] if reaction is None else [reaction],
            )
        out.append(entry)
    return out


def _profile_stops(bus: LogReplayBus) -> list[dict[str, Any]]:
    """A profile whose STOP carries no reason, mask or cycle (cia402: the quick-stop
    controlword to every drive): one entry per run of consecutive cycles with STOP frames, the
    trip cycle the first of them (the STOP goes out in the cycle the trip is decided in)."""
    out: list[dict[str, Any]] = []
    cycles = sorted(
        {k for k, tx in enumerate(bus.tx_cycles) for m in tx if m.arbitration_id in bus.stop_ids}
    )
    for k in cycles:
        if out and out[-1]["last_log_cycle"] == k - 1:
            out[-1]["last_log_cycle"] = k
            out[-1]["count"] += 1
            continue
        out.append(
            {
                "_key": k,
                "first_log_cycle": k,
                "last_log_cycle": k,
                "count": 1,
                "valid": True,
                "trip_cycle": k,
                "reason": None,
                "joint_mask": None,
            }
        )
    return out


def _differ(recorded: Any, replayed: Any) -> bool:
    """Recorded against replayed; a recorded None field (a STOP that carries no reason or
    mask, cia402) is not compared."""
    if isinstance(recorded, dict) and isinstance(replayed, dict):
        return any(v is not None and replayed.get(k) != v for k, v in recorded.items())
    return bool(recorded != replayed)


def _first_stop_frame(bus: LogReplayBus, recorded: bool) -> tuple[int, can.Message] | None:
    """The first STOP frame the recorded (or the replaying) daemon sent, by the STOP ids."""
    if recorded:
        frames = [(k, m) for k, tx in enumerate(bus.tx_cycles) for m in tx]
    else:
        frames = bus.sent
    return next(((k, m) for k, m in frames if m.arbitration_id in bus.stop_ids), None)


def for_profile(cfg: Config) -> dict[str, Any]:
    """LogReplayBus arguments for ``cfg``'s fieldbus: the daemon's own ids and the STOP's
    (:func:`rtdaemon.fieldbus.own_frame_ids`; the native frame set's from its codec)."""
    from rtdaemon.fieldbus import own_frame_ids

    ids = own_frame_ids(cfg)
    return {} if ids is None else {"own_ids": ids[0], "stop_ids": ids[1]}


def run_replay(
    log: Sequence[can.Message] | LogReplayBus,
    cfg: Config,
    *,
    out_dir: str | Path | None = None,
    name: str = "replay",
    direction: Direction = "auto",
    start_latched: bool | str = False,
    latched_reason: StopReason = StopReason.INTERNAL_ERROR,
) -> ReplayRun:
    """Replay a log (its messages, or a :class:`LogReplayBus` made of them) through a
    :class:`CycleLoop` in lockstep, one cycle per recorded SYNC.

    :param out_dir: if given, the replay writes its own audit trail under it.
    :param direction: how to find the daemon's own frames (:class:`LogReplayBus`); ignored
        when ``log`` is already a bus.
    :param start_latched: start STOPPED, as a live run that came up latched did (its start
        event says so, and with which STOP reason: ``latched_reason``; :func:`replay_log`
        reads both).
    """
    from rtdaemon.config import replace

    # The replay owns its time: a realtime config would make the loop poll for a deadline
    # that never comes on a clock that only moves between cycles.
    if cfg.cycle.clock != "lockstep":
        cfg = replace(cfg, cycle=dataclasses.replace(cfg.cycle, clock="lockstep"))
    bus = (
        log
        if isinstance(log, LogReplayBus)
        else LogReplayBus(log, codec=frame_codec(cfg), direction=direction, **for_profile(cfg))
    )
    codec = bus.codec
    clock = LockstepClock(cfg.cycle.period_s)
    trail = None
    if out_dir is not None:
        trail = AuditTrail.from_config(
            cfg, name, parent_dir=out_dir, extra_fields=TRACE_EXTRA_FIELDS
        )
    loop = CycleLoop(
        cfg,
        bus,
        clock,
        trail,
        codec=codec,
        start_latched=start_latched,
        latched_reason=latched_reason,
    )
    try:
        loop.start()
        loop.run(n_cycles=bus.n_cycles)
    finally:
        loop.close()
        if trail is not None:
            trail.close()
        bus.shutdown()
    result = _result(name, loop, bus, cfg.cycle.period_s)
    return ReplayRun(loop, bus, result, trail.run_dir if trail is not None else None)


def _result(name: str, loop: CycleLoop, bus: LogReplayBus, period_s: float) -> dict[str, Any]:
    trips = [
        {
            "cycle": t.cycle,
            "t_s": round(t.t_s, 9),
            "reason": t.reason.name,
            "fault": t.fault.name,
            "joint_mask": t.joint_mask,
            "joints": (
                list(t.fields.get("joints", []))
                if t.fault is FaultCode.NONE
                else _joints(t.joint_mask)
            ),
            "link": t.fields.get("link"),
        }
        for t in loop.trips
    ]
    hit = next((t for t in loop.trips if t.reason is StopReason.COLLISION), None)
    first_sent = _first_stop_frame(bus, recorded=False)
    stop_cycle = first_sent[0] if first_sent is not None else None
    detected_cycle = hit.cycle if hit is not None else None
    scenario = {
        "name": name,
        "contact_onset_s": None,  # a log does not know when the contact began
        "detected_s": hit.t_s if hit is not None else None,
        "detection_delay_ms": None,
        "detected_cycle": detected_cycle,
        "joints": list(hit.fields.get("joints", [])) if hit is not None else [],
        "link": hit.fields.get("link") if hit is not None else None,
        "stop_sent_s": stop_cycle * period_s if stop_cycle is not None else None,
        "stop_cycle_lag": (
            stop_cycle - detected_cycle
            if stop_cycle is not None and detected_cycle is not None
            else None
        ),
        "peak_force_n": None,
        "force_duration_ms": None,
        # as in `rtdaemon simulate`: no ground truth in a log; fault trips by name
        "truth_link": None,
        "faults": [t.fault.name for t in loop.trips if t.reason is not StopReason.COLLISION],
    }
    orig = original_stops(bus)
    first_orig = next((s for s in orig if s.get("valid")), None)
    first_trip = loop.trips[0] if loop.trips else None
    # a STOP without reason or mask (cia402) is compared by its cycle alone
    bare = first_orig is not None and first_orig["reason"] is None
    agreement: dict[str, Any] = {
        "original_first_stop": (
            None
            if first_orig is None
            else {
                "trip_cycle": first_orig["trip_cycle"],
                "reason": first_orig["reason"],
                "joint_mask": first_orig["joint_mask"],
            }
        ),
        "replay_first_stop": (
            None
            if first_trip is None
            else {
                "trip_cycle": first_trip.cycle,
                "reason": first_trip.reason.name,
                "joint_mask": first_trip.joint_mask,
            }
        ),
    }
    # the STOP frames themselves: the first one's recorded cycle and bytes (reason, mask,
    # cycle field, alive counter, CRC), recorded against replayed
    rec_stop = _first_stop_frame(bus, recorded=True)
    rep_stop = _first_stop_frame(bus, recorded=False)
    agreement["original_first_stop_frame"] = (
        None
        if rec_stop is None
        else {
            "log_cycle": rec_stop[0],
            "data": bytes(rec_stop[1].data).hex()
            if bare
            else _renumbered(bus, rec_stop[1], rep_stop),
        }
    )
    agreement["replay_first_stop_frame"] = (
        None
        if rep_stop is None
        else {"log_cycle": rep_stop[0], "data": bytes(rep_stop[1].data).hex()}
    )
    agreement["differences"] = [
        f"{what}: recorded {agreement['original_' + key]}, replayed {agreement['replay_' + key]}"
        for what, key in (
            ("first trip (cycle, reason, joint mask)", "first_stop"),
            ("first STOP frame (cycle, bytes)", "first_stop_frame"),
        )
        if _differ(agreement["original_" + key], agreement["replay_" + key])
    ]
    agreement["same"] = not agreement["differences"]
    c = loop.collector
    return {
        "scenarios": [scenario],
        "trips": trips,
        "original_stops": [{k: v for k, v in s.items() if k != "_key"} for s in orig],
        "agreement": agreement,
        "cycles": loop.cycles_run,
        "recorded_cycles": bus.n_cycles,
        "frames_in_log": bus.n_frames,
        "frames_released": bus.frames_released,
        "direction": bus.direction,
        "final_state": loop.state.name,
        "frames_accepted": c.accepted,
        "frames_rejected": dict(c.rejected),
        "cycle_numbering": "order of the log's SYNCs from 0 (SYNC cycle fields are modulo 2^16)",
        "notes": [],
    }


def _renumbered(
    bus: LogReplayBus, recorded: can.Message, replayed: tuple[int, can.Message] | None
) -> str:
    """The recorded STOP's bytes (hex) as the replay would number them: the replaying daemon
    counts cycles from 0, a live run that started later or skipped cycles does not (the module
    docstring), so a recorded cycle field other than the replay's is re-encoded with the
    replay's, keeping reason, mask and alive counter, before the bytes are compared."""
    codec = bus.codec
    d = codec.decode(recorded.arbitration_id, recorded.data)
    if replayed is None or d.status is not FrameStatus.OK:
        return bytes(recorded.data).hex()
    mine = codec.decode(replayed[1].arbitration_id, replayed[1].data)
    reason, mask, field = (int(v) for v in d.values[:3])
    reaction = int(d.values[3]) if len(d.values) > 3 else 0  # the recorded reaction, kept
    if mine.status is not FrameStatus.OK or int(mine.values[2]) == field:
        return bytes(recorded.data).hex()
    return bytes(
        codec.encode_stop(reason, mask, int(mine.values[2]), d.alive_counter, reaction=reaction)
    ).hex()


def _run_start(path: Path) -> dict[str, Any]:
    from rtdaemon.audit import read_events

    if not (path / "events.jsonl").exists():
        return {}
    events, _ = read_events(path)
    return next((e for e in events if e.get("event") == "start"), {})


def _run_profile(path: Path) -> str | None:
    """The run's ``bus.profile`` from its start event (None: not said)."""
    return (_run_start(path).get("bus") or {}).get("profile")


def _run_fieldbus(path: Path) -> dict[str, Any]:
    return dict(_run_start(path).get("fieldbus") or {})


def _run_dir_facts(path: Path) -> dict[str, Any]:
    """What the run's own events say that the replay should honour or warn about."""
    from rtdaemon.audit import read_events

    if not path.is_dir():
        return {}
    events, _ = read_events(path)
    facts: dict[str, Any] = {}
    for e in events:
        kind = e.get("event")
        if kind == "start":
            facts["start_latched"] = bool(e.get("start_latched", False))
            if e.get("latched_reason") in StopReason.__members__:
                facts["latched_reason"] = StopReason[e["latched_reason"]]
            facts["config_sha256"] = e.get("config_sha256")
            frame_set = (e.get("software") or {}).get("frame_set") or {}
            facts["frame_set_sha256"] = frame_set.get("sha256")
        elif kind == "stop_sent" and "live_first_stop" not in facts:
            facts["live_first_stop"] = {
                "trip_cycle": e.get("trip_cycle", e.get("cycle")),
                "reason": e.get("reason"),
                "joint_mask": e.get("joint_mask"),
            }
        elif kind == "rearm":
            facts["rearms"] = facts.get("rearms", 0) + 1
        elif kind == "shutdown":
            audit = e.get("audit") or {}
            facts["frames_dropped"] = int(audit.get("frames_dropped", 0) or 0)
    return facts


def replay_log(
    log_path: str | Path,
    cfg: Config,
    *,
    out_dir: str | Path | None = None,
    direction: Direction = "auto",
    accept_incomplete: bool = True,
) -> dict[str, Any]:
    """Replay a run directory or a log file; the ``rtdaemon simulate`` JSON shape plus
    ``trips``, ``original_stops``, ``agreement`` and ``completeness``
    (:func:`rtdaemon.tools.logcheck.check_log`; see the module docstring).

    :param accept_incomplete: False: a log that is not whole is not replayed
        (:class:`IncompleteLogError`).
    :raises LogReadError: unreadable log, or no SYNC of this frame set in it.
    """
    path = Path(log_path)
    bus = LogReplayBus(
        read_log(path), codec=frame_codec(cfg), direction=direction, **for_profile(cfg)
    )
    # the file the frames came from (read_log's order of preference)
    source = (
        next((path / n for n in _RUN_DIR_LOGS if (path / n).exists()), path)
        if path.is_dir()
        else path
    )
    if bus.n_cycles == 0:
        bus.shutdown()
        run_dir = path if path.is_dir() else path.parent
        profile = _run_profile(run_dir)
        if profile not in (None, "native", "cia402"):
            # the run's own start event says what its log holds; the cycles of a profile
            # without this frame set's SYNC cannot be delimited (README, "Replay")
            raise LogReadError(
                path,
                f"a run of bus.profile {profile!r}: its log holds that profile's records "
                f"(the start event's fieldbus facts: {_run_fieldbus(run_dir)}), no SYNC of "
                "this frame set; replay reproduces runs of the native frame set only. "
                "The run's trace, events and report are whole (rtdaemon report)",
            )
        raise LogReadError(path, "no SYNC frame of this frame set: nothing to replay")
    # a log file inside a run directory (frames.blf, a copy cut short) is that run's log
    run_dir = path if path.is_dir() else path.parent
    facts = _run_dir_facts(run_dir) if (run_dir / "events.jsonl").exists() else {}
    completeness = check_log(path, log_cycles=bus.n_cycles, read_from=source)
    if not completeness.complete and not accept_incomplete:
        bus.shutdown()
        raise IncompleteLogError(path, completeness.as_dict())
    # a run directory's own log is named after the run, not "frames"
    name = (
        path.name
        if path.is_dir()
        else path.parent.name
        if path.stem.startswith("frames")
        else path.stem
    )
    run = run_replay(
        bus,
        cfg,
        out_dir=out_dir,
        name=name,
        start_latched=facts.get("start_latched", False),
        latched_reason=facts.get("latched_reason", StopReason.INTERNAL_ERROR),
    )
    result = run.result
    result["log"] = str(path)
    result["completeness"] = completeness.as_dict()
    _compare_with_events(result, facts.get("live_first_stop"), path)
    if run.run_dir is not None:
        result["replay_audit_dir"] = str(run.run_dir)
    notes = result["notes"]
    if facts.get("frames_dropped"):
        notes.append(
            f"the live trail dropped {facts['frames_dropped']} frames: the replay "
            "sees them as missing"
        )
    if facts.get("rearms"):
        notes.append(
            f"the live run was re-armed {facts['rearms']} time(s); the replay does "
            "not re-arm, so trips after the first are not reproduced"
        )
    if facts.get("config_sha256") and facts["config_sha256"] != cfg.sha256:
        notes.append("the config differs from the live run's (sha256): decisions may differ")
    if facts.get("frame_set_sha256") and facts["frame_set_sha256"] != bus.codec.frame_set.sha256:
        notes.append(
            "the frame set (bus.dbc) differs from the live run's (sha256): frames may "
            "be decoded otherwise than they were sent"
        )
    if cfg.cycle.clock != "lockstep":
        notes.append("realtime log replayed in simulated time: timing faults do not reproduce")
    return result


def _compare_with_events(result: dict[str, Any], live: dict[str, Any] | None, path: Path) -> None:
    """The run's events say what the live daemon decided even where its log is cut short:
    its first ``stop_sent`` (the live cycle mapped to the log's order through the trace)."""
    if live is None:
        return
    a = result["agreement"]
    cycle = live["trip_cycle"]
    run_dir = path if path.is_dir() else path.parent
    if cycle is not None and (run_dir / "trace.bin").exists():
        from rtdaemon.audit import read_trace

        rows = np.flatnonzero(read_trace(run_dir)[0]["cycle"] == int(cycle))
        cycle = int(rows[0]) if len(rows) else None
    a["live_first_stop"] = {
        "trip_cycle": cycle,
        "reason": live["reason"],
        "joint_mask": live["joint_mask"],
    }
    if a["live_first_stop"] != a["replay_first_stop"]:
        a["differences"].append(
            f"first trip of the live run (events.jsonl): "
            f"{a['live_first_stop']}, replayed {a['replay_first_stop']}"
        )
        a["same"] = False


# --------------------------------------------------------------------------- command line


def add_replay_parser(sub: Any) -> argparse.ArgumentParser:
    """``rtdaemon replay LOG --config C [--json FILE]`` on the CLI's subparsers."""
    p = sub.add_parser(
        "replay",
        help="replay a recorded bus log (run dir or .blf) through the daemon's decision path",
    )
    p.add_argument("log", help="a run directory (frames.bin) or a .blf / python-can log file")
    p.add_argument("--config", required=True, help="the config the log was recorded with")
    p.add_argument("--json", metavar="FILE", help="write the result as JSON ('-' for stdout)")
    p.add_argument(
        "--accept-incomplete",
        action="store_true",
        help="replay a log that is not whole (a cut BLF, a torn frames.bin, fewer "
        "cycles than the trace) instead of exiting 4",
    )
    p.set_defaults(func=cmd_replay)
    return p


def cmd_replay(args: argparse.Namespace) -> int:
    """Print a short summary. Exit 0: replayed, decisions as the live run's; 2: unreadable
    log (one line, the file); 4: the log is not whole (what is missing on stderr; not
    replayed unless ``--accept-incomplete``); 5: the replay decided otherwise than the live
    run (first trip's cycle, reason, joints, or its STOP frame's bytes)."""
    from rtdaemon.config import load_config
    from rtdaemon.tools.output import (
        EXIT_BAD_INPUT,
        EXIT_DIFFERS,
        EXIT_INCOMPLETE,
        EXIT_OK,
        write_json,
    )

    cfg = load_config(args.config)  # ConfigError: the CLI's main turns it into exit 2
    json_path = getattr(args, "json", None)
    try:
        result = replay_log(
            args.log, cfg, accept_incomplete=getattr(args, "accept_incomplete", False)
        )
    except LogReadError as err:
        print(f"rtdaemon: replay: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except IncompleteLogError as err:
        done = err.completeness
        print(
            f"rtdaemon: replay: {args.log}: the log is not whole, not replayed "
            "(--accept-incomplete to replay it anyway):\n"
            + "\n".join(f"  missing: {m}" for m in done["missing"]),
            file=sys.stderr,
        )
        if json_path:  # for a script: what is missing ("completeness"), beside exit 4
            write_json(json_path, {"log": str(args.log), "completeness": done})
        return EXIT_INCOMPLETE
    # with the JSON on stdout, the summary goes to stderr so the JSON stays parseable
    print(format_summary(result), file=sys.stderr if json_path == "-" else sys.stdout)
    if json_path:
        write_json(json_path, result)
    return EXIT_OK if result["agreement"]["same"] else EXIT_DIFFERS


def format_summary(result: dict[str, Any]) -> str:
    """A few lines for the terminal."""
    lines = [
        f"replay of {result.get('log', '?')}: {result['cycles']} cycles, "
        f"{result['frames_released']} frames released, final state "
        f"{result['final_state']}"
    ]
    rejected = result["frames_rejected"]
    if rejected:
        lines.append("  rejected: " + ", ".join(f"{k} {v}" for k, v in sorted(rejected.items())))
    for t in result["trips"]:
        where = f", link {t['link']}" if t.get("link") else ""
        lines.append(
            f"  trip at cycle {t['cycle']}: {t['reason']} ({t['fault']}), "
            f"joints {t['joints']}{where}"
        )
    if not result["trips"]:
        lines.append("  no trip")
    a = result["agreement"]
    o = a["original_first_stop"]
    lines.append(
        "  original first STOP: "
        + ("none" if o is None else f"cycle {o['trip_cycle']} {o['reason']}")
        + f"; {'same' if a['same'] else 'DIFFERENT'} in the replay"
    )
    lines.extend(f"  differs: {d}" for d in a.get("differences", []))
    done = result.get("completeness") or {"missing": [], "notes": []}
    lines.extend(f"  INCOMPLETE LOG: {m}" for m in done["missing"])
    lines.extend(f"  log: {n}" for n in done["notes"])
    lines.extend(f"  note: {n}" for n in result["notes"])
    return "\n".join(lines)
