"""Measured figures (`hil bench`): percentiles over many samples, never a pass/fail in unit tests.

This module holds the statistics helper, the description of the machine, and
the figures measured inside this one process: a controller step in the
daemon's real code path, the offline closed loop of `hil sim`, and the
emulator's plant core free-running.  The codec figures are in
:mod:`hil.tools.bench.codec`, the bus load arithmetic in :mod:`hil.tools.bench.busload`,
the runs of two processes over the bus in :mod:`hil.tools.bench.bus_runs`, and the
targets and the table in :mod:`hil.tools.bench.report`.
"""
from __future__ import annotations

import math
import os
import platform
import statistics
import time
from collections.abc import Callable

from hil.config import PlantSection, SimSection
from hil.control import LAWS, make_controller
from hil.metrics import percentile
from hil.tools.sim import run_offline
from hil.units import BAR_Pa

__all__ = ["controller_step_us", "daemon_core_step_us", "machine", "offline_steps_per_s",
           "plant_real_time_factor", "sched_fifo_allowed"]


def sched_fifo_allowed() -> bool:
    """Whether this process may switch to SCHED_FIFO (asked in a forked child, so this one is left as is)."""
    if not hasattr(os, "SCHED_FIFO"):
        return False
    pid = os.fork()
    if pid == 0:  # the child: try, and say so in the exit status only
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            code = 0
        except OSError:
            code = 1
        os._exit(code)
    _, status = os.waitpid(pid, 0)
    return os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0


def machine() -> dict[str, object]:
    """What the figures were measured on (the CPU, the OS, and how busy the machine was at the start)."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((line.split(":", 1)[1].strip() for line in fh if line.startswith("model name")), cpu)
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count()
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = None
    return {"cpu": cpu, "cores": os.cpu_count(), "cores_usable": usable, "kernel": platform.release(),
            "python": platform.python_version(), "date": time.strftime("%Y-%m-%d %H:%M %Z"),
            "loadavg_at_start": load, "sched_fifo_allowed": sched_fifo_allowed()}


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
        out[law] = {"median": statistics.median(samples), "p99": percentile(samples, 99), "n": len(samples)}
        if progress:
            progress((n + 1) / len(LAWS))
    return out


def offline_steps_per_s(sim: SimSection, plant: PlantSection, *, duration_s: float = 10.0,
                        law: str | None = None) -> dict[str, float]:
    """Closed-loop steps per wall second of `hil sim` (controller and plant in one process, no bus), case 2."""
    rec = run_offline(sim, plant, law=law, case=2, duration_s=duration_s)
    steps = len(rec.t_s)
    return {"steps": steps, "wall_s": rec.wall_s, "steps_per_s": steps / rec.wall_s if rec.wall_s > 0 else math.nan}


def plant_real_time_factor(emu_cfg, *, duration_s: float = 10.0) -> dict[str, float]:
    """The emulator's plant core free-running (no bus, no clock): simulated seconds per wall second.

    Each period does what the emulator's loop does apart from the bus: queue a
    command (a slow 2 V sine, so the piston moves without reaching an end stop),
    integrate one period (ode3 sub-steps, valve, disturbance) and sample the sensors.
    """
    from plant_emulator.physics.core import PlantCore

    core = PlantCore(emu_cfg)
    period = core.period_s
    steps = max(1, round(duration_s / period))
    command, advance, sample = core.apply_command, core.advance, core.sample
    sin, w = math.sin, 2.0 * math.pi * 0.2
    t0 = time.perf_counter()
    for k in range(steps):
        t = k * period
        command(t, True, 2.0 * sin(w * t))
        advance()
        sample()
    wall = time.perf_counter() - t0
    simulated = steps * period
    return {"simulated_s": simulated, "wall_s": wall, "real_time_factor": simulated / wall if wall > 0 else math.nan}


def daemon_core_step_us(cfg, plant: PlantSection, *, steps: int = 5_000) -> dict[str, dict[str, float] | int]:
    """The daemon's work between a receive and a send, without the bus: median and p99 in us.

    Per control period the real :class:`~hil.daemon.core.DaemonCore` gets the
    CylinderPressures frame and then the EncoderPosition frame (two E2E decodes,
    the estimator, the law, the ValveCommand encode), as from the bus; the
    frames come from the plant through the sensor model and an emulator-side
    codec, and the command drives the plant (lock-step, case 2).  Only the two
    ``on_frame`` calls are timed, and only once the core is active:
    ``encoder_to_command`` is the part of the bus latency figure that is our
    own code, ``pressures`` the other frame of the period.
    """
    from dataclasses import replace

    from hil.control.cases import disturbance_for_case
    from hil.codec import Codec
    from hil.daemon.build import build_daemon
    from hil.daemon.lifecycle import State
    from plant_emulator.physics.plant import Plant
    from plant_emulator.physics.sensors import SensorModel, SensorModelConfig

    cfg = replace(cfg, lockstep=True)  # watchdogs on the lock-step timeout: time here is simulated
    emu = Codec(cfg.dbc_path)
    core = build_daemon(cfg)
    core.start(0.0)
    p = Plant(plant.plant, disturbance=disturbance_for_case(2, plant.disturbance))
    sensors = SensorModel(SensorModelConfig())
    clock, on_frame, period = time.perf_counter_ns, core.on_frame, cfg.controller.period_s
    samples: list[float] = []
    pressures: list[float] = []
    now, u = 0.0, 0.0
    while len(samples) < steps:
        x, p1, p2 = sensors.sample(p.state)
        fp = emu.encode("CylinderPressures", {"P1": p1 / BAR_Pa, "P2": p2 / BAR_Pa, "P1Valid": 1, "P2Valid": 1})
        fe = emu.encode("EncoderPosition", {"Position": x, "PositionValid": 1, "Referenced": 1})
        active = core.state is State.ACTIVE
        t0 = clock()
        on_frame(fp, now)
        t1 = clock()
        cmd = on_frame(fe, now)
        t2 = clock()
        if active:
            pressures.append((t1 - t0) / 1e3)
            samples.append((t2 - t1) / 1e3)
        if cmd is not None:
            _, sig = emu.decode(cmd)
            u = sig["SpoolCommand"] if sig["Enable"] else 0.0
        if core.lifecycle.faults:
            raise RuntimeError(f"bench: the daemon core faulted in-process: {core.lifecycle.faults}")
        p.step(u)
        now += period
    return {"encoder_to_command": {"median": statistics.median(samples), "p99": percentile(samples, 99)},
            "pressures": {"median": statistics.median(pressures), "p99": percentile(pressures, 99)},
            "n": len(samples)}
