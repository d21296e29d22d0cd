"""ASAM MDF 4 recordings (``--record run.mf4``): python-can's MF4Writer for the raw frames, kept out of the live
loop's way, and the daemon's decoded physical channels added beside them when the recording closes.

Why a spool: python-can 4.6's MF4Writer hands asammdf one record per frame (``MDF.extend``), 160-184 us a frame
measured here (C code holding the GIL), against 2.8 us for candump .log: at ~3,000 frames/s the recorder thread
would take half a core and hold the GIL beside the 1 kHz loop.  Batched (:data:`BATCH_FRAMES` records per
``extend``) it is 16-18 us a frame, python-can's own record building, and still tripled the loop's p99
latency or more in real-time demos.  So a live recording writes each frame as one packed record to ``FILE.spool`` beside it
(:class:`SpooledMF4`: about as cheap as .log, lossless: float64 timestamp, ID, flags, data), and only when the
recording closes are the spooled frames handed to python-can's MF4Writer, batched, and the spool removed.
The writer is made when the recording starts (its start time, and a missing asammdf refused at once).

Why a replay: the live core keeps no per-sample record (its memory must not grow with the run).  Replaying
the recorded frames through a fresh core (:func:`hil.trace.replay.run_core`) is bit-exact by design, so the
core's position, reference, error, pressures and state at every encoder sample are those of the live run, on
the recording's own clock; the valve command is decoded from the recorded ValveCommand frames.  It runs once,
after the loop has stopped.

asammdf is an optional dependency (``pip install 'vccs-hil[mf4]'``); it is imported only here, on use.
"""
from __future__ import annotations

import logging
import math
import struct
from array import array
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np
from can.util import channel2int

from hil.daemon.core import DaemonCore
from hil.daemon.lifecycle import State
from hil.errors import TraceError
from hil.trace.matching import decoded_command
from hil.trace.reader import TraceStream
from hil.trace.replay import run_core
from hil.trace.settings import replay_settings

__all__ = ["BATCH_FRAMES", "DAEMON_CHANNELS", "ChannelsAdded", "DaemonChannels", "SpooledMF4", "add_daemon_channels",
           "spooled_frames"]

#: records handed to asammdf per channel group at once (under 1 us a frame instead of 160-184 us)
BATCH_FRAMES = 4096
#: one spooled frame: timestamp (epoch s), arbitration ID, flags (_FLAGS), bus channel, DLC, data length; the data
_SPOOL_HEAD = struct.Struct("<dIBBBB")
_FLAGS = ("is_extended_id", "is_rx", "is_error_frame", "is_remote_frame", "is_fd", "bitrate_switch",
          "error_state_indicator")

#: the channels added to a daemon's recording: name -> (unit, what it is)
DAEMON_CHANNELS: dict[str, tuple[str, str]] = {
    "x_m": ("m", "piston position x as the daemon decoded it from the encoder frame"),
    "x_d_m": ("m", "reference x_d of the control step on this sample (NaN when no active step ran)"),
    "e_m": ("m", "tracking error e = x - x_d (NaN when no active step ran)"),
    "p1_Pa": ("Pa", "chamber pressure p1 the core held at this sample"),
    "p2_Pa": ("Pa", "chamber pressure p2 the core held at this sample"),
    "state": ("", "lifecycle state of the daemon core after this sample"),
    "u_V": ("V", "valve command of each sent command frame (the signal map's command.valve_V)"),
}
_SAMPLE_CHANNELS = ("x_m", "x_d_m", "e_m", "p1_Pa", "p2_Pa")


