"""The robust gain search (a campaign spec's search section): every candidate on the same plants, the same
ranking from a Dask cluster as from runs one after another, the winner's file a gain set the daemon config
accepts and that gives the winner's figures again, a bad section refused by its key, an interrupted search
resumed."""
from __future__ import annotations

import dataclasses
import hashlib
import json

import numpy as np
import pyarrow as pa
import pytest
import yaml

from hil.cli.main import main
from hil.config import GainSet, load_sim_config
from hil.errors import ConfigError
from hil.schema import build, load_yaml
from hil.tools.campaign.execute import finished_runs, run_campaign, run_inputs
from hil.tools.campaign.ranking import search_ranking, search_result
from hil.tools.campaign.run import LawEntry, run_one
from hil.tools.campaign.spec import load_spec
from tests.procs import ROOT, strict_json

#: a 2 x 2 grid about the tuned set (k1 50, k2 30): four candidates and the base, on four plants
GRID = {"k1_per_s": [35.0, 70.0], "k2_per_s": [20.0, 45.0]}


def _spec(tmp_path, file="search.yaml", **changes):
    data = {"name": "ci_search", "config": str(ROOT / "config" / "daemon.yaml"),
            "plant_config": str(ROOT / "config" / "emulator.yaml"), "case": 2, "duration_s": 6.0, "plants": 4,
            "seed": 17, "factors": {"plant.mass_kg": {"relative": [-0.3, 0.3]},
                                    "plant.bulk_modulus_Pa": {"relative": [-0.3, 0.3]},
                                    "disturbance.amplitude_N": {"uniform": [0.0, 120.0]}},
            "search": {"law": "ardsc", "gains": "tuned", "grid": GRID}}
    data.update(changes)
    path = tmp_path / file
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def searched(tmp_path_factory):
    """A tiny search run once on a local cluster of one worker: (spec file, its folder, the spec)."""
    tmp = tmp_path_factory.mktemp("search")
    path = _spec(tmp)
    spec = load_spec(path)
    run_campaign(spec, tmp / "out", workers=1)
    return path, tmp / "out", spec


def test_a_search_on_a_cluster_ranks_as_the_same_runs_one_after_another(searched):
    path, out, spec = searched
    assert [e.label for e in spec.laws] == ["ardsc/tuned", *(f"ardsc/tuned#{i}" for i in range(1, 5))]
    assert spec.runs == 20
    result = search_result(out)
    rows = [run_one(r) for r in run_inputs(spec)]  # no cluster
    serial = search_ranking(pa.Table.from_pylist(rows).to_pydict(),
                            json.loads((out / "campaign.json").read_text())["search"])
    assert serial["ranking"] == result["ranking"] and serial["gain_set"] == result["gain_set"]
    # every candidate met the same four plants; its objective is the p95 of its own rows, the ranking ascends
    by_label = {label: [r for r in rows if r["label"] == label] for label in spec.search.labels}
    plants = {label: [(r["plant"], r["plant.mass_kg"], r["disturbance.amplitude_N"]) for r in got]
              for label, got in by_label.items()}
    assert all(p == plants["ardsc/tuned"] for p in plants.values()) and len(plants["ardsc/tuned"]) == 4
    for e in result["ranking"]:
        assert e["objective"] == np.percentile([r["steady_abs_max_mm"] for r in by_label[e["label"]]], 95)
    objectives = [e["objective"] for e in result["ranking"]]
    assert objectives == sorted(objectives) and len(set(objectives)) == 5  # the overrides reached the law
    winner = result["winner"]
    assert winner["rank"] == 1 and winner["gains"] == result["base"]["gains"] | spec.search.candidates[winner["candidate"]]
    assert result["base"]["gains"] == {"k1_per_s": 50.0, "k2_per_s": 30.0}
    assert [p.rpartition("/")[2] for p in result["files"]] == ["gain_set.yaml", "search.png"]


