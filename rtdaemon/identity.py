"""What software and which files a run used, for the ``start`` event.

:func:`software_identity` never fails: a value it cannot know is ``None``.
"""

from __future__ import annotations

import hashlib
import os
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any

import rtdaemon

__all__ = ["GIT_COMMIT_ENV", "file_sha256", "git_commit", "software_identity", "software_version"]

#: Set by a packager or a deployment to the commit the install was built from.
GIT_COMMIT_ENV = "RTDAEMON_GIT_COMMIT"


def software_version() -> str:
    """The installed distribution's version, else the package's ``__version__``."""
    try:
        return metadata.version("rtdaemon")
    except metadata.PackageNotFoundError:
        return rtdaemon.__version__


_HEX = frozenset("0123456789abcdef")


def _is_sha(text: str) -> bool:
    return len(text) in (40, 64) and set(text) <= _HEX


def _read_head(src: Path) -> str | None:
    """HEAD's commit read from the files of ``src/.git`` (no subprocess: the daemon may run at
    a realtime priority, and a forked ``git`` would inherit it)."""
    git = src / ".git"
    if git.is_file():  # a worktree or submodule: "gitdir: <path>"
        text = git.read_text().strip()
        if not text.startswith("gitdir:"):
            return None
        git = (src / text[len("gitdir:") :].strip()).resolve()
    common = git
    if (git / "commondir").is_file():
        common = (git / (git / "commondir").read_text().strip()).resolve()
    head = (git / "HEAD").read_text().strip()
    if not head.startswith("ref:"):
        return head if _is_sha(head) else None  # detached
    ref = head[len("ref:") :].strip()
    for base in (git, common):
        if (base / ref).is_file():
            commit = (base / ref).read_text().strip()
            return commit if _is_sha(commit) else None
    packed = common / "packed-refs"
    if packed.is_file():
        for line in packed.read_text().splitlines():
            parts = line.split()
            if len(parts) == 2 and parts[1] == ref and _is_sha(parts[0]):
                return parts[0]
    return None


@lru_cache(maxsize=1)
def _checkout_commit() -> str | None:
    """The commit of the source checkout this package was imported from; None if it is not a
    checkout (an installed copy) or anything about it cannot be read."""
    src = Path(rtdaemon.__file__).resolve().parents[1]
    if not (src / ".git").exists():
        return None
    try:
        return _read_head(src)
    except (OSError, UnicodeDecodeError, ValueError):
        return None


def git_commit() -> str | None:
    """``$RTDAEMON_GIT_COMMIT``, else HEAD of the source checkout, else None."""
    return os.environ.get(GIT_COMMIT_ENV) or _checkout_commit()


def file_sha256(path: str | Path | None) -> str | None:
    """The sha256 of a file's bytes; None if there is no such (readable) file."""
    if path is None:
        return None
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def software_identity(
    cfg: Any, frame_set_path: str | Path | None = None, frame_set_sha256: str | None = None
) -> dict[str, Any]:
    """The software and the files of a run: version, commit, and the sha256 of each file.

    ``frame_set_path`` is the DBC the codec was compiled from (the default: the config's
    ``bus.dbc``) and ``frame_set_sha256`` the hash of the bytes compiled
    (``FrameSet.sha256``; default: the file's hash now); the config's own ``bus.dbc`` is
    recorded as well, so a run whose codec came from another file says so.
    """
    fs = Path(frame_set_path) if frame_set_path is not None else cfg.dbc_path
    fs_sha = frame_set_sha256 or file_sha256(fs)
    return {
        "rtdaemon_version": software_version(),
        "git_commit": git_commit(),
        "config": {"path": str(cfg.source_path), "sha256": cfg.sha256 or None},
        "urdf": {"path": str(cfg.urdf_path), "sha256": file_sha256(cfg.urdf_path)},
        "frame_set": {"path": str(fs), "sha256": fs_sha},
        "config_dbc": {"path": str(cfg.dbc_path), "sha256": file_sha256(cfg.dbc_path)},
    }
