"""The signal map (hil/codec/signals.py): checked against the DBC, converted both ways, and one daemon on two DBCs.

The closed-loop tests run the same `hil demo` against config/daemon.yaml + config/emulator.yaml
(dbc/vccs.dbc) and config/rig_example/ (dbc/rig_example.dbc, different in every way) and hold
both to the same band: no code differs between the two, only the files.
"""
from __future__ import annotations

import functools
import threading
from dataclasses import replace
from pathlib import Path

import can
import cantools
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.transport.bus import open_bus
from hil.process_config import load_daemon_config
from hil.control import make_controller
from hil.daemon.core import DaemonCore
from hil.schema import ConfigError, load_yaml
from hil.codec.signals import SignalRef, load_signal_map
from hil.trace.compare import result
from hil.trace.reader import TraceStream
from hil.trace.replay import run_core
from hil.trace.settings import replay_settings
from plant_emulator.config import check_signal_map, load_emulator_config
from plant_emulator.link import BusLink
from plant_emulator.physics.valve import ValveAmp
from tests.procs import demo_json, require_private_netns

ROOT = Path(__file__).resolve().parents[1]
RIG = ROOT / "config" / "rig_example"
CONFIG_SETS = {
    "vccs": (ROOT / "config" / "daemon.yaml", ROOT / "config" / "emulator.yaml"),
    "rig_example": (RIG / "daemon.yaml", RIG / "emulator.yaml"),
    "rig_minimal": (ROOT / "config" / "rig_minimal" / "daemon.yaml", ROOT / "config" / "rig_minimal" / "emulator.yaml"),
    "can_fd": (ROOT / "config" / "can_fd" / "daemon.yaml", ROOT / "config" / "can_fd" / "emulator.yaml"),
    "rig_minimal_fd": (ROOT / "config" / "rig_minimal_fd" / "daemon.yaml",
                       ROOT / "config" / "rig_minimal_fd" / "emulator.yaml"),
}
#: what the daemon must have received from the emulator on each bus
SENSOR_FRAMES = {"vccs": ("EncoderPosition", "CylinderPressures", "ValveStatus"),
                 "rig_example": ("RIG_ENC_POS", "RigPressCap", "RIG_P_ROD", "RIG_AMP_FB"),
                 "rig_minimal": ("ENC_DATA", "PRESS_DATA"),
                 "can_fd": ("SensorFrame", "ValveStatus"),
                 "rig_minimal_fd": ("SENSE_DATA",)}


def _rig_map_data() -> dict:
    return load_yaml(RIG / "signals.yaml")


def _config_with_map(tmp_path: Path, smap: dict, source: Path = RIG / "daemon.yaml") -> Path:
    """A copy of a daemon config whose signal map is ``smap``, inline; the DBC by absolute path."""
    data = load_yaml(source)
    data["dbc"] = str((source.parent / data["dbc"]).resolve())
    data["signals"] = smap
    path = tmp_path / "daemon.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


# ------------------------------------------------------------- map errors

def test_shipped_maps_load_for_both_processes():
    for daemon, emulator in CONFIG_SETS.values():
        d, e = load_daemon_config(daemon), load_emulator_config(emulator)
        assert d.signals == e.signals            # one map, two readers
        check_signal_map(e, e.make_codec())


def test_inline_map_is_the_same_as_the_file(tmp_path):
    cfg = load_daemon_config(_config_with_map(tmp_path, _rig_map_data()))
    assert cfg.signals == load_daemon_config(RIG / "daemon.yaml").signals
    assert cfg.signals.key == "signals" and cfg.signals.source.endswith("daemon.yaml")


def test_unknown_message_names_key_and_lists_the_dbc(tmp_path):
    smap = _rig_map_data()
    smap["sensors"]["p1_Pa"]["message"] = "RigPressureCap"
    with pytest.raises(ConfigError) as info:
        load_daemon_config(_config_with_map(tmp_path, smap))
    assert info.value.key == "signals.sensors.p1_Pa.message" and info.value.got == "RigPressureCap"
    assert "RigPressCap" in info.value.expected and "RIG_ENC_POS" in info.value.expected


