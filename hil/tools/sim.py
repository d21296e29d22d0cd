"""Offline closed loop: one controller and the plant in one process, no bus (`hil sim`).

This is the one place where a control law and the plant model meet: full-state
feedback (x, v, p1, p2) as in the paper, controller sampled every period with the
command held in between, plant integrated by ode3 sub-steps.  With a sensor model
(a campaign's sensor factors) the law sees what a rig's daemon would: position and
pressures as the emulator's sensors report them, velocity from the daemon's
estimator on those.
"""
from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from hil.control.cases import disturbance_for_case
from hil.config import PlantSection, SimSection
from hil.control import make_controller
from hil.metrics import STEADY_FROM_S, step_response, tracking_metrics
from hil.control.profiles import Profile, make_profile
from hil.control.estimator import VelocityEstimator
from hil.control.reference import Reference
from plant_emulator.physics.plant import Plant, State
from plant_emulator.physics.sensors import SensorModel

if TYPE_CHECKING:
    from hil.tools.frequency import FrequencyResponse

__all__ = ["run_offline", "RunRecord"]


@dataclass
class RunRecord:
    """Time series of one closed-loop run, SI units, one row per control period."""

    controller: str
    case: int
    gains: str
    period_s: float
    t_s: list[float] = field(default_factory=list)
    xd_m: list[float] = field(default_factory=list)
    x_m: list[float] = field(default_factory=list)
    u_V: list[float] = field(default_factory=list)
    p1_Pa: list[float] = field(default_factory=list)
    p2_Pa: list[float] = field(default_factory=list)
    theta_hat: list[tuple[float, ...]] = field(default_factory=list)
    theta_true: tuple[float, ...] = ()
    delay_periods: int = 0
    wall_s: float = 0.0
    moves: tuple[tuple[float, float, float, float], ...] = ()  # the reference's steps, if a step series
    band_Hz: tuple[float, float] | None = None                 # the reference's sweep, if a chirp

    def frequency_response(self) -> FrequencyResponse | None:
        """x / x_d over the chirp's sweep (hil.tools.frequency); None when the reference was no chirp."""
        if self.band_Hz is None:
            return None
        from hil.tools.frequency import frequency_response  # scipy only for a chirp
        return frequency_response(self.t_s, self.xd_m, self.x_m, f_lo_Hz=self.band_Hz[0], f_hi_Hz=self.band_Hz[1])

    @property
    def errors_m(self) -> list[float]:
        return [x - xd for x, xd in zip(self.x_m, self.xd_m)]

    def summary(self) -> dict:
        """The JSON object of `hil sim --json` (and the base of `hil demo --json`)."""
        metrics = tracking_metrics(self.t_s, self.errors_m)
        return {
            "controller": self.controller,
            "case": self.case,
            "gains": self.gains,
            "duration_s": round(len(self.t_s) * self.period_s, 9),
            "delay_s": round(self.delay_periods * self.period_s, 9),
            "steady": metrics["steady"],
            "total": metrics["total"],
            "u_max_V": max((abs(u) for u in self.u_V), default=0.0),
            "u_max_steady_V": max((abs(u) for t, u in zip(self.t_s, self.u_V) if t >= STEADY_FROM_S), default=0.0),
            "theta_hat_final": list(self.theta_hat[-1]) if self.theta_hat else [],
            **({"steps": step_response(self.t_s, self.x_m, self.moves)} if self.moves else {}),
            **({"frequency_response": self.frequency_response().summary()} if self.band_Hz else {}),
        }


def run_offline(sim: SimSection, plant_cfg: PlantSection, *, law: str | None = None, case: int = 2,
                gains: str | None = None, duration_s: float = 15.0, delay_periods: int = 0,
                progress: Callable[[float], None] | None = None, profile: Profile | None = None,
                sensors: SensorModel | None = None) -> RunRecord:
    """Run one experiment of sec. 4 for ``duration_s`` and return its record.

    ``delay_periods``: the command of step k reaches the valve at step k + delay_periods (zero
    before the first), a transport delay: how much of it a gain set tolerates is the margin it
    has for a computer that is late (README, "Beat the paper").  The record keeps the commands
    as computed.

    ``sensors``: the law is fed (x, v, p1, p2) as a rig's daemon would feed it (hil.daemon.core): x, p1, p2 as
    the sensor model reports them (quantised, noisy: plant_emulator.physics.sensors), v and the x the law sees
    from the daemon's velocity estimator (``sim.estimator``) on them; None: the true state (the paper's
    full-state feedback).  The record keeps the true plant state either way: the error is the cylinder's.
    """
    if delay_periods < 0:
        raise ValueError(f"delay_periods must be >= 0, got {delay_periods}")
    controller = make_controller(sim.controller, law=law, gains=gains)
    disturbance = disturbance_for_case(case, plant_cfg.disturbance)
    plant = Plant(plant_cfg.plant, disturbance=disturbance)
    if abs(plant_cfg.plant.step_s - sim.controller.period_s) > 1e-12:
        raise ValueError(f"plant.step_s ({plant_cfg.plant.step_s}) must equal controller.period_s "
                         f"({sim.controller.period_s}) offline: one plant step per control period")
    profile = profile or make_profile(sim.trajectory)  # a test sequence brings its own (hil.control.sequence)
    reference = Reference(profile, start_m=plant.x_m, ramp_s=0.0)
    rec = RunRecord(controller.name, case, gains or sim.controller.gains, sim.controller.period_s,
                    theta_true=plant_cfg.plant.theta, delay_periods=delay_periods, moves=profile.moves,
                    band_Hz=profile.band_Hz)
    in_flight = deque([0.0] * delay_periods)  # commands sent, not yet at the valve
    dt = sim.controller.period_s
    steps = int(round(duration_s / dt))
    report_every = max(1, steps // 50)
    start = time.perf_counter()
    measure = _measured(sim, sensors) if sensors is not None else None
    for k in range(steps):
        t = k * dt
        xd, dxd = reference.sample(t)
        x, _, p1, p2 = state = plant.state
        u = controller.step(*(state if measure is None else measure(state)), xd, dxd)
        rec.t_s.append(t)
        rec.xd_m.append(xd)
        rec.x_m.append(x)
        rec.u_V.append(u)
        rec.p1_Pa.append(p1)
        rec.p2_Pa.append(p2)
        rec.theta_hat.append(controller.theta_hat)
        if delay_periods:
            in_flight.append(u)
            u = in_flight.popleft()
        plant.step(u)
        if progress is not None and k % report_every == 0:
            progress(k / steps)
    rec.wall_s = time.perf_counter() - start
    if progress is not None:
        progress(1.0)
    return rec


def _measured(sim: SimSection, sensors: SensorModel) -> Callable[[State], State]:
    """The plant state -> what the law sees on a rig: (x_hat, v_hat, p1, p2) of the daemon (hil.daemon.core
    feeds its estimator the measured position and the measured pressure force, A1 p1 - A2 p2)."""
    estimator = VelocityEstimator.for_config(sim.controller, sim.estimator)
    a1, a2 = sim.controller.geometry.area_cap_m2, sim.controller.geometry.area_rod_m2

    def measure(state: State) -> State:
        x_m, p1_Pa, p2_Pa = sensors.sample(state)
        x_hat, v_hat = estimator.update(x_m, a1 * p1_Pa - a2 * p2_Pa)
        return x_hat, v_hat, p1_Pa, p2_Pa
    return measure
