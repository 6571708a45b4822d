"""The precompiled codec and the table CRC against cantools, the reference, bit for bit."""

import math

import numpy as np
import pytest
from cantools.autosar import compute_profile2_crc
from cantools.database.errors import DecodeError, EncodeError

from eha_hil.protocol import Protocol, Rejection, load_schema
from eha_hil.protocol.codec import MessageCodec
from eha_hil.protocol.fastpath import CRC8_TABLE, PackedLayout, profile2_crc
from eha_hil.protocol.schema import MESSAGES

RNG = np.random.Generator(np.random.PCG64(11))


@pytest.fixture(scope="module")
def proto():
    return Protocol(load_schema())


def _random_payloads(n):
    return [bytes(RNG.integers(0, 256, size=8, dtype=np.uint8)) for _ in range(n)]


def test_crc_table_is_the_autosar_crc8_polynomial():
    # The table lookup of a register value equals eight shifts with polynomial 0x2F.
    for j in (0, 1, 0x80, 0xFF, 0x5A):
        c = j
        for _ in range(8):
            c = ((c << 1) ^ 0x2F) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        assert CRC8_TABLE[j] == c
    assert len(set(CRC8_TABLE)) == 256


@pytest.mark.parametrize("name", MESSAGES)
def test_table_crc_equals_cantools_on_every_counter(proto, name):
    codec = proto.codecs[name]
    payloads = _random_payloads(40) + [bytes(8), bytes([0xFF] * 8)]
    for counter in range(16):
        data_id = codec.spec.data_ids[counter]
        for p in payloads:
            p = bytes([p[0], (p[1] & 0xF0) | counter]) + p[2:]
            assert codec.crc(p, counter) == compute_profile2_crc(p, data_id), (name, counter, p)
            assert profile2_crc(p, data_id) == compute_profile2_crc(p, data_id)
    # shorter payloads protect what they carry, as cantools does
    for p in (b"\x00\x01", b"\x00\x01\x02\x03"):
        assert profile2_crc(p, 7) == compute_profile2_crc(p, 7)


def _sweep(signal, n=25):
    """Values across the signal's DBC range: its ends, zero, rounding halves, random ones,
    the edges of cantools' tolerance, and its value table."""
    lo, hi, scale = signal.minimum, signal.maximum, signal.scale
    vals = [lo, hi, 0.0 if lo <= 0.0 <= hi else lo, lo + 0.5 * scale, hi - 0.5 * scale,
            lo - 0.5e-6 * scale, hi + 0.5e-6 * scale]
    vals += list(RNG.uniform(lo, hi, size=n))
    vals += [round(float(v) / scale + 0.5) * scale for v in RNG.uniform(lo, hi, size=5)]
    if scale == 1 and signal.offset == 0:
        vals = [int(round(v)) for v in vals if lo <= round(v) <= hi] + [int(lo), int(hi)]
    elif type(scale) is int:        # an integer conversion: integers too, multiples or not
        vals += [int(v) for v in vals if lo <= int(v) <= hi] + [3 * scale + 1, -7 * scale]
    if signal.choices:
        vals += [int(k) for k in signal.choices]
    return vals


@pytest.mark.parametrize("name", MESSAGES)
def test_layout_encodes_bit_for_bit_as_cantools_strict(proto, name):
    msg = proto.codecs[name].message
    assert PackedLayout.eligible(msg)
    layout = PackedLayout(msg)
    base = {s.name: (s.minimum if s.minimum > 0 else 0) for s in msg.signals}
    checked = 0
    for s in msg.signals:
        for v in _sweep(s):
            values = {**base, s.name: v}
            packed = layout.encode(values)
            try:
                ref = msg.encode(values, strict=True)
            except EncodeError:
                assert packed is None, (s.name, v)    # the codec then raises cantools' error
                continue
            assert packed is not None, (s.name, v)
            assert packed.to_bytes(8, "little") == ref, (s.name, v)
            checked += 1
    assert checked > 20 * len(msg.signals)


