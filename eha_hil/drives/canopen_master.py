"""The CANopen master's side of ``profile = "cia402"`` (eha_hil.drives.cia402): the start-up
before the loop, through the ``canopen`` library's NMT and SDO clients, and what a
configuration is refused for before the bus is opened (an EDS lacking an object the start-up
writes). Each failure names the node, the object and the SDO abort code (exit 2)."""

from __future__ import annotations

import struct
import threading
import time

import can

from eha_hil.config import ConfigError
from eha_hil.protocol.schema import Schema

from .canopen_objects import (
    ENABLE_OPERATION,
    ENCODER_TPDO1,
    FAULT_RESET,
    RPDO1,
    SHUTDOWN,
    SWITCH_ON,
    TPDO1,
    require_canopen,
    state_of,
)
from .config import CIA402_MODES, Cia402Config, EncoderNodeConfig


class StartUpError(ConfigError):
    """A step of the start-up failed: the node, the object, the SDO abort code."""


def configuration_problems(cfg: Cia402Config, schema: Schema,
                           encoder: EncoderNodeConfig | None = None) -> list[ConfigError]:
    """What a CiA 402 configuration is refused for before the bus is opened: an EDS (the
    drive's, the encoder node's) that does not load or lacks an object the start-up writes.
    (No node's services meet the gateway's own identifiers, 0x320 and 0x340 plus the axis.)"""
    problems = _eds_problems("drive.cia402.eds", cfg.eds, cfg.node_id, (
        (0x1400, "RPDO1 communication"), (0x1600, "RPDO1 mapping"),
        (0x1800, "TPDO1 communication"), (0x1A00, "TPDO1 mapping"),
        (0x1017, "producer heartbeat time"), (0x6040, "controlword"), (0x6041, "statusword"),
        (0x6060, "modes of operation"), (0x6064, "position actual value"),
        (0x60FF, "target velocity")))
    if cfg.position == "encoder" and encoder is not None:
        problems += _eds_problems("drive.encoder.eds", encoder.eds, encoder.node_id, (
            (0x1800, "TPDO1 communication"), (0x1A00, "TPDO1 mapping"),
            (0x6004, "position value")))
    return problems


def _eds_problems(key: str, eds: str, node_id: int, objects) -> list[ConfigError]:
    canopen = require_canopen()
    try:
        od = canopen.import_od(eds, node_id)
    except FileNotFoundError:
        return [ConfigError(key, f"EDS file not found: {eds}")]
    except Exception as err:     # the parsers raise several types
        return [ConfigError(key, f"{eds} does not load: {err}")]
    return [ConfigError(key, f"{eds} has no object 0x{index:04X} ({name}), which the start-up "
                             "writes or the PDOs carry")
            for index, name in objects if index not in od]


