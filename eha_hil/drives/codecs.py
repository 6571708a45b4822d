"""The codecs of a DBC drive profile's roles (:mod:`eha_hil.drives.dbc`): each decodes the
user's message to, and encodes it from, the values of the EHA protocol's codec of that role.

Decoding never raises: a frame that fails is a :class:`~eha_hil.protocol.Rejection`. Messages
of plain little-endian integer signals without E2E run on the layout compiled from the DBC
(:class:`~eha_hil.protocol.fastpath.PackedLayout`, cross-checked against cantools in the tests);
every other message goes through cantools.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Any

import can
from cantools.database.can import Message, Signal
from cantools.database.errors import DecodeError, EncodeError

from eha_hil.config import ConfigError
from eha_hil.protocol.codec import Frame, Rejection
from eha_hil.protocol.fastpath import PackedLayout, profile2_crc
from eha_hil.protocol.schema import COMMAND_FIELDS, ENCODER_FIELDS, STATUS_FIELDS
from eha_hil.safety.states import DriveState

from .config import DbcFrame

_READY, _FAULT = int(DriveState.READY), int(DriveState.FAULT)


def raw_extent(signal: Signal) -> tuple[float, float]:
    """The physical values the signal's bits can carry, within its DBC minimum and maximum."""
    conv = signal.conversion
    if signal.is_float:
        lo, hi = (-3.4e38, 3.4e38) if signal.length == 32 else (-1.7e308, 1.7e308)
    else:
        n = signal.length
        raw = (-(1 << (n - 1)), (1 << (n - 1)) - 1) if signal.is_signed else (0, (1 << n) - 1)
        ends = [r * conv.scale + conv.offset for r in raw]
        lo, hi = min(ends), max(ends)
    if signal.minimum is not None:
        lo = max(lo, signal.minimum)
    if signal.maximum is not None:
        hi = min(hi, signal.maximum)
    return lo, hi


class ByteField:
    """A signal that fills whole bytes (8, 16, 32 or 64 bits, either byte order, integer or
    IEEE float), read and written with :mod:`struct` in place of cantools' bit walk; cantools'
    own scaling and rounding (its conversion's ``numeric_scaled_to_raw``) and strict range
    check (min and max widened by 1e-6 of the scale; the raw value within its bits)."""

    def __init__(self, signal: Signal, offset: int, fmt: str):
        self.signal = signal
        self.offset = offset
        self.struct = struct.Struct(fmt)
        conv = signal.conversion
        self.scale, self.shift = conv.scale, conv.offset
        self.identity = conv.scale == 1 and conv.offset == 0
        self.to_raw = conv.numeric_scaled_to_raw
        tol = abs(conv.scale) * 1e-6
        self.lo = -math.inf if signal.minimum is None else signal.minimum - tol
        self.hi = math.inf if signal.maximum is None else signal.maximum + tol
        n = signal.length
        self.raw_lo, self.raw_hi = ((-(1 << (n - 1)), (1 << (n - 1)) - 1) if signal.is_signed
                                    else (0, (1 << n) - 1))

    @staticmethod
    def of(signal: Signal) -> ByteField | None:
        """The field of ``signal``, or None where it does not fill whole bytes (or is part
        of a multiplexed message's structure)."""
        n = signal.length
        if n not in (8, 16, 32, 64) or signal.is_multiplexer or signal.multiplexer_ids:
            return None
        if signal.byte_order == "little_endian":
            if signal.start % 8:
                return None
            order, first = "<", signal.start // 8
        else:       # the DBC's big-endian start bit is the most significant bit
            if signal.start % 8 != 7:
                return None
            order, first = ">", signal.start // 8
        if signal.is_float:
            if n not in (32, 64):
                return None
            code = "f" if n == 32 else "d"
        else:
            code = {8: "b", 16: "h", 32: "i", 64: "q"}[n]
            code = code if signal.is_signed else code.upper()
        return ByteField(signal, first, order + code)

    def read(self, data: bytes | bytearray) -> float:
        raw = self.struct.unpack_from(data, self.offset)[0]
        return raw if self.identity or self.signal.is_float else raw * self.scale + self.shift

    def write(self, buf: bytearray, value: float) -> None:
        """``value`` (physical) into ``buf``; ValueError if cantools' strict encode would
        refuse it."""
        if not self.lo <= value <= self.hi:
            raise ValueError(f"{self.signal.name} = {value!r} is outside "
                             f"{self.signal.minimum}..{self.signal.maximum}")
        if self.signal.is_float:
            self.struct.pack_into(buf, self.offset, value)
            return
        raw = self.to_raw(value)
        if not self.raw_lo <= raw <= self.raw_hi:
            raise ValueError(f"{self.signal.name} = {value!r} does not fit its bits")
        self.struct.pack_into(buf, self.offset, raw)


