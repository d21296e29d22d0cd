"""The physics on emulator time: plant (ode3 sub-steps), valve amplifier and sensor model, one period at a time.

No bus and no clock: commands come in with their arrival time and apply from the first sub-step that
starts at or after it (lazy integration: a period is integrated when its end is reached, with the
valve state valid in each sub-step).  With a fault scenario, a
:class:`~plant_emulator.faults.injector.FaultInjector` hooks into :meth:`PlantCore.sample` (sensors, plant).
"""
from __future__ import annotations

import logging
from collections import deque
from typing import Any


from hil.config import Disturbance
from hil.jit import array
from plant_emulator.config import EmulatorConfig
from plant_emulator.physics.plant import Plant
from plant_emulator.physics.sensors import SensorModel
from plant_emulator.physics.valve import ValveAmp

__all__ = ["PlantCore"]

log = logging.getLogger(__name__)


class PlantCore:
    """Plant, valve amplifier and sensors, advanced one encoder period at a time.

    Time ``t_s`` is emulator time in seconds since instant 0: instant k is at
    ``k * period_s``.  :meth:`command` queues a command with its arrival time;
    :meth:`advance` integrates the next period sub-step by sub-step and applies
    each queued command from the first sub-step whose start time is >= its
    arrival time (a command arriving after the last sub-step of the period has
    started waits for the next period).  The valve amplifier sees the same
    times, so its command watchdog runs on emulator time.
    """

    def __init__(self, cfg: EmulatorConfig, disturbance: Disturbance | None = None) -> None:
        self.cfg = cfg
        self.disturbance = cfg.disturbance if disturbance is None else disturbance
        d = self.disturbance
        # f(t) = 0 (case 1) is no disturbance at all: the same numbers, 12 sin() calls per period less
        self.plant = Plant(cfg.plant, disturbance=d)
        self.valve = ValveAmp(cfg.valve)
        self.sensors = SensorModel(cfg.sensor_model_config())
        self.period_s = cfg.emulator.encoder_period_s
        self.substep_s = self.plant.substep_s
        self.substeps_per_period = cfg.steps_per_period * cfg.plant.substeps
        self._n_sub = cfg.plant.substeps
        self._inputs = array([0.0] * self._n_sub)  # valve output of each sub-step of the plant step being collected
        self.steps = 0
        self.valve_timeouts = 0
        #: the latest command timeout: (emulator time it struck, s; age of the last valid command then, s)
        self.last_valve_timeout: tuple[float, float] | None = None
        self._pending: deque[tuple[float, bool, float]] = deque()
        #: a plant_emulator.faults.FaultInjector (FaultInjector.attach sets it), or None: no faults, no cost
        self.faults: Any = None

    @property
    def t_s(self) -> float:
        """Emulator time of the current instant: ``steps * period_s``."""
        return self.steps * self.period_s

    def apply_command(self, t_s: float, enable: bool, u_V: float) -> None:
        """A valid ValveCommand that arrived at emulator time ``t_s`` (applied by :meth:`advance`)."""
        self._pending.append((t_s, enable, u_V))

    def advance(self) -> None:
        """Integrate one period: each sub-step with the valve output valid at its start."""
        pending, valve, update = self._pending, self.valve, self.valve.update
        h, n_sub, inputs, plant = self.substep_s, self._n_sub, self._inputs, self.plant
        t0 = self.t_s
        timed_out = valve.timed_out
        for j in range(self.substeps_per_period):
            s = t0 + j * h
            while pending and pending[0][0] <= s:
                t_cmd, enable, u = pending.popleft()
                if enable:
                    valve.command(u, t_cmd)
                else:
                    valve.disable(t_cmd)
                timed_out = valve.timed_out
            # the valve does not depend on the plant state: collect a step's inputs, integrate them at once
            inputs[j % n_sub] = update(s, h)
            if j % n_sub == n_sub - 1:
                plant.step_with_inputs(inputs)
            if valve.timed_out != timed_out:
                timed_out = not timed_out
                if timed_out:
                    self.valve_timeouts += 1
                    self.last_valve_timeout = (s, s - valve.last_command_s)
                    log.debug("valve command timeout at t = %.4f s", s)
        self.steps += 1

    def sample(self) -> tuple[float, float, float]:
        """What the sensors read now: (x in m, p1 in Pa, p2 in Pa), through the injected faults if any."""
        faults = self.faults
        if faults is None:
            return self.sensors.sample(self.plant.state)
        return faults.sample(self.steps, self.sensors.sample(self.plant.state))

    def zero_valve(self) -> None:
        """Shutdown: disable the amplifier (spool target 0) and drop queued commands."""
        self._pending.clear()
        self.valve.disable(self.t_s)

    def final_state(self) -> dict[str, float]:
        p = self.plant
        return {"x_m": p.x_m, "v_m_s": p.v_m_s, "p1_Pa": p.p1_Pa, "p2_Pa": p.p2_Pa, "spool_V": self.valve.spool_V}
