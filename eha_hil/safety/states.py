"""Gateway states and fault codes: the names used alike in the DBC value tables, logs and JSON.

The DBC (``EHA_GW_STATUS``: ``GwState``, ``ActiveFault``) must carry exactly these tables;
:func:`eha_hil.protocol.schema.load_schema` refuses a schema that disagrees.
"""

from __future__ import annotations

from enum import IntEnum


class GatewayState(IntEnum):
    START = 0
    WAIT_FEEDBACK = 1
    ARMING = 2
    RUNNING = 3
    FAULT = 4
    STOPPED = 5


class FaultCode(IntEnum):
    NONE = 0
    ENCODER_TIMEOUT = 1
    E2E_CRC = 2
    E2E_COUNTER = 3
    BAD_FRAME = 4
    SOFT_LIMIT = 5
    TRACKING_ERROR = 6
    CONTROLLER_NONFINITE = 7
    DRIVE_FAULT = 8
    BUS_ERROR = 9
    ENCODER_STUCK = 10
    ENCODER_IMPLAUSIBLE = 11
    OVERLOAD = 12
    MODEL_MISMATCH = 13
    DRIVE_STATUS_TIMEOUT = 14


class DriveState(IntEnum):
    INIT = 0
    READY = 1
    ENABLED = 2
    FAULT = 3


class DriveFault(IntEnum):
    NONE = 0
    CMD_TIMEOUT = 1
    CMD_INVALID = 2
    INJECTED = 3


CONTROLLER_IDS = {"eso": 0, "pid": 1}
