"""One campaign run, on whichever worker takes it: a plant of the design, one law, the offline closed loop of
`hil sim`, and the row of figures it gives.  Everything a row holds is a function of its inputs alone (no clock,
no worker name), so a table does not depend on who ran it."""
from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any

from hil.config import PlantSection, SimSection, load_sim_config
from hil.metrics import tracking_metrics

__all__ = ["RunInput", "run_batch", "run_one"]

#: a run's inputs: (run id, plant index, law, gain set, {factor name: value}, base configs, case, duration)
RunInput = tuple[int, int, str, str, dict[str, float], str, str, int, float]


@functools.lru_cache(maxsize=4)
def _base(config: str, plant_config: str) -> tuple[SimSection, PlantSection]:
    """The base configs, read once per worker process."""
    return load_sim_config(Path(config), Path(plant_config))


def _plant_of(base: PlantSection, factors: dict[str, float]) -> PlantSection:
    plant = {k.partition(".")[2]: v for k, v in factors.items() if k.startswith("plant.")}
    disturbance = {k.partition(".")[2]: v for k, v in factors.items() if k.startswith("disturbance.")}
    return PlantSection(dataclasses.replace(base.plant, **plant), dataclasses.replace(base.disturbance, **disturbance))


def run_one(run: RunInput) -> dict[str, Any]:
    """The figures of one run (SI inside, mm and V in the names at this edge)."""
    from hil.tools.sim import run_offline  # the plant's kernels: imported on the worker
    run_id, plant_index, law, gains, factors, config, plant_config, case, duration_s = run
    sim, base = _base(config, plant_config)
    rec = run_offline(sim, _plant_of(base, factors), law=law, case=case, gains=gains, duration_s=duration_s,
                      delay_periods=int(factors.get("delay_periods", 0)))
    bands = tracking_metrics(rec.t_s, rec.errors_m)
    steady, total = bands["steady"], bands["total"]
    u_max = sim.controller.u_max_V
    saturated = sum(1 for u in rec.u_V if abs(u) >= u_max * (1.0 - 1e-9))
    limits = sim.limits  # samples outside the soft limits: where a live daemon would have latched a limit fault
    trips = 0 if limits is None else sum(1 for x in rec.x_m if not limits.position_min_m <= x <= limits.position_max_m)
    row: dict[str, Any] = {"run": run_id, "plant": plant_index, "law": law, "gains": gains, **factors,
                           "steady_e_min_mm": steady["e_min_mm"], "steady_e_max_mm": steady["e_max_mm"],
                           "steady_e_rms_mm": steady["e_rms_mm"],
                           "steady_abs_max_mm": max(abs(steady["e_min_mm"]), abs(steady["e_max_mm"])),
                           "total_abs_max_mm": max(abs(total["e_min_mm"]), abs(total["e_max_mm"])),
                           "u_peak_V": max((abs(u) for u in rec.u_V), default=0.0),
                           "saturated_pct": 100.0 * saturated / max(1, len(rec.u_V)),
                           "soft_limit_steps": trips}
    final = rec.theta_hat[-1] if rec.theta_hat and rec.theta_hat[-1] else (math.nan,) * 6
    row |= {f"theta_hat_{i + 1}": float(v) for i, v in enumerate(final)}
    return row


def run_batch(runs: list[RunInput]) -> list[dict[str, Any]]:
    """A task of several runs (a Dask task should last ~100 ms or more, so scheduling costs little)."""
    return [run_one(r) for r in runs]
