"""The daemon's core: frame -> decoded sample -> estimate -> control law -> command frame.

No bus and no clock inside: the caller passes each received frame with its arrival time (monotonic
seconds) and sends what comes back, so the same object runs live (`hil run`), in lock-step and in
replay.  Its time base and why ``now_s`` is the arrival time: docs/architecture.md, "The daemon core".
"""
from __future__ import annotations

import logging
import math
from collections.abc import Callable

import can

from hil.codec import Codec
from hil.process_config import DaemonConfig
from hil.control.law import Controller
from hil.control.estimator import VelocityEstimator
from hil.daemon import views
from hil.daemon.inputs import SensorInputs
from hil.daemon.lifecycle import FaultCode, Lifecycle, State
from hil.daemon.output import CommandOutput
from hil.daemon.supervisor import Fault, Supervisor
from hil.daemon.timebase import EncoderTimebase
from hil.daemon.tuning import Tuner
from hil.metrics import TrackingRecord
from hil.codec.binding import SignalBinding
from hil.codec.signals import SignalMap
from hil.control.catch_up import step_through_gap
from hil.control.rate_limit import RateLimiter
from hil.control.profiles import make_profile
from hil.control.reference import Reference, StopRamp

__all__ = ["WATCHED", "DaemonCore"]

log = logging.getLogger(__name__)

