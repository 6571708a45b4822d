"""Options shared by the subcommands, their validation, and what they build.

Every option that takes a number or names a thing checks its value as the command line is
parsed, with one of the validators below as its ``type=``: a bad value exits 2 with
``argument --rate: ...`` naming the option and the reason, before any work and without a
traceback. Each validator carries ``bad_examples``, values it must refuse, which
tests/test_cli_validation.py feeds to every option of every subcommand that uses it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

from eha_hil.config import ConfigError, load_toml
from eha_hil.control.factory import CONTROLLERS
from eha_hil.control.gains import PRESETS
from eha_hil.control.limits import CommandLimits
from eha_hil.control.references import SCENARIOS
from eha_hil.records.eventlog import LOG_LEVELS
from eha_hil.timing.cpu_latency import CpuLatencyGrant
from sim_target.plant import FIDELITIES, PlantConfig

# What a CAN loop carries (TimingConfig refuses more), and what the offline loop integrates.
CAN_RATE_MAX_HZ = 10_000.0
OFFLINE_RATE_MAX_HZ = 1_000_000.0


# -- validators (argparse ``type=``) ---------------------------------------------------------
def validator(*bad_examples: str) -> Callable[[Callable[[str], Any]], Callable[[str], Any]]:
    """Mark a ``type=`` function with values it must refuse (for the table-driven test)."""
    def mark(fn: Callable[[str], Any]) -> Callable[[str], Any]:
        fn.bad_examples = bad_examples
        return fn
    return mark


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def _integer(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


@validator("xyz", "nan", "inf", "0", "-1")
def positive_float(text: str) -> float:
    x = _number(text)
    if not (math.isfinite(x) and x > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return x


@validator("xyz", "nan", "inf", "-1")
def non_negative_float(text: str) -> float:
    x = _number(text)
    if not (math.isfinite(x) and x >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return x


@validator("xyz", "nan", "inf", "-inf")
def finite_float(text: str) -> float:
    x = _number(text)
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return x


@validator("xyz", "nan", "0", "-1")
def limit_float(text: str) -> float:
    """A limit: a number > 0, or inf for none."""
    x = _number(text)
    if not x > 0:
        raise argparse.ArgumentTypeError(f"must be a number > 0 (inf: no limit), got {text!r}")
    return x


@validator("xyz", "nan", "inf", "-1")
def duration_s(text: str) -> float:
    """Seconds >= 0, where 0 means "until stopped" (run)."""
    return non_negative_float(text)


def _rate(max_hz: float, what: str) -> Callable[[str], float]:
    @validator("xyz", "nan", "inf", "0", "-1000", "1e9")
    def rate(text: str) -> float:
        x = _number(text)
        if not (math.isfinite(x) and 0 < x <= max_hz):
            raise argparse.ArgumentTypeError(f"must be a rate in Hz, > 0 and <= {max_hz:g} "
                                             f"({what}), got {text!r}")
        return x
    return rate


rate_hz = _rate(CAN_RATE_MAX_HZ, "what a CAN loop carries")
rate_hz.__name__ = "rate_hz"
offline_rate_hz = _rate(OFFLINE_RATE_MAX_HZ, "the offline loop")
offline_rate_hz.__name__ = "offline_rate_hz"


@validator("xyz", "1.5", "-1")
def non_negative_int(text: str) -> int:
    n = _integer(text)
    if n < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text!r}")
    return n


@validator("xyz", "1.5", "0", "-1")
def positive_int(text: str) -> int:
    n = _integer(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}")
    return n


@validator("xyz", "1.5", "-1", "16")
def axis_number(text: str) -> int:
    n = _integer(text)
    if not 0 <= n <= 15:
        raise argparse.ArgumentTypeError(f"must be an axis number in 0..15, got {text!r}")
    return n


@validator("xyz", "0", "-500000", "2.5")
def bitrate(text: str) -> int:
    n = _integer(text)
    if not 0 < n <= 10_000_000:
        raise argparse.ArgumentTypeError(f"must be a bit rate in bit/s, 1..10000000, got {text!r}")
    return n


@validator("xyz", "1khz ")
def gain_preset(text: str) -> str:
    if text != "auto" and text not in PRESETS:
        raise argparse.ArgumentTypeError(f"unknown gain preset {text!r}; known: auto, "
                                         f"{', '.join(PRESETS)}")
    return text


@validator("xyz", "")
def can_interface(text: str) -> str:
    if text not in can.interfaces.VALID_INTERFACES:
        raise argparse.ArgumentTypeError(
            f"unknown python-can interface {text!r}; known: "
            f"{', '.join(sorted(can.interfaces.VALID_INTERFACES))}")
    return text


@validator("/nonexistent/eha-hil.toml", ".")
def existing_file(text: str) -> str:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text!r}: " + ("is not a file" if path.exists()
                                                          else "no such file"))
    if not os.access(path, os.R_OK):
        raise argparse.ArgumentTypeError(f"{text!r}: not readable")
    return text


@validator("/nonexistent/dir/out.png")
def output_file(text: str) -> str:
    """A file to write: its directory must exist (the run must not end in a lost result)."""
    parent = Path(text).parent
    if not text or Path(text).is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, not a file")
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r}: directory {str(parent)!r} does not exist")
    return text


@validator("xyz@1", "drop", "drop@-1,n=2", "crc@1,n=x")
def fault_spec(text: str):
    from sim_target.faults import parse_fault

    try:
        return parse_fault(text)
    except ConfigError as err:
        raise argparse.ArgumentTypeError(err.reason) from None


# -- option groups ---------------------------------------------------------------------------
def add_log_level_option(p: argparse.ArgumentParser, default: str = "info") -> None:
    p.add_argument("--log-level", choices=LOG_LEVELS, default=default,
                   help=f"events on stderr (state changes, faults, resets, missed deadlines); "
                        f"default {default}")


def add_loop_options(p: argparse.ArgumentParser, rate_type: Callable[[str], float] = rate_hz
                     ) -> None:
    p.add_argument("--controller", choices=CONTROLLERS, default="eso",
                   help="eso: the paper's ESO + backstepping; pid: the eq. 37 baseline")
    p.add_argument("--scenario", choices=SCENARIOS, default="sine",
                   help="sine: 15 mm at 0.25 Hz; step: +-10 mm steps at 1, 4, 7 s")
    p.add_argument("--rate", type=rate_type, default=1000.0, metavar="HZ", help="loop rate")
    p.add_argument("--plant", choices=FIDELITIES, default="realistic",
                   help="fidelity of the simulated EHA (docs/control-design.md)")
    p.add_argument("--plant-config", type=existing_file, metavar="FILE.toml",
                   help="TOML file with a [plant] table overriding the fidelity's defaults")
    p.add_argument("--duration", type=positive_float, default=10.0, metavar="S")
    p.add_argument("--gains", type=gain_preset, default="auto", metavar="PRESET",
                   help=f"gain preset: auto (designed for --rate), {', '.join(PRESETS)}")
    p.add_argument("--jerk-limited", action="store_true",
                   help="steps as time-optimal jerk-limited moves instead of jumps")
    p.add_argument("--w-max", type=limit_float, default=300.0, metavar="RAD_S",
                   help="command saturation (inf: none)")
    p.add_argument("--slew-max", type=limit_float, default=1e5, metavar="RAD_S2",
                   help="command slew-rate limit (inf: none)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--plot", type=output_file, metavar="FILE.png", help="write a figure of the run")


def require_a_period(duration: float, rate: float) -> None:
    """A run shorter than one period has no sample to report on."""
    if duration * rate < 1:
        raise ConfigError("--duration", f"{duration:g} s is shorter than one period at "
                                        f"{rate:g} Hz")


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


def observed_protocol(settings, dbc: str | None, axis: int):
    """The protocol an observer of the bus decodes it with (log, monitor, plot): the drive
    profile of the configuration, beside the gateway's messages of ``dbc`` (else the
    configuration's, else the installed eha.dbc)."""
    from eha_hil.drives import protocol_for
    from eha_hil.protocol import load_schema

    gw = settings.gateway
    return protocol_for(load_schema(dbc or settings.dbc, axis), gw.drive, gw.limits.w_max)


