"""The persisted safety facts: what a start reads, and what makes it come up latched."""

from __future__ import annotations

import json
import os

import pytest

from rtdaemon.cycle.latch import SafetyFacts, state_directory


def test_a_fresh_directory_needs_no_latch(tmp_path):
    facts = SafetyFacts(tmp_path / "state", "arm")
    assert facts.check_writable()[0]
    assert facts.read() == (None, None)


def test_running_left_behind_means_latched(tmp_path):
    SafetyFacts(tmp_path, "arm").set_running()
    why, record = SafetyFacts(tmp_path, "arm").read()  # a new process (or after power loss)
    assert "did not end cleanly" in why and record is None


def test_the_latch_survives_a_clean_exit_until_cleared(tmp_path):
    facts = SafetyFacts(tmp_path, "arm")
    facts.set_running()
    facts.set_latched(reason="COLLISION", fault="NONE", cycle=812)
    facts.clear_running()  # a clean exit
    why, record = SafetyFacts(tmp_path, "arm").read()
    assert "latched by a trip (COLLISION" in why
    assert record["reason"] == "COLLISION" and record["cycle"] == 812
    facts.clear_latched()  # a granted re-arm
    assert SafetyFacts(tmp_path, "arm").read() == (None, None)


def test_facts_are_per_robot(tmp_path):
    SafetyFacts(tmp_path, "left").set_latched(reason="COLLISION", fault="NONE", cycle=1)
    assert SafetyFacts(tmp_path, "right").read() == (None, None)


@pytest.mark.parametrize("damage", ["garbage", "truncated", "edited", "empty", "directory"])
def test_an_unreadable_or_corrupted_state_file_means_latched_and_says_so(tmp_path, damage):
    facts = SafetyFacts(tmp_path, "arm")
    facts.set_latched(reason="COLLISION", fault="NONE", cycle=5)
    path = facts.latched_path
    text = path.read_text()
    if damage == "garbage":
        path.write_bytes(b"\x00\xff not json")
    elif damage == "truncated":
        path.write_text(text[: len(text) // 2])
    elif damage == "edited":  # someone "fixed" the reason by hand: the checksum says no
        data = json.loads(text)
        data["body"]["reason"] = "NONE"
        path.write_text(json.dumps(data))
    elif damage == "empty":
        path.write_text("")
    else:
        path.unlink()
        path.mkdir()
    why, _ = SafetyFacts(tmp_path, "arm").read()
    assert why is not None and str(path) in why and "treated as latched" in why


def test_a_directory_that_cannot_be_written_is_reported(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")  # a regular file where the directory should be: fails as root too
    ok, why = SafetyFacts(blocker / "state", "arm").check_writable()
    assert not ok and str(blocker / "state") in why


def test_writes_leave_no_temporary_file(tmp_path):
    facts = SafetyFacts(tmp_path, "arm")
    facts.set_running()
    facts.set_latched(reason="E2E_FAULT", fault="BAD_FRAMES", cycle=3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["arm.latched", "arm.running"]


def test_systemd_state_directory_wins(tmp_path, monkeypatch):
    monkeypatch.setenv("STATE_DIRECTORY", f"{tmp_path}/a:{tmp_path}/b")
    assert state_directory("state") == tmp_path / "a"
    monkeypatch.delenv("STATE_DIRECTORY")
    assert state_directory("state") == type(tmp_path)("state")
    assert os.path.basename(state_directory("x/y")) == "y"
