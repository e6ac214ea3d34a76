"""cycle.kernels: the loop on the compiled kernels decides what it decides on the Python
reference, says which ran, and refuses to start on ``compiled`` where they are not built.

The run is the lockstep daemon against drives holding the arm, a collision torque put on
joint 4 at cycle 300: both paths trip in the same cycle for the same reason, and the traces
agree (every integer column exactly, the float32 columns to float32's rounding: the kernels'
arithmetic is the reference's, bar the order of a few sums, see each kernel's test).
"""

from __future__ import annotations

import dataclasses
import importlib
import re
from pathlib import Path

import numpy as np
import pytest

import rtdaemon.kernels
from rtdaemon.audit import read_events, read_trace
from rtdaemon.audit.rowpack import PACK_KERNEL
from rtdaemon.config import ConfigError, load_config, replace
from rtdaemon.core.pipeline import KERNEL_MODULE
from rtdaemon.fieldbus.batch import FLUSH_KERNEL
from rtdaemon.kernels import KERNEL_CHOICES, KERNEL_MODULES, KernelError, load_kernel
from rtdaemon.tools.cli import main
from sim_bus.responder import torque_offset

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


def _cfg(kernels: str, writer: str = "thread"):
    cfg = load_config(CONFIG_DIR / "dcra7.yaml")
    return replace(
        cfg,
        cycle=dataclasses.replace(cfg.cycle, kernels=kernels),
        audit=dataclasses.replace(cfg.audit, writer=writer),
    )


def test_the_package_builds_every_kernel_it_names(capsys):
    """``pip install`` compiles them (setup.py): a kernel missing here is a broken build,
    not a reason to run the reference quietly. setup.py, rtdaemon.kernels and each kernel's
    user name the same modules; check-config says they are built."""
    setup_text = (Path(__file__).resolve().parents[2] / "setup.py").read_text()
    named = re.findall(r'\("(rtdaemon\.[\w.]+)", "', setup_text)
    assert sorted(named) == sorted(KERNEL_MODULES.values())
    assert {FLUSH_KERNEL, KERNEL_MODULE, PACK_KERNEL} == set(KERNEL_MODULES.values())
    for module in KERNEL_MODULES.values():
        assert load_kernel(module, "compiled") is not None
    assert KERNEL_CHOICES == ("auto", "compiled", "python")
    assert main(["check-config", str(CONFIG_DIR / "dcra7.yaml")]) == 0
    assert "kernels: cycle.kernels auto: compiled, built: frame check" in capsys.readouterr().out


@pytest.mark.parametrize("writer", ["thread", "process"])
def test_compiled_and_reference_trip_alike_and_say_which_ran(rig, writer):
    runs = {}
    for kernels in ("auto", "python"):
        r = rig(cfg=_cfg(kernels, writer), tamper=torque_offset(3, 300, -20.0))
        r.run(600)
        loop = r.loop
        paths = loop.kernel_paths()
        trips = [(t.cycle, t.reason.name) for t in loop.trips]
        r.close()
        trace, _ = read_trace(r.trail.run_dir)
        events, _ = read_events(r.trail.run_dir)
        start = next(e for e in events if e["event"] == "start")
        assert start["kernels"] == paths
        runs[kernels] = (paths, trips, trace)
    compiled, reference = runs["auto"], runs["python"]
    want = {"frame_check", "pipeline", "trace_row"} | (
        {"frame_ring"} if writer == "process" else set()
    )
    assert set(compiled[0]) - {"choice"} == want
    assert all(compiled[0][k] == "compiled" for k in want)
    assert all(reference[0][k] == "python" for k in want)
    assert compiled[1] == reference[1] and compiled[1][0][1] == "COLLISION"
    a, b = compiled[2], reference[2]
    assert len(a) == len(b) > 500
    for name in a.dtype.names:
        x, y = a[name], b[name]
        if name in ("work_us", "cpu_us", "t_sync_s", "t_last_frame_s", "t_compute_done_s",
                    "t_stop_sent_s", "lateness_s"):  # fmt: skip
            continue  # the machine's own timing
        if np.issubdtype(x.dtype, np.floating):
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-6, equal_nan=True, err_msg=name)
        else:
            np.testing.assert_array_equal(x, y, err_msg=name)


def _hide_kernels(monkeypatch):
    real = importlib.import_module

    def fake(name, *args, **kwargs):
        if name in KERNEL_MODULES.values():
            raise ImportError(f"No module named {name!r} (hidden by the test)")
        return real(name, *args, **kwargs)

    monkeypatch.setattr(rtdaemon.kernels.importlib, "import_module", fake)


def test_compiled_where_not_built_refuses_to_start_and_auto_runs_the_reference(
    rig, monkeypatch, capsys
):
    _hide_kernels(monkeypatch)
    with pytest.raises(KernelError, match="is not built"):
        rig(cfg=_cfg("compiled"))
    r = rig(cfg=_cfg("auto"))
    r.run(50)
    paths = r.loop.kernel_paths()
    assert {v for k, v in paths.items() if k != "choice"} == {"python"}
    # the command line says it in one line, exit 2, no traceback
    code = main(["bench", "cycle", "--kernels", "compiled", "--calls", "10"])
    err = capsys.readouterr().err
    assert code == 2
    assert "is not built" in err and "cycle.kernels: python" in err
    assert "Traceback" not in err
    # check-config says it before a start: auto runs the reference, compiled fails the check
    assert main(["check-config", str(CONFIG_DIR / "dcra7.yaml")]) == 0
    assert "NOT built: frame check, residual pipeline, audit packing" in capsys.readouterr().out


def test_a_bad_choice_is_a_config_error(tmp_path):
    text = (CONFIG_DIR / "dcra7.yaml").read_text()
    cfg = tmp_path / "dcra7.yaml"
    for f in CONFIG_DIR.iterdir():
        if f.suffix in (".urdf", ".dbc"):
            (tmp_path / f.name).write_bytes(f.read_bytes())
    cfg.write_text(text.replace("\ncycle:\n", "\ncycle:\n  kernels: fast\n", 1))
    with pytest.raises(ConfigError, match="kernels"):
        load_config(cfg)


def test_check_config_fails_compiled_where_the_kernels_are_not_built(tmp_path, monkeypatch, capsys):
    text = (CONFIG_DIR / "dcra7.yaml").read_text()
    for f in CONFIG_DIR.iterdir():
        if f.suffix in (".urdf", ".dbc"):
            (tmp_path / f.name).write_bytes(f.read_bytes())
    cfg = tmp_path / "dcra7.yaml"
    cfg.write_text(text.replace("\ncycle:\n", "\ncycle:\n  kernels: compiled\n", 1))
    assert main(["check-config", str(cfg)]) == 0
    assert "cycle.kernels compiled: compiled, built" in capsys.readouterr().out
    _hide_kernels(monkeypatch)
    assert main(["check-config", str(cfg)]) == 1
    out = capsys.readouterr().out
    assert "NOT built: frame check, residual pipeline, audit packing" in out
    assert "refuses to start" in out
