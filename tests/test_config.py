"""Configuration: the shipped files load; every kind of mistake names file and key."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from hil.cli.main import main
from hil.config import load_sim_config
from hil.resources import DEFAULT_DAEMON_CONFIG, DEFAULT_EMULATOR_CONFIG
from hil.schema import ConfigError


def _write_mutated(tmp_path: Path, source: Path, mutate) -> Path:
    data = _load(source)
    mutate(data)
    path = tmp_path / source.name
    path.write_text(yaml.safe_dump(data))
    return path


def _load(path: Path) -> dict:
    from hil.schema import load_yaml
    return load_yaml(path)


def test_shipped_files_load_with_table1_values(sim_config):
    sim, plant = sim_config
    assert plant.plant.mass_kg == 600.0 and plant.plant.geometry.supply_pressure_Pa == 9e6
    theta = plant.plant.theta
    assert theta[0] == pytest.approx(1 / 600) and theta[1] == pytest.approx(5.25)
    lo, hi = sim.controller.adaptation.theta_min, sim.controller.adaptation.theta_max
    assert all(a <= t <= b for a, t, b in zip(lo, theta, hi)), "bounds must hold the true parameters"


def test_scientific_notation_without_sign_is_a_float(tmp_path):
    path = _write_mutated(tmp_path, DEFAULT_EMULATOR_CONFIG, lambda d: None)
    path.write_text(path.read_text().replace("9000000.0", "9.0e6"))
    assert "9.0e6" in path.read_text()
    _, plant = load_sim_config(DEFAULT_DAEMON_CONFIG, path)
    assert plant.plant.geometry.supply_pressure_Pa == 9e6


CASES = [
    ("negative gain", DEFAULT_DAEMON_CONFIG,
     lambda d: d["controller"]["gain_sets"]["paper"]["pid"].__setitem__("kp_V_per_m", -3),
     "controller.gain_sets.paper.pid.kp_V_per_m: expected a number >= 0, got -3"),
    ("zero DSC gain", DEFAULT_DAEMON_CONFIG,
     lambda d: d["controller"]["gain_sets"].__setitem__(
         "x", {**d["controller"]["gain_sets"]["paper"],
               "ardsc": {**d["controller"]["gain_sets"]["paper"]["ardsc"], "k1_per_s": 0}}),
     "controller.gain_sets.x.ardsc.k1_per_s: expected a positive number, got 0"),
    ("unknown key", DEFAULT_DAEMON_CONFIG,
     lambda d: d["controller"].__setitem__("k9", 1),
     "controller.k9: expected one of the known keys"),
    ("missing key", DEFAULT_EMULATOR_CONFIG,
     lambda d: d["plant"].pop("mass_kg"),
     "plant.mass_kg: expected this key to be set, got nothing"),
    ("wrong type", DEFAULT_EMULATOR_CONFIG,
     lambda d: d["plant"].__setitem__("mass_kg", "heavy"),
     "plant.mass_kg: expected a positive number, got 'heavy'"),
    ("bool is not a number", DEFAULT_EMULATOR_CONFIG,
     lambda d: d["plant"].__setitem__("substeps", True),
     "plant.substeps: expected an integer, got True"),
    ("out of range", DEFAULT_EMULATOR_CONFIG,
     lambda d: d["plant"].__setitem__("initial_position_m", 0.5),
     "plant.initial_position_m: expected a position inside the stroke"),
    ("wrong list length", DEFAULT_DAEMON_CONFIG,
     lambda d: d["controller"]["adaptation"].__setitem__("gamma", [1, 2, 3]),
     "controller.adaptation.gamma: expected a list of 6 numbers, got a list of 3"),
    ("estimate outside its bounds", DEFAULT_DAEMON_CONFIG,
     lambda d: d["controller"]["adaptation"]["theta_initial"].__setitem__(0, 0.01),
     "controller.adaptation.theta_initial[0]: expected a value inside [theta_min, theta_max]"),
    ("paper typo bounds", DEFAULT_DAEMON_CONFIG,
     lambda d: d["controller"]["adaptation"]["theta_max"].__setitem__(0, 0.0015),
     "controller.adaptation.theta_initial[0]: expected a value inside"),
    ("volume offset that empties a chamber", DEFAULT_EMULATOR_CONFIG,
     lambda d: d["plant"]["geometry"].__setitem__("volume_offset_m", 0.0),
     "plant.geometry.volume_offset_m: expected an offset that keeps V1"),
    ("unknown law", DEFAULT_DAEMON_CONFIG,
     lambda d: d["controller"].__setitem__("law", "lqr"),
     "controller.law: expected one of pid, rc, ardsc, got 'lqr'"),
    ("a gain set's estimate outside its own bounds", DEFAULT_DAEMON_CONFIG,
     lambda d: d["controller"]["gain_sets"]["robust"]["adaptation"]["theta_max"].__setitem__(4, 20.0),
     "controller.gain_sets.robust.adaptation.theta_initial[4]: expected a value inside [theta_min, theta_max] = "
     "[9.98, 20]"),
    ("unknown gain set", DEFAULT_DAEMON_CONFIG,
     lambda d: d["controller"].__setitem__("gains", "fast"),
     "controller.gains: expected the name of a set in gain_sets"),
]


@pytest.mark.parametrize("what, source, mutate, message", CASES, ids=[c[0] for c in CASES])
def test_bad_config_names_file_and_key(tmp_path, what, source, mutate, message):
    path = _write_mutated(tmp_path, source, mutate)
    args = (path, DEFAULT_EMULATOR_CONFIG) if source == DEFAULT_DAEMON_CONFIG else (DEFAULT_DAEMON_CONFIG, path)
    with pytest.raises(ConfigError) as info:
        load_sim_config(*args)
    assert str(info.value).startswith(f"{path}: "), str(info.value)
    assert message in str(info.value)


def test_yaml_syntax_error_names_line(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("plant:\n  mass_kg: [600\n")
    with pytest.raises(ConfigError, match=re.escape(str(path)) + r": line \d+"):
        load_sim_config(DEFAULT_DAEMON_CONFIG, path)


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="nope.yaml: \\(file\\): expected a readable YAML file"):
        load_sim_config(tmp_path / "nope.yaml", DEFAULT_EMULATOR_CONFIG)


def test_cli_refuses_to_start_on_bad_config(tmp_path, capsys):
    path = _write_mutated(tmp_path, DEFAULT_DAEMON_CONFIG,
                          lambda d: d["controller"].__setitem__("u_max_V", -3))
    assert main(["sim", "--config", str(path), "--duration", "0.01"]) == 2
    err = capsys.readouterr().err
    assert f"{path}: controller.u_max_V: expected a positive number, got -3" in err


DAEMON_CASES = [
    ("an infinite timeout", lambda d: d["daemon"].__setitem__("stale_timeout_s", float("inf")),
     "daemon.stale_timeout_s: expected a finite number (a positive number), got inf"),
    ("a NaN limit", lambda d: d["limits"].__setitem__("tracking_error_max_m", float("nan")),
     "limits.tracking_error_max_m: expected a finite number (a positive number), got nan"),
    ("a soft limit beyond the stroke", lambda d: d["limits"].__setitem__("position_max_m", 5.0),
     "limits.position_max_m: expected a soft limit inside the stroke (<= 0.32 m, controller.geometry.stroke_max_m), got 5.0"),
    ("a trajectory beyond the soft limits", lambda d: d["trajectory"].__setitem__("amplitude_m", 5.0),
     "trajectory.amplitude_m: expected a trajectory inside the soft limits [-0.31, 0.31] m"),
    ("a command range the DBC signal cannot carry", lambda d: d["controller"].__setitem__("u_max_V", 12.0),
     "controller.u_max_V: expected a command range within [-10, 10] V, what ValveCommand.SpoolCommand carries"),
    ("a command limit the DBC signal cannot carry", lambda d: d["limits"].__setitem__("command_max_V", 10.5),
     "limits.command_max_V: expected a command range within [-10, 10] V"),
]


@pytest.mark.parametrize("what, mutate, message", DAEMON_CASES, ids=[c[0] for c in DAEMON_CASES])
def test_settings_the_loop_cannot_honour_are_refused_before_it_starts(tmp_path, what, mutate, message):
    """Bounds that are no bounds, limits beyond the stroke, commands the command signal cannot carry: refused at
    load with file and key (before, `hil run` started and met them in the loop: a traceback from encode, an end stop)."""
    from hil.process_config import load_daemon_config

    def with_dbc(d):
        d["dbc"] = str(DEFAULT_DAEMON_CONFIG.parent.parent / "dbc" / "vccs.dbc")
        mutate(d)
    path = _write_mutated(tmp_path, DEFAULT_DAEMON_CONFIG, with_dbc)
    with pytest.raises(ConfigError) as info:
        load_daemon_config(path)
    assert str(info.value).startswith(f"{path}: ") and message in str(info.value), str(info.value)


@pytest.mark.parametrize("argv", [["run", "--duration", "nan"], ["sim", "--duration", "-5"], ["demo", "--duration", "inf"],
                                  ["replay", "x.log", "--rate", "0"], ["sim", "--delay-ms", "-1"]])
def test_a_duration_that_cannot_end_is_refused_by_the_command_line(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert "expected a finite number" in capsys.readouterr().err


def test_a_key_given_twice_is_refused_naming_the_line(tmp_path):
    """The safe loader kept the last of two equal keys silently (a limit written twice: which one holds?)."""
    from hil.schema import load_yaml
    path = tmp_path / "twice.yaml"
    path.write_text("limits:\n  position_max_m: 0.31\n  position_max_m: 3.1\n")
    with pytest.raises(ConfigError, match=re.escape(f"{path}: line 3, column 3: expected valid YAML, got "
                                                    "\"key 'position_max_m' given twice in one mapping\"")):
        load_yaml(path)


def test_a_negative_cpu_number_is_refused():
    from hil.config import RealtimeConfig
    from hil.schema import build
    with pytest.raises(ConfigError, match=r"cpu_affinity\[0\]: expected a number >= 0, got -1"):
        build(RealtimeConfig, {"cpu_affinity": [-1]}, "daemon.yaml", "daemon.realtime")


def test_one_signal_for_two_quantities_is_refused(tmp_path):
    """`enable` on the spool command's own signal: the valve ran at a constant +1 V while the daemon believed it
    commanded -1.48 V."""
    from hil.process_config import load_daemon_config

    def mutate(d):
        d["dbc"] = str(DEFAULT_DAEMON_CONFIG.parent.parent / "dbc" / "vccs.dbc")
        smap = _load(DEFAULT_DAEMON_CONFIG.parent / "signals" / "vccs.yaml")
        smap["command"]["enable"] = {"message": "ValveCommand", "signal": "SpoolCommand"}
        d["signals"] = smap
    path = _write_mutated(tmp_path, DEFAULT_DAEMON_CONFIG, mutate)
    with pytest.raises(ConfigError, match=r"signals\.command\.enable: expected a signal no other quantity uses "
                                          r"\(ValveCommand\.SpoolCommand is already signals\.command\.valve_V\)"):
        load_daemon_config(path)


def test_a_dbc_with_two_messages_on_one_id_is_refused(tmp_path):
    """cantools warned "Overwriting message" and kept one: the daemon then waited 10 s for a stale fault."""
    from hil.codec import Codec
    dbc = (DEFAULT_DAEMON_CONFIG.parent.parent / "dbc" / "vccs.dbc").read_text()
    twin = dbc.replace("BO_ 272 EncoderPosition:", "BO_ 256 EncoderPosition:")
    assert twin != dbc
    path = tmp_path / "twin.dbc"
    path.write_text(twin)
    with pytest.raises(ValueError, match="messages ValveCommand and EncoderPosition have the same ID 0x100"):
        Codec(path)


def test_input_is_bounded_size_depth_and_quote(tmp_path):
    """A 20 MB list took 238 s and 5.7 GB; 100,000 levels of nesting gave a RecursionError traceback; a 50 MB
    string gave a 50 MB error line. Now each is a one-line ConfigError."""
    from hil.schema import MAX_YAML_BYTES, build, load_yaml
    from hil.config import Trajectory
    big = tmp_path / "big.yaml"
    big.write_text("x: [" + "1, " * (MAX_YAML_BYTES // 3) + "1]\n")
    with pytest.raises(ConfigError, match=r"big\.yaml: \(file\): expected a YAML file of at most 1024 KiB, got \d+ bytes"):
        load_yaml(big)
    deep = tmp_path / "deep.yaml"
    deep.write_text("x: " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(ConfigError, match=r"deep\.yaml: \(parse\): expected YAML nested a reasonable depth"):
        load_yaml(deep)
    with pytest.raises(ConfigError) as info:
        build(Trajectory, {"amplitude_m": "x" * 1_000_000, "frequency_Hz": 0.2}, "daemon.yaml", "trajectory")
    assert len(str(info.value)) < 300 and "(1000000 characters)" in str(info.value)


def test_an_inline_bus_profile_is_checked_like_any_section(tmp_path):
    """9 levels of YAML aliases in 6 KB made hil run hang at 3.55 GB: the inline profile went to python-can (and
    into error messages) unchecked."""
    from hil.transport.bus import resolve_profile
    with pytest.raises(ConfigError, match=r"daemon\.yaml: bus\.channel: expected a can\.Bus argument: a number, "
                                          r"a string \(at most 256 characters\), true, false or null, got a list of 3"):
        resolve_profile({"interface": "virtual", "channel": [[1] * 10] * 3}, "daemon.yaml")


def test_a_gain_set_runs_the_dsc_laws_with_its_own_bounds_and_rates(sim_config):
    """The robust set carries eq (7)'s bounds for +-30 % plants; the others run with the controller's."""
    from hil.control import make_controller
    ctl = sim_config[0].controller
    robust = make_controller(ctl, law="ardsc", gains="robust")
    paper = make_controller(ctl, law="ardsc", gains="paper")
    assert robust.adaptation is ctl.gain_sets["robust"].adaptation is ctl.adaptation_of("robust")
    assert robust.adaptation.theta_min[4] == 9.98 and robust.adaptation.gamma[4] == 1.0e-6
    assert paper.adaptation is ctl.adaptation is ctl.adaptation_of("paper")
    assert robust.step(0.0, 0.0, 4.5e6, 4.5e6, 0.001, 0.0) != paper.step(0.0, 0.0, 4.5e6, 4.5e6, 0.001, 0.0)