def test_unknown_signal_names_key_and_lists_the_message(tmp_path):
    smap = _rig_map_data()
    smap["command"]["valve_V"]["signal"] = "SpoolCommand"   # the vccs name, not this DBC's
    with pytest.raises(ConfigError) as info:
        load_daemon_config(_config_with_map(tmp_path, smap))
    assert info.value.key == "signals.command.valve_V.signal"
    assert "RIG_CMD" in info.value.expected and "SpoolDemand" in info.value.expected


def test_error_in_a_map_file_names_that_file(tmp_path):
    smap = _rig_map_data()
    smap["e2e"]["RIG_P_ROD"]["counter"] = "RodCounter"
    (tmp_path / "signals.yaml").write_text(yaml.safe_dump(smap))
    path = _config_with_map(tmp_path, "signals.yaml")
    with pytest.raises(ConfigError) as info:
        load_daemon_config(path)
    assert info.value.file == str(tmp_path / "signals.yaml") and info.value.key == "e2e.RIG_P_ROD.counter"
    assert "RodAlive" in info.value.expected


@pytest.mark.parametrize("mutate, key, expected", [
    (lambda m: m["sensors"].update(position_speed={"message": "RIG_ENC_POS", "signal": "ENC_COUNTS"}),
     "signals.sensors.position_speed", "known keys"),
    (lambda m: m["sensors"].pop("p2_Pa"), "signals.sensors.p2_Pa", "this key to be set"),
    (lambda m: m["sensors"]["p1_Pa"].update(scale=0), "signals.sensors.p1_Pa.scale", "non-zero"),
    (lambda m: m["command"]["enable"].update(message="RIG_CTRL_STAT", signal="CtrlState"),
     "signals.command.enable.message", "share a frame"),
    (lambda m: m["sensors"].pop("encoder_counter"), "signals.sensors.encoder_counter", "echoes it"),
    (lambda m: m["sensors"]["encoder_counter"].update(signal="ENC_COUNTS"), "signals.command.encoder_counter_echo",
     "at least as wide"),
    (lambda m: m["command"]["encoder_counter_echo"].update(signal="SpoolDemand"),
     "signals.command.encoder_counter_echo", "unsigned integer"),
    (lambda m: m["valve"]["command_timeout"].update(scale=2.0), "signals.valve.command_timeout", "as they are"),
    (lambda m: m["e2e"].update(RIG_AMP_FB={"crc": "CoilCurrent", "counter": "AmpOff"}), "signals.e2e",
     "alive counter (and CRC)"),
    (lambda m: m["e2e"]["RIG_CMD"].update(algorithm="crc16"), "signals.e2e.RIG_CMD.algorithm",
     "one of crc8_sae_j1850, crc8h2f"),
    (lambda m: m["e2e"]["RIG_CMD"].update(data_id=0x10000), "signals.e2e.RIG_CMD.data_id", "a number in [0, 65535]"),
    (lambda m: m["e2e"].update(RIG_CMD={"algorithm": "crc8h2f"}), "signals.e2e.RIG_CMD.counter",
     "an alive counter signal, a CRC signal or both"),
    # one sender per frame: the daemon sends command and status, the rig the sensor and valve frames
    (lambda m: m.update(status={"lifecycle_state": {"message": "RIG_ENC_POS", "signal": "ENC_CHK"}}),
     "signals.status.lifecycle_state.message", "RIG_ENC_POS is already the encoder frame, which the rig sends "
     "(status is sent by the daemon)"),
    (lambda m: m.update(status={"lifecycle_state": {"message": "RIG_CMD", "signal": "CMD_CRC"}}),
     "signals.status.lifecycle_state.message", "RIG_CMD is already the command frame, which the daemon sends"),
    (lambda m: m.update(valve={"disabled": {"message": "RIG_CMD", "signal": "CMD_CRC"}}),
     "signals.command.valve_V.message", "RIG_CMD is already the valve frame, which the rig sends"),
    (lambda m: m["command"].update(valve_V={"message": "RIG_P_ROD", "signal": "RodCrc"},
                                   enable={"message": "RIG_P_ROD", "signal": "RodAlive"}, encoder_counter_echo=None),
     "signals.command.valve_V.message", "RIG_P_ROD is already the p2 frame, which the rig sends"),
])
def test_map_mistakes_are_config_errors(tmp_path, mutate, key, expected):
    smap = _rig_map_data()
    mutate(smap)
    with pytest.raises(ConfigError) as info:
        load_daemon_config(_config_with_map(tmp_path, smap))
    assert info.value.key == key and expected in info.value.expected, str(info.value)


