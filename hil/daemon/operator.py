"""Operator commands (`hil ctl`): what arm, start, stop, estop, reset and status do to a running daemon.

Applied by the control loop itself (hil.daemon.runner), between two frames,
so they see and change the same state the per-frame path uses.  Each returns
the reply sent back over the control socket: ``ok``, the state after the
command, and a ``message`` (done) or a ``reason`` (refused, nothing changed).

- ``arm``: inactive only; a deliberate step before ``start``.
- ``start``: refused unless armed, the sensors are fresh (encoder and
  pressures within the stale timeout) and the position is inside the soft
  limits; then active with the smooth ramp from where the cylinder stands.
- ``stop``: the reference comes to rest over ``daemon.stop_ramp_s``, then the
  valve is zeroed and the daemon is inactive and disarmed.
- ``estop``: any state: latch ``operator_estop``, zero command at once.
- ``reset``: fault -> inactive, disarmed; refused when not in fault.

Any command but ``status`` ends ``daemon.auto_start`` for the rest of the
run: once an operator has taken over, only an operator starts the loop.
"""
from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

from hil.daemon.lifecycle import FaultCode, State
from hil.units import BAR_Pa

if TYPE_CHECKING:
    from hil.daemon.runner import BusRunner

COMMANDS = ("status", "arm", "start", "stop", "estop", "reset")


class Refused(Exception):
    """A command that cannot be applied in the daemon's present state; the message says why."""


