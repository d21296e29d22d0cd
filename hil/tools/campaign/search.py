"""A robust gain search (a spec's ``search`` section): candidate gain sets, each run on every plant of the
campaign's design, ranked by a figure over the plants (hil.tools.campaign.ranking).

A search section::

    search:
      law: ardsc                           # the law whose gains are searched
      gains: tuned                         # the base gain set: a candidate changes only the gains of grid
      grid:                                # the full grid of these values (the last gain's changing fastest)
        k1_per_s: [35.0, 50.0, 70.0]
        k2_per_s: [20.0, 30.0, 45.0]
      objective: {metric: steady_abs_max_mm, percentile: 95}   # the default: minimise the p95 over the plants
      # objective: {inside: 0.5}           # or: maximise the share of plants with the metric <= 0.5 (ties: the
                                           # percentile, 95 unless given)
      name: gain_search                    # the winner's gain set name (default: the spec's name)
      adaptation: {...}                    # as a law entry's (RC, ARDSC): replaces the set's or the controller's

Every candidate is a law entry of the campaign (label ``law/gains#N``) with ``gain_overrides``, and the base set
itself is one more (label ``law/gains``, candidate 0; a grid point equal to it is not run twice): all run on the
same plants, the same design from the same seed, so they are compared on equal terms, with the campaign's Dask
machinery, its table and its ``--resume``.  Each candidate's gains are checked by the daemon config's checker of
controller.gain_sets before the campaign starts.  The winner's gain set holds every law's gains (the base set's
but the searched law's) and the adaptation the candidates ran with where the set or the search has one of its own
(hil.config.GainSet.adaptation).
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from hil.config import GainSet
from hil.errors import ConfigError, Raw
from hil.metrics import STEADY_FROM_S
from hil.schema import POSITIVE, between, check
from hil.tools.campaign.run import COSTS, Bases, LawEntry, check_entry, controller_config, entry_gain_set

__all__ = ["Objective", "Search", "SearchSection", "parse_search"]


@dataclass(frozen=True)
class Objective:
    """What ranks the candidates: the ``percentile`` of ``metric`` over the plants (less is better) or, with
    ``inside``, the share of plants whose metric is at most ``inside`` (more is better; ties by the percentile)."""

    metric: str = "steady_abs_max_mm"
    percentile: float = check(between(0.0, 100.0), default=95.0)
    inside: float | None = check(POSITIVE, default=None)

    def validate(self) -> Any:
        if self.metric not in COSTS:
            yield "metric", "a figure of a run's row of which less is better: " + ", ".join(COSTS), self.metric

    def text(self) -> str:
        pct = f"p{self.percentile:g} of {self.metric}"
        return pct if self.inside is None else f"% of plants with {self.metric} <= {self.inside:g} (ties: {pct})"

    def figure(self, values: np.ndarray) -> float:
        """The objective's figure over a candidate's plants: the percentile, or the share inside in %."""
        if self.inside is None:
            return float(np.percentile(values, self.percentile)) if len(values) else math.nan
        return 100.0 * float(np.mean(values <= self.inside)) if len(values) else math.nan

    def key(self, values: np.ndarray) -> tuple[float, float]:
        """A candidate's sort key (the smaller ranks first, nan last): the percentile, after the share inside."""
        pct = float(np.percentile(values, self.percentile)) if len(values) else math.nan
        share = 0.0 if self.inside is None else -self.figure(values)
        return (math.inf if math.isnan(share) else share, math.inf if math.isnan(pct) else pct)


@dataclass(frozen=True)
class SearchSection:
    """The spec's ``search`` as written."""

    law: Literal["pid", "rc", "ardsc"]
    gains: str
    grid: dict[str, tuple[float, ...]]
    objective: Objective = Objective()
    name: str = ""
    adaptation: dict[str, Any] | None = None


@dataclass(frozen=True)
class Search:
    """The checked search: its candidates (0 the base set, no overrides) and their labels, the base gain set's
    values (all laws', for the winner's file) and the objective."""

    law: str
    gains: str
    name: str
    objective: Objective
    grid: dict[str, tuple[float, ...]]
    labels: tuple[str, ...]
    candidates: tuple[dict[str, float], ...]
    base_set: dict[str, Any]  # the base set as the candidates run it: every law's gains, its adaptation if any
    adaptation: dict[str, Any] | None = None

    def entries(self) -> tuple[LawEntry, ...]:
        """The law entries the campaign runs, one a candidate."""
        return tuple(LawEntry(self.law, self.gains, label, self.adaptation, overrides or None)
                     for label, overrides in zip(self.labels, self.candidates))


def parse_search(section: SearchSection, bases: Bases, spec_name: str, duration_s: float, file: str) -> Search:
    """The spec's ``search`` section checked: its gain set, its adaptation and every candidate's gains as the
    daemon config checks them."""
    base_entry = check_entry(LawEntry(section.law, section.gains, adaptation=section.adaptation), bases, file,
                             "search")
    gain_sets = bases.sim.controller.gain_sets
    name = section.name or spec_name
    if name in gain_sets:
        raise ConfigError(file, "search.name", "a name no gain set of the config has (" + ", ".join(gain_sets) +
                          "): the winner goes beside them", name)
    if duration_s <= STEADY_FROM_S:
        raise ConfigError(file, "duration_s", f"more than {STEADY_FROM_S:g} s for a search (the steady window "
                                              "starts there: hil.metrics.STEADY_FROM_S)", duration_s)
    base_set = controller_config(bases, base_entry, {}, file, "search").controller.gain_set(section.gains)
    base = dataclasses.asdict(getattr(base_set, section.law))
    if not section.grid:
        raise ConfigError(file, "search.grid", f"at least one gain of {section.law} with its values", Raw("none"))
    for gain, values in section.grid.items():
        if gain not in base:
            raise ConfigError(file, f"search.grid.{gain}", f"a gain of {section.law}: " + ", ".join(base),
                              Raw("an unknown name"))
        if not values or len(set(values)) != len(values):
            raise ConfigError(file, f"search.grid.{gain}", "a list of different values", list(values))
    points = [dict(zip(section.grid, p)) for p in itertools.product(*section.grid.values())]
    candidates = [{}] + [p for p in points if any(base[g] != v for g, v in p.items())]  # the base runs once
    for overrides in candidates:  # as the daemon checks controller.gain_sets
        entry_gain_set(base_set, section.law, overrides, file, "search.grid")
    labels = (base_entry.label, *(f"{base_entry.label}#{i}" for i in range(1, len(candidates))))
    return Search(section.law, section.gains, name, section.objective, section.grid, labels, tuple(candidates),
                  _plain_set(base_set), section.adaptation)


def _plain_set(gain_set: GainSet) -> dict[str, Any]:
    """A gain set as controller.gain_sets holds it in YAML: no ``adaptation`` where it has none of its own."""
    return {k: v for k, v in dataclasses.asdict(gain_set).items() if v is not None}
