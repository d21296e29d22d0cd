"""A campaign's spec (`hil campaign SPEC.yaml`): which plants, drawn how, run with which laws, and its design.

A spec file::

    name: robustness                      # optional (default: the file's name)
    config: ../daemon.yaml                # the base daemon config (laws, gains, trajectory), relative to this file
    plant_config: ../emulator.yaml        # the base plant (Table 1) and disturbance
    case: 2                               # the paper's case (1: no disturbance)
    duration_s: 15.0
    plants: 1000                          # plants drawn; each is run with every entry of laws
    seed: 20261223                        # one seed: every draw comes from it (numpy SeedSequence)
    sampling: latin_hypercube             # random | latin_hypercube | sobol: how the unit cube is filled; grid below
    laws:                                 # each run on every plant; label: its name in the table (default law/gains)
      - {law: pid, gains: paper}
      - {law: ardsc, gains: tuned}
      - law: ardsc                        # adaptation: replaces the base config's theta_min, theta_max (eq (7))
        gains: tuned                      # and gamma (eq (23)), any of them, for this entry (RC and ARDSC)
        label: ardsc/wide
        adaptation: {theta_min: [0.001, 3.0, 3.7e5, 1.0e-7, 12.0, 1.8e5],
                     theta_max: [0.0025, 7.5, 8.8e5, 3.0e-7, 29.0, 4.3e5]}
      - {law: ardsc, gains: tuned, label: ardsc/k1=70, gain_overrides: {k1_per_s: 70.0}}  # these gains of the set
    search: {law: ardsc, gains: tuned, grid: {k1_per_s: [35, 50, 70]}}  # a gain search: hil/tools/campaign/search.py
    factors:                              # what is drawn, by name (below) and distribution
      plant.mass_kg: {relative: [-0.3, 0.3]}             # uniform, relative to the base value
      plant.bulk_modulus_Pa: {log_uniform: [4.9e8, 9.1e8]}
      plant.friction_N_s_per_m: {normal: [2000.0, 300.0]}  # mean, standard deviation
      plant.geometry.supply_pressure_Pa: {relative: [-0.1, 0.0]}
      disturbance.amplitude_N: {uniform: [0.0, 120.0]}
      sensors.encoder_noise_std_m: {uniform: [0.0, 2.0e-5]}
      sensors.pressure_noise_std_Pa: {uniform: [0.0, 2.0e4]}
      estimate.theta_1: {relative: [-0.1, 0.1]}
      delay_periods: {choice: [0, 1, 2]}
      trajectory: {choice: [config, small_steps]}       # among the trajectories below and the base config's
    trajectories:                         # named references, each as the daemon config's trajectory.profile
      small_steps: {kind: steps, levels_m: [0.0, 0.05, -0.05, 0.0], hold_s: 1.5, transition_s: 0.5}

The factors' names:

* ``plant.KEY``, ``plant.geometry.KEY``, ``disturbance.KEY``: a number of the plant config's ``plant`` or
  ``disturbance`` section (Table 1, eq (35)): the true plant; the controller keeps its own model.
* ``sensors.KEY``: a number of the plant config's ``sensors`` section (plant_emulator/physics/sensors.py):
  ``encoder_resolution_m``, ``encoder_noise_std_m``, ``pressure_resolution_Pa``, ``pressure_noise_std_Pa``,
  ``pressure_full_scale_Pa``.  With any of them the law sees what a rig's daemon would (hil.tools.sim:
  position and pressures through the emulator's sensor model, velocity from the daemon's estimator), the rest at
  the plant config's values; without, the true state (the paper's full-state feedback).  The noise of a plant
  is seeded from the spec's seed and the plant's number alone (``noise_seed`` in its rows): every law meets the
  same noise on it, and the table does not depend on the workers.
* ``estimate.theta_1`` .. ``estimate.theta_6``: the controller's initial estimates of theta (eq (6); the base
  config's controller.adaptation.theta_initial, sec. 4), e.g. ``{relative: [-0.1, 0.1]}``; each must lie
  inside the bounds of eq (7) of every law entry (its ``adaptation`` or the base config's).  RC keeps them, ARDSC
  starts from them; with sensor factors the daemon's velocity estimator uses theta_1 and theta_2 of them too.
* ``delay_periods``: a transport delay of the command, whole control periods, drawn by ``choice``.
* ``trajectory``: the reference, by ``choice`` among the names of ``trajectories`` (each a profile of
  hil/control/profiles.py, checked as the daemon checks its trajectory.profile: the soft limits, the valve,
  the supply; a file's path relative to the spec) and ``config``, the base config's trajectory.  Its column holds
  the name; the report ranks it by the correlation ratio of the error's ranks (Kruskal-Wallis), the numbers'
  factors by Spearman's rho (the same measure for two names).

``sampling: grid`` is the full factorial of the factors' levels (the last factor's changing fastest): a choice's
values, ``{grid: [values]}``, or ``levels: N`` beside a distribution (``plant.mass_kg: {relative: [-0.3, 0.3],
levels: 3}``: both ends and the points evenly between, -30 %, 0, +30 %; a normal's N quantiles at the middles of
N equally likely parts); ``plants`` is the product, or must equal it.  The seed still seeds the sensor noise.

A law entry's ``gain_overrides`` replace gains of its set for that entry, checked as the daemon config checks
controller.gain_sets.  With a ``search`` section, ``laws`` may be left out: its candidates are law entries too.

Every plant's drawn configs pass the checks of the config files themselves before the campaign starts: a draw
none would accept (a negative mass from a normal) refuses the spec, naming the factor and the plant.

The design (:meth:`CampaignSpec.design`) is made once from the seed, in the process that reads the spec: a
plant's factor values do not depend on how many workers run the campaign or in which order.
"""
from __future__ import annotations

