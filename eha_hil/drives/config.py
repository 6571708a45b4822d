"""The ``[drive]`` table: which protocol the gateway speaks to its drive.

``profile = "eha"`` is the simulated EHA drive's own protocol (``dbc/eha.dbc``, AUTOSAR E2E on
every frame). ``profile = "dbc"`` is any drive described by DBC files: ``[drive.dbc]`` names
the speed setpoint, the position and, where the drive has them, a sample counter, fault signals
and a heartbeat message, and the frames that arm and stop the drive. What only the files can
say (a message that is not there, a range that cannot carry the speed limit) is checked when
they are loaded (:mod:`eha_hil.drives.dbc`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eha_hil.config import ConfigError, require_choice, require_finite, setting

PROFILES = ("eha", "dbc", "cia402")
E2E_MODES = ("none", "dbc")
CIA402_MODES = {"csv": 9, "pv": 3}     # the modes of operation (0x6060) the profile drives


def split_name(key: str, value: str) -> tuple[str, str]:
    """``MESSAGE.SIGNAL`` as (message, signal)."""
    message, dot, signal = value.partition(".")
    if not (dot and message and signal) or "." in signal:
        raise ConfigError(key, f"must be MESSAGE.SIGNAL, got {value!r}")
    return message, signal


@dataclass(frozen=True)
class DbcFrame:
    """One frame of ``on_arm`` or ``on_stop``: a message and the values of its signals (numbers
    or value-table names); the signals not named are sent at their initial values. ``signals``
    is given as a table and kept as (name, value) pairs, in the table's order."""

    message: str
    signals: Any = ()

    def __post_init__(self) -> None:
        if not isinstance(self.message, str) or not self.message:
            raise ConfigError("message", f"must be a message name, got {self.message!r}")
        pairs = self.signals.items() if isinstance(self.signals, Mapping) else self.signals
        if not isinstance(pairs, tuple | list) and not isinstance(self.signals, Mapping):
            raise ConfigError("signals", f"must be a table of SIGNAL = value, got "
                                         f"{self.signals!r}")
        checked = []
        for name, value in pairs:
            if isinstance(value, bool) or not isinstance(value, int | float | str) or (
                    isinstance(value, float) and not math.isfinite(value)):
                raise ConfigError(f"signals.{name}", f"must be a finite number or a "
                                                     f"value-table name, got {value!r}")
            checked.append((str(name), value))
        object.__setattr__(self, "signals", tuple(checked))