class _MappedCodec:
    """What every role's codec shares: the message, its identifier, its E2E protection, the
    payload a frame starts from (every signal at its initial value), and a checked read of the
    signals the role uses (finite, within their DBC range); the rest of the message is not the
    role's business.

    Where each of those signals fills whole bytes (:class:`ByteField`) and the message is not
    multiplexed, frames are read and written with struct; otherwise on the layout compiled from
    the DBC (plain little-endian integer signals, no E2E), else through cantools."""

    # the receiver checks the alive counter of a codec that has one (E2E)
    alive_counter = False

    def __init__(self, message: Message, e2e: bool, data_ids: tuple[int, ...] | None,
                 signals: list[Signal]):
        self.message = message
        self.name = message.name
        self.frame_id = message.frame_id
        self.is_extended = message.is_extended_frame
        self.length = message.length
        self.e2e = e2e
        self.alive_counter = e2e
        self._data_ids = data_ids
        self._tx_counter = 0
        self._signals = list(signals)
        self._base = {s.name: (s.raw_initial if s.raw_initial is not None else 0)
                      for s in message.signals}
        self._floats = [s.name for s in self._signals if s.is_float]
        self._ranges = [(s.name, s.minimum, s.maximum) for s in self._signals
                        if s.minimum is not None and s.maximum is not None]
        self._layout = (PackedLayout(message) if not e2e and PackedLayout.eligible(message)
                        else None)
        self._base_physical = {s.name: self._base[s.name] * s.conversion.scale
                               + s.conversion.offset for s in message.signals}
        fields = {s.name: ByteField.of(s) for s in self._signals}
        self._fields = (fields if not message.is_multiplexed()
                        and all(f is not None for f in fields.values()) else None)
        self._base_payload = (bytes(message.encode(self._base, scaling=False, strict=True))
                              if self._fields is not None else None)

    @property
    def fast(self) -> bool:
        """Read and written with struct (see the class doc)."""
        return self._fields is not None

    def crc(self, payload: bytes | bytearray, counter: int) -> int:
        """The E2E CRC of ``payload`` under ``counter``; without E2E, byte 0 as it is (an
        injected counter fault then changes no CRC)."""
        if self._data_ids is None:
            return payload[0]
        return profile2_crc(payload, self._data_ids[counter & 0x0F])

    def _encode(self, physical: dict[str, float], raw: dict[str, float] | None = None) -> bytes:
        """A payload: every signal at its initial value, ``raw`` values over them, then
        ``physical`` ones; the E2E counter and CRC of this sender where the message has them.
        A value cantools' strict encode refuses raises (ValueError or cantools' EncodeError)."""
        counter = self._tx_counter
        self._tx_counter = (counter + 1) & 0x0F
        fields = self._fields
        if fields is not None and all(n in fields for n in (*physical, *(raw or ()))):
            buf = bytearray(self._base_payload)
            for name, value in physical.items():
                fields[name].write(buf, value)
            for name, r in (raw or {}).items():
                f = fields[name]
                f.write(buf, r * f.scale + f.shift)
            if self.e2e:      # the profile 2 layout: the counter in byte 1, the CRC in byte 0
                buf[1] = (buf[1] & 0xF0) | counter
                buf[0] = self.crc(buf, counter)
            return bytes(buf)
        layout = self._layout
        if layout is not None:
            values = dict(self._base_physical)
            values.update(physical)
            for name, r in (raw or {}).items():
                conv = self.message.get_signal_by_name(name).conversion
                values[name] = r * conv.scale + conv.offset
            packed = layout.encode(values)
            if packed is not None:
                return packed.to_bytes(self.length, "little")
        values = dict(self._base)
        values.update(raw or {})
        for name, value in physical.items():
            s = self.message.get_signal_by_name(name)
            values[name] = value if s.is_float else s.conversion.numeric_scaled_to_raw(value)
        if self.e2e:
            values["E2E_Counter"], values["E2E_CRC"] = counter, 0
        payload = bytearray(self.message.encode(values, scaling=False, strict=True))
        if self.e2e:
            payload[0] = self.crc(payload, counter)
        return bytes(payload)

    def frame_of(self, data: bytes, timestamp: float) -> can.Message:
        frame = Frame.standard(self.frame_id, data, timestamp)
        if self.is_extended:
            frame.is_extended_id = True
        return frame

    def _decode(self, data: bytes | bytearray) -> dict[str, float] | Rejection:
        """The role's signals (and E2E_Counter with E2E), or why the frame is rejected; a
        multiplexed frame that does not carry them lacks them."""
        if len(data) != self.length:
            return Rejection.WRONG_DLC
        if self.e2e and self.crc(data, data[1] & 0x0F) != data[0]:
            return Rejection.E2E_CRC
        fields = self._fields
        if fields is not None:
            values = {name: f.read(data) for name, f in fields.items()}
            if self.e2e:
                values["E2E_Counter"] = data[1] & 0x0F
        elif self._layout is not None:
            values = self._layout.decode(data)
        else:
            try:
                values = self.message.decode(data, decode_choices=False, allow_truncated=False,
                                             allow_excess=False)
            except (DecodeError, ValueError, KeyError):
                return Rejection.DECODE_ERROR
        for name in self._floats:
            v = values.get(name)
            if v is not None and not math.isfinite(v):
                return Rejection.NON_FINITE
        for name, lo, hi in self._ranges:
            v = values.get(name)
            if v is not None and not (lo - 1e-9 * max(1.0, abs(lo)) <= v
                                      <= hi + 1e-9 * max(1.0, abs(hi))):
                return Rejection.OUT_OF_RANGE
        return values


