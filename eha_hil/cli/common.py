"""Options shared by the subcommands that run a closed loop, and what they build."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import threading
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
    p.add_argument("--slew-max", type=float, default=1e5, metavar="RAD_S2",
                   help="command slew-rate limit (inf: none)")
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
        return CommandLimits(w_max=args.w_max, slew_max=args.slew_max)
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


def install_stop_signals(stop: threading.Event) -> None:
    """SIGTERM and SIGINT end the run through the loop's own shutdown (disabled zero-speed
    commands, logs flushed and closed), never by unwinding from inside a cycle."""
    def handler(signum, frame):
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, handler)


def add_bus_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--interface", default=None,
                   help="python-can interface: socketcan, virtual, remote, pcan, ... "
                        "(default: the config file's, else virtual)")
    p.add_argument("--channel", default=None,
                   help="can0, vcan0, ws://127.0.0.1:PORT/ for remote, ...")
    p.add_argument("--bitrate", type=int, default=None)


def print_run_summary(s: dict) -> None:
    out = sys.stdout
    out.write(f"{s['mode']} run: {s['controller']} / {s['scenario']} / {s['rate_hz']:g} Hz / "
              f"gains {s['gains']}, final state {s['final_state']}\n")
    out.write(f"  stability check: {'stable' if s['stable'] else 'UNSTABLE'}, spectral radius "
              f"{s['spectral_radius']:.6f}\n")
    out.write(f"  rms error {format_um(s['rms_error_m'])}, max error {format_um(s['max_error_m'])}"
              f" (encoder samples against the reference)\n")
    out.write(f"  cycles {s['cycles']}, missed {s['missed_cycles']}, rejected frames "
              f"{s['frames']['gateway_rx']['rejected_total']}\n")
    tm = s["timing"]
    if tm["compute_p50_s"] is not None:
        out.write(f"  compute p50 {tm['compute_p50_s'] * 1e6:.0f} us, p99 "
                  f"{tm['compute_p99_s'] * 1e6:.0f} us; lateness p99 "
                  f"{tm['lateness_p99_s'] * 1e6:.0f} us, max {tm['lateness_max_s'] * 1e6:.0f} us\n")
    for ev in s["fault_events"]:
        out.write(f"  FAULT {ev['code']} at t = {ev['t']:.4f} s: {ev['detail']}\n")
    for inj in s.get("injections", []):
        found = ("nothing detected" if inj["detected_code"] is None else
                 f"{inj['detected_code']} after {inj['detected_after_s'] * 1e3:.1f} ms")
        travel = "n/a" if inj["true_travel_m"] is None else f"{inj['true_travel_m'] * 1e3:.3f} mm"
        out.write(f"  injected {inj['spec']} at {inj['t']:g} s: {found}, true travel {travel}\n")
    for st in s.get("steps", []):
        settle = "never" if st["settling_time_s"] is None else f"{st['settling_time_s']:.3f} s"
        out.write(f"  step at {st['t_start']:g} s: overshoot {st['overshoot_pct']:.1f} %, "
                  f"settling {settle}, steady-state error "
                  f"{format_um(st['steady_state_error_m'])}\n")
    if "log" in s:
        out.write(f"  log: {s['log']['frames']} frames in {s['log']['path']}\n")
