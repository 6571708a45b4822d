"""The per-cycle codec, precompiled from the DBC at load: a table CRC and a bit layout.

cantools stays the source of truth. What is compiled here is derived from it once and only
replays what cantools does, for the messages it can replay exactly:

- :data:`CRC8_TABLE`, the 256-entry table of the AUTOSAR CRC-8 (polynomial 0x2F), filled at
  import from ``crccheck.crc.Crc8Autosar``, the very routine behind
  ``cantools.autosar.compute_profile2_crc``: one table lookup per byte instead of eight shifts.
- :class:`PackedLayout`, a message whose signals are all little-endian integers in at most 8
  bytes (all five of the schema): each signal packed into and taken out of the payload byte
  by byte, shifts and masks of small integers, scaled with the signal's own cantools
  conversion, range-checked by cantools' own rule; for an E2E profile 2 message the counter and
  the CRC written by the same generated function.
  Anything it is not sure to encode exactly as cantools does (a value outside the DBC range, a
  choice name, a missing or unknown signal, NaN) it hands back to cantools, which raises its
  usual error: the checks are cantools', the fast path only skips its bookkeeping.

The tests cross-check both against cantools bit for bit over the signal ranges.
"""

from __future__ import annotations

import re
import struct
from typing import Any

from cantools.database.can import Message
from cantools.database.conversion import (
    IdentityConversion,
    LinearConversion,
    LinearIntegerConversion,
)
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


def profile2_crc8(payload: bytes | bytearray, data_id: int) -> int:
    """:func:`profile2_crc` of an 8-byte payload, the loop written out (the two per-cycle
    frames: a third less than the loop)."""
    t = CRC8_TABLE
    return t[t[t[t[t[t[t[t[0xFF ^ payload[1]] ^ payload[2]] ^ payload[3]] ^ payload[4]]
                         ^ payload[5]] ^ payload[6]] ^ payload[7]] ^ data_id] ^ 0xFF


def _scaled_to_raw(conv, i: int) -> str:
    """cantools' ``numeric_scaled_to_raw`` of the conversion, written out where it is one of
    the plain ones (identity, linear, linear with integer scale and offset, as
    cantools.database.conversion writes them), else the call of the method itself."""
    inner = getattr(conv, "_conversion", conv)     # a conversion with choices wraps one
    if type(inner) is IdentityConversion and not inner.is_float:
        return f"v{i} if type(v{i}) is int else round(v{i})"    # (round of an int: itself)
    if type(inner) is LinearConversion and not inner.is_float:
        return f"round((v{i} - offset{i}) / scale{i})"
    if type(inner) is LinearIntegerConversion:
        # its rule: the quotient where the scale divides exactly, else the division, rounded
        return (f"round(dm{i}[0] if (dm{i} := divmod(v{i} - offset{i}, scale{i}))[1] == 0 "
                f"else (v{i} - offset{i}) / scale{i})")
    return f"to_raw{i}(v{i})"


def _shifted(name: str, shift: int) -> str:
    """``name`` shifted right by ``shift`` bits (left where negative)."""
    return f"({name} >> {shift})" if shift > 0 else f"({name} << {-shift})" if shift else name


