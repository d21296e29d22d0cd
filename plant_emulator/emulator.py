"""The plant emulator on the bus: the VCCS, its valve amplifier and its sensors, as CAN nodes.

:class:`Emulator` builds the layers from an :class:`~plant_emulator.config.EmulatorConfig` - the physics
(:class:`~plant_emulator.physics.core.PlantCore`), the frames (:class:`~plant_emulator.link.BusLink`),
one of the two loops (:mod:`plant_emulator.loops`) - runs one mode and writes the summary; with a fault
scenario, a :class:`~plant_emulator.faults.injector.FaultInjector` hooked into the physics (sensors, plant)
and the link (frames) while its faults are active.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Any

import can

from hil.transport.bus import BusError, open_bus
from hil.codec import Codec
from hil.config import Disturbance
from hil.realtime import restore_scheduler
from plant_emulator.config import EmulatorConfig, check_signal_map
from plant_emulator.faults import FaultInjector, Scenario
from plant_emulator.link import BusLink
from plant_emulator.loops import LockstepLoop, RealtimeLoop, RunStats
from plant_emulator.physics.core import PlantCore

__all__ = ["Emulator"]

log = logging.getLogger(__name__)


# ---------------------------------------------------------------------- physics


# ---------------------------------------------------------------------- latency


# -------------------------------------------------------------------------- bus


# ------------------------------------------------------------------------ loops


# --------------------------------------------------------------------- emulator

class Emulator:
    """The emulator process's work: physics, bus and one loop, and the summary of the run.

    ``bus``: an open ``can.BusABC`` to use (then the caller shuts it down); by
    default the bus is opened from ``cfg.bus`` with receive filters for
    exactly ValveCommand and ControllerStatus, and shut down at the end.
    ``recorder``: a :class:`hil.trace.recorder.TraceRecorder` that gets every
    frame sent and received (the caller closes it after :meth:`run`).
    ``faults``: a scenario to inject (:mod:`plant_emulator.faults`); its
    injections and the controller's answer go into the summary's ``faults``.
    """

    def __init__(self, cfg: EmulatorConfig, *, disturbance: Disturbance | None = None,
                 bus: can.BusABC | None = None, codec: Codec | None = None,
                 stop: threading.Event | None = None, recorder: Any = None, faults: Scenario | None = None) -> None:
        self.cfg = cfg
        self.mode = "lockstep" if cfg.lockstep else "realtime"
        self.stop = stop or threading.Event()
        self.codec = codec or cfg.make_codec()
        check_signal_map(cfg, self.codec)
        self.core = PlantCore(cfg, disturbance)
        self.injector = None if faults is None else FaultInjector(
            faults, codec=self.codec, signals=cfg.signals, period_s=self.core.period_s, seed=cfg.seed,
            full_scale_Pa=cfg.sensors.pressure_full_scale_Pa)
        self._own_bus = bus is None
        self.bus = open_bus(cfg.bus, BusLink.receive_filters(self.codec, cfg.signals)) if bus is None else bus
        self.link = BusLink(self.codec, self.bus, cfg.signals, stop=self.stop, recorder=recorder,
                            lockstep=cfg.lockstep)
        if self.injector is not None:
            self.injector.attach(self.core, self.link)
        self.loop: RealtimeLoop | LockstepLoop | None = None
        self.summary: dict[str, Any] | None = None
        self.realtime: dict[str, object] = {}  # what hil.realtime granted (the CLI applies it), for the summary

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """Run until stopped (``stop.set()``) or ``duration_s`` (simulated in lock-step, wall in real time).

        Returns the summary; raises StartupTimeout (lock-step, no controller) or
        BusError.  The valve is zeroed and the bus shut down in every case.
        """
        loop_cls = LockstepLoop if self.cfg.lockstep else RealtimeLoop
        self.loop = loop = loop_cls(self.core, self.link, self.stop, duration_s=duration_s)
        log.info("%s emulator on %s, period %g s%s", self.mode, self.cfg.bus, self.core.period_s,
                 f", for {duration_s:g} s" if duration_s is not None else "")
        wall0, cpu0 = time.perf_counter(), time.process_time()
        drained = 0
        try:
            loop.run()
            drained = self.link.drain()
        finally:
            restore_scheduler()
            wall_s, cpu_s = time.perf_counter() - wall0, time.process_time() - cpu0
            final = self.core.final_state()
            self._shutdown()
            self.summary = self._summary(wall_s, cpu_s, final, drained)
        log.info("stopped after %d steps (%.3f s simulated, %.3f s wall, %.1f %% CPU)",
                 self.core.steps, self.core.t_s, wall_s, self.summary["cpu_pct"])
        return self.summary

    def _shutdown(self) -> None:
        self.core.zero_valve()
        try:
            if self.link.sent[self.link.encoder_message]:
                self.link.send_status(self.core.valve)   # tell the controller the amplifier is off
        except BusError as exc:
            log.debug("final ValveStatus not sent: %s", exc)
        if self._own_bus:
            try:
                self.bus.shutdown()
            except Exception as exc:  # noqa: BLE001 - shutting down, nothing left to do about it
                log.debug("bus shutdown: %s", exc)

    def _last_valve_timeout(self) -> dict[str, float] | None:
        """When the amplifier's watchdog last struck (emulator time) and how old the last valid command was."""
        if self.core.last_valve_timeout is None:
            return None
        at_s, age_s = self.core.last_valve_timeout
        return {"t_s": round(at_s, 6), "after_command_ms": round(age_s * 1e3, 3)}

    def _summary(self, wall_s: float, cpu_s: float, final_state: dict[str, float], drained: int) -> dict[str, Any]:
        stats = self.loop.stats if self.loop is not None else RunStats()
        return {
            "role": "emulator",
            "mode": self.mode,
            "steps": self.core.steps,
            "sim_time_s": round(self.core.t_s, 9),
            "wall_s": round(wall_s, 6),
            "cpu_s": round(cpu_s, 6),
            "cpu_pct": round(100.0 * cpu_s / wall_s, 2) if wall_s > 0 else 0.0,
            "frames": self.link.frame_counts(),
            "frames_read_at_stop": drained,  # queued when the loop stopped (BusLink.drain), in frames' counts
            "stale_commands": stats.stale_commands,
            "resends": stats.resends,
            "command_retransmissions": self.link.command_retransmissions,
            "late_periods": stats.late_periods,
            "stalls": {"count": stats.stalls, "longest_ms": round(stats.max_lateness_ns * 1e-6, 3) if stats.stalls else None},
            "max_lateness_us": round(stats.max_lateness_ns / 1000.0, 1),
            "valve_timeouts": self.core.valve_timeouts,
            "last_valve_timeout": self._last_valve_timeout(),
            "e2e_latency_us": self.link.latency.summary(),
            "final_state": final_state,
            "realtime": self.realtime,
            "faults": self.injector.summary() if self.injector is not None else None,
        }
