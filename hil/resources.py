"""Where the shipped data lives: the YAML profiles of ``config/`` and the CAN databases of ``dbc/``.

In a source checkout (and an editable install) they are the repository's top-level folders; a wheel
(``pip install .``) carries a copy inside the package, ``hil/_data/`` (setup.py puts it there), found
with :mod:`importlib.resources`, so an installed ``hil`` runs from any folder.
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["CONFIG_DIR", "DATA_ROOT", "DBC_DIR", "DEFAULT_DAEMON_CONFIG", "DEFAULT_EMULATOR_CONFIG"]


def _data_root() -> Path:
    packaged = Path(str(resources.files("hil") / "_data"))
    if (packaged / "config").is_dir():
        return packaged
    return Path(__file__).resolve().parent.parent  # the source tree: config/ and dbc/ beside hil/


#: the folder holding config/ and dbc/
DATA_ROOT = _data_root()
CONFIG_DIR = DATA_ROOT / "config"
DBC_DIR = DATA_ROOT / "dbc"
DEFAULT_DAEMON_CONFIG = CONFIG_DIR / "daemon.yaml"
DEFAULT_EMULATOR_CONFIG = CONFIG_DIR / "emulator.yaml"
