"""Test sequences (hil/control/sequence.py, hil/tools/sequence.py) and `hil test`: segments, criteria, verdicts, JUnit
XML, pictures; offline, in lock-step over the bus and from a recording."""
from __future__ import annotations

import json
import xml.etree.ElementTree as ET

import pytest
import yaml

from hil.cli.main import main
from hil.daemon.build import daemon_config
from hil.schema import ConfigError
from hil.control.sequence import load_sequence
from tests.procs import ROOT, hil, require_private_netns, strict_json

ACCEPTANCE = ROOT / "config" / "sequences" / "acceptance.yaml"


def _sequence(tmp_path, segments, **top):
    path = tmp_path / "seq.yaml"
    path.write_text(yaml.safe_dump({"segments": segments, **top}))
    return path


def test_segments_are_joined_in_order_with_a_move_where_one_starts_elsewhere(tmp_path):
    seq = load_sequence(_sequence(tmp_path, [
        {"kind": "hold", "duration_s": 1.0},
        {"kind": "steps", "levels_m": [0.02, 0.04], "hold_s": 1.0, "transition_s": 0.5},   # starts at 20 mm
        {"kind": "move", "to_m": 0.0, "duration_s": 2.0},
    ], transition_s=0.75))
    assert [(s.kind, s.start_s, s.end_s, s.inserted) for s in seq.segments] == [
        ("hold", 0.0, 1.0, False), ("move", 1.0, 1.75, True), ("steps", 1.75, 4.25, False),
        ("move", 4.25, 6.25, False)]
    p = seq.profile
    assert p.sample(0.5) == (0.0, 0.0) and p.sample(1.75) == (0.02, 0.0) and p.sample(6.25) == (0.0, 0.0)
    assert p.sample(1.375)[0] == pytest.approx(0.01)                  # half way through the inserted move
    assert p.segment(3.2).startswith("segment 2: steps, step 1")


@pytest.mark.parametrize("segments, key, expected", [
    ([{"kind": "triangle"}], "segments[0].kind", "a segment: kind one of hold, move, sine, steps"),
    ([{"kind": "hold", "duration_s": 1, "pass": {"band": 1}}], "segments[0].pass.band", "one of the criteria"),
    ([{"kind": "hold", "duration_s": 1, "pass": {"overshoot_pct_max": 5}}], "segments[0].pass.overshoot_pct_max",
     "a criterion of a steps segment"),
    ([{"kind": "chirp", "amplitude_m": 0.001, "f0_Hz": 1, "f1_Hz": 2, "duration_s": 5,
       "pass": {"bandwidth_Hz_min": -1}}], "segments[0].pass.bandwidth_Hz_min", "a number >= 0"),
    ([{"kind": "multisine", "amplitudes_m": [0.01], "frequencies_Hz": [1.0]}], "segments[0].duration_s",
     "a multisine never ends"),
    ([{"kind": "sine", "amplitude_m": 0.01, "frequency_Hz": 1.0, "cycles": 1, "taper_s": 0.6}],
     "segments[0].taper_s", "at most half the segment"),
    ([{"kind": "move", "duration_s": 1}], "segments[0].to_m", "this key to be set"),
    ([], "segments", "a list of segments"),
])
def test_sequence_mistakes_name_the_segment_and_key(tmp_path, segments, key, expected):
    with pytest.raises(ConfigError) as info:
        load_sequence(_sequence(tmp_path, segments))
    assert info.value.key == key and expected in info.value.expected, str(info.value)


def test_a_sequence_the_cylinder_cannot_follow_is_refused_before_it_runs(tmp_path, capsys):
    path = _sequence(tmp_path, [{"kind": "hold", "duration_s": 0.5}, {"kind": "move", "to_m": 0.25,
                                                                         "duration_s": 0.2, "name": "too fast"}])
    assert main(["test", str(path)]) == 2
    err = capsys.readouterr().err
    assert "segments: expected a sequence the cylinder can follow: at t = " in err
    assert "(segment too fast)" in err and "the speed exceeds what the valve and the supply allow" in err


