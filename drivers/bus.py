"""Open a python-can bus from explicit arguments only.

``can.Bus(...)`` merges ``~/can.conf``, ``/etc/can.conf``, ``~/.can``, ``~/.canrc`` and the
``CAN_INTERFACE`` / ``CAN_CHANNEL`` / ``CAN_BITRATE`` / ``CAN_CONFIG`` environment variables
into its arguments (``can.util.load_config``). A safety daemon must run on what its own config
says, so :func:`open_bus` never calls ``can.Bus``: it maps the interface name to the backend
class itself (a table mirroring ``can.interfaces.BACKENDS``, so an installed plugin cannot
shadow a name either) and instantiates that class with exactly the arguments given.

Backends:

* ``virtual``: in-process; ``fd`` selects the advertised protocol. No bitrate exists.
* ``inprocess``: this project's in-process channel without ``virtual``'s deep copy per frame
  (:mod:`drivers.inprocess`), for the lockstep rig and the cycle benchmark; not a config's
  ``bus.interface`` (nothing outside the process can be on it).
* ``socketcan``: ``channel`` is the netdev (``vcan0``, ``can0``). Error frames are requested
  (python-can's ``ignore_rx_error_frames=False`` sets ``CAN_RAW_ERR_FILTER`` to all error
  classes; the kernel delivers them as ``is_error_frame`` messages, and python-can only logs if
  the option cannot be set). Bitrates belong to the link (``ip link set can0 type can bitrate
  1000000 dbitrate 5000000 fd on``, the systemd link-setup unit), not to the socket.
* ``udp_multicast``: ``channel`` is the multicast group address; only inside an isolated
  network namespace (README, "Two processes"). It never delivers its own messages: the kernel's
  multicast loopback echo is filtered out (:func:`_without_own_echo`).

``bitrate`` / ``data_bitrate`` are validated here and passed to none of these backends: each
either has no bitrate or takes it from the link. They are in the signature so the config's
values flow through one place and a wrong combination (``data_bitrate`` without ``fd``) fails.
"""

from __future__ import annotations

import importlib
import os
import time
from typing import Any

import can

from drivers.errors import BusConfigError

__all__ = ["SUPPORTED_INTERFACES", "make_message", "open_bus", "open_configured_bus"]

#: interface name -> (module, class), as in python-can's ``can.interfaces.BACKENDS``.
_BACKENDS: dict[str, tuple[str, str]] = {
    "inprocess": ("drivers.inprocess", "InProcessBus"),
    "socketcan": ("can.interfaces.socketcan", "SocketcanBus"),
    "udp_multicast": ("can.interfaces.udp_multicast", "UdpMulticastBus"),
    "virtual": ("can.interfaces.virtual", "VirtualBus"),
}
SUPPORTED_INTERFACES: tuple[str, ...] = tuple(sorted(_BACKENDS))


def _backend_class(interface: str) -> type[can.BusABC]:
    try:
        module_name, class_name = _BACKENDS[interface]
    except KeyError:
        raise BusConfigError(
            f"interface {interface!r} not supported (supported: {', '.join(SUPPORTED_INTERFACES)})"
        ) from None
    try:
        cls = getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as error:
        raise BusConfigError(
            f"interface {interface!r}: cannot load {module_name}.{class_name}: {error}"
        ) from error
    return _without_own_echo(cls) if interface == "udp_multicast" else cls


def _without_own_echo(base: type[can.BusABC]) -> type[can.BusABC]:
    """python-can's udp_multicast, minus the datagrams this bus sent itself.

    Two processes on one host need multicast loopback, and Linux then hands every datagram back
    to the sending socket too: the daemon would read its own SYNC as another master's (a
    FOREIGN_MASTER fault at cycle 0) and the simulator would parse its own frames every cycle.
    The packed message carries no direction flag, only ``channel``: each bus stamps what it
    sends with a token of its own there, and drops what comes back with that token. Frames of
    other senders get the multicast group as their channel.
    """

    # mypy cannot take a base class that is a run-time value (the backend loaded by name)
    class UdpMulticastWithoutEcho(base):  # type: ignore[misc, valid-type]
        def __init__(self, channel: str, **kwargs: Any) -> None:
            super().__init__(channel, **kwargs)
            self._group = channel
            self._token = f"{channel}#{os.getpid()}:{id(self):x}"

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            old = msg.channel
            msg.channel = self._token
            try:
                super().send(msg, timeout)
            finally:
                msg.channel = old

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            end = None if timeout is None else time.monotonic() + timeout
            while True:
                msg, filtered = super()._recv_internal(timeout)
                if msg is None:
                    return None, filtered
                if msg.channel != self._token:
                    msg.channel = self._group
                    return msg, filtered
                if end is not None:  # our own echo: wait on for the rest of the timeout
                    timeout = max(0.0, end - time.monotonic())

    UdpMulticastWithoutEcho.__name__ = f"{base.__name__}WithoutEcho"
    return UdpMulticastWithoutEcho


