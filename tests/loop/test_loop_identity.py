"""The start event records the software and the files of the run (issue 9)."""

import hashlib

from rtdaemon import __version__
from rtdaemon.audit import read_events


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_start_event_records_version_commit_and_file_hashes(rig):
    r = rig()
    r.run(5)
    r.close()
    events, _ = read_events(r.trail.run_dir)
    start = next(e for e in events if e["event"] == "start")
    sw = start["software"]
    cfg = r.loop.cfg
    assert sw["rtdaemon_version"] == __version__
    assert sw["git_commit"] is None or len(sw["git_commit"]) == 40
    assert sw["config"]["sha256"] == cfg.sha256 == start["config_sha256"]
    assert sw["urdf"]["sha256"] == _sha(cfg.urdf_path)
    assert sw["frame_set"]["sha256"] == _sha(r.loop.codec.frame_set.path)
    # the codec is the configured bus.dbc's, and the hash is of the bytes it was compiled from
    assert sw["frame_set"]["path"] == str(cfg.dbc_path)
    assert sw["frame_set"]["sha256"] == r.loop.codec.frame_set.sha256 == _sha(cfg.dbc_path)
    assert sw["config_dbc"]["sha256"] == _sha(cfg.dbc_path)
