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
- ``list``, ``get NAME``, ``set NAME VALUE``: the gains ``controller.tuning``
  marks tunable, with their ranges; a set is checked and applied from the next
  control step (hil.daemon.tuning).

Any of arm, start, stop, estop and reset ends ``daemon.auto_start`` for the rest
of the run: once an operator has taken over, only an operator starts the loop.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from hil.daemon import views
from hil.daemon.lifecycle import FaultCode, State
from hil.errors import Refused

if TYPE_CHECKING:
    from hil.daemon.core import DaemonCore

__all__ = ["ARGUMENTS", "COMMANDS", "OBSERVING", "Operator"]

COMMANDS = ("status", "arm", "start", "stop", "estop", "reset", "list", "get", "set")
#: the keys each command takes beside "cmd" (the socket refuses others): the gain's name, and its new value
ARGUMENTS: dict[str, tuple[str, ...]] = {"get": ("name",), "set": ("name", "value")}
#: commands that leave the lifecycle to itself (daemon.auto_start stays as it is)
OBSERVING = ("status", "list", "get", "set")


class Operator:
    """Applies operator commands to a daemon core; one instance per run."""

    def __init__(self, core: DaemonCore, bus_counts: Callable[[], dict[str, int]]) -> None:
        self.core = core
        self.bus_counts = bus_counts  # what the loop counts on the bus (sent, suppressed, errors), for status

    def apply(self, command: str, now_s: float, arguments: dict[str, Any] | None = None) -> dict[str, Any]:
        """Apply one command (a name in COMMANDS, with its ARGUMENTS) at loop time ``now_s``; the reply to send."""
        if command not in OBSERVING:
            self.core.operator_takes_over()
        try:
            message = getattr(self, "_" + command)(now_s, **(arguments or {}))
        except Refused as refusal:
            return {**self._head(command, False), "reason": str(refusal)}
        reply = self._head(command, True)
        if isinstance(message, dict):
            reply.update(message)
        else:
            reply["message"] = message
        return reply

    # ------------------------------------------------------------ commands
    def _status(self, now_s: float) -> dict[str, Any]:
        snapshot = self.core.snapshot(now_s)
        snapshot["counts"].update(self.bus_counts())
        return snapshot

    def _list(self, _now_s: float) -> dict[str, Any]:
        tuner = self.core.tuner
        return {"parameters": tuner.values(), "ramp_s": tuner.ramp_s, "changes": list(tuner.log)}

    def _get(self, _now_s: float, name: str) -> dict[str, Any]:
        values = self.core.tuner.values()
        if name not in values:
            raise Refused(f"{name!r} is not tunable in this daemon: tunable are {', '.join(values) or 'none'}")
        return {"name": name, **values[name]}

    def _set(self, _now_s: float, name: str, value: Any) -> str:
        return self.core.tuner.request(name, value, ramp=self.core.state is State.ACTIVE)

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
        stale = views.sensors_stale(core, now_s)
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
        if self.core.cfg.daemon.listen_only:
            raise Refused(f"listen-only: this daemon never transmits, so it cannot be {what}")
