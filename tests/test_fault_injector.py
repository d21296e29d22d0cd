"""The fault scenario parser and the injector, in process: a real PlantCore and BusLink on a virtual bus."""
from __future__ import annotations

import dataclasses
import itertools
import time
from pathlib import Path

import can
import pytest

from hil.schema import ConfigError
from plant_emulator.config import load_emulator_config
from plant_emulator.link import BusLink, Received
from plant_emulator.physics.core import PlantCore
from plant_emulator.faults import FAULTS, FaultInjector, configured_scenario, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = sorted((ROOT / "config" / "faults").glob("*.yaml"))
CFG = load_emulator_config()
CODEC = CFG.make_codec()
PERIOD = CFG.emulator.encoder_period_s
_channels = itertools.count()


# ------------------------------------------------------------------ parser

def test_every_shipped_scenario_parses_and_every_fault_has_one():
    kinds = {load_scenario(path).entries[0].fault for path in SCENARIOS}
    assert kinds == set(FAULTS), set(FAULTS) - kinds


@pytest.mark.parametrize("items, key, expected", [
    ([{"at_s": 1.0, "fault": "jump"}], "faults[0].fault", "one of drop, delay"),
    ([{"at_s": 1.0}], "faults[0].fault", "got nothing"),
    ([{"fault": "drop"}], "faults[0].at_s", "this key to be set"),
    ([{"at_s": -1.0, "fault": "drop"}], "faults[0].at_s", "a number >= 0"),
    ([{"at_s": 1.0, "fault": "silence"}, {"at_s": 1.0, "fault": "encoder_jump", "offset": 0.1}],
     "faults[1].offset", "one of the known keys (at_s, duration_s, offset_m)"),
    ([{"at_s": 1.0, "fault": "supply_drop", "fraction": 2.0}], "faults[0].fraction", "a number in [0.01, 1]"),
    ([{"at_s": 1.0, "fault": "drop", "count": 0}], "faults[0].count", "a number in [1, 1e+09]"),
    ([{"at_s": 1.0, "fault": "encoder_noise"}], "faults[0].std_m", "this key to be set"),
    ({"at_s": 1.0}, "faults", "a list of fault entries"),
    (["drop"], "faults[0]", "a mapping"),
])
def test_bad_entries_name_file_index_and_key(items, key, expected):
    with pytest.raises(ConfigError) as err:
        parse_scenario(items, "scenario.yaml")
    assert str(err.value).startswith(f"scenario.yaml: {key}: expected ") and expected in str(err.value)


