"""Replay a recorded CAN trace through a fresh DaemonCore and compare its commands with the recorded ones.

No bus, no clock: the frames the daemon received, in recorded order, go to
``DaemonCore.on_frame`` with their recorded timestamps as ``now_s`` - only
those its live receive filters pass (its receive IDs, and error frames):
others are counted as ``filtered``; the watchdog ``on_tick`` runs after every
frame and, between received frames, every ``min(period, stale timeout)`` as
the bus runner's receive timeout would wake it, while the trace shows time
passing.  A stretch without any frame at all is a *gap* in the recording
beyond a horizon: the watchdog clock jumps over it to the next frame, without
computing the periods in between (counted in ``gaps``, ``gap_s``).  Where the
trace holds the daemon's commands, the horizon is the stale timeout after the
latest frame of any direction: a live daemon that latched a stale fault in a
silence sent its zero command at that moment, a frame of the recording, so a
silence without one is a stop of the whole machine, the daemon's too, and the
frames after it were waiting in its socket when it woke (its ``frame_waiting``:
no stale fault for them, as after any stall of the daemon).  A trace without the
daemon's commands (a sniffer's) cannot tell: the watchdog runs two ticks
beyond the stale timeout, and latches the fault a live daemon would have.  At
the end the runner's shutdown (zero,
disabled command when the run did not finish by itself) is applied.  Each command the core computes is
compared, in order, with the recorded ValveCommand frames: payload bytes
equal (bit-exact) by default, or SpoolCommand within a tolerance (Enable and
EncoderCounterEcho still equal).

The core's reference time base is the encoder alive-counter count, not the
clock, so a lock-step run of this project replays bit-exactly; a real-time
run does too unless a watchdog or a timer-trigger deadline fell differently.
Where the live daemon was not scheduled and drained its socket (hil.daemon.runner),
it stepped on every queued sample but sent only the newest one's command: in
a trace with directions that shows as received encoder frames with no sent
command between them, and the replayed core supersedes the same commands.

Which frames the daemon received (the trace's *view*):

* ``daemon``: a trace with direction flags recorded by `hil run` - received
  frames are ``is_rx``;
* ``emulator``: a trace recorded by `plant-emulator --record` (ValveCommand
  frames received, sensor frames sent) - the daemon received what the
  emulator sent;
* ``ids``: no direction in the file (``.csv``, ``.db``, candump without T/R):
  the controller's own IDs (ValveCommand, ControllerStatus) count as sent,
  every other frame as received.
"""
from __future__ import annotations

import gc
import heapq
import itertools
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol

import can

from hil.daemon.core import DaemonCore
from hil.daemon.build import build_daemon
from hil.trace.matching import CommandMatch, Computed, Recorded
from hil.trace.prefetch import in_batches
from hil.trace.reader import DIRECTION_FORMATS, Trace, TraceStream
from hil.trace.settings import ReplaySettings
from hil.trace.tally import FrameCounts, FrameTally

__all__ = ["LOOKAHEAD_FRAMES", "ReplayObserver", "ReplayRun", "controller_keys", "received_by_daemon",
           "run_core", "view_of"]

#: ticks of the watchdog past the stale timeout after the latest frame before a silent stretch of a trace without the
#: daemon's commands is a gap in the recording
GAP_TICKS = 2


# -------------------------------------------------------------- which frames

#: frames read ahead of a streamed trace to tell who recorded it (its view) before the first is replayed (in whole
#: batches of the reading, TraceStream.batches: this many or a batch more)
LOOKAHEAD_FRAMES = 10_000


def controller_keys(core: DaemonCore) -> tuple[tuple[int, bool], tuple[int, bool] | None]:
    """(ID, extended) of the daemon's command frame and of its status frame (None where the map has none)."""
    codec, status = core.codec, core.status_message_name
    return codec.key(core.command_message), codec.key(status) if status is not None else None