def test_the_acceptance_sequence_passes_with_ardsc_and_fails_with_pid(tmp_path, capsys):
    """The shipped sequence: hold, three steps, a chirp, the paper's sine, a CSV drive cycle, hold."""
    out = {}
    for law in ("ardsc", "pid"):
        status = main(["test", str(ACCEPTANCE), "--controller", law, "--out", str(tmp_path / law), "--json"])
        out[law] = strict_json(capsys.readouterr().out)
        assert status == (0 if law == "ardsc" else 1), out[law]["segments"]
    ardsc, pid = out["ardsc"], out["pid"]
    assert ardsc["passed"] and not pid["passed"]
    judged = [s for s in ardsc["segments"] if s["criteria"]]
    assert [s["kind"] for s in judged] == ["steps", "chirp", "sine", "file"] and all(s["passed"] for s in judged)
    assert [s["passed"] for s in pid["segments"] if s["criteria"]] == [False, False, False, False]
    bandwidth = {law: next(s for s in out[law]["segments"] if s["kind"] == "chirp")["figures"]
                 ["frequency_response"]["bandwidth_Hz"] for law in out}
    assert bandwidth["ardsc"] > 10.0 > 1.0 > bandwidth["pid"], bandwidth
    suite = ET.parse(tmp_path / "pid" / "junit.xml").getroot().find("testsuite")
    assert (suite.get("tests"), suite.get("failures")) == ("4", "4")
    assert "overshoot [%]" in suite.find("testcase/failure").get("message")
    suite = ET.parse(tmp_path / "ardsc" / "junit.xml").getroot().find("testsuite")
    assert (suite.get("tests"), suite.get("failures")) == ("4", "0")
    assert json.loads((tmp_path / "ardsc" / "result.json").read_text())["passed"] is True
    pictures = sorted(p.name for p in (tmp_path / "ardsc").glob("segment_*.png"))
    assert pictures == ["segment_01_hold.png", "segment_02_steps.png", "segment_03_move.png", "segment_04_chirp.png",
                        "segment_05_sine.png", "segment_06_file.png", "segment_07_hold.png"]


#: a short sequence for the bus: hold, two steps, a chirp (7.3 s)
SHORT = [{"kind": "hold", "duration_s": 0.5},
         {"kind": "steps", "levels_m": [0.0, 0.01], "hold_s": 1.0, "transition_s": 0.3,
          "pass": {"overshoot_pct_max": 5.0, "settling_s_max": 0.8}},
         {"kind": "chirp", "amplitude_m": 0.0005, "f0_Hz": 1.0, "f1_Hz": 30.0, "duration_s": 4.0, "taper_s": 0.5,
          "pass": {"bandwidth_Hz_min": 8.0}}]


