"""A campaign's factors: the uncertain quantities a spec draws, each by a distribution of a uniform u in [0, 1).

Drawing by the inverse transform keeps a design a design: the unit cube a Latin hypercube or a Sobol sequence
fills becomes the factors' values, whatever their distributions.  A grid (``sampling: grid``) takes each
factor's levels instead: a choice's or a grid's values, or ``levels: N`` of a distribution (:meth:`Factor.grid`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hil.errors import ConfigError, Raw

__all__ = ["DISTRIBUTIONS", "Factor", "parse_factor"]

#: how a factor may be drawn (the spec's ``{distribution: [values]}``); ``grid``: a grid design's levels, given
DISTRIBUTIONS = ("uniform", "relative", "log_uniform", "normal", "choice", "grid")
#: distributions whose values are the levels themselves
LISTED = ("choice", "grid")
#: factors drawn among given whole numbers only
WHOLE_FACTORS = ("delay_periods",)


@dataclass(frozen=True)
class Factor:
    """One uncertain quantity: where it goes (a key of :func:`hil.tools.campaign.run.factor_bases`) and its law."""

    name: str
    distribution: str
    values: tuple[float, ...]
    base: float  # the base config's value (what ``relative`` is relative to)
    labels: tuple[str, ...] = ()  # a choice among names (the trajectory): the names its values 0, 1, ... index
    levels: int | None = None  # sampling: grid: how many levels of the distribution (None: the values listed)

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

    def grid(self) -> np.ndarray:
        """The factor's levels in a grid design: the values listed, or ``levels`` of the distribution: for a range
        both ends and the points evenly between (one level: the middle), for a normal the quantiles at the middles
        of ``levels`` equally likely parts ((k + 0.5) / levels: no infinite tail)."""
        if self.levels is None:
            return np.asarray(self.values)
        n = self.levels
        if self.distribution == "normal":
            return self.draw((np.arange(n) + 0.5) / n)
        return self.draw(np.linspace(0.0, 1.0, n) if n > 1 else np.array([0.5]))


def parse_factor(name: str, spec: Any, bases: dict[str, float], named: dict[str, tuple[str, ...]],
                 sampling: str, file: str) -> Factor:
    """The factor ``name: spec`` of a spec file; ``bases`` holds every numeric factor and its base value, ``named``
    every factor drawn among names and the names it may take."""
    key = f"factors.{name}"
    if name in named:
        return _named(name, spec, named[name], file)
    if name not in bases:
        raise ConfigError(file, key, "a factor: one of " + ", ".join([*bases, *named]), Raw("an unknown name"))
    levels = _levels(spec, sampling, file, key)
    if isinstance(spec, dict):
        spec = {k: v for k, v in spec.items() if k != "levels"}
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in DISTRIBUTIONS:
        raise ConfigError(file, key, "one distribution: {uniform | relative | log_uniform: [low, high]}, "
                                     "{normal: [mean, sd]}, {choice: [values]} or {grid: [values]}", spec)
    (distribution, values), = spec.items()
    if not isinstance(values, list) or not values or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values):
        raise ConfigError(file, f"{key}.{distribution}", "a list of finite numbers", values)
    if distribution == "grid" and sampling != "grid":
        raise ConfigError(file, f"{key}.grid", "sampling: grid for a grid of values (else {choice: [values]})", values)
    if distribution in LISTED and levels is not None:
        raise ConfigError(file, f"{key}.levels", f"no levels beside a {distribution} (its values are the levels)",
                          levels)
    if sampling == "grid" and distribution not in LISTED and levels is None:
        raise ConfigError(file, key, f"levels: N beside the {distribution} (sampling: grid), or {{grid: [values]}}",
                          spec)
    if distribution not in LISTED and (len(values) != 2 or not values[0] < values[1] and distribution != "normal"):
        raise ConfigError(file, f"{key}.{distribution}", "[low, high] with low < high" if distribution != "normal"
                          else "[mean, sd]", values)
    if distribution == "normal" and not values[1] > 0:
        raise ConfigError(file, f"{key}.normal", "[mean, sd] with sd > 0", values)
    if distribution == "log_uniform" and not values[0] > 0:
        raise ConfigError(file, f"{key}.log_uniform", "[low, high] with 0 < low", values)
    if name in WHOLE_FACTORS and (distribution not in LISTED or not all(float(v).is_integer() and v >= 0
                                                                         for v in values)):
        raise ConfigError(file, key, "{choice | grid: [whole numbers of periods >= 0]}", spec)
    return Factor(name, distribution, tuple(float(v) for v in values), bases[name], levels=levels)


def _levels(spec: Any, sampling: str, file: str, key: str) -> int | None:
    """A factor's ``levels`` (sampling: grid only), or None."""
    if not isinstance(spec, dict) or "levels" not in spec:
        return None
    levels = spec["levels"]
    if sampling != "grid":
        raise ConfigError(file, f"{key}.levels", "levels only with sampling: grid", levels)
    if isinstance(levels, bool) or not isinstance(levels, int) or levels < 1:
        raise ConfigError(file, f"{key}.levels", "a whole number of levels >= 1", levels)
    return levels


def _named(name: str, spec: Any, names: tuple[str, ...], file: str) -> Factor:
    """A factor drawn among names: its values are the names' places in its list."""
    key = f"factors.{name}"
    if not isinstance(spec, dict) or list(spec) != ["choice"]:
        raise ConfigError(file, key, f"{{choice: [names]}} among {', '.join(names)}", spec)
    chosen = spec["choice"]
    if not isinstance(chosen, list) or not chosen or not all(n in names for n in chosen) or \
            len(set(chosen)) != len(chosen):
        raise ConfigError(file, f"{key}.choice", f"a list of different names among {', '.join(names)}", chosen)
    return Factor(name, "choice", tuple(float(i) for i in range(len(chosen))), 0.0, tuple(chosen))
