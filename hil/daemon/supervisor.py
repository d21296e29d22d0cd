"""The daemon's checks, apart from the control path: the watchdogs and limits that latch a fault.

Each check takes what it judges as arguments and returns the fault to latch,
``(FaultCode, reason)``, or None; the core (:class:`hil.daemon.core.DaemonCore`)
latches it.  The reasons name the config key of each bound, so a person reading
`hil run`'s output knows what to change.  The checks that need a memory of the
run (the valve feedback's frames running off, the E2E rejections within their
window) keep it here.
"""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

from hil.config import DaemonSettings, LimitsConfig
from hil.daemon.lifecycle import FaultCode
from hil.units import BAR_Pa, ms_beyond

__all__ = ["COUNTER_REASONS", "Fault", "SPOOL_FEEDBACK_FRAMES", "Supervisor"]

#: a fault to latch: its code and the reason a person reads
Fault = tuple[FaultCode, str]
#: consecutive valve status frames whose spool feedback is off before a valve_feedback fault (one is a glitch)
SPOOL_FEEDBACK_FRAMES = 2
#: the counter rejections that a gap in arrivals can explain (frames lost while nothing arrived)
COUNTER_REASONS = frozenset(("counter_skip", "counter_repeat"))
#: unmodelled acceleration, in units of estimator.accel_noise_m_s2, that the disagreement bound allows for over
#: a gap of several periods (the prediction's error grows with the square of the gap)
GAP_ACCEL_SIGMAS = 3.0


