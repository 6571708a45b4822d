"""eha-hil: hardware-in-the-loop EHA position control over CAN."""

__version__ = "0.1.0"
