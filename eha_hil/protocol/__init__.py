"""The CAN protocol of eha-hil: DBC schema, E2E-protected codecs, receive-side validation."""

from .codec import MessageCodec, Protocol, Rejection
from .receiver import FrameReceiver, Received
from .schema import Schema, load_schema

__all__ = ["MessageCodec", "Protocol", "Rejection", "FrameReceiver", "Received", "Schema",
           "load_schema"]