class PackedLayout:
    """Encode/decode of one message as shifts and masks of its signals' raw values.

    The two functions are generated at load for the message's signals (as ``namedtuple`` and
    ``dataclasses`` generate theirs): no loop over signals, no per-signal tuple unpacking.
    Decode checks (``ranges``: (name, lo, hi) that a decoded value must lie within; ``choices``:
    (name, allowed raw values)) are compiled into :meth:`decode_checked`.
    """

    def __init__(self, message: Message, ranges=(), choices=(), e2e_profile2: bool = False):
        self.message = message
        self.length = message.length
        self.names = frozenset(s.name for s in message.signals)
        self.fields: tuple[str, ...] = ()    # encode_fields' arguments (E2E messages)
        ns: dict[str, Any] = {"NUMBER": (int, float), "T": CRC8_TABLE,
                              f"PACK{message.length}": struct.Struct(f"{message.length}B").pack}
        gets, numeric, to_raw, checks, packs = {}, {}, {}, {}, {}
        unpack, fields = [], []
        # byte k of the payload: (signal index, shift of its raw value) of each signal in it
        in_byte: list[list[tuple[int, int]]] = [[] for _ in range(message.length)]
        for i, s in enumerate(message.signals):
            conv = s.conversion
            mask = (1 << s.length) - 1
            lo_raw, hi_raw = ((-(1 << (s.length - 1)), (1 << (s.length - 1)) - 1) if s.is_signed
                              else (0, mask))
            ns[f"to_raw{i}"] = conv.numeric_scaled_to_raw   # cantools' own rounding
            ns[f"scale{i}"], ns[f"offset{i}"] = conv.scale, conv.offset
            gets[i] = f"        v{i} = values[{s.name!r}]"
            # (the exact types first: a type test costs half of isinstance with a tuple)
            numeric[i] = f"(type(v{i}) is float or type(v{i}) is int or isinstance(v{i}, NUMBER))"
            to_raw[i] = f"        r{i} = {_scaled_to_raw(conv, i)}"
            checks[i] = []
            # cantools' strict rule (Message._assert_signal_values_valid): the scaled value
            # within [min, max] widened by |scale|*1e-6, unless the raw value is a choice;
            # then the raw value must fit its bits (bitstruct would refuse it).
            tol = abs(conv.scale) * 1e-6
            out = []
            if s.minimum is not None:
                ns[f"lo{i}"] = s.minimum - tol
                out.append(f"v{i} < lo{i}")
            if s.maximum is not None:
                ns[f"hi{i}"] = s.maximum + tol
                out.append(f"v{i} > hi{i}")
            if out:
                cond = " or ".join(out)
                if conv.choices:
                    ns[f"named{i}"] = frozenset(int(k) for k in conv.choices)
                    cond = f"r{i} not in named{i} and ({cond})"
                checks[i].append(f"    if {cond}:\n        return None")
            checks[i].append(f"    if not {lo_raw} <= r{i} <= {hi_raw}:\n        return None")
            packs[i] = f"(r{i} & {mask:#x}) << {s.start}"
            for k in range(s.start // 8, (s.start + s.length - 1) // 8 + 1):
                in_byte[k].append((i, 8 * k - s.start))
            # decoding, byte by byte (small integers: no arithmetic on a 64-bit int);
            # cantools' raw_to_scaled is raw * scale + offset (choices not decoded); an
            # identity conversion leaves the integer as it is
            parts = [_shifted(f"data[{k}]", -(8 * k - s.start))
                     for k in range(s.start // 8, (s.start + s.length - 1) // 8 + 1)]
            # (no mask where the signal ends at a byte's end: its top byte has nothing above)
            unpack.append(f"    x{i} = {' | '.join(parts)}" if (s.start + s.length) % 8 == 0
                          else f"    x{i} = ({' | '.join(parts)}) & {mask:#x}")
            if s.is_signed:
                unpack.append(f"    if x{i} & {1 << (s.length - 1):#x}:\n"
                              f"        x{i} -= {1 << s.length:#x}")
            identity = (type(conv.scale) is int and conv.scale == 1
                        and type(conv.offset) is int and conv.offset == 0)
            if not identity:
                unpack.append(f"    x{i} = x{i} * scale{i} + offset{i}")
            fields.append(f"{s.name!r}: x{i}")

        def encode_source(fname: str, signals: list[int]) -> str:
            return "\n".join(
                [f"def {fname}(values):", f"    if len(values) != {len(signals)}:",
                 "        return None", "    try:", *(gets[i] for i in signals),
                 "    except KeyError:", "        return None",
                 f"    if not ({' and '.join(numeric[i] for i in signals)}):",
                 "        return None", "    try:", *(to_raw[i] for i in signals),
                 "    except (ValueError, OverflowError, TypeError):", "        return None",
                 *(c for i in signals for c in checks[i]),
                 f"    return {' | '.join(packs[i] for i in signals) or '0'}"])

        every = list(range(len(message.signals)))
        encode_src = encode_source("encode", every)
        protected = self._protected_source(encode_source, in_byte) if e2e_profile2 else None
        if protected is not None:
            encode_src += "\n\n" + protected
        index = {s.name: i for i, s in enumerate(message.signals)}
        decode_checks = []
        for name, lo, hi in ranges:
            i = index[name]
            ns[f"dlo{i}"], ns[f"dhi{i}"] = lo, hi
            decode_checks.append(f"    if x{i} < dlo{i} or x{i} > dhi{i}:\n        return None")
        for name, allowed in choices:
            i = index[name]
            ns[f"allowed{i}"] = frozenset(allowed)
            decode_checks.append(f"    if x{i} not in allowed{i}:\n        return None")
        body = unpack
        result = "    return {" + ", ".join(fields) + "}"
        decode_src = "\n".join(["def decode(data):", *body, result, "",
                                "def decode_checked(data):", *body, *decode_checks, result])
        exec(compile(encode_src + "\n\n" + decode_src + "\n",   # noqa: S102 (our own text)
                     f"<{message.name} layout>", "exec"), ns)
        self.source = encode_src + "\n\n" + decode_src
        self._encode, self.decode, self.decode_checked = (ns["encode"], ns["decode"],
                                                          ns["decode_checked"])
        self._ns, self._decode_parts = ns, (body, decode_checks, result)
        # encode_protected(values, counter, data_id) -> the E2E-protected payload (bytes), or
        # None: ``values`` names every signal but E2E_CRC and E2E_Counter exactly;
        # encode_fields(*values, counter, data_id) the same, the values in the order of
        # ``fields`` (no dict made per frame)
        self.encode_protected = ns.get("encode_protected")
        self.encode_fields = ns.get("encode_fields")

    def protected_decoder(self, data_ids, wrong_dlc, bad_crc, out_of_range):
        """``decode(data)`` of an E2E profile 2 frame in one generated function: ``wrong_dlc``
        unless 8 bytes, ``bad_crc`` unless byte 0 is the CRC of bytes 1..7 and the data ID
        its counter selects from ``data_ids``, ``out_of_range`` where :meth:`decode_checked`
        gives None, else its values (the DLC check, :func:`profile2_crc8` and
        :meth:`decode_checked` of the codec, without two calls per frame)."""
        if self.length != 8:
            raise ValueError(f"{self.message.name}: the protected decoder takes 8-byte frames")
        body, checks, result = self._decode_parts
        ns = {**self._ns, "IDS": tuple(data_ids), "WRONG_DLC": wrong_dlc, "BAD_CRC": bad_crc,
              "OUT_OF_RANGE": out_of_range}
        crc = "0xFF"
        for k in range(1, 8):
            crc = f"T[{crc} ^ d{k}]"
        # the bytes taken out once (unpacking them is cheaper than indexing each time)
        body = [re.sub(r"data\[(\d)\]", r"d\1", line) for line in body]
        src = "\n".join(["def decode_protected(data):", "    if len(data) != 8:",
                         "        return WRONG_DLC", "    d0, d1, d2, d3, d4, d5, d6, d7 = data",
                         f"    if (T[{crc} ^ IDS[d1 & 0x0F]] ^ 0xFF) != d0:",
                         "        return BAD_CRC", *body,
                         *(c.replace("return None", "return OUT_OF_RANGE") for c in checks),
                         result])
        exec(compile(src + "\n", f"<{self.message.name} protected decoder>",  # noqa: S102
                     "exec"), ns)
        return ns["decode_protected"]

    def _protected_source(self, encode_source, in_byte) -> str | None:
        """``encode_protected``: the application's signals checked as :meth:`encode` checks
        them and packed byte by byte, the counter (0..15, the caller's) in the low nibble of
        byte 1, the profile 2 CRC of bytes 1.. and the data ID in byte 0; None for a message
        not laid out so (the codec then encodes it through cantools)."""
        sig = self.message.signals
        try:
            crc, counter = (self.message.get_signal_by_name(n)
                            for n in ("E2E_CRC", "E2E_Counter"))
        except KeyError:
            return None
        app = [i for i, s in enumerate(sig) if s.name not in ("E2E_CRC", "E2E_Counter")]
        if (crc.start, crc.length, counter.start, counter.length) != (0, 8, 8, 4) or not app:
            return None
        head = encode_source("encode_protected", app).split("\n")
        head[0] = "def encode_protected(values, counter, data_id):"
        lines = head[:-1]
        lines += [f"    r{i} &= {(1 << sig[i].length) - 1:#x}" for i in app if sig[i].is_signed]
        for k in range(1, self.length):
            parts = [_shifted(f"r{i}", shift) for i, shift in in_byte[k] if i in app]
            if k == 1:
                parts.insert(0, "counter")
            expr = f"({' | '.join(parts)}) & 0xff" if parts else "0"
            lines.append(f"    b{k} = {expr}")
        c = "0xFF"
        for k in range(1, self.length):
            c = f"T[{c} ^ b{k}]"
        # (struct's pack of the bytes: a third less than bytes() of a tuple)
        lines.append(f"    return PACK{self.length}(T[{c} ^ data_id] ^ 0xFF, "
                     + ", ".join(f"b{k}" for k in range(1, self.length)) + ")")
        # encode_fields: the same with the values as arguments in signal order (the lines
        # that take them out of the dict left out: def, len check, try, gets, except, return)
        self.fields = tuple(sig[i].name for i in app)
        fields = [f"def encode_fields({', '.join(f'v{i}' for i in app)}, counter, data_id):",
                  *lines[4 + len(app) + 2:]]
        return "\n".join(lines) + "\n\n" + "\n".join(fields)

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
        return self._encode(values)

    # decode(data) -> {signal: value}, as Message.decode(data, decode_choices=False) gives it
    # decode_checked(data) -> the same, or None if a value fails the checks given