def test_the_winners_file_is_a_gain_set_the_daemon_config_accepts_and_gives_its_figures_again(searched, tmp_path):
    path, out, spec = searched
    result = search_result(out)
    text = (out / "gain_set.yaml").read_text()
    winner = result["winner"]
    assert f"{winner['label']}: {winner['objective']:.4g};" in text and "p95 of steady_abs_max_mm" in text
    assert f"digest {spec.digest()[:12]}" in text and "(the base set)" in text
    (name, gain_set), = load_yaml(out / "gain_set.yaml").items()
    assert name == "ci_search" and gain_set["ardsc"] == result["gain_set"]["ardsc"]
    # pasted into controller.gain_sets of a copy of the daemon config, loaded by the daemon config's checker
    daemon = load_yaml(ROOT / "config" / "daemon.yaml")
    daemon["controller"]["gain_sets"][name] = gain_set
    copy = tmp_path / "daemon.yaml"
    copy.write_text(yaml.safe_dump(daemon, sort_keys=False))
    sim, _ = load_sim_config(copy, ROOT / "config" / "emulator.yaml")
    assert sim.controller.gain_set(name).ardsc.k1_per_s == winner["gains"]["k1_per_s"]
    assert sim.controller.gain_set(name).pid == sim.controller.gain_set("tuned").pid
    # the gain set by its name gives the winner's rows again, plant for plant, to the bit
    import pyarrow.parquet as pq
    table = pq.read_table(out / "results.parquet").to_pylist()
    for run in run_inputs(spec):
        if run.entry.label == winner["label"]:
            alone = dataclasses.replace(run, entry=LawEntry("ardsc", name), config=str(copy))
            assert run_one(alone)["steady_abs_max_mm"] == table[run.run]["steady_abs_max_mm"]
    # a value the daemon would refuse, in the file, is refused by the same checker
    gain_set["ardsc"]["k1_per_s"] = -1.0
    copy.write_text(yaml.safe_dump(daemon, sort_keys=False))
    with pytest.raises(ConfigError) as info:
        load_sim_config(copy, ROOT / "config" / "emulator.yaml")
    assert info.value.key == f"controller.gain_sets.{name}.ardsc.k1_per_s"


def test_resume_finishes_an_interrupted_search(searched, tmp_path, capsys):
    path, out, spec = searched

    class Interrupted(Exception):
        pass

    def stop_after_a_task(done, total, elapsed_s):
        raise Interrupted
    with pytest.raises(Interrupted):
        run_campaign(spec, tmp_path / "cut", workers=1, progress=stop_after_a_task)
    kept = finished_runs(tmp_path / "cut")
    assert 0 < len(kept) < 20
    assert main(["campaign", str(path), "--out", str(tmp_path / "cut"), "--workers", "1", "--resume", "--json"]) == 0
    summary = strict_json(capsys.readouterr().out)
    assert summary["resumed_from"] == len(kept) and summary["ran_now"] == 20 - len(kept)
    assert summary["search"]["winner"]["label"] == search_result(out)["winner"]["label"]
    for name in ("results.parquet", "gain_set.yaml"):
        assert _sha(tmp_path / "cut" / name) == _sha(out / name)


def test_a_search_is_ranked_by_the_share_inside_a_band_with_ties_by_the_percentile():
    errors = {"a": [0.1, 0.2, 0.9, 1.0], "b": [0.4, 0.45, 0.6, 0.7], "c": [0.3, 0.3, 0.3, 2.0]}
    columns = {"label": [lab for lab in errors for _ in range(4)],
               "steady_abs_max_mm": [e for lab in errors for e in errors[lab]]}
    search = {"law": "ardsc", "labels": list(errors), "candidates": [{}, {"k1_per_s": 35.0}, {"k1_per_s": 70.0}],
              "grid": {"k1_per_s": [35.0, 70.0]}, "name": "x", "base_set": {"ardsc": {"k1_per_s": 50.0}},
              "objective": {"metric": "steady_abs_max_mm", "percentile": 95.0, "inside": 0.5}}
    by_share = search_ranking(columns, search)
    assert [e["label"] for e in by_share["ranking"]] == ["c", "b", "a"]  # 75 %, then 50 % with the lower p95
    assert [e["objective"] for e in by_share["ranking"]] == [75.0, 50.0, 50.0]
    assert by_share["gain_set"]["ardsc"] == {"k1_per_s": 70.0} and by_share["base"]["label"] == "a"
    by_p95 = search_ranking(columns, search | {"objective": {"percentile": 95.0}})
    assert [e["label"] for e in by_p95["ranking"]] == ["b", "a", "c"]


