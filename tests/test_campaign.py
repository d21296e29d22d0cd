"""Campaigns (hil/tools/campaign): the design from one seed, runs on a local Dask cluster, the Parquet table
identical whatever the number of workers and after an interrupted campaign is resumed; the report."""
from __future__ import annotations

import hashlib

import numpy as np
import pyarrow.parquet as pq  # the campaign extra (in the test extra: CI installs it)
import pytest
import yaml

from hil.cli.demo_cmd import interrupt_process
from hil.cli.main import main
from hil.errors import ConfigError
from hil.tools.campaign.execute import QUIET_WORKERS, finished_runs, run_campaign, run_inputs
from hil.tools.campaign.run import run_one
from hil.tools.campaign.spec import load_spec
from tests.procs import ROOT, strict_json


def _spec(tmp_path, file="spec.yaml", **changes):
    data = {"name": "ci", "config": str(ROOT / "config" / "daemon.yaml"),
            "plant_config": str(ROOT / "config" / "emulator.yaml"), "case": 2, "duration_s": 6.0, "plants": 20,
            "seed": 11, "laws": [{"law": "pid", "gains": "paper"}, {"law": "ardsc", "gains": "paper"}],
            "factors": {"plant.mass_kg": {"relative": [-0.3, 0.3]}, "plant.bulk_modulus_Pa": {"relative": [-0.3, 0.3]},
                        "disturbance.amplitude_N": {"uniform": [0.0, 120.0]},
                        "sensors.pressure_noise_std_Pa": {"uniform": [0.0, 2.0e4]}}}
    data.update(changes)
    path = tmp_path / file
    path.write_text(yaml.safe_dump(data, sort_keys=False))  # the factors in the order written
    return path


STEPS = {"kind": "steps", "levels_m": [0.0, 0.05, -0.05, 0.0], "hold_s": 1.5, "transition_s": 0.5}


def _rows(tmp_path, file="spec.yaml", **changes):
    """The rows of a spec's runs, run here one after another (no cluster)."""
    return [run_one(r) for r in run_inputs(load_spec(_spec(tmp_path, file, **changes)))]


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_40_run_campaign_gives_the_same_table_on_1_and_2_workers_and_after_a_resume(tmp_path):
    spec = load_spec(_spec(tmp_path))
    assert spec.runs == 40
    one = run_campaign(spec, tmp_path / "one", workers=1)
    two = run_campaign(spec, tmp_path / "two", workers=2)
    assert one["runs"] == two["runs"] == 40
    table = pq.read_table(tmp_path / "one" / "results.parquet")
    assert repr(table.to_pylist()) == repr(pq.read_table(tmp_path / "two" / "results.parquet").to_pylist())
    assert _sha(tmp_path / "one" / "results.parquet") == _sha(tmp_path / "two" / "results.parquet")
    assert table.column("run").to_pylist() == list(range(40))
    assert set(table.column("law").to_pylist()) == {"pid", "ardsc"}
    # interrupted after its third task: the finished parts stay; --resume runs only the rest
    class Interrupted(Exception):
        pass

    def stop_after_three(done, total, elapsed_s):
        if done >= 12:
            raise Interrupted
    with pytest.raises(Interrupted):
        run_campaign(spec, tmp_path / "cut", workers=2, progress=stop_after_three)
    kept = finished_runs(tmp_path / "cut")
    assert 12 <= len(kept) < 40
    resumed = run_campaign(spec, tmp_path / "cut", workers=2, resume=True)
    assert resumed["resumed_from"] == len(kept) and resumed["ran_now"] == 40 - len(kept)
    assert _sha(tmp_path / "cut" / "results.parquet") == _sha(tmp_path / "one" / "results.parquet")


def test_the_design_comes_from_the_seed_alone(tmp_path):
    spec = load_spec(_spec(tmp_path))
    a, b = spec.design(), load_spec(_spec(tmp_path)).design()
    assert (a == b).all() and a.shape == (20, 4)
    column = {f.name: a[:, j] for j, f in enumerate(spec.factors)}
    mass = column["plant.mass_kg"] / 600.0 - 1.0  # relative to Table 1's 600 kg
    assert -0.3 <= mass.min() and mass.max() <= 0.3
    # a Latin hypercube: one plant in each twentieth of every factor's range
    assert sorted((column["disturbance.amplitude_N"] / 120.0 * 20).astype(int).tolist()) == list(range(20))
    assert not (load_spec(_spec(tmp_path, seed=12)).design() == a).all()


