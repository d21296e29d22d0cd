"""Reading recorded CAN traces with python-can's readers, without ever raising a traceback at the user.

The format comes from the file suffix, as for ``can.LogReader`` (the reader
classes are python-can's own, from ``can.io.player.MESSAGE_READERS``; a
``.gz`` suffix after any of them is read through gzip).  What python-can does
with a damaged file differs by format, so every reader is wrapped:

* ``.log`` (candump -L) and ``.csv``: python-can raises on the first line it
  cannot parse; reported as ``garbled`` with that line number, reading stops.
  ``.log`` is read by :mod:`hil.trace.candump` (python-can's parser, faster, and
  every ID with CAN_ERR_FLAG an error frame: python-can reads only the bus-error
  class as one).
* ``.asc`` and ``.trc``: python-can skips lines it cannot parse, silently
  (ASC) or with a log warning (TRC).  The wrapper counts the lines each reader
  takes from the file, so every consumed line that gave no frame and is not a
  header, comment or marker line of that format is reported as ``garbled``
  with its line number; reading goes on.
* ``.blf``: python-can stops silently at a cut container and ignores object
  types it does not know.  The header's file size and object count are
  checked against what was read (``truncated``); a broken container (zlib
  error, lost object signature) is ``garbled`` at frame index N, byte offset B.
* ``.db`` (python-can's SQLite log) and ``.mf4`` (needs the optional
  ``asammdf`` package): reader errors are reported at the frame index reached.

A last line without its newline (the file was cut in that line; a frame python-can
still makes of the part is not used), or an ASC file without its
``End TriggerBlock``, is ``truncated``.  Frames python-can reads fine but
the daemon would not accept (unknown IDs, error, remote and CAN FD frames,
extended IDs) are not problems of the file: the replay counts them.
Timestamps that repeat or run backwards within one direction are counted
(:class:`hil.trace.replay.FrameTally`), not refused.
"""
from __future__ import annotations

import gzip
import io
import json
import logging
import math
import re
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
from can.io.player import MESSAGE_READERS

from hil.errors import TraceError
from hil.trace.candump import candump_frames

__all__ = ["DIRECTION_FORMATS", "FORMATS", "MAX_PROBLEMS", "TEXT_FORMATS", "TraceStream", "meta_path", "Problem", "read_meta",
           "read_trace", "Trace"]

#: suffix -> what it is; every one is read and written by python-can (``.mf4`` only with asammdf)
FORMATS: dict[str, str] = {
    ".log": "candump -L text (can-utils); direction T/R per line",
    ".asc": "Vector ASCII; direction Rx/Tx per line",
    ".blf": "Vector binary logging format (zlib-compressed); direction flag per frame",
    ".csv": "python-can CSV; no direction column",
    ".trc": "PEAK PCAN-View trace (version 2.1); direction Rx/Tx per line; no error, remote or FD frames",
    ".db": "python-can SQLite log; no direction column",
    ".mf4": "ASAM MDF 4 (needs the asammdf package: pip install 'python-can[mf4]')",
}
MAX_PROBLEMS = 20  # listed one by one; the rest are counted
TEXT_FORMATS = (".log", ".asc", ".csv", ".trc")
#: formats that store whether a frame was received or sent
DIRECTION_FORMATS = (".log", ".asc", ".blf", ".trc", ".mf4")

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


def meta_path(trace: str | Path) -> Path:
    """The metadata sidecar of a trace: ``FILE.meta.json`` next to ``FILE``."""
    trace = Path(trace)
    return trace.with_name(trace.name + ".meta.json")


def read_meta(trace: str | Path) -> dict[str, Any] | None:
    """The sidecar of ``trace`` (what `hil run --record` wrote), None when there is none.

    A sidecar that is not a JSON object raises :class:`TraceError` naming it.
    """
    path = meta_path(trace)
    if not path.exists():
        return None
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise TraceError(path, None, f"unreadable metadata sidecar: {exc}") from None
    if not isinstance(meta, dict):
        raise TraceError(path, None, "metadata sidecar is not a JSON object")
    return meta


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


