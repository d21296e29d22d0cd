"""What `hil report` draws, gathered while the trace replays: memory independent of the trace's length.

A :class:`ReportSeries` rides along :func:`hil.trace.replay.run_core` (its
``observer``): every frame, every sample the core accepted and every pair of
recorded and computed commands passes it once, in recorded order, and it
keeps only :class:`~hil.trace.envelope.Envelope` s (each signal's lowest and
highest value per span of the recording's clock), two
:class:`~hil.metrics.DurationHistogram` s (loop period, frame-to-command
latency; to 1 and 0.1 us, their worst cases exact) and a bounded set of time
knots.  :meth:`ReportSeries.finish` puts every series on the control time
base: encoder samples since activation x period (as `hil sim --plot`),
before activation counted back from the first active sample, mapped from
the recording's clock through knots of (timestamp, control time) kept at a
stride that doubles as the trace grows.

Position and pressures are the values the core held at each encoder sample it
accepted (the live daemon's decode, what its law stepped on); recorded
commands and status frames are decoded from the trace's frames by a codec of
the report's own (E2E off: the core's counters stay its own).
"""
from __future__ import annotations

import heapq
import math
from typing import Any

import can
import numpy as np

from hil.codec import Codec
from hil.daemon.core import DaemonCore
from hil.metrics import DurationHistogram
from hil.trace.envelope import Envelope
from hil.trace.matching import Computed, Recorded
from hil.units import BAR_Pa

__all__ = ["KNOTS", "LATENCY_HISTOGRAM_MAX_US", "LATENCY_RESOLUTION_US", "LOOP_HISTOGRAM_MAX_US", "LOOP_RESOLUTION_US",
           "ReportSeries"]

#: most (timestamp, control time) knots kept: the stride between kept ones doubles when there are more
KNOTS = 8192
#: loop periods (encoder inter-arrival) from this on share the last bin (their worst case stays exact), and
#: their bin, us (1 kHz: a thousandth of the period)
LOOP_HISTOGRAM_MAX_US, LOOP_RESOLUTION_US = 100_000, 1.0
#: frame-to-command latencies from this on share the last bin, and their bin, us (a trace's timestamps are
#: to 1 us or 1 ns)
LATENCY_HISTOGRAM_MAX_US, LATENCY_RESOLUTION_US = 20_000, 0.1


class _Knots:
    """(timestamp, accepted-sample index, control time or NaN) of every stride-th sample, at most KNOTS."""

    def __init__(self) -> None:
        self.ts: list[float] = []
        self.k: list[int] = []
        self.t: list[float] = []
        self._stride = 1

    def add(self, ts: float, k: int, t: float) -> None:
        if k % self._stride:
            return
        self.ts.append(ts)
        self.k.append(k)
        self.t.append(t)
        if len(self.ts) >= KNOTS:
            self._stride *= 2
            keep = [j for j, kk in enumerate(self.k) if kk % self._stride == 0]
            self.ts, self.k, self.t = ([seq[j] for j in keep] for seq in (self.ts, self.k, self.t))


