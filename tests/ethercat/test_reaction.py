"""The STOP's reaction on the ethercat profile: the stop category as the controlword's command,
the clamp release in each drive's manufacturer object 0x2101 (RxPDO 0x1601, assigned beside
0x1600), both in the output image of the STOP's own exchange. Golden bytes of the image, the
simulated drives' object dictionary and state machine without a network, and the issue's clamp
end to end inside ``unshare -n`` on the veth pair: the clamp force falls below the hand's
quasi-static limit within ``reaction.release_limit_s`` of the stop, as on native and cia402."""

from __future__ import annotations

import json
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.cia402 import CLAMP_RELEASE_OBJECT, DriveState
from drivers.tables import StopRelease, encode_reaction
from rtdaemon.config import load_config
from rtdaemon.fieldbus.ethercat import EthercatFieldbus, images_from_log
from sim_bus.ecat.network import Line
from sim_bus.scenario import load_scenario
from tests.ethercat.netns import CONFIG, SCENARIOS, run_in_netns

CFG = load_config(CONFIG)
N = CFG.n_joints
HAND_LIMIT_N = 140.0


def _image_after(reaction: int | None, started: bool = True) -> bytes:
    fb = EthercatFieldbus(CFG)
    fb._controlword[:] = 0x000F  # Operation Enabled, as the start-up leaves it
    if reaction is not None:
        fb.set_stop_reaction(reaction)
    fb.write_stop(1, 0b1, 0)
    return bytes(fb._out_raw)


def test_golden_bytes_of_the_output_image():
    # per drive: controlword (little-endian), then the release byte
    assert _image_after(None) == b"\x02\x00\x00" * N  # the quick stop of before, release 0
    assert _image_after(0) == b"\x02\x00\x00" * N
    assert _image_after(encode_reaction(1)) == b"\x02\x00\x00" * N
    assert _image_after(encode_reaction(0)) == b"\x00\x00\x00" * N  # disable voltage
    assert _image_after(encode_reaction(2, StopRelease.BACK_OFF)) == b"\x0f\x01\x01" * N  # halt
    assert _image_after(encode_reaction(1, StopRelease.FLOAT)) == b"\x02\x00\x02" * N


def test_a_release_asked_after_the_stop_goes_into_the_next_image():
    fb = EthercatFieldbus(CFG)
    fb.set_stop_reaction(encode_reaction(1))
    fb.write_stop(1, 0b1, 0)
    assert bytes(fb._out_raw) == b"\x02\x00\x00" * N
    fb.set_stop_reaction(encode_reaction(1, StopRelease.BACK_OFF))
    fb.write_stop(1, 0b1, 1)
    assert bytes(fb._out_raw) == b"\x02\x00\x01" * N and fb._out_dirty


def _line() -> Line:
    return Line(CFG, load_scenario(str(SCENARIOS / "free_motion.yaml"), CFG), watchdog_s=None)


def test_the_simulated_drives_declare_the_release_object_and_its_rxpdo():
    od = _line().drives[0].esc.od
    assert int(od.get(0x1601, 1)) == (CLAMP_RELEASE_OBJECT << 16) | 0x08
    assert int(od.get(CLAMP_RELEASE_OBJECT, 0)) == 0  # hold until asked
    assert od.entry(CLAMP_RELEASE_OBJECT, 0).writable and od.entry(0x605D, 0).writable
    # the default assignment stays 0x1600 alone (what a master that knows nothing of the
    # release maps, tests/ethercat/pysoem_probe.py); the daemon assigns 0x1601 beside it
    assert int(od.get(0x1C12, 0)) == 1 and int(od.get(0x1C12, 1)) == 0x1600


@pytest.mark.parametrize(
    "word,category,state",
    [
        (0x0000, 0, DriveState.SWITCH_ON_DISABLED),
        (0x0002, 1, DriveState.QUICK_STOP_ACTIVE),
        (0x010F, 2, DriveState.OPERATION_ENABLED),
    ],
)
def test_the_simulated_drive_stops_in_the_category_its_controlword_asks(word, category, state):
    d = _line().drives[0]
    d.state = DriveState.OPERATION_ENABLED
    d.esc.od.set(0x6040, 0, word)
    assert d.command(robot_braking=False) == category
    assert d.state is state
    # the release its 0x2101 asks, only while stopped and powered
    d.esc.od.set(CLAMP_RELEASE_OBJECT, 0, int(StopRelease.FLOAT))
    want = None if category == 0 else StopRelease.FLOAT
    assert d.release_asked() is want
    # a braking arm does not turn a halted drive into Quick Stop Active
    d.command(robot_braking=True)
    assert d.state is state


@pytest.mark.netns
def test_the_clamp_is_released_under_the_hands_limit_in_time(tmp_path):
    scenario = SCENARIOS / "clamp_hand.yaml"
    p = run_in_netns(
        f'"$PY" -m rtdaemon.tools.cli simulate --config {CONFIG} --scenario {scenario} '
        '--out "$OUT/runs" --json "$OUT/clamp.json"; echo "sim_rc=$?"',
        tmp_path,
        timeout_s=900,
    )
    out = tmp_path / "clamp.json"
    assert out.exists(), (p.stdout[-3000:], p.stderr[-3000:])
    (e,) = json.loads(out.read_text())["scenarios"]
    assert e["expect"]["ok"] and e["faults"] == [], e
    assert e["identification"]["kind"] == "clamp"
    assert e["identification"]["body_region"]["quasi_static_limit_n"] == HAND_LIMIT_N
    reaction = e["reaction"]
    assert reaction["stop_category"] == 1 and reaction["release"] == "back_off"
    below = reaction["below_limit_after_stop_s"]
    assert below is not None and below <= CFG.reaction.release_limit_s, reaction
    assert reaction["force_at_end_n"] < HAND_LIMIT_N
    # on the wire: Operation Enabled and release 0 until the trip, then the quick stop, and
    # from the contact_kind decision on the release byte 1 (back off) in every drive
    msgs = list(can.BLFReader(str(Path(e["run_dir"]) / "frames.blf")))
    outs, _ = images_from_log(msgs, N)
    cw, rel = outs["drive"]["controlword"], outs["drive"]["release"]
    stopped = np.flatnonzero((cw == 0x0002).all(axis=1))
    released = np.flatnonzero((rel == int(StopRelease.BACK_OFF)).all(axis=1))
    assert stopped.size and released.size and released[0] > stopped[0]
    assert (rel[: stopped[0]] == 0).all() and (cw[stopped[0] - 1] == 0x000F).all()
    assert (cw[stopped[0] :] == 0x0002).all() and (rel[released[0] :] == 1).all()
    assert bytes(outs[released[0]]) == b"\x02\x00\x01" * N


def test_the_simulated_line_backs_off_by_what_its_drives_were_told():
    line = _line()
    node = line.robot.node
    for d in line.drives:
        d.state = DriveState.QUICK_STOP_ACTIVE  # stopped, powered (Quick Stop Active, option 6)
        d.esc.od.set(0x6040, 0, 0x0002)
        d.esc.od.set(CLAMP_RELEASE_OBJECT, 0, int(StopRelease.BACK_OFF))
        d.esc.od.set(0x2102, 0, 20)  # mm, as the daemon's start-up writes it
        d.esc.od.set(0x2103, 0, 100)  # ms
    node.run_cycles(5)
    line._cycle()
    assert node.release_mode == "back_off"
    assert (node.back_off_m, node.release_time_s) == (0.02, 0.1)