import dataclasses
import hashlib
import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from hil.config import parse_profile
from hil.control.profiles import refusal
from hil.errors import ConfigError
from hil.schema import NOTHING, POSITIVE, Raw, build, check, load_yaml
from hil.tools.campaign.factors import Factor, parse_factor
from hil.tools.campaign.run import BASE_TRAJECTORY, ESTIMATE, TRAJECTORY, Bases, LawEntry, check_entry, \
    controller_config, factor_bases, load_bases, plant_configs
from hil.tools.campaign.search import Search, SearchSection, parse_search

__all__ = ["CampaignSpec", "load_spec"]


@dataclass(frozen=True)
class _SpecFile:
    config: str
    plant_config: str
    seed: int = check()
    factors: dict[str, Any] = check()
    laws: tuple[LawEntry, ...] = check(default=())  # may be empty beside a search
    plants: int | None = check(POSITIVE, default=None)  # sampling: grid: the product of the levels, or omitted
    name: str = ""
    case: int = check(default=2)
    duration_s: float = check(POSITIVE, default=15.0)
    sampling: Literal["random", "latin_hypercube", "sobol", "grid"] = "latin_hypercube"
    trajectories: dict[str, Any] = check(default_factory=dict)
    search: SearchSection | None = None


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
    trajectories: dict[str, Any]  # name -> a profile section (hil.config.PROFILES), for the factor trajectory
    search: Search | None = None  # its candidates are the last entries of laws

    @property
    def runs(self) -> int:
        return self.plants * len(self.laws)

    def design(self) -> np.ndarray:
        """plants x factors: every plant's factor values, drawn from the seed (the same on every machine)."""
        n, d = self.plants, len(self.factors)
        if self.sampling == "grid":  # the full factorial, the last factor's levels changing fastest
            return np.array(list(itertools.product(*(f.grid() for f in self.factors))), dtype=float).reshape(n, d)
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
        fields |= {f"trajectories.{n}.file": _sha256(Path(t.path)) for n, t in self.trajectories.items()
                   if hasattr(t, "path")}  # a file profile's or a sequence's own file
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
    bases = load_bases(config, plant_config)  # a bad base config refuses the campaign before it starts
    if raw.case not in (1, 2):
        raise ConfigError(file, "case", "1 or 2 (the paper's cases)", raw.case)
    if not raw.laws and raw.search is None:
        raise ConfigError(file, "laws", "at least one {law: ..., gains: ...} (or a search section)", [])
    laws = tuple(check_entry(entry, bases, file, f"laws[{i}]") for i, entry in enumerate(raw.laws))
    search = None if raw.search is None else \
        parse_search(raw.search, bases, raw.name or path.stem, raw.duration_s, file)
    searched = () if search is None else search.entries()
    labels, taken = [e.label for e in laws], {e.label for e in searched}
    for i, label in enumerate(labels):
        if label in labels[:i] or label in taken:
            ours = f"; the search's: {searched[0].label}, {searched[0].label}#N" if searched else ""
            raise ConfigError(file, f"laws[{i}].label", f"a label no other entry has (default law/gains{ours})", label)
    laws += searched
    trajectories = {name: _trajectory(name, value, bases, file) for name, value in raw.trajectories.items()}
    if trajectories and TRAJECTORY not in raw.factors:
        raise ConfigError(file, "trajectories", f"a factor {TRAJECTORY}: {{choice: [names]}} that draws them",
                          Raw("none"))
    named = {TRAJECTORY: (BASE_TRAJECTORY, *trajectories)}
    factors = tuple(parse_factor(name, spec, factor_bases(bases), named, raw.sampling, file)
                    for name, spec in raw.factors.items())
    spec = CampaignSpec(raw.name or path.stem, file, config, plant_config, raw.case, raw.duration_s,
                        _plants(raw, factors, file), raw.seed, raw.sampling, laws, factors, trajectories, search)
    _check_draws(spec)
    return spec


