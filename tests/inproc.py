"""An in-process loop of the real DaemonCore against the plant, frames through both codecs, no bus.

Lock-step by construction: every instant the 'emulator side' encodes pressures
then encoder, the core answers with a command, the plant advances one period.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import can

from hil.control.cases import disturbance_for_case
from hil.codec import Codec
from hil.config import PlantSection
from hil.process_config import DaemonConfig
from hil.control import make_controller
from hil.daemon.core import DaemonCore
from plant_emulator.physics.plant import Plant
from plant_emulator.physics.sensors import SensorModel, SensorModelConfig


def run_inproc(cfg: DaemonConfig, plant_cfg: PlantSection, *, case: int = 2, duration_s: float = 15.0,
               max_steps: int | None = None, mangle: Callable[[int, can.Message], can.Message | None] | None = None,
               noise_Pa: float = 0.0, seed: int = 1,
               before: Callable[[DaemonCore, int], list[can.Message]] | None = None,
               ) -> tuple[DaemonCore, list[bytes]]:
    """Run until the core finishes (or max_steps); returns the core and every command payload.

    ``before(core, k)`` runs at each instant k before its frames (e.g. an operator's commands) and
    returns the command frames the daemon sent meanwhile; the valve side decodes them too.
    """
    cfg = replace(cfg, lockstep=True)
    emu, daemon_codec = Codec(cfg.dbc_path), Codec(cfg.dbc_path)
    core = DaemonCore(cfg, daemon_codec, make_controller(cfg.controller), duration_s=duration_s, keep_steps=True)
    core.start(0.0)
    plant = Plant(plant_cfg.plant, disturbance=disturbance_for_case(case, plant_cfg.disturbance))
    sensors = SensorModel(SensorModelConfig(pressure_noise_std_Pa=noise_Pa, seed=seed))
    commands: list[bytes] = []
    now, k = 0.0, 0
    while not core.finished and (max_steps is None or k < max_steps):
        if before is not None:
            for frame in before(core, k):
                assert emu.decode(frame) is not None, f"instant {k}: the valve side rejected {frame}"
        x, p1, p2 = sensors.sample(plant.state)
        frames = [emu.encode("CylinderPressures", {"P1": p1 / 1e5, "P2": p2 / 1e5, "P1Valid": 1, "P2Valid": 1}),
                  emu.encode("EncoderPosition", {"Position": x, "PositionValid": 1, "Referenced": 1})]
        u = 0.0
        for frame in frames:
            if mangle is not None:
                frame = mangle(k, frame)
                if frame is None:
                    continue
            cmd = core.on_frame(frame, now)
            if cmd is not None:
                commands.append(bytes(cmd.data))
                _, sig = emu.decode(cmd)
                u = sig["SpoolCommand"] if sig["Enable"] else 0.0
        tick = core.on_tick(now)  # the runner sends what on_tick returns, too
        if tick is not None:
            commands.append(bytes(tick.data))
            _, sig = emu.decode(tick)
            u = sig["SpoolCommand"] if sig["Enable"] else 0.0
        plant.step(u)
        now += cfg.controller.period_s
        k += 1
    return core, commands
