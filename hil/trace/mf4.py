"""ASAM MDF 4 recordings (``--record run.mf4``): the raw frames (:mod:`hil.trace.mf4_frames`: spooled while live,
written at close), and the daemon's decoded physical channels added beside them once the recording is closed.

Why a replay: the live core keeps no per-sample record (its memory must not grow with the run).  Replaying
the recorded frames through a fresh core (:func:`hil.trace.replay.run_core`) is bit-exact by design, so the
core's position, reference, error, pressures and state at every encoder sample are those of the live run, on
the recording's own clock; the valve command is decoded from the recorded ValveCommand frames.  It runs once,
after the loop has stopped.

asammdf is an optional dependency (``pip install 'vccs-hil[mf4]'``); this package imports it only on use, here and
in :mod:`hil.trace.mf4_frames`.
"""
from __future__ import annotations

import logging
import math
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from hil.daemon.core import DaemonCore
from hil.daemon.lifecycle import State
from hil.errors import TraceError
from hil.trace.matching import decoded_command
from hil.trace.reader import TraceStream
from hil.trace.replay import run_core
from hil.trace.settings import replay_settings

__all__ = ["DAEMON_CHANNELS", "ChannelsAdded", "DaemonChannels", "add_daemon_channels"]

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