VCCS_MAP = ROOT / "config" / "signals" / "vccs.yaml"


@pytest.mark.parametrize("rule, key, expected", [
    ({"message": "CylinderPressures", "signal": "PressureState"}, "signals.health[0].ok", "either ok"),
    ({"message": "CylinderPressures", "signal": "PressureState", "ok": 0, "fault_mask": 1}, "signals.health[0].ok",
     "either ok"),
    ({"message": "CylinderPressures", "signal": "PressureState", "ok": "FINE"}, "signals.health[0].ok",
     "a raw value or a VAL_ name of CylinderPressures.PressureState (OK, OVERRANGE, UNDERRANGE, OPEN_CIRCUIT"),
    ({"message": "CylinderPressures", "signal": "PressureState", "ok": [0, 256]}, "signals.health[0].ok",
     "a raw value of the 8-bit signal"),
    ({"message": "CylinderPressures", "signal": "PressureState", "ok": []}, "signals.health[0].ok",
     "at least one healthy value"),
    ({"message": "CylinderPressures", "signal": "PressureState", "fault_mask": 0x100},
     "signals.health[0].fault_mask", "bits of the 8-bit signal"),
    ({"message": "CylinderPressures", "signal": "PressureState", "fault_mask": 0}, "signals.health[0].fault_mask",
     "a mask > 0"),
    ({"message": "ValveStatus", "signal": "Saturated", "ok": 0}, "signals.health[0].message", "a sensor frame"),
    ({"message": "CylinderPressures", "signal": "P1", "ok": 0}, "signals.health[0].signal",
     "an unscaled unsigned integer signal"),
    ({"message": "CylinderPressures", "signal": "P1Valid", "ok": 1}, "signals.health[0].signal",
     "a signal no other quantity uses"),
])
def test_health_rule_mistakes_are_config_errors(tmp_path, rule, key, expected):
    smap = load_yaml(VCCS_MAP)
    smap["health"] = [rule]
    with pytest.raises(ConfigError) as info:
        load_daemon_config(_config_with_map(tmp_path, smap, ROOT / "config" / "daemon.yaml"))
    assert info.value.key == key and expected in info.value.expected, str(info.value)


def test_a_map_name_that_is_neither_shipped_nor_a_file(tmp_path):
    with pytest.raises(ConfigError, match=r"signals: expected a shipped signal map \(.*vccs.*\)"):
        load_signal_map("rig_nowhere", tmp_path / "daemon.yaml")


def test_emulator_sensor_steps_must_be_what_the_dbc_carries(tmp_path):
    data = load_yaml(RIG / "emulator.yaml")
    data["dbc"] = str((RIG / data["dbc"]).resolve())
    data["signals"] = str(RIG / "signals.yaml")
    data["sensors"]["encoder_resolution_m"] = 7.0e-7       # not a whole number of 0.5 um counts
    path = tmp_path / "emulator.yaml"
    path.write_text(yaml.safe_dump(data))
    cfg = load_emulator_config(path)
    with pytest.raises(ConfigError) as info:
        check_signal_map(cfg, cfg.make_codec())
    assert info.value.key == "sensors.encoder_resolution_m" and "RIG_ENC_POS.ENC_COUNTS" in info.value.expected
    check_signal_map(replace(cfg, sensors=replace(cfg.sensors, encoder_resolution_m=1.0e-6)), cfg.make_codec())


# ------------------------------------------------------------- conversion

