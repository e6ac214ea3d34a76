"""`rtdaemon paper table1` end to end: the simulated figures near the paper's and the theory."""

import json

import pytest

from rtdaemon.tools.cli import main


@pytest.fixture(scope="module")
def table1(tmp_path_factory):
    out = tmp_path_factory.mktemp("table1")
    path = out / "t1.json"
    assert (
        main(
            [
                "paper",
                "table1",
                "--json",
                str(path),
                "--plot",
                str(out / "fig3.png"),
                "--bench-calls",
                "2000",
            ]
        )
        == 0
    )
    assert (out / "fig3.png").stat().st_size > 10_000
    return json.loads(path.read_text())


def test_json_shape(table1):
    assert table1["dt_s"] == 0.001
    for kind in ("GM", "ESO", "RESO", "MESO"):
        m = table1["observers"][kind]
        for key in (
            "ramp_delay_ms",
            "rise_time_ms",
            "noise_rms_nm",
            "step_us_2dof",
            "step_us_7dof",
        ):
            assert key in m
        assert len(m["noise_rms_nm"]) == 2


@pytest.mark.parametrize(
    "kind,delay_ms,rise_ms",
    [("GM", 22.2, 48.8), ("RESO", 10.0, 16.8), ("MESO", 10.0, 16.8), ("ESO", 15.0, 21.1)],
)
def test_closed_loop_figures_match_theory(table1, kind, delay_ms, rise_ms):
    # In closed loop on the flexible plant, with the paper's actuator coupling: within 1 ms of
    # the continuous-time theory (the sampling adds at most one period).
    m = table1["observers"][kind]
    assert m["ramp_delay_ms"] == pytest.approx(delay_ms, abs=1.0)
    assert m["rise_time_ms"] == pytest.approx(rise_ms, abs=1.0)


def test_meso_equals_reso_and_beats_gm(table1):
    obs = table1["observers"]
    assert obs["MESO"]["ramp_delay_ms"] == pytest.approx(obs["RESO"]["ramp_delay_ms"], abs=0.1)
    assert obs["MESO"]["ramp_delay_ms"] < 0.5 * obs["GM"]["ramp_delay_ms"]
    # the paper's claim: at the higher bandwidth MESO is no noisier than GM (here quieter,
    # because GM passes K times the momentum noise straight through)
    for j in range(2):
        assert obs["MESO"]["noise_rms_nm"][j] < obs["GM"]["noise_rms_nm"][j]


def test_the_dirty_edge_is_named_and_left_out(table1):
    edges = table1["observers"]["MESO"]["rise_time_edges"]
    assert [e["edge_s"] for e in edges if not e["clean"]] == [7.0]