class _Master:
    """The master's side of one node's start-up: SDO writes and reads, each failure named by
    the node, the object and the abort code."""

    def __init__(self, network, node_id: int, eds: str, timeout: float, key: str):
        canopen = require_canopen()
        self.node_id, self.timeout, self.key = node_id, timeout, key
        self.node = canopen.RemoteNode(node_id, eds)
        network.add_node(self.node)
        self.node.sdo.RESPONSE_TIMEOUT = timeout
        # Listening before the reset is sent: canopen's wait_for_bootup only sees a boot-up
        # that comes after it is called, and a node that answers at once would be missed.
        self._booted = threading.Event()
        self.node.nmt.add_heartbeat_callback(lambda state: state == 0 and self._booted.set())

    def fail(self, what: str) -> StartUpError:
        return StartUpError(self.key, f"node {self.node_id}: {what}")

    def write(self, index: int, sub: int, fmt: str, value: int) -> None:
        from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

        name = _object_name(self.node, index, sub)
        try:
            self.node.sdo.download(index, sub, struct.pack(fmt, value))
        except SdoAbortedError as err:
            raise self.fail(f"SDO download of 0x{index:04X}sub{sub} ({name}) = {value:#x} "
                            f"aborted with 0x{err.code:08X} ({err})") from None
        except SdoCommunicationError as err:
            raise self.fail(f"no SDO answer for 0x{index:04X}sub{sub} ({name}) within "
                            f"{self.timeout:g} s ({err})") from None

    def statusword(self) -> int:
        from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

        try:
            return struct.unpack("<H", self.node.sdo.upload(0x6041, 0))[0]
        except SdoAbortedError as err:
            raise self.fail(f"SDO upload of 0x6041 (statusword) aborted with "
                            f"0x{err.code:08X} ({err})") from None
        except SdoCommunicationError as err:
            raise self.fail(f"no SDO answer for 0x6041 (statusword) within {self.timeout:g} s "
                            f"({err})") from None

    def reset(self) -> None:
        """NMT reset node, and its boot-up message."""
        self._booted.clear()
        self.node.nmt.send_command(0x81)
        if not self._booted.wait(self.timeout):
            raise self.fail(f"no boot-up message within {self.timeout:g} s of the NMT reset")

    def map_pdo(self, comm: int, mapping: int, cob: int, objects, sync: bool) -> None:
        self.write(comm, 1, "<I", 0x80000000 | cob)     # invalid while it is mapped
        self.write(mapping, 0, "<B", 0)
        for i, (index, sub, bits) in enumerate(objects, start=1):
            self.write(mapping, i, "<I", (index << 16) | (sub << 8) | bits)
        self.write(mapping, 0, "<B", len(objects))
        self.write(comm, 2, "<B", 1 if sync else 255)
        self.write(comm, 1, "<I", cob)


def start_up(bus: can.BusABC, cfg: Cia402Config, heartbeat_ms: int,
             encoder: EncoderNodeConfig | None = None) -> None:
    """The start-up of the module docstring; with ``encoder``, its node reset, its TPDO1
    mapped to the position value 0x6004 and started before the drive is enabled."""
    canopen = require_canopen()
    network = canopen.Network(bus)
    network.notifier = can.Notifier(bus, network.listeners, 0.005)
    try:
        drive = _Master(network, cfg.node_id, cfg.eds, cfg.sdo_timeout_s, "drive.cia402")
        nodes = [drive]
        if encoder is not None:
            nodes.append(_Master(network, encoder.node_id, encoder.eds, cfg.sdo_timeout_s,
                                 "drive.encoder"))
        for master in nodes:
            master.reset()
        node = cfg.node_id
        drive.map_pdo(0x1400, 0x1600, 0x200 + node, RPDO1, cfg.sync)
        drive.map_pdo(0x1800, 0x1A00, 0x180 + node, TPDO1, cfg.sync)
        drive.write(0x1017, 0, "<H", heartbeat_ms)
        drive.write(0x6060, 0, "<b", CIA402_MODES[cfg.mode])
        if encoder is not None:
            nodes[1].map_pdo(0x1800, 0x1A00, 0x180 + encoder.node_id, ENCODER_TPDO1, cfg.sync)
        for master in nodes:
            master.node.nmt.send_command(0x01)           # start: operational
        for word, want in ((FAULT_RESET, "SWITCH ON DISABLED"), (SHUTDOWN, "READY TO SWITCH ON"),
                           (SWITCH_ON, "SWITCHED ON"),
                           (ENABLE_OPERATION, "OPERATION ENABLED")):
            drive.write(0x6040, 0, "<H", word)
            deadline = time.monotonic() + cfg.sdo_timeout_s
            while True:
                word_now = drive.statusword()
                if state_of(word_now) == want:
                    break
                if time.monotonic() > deadline:
                    raise drive.fail(f"0x6041 (statusword) 0x{word_now:04X} "
                                     f"({state_of(word_now)}) {cfg.sdo_timeout_s:g} s after "
                                     f"controlword 0x{word:02X}: not {want}")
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
