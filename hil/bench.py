"""Measured figures (`hil bench`): percentiles over many samples, never a pass/fail in unit tests."""
from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable

from hil.config import PlantSection, SimSection
from hil.controllers import LAWS, make_controller
from hil.sim import run_offline


def percentile(samples: list[float], q: float) -> float:
    """The q-th percentile (0..100) by nearest rank of sorted samples."""
    ordered = sorted(samples)
    if not ordered:
        return float("nan")
    k = min(len(ordered) - 1, max(0, int(round(q / 100.0 * (len(ordered) - 1)))))
    return ordered[k]


def machine() -> dict[str, object]:
    """What the figures were measured on."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((line.split(":", 1)[1].strip() for line in fh if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "kernel": platform.release(),
            "python": platform.python_version(), "date": time.strftime("%Y-%m-%d")}


def controller_step_us(sim: SimSection, plant: PlantSection, *, steps: int = 10_000,
                       progress: Callable[[float], None] | None = None) -> dict[str, dict[str, float]]:
    """Median and p99 of one controller step per law, fed the states of a recorded closed-loop run."""
    rec = run_offline(sim, plant, law="ardsc", case=2, duration_s=steps * sim.controller.period_s)
    dt = sim.controller.period_s
    # velocity and reference slope by finite differences of the recorded run
    inputs = [(rec.x_m[i], (rec.x_m[i] - rec.x_m[i - 1]) / dt if i else 0.0, rec.p1_Pa[i], rec.p2_Pa[i],
               rec.xd_m[i], (rec.xd_m[i] - rec.xd_m[i - 1]) / dt if i else 0.0) for i in range(len(rec.t_s))]
    out = {}
    clock = time.perf_counter_ns
    for n, law in enumerate(LAWS):
        ctrl = make_controller(sim.controller, law=law)
        step = ctrl.step
        samples = []
        for x, v, p1, p2, xd, dxd in inputs:
            t0 = clock()
            step(x, v, p1, p2, xd, dxd)
            samples.append((clock() - t0) / 1e3)
        out[law] = {"median": statistics.median(samples), "p99": percentile(samples, 99)}
        if progress:
            progress((n + 1) / len(LAWS))
    return out


def offline_run_wall_s(sim: SimSection, plant: PlantSection, *, duration_s: float = 10.0) -> dict[str, float]:
    """Wall time of a `hil sim` run of ``duration_s`` simulated seconds, ARDSC case 2."""
    rec = run_offline(sim, plant, law="ardsc", case=2, duration_s=duration_s)
    return {"simulated_s": duration_s, "wall_s": rec.wall_s, "real_time_factor": duration_s / rec.wall_s}