def _check_rates(fd: bool, bitrate: int | None, data_bitrate: int | None) -> None:
    for name, rate in (("bitrate", bitrate), ("data_bitrate", data_bitrate)):
        if rate is not None and (not isinstance(rate, int) or isinstance(rate, bool) or rate <= 0):
            raise BusConfigError(f"{name} must be a positive int in bit/s, got {rate!r}")
    if data_bitrate is not None and not fd:
        raise BusConfigError("data_bitrate given but fd is False (classical CAN has one rate)")
    if data_bitrate is not None and bitrate is not None and data_bitrate < bitrate:
        raise BusConfigError(f"data_bitrate {data_bitrate} below bitrate {bitrate}")


def open_bus(
    interface: str,
    channel: str,
    *,
    fd: bool,
    bitrate: int | None = None,
    data_bitrate: int | None = None,
    receive_own_messages: bool = False,
    **extra: Any,
) -> can.BusABC:
    """Open ``interface`` on ``channel`` with exactly these arguments (no config files, no env).

    :param fd: carry CAN FD frames (socketcan: ``CAN_RAW_FD_FRAMES``).
    :param extra: backend keyword arguments passed verbatim (e.g. ``rx_queue_size`` for
        virtual, ``port`` / ``hop_limit`` for udp_multicast, ``can_filters``).
    :raises BusConfigError: unknown interface, bad option, or the backend failed to open
        (the python-can exception is chained as ``__cause__``).
    """
    cls = _backend_class(interface)
    if not isinstance(channel, str) or not channel:
        raise BusConfigError(f"{interface}: channel must be a non-empty str, got {channel!r}")
    _check_rates(fd, bitrate, data_bitrate)
    reserved = {"protocol", "fd", "receive_own_messages", "channel"} & extra.keys()
    if reserved:
        # these are set from the named arguments; a second source would be ambiguous
        raise BusConfigError(f"{interface}: pass {sorted(reserved)} as named arguments only")
    kwargs: dict[str, Any] = dict(extra)
    if interface == "inprocess":
        kwargs["fd"] = fd
        kwargs["receive_own_messages"] = receive_own_messages
    elif interface == "virtual":
        kwargs["protocol"] = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        kwargs["receive_own_messages"] = receive_own_messages
    elif interface == "socketcan":
        kwargs["fd"] = fd
        kwargs["receive_own_messages"] = receive_own_messages
        kwargs.setdefault("ignore_rx_error_frames", False)
    elif interface == "udp_multicast":
        if receive_own_messages:
            raise BusConfigError("udp_multicast cannot receive its own messages")
        kwargs["fd"] = fd
    try:
        return cls(channel, **kwargs)
    except Exception as error:  # backends raise CanError, OSError, ValueError, TypeError...
        raise BusConfigError(
            f"cannot open {interface} channel {channel!r}: {type(error).__name__}: {error}"
        ) from error


_new_message = can.Message.__new__
_Message = can.Message


def make_message(can_id: int, data: bytes | bytearray, *, fd: bool) -> can.Message:
    """A frame of this frame set ready for ``bus.send``: 11-bit id; on FD, BRS on.

    The message is ``can.Message(arbitration_id=can_id, data=data, is_extended_id=False,
    is_fd=fd, bitrate_switch=fd)``, field for field (``tests/drivers/test_drivers_bus.py``),
    built slot by slot: the daemon sends one every cycle (SYNC), and the constructor's keyword
    handling costs twice the slots' (~2 µs against ~1 µs here)."""
    if not isinstance(data, (bytes, bytearray)):
        # None, a list of ints, a wrong type: the constructor's own handling and errors
        return can.Message(
            arbitration_id=can_id, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd
        )
    m = _new_message(_Message)
    m.timestamp = 0.0
    m.arbitration_id = can_id
    m.is_extended_id = False
    m.is_remote_frame = False
    m.is_error_frame = False
    m.channel = None
    m.is_fd = fd
    m.is_rx = True
    m.bitrate_switch = fd
    m.error_state_indicator = False
    # as the constructor: a bytearray is kept itself, anything else copied into one
    m.data = payload = data if isinstance(data, bytearray) else bytearray(data)
    m.dlc = len(payload)
    return m


def open_configured_bus(section: Any) -> can.BusABC:
    """:func:`open_bus` with a config's ``bus`` section (anything with ``interface``,
    ``channel``, ``fd``, ``bitrate``, ``data_bitrate`` and ``receive_own_messages``): the one
    way the daemon and the simulator open the bus their config names."""
    return open_bus(
        section.interface,
        section.channel,
        fd=section.fd,
        bitrate=section.bitrate,
        data_bitrate=section.data_bitrate,
        receive_own_messages=section.receive_own_messages,
    )