@dataclass(frozen=True)
class DbcMapping:
    files: tuple[str, ...] = setting(
        (), help="The DBC files that describe the drive (and a separate encoder node): one or "
                 "more, loaded into one database; paths relative to the configuration file.",
        note="needed with profile = \"dbc\"")
    command: str = setting(
        "", help="The speed setpoint, MESSAGE.SIGNAL: its message is sent every period.",
        note="needed with profile = \"dbc\"")
    command_per_rad_s: float | None = setting(
        None, help="Signal units of the setpoint per rad/s of pump speed (0.159155 for a "
                   "setpoint in rev/s).",
        default_doc="none", example=0.159155, note="needed with profile = \"dbc\"; not 0")
    position: str = setting(
        "", help="The piston position, MESSAGE.SIGNAL.", note="needed with profile = \"dbc\"")
    position_m_per_unit: float | None = setting(
        None, help="Metres of piston travel per unit of the position signal.",
        default_doc="none", example=1e-6, note="needed with profile = \"dbc\"; not 0")
    position_offset_m: float = setting(
        0.0, help="The position of mid-stroke in the signal's metres: subtracted from the "
                  "scaled reading [m].")
    sequence: str = setting(
        "", help="Optional: a sample counter, MESSAGE.SIGNAL of the position's message; a "
                 "repeated or out-of-order count is a stale sample. Empty: every position frame "
                 "counts as a new sample (a replayed frame is not detected).")
    fault: tuple[str, ...] = setting(
        (), help="Optional: fault signals of the heartbeat message, MESSAGE.SIGNAL each; a "
                 "non-zero value is DRIVE_FAULT, named by the signal's value table.")
    heartbeat: str = setting(
        "", help="Optional: the drive's cyclic status message; silent for heartbeat_timeout_s "
                 "while controlling is DRIVE_STATUS_TIMEOUT. Empty: the drive's status is not "
                 "watched (the position's own timeout still is).")
    heartbeat_timeout_s: float = setting(
        0.1, help="How long the heartbeat may be silent while controlling [s].",
        range=(0.001, 1.0))
    e2e: str = setting(
        "none", help="End-to-end protection of the mapped messages: none, or dbc (the E2E "
                     "attributes of the DBC, AUTOSAR profile 2 with E2E_CRC and E2E_Counter "
                     "signals, as dbc/eha.dbc has them).", choices=E2E_MODES)
    on_arm: tuple[DbcFrame, ...] = setting(
        (), help="Frames sent, in order, before control starts (each time the gateway arms): "
                 "[[drive.dbc.on_arm]] tables of message = \"NAME\" and signals = { SIGNAL = "
                 "value, ... }, values numbers or value-table names.")
    on_stop: tuple[DbcFrame, ...] = setting(
        (), help="Frames sent on stop and on every fault, after the zero command: tables as "
                 "on_arm's.")

    def __post_init__(self) -> None:
        require_choice("drive.dbc.e2e", self.e2e, E2E_MODES)
        if not 0.001 <= self.heartbeat_timeout_s <= 1.0:
            raise ConfigError("drive.dbc.heartbeat_timeout_s",
                              f"must lie in 0.001..1 s, got {self.heartbeat_timeout_s!r}")
        require_finite("drive.dbc.position_offset_m", self.position_offset_m)
        for key in ("command", "position", "sequence"):
            if getattr(self, key):
                split_name(f"drive.dbc.{key}", getattr(self, key))
        for i, name in enumerate(self.fault):
            split_name(f"drive.dbc.fault[{i}]", name)
        for key in ("command_per_rad_s", "position_m_per_unit"):
            value = getattr(self, key)      # None: not set (require_complete says so)
            if value is not None and not (math.isfinite(value) and value != 0.0):
                raise ConfigError(f"drive.dbc.{key}", f"must be a finite number other than 0, "
                                                      f"got {value!r}")

    def require_complete(self) -> None:
        """What profile = "dbc" cannot run without."""
        if not self.files:
            raise ConfigError("drive.dbc.files", "needed with profile = \"dbc\": the DBC files "
                                                 "of the drive")
        for key in ("command", "position"):
            if not getattr(self, key):
                raise ConfigError(f"drive.dbc.{key}", "needed with profile = \"dbc\" "
                                                      "(MESSAGE.SIGNAL)")
        for key in ("command_per_rad_s", "position_m_per_unit"):
            if getattr(self, key) is None:
                raise ConfigError(f"drive.dbc.{key}", "needed with profile = \"dbc\": the "
                                                      "signal's unit factor")
        if self.fault and not self.heartbeat:
            raise ConfigError("drive.dbc.fault", "needs drive.dbc.heartbeat: the fault signals "
                                                 "are read from the heartbeat message")

    def resolved(self, base: Path) -> DbcMapping:
        """The files relative to ``base`` (the configuration file's directory)."""
        import dataclasses

        return dataclasses.replace(self, files=tuple(
            str(p if Path(p).is_absolute() else (base / p)) for p in self.files))


