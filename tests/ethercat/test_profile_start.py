"""The ethercat profile's start-up refusals and tables, against a stand-in master (no network):
a wrong identity and a wrong subdevice count are named in the start report."""

from __future__ import annotations

import dataclasses

from drivers import DriveStatus
from rtdaemon.config import load_config, replace
from rtdaemon.fieldbus.ethercat import EthercatFieldbus, drive_status_table, image_dtypes
from tests.ethercat.netns import CONFIG


class FakeSlave:
    def __init__(self, man: int, id_: int, rev: int, name: str) -> None:
        self.man, self.id, self.rev, self.name = man, id_, rev, name

    def add_emergency_callback(self, cb) -> None:
        pass


class FakeMaster:
    def __init__(self, slaves: list[FakeSlave]) -> None:
        self.slaves = slaves
        self.closed = False

    def open(self, ifname: str) -> None:
        self.ifname = ifname

    def config_init(self) -> int:
        return len(self.slaves)

    def close(self) -> None:
        self.closed = True


def _cfg():
    cfg = load_config(CONFIG)
    return replace(cfg, ethercat=dataclasses.replace(cfg.ethercat, start_timeout_s=0.05))


def _line(cfg, product_of_3: int | None = None, count: int = 8) -> list[FakeSlave]:
    d, q = cfg.ethercat.drive_identity, cfg.ethercat.daq_identity
    out = [FakeSlave(*d, f"drive {k + 1}") for k in range(7)] + [FakeSlave(*q, "daq")]
    if product_of_3 is not None:
        out[2].id = product_of_3
    return out[:count]


def test_a_subdevice_with_another_identity_is_refused_by_name() -> None:
    cfg = _cfg()
    m = FakeMaster(_line(cfg, product_of_3=0x1234))
    fb = EthercatFieldbus(cfg, master_factory=lambda: m)
    rep = fb.start()
    assert not rep.ok and rep.fault_code == "DRIVE_FAULT"
    assert "subdevice 3" in rep.why and "0x00001234" in rep.why and "0x00402007" in rep.why
    assert rep.fields["subdevice"] == 3
    assert fb.shutdown() is None and m.closed


def test_a_line_with_a_subdevice_missing_is_a_bus_error() -> None:
    cfg = _cfg()
    fb = EthercatFieldbus(cfg, master_factory=lambda: FakeMaster(_line(cfg, count=6)))
    rep = fb.start()
    assert not rep.ok and rep.fault_code == "BUS_ERROR"
    assert rep.why.startswith("6 EtherCAT subdevices found on ecat0, expected 8")


def test_statusword_table_and_image_layout() -> None:
    t = drive_status_table()
    assert t[0x37] == DriveStatus.OPERATION_ENABLED
    assert t[0xB7] == DriveStatus.OPERATION_ENABLED_WARNING
    assert t[0x17] == DriveStatus.QUICK_STOP_ACTIVE
    assert t[0x18] == DriveStatus.FAULT and t[0x40] == DriveStatus.SWITCH_ON_DISABLED
    out, inp = image_dtypes(7)
    # what config_map builds from the CoE mapping: 7 x (2 + 1) bytes out (controlword, clamp
    # release 0x2101); 7 x 12 + 2 + 7 x 4 in
    assert (out.itemsize, inp.itemsize) == (21, 114)
