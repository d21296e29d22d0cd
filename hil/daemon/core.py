"""The daemon's core: frame -> decoded sample -> estimate -> control law -> command frame.

No bus and no clock inside: the caller passes each received frame with its
arrival time (monotonic seconds) and sends what comes back.  The same object
runs live (`hil run`), in lock-step and in replay (frames from a file); only
the source of frames changes.

Time base of the reference: the count of encoder sample periods since
activation, advanced by the alive counter's step (a lost frame still advances
time), so a lock-step run is deterministic and a real-time run follows the
emulator's sample clock.
"""
from __future__ import annotations

import logging
from collections import deque

import can

from hil.codec import Codec
from hil.config import DaemonConfig
from hil.controllers.base import Controller
from hil.daemon.estimator import VelocityEstimator
from hil.daemon.lifecycle import FaultCode, Lifecycle, State
from hil.metrics import STEADY_FROM_S, StepStats
from hil.trajectory import Reference

log = logging.getLogger("hil.core")

ENCODER, PRESSURES, VALVE_STATUS = "EncoderPosition", "CylinderPressures", "ValveStatus"
COMMAND, STATUS = "ValveCommand", "ControllerStatus"
BAR_Pa = 1e5
COUNTER_MODULUS = 16
#: consecutive ValveStatus frames whose spool feedback is off before a valve_feedback fault (one is a glitch)
SPOOL_FEEDBACK_FRAMES = 2


