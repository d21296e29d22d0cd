"""Gains tuned live (`hil ctl set law.k1_per_s 40`): only what ``controller.tuning`` marks tunable, within its range.

A change is taken by the control loop between two frames and applied at the next control step.  While the loop
is active it is ramped in linearly over ``controller.tuning.ramp_s`` from the value in force (the law's internal
state is kept), so the command does not jump; while it is not (inactive, fault) no command depends on it and it
takes effect at once.  Every change is logged with the count of active control steps at which it took effect:
the recording's sidecar carries the log, and a replay applies each change at the same step
(:meth:`Tuner.schedule`), so it computes the same commands bit for bit.
"""
from __future__ import annotations

import math
from typing import Any

from hil.config import Tuning
from hil.control.law import Controller
from hil.errors import Refused

__all__ = ["Tuner"]


class Tuner:
    """The tunable gains of one law: requests checked against their ranges, applied at the step they are due."""

    def __init__(self, tuning: Tuning, controller: Controller) -> None:
        self._controller = controller
        gains = controller.parameters
        #: "law.NAME" -> (min, max) of the gains of this law that the config marks tunable
        self.ranges = {name: (r.min, r.max) for name, r in tuning.parameters.items()
                       if name.removeprefix("law.") in gains}
        self.ramp_s = tuning.ramp_s
        self._pending: list[tuple[int | None, str, float, bool]] = []  # (due step (None: next), name, value, ramp)
        self._ramps: dict[str, tuple[float, float, int, int]] = {}      # name -> (from, to, first step, steps)
        self.log: list[dict[str, Any]] = []
        self.busy = False  # something pending or ramping: the core calls on_step

    def values(self) -> dict[str, dict[str, Any]]:
        """Each tunable gain: the value in force, its range, and the target of a ramp under way (else None)."""
        gains = self._controller.parameters
        return {name: {"value": gains[name.removeprefix("law.")], "min": lo, "max": hi,
                       "ramping_to": self._ramps[name][1] if name in self._ramps else None}
                for name, (lo, hi) in self.ranges.items()}

    def request(self, name: Any, value: Any, *, ramp: bool) -> str:
        """Queue a change for the next control step (``ramp``: the loop is active); Refused with the reason when
        ``name`` is not tunable here or ``value`` is outside its range."""
        if name not in self.ranges:
            known = ", ".join(self.ranges) or "none (controller.tuning.parameters is empty)"
            raise Refused(f"{name!r} is not tunable in this daemon ({self._controller.name}): tunable are {known}")
        lo, hi = self.ranges[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise Refused(f"{name}: a finite number is needed, got {value!r}")
        if not lo <= value <= hi:
            raise Refused(f"{name} = {value:g} is outside its range [{lo:g}, {hi:g}] (controller.tuning.parameters)")
        self._pending.append((None, name, float(value), ramp))
        self.busy = True
        now = self._controller.parameters[name.removeprefix("law.")]
        how = f"ramped over {self.ramp_s:g} s from {now:g}" if ramp else "at once (no command depends on it now)"
        return f"{name} -> {value:g} from the next control step, {how}"

    def schedule(self, log: list[dict[str, Any]]) -> None:
        """A recorded run's changes (its sidecar's ``tuning``), each to be applied at its step: a replay's."""
        for entry in log:
            self._pending.append((entry["step"], entry["name"], entry["value"], entry["ramp"]))
        self.busy = bool(self._pending)

    def on_step(self, step: int, active: bool) -> None:
        """Before the control step after ``step`` active ones: apply what is due, advance the ramps."""
        if self._pending:
            due = [p for p in self._pending if p[0] is None or p[0] <= step]
            for p in due:
                self._pending.remove(p)
                _, name, value, ramp = p
                ramp = ramp and active
                steps = max(1, round(self.ramp_s / self._controller.period_s)) if ramp else 0
                self.log.append({"step": step, "name": name, "value": value, "ramp": ramp})
                if steps:
                    self._ramps[name] = (self._controller.parameters[name.removeprefix("law.")], value, step, steps)
                else:
                    self._ramps.pop(name, None)
                    self._controller.set_parameter(name.removeprefix("law."), value)
        for name, (start, target, first, steps) in list(self._ramps.items()):
            k = step - first + 1
            if k >= steps:
                del self._ramps[name]
                self._controller.set_parameter(name.removeprefix("law."), target)
            else:
                self._controller.set_parameter(name.removeprefix("law."), start + (target - start) * k / steps)
        self.busy = bool(self._pending or self._ramps)