class _BatchedMDF:
    """The ``MDF`` of a python-can MF4Writer with ``extend`` batched per channel group; all else passes through."""

    def __init__(self, mdf: Any, frames: int) -> None:
        self._mdf, self._frames = mdf, frames
        self._pending: dict[int, list[Any]] = {}  # group index -> [timestamps, records, how many]

    def extend(self, index: int, signals: list[tuple[np.ndarray, Any]]) -> None:
        (timestamps, _), (records, _) = signals  # what MF4Writer.on_message_received hands over: one frame
        pending = self._pending.get(index)
        if pending is None:  # copied into one array each (numpy's concatenate of records costs 25 us a frame)
            pending = self._pending[index] = [np.empty(self._frames), np.empty(self._frames, records.dtype), 0]
        n = pending[2]
        pending[0][n], pending[1][n] = timestamps[0], records[0]
        pending[2] = n + 1
        if n + 1 == self._frames:
            self._flush(index)

    def _flush(self, index: int) -> None:
        timestamps, records, n = self._pending.pop(index)
        self._mdf.extend(index, [(timestamps[:n], None), (records[:n], None)])

    def save(self, *args: Any, **kwargs: Any) -> Any:
        for index in sorted(self._pending):
            self._flush(index)
        return self._mdf.save(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._mdf, name)


class SpooledMF4(can.Listener):
    """A python-can MF4Writer fed from a spool: live frames go to ``FILE.spool`` (a few us each), the writer gets
    them all when :meth:`stop` runs (see the module docstring).  A process killed before that leaves an empty
    ``FILE`` and its spool."""

    def __init__(self, writer: can.MF4Writer, path: str | Path) -> None:
        self._writer = writer
        self.spool = Path(path).with_name(Path(path).name + ".spool")
        self._f = open(self.spool, "wb")  # noqa: SIM115 - closed in stop()
        self._pack, self._write = _SPOOL_HEAD.pack, self._f.write

    def on_message_received(self, msg: can.Message) -> None:
        flags = sum(1 << i for i, name in enumerate(_FLAGS) if getattr(msg, name))
        data = bytes(msg.data)
        self._write(self._pack(msg.timestamp, msg.arbitration_id, flags, channel2int(msg.channel) or 0, msg.dlc,
                               len(data)) + data)

    def stop(self) -> None:
        self._f.close()
        writer = self._writer
        writer._mdf = _BatchedMDF(writer._mdf, BATCH_FRAMES)
        for msg in spooled_frames(self.spool):
            writer.on_message_received(msg)
        writer.stop()
        self.spool.unlink()


def spooled_frames(path: str | Path) -> Iterator[can.Message]:
    """The frames of a :class:`SpooledMF4` spool, as they were given to it."""
    head = _SPOOL_HEAD.size
    with open(path, "rb") as f:
        while record := f.read(head):
            timestamp, arbitration_id, flags, channel, dlc, length = _SPOOL_HEAD.unpack(record)
            kinds = {name: bool(flags >> i & 1) for i, name in enumerate(_FLAGS)}
            yield can.Message(timestamp=timestamp, arbitration_id=arbitration_id, channel=channel, dlc=dlc,
                              data=f.read(length), check=False, **kinds)


