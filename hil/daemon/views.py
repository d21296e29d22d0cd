"""What a daemon core shows a person: the status snapshot (`hil ctl status`), the listen-only line, the run's
summary; read from the core, never changing it."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

from hil.daemon.lifecycle import State
from hil.units import BAR_Pa

if TYPE_CHECKING:
    from hil.daemon.core import DaemonCore

__all__ = ["sensor_line", "sensors_stale", "snapshot", "summary"]


def snapshot(core: DaemonCore, now_s: float) -> dict:
    """The state a person asks for while it runs (`hil ctl status`): lifecycle, sensors, reference, command,
    counts; rounded for reading (mm, bar, V, ms)."""
    active = core.lifecycle.state is State.ACTIVE
    x = core.position_m
    faults = core.lifecycle.faults
    stopping = active and math.isfinite(core.stop_at_s)
    inp, out = core.inputs, core.output
    return {
        "auto_start": core.auto_start,
        "listen_only": core.cfg.daemon.listen_only,
        "fault_reason": faults[-1].reason if core.lifecycle.state is State.FAULT else None,
        "faults": [f.as_dict() for f in faults],
        "stopping": {"rest_mm": round(core.reference.rest_m * 1e3, 3),
                     "at_rest_in_s": round(core.stop_at_s - core.samples_active * core.period_s, 4)}
                    if stopping else None,
        "sensors": {"fresh": sensors_stale(core, now_s) is None,
                    "encoder_age_ms": _age_ms(core.encoder_time_s, now_s),
                    "pressure_age_ms": _age_ms(inp.pressure_time_s, now_s), "stale_timeout_ms": core.stale_s * 1e3},
        "position_mm": None if x is None else round(x * 1e3, 4),
        "reference_mm": round(core.last_reference_m * 1e3, 4) if active else None,
        "error_mm": round(core.last_error_m * 1e3, 4) if active else None,
        "p1_bar": round(inp.p1_Pa / BAR_Pa, 3),
        "p2_bar": round(inp.p2_Pa / BAR_Pa, 3),
        "command_V": round(core.last_command_V, 4) if out.enabled else 0.0,
        "enabled": out.enabled,
        "spool_feedback_V": inp.spool_feedback_V,
        "uptime_s": round(now_s - core.start_s, 3),
        "tuning": {"gains": {n: g["value"] for n, g in core.tuner.values().items()}, "changes": len(core.tuner.log)},
        "counts": {"received": dict(core.codec.accepted), "rejected": core.codec.rejected_counts(),
                   "overruns": core.overruns, "missed_samples": core.missed_samples},
    }


def sensors_stale(core: DaemonCore, now_s: float) -> str | None:
    """Why the sensors are not fresh enough to start on (no frame yet, or older than the stale timeout), or None."""
    inp = core.inputs
    for name, t in ((core.encoder_message, core.encoder_time_s), (inp.pressure_names, inp.pressure_time_s)):
        if t is None:
            return f"no {name} frame received yet"
        if now_s - t > core.stale_s:
            return f"{name} {(now_s - t) * 1e3:.1f} ms old (limit {core.stale_s * 1e3:g} ms)"
    return None


def sensor_line(core: DaemonCore) -> str:
    """The newest sensor values and the frame counts, for a person watching a listen-only run."""
    x = core.position_m * 1e3 if core.position_m is not None else float("nan")
    seen = ", ".join(f"{n} {c}" for n, c in sorted(core.codec.accepted.items())) or "no frames yet"
    inp = core.inputs
    return (f"x {x:.3f} mm, p1 {inp.p1_Pa / BAR_Pa:.2f} bar, p2 {inp.p2_Pa / BAR_Pa:.2f} bar; "
            f"accepted: {seen}; rejected: {core.rejected_text()}; state {core.lifecycle.state.name.lower()}")


def summary(core: DaemonCore) -> dict:
    steady, total = core.tracking.steady, core.tracking.total()
    return {
        "controller": core.controller.name,
        "gains": None,
        "duration_s": round(core.last_t_s, 9) if total.n else 0.0,
        "steady": steady.band_mm(),
        "total": total.band_mm(),
        "u_max_V": total.u_max_V,
        "u_max_steady_V": steady.u_max_V,
        "theta_hat_final": list(core.controller.theta_hat),
        "final_state": core.lifecycle.state.name.lower(),
        "state_at_stop": (core.lifecycle.state if core.state_at_stop is None else core.state_at_stop).name.lower(),
        "faults": [f.as_dict() for f in core.lifecycle.faults],
        "missed_samples": core.missed_samples,
        "lockstep_repeats": core.lockstep_repeats,
        "slew_limited_steps": core.rate_limiter.limited_steps,
        "superseded_commands": core.superseded_commands,
        "gap_rejections": core.supervisor.gap_rejections,
        "valve_timeouts_seen": core.inputs.valve_timeouts_seen,
        "overruns": core.overruns,
        "deadline_misses": core.deadline_misses,
        "late_commands": core.late_commands,
        "tuning": list(core.tuner.log),  # the gains changed live: the sidecar carries them for the replay
    }


def _age_ms(t_s: float | None, now_s: float) -> float | None:
    return None if t_s is None else round((now_s - t_s) * 1e3, 3)
