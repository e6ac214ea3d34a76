"""The ethercat profile end to end, in a namespace with the veth pair: ``rtdaemon demo`` on
config/dcra7-ethercat.yaml with the native demo's expectations, and the EtherCAT rows of the
fault matrix (tests/ethercat/fault_rows.py): wrong WKC, a subdevice dropping to SAFE-OP, a lost
frame (one tolerated, several FRAME_MISSING), an emergency, the link going down, a quick stop
the drives do not confirm. Behaviour is asserted, never timing."""

from __future__ import annotations

import json
from pathlib import Path

import can
import pytest

from rtdaemon.config import load_config
from rtdaemon.fieldbus.ethercat import AUDIT_OUTPUT_ID, images_from_log
from rtdaemon.tools.replay import LogReadError, replay_log
from tests.ethercat.fault_rows import ROWS
from tests.ethercat.netns import CONFIG, run_in_netns

pytestmark = pytest.mark.netns


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("ecat_demo")
    p = run_in_netns(
        f'"$PY" -m rtdaemon.tools.cli demo --config {CONFIG} --out "$OUT/runs" '
        '--json "$OUT/demo.json"; echo "demo_rc=$?"',
        out,
        timeout_s=1500,
    )
    assert (out / "demo.json").exists(), (p.stdout[-3000:], p.stderr[-3000:])
    data = json.loads((out / "demo.json").read_text())
    return p, {e["name"]: e for e in data["scenarios"]}


def test_demo_passes_the_native_demos_expectations(demo):
    p, entries = demo
    assert "demo_rc=0" in p.stdout, {n: e["expect"] for n, e in entries.items()}
    assert set(entries) == {"free_motion", "impact_fast", "impact_outstretched", "clamp"}
    assert all(e["expect"]["ok"] for e in entries.values())


def test_demo_free_motion_no_alarm(demo):
    e = demo[1]["free_motion"]
    assert e["detected_cycle"] is None and e["stop_sent_s"] is None and e["faults"] == []


@pytest.mark.parametrize(
    "name,link", [("impact_fast", 1), ("impact_outstretched", 4), ("clamp", 4)]
)
def test_demo_every_contact_detected_stop_in_the_crossing_cycle(demo, name, link):
    e = demo[1][name]
    assert e["detected_cycle"] is not None
    assert e["stop_cycle_lag"] == 0
    assert e["link"] == link == e["truth_link"]
    assert e["faults"] == []


def test_the_raw_bus_log_holds_every_cycles_images(demo):
    run = Path(demo[1]["impact_fast"]["run_dir"])
    msgs = list(can.BLFReader(str(run / "frames.blf")))
    assert msgs and all(m.arbitration_id >> 16 == AUDIT_OUTPUT_ID >> 16 for m in msgs)
    outs, ins = images_from_log(msgs, 7)
    assert len(outs) == len(ins) > 800  # one pair per exchange (the trip is at ~874)
    # the STOP: quick stop (0x0002) in every controlword from one exchange on, and every
    # drive's statusword Quick Stop Active (0x0217) by the end
    stopped = outs["drive"]["controlword"] == 0x0002
    assert stopped.any() and (stopped.all(axis=1) == stopped.any(axis=1)).all()
    assert (ins["drive"]["statusword"][-1] == 0x0217).all()


def test_replay_says_what_it_cannot_do_on_an_ethercat_run(demo):
    run = Path(demo[1]["impact_fast"]["run_dir"])
    with pytest.raises(LogReadError, match="bus.profile 'ethercat'"):
        replay_log(run, load_config(CONFIG))


@pytest.fixture(scope="module")
def rows(tmp_path_factory):
    out = tmp_path_factory.mktemp("ecat_rows")
    p = run_in_netns(
        f'"$PY" tests/ethercat/fault_rows.py "$OUT" {" ".join(ROWS)}; echo "rows_rc=$?"',
        out,
        timeout_s=1500,
    )
    assert "rows_rc=0" in p.stdout, (p.stdout[-3000:], p.stderr[-3000:])
    return {name: json.loads((out / f"{name}.json").read_text()) for name in ROWS}


def _first_trip(row):
    assert row["start_ok"], row["start_why"]
    assert row["trips"], row
    return row["trips"][0]


def test_wrong_wkc_is_a_bus_error_with_expected_and_actual(rows):
    t = _first_trip(rows["wrong_wkc"])
    assert t["fault"] == "BUS_ERROR"
    # subdevice 3 (a drive: outputs and inputs) ignored the LRW: 3 short
    assert (t["fields"]["expected"], t["fields"]["actual"]) == (22, 19)
    assert "subdevices_not_op" not in t["fields"]


def test_subdevice_dropping_to_safeop_is_named_with_its_al_status(rows):
    t = _first_trip(rows["safeop"])
    assert t["fault"] == "BUS_ERROR"
    assert t["fields"]["actual"] == 20  # in SAFE-OP its inputs still count, its outputs not
    (sub,) = t["fields"]["subdevices_not_op"]
    assert sub["subdevice"] == 5 and sub["al_state"] == "0x14"  # SAFE-OP + error
    assert sub["al_status_code"] == "0x001B" and sub["al_status"] == "Sync manager watchdog"


def test_one_lost_frame_is_tolerated_and_counted(rows):
    row = rows["lost_one"]
    assert row["start_ok"] and row["trips"] == []
    assert row["counters"]["frames_lost"] == 1


def test_lost_frames_beyond_the_bound_are_frame_missing(rows):
    t = _first_trip(rows["lost_many"])
    assert t["fault"] == "FRAME_MISSING"
    assert set(t["fields"]["sources"]) >= {"ecat_drive_j1", "ecat_daq"}


def test_emergency_is_a_drive_fault_with_its_code_named(rows):
    t = _first_trip(rows["emcy"])
    assert t["fault"] == "DRIVE_FAULT"
    f = t["fields"]
    assert (f["joint"], f["error_code"]) == (2, "0x7305")
    assert f["error_name"] == "Incremental sensor 1 fault"
    assert rows["emcy"]["counters"]["emcy_received"] >= 1


def test_link_down_stops(rows):
    t = _first_trip(rows["link_down"])
    assert t["fault"] == "FRAME_MISSING"
    assert rows["link_down"]["counters"]["frames_lost"] >= 3


def test_quick_stop_not_confirmed_is_a_fault(rows):
    row = rows["quick_stop_not_confirmed"]
    assert _first_trip(row)["fault"] == "BUS_ERROR"  # the trip that sent the quick stop
    late = [
        e
        for e in row["events"]
        if e["event"] == "fault" and e.get("why") == "quick stop not confirmed"
    ]
    assert late, row["events"]
    assert late[0]["drives"] == list(range(1, 8)) and late[0]["while_stopped"]
