"""Reference profiles (hil/control/profiles.py): their shapes, their checks before anything moves, their use."""
from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest
import yaml

from hil.config import ChirpProfile, FileProfile, MultiSineProfile, RampProfile, StepsProfile, load_sim_config
from hil.control.profiles import Capability, check_profile, make_profile, refusal
from hil.control.reference import Reference
from hil.process_config import load_daemon_config
from hil.schema import ConfigError, load_yaml
from hil.tools.sim import run_offline
from tests.procs import ROOT, demo_json, require_private_netns

CFG = load_daemon_config()
CAN = Capability.of(CFG.limits, CFG.controller)


def _with(profile) -> object:
    return replace(CFG.trajectory, profile=profile)


def _numeric_v(profile, t: float, h: float = 1e-6) -> float:
    return (profile.sample(t + h)[0] - profile.sample(t - h)[0]) / (2 * h)


def test_the_default_is_eq_35_to_the_bit_with_the_same_start_ramp():
    """No profile: the paper's sine, computed as before profiles existed (recorded runs replay bit-exact)."""
    tr = CFG.trajectory
    ref = Reference(make_profile(tr), start_m=0.01, ramp_s=tr.ramp_s)
    omega = 2.0 * math.pi * tr.frequency_Hz
    for t in (0.0, 0.5, 1.9999, 2.0, 3.21, 14.999):
        xd, dxd = tr.offset_m + tr.amplitude_m * math.sin(omega * t), tr.amplitude_m * omega * math.cos(omega * t)
        if t >= tr.ramp_s:
            assert ref.sample(t) == (xd, dxd)
    assert ref.sample(0.0) == (0.01, 0.0)


def test_steps_hold_each_level_and_move_without_a_jump():
    p = make_profile(_with(StepsProfile((0.0, 0.05, -0.02), hold_s=1.0, transition_s=0.5)))
    assert p.duration_s == pytest.approx(4.0)
    assert p.sample(0.5) == (0.0, 0.0) and p.sample(2.0) == (0.05, 0.0) and p.sample(9.0) == (-0.02, 0.0)
    assert p.sample(1.25)[0] == pytest.approx(0.025)                        # half way through the first move
    assert p.sample(1.25)[1] == pytest.approx(0.05 / 0.5 * 1.875)           # the smoothstep's peak rate 15/8
    assert p.sample(1.0 + 1e-9)[1] == pytest.approx(0.0, abs=1e-12)         # leaves each level at rest
    assert "step 1 (0 -> 0.05 m in 0.5 s)" == p.segment(1.2) and p.segment(0.3) == "level 1 (0 m)"


def test_ramps_move_at_their_speed_with_bounded_acceleration():
    p = make_profile(_with(RampProfile((0.0, 0.2, 0.1), speed_m_s=0.1, accel_m_s2=0.5, hold_s=0.5)))
    # 0.2 m at 0.1 m/s with 0.2 s of acceleration at each end: 2.2 s; then 0.1 m back: 1.2 s; holds 3 x 0.5 s
    assert p.duration_s == pytest.approx(0.5 + 2.2 + 0.5 + 1.2 + 0.5)
    assert p.sample(1.5) == pytest.approx((0.09, 0.1)) and p.sample(2.8) == (0.2, 0.0)  # 0.01 m accelerating
    speeds = [p.sample(k * 1e-3)[1] for k in range(5000)]
    assert max(speeds) == pytest.approx(0.1) and min(speeds) == pytest.approx(-0.1)
    assert max(abs(b - a) / 1e-3 for a, b in zip(speeds, speeds[1:])) <= 0.5 + 1e-9
    short = make_profile(_with(RampProfile((0.0, 0.001), speed_m_s=1.0, accel_m_s2=1.0, hold_s=0.0)))
    assert short.sample(short.duration_s) == (0.001, 0.0)                   # a triangle: never at the speed


