"""The daemon core in process: the real codec, estimator, law and watchdogs, frames in and out, no bus."""
from __future__ import annotations

from dataclasses import replace

import can
import pytest

from hil.codec import Codec
from hil.process_config import load_daemon_config
from hil.daemon.lifecycle import FaultCode, State
from tests.inproc import run_inproc


@pytest.fixture(scope="module")
def daemon_cfg():
    return load_daemon_config()


def _with(cfg, law="ardsc", gains="paper"):
    return replace(cfg, controller=replace(cfg.controller, law=law, gains=gains))


@pytest.mark.parametrize("gains, band", [("paper", 0.5), ("tuned", 0.1)])
def test_closed_loop_over_frames_with_quantised_sensors_and_estimated_velocity(daemon_cfg, sim_config, gains, band):
    core, _ = run_inproc(_with(daemon_cfg, gains=gains), sim_config[1], duration_s=15.0)
    s = core.summary()
    assert s["final_state"] == "inactive" and s["faults"] == []  # done: the last command zeroed the valve
    assert -band <= s["steady"]["e_min_mm"] and s["steady"]["e_max_mm"] <= band, s["steady"]
    assert s["missed_samples"] == 0 and core.codec.rejected_total() == 0


def test_same_inputs_give_bit_identical_commands(daemon_cfg, sim_config):
    _, first = run_inproc(daemon_cfg, sim_config[1], duration_s=2.0, noise_Pa=2000.0, seed=7)
    _, again = run_inproc(daemon_cfg, sim_config[1], duration_s=2.0, noise_Pa=2000.0, seed=7)
    _, other = run_inproc(daemon_cfg, sim_config[1], duration_s=2.0, noise_Pa=2000.0, seed=8)
    assert first == again and first != other


def test_inactive_commands_zero_then_activates_with_a_smooth_start(daemon_cfg, sim_config):
    core, commands = run_inproc(daemon_cfg, sim_config[1], duration_s=0.5)
    n = daemon_cfg.daemon.activate_after_frames
    first = [_command(daemon_cfg, p) for p in commands[:n - 1]]
    assert all(sig["SpoolCommand"] == 0 and sig["Enable"] == 0 for sig in first)
    assert _command(daemon_cfg, commands[n])["Enable"] == 1
    assert core.xd_m[0] == core.x_m[0]  # the reference starts where the cylinder stands


def _command(cfg, payload: bytes) -> dict:
    """Signals of a ValveCommand payload (E2E not checked: only the values matter here)."""
    codec = Codec(cfg.dbc_path, e2e={"ValveCommand": False})
    return codec.decode(can.Message(arbitration_id=0x100, data=payload, is_extended_id=False))[1]


def test_corrupted_crc_frames_are_counted_then_fault_with_zero_command(daemon_cfg, sim_config):
    limit = daemon_cfg.daemon.e2e_fault_count

    def corrupt(k, frame):
        if 100 <= k < 100 + limit and frame.arbitration_id == 0x110:
            data = bytearray(frame.data)
            data[3] ^= 0x01
            frame.data = data
        return frame

    core, commands = run_inproc(daemon_cfg, sim_config[1], max_steps=300, mangle=corrupt)
    assert core.codec.rejected[("EncoderPosition", "crc")] == limit
    assert core.state is State.FAULT and core.lifecycle.fault_code is FaultCode.E2E_ERRORS
    assert "EncoderPosition/crc: 5" in core.lifecycle.faults[0].reason
    last = _command(daemon_cfg, commands[-1])
    assert last["SpoolCommand"] == 0 and last["Enable"] == 0


def test_one_lost_encoder_frame_rides_through(daemon_cfg, sim_config):
    core, _ = run_inproc(daemon_cfg, sim_config[1], max_steps=400,
                         mangle=lambda k, f: None if k == 200 and f.arbitration_id == 0x110 else f)
    assert core.state is State.ACTIVE
    assert core.codec.rejected.get(("EncoderPosition", "counter_skip"), 0) == 1  # the frame after the gap
    assert core.missed_samples == 2  # the lost frame and the rejected one after it; time still advances