def _key(m: can.Message) -> tuple[int, bool]:
    return m.arbitration_id, bool(m.is_extended_id)


def view_of(frames: Sequence[can.Message], has_direction: bool, core: DaemonCore) -> str:
    """The view of a trace (see the module doc) from ``frames``: all of an in-memory trace, the first
    LOOKAHEAD_FRAMES or so of a stream."""
    cmd_id, status_id = controller_keys(core)
    ctrl = {cmd_id, status_id}
    if has_direction:
        commands = [m for m in frames if not m.is_error_frame and _key(m) == cmd_id]
        others_sent = any(not m.is_rx for m in frames if not m.is_error_frame and _key(m) not in ctrl)
        return "emulator" if commands and all(m.is_rx for m in commands) and others_sent else "daemon"
    return "ids"


def received_by_daemon(view: str, core: DaemonCore) -> Callable[[can.Message], bool]:
    """Whether the daemon received a frame, in ``view``."""
    if view == "daemon":
        return lambda m: bool(m.is_rx)
    if view == "emulator":
        return lambda m: not m.is_rx
    ctrl = set(controller_keys(core))
    return lambda m: m.is_error_frame or _key(m) not in ctrl


# ------------------------------------------------------------------- replay

@dataclass
class ReplayRun:
    """The replayed core and everything a comparison or a report needs.

    A streamed replay (``keep=False``) holds the counts and the comparison only; a kept one also every frame's
    direction, every command and every accepted sample (the report draws them)."""

    trace: Trace | TraceStream
    settings: ReplaySettings
    core: DaemonCore
    view: str
    match: CommandMatch
    frames_after_finish: int
    t0: float                           # first timestamp of the trace (time origin of reports)
    filtered: int = 0                   # received frames the live receive filters would not have passed
    gaps: int = 0                       # silent stretches the watchdog clock jumped (see the module doc)
    gap_s: float = 0.0                  # their time beyond the watchdog's horizon (see the module doc), s
    kept: bool = False
    received: list[bool] = field(default_factory=list)
    computed: list[Computed] = field(default_factory=list)
    recorded: list[int] = field(default_factory=list)    # trace indices of recorded ValveCommand frames (sent)
    samples: list[tuple[int, int, int]] = field(default_factory=list)  # accepted encoder frames: (trace index,
    #                                                                     index into core.t_s or -1, state)
    tally: FrameTally = field(init=False)  # named once the trace is read (its counts may come from the reader)
    _summary: dict[str, Any] | None = None

    def comparison(self) -> dict[str, Any]:
        """commands_recorded/computed/compared, mismatches, first_mismatch, tolerance_V (of run_core's)."""
        if self._summary is None:
            self._summary = self.match.summary()
        return self._summary


class ReplayObserver(Protocol):
    """What rides along a replay (e.g. the report's series, :mod:`hil.trace.report_data`), told as it goes."""

    def begin(self, core: DaemonCore) -> None:
        """The core is built, before the first frame."""

    def frame(self, msg: can.Message, rx: bool) -> None:
        """Every frame of the trace, in recorded order; ``rx``: the daemon received it."""

    def sample(self, msg: can.Message, stepped: bool) -> None:
        """An encoder frame the core accepted; ``stepped``: an active control step ran on it."""

    def pair(self, r: Recorded, c: Computed, equal: bool) -> None:
        """Recorded command k and computed command k were compared."""


#: frames between two collections of cyclic garbage while a replay runs (see :func:`_cyclic_gc_paused`; at the end of
#: the batch of frames that reaches them)
GC_EVERY_FRAMES = 1 << 16


@contextmanager
def _cyclic_gc_paused() -> Iterator[None]:
    """A replay allocates and frees a few objects per frame (frames, payloads, tuples), none of them in
    reference cycles: reference counting frees them.  Python's cyclic collector still walks its young
    generations every 700 allocations and, now and then, every object of the process (numpy, numba,
    cantools: hundreds of thousands): about a seventh of a replay's time, in paired runs.  So the objects
    alive before the replay are frozen (never walked again) and the collector runs explicitly, every
    GC_EVERY_FRAMES frames, over what the replay allocated (a few microseconds); both are restored afterwards."""
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


