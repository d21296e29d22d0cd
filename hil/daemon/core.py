"""The daemon's core: frame -> decoded sample -> estimate -> control law -> command frame.

No bus and no clock inside: the caller passes each received frame with its
arrival time (monotonic seconds) and sends what comes back.  The same object
runs live (`hil run`), in lock-step and in replay (frames from a file); only
the source of frames changes.

Time base of the reference: the count of encoder sample periods since
activation, advanced by the alive counter's step (a lost frame still advances
time; without a counter in the signal map, one period per encoder frame), so
a lock-step run is deterministic and a real-time run follows the emulator's
sample clock.  In real time a gap of a whole counter modulus or more (a 4-bit
counter wraps after 16 ms) is unwrapped with the frames' arrival times.

Time: ``now_s`` of :meth:`on_frame` is when the frame *arrived* (the kernel's
receive time on the caller's monotonic clock), so a frame that waited in the
socket while this process was not scheduled is still fresh; the watchdogs
measure how long no frame arrived, never how long this process slept.

Which frames and signals carry what, and in which units, is the signal map of
the config (:mod:`hil.codec.signals`); the core reads it once, here, into plain
keys and factors, so the per-frame path does no name building.
"""
from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable

import can

from hil.codec import Codec
from hil.process_config import DaemonConfig
from hil.control.law import Controller
from hil.control.estimator import VelocityEstimator
from hil.daemon.lifecycle import FaultCode, Lifecycle, State
from hil.metrics import STEADY_FROM_S, StepStats
from hil.codec.binding import SignalBinding
from hil.codec.signals import SignalMap
from hil.control.reference import Reference, StopRamp
from hil.units import BAR_Pa, ms_beyond

log = logging.getLogger(__name__)

#: the states in which the watchdogs and the sensor checks run (bus open, valve zero or closed loop)
WATCHED = frozenset((State.INACTIVE, State.ACTIVE))
#: consecutive valve status frames whose spool feedback is off before a valve_feedback fault (one is a glitch)
SPOOL_FEEDBACK_FRAMES = 2
#: the counter rejections that a gap in arrivals can explain (frames lost while nothing arrived)
COUNTER_REASONS = frozenset(("counter_skip", "counter_repeat"))
#: unmodelled acceleration, in units of estimator.accel_noise_m_s2, that the disagreement bound allows for over
#: a gap of several periods (the prediction's error grows with the square of the gap)
GAP_ACCEL_SIGMAS = 3.0
#: periods of a gap the law steps through (the last ones), at most, before the newest sample
MAX_CATCH_UP_PERIODS = 100
#: a step that hides fewer turns than the clock allows is taken when the estimator predicts the sample clearly
#: better with it: its error below this fraction of the clock's pick's, and smaller by more than the floor (m;
#: 50 encoder counts; a turn at 1 kHz is 16 ms of motion, 0.16 mm at 10 mm/s)
TURN_ERROR_RATIO = 0.5
TURN_ERROR_FLOOR_M = 5e-5
#: counter against clock: encoder frames whose arrival sets the transport baseline before it is checked
CLOCK_LEARN_FRAMES = 50
#: ... then the baseline follows the arrivals at most this fast (s per s: 0.1 %, ten times a crystal's drift)
CLOCK_FOLLOW_RATE = 0.001


