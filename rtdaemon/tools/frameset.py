"""``rtdaemon frameset CONFIG``: the robot's DBC, generated from its config.

The config is read and validated (:func:`rtdaemon.config.config_from_mapping`) without the
check of the files it names: its ``bus.dbc`` is usually the file this command is about to
write. The text comes from :func:`drivers.frameset_gen.generate_dbc` (the layout rules are its
docstring); what cannot be generated is a :class:`~rtdaemon.config.ConfigError` naming the key.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from drivers.frameset_gen import FrameSetGenError, generate_dbc
from rtdaemon.config import Config, ConfigError, config_from_mapping, read_yaml_file

__all__ = ["frameset_for_config", "frameset_text"]


def frameset_for_config(cfg: Config) -> str:
    """The DBC text of ``cfg``'s robot (its name, its joints)."""
    try:
        return generate_dbc(
            cfg.robot.name,
            cfg.joints,
            source=Path(cfg.source_path).name,
            cycle_period_s=cfg.cycle.period_s,
        )
    except FrameSetGenError as exc:
        raise ConfigError(cfg.source_path, exc.key, exc.message) from None


def frameset_text(config_path: str | Path) -> str:
    """Read the config at ``config_path`` (files it names not checked) and generate its DBC."""
    data, raw = read_yaml_file(config_path)
    cfg = config_from_mapping(
        data, source_path=str(config_path), sha256=hashlib.sha256(raw).hexdigest()
    )
    return frameset_for_config(cfg)
