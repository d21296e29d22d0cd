"""The daemon's read-update-write loop on a CAN bus, with timing counted, not hidden.

Sensor trigger (default): block in ``bus.recv`` until a frame arrives; an
encoder frame runs the control step at once and its command goes out before
the next receive.  Timer trigger: the step runs on absolute deadlines
(t0 + k*period) with the newest sample.  Either way the receive timeout is the
next thing due (status frame, watchdog, deadline), so nothing sleeps blindly.

Transmit policy: a frame the bus refuses (socketcan ENOBUFS "Transmit buffer
full", a closed interface) is counted and dropped - the next period's command
supersedes it and the amplifier's command timeout is the backstop; refusals
lasting longer than the stale timeout latch a bus fault.

Operator commands (hil.daemon.operator_socket, hil.daemon.operator) arrive in a deque
filled by the control socket's thread; the loop tests it once per iteration
and applies a request between two frames.  A command that leaves the valve
disabled (estop) sends the zero command at once, not at the next sample.

Time on an ordinary machine (the host may not run this process for a few ms):
each frame's arrival is its kernel receive timestamp (``Message.timestamp``,
wall clock) carried onto the loop's monotonic clock, and that is the time the
core sees.  A frame that waited longer than ``daemon.stall_detect_s`` in the
socket means this process was not scheduled: the loop drains the socket, feeds
every queued frame to the core (the law steps on each sample), sends only the
newest sample's command and counts the stall (count, longest, histogram; beyond
``daemon.stall_timeout_s`` a ``scheduling_stall`` fault).  Before a stale watchdog may fire, the socket is
polled once more: a frame waiting there is a late daemon, not a silent sensor.
docs/reliability.md says how each kind of gap is told apart.

Memory: nothing grows per frame (latency and jitter in preallocated histograms,
the core's metrics streaming); the summary's ``rss_kB`` shows it.
"""
from __future__ import annotations

import errno
import hashlib
import logging
import math
import resource
import signal
import time
from collections import Counter, deque

import can

from hil.transport.malformed import MalformedFrame, log_malformed
from hil.daemon.operator_socket import ControlServer, Request
from hil.metrics import DurationHistogram
from hil.daemon.core import WATCHED, DaemonCore
from hil.daemon.lifecycle import FaultCode, State
from hil.daemon.operator import Operator
from hil.realtime import restore_scheduler
from hil.trace.recorder import TraceRecorder
from hil.units import ms_beyond

__all__ = ["DRAIN_MAX", "LINK_GONE", "MAX_FRAME_AGE_S", "BusRunner", "LoopTiming", "rss_kB", "WallToMonotonic"]

log = logging.getLogger(__name__)

#: errno values that mean the interface itself is gone (down, removed), not a full queue
LINK_GONE = {errno.ENETDOWN, errno.ENODEV, errno.ENXIO}
#: a receive timestamp older than this, or in the future, is not trusted (an interface without one): the frame
#: counts as arrived when it was read
MAX_FRAME_AGE_S = 10.0
#: frames fed to the core in one drain at most, before the loop looks at its clock again
DRAIN_MAX = 1000


class WallToMonotonic:
    """Kernel receive timestamps (wall clock, ``Message.timestamp``) onto the loop's monotonic clock.

    The offset wall - monotonic is measured from a pair of wall-clock reads around one monotonic read, the
    narrowest of a few (a preemption between the reads would shift every arrival by its length), and
    measured again every ``refresh_s`` (an NTP slew moves the wall clock up to 0.5 ms/s).  A frame then
    costs one subtraction, not a clock read.
    """

    __slots__ = ("offset_s", "next_refresh_s", "refresh_s")

    def __init__(self, refresh_s: float = 1.0) -> None:
        self.refresh_s = refresh_s
        self.offset_s = 0.0
        self.refresh(time.perf_counter())

    def refresh(self, now_s: float) -> None:
        wall, clock = time.time, time.perf_counter
        width = math.inf
        for _ in range(5):
            w1 = wall()
            m = clock()
            w2 = wall()
            if w2 - w1 < width:
                width, self.offset_s = w2 - w1, 0.5 * (w1 + w2) - m
        self.next_refresh_s = now_s + self.refresh_s

    def arrival_s(self, msg: can.Message, now_s: float) -> float:
        """When ``msg`` reached the host, on the monotonic clock; ``now_s`` where its timestamp is not
        trusted (older than MAX_FRAME_AGE_S or in the future: an interface without kernel timestamps)."""
        arrival = msg.timestamp - self.offset_s
        return arrival if 0.0 <= now_s - arrival < MAX_FRAME_AGE_S else now_s


