"""``profile = "cia402"``: a CANopen drive in a CiA 402 velocity mode, through ``canopen``.

**Start-up** (before the loop, :mod:`eha_hil.drives.canopen_master`), as a CANopen master
does, each step bounded by ``sdo_timeout_s``: NMT reset and the boot-up; by SDO, from the
objects' indices (vendors name them differently), RPDO1 = controlword 0x6040 + target
velocity 0x60FF and TPDO1 = statusword 0x6041 + position actual value 0x6064, both synchronous
with ``sync`` (else on the drive's event timer), the drive's heartbeat producer 0x1017, the
mode of operation 0x6060; NMT operational; then the CiA 402 state machine walked to Operation
Enabled through 0x6040, each state confirmed in 0x6041. A failure is a ConfigError naming the
node, the object and the SDO abort code (exit 2).

**Every period** the gateway sends SYNC (with ``sync``) and RPDO1: controlword 0x0F (enable
operation) and the target velocity while it enables, 0x07 (disable operation) and 0 otherwise.
It arms with 0x80, 0x06, 0x07, 0x0F (fault reset, shutdown, switch on, enable operation: from
any state to Operation Enabled, a fault reset included) and stops with 0x07 at zero velocity.
TPDO1 is the sample; its statusword in Fault, or leaving Operation Enabled while the gateway
controls, is DRIVE_FAULT. The heartbeat (0x700 + node) is the drive's status: a node that is
not operational is DRIVE_FAULT, a silent one DRIVE_STATUS_TIMEOUT. An EMCY frame (0x80 + node)
is DRIVE_FAULT with its error code and register.

**An encoder node** (``position = "encoder"``, ``[drive.encoder]``): a CiA 406 node of its own,
reset, its TPDO1 mapped to the position value 0x6004 and started with the drive; its TPDO1 is
the sample, the drive's TPDO1 a status report (its statusword) every period.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

import can

from eha_hil.protocol.codec import DriveProtocol, Frame, MessageCodec, Rejection
from eha_hil.protocol.schema import (
    COMMAND_FIELDS,
    DRIVE_FAULT_IN_SAMPLE,
    ENCODER_FIELDS,
    STATUS_FIELDS,
    Schema,
)
from eha_hil.safety.states import DriveState

from .canopen_master import start_up
from .canopen_objects import (
    DISABLE_OPERATION,
    ENABLE_OPERATION,
    FAULT_RESET,
    NMT_NAMES,
    NMT_OPERATIONAL,
    SHUTDOWN,
    STATUSWORD_FAULT,
    SWITCH_ON,
    SYNC_ID,
    require_canopen,
    state_of,
)
from .config import Cia402Config, EncoderNodeConfig

_READY, _FAULT = int(DriveState.READY), int(DriveState.FAULT)
_RPDO = struct.Struct("<Hi")
_TPDO = struct.Struct("<Hi")
_ENCODER_TPDO = struct.Struct("<I")


class _Codec:
    alive_counter = False
    is_extended = False

    def __init__(self, name: str, frame_id: int, length: int):
        self.name = name
        self.frame_id = frame_id
        self.length = length

    def crc(self, payload: bytes | bytearray, counter: int) -> int:
        """(CANopen has no end-to-end CRC: an injected counter fault changes no CRC.)"""
        return payload[0]

    def frame_of(self, data: bytes, timestamp: float) -> can.Message:
        return Frame.standard(self.frame_id, data, timestamp)


class RpdoCodec(_Codec):
    """RPDO1: controlword and target velocity (``frame_fields`` as the EHA command's)."""

    fields = COMMAND_FIELDS

    def __init__(self, node_id: int, per_rad_s: float):
        super().__init__("RPDO1", 0x200 + node_id, _RPDO.size)
        self.per_rad_s = per_rad_s
        self.speed_limit = 2 ** 31 / abs(per_rad_s)

    def frame_fields(self, timestamp: float, enable: int, speed: float, cycle: int
                     ) -> can.Message:
        if enable:
            return self.frame_of(_RPDO.pack(ENABLE_OPERATION, round(speed * self.per_rad_s)),
                                 timestamp)
        return self.frame_of(_RPDO.pack(DISABLE_OPERATION, 0), timestamp)

    def controlword(self, word: int, timestamp: float) -> can.Message:
        return self.frame_of(_RPDO.pack(word, 0), timestamp)

    def decode(self, data: bytes | bytearray) -> dict[str, Any] | Rejection:
        if len(data) != self.length:
            return Rejection.WRONG_DLC
        word, velocity = _RPDO.unpack(data)
        return {"Enable": int(word & 0x0F == ENABLE_OPERATION), "Controlword": word,
                "MotorSpeedCmd": velocity / self.per_rad_s, "GwCycle": 0}


class StatuswordWatch:
    """What a statusword says of the drive: Fault, or Operation Enabled left without one (safe
    torque off, a quick stop from the drive's panel: its motor no longer follows the command).
    Either is a fault while the gateway controls; the supervisor ignores it otherwise (the
    gateway's own stop leaves Operation Enabled too)."""

    def __init__(self):
        self._enabled = False       # Operation Enabled seen since it was last left

    def fault(self, word: int) -> str | None:
        state = state_of(word)
        if word & STATUSWORD_FAULT and state == "FAULT":
            return f"statusword 0x{word:04X}: the drive is in Fault"
        if state == "OPERATION ENABLED":
            self._enabled = True
        elif self._enabled:
            self._enabled = False
            return f"statusword 0x{word:04X}: the drive left Operation Enabled ({state})"
        return None


class TpdoCodec(_Codec):
    """TPDO1: statusword and position actual value, decoded as the EHA sample. It carries no
    counter: every frame is the next sample (``SampleSeq`` counts them)."""

    fields = ENCODER_FIELDS

    def __init__(self, node_id: int, m_per_unit: float, offset_m: float = 0.0):
        super().__init__("TPDO1", 0x180 + node_id, _TPDO.size)
        self.m_per_unit = m_per_unit
        self.offset_m = offset_m
        self._seq = 0
        self._watch = StatuswordWatch()
        self.statusword: Callable[[], int] = lambda: 0x0237   # the simulated drive's, when

    def decode(self, data: bytes | bytearray) -> dict[str, Any] | Rejection:
        if len(data) != self.length:
            return Rejection.WRONG_DLC
        word, position = _TPDO.unpack(data)
        self._seq = seq = (self._seq + 1) & 0xFF
        values = {"EncoderStatus": 0, "Position": position * self.m_per_unit - self.offset_m,
                  "SampleTime": 0, "SampleSeq": seq, "E2E_Counter": seq & 0x0F}
        fault = self._watch.fault(word)
        if fault is not None:
            values["EncoderStatus"] = DRIVE_FAULT_IN_SAMPLE
            values["DriveFaultName"] = fault
        return values

    def frame_fields(self, timestamp: float, status: int, position: float, stamp: int,
                     seq: int) -> can.Message:
        units = max(-2 ** 31, min(2 ** 31 - 1,
                                  round((position + self.offset_m) / self.m_per_unit)))
        return self.frame_of(_TPDO.pack(self.statusword(), units), timestamp)


class EncoderTpdoCodec(_Codec):
    """A CiA 406 encoder's TPDO1: the position value 0x6004 (UNSIGNED32), decoded as the EHA
    sample; like the drive's TPDO, no counter."""

    fields = ENCODER_FIELDS

    def __init__(self, node_id: int, m_per_unit: float, offset_m: float):
        super().__init__("TPDO1 of the encoder", 0x180 + node_id, _ENCODER_TPDO.size)
        self.m_per_unit = m_per_unit
        self.offset_m = offset_m
        self._seq = 0

    def decode(self, data: bytes | bytearray) -> dict[str, Any] | Rejection:
        if len(data) != self.length:
            return Rejection.WRONG_DLC
        (units,) = _ENCODER_TPDO.unpack(data)
        self._seq = seq = (self._seq + 1) & 0xFF
        return {"EncoderStatus": 0, "Position": units * self.m_per_unit - self.offset_m,
                "SampleTime": 0, "SampleSeq": seq, "E2E_Counter": seq & 0x0F}

    def frame_fields(self, timestamp: float, status: int, position: float, stamp: int,
                     seq: int) -> can.Message:
        units = max(0, min(2 ** 32 - 1, round((position + self.offset_m) / self.m_per_unit)))
        return self.frame_of(_ENCODER_TPDO.pack(units), timestamp)


class DriveTpdoStatusCodec(TpdoCodec):
    """The drive's TPDO1 where the position comes from an encoder node: its statusword is a
    status report (as the heartbeat and EMCY are), every period."""

    fields = STATUS_FIELDS

    def decode(self, data: bytes | bytearray) -> dict[str, Any] | Rejection:
        if len(data) != self.length:
            return Rejection.WRONG_DLC
        word = struct.unpack_from("<H", data)[0]
        out = {"DriveState": _READY, "DriveFault": 0, "MotorSpeed": float("nan"),
               "PressureA": float("nan"), "PressureB": float("nan"), "E2E_Counter": 0}
        fault = self._watch.fault(word)
        if fault is not None:
            out["DriveState"], out["DriveFault"], out["DriveFaultName"] = _FAULT, word, fault
        return out


class HeartbeatCodec(_Codec):
    """The drive's heartbeat (0x700 + node): its NMT state; not operational is a fault."""

    fields = STATUS_FIELDS

    def __init__(self, node_id: int):
        super().__init__("heartbeat", 0x700 + node_id, 1)
        self.node_id = node_id
        self.nmt_state: Callable[[], int] = lambda: NMT_OPERATIONAL   # the simulated drive's

    def decode(self, data: bytes | bytearray) -> dict[str, Any] | Rejection:
        if len(data) != 1:
            return Rejection.WRONG_DLC
        state = data[0] & 0x7F
        out = {"DriveState": _READY, "DriveFault": 0, "MotorSpeed": float("nan"),
               "PressureA": float("nan"), "PressureB": float("nan"), "E2E_Counter": 0}
        if state != NMT_OPERATIONAL:
            out["DriveState"], out["DriveFault"] = _FAULT, state
            out["DriveFaultName"] = (f"node {self.node_id} is "
                                     f"{NMT_NAMES.get(state, f'in NMT state 0x{state:02X}')}")
        return out

    def frame_fields(self, timestamp: float, *_unused) -> can.Message:
        return self.frame_of(bytes([self.nmt_state()]), timestamp)


class EmcyCodec(_Codec):
    """The drive's EMCY (0x80 + node): error code, error register, 5 manufacturer bytes."""

    def __init__(self, node_id: int):
        super().__init__("EMCY", 0x80 + node_id, 8)
        self.node_id = node_id

    def decode(self, data: bytes | bytearray) -> dict[str, Any] | Rejection:
        if len(data) != 8:
            return Rejection.WRONG_DLC
        code, register = struct.unpack_from("<HB", data)
        out = {"DriveState": _READY if code == 0 else _FAULT, "DriveFault": code,
               "MotorSpeed": float("nan"), "PressureA": float("nan"),
               "PressureB": float("nan"), "E2E_Counter": 0}
        if code:
            out["DriveFaultName"] = (f"EMCY of node {self.node_id}: error code 0x{code:04X}, "
                                     f"error register 0x{register:02X}")
        return out

    def frame(self, code: int, register: int, timestamp: float) -> can.Message:
        return self.frame_of(struct.pack("<HB5x", code, register), timestamp)


class Cia402Protocol(DriveProtocol):
    """The codecs of a CiA 402 drive by role, beside the gateway's own messages of ``schema``."""

    has_sample_stamp = False
    has_pressures = False
    has_e2e = False

    def __init__(self, schema: Schema, cfg: Cia402Config,
                 encoder: EncoderNodeConfig | None = None):
        cfg.require_complete()
        require_canopen()
        self.schema = schema
        self.cfg = cfg
        node = cfg.node_id
        # the encoder node of position = "encoder" (None: the drive's own position)
        self.encoder_cfg = encoder if cfg.position == "encoder" else None
        self.speed_cmd = RpdoCodec(node, cfg.velocity_per_rad_s)
        self.drive_tpdo: DriveTpdoStatusCodec | None = None
        if self.encoder_cfg is None:
            self.encoder = TpdoCodec(node, cfg.position_m_per_unit, cfg.position_offset_m)
        else:
            self.encoder = EncoderTpdoCodec(self.encoder_cfg.node_id, cfg.position_m_per_unit,
                                            cfg.position_offset_m)
            self.drive_tpdo = DriveTpdoStatusCodec(node, cfg.position_m_per_unit)
        self.drive_status = HeartbeatCodec(node)
        self.emcy = EmcyCodec(node)
        self.gw_status = MessageCodec(schema["EHA_GW_STATUS"])
        self.reset_req = MessageCodec(schema["EHA_RESET_REQ"])
        self.codecs = {"EHA_SPEED_CMD": self.speed_cmd, "EHA_ENCODER": self.encoder,
                       "EHA_DRIVE_STATUS": self.drive_status, "EHA_GW_STATUS": self.gw_status,
                       "EHA_RESET_REQ": self.reset_req}
        # further codecs of a role: the EMCY is a status report as the heartbeat is, and so is
        # the drive's TPDO where the sample is the encoder's
        status = (self.emcy,) if self.drive_tpdo is None else (self.emcy, self.drive_tpdo)
        self.more_codecs = {"EHA_DRIVE_STATUS": status}
        self.more_cyclic = () if self.drive_tpdo is None else (("drive TPDO1", self.drive_tpdo),)
        # every identifier of the nodes' services is known (SDO answers, NMT, SYNC)
        self.by_id = {c.frame_id: c for c in (*self.codecs.values(), *status)}
        services = [SYNC_ID, 0x000, 0x580 + node, 0x600 + node]
        if self.encoder_cfg is not None:
            e = self.encoder_cfg.node_id
            services += [0x80 + e, 0x580 + e, 0x600 + e, 0x700 + e]
        for fid in services:
            self.by_id.setdefault(fid, _Known(fid))
        self.status_timeout_s = cfg.heartbeat_timeout_s
        self.heartbeat_ms = max(1, round(cfg.heartbeat_timeout_s * 1000 / 4))
        self.drive_status_period_s = self.heartbeat_ms / 1000.0
        self.samples_on_sync = cfg.sync
        self.notes = (
            "pressure witness off: no pressure signals in a CiA 402 drive's PDOs",
            "sample age from receive times: the TPDO carries no sample time",
            "replay check off: the TPDO carries no sample counter; every TPDO counts as a new "
            "sample",
            "end-to-end protection off: CANopen has none; the CAN CRC and the frame length "
            "remain")

    def decode_messages(self) -> list:
        """The node's frames as cantools messages, from the PDO mappings the start-up writes
        (``eha-hil log --export-dbc`` writes them out as a DBC), and the gateway's own."""
        return [*cia402_messages(self.cfg, self.encoder_cfg), self.gw_status.message,
                self.reset_req.message]

    def receive_filters(self, names) -> list[tuple[int, bool]]:
        """The gateway's side also the EMCY, the drive's TPDO and the SDO answers; the
        drive's the SYNC, the NMT commands and the SDO requests (of the encoder node too)."""
        names = list(names)
        ids = set(self.ids_of(names))
        nodes = [self.cfg.node_id] + ([self.encoder_cfg.node_id] if self.encoder_cfg else [])
        if "EHA_ENCODER" in names:
            ids |= {c.frame_id for c in self.more_codecs["EHA_DRIVE_STATUS"]}
            ids |= {0x580 + n for n in nodes} | {0x700 + n for n in nodes[1:]}
        if "EHA_SPEED_CMD" in names:
            ids |= {SYNC_ID, 0x000} | {0x600 + n for n in nodes}
        return sorted((i, False) for i in ids)

    def speed_limit(self) -> float:
        return self.speed_cmd.speed_limit

    def sync_frame(self, timestamp: float) -> can.Message | None:
        return Frame.standard(SYNC_ID, b"", timestamp) if self.cfg.sync else None

    def arm_frames(self, timestamp: float) -> list[can.Message]:
        return [self.speed_cmd.controlword(w, timestamp)
                for w in (FAULT_RESET, SHUTDOWN, SWITCH_ON, ENABLE_OPERATION)]

    def stop_frames(self, timestamp: float) -> list[can.Message]:
        return [self.speed_cmd.controlword(DISABLE_OPERATION, timestamp)]

    def start_up(self, bus: can.BusABC) -> None:
        """The start-up of the module docstring, on ``bus`` (its frames are the start-up's
        alone while it runs)."""
        start_up(bus, self.cfg, self.heartbeat_ms, self.encoder_cfg)


def cia402_messages(cfg: Cia402Config, encoder: EncoderNodeConfig | None = None) -> list:
    """NMT, SYNC, EMCY, TPDO1, RPDO1, the SDO pair and the heartbeat of node ``cfg.node_id``
    (and of the encoder node: its TPDO1, SDO and heartbeat) as cantools messages, position and
    velocity in the gateway's units (m, rad/s)."""
    from collections import OrderedDict

    from cantools.database.can import Message, Signal
    from cantools.database.conversion import BaseConversion

    def sig(name, start, bits, signed=False, scale=1.0, unit=None, choices=None):
        conv = BaseConversion.factory(scale=scale, offset=0,
                                      choices=OrderedDict(choices) if choices else None)
        return Signal(name, start, bits, is_signed=signed, conversion=conv, unit=unit)

    n = cfg.node_id
    sdo = [sig("Command", 0, 8), sig("Index", 8, 16), sig("Subindex", 24, 8),
           sig("Data", 32, 32)]
    nmt = {0x01: "start", 0x02: "stop", 0x80: "pre-operational", 0x81: "reset node",
           0x82: "reset communication"}
    specs = [
        (0x000, "NMT", 2, [sig("Command", 0, 8, choices=nmt), sig("Node", 8, 8)]),
        (SYNC_ID, "SYNC", 0, []),
        (0x080 + n, f"EMCY_node{n}", 8, [sig("ErrorCode", 0, 16), sig("ErrorRegister", 16, 8),
                                         sig("VendorData", 24, 40)]),
        (0x180 + n, f"TPDO1_node{n}", 6,
         [sig("Statusword", 0, 16),
          Signal("PositionActualValue", 16, 32, is_signed=True, unit="m",
                 conversion=BaseConversion.factory(scale=cfg.position_m_per_unit,
                                                   offset=-cfg.position_offset_m))]),
        (0x200 + n, f"RPDO1_node{n}", 6,
         [sig("Controlword", 0, 16),
          sig("TargetVelocity", 16, 32, True, 1.0 / cfg.velocity_per_rad_s, "rad/s")]),
        (0x580 + n, f"SDO_TX_node{n}", 8, sdo),
        (0x600 + n, f"SDO_RX_node{n}", 8, [Signal(s.name, s.start, s.length) for s in sdo]),
        (0x700 + n, f"HEARTBEAT_node{n}", 1, [sig("NmtState", 0, 8, choices=NMT_NAMES)]),
    ]
    if encoder is not None:
        e = encoder.node_id
        position = Signal("PositionValue", 0, 32, conversion=BaseConversion.factory(
            scale=cfg.position_m_per_unit, offset=-cfg.position_offset_m), unit="m")
        specs += [
            (0x180 + e, f"TPDO1_node{e}", 4, [position]),
            (0x580 + e, f"SDO_TX_node{e}", 8, [Signal(s.name, s.start, s.length) for s in sdo]),
            (0x600 + e, f"SDO_RX_node{e}", 8, [Signal(s.name, s.start, s.length) for s in sdo]),
            (0x700 + e, f"HEARTBEAT_node{e}", 1, [sig("NmtState", 0, 8, choices=NMT_NAMES)]),
        ]
    return [Message(fid, name, length, signals, strict=True)
            for fid, name, length, signals in specs]


class _Known:
    """A CANopen service's identifier (SDO, NMT, SYNC): ignored by the roles, not unknown."""

    def __init__(self, frame_id: int):
        self.frame_id = frame_id
        self.name = f"0x{frame_id:03X}"