@dataclass
class Trace:
    """The frames of one file in recorded order, where each came from, and what was wrong with the file."""

    path: Path
    suffix: str
    frames: list[can.Message] = field(default_factory=list)
    positions: list[int] = field(default_factory=list)   # line number (text formats) or frame index
    position_unit: str = "frame"                          # "line" or "frame"
    problems: list[Problem] = field(default_factory=list)

    @property
    def has_direction(self) -> bool:
        """True when the file tells sent from received frames (at least one frame is marked sent)."""
        return self.suffix in DIRECTION_FORMATS and any(not m.is_rx for m in self.frames)

    @property
    def fatal_problems(self) -> list[Problem]:
        return [p for p in self.problems if p.fatal]

    def where(self, index: int) -> str:
        """Position of frame ``index`` in the file, e.g. "line 17" or "frame 16"."""
        return f"{self.position_unit} {self.positions[index]}"

    def problem_messages(self) -> list[str]:
        return [f"{self.path}: {p}" for p in self.problems]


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


def _suffix(path: Path) -> tuple[str, bool]:
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        return (suffixes[-2] if len(suffixes) >= 2 else ""), True
    return (suffixes[-1] if suffixes else ""), False


def _supported() -> str:
    return ", ".join(FORMATS) + " (any of them may be gzipped: .log.gz ...)"


class TraceStream:
    """The frames of one file read as they come, once: ``for msg, position in stream`` (position: line number or
    frame index).  Memory does not grow with the file; what was wrong with it collects in :attr:`problems` as
    the reading reaches it (complete once the iteration ended).  :func:`read_trace` keeps them all instead."""

    def __init__(self, path: str | Path, *, require_frames: bool = True) -> None:
        path = Path(path)
        suffix, self._gz = _suffix(path)
        if suffix not in FORMATS or suffix not in MESSAGE_READERS:
            raise TraceError(path, None, f"unknown trace format {''.join(path.suffixes) or '(no suffix)'!r}: "
                                         f"expected {_supported()}")
        if not path.is_file():
            raise TraceError(path, None, "no such file" if not path.exists() else "not a regular file")
        self.path, self.suffix, self.require_frames = path, suffix, require_frames
        self.position_unit = "line" if suffix in TEXT_FORMATS else "frame"
        self.problems: list[Problem] = []
        self.count = 0                    # frames yielded so far
        self.last_position: int | None = None
        self._started = False

    @property
    def fatal_problems(self) -> list[Problem]:
        return [p for p in self.problems if p.fatal]

    def problem_messages(self) -> list[str]:
        return [f"{self.path}: {p}" for p in self.problems]

    def __iter__(self) -> Iterator[tuple[can.Message, int]]:
        """Raises :class:`TraceError` when nothing can be read (missing file, wrong format, an empty trace when
        ``require_frames``); damage after the first frames is reported in :attr:`problems` instead."""
        if self._started:
            raise RuntimeError(f"{self.path}: a TraceStream is read once")
        self._started = True
        path, suffix = self.path, self.suffix
        try:
            with _QuietCanLogs():
                for msg, position in (_text_frames if suffix in TEXT_FORMATS else _binary_frames)(self, self._gz):
                    self.count += 1
                    self.last_position = position
                    yield msg, position
        except TraceError:
            raise
        except NotImplementedError as exc:  # python-can: the optional dependency (asammdf) is missing
            raise TraceError(path, None, f"cannot read {suffix} here: {exc}") from None
        except (OSError, EOFError, ValueError, struct.error, zlib.error) as exc:
            where = f"{self.position_unit} {self.last_position + 1}" if self.last_position is not None else None
            if not self.count:
                raise TraceError(path, where, f"not a readable {suffix} trace: {_reason(exc)}") from None
            self.problems.append(Problem("garbled", where or "start", f"{_reason(exc)}; reading stopped there"))
        if self.require_frames and not self.count:
            if self.fatal_problems:
                raise TraceError(path, self.fatal_problems[0].position, self.fatal_problems[0].message)
            raise TraceError(path, None, "no CAN frames in this file")


def read_trace(path: str | Path, *, require_frames: bool = True) -> Trace:
    """Every frame of ``path`` with python-can's reader for its suffix, kept in memory (:class:`TraceStream`
    reads them as they come).

    Raises :class:`TraceError` when nothing can be read (missing file, unknown
    suffix, wrong format, an empty trace when ``require_frames``); damage
    after the first frames is reported in :attr:`Trace.problems` instead.
    """
    stream = TraceStream(path, require_frames=require_frames)
    trace = Trace(path=stream.path, suffix=stream.suffix, position_unit=stream.position_unit,
                  problems=stream.problems)
    frames, positions = trace.frames, trace.positions
    for msg, position in stream:
        frames.append(msg)
        positions.append(position)
    return trace


def _reason(exc: BaseException) -> str:
    text = str(exc) or type(exc).__name__
    return text if len(text) < 200 else text[:200] + "..."


