"""The paper's published results (sec. 4) as the first yardstick, and the tuned set that beats them."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from hil.cli.main import main
from hil.config import load_sim_config
from hil.tools.sim import run_offline

RIG = Path(__file__).resolve().parents[1] / "config" / "rig_example"

# (law, case, gains) -> steady band [lo, hi] in mm that the run must stay inside.
BANDS = {
    ("ardsc", 2, "paper"): (-0.5, 0.4),   # paper: ARDSC case 2 "about -0.5 mm ~ 0.4 mm"
    ("rc", 2, "paper"): (-0.8, 0.8),      # paper: RC case 2 "about -0.8 mm ~ 0.6 mm"
    ("rc", 1, "paper"): (-0.4, 0.4),      # paper: RC case 1 "about -0.1 mm ~ 0.4 mm"
    ("ardsc", 2, "tuned"): (-0.1, 0.1),   # README "Beat the paper"
}


@pytest.fixture(scope="module")
def runs(sim_config):
    sim, plant = sim_config
    keys = list(BANDS) + [("pid", 1, "paper"), ("pid", 2, "paper")]
    return {k: run_offline(sim, plant, law=k[0], case=k[1], gains=k[2], duration_s=15.0).summary() for k in keys}


@pytest.mark.parametrize("key", list(BANDS), ids=lambda k: f"{k[0]}-case{k[1]}-{k[2]}")
def test_steady_error_inside_band(runs, key):
    lo, hi = BANDS[key]
    steady = runs[key]["steady"]
    assert lo <= steady["e_min_mm"] and steady["e_max_mm"] <= hi, steady


def test_tuned_set_does_not_saturate_the_valve_in_steady_state(runs, sim_config):
    assert runs[("ardsc", 2, "tuned")]["u_max_steady_V"] < 0.9 * sim_config[0].controller.u_max_V


@pytest.mark.parametrize("case", (1, 2))
def test_pid_is_several_mm_and_clearly_worse(runs, case):
    pid = runs[("pid", case, "paper")]["steady"]
    rc = runs[("rc", 2 if case == 2 else 1, "paper")]["steady"]
    pid_peak = max(-pid["e_min_mm"], pid["e_max_mm"])
    assert pid_peak > 2.0
    assert pid["e_rms_mm"] > 5 * rc["e_rms_mm"]


def test_sim_json_is_one_object_with_the_documented_keys(capsys):
    assert main(["sim", "--controller", "ardsc", "--case", "2", "--duration", "6", "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    d = json.loads(out)
    for key in ("controller", "case", "duration_s", "steady", "total", "u_max_V", "theta_hat_final"):
        assert key in d
    assert d["controller"] == "ardsc" and d["case"] == 2 and d["duration_s"] == 6.0
    assert set(d["steady"]) == {"e_min_mm", "e_max_mm", "e_rms_mm"} and len(d["theta_hat_final"]) == 6


def test_sim_plot_and_csv(tmp_path, capsys):
    png, csv = tmp_path / "run.png", tmp_path / "run.csv"
    assert main(["sim", "--duration", "1", "--plot", str(png), "--csv", str(csv)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    rows = csv.read_text().splitlines()
    assert rows[0].startswith("t_s,xd_m,x_m,e_m,u_V") and len(rows) == 1001
    assert "steady (t >= 5 s)" in capsys.readouterr().out


def _peak_mm(summary: dict) -> float:
    return max(-summary["steady"]["e_min_mm"], summary["steady"]["e_max_mm"])


def test_tuned_set_holds_ten_ms_of_command_delay(sim_config):
    # an ordinary computer is late now and then: the shipped tuned set keeps its band with the command
    # 10 ms late (README "Beat the paper"); the paper set there is +-0.64 mm
    sim, plant = sim_config
    late = run_offline(sim, plant, law="ardsc", case=2, gains="tuned", duration_s=15.0, delay_periods=10).summary()
    assert late["delay_s"] == pytest.approx(0.010) and _peak_mm(late) < 0.2, late["steady"]


def test_the_fast_rig_set_limit_cycles_with_five_ms_of_delay():
    # why it is not the shipped tuned set: 4x narrower when on time, at the rails when 5 ms late
    sim, plant = load_sim_config(RIG / "daemon.yaml", RIG / "emulator.yaml")
    on_time = run_offline(sim, plant, law="ardsc", case=2, gains="fast", duration_s=8.0).summary()
    late = run_offline(sim, plant, law="ardsc", case=2, gains="fast", duration_s=8.0, delay_periods=5).summary()
    assert _peak_mm(on_time) < 0.05 and _peak_mm(late) > 1.0 and late["u_max_steady_V"] == sim.controller.u_max_V


def test_sim_delay_must_be_whole_periods(capsys):
    with pytest.raises(SystemExit, match="--delay-ms 0.5: expected a whole number of control periods"):
        main(["sim", "--delay-ms", "0.5", "--duration", "1"])
    assert main(["sim", "--delay-ms", "2", "--duration", "1"]) == 0
    assert "command delay 2 ms" in capsys.readouterr().out