@pytest.mark.parametrize("name", MESSAGES)
def test_codec_encodes_bit_for_bit_as_cantools_strict_and_its_crc(proto, name):
    """The codec packs the application's signals on the layout and the E2E bytes itself: the
    frame cantools makes (strict, then the profile 2 CRC), for every counter, or its error."""
    codec = proto.codecs[name]
    msg = codec.message
    app = [s for s in msg.signals if s.name not in ("E2E_CRC", "E2E_Counter")]
    base = {s.name: (s.minimum if s.minimum > 0 else 0) for s in app}
    checked = 0
    for s in app:
        for i, v in enumerate(_sweep(s, n=10)):
            values, counter = {**base, s.name: v}, i % 16
            try:
                ref = bytearray(msg.encode({**values, "E2E_CRC": 0, "E2E_Counter": counter},
                                           strict=True))
            except EncodeError:
                with pytest.raises(EncodeError):
                    codec.encode(values, counter)
                continue
            ref[0] = compute_profile2_crc(ref, codec.spec.data_ids[counter])
            assert codec.encode(values, counter) == bytes(ref), (s.name, v, counter)
            checked += 1
    assert checked > 10 * len(app)
    with pytest.raises(EncodeError):            # a counter outside its 4 bits: cantools'
        codec.encode(base, 16)


@pytest.mark.parametrize("name", MESSAGES)
def test_layout_decodes_as_cantools(proto, name):
    msg = proto.codecs[name].message
    layout = PackedLayout(msg)
    for p in _random_payloads(2000) + [bytes(8), bytes([0xFF] * 8), bytes([0x80] * 8)]:
        got = layout.decode(p)
        ref = msg.decode(p, decode_choices=False, allow_truncated=False, allow_excess=False)
        assert got == ref
        assert {k: type(v) for k, v in got.items()} == {k: type(v) for k, v in ref.items()}


def _reference_decode(codec, data):
    """The verdict of a payload by cantools alone, with every range and table check."""
    if len(data) != codec.length:
        return Rejection.WRONG_DLC
    if compute_profile2_crc(data, codec.spec.data_ids[data[1] & 0x0F]) != data[0]:
        return Rejection.E2E_CRC
    try:
        values = codec.message.decode(data, decode_choices=False)
    except DecodeError:
        return Rejection.DECODE_ERROR
    for s in codec.message.signals:
        v = values[s.name]
        if s.is_float and not math.isfinite(v):
            return Rejection.NON_FINITE
        if not (s.minimum - 1e-9 * max(1.0, abs(s.minimum)) <= v
                <= s.maximum + 1e-9 * max(1.0, abs(s.maximum))):
            return Rejection.OUT_OF_RANGE
        if s.choices and v not in {int(k) for k in s.choices}:
            return Rejection.OUT_OF_RANGE
    return values


@pytest.mark.parametrize("name", MESSAGES)
def test_codec_verdicts_equal_the_cantools_reference(proto, name):
    codec = proto.codecs[name]
    verdicts = set()
    for p in _random_payloads(3000):
        p = bytearray(p)
        p[0] = compute_profile2_crc(p, codec.spec.data_ids[p[1] & 0x0F])   # most pass the CRC
        # (the per-cycle messages decode in one generated function: DLC, CRC, values)
        for data in (bytes(p), bytes(p[:7]), bytearray(p), bytes(p) + b"\x00",
                     bytes([p[0] ^ 0x10]) + bytes(p[1:])):
            got, ref = codec.decode(data), _reference_decode(codec, data)
            assert got == ref
            verdicts.add(got if isinstance(got, Rejection) else "accepted")
    assert {"accepted", Rejection.WRONG_DLC, Rejection.E2E_CRC} <= verdicts
    if codec._ranges or codec._choices:
        assert Rejection.OUT_OF_RANGE in verdicts


