"""The emulator's two loops over one period of the plant and one bus link.

* :class:`RealtimeLoop` - absolute 1 ms deadlines on ``time.perf_counter_ns``; waiting for commands in
  ``bus.recv(timeout=remaining)`` is the sleep.
* :class:`LockstepLoop` - one period per matching ValveCommand; all emulated time is simulated time
  (steps * period), so runs are reproducible.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass


from plant_emulator.link import BusLink, Clock
from plant_emulator.physics.core import PlantCore
from hil.errors import StartupTimeout

__all__ = ["LockstepLoop", "RealtimeLoop", "RunStats"]

log = logging.getLogger(__name__)


@dataclass
class RunStats:
    """What a loop counts besides frames."""

    stale_commands: int = 0
    resends: int = 0
    late_periods: int = 0
    max_lateness_ns: int = 0
    stalls: int = 0  # wake-ups a period or more late (real time), each caught up


class RealtimeLoop:
    """Absolute deadlines every ``encoder_period_s`` on the monotonic clock.

    At each deadline the period that just ended is integrated with the
    commands that arrived in it, then the new instant is published
    (CylinderPressures, EncoderPosition, ValveStatus when due).  Between
    deadlines ``bus.recv(timeout=remaining)`` waits for commands; that is the
    only sleep.  If the loop wakes more than a period late (its host did not
    run it: a stall), every missed period is integrated (a real plant does not
    stop), the frames of the instants it passed are built but not sent (their
    alive counters advance, as for frames lost on the wire: the daemon sees a
    counter step of the periods skipped, what a rig shows after lost frames),
    only the newest instant is published, and the unpublished instants count
    as late_periods.
    """

    def __init__(self, core: PlantCore, link: BusLink, stop: threading.Event, *,
                 duration_s: float | None = None, clock: Clock = time.perf_counter_ns) -> None:
        self.core, self.link, self.stop, self.clock = core, link, stop, clock
        self.duration_s = duration_s
        self.stats = RunStats()
        timing = core.cfg.emulator
        self._pressure_every = timing.pressure_every
        self._status_every = timing.status_every
        self.t0_ns: int | None = None

    def _publish(self) -> None:
        core, link = self.core, self.link
        k = core.steps
        x, p1, p2 = core.sample()
        if k % self._pressure_every == 0:
            link.send_pressures(p1, p2)
        link.send_encoder(x)
        if k % self._status_every == 0:
            link.send_status(core.valve)

    def run(self) -> RunStats:
        core, link, stop, clock, stats = self.core, self.link, self.stop, self.clock, self.stats
        period_ns = round(core.period_s * 1e9)
        duration_ns = None if self.duration_s is None else round(self.duration_s * 1e9)
        t0 = self.t0_ns = clock()
        self._publish()
        deadline = t0 + period_ns
        while not stop.is_set():
            now = clock()
            if now < deadline:
                rx = link.receive((deadline - now) * 1e-9)
                if rx is not None and rx.name == link.command_message:
                    enable, u = link.command_of(rx)
                    core.apply_command((rx.t_ns - t0) * 1e-9, enable, u)
                continue
            late = now - deadline
            behind = late // period_ns           # further deadlines that passed meanwhile
            if behind:
                link.publishing = False
                try:
                    for _ in range(behind):
                        core.advance()
                        self._publish()
                finally:
                    link.publishing = True
                stats.late_periods += behind
                stats.stalls += 1
                log.debug("%d period(s) late at t = %.3f s", behind, core.t_s)
            core.advance()
            if late > stats.max_lateness_ns:
                stats.max_lateness_ns = late
            self._publish()
            deadline = t0 + (core.steps + 1) * period_ns
            if duration_ns is not None and now - t0 >= duration_ns:
                break
        return stats


class LockstepLoop:
    """One period per matching ValveCommand; emulated time is simulated time.

    1. Wait (wall time, up to ``startup_wait_s``) for a ControllerStatus frame,
       then publish instant 0.  A signal map without a status message has no
       frame to wait for: instant 0 is published at once and sent again, byte
       for byte, every ANNOUNCE_EVERY_S until the first matching command
       (up to ``startup_wait_s``); a daemon started later answers the copy it
       receives first, the same frames whenever it comes (a lock-step daemon
       takes a copy it has as the same instant), so the run is the same.
    2. A ValveCommand whose EncoderCounterEcho is the counter of the last
       EncoderPosition sent is applied at the current instant (Enable 1:
       command, 0: disable), the plant advances exactly one period, and the new
       instant is published: ValveStatus when due (every status_period of
       simulated time), CylinderPressures (when due), EncoderPosition.  An
       echo of the counter the frame carried on the wire matches too: a
       fault that changed it (counter_repeat, counter_skip) leaves the
       daemon to answer what it received (latched, with zero and disabled).
       Any other echo is a stale command: ignored and counted.  Where the signal
       map has no echo, every command matches (the daemon sends one per
       encoder frame; a stale one cannot be told apart).
    3. No matching command within ``lockstep_resend_s`` of wall time: the
       instant's CylinderPressures (when it had them) and EncoderPosition
       frames are sent again byte for byte (the same alive counters) and
       counted as a resend.  A daemon that lost a frame gets it now, as if
       late: simulated time stands still, nothing else changes (the commands
       are those of a run without the loss); one whose command was lost sees
       a repeat of the frame it answered and answers it again.  A frame fault
       acts on the frames sent again as on any (a drop of n frames costs n
       resends).
    """

    #: longest single wait in recv, so that a stop request is seen promptly
    WAIT_SLICE_S = 0.05
    #: wall time between two copies of instant 0 while no controller answered (a map without a status message)
    ANNOUNCE_EVERY_S = 0.1

    def __init__(self, core: PlantCore, link: BusLink, stop: threading.Event, *,
                 duration_s: float | None = None, clock: Clock = time.perf_counter_ns) -> None:
        self.core, self.link, self.stop, self.clock = core, link, stop, clock
        timing = core.cfg.emulator
        self.target_steps = None if duration_s is None else max(0, math.ceil(duration_s / core.period_s - 1e-9))
        self.stats = RunStats()
        self._pressure_every = timing.pressure_every
        self._status_every = timing.status_every
        self._resend_ns = round(timing.lockstep_resend_s * 1e9)
        self._startup_ns = round(timing.startup_wait_s * 1e9)
        self.controller_seen = False

    def _wait_for_controller(self) -> bool:
        """True once a ControllerStatus arrived; False when stopped; StartupTimeout after startup_wait_s."""
        clock, link = self.clock, self.link
        give_up = clock() + self._startup_ns
        log.info("lock-step: waiting up to %g s for a %s frame", self.core.cfg.emulator.startup_wait_s,
                 link.status_message)
        while not self.stop.is_set():
            left = give_up - clock()
            if left <= 0:
                raise self._startup_timeout(f"{link.status_message} frame")
            rx = link.receive(min(left * 1e-9, self.WAIT_SLICE_S))
            if rx is not None and rx.name == link.status_message:
                self.controller_seen = True
                log.info("lock-step: controller seen, publishing instant 0")
                return True
        return False

    def _publish(self) -> None:
        core, link = self.core, self.link
        k = core.steps
        x, p1, p2 = core.sample()
        if k % self._status_every == 0:
            link.send_status(core.valve)
        if k % self._pressure_every == 0:
            link.send_pressures(p1, p2)
        link.send_encoder(x)

    def _republish(self) -> None:
        link = self.link
        if self.core.steps % self._pressure_every == 0:
            for name in link.pressure_frames_apart:
                link.resend(name)
        link.resend(link.encoder_message)

    def _startup_timeout(self, what: str) -> StartupTimeout:
        return StartupTimeout(f"lock-step: no {what} from a controller within {self.core.cfg.emulator.startup_wait_s:g}"
                              f" s (emulator.startup_wait_s); is `hil run` running on the same bus?")

    def run(self) -> RunStats:
        core, link, stop, clock, stats = self.core, self.link, self.stop, self.clock, self.stats
        announcing = link.status_message is None  # no status frame to wait for: instant 0 until answered
        if self.target_steps == 0 or not (announcing or self._wait_for_controller()):
            return stats
        if announcing:
            log.info("lock-step: the signal map has no controller status message: publishing instant 0 every "
                     "%g s until a %s answers it", self.ANNOUNCE_EVERY_S, link.command_message)
        self._publish()
        last_pub = give_up = clock()
        give_up += self._startup_ns
        announce_ns = round(self.ANNOUNCE_EVERY_S * 1e9)
        while not stop.is_set() and (self.target_steps is None or core.steps < self.target_steps):
            now = clock()
            if announcing:
                if now >= give_up:
                    raise self._startup_timeout(f"{link.command_message} answering instant 0")
                resend_at = last_pub + announce_ns
                if now >= resend_at:
                    self._republish()
                    last_pub = clock()
                    continue
            else:
                resend_at = last_pub + self._resend_ns
            if now >= resend_at:
                stats.resends += 1
                log.warning("lock-step: no matching %s for %g s, sending instant %d again",
                            link.command_message, self._resend_ns * 1e-9, core.steps)
                self._republish()
                last_pub = clock()
                continue
            rx = link.receive(min((resend_at - now) * 1e-9, self.WAIT_SLICE_S))
            if rx is None or rx.name != link.command_message:
                continue
            enable, u = link.command_of(rx)
            echo = link.echo(rx.signals)
            if echo is not None and echo != link.encoder_counter and echo != link.wire_counter():
                stats.stale_commands += 1
                if not enable:  # a disable is honoured whatever instant it answers (safe state first)
                    core.apply_command(core.t_s, False, 0.0)
                continue
            if announcing:
                announcing = False
                self.controller_seen = True
                log.info("lock-step: instant 0 answered, the run goes on")
            core.apply_command(core.t_s, enable, u)
            core.advance()
            self._publish()
            last_pub = clock()
        return stats
