"""A realtime clock closed gives the process back what it had: its scheduling policy and
priority, the GIL switch interval (before, close left SCHED_FIFO in place, so every test after
an in-process realtime run ran at SCHED_FIFO)."""

from __future__ import annotations

import os
import sys

import pytest

from rtdaemon.cycle.clock import RealtimeClock


def test_close_restores_the_scheduler_and_the_switch_interval():
    before = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    switch = sys.getswitchinterval()
    clock = RealtimeClock(0.001, rt_priority=10, lock_memory=False)
    clock.start()
    if clock.granted.get("sched_fifo") != 10:
        pytest.skip(f"SCHED_FIFO not granted here: {clock.granted.get('sched_fifo_error')}")
    assert os.sched_getscheduler(0) == os.SCHED_FIFO
    clock.close()
    assert (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority) == before
    assert sys.getswitchinterval() == switch
