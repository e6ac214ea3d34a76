"""The service that talks: the real daemon (``rtdaemon run``, a child process) says its state
changes on stderr and as sd_notify STATUS, answers its control socket, exits 3 when latched.

On a per-process ``virtual`` bus no drive answers: the daemon trips STARTUP_TIMEOUT after 0.5 s.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import stat
import subprocess
import tempfile
from pathlib import Path

from daemonproc import (
    COMMAND_TIMEOUT_S,
    START_TIMEOUT_S,
    daemon_config,
    events_of,
    kill,
    rtdaemon_cmd,
    wait_for,
)

from rtdaemon.cycle.control import request
from rtdaemon.cycle.service import describe_event
from rtdaemon.tools.output import EXIT_CHECK_FAILED, EXIT_LATCHED


def test_collision_line_names_residuals_and_thresholds_of_the_joints_over():
    line = describe_event(
        "collision",
        812,
        {
            "joints": [2],
            "link": 2,
            "link_note": "on link 2",
            "residual_nm": [1.0, -7.5, 0.2],
            "threshold_nm": [5.0, 6.0, 4.0],
            "t_s": 0.81,
        },
    )
    assert "cycle 812" in line and "COLLISION" in line and "link 2" in line
    assert "joint 2 residual -7.50 Nm vs threshold 6 Nm" in line and "joint 1" not in line
    assert describe_event("fault", 3, {"code": "DEADLINE_MISS", "while_stopped": True}) is None
    assert describe_event("frames_rejected", 3, {}) is None


def _cli(*args, env):
    return subprocess.run(
        [*rtdaemon_cmd(), *args], capture_output=True, text=True, env=env, timeout=COMMAND_TIMEOUT_S
    )


def test_status_rearm_garbage_notify_and_exit_code(tmp_path):
    cfg_path, _ = daemon_config(tmp_path)
    audit = tmp_path / "audit"
    audit.mkdir()
    short = Path(tempfile.mkdtemp(prefix="rtd", dir="/tmp"))  # AF_UNIX paths are short
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(short / "notify"))
    notify.setblocking(False)
    env = dict(
        os.environ,
        STATE_DIRECTORY=str(tmp_path / "state"),
        RUNTIME_DIRECTORY=str(short),
        NOTIFY_SOCKET=str(short / "notify"),
        PYTHONUNBUFFERED="1",
    )
    env.pop("WATCHDOG_USEC", None)
    sock = short / "dcra7.sock"
    proc = subprocess.Popen(
        [*rtdaemon_cmd(), "run", "--config", str(cfg_path), "--audit-dir", str(audit)],
        env=env,
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        run_dir = wait_for(
            lambda: next((p for p in audit.iterdir() if p.is_dir()), None),
            START_TIMEOUT_S,
            "the run directory",
            proc,
        )
        wait_for(
            lambda: any(e["event"] == "stop_sent" for e in events_of(run_dir)),
            START_TIMEOUT_S,
            "the STARTUP_TIMEOUT trip",
            proc,
        )
        wait_for(sock.exists, 10, "the control socket", proc)
        assert stat.S_IMODE(sock.stat().st_mode) == 0o660

        st = _cli("status", "--socket", str(sock), "--json", env=env)
        assert st.returncode == 0, st.stderr
        r = json.loads(st.stdout)
        assert r["state"] == "STOPPED" and r["latched"] is True, r
        assert r["last_trip"]["fault"] == "STARTUP_TIMEOUT" and r["trips"] == 1, r
        assert r["cycle"] > 400 and "deadline_misses" in r["counters"]
        text = _cli("status", "--socket", str(sock), env=env)
        assert text.returncode == 0 and "STOPPED (latched)" in text.stdout, text

        ra = _cli("rearm", "--socket", str(sock), env=env)
        assert ra.returncode == EXIT_CHECK_FAILED, (ra.stdout, ra.stderr)
        assert "re-arm refused:" in ra.stdout and len(ra.stdout.strip()) > 20, ra.stdout

        # the payload: refused with the reason (exit 1), set, shown with the estimate
        heavy = _cli("payload", "--socket", str(sock), "--mass-kg", "9", env=env)
        assert heavy.returncode == EXIT_CHECK_FAILED, (heavy.stdout, heavy.stderr)
        assert "payload refused" in heavy.stdout and "above the rated" in heavy.stdout
        none = _cli("payload", "--socket", str(sock), "--confirm-estimate", env=env)
        assert none.returncode == EXIT_CHECK_FAILED and "no estimate" in none.stdout, none
        put = _cli(
            "payload", "--socket", str(sock), "--mass-kg", "2", "--com-m", "0", "0", "0.08", env=env
        )
        assert put.returncode == 0 and "payload accepted: 2.000 kg" in put.stdout, put
        wait_for(
            lambda: request(sock, "status")["payload"]["mass_kg"] == 2.0,
            10,
            "the payload applied",
            proc,
        )
        show = _cli("payload", "--socket", str(sock), "--show", env=env)
        assert show.returncode == 0, show.stderr
        assert "payload: 2.000 kg, CoM [0.0000, 0.0000, 0.0800]" in show.stdout, show.stdout
        assert "resting estimate: none yet" in show.stdout  # no drive answers: no rest seen
        assert request(sock, "status")["payload_estimate"] is None
        assert any(
            e["event"] == "payload_changed" and e["who"] == "control socket"
            for e in events_of(run_dir)
        )

        # garbage: error replies, the daemon goes on
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(5)
            s.connect(str(sock))
            s.sendall(b"\xff\xfe{not json\n")
            reply = json.loads(s.recv(65536).decode())
        assert reply["ok"] is False and reply["error"], reply
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(5)
            s.connect(str(sock))
            s.sendall(b"x" * 10000)  # no newline, over the bound
            reply = json.loads(s.recv(65536).decode())
        assert reply["ok"] is False and "longer" in reply["error"], reply
        assert request(sock, "reboot")["ok"] is False
        assert proc.poll() is None
        assert request(sock, "status")["state"] == "STOPPED"

        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=COMMAND_TIMEOUT_S)
        msgs = []
        while True:
            try:
                msgs.append(notify.recv(65536).decode())
            except BlockingIOError:
                break
    finally:
        kill(proc)
        notify.close()
    assert proc.returncode == EXIT_LATCHED, err
    assert "ended latched" in out
    # the journal lines
    assert "TRIPPED at cycle" in err and "STARTUP_TIMEOUT" in err, err
    assert "re-arm refused" in err and "control socket" in err, err
    assert "shutting down" in err, err
    assert not sock.exists()  # removed at exit
    # STATUS= on each change, not per cycle
    statuses = [m for m in msgs if m.startswith("STATUS=")]
    assert any("STOPPED (latched)" in m and "STARTUP_TIMEOUT" in m for m in statuses), msgs
    assert 2 <= len(statuses) < 20, statuses
    assert any(m.startswith("READY=1") for m in msgs)
    shutil.rmtree(short, ignore_errors=True)


# ------------------------------------------------------------------ the payload command


class _FakeLoop:
    """What PayloadControl needs of a CycleLoop, with the real model and check_payload."""

    def __init__(self) -> None:
        from types import SimpleNamespace

        import numpy as np

        from rtdaemon.config import load_config
        from rtdaemon.core.dynamics import RigidBodyModel

        self.cfg = load_config(Path(__file__).resolve().parents[2] / "config" / "dcra7.yaml")
        self.dynamics = RigidBodyModel.from_config(self.cfg)
        self.estimator = SimpleNamespace(q_rad=np.zeros(7), qd_rad_s=np.zeros(7))
        self.primary = SimpleNamespace(residual=np.zeros(7))
        self.collector = SimpleNamespace(complete=True)
        self.requests: list = []

    def request_payload(self, mass_kg, com_m, inertia_kgm2, who):  # noqa: ANN001, ANN201
        from rtdaemon.core.payload import check_payload

        self.requests.append((mass_kg, list(com_m), list(inertia_kgm2), who))
        why = check_payload(
            mass_kg,
            com_m,
            inertia_kgm2,
            rated_kg=self.cfg.robot.rated_payload_kg,
            max_com_m=self.cfg.robot.payload_max_com_m,
        )
        if why is not None:
            return False, why
        self.dynamics.set_payload(mass_kg, com_m, inertia_kgm2)
        return True, "applied"


def _rest_in(loop, control, postures, truth) -> None:
    """Hold each posture for a second of 1 kHz cycles with the residual an unmodelled
    ``truth`` payload leaves: the model's gravity minus the true arm's."""
    import pinocchio as pin

    from rtdaemon.core.dynamics import build_model

    true_model = build_model(loop.cfg.urdf_path, loop.cfg.robot.gravity_m_s2, payload=truth)
    for q in postures:
        g_true = pin.computeGeneralizedGravity(true_model, true_model.createData(), q)
        loop.estimator.q_rad[:] = q
        loop.primary.residual[:] = loop.dynamics.gravity(q) - g_true
        for _ in range(1000):
            control.observe()


def test_payload_command_sets_shows_refuses_and_confirms_the_estimate():
    import numpy as np

    from rtdaemon.core.payload import Payload
    from rtdaemon.cycle.control import PayloadControl

    loop = _FakeLoop()
    control = PayloadControl(loop)
    shown = control.handle({"cmd": "payload", "show": True})
    assert shown["payload"]["mass_kg"] == 0.0 and shown["payload_estimate"] is None
    refused = control.handle({"cmd": "payload", "confirm_estimate": True})
    assert refused["granted"] is False and "no estimate" in refused["why"]
    too_heavy = control.handle({"cmd": "payload", "mass_kg": 9.0, "com_m": [0, 0, 0.05]})
    assert too_heavy["granted"] is False and "above the rated" in too_heavy["why"]
    assert control.handle({"cmd": "payload"})["ok"] is False  # no mass: an error reply

    truth = Payload(2.0, (0.01, -0.02, 0.08))
    postures = [
        np.array([0.0, 0.6, 0.0, -0.9, 0.0, 0.5, 0.0]),
        np.array([0.5, 1.0, 0.3, -0.5, 0.8, -0.7, 0.4]),
        np.array([-0.4, 0.3, -0.6, -1.4, -0.9, 1.1, -0.5]),
    ]
    _rest_in(loop, control, postures[:1], truth)
    partial = control.handle({"cmd": "payload", "confirm_estimate": True})
    assert partial["granted"] is False and "incomplete" in partial["why"]
    _rest_in(loop, control, postures[1:], truth)
    est = control.fields()["payload_estimate"]
    assert est["complete"] and est["postures"] == 3
    ok = control.handle({"cmd": "payload", "confirm_estimate": True})
    assert ok["granted"] is True, ok
    assert loop.requests[-1][3] == "control socket"
    assert loop.dynamics.payload.mass_kg == np.float64(est["mass_kg"])
    assert abs(loop.dynamics.payload.mass_kg - 2.0) < 1e-6
    # the model now carries it: from the next cycle the estimator starts again, against it
    control.observe()
    assert control.fields()["payload_estimate"] is None
    set_ = control.handle(
        {
            "cmd": "payload",
            "mass_kg": 1.5,
            "com_m": [0, 0, 0.1],
            "inertia_kgm2": [0.002, 0.002, 0.001],
        }
    )
    assert set_["granted"] is True
    control.observe()
    assert control.fields()["payload"] == {
        "mass_kg": 1.5,
        "com_m": [0.0, 0.0, 0.1],
        "inertia_kgm2": [0.002, 0.002, 0.001],
    }


def test_payload_over_the_socket_with_arguments(tmp_path):
    import threading

    from rtdaemon.cycle.control import ControlServer, PayloadControl

    short = Path(tempfile.mkdtemp(prefix="rtd", dir="/tmp"))
    loop = _FakeLoop()
    payload = PayloadControl(loop)
    server = ControlServer(
        short / "t.sock", {"status": lambda: {"ok": True}}, {"payload": payload.handle}
    )
    server.open()
    replies: dict = {}

    def client() -> None:
        replies["set"] = request(server.path, "payload", mass_kg=2.0, com_m=[0, 0, 0.08])
        replies["bad"] = request(server.path, "payload", mass_kg=float("nan"))
        replies["show"] = request(server.path, "payload", show=True)
        replies["status"] = request(server.path, "status")

    t = threading.Thread(target=client)
    t.start()
    try:
        while t.is_alive():
            server.poll()
            t.join(0.001)
    finally:
        server.close()
        shutil.rmtree(short, ignore_errors=True)
    assert replies["set"]["granted"] is True, replies
    assert replies["bad"]["granted"] is False and "finite" in replies["bad"]["why"]
    assert replies["show"]["payload"]["mass_kg"] == 2.0
    assert replies["status"] == {"ok": True}


def test_payload_show_says_what_an_incomplete_estimate_leaves_open(capsys):
    from rtdaemon.tools.cli import _say_payload

    _say_payload(
        {
            "payload": {"mass_kg": 0.0, "com_m": [0, 0, 0], "inertia_kgm2": [0, 0, 0]},
            "payload_estimate": {
                "mass_kg": 1.9993,
                "com_m": [-0.027, -0.0199, 0.0155],
                "mass_se_kg": 0.0004,
                "com_se_m": [None, 1e-4, None],
                "postures": 1,
                "samples": 2,
                "rank": 3,
                "complete": False,
            },
        }
    )
    out = capsys.readouterr().out
    assert "payload: 0.000 kg" in out
    assert "1.999 +- 0.000 kg" in out and "[unknown, 0.0001, unknown]" in out
    assert "rank 3 of 4 (incomplete: rest in more postures)" in out
