"""Where the shipped data lives: the YAML profiles of ``config/`` and the CAN databases of ``dbc/``."""
from __future__ import annotations

from pathlib import Path

__all__ = ["CONFIG_DIR", "DBC_DIR", "DEFAULT_DAEMON_CONFIG", "DEFAULT_EMULATOR_CONFIG"]

_SOURCE_TREE = Path(__file__).resolve().parent.parent
CONFIG_DIR = _SOURCE_TREE / "config"
DBC_DIR = _SOURCE_TREE / "dbc"
DEFAULT_DAEMON_CONFIG = CONFIG_DIR / "daemon.yaml"
DEFAULT_EMULATOR_CONFIG = CONFIG_DIR / "emulator.yaml"