class _QuietCanLogs(logging.Handler):
    """Collects what python-can's readers log (TRC: "Failed to parse message") instead of printing it."""

    NAMES = ("can.io.trc", "can.io.asc", "can.io.blf", "can.io.canutils", "can.io.csv", "can.io.sqlite",
             "can.io.mf4", "can.io.player", "can")

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.records: list[str] = []
        self._saved: list[tuple[logging.Logger, bool, int]] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.levelno >= logging.WARNING and len(self.records) < 20:
            self.records.append(record.getMessage())

    def __enter__(self) -> _QuietCanLogs:
        for name in self.NAMES:
            logger = logging.getLogger(name)
            self._saved.append((logger, logger.propagate, logger.level))
            logger.addHandler(self)
            logger.propagate = False
        return self

    def __exit__(self, *exc: Any) -> None:
        for logger, propagate, _level in self._saved:
            logger.removeHandler(self)
            logger.propagate = propagate


def _text_frames(trace: TraceStream, gz: bool) -> Iterator[tuple[can.Message, int]]:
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
                                   f"compressed stream broken: {_reason(exc)}; reading stopped there"))
        elif text and not text.endswith("\n"):
            garbled.append(_cut_line(number, text))
        else:
            garbled.append(Problem("garbled", f"line {number}",
                                   f"cannot parse line {text.strip()[:80]!r} ({_reason(exc)}); reading stopped there"))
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


def _binary_frames(trace: TraceStream, gz: bool) -> Iterator[tuple[can.Message, int]]:
    path, suffix = trace.path, trace.suffix
    cls = MESSAGE_READERS[suffix]
    if suffix == ".blf":
        yield from _blf_frames(trace, gz)
        return
    if gz:
        raise TraceError(path, None, f"gzipped {suffix} is not supported; unpack it first")
    if suffix == ".db":
        import sqlite3
        try:
            reader = cls(str(path))
            frames: Iterator[can.Message] = iter(reader)
            index = 0
            for msg in frames:
                yield msg, index
                index += 1
            reader.stop()
        except sqlite3.Error as exc:
            if not trace.count:
                raise TraceError(path, None, f"not a readable python-can SQLite trace: {exc}") from None
            trace.problems.append(Problem("garbled", f"frame {trace.count}", f"{exc}; reading stopped there"))
        return
    reader = cls(str(path))
    for index, msg in enumerate(reader):
        yield msg, index
    reader.stop()


def _blf_frames(trace: TraceStream, gz: bool) -> Iterator[tuple[can.Message, int]]:
    from can.io.blf import FILE_HEADER_SIZE, BLFParseError

    path = trace.path
    raw = gzip.open(path, "rb") if gz else open(path, "rb")  # noqa: SIM115 - closed below
    try:
        try:
            reader = can.BLFReader(raw)
        except (struct.error, BLFParseError, EOFError, OSError) as exc:
            raise TraceError(path, "byte 0", f"not a BLF file (no 'LOGG' file header): {_reason(exc)}") from None
        header_size, header_objects = reader.file_size, reader.object_count
        index = 0
        try:
            for msg in reader:
                yield msg, index
                index += 1
        except (BLFParseError, zlib.error, struct.error, EOFError, OSError, ValueError) as exc:
            offset = raw.tell() if not raw.closed else "?"
            trace.problems.append(Problem("garbled", f"frame {index} (byte {offset})",
                                          f"broken object or container: {_reason(exc) or 'bad object signature'}; "
                                          f"reading stopped there"))
            return
        if getattr(reader, "_tail", b""):
            trace.problems.append(Problem("truncated", f"frame {index}",
                                          f"{len(reader._tail)} bytes of a cut object at the end of the file"))
        actual = path.stat().st_size if not gz else None
        if header_objects == 0 and header_size <= FILE_HEADER_SIZE:
            trace.problems.append(Problem("truncated", "file header",
                                          f"header never finalised (the writer did not stop): read {index} frames"))
        elif actual is not None and header_size != actual:
            trace.problems.append(Problem("truncated", f"frame {index}",
                                          f"file is {actual} bytes, its header says {header_size}; "
                                          f"read {index} of {header_objects} objects"))
        elif index < header_objects:
            trace.problems.append(Problem("note", f"frame {index}",
                                          f"{header_objects - index} objects of types python-can does not read "
                                          f"were skipped (header counts {header_objects})"))
    finally:
        raw.close()
