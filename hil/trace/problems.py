"""What was wrong with a trace file, as the reading found it: each problem names its position in the file."""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["MAX_PROBLEMS", "Problem", "reason"]

MAX_PROBLEMS = 20  # listed one by one; the rest are counted


@dataclass
class Problem:
    """Damage found while reading: ``garbled`` or ``truncated`` (the trace is not whole), ``note`` (it is)."""

    kind: str
    position: str          # "line 12", "frame 345 (byte 6789)", "end of file"
    message: str

    @property
    def fatal(self) -> bool:
        return self.kind in ("garbled", "truncated")

    def as_dict(self) -> dict[str, str]:
        return {"kind": self.kind, "position": self.position, "message": self.message}

    def __str__(self) -> str:
        return f"{self.position}: {self.kind}: {self.message}"


def reason(exc: BaseException) -> str:
    """An exception as a short text for a problem line (at most 200 characters)."""
    text = str(exc) or type(exc).__name__
    return text if len(text) < 200 else text[:200] + "..."
