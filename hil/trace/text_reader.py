"""The text formats (.log, .asc, .csv, .trc) read line by line through python-can's readers, every line a reader
took without making a frame of it reported with its line number (python-can skips or stops silently)."""
from __future__ import annotations

import gzip
import io
import math
import re
import struct
import zlib
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import can
from can.io.player import MESSAGE_READERS

from hil.errors import TraceError
from hil.trace.candump import candump_frames
from hil.trace.problems import MAX_PROBLEMS, Problem, reason

if TYPE_CHECKING:
    from hil.trace.reader import TraceStream

__all__ = ["text_frames"]

# Lines a text reader consumes without a frame that are not damage: header, comments, markers.
_IGNORABLE: dict[str, re.Pattern[str]] = {
    ".log": re.compile(r"^$"),
    ".csv": re.compile(r"^$|^timestamp,arbitration_id,"),
    ".trc": re.compile(r"^$|^;"),
    ".asc": re.compile(
        r"^$|^//|^date\s|^base\s|^(no\s+)?internal\s+events\s+logged|^begin\s+triggerblock|^end\s+triggerblock"
        r"|^\d+\.\d+\s+(start of measurement|statistic:|\d+\s+statistic:|can\s+\d+\s+status:|\d+\s+status:"
        r"|sv:|sp:|\d+\s+\w+\s+j1939)",
        re.IGNORECASE),
}


class _Lines:
    """A text file handed to a python-can reader, counting the lines the reader takes.

    ``consumed`` holds (line number, text) of the lines taken since the last
    :meth:`take`, so the caller sees which lines gave no frame.
    """

    def __init__(self, f: io.TextIOBase, name: str) -> None:
        self._f = f
        self.name = name
        self.line = 0
        self.consumed: list[tuple[int, str]] = []
        self.last_text = ""

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        text = next(self._f)
        self.line += 1
        self.last_text = text
        self.consumed.append((self.line, text))
        return text

    def readline(self, *_: Any) -> str:
        try:
            return next(self)
        except StopIteration:
            return ""

    def take(self) -> list[tuple[int, str]]:
        taken, self.consumed = self.consumed, []
        return taken

    @property
    def closed(self) -> bool:
        return self._f.closed

    def close(self) -> None:
        self._f.close()


def text_frames(trace: TraceStream, gz: bool) -> Iterator[tuple[can.Message, int]]:
    path, suffix = trace.path, trace.suffix
    raw = gzip.open(path, "rt", encoding="utf-8", errors="replace") if gz else \
        open(path, encoding="utf-8", errors="replace")  # noqa: SIM115 - the reader closes it
    lines = _Lines(raw, str(path))
    ignorable = _IGNORABLE[suffix]
    reader = candump_frames(lines) if suffix == ".log" else MESSAGE_READERS[suffix](lines)
    garbled: list[Problem] = []
    asc_blocks = {"begin": 0, "end": 0}

    def check_skipped(taken: list[tuple[int, str]]) -> None:
        for number, text in taken:
            stripped = text.strip()
            if suffix == ".asc":
                low = stripped.lower()
                if low.startswith("begin triggerblock"):
                    asc_blocks["begin"] += 1
                elif low.startswith("end triggerblock"):
                    asc_blocks["end"] += 1
            if ignorable.match(stripped):
                continue
            garbled.append(_cut_line(number, text) if not text.endswith("\n") else
                           Problem("garbled", f"line {number}", f"not a frame line: {stripped[:80]!r}"))

    try:
        for msg in reader:
            taken = lines.take()
            check_skipped(taken[:-1])
            number, text = taken[-1] if taken else (lines.line, "")
            if text and not text.endswith("\n"):  # a frame python-can made of a part of a line
                garbled.append(_cut_line(number, text))
                continue
            if not _finite(msg.timestamp):
                garbled.append(Problem("garbled", f"line {number}", f"timestamp {msg.timestamp!r}: {text.strip()[:80]!r}"))
                continue
            yield msg, number
    except (ValueError, IndexError, KeyError, TypeError, struct.error, UnicodeError, EOFError, OSError,
            zlib.error, gzip.BadGzipFile) as exc:
        taken = lines.take()
        check_skipped(taken[:-1])
        number, text = taken[-1] if taken else (lines.line, lines.last_text)
        if isinstance(exc, (EOFError, gzip.BadGzipFile, zlib.error)) or (isinstance(exc, OSError) and gz):
            garbled.append(Problem("truncated" if isinstance(exc, EOFError) else "garbled", f"line {number}",
                                   f"compressed stream broken: {reason(exc)}; reading stopped there"))
        elif text and not text.endswith("\n"):
            garbled.append(_cut_line(number, text))
        else:
            garbled.append(Problem("garbled", f"line {number}",
                                   f"cannot parse line {text.strip()[:80]!r} ({reason(exc)}); reading stopped there"))
        if not trace.count and number <= 1 + (suffix == ".csv"):
            lines.close()
            raise TraceError(path, f"line {number}", f"not a {suffix} trace: {garbled[-1].message}") from None
    else:
        check_skipped(lines.take())
        if lines.last_text and not lines.last_text.endswith("\n") and not any(p.fatal for p in garbled):
            garbled.append(Problem("note", f"line {lines.line}",
                                   "last line has no newline: the file may have been cut there"))
    finally:
        lines.close()
    if suffix == ".asc" and asc_blocks["begin"] > asc_blocks["end"] and not any(p.fatal for p in garbled):
        garbled.append(Problem("truncated", "end of file",
                               "no 'End TriggerBlock': the recording was cut off (writer never stopped)"))
    trace.problems.extend(garbled[:MAX_PROBLEMS])
    if len(garbled) > MAX_PROBLEMS:
        rest = garbled[MAX_PROBLEMS:]
        trace.problems.append(Problem(rest[0].kind, f"{rest[0].position} to {rest[-1].position}",
                                      f"{len(rest)} more lines like the above"))


def _cut_line(number: int, text: str) -> Problem:
    """The file's last line without its newline: every writer ends its lines, so the file was cut in this one."""
    return Problem("truncated", f"line {number}",
                   f"incomplete last line {text.strip()[:80]!r} (no newline: the file was cut in it); not used")


def _finite(t: Any) -> bool:
    return isinstance(t, (int, float)) and math.isfinite(t)