def test_stale_encoder_faults_on_tick_and_commands_zero(daemon_cfg, sim_config):
    cfg = replace(daemon_cfg, lockstep=False, daemon=replace(daemon_cfg.daemon, stale_timeout_s=0.005))
    from hil.codec import Codec
    from hil.control import make_controller
    from hil.daemon.core import DaemonCore
    core = DaemonCore(cfg, Codec(cfg.dbc_path), make_controller(cfg.controller))
    core.start(0.0)
    emu = Codec(cfg.dbc_path)
    core.on_frame(emu.encode("CylinderPressures", {"P1": 30, "P2": 60, "P1Valid": 1, "P2Valid": 1}), 0.0)
    assert core.on_frame(emu.encode("EncoderPosition", {"Position": 0.0, "PositionValid": 1}), 0.0) is not None
    assert core.on_tick(0.004) is None and core.state is State.INACTIVE
    asked = []
    core.frame_waiting = lambda: asked.append(True) or len(asked) == 1  # a frame waits, the first time only
    assert core.on_tick(0.005) is None and asked == []                    # at the limit: nothing to ask
    assert core.on_tick(0.0050004) is None and core.state is State.INACTIVE  # the waiting frame: no fault
    cmd = core.on_tick(0.0050004)
    assert core.state is State.FAULT and core.lifecycle.fault_code is FaultCode.STALE_ENCODER
    assert cmd is not None
    sig = _command(cfg, bytes(cmd.data))
    assert sig["SpoolCommand"] == 0 and sig["Enable"] == 0
    # what happened, in one line, and a reading never shown as if it were the limit
    assert "no valid EncoderPosition frame arrived for 5.0004 ms (limit 5 ms, daemon.stale_timeout_s)" \
        in core.lifecycle.faults[0].reason


def test_ms_beyond_shows_enough_decimals_to_exceed_the_limit():
    from hil.units import ms_beyond
    assert ms_beyond(0.0071, 0.005) == "7.1 ms"
    assert ms_beyond(0.0050004, 0.005) == "5.0004 ms"
    assert ms_beyond(0.00501, 0.005) == "5.01 ms"


@pytest.mark.parametrize("signals, code", [
    ({"Position": 0.315, "PositionValid": 1}, FaultCode.POSITION_LIMIT),
    ({"Position": 0.0, "PositionValid": 0}, FaultCode.SENSOR_STATUS),
])
def test_sensor_checks_latch_a_fault(daemon_cfg, signals, code):
    from hil.codec import Codec
    from hil.control import make_controller
    from hil.daemon.core import DaemonCore
    core = DaemonCore(daemon_cfg, Codec(daemon_cfg.dbc_path), make_controller(daemon_cfg.controller))
    core.start(0.0)
    emu = Codec(daemon_cfg.dbc_path)
    core.on_frame(emu.encode("CylinderPressures", {"P1": 30, "P2": 60, "P1Valid": 1, "P2Valid": 1}), 0.0)
    core.on_frame(emu.encode("EncoderPosition", signals), 0.0)
    assert core.state is State.FAULT and core.lifecycle.fault_code is code
    # the source recovers; the fault stays latched
    core.on_frame(emu.encode("CylinderPressures", {"P1": 30, "P2": 60, "P1Valid": 1, "P2Valid": 1}), 0.001)
    core.on_frame(emu.encode("EncoderPosition", {"Position": 0.0, "PositionValid": 1}), 0.001)
    assert core.state is State.FAULT


def test_the_encoder_flags_fault_names_the_flags_that_are_bad_with_their_values(daemon_cfg):
    from hil.control import make_controller
    from hil.daemon.core import DaemonCore
    core = DaemonCore(daemon_cfg, Codec(daemon_cfg.dbc_path), make_controller(daemon_cfg.controller))
    core.start(0.0)
    emu = Codec(daemon_cfg.dbc_path)
    core.on_frame(emu.encode("CylinderPressures", {"P1": 30, "P2": 60, "P1Valid": 1, "P2Valid": 1}), 0.0)
    core.on_frame(emu.encode("EncoderPosition", {"Position": 0.0, "PositionValid": 0, "SensorError": 1}), 0.0)
    assert core.lifecycle.faults[0].reason == "EncoderPosition: PositionValid = 0 and SensorError = 1"


