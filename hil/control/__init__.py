"""Control laws behind one interface (hil.control.law.Controller): PID, RC and ARDSC."""
from __future__ import annotations

from hil.config import ControllerConfig
from hil.control.law import Controller
from hil.control.dsc import DscController
from hil.control.pid import PidController

__all__ = ["Controller", "DscController", "PidController", "LAWS", "make_controller"]

LAWS = ("pid", "rc", "ardsc")


def make_controller(config: ControllerConfig, *, law: str | None = None, gains: str | None = None) -> Controller:
    """The law named in the config (or ``law``) with the gain set named there (or ``gains``)."""
    law = law or config.law
    gain_set = config.gain_set(gains)
    common = dict(period_s=config.period_s, u_max_V=config.u_max_V)
    if law == "pid":
        return PidController(gain_set.pid, **common)
    if law in ("rc", "ardsc"):
        return DscController(getattr(gain_set, law), config.geometry, config.adaptation_of(gains),
                             adaptive=law == "ardsc", **common)
    raise ValueError(f"unknown control law {law!r}: expected one of {', '.join(LAWS)}")