@pytest.mark.parametrize("changes, key, expected", [
    ({"factors": {"plant.mas_kg": {"relative": [-0.3, 0.3]}}}, "factors.plant.mas_kg", "a factor: one of plant.mass_kg"),
    ({"factors": {"plant.mass_kg": {"gauss": [1, 2]}}}, "factors.plant.mass_kg", "one distribution"),
    ({"factors": {"plant.mass_kg": {"uniform": [700, 500]}}}, "factors.plant.mass_kg.uniform", "low < high"),
    ({"factors": {"delay_periods": {"choice": [0, 1.5]}}}, "factors.delay_periods", "whole numbers"),
    ({"factors": {"plant.step_s": {"relative": [-0.1, 0.1]}}}, "factors.plant.step_s", "a factor: one of"),
    ({"factors": {"sensors.noise_m": {"uniform": [0, 1]}}}, "factors.sensors.noise_m", "sensors.encoder_noise_std_m"),
    # a draw the config files would refuse refuses the spec (a normal's low tail, 1 plant in 20 of the hypercube)
    ({"factors": {"plant.mass_kg": {"normal": [600.0, 400.0]}}}, "factors.plant.mass_kg", "a positive number (plant"),
    ({"factors": {"sensors.pressure_noise_std_Pa": {"normal": [0.0, 1.0e3]}}}, "factors.sensors.pressure_noise_std_Pa",
     "a number >= 0 (plant"),
    ({"laws": [{"law": "ardsc", "gains": "fast"}]}, "laws[0].gains", "a gain set of the config"),
    ({"trajectories": {"steps": STEPS}}, "trajectories", "a factor trajectory"),
    ({"trajectories": {"config": STEPS}, "factors": {"trajectory": {"choice": ["config"]}}}, "trajectories.config",
     "another name (config is the base config's trajectory)"),
    ({"trajectories": {"steps": STEPS}, "factors": {"trajectory": {"choice": ["config", "stairs"]}}},
     "factors.trajectory.choice", "a list of different names among config, steps"),
    ({"trajectories": {"steps": STEPS}, "factors": {"trajectory": {"uniform": [0, 1]}}}, "factors.trajectory",
     "{choice: [names]} among config, steps"),
    # checked as the daemon checks its trajectory.profile: 0.5 m leaves the soft limits
    ({"trajectories": {"far": STEPS | {"levels_m": [0.0, 0.5]}}, "factors": {"trajectory": {"choice": ["far"]}}},
     "trajectories.far", "a reference the cylinder can follow"),
    ({"laws": [{"law": "ardsc", "gains": "paper", "adaptation": {"theta_initial": [1, 1, 1, 1, 1, 1]}}]},
     "laws[0].adaptation.theta_initial", "one of theta_min, theta_max, gamma"),
    ({"laws": [{"law": "ardsc", "gains": "paper", "adaptation": {"gamma": [1.0, 2.0]}}]},
     "laws[0].adaptation.gamma", "a list of 6 numbers"),
    # the daemon config's own checks: bounds in order, the initial estimates (eq (6)) inside them (eq (7))
    ({"laws": [{"law": "rc", "gains": "paper", "adaptation": {"theta_max": [1e-3, 6.0, 6.24e5, 2.5e-7, 20.39, 3.06e5]}}]},
     "laws[0].adaptation.theta_max[0]", "a bound >= theta_min[0]"),
    ({"laws": [{"law": "rc", "gains": "paper", "adaptation": {"theta_min": [1.8e-3, 4.5, 6.23e5, 1.5e-7, 20.37, 3.05e5]}}]},
     "laws[0].adaptation.theta_initial[0]", "a value inside [theta_min, theta_max] = [0.0018, 0.0019]"),
    ({"laws": [{"law": "pid", "gains": "paper", "adaptation": {"gamma": [0, 0, 0, 0, 0, 0]}}]},
     "laws[0].adaptation", "none on a pid entry"),
    ({"laws": [{"law": "pid", "gains": "paper"}, {"law": "rc", "gains": "paper", "label": "pid/paper"}]},
     "laws[1].label", "a label no other entry has"),
    # a law entry's own gain_overrides, checked as the daemon config checks its gain sets
    ({"laws": [{"law": "ardsc", "gains": "paper", "gain_overrides": {"kp_V_per_m": 400.0}}]},
     "laws[0].gain_overrides.kp_V_per_m", "one of the known keys (disturbance_bound_m_s2"),
    ({"laws": [{"law": "ardsc", "gains": "paper", "gain_overrides": {"tau2_s": 0.0}}]},
     "laws[0].gain_overrides.tau2_s", "a positive number"),
    ({"sampling": "halton"}, "sampling", "one of random, latin_hypercube, sobol, grid"),
    ({"plants": None}, "plants", "this key to be set (how many plants latin_hypercube draws)"),
    ({"factors": {"plant.mass_kg": {"relative": [-0.3, 0.3], "levels": 3}}}, "factors.plant.mass_kg.levels",
     "levels only with sampling: grid"),
    ({"factors": {"plant.mass_kg": {"grid": [500.0, 600.0]}}}, "factors.plant.mass_kg.grid", "sampling: grid"),
    ({"sampling": "grid", "plants": None, "factors": {"plant.mass_kg": {"relative": [-0.3, 0.3]}}},
     "factors.plant.mass_kg", "levels: N beside the relative (sampling: grid), or {grid: [values]}"),
    ({"sampling": "grid", "plants": None, "factors": {"plant.mass_kg": {"relative": [-0.3, 0.3], "levels": 0}}},
     "factors.plant.mass_kg.levels", "a whole number of levels >= 1"),
    ({"sampling": "grid", "plants": None, "factors": {"delay_periods": {"choice": [0, 1], "levels": 2}}},
     "factors.delay_periods.levels", "no levels beside a choice"),
    ({"sampling": "grid", "plants": 20, "factors": {"plant.mass_kg": {"relative": [-0.3, 0.3], "levels": 3},
                                                    "delay_periods": {"grid": [0, 1]}}},
     "plants", "the grid's 3 x 2 = 6 plants (or no plants key)"),
])
def test_a_bad_spec_names_its_key(tmp_path, changes, key, expected):
    with pytest.raises(ConfigError) as info:
        load_spec(_spec(tmp_path, **changes))
    assert info.value.key == key and expected in info.value.expected, str(info.value)


