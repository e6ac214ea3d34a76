"""Start-up of the cia402 profile against the simulated drives: NMT, identity, SDO, PDO
mapping, the state machine; a refused step is named (an SDO abort by its CiA 301 code)."""

from __future__ import annotations

import dataclasses

import canopen
import pytest

from drivers import DriveStatus
from drivers.cia402 import DriveState
from rtdaemon.config import replace


def test_start_brings_every_drive_to_operation_enabled(pair):
    p = pair()
    report = p.fb.start()
    assert report.ok, report.why
    f = report.fields
    assert f["identity"]["1"] == ["0x000003A9", "0x00402001", "0x00010000"]
    assert f["identity"]["8"][1] == "0x00402002"
    assert f["pdo_mapping"]["0x181"] == ["0x6064:00", "0x606C:00"]
    assert f["pdo_mapping"]["0x281"] == ["0x6041:00", "0x6077:00"]
    assert f["pdo_mapping"]["0x201"] == ["0x6040:00"]
    assert set(f["drive_states"].values()) == {"OPERATION_ENABLED"}
    # what the daemon wrote is what the nodes hold (read back through their own dictionary)
    drive = p.sim.local[3]
    assert drive.sdo[0x1006].raw == 1000
    assert drive.sdo[0x1017].raw == 100
    assert drive.sdo[0x1016][1].raw == (127 << 16) | 30
    assert drive.sdo[0x605A].raw == 6
    assert p.sim.heartbeat_consumer_s == pytest.approx(0.030)
    p.run(5)
    book = p.fb.book
    assert book.complete and book.all_ever_got
    assert list(book.drive_status) == [int(DriveStatus.OPERATION_ENABLED)] * 7
    assert not book.rejected


def test_identity_other_than_the_config_refuses_to_start(pair, cfg):
    c = dataclasses.replace(cfg.cia402, drive_identity=(0x3A9, 0x00402099, 0x00010000))
    other = replace(cfg, cia402=c)
    p = pair()
    p.fb.c = other.cia402
    report = p.fb.start()
    assert not report.ok
    assert "node 1: identity 0x1018 product_code 0x00402001, the config says 0x00402099" in (
        report.why
    )
    assert report.fields["identity_field"] == "product_code"


def test_an_sdo_abort_during_start_up_is_named(pair):
    p = pair()

    def refuse(index, subindex, od):
        if index == 0x2002:  # the DAQ's torque resolution
            raise canopen.SdoAbortedError(0x08000022)
        return None

    p.sim.local[8].add_read_callback(refuse)
    report = p.fb.start()
    assert not report.ok
    assert report.fields["sdo_abort_code"] == "0x08000022"
    assert report.fields["sdo_abort"] == (
        "Data cannot be transferred or stored to the application because of the present "
        "device state"
    )
    assert report.fields["node"] == 8 and report.fields["object"] == "0x2002:00"
    assert "SDO abort 0x08000022" in report.why


def test_a_node_that_never_boots_is_named(pair, cfg):
    p = pair()
    p.fb.c = dataclasses.replace(cfg.cia402, bootup_timeout_s=0.2)
    del p.sim.local[8]  # the DAQ is not on the bus
    p.sim.node_ids.remove(8)
    report = p.fb.start()
    assert not report.ok
    assert report.fields["nodes_missing"] == [8]


def test_a_faulted_drive_is_reset_on_the_way_to_operation_enabled(pair):
    p = pair()
    p.sim.state[4] = DriveState.FAULT
    report = p.fb.start()
    assert report.ok, report.why
    assert p.sim.state[4] is DriveState.OPERATION_ENABLED


def test_sync_counter_when_0x1019_is_set(pair, cfg):
    p = pair()
    p.fb.c = dataclasses.replace(cfg.cia402, sync_counter_overflow=4)
    p.fb._sync_overflow = 4
    assert p.fb.start().ok
    frames = []
    p.run(6, before_read=lambda q: frames.append(None))
    assert p.sim.invalid_frames["sync_counter"] == 0
    assert p.sim.invalid_frames["sync_length"] == 0
    assert p.fb.book.complete
    # a 0-byte SYNC while the nodes expect the counter: ignored by them, counted
    p.fb._sync_overflow = 0
    p.run(1)
    assert p.sim.invalid_frames["sync_length"] == 1
    assert p.sim.emcy_sent == len(p.sim.node_ids)  # EMCY 0x8240 from every node, once


def test_stop_goes_out_even_when_the_start_up_failed(pair, cfg):
    """The codecs exist from construction: a daemon whose start-up failed still sends its
    quick stop every cycle (it runs STOPPED)."""
    p = pair()
    p.fb.c = dataclasses.replace(cfg.cia402, drive_identity=(1, 2, 3))
    assert not p.fb.start().ok
    seen = []
    p.bus_tool.recv(0)
    assert p.fb.write_stop(1, 0x7F, 0)
    while (m := p.bus_tool.recv(0.05)) is not None:
        seen.append((m.arbitration_id, bytes(m.data)))
    assert [s for s in seen if 0x200 < s[0] < 0x208] == [
        (0x200 + j, b"\x02\x00") for j in range(1, 8)
    ]
