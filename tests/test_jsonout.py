"""Strict JSON at every edge (hil.jsonout): a figure that does not exist is null, never NaN; and what the commands
print for a person beside it (hil.cli.output: the results table, the progress line)."""
from __future__ import annotations

import io
import json
import math

import pytest

from hil import jsonout
from hil.cli.output import Progress, print_json, results_table
from hil.trace.recorder import write_meta
from tests.procs import strict_json


def test_non_finite_floats_become_null_at_any_depth():
    obj = {"steady": {"e_min_mm": math.nan, "e_max_mm": 1.5}, "u": [math.inf, -math.inf, 2, (math.nan, "x")],
           "n": 3, "ok": True, "none": None}
    assert strict_json(jsonout.dumps(obj)) == {"steady": {"e_min_mm": None, "e_max_mm": 1.5},
                                               "u": [None, None, 2, [None, "x"]], "n": 3, "ok": True, "none": None}
    assert jsonout.strict({"a": math.nan, "b": [1.0, math.inf, (2, math.nan)], "c": "x"}) == {
        "a": None, "b": [1.0, None, [2, None]], "c": "x"}  # hil doctor's report, as its own helper had it
    with pytest.raises(TypeError):
        jsonout.dumps({"not json": object()})


def test_print_json_and_the_sidecar_are_strict(tmp_path):
    """The steady band of a run shorter than its transient window has no samples: `hil demo --json` printed
    bare NaN there, and the sidecars carried it."""
    summary = {"steady": {"e_min_mm": math.nan, "e_max_mm": math.nan, "e_rms_mm": math.nan}}
    out = io.StringIO()
    print_json(summary, out)
    assert strict_json(out.getvalue())["steady"]["e_rms_mm"] is None
    trace = tmp_path / "run.log"
    write_meta(trace, {"result": summary})
    assert strict_json((tmp_path / "run.log.meta.json").read_text())["result"]["steady"]["e_min_mm"] is None


def test_a_person_reads_a_dash_where_a_figure_does_not_exist():
    band = {"e_min_mm": None, "e_max_mm": None, "e_rms_mm": None}
    text = results_table({"controller": "ardsc", "case": 2, "gains": "paper", "duration_s": 2.0, "steady": band,
                          "total": {"e_min_mm": -0.4, "e_max_mm": 0.6, "e_rms_mm": 0.3}, "u_max_V": 1.0,
                          "u_max_steady_V": None})
    assert "  -" in text and "-0.4000" in text and "steady window: - V" in text


def test_the_golden_sidecars_are_strict_json():
    from tests.procs import ROOT
    for path in sorted((ROOT / "tests" / "data").glob("*.meta.json")):
        strict_json(path.read_text())
        assert "NaN" not in path.read_text() and json.loads(path.read_text())["result"]


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_counts_with_the_rate_and_the_time_left():
    out = _Terminal()
    bar = Progress("robustness", out, unit="runs")
    bar.count(0, 4000, 0.0)
    bar.count(1000, 4000, 80.0)   # 12.5 runs/s: 3000 more take 4 min
    bar.count(4000, 4000, 400.0)
    lines = out.getvalue().split("\r")[1:]
    assert lines[0].endswith("0/4000 runs, 0.0 runs/s, time left unknown\x1b[K")
    assert "[#######.......................]  25.0%  1000/4000 runs, 12.5 runs/s, 4:00 left" in lines[1]
    assert lines[2].endswith("4000/4000 runs, 10.0 runs/s, 0:00 left\x1b[K\n")
    Progress("x", out).count(1, 10, 1.0)
    assert out.getvalue().endswith("1/10, 1.0/s, 0:09 left\x1b[K")  # no unit: none shown
    long = _Terminal()
    Progress("x", long, unit="runs").count(1, 6000, 1.0)  # 5999 s
    assert "1:39:59 left" in long.getvalue()
    quiet = io.StringIO()  # not a terminal (a pipe, a log): nothing drawn
    Progress("x", quiet, unit="runs").count(1, 2, 1.0)
    assert quiet.getvalue() == ""