def _plants(raw: _SpecFile, factors: tuple[Factor, ...], file: str) -> int:
    """How many plants: the spec's, or a grid's product of its factors' levels (which ``plants`` must equal)."""
    if raw.sampling != "grid":
        if raw.plants is None:
            raise ConfigError(file, "plants", f"this key to be set (how many plants {raw.sampling} draws)", NOTHING)
        return raw.plants
    sizes = [len(f.grid()) for f in factors]
    product = math.prod(sizes)
    if raw.plants not in (None, product):
        raise ConfigError(file, "plants", f"the grid's {' x '.join(map(str, sizes)) or '1'} = {product} plants "
                                          "(or no plants key)", raw.plants)
    return product


def _trajectory(name: str, value: Any, bases: Bases, file: str) -> Any:
    """A named reference of ``trajectories``: a profile as the daemon config's trajectory.profile, checked as the
    daemon checks its own (against the soft limits, the valve and the supply) where the config has limits."""
    key = f"trajectories.{name}"
    if name == BASE_TRAJECTORY:
        raise ConfigError(file, key, f"another name ({BASE_TRAJECTORY} is the base config's trajectory)", name)
    profile = parse_profile(value, file, key)
    sim = bases.sim
    problem = None if sim.limits is None else \
        refusal(dataclasses.replace(sim.trajectory, profile=profile), sim.limits, sim.controller)
    if problem is not None:
        raise ConfigError(file, key, problem[1], problem[2])
    return profile


def _check_draws(spec: CampaignSpec) -> None:
    """Every plant's configs built as its runs will build them: a draw no config accepts (a negative mass of a
    normal, a noise below 0, an initial estimate outside an entry's bounds) refuses the spec, naming the factor
    and the plant."""
    bases = load_bases(spec.config, spec.plant_config)
    names = [f.name for f in spec.factors]
    estimates = any(n.startswith(ESTIMATE) for n in names)
    for p, values in enumerate(spec.design()):
        factors = dict(zip(names, map(float, values)))
        try:
            plant_configs(bases, factors, 0, spec.source)
            for i, entry in enumerate(spec.laws if estimates else ()):
                controller_config(bases, entry, factors, spec.source, f"laws[{i}]")
        except ConfigError as exc:
            raise _in_plant(exc, p, spec) from None


def _in_plant(exc: ConfigError, plant: int, spec: CampaignSpec) -> ConfigError:
    """``exc`` of a plant's configs, keyed by the factor that drew the value where one did (an initial estimate
    outside an entry's bounds: ``factors.estimate.theta_N``, not ``laws[i].adaptation.theta_initial[N-1]``)."""
    entry, _, index = exc.key.partition(".adaptation.theta_initial[")
    name = f"{ESTIMATE}{int(index.rstrip(']')) + 1}" if index else ""
    if name not in [f.name for f in spec.factors]:
        return ConfigError(exc.file, exc.key, f"{exc.expected} (plant {plant} of the design)", exc.got)
    own = spec.laws[int(entry.removeprefix("laws[").rstrip("]"))].adaptation
    bounds = f"{entry}.adaptation" if own else f"the adaptation of {entry}'s gain set (or the controller's)"
    return ConfigError(exc.file, f"factors.{name}", f"{exc.expected} ({bounds}, eq (7); plant {plant} of the design)",
                       exc.got)
