"""Gains tuned live (hil/daemon/tuning.py): ranges, the ramp from the value in force, the log a replay follows."""
from __future__ import annotations

from dataclasses import replace

import pytest

from hil.config import TunableRange, Tuning
from hil.control import DscController, make_controller
from hil.daemon.tuning import Tuner
from hil.errors import ConfigError, Refused
from hil.process_config import load_daemon_config
from hil.resources import DEFAULT_DAEMON_CONFIG
from hil.schema import build

CFG = load_daemon_config(DEFAULT_DAEMON_CONFIG)
RANGES = {"law.k1_per_s": TunableRange(5.0, 100.0), "law.kp_V_per_m": TunableRange(0.0, 2000.0)}


def _tuner(law: str = "ardsc", ramp_s: float = 0.01) -> Tuner:
    return Tuner(Tuning(ramp_s, RANGES), make_controller(CFG.controller, law=law))


def test_only_the_laws_own_marked_gains_are_tunable_within_their_range():
    tuner = _tuner()
    assert tuner.values() == {"law.k1_per_s": {"value": 20.0, "min": 5.0, "max": 100.0, "ramping_to": None}}
    for name, value, reason in [("law.kp_V_per_m", 10.0, "not tunable in this daemon (ardsc)"),
                                ("law.tau2_s", 0.02, "not tunable"),
                                ("law.k1_per_s", 500.0, "outside its range [5, 100]"),
                                ("law.k1_per_s", float("nan"), "a finite number is needed"),
                                ("law.k1_per_s", True, "a finite number is needed"),
                                ("law.k1_per_s", "40", "a finite number is needed")]:
        with pytest.raises(Refused) as info:
            tuner.request(name, value, ramp=True)
        assert reason in str(info.value)
    assert not tuner.busy and tuner.log == []


def test_a_change_while_active_ramps_linearly_from_the_value_in_force():
    tuner = _tuner(ramp_s=0.01)  # 10 periods of 1 ms
    law = tuner._controller
    assert "ramped over 0.01 s from 20" in tuner.request("law.k1_per_s", 50.0, ramp=True)
    seen = []
    for step in range(100, 112):
        tuner.on_step(step, active=True)
        seen.append(law.parameters["k1_per_s"])
    assert seen == pytest.approx([23.0, 26.0, 29.0, 32.0, 35.0, 38.0, 41.0, 44.0, 47.0, 50.0, 50.0, 50.0])
    assert seen[-1] == 50.0 and not tuner.busy
    assert tuner.log == [{"step": 100, "name": "law.k1_per_s", "value": 50.0, "ramp": True}]


def test_a_change_while_not_active_takes_effect_at_once():
    tuner = _tuner("pid")
    assert "at once" in tuner.request("law.kp_V_per_m", 400.0, ramp=False)
    tuner.on_step(7, active=False)
    assert tuner._controller.parameters["kp_V_per_m"] == 400.0 and not tuner.busy
    assert tuner.log == [{"step": 7, "name": "law.kp_V_per_m", "value": 400.0, "ramp": False}]


def test_a_scheduled_log_gives_the_same_gains_at_every_step():
    live, replayed = _tuner(), _tuner()
    live_values, replay_values = [], []
    for step in range(40):
        if step == 12:
            live.request("law.k1_per_s", 80.0, ramp=True)
        if step == 30:
            live.request("law.k1_per_s", 10.0, ramp=True)
        if live.busy:
            live.on_step(step, active=True)
        live_values.append(live._controller.parameters["k1_per_s"])
    replayed.schedule(live.log)
    for step in range(40):
        if replayed.busy:
            replayed.on_step(step, active=True)
        replay_values.append(replayed._controller.parameters["k1_per_s"])
    assert replay_values == live_values and replayed.log == live.log
    assert live_values[11] == 20.0 and live_values[25] == 80.0 and live_values[-1] < 80.0