def test_a_status_signal_of_the_health_section_latches_sensor_status_naming_its_value(daemon_cfg):
    """vccs.yaml's health rule: CylinderPressures.PressureState healthy when OK (0); 3 is OPEN_CIRCUIT."""
    from hil.control import make_controller
    from hil.daemon.core import DaemonCore
    core = DaemonCore(daemon_cfg, Codec(daemon_cfg.dbc_path), make_controller(daemon_cfg.controller))
    core.start(0.0)
    emu = Codec(daemon_cfg.dbc_path)
    ok = {"P1": 30, "P2": 60, "P1Valid": 1, "P2Valid": 1}
    core.on_frame(emu.encode("CylinderPressures", {**ok, "PressureState": 0}), 0.0)
    core.on_frame(emu.encode("EncoderPosition", {"Position": 0.0, "PositionValid": 1}), 0.0)
    assert core.state is State.INACTIVE
    core.on_frame(emu.encode("CylinderPressures", {**ok, "PressureState": 3}), 0.001)
    assert core.state is State.FAULT and core.lifecycle.fault_code is FaultCode.SENSOR_STATUS
    assert core.lifecycle.faults[0].reason == \
        "CylinderPressures.PressureState = 3 (OPEN_CIRCUIT): healthy when 0 (OK)"


def test_health_rules_by_value_set_and_by_fault_mask(daemon_cfg):
    from hil.codec.binding import SignalBinding
    from hil.codec.signals import HealthRule
    smap = replace(daemon_cfg.signals, health=(
        HealthRule("CylinderPressures", "PressureState", ok=[0, "DRIFT"]),))
    (check,) = SignalBinding(smap, Codec(daemon_cfg.dbc_path)).health["CylinderPressures"]
    assert [check.bad(raw) for raw in (0, 5, 1, 200)] == [False, False, True, True]
    assert check.reason("CylinderPressures", 200) == \
        "CylinderPressures.PressureState = 200: healthy when 0 (OK), 5 (DRIFT)"
    smap = replace(daemon_cfg.signals, health=(HealthRule("CylinderPressures", "PressureState", fault_mask=0x0C),))
    (check,) = SignalBinding(smap, Codec(daemon_cfg.dbc_path)).health["CylinderPressures"]
    assert [check.bad(raw) for raw in (0, 3, 4, 8, 0xF3)] == [False, False, True, True, False]
    assert check.healthy == 0 and check.reason("CylinderPressures", 4) == \
        "CylinderPressures.PressureState = 4 (SHORT_CIRCUIT): fault bits 0x0c"


def test_timer_trigger_steps_on_control_not_on_the_frame(daemon_cfg):
    from hil.control import make_controller
    from hil.daemon.core import DaemonCore
    cfg = replace(daemon_cfg, daemon=replace(daemon_cfg.daemon, trigger="timer"))
    core = DaemonCore(cfg, Codec(cfg.dbc_path), make_controller(cfg.controller))
    core.start(0.0)
    emu = Codec(daemon_cfg.dbc_path)
    assert core.on_deadline(0.0) is None  # no sample yet: nothing to command
    core.on_frame(emu.encode("CylinderPressures", {"P1": 30, "P2": 60, "P1Valid": 1, "P2Valid": 1}), 0.0)
    assert core.on_frame(emu.encode("EncoderPosition", {"Position": 0.0, "PositionValid": 1}), 0.0) is None
    cmd = core.on_deadline(0.0005)
    assert cmd is not None and _command(daemon_cfg, bytes(cmd.data))["Enable"] == 0


def _active_core(cfg, **limits):
    """A core fed 20 quiet samples at x = 0: active, ready for a test frame."""
    from hil.control import make_controller
    from hil.daemon.core import DaemonCore
    cfg = replace(cfg, limits=replace(cfg.limits, **limits))
    core = DaemonCore(cfg, Codec(cfg.dbc_path), make_controller(cfg.controller))
    core.start(0.0)
    emu = Codec(cfg.dbc_path)
    t = 0.0
    while core.state is not State.ACTIVE:
        core.on_frame(emu.encode("CylinderPressures", {"P1": 29.593, "P2": 60.407, "P1Valid": 1, "P2Valid": 1}), t)
        core.on_frame(emu.encode("EncoderPosition", {"Position": 0.0, "PositionValid": 1}), t)
        t += 0.001
    return core, emu, t