def print_json(obj: dict) -> None:
    json.dump(_jsonable(obj), sys.stdout, indent=2, allow_nan=False)
    sys.stdout.write("\n")


def json_value(obj: dict) -> dict:
    """What :func:`print_json` prints, read back as Python objects (the public API's
    ``to_json()``)."""
    return json.loads(json.dumps(_jsonable(obj), allow_nan=False))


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


def format_metric(metric: str, value, missing: str = "none") -> str:
    """A metric's value for a person, its unit read from the name (``_m``, ``_s``, ``_db``,
    ``_hz``, ``_pct``, ``_rad_s``): the scorecard's and the campaign's tables."""
    if value is None:
        return missing
    if metric.endswith("_rad_s"):
        return f"{value:.3g} rad/s"
    if metric in ("size_m", "amplitude_m"):
        return f"{value * 1e3:g} mm"
    if metric == "newtons":
        return f"{value:+.0f} N"
    if metric.endswith("_m"):
        return (f"{value * 1e3:.3f} mm" if math.isfinite(value) and abs(value) >= 1e-3
                else format_um(value))
    if metric.endswith("_s"):
        return f"{value * 1e3:.1f} ms"
    if metric.endswith("_db"):
        return f"{value:+.2f} dB"
    if metric.endswith("_hz"):
        return f"{value:.1f} Hz"
    if metric.endswith("_pct"):
        return f"{value:.1f} %"
    return f"{value:.3g}" if isinstance(value, float) and math.isfinite(value) else str(value)


def install_stop_signals(stop: threading.Event) -> None:
    """SIGTERM and SIGINT end the run through the loop's own shutdown (disabled zero-speed
    commands, logs flushed and closed), never by unwinding from inside a cycle."""
    def handler(signum, frame):
        stop.set()

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, handler)


def add_bus_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--interface", type=can_interface, default=None,
                   help="python-can interface: socketcan, virtual, remote, pcan, ... "
                        "(default: the config file's, else virtual)")
    p.add_argument("--channel", default=None,
                   help="can0, vcan0, ws://127.0.0.1:PORT/ for remote, ...")
    p.add_argument("--bitrate", type=bitrate, default=None, metavar="BIT_S")


