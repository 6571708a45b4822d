"""``profile = "dbc"``: a drive described by the user's DBC files, spoken through cantools.

The gateway and the simulated drive speak in the roles of the EHA protocol: a speed command,
an encoder sample, a drive status. Here each role is one of the user's messages:

- the command (``command``): the setpoint signal, scaled by ``command_per_rad_s``, in a message
  sent every period; every other signal at its initial value (a multiplexer included);
- the sample (``position``): the position signal, scaled by ``position_m_per_unit`` less
  ``position_offset_m``, with the sample counter of ``sequence`` where there is one;
- the status (``heartbeat``): its arrival is the drive's heartbeat, and any ``fault`` signal
  not 0 is DRIVE_FAULT, named by the signal's value table.

Each role's codec decodes to, and encodes from, the values the EHA protocol's codec of that role
has (``Position``, ``SampleSeq``, ``DriveState``, ...), so that the gateway's cycle, its
supervisor and the simulated drive run unchanged. What a mapping lacks, the supervisor cannot
watch; :attr:`DbcProtocol.notes` says what is off and why (check-config, the run's JSON and log).
The gateway's own messages (EHA_GW_STATUS, EHA_RESET_REQ of ``dbc/eha.dbc``) stay on the bus
at their identifiers; a mapped message on one of them is refused.

The codecs of the roles are :mod:`eha_hil.drives.codecs`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import can
from cantools.database.can import Database, Message, Signal

from eha_hil.config import ConfigError
from eha_hil.memo import Memo
from eha_hil.protocol.codec import DriveProtocol
from eha_hil.protocol.schema import Schema, e2e_data_ids

from .codecs import (
    CommandCodec,
    DriveGate,
    FrameCodec,
    PositionCodec,
    StatusCodec,
    raw_extent,
)
from .config import DbcFrame, DbcMapping, split_name

_LOADED: Memo[Database] = Memo(16)


def load_database(files: Iterable[str]) -> Database:
    """The files into one database (strict: overlapping signals are refused), each problem a
    ConfigError naming ``drive.dbc.files[i]``. Cached on the files' bytes."""
    files = tuple(files)
    digests = []
    for i, path in enumerate(files):
        try:
            digests.append(hashlib.sha256(Path(path).read_bytes()).hexdigest())
        except OSError as err:
            raise ConfigError(f"drive.dbc.files[{i}]", f"cannot read {path}: "
                                                       f"{err.strerror or err}") from None

    def load() -> Database:
        db = Database(strict=True)
        for i, path in enumerate(files):
            known = {m.frame_id: m.name for m in db.messages}
            try:
                db.add_dbc_file(path)
            except Exception as err:   # cantools raises several parser error types
                raise ConfigError(f"drive.dbc.files[{i}]", f"{path} does not load: "
                                                           f"{err}") from None
            for m in db.messages:
                other = known.get(m.frame_id)
                if other is not None and other != m.name:
                    raise ConfigError(f"drive.dbc.files[{i}]", f"{path}: {m.name} has the "
                                                               f"identifier of {other}")
        return db

    return _LOADED.get((files, tuple(digests)), load)


def _message(db: Database, key: str, name: str) -> Message:
    try:
        return db.get_message_by_name(name)
    except KeyError:
        raise ConfigError(key, f"no message {name!r} in the DBC files") from None


def _signal(db: Database, key: str, dotted: str) -> tuple[Message, Signal]:
    message_name, signal_name = split_name(key, dotted)
    message = _message(db, key, message_name)
    try:
        return message, message.get_signal_by_name(signal_name)
    except KeyError:
        raise ConfigError(key, f"message {message_name} has no signal {signal_name!r} "
                               f"(it has {', '.join(s.name for s in message.signals)})") from None


class _Ignored:
    """A message of the user's files that no role consumes: its frames are ignored, not
    rejected as unknown."""

    def __init__(self, message: Message):
        self.message = message
        self.name = message.name
        self.frame_id = message.frame_id


