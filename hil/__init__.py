"""vccs-hil: controller daemon, codec and control laws for a valve-controlled asymmetric cylinder."""
from importlib import metadata

__all__ = ["__version__"]

try:
    __version__ = metadata.version("vccs-hil")
except metadata.PackageNotFoundError:  # run from a source tree that was never installed
    __version__ = "0+unknown"

