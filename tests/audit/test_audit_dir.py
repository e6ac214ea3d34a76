"""An audit directory that cannot be created or written: AuditError, one line, exit 2."""

import shutil
import subprocess

import pytest

from rtdaemon.audit import AuditError, AuditTrail
from rtdaemon.tools import cli
from rtdaemon.tools.output import EXIT_BAD_INPUT


def test_parent_is_a_file(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(AuditError) as err:
        AuditTrail.create(f, "x")
    assert str(err.value) == f"audit directory {f}: cannot be created (Not a directory)"
    with pytest.raises(AuditError) as err:
        AuditTrail.create(f / "sub", "x")
    assert str(err.value).startswith(f"audit directory {f / 'sub'}: cannot be created (")


@pytest.fixture
def immutable_dir(tmp_path):
    """A directory even root cannot write into (chattr +i); skipped where chattr can't."""
    d = tmp_path / "ro"
    d.mkdir()
    if (
        shutil.which("chattr") is None
        or subprocess.run(["chattr", "+i", str(d)], capture_output=True).returncode != 0
    ):
        pytest.skip("chattr +i not available here")
    try:
        yield d
    finally:
        subprocess.run(["chattr", "-i", str(d)], check=True)


def test_read_only_parent(immutable_dir):
    with pytest.raises(AuditError) as err:
        AuditTrail.create(immutable_dir, "x")
    assert (
        str(err.value) == f"audit directory {immutable_dir}: not writable (Operation not permitted)"
    )
    with pytest.raises(AuditError):  # a parent to create under it
        AuditTrail.create(immutable_dir / "audit", "x")
    assert list(immutable_dir.iterdir()) == []


def test_cli_says_one_line_and_exits_2(immutable_dir, capsys):
    rc = cli.main(["simulate", "--scenario", "clamp", "--out", str(immutable_dir)])
    assert rc == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert (
        err == f"rtdaemon: audit directory {immutable_dir}: not writable "
        "(Operation not permitted)\n"
    )
