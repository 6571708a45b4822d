"""Drive profiles: the protocol the gateway speaks to its drive ([drive] of the configuration).

``eha`` is the simulated EHA drive's own (:class:`eha_hil.protocol.Protocol`); ``dbc`` any drive
described by DBC files (:class:`eha_hil.drives.dbc.DbcProtocol`). Both give the gateway, the
simulated drive and the tools one interface: codecs by role, the identifier map, what the
profile's frames carry.
"""

from __future__ import annotations

import dataclasses

from eha_hil.protocol import Protocol, Schema
from eha_hil.safety.config import SafetyConfig

from .config import DbcFrame, DbcMapping, DriveProfileConfig


def protocol_for(schema: Schema, drive: DriveProfileConfig | None,
                 w_max: float | None = None) -> Protocol:
    """The protocol of ``drive``'s profile (None: eha); ``schema`` holds the gateway's own
    messages. A dbc mapping is checked against its files (and the command's range against
    ``w_max``); the first problem raises its ConfigError."""
    if drive is not None and drive.profile == "dbc":
        from .dbc import DbcProtocol

        return DbcProtocol(schema, drive.dbc, w_max)    # type: ignore[return-value]
    if drive is not None and drive.profile == "cia402":
        from .cia402 import Cia402Protocol

        return Cia402Protocol(schema, drive.cia402)     # type: ignore[return-value]
    return Protocol(schema)


def profile_safety(safety: SafetyConfig, protocol: Protocol) -> SafetyConfig:
    """The supervisor's settings as the drive profile's frames allow: the pressure witness
    only with the chamber pressures, the status timeout the profile's heartbeat timeout
    (what is off is in ``protocol.notes``)."""
    changes: dict = {}
    if not protocol.has_pressures:
        changes["pressure_witness"] = False
    if protocol.status_timeout_s is not None:
        # the supervisor counts the timeout in status periods: two of half the timeout
        changes["drive_status_period_s"] = min(0.1, max(0.0005, protocol.status_timeout_s / 2))
        changes["drive_status_timeout_periods"] = max(2, round(
            protocol.status_timeout_s / changes["drive_status_period_s"]))
    return dataclasses.replace(safety, **changes) if changes else safety


__all__ = ["DbcFrame", "DbcMapping", "DriveProfileConfig", "profile_safety", "protocol_for"]