def test_resume_refuses_another_campaign_and_a_new_one_refuses_a_used_folder(tmp_path, capsys):
    out = tmp_path / "out"
    laws = [{"law": "pid", "gains": "paper"}, {"law": "ardsc", "gains": "paper"},
            {"law": "ardsc", "gains": "paper", "label": "ardsc/wide", "adaptation": WIDE}]
    small = _spec(tmp_path, plants=2, laws=laws)
    assert main(["campaign", str(small), "--out", str(out), "--workers", "1", "--json"]) == 0
    assert strict_json(capsys.readouterr().out)["runs"] == 6
    assert main(["campaign", str(small), "--out", str(out), "--workers", "1"]) == 2
    assert "--out: expected a new folder (or --resume" in capsys.readouterr().err
    assert main(["campaign", str(_spec(tmp_path, "other.yaml", plants=2, seed=99)), "--out", str(out), "--resume"]) == 2
    assert "digest differs" in capsys.readouterr().err
    assert main(["campaign", "report", str(out), "--json"]) == 0
    report = strict_json(capsys.readouterr().out)
    assert list(report["laws"]) == ["pid/paper", "ardsc/paper", "ardsc/wide"]  # two entries of one law/gains, apart
    assert [law["plants"] for law in report["laws"].values()] == [2, 2, 2]
    assert all((out / p).name in report["pictures"][i] for i, p in enumerate(["report_distribution.png",
                                                                              "report_factors.png"]))
    worst = report["laws"]["pid/paper"]["worst"][0]
    assert main(["campaign", "rerun", str(out), str(worst["run"])]) == 0
    again = strict_json(capsys.readouterr().out)
    assert again["steady_abs_max_mm"] == worst["steady_abs_max_mm"]  # the same run, alone, to the bit
    _spec(tmp_path, plants=2, seed=99, laws=laws)  # the campaign's own spec changed since: its runs are no longer its own
    assert main(["campaign", "rerun", str(out), "0"]) == 2
    assert "changed since (digest differs)" in capsys.readouterr().err