def test_multisine_and_chirp_velocities_are_the_derivatives_of_their_positions():
    multi = make_profile(_with(MultiSineProfile((0.02, 0.01), (0.5, 3.0), (0.0, 1.0), offset_m=0.05)))
    chirp = make_profile(_with(ChirpProfile(0.01, 0.1, 5.0, 10.0, "logarithmic", taper_s=1.0)))
    linear = make_profile(_with(ChirpProfile(0.01, 0.1, 5.0, 10.0, "linear", taper_s=1.0)))
    for p in (multi, chirp, linear):
        for t in (0.3, 0.77, 1.5, 4.2, 8.9, 9.5):
            assert p.sample(t)[1] == pytest.approx(_numeric_v(p, t), rel=1e-5, abs=1e-9), (p.kind, t)
    assert chirp.sample(0.0) == (0.0, 0.0) and chirp.sample(10.0) == (0.0, 0.0)   # starts and ends at rest
    assert chirp.segment(10.0 - 1e-9) == "the sweep at 5 Hz" and linear.segment(5.0) == "the sweep at 2.55 Hz"
    assert multi.period_s == pytest.approx(2.0) and multi.sample(0.0)[0] == pytest.approx(0.05 + 0.01 * math.sin(1))


def test_a_csv_profile_passes_through_its_rows(tmp_path):
    csv = tmp_path / "drive.csv"
    csv.write_text("time_s,position_m\n0,0\n1,0.05\n2,0.05\n3,-0.02\n")
    p = make_profile(_with(FileProfile(str(csv))))
    assert [p.sample(t)[0] for t in (0.0, 1.0, 2.0, 3.0)] == [0.0, 0.05, 0.05, -0.02]
    assert p.sample(1.5)[1] == pytest.approx(_numeric_v(p, 1.5), rel=1e-6)
    assert p.sample(1.0 - 1e-9)[1] == pytest.approx(p.sample(1.0 + 1e-9)[1], abs=1e-6)  # velocity continuous
    given = tmp_path / "given.csv"
    given.write_text("time_s,position_m,velocity_m_s\n0,0,0\n1,0.1,0\n")
    q = make_profile(_with(FileProfile(str(given))))
    assert q.sample(0.5) == pytest.approx((0.05, 0.15))  # a cubic from rest to rest: 1.5 x the mean speed


@pytest.mark.parametrize("text, row, expected", [
    ("t,x\n0,0\n", "row 1", "the header time_s,position_m"),
    ("time_s,position_m\n0,0\n1,x\n", "row 3", "numbers"),
    ("time_s,position_m\n0,0\n1,0.1\n1,0.2\n", "row 4", "a time after 1 s"),
    ("time_s,position_m\n0,0\n2,0.1,7\n", "row 3", "2 finite numbers"),
    ("time_s,position_m\n0.5,0\n1,0.1\n", "(file)", "the first at time_s = 0"),
])
def test_a_bad_csv_is_refused_naming_the_file_and_row(tmp_path, text, row, expected):
    csv = tmp_path / "bad.csv"
    csv.write_text(text)
    with pytest.raises(ConfigError) as info:
        make_profile(_with(FileProfile(str(csv))))
    assert info.value.file == str(csv) and info.value.key == row and expected in info.value.expected


def test_what_the_cylinder_can_follow_comes_from_the_model():
    # Table 1 through theta_initial: kq u_max sqrt(ps) / A1 ~ 0.98 m/s, / A2 ~ 2.0 m/s; ps A1 / m ~ 47 m/s^2
    assert CAN.speed_out_m_s == pytest.approx(1.019e-7 * 10 * 3000 / 3.117e-3, rel=2e-3)
    assert CAN.speed_in_m_s == pytest.approx(1.019e-7 * 10 * 3000 / 1.527e-3, rel=2e-3)
    assert CAN.accel_out_m_s2 == pytest.approx(9e6 * 3.117e-3 * 0.0017, rel=1e-9)
    assert check_profile(make_profile(CFG.trajectory), CAN) is None          # the paper's sine


