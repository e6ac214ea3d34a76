"""software_identity: version, commit, file hashes; it never fails."""

import hashlib
from pathlib import Path

import pytest

from rtdaemon import __version__, identity
from rtdaemon.config import load_config

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


@pytest.fixture
def cfg():
    return load_config(CONFIG_DIR / "dcra7.yaml")


def test_identity_hashes_the_three_files(cfg):
    sw = identity.software_identity(cfg)
    assert sw["rtdaemon_version"] == __version__
    for key, name in (("urdf", "dcra7.urdf"), ("frame_set", "dcra7.dbc"),
                      ("config_dbc", "dcra7.dbc")):
        assert sw[key]["sha256"] == hashlib.sha256((CONFIG_DIR / name).read_bytes()).hexdigest()
    assert sw["config"]["sha256"] == cfg.sha256
    assert sw["frame_set"]["path"] == str(cfg.dbc_path)


def test_commit_from_the_environment_wins(cfg, monkeypatch):
    monkeypatch.setenv(identity.GIT_COMMIT_ENV, "abc123")
    assert identity.software_identity(cfg)["git_commit"] == "abc123"


def test_commit_without_git_is_none_not_an_error(monkeypatch):
    monkeypatch.delenv(identity.GIT_COMMIT_ENV, raising=False)
    monkeypatch.setenv("PATH", "/nonexistent")
    identity._checkout_commit.cache_clear()
    try:
        assert identity.git_commit() is None
    finally:
        identity._checkout_commit.cache_clear()


def test_a_missing_file_hashes_to_none(tmp_path):
    assert identity.file_sha256(tmp_path / "gone") is None
    assert identity.file_sha256(None) is None


def test_version_flag(capsys):
    from rtdaemon.tools.cli import main

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"rtdaemon {identity.software_version()}"
