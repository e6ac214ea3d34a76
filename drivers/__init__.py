"""What is on the wire, and only that: the frame set (DBC) and python-can plumbing.

The DBC (``config/dcra7.dbc``, or the one :mod:`drivers.frameset_gen` writes for another robot:
``rtdaemon frameset CONFIG``) is the single source of the frame set; :mod:`drivers.frameset`
compiles it, :mod:`drivers.codec` encodes and decodes with precompiled structs and the AUTOSAR
E2E Profile 1 trailer (:mod:`drivers.e2e`, :mod:`drivers.crc8`), :mod:`drivers.bus` opens a
python-can bus from explicit arguments only, :mod:`drivers.bustime` budgets a cycle's bus time.

This package imports neither ``rtdaemon`` nor ``sim_bus``; they import it.
"""

from drivers.bus import SUPPORTED_INTERFACES, make_message, open_bus
from drivers.bustime import FrameLoad, cycle_bus_time_s, cycle_frames, frame_bits_worst_case
from drivers.codec import Decoded, FrameCodec, codec_for_dbc, default_codec
from drivers.e2e import E2EP01Receiver, E2EP01Status, next_counter
from drivers.errors import (
    BusConfigError,
    DriversError,
    FrameError,
    FrameRejectedError,
    FrameSetError,
    FrameValueError,
)
from drivers.frameset import FrameKind, FrameSet, MessageLayout, load_frame_set
from drivers.status import FrameStatus
from drivers.tables import DaqStatus, DriveStatus, NmtState, SpeedRequestLevel, StopReason

__all__ = [
    "SUPPORTED_INTERFACES",
    "BusConfigError",
    "DaqStatus",
    "Decoded",
    "DriveStatus",
    "DriversError",
    "E2EP01Receiver",
    "E2EP01Status",
    "FrameCodec",
    "FrameError",
    "FrameKind",
    "FrameLoad",
    "FrameRejectedError",
    "FrameSet",
    "FrameSetError",
    "FrameStatus",
    "FrameValueError",
    "MessageLayout",
    "NmtState",
    "SpeedRequestLevel",
    "StopReason",
    "codec_for_dbc",
    "cycle_bus_time_s",
    "cycle_frames",
    "default_codec",
    "frame_bits_worst_case",
    "load_frame_set",
    "make_message",
    "next_counter",
    "open_bus",
]