class Supervisor:
    """The limits of ``limits:`` and the watchdogs of ``daemon:``, for one run."""

    def __init__(self, limits: LimitsConfig, daemon: DaemonSettings, *, lockstep: bool, period_s: float,
                 accel_noise_m_s2: float, encoder_message: str, pressure_names: str) -> None:
        self.limits, self.daemon, self.period_s = limits, daemon, period_s
        self.stale_s = daemon.lockstep_stale_timeout_s if lockstep else daemon.stale_timeout_s
        self.stale_key = "daemon.lockstep_stale_timeout_s" if lockstep else "daemon.stale_timeout_s"
        self.encoder_message, self.pressure_names = encoder_message, pressure_names
        #: real time: a counter rejection after at least this long without a frame of that message is explained
        #: by the gap (frames lost while nothing arrived: counted, not an E2E error); lock-step: never
        self.explained_gap_s = math.inf if lockstep else (daemon.e2e_max_counter_delta + 0.5) * period_s
        self.gap_rejections = 0
        self._e2e_rejects: deque[float] = deque()
        self._e2e_clock = " of simulated time" if lockstep else ""
        self._gap_accel_m_s2 = GAP_ACCEL_SIGMAS * accel_noise_m_s2
        self.spool_off_frames = 0
        #: [lowest, highest] command sent since the previous valve status frame (and the last one before), V;
        #: the core widens it with every command it sends
        self.u_window_V = [0.0, 0.0]

    # ------------------------------------------------------------ time passes
    def stale(self, now_s: float, start_s: float, encoder_time_s: float | None,
              pressure_time_s: float | None) -> Fault | None:
        """The stale watchdog at ``now_s``: a sensor silent beyond the stale timeout, or none at all within
        ``daemon.startup_timeout_s`` of ``start_s``."""
        stale_s = self.stale_s
        if encoder_time_s is not None and pressure_time_s is not None and now_s - encoder_time_s <= stale_s \
                and now_s - pressure_time_s <= stale_s:
            return None  # the common case, without building the loop below (on_tick runs after every frame)
        startup_s = self.daemon.startup_timeout_s
        for code, name, t in ((FaultCode.STALE_ENCODER, self.encoder_message, encoder_time_s),
                              (FaultCode.STALE_PRESSURE, self.pressure_names, pressure_time_s)):
            if t is None:  # none yet: the start-up bound alone (the next sensor is judged once this one spoke)
                return (code, f"no {name} frame within {startup_s:g} s of start-up") if now_s - start_s > startup_s \
                    else None
            if now_s - t > self.stale_s:
                return code, (f"no valid {name} frame arrived for {ms_beyond(now_s - t, self.stale_s)} (limit "
                              f"{self.stale_s * 1e3:g} ms, {self.stale_key})")
        return None

    # ------------------------------------------------------------- a sample
    def sensors(self, status: str | None, x_m: float, p1_Pa: float, p2_Pa: float, pressure_time_s: float | None,
                now_s: float) -> Fault | None:
        """An encoder sample: what its status flags say is wrong (``status``, None: nothing), the pressures' age,
        the soft position limits and the pressure limit."""
        lim = self.limits
        if status is not None:
            return FaultCode.SENSOR_STATUS, status
        if pressure_time_s is not None and now_s - pressure_time_s > self.stale_s:
            # none yet is no fault: a daemon that joins the bus between an instant's pressure and encoder frames
            # sees the encoder first (a demo in 40 faulted so); it does not go active without them (control),
            # and the start-up watchdog bounds the wait (stale)
            return FaultCode.STALE_PRESSURE, (f"{self.pressure_names} {ms_beyond(now_s - pressure_time_s, self.stale_s)} "
                                              f"old at an encoder sample (limit {self.stale_s * 1e3:g} ms, "
                                              f"{self.stale_key})")
        if not lim.position_min_m <= x_m <= lim.position_max_m:
            return FaultCode.POSITION_LIMIT, (f"position {x_m * 1e3:.3f} mm outside the soft limits "
                                              f"[{lim.position_min_m * 1e3:g}, {lim.position_max_m * 1e3:g}] mm")
        if p1_Pa > lim.pressure_max_Pa or p2_Pa > lim.pressure_max_Pa:
            return FaultCode.PRESSURE_LIMIT, (f"pressure p1 {p1_Pa / BAR_Pa:.2f} bar / p2 {p2_Pa / BAR_Pa:.2f} bar "
                                              f"above {lim.pressure_max_Pa / BAR_Pa:g} bar")
        return None

    def disagreement_bound_m(self, steps: int) -> float:
        """limits.estimator_disagreement_max_m, plus what an unmodelled acceleration of GAP_ACCEL_SIGMAS
        times estimator.accel_noise_m_s2 moves the cylinder over a gap of ``steps`` periods."""
        gap_s = steps * self.period_s if steps > 1 else 0.0
        return self.limits.estimator_disagreement_max_m + 0.5 * self._gap_accel_m_s2 * gap_s * gap_s

    def step(self, x_m: float, error_m: float, innovation_m: float, update_periods: int, u_law_V: float,
             slew_run: int) -> Fault | None:
        """The safety limits of an active control step: tracking error, the sample against the estimator's
        prediction over the elapsed periods, the law's command, the rate limiter engaged too long."""
        lim = self.limits
        if abs(error_m) > lim.tracking_error_max_m:
            return FaultCode.TRACKING_ERROR, (f"tracking error {error_m * 1e3:.3f} mm beyond the limit "
                                              f"{lim.tracking_error_max_m * 1e3:g} mm (limits.tracking_error_max_m)")
        bound = self.disagreement_bound_m(update_periods)
        if abs(innovation_m) > bound:
            # the sample against the estimator's prediction over the elapsed periods (an encoder jump
            # shows here; |x_hat - x| after the update is only (1 - gain) of it)
            return FaultCode.ESTIMATOR_DISAGREEMENT, (
                f"encoder sample {x_m * 1e3:.3f} mm is {innovation_m * 1e3:+.3f} mm from the estimator's prediction "
                f"over {update_periods} period(s), beyond {bound * 1e3:.4g} mm "
                f"(limits.estimator_disagreement_max_m{' and the gap' if update_periods > 1 else ''})")
        if not abs(u_law_V) <= lim.command_max_V:  # also NaN
            return FaultCode.COMMAND_LIMIT, (f"the law computed {u_law_V:.3f} V, beyond the limit "
                                             f"{lim.command_max_V:g} V (limits.command_max_V)")
        if slew_run >= lim.command_slew_fault_steps:
            return FaultCode.COMMAND_SLEW, (f"the command rate limiter ({lim.command_slew_V_per_s:g} V/s, "
                                            f"limits.command_slew_V_per_s) engaged {slew_run} steps running (limit "
                                            f"{lim.command_slew_fault_steps}, limits.command_slew_fault_steps): "
                                            "the law is fighting the plant")
        return None

    # --------------------------------------------------------------- a valve
    def valve(self, name: str, feedback_V: float, u_sent_V: float) -> Fault | None:
        """The spool must follow the command: lie within the commands sent since the previous status frame
        and the one before them (the spool moves from the older towards the newer; after a gap or a drain
        several periods' commands went out at once); off by more than the limit in SPOOL_FEEDBACK_FRAMES
        frames running: a stuck valve.  ``u_sent_V``: the last command sent, where the next window starts."""
        limit = self.limits.spool_feedback_error_max_V
        lo, hi = self.u_window_V
        off = lo - feedback_V if feedback_V < lo else feedback_V - hi if feedback_V > hi else 0.0
        self.spool_off_frames = self.spool_off_frames + 1 if off > limit else 0
        self.u_window_V[:] = (u_sent_V, u_sent_V)  # the next window starts where the spool heads
        if self.spool_off_frames >= SPOOL_FEEDBACK_FRAMES:
            return FaultCode.VALVE_FEEDBACK, (
                f"{name}: spool feedback {feedback_V:.3f} V is {off:.3f} V outside the commands since the previous "
                f"status frame ({lo:.3f} .. {hi:.3f} V) in {self.spool_off_frames} frames running, beyond "
                f"{limit:g} V (limits.spool_feedback_error_max_V)")
        return None

    # ------------------------------------------------------ a rejected frame
    def e2e_reject(self, now_s: float, reason: str, last_arrival_s: float | None,
                   summary: Callable[[], str]) -> Fault | None:
        """A sensor frame the codec rejected for ``reason`` at ``now_s`` (the run's clock: simulated time in
        lock-step), the last frame of its message having arrived at ``last_arrival_s``: a counter step the gap
        explains (more frames lost than e2e_max_counter_delta accepts, while nothing of it arrived) is counted
        apart; e2e_fault_count others within e2e_fault_window_s are a fault (``summary``: the rejections so far,
        for its reason)."""
        if reason in COUNTER_REASONS and last_arrival_s is not None and now_s - last_arrival_s >= self.explained_gap_s:
            self.gap_rejections += 1
            return None
        d = self.daemon
        window = self._e2e_rejects
        window.append(now_s)
        while window and window[0] < now_s - d.e2e_fault_window_s:
            window.popleft()
        if len(window) >= d.e2e_fault_count:
            return FaultCode.E2E_ERRORS, (f"{len(window)} sensor frames rejected within {d.e2e_fault_window_s:g} s"
                                          f"{self._e2e_clock} (limit {d.e2e_fault_count}): {summary()}")
        return None
