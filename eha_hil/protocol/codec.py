"""E2E-protected encoding and decoding of one message, through cantools.

Encoding is strict (cantools refuses out-of-range values, naming signal, bound and value), then
AUTOSAR E2E profile 2 protection: ``cantools.autosar.compute_profile2_crc`` over bytes 1..7 and
the data ID that the alive counter selects. Decoding never raises: a frame that fails any check
comes back as a :class:`Rejection`, which the caller counts.

Messages of plain little-endian integer signals (both per-cycle ones) run on a layout compiled
from the DBC at load, and every CRC on a table (:mod:`.fastpath`); cantools remains the
reference the tests compare them with, and the path of every value the layout does not take.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from copy import deepcopy
from enum import Enum
from typing import Any

import can
from cantools.database.errors import DecodeError

from eha_hil.memo import Memo

from .fastpath import PackedLayout, profile2_crc, profile2_crc8
from .schema import MESSAGES, MessageSpec, Schema


class Rejection(str, Enum):
    UNKNOWN_ID = "unknown_id"        # outside the schema (or an extended identifier)
    ERROR_FRAME = "error_frame"
    REMOTE_FRAME = "remote_frame"
    WRONG_DLC = "wrong_dlc"
    E2E_CRC = "e2e_crc"
    E2E_REPEAT = "e2e_repeat"        # alive counter did not advance
    E2E_JUMP = "e2e_jump"            # alive counter jumped beyond the tolerance
    OUT_OF_RANGE = "out_of_range"    # decodes, but a value lies outside the DBC min/max
    NON_FINITE = "non_finite"
    DECODE_ERROR = "decode_error"
    # Checks of an encoder sample beyond its frame (the gateway's, eha_hil.gateway):
    SAMPLE_SEQ = "sample_seq"        # sample number repeated, or not the next few: a replay
    SAMPLE_STALE = "sample_stale"    # taken too long ago (or in the future) to be of use
    IMPLAUSIBLE = "implausible"      # the position moved faster than the piston can
    ENCODER_STATUS = "encoder_status"  # the drive flags the sample as invalid


class Frame(can.Message):
    """A ``can.Message`` whose payload is immutable ``bytes`` (the codec's frames).

    python-can's virtual bus sends a ``deepcopy`` of every frame to each receiver; a
    ``can.Message`` copies itself through its constructor, which copies the payload into a new
    bytearray (2-5 us a frame, a tenth of the gateway's cycle). The copy of a Frame shares
    the payload, which nothing can change, and is a Frame again.
    """

    __slots__ = ()

    @staticmethod
    def standard(arbitration_id: int, data: bytes, timestamp: float) -> "Frame":
        """A data frame with an 11-bit identifier: ``can.Message``'s defaults for the rest,
        set without its constructor's keyword handling (once per frame sent)."""
        new = _new_frame(Frame)
        new.timestamp = timestamp
        new.arbitration_id = arbitration_id
        new.is_extended_id = False
        new.is_remote_frame = False
        new.is_error_frame = False
        new.channel = None
        new.dlc = len(data)
        new.data = data
        new.is_fd = False
        new.is_rx = True
        new.bitrate_switch = False
        new.error_state_indicator = False
        return new

    def __deepcopy__(self, memo: dict | None) -> "Frame":
        new = _new_frame(Frame)
        new.timestamp = self.timestamp
        new.arbitration_id = self.arbitration_id
        new.is_extended_id = self.is_extended_id
        new.is_remote_frame = self.is_remote_frame
        new.is_error_frame = self.is_error_frame
        channel = self.channel
        new.channel = (channel if channel is None or type(channel) in (str, int)
                       else deepcopy(channel, memo))
        new.dlc = self.dlc
        data = self.data
        new.data = data if type(data) is bytes else deepcopy(data, memo)
        new.is_fd = self.is_fd
        new.is_rx = self.is_rx
        new.bitrate_switch = self.bitrate_switch
        new.error_state_indicator = self.error_state_indicator
        return new


_new_frame = object.__new__


# The generated functions of a message's codec (its layout and protected decoder) depend on
# the message and its data IDs alone, and hold no state: made once per process for each
# (every node of every run has a codec of each message; 20 ms a node to generate them).
_GENERATED: Memo[tuple] = Memo(128)


def _generated(spec: MessageSpec, ranges: list, choices: list
               ) -> tuple[PackedLayout | None, Callable | None]:
    """(layout, protected decoder) of ``spec``, (None, None) for a message the layout does
    not replay. The layout packs the application's signals; the E2E ones (byte 0 the CRC,
    the low nibble of byte 1 the counter: the profile 2 layout the schema requires) are
    ours."""
    def make() -> tuple[PackedLayout | None, Callable | None]:
        if spec.message.length != 8 or not PackedLayout.eligible(spec.message):
            return None, None
        layout = PackedLayout(spec.message, ranges, choices, e2e_profile2=True)
        return layout, layout.protected_decoder(spec.data_ids, Rejection.WRONG_DLC,
                                                Rejection.E2E_CRC, Rejection.OUT_OF_RANGE)

    return _GENERATED.get((spec, tuple(ranges), tuple(choices)), make)


class MessageCodec:
    """Encode/decode of one message of one axis."""

    def __init__(self, spec: MessageSpec):
        self.spec = spec
        self.message = spec.message
        self.frame_id = spec.frame_id
        self.name = spec.message.name
        self.length = spec.message.length
        # Bounds widened by a rounding tolerance, computed once: the per-frame check is plain
        # comparisons. Integer-coded signals always decode finite; only float ones are checked.
        # A signal whose every raw value decodes inside its bounds (or its value table) cannot
        # fail the check and is left out of it.
        self._ranges = [(s.name, s.minimum - 1e-9 * max(1.0, abs(s.minimum)),
                         s.maximum + 1e-9 * max(1.0, abs(s.maximum)))
                        for s in spec.message.signals
                        if s.minimum is not None and s.maximum is not None
                        and not _always_within(s, s.minimum, s.maximum)]
        self._floats = [s.name for s in spec.message.signals if s.is_float]
        # A signal with a value table takes only the values it names.
        self._choices = [(s.name, frozenset(int(k) for k in s.choices))
                         for s in spec.message.signals if s.choices
                         and not _always_named(s)]
        self._data_ids = spec.data_ids
        self._crc_of = profile2_crc8 if self.length == 8 else profile2_crc
        self._tx_counter = 0
        # the application's signals (all but the E2E ones), in DBC order: frame_fields' order
        self.fields = tuple(s.name for s in spec.message.signals
                            if s.name not in ("E2E_CRC", "E2E_Counter"))
        self._layout, protected = _generated(spec, self._ranges, self._choices)
        if protected is not None:
            # decode() as one generated function (every check below, in the same order): an
            # instance attribute in place of the method, a Python call less per frame
            self.decode = protected

    def crc(self, payload: bytes | bytearray, counter: int) -> int:
        """``cantools.autosar.compute_profile2_crc`` with the data ID of ``counter``."""
        return profile2_crc(payload, self._data_ids[counter & 0x0F])

    def encode(self, values: dict[str, Any], counter: int) -> bytes:
        """Payload with counter and CRC; raises cantools' EncodeError on a bad value."""
        data_id = self._data_ids[counter & 0x0F]
        protected = self._layout.encode_protected if self._layout is not None else None
        payload = (protected(values, counter, data_id)
                   if protected is not None and 0 <= counter <= 15 else None)
        if payload is None:  # cantools: every value the layout does not take, and the errors
            values = {**values, "E2E_CRC": 0, "E2E_Counter": counter}
            payload = bytearray(self.message.encode(values, strict=True))
            payload[0] = profile2_crc(payload, data_id)
            return bytes(payload)
        return payload

    def frame(self, values: dict[str, Any], timestamp: float = 0.0) -> can.Message:
        """The next frame of this sender: the alive counter advances by one per frame."""
        data = self.encode(values, self._tx_counter)
        self._tx_counter = (self._tx_counter + 1) & 0x0F
        # Immutable data: a sent frame cannot change afterwards, and the copy that python-can's
        # virtual bus makes for every receiver shares it (Frame).
        return Frame.standard(self.frame_id, data, timestamp)

    def frame_fields(self, timestamp: float, *values) -> can.Message:
        """:meth:`frame` of the values of :attr:`fields` in that order, without a dict (the
        per-cycle command); the same errors."""
        layout = self._layout
        counter = self._tx_counter
        data = (layout.encode_fields(*values, counter, self._data_ids[counter])
                if layout is not None and layout.encode_fields is not None else None)
        if data is None:    # cantools, and its errors
            data = self.encode(dict(zip(self.fields, values)), counter)
        self._tx_counter = (counter + 1) & 0x0F
        return Frame.standard(self.frame_id, data, timestamp)

    def decode(self, data: bytes | bytearray) -> dict[str, float] | Rejection:
        """Signal values of a protected payload, or the reason it is rejected."""
        if len(data) != self.length:
            return Rejection.WRONG_DLC
        if self._crc_of(data, self._data_ids[data[1] & 0x0F]) != data[0]:
            return Rejection.E2E_CRC
        if self._layout is not None:   # the checks below compiled into it
            values = self._layout.decode_checked(data)
            return Rejection.OUT_OF_RANGE if values is None else values
        try:
            values = self.message.decode(data, decode_choices=False, allow_truncated=False,
                                         allow_excess=False)
        except (DecodeError, ValueError):
            return Rejection.DECODE_ERROR
        for name in self._floats:
            if not math.isfinite(values[name]):
                return Rejection.NON_FINITE
        for name, lo, hi in self._ranges:
            v = values[name]
            if v < lo or v > hi:
                return Rejection.OUT_OF_RANGE
        for name, allowed in self._choices:
            if values[name] not in allowed:
                return Rejection.OUT_OF_RANGE
        return values


def _raw_extent(signal) -> tuple[int, int]:
    n = signal.length
    return (-(1 << (n - 1)), (1 << (n - 1)) - 1) if signal.is_signed else (0, (1 << n) - 1)


def _always_within(signal, lo: float, hi: float) -> bool:
    """Every raw value of an integer signal decodes inside [lo, hi]."""
    if signal.is_float:
        return False
    ends = [r * signal.conversion.scale + signal.conversion.offset for r in _raw_extent(signal)]
    return lo <= min(ends) and max(ends) <= hi


def _always_named(signal) -> bool:
    """Every raw value of the signal is in its value table."""
    if signal.is_float or signal.conversion.scale != 1 or signal.conversion.offset != 0:
        return False
    lo, hi = _raw_extent(signal)
    return {int(k) for k in signal.choices} >= set(range(lo, hi + 1))


class DriveProtocol:
    """What the gateway and the simulated drive ask of a drive's protocol, and what a profile
    (eha_hil.drives) overrides where its frames differ: codecs by role (``codecs``,
    ``speed_cmd``, ``encoder``, ``drive_status`` or None, ``gw_status``, ``reset_req``), the
    identifier maps, and what its frames carry."""

    codecs: dict
    by_id: dict
    by_id_extended: dict = {}
    more_codecs: dict = {}          # a role's further codecs (a CANopen drive's EMCY)
    more_cyclic: tuple = ()         # (name, codec) of further frames the drive sends each period
    has_sample_stamp = True         # the sample frame carries the instant it was taken
    has_pressures = True            # the drive's status carries the chamber pressures
    has_e2e = True                  # the drive's frames carry a CRC and an alive counter
    status_timeout_s: float | None = None   # None: the [safety] drive status settings hold
    drive_status_period_s: float | None = None   # the simulated drive's (None: configured)
    samples_on_sync = False         # the drive samples on a SYNC the gateway produces
    notes: tuple[str, ...] = ()     # what the supervisor cannot watch with it

    def ids_of(self, names) -> list[int]:
        return [self.codecs[n].frame_id for n in names if n in self.codecs]

    def receive_filters(self, names) -> list[tuple[int, bool]]:
        """(identifier, extended) of the messages a node consuming ``names`` receives."""
        return [(i, False) for i in self.ids_of(names)]

    def arm_frames(self, timestamp: float) -> list:
        """Frames that arm the drive, sent before the first enabled command."""
        return []

    def stop_frames(self, timestamp: float) -> list:
        """Frames that stop the drive, after the zero command, on stop and on every fault."""
        return []

    def drive_gate(self, send=None):
        """The simulated drive's side of those frames (None: the command's Enable)."""
        return None

    def decode_messages(self) -> list:
        """The cantools messages an observer of the bus decodes it with (``eha-hil log``,
        ``monitor``): the drive's own messages and signals, beside the gateway's."""
        return [self.codecs[n].message for n in MESSAGES if n in self.codecs]


class Protocol(DriveProtocol):
    """The codecs of every message of one axis, and the identifier map: the ``eha`` profile,
    ``dbc/eha.dbc``."""

    def __init__(self, schema: Schema):
        self.schema = schema
        self.codecs = {name: MessageCodec(schema[name]) for name in MESSAGES}
        self.by_id = {c.frame_id: c for c in self.codecs.values()}
        self.speed_cmd = self.codecs["EHA_SPEED_CMD"]
        self.encoder = self.codecs["EHA_ENCODER"]
        self.drive_status = self.codecs["EHA_DRIVE_STATUS"]
        self.gw_status = self.codecs["EHA_GW_STATUS"]
        self.reset_req = self.codecs["EHA_RESET_REQ"]

    def speed_limit(self) -> float:
        """The largest speed [rad/s] the command can carry either way."""
        s = self.speed_cmd.message.get_signal_by_name("MotorSpeedCmd")
        return min(-s.minimum, s.maximum)