@pytest.mark.netns
def test_a_sequence_over_the_bus_in_lockstep_is_judged_from_its_bit_exact_replay(tmp_path):
    """hil test --lockstep: the daemon follows the sequence (hil run --sequence) against the emulator; the
    recording judged again with --trace gives the same figures to the bit."""
    require_private_netns()
    seq, out = _sequence(tmp_path, SHORT, transition_s=0.5), tmp_path / "out"
    proc = hil("test", str(seq), "--lockstep", "--out", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    live = strict_json(proc.stdout)
    assert (live["run"], live["controller"], live["passed"]) == ("lock-step", "ardsc", True)
    chirp = next(s for s in live["segments"] if s["kind"] == "chirp")
    assert chirp["figures"]["frequency_response"]["bandwidth_Hz"] > 10.0, chirp
    meta = json.loads((out / "run.log.meta.json").read_text())
    assert meta["sequence"] == str(seq.resolve()) and meta["lockstep"] is True
    again = hil("test", str(seq), "--trace", str(out / "run.log"), "--json")
    assert again.returncode == 0, again.stderr
    judged = strict_json(again.stdout)
    assert judged["run"] == "recording" and judged["segments"] == live["segments"]


def test_a_recording_of_another_reference_is_refused(capsys):
    trace = ROOT / "tests" / "data" / "lockstep_ardsc_case1.log"
    assert main(["test", str(ACCEPTANCE), "--trace", str(trace)]) == 2
    err = capsys.readouterr().err
    assert f"{trace}: not a recording of hil run --sequence {ACCEPTANCE}" in err and "names no sequence" in err


def test_hil_run_refuses_a_sequence_the_cylinder_cannot_follow(tmp_path):
    path = _sequence(tmp_path, [{"kind": "hold", "duration_s": 0.5},
                                {"kind": "move", "to_m": 0.25, "duration_s": 0.2, "name": "too fast"}])
    with pytest.raises(ConfigError) as info:
        daemon_config(ROOT / "config" / "daemon.yaml", sequence=path)
    assert info.value.file == str(path) and info.value.key == "--sequence"
    assert "segment too fast" in str(info.value) and "speed" in str(info.value)


def test_compare_runs_every_law_on_the_sequence_with_one_bode_plot(tmp_path, capsys, monkeypatch):
    """The Bode plot draws the frequency response each law's evaluation estimated: one estimate per law and chirp."""
    import hil.tools.frequency as frequency
    import hil.tools.plots as plots
    estimated, drawn = [], {}
    estimate, draw = frequency.frequency_response, plots.plot_bode

    def counted(*args, **kwargs):
        estimated.append(estimate(*args, **kwargs))
        return estimated[-1]

    def seen(responses, *args, **kwargs):
        drawn.update(responses)
        return draw(responses, *args, **kwargs)

    monkeypatch.setattr(frequency, "frequency_response", counted)
    monkeypatch.setattr(plots, "plot_bode", seen)
    seq, out = _sequence(tmp_path, SHORT, transition_s=0.5), tmp_path / "out"
    assert main(["test", str(seq), "--compare", "--out", str(out), "--json"]) == 1  # PID fails: not all pass
    result = strict_json(capsys.readouterr().out)
    assert len(estimated) == 3 and list(drawn) == ["pid", "rc", "ardsc"]
    assert [id(fr) for fr in drawn.values()] == [id(fr) for fr in estimated]  # the same objects, not estimated again
    assert [fr.bandwidth_Hz for fr in estimated] == [r["segments"][-1]["figures"]["frequency_response"]["bandwidth_Hz"]
                                                    for r in result["compare"]]
    assert [r["controller"] for r in result["compare"]] == ["pid", "rc", "ardsc"]
    assert [r["passed"] for r in result["compare"]] == [False, True, True] and result["passed"] is False
    assert result["bode"] == str(out / "bode.png") and (out / "bode.png").stat().st_size > 10_000
    assert all((out / law / "junit.xml").exists() for law in ("pid", "rc", "ardsc"))


def test_compare_of_a_recording_is_refused(capsys):
    trace = ROOT / "tests" / "data" / "lockstep_ardsc_case1.log"
    assert main(["test", str(ACCEPTANCE), "--compare", "--trace", str(trace)]) == 2
    assert "--compare: expected offline or --lockstep runs" in capsys.readouterr().err


def test_a_lockstep_run_that_did_not_end_clean_prints_both_logs_and_why(tmp_path, monkeypatch, capsys):
    """No processes: run_pair stands in for a daemon stopped at the wall-clock limit (exit 0, summary written)."""
    import hil.tools.experiment as experiment
    isolated = []
    monkeypatch.setattr(experiment, "enter_private_netns", lambda bus, configured: isolated.append(bus))
    monkeypatch.setattr(experiment, "run_pair", lambda spec, workdir, progress: experiment.PairResult(
        0, 0, {}, {}, {"emulator": "", "daemon": "slow\n"}, cut_at_s=4.0))
    seq, out = _sequence(tmp_path, SHORT, transition_s=0.5), tmp_path / "out"
    assert main(["test", str(seq), "--lockstep", "--bus", "vcan", "--out", str(out)]) == 1
    assert isolated == ["vcan"]
    assert capsys.readouterr().err == (
        "--- emulator log ---\n--- daemon log ---\nslow\nhil test: the lock-step run did not end clean (daemon exit 0, "
        f"emulator exit 0, stopped at the wall-clock limit); logs above, files in {out}\n")