@pytest.mark.parametrize("profile, expected", [
    (StepsProfile((0.0, 0.35), transition_s=2.0), "the position leaves the soft limits [-0.31, 0.31] m"),
    (ChirpProfile(0.05, 0.5, 8.0, 10.0, "linear"), "(the sweep at 3."),      # 0.05 m at 3.1 Hz: ~1 m/s
    (RampProfile((0.0, 0.2), speed_m_s=0.1, accel_m_s2=60.0), "the acceleration exceeds"),
])
def test_an_unreachable_profile_is_refused_before_anything_moves(tmp_path, profile, expected):
    problem = refusal(_with(profile), CFG.limits, CFG.controller)
    assert problem is not None and problem[0] == "trajectory.profile" and expected in problem[1], problem
    data = load_yaml(ROOT / "config" / "daemon.yaml")
    data["dbc"] = str(ROOT / "dbc" / "vccs.dbc")
    kind = {StepsProfile: "steps", ChirpProfile: "chirp", RampProfile: "ramp"}[type(profile)]
    data["trajectory"]["profile"] = {"kind": kind, **{k: list(v) if isinstance(v, tuple) else v
                                                      for k, v in profile.__dict__.items()}}
    path = tmp_path / "daemon.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as info:
        load_daemon_config(path)
    assert info.value.key == "trajectory.profile" and expected in info.value.expected, str(info.value)


def test_a_profile_of_no_known_kind_names_the_kinds(tmp_path):
    data = load_yaml(ROOT / "config" / "daemon.yaml")
    data["dbc"] = str(ROOT / "dbc" / "vccs.dbc")
    data["trajectory"]["profile"] = {"kind": "triangle"}
    path = tmp_path / "daemon.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"trajectory.profile.kind: expected a profile: kind one of steps, ramp, "
                                          r"multisine, chirp, file"):
        load_daemon_config(path)


def _profile_config(tmp_path: Path) -> Path:
    """config/daemon.yaml with a step series and a CSV segment's worth of profile (the CSV beside it)."""
    data = load_yaml(ROOT / "config" / "daemon.yaml")
    data["dbc"] = str(ROOT / "dbc" / "vccs.dbc")
    data["trajectory"]["profile"] = {"kind": "steps", "levels_m": [0.0, 0.05, -0.05, 0.0], "hold_s": 1.5,
                                     "transition_s": 0.5}
    path = tmp_path / "daemon.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_hil_sim_follows_a_step_series(tmp_path):
    sim, plant = load_sim_config(_profile_config(tmp_path))
    rec = run_offline(sim, plant, law="ardsc", case=1, duration_s=7.0)
    x, xd = rec.x_m, rec.xd_m
    worst = max(abs(a - b) for a, b in zip(x[1500:], xd[1500:]))
    assert xd[-1] == 0.0 and max(xd) == pytest.approx(0.05) and min(xd) == pytest.approx(-0.05)
    assert worst < 2e-3, worst  # ARDSC, paper gains: within 2 mm through three 5-10 cm steps
    steps = rec.summary()["steps"]
    assert [(s["from_mm"], s["to_mm"]) for s in steps] == [(0.0, 50.0), (50.0, -50.0), (-50.0, 0.0)]
    assert all(s["overshoot_pct"] < 5.0 and s["settling_s"] < 1.0 for s in steps), steps


def test_step_response_figures_of_a_known_response():
    """A first-order response x = 1 - exp(-t/tau) to a step from 0 to 1 at t = 0: rise (10 -> 90 %) tau ln 9,
    settling (2 %) tau ln 50, no overshoot; a step down from 2 to 1 that starts 6 % short and stays 1 % short."""
    from hil.metrics import step_response
    tau, dt = 0.1, 1e-4
    t = [k * dt for k in range(int(2.0 / dt))]
    x = [1 - math.exp(-ti / tau) if ti < 1.0 else 1.0 + 0.01 + 0.05 * math.exp(-(ti - 1.0) / 0.02) for ti in t]
    first, second = step_response(t, x, [(0.0, 1.0, 0.0, 1.0), (1.0, 2.0, 2.0, 1.0)])
    assert first["rise_s"] == pytest.approx(tau * math.log(9), abs=2 * dt)
    assert first["settling_s"] == pytest.approx(tau * math.log(50), abs=2 * dt)
    # the mean of -exp(-t/tau) over the last fifth (0.8 .. 1 s), in mm of this 1 m step
    assert first["overshoot_pct"] == 0.0
    assert first["steady_error_mm"] == pytest.approx(-1e3 * (math.exp(-8) - math.exp(-10)) * tau / 0.2, rel=1e-3)
    # x = 1.01 + 0.05 exp(-(t - 1)/0.02): never past the target; inside 2 % once 0.05 exp(..) < 0.01
    assert second["overshoot_pct"] == 0.0 and second["steady_error_mm"] == pytest.approx(10.0)
    assert second["settling_s"] == pytest.approx(0.02 * math.log(5), abs=2 * dt)
    overshoot = step_response(t, [1.0 + 0.05 * math.exp(-ti / 0.05) * math.sin(ti * 60) for ti in t],
                              [(0.0, 1.0, 0.0, 1.0)])[0]["overshoot_pct"]
    assert 0.0 < overshoot <= 5.0


