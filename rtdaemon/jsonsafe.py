"""Plain JSON from what the daemon has at hand (numpy values, paths, tuples, NaN).

One place for the conversions the audit events, the record sidecars and the CLI's JSON files
all need, so they render the same value the same way.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["json_default", "plain"]


def json_default(v: Any) -> Any:
    """``json.dumps(default=...)``: numpy arrays and scalars, sets, tuples, paths; else repr."""
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, (set, frozenset, tuple)):
        return list(v)
    if isinstance(v, Path):
        return str(v)
    return repr(v)


def plain(v: Any, *, drop_private: bool = False) -> Any:
    """A copy of ``v`` made of dicts, lists, str, int, float, bool and None.

    NaN and infinities become None (JSON has neither); with ``drop_private`` the keys that
    start with ``_`` (in-memory extras such as arrays kept for plotting) are left out.
    """
    if isinstance(v, Mapping):
        return {
            str(k): plain(x, drop_private=drop_private)
            for k, x in v.items()
            if not (drop_private and str(k).startswith("_"))
        }
    if isinstance(v, (list, tuple)):
        return [plain(x, drop_private=drop_private) for x in v]
    if isinstance(v, np.ndarray):
        return plain(v.tolist())
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, Path):
        return str(v)
    return v
