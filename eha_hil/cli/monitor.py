"""``eha-hil monitor``: a live view of a running gateway, from the bus alone.

Shows what the gateway and the drive say of themselves on the bus: the gateway's state,
active fault, controller, loop overruns and rejected frames (``EHA_GW_STATUS``), the position
and speed command, frames per second of each message, the drive's state, fault and chamber
pressures (``EHA_DRIVE_STATUS``), and traces of position and command. No access to the
gateway's process is needed.

The terminal view needs textual (``pip install 'eha-hil[monitor]'``): ``r`` sends the
E2E-protected reset request after a confirmation, ``q`` quits. ``--plain`` prints one status
line per second instead, and one at once whenever the gateway's state changes (SSH, journald,
CI); it sends nothing.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

from eha_hil.bus.io import BusConfig, open_bus
from eha_hil.bus.view import BusView
from eha_hil.config import ConfigError
from eha_hil.monitor.model import MonitorModel
from eha_hil.settings import RunSettings, load_settings, with_overrides

from .common import (
    add_bus_options,
    axis_number,
    existing_file,
    install_stop_signals,
    observed_protocol,
    positive_float,
)

TEXTUAL_HINT = "the terminal view needs textual: pip install 'eha-hil[monitor]' (or use --plain)"


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("monitor", help="live view of a running gateway, from the bus",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=existing_file, metavar="FILE.toml",
                   help="bus settings as for 'eha-hil run'")
    add_bus_options(p)
    p.add_argument("--axis", type=axis_number, default=None)
    p.add_argument("--dbc", type=existing_file, metavar="FILE",
                   help="the schema (default: the installed eha.dbc)")
    p.add_argument("--plain", action="store_true",
                   help="one status line per second and on each state change, no TUI")
    p.add_argument("--interval", type=positive_float, default=1.0, metavar="S",
                   help="--plain: seconds between lines (default 1)")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="--plain: stop after S seconds")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    s = load_settings(args.config) if args.config else RunSettings(bus=BusConfig())
    s = with_overrides(s, interface=args.interface, channel=args.channel, bitrate=args.bitrate)
    axis = args.axis if args.axis is not None else s.axis
    protocol = observed_protocol(s, args.dbc, axis)
    if not args.interval > 0:
        raise ConfigError("--interval", f"must be > 0 s, got {args.interval}")
    if not args.plain:
        try:
            from eha_hil.monitor.tui import MonitorApp
        except ImportError:
            raise ConfigError("monitor", TEXTUAL_HINT) from None
    view = BusView(protocol)
    model = MonitorModel(view)
    bus = open_bus(s.bus, [])
    where = f"{s.bus.interface} {s.bus.channel}, axis {axis}"

    def poll() -> None:
        for _ in range(10_000):
            msg = bus.recv(0.0)
            if msg is None:
                break
            model.feed(view.classify(msg))

    try:
        if args.plain:
            plain(model, bus, where, args.interval, args.duration)
        else:
            def send_reset() -> None:
                bus.send(protocol.reset_req.frame({"Request": 1}), timeout=0.1)

            MonitorApp(model, poll, send_reset, where).run()
    finally:
        bus.shutdown()
    return 0


def plain(model: MonitorModel, bus, where: str, interval: float, duration: float | None) -> None:
    stop = threading.Event()
    install_stop_signals(stop)
    print(f"eha-hil monitor: listening on {where}; --plain sends nothing", flush=True)
    t0 = time.monotonic()
    next_line = t0 + interval
    shown = model.state()
    while not stop.is_set():
        now = time.monotonic()
        if duration is not None and now - t0 >= duration:
            break
        msg = bus.recv(timeout=max(0.0, min(0.05, next_line - now)))
        if msg is not None:
            model.feed(model.view.classify(msg))
        now = time.monotonic()
        # a line each interval, and at once when the gateway's state changes
        if now >= next_line or model.state(now) != shown:
            if now >= next_line:
                next_line += interval * max(1, int((now - next_line) // interval) + 1)
            shown = model.state(now)
            print(time.strftime("%H:%M:%S ") + model.status_line(now), flush=True)
    sys.stdout.flush()
