"""The raw frames of an ASAM MDF 4 recording (``--record run.mf4``): spooled while the loop runs, written with
asammdf when the recording closes, or from the spool a killed recording left (:func:`recover_mf4`, `hil recover`).

Why a spool: python-can 4.6's MF4Writer hands asammdf one record per frame (``MDF.extend``), 160-184 us a frame
measured here (C code holding the GIL), against 2.8 us for candump .log: at ~3,000 frames/s the recorder thread
would take half a core and hold the GIL beside the 1 kHz loop.  Batched it was 16-18 us a frame, and still
tripled the loop's p99 latency or more in real-time demos.  So a live recording writes each frame as one packed
record to ``FILE.spool`` beside it (:class:`SpooledMF4`: about as cheap as .log, lossless: float64 timestamp, ID,
flags, channel, data), and only when the recording closes is the file written from the spool and the spool removed.

Why asammdf and not python-can's MF4Writer: the writer takes one frame per call, each its own ``MDF.extend``, and
batching it meant swapping its private ``_mdf``.  asammdf's public API (``MDF``, ``Signal``, ``Source``,
``MDF.extend``) writes the same file, :data:`BATCH_FRAMES` records per call, the fields computed for a whole
batch at once: python-can's bus-logging channel groups ``CAN_DataFrame``, ``CAN_ErrorFrame`` and
``CAN_RemoteFrame`` in its record layouts (``can.io.mf4.STD_DTYPE``, ``ERR_DTYPE``, ``RTR_DTYPE``: what its
MF4Reader reads), each field as its writer fills it, a frame's time the offset from the header's start time
(when the recording started).  asammdf is loaded only then (:mod:`hil.lazy_mf4`): a live recording runs without
its 0.74 s and ~140 MB.

The spool: :data:`SPOOL_TAG`, the start time (float64 epoch s), then per frame a ``_HEAD`` record and the data;
everything the file needs, so a process killed while recording (SIGKILL, a crash) loses only what it had not yet
handed to the kernel (its 8 KiB write buffer at most, about 340 frames of 8 bytes; the buffer hands over whole
records) and a last record cut in two if a write was torn (a full disk).  The live recording holds an exclusive
``flock`` on it (the kernel drops it with the process), so a recovery never takes a spool still being written.
"""
from __future__ import annotations

import fcntl
import struct
import time
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import BinaryIO

import can
import numpy as np
from can.util import channel2int, len2dlc

from hil.errors import TraceError
from hil.lazy_mf4 import load_mf4_backend

__all__ = ["BATCH_FRAMES", "SPOOL_TAG", "SpooledMF4", "recover_mf4", "spool_path", "write_mf4"]

#: records handed to asammdf per channel group at once (about 1 us a frame instead of 160-184 us)
BATCH_FRAMES = 4096
#: a spool's first bytes (a version of its layout), then its start time
SPOOL_TAG = b"hil mf4 spool 1\n"
_START = struct.Struct("<d")
#: one spooled frame: timestamp (epoch s), arbitration ID, flags (_FLAGS), bus channel, DLC, data length; the data
_HEAD = struct.Struct("<dIBBBB")
_HEAD_DTYPE = np.dtype([("t", "<f8"), ("id", "<u4"), ("flags", "u1"), ("channel", "u1"), ("dlc", "u1"),
                        ("length", "u1")])
_FLAGS = ("is_extended_id", "is_rx", "is_error_frame", "is_remote_frame", "is_fd", "bitrate_switch",
          "error_state_indicator")
_DATA_BYTES = 64   # python-can's DataBytes field: a CAN FD frame's most
#: python-can's channel groups, in the order its writer appends them (the index of each in the file)
_GROUPS = ("CAN_DataFrame", "CAN_ErrorFrame", "CAN_RemoteFrame")
#: DLC code of a CAN FD frame by its data length (python-can writes len2dlc of an FD frame's length)
_FD_DLC = np.array([len2dlc(n) for n in range(256)], dtype=np.uint8)


def spool_path(path: str | Path) -> Path:
    """The spool of a recording to ``path``: ``FILE.mf4.spool`` beside it."""
    path = Path(path)
    return path.with_name(path.name + ".spool")


