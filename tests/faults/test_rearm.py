"""Re-arm only after the cause is gone: for each cause, refused (with the reason) while it
lasts and for REARM_CLEAN_S after, granted then, and never by itself."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from faultrig import raise_in_residual_step  # noqa: E402

from drivers import DaqStatus, DriveStatus, default_codec  # noqa: E402
from rtdaemon.audit import read_events  # noqa: E402
from rtdaemon.cycle.clock import LockstepClock  # noqa: E402
from rtdaemon.cycle.faults import REARM_CLEAN_S, FaultCode  # noqa: E402
from rtdaemon.cycle.loop import State  # noqa: E402
from rtdaemon.fieldbus.bus_errors import CAN_ERR  # noqa: E402

CODEC = default_codec()


class _Switch:
    """A fault that lasts while ``on``."""

    def __init__(self) -> None:
        self.on = True


def _passthrough(_c: int, i: int, d: bytes) -> list[tuple[int, bytes]]:
    return [(i, d)]


def _setup(cause: str, sw: _Switch) -> dict[str, Any]:
    if cause == "DRIVE_FAULT":

        def inject(rig: Any) -> bool:
            rig.arm.drive_status[4] = DriveStatus.FAULT if sw.on else rig.arm.drive_status[4]
            return False

        return {"tamper": _passthrough, "injectors": (inject,)}
    if cause == "SENSOR_FAULT":

        def inject(rig: Any) -> bool:
            if sw.on:
                rig.arm.daq_status = DaqStatus.SENSOR_FAULT
            return False

        return {"tamper": _passthrough, "injectors": (inject,)}
    if cause == "BAD_FRAMES":

        def tamper(c: int, i: int, d: bytes) -> list[tuple[int, bytes]]:
            return [(i, d), (i, d)] if sw.on and i == CODEC.encoder_ids[0] and c > 20 else [(i, d)]

        return {"tamper": tamper}
    if cause == "BUS_ERROR":

        def inject(rig: Any) -> bool:
            if sw.on and rig.arm.cycle > 20 and getattr(rig, "_sent", -1) != rig.arm.cycle:
                rig._sent = rig.arm.cycle
                rig.arm_bus.send(
                    can.Message(
                        arbitration_id=CAN_ERR.BUSOFF,
                        is_error_frame=True,
                        is_extended_id=False,
                        data=bytes(8),
                    )
                )
            return False

        return {"injectors": (inject,)}
    if cause == "IMPLAUSIBLE":

        def tamper(c: int, i: int, d: bytes) -> list[tuple[int, bytes]]:
            if sw.on and i == CODEC.torque_fd_id and c > 20:
                x = CODEC.decode(i, d)
                t = np.array(x.values)
                t[6] = 70.0
                return list(CODEC.encode_torques(t, x.status_nibble, x.alive_counter, fd=True))
            return [(i, d)]

        return {"tamper": tamper}
    if cause == "FRAME_MISSING":

        def tamper(c: int, i: int, d: bytes) -> list[tuple[int, bytes]]:
            return [] if sw.on and i == CODEC.encoder_ids[6] and c > 20 else [(i, d)]

        return {"tamper": tamper}
    if cause == "DEADLINE_MISS":

        class Late(LockstepClock):
            def wait_next_cycle(self) -> float:
                super().wait_next_cycle()
                return 0.0025 if sw.on and self.cycle > 20 else 0.0

        return {"clock": Late}
    if cause == "INTERNAL_ERROR":

        def setup(rig: Any) -> None:
            raise_in_residual_step(
                rig, lambda: sw.on and rig.clock.cycle > 20, ZeroDivisionError("injected")
            )

        return {"setup": setup}
    if cause == "BUS_ERROR_SELF_TEST":
        return {"err_filter_mask": 0}
    raise AssertionError(cause)


#: cause, what the refusal says while the cause lasts
CAUSES = [
    ("DRIVE_FAULT", "drive j5 reports FAULT, not OPERATION_ENABLED"),
    ("SENSOR_FAULT", "DAQ status 3, not OK"),
    ("BAD_FRAMES", "BAD_FRAMES: a rejected frame 0 cycles ago"),
    ("BUS_ERROR", "BUS_ERROR: a bus error (error frame, failed send or receive) 0 cycles ago"),
    ("IMPLAUSIBLE", "not every source delivered a valid frame"),
    ("FRAME_MISSING", "not every source delivered a valid frame"),
    ("DEADLINE_MISS", "DEADLINE_MISS: a deadline miss 0 cycles ago"),
    ("INTERNAL_ERROR", "INTERNAL_ERROR: an internal error 0 cycles ago"),
    ("BUS_ERROR_SELF_TEST", "error frames not enabled"),
]


@pytest.mark.parametrize("cause,while_present", CAUSES, ids=[c[0] for c in CAUSES])
def test_rearm_refused_while_the_cause_lasts_then_granted(fault_rig, cause, while_present):
    sw = _Switch()
    r = fault_rig(**_setup(cause, sw))
    r.run(60)
    loop = r.loop
    assert loop.state is State.STOPPED
    expected = FaultCode.BUS_ERROR if cause == "BUS_ERROR_SELF_TEST" else FaultCode[cause]
    assert loop.trips[0].fault is expected
    ok, why = loop.rearm("test")
    assert not ok and while_present in why, why

    # the cause goes away; the daemon stays latched, and the re-arm waits for clean cycles
    sw.on = False
    if cause == "DRIVE_FAULT":
        r.arm.drive_status[4] = DriveStatus.QUICK_STOP_ACTIVE
        r.run(3)
        ok, why = loop.rearm("test")
        assert not ok and "QUICK_STOP_ACTIVE, not OPERATION_ENABLED" in why, why
        r.arm.drive_status[4] = DriveStatus.OPERATION_ENABLED
    if cause == "SENSOR_FAULT":
        r.arm.daq_status = DaqStatus.OK
    if cause == "BUS_ERROR_SELF_TEST":
        r.tap.socket.mask = 0x1FFFFFFF  # error frames requested now
    clean = loop.faults.rearm_clean_cycles
    assert clean == round(REARM_CLEAN_S / r.cfg.cycle.period_s)
    r.run(clean // 2)
    assert loop.state is State.STOPPED
    ok, why = loop.rearm("test")
    if cause != "BUS_ERROR_SELF_TEST":
        assert not ok and f"needs {clean} clean cycles" in why, why
    r.run(clean)
    assert loop.state is State.STOPPED  # nothing re-arms by itself
    ok, why = loop.rearm("test")
    assert ok, why
    r.run(20)
    assert loop.state is State.ARMED and len(loop.trips) == 1
    r.close()
    events, _ = read_events(r.trail.run_dir)
    refused = [e for e in events if e["event"] == "rearm_refused"]
    assert refused and while_present in refused[0]["reason"]
    assert [e["event"] for e in events].count("rearm") == 1