finite = st.floats(-1e7, 1e7, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(finite, st.floats(1e-7, 1e7).flatmap(lambda s: st.sampled_from([s, -s])), finite)
def test_conversion_round_trip(si, scale, offset):
    ref = SignalRef("M", "S", scale, offset)
    assert ref.to_si(ref.to_dbc(si)) == pytest.approx(si, rel=1e-9, abs=1e-9 * (abs(offset) + 1))


@pytest.mark.parametrize("name", list(CONFIG_SETS))
def test_emulator_frames_read_back_by_the_daemon_in_si(name):
    """The emulator's BusLink encodes sensors, the daemon core decodes them: the same SI values (to one step);
    the daemon's command comes back to the emulator as the same volts."""
    _read_back(name, *CONFIG_SETS[name])


def test_every_e2e_profile_reads_back(tmp_path):
    """The rig map with other profiles: CRC-8H2F over a Data ID of its own on the command, a CRC alone on the rod
    pressure (its 8-bit counter then a plain signal): both sides fill and check them alike."""
    def profiles(m):
        m["e2e"]["RIG_CMD"].update(algorithm="crc8h2f", data_id=0x0C0)
        m["e2e"]["RIG_P_ROD"] = {"crc": "RodCrc"}
    _read_back("profiles", *_rig_set_with(tmp_path, profiles))


def _read_back(name, daemon_path, emulator_path):
    dcfg, ecfg = load_daemon_config(daemon_path), load_emulator_config(emulator_path)
    channel = {"interface": "virtual", "channel": f"signal-map-{name}-{threading.get_ident()}"}
    core = DaemonCore(dcfg, dcfg.make_codec(), make_controller(dcfg.controller))
    core.start(0.0)
    core_bus = open_bus(channel, core.receive_ids)
    emu_bus = open_bus(channel, BusLink.receive_filters(ecfg.make_codec(), ecfg.signals))
    link = BusLink(ecfg.make_codec(), emu_bus, ecfg.signals)
    try:
        x_m, p1_Pa, p2_Pa = 0.1234561, 3.0e6 + 500.0, 6.0405e6
        link.send_pressures(p1_Pa, p2_Pa)
        link.send_encoder(x_m)
        valve = ValveAmp(ecfg.valve)
        valve.command(2.5, 0.0)
        valve.update(0.0, 1e-3)
        link.send_status(valve)
        cmd = None
        for _ in range(sum(link.sent.values())):
            msg = core_bus.recv(timeout=1.0)
            assert msg is not None
            cmd = core.on_frame(msg, 0.0) or cmd
        step_x = ecfg.sensors.encoder_resolution_m
        assert core.position_m == pytest.approx(x_m, abs=step_x / 2)
        assert core.inputs.p1_Pa == pytest.approx(p1_Pa, abs=1e-6) and core.inputs.p2_Pa == pytest.approx(p2_Pa, abs=1e-6)
        # a map without a valve feedback frame leaves the daemon's reading at 0
        fed_back = valve.spool_V if dcfg.signals.valve_message is not None else 0.0
        assert core.inputs.spool_feedback_V == pytest.approx(fed_back, abs=1e-3)
        assert core.codec.rejected == {}
        # the daemon's answer (inactive: zero, disabled), then a command of 3.21 V as active would send it
        core.lifecycle.activate()
        core_bus.send(core.command_frame(3.21, 0.0))
        rx = link.receive(1.0)
        assert rx is not None and rx.name == link.command_message
        assert link.command_of(rx) == (True, pytest.approx(3.21, abs=1e-9))
        has_echo = dcfg.signals.command.encoder_counter_echo is not None  # else it answers the newest frame
        assert link.echo(rx.signals) == (link.encoder_counter if has_echo else None)
        assert link.latency.n == 1
    finally:
        core_bus.shutdown()
        emu_bus.shutdown()


# ------------------------------------------------------------ closed loop

@functools.lru_cache(maxsize=None)
def _lockstep(name: str) -> dict:
    daemon, emulator = CONFIG_SETS[name]
    return demo_json("--lockstep", "--controller", "ardsc", "--case", "2", "--duration", "15",
                     "--config", str(daemon), "--plant-config", str(emulator))


def _clean(run: dict) -> None:
    assert run["exit_status"] == {"daemon": 0, "emulator": 0}
    assert run["final_state"] == "finalized" and run["faults"] == []
    assert sum(run["frames_lost"].values()) == 0, run["frames_lost"]
    assert run["frames"]["rejected"] == {} and run["emulator"]["frames"]["rejected"] == {}
    assert run["emulator"]["stale_commands"] == 0 and run["emulator"]["resends"] == 0


def _inside(band: dict, lo: float, hi: float) -> bool:
    return lo <= band["e_min_mm"] and band["e_max_mm"] <= hi


@pytest.mark.netns
@pytest.mark.parametrize("name", list(CONFIG_SETS))
def test_lockstep_ardsc_case_2_same_band_on_every_dbc(name):
    require_private_netns()
    run = _lockstep(name)
    _clean(run)
    assert _inside(run["steady"], -0.5, 0.5), run["steady"]
    assert run["e2e_latency_us"]["n"] >= 15_000      # every command echoed its encoder frame
    assert all(run["frames"]["received"][n] > 0 for n in SENSOR_FRAMES[name]), run["frames"]["received"]


@pytest.mark.netns
def test_the_two_dbcs_track_alike():
    """Same plant, law and gains; only the wire differs (finer encoder steps on the rig): within 0.05 mm."""
    require_private_netns()
    a, b = _lockstep("vccs"), _lockstep("rig_example")
    for key in ("e_min_mm", "e_max_mm"):
        assert abs(a["steady"][key] - b["steady"][key]) < 0.05, (a["steady"], b["steady"])


@pytest.mark.netns
@pytest.mark.parametrize("name", ["rig_minimal", "rig_minimal_fd"])
def test_a_lean_protocol_closes_the_same_loop_and_replays_bit_exact(tmp_path, name):
    """dbc/rig_minimal.dbc: alive counters without a CRC (setpoint, encoder), a health byte healthy when 0, no
    status and no valve feedback frame, no echo; and its CAN FD variant (the sensors in one FD frame). Lock-step
    closes the loop of the default config to within 0.01 mm, the recording replays bit-exact, and the setpoint's
    alive counter cycles 0..15 on the bus as cantools decodes the recorded frames."""
    require_private_netns()
    daemon, emulator = CONFIG_SETS[name]
    record = tmp_path / f"{name}.log"
    run = demo_json("--lockstep", "--controller", "ardsc", "--case", "2", "--duration", "15",
                    "--config", str(daemon), "--plant-config", str(emulator), "--record", str(record))
    _clean(run)
    default = _lockstep("vccs")
    for key in ("e_min_mm", "e_max_mm"):
        assert abs(run["steady"][key] - default["steady"][key]) < 0.01, (run["steady"], default["steady"])
    replayed = result(run_core(TraceStream(record), replay_settings(record), keep=False))
    assert (replayed["mismatches"], replayed["commands_compared"]) == (0, run["frames"]["sent"]["SERVO_SET"]), \
        replayed["first_mismatch"]
    db = cantools.database.load_file(str(ROOT / "dbc" / f"{name}.dbc"))
    setpoint = db.get_message_by_name("SERVO_SET")
    alive = [db.decode_message(setpoint.frame_id, m.data)["SetAlive"] for m in can.LogReader(str(record))
             if m.arbitration_id == setpoint.frame_id and not m.is_rx]
    assert len(alive) == run["frames"]["sent"]["SERVO_SET"] and set(alive) == set(range(16))
    assert all((b - a) % 16 == 1 for a, b in zip(alive, alive[1:]))


@pytest.mark.netns
def test_can_fd_one_sensor_frame_a_period_the_same_loop_and_a_bit_exact_replay(tmp_path):
    """dbc/vccs_fd.dbc: encoder and pressures in one 16-byte CAN FD frame. Lock-step sends the same commands as
    the default config's two classical frames (the same sha256), the recording holds FD frames (candump's ##)
    and replays bit-exact."""
    require_private_netns()
    daemon, emulator = CONFIG_SETS["can_fd"]
    record = tmp_path / "can_fd.log"
    run = demo_json("--lockstep", "--controller", "ardsc", "--case", "2", "--duration", "15",
                    "--config", str(daemon), "--plant-config", str(emulator), "--record", str(record))
    _clean(run)
    assert run["commands_sha256"] == _lockstep("vccs")["commands_sha256"]
    assert run["frames"]["received"]["SensorFrame"] == run["frames"]["sent"]["ValveCommand"]
    assert sum(" 118##" in line for line in record.read_text().splitlines()) == run["frames"]["received"]["SensorFrame"]
    replayed = result(run_core(TraceStream(record), replay_settings(record), keep=False))
    assert (replayed["mismatches"], replayed["frame_kinds"]["fd"]) == (0, run["frames"]["received"]["SensorFrame"])
    assert replayed["commands_compared"] == run["frames"]["sent"]["ValveCommand"]


def test_a_dbc_with_can_fd_messages_needs_a_bus_that_carries_them(tmp_path):
    data = load_yaml(CONFIG_SETS["can_fd"][0])
    data.update(dbc=str(ROOT / "dbc" / "vccs_fd.dbc"), bus="udp_multicast")
    path = tmp_path / "daemon.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as info:
        load_daemon_config(path)
    assert info.value.key == "bus" and "fd: true" in info.value.expected and "SensorFrame" in info.value.expected


def _rig_set_with(tmp_path, mutate) -> tuple[Path, Path]:
    """Copies of the rig's daemon and emulator configs whose signal map ``mutate`` changed."""
    smap = _rig_map_data()
    mutate(smap)
    (tmp_path / "signals.yaml").write_text(yaml.safe_dump(smap))
    paths = []
    for source in CONFIG_SETS["rig_example"]:
        data = load_yaml(source)
        data.update(dbc=str((source.parent / data["dbc"]).resolve()), signals="signals.yaml")
        paths.append(tmp_path / source.name)
        paths[-1].write_text(yaml.safe_dump(data))
    return paths[0], paths[1]


def _rig_lockstep_with(tmp_path, mutate) -> dict:
    """`hil demo --lockstep` ARDSC case 2 on the rig set, its signal map changed by ``mutate``."""
    daemon, emulator = _rig_set_with(tmp_path, mutate)
    return demo_json("--lockstep", "--controller", "ardsc", "--case", "2", "--duration", "15",
                     "--config", str(daemon), "--plant-config", str(emulator))


@pytest.mark.netns
def test_without_counter_and_echo_the_loop_is_the_same(tmp_path):
    """The rig map less encoder_counter and encoder_counter_echo (the encoder frame keeps its E2E counter):
    one period per encoder frame, lock-step matches any command, and the loop is the same to the bit."""
    require_private_netns()
    run = _rig_lockstep_with(tmp_path, lambda m: (m["sensors"].pop("encoder_counter"),
                                                  m["command"].pop("encoder_counter_echo")))
    _clean(run)
    full = _lockstep("rig_example")
    assert run["steady"] == full["steady"] and run["theta_hat_final"] == full["theta_hat_final"]
    assert run["commands_sha256"] != full["commands_sha256"]       # the echo bits are gone from the payload
    assert run["e2e_latency_us"]["n"] >= 15_000                   # answered the newest encoder frame


@pytest.mark.netns
def test_lockstep_without_a_status_message_is_the_same_loop(tmp_path):
    """The rig map less its controller status message: the emulator cannot wait for the daemon's status frame,
    so it announces instant 0 until answered; the loop is the same to the bit (status frames only report)."""
    require_private_netns()
    run = _rig_lockstep_with(tmp_path, lambda m: m.pop("status"))
    _clean(run)
    full = _lockstep("rig_example")
    assert run["commands_sha256"] == full["commands_sha256"] and run["steady"] == full["steady"]
    assert "RIG_CTRL_STAT" not in run["emulator"]["frames"]["received"]
