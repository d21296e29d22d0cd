"""Compare a replayed run's commands with the recorded ones: in order, payload bytes equal (bit-exact) or
the valve command within a tolerance (enable and echo still equal); the JSON result of `hil replay`.
"""
from __future__ import annotations

import hashlib
import math
from collections import Counter
from typing import Any


from hil.daemon.core import DaemonCore
from hil.trace.replay import ReplayRun, frame_counts

__all__ = ["compare", "commands_equal_within", "decoded_command", "result"]


def decoded_command(core: DaemonCore, data: bytes) -> dict[str, float]:
    """A command payload's signals (the DBC's names, the CRC left out), or {"error": why}."""
    crc = core.signals.e2e.get(core.command_message)
    try:
        sig = core.codec.message(core.command_message).decode(bytes(data), decode_choices=False)
    except Exception as exc:  # noqa: BLE001 - a recorded frame may be anything
        return {"error": str(exc)}
    return {k: v for k, v in sig.items() if crc is None or k != crc.crc}


def _command_V(core: DaemonCore, sig: dict[str, float]) -> float:
    """The valve command of decoded command signals, in V."""
    v = core.signals.command.valve_V
    return v.to_si(sig[v.signal])


def commands_equal_within(core: DaemonCore, a: bytes, b: bytes, tolerance_V: float) -> bool:
    """Two command payloads alike but for at most ``tolerance_V`` of valve command (enable and echo equal)."""
    x, y = decoded_command(core, a), decoded_command(core, b)
    if "error" in x or "error" in y:
        return False
    flags = [k for k in (core.signals.command.enable, core.signals.command.encoder_counter_echo) if k is not None]
    return (all(x[f.signal] == y[f.signal] for f in flags)
            and abs(_command_V(core, x) - _command_V(core, y)) <= tolerance_V + 1e-12)


def compare(run: ReplayRun, tolerance_V: float = 0.0) -> dict[str, Any]:
    """commands_compared, mismatches and first_mismatch of a replay (tolerance 0: payload bytes equal)."""
    core = run.core
    frames = run.trace.frames
    rec, comp = run.recorded, run.computed
    n = min(len(rec), len(comp))
    mismatches = 0
    first: dict[str, Any] | None = None
    for k in range(max(len(rec), len(comp))):
        expected = bytes(frames[rec[k]].data) if k < len(rec) else None
        got = comp[k].data if k < len(comp) else None
        if expected is not None and got is not None:
            if expected == got:
                continue
            if tolerance_V > 0 and commands_equal_within(core, expected, got, tolerance_V):
                continue
        mismatches += 1
        if first is None:
            first = _mismatch(run, k, expected, got)
    return {"commands_recorded": len(rec), "commands_computed": len(comp), "commands_compared": n,
            "mismatches": mismatches, "first_mismatch": first, "tolerance_V": tolerance_V}


def _mismatch(run: ReplayRun, k: int, expected: bytes | None, got: bytes | None) -> dict[str, Any]:
    trace, core = run.trace, run.core
    out: dict[str, Any] = {"command_index": k}
    if expected is None:
        out["reason"] = f"the replayed core computed a command the trace does not have (trace has {len(run.recorded)})"
    elif got is None:
        out["reason"] = f"the trace has a command the replayed core did not compute (core computed {len(run.computed)})"
    else:
        out["reason"] = "payload differs"
    if expected is not None:
        index = run.recorded[k]
        msg = trace.frames[index]
        out.update({"frame_index": index, "position": trace.where(index), "time_s": msg.timestamp - run.t0,
                    "expected": {**decoded_command(core, expected), "data": expected.hex()}})
    else:
        out.update({"frame_index": None, "position": None, "expected": None})
    if got is not None:
        c = run.computed[k]
        out["computed"] = {**decoded_command(core, got), "data": got.hex()}
        out["computed_by"] = c.source
        if c.trigger_index is not None:
            out["trigger_frame_index"] = c.trigger_index
            out["trigger_position"] = trace.where(c.trigger_index)
        if c.active_index is not None:
            out["t_control_s"] = core.t_s[c.active_index]
        if expected is None:
            out["time_s"] = c.time_s - run.t0
    else:
        out["computed"] = None
    if expected is not None and got is not None:
        e, c2 = out["expected"], out["computed"]
        if "error" not in e and "error" not in c2:
            out["difference_V"] = _command_V(core, c2) - _command_V(core, e)
    return out


def result(run: ReplayRun, tolerance_V: float = 0.0) -> dict[str, Any]:
    """The JSON object of `hil replay --json` (without exit_status)."""
    core, codec, trace = run.core, run.core.codec, run.trace
    summary = core.summary()
    summary["gains"] = run.settings.cfg.controller.gains
    rejected: Counter[str] = Counter()
    for (_name, reason), count in codec.rejected.items():
        rejected[reason] += count
    sha = hashlib.sha256()
    for c in run.computed:
        sha.update(c.data)
    out: dict[str, Any] = {
        "trace": str(trace.path),
        "format": trace.suffix,
        "view": run.view,
        "settings": run.settings.as_dict(),
        **frame_counts(trace, codec, run.received),
        **compare(run, tolerance_V),
        "rejected": dict(rejected),
        "rejected_by_message": codec.rejected_counts(),
        "frames_after_finish": run.frames_after_finish,
        "filtered": run.filtered,
        "gaps": {"count": run.gaps, "skipped_s": round(run.gap_s, 6)},
        "timestamps": trace.timestamp_issues(run.received),
        "commands_sha256": sha.hexdigest(),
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