class DbcProtocol(DriveProtocol):
    """The codecs of a DBC mapping by role, beside the gateway's own messages of ``schema``."""

    has_sample_stamp = False
    has_pressures = False

    def __init__(self, schema: Schema, mapping: DbcMapping, w_max: float | None = None):
        problems = mapping_problems(mapping, schema, w_max)
        if problems:
            raise problems[0]
        self.schema = schema
        self.mapping = mapping
        self.database = db = load_database(mapping.files)
        e2e = mapping.e2e == "dbc"
        self.has_e2e = e2e
        ids = (lambda m: e2e_data_ids(Path(mapping.files[0]), m)) if e2e else (lambda m: None)
        msg, sig = _signal(db, "drive.dbc.command", mapping.command)
        self.speed_cmd = CommandCodec(msg, sig, mapping.command_per_rad_s, e2e, ids(msg))
        msg, sig = _signal(db, "drive.dbc.position", mapping.position)
        seq = _signal(db, "drive.dbc.sequence", mapping.sequence)[1] if mapping.sequence else None
        self.encoder = PositionCodec(msg, sig, mapping.position_m_per_unit,
                                     mapping.position_offset_m, seq, e2e, ids(msg))
        self.drive_status = None
        if mapping.heartbeat:
            msg = _message(db, "drive.dbc.heartbeat", mapping.heartbeat)
            faults = [_signal(db, f"drive.dbc.fault[{i}]", f)[1]
                      for i, f in enumerate(mapping.fault)]
            self.drive_status = StatusCodec(msg, faults, e2e, ids(msg))
        own = _own_codecs(schema)
        self.gw_status, self.reset_req = own["EHA_GW_STATUS"], own["EHA_RESET_REQ"]
        self.codecs = {"EHA_SPEED_CMD": self.speed_cmd, "EHA_ENCODER": self.encoder,
                       **({"EHA_DRIVE_STATUS": self.drive_status} if self.drive_status else {}),
                       **own}
        def frames(kind: str, specs: tuple[DbcFrame, ...]) -> tuple[FrameCodec, ...]:
            out = []
            for i, spec in enumerate(specs):
                msg = _message(db, f"drive.dbc.{kind}[{i}].message", spec.message)
                out.append(FrameCodec(msg, spec, f"drive.dbc.{kind}[{i}]", e2e, ids(msg)))
            return tuple(out)

        self.on_arm = frames("on_arm", mapping.on_arm)
        self.on_stop = frames("on_stop", mapping.on_stop)
        # every identifier of the files is known (ignored unless a role consumes it)
        self.by_id = {m.frame_id: _Ignored(m) for m in db.messages if not m.is_extended_frame}
        self.by_id_extended = {m.frame_id: _Ignored(m) for m in db.messages
                               if m.is_extended_frame}
        for codec in self.codecs.values():
            (self.by_id_extended if getattr(codec, "is_extended", False)
             else self.by_id)[codec.frame_id] = codec
        self.status_timeout_s = mapping.heartbeat_timeout_s if mapping.heartbeat else None
        # the heartbeat's period as the DBC gives it (GenMsgCycleTime), for the simulated drive
        cycle_ms = self.drive_status.message.cycle_time if self.drive_status else None
        self.drive_status_period_s = cycle_ms / 1000.0 if cycle_ms else None
        self.notes = capability_notes(mapping)

    def decode_messages(self) -> list:
        """Every message of the files, and the gateway's own."""
        return [*self.database.messages, self.gw_status.message, self.reset_req.message]

    def receive_filters(self, names: Iterable[str]) -> list[tuple[int, bool]]:
        """(identifier, extended) of the messages a node consuming ``names`` receives: the
        drive's side (the command) also the on_arm and on_stop frames."""
        names = list(names)
        codecs = [self.codecs[n] for n in names if n in self.codecs]
        if "EHA_SPEED_CMD" in names:
            codecs += [*self.on_arm, *self.on_stop]
        return sorted({(c.frame_id, getattr(c, "is_extended", False)) for c in codecs})

    def speed_limit(self) -> float:
        """The largest speed [rad/s] the command can carry either way."""
        return self.speed_cmd.speed_limit

    def arm_frames(self, timestamp: float) -> list[can.Message]:
        return [c.frame(timestamp) for c in self.on_arm]

    def stop_frames(self, timestamp: float) -> list[can.Message]:
        return [c.frame(timestamp) for c in self.on_stop]

    def drive_gate(self, send=None) -> DriveGate:
        """The simulated drive's gate of on_arm and on_stop."""
        return DriveGate(self.on_arm, self.on_stop)


def _own_codecs(schema: Schema) -> dict:
    from eha_hil.protocol.codec import MessageCodec

    return {name: MessageCodec(schema[name]) for name in ("EHA_GW_STATUS", "EHA_RESET_REQ")}


def capability_notes(mapping: DbcMapping) -> list[str]:
    """What the supervisor cannot do with this mapping, one line each."""
    notes = ["pressure witness off: no pressure signals in the mapping",
             "sample age from receive times: the position frames carry no sample time"]
    if not mapping.sequence and mapping.e2e != "dbc":
        notes.append("replay check off: no sequence signal (drive.dbc.sequence) and no E2E "
                     "counter; every position frame counts as a new sample")
    if not mapping.heartbeat:
        notes.append("drive status watch off: no heartbeat message (drive.dbc.heartbeat); "
                     "only the position's timeout stops the motor when the drive falls silent")
    if not mapping.fault:
        notes.append("drive fault report off: no fault signals (drive.dbc.fault)")
    if mapping.e2e == "none":
        notes.append("end-to-end protection off (drive.dbc.e2e = \"none\"): a corrupted frame "
                     "is caught by the CAN CRC and the signals' ranges only")
    return notes