def test_the_winner_keeps_the_adaptation_its_candidates_ran_with(tmp_path):
    """A set with its own eq (7) bounds (robust) and a search's adaptation over them: the winner's gain set holds
    the adaptation the runs had, and passes the daemon config's checker of a gain set."""
    frozen = {"gamma": [0.0] * 6}
    spec = load_spec(_spec(tmp_path, search={"law": "ardsc", "gains": "robust", "grid": {"k1_per_s": [40.0]},
                                             "adaptation": frozen}))
    robust = load_sim_config(ROOT / "config" / "daemon.yaml")[0].controller.gain_set("robust")
    assert spec.search.base_set["adaptation"]["gamma"] == (0.0,) * 6
    assert spec.search.base_set["adaptation"]["theta_min"] == robust.adaptation.theta_min
    search = json.loads(json.dumps(dataclasses.asdict(spec.search)))  # as campaign.json holds it
    columns = {"label": ["ardsc/robust", "ardsc/robust#1"], "steady_abs_max_mm": [0.3, 0.2]}
    gain_set = search_ranking(columns, search)["gain_set"]
    checked = build(GainSet, gain_set, "gain_set.yaml", "ci_search")
    assert checked.ardsc.k1_per_s == 40.0 and checked.adaptation.gamma == (0.0,) * 6
    assert checked.rc == robust.rc
    tuned = load_spec(_spec(tmp_path, "tuned.yaml"))  # a set without adaptation of its own: none in the file
    assert "adaptation" not in tuned.search.base_set


@pytest.mark.parametrize("changes, key, expected", [
    ({"search": {"law": "ardsc", "gains": "fast", "grid": GRID}}, "search.gains", "a gain set of the config"),
    ({"search": {"law": "ardsc", "gains": "tuned", "grid": {"k9_per_s": [1.0]}}}, "search.grid.k9_per_s",
     "a gain of ardsc: k1_per_s, k2_per_s"),
    ({"search": {"law": "pid", "gains": "tuned", "grid": GRID}}, "search.grid.k1_per_s", "a gain of pid: kp_V_per_m"),
    ({"search": {"law": "ardsc", "gains": "tuned", "grid": {"k1_per_s": [35.0, -5.0]}}}, "search.grid.k1_per_s",
     "a positive number"),  # the daemon config's own rule for DscGains
    ({"search": {"law": "ardsc", "gains": "tuned", "grid": {"k1_per_s": [35.0, 35.0]}}}, "search.grid.k1_per_s",
     "a list of different values"),
    ({"search": {"law": "ardsc", "gains": "tuned", "grid": {}}}, "search.grid", "at least one gain of ardsc"),
    ({"search": {"law": "ardsc", "gains": "tuned", "grids": GRID}}, "search.grids", "one of the known keys"),
    ({"search": {"law": "ardsc", "gains": "tuned", "grid": GRID, "objective": {"metric": "steady_e_min_mm"}}},
     "search.objective.metric", "of which less is better: steady_abs_max_mm"),
    ({"search": {"law": "ardsc", "gains": "tuned", "grid": GRID, "objective": {"percentile": 120}}},
     "search.objective.percentile", "a number in [0, 100]"),
    ({"search": {"law": "ardsc", "gains": "tuned", "grid": GRID, "name": "tuned"}}, "search.name",
     "a name no gain set of the config has (paper, tuned, "),
    ({"search": {"law": "pid", "gains": "tuned", "grid": {"kp_V_per_m": [400.0]}, "adaptation": {"gamma": [0] * 6}}},
     "search.adaptation", "none on a pid entry"),
    ({"duration_s": 5.0}, "duration_s", "more than 5 s for a search"),
    ({"laws": [{"law": "ardsc", "gains": "tuned"}]}, "laws[0].label", "the search's: ardsc/tuned, ardsc/tuned#N"),
    ({"search": None}, "laws", "at least one {law: ..., gains: ...} (or a search section)"),
])
def test_a_bad_search_section_names_its_key(tmp_path, changes, key, expected):
    with pytest.raises(ConfigError) as info:
        load_spec(_spec(tmp_path, **changes))
    assert info.value.key == key and expected in info.value.expected, str(info.value)


def test_the_shipped_gain_search_spec_is_a_3_x_3_x_3_grid_about_the_tuned_set():
    spec = load_spec(ROOT / "config" / "campaigns" / "gain_search.yaml")
    assert spec.search.law == "ardsc" and spec.search.gains == "tuned" and spec.plants == 120
    # 27 grid points, one of them the tuned set itself (k1 50, k2 30, k3 0.015): run once, as the base; the
    # robust set beside them
    assert [e.label for e in spec.laws[:2]] == ["ardsc/robust", "ardsc/tuned"] and len(spec.laws) == 28
    assert spec.laws[1].gain_overrides is None and len(spec.search.candidates) == 27
    assert {"k1_per_s": 50.0, "k2_per_s": 30.0, "k3_m_per_s_sqrtPa": 0.015} not in spec.search.candidates
