"""``profile = "cia402"``: a CANopen drive in a CiA 402 velocity mode, through ``canopen``.

**Start-up** (:func:`start_up`, before the loop), as a CANopen master does, each step bounded
by ``sdo_timeout_s``: NMT reset and the boot-up; by SDO, from the objects' indices (vendors
name them differently), RPDO1 = controlword 0x6040 + target velocity 0x60FF and TPDO1 =
statusword 0x6041 + position actual value 0x6064, both synchronous with ``sync`` (else on the
drive's event timer), the drive's heartbeat producer 0x1017, the mode of operation 0x6060;
NMT operational; then the CiA 402 state machine walked to Operation Enabled through 0x6040,
each state confirmed in 0x6041. A failure is a ConfigError naming the node, the object and the
SDO abort code (exit 2).

**Every period** the gateway sends SYNC (with ``sync``) and RPDO1: controlword 0x0F (enable
operation) and the target velocity while it enables, 0x07 (disable operation) and 0 otherwise.
It arms with 0x80, 0x06, 0x07, 0x0F (fault reset, shutdown, switch on, enable operation: from
any state to Operation Enabled, a fault reset included) and stops with 0x07 at zero velocity.
TPDO1 is the sample; its statusword's fault bit is DRIVE_FAULT. The heartbeat (0x700 + node)
is the drive's status: a node that is not operational is DRIVE_FAULT, a silent one
DRIVE_STATUS_TIMEOUT. An EMCY frame (0x80 + node) is DRIVE_FAULT with its error code and
register.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable
from typing import Any

import can

from eha_hil.config import ConfigError
from eha_hil.protocol.codec import DriveProtocol, Frame, MessageCodec, Rejection
from eha_hil.protocol.schema import (
    COMMAND_FIELDS,
    DRIVE_FAULT_IN_SAMPLE,
    ENCODER_FIELDS,
    STATUS_FIELDS,
    Schema,
)
from eha_hil.safety.states import DriveState

from .config import CIA402_MODES, Cia402Config

_READY, _FAULT = int(DriveState.READY), int(DriveState.FAULT)
SYNC_ID = 0x080
STATUSWORD_FAULT = 0x0008
# controlwords
FAULT_RESET, SHUTDOWN, SWITCH_ON, ENABLE_OPERATION = 0x80, 0x06, 0x07, 0x0F
DISABLE_OPERATION = SWITCH_ON
# the states of the statusword: (mask, value)
STATES = {"NOT READY TO SWITCH ON": (0x4F, 0x00), "SWITCH ON DISABLED": (0x4F, 0x40),
          "READY TO SWITCH ON": (0x6F, 0x21), "SWITCHED ON": (0x6F, 0x23),
          "OPERATION ENABLED": (0x6F, 0x27), "QUICK STOP ACTIVE": (0x6F, 0x07),
          "FAULT REACTION ACTIVE": (0x4F, 0x0F), "FAULT": (0x4F, 0x08)}
NMT_OPERATIONAL = 0x05
NMT_NAMES = {0x00: "boot-up", 0x04: "stopped", 0x05: "operational", 0x7F: "pre-operational"}
# the PDOs the start-up maps: (object, sub-index, bits)
RPDO1 = ((0x6040, 0, 16), (0x60FF, 0, 32))
TPDO1 = ((0x6041, 0, 16), (0x6064, 0, 32))
_RPDO = struct.Struct("<Hi")
_TPDO = struct.Struct("<Hi")


def require_canopen():
    """The canopen library, or a ConfigError saying how to install it."""
    try:
        import canopen
    except ImportError:
        raise ConfigError("drive.profile", "\"cia402\" needs the canopen library: pip install "
                                           "'eha-hil[canopen]'") from None
    return canopen


def state_of(statusword: int) -> str:
    for name, (mask, value) in STATES.items():
        if statusword & mask == value:
            return name
    return f"unknown (statusword 0x{statusword:04X})"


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


class TpdoCodec(_Codec):
    """TPDO1: statusword and position actual value, decoded as the EHA sample. It carries no
    counter: every frame is the next sample (``SampleSeq`` counts them)."""

    fields = ENCODER_FIELDS

    def __init__(self, node_id: int, m_per_unit: float):
        super().__init__("TPDO1", 0x180 + node_id, _TPDO.size)
        self.m_per_unit = m_per_unit
        self._seq = 0
        self.statusword: Callable[[], int] = lambda: 0x0237   # the simulated drive's, when

    def decode(self, data: bytes | bytearray) -> dict[str, Any] | Rejection:
        if len(data) != self.length:
            return Rejection.WRONG_DLC
        word, position = _TPDO.unpack(data)
        self._seq = seq = (self._seq + 1) & 0xFF
        values = {"EncoderStatus": 0, "Position": position * self.m_per_unit, "SampleTime": 0,
                  "SampleSeq": seq, "E2E_Counter": seq & 0x0F}
        if word & STATUSWORD_FAULT and state_of(word) == "FAULT":
            values["EncoderStatus"] = DRIVE_FAULT_IN_SAMPLE
            values["DriveFaultName"] = f"statusword 0x{word:04X}: the drive is in Fault"
        return values

    def frame_fields(self, timestamp: float, status: int, position: float, stamp: int,
                     seq: int) -> can.Message:
        units = max(-2 ** 31, min(2 ** 31 - 1, round(position / self.m_per_unit)))
        return self.frame_of(_TPDO.pack(self.statusword(), units), timestamp)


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

    def __init__(self, schema: Schema, cfg: Cia402Config):
        cfg.require_complete()
        require_canopen()
        self.schema = schema
        self.cfg = cfg
        node = cfg.node_id
        self.speed_cmd = RpdoCodec(node, cfg.velocity_per_rad_s)
        self.encoder = TpdoCodec(node, cfg.position_m_per_unit)
        self.drive_status = HeartbeatCodec(node)
        self.emcy = EmcyCodec(node)
        self.gw_status = MessageCodec(schema["EHA_GW_STATUS"])
        self.reset_req = MessageCodec(schema["EHA_RESET_REQ"])
        self.codecs = {"EHA_SPEED_CMD": self.speed_cmd, "EHA_ENCODER": self.encoder,
                       "EHA_DRIVE_STATUS": self.drive_status, "EHA_GW_STATUS": self.gw_status,
                       "EHA_RESET_REQ": self.reset_req}
        # a second codec of a role: the EMCY is a status report as the heartbeat is
        self.more_codecs = {"EHA_DRIVE_STATUS": (self.emcy,)}
        # every identifier of the node's services is known (SDO answers, NMT, SYNC)
        self.by_id = {c.frame_id: c for c in self.codecs.values()}
        for fid in (SYNC_ID, 0x000, 0x580 + node, 0x600 + node, 0x80 + node):
            self.by_id.setdefault(fid, self.emcy if fid == 0x80 + node else _Known(fid))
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

    def receive_filters(self, names) -> list[tuple[int, bool]]:
        """The gateway's side also the EMCY and the SDO answers; the drive's the SYNC, the NMT
        commands and the SDO requests."""
        names = list(names)
        ids = set(self.ids_of(names))
        node = self.cfg.node_id
        if "EHA_ENCODER" in names:
            ids |= {0x80 + node, 0x580 + node}
        if "EHA_SPEED_CMD" in names:
            ids |= {SYNC_ID, 0x000, 0x600 + node}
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
        start_up(bus, self.cfg, self.heartbeat_ms)


class _Known:
    """A CANopen service's identifier (SDO, NMT, SYNC): ignored by the roles, not unknown."""

    def __init__(self, frame_id: int):
        self.frame_id = frame_id
        self.name = f"0x{frame_id:03X}"


