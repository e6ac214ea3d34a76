"""`rtdaemon bench cycle|realtime --profiles`: the arguments, the JSON's shape in short runs,
and a profile that cannot run reported with its reason, never dropped. No timing is asserted."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rtdaemon.config import SHIPPED_CONFIG_DIR, load_config
from rtdaemon.tools import bench_profiles as bp
from rtdaemon.tools.bench import cycle_us
from rtdaemon.tools.cli import main


def test_parse_profiles_keeps_the_order_and_refuses_what_is_not_a_profile():
    assert bp.parse_profiles("ethercat, native") == ("ethercat", "native")
    for bad, why in (
        ("native,can", "unknown profile 'can'"),
        ("native,native", "twice"),
        (",", "no profile"),
    ):
        with pytest.raises(ValueError, match=why):
            bp.parse_profiles(bad)


@pytest.mark.parametrize(
    "argv,said",
    [
        (["cycle", "--profiles", "native,bogus"], "unknown profile 'bogus'"),
        (["cycle", "--profiles", "native", "--config", "x.yaml"], "--config"),
        (["cycle", "--profiles", "native", "--no-frame-log"], "--no-frame-log"),
        (["observers", "--profiles", "native"], "bench observers"),
        (["cycle", "--profiles", "native", "--rounds", "0"], "--rounds"),
    ],
)
def test_bad_arguments_exit_2_and_say_why(argv, said, capsys):
    assert main(["bench", *argv]) == 2
    assert said in capsys.readouterr().err


def test_profiles_alone_means_every_profile():
    from rtdaemon.tools.cli import build_parser

    args = build_parser().parse_args(["bench", "cycle", "--profiles"])
    assert bp.parse_profiles(args.profiles) == bp.PROFILES


def test_cycle_json_alternates_the_rounds_and_says_why_a_profile_did_not_run(
    tmp_path, capsys, monkeypatch
):
    # ethercat "cannot run here", cia402 fails in its rounds: both are in the table and the JSON
    monkeypatch.setattr(
        bp, "unavailable_reason", lambda p: "needs root (test)" if p == "ethercat" else None
    )
    real_round = bp._round

    def failing(what, profile, options):
        if profile == "cia402":
            raise OSError("the drives did not answer (test)")
        return real_round(what, profile, options)

    monkeypatch.setattr(bp, "_round", failing)
    path = tmp_path / "b.json"
    argv = ["bench", "cycle", "--profiles", "native,cia402,ethercat", "--calls", "40"]
    assert main([*argv, "--rounds", "2", "--json", str(path)]) == 0
    out = capsys.readouterr().out
    assert "machine: " in out and "load average (1, 5, 15 min) " in out.splitlines()[0]
    assert "ethercat  not measured: needs root (test)" in out
    assert "cia402    not measured: no round gave figures: OSError: the drives" in out
    whole = json.loads(path.read_text())
    assert len(whole["machine"]["load_avg_1_5_15"]) == 3
    data = whole["profiles"]
    assert data["what"] == "cycle" and data["rounds"] == 2
    assert data["order"] == ["native", "cia402", "native", "cia402"]  # A B A B
    assert len(data["load_before"]) == len(data["load_after"]) == 3
    rows = data["profiles"]
    assert list(rows) == ["native", "cia402", "ethercat"]
    eth = rows["ethercat"]
    assert eth["available"] is False and eth["reason"] == "needs root (test)"
    assert eth["rounds"] == [] and eth["median"] is None
    cia = rows["cia402"]
    assert cia["available"] is True and cia["median"] is None
    assert [e["round"] for e in cia["errors"]] == [0, 1]
    native = rows["native"]
    assert native["reason"] is None and len(native["rounds"]) == 2
    r = native["rounds"][0]
    assert r["cycle"]["profile"] == "native" and r["cycle"]["cpu"]["n"] == 40
    assert r["cycle"]["raw_bus_log"] is True and r["cycle"]["audit"] is True
    assert r["observer"]["kind"] == "MESO"
    assert r["ratio_p50"] == pytest.approx(r["cycle"]["cpu"]["median"] / r["observer"]["median"])
    m = native["median"]
    assert m["cpu_p50_us"] == pytest.approx(
        float(np.median([x["cycle"]["cpu"]["median"] for x in native["rounds"]]))
    )
    assert m["exchange_cpu_p50_us"] is None and m["veth_round_trip_p50_us"] is None
    assert m["mailbox_wall_p50_us"] is None


def test_realtime_json_has_the_runs_counters_per_profile(tmp_path):
    path = tmp_path / "rt.json"
    argv = ["bench", "realtime", "--profiles", "native", "--period-s", "0.001"]
    assert main([*argv, "--duration-s", "0.3", "--rounds", "1", "--json", str(path)]) == 0
    data = json.loads(path.read_text())["profiles"]
    assert data["options"] == {
        "period_s": 0.001,
        "duration_s": 0.3,
        "no_frame_log": False,
        "kernels": "auto",
    }
    row = data["profiles"]["native"]
    (r,) = row["rounds"]
    assert r["profile"] == "native" and r["raw_bus_log"] is True
    m = row["median"]
    assert m["cycles_due"] == 300 and m["cycles_run"] == r["cycles_run"]
    assert m["deadline_misses"] == r["deadline_misses"]
    assert m["deadline_miss_pct"] == pytest.approx(
        100 * r["deadline_misses"] / (r["cycles_run"] + r["cycles_skipped"])
    )
    assert m["run_cycle_miss_pct"] == pytest.approx(
        100 * (r["deadline_misses"] - r["cycles_skipped"]) / r["cycles_run"]
    )
    assert m["trace_rows_pct"] == pytest.approx(100 * r["trace_rows"] / r["cycles_run"])


def test_the_cia402_cycle_runs_against_its_own_drives_and_arms():
    # before held_drives the rig gave the cia402 profile native HoldingArm frames
    r = cycle_us(load_config(SHIPPED_CONFIG_DIR / "dcra7-cia402.yaml"), 30)
    assert r["profile"] == "cia402" and r["state_at_end"] == "ARMED" and r["trips"] == []


@pytest.mark.netns
def test_the_ethercat_round_runs_in_its_own_namespace():
    from tests.ethercat.netns import require_netns

    require_netns()
    r = bp.run_in_netns(
        "cycle", "ethercat", {"calls": 30, "observer_calls": 100, "transport": "inprocess"}
    )
    assert r["profile"] == "ethercat" and r["state_at_end"] == "ARMED" and r["trips"] == []
    assert r["exchange_cpu"]["n"] == 30 and r["wait"]["n"] == 30
    assert r["mailbox_wall"]["n"] == r["mailbox_cpu"]["n"] == 30
    assert r["veth_round_trip"]["n"] > 0


def test_ethercat_without_root_says_it_needs_root(monkeypatch):
    monkeypatch.setattr(bp, "_in_own_netns", lambda cfg: False)
    monkeypatch.setattr(bp.os, "geteuid", lambda: 1000)
    monkeypatch.setattr(bp.shutil, "which", lambda name: f"/usr/bin/{name}")
    assert "needs root" in (bp.unavailable_reason("ethercat") or "")
    assert bp.unavailable_reason("native") is None
