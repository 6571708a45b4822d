"""The per-cycle codec, precompiled from the DBC at load: a table CRC and a bit layout.

cantools stays the source of truth. What is compiled here is derived from it once and only
replays what cantools does, for the messages it can replay exactly:

- :data:`CRC8_TABLE`, the 256-entry table of the AUTOSAR CRC-8 (polynomial 0x2F), filled at
  import from ``crccheck.crc.Crc8Autosar``, the very routine behind
  ``cantools.autosar.compute_profile2_crc``: one table lookup per byte instead of eight shifts.
- :class:`PackedLayout`, a message whose signals are all little-endian integers in at most 8
  bytes (both per-cycle messages): the payload as one integer, each signal a shift and a mask,
  scaled with the signal's own cantools conversion, range-checked by cantools' own rule.
  Anything it is not sure to encode exactly as cantools does (a value outside the DBC range, a
  choice name, a missing or unknown signal, NaN) it hands back to cantools, which raises its
  usual error: the checks are cantools', the fast path only skips its bookkeeping.

The tests cross-check both against cantools bit for bit over the signal ranges.
"""

from __future__ import annotations

from typing import Any

from cantools.database.can import Message
from crccheck.crc import Crc8Autosar


def _crc8_table() -> tuple[int, ...]:
    # Crc8Autosar starts from 0xFF and ends with xor 0xFF; over one byte b the register goes
    # 0xFF -> T[0xFF ^ b]: so T[j] = calc([j ^ 0xFF]) ^ 0xFF.
    calc = Crc8Autosar.calc
    return tuple(calc(bytes([j ^ 0xFF])) ^ 0xFF for j in range(256))


CRC8_TABLE = _crc8_table()


def profile2_crc(payload: bytes | bytearray, data_id: int) -> int:
    """``cantools.autosar.compute_profile2_crc(payload, data_id)`` of a payload of 2 bytes or
    more: CRC-8 over bytes 1.., then the data ID."""
    t = CRC8_TABLE
    c = 0xFF
    for b in payload[1:]:
        c = t[c ^ b]
    return t[c ^ data_id] ^ 0xFF


class PackedLayout:
    """Encode/decode of one message as shifts and masks of its payload taken as an integer."""

    def __init__(self, message: Message):
        self.message = message
        self.length = message.length
        self.names = frozenset(s.name for s in message.signals)
        fields = []
        for s in message.signals:
            conv = s.conversion
            mask = (1 << s.length) - 1
            lo_raw, hi_raw = ((-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed
                              else (0, mask))
            # cantools' strict rule (Message._assert_signal_values_valid): the scaled value
            # within [min, max] widened by |scale|*1e-6, unless the raw value is a choice.
            tol = abs(conv.scale) * 1e-6
            lo = None if s.minimum is None else s.minimum - tol
            hi = None if s.maximum is None else s.maximum + tol
            choices = frozenset(int(k) for k in conv.choices) if conv.choices else frozenset()
            fields.append((s.name, s.start, mask, s.is_signed, 1 << (s.length - 1),
                           conv.numeric_scaled_to_raw, conv.scale, conv.offset,
                           lo, hi, choices, lo_raw, hi_raw))
        self._fields = tuple(fields)
        # Decoding: (name, start, mask, sign bit or 0, scale, offset), the cantools
        # raw_to_scaled of every conversion being raw * scale + offset (choices not decoded).
        self._decode_fields = tuple((f[0], f[1], f[2], f[4] if f[3] else 0, f[6], f[7])
                                    for f in fields)

    @staticmethod
    def eligible(message: Message) -> bool:
        """What this layout replays exactly: plain little-endian integer signals, <= 8 bytes."""
        if message.is_container or message.is_multiplexed() or message.length > 8:
            return False
        return all(s.byte_order == "little_endian" and not s.is_float and not s.is_multiplexer
                   and s.multiplexer_ids is None for s in message.signals)

    def encode(self, values: dict[str, Any]) -> int | None:
        """The payload as an integer (little-endian), or None: let cantools do it (and raise).

        ``values`` must name every signal exactly, numbers only."""
        if values.keys() != self.names:
            return None
        r = 0
        try:
            for (name, start, mask, signed, _sign, to_raw, _scale, _offset, lo, hi, choices,
                 lo_raw, hi_raw) in self._fields:
                v = values[name]
                if not isinstance(v, (int, float)):    # a choice name: cantools' path
                    return None
                raw = to_raw(v)
                if raw not in choices and ((lo is not None and v < lo) or
                                           (hi is not None and v > hi)):
                    return None
                if not lo_raw <= raw <= hi_raw:
                    return None
                r |= (raw & mask) << start
        except (ValueError, OverflowError, TypeError):
            return None
        return r

    def decode(self, data: bytes | bytearray) -> dict[str, int | float]:
        """Signal values as ``Message.decode(data, decode_choices=False)`` gives them."""
        r = int.from_bytes(data, "little")
        out = {}
        for name, start, mask, sign, scale, offset in self._decode_fields:
            raw = (r >> start) & mask
            if sign and raw & sign:
                raw -= sign << 1
            out[name] = raw * scale + offset
        return out
