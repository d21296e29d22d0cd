"""Emulated sensors (quantisation, seeded noise, range) and valve amplifier (lag, watchdog, saturation)."""
from __future__ import annotations

import dataclasses
import math
import random

import pytest

from hil.schema import ConfigError, build
from plant_emulator.physics.sensors import SensorModel, SensorModelConfig
from plant_emulator.physics.valve import ValveAmp, ValveAmpConfig

# ------------------------------------------------------------------ sensors


def test_sensor_config_defaults_and_schema_build():
    cfg = SensorModelConfig()
    assert (cfg.encoder_resolution_m, cfg.encoder_noise_std_m, cfg.pressure_resolution_Pa, cfg.pressure_noise_std_Pa,
            cfg.pressure_full_scale_Pa, cfg.seed) == (1e-6, 0.0, 500.0, 0.0, 250e5, 0)
    assert build(SensorModelConfig, {}, "emu.yaml", "sensors") == cfg
    cfg = build(SensorModelConfig, {"pressure_noise_std_Pa": 2000, "seed": 7}, "emu.yaml", "sensors")
    assert cfg.pressure_noise_std_Pa == 2000.0 and cfg.seed == 7
    with pytest.raises(ConfigError, match=r"emu.yaml: sensors.encoder_resolution_m: expected a positive number"):
        build(SensorModelConfig, {"encoder_resolution_m": 0}, "emu.yaml", "sensors")
    with pytest.raises(ConfigError, match=r"sensors.pressure_noise_std_Pa: expected a number >= 0"):
        build(SensorModelConfig, {"pressure_noise_std_Pa": -1.0}, "emu.yaml", "sensors")
    with pytest.raises(ConfigError, match=r"unknown key"):
        build(SensorModelConfig, {"resolution": 1}, "emu.yaml", "sensors")


def test_encoder_quantisation_is_exact():
    m = SensorModel()
    assert m.sample((0.1234567, 0.0, 1e6, 1e6))[0] == 0.123457
    assert m.sample((-0.1234564, 0.0, 1e6, 1e6))[0] == -0.123456
    assert m.sample((0.3, 0.0, 1e6, 1e6))[0] == 0.3
    assert m.sample((0.0000004, 0.0, 1e6, 1e6))[0] == 0.0
    coarse = SensorModel(SensorModelConfig(encoder_resolution_m=1e-4))
    assert coarse.sample((0.12346, 0.0, 0.0, 0.0))[0] == 0.1235


def test_pressure_quantisation_and_range():
    m = SensorModel()
    _, p1, p2 = m.sample((0.0, 0.0, 2959300.0, 6040749.0))
    assert (p1, p2) == (2959500.0, 6040500.0)          # 0.005 bar steps, round to nearest
    _, p1, p2 = m.sample((0.0, 0.0, -300.0, 3e7))
    assert (p1, p2) == (0.0, 250e5)                    # clipped to the transducer range
    _, p1, p2 = m.sample((0.0, 0.0, 249.0, 251.0))
    assert (p1, p2) == (0.0, 500.0)


def test_no_noise_by_default_is_deterministic():
    m = SensorModel()
    state = (0.01, 0.2, 3.21e6, 5.43e6)
    assert len({m.sample(state) for _ in range(20)}) == 1


def test_noise_is_reproducible_with_seed_and_differs_with_another():
    cfg = SensorModelConfig(pressure_noise_std_Pa=5e3, seed=42)
    state = (0.0, 0.0, 3e6, 6e6)
    def run(c):
        m = SensorModel(c)
        return [m.sample(state) for _ in range(200)]

    run1, run2, run3 = run(cfg), run(cfg), run(dataclasses.replace(cfg, seed=43))
    assert run1 == run2
    assert run1 != run3
    p1 = [s[1] for s in run1]
    mean = sum(p1) / len(p1)
    std = math.sqrt(sum((p - mean) ** 2 for p in p1) / (len(p1) - 1))
    assert abs(mean - 3e6) < 4 * 5e3 / math.sqrt(len(p1))
    assert 0.7 * 5e3 < std < 1.3 * 5e3
    assert all(p % 500.0 == 0.0 for s in run1 for p in s[1:])   # still quantised
    assert all(s[0] == 0.0 for s in run1)                         # the encoder has no noise
    m = SensorModel(cfg)
    first = [m.sample(state) for _ in range(5)]
    m.reset()
    assert [m.sample(state) for _ in range(5)] == first