class StartUpError(ConfigError):
    """A step of the start-up failed: the node, the object, the SDO abort code."""


def configuration_problems(cfg: Cia402Config, schema: Schema) -> list[ConfigError]:
    """What a CiA 402 configuration is refused for before the bus is opened: an EDS that does
    not load or lacks an object the start-up writes. (No node's services meet the gateway's own
    identifiers, 0x320 and 0x340 plus the axis.)"""
    canopen = require_canopen()

    problems: list[ConfigError] = []
    try:
        od = canopen.import_od(cfg.eds, cfg.node_id)
    except FileNotFoundError:
        return [ConfigError("drive.cia402.eds", f"EDS file not found: {cfg.eds}")]
    except Exception as err:     # the parsers raise several types
        return [ConfigError("drive.cia402.eds", f"{cfg.eds} does not load: {err}")]
    for index, name in ((0x1400, "RPDO1 communication"), (0x1600, "RPDO1 mapping"),
                        (0x1800, "TPDO1 communication"), (0x1A00, "TPDO1 mapping"),
                        (0x1017, "producer heartbeat time"), (0x6040, "controlword"),
                        (0x6041, "statusword"), (0x6060, "modes of operation"),
                        (0x6064, "position actual value"), (0x60FF, "target velocity")):
        if index not in od:
            problems.append(ConfigError("drive.cia402.eds", f"{cfg.eds} has no object "
                                        f"0x{index:04X} ({name}), which the start-up writes "
                                        "or the PDOs carry"))
    return problems