def test_sensor_noise_reaches_the_law_and_is_seeded_by_the_plant(tmp_path):
    one_law = {"plants": 2, "laws": [{"law": "ardsc", "gains": "paper"}]}
    exact = _rows(tmp_path, factors={}, **one_law)
    noise = {"sensors.encoder_noise_std_m": {"choice": [2.0e-5]}, "sensors.pressure_noise_std_Pa": {"choice": [2.0e4]}}
    noisy = _rows(tmp_path, factors=noise, **one_law)
    assert _rows(tmp_path, factors=noise, **one_law) == noisy  # seeded: the same runs again, to the bit
    # 20 um and 0.2 bar of noise through the daemon's estimator: the steady band's low edge moves by 0.14 mm here
    # (6 s runs; one 15 s run of hil sim's, noise seed 3: -0.33 .. +0.32 mm becomes -0.30 .. +0.45 mm)
    assert abs(noisy[0]["steady_e_min_mm"] - exact[0]["steady_e_min_mm"]) > 0.05
    # the two plants are the same plant here: only their noise differs (a seed of its own each)
    assert exact[0]["steady_abs_max_mm"] == exact[1]["steady_abs_max_mm"] and "noise_seed" not in exact[0]
    assert noisy[0]["noise_seed"] != noisy[1]["noise_seed"]
    assert noisy[0]["steady_abs_max_mm"] != noisy[1]["steady_abs_max_mm"]
    # the rig's quiet sensors (1 um, 0.005 bar, no noise): the law sees nearly the true state
    quiet = _rows(tmp_path, factors={"sensors.encoder_resolution_m": {"choice": [1.0e-6]}}, **one_law)
    assert quiet[0]["steady_abs_max_mm"] != exact[0]["steady_abs_max_mm"]
    assert abs(quiet[0]["steady_abs_max_mm"] - exact[0]["steady_abs_max_mm"]) < 0.005


#: eq (7)'s bounds +-40 % about the true theta of Table 1's plant (the shipped ones are +-0.05 % for theta 3..6)
WIDE = {"theta_min": [0.001, 3.0, 3.7e5, 1.0e-7, 12.0, 1.8e5], "theta_max": [0.0025, 7.5, 8.8e5, 3.0e-7, 29.0, 4.3e5]}


def test_a_law_entry_runs_with_its_own_adaptation_and_label(tmp_path):
    laws = [{"law": "ardsc", "gains": "paper"},
            {"law": "ardsc", "gains": "paper", "label": "ardsc/wide", "adaptation": WIDE | {"gamma": [0.0] * 6}}]
    base, wide = _rows(tmp_path, plants=1, factors={}, laws=laws)
    assert (base["label"], wide["label"]) == ("ardsc/paper", "ardsc/wide") and wide["law"] == "ardsc"
    # Gamma 0 (eq (23)): the estimates stay at theta_initial; the wider bounds raise the robust terms of (18) and
    # (21) (dth = theta_max - theta_min, hil/control/dsc.py): the command saturates (10 V against 6.1 V) and the
    # steady error grows (0.45 against 0.17 mm, 6 s runs)
    assert wide["theta_hat_1"] == 0.0017 != base["theta_hat_1"]
    assert wide["u_peak_V"] > base["u_peak_V"] + 1.0 and wide["steady_abs_max_mm"] > base["steady_abs_max_mm"]


def test_a_gain_set_brings_its_bounds_and_an_entrys_adaptation_still_wins(tmp_path):
    """gains: robust runs with the set's own eq (7) bounds (config/daemon.yaml); an entry's adaptation replaces them."""
    laws = [{"law": "ardsc", "gains": "robust"},
            {"law": "ardsc", "gains": "robust", "label": "ardsc/frozen", "adaptation": {"gamma": [0.0] * 6}}]
    robust, frozen = _rows(tmp_path, plants=1, factors={}, laws=laws)
    assert robust["theta_hat_5"] != 20.3791 and frozen["theta_hat_5"] == 20.3791  # Gamma 0: the estimates stay
    assert not 20.37 <= robust["theta_hat_5"] <= 20.39  # outside the controller's own bounds: the set's were used