def _feed(core, emu, t, x):
    core.on_frame(emu.encode("CylinderPressures", {"P1": 29.593, "P2": 60.407, "P1Valid": 1, "P2Valid": 1}), t)
    return core.on_frame(emu.encode("EncoderPosition", {"Position": x, "PositionValid": 1}), t)


def _lockstep_core(cfg):
    core, emu, t = _active_core(replace(cfg, lockstep=True))
    assert core.supervisor.stale_key == "daemon.lockstep_stale_timeout_s"
    return core, emu, t


def test_lockstep_a_frame_sent_again_is_answered_again_not_rejected(daemon_cfg):
    """The emulator sends an instant again byte for byte when no answer reached it: the command of that
    instant again (same value, same echo), no second step, no repeat rejection."""
    core, emu, t = _lockstep_core(daemon_cfg)
    pressures = emu.encode("CylinderPressures", {"P1": 29.593, "P2": 60.407, "P1Valid": 1, "P2Valid": 1})
    encoder = emu.encode("EncoderPosition", {"Position": 0.0002, "PositionValid": 1})
    assert core.on_frame(pressures, t) is None
    first = core.on_frame(encoder, t)
    steps = core.samples_active
    assert core.on_frame(pressures, t + 10.0) is None
    again = core.on_frame(encoder, t + 10.0)
    # the same frame, its alive counter too: a retransmission (the emulator takes it once, the runner hashes
    # it once)
    assert again is first and core.retransmitted is again
    assert _command(daemon_cfg, bytes(again.data))["Enable"] == 1 and _command(daemon_cfg, bytes(again.data))[
        "SpoolCommand"] != 0
    assert core.samples_active == steps and core.lockstep_repeats == 2 and core.codec.rejected == {}
    assert _feed(core, emu, t + 10.001, 0.0002) is not None and core.samples_active == steps + 1


@pytest.mark.parametrize("lockstep", [True, False])
def test_the_e2e_window_counts_in_the_clock_of_the_run(daemon_cfg, lockstep):
    """Five corrupt encoder frames 10 s of wall time apart: in lock-step they are one instant sent again
    (simulated time stands still): e2e_errors at the fifth; in real time they are 40 s apart: no fault."""
    core, emu, t = (_lockstep_core if lockstep else _active_core)(daemon_cfg)
    for i in range(daemon_cfg.daemon.e2e_fault_count):
        bad = emu.encode("EncoderPosition", {"Position": 0.0, "PositionValid": 1})
        bad.data[0] ^= 0xFF
        core.on_frame(bad, t + 10.0 * i)
    assert core.codec.rejected == {("EncoderPosition", "crc"): daemon_cfg.daemon.e2e_fault_count}
    if lockstep:
        assert core.lifecycle.fault_code is FaultCode.E2E_ERRORS
        assert "within 1 s of simulated time" in core.lifecycle.faults[0].reason
        # latched: a rejected encoder frame is answered too (zero, disabled, its counter echoed), so that the
        # emulator's simulated time goes on
        bad = emu.encode("EncoderPosition", {"Position": 0.0, "PositionValid": 1})
        bad.data[0] ^= 0xFF
        answer = _command(daemon_cfg, bytes(core.on_frame(bad, t + 60.0).data))
        assert (answer["Enable"], answer["SpoolCommand"]) == (0, 0)
        assert answer["EncoderCounterEcho"] == bad.data[1] & 0x0F
    else:
        assert core.state is State.ACTIVE and core.lifecycle.faults == []


