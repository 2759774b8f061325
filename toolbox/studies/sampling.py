"""Distributions of a campaign's uncertain inputs, and the seeded draws from them.

A distribution maps a uniform number ``u`` in ``(0, 1)`` to a value (``ppf``, the
inverse CDF), so that one matrix of uniforms -- from plain random numbers or from a
low-discrepancy sequence (``scipy.stats.qmc`` Sobol / Halton, scrambled and seeded) --
gives every draw.  Each distribution also states its *support* (the closed interval
its values can reach, possibly infinite), which the campaign checks against the
scenario validator: a bound that lets a parameter become non-physical with positive
probability (a normal mass without a lower bound) is bad input.

``fixed``      ``value``
``uniform``    ``low``, ``high``  (``low < high``)
``normal``     ``mean``, ``std`` (> 0), optional ``low`` / ``high``: truncated to them
``lognormal``  ``median`` (> 0) and ``sigma`` (> 0) of the log; optional ``low`` / ``high``
``choice``     ``values`` (a non-empty list of numbers), optional ``weights`` (>= 0, sum > 0)

:func:`parse_distribution` validates a TOML table (every problem named, nothing
raised); :func:`uniforms` draws the ``(n, d)`` uniforms of a method and seed.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from scipy import special

from toolbox.core import checks
from toolbox.core import portable as pm

__all__ = ["DISTRIBUTIONS", "METHODS", "Distribution", "Fixed", "Uniform", "Normal", "LogNormal", "Choice",
           "parse_distribution", "uniforms"]

METHODS = ("random", "sobol", "halton")

# uniforms are kept inside (0, 1): the inverse CDF of an unbounded distribution is finite
_EPS = 2.0 ** -53


def _clip(u: np.ndarray) -> np.ndarray:
    return np.clip(u, _EPS, 1.0 - _EPS)


@dataclass(frozen=True)
class Distribution:
    """Base: ``ppf(u)`` values of uniforms ``u``; ``support()`` the closed interval reached."""

    def ppf(self, u: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def support(self) -> tuple[float, float]:  # pragma: no cover - abstract
        raise NotImplementedError

    def probes(self) -> list[float]:
        """Values to show the scenario validator: the ends of the support (an infinite end as
        +-1e300: any bound the validator has is crossed with positive probability)."""
        lo, hi = self.support()
        return [max(lo, -1e300), min(hi, 1e300)]


@dataclass(frozen=True)
class Fixed(Distribution):
    value: float

    def ppf(self, u):
        return np.full(np.shape(u), self.value)

    def support(self):
        return (self.value, self.value)


@dataclass(frozen=True)
class Uniform(Distribution):
    low: float
    high: float

    def ppf(self, u):
        return self.low + (self.high - self.low) * np.asarray(u)

    def support(self):
        return (self.low, self.high)


def _phi(x: float) -> float:
    return float(special.ndtr(x))


@dataclass(frozen=True)
class Normal(Distribution):
    mean: float
    std: float
    low: float = -math.inf
    high: float = math.inf

    def ppf(self, u):
        a = _phi((self.low - self.mean) / self.std)
        b = _phi((self.high - self.mean) / self.std)
        x = self.mean + self.std * special.ndtri(_clip(a + (b - a) * np.asarray(u)))
        return np.clip(x, self.low, self.high)

    def support(self):
        return (self.low, self.high)


@dataclass(frozen=True)
class LogNormal(Distribution):
    median: float
    sigma: float
    low: float = 0.0
    high: float = math.inf

    def ppf(self, u):
        mu = math.log(self.median)
        a = _phi((math.log(self.low) - mu) / self.sigma) if self.low > 0 else 0.0
        b = _phi((math.log(self.high) - mu) / self.sigma) if math.isfinite(self.high) else 1.0
        x = pm.exp(mu + self.sigma * special.ndtri(_clip(a + (b - a) * np.asarray(u))))
        return np.clip(x, self.low, self.high)

    def support(self):
        return (self.low, self.high)

    def probes(self):
        # the support is open at 0: the smallest value reached is positive
        return [self.low if self.low > 0 else 5e-324, min(self.high, 1e300)]


@dataclass(frozen=True)
class Choice(Distribution):
    values: tuple[float, ...]
    weights: tuple[float, ...] | None = None

    def ppf(self, u):
        w = np.ones(len(self.values)) if self.weights is None else np.asarray(self.weights, dtype=float)
        edges = np.cumsum(w) / w.sum()
        idx = np.minimum(np.searchsorted(edges, np.asarray(u), side="right"), len(self.values) - 1)
        return np.asarray(self.values, dtype=float)[idx]

    def support(self):
        return (min(self.values), max(self.values))

    def probes(self):
        w = self.weights or (1.0,) * len(self.values)
        return [v for v, wi in zip(self.values, w) if wi > 0]


DISTRIBUTIONS = ("fixed", "uniform", "normal", "lognormal", "choice")

_KEYS = {
    "fixed": ({"value"}, set()),
    "uniform": ({"low", "high"}, set()),
    "normal": ({"mean", "std"}, {"low", "high"}),
    "lognormal": ({"median", "sigma"}, {"low", "high"}),
    "choice": ({"values"}, {"weights"}),
}


def parse_distribution(where: str, table: Any, problems: list[str], *, extra: tuple[str, ...] = ()
                       ) -> Distribution | None:
    """The distribution of the TOML table ``table`` (``dist = ...`` and its parameters), or
    None with every problem appended to ``problems`` (each starting with ``where``).
    ``extra``: other keys the caller reads from the same table (not reported as unknown)."""
    if not isinstance(table, Mapping):
        problems.append(f"{where}: must be a table (dist = ..., and its parameters), got {checks.show(table)}")
        return None
    kind = table.get("dist")
    if kind not in DISTRIBUTIONS:
        problems.append(f"{where}: unknown distribution dist = {checks.show(kind)} "
                        f"(valid: {', '.join(DISTRIBUTIONS)})")
        return None
    required, optional = _KEYS[kind]
    n0 = len(problems)
    for k in sorted(set(table) - required - optional - {"dist", *extra}):
        problems.append(f"{where}: unknown key {k!r} for dist = {kind!r} "
                        f"(valid: {', '.join(sorted(required | optional))})")
    for k in sorted(required - set(table)):
        problems.append(f"{where}: dist = {kind!r} needs {k!r}")
    if len(problems) > n0:
        return None

    def num(k, **kw):
        return checks.finite_number(f"{where}.{k}", table[k], problems, **kw)

    if kind == "fixed":
        v = num("value")
        return None if v is None else Fixed(v)
    if kind == "uniform":
        lo, hi = num("low"), num("high")
        if lo is not None and hi is not None and not lo < hi:
            problems.append(f"{where}: low = {lo!r} must be < high = {hi!r}")
        return None if len(problems) > n0 else Uniform(lo, hi)
    if kind == "choice":
        vals = table["values"]
        if not isinstance(vals, list) or not vals:
            problems.append(f"{where}.values must be a non-empty list of numbers, got {checks.show(vals)}")
            return None
        values = checks.finite_vector(f"{where}.values", vals, problems)
        weights = None
        if "weights" in table:
            weights = checks.finite_vector(f"{where}.weights", table["weights"], problems, length=len(vals))
            if weights is not None and (min(weights) < 0 or sum(weights) <= 0):
                problems.append(f"{where}.weights must be >= 0 with a positive sum, got {list(weights)}")
        return None if len(problems) > n0 else Choice(tuple(values), None if weights is None else tuple(weights))
    # normal / lognormal
    lo = num("low") if "low" in table else None
    hi = num("high") if "high" in table else None
    if kind == "normal":
        mean, std = num("mean"), num("std", minimum=0.0, strict=True)
        if len(problems) > n0:
            return None
        lo = -math.inf if lo is None else lo
        hi = math.inf if hi is None else hi
        if not lo < hi:
            problems.append(f"{where}: low = {lo!r} must be < high = {hi!r}")
            return None
        if _phi((hi - mean) / std) - _phi((lo - mean) / std) <= 0:
            problems.append(f"{where}: [low, high] = [{lo!r}, {hi!r}] has no probability under "
                            f"normal(mean={mean!r}, std={std!r})")
            return None
        return Normal(mean, std, lo, hi)
    median = num("median", minimum=0.0, strict=True)
    sigma = num("sigma", minimum=0.0, strict=True)
    if lo is not None and lo < 0:
        problems.append(f"{where}.low = {lo!r}: a lognormal value is > 0 (give low >= 0)")
    if len(problems) > n0:
        return None
    lo = 0.0 if lo is None else lo
    hi = math.inf if hi is None else hi
    if not lo < hi:
        problems.append(f"{where}: low = {lo!r} must be < high = {hi!r}")
        return None
    return LogNormal(median, sigma, lo, hi)


def uniforms(method: str, n: int, d: int, seed: int) -> np.ndarray:
    """``(n, d)`` numbers in ``[0, 1)``: ``'random'`` (NumPy's PCG64 seeded with ``seed``),
    ``'sobol'`` / ``'halton'`` (``scipy.stats.qmc``, scrambled with ``seed``).  The same
    arguments give the same numbers (bit for bit)."""
    if d == 0:
        return np.zeros((n, 0))
    if method == "random":
        return np.random.default_rng(seed).random((n, d))
    from scipy.stats import qmc  # noqa: PLC0415

    engine = qmc.Sobol(d, scramble=True, seed=seed) if method == "sobol" else qmc.Halton(d, scramble=True, seed=seed)
    with warnings.catch_warnings():  # Sobol's balance warning for n not a power of 2
        warnings.simplefilter("ignore", UserWarning)
        return engine.random(n)