def test_a_law_entrys_gain_overrides_change_only_its_own_gains(tmp_path):
    laws = [{"law": "ardsc", "gains": "tuned", "label": "ardsc/k1=70", "gain_overrides": {"k1_per_s": 70}},
            {"law": "ardsc", "gains": "tuned"}]
    faster, base = _rows(tmp_path, plants=1, factors={}, laws=laws)
    assert faster["label"] == "ardsc/k1=70" and faster["gains"] == "tuned"
    # a faster s1, a smaller error (README): 0.030 against 0.035 mm here (6 s runs), for 9.2 V of peak command
    # against 6.9 V
    assert faster["steady_abs_max_mm"] < base["steady_abs_max_mm"] and faster["u_peak_V"] > base["u_peak_V"]
    # the next entry of the same set runs with the config's gains, as it does alone
    alone, = _rows(tmp_path, "alone.yaml", plants=1, factors={}, laws=laws[1:])
    assert alone["steady_abs_max_mm"] == base["steady_abs_max_mm"]
    # a set's own eq (7) bounds stay with its overridden gains (config/daemon.yaml's robust set)
    robust, = _rows(tmp_path, "robust.yaml", plants=1, factors={},
                    laws=[{"law": "ardsc", "gains": "robust", "gain_overrides": {"k1_per_s": 60.0}}])
    assert not 20.37 <= robust["theta_hat_5"] <= 20.39  # outside the controller's own bounds: the set's were used


def test_initial_estimates_are_factors_inside_each_entrys_bounds(tmp_path):
    theta_1 = {"estimate.theta_1": {"relative": [-0.3, 0.3]}}
    with pytest.raises(ConfigError) as info:  # the shipped bounds of theta_1 are 0.0017 -12 % .. +12 %
        load_spec(_spec(tmp_path, factors=theta_1, laws=[{"law": "rc", "gains": "paper"}]))
    assert info.value.key == "factors.estimate.theta_1", str(info.value)
    assert "[0.0015, 0.0019] (the adaptation of laws[0]'s gain set (or the controller's), eq (7); plant" in \
        info.value.expected
    wide_theta_1 = WIDE | {"theta_max": [0.0018, *WIDE["theta_max"][1:]]}
    with pytest.raises(ConfigError) as info:
        load_spec(_spec(tmp_path, factors=theta_1, laws=[{"law": "rc", "gains": "paper", "adaptation": wide_theta_1}]))
    assert info.value.key == "factors.estimate.theta_1" and "[0.001, 0.0018] (laws[0].adaptation, eq (7); plant" in \
        info.value.expected
    drawn = theta_1 | {"estimate.theta_5": {"relative": [-0.3, 0.3]}}
    laws = [{"law": "rc", "gains": "paper", "adaptation": WIDE}, {"law": "ardsc", "gains": "paper", "adaptation": WIDE}]
    rc, ardsc = _rows(tmp_path, plants=1, factors=drawn, laws=laws)
    # RC keeps its estimates (no adaptation): its final ones are the drawn initial ones; ARDSC starts from them
    assert (rc["theta_hat_1"], rc["theta_hat_5"]) == (rc["estimate.theta_1"], rc["estimate.theta_5"])
    assert rc["estimate.theta_1"] != 0.0017 and ardsc["estimate.theta_5"] == rc["estimate.theta_5"]
    assert ardsc["theta_hat_5"] != ardsc["estimate.theta_5"]


