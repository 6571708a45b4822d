"""``eha-hil run``: the gateway against whatever drive is on the configured bus.

Real time, at absolute deadlines, until ``duration_s`` passes or SIGTERM/SIGINT: then the
disabled zero-speed commands go out, the log is flushed and closed, and the exit status is 0.
This is what the systemd unit runs (``tools/eha-hil.service``).
"""

from __future__ import annotations

import argparse
import dataclasses
import threading

from eha_hil.runner import run_gateway
from eha_hil.settings import RunSettings, load_settings, with_overrides

from .common import add_bus_options, install_stop_signals, print_json, print_run_summary
from .recording import add_record_options, record_sink


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="the gateway on a real bus (SocketCAN, remote, ...)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE.toml", help="settings (see tools/gateway.toml)")
    add_bus_options(p)
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: the file's duration_s, else run on)")
    p.add_argument("--log", metavar="FILE", help="raw frames (suffix picks the format)")
    p.add_argument("--json", action="store_true", help="print the run summary as JSON")
    add_record_options(p)
    p.set_defaults(func=run)


def settings_from_args(args: argparse.Namespace) -> RunSettings:
    s = load_settings(args.config) if args.config else RunSettings()
    s = with_overrides(s, interface=args.interface, channel=args.channel, bitrate=args.bitrate)
    if args.duration is not None:
        s = dataclasses.replace(s, duration_s=args.duration or None)
    if args.log is not None:
        s = dataclasses.replace(s, log=args.log)
    return s


def run(args: argparse.Namespace) -> int:
    s = settings_from_args(args)
    record = record_sink(args)
    stop = threading.Event()
    install_stop_signals(stop)
    result = run_gateway(s.gateway, s.bus, s.duration_s, stop, log_path=s.log, dbc=s.dbc,
                         axis=s.axis, record=record)
    if args.json:
        print_json(result.summary())
    else:
        print_run_summary(result.summary())
    return 0
