"""A campaign's spec (`hil campaign SPEC.yaml`): which plants, drawn how, run with which laws, and its design.

A spec file::

    name: robustness                      # optional (default: the file's name)
    config: ../daemon.yaml                # the base daemon config (laws, gains, trajectory), relative to this file
    plant_config: ../emulator.yaml        # the base plant (Table 1) and disturbance
    case: 2                               # the paper's case (1: no disturbance)
    duration_s: 15.0
    plants: 1000                          # plants drawn; each is run with every entry of laws
    seed: 20261223                        # one seed: every draw comes from it (numpy SeedSequence)
    sampling: latin_hypercube             # random | latin_hypercube | sobol: how the unit cube is filled
    laws: [{law: pid, gains: paper}, {law: ardsc, gains: tuned}]
    factors:                              # a factor: a plant key, a disturbance key or delay_periods
      plant.mass_kg: {relative: [-0.3, 0.3]}             # uniform, relative to the base value
      plant.bulk_modulus_Pa: {log_uniform: [4.9e8, 9.1e8]}
      plant.friction_N_s_per_m: {normal: [2000.0, 300.0]}  # mean, standard deviation
      disturbance.amplitude_N: {uniform: [0.0, 120.0]}
      delay_periods: {choice: [0, 1, 2]}

The design (:meth:`CampaignSpec.design`) is made once from the seed, in the process that reads the spec: a
plant's factor values do not depend on how many workers run the campaign or in which order.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hil.config import Disturbance, PlantParams, load_sim_config
from hil.errors import ConfigError
from hil.schema import POSITIVE, Raw, build, check, load_yaml

__all__ = ["DISTRIBUTIONS", "CampaignSpec", "Factor", "LawEntry", "load_spec"]

#: how a factor is drawn from a uniform u in [0, 1): name -> (what its list holds, u -> value)
DISTRIBUTIONS = ("uniform", "relative", "log_uniform", "normal", "choice")
#: factors that are neither a plant key nor a disturbance key
OTHER_FACTORS = ("delay_periods",)


@dataclass(frozen=True)
class LawEntry:
    law: Literal["pid", "rc", "ardsc"]
    gains: str


@dataclass(frozen=True)
class Factor:
    """One uncertain quantity: where it goes (``plant.KEY``, ``disturbance.KEY``, ``delay_periods``) and its law."""

    name: str
    distribution: str
    values: tuple[float, ...]
    base: float  # the base config's value (what ``relative`` is relative to)

    def draw(self, u: np.ndarray) -> np.ndarray:
        """The factor's values for uniform draws ``u`` in [0, 1) (inverse transform: any design stays a design)."""
        v = self.values
        if self.distribution == "uniform":
            return v[0] + u * (v[1] - v[0])
        if self.distribution == "relative":
            return self.base * (1.0 + v[0] + u * (v[1] - v[0]))
        if self.distribution == "log_uniform":
            return np.exp(math.log(v[0]) + u * (math.log(v[1]) - math.log(v[0])))
        if self.distribution == "normal":
            from scipy.stats import norm
            return v[0] + v[1] * norm.ppf(np.clip(u, 1e-12, 1.0 - 1e-12))
        return np.asarray(v)[np.minimum((u * len(v)).astype(int), len(v) - 1)]  # choice


@dataclass(frozen=True)
class _SpecFile:
    config: str
    plant_config: str
    plants: int = check(POSITIVE)
    seed: int = check()
    laws: tuple[LawEntry, ...] = check()
    factors: dict[str, Any] = check()
    name: str = ""
    case: int = check(default=2)
    duration_s: float = check(POSITIVE, default=15.0)
    sampling: Literal["random", "latin_hypercube", "sobol"] = "latin_hypercube"