@pytest.mark.parametrize("limits, x, code, names", [
    ({"tracking_error_max_m": 0.002}, 0.003, FaultCode.TRACKING_ERROR, "limits.tracking_error_max_m"),
    ({"estimator_disagreement_max_m": 1e-4}, 0.0015, FaultCode.ESTIMATOR_DISAGREEMENT,
     "limits.estimator_disagreement_max_m"),
    ({"command_max_V": 0.5}, 0.0008, FaultCode.COMMAND_LIMIT, "limits.command_max_V"),
])
def test_safety_limits_trip_name_the_limit_and_zero_the_valve(daemon_cfg, limits, x, code, names):
    core, emu, t = _active_core(daemon_cfg, **limits)
    cmd = _feed(core, emu, t, x)  # a 0.8-3 mm encoder jump while tracking from rest
    assert core.state is State.FAULT and core.lifecycle.fault_code is code, core.lifecycle.faults
    assert names in core.lifecycle.faults[0].reason
    sig = _command(daemon_cfg, bytes(cmd.data))
    assert sig["SpoolCommand"] == 0 and sig["Enable"] == 0


def test_slew_limit_ramps_the_command_and_faults_only_when_it_holds_on(daemon_cfg):
    """A rate limiter, as an amplifier's ramp: an encoder jump makes the law ask for a step; the command moves
    0.1 V a period (100 V/s) towards it, and only a limiter engaged 3 steps running latches command_slew."""
    core, emu, t = _active_core(daemon_cfg, command_slew_V_per_s=100.0, command_slew_fault_steps=3)
    before = core.last_command_V
    sent = []
    for k in range(3):
        cmd = _feed(core, emu, t + 0.001 * k, 0.0008)
        sent.append(_command(daemon_cfg, bytes(cmd.data)))
        if k < 2:
            assert core.state is State.ACTIVE and sent[-1]["Enable"] == 1
            assert abs(sent[-1]["SpoolCommand"] - before) <= 0.1 * (k + 1) + 1e-3  # 0.001 V steps on the wire
    assert core.rate_limiter.limited_steps == 3
    assert core.state is State.FAULT and core.lifecycle.fault_code is FaultCode.COMMAND_SLEW
    assert "engaged 3 steps running" in core.lifecycle.faults[0].reason
    assert sent[-1]["SpoolCommand"] == 0 and sent[-1]["Enable"] == 0


def test_shipped_limits_hold_in_a_clean_run(daemon_cfg, sim_config):
    core, _ = run_inproc(daemon_cfg, sim_config[1], duration_s=6.0)
    assert core.lifecycle.faults == []


def test_listen_only_decodes_and_sends_nothing(daemon_cfg):
    """A listen-only runner on a virtual bus: sensor frames decoded, not one frame transmitted, never active."""
    import signal
    import threading
    import time

    from hil.transport.bus import open_bus
    from hil.control import make_controller
    from hil.daemon.core import DaemonCore
    from hil.daemon.runner import BusRunner
    # a thread plays the sensors with sleep(): a loaded machine may stretch a gap beyond 5 ms,
    # which is not what this test is about
    cfg = replace(daemon_cfg, daemon=replace(daemon_cfg.daemon, listen_only=True, stale_timeout_s=1.0))
    channel = {"interface": "virtual", "channel": "listen-only-test"}
    core = DaemonCore(cfg, Codec(cfg.dbc_path), make_controller(cfg.controller))
    runner = BusRunner(core, open_bus(channel, core.receive_ids))
    sensors = can.Bus(**channel)
    watcher = can.Bus(**channel, can_filters=[{"can_id": 0x100, "can_mask": 0x7FF}, {"can_id": 0x210, "can_mask": 0x7FF}])
    emu = Codec(cfg.dbc_path)

    def play():
        for _ in range(300):
            sensors.send(emu.encode("CylinderPressures", {"P1": 30, "P2": 60, "P1Valid": 1, "P2Valid": 1}))
            sensors.send(emu.encode("EncoderPosition", {"Position": 0.01, "PositionValid": 1}))
            time.sleep(0.001)
        runner._stop_signal = signal.SIGTERM

    player = threading.Thread(target=play)
    player.start()
    assert runner.run() == 0
    player.join()
    seen = [watcher.recv(0.05) for _ in range(3)]
    sensors.shutdown()
    watcher.shutdown()
    s = runner.summary()
    assert seen == [None, None, None] and s["frames"]["sent"] == {} and s["suppressed"] > 0
    assert s["frames"]["received"]["EncoderPosition"] >= 250 and s["faults"] == []
    assert "x 10.000 mm" in core.sensor_line() and core.state is State.FINALIZED and core.t_s == []


