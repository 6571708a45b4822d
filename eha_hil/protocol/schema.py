"""The DBC schema (``dbc/eha.dbc``): loading, its contract with the code, axis identifiers."""

from __future__ import annotations

import hashlib
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import cantools
from cantools.database.can import Message

from eha_hil.config import ConfigError
from eha_hil.memo import Memo
from eha_hil.safety.states import DriveFault, DriveState, FaultCode, GatewayState

MESSAGES = ("EHA_SPEED_CMD", "EHA_ENCODER", "EHA_DRIVE_STATUS", "EHA_GW_STATUS", "EHA_RESET_REQ")
MAX_AXES = 16
# The values of each role's frame, in the order the gateway and the simulated drive pass them
# (a codec's frame_fields): the EHA messages' signals, and what a drive profile's codecs of
# those roles decode to and encode from (eha_hil.drives).
COMMAND_FIELDS = ("Enable", "MotorSpeedCmd", "GwCycle")
ENCODER_FIELDS = ("EncoderStatus", "Position", "SampleTime", "SampleSeq")
STATUS_FIELDS = ("DriveState", "DriveFault", "MotorSpeed", "PressureA", "PressureB")
# A sample's EncoderStatus of a profile whose sample frame also carries the drive's state (a
# CiA 402 TPDO's statusword): the drive reports a fault (DriveFaultName says which), which the
# gateway takes as the drive status's DRIVE_FAULT
DRIVE_FAULT_IN_SAMPLE = 0x80
# Value tables that the code relies on: (message, signal, enum).
CONTRACT_TABLES = (("EHA_GW_STATUS", "GwState", GatewayState),
                   ("EHA_GW_STATUS", "ActiveFault", FaultCode),
                   ("EHA_DRIVE_STATUS", "DriveState", DriveState),
                   ("EHA_DRIVE_STATUS", "DriveFault", DriveFault))


def default_dbc_path() -> Path:
    """``$EHA_HIL_DBC``, else the repository's ``dbc/eha.dbc``, else the installed copy."""
    env = os.environ.get("EHA_HIL_DBC")
    if env:
        return Path(env)
    here = Path(__file__).resolve().parents[2] / "dbc" / "eha.dbc"
    if here.exists():
        return here
    return Path(sys.prefix) / "share" / "eha-hil" / "eha.dbc"


@dataclass(frozen=True)
class MessageSpec:
    message: Message
    frame_id: int            # this axis's identifier
    data_ids: tuple[int, ...]  # E2E profile 2 DataIDList, indexed by the alive counter
    cycle_time_s: float | None


@dataclass(frozen=True)
class Schema:
    path: Path
    axis: int
    specs: dict[str, MessageSpec]

    def __getitem__(self, name: str) -> MessageSpec:
        return self.specs[name]

    def ids(self) -> dict[int, str]:
        return {spec.frame_id: name for name, spec in self.specs.items()}


# A schema loaded is read, never changed: a process that opens many runs on one file (the
# tests, a sweep; a lock-step run makes two nodes) parses and checks it once. Keyed on the
# file's bytes (a digest of 10 kB is 1 % of the parse), so that a file changed on disk is
# read and checked anew whatever its time stamps say.
_LOADED: Memo[Schema] = Memo(32)


def load_schema(path: str | Path | None = None, axis: int = 0) -> Schema:
    """Load the DBC strictly and check it against what the code expects."""
    path = Path(path) if path is not None else default_dbc_path()
    if not (0 <= axis < MAX_AXES):
        raise ConfigError("axis", f"must lie in 0..{MAX_AXES - 1}, got {axis}")
    try:
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
    except OSError:
        return _load(path, axis)         # which says what is wrong
    return _LOADED.get((str(path.resolve()), digest, axis), lambda: _load(path, axis))


def _load(path: Path, axis: int) -> Schema:
    try:
        db = cantools.database.load_file(str(path), strict=True)
    except FileNotFoundError:
        raise ConfigError("dbc", f"schema file not found: {path}") from None
    except Exception as err:  # cantools raises several parser error types
        raise ConfigError("dbc", f"{path} does not load: {err}") from None
    specs = {}
    for name in MESSAGES:
        try:
            msg = db.get_message_by_name(name)
        except KeyError:
            raise ConfigError("dbc", f"{path} lacks message {name}") from None
        specs[name] = MessageSpec(msg, msg.frame_id + axis, e2e_data_ids(path, msg),
                                  msg.cycle_time / 1000.0 if msg.cycle_time else None)
    for msg_name, signal, enum in CONTRACT_TABLES:
        choices = {int(k): str(v) for k, v in
                   (specs[msg_name].message.get_signal_by_name(signal).choices or {}).items()}
        expected = {int(m): m.name for m in enum}
        if choices != expected:
            raise ConfigError("dbc", f"{path}: value table {msg_name}.{signal} is {choices}, "
                                     f"the code expects {expected}")
    return Schema(path, axis, specs)


def e2e_data_ids(path: Path, msg: Message) -> tuple[int, ...]:
    attrs = msg.dbc.attributes if msg.dbc else {}
    profile = attrs.get("E2E_Profile")
    if profile is None or profile.value != "P02":
        raise ConfigError("dbc", f"{path}: {msg.name} is not marked E2E_Profile P02")
    raw = attrs.get("E2E_DataIDs")
    try:
        ids = tuple(int(x) for x in raw.value.split(","))
    except (AttributeError, ValueError):
        raise ConfigError("dbc", f"{path}: {msg.name} has no valid E2E_DataIDs list") from None
    if len(ids) != 16 or not all(0 <= i <= 255 for i in ids):
        raise ConfigError("dbc", f"{path}: {msg.name} E2E_DataIDs needs 16 values in 0..255")
    if msg.length != 8 or msg.get_signal_by_name("E2E_CRC").start != 0 or \
            msg.get_signal_by_name("E2E_Counter").start != 8:
        raise ConfigError("dbc", f"{path}: {msg.name} does not follow the profile 2 layout")
    return ids
