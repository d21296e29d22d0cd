"""One campaign run, on whichever worker takes it: a plant of the design, one law, the offline closed loop of
`hil sim`, and the row of figures it gives.  Everything a row holds is a function of its inputs alone (no clock,
no worker name), so a table does not depend on who ran it.

A run's configs are the base configs with its factor values put in by :func:`configure`, through the same
checker the configs themselves pass (hil.schema.build and each section's ``validate``): the spec calls it for
every plant before the campaign starts, so a draw no config would accept refuses the spec, not a worker.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from hil.config import Adaptation, GainSet, PlantSection, SimSection, load_sim_config
from hil.errors import ConfigError, Raw
from hil.metrics import tracking_metrics
from hil.schema import build, load_yaml
from plant_emulator.physics.sensors import SensorModelConfig

__all__ = ["ADAPTATION_KEYS", "BASE_TRAJECTORY", "COSTS", "ESTIMATE", "TRAJECTORY", "Bases", "LawEntry",
           "RunInput", "check_entry", "configure", "controller_config", "entry_gain_set", "factor_bases", "load_bases",
           "plant_configs", "run_batch", "run_one"]

#: factors that are no key of a base config
OTHER_FACTORS = ("delay_periods",)
#: the controller's initial estimates theta_initial of eq (6) (sec. 4), ``estimate.theta_1`` .. ``_6``
ESTIMATE = "estimate.theta_"
#: the reference, a factor drawn among the spec's ``trajectories`` and the base config's own (this name)
TRAJECTORY, BASE_TRAJECTORY = "trajectory", "config"
#: numbers of the base configs that are no uncertainty: offline, one plant step is one control period
NOT_FACTORS = ("plant.step_s",)
#: what a law entry's ``adaptation`` may replace of its gain set's (or the controller's): eq (7)'s bounds, eq (23)'s Gamma
ADAPTATION_KEYS = ("theta_min", "theta_max", "gamma")
#: a row's figures of which less is better: what a gain search may minimise (hil.tools.campaign.search)
COSTS = ("steady_abs_max_mm", "steady_e_rms_mm", "total_abs_max_mm", "u_peak_V", "saturated_pct", "soft_limit_steps")


@dataclass(frozen=True)
class LawEntry:
    """One law of the campaign, run on every plant: its gain set and the gains of it that ``gain_overrides``
    replaces for this entry, its name in the table (``label``, default ``law/gains``) and, for RC and ARDSC, what
    replaces the adaptation of its gain set (or the controller's)."""

    law: Literal["pid", "rc", "ardsc"]
    gains: str
    label: str = ""
    adaptation: dict[str, Any] | None = None
    gain_overrides: dict[str, float] | None = None


@dataclass(frozen=True)
class Bases:
    """The base configs of a campaign: the controller side, the plant side, the sensors of the plant's file."""

    sim: SimSection
    plant: PlantSection
    sensors: SensorModelConfig


def load_bases(config: str | Path, plant_config: str | Path) -> Bases:
    """The base configs of a campaign (the plant config's ``sensors`` as the emulator reads them, without the
    seed: each plant's noise has its own)."""
    sim, plant = load_sim_config(config, plant_config)
    sensors = build(SensorModelConfig, load_yaml(plant_config).get("sensors", {}), plant_config, "sensors")
    return Bases(sim, plant, sensors)


#: a worker reads the base configs once, for all its runs
_worker_bases = functools.lru_cache(maxsize=4)(load_bases)


def factor_bases(bases: Bases) -> dict[str, float]:
    """Every factor a spec may draw and its base value (what ``relative`` is relative to): the numbers of the
    plant (``plant.KEY``, ``plant.geometry.KEY``), of the disturbance and of the sensors, the controller's initial
    estimates and ``delay_periods``."""
    out = _numbers(dataclasses.asdict(bases.plant)) | _numbers(dataclasses.asdict(bases.sensors), "sensors.")
    out |= {f"{ESTIMATE}{i + 1}": v for i, v in enumerate(bases.sim.controller.adaptation.theta_initial)}
    return {n: v for n, v in out.items() if n not in NOT_FACTORS} | {name: 0.0 for name in OTHER_FACTORS}


def _numbers(data: dict[str, Any], prefix: str = "") -> dict[str, float]:
    """The float values of a nested mapping, by dotted key (a level's own before its sections')."""
    out: dict[str, float] = {}
    for key, value in sorted(data.items(), key=lambda kv: isinstance(kv[1], dict)):
        if isinstance(value, dict):
            out |= _numbers(value, f"{prefix}{key}.")
        elif isinstance(value, float):
            out[prefix + key] = value
    return out


@dataclass(frozen=True)
class RunInput:
    """What one run needs, whoever runs it (sent to a worker as is)."""

    run: int
    plant: int
    entry: LawEntry
    factors: dict[str, float | str]  # a number each, a name for the trajectory
    config: str
    plant_config: str
    case: int
    duration_s: float
    noise_seed: int  # the sensor noise's seed, from the spec's seed and the plant alone (hil.tools.campaign.execute)
    profile: Any = None  # the trajectory's profile section (hil.config.PROFILES); None: the base config's reference


@dataclass(frozen=True)
class RunConfigs:
    """A run's configs: the base ones with its factors and its law entry put in."""

    sim: SimSection
    plant: PlantSection
    sensors: SensorModelConfig | None  # None: no sensor factor, the law sees the true state (the paper's runs)


def configure(bases: Bases, entry: LawEntry, factors: dict[str, float], noise_seed: int, file: str,
              key: str = "laws") -> RunConfigs:
    """The base configs with ``factors`` and the law entry ``key`` put in, each section built and checked as its
    config file is; a value none would accept is a ConfigError at ``file``, key ``factors.NAME``
    (``factors.plant.mass_kg``) or ``KEY.adaptation...``."""
    plant, sensors = plant_configs(bases, factors, noise_seed, file)
    return RunConfigs(controller_config(bases, entry, factors, file, key), plant, sensors)


def controller_config(bases: Bases, entry: LawEntry, factors: dict[str, float], file: str, key: str) -> SimSection:
    """The base controller side with the entry's gains and adaptation and the drawn initial estimates, checked by
    the daemon config's own rules (hil.config.DscGains, PidGains; hil.config.Adaptation: the estimates inside the
    bounds of eq (7))."""
    ctrl = bases.sim.controller
    gain_set = ctrl.gain_set(entry.gains)
    if entry.gain_overrides:
        gain_set = entry_gain_set(gain_set, entry.law, entry.gain_overrides, file, f"{key}.gain_overrides")
    estimates = {int(n.removeprefix(ESTIMATE)) - 1: v for n, v in factors.items() if n.startswith(ESTIMATE)}
    adaptation = ctrl.adaptation
    if entry.adaptation or estimates:
        data = _plain(ctrl.adaptation_of(entry.gains)) | (entry.adaptation or {})
        data["theta_initial"] = [estimates.get(i, v) for i, v in enumerate(data["theta_initial"])]
        adaptation = build(Adaptation, data, file, f"{key}.adaptation")
        gain_set = dataclasses.replace(gain_set, adaptation=adaptation)  # the law's, whatever the set had
    if gain_set is ctrl.gain_set(entry.gains):
        return bases.sim
    return dataclasses.replace(bases.sim, controller=dataclasses.replace(
        ctrl, adaptation=adaptation, gain_sets=ctrl.gain_sets | {entry.gains: gain_set}))


def check_entry(entry: LawEntry, bases: Bases, file: str, key: str) -> LawEntry:
    """The law entry ``key`` of ``file`` checked (its gain set, its gains and adaptation by the daemon config's
    rules), with its label."""
    gain_sets = bases.sim.controller.gain_sets
    if entry.gains not in gain_sets:
        raise ConfigError(file, f"{key}.gains", "a gain set of the config: " + ", ".join(gain_sets), entry.gains)
    for name in entry.adaptation or {}:
        if name not in ADAPTATION_KEYS:
            raise ConfigError(file, f"{key}.adaptation.{name}", "one of " + ", ".join(ADAPTATION_KEYS) +
                              " (eq (7)'s bounds, eq (23)'s Gamma; the estimates are factors)", Raw("an unknown key"))
    if entry.adaptation is not None and entry.law == "pid":
        raise ConfigError(file, f"{key}.adaptation", "none on a pid entry (PID has no estimates)", entry.adaptation)
    controller_config(bases, entry, {}, file, key)  # the daemon config's checks of the gains and the adaptation
    return dataclasses.replace(entry, label=entry.label or f"{entry.law}/{entry.gains}")


def entry_gain_set(gain_set: GainSet, law: str, overrides: dict[str, float], file: str, key: str) -> GainSet:
    """``gain_set`` with ``overrides`` put into the gains of ``law``, built by the checker of the daemon config's
    controller.gain_sets (hil.schema.build of the law's gains class): an unknown gain or a value the daemon would
    refuse is a ConfigError at ``key``."""
    gains = getattr(gain_set, law)
    return dataclasses.replace(gain_set, **{law: build(type(gains), _plain(gains) | overrides, file, key)})


def plant_configs(bases: Bases, factors: dict[str, float], noise_seed: int, file: str) \
        -> tuple[PlantSection, SensorModelConfig | None]:
    """The plant side of a run: the true plant and disturbance, and the sensors if any is drawn."""
    plant, sensors = bases.plant, None
    drawn = {n: v for n, v in factors.items() if n.partition(".")[0] in ("plant", "disturbance")}
    if drawn:
        plant = build(PlantSection, _put(_plain(bases.plant), drawn), file, "factors")
    drawn = {n.partition(".")[2]: v for n, v in factors.items() if n.startswith("sensors.")}
    if drawn:
        sensors = build(SensorModelConfig, _put(_plain(bases.sensors), drawn) | {"seed": noise_seed}, file,
                        "factors.sensors")
    return plant, sensors


def _plain(obj: Any) -> dict[str, Any]:
    """A config section as the mapping its YAML would hold (lists, not tuples), for hil.schema.build again: a
    fresh one each call (the caller changes it)."""
    return json.loads(_as_json(obj))


@functools.lru_cache(maxsize=16)
def _as_json(obj: Any) -> str:
    """A base section's JSON, made once (dataclasses.asdict of the plant took 0.2 ms, a fifth of a check)."""
    return json.dumps(dataclasses.asdict(obj))


def _put(data: dict[str, Any], values: dict[str, float]) -> dict[str, Any]:
    """``data`` with each dotted key of ``values`` set."""
    for key, value in values.items():
        *path, last = key.split(".")
        inner = data
        for part in path:
            inner = inner[part]
        inner[last] = value
    return data


def run_one(run: RunInput) -> dict[str, Any]:
    """The figures of one run (SI inside, mm and V in the names at this edge)."""
    from hil.control.profiles import profile_of
    from hil.tools.sim import run_offline  # the plant's kernels: imported on the worker
    from plant_emulator.physics.sensors import SensorModel
    numbers = {n: v for n, v in run.factors.items() if isinstance(v, float)}
    cfg = configure(_worker_bases(run.config, run.plant_config), run.entry, numbers, run.noise_seed, run.config)
    rec = run_offline(cfg.sim, cfg.plant, law=run.entry.law, case=run.case, gains=run.entry.gains,
                      duration_s=run.duration_s, delay_periods=int(numbers.get("delay_periods", 0)),
                      sensors=None if cfg.sensors is None else SensorModel(cfg.sensors),
                      profile=None if run.profile is None else profile_of(run.profile))
    bands = tracking_metrics(rec.t_s, rec.errors_m)
    steady, total = bands["steady"], bands["total"]
    u_max = cfg.sim.controller.u_max_V
    saturated = sum(1 for u in rec.u_V if abs(u) >= u_max * (1.0 - 1e-9))
    limits = cfg.sim.limits  # samples outside the soft limits: where a live daemon would have latched a limit fault
    trips = 0 if limits is None else sum(1 for x in rec.x_m if not limits.position_min_m <= x <= limits.position_max_m)
    row: dict[str, Any] = {"run": run.run, "plant": run.plant, "label": run.entry.label, "law": run.entry.law,
                           "gains": run.entry.gains,
                           **run.factors,
                           **({"noise_seed": run.noise_seed} if cfg.sensors is not None else {}),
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
