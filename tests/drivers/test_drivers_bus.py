"""open_bus: explicit arguments only; python-can config files and CAN_* env are ignored."""

import can
import pytest

from drivers.bus import _BACKENDS, SUPPORTED_INTERFACES, make_message, open_bus
from drivers.codec import default_codec
from drivers.errors import BusConfigError

TRAP_CHANNEL = "trap-from-config"

CONFIG_TEXT = f"""[default]
interface = virtual
channel = {TRAP_CHANNEL}
bitrate = 125000
receive_own_messages = True
"""


@pytest.fixture
def poisoned_environment(tmp_path, monkeypatch):
    """Every source python-can's load_config reads, pointing at a trap."""
    home = tmp_path / "home"
    home.mkdir()
    for name in ("can.conf", ".canrc", ".can"):
        (home / name).write_text(CONFIG_TEXT)
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", TRAP_CHANNEL)
    monkeypatch.setenv("CAN_BITRATE", "125000")
    monkeypatch.setenv("CAN_CONFIG", '{"receive_own_messages": true}')
    monkeypatch.chdir(tmp_path)  # a can.ini in the cwd is read on Windows
    (tmp_path / "can.ini").write_text(CONFIG_TEXT)
    return home


def test_poison_is_real(poisoned_environment):
    """Proves the fixture would steer can.Bus, so the next test means something."""
    config = can.util.load_config()
    assert config["channel"] == TRAP_CHANNEL
    assert config["receive_own_messages"] in (True, "True")


def test_config_and_env_ignored(poisoned_environment, monkeypatch):
    def forbidden(*args, **kwargs):
        raise AssertionError("open_bus consulted python-can's config loader")

    monkeypatch.setattr(can.util, "load_config", forbidden)
    monkeypatch.setattr(can, "Bus", forbidden)
    bus = open_bus("virtual", "explicit-channel", fd=False)
    try:
        assert type(bus).__name__ == "VirtualBus"
        assert bus.channel_info == "Virtual bus channel explicit-channel"
        assert bus.receive_own_messages is False
        # nothing sent on explicit-channel reaches the trap channel
        trap = can.interfaces.virtual.VirtualBus(TRAP_CHANNEL)
        try:
            bus.send(make_message(0x080, default_codec().encode_sync(0, 0), fd=False))
            assert trap.recv(timeout=0) is None
        finally:
            trap.shutdown()
    finally:
        bus.shutdown()


def test_virtual_roundtrip_classical_and_fd():
    codec = default_codec()
    tx = open_bus("virtual", "rt-test", fd=True)
    rx = open_bus("virtual", "rt-test", fd=True, rx_queue_size=16)
    try:
        assert tx.protocol is can.CanProtocol.CAN_FD
        ((cid, data),) = codec.encode_torques([1.0] * 7, 0, 3, fd=True)
        tx.send(make_message(cid, data, fd=True))
        msg = rx.recv(timeout=1.0)
        assert msg is not None and msg.is_fd and msg.bitrate_switch
        decoded = codec.decode(msg.arbitration_id, msg.data)
        assert decoded.status == 0 and decoded.values == (1.0,) * 7
    finally:
        tx.shutdown()
        rx.shutdown()


def test_receive_own_messages_passed_through():
    bus = open_bus("virtual", "own", fd=False, receive_own_messages=True)
    try:
        bus.send(make_message(0x10, bytes(8), fd=False))
        assert bus.recv(timeout=1.0) is not None
    finally:
        bus.shutdown()


def test_unknown_interface_named():
    with pytest.raises(BusConfigError, match="'pcan' not supported"):
        open_bus("pcan", "PCAN_USBBUS1", fd=False)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"fd": False, "data_bitrate": 5_000_000}, "fd is False"),
        ({"fd": True, "bitrate": -1}, "positive"),
        ({"fd": True, "bitrate": 1_000_000, "data_bitrate": 500_000}, "below bitrate"),
    ],
)
def test_bad_rates(kwargs, match):
    with pytest.raises(BusConfigError, match=match):
        open_bus("virtual", "x", **kwargs)


def test_backend_errors_wrapped_with_interface_and_channel():
    # socketcan on a kernel without it, or on a missing netdev: either way a BusConfigError
    with pytest.raises(BusConfigError, match="socketcan channel 'rtd-no-such-if'") as info:
        open_bus("socketcan", "rtd-no-such-if", fd=False)
    assert info.value.__cause__ is not None
    with pytest.raises(BusConfigError, match="udp_multicast cannot receive its own"):
        open_bus("udp_multicast", "239.0.0.1", fd=True, receive_own_messages=True)


def test_python_can_init_error_wrapped(monkeypatch):
    def refuse(self, *args, **kwargs):
        raise can.CanInitializationError("device busy")

    monkeypatch.setattr(can.interfaces.virtual.VirtualBus, "__init__", refuse)
    with pytest.raises(
        BusConfigError, match="cannot open virtual channel 'x'.*device busy"
    ) as info:
        open_bus("virtual", "x", fd=False)
    assert isinstance(info.value.__cause__, can.CanInitializationError)


def test_extra_cannot_override_named_arguments():
    with pytest.raises(BusConfigError, match="protocol"):
        open_bus("virtual", "x", fd=False, protocol=can.CanProtocol.CAN_FD)


def test_backend_table_matches_python_can():
    for name in SUPPORTED_INTERFACES:
        if name == "inprocess":  # this project's own (drivers.inprocess), not python-can's
            assert _BACKENDS[name] == ("drivers.inprocess", "InProcessBus")
            assert name not in can.interfaces.BACKENDS
            continue
        assert _BACKENDS[name] == can.interfaces.BACKENDS[name]


_MESSAGE_SLOTS = (
    "timestamp",
    "arbitration_id",
    "is_extended_id",
    "is_remote_frame",
    "is_error_frame",
    "channel",
    "dlc",
    "data",
    "is_fd",
    "is_rx",
    "bitrate_switch",
    "error_state_indicator",
)


@pytest.mark.parametrize("fd", [False, True])
@pytest.mark.parametrize(
    "data", [b"", bytes(range(8)), bytearray(b"\x01\x02\x03"), bytes(64), None, [1, 2, 3]]
)
def test_make_message_is_the_constructors_message(data, fd):
    """make_message builds its message slot by slot: every field as python-can's constructor
    sets it, a bytearray payload kept itself (as the constructor keeps it), bytes copied."""
    import can

    got = make_message(0x123, data, fd=fd)
    want = can.Message(
        arbitration_id=0x123, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd
    )
    for slot in _MESSAGE_SLOTS:
        assert getattr(got, slot) == getattr(want, slot), slot
        assert type(getattr(got, slot)) is type(getattr(want, slot)), slot
    assert got.equals(want, timestamp_delta=None)
    if isinstance(data, bytearray):
        assert got.data is data
