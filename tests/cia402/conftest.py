"""Fixtures of the cia402 tests (helpers in cia402rig.py)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cia402rig import CONFIG, Pair  # noqa: E402

from rtdaemon.config import Config, load_config  # noqa: E402


@pytest.fixture(scope="session")
def cfg() -> Config:
    return load_config(CONFIG)


@pytest.fixture
def pair(cfg: Config):
    made: list[Pair] = []

    def make(**kw: Any) -> Pair:
        p = Pair(cfg, **kw)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()