# ------------------------------------------------------------ time on an ordinary machine

def _real_time_core(daemon_cfg):
    from hil.control import make_controller
    from hil.daemon.core import DaemonCore
    cfg = replace(daemon_cfg, lockstep=False)
    core = DaemonCore(cfg, cfg.make_codec(), make_controller(cfg.controller))
    core.start(0.0)
    return core, Codec(cfg.dbc_path)


def _sample(core, emu, t, *, send=True):
    """One instant of the emulator at ``t``: pressures and encoder frames built; fed to the core when sent
    (a frame built and not sent is lost on the wire: its alive counter advanced)."""
    frames = [emu.encode("CylinderPressures", {"P1": 29.593, "P2": 60.407, "P1Valid": 1, "P2Valid": 1}),
              emu.encode("EncoderPosition", {"Position": 0.0, "PositionValid": 1})]
    if send:
        for f in frames:
            core.on_frame(f, t)


def test_a_gap_of_more_than_a_counter_turn_is_unwrapped_by_the_arrival_times(daemon_cfg):
    """A 4-bit counter turns in 16 ms: 20 instants lost (an emulator that caught up) step the time base 21
    periods, not (21 mod 16) = 5."""
    core, emu = _real_time_core(daemon_cfg)
    for k in range(100):
        _sample(core, emu, k * 1e-3)
    before = core.missed_samples
    for k in range(100, 120):
        _sample(core, emu, k * 1e-3, send=False)
    _sample(core, emu, 0.120)
    assert core.missed_samples - before == 20 and core.codec.rejected == {}


def test_a_counter_running_ahead_of_the_clock_is_rejected(daemon_cfg):
    """Frames 1 ms apart whose counter claims 2 periods each (every other frame built and dropped before it is
    sent would be lost frames, but these arrive 1 ms apart): counter_ahead rejections, an E2E error each."""
    core, emu = _real_time_core(daemon_cfg)
    for k in range(100):
        _sample(core, emu, k * 1e-3)
    assert core.codec.rejected == {}
    for k in range(100, 120):
        emu.encode("EncoderPosition", {"Position": 0.0, "PositionValid": 1})  # a counter value skipped
        _sample(core, emu, k * 1e-3)
    ahead = core.codec.rejected.get(("EncoderPosition", "counter_ahead"), 0)
    assert ahead >= 5 and core.state is State.FAULT and core.lifecycle.fault_code is FaultCode.E2E_ERRORS


def test_a_frame_sent_late_is_taken_at_its_counter(daemon_cfg):
    """The sender stalled between sampling and sending: one frame 9 ms late with its counter one on, then
    the next on time: one period each by the counter, nothing rejected, nothing missed."""
    core, emu = _real_time_core(daemon_cfg)
    for k in range(100):
        _sample(core, emu, k * 1e-3)
    _sample(core, emu, 0.109)
    _sample(core, emu, 0.1091)
    assert core.missed_samples == 0 and core.codec.rejected == {}


def _moving(core, emu, t, x, *, send=True):
    """As _sample, the cylinder at ``x`` m."""
    frames = [emu.encode("CylinderPressures", {"P1": 29.593, "P2": 60.407, "P1Valid": 1, "P2Valid": 1}),
              emu.encode("EncoderPosition", {"Position": x, "PositionValid": 1})]
    if send:
        for f in frames:
            core.on_frame(f, t)


def test_a_late_frame_just_before_a_turn_is_told_apart_by_the_motion(daemon_cfg):
    """The sender stalled 16 ms between building frame k and sending it, then caught up: frame k arrives
    16 ms late and frame k + 17 (counter one on, mod 16) right after it.  The arrival gap between them says
    nothing; the cylinder moving at 0.15 m/s does (16 periods are 2.4 mm): frame k is one period, frame k + 17
    seventeen, and the estimator agrees with both samples (before: one period each, +2.4 mm disagreement)."""
    core, emu = _real_time_core(daemon_cfg)
    x = lambda k: 0.1 + 0.15 * k * 1e-3  # noqa: E731 - the ramp's position at instant k, m
    for k in range(100):
        _moving(core, emu, k * 1e-3, x(k))
    innovations = []
    _moving(core, emu, 0.116, x(100))              # frame 100, sent 16 ms late
    innovations.append(core.estimator.innovation_m)
    for k in range(101, 117):
        _moving(core, emu, k * 1e-3, x(k), send=False)  # built while catching up, never sent
    _moving(core, emu, 0.11605, x(117))            # the current instant, at once
    innovations.append(core.estimator.innovation_m)
    assert core.missed_samples == 16 and core.codec.rejected == {}
    assert max(abs(i) for i in innovations) < 5e-4, innovations  # the wrong turn: 2.4 mm