# Rejections that are no fault of the drive or the bus: a sample older than a cycle may use
# (a burst after a stall, the drive's clock a little ahead of the gateway's) is superseded by
# a newer one and counts towards no fault (eha_hil.safety.supervisor.REJECTION_FAULT).
EXPECTED_REJECTIONS = ("EHA_ENCODER:sample_stale",)


def describe_frames(rx: dict, two_clocks: bool = True) -> str:
    """The gateway's receive counts (``frames.gateway_rx`` of a summary) for a person: the
    stale samples that two clocks bring apart from the rejections that mean something is wrong
    (E2E CRC or counter, a bad frame, a replayed or implausible sample), which are named.
    ``two_clocks``: the drive runs on a clock of its own (real time; lock-step has one)."""
    stale = sum(rx["rejected"].get(k, 0) for k in EXPECTED_REJECTIONS)
    real = {k: n for k, n in rx["rejected"].items() if k not in EXPECTED_REJECTIONS}
    text = (f"{sum(rx['accepted'].values())} accepted, {stale} stale samples"
            f"{' (expected with two clocks)' if two_clocks else ''}, "
            f"{rx['rejected_total'] - stale} rejected")
    if real:
        text += " (" + ", ".join(f"{k} {n}" for k, n in sorted(real.items())) + ")"
    return text


def print_run_summary(s: dict) -> None:
    out = sys.stdout
    out.write(f"{s['mode']} run: {s['controller']} / {s['scenario']} / {s['rate_hz']:g} Hz / "
              f"gains {s['gains']}, final state {s['final_state']}\n")
    out.write(f"  stability check: {'stable' if s['stable'] else 'UNSTABLE'}, spectral radius "
              f"{s['spectral_radius']:.6f}\n")
    out.write(f"  rms error {format_um(s['rms_error_m'])}, max error {format_um(s['max_error_m'])}"
              f" (encoder samples against the reference)\n")
    out.write(f"  cycles {s['cycles']}, missed {s['missed_cycles']}\n")
    out.write(f"  frames received: "
              f"{describe_frames(s['frames']['gateway_rx'], s['mode'] != 'lockstep')}\n")
    tm = s["timing"]
    if tm["compute_p50_s"] is not None:
        out.write(f"  compute p50 {tm['compute_p50_s'] * 1e6:.0f} us, p99 "
                  f"{tm['compute_p99_s'] * 1e6:.0f} us; lateness p99 "
                  f"{tm['lateness_p99_s'] * 1e6:.0f} us, max {tm['lateness_max_s'] * 1e6:.0f} us\n")
    for ev in s["fault_events"]:
        out.write(f"  FAULT {ev['code']} at t = {ev['t']:.4f} s: {ev['detail']}\n")
        if ev.get("cause"):
            out.write(f"    cause: {ev['cause']}\n")
    for inj in s.get("injections", []):
        found = ("nothing detected" if inj["detected_code"] is None else
                 f"{inj['detected_code']} after {inj['detected_after_s'] * 1e3:.1f} ms")
        travel = "n/a" if inj["true_travel_m"] is None else f"{inj['true_travel_m'] * 1e3:.3f} mm"
        creep = ("" if inj.get("creep_m_s") is None else
                 f", then {inj['creep_m_s'] * 1e3:.2f} mm/s creep with the motor stopped")
        out.write(f"  injected {inj['spec']} at {inj['t']:g} s: {found}, true travel {travel}"
                  f"{creep}\n")
    for st in s.get("steps", []):
        settle = "never" if st["settling_time_s"] is None else f"{st['settling_time_s']:.3f} s"
        out.write(f"  step at {st['t_start']:g} s: overshoot {st['overshoot_pct']:.1f} %, "
                  f"settling {settle}, steady-state error "
                  f"{format_um(st['steady_state_error_m'])}\n")
    if "realtime" in s:
        rt = s["realtime"]
        out.write(f"  real time ({rt['mode']}): policy {rt['policy']} priority {rt['priority']}, "
                  f"CPU {','.join(map(str, rt['cpu']))}, memory "
                  f"{'locked' if rt['memory_locked'] else 'not locked'}\n")
    if "cpu_latency" in s:
        grant = CpuLatencyGrant.from_dict(s["cpu_latency"])
        out.write(f"  CPU latency request: {grant.describe()}\n")
    if "wake_lead" in s:
        w = s["wake_lead"]
        how = "learned" if w["learned"] else f"fixed (spin_s = {w['spin_s']})"
        out.write(f"  wake-up lead: {how}, {w['lead_us']:.0f} us at the end (each wait sleeps "
                  f"to its deadline less the lead and spins the rest)\n")
    if "log" in s:
        out.write(f"  log: {s['log']['frames']} frames in {s['log']['path']}\n")
    if "record" in s:
        r = s["record"]
        out.write(f"  record: {r['rows']} cycles in {r['path']} ({r['rows_lost']} lost, "
                  f"{r['segments_rotated']} rotations)\n")