def start_up(bus: can.BusABC, cfg: Cia402Config, heartbeat_ms: int) -> None:
    canopen = require_canopen()
    from canopen.nmt import NmtError
    from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

    node_id, timeout = cfg.node_id, cfg.sdo_timeout_s
    network = canopen.Network(bus)
    network.notifier = can.Notifier(bus, network.listeners, 0.005)
    try:
        node = canopen.RemoteNode(node_id, cfg.eds)
        network.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = timeout

        def fail(what: str) -> StartUpError:
            return StartUpError("drive.cia402", f"node {node_id}: {what}")

        def write(index: int, sub: int, fmt: str, value: int) -> None:
            name = _object_name(node, index, sub)
            try:
                node.sdo.download(index, sub, struct.pack(fmt, value))
            except SdoAbortedError as err:
                raise fail(f"SDO download of 0x{index:04X}sub{sub} ({name}) = {value:#x} "
                           f"aborted with 0x{err.code:08X} ({err})") from None
            except SdoCommunicationError as err:
                raise fail(f"no SDO answer for 0x{index:04X}sub{sub} ({name}) within "
                           f"{timeout:g} s ({err})") from None

        def statusword() -> int:
            try:
                return struct.unpack("<H", node.sdo.upload(0x6041, 0))[0]
            except SdoAbortedError as err:
                raise fail(f"SDO upload of 0x6041 (statusword) aborted with "
                           f"0x{err.code:08X} ({err})") from None
            except SdoCommunicationError as err:
                raise fail(f"no SDO answer for 0x6041 (statusword) within {timeout:g} s "
                           f"({err})") from None

        node.nmt.send_command(0x81)                  # reset node
        try:
            node.nmt.wait_for_bootup(timeout)
        except NmtError:
            raise fail(f"no boot-up message within {timeout:g} s of the NMT reset") from None
        for comm, mapping, cob, objects in ((0x1400, 0x1600, 0x200 + node_id, RPDO1),
                                            (0x1800, 0x1A00, 0x180 + node_id, TPDO1)):
            write(comm, 1, "<I", 0x80000000 | cob)   # invalid while it is mapped
            write(mapping, 0, "<B", 0)
            for i, (index, sub, bits) in enumerate(objects, start=1):
                write(mapping, i, "<I", (index << 16) | (sub << 8) | bits)
            write(mapping, 0, "<B", len(objects))
            write(comm, 2, "<B", 1 if cfg.sync else 255)
            write(comm, 1, "<I", cob)
        write(0x1017, 0, "<H", heartbeat_ms)
        write(0x6060, 0, "<b", CIA402_MODES[cfg.mode])
        node.nmt.send_command(0x01)                  # start: operational
        for word, want in ((FAULT_RESET, "SWITCH ON DISABLED"), (SHUTDOWN, "READY TO SWITCH ON"),
                           (SWITCH_ON, "SWITCHED ON"),
                           (ENABLE_OPERATION, "OPERATION ENABLED")):
            write(0x6040, 0, "<H", word)
            deadline = time.monotonic() + timeout
            while True:
                word_now = statusword()
                if state_of(word_now) == want:
                    break
                if time.monotonic() > deadline:
                    raise fail(f"0x6041 (statusword) 0x{word_now:04X} ({state_of(word_now)}) "
                               f"{timeout:g} s after controlword 0x{word:02X}: not {want}")
                time.sleep(0.001)
    finally:
        network.notifier.stop(0.5)
        network.notifier = None
        network.bus = None


def _object_name(node, index: int, sub: int) -> str:
    try:
        obj = node.object_dictionary[index]
        return obj.name if sub == 0 and not hasattr(obj, "subindices") else (
            f"{obj.name}: {obj[sub].name}")
    except KeyError:
        return "not in the EDS"