def run_core(source: Trace | TraceStream, settings: ReplaySettings, *, tolerance_V: float = 0.0,
             keep: bool = True, observer: ReplayObserver | None = None) -> ReplayRun:
    """Feed the received frames of ``source`` to a fresh DaemonCore built as `hil run` builds it, and compare its
    commands with the recorded ones (within ``tolerance_V``) as they come.  ``keep``: also keep every command,
    sample and direction (:class:`ReplayRun`); without it memory does not grow with the trace (an ``observer``
    sees it all as it passes)."""
    with _cyclic_gc_paused():
        return _run_core(source, settings, tolerance_V, keep, observer)


def _run_core(source: Trace | TraceStream, settings: ReplaySettings, tolerance_V: float, keep: bool,
              observer: ReplayObserver | None) -> ReplayRun:
    cfg = settings.cfg
    core = build_daemon(cfg, duration_s=settings.duration_s, keep_steps=keep)
    core.tuner.schedule(settings.tuning)  # gains changed live in the run: applied at the same control steps
    if observer is not None:
        observer.begin(core)
    codec = core.codec
    counts = FrameCounts({k for k in controller_keys(core) if k is not None})
    batches: Iterable[Iterable[tuple[can.Message, int]]]
    if isinstance(source, Trace):
        ahead, has_direction = source.frames, source.has_direction
        frames, positions = source.frames, source.positions
        for msg, position in zip(frames, positions):
            counts.add(msg, position)
        batches = in_batches(zip(frames, positions))
    else:
        source.counter = counts  # counted as it is read (in the reading process of a long trace)
        rest = source.batches()
        buffered: list[list[tuple[can.Message, int]]] = []  # whole batches, LOOKAHEAD_FRAMES frames or more
        for batch in rest:
            buffered.append(list(batch))
            if sum(map(len, buffered)) >= LOOKAHEAD_FRAMES:
                break
        ahead = [m for batch in buffered for m, _ in batch]
        has_direction = source.suffix in DIRECTION_FORMATS and any(not m.is_rx for m in ahead)
        batches = itertools.chain(buffered, rest)
    view = view_of(ahead, has_direction, core)
    is_received = received_by_daemon(view, core)
    unit = source.position_unit
    t0 = min((m.timestamp for m in ahead), default=0.0)
    core.start(ahead[0].timestamp if ahead else 0.0)
    cmd_key, enc_key = codec.key(core.command_message), codec.key(core.encoder_message)
    drain_check = view == "daemon" and any(not m.is_rx and not m.is_error_frame and _key(m) == cmd_key
                                           for m in ahead)
    # the recording holds the daemon's commands: a silence of every frame for the stale timeout is then a stop of
    # the whole machine, the daemon's too (see the module doc and docs/traces.md)
    commands_in_trace = any(not m.is_error_frame and _key(m) == cmd_key for m in ahead)
    del ahead
    match = CommandMatch(core, tolerance_V, t0, unit, observer.pair if observer is not None else None)
    run = ReplayRun(source, settings, core, view, match, 0, t0, kept=keep)
    tick = min(core.period_s, core.stale_s)
    timer = core.trigger == "timer"
    deadlines: list[float] = []  # recorded command times not yet reached: the timer trigger's deadlines
    passes = set(core.receive_ids)
    # how far the watchdog runs past the latest frame of any direction: with the daemon's commands in the trace
    # one tick (a live daemon running through a silence latched its stale fault with a zero command, a frame of the
    # trace at or after the fault; none: it was not running), else the stale timeout and GAP_TICKS ticks
    horizon = tick if commands_in_trace else core.stale_s + GAP_TICKS * tick
    resumed: list[float | None] = [None, 0.0]  # [the end of the latest gap (None: none yet), the time fed now]

    def waiting_after_gap() -> bool:
        """The live daemon's frame_waiting after a stop of the machine: the frames after the gap were in its socket
        when it woke, until both sensors are fresh again (for at most one stale timeout)."""
        end, now = resumed
        return end is not None and now < end + core.stale_s and (
            core.encoder_time_s is None or core.encoder_time_s < end
            or core.inputs.pressure_time_s is None or core.inputs.pressure_time_s < end)

    if commands_in_trace:
        core.frame_waiting = waiting_after_gap
    watchdog_sends = commands_in_trace and not timer  # a command in a silence is the watchdog's (sensor trigger)
    #: a received frame fed since the latest recorded command was answered with a command (its control step's, or
    #: the zero of a fault it latched): the next recorded command is that answer, not the watchdog's
    answered = [True]
    accepted, t_s, tracking, encoder_message = codec.accepted, core.t_s, core.tracking, core.encoder_message
    on_sample = observer.sample if observer is not None else None
    watch_samples = keep or on_sample is not None  # who needs to know which frames were accepted samples
    last = seen = core.start_s  # the latest received frame fed (the ticks count from it); the latest of any kind
    next_tick = last + tick

    def emit(cmd: can.Message | None, now: float, index: int | None, position: int | None, source_: str,
             grew: bool) -> None:
        if cmd is not None:
            fields = (bytes(cmd.data), now, index, position, source_, core.last_t_s if grew else None)
            again = cmd is core.retransmitted
            if again:
                core.retransmitted = None
            match.computed_fields(fields, again)
            if keep:
                run.computed.append(Computed(*fields))

    def watch_to(now: float) -> None:
        """The watchdog from ``next_tick`` up to a frame at ``now``: the runner's receive timeout wakes on_tick
        while nothing arrives, but not beyond the horizon of the latest frame: the clock jumps to this one."""
        nonlocal next_tick
        end = min(now, seen + horizon)
        while next_tick < end and not core.finished:
            emit(core.on_tick(next_tick), next_tick, None, None, "tick", False)
            next_tick += tick
        if next_tick < now:
            if now - seen > core.stale_s:  # a silence no live watchdog sat through: a gap in the recording
                run.gaps += 1
                run.gap_s += now - next_tick
                resumed[0] = now
            next_tick += math.ceil((now - next_tick) / tick) * tick

    def silence_ended(now: float) -> None:
        """A frame the daemon sent, other than a command, after a silence of every frame beyond the stale timeout
        ends a gap as a received one does: the daemon sends its status while it runs, so the machine stopped
        (after a stop, the daemon's status as it woke may be recorded before the frames that waited in its
        socket, and stamped after them).  A sent command there is the watchdog's zero (see below); a frame the
        live filters drop tells nothing of the daemon (a stray timestamp ahead must not run its watchdog)."""
        if now - seen > core.stale_s and next_tick < now and not held and not core.finished:
            watch_to(now)

    def feed(i: int, msg: can.Message, position: int, transmit: bool) -> None:
        """One received frame the live filters pass: the watchdog up to it, the timer's deadlines, the frame."""
        nonlocal last, seen, next_tick
        if core.finished:
            run.frames_after_finish += 1  # the live loop stopped here too
            return
        now = msg.timestamp
        if next_tick < now:
            watch_to(now)
        resumed[1] = now
        if now > seen:
            seen = now
        while deadlines and deadlines[0] <= now:
            d = heapq.heappop(deadlines)
            n = tracking.n
            emit(core.on_deadline(d), d, None, None, "deadline", tracking.n > n)
        n_steps = tracking.n
        if watch_samples:
            n_enc = accepted[encoder_message]
        cmd = core.on_frame(msg, now, transmit)
        grew = tracking.n > n_steps
        if cmd is not None:
            emit(cmd, now, i, position, "frame", grew)
            answered[0] = True
        if watch_samples and accepted[encoder_message] > n_enc:
            if keep:
                run.samples.append((i, len(t_s) - 1 if grew else -1, int(core.state)))
            if on_sample is not None:
                on_sample(msg, grew)
        cmd = core.on_tick(now)
        if cmd is not None:
            emit(cmd, now, None, None, "tick", False)
            answered[0] = True
        if now >= last:
            last, next_tick = now, now + tick

    # a received encoder frame waits here until it is known whether the live daemon answered it (a sent command
    # came first) or drained it from its socket with the next one (another received encoder frame came first);
    # the frames after it wait with it, so the core sees them in recorded order
    held: list[tuple[int, can.Message, int]] = []

    def release(drained: bool) -> None:
        for j, (i, msg, position) in enumerate(held):
            feed(i, msg, position, not (drained and j == 0))
        held.clear()

    on_frame = observer.frame if observer is not None else None
    daemon_view = view == "daemon"  # the frame's own direction: no call
    i, next_collection = -1, GC_EVERY_FRAMES
    for batch in batches:
        if i >= next_collection:
            gc.collect()
            next_collection = i + GC_EVERY_FRAMES
        for i, (msg, position) in enumerate(batch, i + 1):
            rx = msg.is_rx if daemon_view else is_received(msg)
            if on_frame is not None:
                on_frame(msg, rx)
            if keep:
                run.received.append(rx)
            now, key = msg.timestamp, (msg.arbitration_id, bool(msg.is_extended_id))
            if not rx:
                if key == cmd_key and not msg.is_error_frame:
                    if held:
                        release(False)
                    if watchdog_sends and not answered[0]:
                        # no received frame since the command before was answered (none came, or only frames that
                        # trigger nothing, such as the valve's status): no control step sent this one, the live runner's
                        # receive timeout woke on_tick, which did (a latched fault's zero, one a period): the watchdog
                        # runs when it ran, not on a grid, and a period after the last command at the earliest (the
                        # live daemon's own clock said so; a loaded recorder may stamp two frames closer together).
                        # The live daemon sent it, so it had not finished, whatever the recorded clock says of a run
                        # that ends on the wall clock
                        sent = core.output.time_s
                        # a microsecond beyond the period: epoch timestamps are floats 0.24 us apart, so sent + period
                        # minus sent may come out below the period and on_tick would not send
                        when = now if sent is None or now - sent >= core.period_s else sent + core.period_s + 1e-6
                        emit(core.on_tick(when), when, None, None, "tick", False)
                        next_tick = when + tick
                    answered[0] = False
                    match.recorded_frame(msg.data, i, position, now)
                    if keep:
                        run.recorded.append(i)
                    if timer:
                        heapq.heappush(deadlines, now)
                else:
                    silence_ended(now)
                if now > seen:
                    seen = now
                continue
            if core.finished and not held:
                run.frames_after_finish += 1  # the live loop stopped here too
                continue
            if key not in passes and not msg.is_error_frame:
                run.filtered += 1  # the live daemon's receive filters drop it before it reaches the process
                if now > seen:
                    seen = now
                continue
            encoder = drain_check and key == enc_key and not (msg.is_error_frame or msg.is_remote_frame or msg.is_fd)
            if encoder and held:
                release(True)
            if encoder or held:
                held.append((i, msg, position))
                continue
            feed(i, msg, position, True)
    if held:
        release(False)
    # the stream's counts: these, or the reading process's, handed back whole at the end (hil.trace.prefetch)
    counted = source.counter if isinstance(source, TraceStream) and source.counter is not None else counts
    run.tally = FrameTally(codec, counted, view, unit)
    for msg in core.shutdown(last):  # the runner's shutdown: its commands are compared, its status frames not
        if _key(msg) == cmd_key:
            emit(msg, last, None, None, "shutdown", False)
    return run
