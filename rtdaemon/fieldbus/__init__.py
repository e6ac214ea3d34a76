"""The fieldbus as the cycle sees it: one small interface, and its profiles.

:mod:`.interface` is the interface (:class:`~.interface.Fieldbus`, :class:`~.interface.SourceBook`)
the loop talks to; :func:`open_fieldbus` builds the profile ``bus.profile`` names. :mod:`.native`
is the first profile: this project's DBC frame set on python-can (SYNC, sensor frames, STOP,
heartbeats), its frames checked and kept by :mod:`.collect`. Every exception a transport raises
stays inside this room and comes out as evidence for the fault judge, never as an exception
into the loop. :mod:`.bus_errors` decodes SocketCAN error frames; :mod:`.budget` computes the
worst-case bus time of one cycle.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from drivers import FrameCodec
from rtdaemon.config import Config
from rtdaemon.core.plausibility import PlausibilityBounds
from rtdaemon.fieldbus.interface import Fieldbus

__all__ = ["open_fieldbus"]


def open_fieldbus(
    cfg: Config,
    bus: Any,
    *,
    codec: FrameCodec,
    log_frame: Callable[[Any], None] | None,
    motor_position_rad: np.ndarray,
    motor_velocity_rad_s: np.ndarray,
    torque_nm: np.ndarray,
    plausibility: PlausibilityBounds,
) -> Fieldbus:
    """The fieldbus of ``cfg.bus.profile`` on the transport ``bus`` (a python-can bus for the
    CAN profiles), decoding into the given arrays (the θ→q estimator's input buffer)."""
    profile = cfg.bus.profile
    if profile == "native":
        from rtdaemon.fieldbus.native import NativeFieldbus

        return NativeFieldbus(
            bus,
            codec,
            fd=cfg.bus.fd,
            log_frame=log_frame,
            motor_position_rad=motor_position_rad,
            motor_velocity_rad_s=motor_velocity_rad_s,
            torque_nm=torque_nm,
            plausibility=plausibility,
        )
    if profile == "cia402":
        from rtdaemon.fieldbus.cia402 import Cia402Fieldbus

        return Cia402Fieldbus(
            cfg,
            bus,
            log_frame=log_frame,
            motor_position_rad=motor_position_rad,
            motor_velocity_rad_s=motor_velocity_rad_s,
            torque_nm=torque_nm,
            plausibility=plausibility,
        )
    if profile == "ethercat":
        # pysoem opens bus.channel itself (a raw socket): the CAN bus ``bus`` is not used,
        # only closed with the profile
        from rtdaemon.fieldbus.ethercat import EthercatFieldbus

        return EthercatFieldbus(
            cfg,
            bus=bus,
            log_frame=log_frame,
            motor_position_rad=motor_position_rad,
            motor_velocity_rad_s=motor_velocity_rad_s,
            torque_nm=torque_nm,
            plausibility=plausibility,
        )
    raise ValueError(f"bus.profile {profile!r} has no fieldbus")  # the config refuses it first
