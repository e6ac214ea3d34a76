"""software_identity: version, commit, file hashes; it never fails."""

import hashlib
import subprocess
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
    for key, name in (
        ("urdf", "dcra7.urdf"),
        ("frame_set", "dcra7.dbc"),
        ("config_dbc", "dcra7.dbc"),
    ):
        assert sw[key]["sha256"] == hashlib.sha256((CONFIG_DIR / name).read_bytes()).hexdigest()
    assert sw["config"]["sha256"] == cfg.sha256
    assert sw["frame_set"]["path"] == str(cfg.dbc_path)


def test_commit_from_the_environment_wins(cfg, monkeypatch):
    monkeypatch.setenv(identity.GIT_COMMIT_ENV, "abc123")
    assert identity.software_identity(cfg)["git_commit"] == "abc123"


def test_commit_of_the_checkout_is_git_head(monkeypatch):
    monkeypatch.delenv(identity.GIT_COMMIT_ENV, raising=False)
    root = Path(identity.__file__).resolve().parents[1]
    if not (root / ".git").exists():
        pytest.skip("not a git checkout")
    head = subprocess.run(
        ["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert identity.git_commit() == head


def _repo(tmp_path, head, files=None):
    git = tmp_path / ".git"
    git.mkdir(parents=True)
    (git / "HEAD").write_text(head)
    for name, text in (files or {}).items():
        (git / name).parent.mkdir(parents=True, exist_ok=True)
        (git / name).write_text(text)
    return tmp_path


def test_head_read_from_loose_packed_and_detached_refs(tmp_path):
    sha = "a" * 40
    assert (
        identity._read_head(
            _repo(tmp_path / "1", "ref: refs/heads/main\n", {"refs/heads/main": sha + "\n"})
        )
        == sha
    )
    packed = {"packed-refs": f"# pack-refs\n{sha} refs/heads/main\n"}
    assert identity._read_head(_repo(tmp_path / "2", "ref: refs/heads/main\n", packed)) == sha
    assert identity._read_head(_repo(tmp_path / "3", sha + "\n")) == sha
    assert identity._read_head(_repo(tmp_path / "4", "ref: refs/heads/gone\n")) is None
    assert identity._read_head(_repo(tmp_path / "5", "garbage\n")) is None


def test_a_missing_file_hashes_to_none(tmp_path):
    assert identity.file_sha256(tmp_path / "gone") is None
    assert identity.file_sha256(None) is None


def test_version_flag(capsys):
    from rtdaemon.tools.cli import main

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"rtdaemon {identity.software_version()}"