def test_the_trajectory_is_a_factor_among_named_profiles(tmp_path):
    one_law = {"laws": [{"law": "ardsc", "gains": "paper"}]}
    sine = _rows(tmp_path, plants=1, factors={}, **one_law)[0]
    # two plants of a Latin hypercube in one factor of two names: one plant each
    rows = _rows(tmp_path, plants=2, factors={"trajectory": {"choice": ["config", "steps"]}},
                 trajectories={"steps": STEPS}, **one_law)
    by_name = {r["trajectory"]: r for r in rows}
    assert set(by_name) == {"config", "steps"}
    assert by_name["config"]["steady_abs_max_mm"] == sine["steady_abs_max_mm"]  # the base config's sine, to the bit
    # the steps' last move (-50 to 0 mm over 5.5 .. 6 s) lies in the steady window (t >= 5 s): 0.75 mm against
    # the sine's 0.17 mm
    assert by_name["steps"]["steady_abs_max_mm"] > 2.0 * sine["steady_abs_max_mm"]
    # a file profile (relative to the spec): its file is part of the campaign's digest (a resume must refuse it)
    (tmp_path / "cycle.csv").write_text("time_s,position_m\n0.0,0.0\n2.0,0.02\n4.0,0.0\n")
    file_spec = _spec(tmp_path, plants=1, factors={"trajectory": {"choice": ["cycle"]}},
                      trajectories={"cycle": {"kind": "file", "path": "cycle.csv"}}, **one_law)
    digest = load_spec(file_spec).digest()
    (tmp_path / "cycle.csv").write_text("time_s,position_m\n0.0,0.0\n2.0,0.03\n4.0,0.0\n")
    assert load_spec(file_spec).digest() != digest


def test_the_report_ranks_a_factor_of_names_by_the_correlation_ratio_of_ranks(tmp_path):
    import json

    import pyarrow as pa
    from scipy.stats import spearmanr

    from hil.tools.campaign.report import campaign_report
    rng = np.random.default_rng(5)
    names = ["config", "steps"] * 20
    noise = rng.random(40)
    err = [0.1 + n + (0.5 if name == "steps" else 0.0) for name, n in zip(names, noise)]  # steps hurt
    mass = rng.random(40) * 100 + 550
    rows = {"run": list(range(40)), "plant": list(range(40)), "label": ["ardsc/paper"] * 40, "law": ["ardsc"] * 40,
            "gains": ["paper"] * 40, "trajectory": names, "plant.mass_kg": mass.tolist(), "steady_abs_max_mm": err}
    meta = {"name": "t", "laws": ["ardsc/paper"], "factors": ["plant.mass_kg", "trajectory"], "plants": 40}
    table = pa.Table.from_pydict(rows).replace_schema_metadata({"campaign": json.dumps(meta)})
    pq.write_table(table, tmp_path / "results.parquet")
    law = campaign_report(tmp_path)["laws"]["ardsc/paper"]
    assert law["hurts_most"] == "trajectory" and [r["factor"] for r in law["ranking"]] == ["trajectory",
                                                                                         "plant.mass_kg"]
    # for two names, eta is |rho| of the error against the names as 0 and 1
    indicator = [1.0 if n == "steps" else 0.0 for n in names]
    assert law["ranking"][0]["eta"] == pytest.approx(abs(spearmanr(indicator, err).statistic), rel=1e-12)
    assert law["ranking"][1]["spearman"] == pytest.approx(spearmanr(mass, err).statistic, rel=1e-12)


def test_a_grid_is_the_full_factorial_of_the_factors_levels(tmp_path):
    factors = {"plant.mass_kg": {"relative": [-0.3, 0.3], "levels": 3},
               "plant.friction_N_s_per_m": {"normal": [3150.0, 300.0], "levels": 2},
               "disturbance.amplitude_N": {"grid": [0.0, 120.0]},
               "trajectory": {"choice": ["config", "steps"]}}
    spec = load_spec(_spec(tmp_path, sampling="grid", plants=None, factors=factors, trajectories={"steps": STEPS}))
    assert spec.plants == 3 * 2 * 2 * 2 and spec.runs == 48
    design = spec.design()
    assert design[:, 0].tolist() == pytest.approx([420.0] * 8 + [600.0] * 8 + [780.0] * 8)  # -30 %, 0, +30 %
    # a normal's two levels: its quartiles, 3150 -+ 0.674 sd
    assert sorted(set(design[:, 1].round(6))) == pytest.approx([3150.0 - 202.35, 3150.0 + 202.35], abs=0.01)
    assert design[:4, 2:].tolist() == [[0.0, 0.0], [0.0, 1.0], [120.0, 0.0], [120.0, 1.0]]  # the last one fastest
    assert len({tuple(row) for row in design.tolist()}) == 24  # every combination once
    assert load_spec(_spec(tmp_path, sampling="grid", plants=24, factors=factors,
                           trajectories={"steps": STEPS})).plants == 24
    runs = run_inputs(spec)
    assert [r.factors["trajectory"] for r in runs[:8:2]] == ["config", "steps", "config", "steps"]
    assert {r.factors["disturbance.amplitude_N"] for r in runs} == {0.0, 120.0}


