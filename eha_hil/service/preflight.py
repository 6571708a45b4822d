"""Everything ``eha-hil run`` checks before it opens the bus, every problem rather than the first.

Used by ``eha-hil check-config`` (and so by the unit's ``ExecStartPre=``): the keys and values of
the file (each with its dotted key), the DBC and its value tables, the gateway's own checks
against the schema, the stability check for the configured rate and timing, and, for
``realtime = "required"``, whether this process is granted it and the CPU latency request
(asked for and given back).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import can

from eha_hil.bus.io import BusIO
from eha_hil.config import ConfigError, load_toml
from eha_hil.control.factory import UnstableLoopError
from eha_hil.control.margins import Margins
from eha_hil.drives import BusLoad, bus_load, protocol_for
from eha_hil.gateway.cycle import Gateway
from eha_hil.protocol import load_schema
from eha_hil.settings import settings_errors, settings_from_mapping
from eha_hil.timing.cpu_latency import cpu_latency_request
from eha_hil.timing.realtime import realtime_thread

STABILITY = "stability"


@dataclass(frozen=True)
class Problem:
    key: str            # dotted key, or "stability" for the stability check
    reason: str

    def as_dict(self) -> dict:
        return {"key": self.key, "reason": self.reason}


@dataclass(frozen=True)
class Preflight:
    problems: list[Problem]
    # the loop's sensitivity peaks where the gateway could be built (eha_hil.control.margins:
    # what the stability check's spectral radius does not say, how close to the edge a stable
    # loop is)
    margins: Margins | None
    profile: str                 # the drive profile ([drive] profile)
    notes: tuple[str, ...]       # what the supervisor cannot watch with it
    bus_load: BusLoad | None = None   # the loop's cyclic frames at the configured rate


def check(path: str | Path) -> Preflight:
    """The problems of the file, the loop's margins and the drive profile's notes."""
    try:
        doc = load_toml(path)
    except ConfigError as err:
        return Preflight([Problem(err.field, err.reason)], None, "eha", ())
    base = Path(path).resolve().parent
    problems = [Problem(e.field, e.reason) for e in settings_errors(doc, base)]
    if problems:
        return Preflight(problems, None, "eha", ())
    s = settings_from_mapping(doc, base)
    try:
        schema = load_schema(s.dbc, s.axis)
        protocol = protocol_for(schema, s.gateway.drive, s.gateway.limits.w_max)
    except ConfigError as err:
        return Preflight([Problem(f"gateway.{err.field}" if err.field == "dbc" else err.field,
                                  err.reason)], None, s.gateway.drive.profile, ())
    margins = None
    # A bus of its own that nothing else is on: the gateway is built, never run.
    bus = can.Bus(interface="virtual", channel=f"eha-preflight-{id(doc)}")
    try:
        gateway = Gateway(s.gateway, protocol, BusIO(bus))
        margins = gateway.margins()
        gateway.check_stability()
    except ConfigError as err:
        problems.append(Problem(err.field, err.reason))
    except UnstableLoopError as err:
        problems.append(Problem(STABILITY, str(err)))
    finally:
        bus.shutdown()
    tm = s.gateway.timing
    if tm.realtime == "required":
        try:
            with realtime_thread(tm.realtime, tm.priority, tm.cpu, tm.lock_memory):
                pass
        except ConfigError as err:
            problems.append(Problem(err.field, err.reason))
        try:
            with cpu_latency_request(tm.cpu_latency_us, tm.realtime):
                pass
        except ConfigError as err:
            problems.append(Problem(err.field, err.reason))
    load = bus_load(protocol, tm.rate_hz, s.gateway.status_period_s, s.bus.bitrate)
    return Preflight(problems, margins, s.gateway.drive.profile, tuple(protocol.notes), load)
