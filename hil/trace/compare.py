"""Compare a replayed run's commands with the recorded ones: in order, payload bytes equal (bit-exact) or
the valve command within a tolerance (enable and echo still equal); the JSON result of `hil replay`.
"""
from __future__ import annotations

import math
from collections import Counter
from typing import Any


from hil.trace.matching import CommandMatch, Recorded, commands_equal_within, decoded_command
from hil.trace.replay import ReplayRun

__all__ = ["compare", "commands_equal_within", "decoded_command", "result"]


def compare(run: ReplayRun, tolerance_V: float | None = None) -> dict[str, Any]:
    """commands_compared, mismatches and first_mismatch of a replay: as run_core compared them (``tolerance_V``
    None or the same), or again within another tolerance (0: payload bytes equal) from a kept replay's commands."""
    if tolerance_V is None or tolerance_V == run.match.tolerance_V:
        return run.comparison()
    if not run.kept:
        raise ValueError(f"a streamed replay was compared within {run.match.tolerance_V:g} V as it ran; "
                         f"run_core(..., tolerance_V={tolerance_V:g}) to compare within {tolerance_V:g} V")
    frames, positions = run.trace.frames, run.trace.positions
    match = CommandMatch(run.core, tolerance_V, run.t0, run.trace.position_unit, max_waiting=None)
    for i in run.recorded:
        match.recorded(Recorded(bytes(frames[i].data), i, positions[i], frames[i].timestamp))
    for c in run.computed:
        match.computed(c)
    return match.summary()


def result(run: ReplayRun, tolerance_V: float = 0.0) -> dict[str, Any]:
    """The JSON object of `hil replay --json` (without exit_status)."""
    core, codec, trace = run.core, run.core.codec, run.trace
    summary = core.summary()
    summary["gains"] = run.settings.cfg.controller.gains
    rejected: Counter[str] = Counter()
    for (_name, reason), count in codec.rejected.items():
        rejected[reason] += count
    out: dict[str, Any] = {
        "trace": str(trace.path),
        "format": trace.suffix,
        "view": run.view,
        "settings": run.settings.as_dict(),
        **run.tally.counts(),
        **compare(run, tolerance_V),
        "rejected": dict(rejected),
        "rejected_by_message": codec.rejected_counts(),
        "frames_after_finish": run.frames_after_finish,
        "filtered": run.filtered,
        "gaps": {"count": run.gaps, "skipped_s": round(run.gap_s, 6)},
        "timestamps": run.tally.timestamps(),
        "commands_sha256": run.match.sha256.hexdigest(),
        "read_problems": [p.as_dict() for p in trace.problems],
        "warnings": list(run.settings.warnings),
    }
    for key in ("controller", "gains", "duration_s", "steady", "total", "u_max_V", "u_max_steady_V",
                "theta_hat_final", "final_state", "faults", "missed_samples"):
        out[key] = summary[key]
    recorded = run.settings.meta.get("result")
    if isinstance(recorded, dict):
        out["recorded_run"] = {
            "commands_sha256_equal": recorded.get("commands_sha256") == out["commands_sha256"],
            "metrics_equal": _bands_equal(recorded.get("steady"), out["steady"])
            and _bands_equal(recorded.get("total"), out["total"]),
        }
    return out


def _bands_equal(a: dict | None, b: dict | None) -> bool:
    if not a or not b:
        return False
    for key in ("e_min_mm", "e_max_mm", "e_rms_mm"):
        if key not in a or key not in b:
            return False
        x, y = (math.nan if v is None else v for v in (a[key], b[key]))  # a figure that does not exist: null
        if not (x == y or (math.isnan(x) and math.isnan(y))):
            return False
    return True