def mapping_problems(mapping: DbcMapping, schema: Schema, w_max: float | None = None
                     ) -> list[ConfigError]:
    """Every problem of a mapping against its files, one per key (check-config lists them,
    a run refuses on the first): a file that does not load, a message or signal that is not
    in the files, a command range that cannot carry ``w_max``, an identifier of the gateway's
    own, a signal of the wrong message."""
    try:
        db = load_database(mapping.files)
    except ConfigError as err:
        return [err]
    problems: list[ConfigError] = []

    def check(fn: Callable[[], Any]) -> Any:
        try:
            return fn()
        except ConfigError as err:
            problems.append(err)
            return None

    command = check(lambda: _signal(db, "drive.dbc.command", mapping.command))
    position = check(lambda: _signal(db, "drive.dbc.position", mapping.position))
    sequence = (check(lambda: _signal(db, "drive.dbc.sequence", mapping.sequence))
                if mapping.sequence else None)
    heartbeat = (check(lambda: _message(db, "drive.dbc.heartbeat", mapping.heartbeat))
                 if mapping.heartbeat else None)
    faults = [check(lambda i=i, f=f: _signal(db, f"drive.dbc.fault[{i}]", f))
              for i, f in enumerate(mapping.fault)]
    if command is not None and w_max is not None:
        lo, hi = raw_extent(command[1])
        need = w_max * abs(mapping.command_per_rad_s)
        if min(-lo, hi) < need * (1 - 1e-9):
            problems.append(ConfigError(
                "drive.dbc.command", f"{mapping.command} carries {lo:g}..{hi:g}: "
                f"+-{min(-lo, hi) / abs(mapping.command_per_rad_s):g} rad/s, short of the speed "
                f"limit limits.w_max = {w_max:g} rad/s (+-{need:g} signal units)"))
    if command is not None and position is not None and command[0] is position[0]:
        problems.append(ConfigError("drive.dbc.position", f"{position[0].name} is the command's "
                                    "message: the gateway sends it, the drive sends the position"))
    if sequence is not None and position is not None and sequence[0] is not position[0]:
        problems.append(ConfigError("drive.dbc.sequence", f"{mapping.sequence} is not in the "
                                    f"position's message {position[0].name}"))
    if sequence is not None and sequence[1].is_float:
        problems.append(ConfigError("drive.dbc.sequence", f"{mapping.sequence} is a float "
                                    "signal; a sample counter is an integer"))
    if heartbeat is not None:
        for other, key in ((command, "command"), (position, "position")):
            if other is not None and other[0] is heartbeat:
                problems.append(ConfigError("drive.dbc.heartbeat", f"{heartbeat.name} is the "
                                            f"{key}'s message; the heartbeat is a message of "
                                            "its own"))
        for i, fault in enumerate(faults):
            if fault is not None and fault[0] is not heartbeat:
                problems.append(ConfigError(f"drive.dbc.fault[{i}]", f"{mapping.fault[i]} is not "
                                            f"in the heartbeat message {heartbeat.name}"))
    for kind, frames in (("on_arm", mapping.on_arm), ("on_stop", mapping.on_stop)):
        for i, spec in enumerate(frames):
            key = f"drive.dbc.{kind}[{i}]"
            message = check(lambda key=key, spec=spec: _message(db, f"{key}.message",
                                                                 spec.message))
            if message is not None:
                check(lambda message=message, spec=spec, key=key: FrameCodec(
                    message, spec, key, False, None))
    own = {schema[n].frame_id: n for n in ("EHA_GW_STATUS", "EHA_RESET_REQ")}
    for key, item in (("command", command), ("position", position),
                      ("heartbeat", (heartbeat,) if heartbeat is not None else None)):
        if item is not None and not item[0].is_extended_frame and item[0].frame_id in own:
            problems.append(ConfigError(f"drive.dbc.{key}", f"{item[0].name} has the identifier "
                                        f"0x{item[0].frame_id:X} of the gateway's own "
                                        f"{own[item[0].frame_id]} (axis {schema.axis}); move "
                                        "the axis ([gateway] axis)"))
    if mapping.e2e == "dbc":
        for key, item in (("command", command), ("position", position),
                          ("heartbeat", (heartbeat,) if heartbeat is not None else None)):
            if item is not None:
                check(lambda key=key, item=item: _e2e_ids(key, mapping, item[0]))
    return problems


def _e2e_ids(key: str, mapping: DbcMapping, message: Message) -> tuple[int, ...]:
    try:
        return e2e_data_ids(Path(mapping.files[0]), message)
    except ConfigError as err:
        raise ConfigError(f"drive.dbc.{key}", f"e2e = \"dbc\": {err.reason}") from None

