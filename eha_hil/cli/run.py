"""``eha-hil run``: the gateway against whatever drive is on the configured bus.

Real time, at absolute deadlines, until ``duration_s`` passes or SIGTERM/SIGINT: then the
disabled zero-speed commands go out, the log is flushed and closed, and the exit status is 0.
This is what the systemd unit runs (``tools/systemd/eha-hil.service``): under systemd it
reports readiness, feeds the watchdog from the loop and keeps a status line
(eha_hil.service.systemd); events (state changes, faults, resets, missed deadlines, the
real-time grant) are logged as they happen, at ``--log-level``.
"""

from __future__ import annotations

import argparse
import dataclasses
import threading

from eha_hil.config import ConfigError
from eha_hil.control.factory import UnstableLoopError
from eha_hil.records.eventlog import EventLog
from eha_hil.runs.live import run_gateway
from eha_hil.service.notify import Notifier
from eha_hil.service.systemd import ServiceMonitor
from eha_hil.settings import RunSettings, load_settings, with_overrides

from .common import (
    add_bus_options,
    add_log_level_option,
    duration_s,
    existing_file,
    install_stop_signals,
    output_file,
    print_json,
    print_run_summary,
)
from .recording import add_record_options, record_sink


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="the gateway on a real bus (SocketCAN, remote, ...)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=existing_file, metavar="FILE.toml",
                   help="settings (see tools/gateway.toml)")
    add_bus_options(p)
    p.add_argument("--duration", type=duration_s, default=None, metavar="S",
                   help="stop after S seconds (default: the file's duration_s, else run on)")
    p.add_argument("--log", type=output_file, metavar="FILE",
                   help="raw frames (suffix picks the format)")
    p.add_argument("--json", action="store_true", help="print the run summary as JSON")
    add_log_level_option(p)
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
    stop = threading.Event()
    install_stop_signals(stop)
    notifier = Notifier.from_environment()
    monitor = ServiceMonitor(notifier, EventLog())
    try:
        s = settings_from_args(args)
        record = record_sink(args)
        result = run_gateway(s.gateway, s.bus, s.duration_s, stop, log_path=s.log, dbc=s.dbc,
                             axis=s.axis, after_cycle=monitor.after_cycle,
                             before_shutdown=monitor.stopping, record=record)
    except (ConfigError, UnstableLoopError) as err:
        monitor.refused(str(err))
        raise
    finally:
        notifier.close()
    if args.json:
        print_json(result.summary())
    else:
        print_run_summary(result.summary())
    return 0
