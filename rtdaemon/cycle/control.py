"""The daemon's local control socket: ``rtdaemon status``, ``rtdaemon rearm``, ``rtdaemon payload``.

A Unix stream socket in ``$RUNTIME_DIRECTORY`` (systemd's ``RuntimeDirectory=``; else the state
directory), named ``<robot>.sock``, mode 0660 (the service's group may ask). The protocol is one
line each way: the request a JSON object ``{"cmd": "status"}`` or ``{"cmd": "rearm"}`` (a bare
``status`` / ``rearm`` line is accepted too), the reply one JSON object with ``ok``. Commands
with arguments (``payload``) carry them as further keys of the request object.

:class:`PayloadControl` serves ``payload``: set a payload (``loop.request_payload``, checked by
the loop), show the current one and the resting estimate, or apply the estimate the operator
confirms. It also feeds the :class:`~rtdaemon.core.payload.RestingPayloadEstimator` after each
cycle; the estimate is only ever applied by that confirmation.

Nothing here blocks the cycle: every socket is non-blocking, and :meth:`ControlServer.poll` is
called by the service's loop between cycles (at most once every few cycles), in the loop's own
thread, so a re-arm runs exactly where SIGUSR1's does. A request is bounded in size
(:data:`MAX_REQUEST_BYTES`) and in time (:data:`REQUEST_TIMEOUT_S`), at most
:data:`MAX_CLIENTS` are served at once; a malformed request gets an error reply, nothing a
client sends can end the daemon.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = [
    "ControlServer",
    "PayloadControl",
    "control_socket_path",
    "request",
    "MAX_REQUEST_BYTES",
    "REQUEST_TIMEOUT_S",
]

MAX_REQUEST_BYTES = 4096
REQUEST_TIMEOUT_S = 2.0
MAX_CLIENTS = 8
#: accepted connections per poll, at most (a connect storm cannot hold the loop)
MAX_ACCEPTS_PER_POLL = 4


def control_socket_path(robot: str, state_dir: str | Path) -> Path:
    """``$RUNTIME_DIRECTORY/<robot>.sock`` (the first of several), else in ``state_dir``."""
    runtime = os.environ.get("RUNTIME_DIRECTORY", "").split(":")[0]
    return Path(runtime or state_dir) / f"{robot}.sock"


class _Client:
    __slots__ = ("sock", "buf", "deadline")

    def __init__(self, sock: socket.socket, deadline: float) -> None:
        self.sock = sock
        self.buf = b""
        self.deadline = deadline


class ControlServer:
    """``handlers``: command name -> a callable returning the reply's fields (a dict);
    ``arg_handlers``: the same for commands that take the request object (its other keys)."""

    def __init__(
        self,
        path: str | Path,
        handlers: dict[str, Callable[[], dict[str, Any]]],
        arg_handlers: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] | None = None,
    ) -> None:
        self.path = Path(path)
        self.handlers = handlers
        self.arg_handlers = dict(arg_handlers or {})
        self._clients: list[_Client] = []
        self.requests = 0
        self.errors = 0
        self._sock: socket.socket | None = None

    def open(self) -> None:
        """Bind and listen; raises OSError (the caller says so and supervises without it)."""
        p = self.path
        if len(os.fsencode(p)) >= 108:
            raise OSError(f"socket path too long for AF_UNIX ({len(os.fsencode(p))} bytes)")
        p.parent.mkdir(parents=True, exist_ok=True)
        try:
            st = p.lstat()
        except FileNotFoundError:
            st = None
        if st is not None:
            if not stat.S_ISSOCK(st.st_mode):
                raise OSError(f"{p} exists and is not a socket")
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            probe.settimeout(0.2)
            try:
                probe.connect(str(p))
            except OSError:
                p.unlink()  # stale: nobody listens
            else:
                raise OSError(f"{p}: another daemon answers on it")
            finally:
                probe.close()
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            old = os.umask(0o117)
            try:
                s.bind(str(p))
            finally:
                os.umask(old)
            os.chmod(p, 0o660)
            s.listen(MAX_CLIENTS)
            s.setblocking(False)
        except BaseException:
            s.close()
            raise
        self._sock = s

    def poll(self) -> None:
        """Accept, read, answer what is complete; never blocks, never raises."""
        s = self._sock
        if s is None:
            return
        now = time.monotonic()
        for _ in range(MAX_ACCEPTS_PER_POLL):
            try:
                conn, _addr = s.accept()
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            conn.setblocking(False)
            if len(self._clients) >= MAX_CLIENTS:
                self._reply(conn, {"ok": False, "error": "busy: too many clients"})
                continue
            self._clients.append(_Client(conn, now + REQUEST_TIMEOUT_S))
        if self._clients:
            self._clients = [c for c in self._clients if not self._serve(c, now)]

    def _serve(self, c: _Client, now: float) -> bool:
        """True when the client is done (answered or dropped)."""
        try:
            data = c.sock.recv(MAX_REQUEST_BYTES + 1 - len(c.buf))
        except (BlockingIOError, InterruptedError):
            data = None
        except OSError:
            c.sock.close()
            return True
        if data is not None:
            c.buf += data
            line, nl, _rest = c.buf.partition(b"\n")
            if nl or data == b"":
                if not line.strip():
                    self.errors += 1
                    self._reply(c.sock, {"ok": False, "error": "empty request"})
                else:
                    self._reply(c.sock, self.handle(line))
                return True
            if len(c.buf) > MAX_REQUEST_BYTES:
                self.errors += 1
                self._reply(
                    c.sock, {"ok": False, "error": f"request longer than {MAX_REQUEST_BYTES} bytes"}
                )
                return True
        if now > c.deadline:
            self.errors += 1
            self._reply(
                c.sock,
                {"ok": False, "error": f"no complete request line within {REQUEST_TIMEOUT_S:g} s"},
            )
            return True
        return False

    def handle(self, line: bytes) -> dict[str, Any]:
        """One request line to its reply."""
        self.requests += 1
        req: Any = {}
        try:
            text = line.decode("utf-8").strip()
            if text.startswith("{"):
                req = json.loads(text)
                cmd = req.get("cmd") if isinstance(req, dict) else None
            else:
                cmd = text
        except (UnicodeDecodeError, ValueError) as err:
            self.errors += 1
            return {"ok": False, "error": f"malformed request: {type(err).__name__}"}
        fn: Callable[[], dict[str, Any]] | None = None
        if isinstance(cmd, str):
            fn = self.handlers.get(cmd)
            arg_fn = self.arg_handlers.get(cmd)
            if fn is None and arg_fn is not None:
                args = req if isinstance(req, dict) else {}

                def fn() -> dict[str, Any]:
                    return arg_fn(args)

        if fn is None:
            self.errors += 1
            return {
                "ok": False,
                "error": f"unknown command {str(cmd)[:40]!r}; known: "
                + ", ".join(sorted([*self.handlers, *self.arg_handlers])),
            }
        try:
            return fn()
        except Exception as err:  # a handler's bug must not end supervision
            self.errors += 1
            return {"ok": False, "error": f"{type(err).__name__}: {err}"[:300]}

    @staticmethod
    def _reply(conn: socket.socket, reply: dict[str, Any]) -> None:
        try:
            conn.send((json.dumps(reply, default=str) + "\n").encode()[:65536])
        except OSError:
            pass  # the client went away, or its buffer is full: its loss
        finally:
            conn.close()

    def close(self) -> None:
        for c in self._clients:
            c.sock.close()
        self._clients = []
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            try:
                self.path.unlink()
            except OSError:
                pass


def request(path: str | Path, cmd: str, timeout_s: float = 5.0, **fields: Any) -> dict[str, Any]:
    """The client side: one request (``fields`` its arguments), its reply. Raises OSError /
    ValueError."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(str(path))
        s.sendall((json.dumps({"cmd": cmd, **fields}) + "\n").encode())
        buf = b""
        while b"\n" not in buf:
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    reply = json.loads(buf.decode())
    if not isinstance(reply, dict):
        raise ValueError("reply is not a JSON object")
    return reply