class CommandCodec(_MappedCodec):
    """The speed setpoint: ``frame_fields(t, Enable, MotorSpeedCmd, GwCycle)`` as the EHA
    command's; Enable and the cycle number have no signal (the drive is armed by the on_arm
    frames), the setpoint is 0 whenever the gateway does not enable."""

    fields = COMMAND_FIELDS

    def __init__(self, message: Message, signal: Signal, per_rad_s: float, e2e: bool,
                 data_ids: tuple[int, ...] | None):
        super().__init__(message, e2e, data_ids, [signal])
        self.signal = signal
        self.per_rad_s = per_rad_s
        lo, hi = raw_extent(signal)
        self.speed_limit = min(abs(lo), abs(hi)) / abs(per_rad_s)

    def frame_fields(self, timestamp: float, enable: int, speed: float, cycle: int
                     ) -> can.Message:
        value = (speed if enable else 0.0) * self.per_rad_s
        if not math.isfinite(value):
            raise ValueError(f"command {speed!r} rad/s")
        return self.frame_of(self._encode({self.signal.name: value}), timestamp)

    def frame(self, values: dict[str, Any], timestamp: float = 0.0) -> can.Message:
        return self.frame_fields(timestamp, int(values.get("Enable", 1)),
                                 float(values["MotorSpeedCmd"]), 0)

    def decode(self, data: bytes | bytearray) -> dict[str, float] | Rejection:
        values = self._decode(data)
        if type(values) is Rejection:
            return values
        out = {"Enable": 1, "MotorSpeedCmd": values[self.signal.name] / self.per_rad_s,
               "GwCycle": 0}
        if self.e2e:
            out["E2E_Counter"] = values["E2E_Counter"]
        return out


