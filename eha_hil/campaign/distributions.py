"""A parameter's distribution, and the check that every value it can draw is one the parameter
takes (pure: a TOML table in, a :class:`Distribution` or a ConfigError naming the key out)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from eha_hil.config import ConfigError, Range

DISTRIBUTIONS = ("uniform", "normal", "lognormal", "choice", "grid")


@dataclass(frozen=True)
class Knob:
    """One parameter a campaign can vary: a number within ``range``, or a word of ``choices``."""

    name: str
    help: str
    range: Range | None = None
    choices: tuple[str, ...] | None = None
    offline_only: bool = False     # lock-step runs the gateway's presets by name

    @property
    def numeric(self) -> bool:
        return self.choices is None


_KEYS = {
    "uniform": ({"low", "high"}, set()),
    "normal": ({"mean", "std"}, {"low", "high"}),
    "lognormal": ({"median", "sigma"}, {"low", "high"}),
    "choice": ({"values"}, {"weights"}),
    "grid": ({"values"}, set()),
}


@dataclass(frozen=True)
class Distribution:
    """How one parameter is drawn. ``grid`` is not drawn: its values form the cartesian product
    with the other grid parameters; the others are drawn anew for every Monte-Carlo draw."""

    kind: str
    low: float | None = None       # uniform bounds; normal, lognormal: clipped to them
    high: float | None = None
    mean: float | None = None
    std: float | None = None
    median: float | None = None    # lognormal: exp(mu) ...
    sigma: float | None = None     # ... and the standard deviation of the logarithm
    values: tuple[Any, ...] = ()
    weights: tuple[float, ...] | None = None

    def draw(self, rng) -> Any:
        """One value from ``rng`` (a numpy Generator); not for ``grid``."""
        if self.kind == "uniform":
            return float(rng.uniform(self.low, self.high))
        if self.kind == "normal":
            return self._clip(float(rng.normal(self.mean, self.std)))
        if self.kind == "lognormal":
            return self._clip(float(self.median * math.exp(rng.normal(0.0, self.sigma))))
        if self.kind == "choice":
            p = None
            if self.weights is not None:
                total = sum(self.weights)
                p = [w / total for w in self.weights]
            return self.values[int(rng.choice(len(self.values), p=p))]
        raise ValueError(f"a {self.kind} parameter is not drawn")

    def _clip(self, x: float) -> float:
        if self.low is not None and x < self.low:
            return self.low
        if self.high is not None and x > self.high:
            return self.high
        return x

    def support(self) -> tuple[float, float]:
        """The smallest and largest value a numeric draw can take (infinite: unbounded)."""
        if self.kind in ("choice", "grid"):
            return min(self.values), max(self.values)
        if self.kind == "uniform":
            return self.low, self.high
        lo = -math.inf if self.kind == "normal" else 0.0
        return (lo if self.low is None else self.low,
                math.inf if self.high is None else self.high)

    def as_dict(self) -> dict:
        out: dict[str, Any] = {"dist": self.kind}
        for name in ("low", "high", "mean", "std", "median", "sigma"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        if self.values:
            out["values"] = list(self.values)
        if self.weights is not None:
            out["weights"] = list(self.weights)
        return out


def parse_distribution(field: str, table: Mapping[str, Any], knob: Knob) -> Distribution:
    """``table`` (``{dist = "uniform", low = 0.5, high = 1.5}``) for parameter ``knob``;
    ``field`` is its dotted key, which every error names with the key at fault."""
    if "dist" not in table:
        raise ConfigError(f"{field}.dist", f"missing: which distribution ("
                                           f"{', '.join(DISTRIBUTIONS)})")
    kind = word(f"{field}.dist", table["dist"], DISTRIBUTIONS)
    required, optional = _KEYS[kind]
    for key in table:
        if key != "dist" and key not in required | optional:
            raise ConfigError(f"{field}.{key}", f"not a key of a {kind} distribution (its "
                                                f"keys: {', '.join(sorted(required | optional))})")
    for key in sorted(required):
        if key not in table:
            raise ConfigError(f"{field}.{key}", f"missing (a {kind} distribution needs "
                                                f"{', '.join(sorted(required))})")
    if kind in ("choice", "grid"):
        values = _values(f"{field}.values", table["values"], knob, distinct=kind == "grid")
        weights = None
        if "weights" in table:
            weights = _weights(f"{field}.weights", table["weights"], len(values))
        return Distribution(kind, values=values, weights=weights)
    if not knob.numeric:
        raise ConfigError(f"{field}.dist", f"{knob.name} is one of {', '.join(knob.choices)}: "
                                           f"draw it with choice or grid")
    nums = {k: finite(f"{field}.{k}", table[k]) for k in required | optional if k in table}
    dist = Distribution(kind, **nums)
    if kind == "uniform" and not dist.low < dist.high:
        raise ConfigError(f"{field}.high", f"must be above low ({dist.low:g}), got "
                                           f"{dist.high:g} (one value: choice)")
    for key in ("std", "sigma", "median"):
        if key in nums and not nums[key] > 0:
            raise ConfigError(f"{field}.{key}", f"must be > 0, got {nums[key]:g}")
    if dist.low is not None and dist.high is not None and not dist.low < dist.high:
        raise ConfigError(f"{field}.high", f"must be above low ({dist.low:g}), got "
                                           f"{dist.high:g}")
    _within(field, dist, knob)
    return dist


def _values(field: str, raw: Any, knob: Knob, distinct: bool) -> tuple[Any, ...]:
    if not isinstance(raw, list) or not raw:
        raise ConfigError(field, "must be a non-empty list")
    out = []
    for i, v in enumerate(raw):
        if knob.numeric:
            x = number(f"{field}[{i}]", v)
            _in_range(f"{field}[{i}]", x, knob)
            out.append(x)
        else:
            out.append(word(f"{field}[{i}]", v, knob.choices))
    if distinct and len(set(out)) != len(out):
        raise ConfigError(field, f"has a value twice: {raw}")
    return tuple(out)


def _weights(field: str, raw: Any, n: int) -> tuple[float, ...]:
    if not isinstance(raw, list) or len(raw) != n:
        raise ConfigError(field, f"must be a list of {n} numbers, one per value")
    out = tuple(finite(f"{field}[{i}]", w) for i, w in enumerate(raw))
    if any(w < 0 for w in out) or not sum(out) > 0:
        raise ConfigError(field, f"must be numbers >= 0, not all 0, got {raw}")
    return out


def _in_range(field: str, x: float, knob: Knob) -> None:
    if math.isnan(x):
        raise ConfigError(field, "must be a number, got nan")
    r = knob.range
    if r is None:
        return
    low_ok = x > r.lo or (x == r.lo and not r.lo_open)
    high_ok = x < r.hi or (x == r.hi and not r.hi_open)
    if not (low_ok and high_ok):
        raise ConfigError(field, f"{x:g} is outside what {knob.name} takes ({r})")


def _within(field: str, dist: Distribution, knob: Knob) -> None:
    """Every value the distribution can draw is one the parameter takes."""
    r = knob.range
    if r is None:
        return
    lo, hi = dist.support()
    if lo == -math.inf and r.lo > -math.inf:
        raise ConfigError(f"{field}.low", f"a {dist.kind} draw can be any number and "
                                          f"{knob.name} takes {r}: clip it with low")
    if hi == math.inf and r.hi < math.inf:
        raise ConfigError(f"{field}.high", f"a {dist.kind} draw is unbounded above and "
                                           f"{knob.name} takes {r}: clip it with high")
    # an unclipped lognormal draw is > 0, never 0 itself
    open_low = dist.kind == "lognormal" and dist.low is None
    if open_low and r.lo > 0:
        raise ConfigError(f"{field}.low", f"a lognormal draw can come near 0 and {knob.name} "
                                          f"takes {r}: clip it with low")
    for end, x in (("low", lo), ("high", hi)):
        if math.isfinite(x) and not (end == "low" and open_low):
            try:
                _in_range(f"{field}.{end}", x, knob)
            except ConfigError:
                where = "" if dist.kind == "uniform" else " (the draws' bound)"
                raise ConfigError(f"{field}.{end}", f"{x:g}{where} is outside what "
                                                    f"{knob.name} takes ({r})") from None


# -- values of a file ----------------------------------------------------------------------------
def string(field: str, value: Any) -> str:
    if not isinstance(value, str):
        raise ConfigError(field, f"must be a string, got {type(value).__name__} {value!r}")
    return value


def word(field: str, value: Any, choices: tuple[str, ...]) -> str:
    if string(field, value) not in choices:
        raise ConfigError(field, f"must be one of {', '.join(choices)}; got {value!r}")
    return value


def number(field: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(field, f"must be a number, got {type(value).__name__} {value!r}")
    return float(value)


def finite(field: str, value: Any) -> float:
    x = number(field, value)
    if not math.isfinite(x):
        raise ConfigError(field, f"must be a finite number, got {x!r}")
    return x
