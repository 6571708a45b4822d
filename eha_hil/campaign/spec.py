"""The campaign file: what is varied, how it is drawn, over which scenarios, against which limits.

Pure: a parsed TOML mapping goes in, a :class:`CampaignSpec` comes out, or a
:class:`~eha_hil.config.ConfigError` naming the dotted key (``parameters.plant.beta_scale.low``)
and the reason. Reading the gateway configuration the file points to is the caller's
(:func:`eha_hil.campaign.runs.resolve_base`); this module only resolves its path.

Every parameter a campaign may vary is a :class:`Knob`: the plant's own fields under
``plant.`` (their ranges are the ones :class:`~eha_hil.model.PlantConfig` declares), the gateway
configuration's keys under their dotted names (``gateway.gains``, ``timing.rate_hz``,
``timing.transport_delay_s``, ``limits.w_max``), and a few scales that only a campaign needs:
the true bulk modulus and friction over the nominal ones, the true transport delay apart from
the one the observer assumes, and the ESO's gains over its preset's.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eha_hil.config import ConfigError, Range, above, at_least, load_toml, setting_of
from eha_hil.control.factory import CONTROLLERS
from eha_hil.control.gains import PRESETS
from eha_hil.control.references import SCENARIOS
from eha_hil.model import FIDELITIES, PlantConfig

from .distributions import (
    DISTRIBUTIONS,
    Distribution,
    Knob,
    number,
    parse_distribution,
    string,
    word,
)

MODES = ("offline", "lockstep")

# The figures of a run (one column each), every one "lower is better": what [limits] may bound
# and what the summary's percentiles and worst runs are taken of.
METRICS = {
    "rms_error_m": "tracking error RMS (after 1 s on sine and hold) [m]",
    "max_error_m": "largest |tracking error| over the same window [m]",
    "command_hf_rms_rad_s": "command content above 20 Hz, RMS after 1 s [rad/s]",
    "max_abs_command_rad_s": "largest |command| [rad/s]",
    "position_pp_m": "hold: position peak to peak after 1 s [m]",
    "settling_time_max_s": "step: the slowest step's settling time (inf: one never settled) [s]",
    "overshoot_max_pct": "step: the largest overshoot [%]",
    "steady_state_error_max_m": "step: the largest steady-state error [m]",
    "ms_db": "peak of the sensitivity |S| on the sampled plant, linearised [dB]",
    "mt_db": "peak of the complementary sensitivity |T| [dB]",
    "spectral_radius": "the stability check's spectral radius (>= 1: refused)",
}


def _plant_knobs() -> dict[str, Knob]:
    out = {}
    for f in dataclasses.fields(PlantConfig):
        s = setting_of(f)
        if f.name == "fidelity" or s is None:
            continue
        out[f"plant.{f.name}"] = Knob(f"plant.{f.name}", s.help, s.range)
    return out


KNOBS: dict[str, Knob] = {
    **_plant_knobs(),
    "plant.beta_scale": Knob(
        "plant.beta_scale", "true bulk modulus over the nominal one (the controller keeps its "
                            "g0 from the nominal)", above(0)),
    "plant.friction_scale": Knob(
        "plant.friction_scale", "the nominal plant's friction (a0, a1, a2) scaled together",
        at_least(0)),
    "loop.delay_s": Knob(
        "loop.delay_s", "the true transport delay from sample to command acting [s] (default: "
                        "the nominal, timing.transport_delay_s)", at_least(0)),
    "timing.transport_delay_s": Knob(
        "timing.transport_delay_s", "the delay the observer assumes [s]", at_least(0)),
    "timing.rate_hz": Knob(
        "timing.rate_hz", "the loop rate [Hz]", Range(0, 10_000, lo_open=True)),
    "limits.w_max": Knob("limits.w_max", "command saturation [rad/s]", above(0, inf=True)),
    "limits.slew_max": Knob("limits.slew_max", "command slew-rate limit [rad/s^2]",
                            above(0, inf=True)),
    "gateway.controller": Knob("gateway.controller", "the position controller",
                               choices=CONTROLLERS),
    "gateway.gains": Knob("gateway.gains", "the gain preset", choices=("auto", *PRESETS)),
    "controller.wo_scale": Knob(
        "controller.wo_scale", "ESO observer bandwidth over the preset's (its cruise bandwidth "
                               "too)", above(0), offline_only=True),
    "controller.k_scale": Knob(
        "controller.k_scale", "ESO backstepping gains k1, k2, k3 (and the moving gain) over "
                              "the preset's", above(0), offline_only=True),
    "controller.g0_scale": Knob(
        "controller.g0_scale", "the input gain the ESO and the law assume over g0 (ADRC's b0; "
                               "1 in every preset)", above(0), offline_only=True),
}
ESO_ONLY = ("controller.wo_scale", "controller.k_scale", "controller.g0_scale")
# a scale and the fields it sets may not both be varied: which one would hold?
CONFLICTS = {"plant.beta_scale": ("plant.beta",),
             "plant.friction_scale": ("plant.a0", "plant.a1", "plant.a2")}


@dataclass(frozen=True)
class Parameter:
    name: str
    dist: Distribution

    @property
    def knob(self) -> Knob:
        return KNOBS[self.name]


@dataclass(frozen=True)
class CampaignSpec:
    path: Path | None              # the campaign file (None: built in code)
    config: Path | None            # the gateway configuration, resolved against the file
    plant: str | None              # the plant preset (None: realistic, or the config's [plant])
    controller: str | None         # None: the configuration's (eso)
    gains: str | None              # None: the configuration's (auto)
    mode: str
    scenarios: tuple[str, ...]
    duration_s: float
    samples: int                   # Monte-Carlo draws; each runs at every grid point
    seed: int
    parameters: tuple[Parameter, ...]
    limits: dict[str, dict[str, float]]   # scenario -> metric -> largest value that passes
    text: str = ""                 # the file as read (kept in the Parquet file's metadata)

    @property
    def grid(self) -> tuple[Parameter, ...]:
        return tuple(p for p in self.parameters if p.dist.kind == "grid")

    @property
    def drawn(self) -> tuple[Parameter, ...]:
        return tuple(p for p in self.parameters if p.dist.kind != "grid")

    @property
    def grid_points(self) -> int:
        return math.prod(len(p.dist.values) for p in self.grid)

    @property
    def sample_count(self) -> int:
        return self.samples * self.grid_points

    @property
    def run_count(self) -> int:
        return self.sample_count * len(self.scenarios)

    def with_overrides(self, samples: int | None = None, seed: int | None = None
                       ) -> CampaignSpec:
        changes = {k: v for k, v in (("samples", samples), ("seed", seed)) if v is not None}
        return dataclasses.replace(self, **changes)


TOP_KEYS = ("config", "plant", "controller", "gains", "mode", "scenarios", "duration_s",
            "samples", "seed", "parameters", "limits")


def parse_campaign(doc: Mapping[str, Any], base_dir: Path | None = None,
                   path: Path | None = None, text: str = "") -> CampaignSpec:
    """The campaign of a parsed TOML document; relative paths are relative to ``base_dir``."""
    for key in doc:
        if key not in TOP_KEYS:
            raise ConfigError(key, f"unknown key (known: {', '.join(TOP_KEYS)})")
    for key in ("scenarios", "samples", "seed"):
        if key not in doc:
            raise ConfigError(key, "missing (the campaign needs scenarios, samples and seed)")
    config = None
    if "config" in doc:
        raw = string("config", doc["config"])
        config = Path(raw) if base_dir is None else base_dir / raw
    plant = word("plant", doc["plant"], FIDELITIES) if "plant" in doc else None
    controller = (word("controller", doc["controller"], CONTROLLERS)
                  if "controller" in doc else None)
    gains = word("gains", doc["gains"], ("auto", *PRESETS)) if "gains" in doc else None
    mode = word("mode", doc.get("mode", "offline"), MODES)
    scenarios = _scenarios(doc["scenarios"])
    duration = number("duration_s", doc.get("duration_s", 10.0))
    if not (math.isfinite(duration) and duration > 0):
        raise ConfigError("duration_s", f"must be a finite number of seconds > 0, got {duration!r}")
    samples = _integer("samples", doc["samples"], 1)
    seed = _integer("seed", doc["seed"], 0)
    parameters = _parameters(doc.get("parameters", {}), mode, controller)
    limits = _limits(doc.get("limits", {}), scenarios)
    return CampaignSpec(path, config, plant, controller, gains, mode, scenarios, duration,
                        samples, seed, parameters, limits, text)


def load_campaign(path: str | Path) -> CampaignSpec:
    """The campaign file at ``path``: its syntax, then every key (ConfigError naming it)."""
    path = Path(path)
    doc = load_toml(path)
    return parse_campaign(doc, path.resolve().parent, path, path.read_text())


# -- pieces --------------------------------------------------------------------------------------
def _integer(field: str, value: Any, least: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(field, f"must be an integer, got {type(value).__name__} {value!r}")
    if value < least:
        raise ConfigError(field, f"must be an integer >= {least}, got {value}")
    return value


def _scenarios(value: Any) -> tuple[str, ...]:
    if not isinstance(value, list) or not value:
        raise ConfigError("scenarios", f"must be a non-empty list of {', '.join(SCENARIOS)}")
    for i, name in enumerate(value):
        word(f"scenarios[{i}]", name, SCENARIOS)
    if len(set(value)) != len(value):
        raise ConfigError("scenarios", f"names a scenario twice: {value}")
    return tuple(value)


def _leaves(table: Mapping[str, Any], prefix: str) -> list[tuple[str, Any]]:
    """``plant.beta_scale = {dist = ...}`` arrives as nested tables; a table with ``dist`` (or
    named as a parameter) is one; a quoted ``"plant.beta_scale"`` key gives the same name."""
    out = []
    for key, value in table.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and "dist" not in value and name not in KNOBS:
            out += _leaves(value, name + ".")
        else:
            out.append((name, value))
    return out


def _parameters(table: Any, mode: str, controller: str | None) -> tuple[Parameter, ...]:
    if not isinstance(table, Mapping):
        raise ConfigError("parameters", "must be a table of parameter = {dist = ...}")
    out = []
    for name, value in _leaves(table, ""):
        field = f"parameters.{name}"
        knob = KNOBS.get(name)
        if knob is None:
            raise ConfigError(field, f"unknown parameter (known: {', '.join(sorted(KNOBS))})")
        if not isinstance(value, Mapping):
            raise ConfigError(field, f"must be a table {{dist = \"...\", ...}} (one of "
                                     f"{', '.join(DISTRIBUTIONS)}), got {value!r}")
        if knob.offline_only and mode != "offline":
            raise ConfigError(field, f"varies the ESO's gains, which only the offline loop "
                                     f"can scale (mode = {mode!r} runs the gateway's presets "
                                     f"by name)")
        out.append(Parameter(name, parse_distribution(field, value, knob)))
    names = {p.name for p in out}
    for scale, fields in CONFLICTS.items():
        both = [f for f in fields if f in names]
        if scale in names and both:
            raise ConfigError(f"parameters.{scale}", f"and parameters.{both[0]} set the same "
                                                     f"field: vary one of them")
    controllers = {controller or "eso"}
    for p in out:
        if p.name == "gateway.controller":
            controllers = set(p.dist.values)
    for p in out:
        if p.name in ESO_ONLY and "pid" in controllers:
            raise ConfigError(f"parameters.{p.name}", "scales an ESO gain, and the campaign "
                                                      "runs the pid controller")
    return tuple(out)


def _limits(table: Any, scenarios: tuple[str, ...]) -> dict[str, dict[str, float]]:
    """``metric = x`` bounds the metric in every scenario, ``[limits.<scenario>]`` in one (the
    scenario's own wins)."""
    if not isinstance(table, Mapping):
        raise ConfigError("limits", "must be a table of metric = largest value")
    every: dict[str, float] = {}
    own: dict[str, dict[str, float]] = {}
    for key, value in table.items():
        if key in SCENARIOS:
            if key not in scenarios:
                raise ConfigError(f"limits.{key}", f"the campaign runs no {key} scenario "
                                                   f"(scenarios: {', '.join(scenarios)})")
            if not isinstance(value, Mapping):
                raise ConfigError(f"limits.{key}", "must be a table of metric = largest value")
            own[key] = {m: _limit(f"limits.{key}.{m}", m, v) for m, v in value.items()}
        else:
            every[key] = _limit(f"limits.{key}", key, value)
    return {s: {**every, **own.get(s, {})} for s in scenarios}


def _limit(field: str, metric: str, value: Any) -> float:
    if metric not in METRICS:
        raise ConfigError(field, f"unknown metric (known: {', '.join(METRICS)}, or a scenario "
                                 f"table: {', '.join(SCENARIOS)})")
    x = number(field, value)
    if math.isnan(x):
        raise ConfigError(field, "must be a number, got nan")
    return x