class PositionCodec(_MappedCodec):
    """The encoder sample: decodes to the EHA sample's values. ``SampleSeq`` is the 8-bit
    count the gateway's sample sequence checks: the ``sequence`` signal's steps, unwrapped
    over its own width; without one, the E2E counter's steps, or one per frame. ``SampleTime``
    is 0: the frames carry no stamp (the gateway takes ages from receive times)."""

    fields = ENCODER_FIELDS

    def __init__(self, message: Message, signal: Signal, m_per_unit: float, offset_m: float,
                 sequence: Signal | None, e2e: bool, data_ids: tuple[int, ...] | None):
        super().__init__(message, e2e, data_ids,
                         [signal] + ([sequence] if sequence is not None else []))
        self.signal = signal
        self.m_per_unit = m_per_unit
        self.offset_m = offset_m
        self.sequence = sequence
        self.position_range = tuple(sorted(v * m_per_unit - offset_m
                                           for v in raw_extent(signal)))
        self._seq_modulus = None if sequence is None else int(raw_extent(sequence)[1]) + 1
        self._last_raw: int | None = None
        self._seq = 0

    def decode(self, data: bytes | bytearray) -> dict[str, float] | Rejection | None:
        values = self._decode(data)
        if type(values) is Rejection:
            return values
        reading = values.get(self.signal.name)
        if reading is None:     # another multiplexed frame of the message: not a sample
            return None
        if self.sequence is not None:
            raw, modulus = int(values[self.sequence.name]), self._seq_modulus
        elif self.e2e:
            raw, modulus = int(values["E2E_Counter"]), 16
        else:
            raw, modulus = None, 0
        if raw is None:
            self._seq = (self._seq + 1) & 0xFF
        elif self._last_raw is None:
            self._seq = raw & 0xFF
        else:
            self._seq = (self._seq + (raw - self._last_raw) % modulus) & 0xFF
        self._last_raw = raw
        return {"EncoderStatus": 0, "Position": reading * self.m_per_unit - self.offset_m,
                "SampleTime": 0, "SampleSeq": self._seq,
                "E2E_Counter": values["E2E_Counter"] if self.e2e else self._seq & 0x0F}

    def frame_fields(self, timestamp: float, status: int, position: float, stamp: int,
                     seq: int) -> can.Message:
        lo, hi = raw_extent(self.signal)
        reading = min(hi, max(lo, (position + self.offset_m) / self.m_per_unit))
        physical = {self.signal.name: reading}
        raw = None
        if self.sequence is not None:
            raw = {self.sequence.name: seq % self._seq_modulus}
        return self.frame_of(self._encode(physical, raw), timestamp)


class StatusCodec(_MappedCodec):
    """The heartbeat: decodes to the EHA drive status's values. DriveState is FAULT where a
    fault signal is not 0 (DriveFault its value, DriveFaultName its value table's name), else
    READY; the pressures are unknown (nan: the pressure witness is off)."""

    fields = STATUS_FIELDS

    def __init__(self, message: Message, faults: list[Signal], e2e: bool,
                 data_ids: tuple[int, ...] | None):
        super().__init__(message, e2e, data_ids, faults)
        self.faults = faults

    def decode(self, data: bytes | bytearray) -> dict[str, Any] | Rejection:
        values = self._decode(data)
        if type(values) is Rejection:
            return values
        out: dict[str, Any] = {"DriveState": _READY, "DriveFault": 0, "MotorSpeed": math.nan,
                               "PressureA": math.nan, "PressureB": math.nan,
                               "E2E_Counter": values["E2E_Counter"] if self.e2e else 0}
        for s in self.faults:
            v = values.get(s.name)
            if v:
                out["DriveState"], out["DriveFault"] = _FAULT, int(v)
                name = (s.choices or {}).get(int(v))
                out["DriveFaultName"] = (f"{self.name}.{s.name} = "
                                         f"{name if name is not None else int(v)}")
                break
        return out

    def frame_fields(self, timestamp: float, state: int, fault: int, *_unused) -> can.Message:
        physical = {}
        if self.faults:
            s = self.faults[0]
            lo, hi = raw_extent(s)
            value = 0 if state != _FAULT else (fault if lo <= fault <= hi else hi)
            physical[s.name] = value
        return self.frame_of(self._encode(physical), timestamp)


