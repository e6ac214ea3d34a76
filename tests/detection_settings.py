"""A dcra7 config whose detection and compensation settings the test states itself.

``config/dcra7.yaml`` ships detection calibrated for the as-built arm (state-dependent levels,
link-side friction compensated, a contact level at 0.8 of the collision level): values that
move whenever the arm is re-calibrated, and a friction compensation that the simulator's exact
arm (no link friction) does not have. A test of the chain itself (the loop's levels, the
pipeline, the payload model, the gap policies) uses :func:`paper_config` instead: the paper's
fixed thresholds (Sec. 6.1: 10 % of peak torque), the schema's defaults for every other
detection key (no velocity or acceleration term, no separate contact level) and no friction
compensation; a test names whatever it needs on top (``paper_config(contact_fraction=0.6)``).

Import as ``from tests.detection_settings import ...`` (the project root is on the path).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from rtdaemon.config import Config, config_from_mapping

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"

#: paper Sec. 6.1: 15 / 15 / 8 Nm on j1 / j2 / j4 (10 % of peak torque), the same 10 % elsewhere
PAPER_THRESHOLDS_NM = (15.0, 15.0, 8.0, 8.0, 3.0, 3.0, 3.0)


def dcra7_mapping() -> dict[str, Any]:
    """``config/dcra7.yaml`` as parsed YAML, a fresh copy to edit."""
    return yaml.safe_load((CONFIG_DIR / "dcra7.yaml").read_text())


def paper_mapping(**detection: Any) -> dict[str, Any]:
    """dcra7.yaml's mapping with ``detection`` = the paper's thresholds plus ``detection``'s
    keys (schema defaults for the rest) and no ``compensation`` section (schema default:
    nothing compensated)."""
    data = dcra7_mapping()
    data["detection"] = {"thresholds_nm": list(PAPER_THRESHOLDS_NM), **detection}
    data.pop("compensation", None)
    return data


def paper_config(**detection: Any) -> Config:
    """:func:`paper_mapping` validated; its files (URDF, DBC) resolve in ``config/``."""
    return config_from_mapping(
        paper_mapping(**detection), source_path=str(CONFIG_DIR / "dcra7_paper_detection.yaml")
    )