class DaemonChannels:
    """A :class:`hil.trace.replay.ReplayObserver` that keeps the physical channels of a replay, 8 bytes a value."""

    def __init__(self) -> None:
        self.sample_ts = array("d")                      # received encoder frames the core accepted, epoch s
        self.samples = {name: array("d") for name in _SAMPLE_CHANNELS}
        self.state = array("B")
        self.command_ts, self.u_V = array("d"), array("d")
        self.core: DaemonCore | None = None

    def begin(self, core: DaemonCore) -> None:
        self.core = core
        self._command_key = core.codec.key(core.command_message)
        self._valve = core.signals.command.valve_V

    def frame(self, msg: can.Message, rx: bool) -> None:
        if rx or msg.is_error_frame or msg.is_remote_frame or (msg.arbitration_id, bool(msg.is_extended_id)) \
                != self._command_key:
            return
        sig = decoded_command(self.core, bytes(msg.data))
        if self._valve.signal in sig:  # a damaged frame ({"error": ...}) has no value
            self.command_ts.append(msg.timestamp)
            self.u_V.append(self._valve.to_si(sig[self._valve.signal]))

    def sample(self, msg: can.Message, stepped: bool) -> None:
        core, s = self.core, self.samples
        self.sample_ts.append(msg.timestamp)
        s["x_m"].append(core.position_m)
        s["x_d_m"].append(core.last_reference_m if stepped else math.nan)
        s["e_m"].append(core.last_error_m if stepped else math.nan)
        s["p1_Pa"].append(core.inputs.p1_Pa)
        s["p2_Pa"].append(core.inputs.p2_Pa)
        self.state.append(int(core.state))

    def pair(self, *_: Any) -> None:
        """Not needed: the commands come from the recorded frames."""

    def signals(self, start_s: float) -> tuple[list[Any], list[Any]]:
        """(sample signals, command signals) as asammdf Signals, on a time base from ``start_s`` (epoch s)."""
        from asammdf import Signal

        def signal(name: str, samples: np.ndarray, ts: np.ndarray, **extra: Any) -> Any:
            unit, comment = DAEMON_CHANNELS[name]
            return Signal(samples, ts, name=name, unit=unit, comment=comment, **extra)

        ts = np.frombuffer(self.sample_ts, dtype=float) - start_s
        states = {f"val_{s.value}": s.value for s in State} | {f"text_{s.value}": s.name.lower().encode() for s in State}
        sample_signals = [signal(n, np.frombuffer(self.samples[n], dtype=float), ts) for n in _SAMPLE_CHANNELS]
        sample_signals.append(signal("state", np.frombuffer(self.state, dtype=np.uint8), ts, conversion=states))
        u = signal("u_V", np.frombuffer(self.u_V, dtype=float), np.frombuffer(self.command_ts, dtype=float) - start_s)
        return sample_signals, [u]


@dataclass
class ChannelsAdded:
    """What :func:`add_daemon_channels` found: the replay's verdict and the file's damage."""

    comparison: dict[str, Any]     # hil replay's: commands_recorded/computed/compared, mismatches, ...
    problems: list[str]            # damage the reading found (one line each, naming the file)

    @property
    def exact(self) -> bool:
        """The replayed core sent what the live one sent: its channels are the live run's."""
        return self.comparison["mismatches"] == 0 and not self.problems


def add_daemon_channels(path: str | Path) -> ChannelsAdded:
    """Add the daemon's physical channels (:data:`DAEMON_CHANNELS`) to ``path``, a closed `hil run --record` .mf4
    with its sidecar: the recorded frames are replayed through a fresh core, two channel groups (encoder samples,
    valve commands) appended on the raw frames' time base, and the file replaced (the replayed core logs nothing:
    it would repeat the live run's faults).  TraceError names the file when it cannot be read or written."""
    from asammdf import MDF
    from asammdf.blocks.utils import MdfException

    path = Path(path)
    stream = TraceStream(path)
    observer = DaemonChannels()
    daemon_log = logging.getLogger("hil.daemon")  # the replayed core's faults: the live run has logged them
    level = daemon_log.level
    daemon_log.setLevel(logging.CRITICAL)
    try:
        run = run_core(stream, replay_settings(path), keep=False, observer=observer)
    finally:
        daemon_log.setLevel(level)
    tmp = path.with_name(path.stem + ".partial.mf4")
    try:
        mdf = MDF(path)
        try:
            sample_signals, command_signals = observer.signals(mdf.header.start_time.timestamp())
            mdf.append(sample_signals, comment="hil daemon core at each encoder sample it accepted (bit-exact "
                                               "replay of this file's frames)")
            mdf.append(command_signals, comment="hil daemon valve commands as sent (decoded command frames)")
            written = mdf.save(tmp, overwrite=True, compression=2)
        finally:
            mdf.close()
        Path(written).replace(path)
    except (OSError, ValueError, MdfException) as exc:
        tmp.unlink(missing_ok=True)
        raise TraceError(path, None, f"cannot add the physical channels: {exc}") from None
    return ChannelsAdded(run.comparison(), stream.problem_messages())