def test_a_frame_sent_late_after_a_gap_is_not_taken_turns_on_by_the_clock(daemon_cfg):
    """20 instants lost, then the next sent 15 ms late (its sender stalled before sending): 36 ms after the
    last frame, counter step 5.  The clock allows 37 periods; the cylinder at 0.05 m/s moved 21 periods'
    worth, and 37 would be 0.8 mm off: inside the fault bound over 37 periods (5 mm), so before it was taken,
    two turns on (seen on a noisy machine, then an estimator_disagreement fault)."""
    core, emu = _real_time_core(daemon_cfg)
    x = lambda k: 0.1 + 0.05 * k * 1e-3  # noqa: E731 - the ramp's position at instant k, m
    for k in range(100):
        _moving(core, emu, k * 1e-3, x(k))
    for k in range(100, 120):
        _moving(core, emu, k * 1e-3, x(k), send=False)
    _moving(core, emu, 0.135, x(120))
    assert core.missed_samples == 20 and core.codec.rejected == {}
    assert abs(core.estimator.innovation_m) < 2e-4, core.estimator.innovation_m  # two turns on: 0.8 mm


def test_an_encoder_frame_before_any_pressure_frame_waits_for_them(daemon_cfg):
    """A daemon that joins the bus between an instant's pressure and encoder frames sees the encoder first:
    no fault (before: stale_pressure "never received", 1 demo in 40); it goes active only with pressures;
    and with none at all the start-up watchdog faults."""
    core, emu = _real_time_core(daemon_cfg)
    core.on_frame(emu.encode("EncoderPosition", {"Position": 0.0, "PositionValid": 1}), 0.0)
    assert core.state is State.INACTIVE and core.fresh_frames == 0
    for k in range(1, core.cfg.daemon.activate_after_frames + 1):
        _sample(core, emu, k * 1e-3)
    assert core.state is State.ACTIVE
    silent, _ = _real_time_core(daemon_cfg)
    t = 0.0
    while t < silent.cfg.daemon.startup_timeout_s + 0.05:  # encoder frames alone, fresh all along
        silent.on_frame(emu.encode("EncoderPosition", {"Position": 0.0, "PositionValid": 1}), t)
        t += 1e-3
    assert silent.state is State.INACTIVE
    silent.on_tick(t)
    assert silent.state is State.FAULT and silent.lifecycle.fault_code is FaultCode.STALE_PRESSURE
    assert "of start-up" in silent.lifecycle.faults[-1].reason, silent.lifecycle.faults


def test_a_gap_longer_than_the_stale_timeout_restarts_the_estimate(daemon_cfg):
    """Inactive, frames stopped for 0.4 s while the pressures push: the held-force prediction over 400
    periods is metres off; the estimate starts again from the next sample, which activates the loop, without
    an estimator_disagreement fault (the check takes the periods of the update it judges)."""
    core, emu = _real_time_core(daemon_cfg)
    pressures = {"P1": 90.0, "P2": 10.0, "P1Valid": 1, "P2Valid": 1}
    t = 0.0
    for _ in range(core.cfg.daemon.activate_after_frames - 1):  # the first frame after the gap activates
        core.on_frame(emu.encode("CylinderPressures", pressures), t)
        core.on_frame(emu.encode("EncoderPosition", {"Position": 0.1, "PositionValid": 1}), t)
        t += 1e-3
    t += 0.4
    for _ in range(30):
        core.on_frame(emu.encode("CylinderPressures", pressures), t)
        core.on_frame(emu.encode("EncoderPosition", {"Position": 0.1, "PositionValid": 1}), t)
        t += 1e-3
    assert core.state is State.ACTIVE, core.lifecycle.faults
    assert abs(core.estimator.x_m - 0.1) < 1e-4


