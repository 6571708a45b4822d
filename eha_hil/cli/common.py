"""Options shared by the subcommands that run a closed loop, and what they build."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from typing import Any

from eha_hil.config import ConfigError, load_toml
from eha_hil.control.factory import CONTROLLERS
from eha_hil.control.gains import PRESETS
from eha_hil.control.limits import CommandLimits
from eha_hil.control.references import SCENARIOS
from sim_target.plant import FIDELITIES, PlantConfig


def add_loop_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", choices=CONTROLLERS, default="eso",
                   help="eso: the paper's ESO + backstepping; pid: the eq. 37 baseline")
    p.add_argument("--scenario", choices=SCENARIOS, default="sine",
                   help="sine: 15 mm at 0.25 Hz; step: +-10 mm steps at 1, 4, 7 s")
    p.add_argument("--rate", type=float, default=1000.0, metavar="HZ", help="loop rate")
    p.add_argument("--plant", choices=FIDELITIES, default="realistic",
                   help="fidelity of the simulated EHA (plant-spec.md)")
    p.add_argument("--plant-config", metavar="FILE.toml",
                   help="TOML file with a [plant] table overriding the fidelity's defaults")
    p.add_argument("--duration", type=float, default=10.0, metavar="S")
    p.add_argument("--gains", default="auto", metavar="PRESET",
                   help=f"gain preset: auto (designed for --rate), {', '.join(PRESETS)}")
    p.add_argument("--jerk-limited", action="store_true",
                   help="steps as time-optimal jerk-limited moves instead of jumps")
    p.add_argument("--w-max", type=float, default=300.0, metavar="RAD_S",
                   help="command saturation (inf: none)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", metavar="FILE.png", help="write a figure of the run")


def plant_config(args: argparse.Namespace, **overrides: Any) -> PlantConfig:
    """The fidelity's defaults, then the TOML file, then the command-line overrides."""
    if args.plant_config:
        table = load_toml(args.plant_config).get("plant", {})
        table = {"fidelity": args.plant, **table}
        base = PlantConfig.from_mapping(table)
    else:
        base = PlantConfig.preset(args.plant)
    try:
        return dataclasses.replace(base, **overrides)
    except ConfigError as err:
        raise ConfigError(f"plant.{err.field}", err.reason) from None


def command_limits(args: argparse.Namespace) -> CommandLimits:
    try:
        return CommandLimits(w_max=args.w_max)
    except ConfigError as err:
        raise ConfigError("--w-max", err.reason) from None


def print_json(obj: dict) -> None:
    json.dump(_jsonable(obj), sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if hasattr(x, "item") and callable(x.item):
        return _jsonable(x.item())
    return x


def format_um(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x * 1e6:.2f} um"
