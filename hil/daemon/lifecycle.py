"""Lifecycle of the daemon, after ros2_control: unconfigured -> inactive -> active, and a latched fault.

An operator start (``hil ctl``) needs the daemon armed first: ``arm`` is a
separate, deliberate step in inactive, and leaving active or latching a fault
disarms it, so every start is armed anew.

The numbers are those of the DBC's VAL_ tables (ControllerStatus.LifecycleState
and .FaultCode), so the status frame carries them as they are.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import IntEnum

__all__ = ["Fault", "FaultCode", "Lifecycle", "State"]

log = logging.getLogger(__name__)


class State(IntEnum):
    UNCONFIGURED = 0  # bus not open
    INACTIVE = 1      # bus open, sensors read and checked, valve commanded to zero
    ACTIVE = 2        # closed loop
    FAULT = 3         # latched: zero command until reset
    FINALIZED = 4     # shut down


class FaultCode(IntEnum):
    NONE = 0
    STALE_ENCODER = 1
    STALE_PRESSURE = 2
    POSITION_LIMIT = 3
    PRESSURE_LIMIT = 4
    E2E_ERRORS = 5
    TRACKING_ERROR = 6
    BUS_ERROR = 7
    ESTIMATOR_DISAGREEMENT = 8
    COMMAND_SLEW = 9        # the command rate limiter engaged limits.command_slew_fault_steps steps running
    OPERATOR_ESTOP = 10
    SENSOR_STATUS = 11
    VALVE_FEEDBACK = 12
    COMMAND_LIMIT = 13      # the law computed a command beyond limits.command_max_V (or not a number)
    SCHEDULING_STALL = 14   # the daemon itself was not scheduled for longer than daemon.stall_timeout_s
    INTERNAL = 255


@dataclass(frozen=True)
class Fault:
    t_s: float
    code: FaultCode
    reason: str

    def as_dict(self) -> dict[str, object]:
        return {"t_s": round(self.t_s, 6), "code": self.code.name.lower(), "reason": self.reason}


class Lifecycle:
    """The state, the arming and the faults raised, in order; a fault latches until ``reset()``."""

    def __init__(self) -> None:
        self.state = State.UNCONFIGURED
        self.fault_code = FaultCode.NONE
        self.faults: list[Fault] = []
        self.armed = False

    def configure(self) -> None:
        self._move(State.UNCONFIGURED, State.INACTIVE)

    def activate(self) -> None:
        self._move(State.INACTIVE, State.ACTIVE)

    def deactivate(self) -> None:
        self._move(State.ACTIVE, State.INACTIVE)
        self.armed = False

    def arm(self) -> None:
        """Allow the next operator start (inactive only)."""
        if self.state is not State.INACTIVE:
            raise RuntimeError(f"lifecycle: cannot arm in {self.state.name.lower()}")
        self.armed = True
        log.info("lifecycle: armed")

    def fault(self, t_s: float, code: FaultCode, reason: str) -> bool:
        """Latch a fault; the first cause wins (later ones while latched are not recorded). True if new."""
        if self.state in (State.FAULT, State.FINALIZED):
            return False
        self.state, self.fault_code, self.armed = State.FAULT, code, False
        self.faults.append(Fault(t_s, code, reason))
        log.error("FAULT %s at t=%.3f s: %s; valve commanded to zero", code.name.lower(), t_s, reason)
        return True

    def reset(self) -> None:
        """Leave a latched fault for inactive (an operator's decision, never automatic)."""
        self._move(State.FAULT, State.INACTIVE)
        self.fault_code = FaultCode.NONE

    def finalize(self) -> None:
        self.state = State.FINALIZED

    @property
    def commanding(self) -> bool:
        """Only an active daemon sends a non-zero, enabled command."""
        return self.state is State.ACTIVE

    def _move(self, source: State, target: State) -> None:
        if self.state is not source:
            raise RuntimeError(f"lifecycle: cannot go to {target.name.lower()} from {self.state.name.lower()}")
        log.info("lifecycle: %s -> %s", source.name.lower(), target.name.lower())
        self.state = target
