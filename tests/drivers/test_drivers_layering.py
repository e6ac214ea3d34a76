"""drivers imports neither rtdaemon nor sim_bus, and its package namespace exports the API."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

SCRIPT = """
import sys
import drivers
import drivers.bus, drivers.bustime, drivers.codec, drivers.crc8, drivers.e2e
import drivers.errors, drivers.frameset, drivers.frameset_gen, drivers.status, drivers.tables
bad = sorted(m for m in sys.modules if m.split('.')[0] in ('rtdaemon', 'sim_bus'))
assert not bad, bad
assert drivers.__file__ is not None, 'drivers resolved as a namespace package'
for name in drivers.__all__:
    getattr(drivers, name)
print('ok')
"""


def test_no_upward_imports_and_exports():
    result = subprocess.run(
        [sys.executable, "-c", SCRIPT], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"