class Operator:
    """Applies operator commands to the runner's daemon core; one instance per run."""

    def __init__(self, runner: BusRunner) -> None:
        self.runner = runner
        self.core = runner.core

    def apply(self, command: str, now_s: float) -> dict[str, Any]:
        """Apply one command (a name in COMMANDS) at loop time ``now_s``; the reply to send."""
        if command != "status":
            self.core.auto_start = False
        try:
            message = getattr(self, "_" + command)(now_s)
        except Refused as refusal:
            return {**self._head(command, False), "reason": str(refusal)}
        reply = self._head(command, True)
        if command == "status":
            reply.update(self._status(now_s))
        else:
            reply["message"] = message
        return reply

    # ------------------------------------------------------------ commands
    def _status(self, now_s: float) -> dict[str, Any]:
        core, runner = self.core, self.runner
        active = core.state is State.ACTIVE
        x = core.position_m
        enc_age, p_age = _age_ms(core.encoder_time_s, now_s), _age_ms(core.pressure_time_s, now_s)
        faults = core.lifecycle.faults
        stopping = active and math.isfinite(core.stop_at_s)
        return {
            "auto_start": core.auto_start,
            "listen_only": runner.listen_only,
            "fault_reason": faults[-1].reason if core.state is State.FAULT else None,
            "faults": [f.as_dict() for f in faults],
            "stopping": {"rest_mm": round(core.reference.rest_m * 1e3, 3),
                         "at_rest_in_s": round(core.stop_at_s - core.samples_active * core.period_s, 4)}
                        if stopping else None,
            "sensors": {"fresh": self._stale_reason(now_s) is None, "encoder_age_ms": enc_age,
                        "pressure_age_ms": p_age, "stale_timeout_ms": core.stale_s * 1e3},
            "position_mm": None if x is None else round(x * 1e3, 4),
            "reference_mm": round(core.last_reference_m * 1e3, 4) if active else None,
            "error_mm": round(core.last_error_m * 1e3, 4) if active else None,
            "p1_bar": round(core.p1_Pa / BAR_Pa, 3),
            "p2_bar": round(core.p2_Pa / BAR_Pa, 3),
            "command_V": round(core.last_command_V, 4) if core.last_command_enabled else 0.0,
            "enabled": core.last_command_enabled,
            "spool_feedback_V": core.spool_feedback_V,
            "uptime_s": round(now_s - core.start_s, 3),
            "counts": {"received": dict(core.codec.accepted),
                       "rejected": {f"{m}/{r}": n for (m, r), n in sorted(core.codec.rejected.items())},
                       "sent": dict(runner.sent), "suppressed": runner.suppressed,
                       "overruns": core.overruns, "missed_samples": core.missed_samples,
                       "tx_errors": runner.tx_errors, "rx_errors": runner.rx_errors},
        }

    def _arm(self, _now_s: float) -> str:
        self._refuse_listen_only("armed")
        self._refuse_fault()
        lifecycle = self.core.lifecycle
        if lifecycle.state is State.ACTIVE:
            raise Refused("already active")
        if lifecycle.state is not State.INACTIVE:
            raise Refused(f"cannot arm in {lifecycle.state.name.lower()}")
        if lifecycle.armed:
            return "already armed: `hil ctl start` goes active"
        lifecycle.arm()
        return "armed: `hil ctl start` goes active"

    def _start(self, now_s: float) -> str:
        core = self.core
        self._refuse_listen_only("started")
        self._refuse_fault()
        if core.state is State.ACTIVE:
            raise Refused("already active")
        if not core.lifecycle.armed:
            raise Refused("not armed: run `hil ctl arm` first")
        stale = self._stale_reason(now_s)
        if stale is not None:
            raise Refused(f"sensors not fresh: {stale}")
        x, lim = core.position_m, core.cfg.limits
        if not lim.position_min_m <= x <= lim.position_max_m:
            raise Refused(f"position {x * 1e3:.3f} mm outside the soft limits [{lim.position_min_m * 1e3:g}, "
                          f"{lim.position_max_m * 1e3:g}] mm (limits.position_min_m/max_m)")
        core.activate(x)
        return (f"active: the reference ramps from {x * 1e3:.3f} mm onto the trajectory over "
                f"{core.reference.ramp_s:g} s")

    def _stop(self, _now_s: float) -> str:
        core = self.core
        if core.state is State.FAULT:
            return f"in fault {core.lifecycle.fault_code.name.lower()}: the valve is already at zero"
        if core.state is not State.ACTIVE:
            core.lifecycle.armed = False
            return f"not active ({core.state.name.lower()}): the valve is already at zero; disarmed"
        if math.isfinite(core.stop_at_s):
            return f"already stopping: at rest at {core.reference.rest_m * 1e3:.3f} mm"
        ramp = core.stop()
        return (f"stopping: the reference comes to rest at {ramp.rest_m * 1e3:.3f} mm in {ramp.duration_s:.3f} s, "
                "then zero valve, inactive, disarmed")

    def _estop(self, now_s: float) -> str:
        core = self.core
        if core.state is State.FAULT:
            return f"already in fault {core.lifecycle.fault_code.name.lower()}: the valve is at zero"
        core.fault(now_s, FaultCode.OPERATOR_ESTOP, "operator emergency stop (hil ctl estop)")
        return "fault operator_estop latched: zero command sent; `hil ctl reset` to leave it"

    def _reset(self, _now_s: float) -> str:
        lifecycle = self.core.lifecycle
        if lifecycle.state is not State.FAULT:
            raise Refused(f"not in fault ({lifecycle.state.name.lower()}): nothing to reset")
        code = lifecycle.fault_code.name.lower()
        lifecycle.reset()
        return f"fault {code} cleared: inactive, disarmed"

    # -------------------------------------------------------------- checks
    def _head(self, command: str, ok: bool) -> dict[str, Any]:
        lifecycle = self.core.lifecycle
        return {"ok": ok, "cmd": command, "state": lifecycle.state.name.lower(), "armed": lifecycle.armed,
                "fault": lifecycle.fault_code.name.lower() if lifecycle.state is State.FAULT else None}

    def _refuse_fault(self) -> None:
        lifecycle = self.core.lifecycle
        if lifecycle.state is State.FAULT:
            raise Refused(f"in fault {lifecycle.fault_code.name.lower()} ({lifecycle.faults[-1].reason}): "
                          "run `hil ctl reset`, then `hil ctl arm`")

    def _refuse_listen_only(self, what: str) -> None:
        if self.runner.listen_only:
            raise Refused(f"listen-only: this daemon never transmits, so it cannot be {what}")

    def _stale_reason(self, now_s: float) -> str | None:
        """Why the sensors are not fresh enough to start on, or None."""
        core = self.core
        pressures = "/".join(core.signals.pressure_messages)
        for name, t in ((core.encoder_message, core.encoder_time_s), (pressures, core.pressure_time_s)):
            if t is None:
                return f"no {name} frame received yet"
            if now_s - t > core.stale_s:
                return f"{name} {(now_s - t) * 1e3:.1f} ms old (limit {core.stale_s * 1e3:g} ms)"
        return None


def _age_ms(t_s: float | None, now_s: float) -> float | None:
    return None if t_s is None else round((now_s - t_s) * 1e3, 3)