@pytest.mark.parametrize("runs, workers", [(200, 2), (200, 1), (7, 4), (1, 2), (4000, 2)])
def test_tasks_shrink_towards_the_end_so_no_worker_waits_long_for_the_last(runs, workers):
    from hil.tools.campaign.execute import RUNS_PER_TASK, TAIL_ROUNDS, tasks_of
    tasks = tasks_of(list(range(runs)), workers)
    sizes = [len(t) for t in tasks]
    assert [r for t in tasks for r in t] == list(range(runs))  # every run once, in order
    assert sizes == sorted(sizes, reverse=True) and max(sizes) <= RUNS_PER_TASK and sizes[-1] == 1
    for i, size in enumerate(sizes):  # none holds more than its share of what was left
        left = sum(sizes[i:])
        assert size <= max(1, -(-left // (TAIL_ROUNDS * workers)))
    if runs == 200 and workers == 2:  # 9 full tasks of 16, then ever smaller down to four of one run
        assert sizes[:9] == [RUNS_PER_TASK] * 9 and sizes[9:] == [14, 11, 8, 6, 5, 3, 3, 2, 1, 1, 1, 1]


def _worker_settings() -> tuple:
    import os

    import dask
    return (*(dask.config.get(k) for k in sorted(QUIET_WORKERS)), os.environ.get("MALLOC_TRIM_THRESHOLD_"))


def test_the_local_clusters_workers_run_with_the_profiler_and_monitors_turned_down_and_no_malloc_trimming():
    from hil.tools.campaign.execute import dask_client
    with dask_client(1, None) as client:
        settings = set(client.run(_worker_settings).values())
    assert settings == {(*(QUIET_WORKERS[k] for k in sorted(QUIET_WORKERS)), None)}


def test_a_campaign_on_a_scheduler_and_workers_of_their_own_gives_the_local_table(tmp_path):
    """As on a cluster: `dask scheduler` and `dask worker` started as processes of their own (on loopback, no
    dashboards), the campaign sent to the scheduler's address; the table is the one of a local cluster."""
    import json
    import os
    import subprocess
    import sys
    import time
    spec = load_spec(_spec(tmp_path, plants=6))
    run_campaign(spec, tmp_path / "local", workers=1)
    address_file = tmp_path / "scheduler.json"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    common = ["--host", "127.0.0.1", "--no-dashboard"]
    scheduler = subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--port", "0", *common,
                                  "--scheduler-file", str(address_file)], env=env, stderr=subprocess.DEVNULL)
    workers = None
    try:
        deadline = time.monotonic() + 60
        while not address_file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(address_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:"), address
        workers = subprocess.Popen([sys.executable, "-m", "dask", "worker", address, "--nworkers", "2", "--nthreads",
                                    "1", *common], env=env, stderr=subprocess.DEVNULL)
        from distributed import Client
        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=120)  # a worker that never comes fails here, not in a hang
        summary = run_campaign(spec, tmp_path / "cluster", scheduler=address)
    finally:
        for proc in (workers, scheduler):
            if proc is not None:
                interrupt_process(proc, timeout_s=30)
    assert summary["runs"] == spec.runs == 12
    assert _sha(tmp_path / "cluster" / "results.parquet") == _sha(tmp_path / "local" / "results.parquet")


def test_the_dask_config_file_the_help_gives_for_a_cluster_of_ones_own_sets_what_the_local_cluster_sets():
    import dask
    import yaml

    from hil.cli.campaign_cmd import EPILOG
    file_text = EPILOG.split("vccs-hil.yaml:\n", 1)[1].split("\n\n", 1)[0].rstrip().removesuffix(")")
    with dask.config.set(yaml.safe_load(file_text)):
        assert {k: dask.config.get(k) for k in QUIET_WORKERS} == QUIET_WORKERS
