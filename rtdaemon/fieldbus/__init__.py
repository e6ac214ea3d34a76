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

__all__ = ["open_fieldbus", "own_frame_ids"]


def open_fieldbus(
    cfg: Config,
    bus: Any,
    *,
    codec: FrameCodec,
    log_frame: Callable[[Any], None] | None,
    motor_position_rad: np.ndarray,
    log_frames: Callable[[list[Any]], None] | None = None,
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
            log_frames=log_frames,
            kernels=cfg.cycle.kernels,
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
            log_frames=log_frames,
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


def own_frame_ids(cfg: Config) -> tuple[frozenset[int], frozenset[int]] | None:
    """For a profile on CAN other than the native frame set: the identifiers only the daemon
    sends and those its STOP goes out on, so a replay of its bus log tells the daemon's frames
    from the devices' without knowing the profile; None for the native frame set (its codec
    says them)."""
    if cfg.bus.profile == "cia402":
        from rtdaemon.fieldbus import cia402

        return cia402.own_frame_ids(cfg), cia402.stop_frame_ids(cfg)
    return None
