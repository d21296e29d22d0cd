"""A trace read in a second process (hil/trace/prefetch.py) gives what reading it here gives: the frames and
their positions, the problems, the counts of its counter, the errors; and a reading stopped early leaves no process behind."""
from __future__ import annotations

import os
import shutil
from itertools import chain, islice
from pathlib import Path

import pytest

from hil.trace import prefetch
from hil.trace.reader import TraceError, TraceStream
from hil.trace.tally import FrameCounts

DATA = Path(__file__).parent / "data"


def _fields(msg) -> tuple:
    """Every field of a frame with its type (a batch travels field by field: True must not come back as 1)."""
    return tuple((type(v), v) for v in (
        msg.timestamp, msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame, msg.channel,
        msg.dlc, msg.data, msg.is_fd, msg.is_rx, msg.bitrate_switch, msg.error_state_indicator))


def _counted(counts: FrameCounts) -> tuple:
    clocks = [(c.latest, c.duplicated, c.backwards, c.first_backwards)
              for way in (counts.by_flag, counts.by_id) for c in way.values()]
    return counts.by_key, dict(counts.kinds), clocks


def _read(path: Path, in_child: bool) -> tuple[list, list[str], int, int | None, str | None, tuple]:
    stream = TraceStream(path)
    stream.counter = FrameCounts({(0x100, False)})
    frames = chain.from_iterable(prefetch.prefetched(stream, stream._frames())) if in_child else iter(stream)
    got, error = [], None
    try:
        got = [(_fields(m), p) for m, p in frames]
    except TraceError as exc:
        error = str(exc)
    return got, [str(p) for p in stream.problems], stream.count, stream.last_position, error, _counted(stream.counter)


def _damaged(tmp_path: Path, garbage: bool) -> Path:
    lines = (DATA / "lockstep_ardsc_case2.log").read_text().splitlines(keepends=True)
    if garbage:
        lines[2000] = "this is no frame\n"  # reading a .log stops there
    path = tmp_path / "damaged.log"
    path.write_text("".join(lines[:6000]) + lines[6000][:20])  # the last line cut
    return path


def _mixed(tmp_path: Path) -> Path:
    """Frames of every kind a candump -L log holds, on two channels, each kind spread over the batches: fields
    that one value does not fill."""
    kinds = ["100#0102030405060708", "12345678#AABB", "110#R", "20000080#0000000000000000", "111##1DEADBEEF",
             "111##0DEADBEEF00112233", "111##3CAFE"]
    lines = [f"({1700000000 + i * 0.001:.6f}) {'can0' if i % 3 else 'vcan1'} {kinds[i % len(kinds)]}"
             f"{' T' if i % 2 else ' R'}\n" for i in range(prefetch.BATCH_FRAMES * 2 + 5)]
    path = tmp_path / "mixed.log"
    path.write_text("".join(lines))
    return path


@pytest.mark.parametrize("name", ["golden .log", "golden .blf", "mixed .log", "cut .log", "garbled .log",
                                  "not a trace", "empty"])
def test_read_in_a_second_process_is_what_reading_here_gives(tmp_path, name):
    path = {"golden .log": DATA / "lockstep_ardsc_case2.log", "golden .blf": DATA / "lockstep_ardsc_case2.blf",
            "mixed .log": _mixed(tmp_path)}.get(name)
    if name in ("cut .log", "garbled .log"):
        path = _damaged(tmp_path, garbage=name == "garbled .log")
    elif name == "not a trace":
        path = tmp_path / "junk.blf"
        path.write_bytes(os.urandom(3000))
    elif name == "empty":
        path = tmp_path / "empty.log"
        path.write_text("\n")
    here, there = _read(path, in_child=False), _read(path, in_child=True)
    assert there == here
    frames, problems, count, _, error, (by_key, _, _) = here
    if name.startswith("golden") or name == "mixed .log":
        assert count == len(frames) == sum(by_key.values()) > 5000 and not problems and error is None
        if name == "mixed .log":  # each of its fields takes more than one value
            assert all(len({repr(f[k]) for f, _ in frames}) > 1 for k in range(12))
    elif name == "cut .log":
        assert len(frames) == 6000 and len(problems) == 1 and "incomplete last line" in problems[0] and error is None
    elif name == "garbled .log":
        assert len(frames) == 2000 and len(problems) == 1 and "line 2001" in problems[0] and error is None
    else:
        assert error is not None and not frames


def test_a_reading_stopped_early_ends_its_process():
    stream = TraceStream(DATA / "lockstep_ardsc_case2.log")
    batches = prefetch.prefetched(stream, stream._frames())
    first = list(islice(next(batches), 10))
    children = {p.pid for p in __import__("multiprocessing").active_children()}
    assert children, "the reading runs in a child process"
    batches.close()
    assert not {p.pid for p in __import__("multiprocessing").active_children()} & children
    assert [p for _, p in first] == list(range(1, 11))


def test_only_a_long_trace_is_read_in_a_second_process(tmp_path, monkeypatch):
    small = tmp_path / "small.log"
    shutil.copy(DATA / "lockstep_ardsc_case2.log", small)
    assert small.stat().st_size < prefetch.PREFETCH_MIN_BYTES and not prefetch.worthwhile(small)
    monkeypatch.setattr(prefetch, "PREFETCH_MIN_BYTES", small.stat().st_size)
    monkeypatch.setattr(prefetch.threading, "active_count", lambda: 1)
    assert prefetch.worthwhile(small) == (len(os.sched_getaffinity(0)) >= 2)
    monkeypatch.setattr(prefetch.threading, "active_count", lambda: 2)  # a fork copies the calling thread only
    assert not prefetch.worthwhile(small)


def test_whatever_the_frames_and_positions_the_second_process_hands_them_over_as_they_are():
    """Fields and positions one value fills, numbers beyond an array's reach, a frame of a batch of its own."""
    import can

    def frames():
        for i in range(prefetch.BATCH_FRAMES + 1):
            yield can.Message(timestamp=1.5, arbitration_id=0x100 if i % 2 else 0x1FFFFFFF, is_extended_id=bool(i % 2),
                              channel=None, data=bytes([i % 256]), is_rx=True), 7 if i < prefetch.BATCH_FRAMES else -1
    stream = TraceStream(DATA / "lockstep_ardsc_case2.log")
    got = [(_fields(m), p) for m, p in chain.from_iterable(prefetch.prefetched(stream, frames()))]
    assert got == [(_fields(m), p) for m, p in frames()] and stream.count == prefetch.BATCH_FRAMES + 1


def test_a_stream_comes_in_batches_of_at_most_batch_frames_and_is_read_once():
    """TraceStream.batches (what a replay loops over) holds the frames iterating gives, in order."""
    path = DATA / "lockstep_ardsc_case2.log"
    batches = [list(b) for b in TraceStream(path).batches()]
    assert len(batches) > 1 and all(0 < len(b) <= prefetch.BATCH_FRAMES for b in batches)
    assert [(_fields(m), p) for b in batches for m, p in b] == [(_fields(m), p) for m, p in TraceStream(path)]
    stream = TraceStream(path)
    list(stream)
    with pytest.raises(RuntimeError, match="read once"):
        stream.batches()