def rss_kB() -> int:
    """Resident set size of this process in kB (VmRSS; the peak from getrusage where /proc is missing)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def _link_gone(exc: BaseException) -> bool:
    code = getattr(exc, "error_code", None) or getattr(exc, "errno", None)
    cause = exc.__cause__
    return code in LINK_GONE or (isinstance(cause, OSError) and cause.errno in LINK_GONE)


class LoopTiming(DurationHistogram):
    """Timer trigger: how late each control step started after its absolute deadline (period jitter).

    A :class:`~hil.metrics.DurationHistogram` of 1 us bins up to ``max_us``.
    """

    __slots__ = ("period_s",)

    def __init__(self, period_s: float, max_us: int = 20_000) -> None:
        super().__init__(max_us)
        self.period_s = period_s

    def summary(self, deadline_misses: int) -> dict:
        """Jitter percentiles and the deadline-miss ratio (periods that passed without a control step)."""
        deadlines = self.n + deadline_misses
        return {
            "period_us": round(self.period_s * 1e6, 3),
            "wakeups": self.n,
            "jitter_us": {k: v for k, v in super().summary().items() if k != "n"},
            "deadlines": deadlines,
            "deadline_misses": deadline_misses,
            "deadline_miss_pct": 100.0 * deadline_misses / deadlines if deadlines else float("nan"),
        }


class BusRunner:
    """Runs a DaemonCore against an open bus until it finishes or a signal stops it."""

    def __init__(self, core: DaemonCore, bus: can.BusABC, *, recorder: TraceRecorder | None = None,
                 realtime: dict[str, object] | None = None, control: ControlServer | None = None) -> None:
        self.core, self.bus, self.recorder = core, bus, recorder
        self.trigger = trigger = core.trigger
        self.sent: Counter[str] = Counter()
        self.tx_errors = 0
        self.rx_errors = 0
        self.rx_malformed = 0  # received units that were no CAN frame (hil.transport.malformed.MalformedFrame)
        #: receive -> command sent, 0.1 us bins (constant memory: a rig daemon runs for hours)
        self.latency = DurationHistogram(max_us=20_000, resolution_us=0.1)
        self.commands = hashlib.sha256()  # of every ValveCommand payload sent: equal runs, equal digests
        self.loop_timing = LoopTiming(core.period_s) if trigger == "timer" else None
        self.realtime = realtime or {}  # what hil.realtime granted, for the summary
        self._stop_signal: int | None = None
        self._tx_failing_since: float | None = None
        self.listen_only = core.cfg.daemon.listen_only
        self.suppressed = 0  # frames not sent because of listen-only
        self.control = control
        self.operator = Operator(core, self.bus_counts)
        #: how long the oldest queued frame had waited when this process got the CPU back, once per stall
        self.stalls = DurationHistogram(max_us=1_000_000, resolution_us=10.0)
        # lock-step: the emulator waits for each command, so frames never queue beyond one instant and a slow
        # daemon is no stall (the lock-step stale timeout is the bound); every frame is stepped and commanded
        d = core.cfg.daemon
        self._stall_detect_s = math.inf if core.cfg.lockstep else d.stall_detect_s
        self._stall_timeout_s = d.lockstep_stale_timeout_s if core.cfg.lockstep else d.stall_timeout_s
        self._held: can.Message | None = None  # a frame already read, handled by the next iteration
        self.clocks = WallToMonotonic()  # kernel receive timestamps onto the loop's clock

    def _on_signal(self, signum: int, _frame: object) -> None:
        self._stop_signal = signum

    def run(self) -> int:
        """The loop; returns 0 on a clean finish or stop, 1 when it ended in a latched fault (not reset)."""
        core = self.core
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        clock = time.perf_counter
        period = core.period_s
        status_period = core.cfg.daemon.status_period_s
        start = clock()
        core.start(start)
        next_status = next_show = start
        next_deadline = start + period
        cpu0 = time.process_time()
        requests = self.control.requests if self.control is not None else deque()  # stays empty without a socket
        # the per-frame calls, bound once (the loop runs a few thousand times a second)
        recv, on_frame, on_tick, next_tick_s, send = self.bus.recv, core.on_frame, core.on_tick, core.next_tick_s, self._send
        recorder = self.recorder
        clocks = self.clocks
        clocks.refresh(start)
        arrival_s = clocks.arrival_s
        core.frame_waiting = self._frame_waiting
        stall_detect = self._stall_detect_s
        timer = self.trigger == "timer"
        self.rss_start_kB = rss_kB()
        try:
            while self._stop_signal is None and not core.finished:
                now = clock()
                due = next_tick_s(now)
                if next_status < due:
                    due = next_status
                if timer and next_deadline < due:
                    due = next_deadline
                if self._held is not None:
                    msg, self._held = self._held, None
                else:
                    try:
                        msg = recv(timeout=due - now if due > now else 0.0)
                    except MalformedFrame as exc:  # garbage on an IP transport: counted and dropped, the bus works
                        self._malformed(exc)
                        msg = None
                    except (can.CanError, OSError, ValueError) as exc:
                        self._bus_failure(clock(), f"receive failed: {exc}")
                        time.sleep(period)
                        msg = None
                if msg is not None:
                    t_rx = clock()
                    arrival = arrival_s(msg, t_rx)
                    if t_rx - arrival > stall_detect:  # it waited in the socket: this process was not scheduled
                        cmd = self._drain(msg, t_rx, arrival)
                    else:
                        if recorder is not None:
                            recorder.rx(msg)
                        cmd = on_frame(msg, arrival)
                    if cmd is not None:
                        send(cmd, t_rx)
                now = clock()
                if timer and now >= next_deadline:
                    self.loop_timing.record(now - next_deadline)
                    late_periods = int((now - next_deadline) / period)
                    next_deadline += (late_periods + 1) * period
                    cmd = core.on_deadline(now, late_periods)
                    if cmd is not None:
                        send(cmd, now)
                cmd = on_tick(now)
                if cmd is not None:
                    send(cmd, now)
                if requests:
                    request = requests.popleft()
                    if request.take():  # else its client stopped waiting: dropped, never applied
                        self._serve(request, now)
                if now >= clocks.next_refresh_s:
                    clocks.refresh(now)
                if now >= next_status:
                    self._send(core.status_message(), None)
                    next_status += status_period * (1 + int((now - next_status) / status_period))
                if self.listen_only and now >= next_show:
                    next_show = now + 1.0
                    log.info("listen-only: %s", core.sensor_line())
        finally:
            self.wall_s = clock() - start
            self.cpu_s = time.process_time() - cpu0
            self.rss_end_kB = rss_kB()
            restore_scheduler()
            ended_in_fault = core.state is State.FAULT
            self._shutdown()
            for s, handler in previous.items():
                signal.signal(s, handler)
        if self._stop_signal is not None:
            log.info("stopped by %s", signal.Signals(self._stop_signal).name)
        return 1 if ended_in_fault else 0

    def _frame_waiting(self) -> bool:
        """Asked by the core before a stale watchdog fires: a frame already waiting in the socket (kept for
        the next iteration) means this process was late, not that the sensor fell silent."""
        self._held = self._poll()
        return self._held is not None

    def _poll(self) -> can.Message | None:
        """A frame already waiting in the socket, or None (never blocks; a receive error is left to the loop)."""
        try:
            return self.bus.recv(timeout=0.0)
        except MalformedFrame as exc:
            self._malformed(exc)
        except (can.CanError, OSError, ValueError):
            pass
        return None

    def _drain(self, first: can.Message, t_rx: float, arrival_s: float) -> can.Message | None:
        """This process was not scheduled since ``arrival_s`` (the first frame waited until ``t_rx``): the
        stall counted (and latched as a fault beyond ``daemon.stall_timeout_s``), then every queued frame to
        the core, in order and with its arrival time, the law stepping on each sample; only the newest
        sample's command is returned to be sent, the older ones are superseded (counted by the core)."""
        core, clock, recorder, clocks = self.core, time.perf_counter, self.recorder, self.clocks
        age_s = t_rx - arrival_s
        self.stalls.record(age_s)
        if age_s > self._stall_timeout_s and core.state in WATCHED:
            core.fault(t_rx, FaultCode.SCHEDULING_STALL,
                       f"daemon not scheduled for {ms_beyond(age_s, self._stall_timeout_s)} (limit "
                       f"{self._stall_timeout_s * 1e3:g} ms, daemon.stall_timeout_s): the sensor frames waited in "
                       f"its socket while the valve held its last command")
        stepped_before = core.superseded_commands
        msg: can.Message | None = first
        arrival = arrival_s
        for _ in range(DRAIN_MAX):  # the rest, if any, waits for the next iteration, in order
            if recorder is not None:
                recorder.rx(msg)
            core.on_frame(msg, arrival, False)
            msg = self._poll()
            if msg is None:
                break
            arrival = clocks.arrival_s(msg, clock())
        else:
            if msg is not None:
                self._held = msg
        if core.superseded_commands > stepped_before:
            return core.command_now(core.encoder_time_s)
        return None

    def _serve(self, request: Request, now: float) -> None:
        """Apply one operator command; a valve it disabled gets its zero command now."""
        reply = self.operator.apply(request.command, now, request.arguments)
        core = self.core
        if core.output.enabled and not core.lifecycle.commanding:
            self._send(core.command_frame(0.0, now), None)
        request.answer(reply)

    def _send(self, msg: can.Message | None, t_rx: float | None) -> None:
        if msg is None:  # a status frame where the signal map has none
            return
        if self.listen_only:  # first power-up on a rig: decode and check, never transmit
            self.suppressed += 1
            return
        try:
            self.bus.send(msg)
            t_sent = time.perf_counter()  # "handed to the bus": before any bookkeeping
        except (can.CanError, OSError, ValueError) as exc:
            self.tx_errors += 1
            now = time.perf_counter()
            if _link_gone(exc):
                self._fault_bus(now, f"transmit failed, the interface is gone: {exc}")
            elif self._tx_failing_since is None:
                self._tx_failing_since = now
                log.warning("transmit refused (%s); frame dropped, counted", exc)
            elif now - self._tx_failing_since > self.core.stale_s:
                self._fault_bus(now, f"transmit refused for {(now - self._tx_failing_since) * 1e3:.1f} ms: {exc}")
            return
        self._tx_failing_since = None
        if self.recorder is not None:
            self.recorder.tx(msg)
        name = self.core.codec.name_of(msg.arbitration_id, msg.is_extended_id)
        self.sent[name] += 1
        if name == self.core.command_message:
            if msg is self.core.retransmitted:  # a lock-step answer sent again: the same command, hashed once
                self.core.retransmitted = None
            else:
                self.commands.update(msg.data)
            if t_rx is not None:
                dt = t_sent - t_rx
                self.latency.record(dt)
                if dt > self.core.period_s:
                    self.core.note_late_command()

    def _malformed(self, exc: MalformedFrame) -> None:
        self.rx_malformed += 1
        log_malformed(log, self.rx_malformed, exc)

    def _bus_failure(self, now: float, reason: str) -> None:
        self.rx_errors += 1
        self._fault_bus(now, reason)

    def _fault_bus(self, now: float, reason: str) -> None:
        if self.core.state in WATCHED:
            self.core.fault(now, FaultCode.BUS_ERROR, reason)

    def _shutdown(self) -> None:
        """Zero and disable the valve, say so in the status frame, then close the bus."""
        for msg in self.core.shutdown(time.perf_counter()):
            self._send(msg, None)
        try:
            self.bus.shutdown()
        except (can.CanError, OSError) as exc:
            log.warning("closing the bus: %s", exc)
        if self.recorder is not None:
            self.recorder.close()

    def bus_counts(self) -> dict[str, int | dict[str, int]]:
        """What this loop counted on the bus so far: frames sent by message, suppressed (listen-only), errors."""
        return {"sent": dict(self.sent), "suppressed": self.suppressed, "tx_errors": self.tx_errors,
                "rx_errors": self.rx_errors}

    def stalls_summary(self) -> dict:
        """Count, longest and percentiles (ms) of the stalls, with the bounds that classify them."""
        h = self.stalls
        return {"count": h.n, "longest_ms": round(h.max_us * 1e-3, 3) if h.n else None,
                "p50_ms": round(h.percentile_us(50) * 1e-3, 3) if h.n else None,
                "p99_ms": round(h.percentile_us(99) * 1e-3, 3) if h.n else None,
                "total_ms": round(h.sum_us * 1e-3, 3),
                "detect_ms": self._stall_detect_s * 1e3 if math.isfinite(self._stall_detect_s) else None,
                "timeout_ms": self._stall_timeout_s * 1e3}

    def summary(self) -> dict:
        """The run's figures: tracking, latency, timing and frame counts."""
        core = self.core
        out = core.summary()
        out.update({
            "latency_us": self.latency.summary(),
            # times this process was not scheduled while sensor frames waited in its socket (ride-through)
            "stalls": self.stalls_summary(),
            # timer trigger: period jitter (wake-up minus absolute deadline) and deadline-miss ratio
            "loop": self.loop_timing.summary(core.deadline_misses) if self.loop_timing is not None else None,
            "frames": {
                "sent": dict(self.sent),
                "received": dict(core.codec.accepted),
                "rejected": core.codec.rejected_counts()
                | ({"unknown/malformed": self.rx_malformed} if self.rx_malformed else {}),
            },
            "tx_errors": self.tx_errors,
            "rx_errors": self.rx_errors,
            "wall_s": self.wall_s,
            "cpu_pct": 100.0 * self.cpu_s / self.wall_s if self.wall_s > 0 else float("nan"),
            # memory: at the start of the loop and at its end (a long run must not grow)
            "rss_kB": {"start": self.rss_start_kB, "end": self.rss_end_kB,
                       "growth": self.rss_end_kB - self.rss_start_kB},
            "realtime": self.realtime,
            "trigger": self.trigger,
            "commands_sha256": self.commands.hexdigest(),
            "listen_only": self.listen_only,
            "suppressed": self.suppressed,
        })
        return out