class FrameCodec(_MappedCodec):
    """An on_arm or on_stop frame: its signals' values (value-table names resolved)."""

    def __init__(self, message: Message, spec: DbcFrame, key: str, e2e: bool,
                 data_ids: tuple[int, ...] | None):
        signals = []
        for name, _value in spec.signals:
            try:
                signals.append(message.get_signal_by_name(name))
            except KeyError:
                raise ConfigError(f"{key}.signals.{name}", f"message {message.name} has no "
                                  f"signal {name!r}") from None
        super().__init__(message, e2e, data_ids, signals)
        self.values: dict[str, float] = {}
        for (name, value), s in zip(spec.signals, signals):
            if isinstance(value, str):
                named = {str(v): int(k) for k, v in (s.choices or {}).items()}
                if value not in named:
                    raise ConfigError(f"{key}.signals.{name}", f"{value!r} is not in the value "
                                      f"table of {message.name}.{name} (it has "
                                      f"{', '.join(named) or 'none'})")
                raw = named[value]
                value = raw * s.conversion.scale + s.conversion.offset
            lo, hi = raw_extent(s)
            if not lo <= value <= hi:
                raise ConfigError(f"{key}.signals.{name}", f"{value:g} is outside "
                                  f"{message.name}.{name}'s range {lo:g}..{hi:g}")
            self.values[name] = float(value)
        try:
            self._encode(self.values)
        except (EncodeError, ValueError, OverflowError) as err:
            raise ConfigError(key, f"{message.name} does not encode: {err}") from None
        self._tx_counter = 0

    def frame(self, timestamp: float) -> can.Message:
        return self.frame_of(self._encode(self.values), timestamp)

    def matches(self, data: bytes | bytearray) -> bool:
        """A received payload of this message carries these values (to the signal's scale)."""
        values = self._decode(data)
        if type(values) is Rejection:
            return False
        for name, want in self.values.items():
            got = values.get(name)
            s = self.message.get_signal_by_name(name)
            if got is None or abs(got - want) > 0.5 * abs(s.conversion.scale) + 1e-9:
                return False
        return True


@dataclass
class DriveGate:
    """The simulated drive's side of on_arm and on_stop: it holds the motor until it has
    received every on_arm frame, in order, with its values, and drops to zero on an on_stop
    frame (then waits for the on_arm frames again)."""

    on_arm: tuple[FrameCodec, ...]
    on_stop: tuple[FrameCodec, ...]
    progress: int = 0

    def __post_init__(self) -> None:
        self.ids = {(c.frame_id, c.is_extended) for c in (*self.on_arm, *self.on_stop)}

    @property
    def armed(self) -> bool:
        return self.progress >= len(self.on_arm)

    def take(self, msg: can.Message) -> str | None:
        """"stop", "arm" (the last on_arm frame came), "step", or None: not such a frame."""
        if (msg.arbitration_id, msg.is_extended_id) not in self.ids:
            return None
        for codec in self.on_stop:
            if codec.frame_id == msg.arbitration_id and codec.matches(msg.data):
                self.progress = 0
                return "stop"
        if not self.armed:
            codec = self.on_arm[self.progress]
            if codec.frame_id == msg.arbitration_id and codec.matches(msg.data):
                self.progress += 1
                return "arm" if self.armed else "step"
        return "step"
