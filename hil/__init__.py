"""vccs-hil: controller daemon, codec and control laws for a valve-controlled asymmetric cylinder."""
from importlib import metadata

from hil import lazy_mf4

lazy_mf4.install()  # before anything of ours imports python-can: asammdf only for .mf4 files (hil/lazy_mf4.py)

__all__ = ["__version__"]

try:
    __version__ = metadata.version("vccs-hil")
except metadata.PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0+unknown"

