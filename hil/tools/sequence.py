"""A test sequence's verdicts: each segment's figures (error band, step response, frequency response) from a run's
samples, against the segment's pass criteria (the sequence itself: hil.control.sequence)."""
from __future__ import annotations

import bisect
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from hil.control.sequence import CRITERIA, TestSequence
from hil.metrics import error_band_mm, step_response

if TYPE_CHECKING:
    from hil.tools.frequency import FrequencyResponse

__all__ = ["evaluate"]


def evaluate(seq: TestSequence, t_s: Sequence[float], x_m: Sequence[float],
             xd_m: Sequence[float]) -> tuple[list[dict[str, Any]], dict[int, FrequencyResponse]]:
    """Each segment's figures and verdicts from a run's samples (times from the sequence's start), and each chirp
    segment's frequency response by segment index (its summary is in the figures; a Bode plot draws the whole)."""
    from hil.tools.frequency import frequency_response  # scipy only when a sequence is evaluated
    out = []
    responses = {}
    for seg in seq.segments:
        lo, hi = bisect.bisect_left(t_s, seg.start_s), bisect.bisect_left(t_s, seg.end_s)
        t, x, xd = t_s[lo:hi], x_m[lo:hi], xd_m[lo:hi]
        band = error_band_mm([a - b for a, b in zip(x, xd)])
        figures: dict[str, Any] = {"e_min_mm": band["e_min_mm"], "e_max_mm": band["e_max_mm"],
                                   "e_rms_mm": band["e_rms_mm"]}
        measured: dict[str, float | None] = {"max_error_mm": max(abs(band["e_min_mm"]), abs(band["e_max_mm"])),
                                             "rms_mm_max": band["e_rms_mm"]}
        if seg.profile.moves:
            steps = step_response(t, x, [(a + seg.start_s, b + seg.start_s, f, g) for a, b, f, g in seg.profile.moves])
            figures["steps"] = steps
            for crit, fig in (("overshoot_pct_max", "overshoot_pct"), ("settling_s_max", "settling_s"),
                              ("rise_s_max", "rise_s"), ("steady_error_mm_max", "steady_error_mm")):
                values = [st[fig] for st in steps]
                measured[crit] = None if any(v is None for v in values) or not values else \
                    max(abs(v) for v in values)
        if seg.profile.band_Hz is not None and len(t) > 1:
            fr = frequency_response([ti - seg.start_s for ti in t], xd, x, f_lo_Hz=seg.profile.band_Hz[0],
                                    f_hi_Hz=seg.profile.band_Hz[1])
            figures["frequency_response"] = fr.summary()
            responses[seg.index] = fr
            measured["bandwidth_Hz_min"] = fr.bandwidth_Hz if fr.bandwidth_Hz is not None else seg.profile.band_Hz[1]
        verdicts = []
        for crit, limit in seg.criteria.items():
            value = measured.get(crit)
            sense = CRITERIA[crit][1]
            ok = value is not None and (value <= limit if sense == "max" else value >= limit)
            verdicts.append({"criterion": crit, "figure": CRITERIA[crit][0], "limit": limit, "measured": value,
                             "passed": ok})
        out.append({"index": seg.index, "name": seg.name, "kind": seg.kind, "inserted": seg.inserted,
                    "t_start_s": seg.start_s, "t_end_s": seg.end_s, "figures": figures, "criteria": verdicts,
                    "passed": all(v["passed"] for v in verdicts)})
    return out, responses