@dataclass(frozen=True)
class Cia402Config:
    eds: str = setting(
        "", help="The drive's EDS file (its object dictionary); a path relative to the "
                 "configuration file.", note="needed with profile = \"cia402\"")
    node_id: int = setting(2, help="The drive's CANopen node ID.", range=(1, 127))
    mode: str = setting(
        "csv", help="The mode of operation: csv (cyclic synchronous velocity, 9) or pv (profile "
                    "velocity, 3).", choices=tuple(CIA402_MODES))
    velocity_per_rad_s: float | None = setting(
        None, help="Drive velocity units (target velocity 0x60FF) per rad/s of pump speed.",
        default_doc="none", example=651.899, note="needed with profile = \"cia402\"; not 0")
    position: str = setting(
        "drive", help="Where the piston's position comes from: drive (the position actual value "
                      "0x6064 of the drive) or encoder (the position value 0x6004 of a CiA 406 "
                      "encoder node, [drive.encoder]).", choices=("drive", "encoder"))
    position_m_per_unit: float | None = setting(
        None, help="Metres of piston travel per unit of the position (0x6064, or the "
                   "encoder's 0x6004).",
        default_doc="none", example=1e-6, note="needed with profile = \"cia402\"; not 0")
    position_offset_m: float = setting(
        0.0, help="The position [m] at the reading's zero, subtracted (an encoder counting "
                  "from one end of the stroke: its distance to mid-stroke).")
    heartbeat_timeout_s: float = setting(
        0.1, help="How long the drive's heartbeat may be silent while controlling [s]; the "
                  "drive is set to produce it at a quarter of this.", range=(0.004, 1.0))
    sync: bool = setting(
        True, help="The gateway produces SYNC every period, before the RPDO, and the drive "
                   "answers each with its TPDO (else the TPDO comes on the drive's own timer, "
                   "every period).")
    sdo_timeout_s: float = setting(
        0.5, help="How long each start-up step (an SDO transfer, the boot-up, a state of the "
                  "CiA 402 state machine) may take [s].", range=(0.01, 10.0))

    def __post_init__(self) -> None:
        require_choice("drive.cia402.mode", self.mode, tuple(CIA402_MODES))
        require_choice("drive.cia402.position", self.position, ("drive", "encoder"))
        if not math.isfinite(self.position_offset_m):
            raise ConfigError("drive.cia402.position_offset_m",
                              f"must be a finite number, got {self.position_offset_m!r}")
        if not (isinstance(self.node_id, int) and 1 <= self.node_id <= 127):
            raise ConfigError("drive.cia402.node_id", f"must be 1..127, got {self.node_id!r}")
        for key in ("velocity_per_rad_s", "position_m_per_unit"):
            value = getattr(self, key)
            if value is not None and not (math.isfinite(value) and value != 0.0):
                raise ConfigError(f"drive.cia402.{key}", f"must be a finite number other than "
                                                         f"0, got {value!r}")
        if not 0.004 <= self.heartbeat_timeout_s <= 1.0:
            raise ConfigError("drive.cia402.heartbeat_timeout_s",
                              f"must lie in 0.004..1 s, got {self.heartbeat_timeout_s!r}")
        if not 0.01 <= self.sdo_timeout_s <= 10.0:
            raise ConfigError("drive.cia402.sdo_timeout_s",
                              f"must lie in 0.01..10 s, got {self.sdo_timeout_s!r}")

    def require_complete(self) -> None:
        if not self.eds:
            raise ConfigError("drive.cia402.eds", "needed with profile = \"cia402\": the "
                                                  "drive's EDS file")
        for key in ("velocity_per_rad_s", "position_m_per_unit"):
            if getattr(self, key) is None:
                raise ConfigError(f"drive.cia402.{key}", "needed with profile = \"cia402\": "
                                                         "the object's unit factor")

    def resolved(self, base: Path) -> Cia402Config:
        import dataclasses

        if not self.eds or Path(self.eds).is_absolute():
            return self
        return dataclasses.replace(self, eds=str(base / self.eds))


@dataclass(frozen=True)
class EncoderNodeConfig:
    eds: str = setting(
        "", help="The encoder node's EDS file; a path relative to the configuration file.",
        note="needed with drive.cia402.position = \"encoder\"")
    node_id: int = setting(3, help="The encoder's CANopen node ID.", range=(1, 127))

    def __post_init__(self) -> None:
        if not (isinstance(self.node_id, int) and 1 <= self.node_id <= 127):
            raise ConfigError("drive.encoder.node_id", f"must be 1..127, got {self.node_id!r}")

    def resolved(self, base: Path) -> EncoderNodeConfig:
        import dataclasses

        if not self.eds or Path(self.eds).is_absolute():
            return self
        return dataclasses.replace(self, eds=str(base / self.eds))


@dataclass(frozen=True)
class DriveProfileConfig:
    profile: str = setting(
        "eha", help="The drive's protocol: eha (the simulated EHA drive's, dbc/eha.dbc with "
                    "E2E on every frame), dbc (any drive described by DBC files, [drive.dbc]) "
                    "or cia402 (a CANopen drive, [drive.cia402]); docs/drives.md.",
        choices=PROFILES)
    dbc: DbcMapping = setting(
        factory=DbcMapping, help="The mapping of profile = \"dbc\": which messages and signals "
                                 "carry the setpoint, the position and the drive's state.")
    cia402: Cia402Config = setting(
        factory=Cia402Config, help="The CANopen drive of profile = \"cia402\" (CiA 402 "
                                   "velocity modes, through the canopen library).")
    encoder: EncoderNodeConfig = setting(
        factory=EncoderNodeConfig, help="The CiA 406 encoder node of drive.cia402.position = "
                                        "\"encoder\": the piston's position from a node of "
                                        "its own.")

    def __post_init__(self) -> None:
        require_choice("drive.profile", self.profile, PROFILES)
        if self.profile == "dbc":
            self.dbc.require_complete()
        if self.profile == "cia402":
            self.cia402.require_complete()
            if self.cia402.position == "encoder":
                if not self.encoder.eds:
                    raise ConfigError("drive.encoder.eds", "needed with drive.cia402.position "
                                                           "= \"encoder\": the encoder's EDS")
                if self.encoder.node_id == self.cia402.node_id:
                    raise ConfigError("drive.encoder.node_id", f"{self.encoder.node_id} is the "
                                                               "drive's node ID too")
