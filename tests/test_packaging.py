"""Installs like a library (issue 9): the wheel carries every package and data file, and an
installed copy runs from any working directory without the source tree."""

import hashlib
import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def test_every_package_is_listed():
    listed = set(PYPROJECT["tool"]["setuptools"]["packages"])
    found = {
        ".".join(p.parent.relative_to(ROOT).parts)
        for top in ("rtdaemon", "drivers", "sim_bus")
        for p in (ROOT / top).rglob("__init__.py")
    }
    assert found <= listed, sorted(found - listed)
    assert PYPROJECT["tool"]["setuptools"]["package-dir"]["rtdaemon_config"] == "config"


def test_every_data_file_is_package_data():
    patterns = PYPROJECT["tool"]["setuptools"]["package-data"]["rtdaemon_config"]
    data = {
        p
        for p in (ROOT / "config").rglob("*")
        if p.is_file() and p.suffix != ".py" and "__pycache__" not in p.parts
    }
    covered = {p for pat in patterns for p in (ROOT / "config").glob(pat)}
    assert data and data <= covered, sorted(map(str, data - covered))


def test_pinocchio_floor_is_3():
    deps = PYPROJECT["project"]["dependencies"]
    assert "pin>=3" in deps


def _ignore(_dir, names):
    return {
        n
        for n in names
        if n
        in {
            ".git",
            ".venv",
            "build",
            "dist",
            "runs",
            "state",
            "__pycache__",
            ".pytest_cache",
            ".ruff_cache",
            ".hypothesis",
            "tests",
            "benchmarks",
        }
        or n.endswith(".egg-info")
    }


def _sha(path):
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_wheel_installs_and_runs_from_another_directory(tmp_path):
    # build from a copy: no build/ or egg-info left in the checkout
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=_ignore)
    built = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "-w",
            str(tmp_path / "dist"),
            str(src),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert built.returncode == 0, built.stdout + built.stderr
    (wheel,) = (tmp_path / "dist").glob("rtdaemon-*.whl")
    target = tmp_path / "site"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--target",
            str(target),
            str(wheel),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stdout + done.stderr

    # the project's interpreter gives the dependencies; the installed copy comes first, the
    # source tree is not on sys.path (another cwd, PYTHONSAFEPATH)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "RTDAEMON_GIT_COMMIT")}
    env.update(PYTHONPATH=str(target), PYTHONSAFEPATH="1")

    def run(*args):
        out = subprocess.run(
            [sys.executable, *args], cwd=work, env=env, capture_output=True, text=True, timeout=120
        )
        assert out.returncode == 0, out.stdout + out.stderr
        return out.stdout

    where = json.loads(
        run(
            "-c",
            "import json, drivers, rtdaemon, rtdaemon_config, sim_bus, "
            "drivers.frameset as f, rtdaemon.tools.simulate as s; "
            "print(json.dumps([m.__file__ for m in (drivers, rtdaemon, "
            "rtdaemon_config, sim_bus)] + [str(f.DEFAULT_DBC_PATH), "
            "str(s.SCENARIO_DIR)]))",
        )
    )
    for path in where:
        assert Path(path).resolve().is_relative_to(target.resolve()), path
    assert run("-m", "rtdaemon.tools.cli", "--version").strip() == "rtdaemon 0.1.0"

    installed = target / "rtdaemon_config"
    # the shipped "as built" arm the scenarios' `plant: {base: as_built}` loads
    assert (installed / "plants" / "dcra7_as_built.yaml").read_bytes() == (
        ROOT / "config" / "plants" / "dcra7_as_built.yaml"
    ).read_bytes()
    # planar2's generated frame set, which its config names (bus.dbc) and loading checks
    assert (installed / "planar2.dbc").read_bytes() == (
        ROOT / "config" / "planar2.dbc"
    ).read_bytes()
    assert "valid" in run(
        "-m", "rtdaemon.tools.cli", "check-config", str(installed / "planar2.yaml")
    )
    out = run("-m", "rtdaemon.tools.cli", "simulate", "--scenario", "free_motion", "--out", "runs")
    assert "free_motion" in out and "ok" in out
    (run_dir,) = (work / "runs").iterdir()
    start = json.loads((run_dir / "events.jsonl").read_text().splitlines()[0])
    assert start["event"] == "start"
    sw = start["software"]
    assert sw["rtdaemon_version"] == "0.1.0"
    assert sw["git_commit"] is None  # an installed copy is no checkout
    assert Path(sw["config"]["path"]).resolve() == (installed / "dcra7.yaml").resolve()
    assert sw["config"]["sha256"] == _sha(ROOT / "config" / "dcra7.yaml")
    assert sw["urdf"]["sha256"] == _sha(ROOT / "config" / "dcra7.urdf")
    assert sw["frame_set"]["sha256"] == _sha(ROOT / "config" / "dcra7.dbc")
    assert Path(sw["frame_set"]["path"]).resolve().is_relative_to(target.resolve())