def test_encoder_noise_is_seeded_quantised_and_leaves_the_pressure_noise_as_it_was():
    state = (0.1, 0.0, 3e6, 6e6)
    def run(c):
        m = SensorModel(c)
        return [m.sample(state) for _ in range(400)]

    pressures = run(SensorModelConfig(pressure_noise_std_Pa=5e3, seed=42))
    both = run(SensorModelConfig(encoder_noise_std_m=1e-5, pressure_noise_std_Pa=5e3, seed=42))
    assert both == run(SensorModelConfig(encoder_noise_std_m=1e-5, pressure_noise_std_Pa=5e3, seed=42))
    x = [s[0] for s in both]
    assert all(abs(v * 1e6 - round(v * 1e6)) < 1e-6 for v in x)      # still whole micrometres
    mean = sum(x) / len(x)
    std = math.sqrt(sum((v - mean) ** 2 for v in x) / (len(x) - 1))
    assert abs(mean - 0.1) < 4 * 1e-5 / math.sqrt(len(x)) and 0.8e-5 < std < 1.2e-5
    assert [s[1:] for s in both] != [s[1:] for s in pressures]        # one sequence: the encoder draws first
    # no encoder noise draws nothing: the pressures take the seed's Gaussians in turn, as before the key existed
    rng = random.Random(42)
    assert pressures[:3] == [(0.1, round((3e6 + rng.gauss(0.0, 5e3)) / 500.0) * 500.0,
                              round((6e6 + rng.gauss(0.0, 5e3)) / 500.0) * 500.0) for _ in range(3)]


# -------------------------------------------------------------------- valve


def test_valve_config_defaults_and_schema_build():
    cfg = ValveAmpConfig()
    assert (cfg.spool_time_constant_s, cfg.u_max_V, cfg.command_timeout_s) == (0.0, 10.0, 0.02)
    assert build(ValveAmpConfig, {"spool_time_constant_s": 0.005}, "f", "valve").spool_time_constant_s == 0.005
    with pytest.raises(ConfigError, match=r"valve.u_max_V: expected a positive number"):
        build(ValveAmpConfig, {"u_max_V": 0}, "f", "valve")
    with pytest.raises(ConfigError, match=r"valve.spool_time_constant_s: expected a number >= 0"):
        build(ValveAmpConfig, {"spool_time_constant_s": -0.1}, "f", "valve")


def test_no_lag_passes_command_through():
    v = ValveAmp()
    assert not v.enabled and v.update(0.0, 0.001) == 0.0
    v.command(3.5, 0.0)
    assert v.enabled
    assert v.update(0.001, 0.001) == 3.5


@pytest.mark.parametrize("dt", [0.001, 0.00025, 0.0037])
def test_lag_step_response_is_exact_first_order(dt):
    T = 0.01
    v = ValveAmp(ValveAmpConfig(spool_time_constant_s=T, command_timeout_s=1.0))
    t = 0.0
    v.command(4.0, t)
    for k in range(1, 60):
        t = k * dt
        if k % 5 == 0:
            v.command(4.0, t)        # keep the watchdog fed
        out = v.update(t, dt)
        assert out == pytest.approx(4.0 * (1.0 - math.exp(-t / T)), rel=1e-12, abs=1e-14)


def test_saturation():
    v = ValveAmp()
    v.command(12.0, 0.0)
    assert v.saturated and v.update(0.0, 0.001) == 10.0
    v.command(-30.0, 0.001)
    assert v.saturated and v.update(0.001, 0.001) == -10.0
    v.command(9.99, 0.002)
    assert not v.saturated and v.update(0.002, 0.001) == 9.99
    v.command(float("nan"), 0.003)   # not a valid command: ignored
    assert v.update(0.003, 0.001) == 9.99


def test_timeout_zeroes_spool_and_next_command_clears_it():
    v = ValveAmp()                     # timeout 20 ms
    v.command(5.0, 1.0)
    t = 1.0
    for k in range(20):                # 1 ms updates up to exactly the timeout
        t = 1.0 + (k + 1) * 0.001
        assert v.update(t, 0.001) == 5.0
        assert not v.timed_out
    assert v.update(1.0215, 0.001) == 0.0
    assert v.timed_out and v.enabled
    assert v.update(1.05, 0.001) == 0.0 and v.timed_out
    v.command(-2.0, 1.06)
    assert not v.timed_out
    assert v.update(1.061, 0.001) == -2.0


def test_timeout_with_lag_decays_to_zero():
    T = 0.005
    v = ValveAmp(ValveAmpConfig(spool_time_constant_s=T, command_timeout_s=0.02))
    v.command(8.0, 0.0)
    t = 0.0
    for _ in range(20):
        t += 0.001
        v.update(t, 0.001)
    at_timeout = v.spool_V
    assert at_timeout == pytest.approx(8.0 * (1 - math.exp(-0.02 / T)), rel=1e-9)
    t += 0.001
    v.update(t, 0.001)                  # timed out: the spool heads back to 0 through the lag
    assert v.timed_out and v.spool_V == pytest.approx(at_timeout * math.exp(-0.001 / T), rel=1e-12)


def test_disable():
    v = ValveAmp()
    v.command(6.0, 0.0)
    assert v.update(0.001, 0.001) == 6.0
    v.disable(0.002)
    assert not v.enabled and v.update(0.003, 0.001) == 0.0
    assert not v.timed_out and v.update(1.0, 0.001) == 0.0 and not v.timed_out   # watchdog disarmed
    v.command(1.0, 1.0)
    assert v.enabled and v.update(1.001, 0.001) == 1.0
