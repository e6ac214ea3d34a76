"""The command line cannot mislead in the small: every option has help, every --config is
honoured, `--json -` puts JSON alone on stdout, a closed pipe ends quietly, an unknown scenario
lists the known ones, simulate says its settings as demo does, progress only on a terminal."""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from rtdaemon.config import SHIPPED_CONFIG_DIR
from rtdaemon.tools.cli import EXIT_BROKEN_PIPE, build_parser, main
from rtdaemon.tools.progress import Progress

REPO = Path(__file__).resolve().parents[2]


def _actions(parser: argparse.ArgumentParser, path: str):
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from _actions(sub, f"{path} {name}")
        elif not isinstance(a, (argparse._HelpAction, argparse._VersionAction)):
            yield path, a


def test_every_option_of_every_subcommand_has_help():
    missing = [
        f"{path} {a.option_strings or a.dest}"
        for path, a in _actions(build_parser(), "rtdaemon")
        if not (a.help or "").strip()
    ]
    assert not missing


def test_bench_observers_honours_config_and_json_stdout_is_json_alone(capsys):
    planar2 = SHIPPED_CONFIG_DIR / "planar2.yaml"
    assert (
        main(["bench", "observers", "--calls", "50", "--config", str(planar2), "--json", "-"]) == 0
    )
    out, err = capsys.readouterr()
    data = json.loads(out)  # nothing but the JSON
    assert {robot for robots in data["observer_step_us"].values() for robot in robots} == {
        "planar2"
    }
    assert "machine:" in err and "observer" in err


def test_bench_observers_refuses_a_missing_config(tmp_path, capsys):
    missing = tmp_path / "nope.yaml"
    assert main(["bench", "observers", "--calls", "50", "--config", str(missing)]) == 2
    assert str(missing) in capsys.readouterr().err


def _short_scenario(tmp_path: Path) -> Path:
    data = yaml.safe_load((SHIPPED_CONFIG_DIR / "scenarios" / "free_motion.yaml").read_text())
    data["duration_s"] = 0.25
    path = tmp_path / "short.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_simulate_says_its_settings_and_json_stdout_is_json_alone(tmp_path, capsys):
    code = main(
        [
            "simulate",
            "--scenario",
            str(_short_scenario(tmp_path)),
            "--out",
            str(tmp_path / "runs"),
            "--json",
            "-",
        ]
    )
    out, err = capsys.readouterr()
    assert code == 0, err
    assert json.loads(out)["scenarios"][0]["name"] == "free_motion"
    header = err.splitlines()[0]
    # the header demo prints: config, bus, clock, cycle, observers, thresholds
    for part in (
        "rtdaemon simulate: simulated dcra7",
        "'virtual' (",
        "lockstep",
        "1 ms cycle",
        "MESO (shadow",
        "thresholds",
        "Nm; config",
        "dcra7.yaml",
        "short.yaml",
    ):
        assert part in header, part
    assert "\r" not in err  # not a terminal: no progress line


def test_an_unknown_scenario_lists_the_known_ones(capsys):
    assert main(["simulate", "--scenario", "nope"]) == 2
    err = capsys.readouterr().err
    assert "unknown scenario 'nope'" in err
    for name in ("clamp", "free_motion", "impact_fast"):
        assert name in err


def test_a_closed_pipe_ends_quietly():
    """`rtdaemon frameset ... | head -0`: the reader is gone before the first write."""
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "rtdaemon.tools.cli",
            "frameset",
            str(SHIPPED_CONFIG_DIR / "dcra7.yaml"),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    proc.stdout.close()
    err = proc.stderr.read().decode()
    code = proc.wait(timeout=120)
    assert code == EXIT_BROKEN_PIPE and err == ""


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_writes_on_a_terminal_only():
    tty, pipe = _Tty(), io.StringIO()
    for stream in (tty, pipe):
        bar = Progress("run", 100, "cycles", stream=stream, interval_s=0.0)
        bar.update(50)
        bar.done()
    assert "run: 50/100 cycles (50 %)" in tty.getvalue() and tty.getvalue().endswith("\r")
    assert pipe.getvalue() == ""


def test_bench_realtime_reports_progress(tmp_path):
    from rtdaemon.config import load_config
    from rtdaemon.tools.bench import realtime_run

    calls: list[tuple[int, int]] = []
    realtime_run(
        load_config(SHIPPED_CONFIG_DIR / "dcra7.yaml"),
        0.001,
        1.2,
        progress=lambda done, total: calls.append((done, total)),
    )
    assert calls and all(total == 1200 for _, total in calls)
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)


@pytest.mark.parametrize("command", ["demo", "simulate"])
def test_demo_and_simulate_report_progress(monkeypatch, tmp_path, command):
    import rtdaemon.tools.simulate as simulate_mod

    seen: list[tuple[int, int]] = []
    real = simulate_mod.simulate

    def spy(*a, progress=None, **kw):
        def tick(done, total):
            seen.append((done, total))
            progress(done, total)

        return real(*a, progress=tick, **kw)

    monkeypatch.setattr(simulate_mod, "simulate", spy)
    scenario = _short_scenario(tmp_path)
    if command == "simulate":
        assert main(["simulate", "--scenario", str(scenario), "--out", str(tmp_path / "runs")]) == 0
    else:
        from rtdaemon.tools import cli

        assert (
            cli._run_scenarios(
                cli._load(str(SHIPPED_CONFIG_DIR / "dcra7.yaml")),
                [str(scenario)],
                str(tmp_path / "runs"),
                None,
            )
            == 0
        )
    assert seen[-1] == (250, 250)


@pytest.mark.parametrize("command", [["status"], ["rearm"], ["payload", "--show"]])
def test_control_commands_read_a_config_given_beside_socket(tmp_path, capsys, command):
    """--socket names the socket, but a --config given is still read: a missing one is exit 2,
    not ignored."""
    missing = tmp_path / "nope.yaml"
    assert main([*command, "--socket", str(tmp_path / "no.sock"), "--config", str(missing)]) == 2
    assert str(missing) in capsys.readouterr().err