class SpooledMF4(can.Listener):
    """A live .mf4 recording: frames go to the spool (a few us each), the file is written from it when :meth:`stop`
    runs (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        self.path, self.spool = Path(path), spool_path(path)
        self._f = open(self.spool, "xb")  # noqa: SIM115 - closed in stop(); never another recording's spool
        fcntl.flock(self._f, fcntl.LOCK_EX | fcntl.LOCK_NB)  # held while live: see the module docstring
        self._f.write(SPOOL_TAG + _START.pack(time.time()))
        self._pack, self._write = _HEAD.pack, self._f.write

    def on_message_received(self, msg: can.Message) -> None:
        flags = sum(1 << i for i, name in enumerate(_FLAGS) if getattr(msg, name))
        data = bytes(msg.data)
        self._write(self._pack(msg.timestamp, msg.arbitration_id, flags, channel2int(msg.channel) or 0, msg.dlc,
                               len(data)) + data)

    def stop(self) -> None:
        self._f.close()
        write_mf4(self.spool, self.path)
        self.spool.unlink()


def recover_mf4(path: str | Path) -> tuple[Path, int, int]:
    """Write ``path`` (FILE.mf4, or its FILE.mf4.spool named) from the spool a killed recording left beside it, then
    remove the spool: (the file, frames written, bytes of a record cut short).  TraceError naming the
    file: no spool, one a live recording still holds, or a ``path`` with content already (never overwritten; the
    empty one an older version left at the start of a recording is)."""
    path = Path(path)
    if path.name.lower().endswith(".mf4.spool"):
        path = path.with_name(path.name[:-len(".spool")])
    spool = spool_path(path)
    if not spool.is_file():
        raise TraceError(path, None, f"no spool to recover it from ({spool.name} is not there): a recording that "
                                     "closed wrote the file and removed its spool")
    if path.exists() and path.stat().st_size:
        raise TraceError(path, None, f"exists already ({path.stat().st_size} bytes) and is not overwritten: move it "
                                     f"away to write it from {spool.name}")
    with open(spool, "rb") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise TraceError(spool, None, "a recording still writes it (its process holds the lock): it writes "
                                          f"{path.name} itself when it stops") from None
        frames, cut_bytes = write_mf4(spool, path)
        spool.unlink()
    return path, frames, cut_bytes


def write_mf4(spool: Path, path: Path) -> tuple[int, int]:
    """Write ``path`` from ``spool`` (through a temporary file beside it): (frames written, bytes of a last record
    cut short and left out: a process killed while it wrote).  TraceError names the spool that is not one."""
    load_mf4_backend()  # python-can's record layouts are defined once its mf4 module has asammdf (hil.lazy_mf4)
    from asammdf import MDF, Signal, Source
    from can.io.mf4 import ERR_DTYPE, RTR_DTYPE, STD_DTYPE

    dtypes = (STD_DTYPE, ERR_DTYPE, RTR_DTYPE)
    with open(spool, "rb") as f:
        head = f.read(len(SPOOL_TAG) + _START.size)
        if len(head) < len(SPOOL_TAG) + _START.size or not head.startswith(SPOOL_TAG):
            raise TraceError(spool, None, f"not the spool of an .mf4 recording: it does not start with {SPOOL_TAG!r}")
        start = datetime.fromtimestamp(*_START.unpack_from(head, len(SPOOL_TAG)))  # local, naive: as python-can's
        start_s = start.timestamp()  # the header's own (to 1 us): a reader adds the offsets to it
        mdf = MDF(version="4.10")
        try:
            mdf.header.start_time = start
            source = Source("", "", "", Source.SOURCE_BUS, Source.BUS_TYPE_CAN)
            for name, dtype in zip(_GROUPS, dtypes):
                mdf.append(Signal(np.array([], dtype=dtype), np.array([], dtype="<f8"), name=name, source=source))
            frames = _SpoolFrames(f)
            for batch in frames:
                for index, (timestamps, records) in enumerate(_records(batch, start_s, dtypes)):
                    if len(records):
                        mdf.extend(index, [(timestamps, None), (records, None)])
            written = mdf.save(path.with_name(path.stem + ".partial.mf4"), overwrite=True,
                               compression=2)  # python-can's default: transposition + deflate
        finally:
            mdf.close()
    Path(written).replace(path)
    return frames.count, frames.cut_bytes


class _SpoolFrames:
    """The spooled frames after the header, :data:`BATCH_FRAMES` at a time as (head fields, data); once iterated,
    ``count`` of them, and ``cut_bytes``: the bytes of a last record cut short (left out)."""

    def __init__(self, f: BinaryIO) -> None:
        self._f, self.count, self.cut_bytes = f, 0, 0

    def __iter__(self) -> Iterator[list[tuple[tuple[float, int, int, int, int, int], bytes]]]:
        size, unpack, read = _HEAD.size, _HEAD.unpack, self._f.read
        batch: list[tuple[tuple[float, int, int, int, int, int], bytes]] = []
        while head := read(size):
            fields = unpack(head) if len(head) == size else None
            data = read(fields[5]) if fields else b""
            if fields is None or len(data) < fields[5]:
                self.cut_bytes = len(head) + len(data)
                break
            batch.append((fields, data))
            self.count += 1
            if len(batch) == BATCH_FRAMES:
                yield batch
                batch = []
        if batch:
            yield batch


def _records(batch: list[tuple[tuple[float, int, int, int, int, int], bytes]], start_s: float,
             dtypes: tuple[np.dtype, ...]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(timestamps from ``start_s``, records) of each channel group, filled as python-can's MF4Writer fills a frame's:
    direction 0 received, 1 sent; DLC, EDL, BRS and ESI of an FD frame as such, of any other its DLC and zeros."""
    heads = np.array([h for h, _ in batch], dtype=_HEAD_DTYPE)
    data = np.frombuffer(b"".join(d.ljust(_DATA_BYTES, b"\0") for _, d in batch), dtype=np.uint8)
    bits = {name: (heads["flags"] >> i) & 1 for i, name in enumerate(_FLAGS)}
    fd, remote = bits["is_fd"], bits["is_remote_frame"]
    columns = {"BusChannel": heads["channel"], "ID": heads["id"], "IDE": bits["is_extended_id"],
               "DLC": np.where(fd & (1 - remote), _FD_DLC[heads["dlc"]], heads["dlc"]),
               "DataLength": heads["length"], "DataBytes": data.reshape(len(batch), _DATA_BYTES),
               "Dir": 1 - bits["is_rx"], "EDL": fd, "BRS": bits["bitrate_switch"] & fd,
               "ESI": bits["error_state_indicator"] & fd}
    group = np.where(remote == 1, 2, np.where(bits["is_error_frame"] == 1, 1, 0))  # python-can: remote first
    out = []
    for index, dtype in enumerate(dtypes):
        chosen = group == index
        records = np.zeros(int(chosen.sum()), dtype=dtype)
        for field in dtype.names:
            records[field] = columns[field.split(".", 1)[1]][chosen]
        out.append((heads["t"][chosen] - start_s, records))
    return out