class PayloadControl:
    """The ``payload`` command and the resting estimate of a running loop.

    ``loop`` needs ``request_payload(mass_kg, com_m, inertia_kgm2, who) -> (ok, why)``, a
    ``dynamics`` (:class:`~rtdaemon.core.dynamics.RigidBodyModel`), ``estimator`` (the link
    state: ``q_rad``, ``qd_rad_s``), ``primary.residual`` and ``collector.complete``.
    :meth:`observe` after every cycle feeds the estimator (preallocated adds; nothing when the
    cycle was incomplete).
    """

    WHO = "control socket"

    def __init__(self, loop: Any, estimator: Any | None = None) -> None:
        from rtdaemon.core.payload import RestingPayloadEstimator

        self.loop = loop
        dyn = loop.dynamics
        self._seen_payload = dyn.payload
        self.estimator = (
            estimator
            if estimator is not None
            else RestingPayloadEstimator(dyn.model, dyn.flange_frame_id, model_payload=dyn.payload)
        )

    def observe(self) -> None:
        """One cycle's resting evidence (call between cycles, in the loop's thread)."""
        loop = self.loop
        payload = loop.dynamics.payload
        if payload is not self._seen_payload:
            # the model's payload changed: the residual now measures against the new one
            self._seen_payload = payload
            self.estimator.set_model_payload(payload)
        residual = loop.primary.residual
        if residual is None or not loop.collector.complete:
            return
        link = loop.estimator
        self.estimator.update(link.q_rad, link.qd_rad_s, residual)

    def fields(self) -> dict[str, Any]:
        """The current payload and the estimate, for ``status`` and ``payload --show``."""
        est = self.estimator.estimate()
        return {
            "payload": self.loop.dynamics.payload.as_dict(),
            "payload_estimate": None if est is None else est.as_dict(),
        }

    def handle(self, req: dict[str, Any]) -> dict[str, Any]:
        """``{"cmd": "payload", "mass_kg", "com_m", ["inertia_kgm2"]}`` sets a payload;
        ``"show": true`` shows; ``"confirm_estimate": true`` applies the estimate."""
        if req.get("show"):
            return {"ok": True, **self.fields()}
        if req.get("confirm_estimate"):
            est = self.estimator.estimate()
            if est is None:
                return {
                    "ok": True,
                    "granted": False,
                    "why": "no estimate: the arm has not rested long enough yet",
                }
            if not est.complete:
                return {
                    "ok": True,
                    "granted": False,
                    "estimate": est.as_dict(),
                    "why": f"the estimate is incomplete (rank {est.rank} of 4 from "
                    f"{est.postures} posture(s)): rest in more postures",
                }
            mass, com, inertia = est.mass_kg, list(est.com_m), [0.0, 0.0, 0.0]
        else:
            mass = req.get("mass_kg")
            com = req.get("com_m", [0.0, 0.0, 0.0])
            inertia = req.get("inertia_kgm2", [0.0, 0.0, 0.0])
            if mass is None:
                return {"ok": False, "error": "payload needs mass_kg (or show / confirm_estimate)"}
        ok, why = self.loop.request_payload(mass, com, inertia, self.WHO)
        return {
            "ok": True,
            "granted": bool(ok),
            "why": why,
            "requested": {"mass_kg": mass, "com_m": com, "inertia_kgm2": inertia},
        }