def test_the_dsc_law_steps_with_its_new_gain_as_a_fresh_law_with_that_gain_would():
    tuned = make_controller(CFG.controller, law="ardsc")
    tuned.set_parameter("tau2_s", 0.004)
    paper = CFG.controller.gain_set("paper")
    fresh = DscController(replace(paper.ardsc, tau2_s=0.004), CFG.controller.geometry, CFG.controller.adaptation,
                          adaptive=True, period_s=CFG.controller.period_s, u_max_V=CFG.controller.u_max_V)
    args = (0.001, 0.01, 4.0e6, 3.0e6, 0.0012, 0.02)
    assert [tuned.step(*args) for _ in range(5)] == [fresh.step(*args) for _ in range(5)]


@pytest.mark.parametrize("parameters, key, expected", [
    ({"law.k9": {"min": 0, "max": 1}}, "tuning.parameters.law.k9", "a gain of a law"),
    ({"law.k1_per_s": {"min": 5, "max": 5}}, "tuning.parameters.law.k1_per_s.max", "a bound above min (5)"),
    ({"law.k1_per_s": {"min": 5}}, "tuning.parameters.law.k1_per_s.max", "this key to be set"),
])
def test_a_bad_tuning_section_names_its_key(parameters, key, expected):
    with pytest.raises(ConfigError) as info:
        build(Tuning, {"parameters": parameters}, "daemon.yaml", "tuning")
    assert info.value.key == key and expected in info.value.expected, str(info.value)


def _golden_with(tmp_path, tuning):
    import json
    import shutil
    from tests.procs import ROOT
    src = ROOT / "tests" / "data" / "lockstep_ardsc_case1.log"
    trace = tmp_path / src.name
    shutil.copy(src, trace)
    meta = json.loads(src.with_name(src.name + ".meta.json").read_text())
    meta["config"], meta["tuning"] = str(ROOT / "config" / "daemon.yaml"), tuning
    meta.pop("config_relative", None)
    trace.with_name(trace.name + ".meta.json").write_text(json.dumps(meta))
    return trace


@pytest.mark.parametrize("tuning, expected", [
    ([{"step": 10, "name": "law.kp_V_per_m", "value": 1.0, "ramp": False}],
     "key 'tuning': law.kp_V_per_m is no gain of ardsc"),
    ([{"step": -1, "name": "law.k1_per_s", "value": 1.0, "ramp": False}], "key 'tuning': expected a list of"),
    ([{"step": 1, "name": "law.k1_per_s", "value": 1.0}], "key 'tuning': expected a list of"),
])
def test_a_sidecar_change_the_replay_cannot_apply_names_the_key(tmp_path, tuning, expected):
    from hil.errors import TraceError
    from hil.trace.settings import replay_settings
    with pytest.raises(TraceError) as info:
        replay_settings(_golden_with(tmp_path, tuning))
    assert expected in str(info.value)


def test_a_recorded_change_is_applied_by_the_replay(tmp_path):
    from hil.trace.reader import TraceStream
    from hil.trace.replay import run_core
    from hil.trace.settings import replay_settings
    trace = _golden_with(tmp_path, [{"step": 1000, "name": "law.k1_per_s", "value": 60.0, "ramp": True}])
    run = run_core(TraceStream(trace), replay_settings(trace), keep=True)
    first = run.comparison()["first_mismatch"]
    assert run.core.controller.gains.k1_per_s == 60.0 and first is not None and first["command_index"] > 1000


def test_setting_a_gain_the_law_does_not_have_names_the_law_and_its_gains():
    law = make_controller(CFG.controller, law="pid")
    before = law.gains
    with pytest.raises(KeyError, match=r"pid has no gain 'k1_per_s': one of kp_V_per_m, ki_V_per_m_s, kd_V_s_per_m"):
        law.set_parameter("k1_per_s", 30.0)
    assert law.gains is before