class DaemonCore:
    """Lifecycle, watchdogs, estimator and control law wired between decoded frames and commands."""

    def __init__(self, cfg: DaemonConfig, codec: Codec, controller: Controller, *,
                 duration_s: float | None = None, keep_steps: bool = False) -> None:
        self.cfg, self.codec, self.controller = cfg, codec, controller
        self.period_s = cfg.controller.period_s
        self.duration_s = duration_s
        #: sensor: a control step on each encoder frame; timer: on the caller's deadlines (:meth:`on_deadline`)
        self.trigger = cfg.daemon.trigger
        self.step_on_encoder = self.trigger == "sensor"
        #: set by a runner on a live socket: True when a frame already waits there (the runner keeps it for
        #: its next iteration), asked before a stale watchdog fires; None (replay): no socket to ask
        self.frame_waiting: Callable[[], bool] | None = None
        d = cfg.daemon
        self.stale_s = d.lockstep_stale_timeout_s if cfg.lockstep else d.stale_timeout_s
        self._stale_key = "daemon.lockstep_stale_timeout_s" if cfg.lockstep else "daemon.stale_timeout_s"
        #: real time: the encoder counter unwrapped and checked against arrival times (lock-step time is the
        #: counter alone)
        self._real_time = not cfg.lockstep
        self._slew_V_per_period = cfg.limits.command_slew_V_per_s * self.period_s
        #: real time: a counter rejection after at least this long without a frame of that message is explained
        #: by the gap (frames lost while nothing arrived: counted, not an E2E error); lock-step: never
        self._explained_gap_s = math.inf if cfg.lockstep else (d.e2e_max_counter_delta + 0.5) * self.period_s
        self.gap_rejections = 0
        self._gap_accel_m_s2 = GAP_ACCEL_SIGMAS * cfg.estimator.accel_noise_m_s2
        self.valve_timeouts_seen = 0  # valve status frames reporting the amplifier's own command timeout
        #: an encoder counter that runs ahead of the arrival clock by more than this is implausible
        self._ahead_s = d.stall_detect_s
        #: a gap longer than the stale timeout: the estimator starts again from the sample
        self._reacquire_periods = max(1, int(self.stale_s / self.period_s))
        self.slew_limited_steps = 0  # control steps whose command the rate limiter held back
        self.superseded_commands = 0  # control steps run on queued samples whose command was not sent (a stall)
        self._slew_run = 0           # ... running, now
        geo = cfg.controller.geometry
        self._a1, self._a2 = geo.area_cap_m2, geo.area_rod_m2
        self.estimator = VelocityEstimator.for_config(cfg.controller, cfg.estimator)
        self.lifecycle = Lifecycle()
        self._wire(cfg.signals, codec)
        self.start_s = 0.0
        self.finished = False
        #: go active by itself once the sensors are fresh; an operator command (hil ctl) turns this off for good
        self.auto_start = d.auto_start and not d.listen_only
        self.stop_at_s = math.inf  # operator stop: when (reference time) the stop ramp is at rest
        self.deadline_misses = 0  # timer trigger: deadlines that passed without their control step
        self.late_commands = 0    # commands sent more than a period after the frame that triggered them
        self.missed_samples = 0
        self.spool_feedback_V = 0.0
        self._spool_off_frames = 0
        self._u_sent_V = 0.0  # the last command sent, V
        #: [lowest, highest] command sent since the previous valve status frame (and the last one before), V
        self._u_window_V = [0.0, 0.0]
        self._reset_inputs()
        self._e2e_rejects: deque[float] = deque()
        #: the state the run ended in, before :meth:`shutdown` finalised it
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

    def _wire(self, smap: SignalMap, codec: Codec) -> None:
        """The signal map's binding (hil.codec.binding) as the attributes the per-frame path reads."""
        self.signals, self.binding = smap, b = smap, SignalBinding(smap, codec)
        self.encoder_message, self.command_message = b.encoder_message, b.command_message
        self.status_message_name = b.status_message
        self._position = b.position
        self._position_valid, self._sensor_error = b.position_valid, b.sensor_error
        flags = [f"{k} = {v}" for k, v in ((self._position_valid, 0), (self._sensor_error, 1)) if k]
        self._encoder_status_text = f"{self.encoder_message}: {' or '.join(flags)}"
        self._counter, self._counter_modulus = b.encoder_counter, b.counter_modulus
        self._pressure_frames = b.pressure_frames
        self._pressure_names = "/".join(self._pressure_frames)
        self._feedback = (b.spool_feedback[0], *b.spool_feedback[1]) if b.spool_feedback else None
        timeout = b.command_timeout  # the amplifier's own timeout counts only when it comes with the feedback
        self._valve_timeout = timeout.signal if timeout is not None and self._feedback is not None \
            and timeout.message == self._feedback[0] else None
        self.sensor_keys, self.receive_ids = b.sensor_keys, b.daemon_receives
        # the command frame: one dict, refilled every period (no per-frame allocation beyond the codec's)
        self._command = b.valve_V
        self._enable, self._echo = b.enable, b.encoder_counter_echo
        self._command_values: dict[str, float] = {k: 0.0 for k in (b.valve_V.signal, self._enable, self._echo) if k}

    def _reset_inputs(self) -> None:
        self.p1_Pa = self.p2_Pa = 0.0
        self.pressure_time_s: float | None = None
        self._chamber_time_s: list[float | None] = [None, None]
        self.encoder_time_s: float | None = None
        self.last_counter: int | None = None
        self._sample_periods = 0            # encoder periods by the counter since the first frame
        self._offset_base_s: float | None = None  # arrival minus counter time of the fastest frames: the baseline
        self._offset_frames = 0
        self.fresh_frames = 0
        self.samples_active = 0
        self.reference: Reference | None = None
        self.last_error_m = 0.0
        self.last_reference_m = 0.0  # x_d of the last active step, m
        self.last_command_V = 0.0    # u of the last active step, V
        self.last_command_time_s: float | None = None
        self.last_command_enabled = False
        self._x_m: float | None = None  # the newest encoder position
        self._pending_steps = 0
        self._update_periods = 1  # the periods the estimator's last update predicted over
        self._x_hat = self._v_hat = 0.0
        self._x_law_m = self._v_law_m_s = 0.0  # the estimate the law last stepped on
        self._u_previous = 0.0  # the last active command, V: where the rate limiter starts from
        self.active_since_s: float | None = None

    # ------------------------------------------------------------------ life
    def start(self, now_s: float) -> None:
        """Begin at ``now_s`` (the caller's clock): unconfigured -> inactive, the start-up timeout from here."""
        self.start_s = now_s
        self.lifecycle.configure()

    def shutdown(self, now_s: float) -> list[can.Message]:
        """End the run: an active core is deactivated, then finalized; the frames to send, in order - the zero
        command with the amplifier disabled (when the valve was left enabled or never commanded), the status
        after it and the final status."""
        self.state_at_stop = self.lifecycle.state
        if self.lifecycle.state is State.ACTIVE:
            self.lifecycle.deactivate()
        out: list[can.Message | None] = []
        if self.last_command_enabled or self.last_command_time_s is None:
            out.append(self.command(0.0, now_s))
        out.append(self.status_message())
        self.lifecycle.finalize()
        out.append(self.status_message())
        return [m for m in out if m is not None]

    def operator_takes_over(self) -> None:
        """An operator command arrived (hil ctl): no going active by itself from now on."""
        self.auto_start = False

    @property
    def overruns(self) -> int:
        """Missed deadlines and late commands, the count the status frame carries."""
        return self.deadline_misses + self.late_commands

    def note_late_command(self) -> None:
        """The caller sent a command more than a period after its trigger frame."""
        self.late_commands += 1

    def activate(self, x_start_m: float) -> None:
        """Go active: the reference ramps from where the cylinder stands onto eq (35)."""
        self.lifecycle.activate()
        self.controller.reset()
        self._u_previous, self._slew_run = 0.0, 0  # the valve was at zero: the first command ramps from there
        self._x_law_m, self._v_law_m_s = self._x_hat, self._v_hat  # where the law's catch-up starts from
        self.reference = Reference(self.cfg.trajectory, start_m=x_start_m)
        self.samples_active = 0
        self.stop_at_s = math.inf

    def stop(self) -> StopRamp:
        """Operator stop: the reference comes to rest from where it is now; at rest, zero valve and inactive."""
        t = self.samples_active * self.period_s
        xd, dxd = self.reference.sample(t)
        lim, tr = self.cfg.limits, self.cfg.trajectory
        # the rest point stays inside the trajectory's own envelope (and the soft limits)
        lo = max(lim.position_min_m, min(tr.offset_m - tr.amplitude_m, xd))
        hi = min(lim.position_max_m, max(tr.offset_m + tr.amplitude_m, xd))
        ramp = StopRamp(t0_s=t, x0_m=xd, v0_m_s=dxd, duration_s=self.cfg.daemon.stop_ramp_s, lo_m=lo, hi_m=hi)
        self.reference, self.stop_at_s = ramp, ramp.end_s - 1e-9  # the tolerance of a sum of periods
        return ramp

    @property
    def position_m(self) -> float | None:
        """The newest accepted encoder position (None before the first)."""
        return self._x_m

    @property
    def state(self) -> State:
        return self.lifecycle.state

    def fault(self, now_s: float, code: FaultCode, reason: str) -> None:
        self.lifecycle.fault(now_s - self.start_s, code, reason)

    # ------------------------------------------------------------- frames in
    def on_frame(self, msg: can.Message, now_s: float, transmit: bool = True) -> can.Message | None:
        """A received frame that arrived at ``now_s``; returns the command frame to send when it triggered a
        control step.  ``transmit=False``: the step runs (the law's state follows every sample), but no
        frame is built - the caller is draining a queue and sends, with :meth:`command_now`, only the
        command of the newest sample (a frame built and dropped would advance the E2E counter)."""
        decoded = self.codec.decode(msg)
        if decoded is None:
            if not msg.is_error_frame and (msg.arbitration_id, bool(msg.is_extended_id)) in self.sensor_keys:
                self._count_e2e_reject(now_s)
            return None
        name, sig = decoded
        chambers = self._pressure_frames.get(name)
        if chambers is not None:
            self._pressures(name, chambers, sig, now_s)
            return None
        if name == self.encoder_message:
            return self._step(sig, now_s, transmit)
        fb = self._feedback
        if fb is not None and name == fb[0]:
            self.spool_feedback_V = sig[fb[1]] * fb[2] + fb[3]
            if self._valve_timeout is not None and sig[self._valve_timeout]:
                # the amplifier zeroed the spool itself (no command for its timeout): not a stuck valve; the
                # daemon's own bounds (stale, stall) say whether the gap was a fault
                self.valve_timeouts_seen += 1
                self._spool_off_frames = 0
            elif self.lifecycle.state is State.ACTIVE:
                self._check_valve(name, self.spool_feedback_V, now_s)
        return None

    def _pressures(self, name: str, chambers: tuple, sig: dict[str, float], now_s: float) -> None:
        """A pressure frame (one chamber or both): values in Pa, validity, and when both were last fresh."""
        times = self._chamber_time_s
        for i, key, scale, offset, valid in chambers:
            if valid is not None and not sig[valid]:
                self.fault(now_s, FaultCode.SENSOR_STATUS, f"{name}: {valid} = 0")
            if i:
                self.p2_Pa = sig[key] * scale + offset
            else:
                self.p1_Pa = sig[key] * scale + offset
            times[i] = now_s
        t1, t2 = times
        if t1 is not None and t2 is not None:
            self.pressure_time_s = t1 if t1 < t2 else t2

    def _check_valve(self, name: str, feedback_V: float, now_s: float) -> None:
        """The spool must follow the command: lie within the commands sent since the previous status frame
        and the one before them (the spool moves from the older towards the newer; after a gap or a drain
        several periods' commands went out at once); off by more than the limit in SPOOL_FEEDBACK_FRAMES
        frames running: a stuck valve."""
        limit = self.cfg.limits.spool_feedback_error_max_V
        lo, hi = self._u_window_V
        off = lo - feedback_V if feedback_V < lo else feedback_V - hi if feedback_V > hi else 0.0
        self._spool_off_frames = self._spool_off_frames + 1 if off > limit else 0
        self._u_window_V[:] = (self._u_sent_V, self._u_sent_V)  # the next window starts where the spool heads
        if self._spool_off_frames >= SPOOL_FEEDBACK_FRAMES:
            self.fault(now_s, FaultCode.VALVE_FEEDBACK,
                       f"{name}: spool feedback {feedback_V:.3f} V is {off:.3f} V outside the commands since the "
                       f"previous status frame ({lo:.3f} .. {hi:.3f} V) in {self._spool_off_frames} frames "
                       f"running, beyond {limit:g} V (limits.spool_feedback_error_max_V)")

    def _gap_explains(self, now_s: float) -> bool:
        """Whether the newest rejection is a counter step that the time since that message's last frame
        explains: more frames lost than e2e_max_counter_delta accepts, while nothing of it arrived."""
        name, reason = self.codec.last_rejection
        if reason not in COUNTER_REASONS:
            return False
        if name == self.encoder_message:
            last = self.encoder_time_s
        else:
            chambers = self._pressure_frames.get(name)
            last = self._chamber_time_s[chambers[0][0]] if chambers else None
        return last is not None and now_s - last >= self._explained_gap_s

    def _count_e2e_reject(self, now_s: float) -> None:
        if self._gap_explains(now_s):
            self.gap_rejections += 1
            return
        window = self._e2e_rejects
        window.append(now_s)
        while window and window[0] < now_s - self.cfg.daemon.e2e_fault_window_s:
            window.popleft()
        if len(window) >= self.cfg.daemon.e2e_fault_count:
            self.fault(now_s, FaultCode.E2E_ERRORS,
                       f"{len(window)} sensor frames rejected within {self.cfg.daemon.e2e_fault_window_s:g} s "
                       f"(limit {self.cfg.daemon.e2e_fault_count}): {self._reject_summary()}")

    def _reject_summary(self) -> str:
        return ", ".join(f"{k}: {n}" for k, n in self.codec.rejected_counts().items()) or "none"

    def _step(self, sig: dict[str, float], now_s: float, transmit: bool) -> can.Message | None:
        """An accepted encoder sample: checks; then, when stepping on the sensor, the control step."""
        key, scale, offset = self._position
        x = sig[key] * scale + offset
        counter = None if self._counter is None else int(sig[self._counter])
        if counter is None or self.last_counter is None:
            steps = 1
        else:
            # 0: a whole turn (the codec rejected the repeat in between) or, without E2E, a repeated frame
            steps = (counter - self.last_counter) % self._counter_modulus
            if self._real_time:  # encoder_time_s is set wherever last_counter is
                steps = self._unwrapped(steps, x, now_s)
                if not self._counter_plausible(steps, now_s):
                    # ignored as if lost: the next frame's counter step counts from the last accepted one
                    self.codec.reject(self.encoder_message, "counter_ahead")
                    self._count_e2e_reject(now_s)
                    return None
            steps = steps or 1
        if counter is not None:
            self.last_counter = counter
        self.missed_samples += steps - 1
        self.encoder_time_s = now_s
        self._pending_steps += steps
        self._x_m = x
        if self.lifecycle.state in WATCHED:
            self._check_sensors(sig, x, now_s)
        if steps > self._reacquire_periods:
            # longer than the stale timeout without a sample (possible only while inactive, or latched): the
            # held-force prediction means nothing that far; the estimate starts again from this sample
            self.estimator.reset()
        self._update_periods = steps
        self._x_hat, self._v_hat = self.estimator.update(x, self._a1 * self.p1_Pa - self._a2 * self.p2_Pa, steps)
        return self.control(now_s, transmit) if self.step_on_encoder else None

    def _unwrapped(self, steps: int, x_m: float, now_s: float) -> int:
        """The periods since the last accepted sample, from a counter step of ``steps`` modulo the counter's
        range (real time): which whole turns the step hides.

        Before the transport baseline is known (the first CLOCK_LEARN_FRAMES frames): the arrival gap since the
        last frame; a turn needs all but a quarter of it in the gap beyond the step.  After: the most the
        arrival clock allows (the frame's instant no later than the baseline says, within
        ``daemon.stall_detect_s``), anchored, so no error carries over to the next frame; then every step with
        fewer turns is tried against the estimator's prediction, and the best is taken when it predicts the
        sample clearly better (TURN_ERROR_RATIO, TURN_ERROR_FLOOR_M) or the clock's pick disagrees beyond the
        fault bound: a frame its sender sent late (its host stalled between building and sending it) looks a
        turn later than it is, but the cylinder did not move 16 periods' worth."""
        modulus, period = self._counter_modulus, self.period_s
        base = self._offset_base_s
        if base is None or self._offset_frames < CLOCK_LEARN_FRAMES:
            turns = int(((now_s - self.encoder_time_s) / period - steps) / modulus + 0.25)
            return steps + turns * modulus if turns > 0 else steps
        most = int((now_s + self._ahead_s - base) / period) - self._sample_periods
        first = steps or modulus
        if first > most:
            return steps  # ahead of the clock: _counter_plausible judges it
        chosen = first + (most - first) // modulus * modulus
        if chosen == first:
            return chosen
        predicted = self.estimator.predicted_m
        error = abs(x_m - predicted(chosen))
        best, best_error = chosen, error
        for candidate in range(first, chosen, modulus):
            e = abs(x_m - predicted(candidate))
            if e < best_error:
                best, best_error = candidate, e
        if best != chosen and (error > self._disagreement_bound_m(chosen) or (
                best_error < TURN_ERROR_RATIO * error and error - best_error > TURN_ERROR_FLOOR_M)):
            return best
        return chosen

    def _counter_plausible(self, steps: int, now_s: float) -> bool:
        """The counter against the clock (real time): the periods the counter claims, against the arrival
        time, may fall behind (a frame sent late) but not run ahead of the transport baseline by more than
        ``daemon.stall_detect_s`` (a counter skipping on its own: frames arrive 1 ms apart and claim 2).  The
        baseline is the arrival minus the counter time of the first frames' fastest, then follows at most
        CLOCK_FOLLOW_RATE (a sensor clock's drift)."""
        claimed = self._sample_periods + (steps or 1)
        offset = now_s - claimed * self.period_s
        base = self._offset_base_s
        if base is None or self._offset_frames < CLOCK_LEARN_FRAMES:
            self._offset_base_s = offset if base is None or offset < base else base
            self._offset_frames += 1
        elif offset < base - self._ahead_s:
            return False
        else:
            most = CLOCK_FOLLOW_RATE * (now_s - self.encoder_time_s)
            self._offset_base_s = base + max(-most, min(most, offset - base))
        self._sample_periods = claimed
        return True

    def on_deadline(self, now_s: float, missed: int = 0) -> can.Message | None:
        """The timer trigger's deadline at ``now_s``, ``missed`` earlier ones passed without a step (counted):
        one control step on the newest sample, its command frame."""
        self.deadline_misses += missed
        return self.control(now_s)

    def control(self, now_s: float, transmit: bool = True) -> can.Message | None:
        """One control step on the newest encoder sample; its command frame, unless ``transmit`` is False."""
        x = self._x_m
        if x is None:
            return None
        steps, self._pending_steps = self._pending_steps, 0
        state = self.lifecycle.state
        u = 0.0
        if state is State.INACTIVE:
            if self.pressure_time_s is not None:  # the law needs both chambers' pressures
                self.fresh_frames += 1
            if self.auto_start and self.fresh_frames >= self.cfg.daemon.activate_after_frames:
                self.activate(x)
                self.active_since_s = now_s
                steps, state = 0, State.ACTIVE
        if state is State.ACTIVE:
            if steps > 1:
                self._catch_up(steps)
            self.samples_active += steps
            t = self.last_t_s = self.samples_active * self.period_s
            xd, dxd = self.reference.sample(t)
            u_law = self.controller.step(self._x_hat, self._v_hat, self.p1_Pa, self.p2_Pa, xd, dxd)
            self._x_law_m, self._v_law_m_s = self._x_hat, self._v_hat
            u = self._rate_limited(u_law, steps)
            e = self.last_error_m = x - xd
            self.last_reference_m, self.last_command_V = xd, u
            (self._steady if t >= STEADY_FROM_S else self._transient).add(e, u)
            if self.keep_steps:
                self.t_s.append(t)
                self.x_m.append(x)
                self.xd_m.append(xd)
                self.u_V.append(u)
            self._check_step(x, u_law, now_s)
            if t >= self.stop_at_s and self.lifecycle.state is State.ACTIVE:
                self.lifecycle.deactivate()  # at rest: this step's command is already zero and disabled
                log.info("operator stop: at rest at %.3f mm, valve zeroed", xd * 1e3)
            if self._run_over(t) and self.lifecycle.state is State.ACTIVE:
                self.lifecycle.deactivate()  # the last command of the run is already zero and disabled
        elif state is State.FAULT and self.reference is not None:
            self.samples_active += steps  # a latched run keeps its clock: it still ends at duration_s
            self._run_over(self.samples_active * self.period_s)
        if not transmit:
            self.superseded_commands += 1
            return None
        return self.command(u, now_s)

    def _catch_up(self, steps: int) -> None:
        """Periods elapsed without a sample (lost frames, a late sender): the law runs once per period, as it
        was designed (its filters and adaptation assume one period a call), on the estimate interpolated
        between the last step's and the newest, with the reference of each period; their commands are not
        sent.  So the first step after a gap does not kick the command."""
        x0, v0 = self._x_law_m, self._v_law_m_s
        dx, dv = self._x_hat - x0, self._v_hat - v0
        law, ref, p1, p2, period = self.controller.step, self.reference.sample, self.p1_Pa, self.p2_Pa, self.period_s
        k0 = self.samples_active
        skipped = min(steps, MAX_CATCH_UP_PERIODS) - 1
        for k in range(steps - skipped, steps):
            f = k / steps
            xd, dxd = ref((k0 + k) * period)
            law(x0 + f * dx, v0 + f * dv, p1, p2, xd, dxd)

    def command_now(self, now_s: float) -> can.Message:
        """The command of the last control step (after steps run with ``transmit=False``): u of that step
        while active, else zero and disabled."""
        self.superseded_commands -= 1  # the last of them is sent after all
        return self.command(self.last_command_V, now_s)

    def _run_over(self, t_s: float) -> bool:
        """True (and finished) once ``t_s`` of closed loop reached ``duration_s``."""
        if self.duration_s is not None and t_s >= self.duration_s - 1e-9:
            self.finished = True
        return self.finished

    def _rate_limited(self, u: float, steps: int) -> float:
        """The command moved at most ``limits.command_slew_V_per_s`` from the last one over the periods elapsed
        (a valve amplifier's ramp): a start, or the first step after a gap, ramps instead of jumping."""
        previous = self._u_previous
        most = self._slew_V_per_period * (steps if steps > 1 else 1)
        if u > previous + most:
            u = previous + most
        elif u < previous - most:
            u = previous - most
        else:
            self._slew_run = 0
            self._u_previous = u
            return u
        self.slew_limited_steps += 1
        # a steady step (one period since the last) counts towards the fault; the first step after going
        # active (0) or after a gap (several) is the limiter's own job: it ramps
        self._slew_run = self._slew_run + 1 if steps == 1 else 0
        self._u_previous = u
        return u

    def _disagreement_bound_m(self, steps: int) -> float:
        """limits.estimator_disagreement_max_m, plus what an unmodelled acceleration of GAP_ACCEL_SIGMAS
        times estimator.accel_noise_m_s2 moves the cylinder over a gap of ``steps`` periods."""
        gap_s = steps * self.period_s if steps > 1 else 0.0
        return self.cfg.limits.estimator_disagreement_max_m + 0.5 * self._gap_accel_m_s2 * gap_s * gap_s

    def _check_step(self, x: float, u_law: float, now_s: float) -> None:
        """The safety limits of an active step; a trip latches a fault and this step commands zero."""
        lim = self.cfg.limits
        e = self.last_error_m
        if abs(e) > lim.tracking_error_max_m:
            self.fault(now_s, FaultCode.TRACKING_ERROR, f"tracking error {e * 1e3:.3f} mm beyond the limit "
                       f"{lim.tracking_error_max_m * 1e3:g} mm (limits.tracking_error_max_m)")
        elif abs(self.estimator.innovation_m) > self._disagreement_bound_m(self._update_periods):
            # the sample against the estimator's prediction over the elapsed periods (an encoder jump
            # shows here; |x_hat - x| after the update is only (1 - gain) of it)
            self.fault(now_s, FaultCode.ESTIMATOR_DISAGREEMENT,
                       f"encoder sample {x * 1e3:.3f} mm is {self.estimator.innovation_m * 1e3:+.3f} mm from the "
                       f"estimator's prediction over {self._update_periods} period(s), beyond "
                       f"{self._disagreement_bound_m(self._update_periods) * 1e3:.4g} mm "
                       f"(limits.estimator_disagreement_max_m{' and the gap' if self._update_periods > 1 else ''})")
        elif not abs(u_law) <= lim.command_max_V:  # also NaN
            self.fault(now_s, FaultCode.COMMAND_LIMIT, f"the law computed {u_law:.3f} V, beyond the limit "
                       f"{lim.command_max_V:g} V (limits.command_max_V)")
        elif self._slew_run >= lim.command_slew_fault_steps:
            self.fault(now_s, FaultCode.COMMAND_SLEW, f"the command rate limiter ({lim.command_slew_V_per_s:g} V/s, "
                       f"limits.command_slew_V_per_s) engaged {self._slew_run} steps running (limit "
                       f"{lim.command_slew_fault_steps}, limits.command_slew_fault_steps): the law is fighting the plant")

    def _check_sensors(self, sig: dict[str, float], x: float, now_s: float) -> None:
        lim = self.cfg.limits
        valid, error = self._position_valid, self._sensor_error
        if (valid is not None and not sig[valid]) or (error is not None and sig[error]):
            self.fault(now_s, FaultCode.SENSOR_STATUS, self._encoder_status_text)
        elif self.pressure_time_s is not None and now_s - self.pressure_time_s > self.stale_s:
            # none yet is no fault: a daemon that joins the bus between an instant's pressure and encoder frames
            # sees the encoder first (a demo in 40 faulted so); it does not go active without them (control),
            # and the start-up watchdog bounds the wait (_stale_reason)
            self.fault(now_s, FaultCode.STALE_PRESSURE, f"{self._pressure_names} "
                       f"{ms_beyond(now_s - self.pressure_time_s, self.stale_s)} old at an encoder sample "
                       f"(limit {self.stale_s * 1e3:g} ms, {self._stale_key})")
        elif not lim.position_min_m <= x <= lim.position_max_m:
            self.fault(now_s, FaultCode.POSITION_LIMIT,
                       f"position {x * 1e3:.3f} mm outside the soft limits [{lim.position_min_m * 1e3:g}, "
                       f"{lim.position_max_m * 1e3:g}] mm")
        elif self.p1_Pa > lim.pressure_max_Pa or self.p2_Pa > lim.pressure_max_Pa:
            self.fault(now_s, FaultCode.PRESSURE_LIMIT,
                       f"pressure p1 {self.p1_Pa / BAR_Pa:.2f} bar / p2 {self.p2_Pa / BAR_Pa:.2f} bar above "
                       f"{lim.pressure_max_Pa / BAR_Pa:g} bar")

    # ------------------------------------------------------------ time passes
    def on_tick(self, now_s: float) -> can.Message | None:
        """Watchdogs between frames; a zero command at once on a fault latched outside a control step,
        then every period while the encoder is silent.  A watchdog that would fire first asks
        :attr:`frame_waiting`: a frame already waiting in the socket is a late daemon, not a silent sensor."""
        if self.lifecycle.state in WATCHED:
            reason = self._stale_reason(now_s)
            if reason is not None:
                if self.frame_waiting is not None and self.frame_waiting():
                    return None
                self.fault(now_s, *reason)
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

    def _stale_reason(self, now_s: float) -> tuple[FaultCode, str] | None:
        """The stale watchdog's fault at ``now_s`` (code, reason), or None while the sensors are fresh."""
        if self.encoder_time_s is None:
            if now_s - self.start_s > self.cfg.daemon.startup_timeout_s:
                return FaultCode.STALE_ENCODER, (f"no {self.encoder_message} frame within "
                                                 f"{self.cfg.daemon.startup_timeout_s:g} s of start-up")
        elif now_s - self.encoder_time_s > self.stale_s:
            return FaultCode.STALE_ENCODER, (f"no valid {self.encoder_message} frame arrived for "
                                             f"{ms_beyond(now_s - self.encoder_time_s, self.stale_s)} (limit "
                                             f"{self.stale_s * 1e3:g} ms, {self._stale_key})")
        elif self.pressure_time_s is None:
            if now_s - self.start_s > self.cfg.daemon.startup_timeout_s:
                return FaultCode.STALE_PRESSURE, (f"no {self._pressure_names} frame within "
                                                  f"{self.cfg.daemon.startup_timeout_s:g} s of start-up")
        elif now_s - self.pressure_time_s > self.stale_s:
            return FaultCode.STALE_PRESSURE, (f"no valid {self._pressure_names} frame arrived for "
                                              f"{ms_beyond(now_s - self.pressure_time_s, self.stale_s)} (limit "
                                              f"{self.stale_s * 1e3:g} ms, {self._stale_key})")
        return None

    def next_tick_s(self, now_s: float) -> float:
        """When on_tick next has something to check (the caller's receive timeout)."""
        return now_s + min(self.period_s, self.stale_s)

    # ------------------------------------------------------------ frames out
    def command(self, u_V: float, now_s: float) -> can.Message:
        """The valve command frame: u while active, else zero with the amplifier disabled."""
        active = self.lifecycle.state is State.ACTIVE  # Lifecycle.commanding, without the property call
        self.last_command_time_s = now_s
        self.last_command_enabled = active
        values = self._command_values
        u_sent = u_V if active else 0.0
        self._u_sent_V = u_sent
        window = self._u_window_V
        if u_sent < window[0]:
            window[0] = u_sent
        elif u_sent > window[1]:
            window[1] = u_sent
        key, scale, offset = self._command
        values[key] = (u_sent - offset) / scale
        if self._enable is not None:
            values[self._enable] = 1 if active else 0
        if self._echo is not None:
            values[self._echo] = self.last_counter or 0
        return self.codec.encode(self.command_message, values)

    def status_message(self) -> can.Message | None:
        """The controller status frame; None when the signal map has no status message."""
        b = self.binding
        if b.status_message is None:
            return None
        values: dict[str, float] = {}
        if b.lifecycle_state is not None:
            values[b.lifecycle_state] = int(self.lifecycle.state)
        if b.fault_code is not None:
            values[b.fault_code] = int(self.lifecycle.fault_code)
        if b.tracking_error is not None:
            lo, hi = b.tracking_error_range_m
            values[b.tracking_error.signal] = b.tracking_error.to_dbc(max(lo, min(hi, self.last_error_m)))
        if b.overrun_count is not None:
            values[b.overrun_count] = min(self.overruns, b.overrun_max)
        return self.codec.encode(b.status_message, values)

    def sensors_stale(self, now_s: float) -> str | None:
        """Why the sensors are not fresh enough to start on (no frame yet, or older than the stale timeout), or None."""
        pressures = self._pressure_names
        for name, t in ((self.encoder_message, self.encoder_time_s), (pressures, self.pressure_time_s)):
            if t is None:
                return f"no {name} frame received yet"
            if now_s - t > self.stale_s:
                return f"{name} {(now_s - t) * 1e3:.1f} ms old (limit {self.stale_s * 1e3:g} ms)"
        return None

    def snapshot(self, now_s: float) -> dict:
        """The state a person asks for while it runs (`hil ctl status`): lifecycle, sensors, reference, command,
        counts; rounded for reading (mm, bar, V, ms)."""
        active = self.lifecycle.state is State.ACTIVE
        x = self._x_m
        faults = self.lifecycle.faults
        stopping = active and math.isfinite(self.stop_at_s)
        return {
            "auto_start": self.auto_start,
            "listen_only": self.cfg.daemon.listen_only,
            "fault_reason": faults[-1].reason if self.lifecycle.state is State.FAULT else None,
            "faults": [f.as_dict() for f in faults],
            "stopping": {"rest_mm": round(self.reference.rest_m * 1e3, 3),
                         "at_rest_in_s": round(self.stop_at_s - self.samples_active * self.period_s, 4)}
                        if stopping else None,
            "sensors": {"fresh": self.sensors_stale(now_s) is None,
                        "encoder_age_ms": _age_ms(self.encoder_time_s, now_s),
                        "pressure_age_ms": _age_ms(self.pressure_time_s, now_s), "stale_timeout_ms": self.stale_s * 1e3},
            "position_mm": None if x is None else round(x * 1e3, 4),
            "reference_mm": round(self.last_reference_m * 1e3, 4) if active else None,
            "error_mm": round(self.last_error_m * 1e3, 4) if active else None,
            "p1_bar": round(self.p1_Pa / BAR_Pa, 3),
            "p2_bar": round(self.p2_Pa / BAR_Pa, 3),
            "command_V": round(self.last_command_V, 4) if self.last_command_enabled else 0.0,
            "enabled": self.last_command_enabled,
            "spool_feedback_V": self.spool_feedback_V,
            "uptime_s": round(now_s - self.start_s, 3),
            "counts": {"received": dict(self.codec.accepted), "rejected": self.codec.rejected_counts(),
                       "overruns": self.overruns, "missed_samples": self.missed_samples},
        }

    def sensor_line(self) -> str:
        """The newest sensor values and the frame counts, for a person watching a listen-only run."""
        x = self._x_m * 1e3 if self._x_m is not None else float("nan")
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
            "slew_limited_steps": self.slew_limited_steps,
            "superseded_commands": self.superseded_commands,
            "gap_rejections": self.gap_rejections,
            "valve_timeouts_seen": self.valve_timeouts_seen,
            "overruns": self.overruns,
            "deadline_misses": self.deadline_misses,
            "late_commands": self.late_commands,
        }


def _age_ms(t_s: float | None, now_s: float) -> float | None:
    return None if t_s is None else round((now_s - t_s) * 1e3, 3)