def test_scenario_file_has_the_one_key_faults(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("fault: [{at_s: 1, fault: drop}]\n")
    with pytest.raises(ConfigError, match=r"s.yaml: fault: expected the one key faults"):
        load_scenario(path)


def test_emulator_config_key_takes_a_file_or_inline_entries(tmp_path):
    (tmp_path / "f.yaml").write_text("faults:\n  - {at_s: 2, fault: valve_stuck}\n")
    from_file = configured_scenario("f.yaml", tmp_path / "emulator.yaml")
    inline = configured_scenario([{"at_s": 2, "fault": "valve_stuck"}], tmp_path / "emulator.yaml")
    assert from_file.entries == inline.entries and configured_scenario(None, "x") is None
    with pytest.raises(ConfigError, match=r"emulator.yaml: faults\[0\].at_s"):
        configured_scenario([{"fault": "drop"}], tmp_path / "emulator.yaml")


def test_frame_faults_name_a_frame_the_emulator_sends():
    """Checked against the signal map (a rig DBC names its frames otherwise): the command is the controller's."""
    scenario = parse_scenario([{"at_s": 1.0, "fault": "drop", "frame": "ValveCommand"}], "s.yaml")
    with pytest.raises(ConfigError, match=r"s.yaml: faults\[0\].frame: expected a frame the emulator sends "
                                          r"\(CylinderPressures, EncoderPosition, ValveStatus\), got 'ValveCommand'"):
        FaultInjector(scenario, codec=CODEC, signals=CFG.signals, period_s=PERIOD, seed=1, full_scale_Pa=250e5)


def test_flood_id_must_not_be_a_dbc_message():
    scenario = parse_scenario([{"at_s": 0, "fault": "unknown_id_flood", "arbitration_id": 0x110}], "s.yaml")
    with pytest.raises(ConfigError, match=r"faults\[0\].arbitration_id: expected an 11-bit ID that is not in the DBC"):
        FaultInjector(scenario, codec=CODEC, signals=CFG.signals, period_s=PERIOD, seed=1, full_scale_Pa=250e5)


# ---------------------------------------------------------------- injector

class Rig:
    """PlantCore + BusLink with an injector on a virtual bus, published by hand one instant at a time."""

    def __init__(self, entries: list[dict], cfg=CFG) -> None:
        channel = {"interface": "virtual", "channel": f"fault-injector-{next(_channels)}"}
        self.tx, self.rx = can.Bus(**channel), can.Bus(**channel)
        self.codec = cfg.make_codec()
        self.core = PlantCore(cfg)
        self.link = BusLink(self.codec, self.tx, cfg.signals)
        self.injector = FaultInjector(parse_scenario(entries, "test.yaml"), codec=self.codec, signals=cfg.signals,
                                      period_s=PERIOD,
                                      seed=3, full_scale_Pa=cfg.sensors.pressure_full_scale_Pa,
                                      closed_loop_clock=False)
        self.injector.attach(self.core, self.link)

    def publish(self, n: int, u_V: float = 0.0) -> list[list[can.Message]]:
        """n instants: sample, send pressures and encoder, advance with u; the frames that arrived per instant."""
        out = []
        for _ in range(n):
            x, p1, p2 = self.core.sample()
            self.link.send_pressures(p1, p2)
            self.link.send_encoder(x)
            self.core.apply_command(self.core.t_s, True, u_V)
            self.core.advance()
            frames = []
            while (msg := self.rx.recv(0)) is not None:
                frames.append(msg)
            out.append(frames)
        return out

    def close(self) -> None:
        self.tx.shutdown()
        self.rx.shutdown()


@pytest.fixture
def rig(request):
    made = []

    def make(entries, cfg=CFG):
        made.append(Rig(entries, cfg))
        return made[-1]
    yield make
    for r in made:
        r.close()


def _encoder(frames):
    return [m for m in frames if m.arbitration_id == 0x110]


def _counters(per_instant):
    return [[m.data[1] & 0x0F for m in _encoder(f)] for f in per_instant]


def test_drop_one_frame_at_its_instant(rig):
    r = rig([{"at_s": 0.003, "fault": "drop", "count": 1}])
    per = r.publish(6)
    assert [len(_encoder(f)) for f in per] == [1, 1, 1, 0, 1, 1]
    assert all(len(f) == 2 for i, f in enumerate(per) if i != 3)   # the pressures are untouched
    assert r.injector.injected[0]["t_emulator_s"] == 0.003 and r.injector.injected[0]["ended_t_emulator_s"] == 0.003


def test_delay_holds_frames_k_periods_then_flushes_in_order(rig):
    r = rig([{"at_s": 0.002, "fault": "delay", "periods": 2, "duration_s": 0.003}])
    per = r.publish(7)
    counters = _counters(per)
    assert counters[:2] == [[0], [1]] and counters[2] == [] and counters[3] == []
    assert counters[4] == [2] and counters[5] == [3, 4, 5] and counters[6] == [6]  # window over: the rest at once


def test_duplicate_reorder_and_mangling_as_the_daemon_codec_sees_them(rig):
    r = rig([{"at_s": 0.001, "fault": "duplicate", "count": 1},
             {"at_s": 0.003, "fault": "reorder", "count": 2},
             {"at_s": 0.006, "fault": "crc", "count": 1},
             {"at_s": 0.007, "fault": "dlc", "count": 1},
             {"at_s": 0.008, "fault": "counter_repeat", "count": 1},
             {"at_s": 0.010, "fault": "counter_skip", "count": 1}])
    daemon = CFG.make_codec()
    for frames in r.publish(12):
        for m in _encoder(frames):
            daemon.decode(m)
    rejected = {reason: n for (name, reason), n in daemon.rejected.items() if name == "EncoderPosition"}
    # counters 0..11 as sent: 0 1 1 2 | 4 3 5 | crc 7 dlc | 7 9 | 11 11
    # duplicate: 1 repeat; reorder: 4, 3 and 5 skip; crc and dlc rejected before the counter check (the
    # monitor stays at 5 and widens its next step by 2, as AUTOSAR's window: hil.codec.e2e); the repeated 7 is
    # then a step of 2 from 5 and accepted, 9 skips; the skipped 11, and 11 again repeats
    assert rejected == {"counter_repeat": 2, "counter_skip": 5, "crc": 1, "dlc": 1}, rejected


#: the emulator's config of each shipped DBC
SHIPPED = {"vccs": CFG, "rig_example": load_emulator_config(ROOT / "config" / "rig_example" / "emulator.yaml"),
           "rig_minimal": load_emulator_config(ROOT / "config" / "rig_minimal" / "emulator.yaml"),
           "can_fd": load_emulator_config(ROOT / "config" / "can_fd" / "emulator.yaml"),
           "rig_minimal_fd": load_emulator_config(ROOT / "config" / "rig_minimal_fd" / "emulator.yaml")}


def _counter_only_encoder(cfg):
    """``cfg`` with the encoder frame's E2E reduced to its alive counter (a rig frame without a CRC)."""
    smap = cfg.signals
    name = smap.encoder_message
    e2e = {**smap.e2e, name: dataclasses.replace(smap.e2e[name], crc=None)}
    return dataclasses.replace(cfg, signals=dataclasses.replace(smap, e2e=e2e))


@pytest.mark.parametrize("name", [*SHIPPED, "rig_example counter only"])
def test_frame_faults_on_the_encoder_are_the_same_rejections_on_every_dbc(rig, name):
    """The injector alters the counter where the message's E2E has it, with the CRC that goes with it: a
    repeated counter is a counter_repeat and a skipped one a counter_skip whatever the DBC's layout."""
    cfg = _counter_only_encoder(SHIPPED["rig_example"]) if name.endswith("counter only") else SHIPPED[name]
    codec = cfg.make_codec()
    encoder = codec.key(cfg.signals.encoder_message)
    with_crc = codec.has_crc(cfg.signals.encoder_message)
    faults = [{"at_s": 0.002, "fault": "counter_repeat", "count": 1, "frame": cfg.signals.encoder_message},
              {"at_s": 0.005, "fault": "counter_skip", "count": 1, "frame": cfg.signals.encoder_message}]
    if with_crc:
        faults.append({"at_s": 0.008, "fault": "crc", "count": 1, "frame": cfg.signals.encoder_message})
    r = rig(faults, cfg)
    for frames in r.publish(11):
        for m in frames:
            if (m.arbitration_id, m.is_extended_id) == encoder:
                codec.decode(m)
    rejected = {reason: n for (msg, reason), n in codec.rejected.items() if msg == cfg.signals.encoder_message}
    # counters 0 1 1 3 4 | 6 6 7 | crc 9 10: the 1 repeats, the 3 is then two steps on (a skip); the 6 skips
    # and the 6 after it repeats; the frame after the CRC error may step two (AUTOSAR's window)
    assert rejected == {"counter_repeat": 2, "counter_skip": 2, **({"crc": 1} if with_crc else {})}, rejected


@pytest.mark.parametrize("name, frame, signal, bad", [("vccs", "CylinderPressures", "PressureState", 3),
                                                       ("rig_minimal", "PRESS_DATA", "PHealth", 2),
                                                       ("can_fd", "SensorFrame", "PressureState", 4),
                                                       ("rig_minimal_fd", "SENSE_DATA", "PHealth", 3)])
def test_a_health_byte_going_bad_is_a_sensor_status_fault_naming_the_raw_value(rig, name, frame, signal, bad):
    """The injector's sensor_health on each shipped DBC with a health signal, read by the daemon's own core."""
    from hil.control import make_controller
    from hil.daemon.core import DaemonCore, State
    from hil.process_config import load_daemon_config
    daemon_cfg = load_daemon_config(ROOT / "config" / ("daemon.yaml" if name == "vccs" else f"{name}/daemon.yaml"))
    core = DaemonCore(daemon_cfg, daemon_cfg.make_codec(), make_controller(daemon_cfg.controller))
    core.start(0.0)
    r = rig([{"at_s": 0.003, "fault": "sensor_health", "frame": frame, "signal": signal, "value": bad}], SHIPPED[name])
    for k, frames in enumerate(r.publish(5)):
        for m in frames:
            core.on_frame(m, k * PERIOD)
    names = {int(v): str(n) for v, n in r.codec.message(frame).get_signal_by_name(signal).choices.items()}
    assert core.state is State.FAULT and core.lifecycle.fault_code.name == "SENSOR_STATUS"
    assert core.lifecycle.faults[0].reason.startswith(f"{frame}.{signal} = {bad} ({names[bad]}): healthy when 0")


def test_a_crc_fault_on_a_frame_without_a_crc_is_refused():
    cfg = _counter_only_encoder(SHIPPED["rig_example"])
    scenario = parse_scenario([{"at_s": 1.0, "fault": "crc", "frame": "RIG_ENC_POS"}], "s.yaml")
    with pytest.raises(ConfigError, match=r"s.yaml: faults\[0\].fault: expected a fault the frame can carry: "
                                          r"RIG_ENC_POS has no E2E CRC in the signal map's e2e section, got 'crc'"):
        FaultInjector(scenario, codec=cfg.make_codec(), signals=cfg.signals, period_s=PERIOD, seed=1,
                      full_scale_Pa=250e5)
    scenario = parse_scenario([{"at_s": 1.0, "fault": "counter_repeat", "frame": "RigPressCap"}], "s.yaml")
    with pytest.raises(ConfigError, match=r"RigPressCap has no alive counter"):
        FaultInjector(scenario, codec=cfg.make_codec(), signals=cfg.signals, period_s=PERIOD, seed=1,
                      full_scale_Pa=250e5)


def test_silence_sends_nothing_then_frames_resume(rig):
    r = rig([{"at_s": 0.002, "fault": "silence", "duration_s": 0.003}])
    per = r.publish(7)
    assert [len(f) for f in per] == [2, 2, 0, 0, 0, 2, 2]
    assert r.link.frame_hook is None  # no cost once it is over


def test_flood_of_an_unknown_id_at_its_rate(rig):
    r = rig([{"at_s": 0.0, "fault": "unknown_id_flood", "rate_hz": 2500.0, "duration_s": 0.004}])
    per = r.publish(6)
    floods = [sum(m.arbitration_id == 0x7F0 for m in f) for f in per]
    assert floods == [2, 3, 2, 3, 0, 0]  # 2.5 per period, fractions carried over


def test_sensor_faults_alter_the_readings(rig):
    r = rig([{"at_s": 0.002, "fault": "encoder_stuck", "duration_s": 0.01},
             {"at_s": 0.002, "fault": "pressure_high", "sensor": "p2", "duration_s": 0.002},
             {"at_s": 0.004, "fault": "pressure_low", "sensor": "p1", "duration_s": 0.002}])
    readings = []
    for _ in range(8):
        readings.append(r.core.sample())
        r.core.apply_command(r.core.t_s, True, 5.0)  # the cylinder moves; the encoder must not
        r.core.advance()
    x = [s[0] for s in readings]
    assert x[2] == x[3] == x[7] and x[1] != x[2]
    assert [s[2] for s in readings[2:4]] == [250e5, 250e5] and readings[4][2] < 250e5
    assert [s[1] for s in readings[4:6]] == [0.0, 0.0] and readings[6][1] > 0.0


def test_pressure_stuck_freezes_one_transducer_at_its_onset_reading_or_a_given_value(rig):
    r = rig([{"at_s": 0.002, "fault": "pressure_stuck", "sensor": "p2", "duration_s": 0.003},
             {"at_s": 0.002, "fault": "pressure_stuck", "sensor": "p1", "value_Pa": 4.0e6, "duration_s": 0.001}])
    readings = []
    for _ in range(7):
        readings.append(r.core.sample())
        r.core.apply_command(r.core.t_s, True, 5.0)  # the pressures move; the stuck ones must not
        r.core.advance()
    p1, p2 = [s[1] for s in readings], [s[2] for s in readings]
    assert p2[2] == p2[3] == p2[4] and p2[1] != p2[2] and p2[5] != p2[4]  # the reading at the onset, then free
    assert p1[2] == 4.0e6 and p1[3] != 4.0e6                               # the given value, one period


def test_sensor_health_sends_the_bad_status_then_the_healthy_one_again(rig):
    r = rig([{"at_s": 0.002, "fault": "sensor_health", "frame": "CylinderPressures", "signal": "PressureState",
              "value": 3, "duration_s": 0.002}])
    daemon = CFG.make_codec()
    states = []
    for frames in r.publish(6):
        for m in frames:
            decoded = daemon.decode(m)
            if decoded is not None and decoded[0] == "CylinderPressures":
                states.append(decoded[1]["PressureState"])
    assert states == [0, 0, 3, 3, 0, 0] and daemon.rejected == {}   # a valid frame: E2E intact


def test_sensor_health_names_a_status_signal_of_the_health_section():
    scenario = parse_scenario([{"at_s": 1.0, "fault": "sensor_health", "frame": "CylinderPressures",
                                "signal": "P1Valid"}], "s.yaml")
    with pytest.raises(ConfigError, match=r"s.yaml: faults\[0\].signal: expected a status signal of the signal "
                                          r"map's health section \(CylinderPressures.PressureState\), "
                                          r"got 'CylinderPressures.P1Valid'"):
        FaultInjector(scenario, codec=CODEC, signals=CFG.signals, period_s=PERIOD, seed=1, full_scale_Pa=250e5)


def test_stuck_values_out_of_range_are_refused_with_file_and_key():
    beyond = parse_scenario([{"at_s": 1.0, "fault": "pressure_stuck", "value_Pa": 300e5}], "s.yaml")
    with pytest.raises(ConfigError, match=r"s.yaml: faults\[0\].value_Pa: expected a reading within the "
                                          r"transducer's 0..2.5e\+07 Pa, got 30000000.0"):
        FaultInjector(beyond, codec=CODEC, signals=CFG.signals, period_s=PERIOD, seed=1, full_scale_Pa=250e5)
    valve = parse_scenario([{"at_s": 1.0, "fault": "valve_stuck", "value_V": -12.0}], "s.yaml")
    injector = FaultInjector(valve, codec=CODEC, signals=CFG.signals, period_s=PERIOD, seed=1, full_scale_Pa=250e5)
    with pytest.raises(ConfigError, match=r"s.yaml: faults\[0\].value_V: expected a spool signal within "
                                          r"\+-10 V \(valve.u_max_V\), got -12.0"):
        injector.attach(PlantCore(CFG), None)


def test_valve_stuck_at_a_value_holds_the_spool_there(rig):
    r = rig([{"at_s": 0.001, "fault": "valve_stuck", "value_V": -2.5, "duration_s": 0.002}])
    valve = r.core.valve
    r.publish(1, u_V=1.0)
    assert valve.spool_V == 1.0
    r.publish(2, u_V=4.0)  # instants 1 and 2: stuck at -2.5 V whatever the command
    assert valve.spool_V == -2.5
    r.publish(1, u_V=4.0)  # instant 3: over, the spool follows again
    assert valve.spool_V == 4.0


def test_jump_and_noise_are_seeded(rig):
    entries = [{"at_s": 0.001, "fault": "encoder_jump", "offset_m": 0.005, "duration_s": 0.001},
               {"at_s": 0.003, "fault": "encoder_noise", "std_m": 0.001, "duration_s": 0.002}]

    def positions() -> list[float]:
        r, out = rig(entries), []
        for _ in range(6):
            out.append(r.core.sample()[0])
            r.core.advance()
        return out
    first = positions()
    assert positions() == first  # the noise is seeded
    assert first[1] == pytest.approx(0.005, abs=2e-6) and abs(first[2]) < 1e-5 and abs(first[0]) < 1e-5
    assert min(abs(first[3]), abs(first[4])) > 1e-5 and abs(first[5]) < 1e-5


def test_plant_faults_change_and_restore_the_plant(rig):
    r = rig([{"at_s": 0.001, "fault": "supply_drop", "fraction": 0.5, "duration_s": 0.002},
             {"at_s": 0.001, "fault": "load_step", "force_N": 2000.0, "duration_s": 0.002},
             {"at_s": 0.001, "fault": "valve_stuck", "duration_s": 0.002}])
    plant, valve = r.core.plant, r.core.valve
    r.publish(1, u_V=2.0)
    assert valve.spool_V == 2.0
    r.core.sample()  # instant 1: the faults start
    assert plant.supply_pressure_Pa == 4.5e6 and plant.disturbance_N(0.625) == pytest.approx(2000.0 + 60.0)
    r.core.apply_command(r.core.t_s, True, -3.0)
    r.core.advance()
    assert valve.spool_V == 2.0  # stuck: the command changed nothing
    r.publish(2, u_V=-3.0)       # instant 3: over, the spool follows again
    assert plant.supply_pressure_Pa == 9.0e6 and plant.disturbance_N(0.625) == pytest.approx(60.0)
    assert valve.spool_V == -3.0


def test_observe_notes_the_first_zero_command_and_status_fault_after_the_injection(rig):
    r = rig([{"at_s": 0.002, "fault": "valve_stuck"}])
    inj = r.injector
    inj.observe(Received("ValveCommand", {"Enable": 0.0, "SpoolCommand": 0.0}, 1))  # before any injection: ignored
    r.publish(3)
    t0 = inj.first_injection_ns
    inj.observe(Received("ValveCommand", {"Enable": 1.0, "SpoolCommand": 0.5}, t0 + 1_000_000))
    inj.observe(Received("ControllerStatus", {"FaultCode": 12.0, "LifecycleState": 3.0}, t0 + 2_000_000))
    inj.observe(Received("ValveCommand", {"Enable": 0.0, "SpoolCommand": 0.0}, t0 + 2_500_000))
    s = inj.summary()
    assert s["zero_command_after_ms"] == 2.5 and s["zero_command_after_sim_ms"] == 1.0
    assert s["status_fault"]["code"] == "valve_feedback" and s["status_fault"]["after_injection_ms"] == 2.0
    assert [e["fault"] for e in s["injected"]] == ["valve_stuck"]


def test_injector_does_nothing_per_period_while_no_fault_is_due():
    """An entry far ahead: the per-period hook returns after its one comparison (the schedule is never
    advanced, no frame hook is installed), so its cost is the call alone.  The time is printed, not asserted
    (a shared machine's load would make any bound flaky): about 0.3 us of a 45-100 us period."""
    plain, hooked = PlantCore(CFG), PlantCore(CFG)
    channel = {"interface": "virtual", "channel": f"fault-cost-{next(_channels)}"}
    bus = can.Bus(**channel)
    try:
        inj = FaultInjector(parse_scenario([{"at_s": 1e6, "fault": "silence"}], "t.yaml"), codec=CODEC,
                            signals=CFG.signals, period_s=PERIOD, seed=1, full_scale_Pa=250e5,
                            closed_loop_clock=False)
        link = BusLink(CFG.make_codec(), bus, CFG.signals)
        inj.attach(hooked, link)
        advanced = []
        inj._advance = advanced.append  # the only work the hook does: counted instead of done

        def once(core: PlantCore) -> float:
            t = time.perf_counter()
            for _ in range(1000):
                core.sample()
                core.advance()
            return (time.perf_counter() - t) / 1000
        rounds = [(once(plain), once(hooked)) for _ in range(3)]
        base, with_hook = min(r[0] for r in rounds), min(r[1] for r in rounds)
    finally:
        bus.shutdown()
    print(f"per period: {base * 1e6:.2f} us without a scenario, {with_hook * 1e6:.2f} us with one idle")
    assert advanced == [] and link.frame_hook is None and inj.injected == []
    assert hooked.steps == plain.steps == 3000


def test_schedule_counts_from_the_first_enabled_command():
    """at_s is closed-loop time: nothing happens before the controller's first enabled command, then the
    entry starts at_s after the instant that command answered (a daemon that came up late moves nothing)."""
    core = PlantCore(CFG)
    channel = {"interface": "virtual", "channel": f"fault-origin-{next(_channels)}"}
    bus = can.Bus(**channel)
    try:
        inj = FaultInjector(parse_scenario([{"at_s": 0.002, "fault": "encoder_jump", "offset_m": 0.01}], "t.yaml"),
                            codec=CODEC, signals=CFG.signals, period_s=PERIOD, seed=1, full_scale_Pa=250e5)
        inj.attach(core, BusLink(CFG.make_codec(), bus, CFG.signals))
        readings = []
        for k in range(12):
            if k == 5:
                inj.observe(Received("ValveCommand", {"Enable": 0.0, "SpoolCommand": 0.0}, 1))  # disabled: no
            if k == 7:
                inj.observe(Received("ValveCommand", {"Enable": 1.0, "SpoolCommand": 0.0}, 2))
            readings.append(core.sample()[0])
            core.advance()
    finally:
        bus.shutdown()
    jumped = [k for k in range(12) if readings[k] - readings[0] > 0.005]
    assert inj.origin_step == 7 and jumped == [9, 10, 11], (inj.origin_step, jumped)
    assert inj.injected[0]["t_emulator_s"] == pytest.approx(9 * PERIOD)
    assert inj.injected[0]["t_closed_loop_s"] == pytest.approx(2 * PERIOD)
    assert inj.summary()["clock_origin_t_emulator_s"] == pytest.approx(7 * PERIOD)