def test_encode_errors_are_cantools_errors(proto):
    cmd = proto.speed_cmd
    for bad, match in ((500.5, "MotorSpeedCmd.*500"), (-1e9, "MotorSpeedCmd")):
        with pytest.raises(EncodeError, match=match):
            cmd.encode({"Enable": 1, "MotorSpeedCmd": bad, "GwCycle": 0}, 0)
    with pytest.raises(ValueError):
        cmd.encode({"Enable": 1, "MotorSpeedCmd": math.nan, "GwCycle": 0}, 0)
    with pytest.raises(OverflowError):
        cmd.encode({"Enable": 1, "MotorSpeedCmd": math.inf, "GwCycle": 0}, 0)
    with pytest.raises((EncodeError, KeyError)):
        cmd.encode({"Enable": 1, "MotorSpeedCmd": 1.0}, 0)                 # a signal missing
    with pytest.raises(EncodeError):
        cmd.encode({"Enable": 1, "MotorSpeedCmd": 1.0, "GwCycle": 0, "Typo": 1}, 0)
    # a choice name goes the cantools way, and encodes as its number
    named = cmd.encode({"Enable": "ENABLED", "MotorSpeedCmd": 1.0, "GwCycle": 3}, 5)
    assert named == cmd.encode({"Enable": 1, "MotorSpeedCmd": 1.0, "GwCycle": 3}, 5)


def test_frames_carry_the_counter_and_a_crc_cantools_accepts(proto):
    codec = MessageCodec(proto.schema["EHA_ENCODER"])
    for k in range(20):
        frame = codec.frame({"EncoderStatus": 0, "Position": 1e-4 * k, "SampleTime": k,
                             "SampleSeq": k})
        assert frame.data[1] & 0x0F == k % 16
        assert frame.data[0] == compute_profile2_crc(bytes(frame.data),
                                                     codec.spec.data_ids[k % 16])
        assert codec.decode(frame.data)["Position"] == pytest.approx(1e-4 * k, abs=1e-7)


def test_frames_are_messages_with_can_defaults_and_copies_share_the_payload(proto):
    """A codec frame is the can.Message python-can would make of it; its deepcopy (what the
    virtual bus hands each receiver) equals it in every field and shares the bytes."""
    import copy

    import can

    frame = proto.speed_cmd.frame({"Enable": 1, "MotorSpeedCmd": 2.5, "GwCycle": 9}, 1.25)
    ref = can.Message(arbitration_id=proto.speed_cmd.frame_id, data=frame.data,
                      is_extended_id=False, timestamp=1.25)
    assert isinstance(frame, can.Message) and type(frame.data) is bytes
    fields = [s for s in can.Message.__slots__ if s != "__weakref__"]
    assert {s: getattr(frame, s) for s in fields} == {s: getattr(ref, s) for s in fields}
    frame.channel = "eha-x"
    dup = copy.deepcopy(frame)
    assert dup is not frame and type(dup) is type(frame) and dup.data is frame.data
    assert {s: getattr(dup, s) for s in fields} == {s: getattr(frame, s) for s in fields}
    dup.timestamp, dup.is_rx = 9.0, False              # what the virtual bus sets on its copy
    assert frame.timestamp == 1.25 and frame.is_rx


@pytest.mark.parametrize("name", MESSAGES)
def test_frame_of_fields_equals_the_frame_of_the_dict(proto, name):
    """The positional encoder (the per-cycle command's) gives the bytes of the dict one, or
    the same error, over the signal ranges, the counter advancing alike."""
    by_fields, by_dict = (MessageCodec(proto.schema[name]) for _ in range(2))
    msg = by_dict.message
    app = [msg.get_signal_by_name(n) for n in by_dict.fields]
    base = {s.name: (s.minimum if s.minimum > 0 else 0) for s in app}
    compared = errors = 0
    for s in app:
        named = next(iter(s.choices.values())) if s.choices else "no such choice"
        for v in _sweep(s) + [math.nan, named]:
            values = {**base, s.name: v}
            try:
                ref = by_dict.frame(values, 2.5)
            except (EncodeError, OverflowError, ValueError, TypeError, KeyError) as err:
                with pytest.raises(type(err)):
                    by_fields.frame_fields(2.5, *values.values())
                errors += 1
                continue
            got = by_fields.frame_fields(2.5, *values.values())
            assert ((got.data, got.timestamp, got.arbitration_id)
                    == (ref.data, 2.5, ref.arbitration_id))
            compared += 1
    assert compared > 10 * len(app) and errors >= len(app)
