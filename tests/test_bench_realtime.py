"""python -m hil.tools.bench.realtime: how a demo's result is judged and summed (no demo runs here)."""
from __future__ import annotations

import math

from hil.tools.bench import realtime as br


def _result(status=0, faults=(), steady=(-0.31, 0.42), stalls=None):
    summary = {"faults": list(faults), "steady": {"e_min_mm": steady[0], "e_max_mm": steady[1]}}
    if stalls is not None:
        summary["stalls"] = stalls
    return {"exit_status": status, "summary": summary, "stderr_tail": ""}


def test_judge_success_fault_and_missing_summary():
    ok = br.judge(_result(stalls={"count": 2, "longest_ms": 4.5}), "paper")
    assert ok["success"] and ok["steady_worst_mm"] == 0.42 and ok["reasons"] == [] and ok["stalls"]["count"] == 2
    fault = {"code": "stale_encoder", "reason": "no valid EncoderPosition frame for 30 ms", "t_s": 3.2}
    bad = br.judge(_result(faults=[fault]), "paper")     # exit 0 (a latched fault ends a run cleanly) is no success
    assert not bad["success"] and bad["reasons"] == ["stale_encoder: no valid EncoderPosition frame for 30 ms"]
    gone = br.judge({"exit_status": 1, "summary": None, "stderr_tail": "Traceback"}, "tuned")
    assert not gone["success"] and gone["reasons"] == ["exit status 1, no summary (Traceback)"]
    short = br.judge(_result(steady=(math.nan, math.nan)), "tuned")
    assert short["success"] and short["steady_worst_mm"] is None


def test_condition_summary_counts_band_reasons_and_stalls():
    fault = {"code": "scheduling_stall", "reason": "not scheduled for 40 ms", "t_s": 1.0}
    runs = [br.judge(r, "tuned") for r in (_result(steady=(-0.1, 0.15), stalls={"count": 1, "longest_ms": 3.0}),
                                           _result(steady=(-0.25, 0.1), stalls={"count": 0, "longest_ms": None}),
                                           _result(faults=[fault], stalls={"count": 5, "longest_ms": 40.0}))]
    c = br.condition_summary("tuned", 1, runs)
    assert c["runs"] == 3 and c["successes"] == 2 and c["band_mm"] == 0.2 and c["in_band"] == 1
    assert c["steady_worst_mm"] == [0.15, 0.25]
    assert c["failure_reasons"] == {"scheduling_stall: not scheduled for 40 ms": 1}
    assert c["stalls"] == {"runs_with_summary": 3, "count": 6, "longest_ms": 40.0}
    assert br.condition_summary("paper", 0, [br.judge(_result(), "paper")])["stalls"] is None
    text = br.table({"runs_per_condition": 3, "duration_s": 15.0, "controller": "ardsc", "cpu_count": 2,
                     "conditions": [c]})
    assert "gains tuned, load 1: 2 of 3 succeeded" in text and "1 of 2 measured inside" in text
    assert "failed 1x: scheduling_stall" in text and "6 in 3 runs, longest 40.0 ms" in text
