"""``eha-hil sim``: the simulated EHA drive alone on a bus, standing in for the hardware.

Runs the plant in real time, consumes EHA_SPEED_CMD, publishes EHA_ENCODER and
EHA_DRIVE_STATUS, and keeps its own command watchdog. On ``vcan0`` or across processes over
python-can-remote it is the other node for ``eha-hil run``.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading

from eha_hil.runs.live import run_drive
from eha_hil.schemas import schema_id
from eha_hil.settings import RunSettings, load_settings, with_overrides
from eha_hil.timing.clock import MonotonicClock, check_spin_s
from sim_target.node import TIMINGS, DriveConfig
from sim_target.plant import FIDELITIES

from .common import (
    add_bus_options,
    axis_number,
    existing_file,
    fault_spec,
    install_stop_signals,
    non_negative_float,
    non_negative_int,
    plant_config,
    positive_float,
    rate_hz,
)


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="the simulated drive alone on a bus",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=existing_file, metavar="FILE.toml",
                   help="bus settings as for 'eha-hil run', and its [timing] spin_s (the "
                        "wake-up lead of the drive's ticks; default auto)")
    add_bus_options(p)
    p.add_argument("--plant", choices=FIDELITIES, default="realistic")
    p.add_argument("--plant-config", type=existing_file, metavar="FILE.toml")
    p.add_argument("--rate", type=rate_hz, default=1000.0, metavar="HZ", help="sample rate")
    p.add_argument("--timing", choices=TIMINGS, default="free")
    p.add_argument("--watchdog", type=positive_float, default=0.05, metavar="S",
                   help="command watchdog: no valid command for S and the motor stops")
    p.add_argument("--noise", type=non_negative_float, default=None, metavar="M")
    p.add_argument("--seed", type=non_negative_int, default=0)
    p.add_argument("--axis", type=axis_number, default=None)
    p.add_argument("--duration", type=positive_float, default=None, metavar="S")
    p.add_argument("--inject", type=fault_spec, action="append", default=[], metavar="SPEC",
                   help="a fault, KIND@TIME[,KEY=VALUE...] (eha-hil demo --help lists them)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    s = load_settings(args.config) if args.config else RunSettings()
    s = with_overrides(s, interface=args.interface, channel=args.channel, bitrate=args.bitrate)
    axis = args.axis if args.axis is not None else s.axis
    plant = plant_config(args, **({} if args.noise is None else {"encoder_noise": args.noise}))
    drive_cfg = DriveConfig(period_s=1.0 / args.rate, timing=args.timing,
                            watchdog_s=args.watchdog, seed=args.seed,
                            status_period_s=s.gateway.safety.drive_status_period_s)
    stop = threading.Event()
    install_stop_signals(stop)
    # The wake-up lead of the gateway's [timing] spin_s ("auto" by default), as the demo's
    # drive has it: with sleeps alone a sample went out 23-85 us after its instant on this VM.
    spin_s = s.gateway.timing.spin_s
    check_spin_s("timing.spin_s", spin_s, drive_cfg.period_s,
                 f"the drive's whole period at --rate {args.rate:g}")
    clock = MonotonicClock(spin_s)
    drive = run_drive(plant, drive_cfg, s.bus, args.duration, stop, dbc=s.dbc, axis=axis,
                      faults=list(args.inject), clock=clock, profile=s.gateway.drive)
    json.dump(sim_result(drive, clock), sys.stdout)
    sys.stdout.write("\n")
    return 0


def sim_result(drive, clock: MonotonicClock) -> dict:
    """What ``sim`` prints at its end: the drive's counts and state, and its waits."""
    return {"schema": schema_id("sim"), "samples_sent": drive.samples_sent,
            "final_state": drive.drive_state.name, "fault": drive.fault.name,
            "motor_command_rad_s": drive.motor_command, "motor_speed_rad_s": drive.state.wm,
            "rx": drive.receiver.summary(), "send_failures": drive.send_failures,
            "wake_lead": clock.wake_lead_report()}
