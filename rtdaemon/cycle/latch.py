"""The two safety facts that must outlive the process: *running* and *latched*.

* *running*: from the start of ``rtdaemon run`` to its clean exit. Found at start, it means the
  previous run ended uncleanly (crash, SIGKILL, watchdog restart, power loss).
* *latched*: from any trip to a granted re-arm. It survives clean exits, restarts and power loss.

A start that finds either comes up latched (STOPPED, sending STOP). A clean stop from ARMED
leaves neither. Each fact is a small JSON file with its own SHA-256, written to a temporary name,
fsync'd, renamed and the directory fsync'd, so after a power loss it is either the old or the new
file, never half of one. A file that cannot be read or whose checksum does not match means
latched, and the reason says which file and why.

Where: systemd's ``$STATE_DIRECTORY`` (``StateDirectory=rtdaemon`` in the unit: persistent,
``/var/lib/rtdaemon``), else the config's ``audit.state_directory``. Never the
``RuntimeDirectory`` (tmpfs: a power loss would clear the latch).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from pathlib import Path
from typing import Any

__all__ = ["SafetyFacts", "state_directory"]

_FORMAT = "rtdaemon-safety-fact/1"


def state_directory(configured: str) -> Path:
    """``$STATE_DIRECTORY`` (its first entry) if systemd set it, else ``configured``."""
    env = os.environ.get("STATE_DIRECTORY")
    return Path(env.split(":")[0]) if env else Path(configured)


def _digest(body: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(body, sort_keys=True).encode()).hexdigest()


class SafetyFacts:
    """The *running* and *latched* facts of one robot in ``directory``."""

    def __init__(self, directory: str | Path, robot: str) -> None:
        self.directory = Path(directory)
        self.running_path = self.directory / f"{robot}.running"
        self.latched_path = self.directory / f"{robot}.latched"

    # ------------------------------------------------------------------ reading

    def read(self) -> tuple[str | None, dict[str, Any] | None]:
        """Why this start must come up latched (None: it need not), and the latched trip's
        record when there is one."""
        reasons = []
        record = None
        for path, what in ((self.latched_path, "latched"), (self.running_path, "running")):
            try:
                body = self._load(path)
            except FileNotFoundError:
                continue
            except (OSError, ValueError) as exc:
                reasons.append(
                    f"state file {path} unreadable or corrupted ({exc}): treated as latched"
                )
                continue
            if what == "latched":
                record = body
                reasons.append(
                    f"latched by a trip ({body.get('reason')}, "
                    f"{body.get('fault')}) at {body.get('ts_wall')}, never re-armed"
                )
            else:
                reasons.append(
                    f"the previous run (pid {body.get('pid')}, started "
                    f"{body.get('ts_wall')}) did not end cleanly"
                )
        return ("; ".join(reasons) if reasons else None), record

    @staticmethod
    def _load(path: Path) -> dict[str, Any]:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text)
        if not isinstance(data, dict) or data.get("format") != _FORMAT:
            raise ValueError("not a safety-fact file")
        body, digest = data.get("body"), data.get("sha256")
        if not isinstance(body, dict) or digest != _digest(body):
            raise ValueError("checksum mismatch")
        return body

    # ------------------------------------------------------------------ writing

    def check_writable(self) -> tuple[bool, str]:
        """Whether the facts can be persisted here (made at start, before anything else)."""
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            probe = self.directory / ".rtdaemon-write-probe"
            self._write(probe, {"probe": True})
            probe.unlink()
        except OSError as exc:
            return False, f"state directory {self.directory}: {exc.strerror or exc}"
        return True, str(self.directory)

    def set_running(self) -> tuple[bool, str]:
        return self._try_write(self.running_path, {"fact": "running", "pid": os.getpid()})

    def clear_running(self) -> tuple[bool, str]:
        return self._try_unlink(self.running_path)

    def set_latched(self, **trip: Any) -> tuple[bool, str]:
        return self._try_write(self.latched_path, {"fact": "latched", "pid": os.getpid(), **trip})

    def clear_latched(self) -> tuple[bool, str]:
        """Clear the latch (a granted re-arm): refused unless the directory takes writes now,
        so a re-arm never leaves a latch the next start could not keep."""
        ok, why = self.check_writable()
        if not ok:
            return False, why
        return self._try_unlink(self.latched_path)

    def _try_write(self, path: Path, body: dict[str, Any]) -> tuple[bool, str]:
        try:
            self._write(
                path, {**body, "ts_wall": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
            )
        except OSError as exc:
            return False, f"{path}: {exc.strerror or exc}"
        return True, str(path)

    def _try_unlink(self, path: Path) -> tuple[bool, str]:
        try:
            path.unlink(missing_ok=True)
            self._fsync_dir()
        except OSError as exc:
            return False, f"{path}: {exc.strerror or exc}"
        return True, str(path)

    def _write(self, path: Path, body: dict[str, Any]) -> None:
        data = json.dumps({"format": _FORMAT, "body": body, "sha256": _digest(body)}) + "\n"
        tmp = path.with_name(path.name + ".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            os.write(fd, data.encode())
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        self._fsync_dir()

    def _fsync_dir(self) -> None:
        fd = os.open(self.directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
