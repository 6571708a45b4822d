"""Options and plumbing shared by the commissioning commands (step-test, sweep, identify).

Two targets: the configured bus (``--config``, ``--interface/--channel``: a real drive), or
``--demo``: the simulated drive, in real time or ``--lockstep``, with the drive options of
``eha-hil demo``. The gateway settings come from ``--config`` in both cases.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import threading
from collections.abc import Sequence

from eha_hil.commissioning.session import Progress, Target
from eha_hil.config import ConfigError
from eha_hil.control.gains import PRESETS
from eha_hil.gateway.config import GatewayConfig
from eha_hil.settings import RunSettings, load_settings, with_overrides
from sim_target.node import DriveConfig
from sim_target.plant import FIDELITIES

from .common import (
    add_bus_options,
    existing_file,
    fault_spec,
    gain_preset,
    install_stop_signals,
    non_negative_float,
    non_negative_int,
    output_file,
    plant_config,
    rate_hz,
)
from .recording import add_record_options, record_sink

TARGETS_EPILOG = """\
targets:
  --demo              the simulated drive on the virtual bus, real time (--lockstep: simulated
                      time, deterministic); drive options --plant, --plant-config, --noise,
                      --seed, --inject, --rate
  (no --demo)         the drive on the configured bus: --config FILE and/or --interface,
                      --channel (socketcan can0, remote ws://127.0.0.1:PORT/, ...)

Everything runs through the gateway's state machine and safety (arming blend, soft limits,
every fault check). SIGINT or SIGTERM stops safely (disabled zero-speed frames) and keeps the
partial results ("complete": false).

exit status: 0 ran (faults are reported, not failures), 2 configuration or excitation refused,
3 refused by the stability check
"""


def add_target_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=existing_file, metavar="FILE.toml",
                   help="gateway settings as for 'eha-hil run' (bus, timing, safety, plant)")
    add_bus_options(p)
    p.add_argument("--demo", action="store_true", help="against the simulated drive")
    p.add_argument("--lockstep", action="store_true",
                   help="with --demo: simulated time, deterministic (implies --demo)")
    p.add_argument("--rate", type=rate_hz, default=None, metavar="HZ",
                   help="loop rate (default: the config file's, else 1000)")
    p.add_argument("--gains", type=gain_preset, default=None, metavar="PRESET",
                   help=f"gain preset: auto, {', '.join(PRESETS)} (default: the config file's)")
    p.add_argument("--plant", choices=FIDELITIES, default="realistic",
                   help="--demo: fidelity of the simulated EHA")
    p.add_argument("--plant-config", type=existing_file, metavar="FILE.toml",
                   help="--demo: TOML with a [plant] table, the simulated drive's plant")
    p.add_argument("--noise", type=non_negative_float, default=None, metavar="M",
                   help="--demo: encoder noise, standard deviation [m]")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="--demo: seed of noise and faults")
    p.add_argument("--inject", type=fault_spec, action="append", default=[], metavar="SPEC",
                   help="--demo: a fault in the simulated drive (eha-hil demo --help)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--csv", type=output_file, metavar="FILE", help="write the results table as CSV")
    p.add_argument("--plot", type=output_file, metavar="FILE.png", help="write the figure")
    p.add_argument("--log", type=output_file, metavar="FILE",
                   help="raw frames (suffix picks the format)")
    p.add_argument("--quiet", action="store_true", help="no progress line on stderr")
    add_record_options(p)


def settings(args: argparse.Namespace) -> RunSettings:
    s = load_settings(args.config) if args.config else RunSettings()
    s = with_overrides(s, interface=args.interface, channel=args.channel, bitrate=args.bitrate)
    gw = s.gateway
    try:
        if args.rate is not None:
            gw = dataclasses.replace(gw, timing=dataclasses.replace(gw.timing, rate_hz=args.rate))
        if args.gains is not None:
            gw = dataclasses.replace(gw, gains=args.gains)
    except ConfigError as err:
        name = err.field.rsplit(".", 1)[-1]
        raise ConfigError({"rate_hz": "--rate"}.get(name, name), err.reason) from None
    return dataclasses.replace(s, gateway=gw)


def target(args: argparse.Namespace, s: RunSettings) -> Target:
    if args.lockstep:
        args.demo = True
    if not args.demo:
        if not (args.config or args.interface):
            raise ConfigError("--demo", "no drive named: give --config FILE or --interface/"
                                        "--channel for a real one, or --demo for the simulated")
        for option in ("plant_config", "noise", "inject"):
            if getattr(args, option):
                raise ConfigError(f"--{option.replace('_', '-')}", "applies to the simulated "
                                                                   "drive only: add --demo")
        return Target("bus", bus=s.bus, dbc=s.dbc, axis=s.axis)
    overrides = {} if args.noise is None else {"encoder_noise": args.noise}
    timing = s.gateway.timing
    drive = DriveConfig(period_s=timing.period, timing=timing.drive_timing, seed=args.seed)
    return Target("lockstep" if args.lockstep else "realtime",
                  plant=plant_config(args, **overrides), drive=drive,
                  faults=tuple(args.inject), dbc=s.dbc)


def with_controller(cfg: GatewayConfig, controller: str) -> GatewayConfig:
    try:
        return dataclasses.replace(cfg, controller=controller)
    except ConfigError as err:
        raise ConfigError("--controller", err.reason) from None


def stop_event() -> threading.Event:
    stop = threading.Event()
    install_stop_signals(stop)
    return stop


def progress(args: argparse.Namespace, label: str, cfg: GatewayConfig, duration: float
             ) -> Progress:
    return Progress(label, int(duration * cfg.timing.rate_hz), enabled=not args.quiet)


def write_csv(path: str, header: Sequence[str], rows: Sequence[Sequence]) -> None:
    try:
        with open(path, "w", newline="") as fh:
            out = csv.writer(fh)
            out.writerow(header)
            out.writerows([["" if v is None else v for v in row] for row in rows])
    except OSError as err:
        raise ConfigError("--csv", f"{path}: {err.strerror}") from None


def fmt(x: float | None, spec: str, unit: str = "") -> str:
    """``x`` formatted with its unit, or ``n/a`` (``never`` for a settling time) as wide."""
    text = "n/a" if x is None else format(x, spec) + unit
    return text.rjust(len(format(0.0, spec)) + len(unit))




def run_file(path: str | None, label: str, runs: int) -> str | None:
    """``path`` itself for a single run; ``STEM-LABEL.SUFFIX`` for each of several (a frame log
    or a record per controller or pass)."""
    if path is None or runs == 1:
        return path
    stem, dot, suffix = path.rpartition(".")
    return f"{stem}-{label}.{suffix}" if dot else f"{path}-{label}"


def record_for(args: argparse.Namespace, label: str, runs: int):
    """The ``--record`` sink of one run of ``runs`` (None without ``--record``)."""
    if not args.record:
        return None
    return record_sink(argparse.Namespace(**{**vars(args), "log": None,
                                             "record": run_file(args.record, label, runs)}))
