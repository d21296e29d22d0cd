"""Every error vccs-hil raises on purpose, in one hierarchy: ``except HilError`` catches them all.

Each names what went wrong for a person: the file and dotted key of a config value, the trace and
the position in it, the socket path, the bus.  A malformed frame is apart
(:class:`hil.transport.malformed.MalformedFrame`, also a ``can.CanOperationError`` for python-can's
loops); it is a HilError too.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

__all__ = ["BusError", "ConfigError", "ControlError", "HilError", "Raw", "Refused", "RoundTripError",
           "StartupTimeout", "TraceError"]


class HilError(Exception):
    """The base of vccs-hil's errors."""


class Raw(str):
    """Text shown as is after "got" (not quoted as a user's string would be)."""


#: a bad value is quoted up to this many characters (a 50 MB string must not become a 50 MB error line)
SHOWN_CHARS = 80


def _show(value: Any) -> str:
    if isinstance(value, Raw):
        return str(value)
    if isinstance(value, str):
        if len(value) > SHOWN_CHARS:
            return f"{value[:SHOWN_CHARS]!r}... ({len(value)} characters)"
        return repr(value)
    if isinstance(value, Mapping):
        return "a mapping"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    text = str(value)
    return text if len(text) <= SHOWN_CHARS else f"{text[:SHOWN_CHARS]}... ({len(text)} characters)"


class ConfigError(HilError, ValueError):
    """A configuration value that cannot be used; names the file and the dotted key."""

    def __init__(self, file: str | Path, key: str, expected: str, got: Any) -> None:
        self.file, self.key, self.expected, self.got = str(file), key, expected, got
        super().__init__(f"{file}: {key}: expected {expected}, got {_show(got)}")


class BusError(HilError, RuntimeError):
    """The bus cannot be opened or used as configured."""


class TraceError(HilError):
    """A trace that cannot be read at all: message names the file and, where known, the position."""

    def __init__(self, path: str | Path, position: str | None, reason: str) -> None:
        self.path, self.position, self.reason = str(path), position, reason
        super().__init__(f"{self.path}: {position}: {reason}" if position else f"{self.path}: {reason}")


class ControlError(HilError, RuntimeError):
    """The operator control socket cannot be created (a live daemon holds it, a bad path, permissions)."""


class Refused(HilError):
    """An operator command that cannot be applied in the daemon's present state; the message says why."""


class RoundTripError(HilError, RuntimeError):
    """`hil doctor`'s round trip could not be measured: the echo process did not come up."""


class StartupTimeout(HilError, RuntimeError):
    """The emulator in lock-step: no controller status frame arrived within ``startup_wait_s``."""