class ReportSeries:
    """The picture's series and the report's timing figures, one frame at a time (see the module docstring)."""

    #: the series sampled with each accepted encoder frame, in the columns of one envelope
    SAMPLE_COLUMNS = ("x", "xd", "err_mm", "states", "p1", "p2")

    def __init__(self) -> None:
        self.samples = Envelope(columns=len(self.SAMPLE_COLUMNS))
        self.commands = Envelope()     # recorded command [V]
        self.computed = Envelope()     # replayed core's command where it differs [V]
        self.differences = Envelope()  # replayed - recorded [mV], per pair
        self.states = Envelope()       # recorded status frames' lifecycle state
        self.loop = DurationHistogram(max_us=LOOP_HISTOGRAM_MAX_US, resolution_us=LOOP_RESOLUTION_US)
        self.latency = DurationHistogram(max_us=LATENCY_HISTOGRAM_MAX_US, resolution_us=LATENCY_RESOLUTION_US)
        self.lifecycle: dict[int, None] = {}  # status states in order of appearance
        self._knots = _Knots()
        self._samples = 0
        self._first_active: tuple[int, float] | None = None  # (sample index, control time)
        self._last_active: tuple[int, float] | None = None
        self._prev_ts: float | None = None
        self._echoed: dict[int, float] = {}  # encoder alive counter -> timestamp of the latest received frame
        self._events: list[tuple[float, int, int]] = []  # (timestamp, 0 frame / 1 command, counter), a heap
        self._newest_ts = -math.inf
        self.core: DaemonCore | None = None
        self.latency_unmeasurable: str | None = None  # set by begin() from the signal map

    # ------------------------------------------------------------ run_core's hooks
    def begin(self, core: DaemonCore) -> None:
        """The replayed core is built: the signal map's frames and decoders."""
        self.core = core
        smap, codec = core.signals, core.codec
        self._command, self._status = smap.command, smap.status
        self._kinds = {codec.key(n): n for n in (smap.command_message, smap.status_message) if n is not None}
        # the trace's frames decoded by a codec of their own, E2E off: the core's counters and counts stay its own,
        # and a frame the core would reject for its counter is still what was on the bus
        self._frames = Codec(codec.dbc_path, e2e=dict.fromkeys(codec.names, False)).decode
        self._decoders = {n: codec.message(n).decode for n in self._kinds.values()}  # payloads of a mismatch
        self._command_name, self._status_name = smap.command_message, smap.status_message
        self._counts_latency = smap.sensors.encoder_counter is not None and \
            smap.command.encoder_counter_echo is not None
        #: why the latency cannot be measured on this signal map at all (None: it can, given both directions)
        self.latency_unmeasurable = None if self._counts_latency else (
            "the signal map has no " + " and no ".join(
                k for k, ref in (("sensors.encoder_counter", smap.sensors.encoder_counter),
                                 ("command.encoder_counter_echo", smap.command.encoder_counter_echo))
                if ref is None) + ":\nno command names the frame it answers")
        self._encoder_key = codec.key(smap.encoder_message)
        counter, e2e = smap.sensors.encoder_counter, smap.e2e.get(smap.encoder_message)
        if counter is not None and e2e is not None and counter.signal == e2e.counter:
            self._counter_of = codec.counter_in  # the alive counter's bits, no decode
        elif counter is not None:
            decode = codec.message(smap.encoder_message).decode
            self._counter_of = lambda msg: int(counter.to_si(decode(bytes(msg.data), decode_choices=False)
                                                              [counter.signal]))
        modulus = smap.counter_modulus(codec) or 1
        self._horizon_s = modulus * core.period_s * 4  # an echo older than this is not of the frame it answers

    def _decode(self, name: str, data: bytes | bytearray) -> dict[str, float] | None:
        try:
            return self._decoders[name](bytes(data), decode_choices=False)
        except Exception:  # noqa: BLE001 - a damaged frame is simply not drawn
            return None

    def frame(self, msg: can.Message, rx: bool) -> None:
        """Every frame of the trace; ``rx``: the daemon received it."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
            return
        key = (msg.arbitration_id, bool(msg.is_extended_id))
        if rx and key == self._encoder_key:
            if self._counts_latency:  # the frame a command will echo (the core may see it later: drain check)
                try:
                    counter = self._counter_of(msg)
                except Exception:  # noqa: BLE001 - a damaged frame echoes nothing
                    counter = None
                if counter is not None:
                    self._timing_event(msg.timestamp, 0, counter)
            return
        name = None if rx else self._kinds.get(key)  # of the received frames, the core's view is drawn
        if name is None:
            return
        decoded = self._frames(msg)
        if decoded is None:  # a damaged frame is simply not drawn
            return
        sig = decoded[1]
        if name == self._command_name:
            if sig:
                self.commands.add((msg.timestamp, self._command_V(sig)))
                echo = self._command.encoder_counter_echo
                if self._counts_latency and echo.signal in sig:
                    self._timing_event(msg.timestamp, 1, int(sig[echo.signal]))
        elif name == self._status_name:
            ref = self._status.lifecycle_state
            if sig and ref is not None and ref.signal in sig:
                state = int(ref.to_si(sig[ref.signal]))
                self.states.add((msg.timestamp, state))
                self.lifecycle.setdefault(state, None)

    def _timing_event(self, ts: float, is_command: int, counter: int) -> None:
        """A received encoder frame (0) or a sent command (1) with its counter or echo, paired in timestamp
        order: a recorder may write a received frame after the command it caused (`hil run` writes it once
        handled), so events wait in a heap until they are older than the pairing horizon."""
        heap = self._events
        heapq.heappush(heap, (ts, is_command, counter))
        if ts > self._newest_ts:
            self._newest_ts = ts
        while heap and heap[0][0] < self._newest_ts - self._horizon_s:
            self._pair_timing(*heapq.heappop(heap))

    def _pair_timing(self, ts: float, is_command: int, counter: int) -> None:
        if not is_command:
            self._echoed[counter] = ts
            return
        sent = self._echoed.pop(counter, None)
        if sent is not None and 0.0 <= ts - sent <= self._horizon_s:
            self.latency.record(ts - sent)

    def sample(self, msg: can.Message, stepped: bool) -> None:
        """An encoder frame the core accepted; ``stepped``: an active control step ran on it."""
        core, ts, k = self.core, msg.timestamp, self._samples
        self._samples += 1
        x = core.position_m
        t = xd = math.nan
        if stepped:
            t, xd = core.last_t_s, core.last_reference_m
            if self._first_active is None:
                self._first_active = (k, t)
            self._last_active = (k, t)
        self.samples.add((ts, x, xd, (x - xd) * 1e3, int(core.state), core.inputs.p1_Pa / BAR_Pa, core.inputs.p2_Pa / BAR_Pa))
        self._knots.add(ts, k, t)
        if self._prev_ts is not None:  # a clock going backwards (counted by the replay's tally) draws as 0
            self.loop.record(max(ts - self._prev_ts, 0.0))
        self._prev_ts = ts

    def pair(self, r: Recorded, c: Computed, equal: bool) -> None:
        """Recorded command k against computed command k: their difference, and the computed one where it differs."""
        if equal:
            self.differences.add((r.time_s, 0.0))
            return
        rec, comp = self._decode(self._command_name, r.data), self._decode(self._command_name, c.data)
        if rec and comp:
            self.differences.add((r.time_s, (self._command_V(comp) - self._command_V(rec)) * 1e3))
        if comp and c.trigger_index is not None:
            self.computed.add((c.time_s, self._command_V(comp)))

    def _command_V(self, sig: dict[str, float]) -> float:
        enable, valve = self._command.enable, self._command.valve_V
        if enable is not None and enable.signal in sig and not sig[enable.signal]:
            return 0.0
        return valve.to_si(sig[valve.signal]) if valve.signal in sig else math.nan

    # ------------------------------------------------------------------ the end
    def activated(self) -> bool:
        return self._first_active is not None

    def to_control_time(self) -> tuple[np.ndarray, np.ndarray]:
        """The knots (recording timestamps, control times), sorted by timestamp: samples before the first active
        step counted back from it, after the last one on from it, all of them from 0 without activation."""
        period = self.core.period_s
        kn = self._knots
        ts, k, t = (np.asarray(v, dtype=float) for v in (kn.ts, kn.k, kn.t))
        if self._first_active is None:
            t = k * period
        else:
            (k0, t0), (k1, t1) = self._first_active, self._last_active
            before, after = k < k0, (k > k1) & ~np.isfinite(t)
            t[before] = t0 - (k0 - k[before]) * period
            t[after] = t1 + (k[after] - k1) * period
        good = np.isfinite(t)
        order = np.argsort(ts[good], kind="stable")
        return ts[good][order], t[good][order]

    def finish(self) -> dict[str, Any]:
        """Every series as (control time in s, values), the histograms, and what the summary needs."""
        while self._events:
            self._pair_timing(*heapq.heappop(self._events))
        knots_ts, knots_t = self.to_control_time()

        def mapped(env: Envelope, column: int = 0, breaks: bool = False) -> tuple[np.ndarray, np.ndarray]:
            t, y = env.line(column, breaks)
            if len(knots_ts) < 2:
                return np.full(len(t), np.nan), y
            return np.interp(t, knots_ts, knots_t), y

        data: dict[str, Any] = {name: mapped(self.samples, c) for c, name in enumerate(self.SAMPLE_COLUMNS)}
        data.update(u=mapped(self.commands), u_comp=mapped(self.computed, breaks=True),
                    u_diff_mV=mapped(self.differences), s_state=mapped(self.states))
        data["activated"] = self.activated()
        data["loop_ms"] = self.loop
        data["latency_us"] = self.latency
        data["latency_unmeasurable"] = self.latency_unmeasurable
        data["lifecycle"] = list(self.lifecycle)
        return data
