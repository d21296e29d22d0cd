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
(:class:`hil.trace.tally.FrameCounts`, fed as the frames are read), not refused.
"""
from __future__ import annotations

import gzip
import itertools
import json
import logging
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
from can.io.player import MESSAGE_READERS

from hil.errors import TraceError
from hil.lazy_mf4 import MF4_INSTALL, load_mf4_backend
from hil.trace import prefetch
from hil.trace.problems import MAX_PROBLEMS, Problem, reason
from hil.trace.tally import FrameCounts
from hil.trace.text_reader import text_frames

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
    ".mf4": f"ASAM MDF 4 (needs the asammdf package: {MF4_INSTALL})",
}
TEXT_FORMATS = (".log", ".asc", ".csv", ".trc")
#: formats that store whether a frame was received or sent
DIRECTION_FORMATS = (".log", ".asc", ".blf", ".trc", ".mf4")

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
        if suffix == ".mf4" and not (path.is_file() and path.stat().st_size):
            from hil.trace.mf4_frames import spool_path  # for an .mf4 only: that module imports numpy (60 ms)
            spool = spool_path(path)
            if spool.is_file():
                raise TraceError(path, None, f"not written: its recording was killed before it closed; `hil recover "
                                             f"{path}` writes it from {spool.name}")
        if not path.is_file():
            raise TraceError(path, None, "no such file" if not path.exists() else "not a regular file")
        self.path, self.suffix, self.require_frames = path, suffix, require_frames
        self.position_unit = "line" if suffix in TEXT_FORMATS else "frame"
        self.problems: list[Problem] = []
        self.count = 0                    # frames yielded so far
        self.last_position: int | None = None
        #: fed every frame where it is read (in the second process of a prefetched read, then handed back whole,
        #: complete once the iteration ended): what the replay counts costs its core nothing (hil.trace.tally)
        self.counter: FrameCounts | None = None
        self._started = False

    @property
    def fatal_problems(self) -> list[Problem]:
        return [p for p in self.problems if p.fatal]

    def problem_messages(self) -> list[str]:
        return [f"{self.path}: {p}" for p in self.problems]

    def __iter__(self) -> Iterator[tuple[can.Message, int]]:
        """Raises :class:`TraceError` when nothing can be read (missing file, wrong format, an empty trace when
        ``require_frames``); damage after the first frames is reported in :attr:`problems` instead."""
        return itertools.chain.from_iterable(self.batches())

    def batches(self) -> Iterator[Iterable[tuple[can.Message, int]]]:
        """The frames as :meth:`__iter__` gives them, in batches of up to :data:`hil.trace.prefetch.BATCH_FRAMES`
        (a loop over a long trace pays the hand-over from one iterator to the next once a batch, not a frame);
        the reading runs ahead of its consumer by up to a batch, so :attr:`count` and :attr:`problems` may too."""
        if self._started:
            raise RuntimeError(f"{self.path}: a TraceStream is read once")
        self._started = True
        if prefetch.worthwhile(self.path):  # a long trace: parsed in a second process (hil.trace.prefetch)
            return prefetch.prefetched(self, self._frames())
        return prefetch.in_batches(self._frames())

    def _frames(self) -> Iterator[tuple[can.Message, int]]:
        path, suffix, counter = self.path, self.suffix, self.counter
        try:
            with _QuietCanLogs():
                for msg, position in (text_frames if suffix in TEXT_FORMATS else _binary_frames)(self, self._gz):
                    self.count += 1
                    self.last_position = position
                    if counter is not None:
                        counter.add(msg, position)
                    yield msg, position
        except TraceError:
            raise
        except (ImportError, NotImplementedError) as exc:  # .mf4: the optional dependency (asammdf) is missing
            raise TraceError(path, None, f"cannot read {suffix} here: {exc}") from None
        except (OSError, EOFError, ValueError, struct.error, zlib.error) as exc:
            where = f"{self.position_unit} {self.last_position + 1}" if self.last_position is not None else None
            if not self.count:
                raise TraceError(path, where, f"not a readable {suffix} trace: {reason(exc)}") from None
            self.problems.append(Problem("garbled", where or "start", f"{reason(exc)}; reading stopped there"))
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


def _binary_frames(trace: TraceStream, gz: bool) -> Iterator[tuple[can.Message, int]]:
    path, suffix = trace.path, trace.suffix
    cls = MESSAGE_READERS[suffix]
    if suffix == ".blf":
        yield from _blf_frames(trace, gz)
        return
    if gz:
        raise TraceError(path, None, f"gzipped {suffix} is not supported; unpack it first")
    if suffix == ".mf4":
        load_mf4_backend()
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
            raise TraceError(path, "byte 0", f"not a BLF file (no 'LOGG' file header): {reason(exc)}") from None
        header_size, header_objects = reader.file_size, reader.object_count
        index = 0
        try:
            for msg in reader:
                yield msg, index
                index += 1
        except (BLFParseError, zlib.error, struct.error, EOFError, OSError, ValueError) as exc:
            offset = raw.tell() if not raw.closed else "?"
            trace.problems.append(Problem("garbled", f"frame {index} (byte {offset})",
                                          f"broken object or container: {reason(exc) or 'bad object signature'}; "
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
