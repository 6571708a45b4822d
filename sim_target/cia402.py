"""The simulated drive as a CiA 402 node (``profile = "cia402"``, eha_hil.drives.cia402).

Its object dictionary and SDO server are a ``canopen.LocalNode`` built from the configured
EDS: the gateway's start-up maps the PDOs and sets the mode through it as it would on a real
drive. The frames the node handles are fed to that node's network by hand (``Network.notify``,
canopen's own way to attach a custom transport), so that the simulated drive, not a thread of
its own, decides when it answers: in lock-step, in simulated time.

Beside the SDO server, on the drive's own clock: the NMT state (reset, boot-up, pre-operational,
operational), the CiA 402 state machine driven by the controlword (through SDO at start-up,
through RPDO1 in the loop), TPDO1 on every SYNC, the heartbeat every ``heartbeat_ms`` and
an EMCY frame on a drive fault. The motor turns only in Operation Enabled, NMT operational, in
the configured mode, without a fault.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any

import can

from eha_hil.drives.canopen_objects import (
    DISABLE_OPERATION,
    ENABLE_OPERATION,
    NMT_OPERATIONAL,
    SHUTDOWN,
    SYNC_ID,
    require_canopen,
)
from eha_hil.drives.cia402 import Cia402Protocol
from eha_hil.drives.config import CIA402_MODES

STATUSWORDS = {"SWITCH ON DISABLED": 0x0250, "READY TO SWITCH ON": 0x0231,
               "SWITCHED ON": 0x0233, "OPERATION ENABLED": 0x0237, "FAULT": 0x0218}


class _Transport:
    """What canopen's network sends through: the drive's own send."""

    def __init__(self, send: Callable[[can.Message], Any]):
        self._send = send

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._send(msg)


class Cia402Slave:
    """A gate of :class:`sim_target.node.DriveNode` (``take``, ``armed``) for a CiA 402 drive."""

    def __init__(self, protocol: Cia402Protocol, send: Callable[[can.Message], Any] | None):
        canopen = require_canopen()

        cfg = protocol.cfg
        self.protocol = protocol
        self.node_id = cfg.node_id
        self.mode_wanted = CIA402_MODES[cfg.mode]
        self.node = canopen.LocalNode(cfg.node_id, cfg.eds)
        # the heartbeat is the drive's own, on its clock (not canopen's timer thread)
        self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.network = canopen.Network(_Transport(send or (lambda msg: None)))
        self.network.add_node(self.node)
        # the CiA 406 encoder node of position = "encoder": an object dictionary and an SDO
        # server of its own beside the drive's; its TPDO1 is the sample
        enc = protocol.encoder_cfg
        self.encoder_node = None if enc is None else canopen.LocalNode(enc.node_id, enc.eds)
        self._sdo_ids = {0x600 + cfg.node_id}
        if self.encoder_node is not None:
            self.encoder_node._write_callbacks.remove(self.encoder_node.nmt.on_write)
            self.network.add_node(self.encoder_node)
            self._sdo_ids.add(0x600 + enc.node_id)
        self.node.add_write_callback(self._on_write)
        self.node.add_read_callback(self._on_read)
        self.state = "SWITCH ON DISABLED"
        self.fault = False
        # the safe torque off input (the drive node's injector sets it): open, Enable
        # Operation is refused and Operation Enabled left for Switched On
        self.torque_off: Callable[[], bool] = lambda: False
        self.mode = 0
        self._rpdo_id = protocol.speed_cmd.frame_id
        (protocol.drive_tpdo or protocol.encoder).statusword = self.statusword
        protocol.drive_status.nmt_state = self.nmt_state

    # -- what the drive node asks ------------------------------------------------------------
    @property
    def armed(self) -> bool:
        return (self.state == "OPERATION ENABLED" and not self.fault
                and self.nmt_state() == NMT_OPERATIONAL and self.mode == self.mode_wanted)

    def nmt_state(self) -> int:
        return self.node.nmt._state

    def statusword(self) -> int:
        return STATUSWORDS["FAULT" if self.fault else self.state]

    def take(self, msg: can.Message) -> str | None:
        """A frame for the node's CANopen side: "sync" (sample now), "stop" (the motor to zero
        at once: NMT left operational), "step" (taken), or None: the drive node's (RPDO1,
        after its controlword moved the state machine, and anything else)."""
        fid = msg.arbitration_id
        if msg.is_extended_id:
            return None
        if fid == SYNC_ID:
            return "sync"
        if fid == self._rpdo_id and len(msg.data) == 6:
            self.controlword(struct.unpack_from("<H", msg.data)[0])
            return None
        if fid == 0x000 or fid in self._sdo_ids:
            was = self.nmt_state()
            self.network.notify(fid, bytes(msg.data), msg.timestamp)
            if self.nmt_state() == 0:
                self.state, self.mode = "SWITCH ON DISABLED", 0
            for node in (self.node, self.encoder_node):
                if node is not None and node.nmt._state == 0:
                    # reset: the node boots, says so, and is pre-operational (canopen's NMT
                    # slave takes the command; booting is the device's own business)
                    self.network.send_message(0x700 + node.id, bytes([0]))
                    node.nmt._state = 0x7F
            if was == NMT_OPERATIONAL and self.nmt_state() != NMT_OPERATIONAL:
                return "stop"
            return "step"
        return None

    def sample_companions(self, position: float, timestamp: float) -> list[can.Message]:
        """What the drive sends beside the sample: its own TPDO1 (statusword, position actual
        value) where the sample is the encoder node's."""
        tpdo = self.protocol.drive_tpdo
        return [] if tpdo is None else [tpdo.frame_fields(timestamp, 0, position, 0, 0)]

    def on_drive_fault(self, code: int, register: int, timestamp: float) -> list[can.Message]:
        """The drive faulted: Fault in the statusword, and its EMCY frame."""
        self.fault = True
        return [self.protocol.emcy.frame(code, register, timestamp)]

    # -- the state machine -------------------------------------------------------------------
    def controlword(self, word: int) -> None:
        """The CiA 402 transitions of ``word`` from the state now. A drive fault of the
        simulated drive is its own (injected: never cleared from the bus, as the EHA drive's),
        so a fault reset (bit 7) leaves Fault only once the fault is gone."""
        if self.fault:
            return
        command = word & 0x0F
        state = self.state
        if not word & 0x02:                            # disable voltage
            state = "SWITCH ON DISABLED"
        elif not word & 0x04:                          # quick stop
            state = "SWITCH ON DISABLED"
        elif command & 0x07 == SHUTDOWN:
            state = "READY TO SWITCH ON"
        elif command == DISABLE_OPERATION and state in ("READY TO SWITCH ON", "SWITCHED ON",
                                                        "OPERATION ENABLED"):
            state = "SWITCHED ON"
        elif command == ENABLE_OPERATION and state in ("SWITCHED ON", "OPERATION ENABLED"):
            state = "SWITCHED ON" if self.torque_off() else "OPERATION ENABLED"
        self.state = state

    # -- the object dictionary ---------------------------------------------------------------
    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        if index == 0x6040:
            self.controlword(struct.unpack("<H", data[:2])[0])
        elif index == 0x6060:
            self.mode = struct.unpack("<b", data[:1])[0]

    def _on_read(self, index: int, subindex: int, od) -> int | None:
        if index == 0x6041:
            return self.statusword()
        if index == 0x6061:
            return self.mode
        return None
