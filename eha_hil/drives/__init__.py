"""Drive profiles: the protocol the gateway speaks to its drive ([drive] of the configuration).

``eha`` is the simulated EHA drive's own (:class:`eha_hil.protocol.Protocol`); ``dbc`` any drive
described by DBC files (:class:`eha_hil.drives.dbc.DbcProtocol`). Both give the gateway, the
simulated drive and the tools one interface: codecs by role, the identifier map, what the
profile's frames carry.
"""

from __future__ import annotations

import dataclasses

from eha_hil.bus.io import wire_time_s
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

        return Cia402Protocol(schema, drive.cia402, drive.encoder)   # type: ignore[return-value]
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


@dataclasses.dataclass(frozen=True)
class Traffic:
    """One cyclic frame of the loop on the wire."""

    name: str
    frame_id: int
    extended: bool
    length: int
    per_s: float | None         # None: the files give no period (GenMsgCycleTime)


@dataclasses.dataclass(frozen=True)
class BusLoad:
    """The loop's cyclic frames and the share of the bus they take, bit stuffing at its worst
    (eha_hil.bus.io.wire_time_s): the figure to hold against the bus's other traffic before a
    rate is chosen. Frames sent once (start-up, arming, SDO) are left out."""

    rate_hz: float
    bitrate: int
    frames: tuple[Traffic, ...]

    @property
    def frames_per_s(self) -> float:
        return sum(f.per_s for f in self.frames if f.per_s)

    @property
    def load(self) -> float:
        return sum(f.per_s * wire_time_s(f.length, self.bitrate, f.extended)
                   for f in self.frames if f.per_s)

    @property
    def unknown(self) -> list[str]:
        return [f.name for f in self.frames if not f.per_s]

    def as_dict(self) -> dict:
        return {"rate_hz": self.rate_hz, "bitrate": self.bitrate,
                "load_pct": round(100 * self.load, 2),
                "frames_per_s": round(self.frames_per_s, 1),
                "frames": [{"name": f.name, "id": f.frame_id, "extended": f.extended,
                            "length": f.length, "per_s": f.per_s} for f in self.frames]}

    def summary(self) -> str:
        text = (f"bus load {100 * self.load:.1f} % of {self.bitrate / 1e6:g} Mbit/s at "
                f"{self.rate_hz:g} Hz ({self.frames_per_s:.0f} frames/s: "
                + ", ".join(f"{f.name} {f.per_s:.4g}/s" for f in self.frames if f.per_s) + ")")
        if self.unknown:
            text += f"; not counted, no cycle time in the files: {', '.join(self.unknown)}"
        return text


def bus_load(protocol: Protocol, rate_hz: float, status_period_s: float,
             bitrate: int) -> BusLoad:
    """The loop's cyclic frames with ``protocol`` at ``rate_hz``: the command and the sample
    every period (and SYNC before the command where the drive samples on it), the drive's
    status or heartbeat at its period, the gateway's heartbeat every ``status_period_s``."""

    def traffic(name: str, codec, per_s: float | None) -> Traffic:
        return Traffic(name, codec.frame_id, bool(getattr(codec, "is_extended", False)),
                       codec.length, per_s)

    frames = []
    if protocol.samples_on_sync:
        frames.append(Traffic("SYNC", 0x080, False, 0, rate_hz))
    frames += [traffic("command", protocol.speed_cmd, rate_hz),
               traffic("sample", protocol.encoder, rate_hz)]
    status = protocol.drive_status
    if status is not None:
        period = protocol.drive_status_period_s
        if period is None:
            cycle_ms = getattr(getattr(status, "message", None), "cycle_time", None)
            period = cycle_ms / 1000.0 if cycle_ms else None
        frames.append(traffic("drive status", status, 1.0 / period if period else None))
    frames += [traffic(name, codec, rate_hz) for name, codec in protocol.more_cyclic]
    frames.append(traffic("gateway status", protocol.gw_status, 1.0 / status_period_s))
    return BusLoad(rate_hz, bitrate, tuple(frames))


__all__ = ["BusLoad", "DbcFrame", "DbcMapping", "DriveProfileConfig", "Traffic", "bus_load",
           "profile_safety", "protocol_for"]
