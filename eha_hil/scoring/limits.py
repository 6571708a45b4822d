"""The scorecard's limits: what a rig needs, as bounds on the cases' metrics.

A limits table has one table per case, the metric names as keys and the bound as value, and
sub-tables that narrow where a bound applies, each more specific than the one above it:

    [steps]                          every corner, every row
    overshoot_pct = 10.0
    [steps."size_m=0.0001"]          rows whose size_m is 0.0001 (any corner)
    overshoot_pct = 15.0
    [steps.nominal]                  the nominal corner
    overshoot_pct = 5.0
    [steps.nominal."size_m=0.0001"]  both
    overshoot_pct = 10.0

The most specific bound that matches a row is the one it is held to. A metric is a ceiling,
except those in ``FLOORS`` (a bandwidth: at least). A row that diverged (or, in lock-step,
whose run the gateway faulted: its ``fault`` names the code) fails every limit of its case;
a metric a row has no value for (a step that never settled) fails its limit, except a
bandwidth beyond the measured band (``bandwidth_above_band``), which meets any floor.

``DEFAULT_LIMITS`` are what the project ships its default presets against. A ``--limits FILE``
replaces the defaults of each case it has a table for, sub-tables and all (a bound written for
every corner is not then shadowed by a default's corner table); the cases it leaves out keep
theirs.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from typing import Any

from eha_hil.config import ConfigError, load_toml

from .corners import CORNER_NAMES

METRICS = {
    "frf": ("peak_db", "bandwidth_hz"),
    "steps": ("overshoot_pct", "settling_time_s", "steady_state_error_m"),
    "load_steps": ("peak_m", "recovery_s"),
    "hold": ("position_pp_m", "command_hf_rms_rad_s"),
    "sine": ("rms_error_m", "max_error_m", "command_hf_rms_rad_s"),
    "margins": ("ms_db", "mt_db"),
}
FLOORS = frozenset({"bandwidth_hz"})
ROW_KEYS = {"frf": ("amplitude_m",), "steps": ("size_m", "direction"),
            "load_steps": ("newtons", "during"), "hold": ("noise_m",), "sine": (),
            "margins": ()}

DEFAULT_LIMITS: dict[str, Any] = {
    "frf": {"peak_db": 3.0,
            "nominal": {"peak_db": 1.5, "amplitude_m=0.001": {"bandwidth_hz": 15.0}}},
    "steps": {"overshoot_pct": 10.0, "settling_time_s": 0.3, "steady_state_error_m": 2e-6,
              "size_m=0.0001": {"overshoot_pct": 15.0},
              "nominal": {"overshoot_pct": 5.0, "settling_time_s": 0.2,
                          "size_m=0.0001": {"overshoot_pct": 10.0}}},
    "load_steps": {"recovery_s": 0.1},
    "hold": {"position_pp_m": 2.5e-6, "command_hf_rms_rad_s": 1.0},
    "sine": {"rms_error_m": 40e-6,
             "nominal": {"rms_error_m": 4e-6, "max_error_m": 25e-6,
                         "command_hf_rms_rad_s": 0.7}},
    "margins": {"ms_db": 8.0, "mt_db": 3.0, "nominal": {"ms_db": 6.0, "mt_db": 1.5}},
}


def _is_selector(key: str) -> bool:
    return "=" in key


def validate(limits: dict, source: str = "limits") -> None:
    """Refuse a table with a key that names no case, metric, corner or row field."""
    for case, table in limits.items():
        if case not in METRICS:
            raise ConfigError(f"{source}: {case}", f"no such case; known: {', '.join(METRICS)}")
        if not isinstance(table, dict):
            raise ConfigError(f"{source}: {case}", "must be a table of metric = bound")
        _validate_table(case, table, f"{source}: {case}", corner_allowed=True)


def _validate_table(case: str, table: dict, where: str, corner_allowed: bool) -> None:
    for key, value in table.items():
        if isinstance(value, dict):
            if _is_selector(key):
                field, _, text = key.partition("=")
                if field not in ROW_KEYS[case]:
                    raise ConfigError(f"{where}.{key}", f"rows of {case} have no field "
                                      f"{field!r}; fields: {', '.join(ROW_KEYS[case]) or 'none'}")
                _selector_value(text, f"{where}.{key}")
                _validate_table(case, value, f"{where}.{key}", corner_allowed=False)
            elif corner_allowed and key in CORNER_NAMES:
                _validate_table(case, value, f"{where}.{key}", corner_allowed=False)
            else:
                raise ConfigError(f"{where}.{key}", "a sub-table names a corner ("
                                  f"{', '.join(CORNER_NAMES)}) or a row, as \"field=value\"")
        elif key not in METRICS[case]:
            raise ConfigError(f"{where}.{key}", f"no such metric; {case} has "
                              f"{', '.join(METRICS[case])}")
        elif isinstance(value, bool) or not isinstance(value, (int, float)) or \
                not math.isfinite(value):
            raise ConfigError(f"{where}.{key}", f"a bound is a finite number, got {value!r}")


def _selector_value(text: str, where: str) -> float | str:
    try:
        return float(text)
    except ValueError:
        if not text:
            raise ConfigError(where, "a row selector is field=value") from None
        return text


def load_limits(path: str | Mapping[str, Any] | None) -> dict:
    """The default limits, each case's replaced by the TOML file's table at ``path`` where it
    has one (None: the defaults; a mapping: that file's content, the public API's dict)."""
    limits = copy.deepcopy(DEFAULT_LIMITS)
    if path is not None:
        if isinstance(path, Mapping):
            data, source = copy.deepcopy(dict(path)), "limits"
        else:
            data, source = load_toml(path), str(path)
        validate(data, source)
        limits.update(data)
    return limits


def _matches(row: dict, selector: str) -> bool:
    field, _, text = selector.partition("=")
    value = row.get(field)
    want = _selector_value(text, selector)
    if isinstance(want, float):
        return isinstance(value, (int, float)) and math.isclose(value, want, rel_tol=1e-9)
    return value == want


def bounds_for(limits: dict, case: str, row: dict) -> dict[str, float]:
    """The bound each metric of ``row`` is held to (the most specific that matches)."""
    table = limits.get(case, {})
    out: dict[str, float] = {}

    def take(t: dict) -> None:
        out.update({k: float(v) for k, v in t.items() if not isinstance(v, dict)})

    def selectors(t: dict) -> None:
        for key, value in t.items():
            if isinstance(value, dict) and _is_selector(key) and _matches(row, key):
                take(value)

    take(table)
    selectors(table)
    corner_table = table.get(row.get("corner"))
    if isinstance(corner_table, dict):
        take(corner_table)
        selectors(corner_table)
    return out


def check_row(limits: dict, case: str, row: dict) -> list[dict]:
    """The failures of one row: one per metric outside its bound."""
    return [{k: v for k, v in c.items() if k != "ok"} for c in row_checks(limits, case, row)
            if not c["ok"]]


def row_checks(limits: dict, case: str, row: dict) -> list[dict]:
    """Every bound one row is held to, met or not: case, metric, value, limit, kind, row, ok."""
    checks = []
    for metric, bound in bounds_for(limits, case, row).items():
        value = row.get(metric)
        if row.get("diverged"):
            ok = False
        elif metric in FLOORS:
            ok = (value is None and row.get("bandwidth_above_band", False)) or (
                value is not None and value >= bound)
        else:
            ok = value is not None and value <= bound
        checks.append({"case": case, "metric": metric, "value": value, "limit": bound,
                       "kind": "min" if metric in FLOORS else "max",
                       "row": describe(case, row), "ok": bool(ok)})
    return checks


def describe(case: str, row: dict) -> dict:
    """The keys that name a row (controller, corner and its own), without its figures."""
    keys = ("controller", "corner", *ROW_KEYS[case])
    return {k: row[k] for k in keys if k in row}