@pytest.mark.parametrize("stall_timeout_s", [0.05, 0.004])
def test_frames_that_waited_in_the_socket_are_a_stall_drained_and_counted(daemon_cfg, stall_timeout_s):
    """A runner on a virtual bus; the frames of 6 instants "arrive" on their 1 ms grid while the daemon does
    not read them for 12 ms (they keep the kernel times stamped here): a stall counted (the oldest waited
    over 5 ms), the law stepped on each sample, only the newest one's command sent (5 superseded), nothing
    missed; no fault within daemon.stall_timeout_s, a scheduling_stall fault beyond it."""
    import signal
    import threading
    import time

    from hil.transport.bus import open_bus
    from hil.control import make_controller
    from hil.daemon.core import DaemonCore
    from hil.daemon.runner import BusRunner
    cfg = replace(daemon_cfg, lockstep=False, daemon=replace(daemon_cfg.daemon, stale_timeout_s=1.0,
                                                             stall_timeout_s=stall_timeout_s))
    channel = {"interface": "virtual", "channel": f"stall-test-{id(cfg)}"}
    core = DaemonCore(cfg, cfg.make_codec(), make_controller(cfg.controller))
    runner = BusRunner(core, open_bus(channel, core.receive_ids))
    sensors = can.Bus(**channel, preserve_timestamps=True)  # the frames keep the "kernel" times set here
    emu = Codec(cfg.dbc_path)
    done = threading.Event()

    def instant(t: float) -> None:
        for name, values in (("CylinderPressures", {"P1": 29.593, "P2": 60.407, "P1Valid": 1, "P2Valid": 1}),
                             ("EncoderPosition", {"Position": 0.0, "PositionValid": 1})):
            msg = emu.encode(name, values)
            msg.timestamp = t
            sensors.send(msg)

    def play():
        t = time.time()
        for _ in range(60):  # active after 20; then steady, stamped on a 1 ms grid
            t += 0.001
            instant(t)
            time.sleep(max(0.0, t - time.time()))
        time.sleep(0.012)    # the next 6 instants "arrive" on the grid while the daemon "sleeps"; read late
        for _ in range(6):
            t += 0.001
            instant(t)
        time.sleep(0.05)     # the runner drains them; then the run stops
        done.set()
        runner._stop_signal = signal.SIGTERM

    player = threading.Thread(target=play)
    player.start()
    status = runner.run()
    player.join()
    sensors.shutdown()
    s = runner.summary()
    assert done.is_set() and s["stalls"]["count"] >= 1 and s["stalls"]["longest_ms"] >= 5.0, s["stalls"]
    if s["stalls"]["longest_ms"] < stall_timeout_s * 1e3:
        assert status == 0 and s["faults"] == [], s["faults"]
        assert s["superseded_commands"] >= 5 and s["missed_samples"] == 0
    else:
        assert status == 1 and [f["code"] for f in s["faults"]] == ["scheduling_stall"], s["faults"]
        assert "daemon not scheduled for" in s["faults"][0]["reason"]
        assert "daemon.stall_timeout_s" in s["faults"][0]["reason"]


def test_kernel_timestamps_map_onto_the_monotonic_clock_without_a_read_per_frame():
    """Message.timestamp (wall) minus the measured offset is the arrival on perf_counter; a timestamp in
    the future or older than MAX_FRAME_AGE_S is not trusted (the frame arrived when read)."""
    import time

    import can

    from hil.daemon.runner import MAX_FRAME_AGE_S, WallToMonotonic
    clocks = WallToMonotonic()
    now_wall, now = time.time(), time.perf_counter()
    waited = can.Message(timestamp=now_wall - 0.007)
    assert abs((now - clocks.arrival_s(waited, now)) - 0.007) < 0.001
    assert clocks.arrival_s(can.Message(timestamp=now_wall + 1.0), now) == now
    assert clocks.arrival_s(can.Message(timestamp=now_wall - MAX_FRAME_AGE_S - 1), now) == now