@dataclass(frozen=True)
class CampaignSpec:
    """The checked spec: base configs (absolute paths), the laws, the factors, and the design's parameters."""

    name: str
    source: str
    config: Path
    plant_config: Path
    case: int
    duration_s: float
    plants: int
    seed: int
    sampling: str
    laws: tuple[LawEntry, ...]
    factors: tuple[Factor, ...]

    @property
    def runs(self) -> int:
        return self.plants * len(self.laws)

    def design(self) -> np.ndarray:
        """plants x factors: every plant's factor values, drawn from the seed (the same on every machine)."""
        n, d = self.plants, len(self.factors)
        rng = np.random.default_rng(np.random.SeedSequence(self.seed))
        if not d:
            return np.empty((n, 0))
        if self.sampling == "random":
            u = rng.random((n, d))
        else:
            from scipy.stats import qmc
            engine = qmc.LatinHypercube(d=d, seed=rng) if self.sampling == "latin_hypercube" else \
                qmc.Sobol(d=d, scramble=True, seed=rng)
            u = engine.random(n)
        return np.column_stack([f.draw(u[:, j]) for j, f in enumerate(self.factors)])

    def digest(self) -> str:
        """A hash of what decides the results (a resumed campaign must be the same one)."""
        fields = dataclasses.asdict(self) | {"config": _sha256(self.config), "plant_config": _sha256(self.plant_config)}
        fields.pop("source")
        return hashlib.sha256(repr(sorted(fields.items())).encode()).hexdigest()


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_spec(path: str | Path) -> CampaignSpec:
    """The checked spec of ``path``; a ConfigError names the file, the key and what was wanted."""
    path = Path(path)
    file = str(path)
    raw = build(_SpecFile, load_yaml(path), file, "")
    config, plant_config = ((path.parent / p).resolve() for p in (raw.config, raw.plant_config))
    sim, plant = load_sim_config(config, plant_config)  # a bad base config refuses the campaign before it starts
    if raw.case not in (1, 2):
        raise ConfigError(file, "case", "1 or 2 (the paper's cases)", raw.case)
    if not raw.laws:
        raise ConfigError(file, "laws", "at least one {law: ..., gains: ...}", [])
    for i, entry in enumerate(raw.laws):
        if entry.gains not in sim.controller.gain_sets:
            raise ConfigError(file, f"laws[{i}].gains", "a gain set of the config: " + ", ".join(sim.controller.gain_sets),
                              entry.gains)
    factors = tuple(_factor(name, spec, plant.plant, plant.disturbance, file) for name, spec in raw.factors.items())
    return CampaignSpec(raw.name or path.stem, file, config, plant_config, raw.case, raw.duration_s, raw.plants,
                        raw.seed, raw.sampling, raw.laws, factors)


def _factor(name: str, spec: Any, plant: PlantParams, disturbance: Disturbance, file: str) -> Factor:
    key = f"factors.{name}"
    section, _, field = name.partition(".")
    target = {"plant": plant, "disturbance": disturbance}.get(section)
    numeric = [f.name for obj in (plant, disturbance) for f in dataclasses.fields(obj)
               if isinstance(getattr(obj, f.name), float)]
    if name in OTHER_FACTORS:
        base = 0.0
    elif target is None or not isinstance(getattr(target, field, None), float):
        known = [f"plant.{n}" for n in numeric if hasattr(plant, n)] + \
            [f"disturbance.{n}" for n in numeric if hasattr(disturbance, n)] + list(OTHER_FACTORS)
        raise ConfigError(file, key, "a factor: one of " + ", ".join(known), Raw("an unknown name"))
    else:
        base = getattr(target, field)
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in DISTRIBUTIONS:
        raise ConfigError(file, key, "one distribution: {uniform | relative | log_uniform: [low, high]}, "
                                     "{normal: [mean, sd]} or {choice: [values]}", spec)
    (distribution, values), = spec.items()
    if not isinstance(values, list) or not values or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values):
        raise ConfigError(file, f"{key}.{distribution}", "a list of finite numbers", values)
    if distribution != "choice" and (len(values) != 2 or not values[0] < values[1] and distribution != "normal"):
        raise ConfigError(file, f"{key}.{distribution}", "[low, high] with low < high" if distribution != "normal"
                          else "[mean, sd]", values)
    if distribution == "normal" and not values[1] > 0:
        raise ConfigError(file, f"{key}.normal", "[mean, sd] with sd > 0", values)
    if distribution == "log_uniform" and not values[0] > 0:
        raise ConfigError(file, f"{key}.log_uniform", "[low, high] with 0 < low", values)
    if name == "delay_periods" and (distribution != "choice" or not all(float(v).is_integer() and v >= 0
                                                                         for v in values)):
        raise ConfigError(file, key, "{choice: [whole numbers of periods >= 0]}", spec)
    return Factor(name, distribution, tuple(float(v) for v in values), base)