class DaemonCore:
    """Lifecycle, watchdogs, estimator and control law wired between decoded frames and commands."""

    def __init__(self, cfg: DaemonConfig, codec: Codec, controller: Controller, *,
                 duration_s: float | None = None, start_s: float = 0.0, step_on_encoder: bool = True,
                 keep_steps: bool = False) -> None:
        self.cfg, self.codec, self.controller = cfg, codec, controller
        self.period_s = cfg.controller.period_s
        self.duration_s = duration_s
        self.step_on_encoder = step_on_encoder
        d = cfg.daemon
        self.stale_s = d.lockstep_stale_timeout_s if cfg.lockstep else d.stale_timeout_s
        geo = cfg.controller.geometry
        self._a1, self._a2 = geo.area_cap_m2, geo.area_rod_m2
        th = cfg.controller.adaptation.theta_initial
        self.estimator = VelocityEstimator(period_s=self.period_s, theta1=th[0], theta2=th[1],
                                           accel_noise_m_s2=cfg.estimator.accel_noise_m_s2,
                                           position_noise_m=cfg.estimator.position_noise_m)
        self.lifecycle = Lifecycle()
        self.sensor_ids = {codec.frame_id(ENCODER), codec.frame_id(PRESSURES)}
        self.receive_ids = [(codec.frame_id(n), codec.message(n).is_extended_frame)
                            for n in (ENCODER, PRESSURES, VALVE_STATUS)]
        self.start_s = start_s
        self.finished = False
        self.overruns = 0
        self.missed_samples = 0
        self.spool_feedback_V = 0.0
        self._spool_off_frames = 0
        self._u_sent_V = self._u_sent_before_V = 0.0  # the last two commands, what the spool may show
        self._reset_inputs()
        self._e2e_rejects: deque[float] = deque()
        #: the state the run ended in, before the shutdown finalised it (the runner sets it)
        self.state_at_stop: State | None = None
        # tracking figures of the active phase, streaming (constant memory, however long the run)
        self._transient, self._steady = StepStats(), StepStats()
        self.last_t_s = 0.0
        # every control step of the active phase, only when asked (hil replay and its reports; a live
        # daemon must not grow without bound)
        self.keep_steps = keep_steps
        self.t_s: list[float] = []
        self.x_m: list[float] = []
        self.xd_m: list[float] = []
        self.u_V: list[float] = []

    def _reset_inputs(self) -> None:
        self.p1_Pa = self.p2_Pa = 0.0
        self.pressure_time_s: float | None = None
        self.encoder_time_s: float | None = None
        self.last_counter: int | None = None
        self.fresh_frames = 0
        self.samples_active = 0
        self.reference: Reference | None = None
        self.last_error_m = 0.0
        self.last_command_time_s: float | None = None
        self.last_command_enabled = False
        self._encoder: dict[str, float] | None = None
        self._pending_steps = 0
        self._x_hat = self._v_hat = 0.0
        self._u_previous: float | None = None
        self.active_since_s: float | None = None

    # ------------------------------------------------------------------ life
    def configure(self) -> None:
        self.lifecycle.configure()

    def activate(self, x_start_m: float) -> None:
        """Go active: the reference ramps from where the cylinder stands onto eq (35)."""
        self.lifecycle.activate()
        self.controller.reset()
        self._u_previous = None
        self.reference = Reference(self.cfg.trajectory, start_m=x_start_m)
        self.samples_active = 0

    @property
    def state(self) -> State:
        return self.lifecycle.state

    def fault(self, now_s: float, code: FaultCode, reason: str) -> None:
        self.lifecycle.fault(now_s - self.start_s, code, reason)

    # ------------------------------------------------------------- frames in
    def on_frame(self, msg: can.Message, now_s: float) -> can.Message | None:
        """A received frame; returns the command frame to send when it triggered a control step."""
        decoded = self.codec.decode(msg)
        if decoded is None:
            if msg.arbitration_id in self.sensor_ids and not msg.is_error_frame:
                self._count_e2e_reject(now_s)
            return None
        name, sig = decoded
        if name == PRESSURES:
            if not (sig["P1Valid"] and sig["P2Valid"]):
                self.fault(now_s, FaultCode.SENSOR_STATUS, "CylinderPressures: P1Valid/P2Valid = 0")
            self.p1_Pa, self.p2_Pa = sig["P1"] * BAR_Pa, sig["P2"] * BAR_Pa
            self.pressure_time_s = now_s
            return None
        if name == ENCODER:
            return self._step(sig, now_s)
        if name == VALVE_STATUS:
            self.spool_feedback_V = sig["SpoolFeedback"]
            if self.lifecycle.state is State.ACTIVE:
                self._check_valve(sig["SpoolFeedback"], now_s)
        return None

    def _check_valve(self, feedback_V: float, now_s: float) -> None:
        """The spool must follow the command: one of the last two (the status may precede or follow this
        period's command); off by more than the limit in SPOOL_FEEDBACK_FRAMES frames running: a stuck valve."""
        limit = self.cfg.limits.spool_feedback_error_max_V
        off = min(abs(feedback_V - self._u_sent_V), abs(feedback_V - self._u_sent_before_V))
        self._spool_off_frames = self._spool_off_frames + 1 if off > limit else 0
        if self._spool_off_frames >= SPOOL_FEEDBACK_FRAMES:
            self.fault(now_s, FaultCode.VALVE_FEEDBACK,
                       f"ValveStatus.SpoolFeedback {feedback_V:.3f} V is {off:.3f} V from the last commands "
                       f"({self._u_sent_before_V:.3f}, {self._u_sent_V:.3f} V) in {self._spool_off_frames} frames "
                       f"running, beyond {limit:g} V (limits.spool_feedback_error_max_V)")

    def _count_e2e_reject(self, now_s: float) -> None:
        window = self._e2e_rejects
        window.append(now_s)
        while window and window[0] < now_s - self.cfg.daemon.e2e_fault_window_s:
            window.popleft()
        if len(window) >= self.cfg.daemon.e2e_fault_count:
            self.fault(now_s, FaultCode.E2E_ERRORS,
                       f"{len(window)} sensor frames rejected within {self.cfg.daemon.e2e_fault_window_s:g} s "
                       f"(limit {self.cfg.daemon.e2e_fault_count}): {self._reject_summary()}")

    def _reject_summary(self) -> str:
        return ", ".join(f"{m}/{r}: {n}" for (m, r), n in sorted(self.codec.rejected.items())) or "none"

    def _step(self, sig: dict[str, float], now_s: float) -> can.Message | None:
        """An accepted encoder sample: checks; then, when stepping on the sensor, the control step."""
        counter = int(sig["Counter"])
        steps = 1 if self.last_counter is None else (counter - self.last_counter) % COUNTER_MODULUS or 1
        self.missed_samples += steps - 1
        self.last_counter = counter
        self.encoder_time_s = now_s
        self._pending_steps += steps
        self._encoder = sig
        if self.lifecycle.state in (State.INACTIVE, State.ACTIVE):
            self._check_sensors(sig, sig["Position"], now_s)
        self._x_hat, self._v_hat = self.estimator.update(
            sig["Position"], self._a1 * self.p1_Pa - self._a2 * self.p2_Pa, steps)
        return self.control(now_s) if self.step_on_encoder else None

    def control(self, now_s: float) -> can.Message | None:
        """One control step on the newest encoder sample (the timer trigger calls this on its deadlines)."""
        sig = self._encoder
        if sig is None:
            return None
        steps, self._pending_steps = self._pending_steps, 0
        x = sig["Position"]
        state = self.lifecycle.state
        u = 0.0
        if state is State.INACTIVE:
            self.fresh_frames += 1
            d = self.cfg.daemon
            if d.auto_start and not d.listen_only and self.fresh_frames >= d.activate_after_frames:
                self.activate(x)
                self.active_since_s = now_s
                steps, state = 0, State.ACTIVE
        if state is State.ACTIVE:
            self.samples_active += steps
            t = self.last_t_s = self.samples_active * self.period_s
            xd, dxd = self.reference.sample(t)
            u = self.controller.step(self._x_hat, self._v_hat, self.p1_Pa, self.p2_Pa, xd, dxd)
            e = self.last_error_m = x - xd
            (self._steady if t >= STEADY_FROM_S else self._transient).add(e, u)
            if self.keep_steps:
                self.t_s.append(t)
                self.x_m.append(x)
                self.xd_m.append(xd)
                self.u_V.append(u)
            self._check_step(x, u, steps, now_s)
            if self._run_over(t) and self.lifecycle.state is State.ACTIVE:
                self.lifecycle.deactivate()  # the last command of the run is already zero and disabled
        elif state is State.FAULT and self.reference is not None:
            self.samples_active += steps  # a latched run keeps its clock: it still ends at duration_s
            self._run_over(self.samples_active * self.period_s)
        return self.command(u, now_s)

    def _run_over(self, t_s: float) -> bool:
        """True (and finished) once ``t_s`` of closed loop reached ``duration_s``."""
        if self.duration_s is not None and t_s >= self.duration_s - 1e-9:
            self.finished = True
        return self.finished

    def _check_step(self, x: float, u: float, steps: int, now_s: float) -> None:
        """The safety limits of an active step; a trip latches a fault and this step commands zero."""
        lim = self.cfg.limits
        e = self.last_error_m
        previous, self._u_previous = self._u_previous, u
        slew = abs(u - previous) / (max(steps, 1) * self.period_s) if previous is not None else 0.0
        if abs(e) > lim.tracking_error_max_m:
            self.fault(now_s, FaultCode.TRACKING_ERROR, f"tracking error {e * 1e3:.3f} mm beyond the limit "
                       f"{lim.tracking_error_max_m * 1e3:g} mm (limits.tracking_error_max_m)")
        elif abs(self.estimator.innovation_m) > lim.estimator_disagreement_max_m:
            # the sample against the estimator's prediction over the elapsed periods (an encoder jump
            # shows here; |x_hat - x| after the update is only (1 - gain) of it)
            self.fault(now_s, FaultCode.ESTIMATOR_DISAGREEMENT,
                       f"encoder sample {x * 1e3:.3f} mm is {self.estimator.innovation_m * 1e3:+.3f} mm from the "
                       f"estimator's prediction, beyond {lim.estimator_disagreement_max_m * 1e3:g} mm "
                       f"(limits.estimator_disagreement_max_m)")
        elif abs(u) > lim.command_max_V:
            self.fault(now_s, FaultCode.COMMAND_SLEW, f"command {u:.3f} V beyond the limit {lim.command_max_V:g} V "
                       f"(limits.command_max_V)")
        elif slew > lim.command_slew_V_per_s:
            self.fault(now_s, FaultCode.COMMAND_SLEW, f"command slew {slew:.0f} V/s beyond the limit "
                       f"{lim.command_slew_V_per_s:g} V/s (limits.command_slew_V_per_s)")

    def _check_sensors(self, sig: dict[str, float], x: float, now_s: float) -> None:
        lim = self.cfg.limits
        if not sig["PositionValid"] or sig["SensorError"]:
            self.fault(now_s, FaultCode.SENSOR_STATUS, "EncoderPosition: PositionValid = 0 or SensorError = 1")
        elif self.pressure_time_s is None or now_s - self.pressure_time_s > self.stale_s:
            age = "never received" if self.pressure_time_s is None else f"{(now_s - self.pressure_time_s) * 1e3:.1f} ms old"
            self.fault(now_s, FaultCode.STALE_PRESSURE,
                       f"CylinderPressures {age} at an encoder sample (limit {self.stale_s * 1e3:g} ms)")
        elif not lim.position_min_m <= x <= lim.position_max_m:
            self.fault(now_s, FaultCode.POSITION_LIMIT,
                       f"position {x * 1e3:.3f} mm outside the soft limits [{lim.position_min_m * 1e3:g}, "
                       f"{lim.position_max_m * 1e3:g}] mm")
        elif max(self.p1_Pa, self.p2_Pa) > lim.pressure_max_Pa:
            self.fault(now_s, FaultCode.PRESSURE_LIMIT,
                       f"pressure p1 {self.p1_Pa / BAR_Pa:.2f} bar / p2 {self.p2_Pa / BAR_Pa:.2f} bar above "
                       f"{lim.pressure_max_Pa / BAR_Pa:g} bar")

    # ------------------------------------------------------------ time passes
    def on_tick(self, now_s: float) -> can.Message | None:
        """Watchdogs between frames; a zero command at once on a fault latched outside a control step,
        then every period while the encoder is silent."""
        state = self.lifecycle.state
        if state in (State.INACTIVE, State.ACTIVE):
            if self.encoder_time_s is None:
                if now_s - self.start_s > self.cfg.daemon.startup_timeout_s:
                    self.fault(now_s, FaultCode.STALE_ENCODER,
                               f"no EncoderPosition frame within {self.cfg.daemon.startup_timeout_s:g} s of start-up")
            elif now_s - self.encoder_time_s > self.stale_s:
                self.fault(now_s, FaultCode.STALE_ENCODER,
                           f"no valid EncoderPosition frame for {(now_s - self.encoder_time_s) * 1e3:.1f} ms "
                           f"(limit {self.stale_s * 1e3:g} ms)")
            elif self.pressure_time_s is not None and now_s - self.pressure_time_s > self.stale_s:
                self.fault(now_s, FaultCode.STALE_PRESSURE,
                           f"no valid CylinderPressures frame for {(now_s - self.pressure_time_s) * 1e3:.1f} ms "
                           f"(limit {self.stale_s * 1e3:g} ms)")
        encoder_silent = self.encoder_time_s is None or now_s - self.encoder_time_s > self.stale_s
        if self.lifecycle.state is State.FAULT:
            if self.duration_s is not None and (encoder_silent or self.reference is None):
                # no closed-loop samples to count: a run of duration_s ends on the wall clock
                self._run_over(now_s - (self.start_s if self.active_since_s is None else self.active_since_s))
            if self.last_command_enabled:  # latched between control steps (a rejected frame, a status): zero now
                return self.command(0.0, now_s)
            if encoder_silent and (self.last_command_time_s is None
                                   or now_s - self.last_command_time_s >= self.period_s):
                return self.command(0.0, now_s)
        return None

    def next_tick_s(self, now_s: float) -> float:
        """When on_tick next has something to check (the caller's receive timeout)."""
        return now_s + min(self.period_s, self.stale_s)

    # ------------------------------------------------------------ frames out
    def command(self, u_V: float, now_s: float) -> can.Message:
        """The ValveCommand frame: u while active, else zero with the amplifier disabled."""
        active = self.lifecycle.commanding
        self.last_command_time_s = now_s
        self.last_command_enabled = active
        self._u_sent_before_V, self._u_sent_V = self._u_sent_V, u_V if active else 0.0
        return self.codec.encode(COMMAND, {"SpoolCommand": u_V if active else 0.0, "Enable": 1 if active else 0,
                                           "EncoderCounterEcho": self.last_counter or 0})

    def status_message(self) -> can.Message:
        e = max(-8.0, min(8.0, self.last_error_m))
        return self.codec.encode(STATUS, {"LifecycleState": int(self.lifecycle.state),
                                          "FaultCode": int(self.lifecycle.fault_code),
                                          "TrackingError": e, "OverrunCount": min(self.overruns, 65535)})

    def sensor_line(self) -> str:
        """The newest sensor values and the frame counts, for a person watching a listen-only run."""
        x = self._encoder["Position"] * 1e3 if self._encoder else float("nan")
        seen = ", ".join(f"{n} {c}" for n, c in sorted(self.codec.accepted.items())) or "no frames yet"
        return (f"x {x:.3f} mm, p1 {self.p1_Pa / BAR_Pa:.2f} bar, p2 {self.p2_Pa / BAR_Pa:.2f} bar; "
                f"accepted: {seen}; rejected: {self._reject_summary()}; state {self.lifecycle.state.name.lower()}")

    # ---------------------------------------------------------------- results
    def summary(self) -> dict:
        total = self._transient.merged(self._steady)
        return {
            "controller": self.controller.name,
            "gains": None,
            "duration_s": round(self.last_t_s, 9) if total.n else 0.0,
            "steady": self._steady.band_mm(),
            "total": total.band_mm(),
            "u_max_V": total.u_max_V,
            "u_max_steady_V": self._steady.u_max_V,
            "theta_hat_final": list(self.controller.theta_hat),
            "final_state": self.lifecycle.state.name.lower(),
            "state_at_stop": (self.lifecycle.state if self.state_at_stop is None else self.state_at_stop).name.lower(),
            "faults": [f.as_dict() for f in self.lifecycle.faults],
            "missed_samples": self.missed_samples,
        }