#: the states in which the watchdogs and the sensor checks run (bus open, valve zero or closed loop)
WATCHED = frozenset((State.INACTIVE, State.ACTIVE))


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
        #: real time: the encoder counter unwrapped and checked against arrival times (lock-step time is the
        #: counter alone)
        self._real_time = not cfg.lockstep
        self.rate_limiter = RateLimiter(cfg.limits.command_slew_V_per_s, self.period_s)
        #: lock-step: sensor frames that came again byte for byte (the emulator asking for the instant's answer
        #: again, hil.daemon docs): answered, never decoded twice
        self.lockstep_repeats = 0
        #: the command frame answered again to a repeat (lock-step), identical to one sent before: a runner
        #: sends it but counts it apart (not in commands_sha256), as replay does
        self.retransmitted: can.Message | None = None
        #: lock-step only: {(ID, extended): the payload of the last accepted frame} of each sensor message
        self._last_payload: dict[tuple[int, bool], bytearray] | None = None if self._real_time else {}
        self.superseded_commands = 0  # control steps run on queued samples whose command was not sent (a stall)
        geo = cfg.controller.geometry
        self._a1, self._a2 = geo.area_cap_m2, geo.area_rod_m2
        self.estimator = VelocityEstimator.for_config(cfg.controller, cfg.estimator)
        self.tuner = Tuner(cfg.controller.tuning, controller)  # gains changed live (hil ctl set), logged per step
        #: the reference's profile (trajectory.profile, else eq (35)), and the positions it spans (an operator
        #: stop rests inside them)
        self.profile = make_profile(cfg.trajectory)
        self._envelope_m = self.profile.envelope_m()
        self.lifecycle = Lifecycle()
        self._wire(cfg.signals, codec)
        self.supervisor = Supervisor(cfg.limits, d, lockstep=cfg.lockstep, period_s=self.period_s,
                                     accel_noise_m_s2=cfg.estimator.accel_noise_m_s2,
                                     encoder_message=self.encoder_message, pressure_names=self.inputs.pressure_names)
        self.stale_s = self.supervisor.stale_s
        #: a gap longer than the stale timeout: the estimator starts again from the sample
        self._reacquire_periods = max(1, int(self.stale_s / self.period_s))
        self.timebase = EncoderTimebase(self.period_s, self._counter_modulus, ahead_s=d.stall_detect_s,
                                        predicted_m=self.estimator.predicted_m,
                                        fault_bound_m=self.supervisor.disagreement_bound_m,
                                        reacquire_periods=self._reacquire_periods)
        self.start_s = 0.0
        self.finished = False
        #: go active by itself once the sensors are fresh; an operator command (hil ctl) turns this off for good
        self.auto_start = d.auto_start and not d.listen_only
        self.stop_at_s = math.inf  # operator stop: when (reference time) the stop ramp is at rest
        self.deadline_misses = 0  # timer trigger: deadlines that passed without their control step
        self.late_commands = 0    # commands sent more than a period after the frame that triggered them
        self.missed_samples = 0
        #: encoder periods by the counter since the first sample: lock-step's clock, and the count real time's
        #: timebase holds the counter against
        self.sample_periods = 0
        #: the frames out; its window of commands sent is the supervisor's valve check's
        self.output = CommandOutput(self.binding, codec, self.supervisor.u_window_V)
        self._reset_inputs()  # the encoder's newest values and the reference
        #: the state the run ended in, before :meth:`shutdown` finalised it
        self.state_at_stop: State | None = None
        self.tracking = TrackingRecord(keep_steps=keep_steps)  # the active phase's figures (and steps, if kept)
        self.t_s, self.x_m, self.xd_m, self.u_V = self.tracking.t_s, self.tracking.x_m, self.tracking.xd_m, self.tracking.u_V
        self.last_t_s = 0.0

    def _wire(self, smap: SignalMap, codec: Codec) -> None:
        """The signal map's binding (hil.codec.binding) as the attributes the per-frame path reads."""
        self.signals, self.binding = smap, b = smap, SignalBinding(smap, codec)
        self.encoder_message, self.command_message = b.encoder_message, b.command_message
        self.status_message_name = b.status_message
        self._position = b.position
        self._position_valid, self._sensor_error = b.position_valid, b.sensor_error
        self._counter, self._counter_modulus = b.encoder_counter, b.counter_modulus
        self._encoder_key = codec.key(self.encoder_message)
        self.inputs = SensorInputs(b)  # the pressures and the spool feedback
        self._pressure_frames, self._health = self.inputs.pressure_frames, self.inputs.health_checks
        self.sensor_keys, self.receive_ids = b.sensor_keys, b.daemon_receives
        #: sensor frames that carry a counter (E2E, or the encoder's sequence): one byte for byte the last is the
        #: same instant sent again; a frame without one may repeat its payload (steady pressures) and is new
        self._numbered_keys = {codec.key(n) for n in (b.encoder_message, *b.pressure_messages)
                               if codec.has_counter(n) or (n == b.encoder_message and b.encoder_counter is not None)}

    def _reset_inputs(self) -> None:
        self.encoder_time_s: float | None = None
        self.last_counter: int | None = None
        self.fresh_frames = 0
        self.samples_active = 0
        self.reference: Reference | None = None
        self.last_error_m = 0.0
        self.last_reference_m = 0.0  # x_d of the last active step, m
        self.last_command_V = 0.0    # u of the last active step, V
        self._position_m: float | None = None  # the newest encoder position
        self._pending_steps = 0
        self._update_periods = 1  # the periods the estimator's last update predicted over
        self._x_hat = self._v_hat = 0.0
        self._x_law_m = self._v_law_m_s = 0.0  # the estimate the law last stepped on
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
        if self.output.enabled or self.output.time_s is None:
            out.append(self.command_frame(0.0, now_s))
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
        self.rate_limiter.reset()  # the valve was at zero: the first command ramps from there
        self._x_law_m, self._v_law_m_s = self._x_hat, self._v_hat  # where the law's catch-up starts from
        self.reference = Reference(self.profile, start_m=x_start_m, ramp_s=self.cfg.trajectory.ramp_s)
        self.samples_active = 0
        self.stop_at_s = math.inf

    def stop(self) -> StopRamp:
        """Operator stop: the reference comes to rest from where it is now; at rest, zero valve and inactive."""
        lim = self.cfg.limits
        ramp = StopRamp.from_reference(self.reference, self.samples_active * self.period_s, self._envelope_m,
                                       duration_s=self.cfg.daemon.stop_ramp_s,
                                       limits_m=(lim.position_min_m, lim.position_max_m))
        self.reference, self.stop_at_s = ramp, ramp.end_s - 1e-9  # the tolerance of a sum of periods
        return ramp

    @property
    def position_m(self) -> float | None:
        """The newest accepted encoder position (None before the first)."""
        return self._position_m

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
        command of the newest sample (a frame built and dropped would advance the E2E counter).

        Lock-step: a sensor frame with a counter (E2E or the encoder's sequence) byte for byte the last accepted
        one of its message is the emulator sending the instant again (no answer reached it): not decoded twice
        (no step, no repeat rejection; a frame without a counter may repeat its payload and is taken); the
        encoder's is answered with the command frame of that instant again, the same frame (its alive counter
        too: a retransmission, which the emulator takes once; :attr:`retransmitted` is that frame)."""
        payloads, key = self._last_payload, (msg.arbitration_id, bool(msg.is_extended_id))
        # lock-step, a sensor frame with a counter: its payload is kept (the next one may repeat it)
        numbered = payloads is not None and not msg.is_error_frame and key in self._numbered_keys
        if numbered and payloads.get(key) == msg.data:
            self.lockstep_repeats += 1
            last = self.output.last
            if key != self._encoder_key or not transmit or last is None:
                return None
            self.retransmitted = last
            return last
        decoded = self.codec.decode(msg)
        if decoded is None:
            if not msg.is_error_frame and key in self.sensor_keys:
                self._e2e_reject(now_s)
                if payloads is not None and transmit and self.lifecycle.state is State.FAULT \
                        and key == self._encoder_key:
                    return self._answer_rejected(msg, now_s)
            return None
        if numbered:
            payloads[key] = msg.data
        name, sig = decoded
        if name in self._health and self.lifecycle.state in WATCHED:
            self._latch(now_s, self.inputs.health(name, sig))
        chambers = self._pressure_frames.get(name)
        if chambers is not None:
            self._latch(now_s, self.inputs.pressures(name, chambers, sig, now_s))
            if name != self.encoder_message:  # else the pressures ride in the encoder frame (one CAN FD frame)
                return None
        if name == self.encoder_message:
            return self._step(sig, now_s, transmit)
        if name == self.inputs.feedback_message:
            if self.inputs.spool(sig):  # the amplifier zeroed the spool itself: no stuck valve
                self.supervisor.spool_off_frames = 0
            elif self.lifecycle.state is State.ACTIVE:
                self._latch(now_s, self.supervisor.valve(name, self.inputs.spool_feedback_V, self.output.u_sent_V))
        return None

    def _answer_rejected(self, msg: can.Message, now_s: float) -> can.Message | None:
        """Lock-step, latched: a rejected encoder frame is answered all the same, zero and disabled, echoing the
        counter it carries, so that simulated time goes on (the emulator sends a rejected instant again until
        answered: a counter stuck for 0.5 s of simulated time held the run for the wall-clock stale timeout).
        The valve is in its safe state whatever the frame said; an echo that matches nothing is ignored."""
        counter = self.codec.counter_in(msg) if self._counter is not None else None
        if counter is None:
            return None
        self.last_counter = counter
        self.samples_active += 1  # the run's clock goes on with the emulator's: it still ends at duration_s
        self._run_over(self.samples_active * self.period_s)
        return self.command_frame(0.0, now_s)

    def _latch(self, now_s: float, fault: Fault | None) -> None:
        if fault is not None:
            self.fault(now_s, *fault)

    def _e2e_reject(self, now_s: float) -> None:
        """A sensor frame the codec rejected (or the counter check below): to the supervisor's E2E window, with
        when the last frame of that message arrived (a gap may explain a counter step).  The window counts in
        the run's clock: the arrival time in real time, the sample clock in lock-step (where a rejected frame
        is sent again for the same instant, so wall time between rejections is the emulator's resend wait)."""
        name, reason = self.codec.last_rejection
        if not self._real_time:
            self._latch(now_s, self.supervisor.e2e_reject(self.sample_periods * self.period_s, reason, None,
                                                          self.rejected_text))
            return
        last = self.encoder_time_s if name == self.encoder_message else self.inputs.arrival_s(name)
        self._latch(now_s, self.supervisor.e2e_reject(now_s, reason, last, self.rejected_text))

    def rejected_text(self) -> str:
        """The rejections so far, for a person: ``"message/reason: n, ..."`` or ``"none"``."""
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
                steps = self.timebase.unwrapped(steps, x, now_s, self.encoder_time_s, self.sample_periods)
                if not self.timebase.plausible(steps, now_s, self.encoder_time_s, self.sample_periods):
                    # ignored as if lost: the next frame's counter step counts from the last accepted one
                    self.codec.reject(self.encoder_message, "counter_ahead")
                    self._e2e_reject(now_s)
                    return None
            steps = steps or 1
        if counter is not None:
            self.last_counter = counter
        self.missed_samples += steps - 1
        self.sample_periods += steps
        self.encoder_time_s = now_s
        self._pending_steps += steps
        self._position_m = x
        inp = self.inputs
        if self.lifecycle.state in WATCHED:
            valid, error = self._position_valid, self._sensor_error
            status = self._encoder_status(sig) if (valid is not None and not sig[valid]) or \
                (error is not None and sig[error]) else None
            self._latch(now_s, self.supervisor.sensors(status, x, inp.p1_Pa, inp.p2_Pa, inp.pressure_time_s, now_s))
        if steps > self._reacquire_periods:
            # longer than the stale timeout without a sample (possible only while inactive, or latched): the
            # held-force prediction means nothing that far; the estimate starts again from this sample
            self.estimator.reset()
        self._update_periods = steps
        self._x_hat, self._v_hat = self.estimator.update(x, self._a1 * inp.p1_Pa - self._a2 * inp.p2_Pa, steps)
        return self.control(now_s, transmit) if self.step_on_encoder else None

    def _encoder_status(self, sig: dict[str, float]) -> str:
        """Why the encoder's own flags say its sample is bad: the flags that do, with the raw values they hold."""
        valid, error = self._position_valid, self._sensor_error
        bad = [f"{k} = {int(sig[k])}" for k, is_bad in ((valid, valid is not None and not sig[valid]),
                                                        (error, error is not None and sig[error])) if is_bad]
        return f"{self.encoder_message}: {' and '.join(bad)}"

    def on_deadline(self, now_s: float, missed: int = 0) -> can.Message | None:
        """The timer trigger's deadline at ``now_s``, ``missed`` earlier ones passed without a step (counted):
        one control step on the newest sample, its command frame."""
        self.deadline_misses += missed
        return self.control(now_s)

    def control(self, now_s: float, transmit: bool = True) -> can.Message | None:
        """One control step on the newest encoder sample; its command frame, unless ``transmit`` is False."""
        x = self._position_m
        if x is None:
            return None
        steps, self._pending_steps = self._pending_steps, 0
        state = self.lifecycle.state
        inp = self.inputs
        u = 0.0
        if state is State.INACTIVE:
            if inp.pressure_time_s is not None:  # the law needs both chambers' pressures
                self.fresh_frames += 1
            if self.auto_start and self.fresh_frames >= self.cfg.daemon.activate_after_frames:
                self.activate(x)
                self.active_since_s = now_s
                steps, state = 0, State.ACTIVE
        if self.tuner.busy:
            self.tuner.on_step(self.samples_active, state is State.ACTIVE)
        if state is State.ACTIVE:
            if steps > 1:
                step_through_gap(self.controller.step, self.reference.sample, (self._x_law_m, self._v_law_m_s),
                                 (self._x_hat, self._v_hat), inp.p1_Pa, inp.p2_Pa, self.samples_active, steps,
                                 self.period_s)
            self.samples_active += steps
            t = self.last_t_s = self.samples_active * self.period_s
            xd, dxd = self.reference.sample(t)
            u_law = self.controller.step(self._x_hat, self._v_hat, inp.p1_Pa, inp.p2_Pa, xd, dxd)
            self._x_law_m, self._v_law_m_s = self._x_hat, self._v_hat
            u = self.rate_limiter.limit(u_law, steps)
            e = self.last_error_m = x - xd
            self.last_reference_m, self.last_command_V = xd, u
            self.tracking.add(t, x, xd, e, u)
            self._latch(now_s, self.supervisor.step(x, e, self.estimator.innovation_m, self._update_periods, u_law,
                                                    self.rate_limiter.run))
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
        return self.command_frame(u, now_s)

    def command_now(self, now_s: float) -> can.Message:
        """The command of the last control step (after steps run with ``transmit=False``): u of that step
        while active, else zero and disabled."""
        self.superseded_commands -= 1  # the last of them is sent after all
        return self.command_frame(self.last_command_V, now_s)

    def _run_over(self, t_s: float) -> bool:
        """True (and finished) once ``t_s`` of closed loop reached ``duration_s``."""
        if self.duration_s is not None and t_s >= self.duration_s - 1e-9:
            self.finished = True
        return self.finished

    # ------------------------------------------------------------ time passes
    def on_tick(self, now_s: float) -> can.Message | None:
        """Watchdogs between frames; a zero command at once on a fault latched outside a control step,
        then every period while the encoder is silent.  A watchdog that would fire first asks
        :attr:`frame_waiting`: a frame already waiting in the socket is a late daemon, not a silent sensor."""
        if self.lifecycle.state in WATCHED:
            reason = self.supervisor.stale(now_s, self.start_s, self.encoder_time_s, self.inputs.pressure_time_s)
            if reason is not None:
                if self.frame_waiting is not None and self.frame_waiting():
                    return None
                self.fault(now_s, *reason)
        if self.lifecycle.state is not State.FAULT:
            return None
        encoder_silent = self.encoder_time_s is None or now_s - self.encoder_time_s > self.stale_s
        if self.duration_s is not None and (encoder_silent or self.reference is None):
            # no closed-loop samples to count: a run of duration_s ends on the wall clock
            self._run_over(now_s - (self.start_s if self.active_since_s is None else self.active_since_s))
        sent_s = self.output.time_s
        if self.output.enabled:  # latched between control steps (a rejected frame, a status): zero now
            return self.command_frame(0.0, now_s)
        if encoder_silent and (sent_s is None or now_s - sent_s >= self.period_s):
            return self.command_frame(0.0, now_s)
        return None

    def next_tick_s(self, now_s: float) -> float:
        """When on_tick next has something to check (the caller's receive timeout)."""
        return now_s + min(self.period_s, self.stale_s)

    # ------------------------------------------------------------ frames out
    def command_frame(self, u_V: float, now_s: float) -> can.Message:
        """The valve command frame: u while active, else zero with the amplifier disabled."""
        return self.output.command(u_V, self.lifecycle.state is State.ACTIVE, self.last_counter, now_s)

    def status_message(self) -> can.Message | None:
        """The controller status frame; None when the signal map has no status message."""
        return self.output.status(self.lifecycle, self.last_error_m, self.overruns)

    def snapshot(self, now_s: float) -> dict:
        """The state a person asks for while it runs (`hil ctl status`): :func:`hil.daemon.views.snapshot`."""
        return views.snapshot(self, now_s)

    def sensor_line(self) -> str:
        """The newest sensor values and frame counts, for a listen-only run: :func:`hil.daemon.views.sensor_line`."""
        return views.sensor_line(self)

    # ---------------------------------------------------------------- results
    def summary(self) -> dict:
        """The run's figures (tracking bands, faults, counts): :func:`hil.daemon.views.summary`."""
        return views.summary(self)
