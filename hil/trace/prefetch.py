"""A long trace parsed in a second process while the replayed core runs in this one.

Why: parsing is about a quarter of a replay (2.9 us of 11.9 us a frame for candump -L here), and the core
cannot start on a frame before it is parsed.  A forked child runs the very same :class:`TraceStream` reading
(every format, every check and problem of :mod:`hil.trace.reader`, the stream's counter of every frame,
:mod:`hil.trace.tally`) and hands the frames over in batches, the counter at the end.  A batch goes field by
field (:func:`_columns`: a field that one value fills is sent once, timestamps and IDs as arrays of machine
numbers, pickle protocol 5): receiving the 1,030,410 frames of a 322 s candump log then costs this process
1.1-1.2 s of CPU, against 1.7-2.1 s when every frame came as a pickled tuple (interleaved runs).  The pipe
blocks the child while a batch waits, so memory stays bounded whatever the trace's length.  The frames (their
values and types), their positions, the problems, the counts and the errors are the ones reading in this
process gives (tests/test_prefetch.py).

Used for files of :data:`PREFETCH_MIN_BYTES` or more, when this process may run on two CPUs and has no other
thread (a fork copies only the calling thread: a lock another thread held would stay held in the child).
"""
from __future__ import annotations

import multiprocessing
import os
import pickle
import threading
from array import array
from collections.abc import Iterable, Iterator, Sequence
from itertools import islice, repeat
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from hil.errors import TraceError

if TYPE_CHECKING:
    from hil.trace.reader import TraceStream

__all__ = ["BATCH_FRAMES", "PREFETCH_MIN_BYTES", "in_batches", "prefetched", "worthwhile"]

#: smaller files are read in this process (a fork and its pipe cost a few ms; ~100,000 candump lines)
PREFETCH_MIN_BYTES = 4 << 20
#: frames handed over at once (about 220 KB pickled for candump frames)
BATCH_FRAMES = 4096


def in_batches(frames: Iterable[tuple[can.Message, int]]) -> Iterator[list[tuple[can.Message, int]]]:
    """``frames`` in lists of up to BATCH_FRAMES, as a reading here hands them over (TraceStream.batches)."""
    frames = iter(frames)
    return iter(lambda: list(islice(frames, BATCH_FRAMES)), [])


def worthwhile(path: Path) -> bool:
    """Whether reading ``path`` in a second process pays here (see the module doc)."""
    try:
        big = path.stat().st_size >= PREFETCH_MIN_BYTES
    except OSError:
        return False
    return big and len(os.sched_getaffinity(0)) >= 2 and threading.active_count() == 1 and \
        "fork" in multiprocessing.get_all_start_methods()


def prefetched(stream: TraceStream,
               frames: Iterator[tuple[can.Message, int]]) -> Iterator[Iterable[tuple[can.Message, int]]]:
    """``frames`` (the in-process reading of ``stream``) run in a forked child; what it yields, yielded here in
    the batches it came in (:meth:`TraceStream.batches`), with ``stream``'s count, last position, problems and
    counter kept as the reading in this process keeps them."""
    ctx = multiprocessing.get_context("fork")
    receive, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_read, args=(stream, frames, send), name=f"read {stream.path.name}", daemon=True)
    child.start()
    send.close()
    message = can.Message
    try:
        while True:
            kind, payload = receive.recv()
            if kind == "frames":
                columns, positions = payload
                n = len(positions)
                yield zip(map(message, *(c if len(c) == n else repeat(c[0], n) for c in columns)), positions)
                stream.count += n  # by batch: the counts are read once the reading is over
                stream.last_position = positions[-1]
            elif kind == "end":
                stream.problems.extend(payload[0])
                stream.counter = payload[1]
                return
            elif kind == "trace_error":
                stream.problems.extend(payload[3])
                stream.counter = payload[4]
                raise TraceError(*payload[:3])
            else:
                raise RuntimeError(f"{stream.path}: reading it in a second process failed: {payload}")
    except EOFError:
        raise RuntimeError(f"{stream.path}: the process reading it ended without a word "
                           f"(exit code {child.exitcode})") from None
    finally:
        receive.close()
        if child.is_alive():
            child.kill()  # the replay stopped early (a duration, an error): the rest is not read
        child.join()


def _read(stream: TraceStream, frames: Iterator[tuple[can.Message, int]], send: Connection) -> None:
    """The child: batches of the positional fields ``can.Message`` takes (python-can < 5's order, as
    hil.trace.candump builds them) as :func:`_columns`, then the problems and the counter, or the error that
    stopped the reading."""
    rows: list[tuple[Any, ...]] = []
    positions: list[int] = []

    def out(kind: str, payload: Any) -> None:
        send.send_bytes(pickle.dumps((kind, payload), pickle.HIGHEST_PROTOCOL))  # 5: bytearrays as they are

    try:
        for msg, position in frames:
            rows.append((msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame,
                         msg.is_error_frame, msg.channel, msg.dlc, msg.data, msg.is_fd, msg.is_rx,
                         msg.bitrate_switch, msg.error_state_indicator))
            positions.append(position)
            if len(rows) >= BATCH_FRAMES:
                out("frames", (_columns(rows), _packed(positions)))
                rows, positions = [], []
        if rows:
            out("frames", (_columns(rows), _packed(positions)))
        out("end", (stream.problems, stream.counter))
    except TraceError as exc:
        if rows:
            out("frames", (_columns(rows), _packed(positions)))
        out("trace_error", (exc.path, exc.position, exc.reason, stream.problems, stream.counter))
    except BaseException as exc:  # noqa: BLE001 - whatever it is, the parent says it and stops
        out("failed", f"{type(exc).__name__}: {exc}")
    finally:
        send.close()


def _columns(rows: list[tuple[Any, ...]]) -> list[Any]:
    """A batch's rows field by field (:func:`_column`)."""
    return [_column(values) for values in zip(*rows)]


def _column(values: Sequence[Any]) -> Sequence[Any]:
    """One field of a batch, as cheap to load as it can be sent without changing a value or its type: ``[value]``
    where one value of one type fills it (the receiver repeats it), else :func:`_packed`."""
    first, kinds = values[0], set(map(type, values))
    if len(values) > 1 and len(kinds) == 1 and values.count(first) == len(values):
        return [first]
    return _packed(values, kinds)


def _packed(values: Sequence[Any], kinds: set[type] | None = None) -> Sequence[Any]:
    """``values`` (of the types ``kinds``, found here when not given) as an array of doubles or of 64-bit unsigned
    ints where they are only floats or only such ints (a batch's positions always come so: one per frame), else
    as they are."""
    if kinds is None:
        kinds = set(map(type, values))
    if kinds == {float}:
        return array("d", values)
    if kinds == {int} and 0 <= min(values) and max(values) < 1 << 64:
        return array("Q", values)
    return values
