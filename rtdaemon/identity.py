"""What software and which files a run used, for the ``start`` event.

:func:`software_identity` never fails: a value it cannot know is ``None``.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any

import rtdaemon

__all__ = ["GIT_COMMIT_ENV", "file_sha256", "git_commit", "software_identity",
           "software_version"]

#: Set by a packager or a deployment to the commit the install was built from.
GIT_COMMIT_ENV = "RTDAEMON_GIT_COMMIT"


def software_version() -> str:
    """The installed distribution's version, else the package's ``__version__``."""
    try:
        return metadata.version("rtdaemon")
    except metadata.PackageNotFoundError:
        return rtdaemon.__version__


@lru_cache(maxsize=1)
def _checkout_commit() -> str | None:
    src = Path(rtdaemon.__file__).resolve().parents[1]
    if not (src / ".git").exists():  # an installed copy, not a checkout
        return None
    try:
        out = subprocess.run(["git", "-C", str(src), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    return commit if out.returncode == 0 and commit else None


def git_commit() -> str | None:
    """``$RTDAEMON_GIT_COMMIT``, else ``git rev-parse HEAD`` of the source checkout, else None."""
    return os.environ.get(GIT_COMMIT_ENV) or _checkout_commit()


def file_sha256(path: str | Path | None) -> str | None:
    """The sha256 of a file's bytes; None if there is no such (readable) file."""
    if path is None:
        return None
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def software_identity(cfg: Any, frame_set_path: str | Path | None = None) -> dict[str, Any]:
    """The software and the files of a run: version, commit, and the sha256 of each file.

    ``frame_set_path`` is the DBC the codec was compiled from (the default: the config's
    ``bus.dbc``); the config's own ``bus.dbc`` is recorded as well, so a run whose codec came
    from another file says so.
    """
    fs = Path(frame_set_path) if frame_set_path is not None else cfg.dbc_path
    return {
        "rtdaemon_version": software_version(),
        "git_commit": git_commit(),
        "config": {"path": str(cfg.source_path), "sha256": cfg.sha256 or None},
        "urdf": {"path": str(cfg.urdf_path), "sha256": file_sha256(cfg.urdf_path)},
        "frame_set": {"path": str(fs), "sha256": file_sha256(fs)},
        "config_dbc": {"path": str(cfg.dbc_path), "sha256": file_sha256(cfg.dbc_path)},
    }
