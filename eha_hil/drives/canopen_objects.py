"""The CANopen objects and words of the ``cia402`` profile (CiA 301, 402 and 406): what the
master writes at start-up, the PDOs it maps, the controlwords and the statusword's states."""

from __future__ import annotations

from eha_hil.config import ConfigError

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
ENCODER_TPDO1 = ((0x6004, 0, 32),)      # a CiA 406 encoder's position value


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