def test_the_frequency_response_of_a_known_first_order_loop():
    """x the reference through a first-order low pass of 2 Hz (exact discretisation): -3 dB at 2 Hz, -45 deg."""
    from hil.tools.frequency import frequency_response
    chirp = make_profile(_with(ChirpProfile(0.001, 0.2, 20.0, 60.0, "logarithmic", taper_s=1.0)))
    dt, fc = 1e-3, 2.0
    t = [k * dt for k in range(60_000)]
    xd = [chirp.sample(ti)[0] for ti in t]
    a = math.exp(-2 * math.pi * fc * dt)
    x, y = [], 0.0
    for u in xd:
        y = a * y + (1 - a) * u
        x.append(y)
    fr = frequency_response(t, xd, x, f_lo_Hz=0.2, f_hi_Hz=20.0)
    assert fr.bandwidth_Hz == pytest.approx(fc, rel=0.05) and fr.phase_at_bandwidth_deg == pytest.approx(-45, abs=4)
    assert fr.summary()["bandwidth_Hz"] == fr.bandwidth_Hz
    flat = frequency_response(t, xd, xd, f_lo_Hz=0.2, f_hi_Hz=20.0)   # x = x_d: 0 dB, no bandwidth in the sweep
    assert flat.bandwidth_Hz is None and max(abs(m) for m in flat.magnitude_dB) < 0.01


def test_hil_sim_draws_the_bode_plot_of_a_chirp_run(tmp_path, capsys):
    from hil.cli.main import main
    data = load_yaml(ROOT / "config" / "daemon.yaml")
    data["dbc"] = str(ROOT / "dbc" / "vccs.dbc")
    data["trajectory"]["profile"] = {"kind": "chirp", "amplitude_m": 0.0005, "f0_Hz": 0.2, "f1_Hz": 40.0,
                                     "duration_s": 30.0, "taper_s": 1.0}
    path = tmp_path / "chirp.yaml"
    path.write_text(yaml.safe_dump(data))
    png = tmp_path / "bode.png"
    assert main(["sim", "--config", str(path), "--controller", "ardsc", "--case", "1", "--duration", "30",
                 "--bode", str(png), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)["frequency_response"]
    assert png.stat().st_size > 10_000
    assert 10.0 < out["bandwidth_Hz"] < 30.0 and -180.0 <= out["phase_at_bandwidth_deg"] < 0.0, out
    with pytest.raises(SystemExit, match="--bode: the reference is no chirp"):
        main(["sim", "--duration", "1", "--bode", str(png)])


@pytest.mark.netns
def test_a_lockstep_run_on_a_profile_replays_bit_exact(tmp_path):
    require_private_netns()
    from hil.trace.compare import result
    from hil.trace.reader import TraceStream
    from hil.trace.replay import run_core
    from hil.trace.settings import replay_settings
    record = tmp_path / "steps.log"
    run = demo_json("--lockstep", "--duration", "8", "--controller", "ardsc", "--config",
                    str(_profile_config(tmp_path)), "--record", str(record))
    assert run["faults"] == [] and run["exit_status"] == {"daemon": 0, "emulator": 0}
    out = result(run_core(TraceStream(record), replay_settings(record), keep=False))
    assert out["mismatches"] == 0 and out["commands_compared"] == run["frames"]["sent"]["ValveCommand"]
