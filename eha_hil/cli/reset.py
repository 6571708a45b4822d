"""``eha-hil reset``: ask the gateway on the bus to clear its latched fault.

Sends one E2E-protected EHA_RESET_REQ (the only path that clears a fault besides the opt-in
auto re-arm). The gateway then waits for fresh feedback and arms anew.
"""

from __future__ import annotations

import argparse

from eha_hil.bus.io import BusConfig, open_bus
from eha_hil.protocol import Protocol, load_schema
from eha_hil.settings import RunSettings, load_settings, with_overrides

from .common import add_bus_options, axis_number, existing_file


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reset", help="clear the gateway's latched fault (EHA_RESET_REQ)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=existing_file, metavar="FILE.toml",
                   help="bus settings as for 'eha-hil run'")
    add_bus_options(p)
    p.add_argument("--axis", type=axis_number, default=None)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    s = load_settings(args.config) if args.config else RunSettings(bus=BusConfig())
    s = with_overrides(s, interface=args.interface, channel=args.channel, bitrate=args.bitrate)
    axis = args.axis if args.axis is not None else s.axis
    protocol = Protocol(load_schema(s.dbc, axis))
    bus = open_bus(s.bus, [])
    try:
        bus.send(protocol.reset_req.frame({"Request": 1}), timeout=0.1)
    finally:
        bus.shutdown()
    print(f"reset requested on {s.bus.interface} {s.bus.channel} (axis {axis})")
    return 0
