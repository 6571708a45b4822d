"""DBC schema, E2E-protected codecs and receive-side validation."""

import subprocess
import sys
from pathlib import Path

import can
import cantools
import pytest
from cantools.autosar import compute_profile2_crc
from cantools.database.errors import EncodeError

from eha_hil.config import ConfigError
from eha_hil.protocol import FrameReceiver, Protocol, Rejection, load_schema
from eha_hil.protocol.schema import default_dbc_path
from eha_hil.safety.states import FaultCode, GatewayState

DBC = default_dbc_path()


@pytest.fixture
def proto():
    return Protocol(load_schema())


def test_dbc_loads_strictly_with_its_contract():
    db = cantools.database.load_file(str(DBC), strict=True)
    names = {m.name: m for m in db.messages}
    assert set(names) == {"EHA_SPEED_CMD", "EHA_ENCODER", "EHA_DRIVE_STATUS", "EHA_GW_STATUS",
                          "EHA_RESET_REQ"}
    assert {n.name for n in db.nodes} == {"GW", "DRIVE", "TOOL"}
    cmd, enc = names["EHA_SPEED_CMD"], names["EHA_ENCODER"]
    assert cmd.senders == ["GW"] and enc.senders == ["DRIVE"]
    assert cmd.cycle_time == 1 and enc.cycle_time == 1
    assert names["EHA_DRIVE_STATUS"].cycle_time == 1     # the pressure witness's pressures
    assert 10 <= names["EHA_GW_STATUS"].cycle_time <= 100
    pos = enc.get_signal_by_name("Position")
    assert pos.scale <= 1e-6 and pos.minimum <= -0.5 and pos.maximum >= 0.5 and pos.unit == "m"
    speed = cmd.get_signal_by_name("MotorSpeedCmd")
    assert speed.scale <= 0.01 and speed.minimum <= -500 and speed.maximum >= 500
    assert speed.unit == "rad/s"
    faults = names["EHA_GW_STATUS"].get_signal_by_name("ActiveFault").choices
    assert {int(k): str(v) for k, v in faults.items()} == {int(f): f.name for f in FaultCode}
    states = names["EHA_GW_STATUS"].get_signal_by_name("GwState").choices
    assert {int(k): str(v) for k, v in states.items()} == {int(s): s.name for s in GatewayState}


def test_cantools_dump_loads_the_schema():
    out = subprocess.run([sys.executable, "-m", "cantools", "dump", str(DBC)],
                         capture_output=True, text=True, check=True).stdout
    for name in ("EHA_SPEED_CMD", "EHA_ENCODER", "EHA_DRIVE_STATUS", "EHA_GW_STATUS"):
        assert name in out


def test_strict_encoding_refuses_out_of_range_values(proto):
    with pytest.raises(EncodeError, match='MotorSpeedCmd.*500'):
        proto.speed_cmd.encode({"Enable": 1, "MotorSpeedCmd": 500.5, "GwCycle": 0}, 0)
    with pytest.raises(EncodeError, match="Position"):
        proto.encoder.encode({"EncoderStatus": 0, "Position": -0.51, "SampleTime": 0,
                              "SampleSeq": 0}, 0)


def test_speed_command_frame_byte_for_byte(proto):
    data = proto.speed_cmd.encode({"Enable": 1, "MotorSpeedCmd": 12.345, "GwCycle": 0x1234}, 3)
    # byte1: counter 3 in the low nibble, Enable in bit 12; 12345 counts little-endian; 0x1234
    assert data[1:] == bytes([0x13, 0x39, 0x30, 0x00, 0x34, 0x12, 0x00])
    assert data[0] == compute_profile2_crc(data, proto.schema["EHA_SPEED_CMD"].data_ids[3])


@pytest.mark.parametrize("name, values", [
    ("EHA_SPEED_CMD", {"Enable": 1, "MotorSpeedCmd": -500.0, "GwCycle": 65535}),
    ("EHA_SPEED_CMD", {"Enable": 0, "MotorSpeedCmd": 500.0, "GwCycle": 0}),
    ("EHA_ENCODER", {"EncoderStatus": 0, "Position": 0.5, "SampleTime": 65535, "SampleSeq": 255}),
    ("EHA_ENCODER", {"EncoderStatus": 1, "Position": -0.5, "SampleTime": 0, "SampleSeq": 0}),
    ("EHA_ENCODER", {"EncoderStatus": 0, "Position": 1.23456e-3, "SampleTime": 7, "SampleSeq": 9}),
    ("EHA_DRIVE_STATUS", {"DriveState": 3, "DriveFault": 3, "MotorSpeed": -655.36,
                          "PressureA": -40960000.0, "PressureB": 40940000.0}),
    ("EHA_GW_STATUS", {"GwState": 5, "ActiveFault": 9, "Controller": 1, "LoopOverruns": 65535,
                       "RejectedFrames": 0}),
    ("EHA_RESET_REQ", {"Request": 1}),
])
def test_round_trip_at_range_limits(proto, name, values):
    codec = proto.codecs[name]
    for counter in (0, 15):
        decoded = codec.decode(codec.encode(values, counter))
        assert not isinstance(decoded, Rejection)
        assert decoded["E2E_Counter"] == counter
        for key, v in values.items():
            scale = codec.message.get_signal_by_name(key).scale
            assert decoded[key] == pytest.approx(v, abs=scale / 2 + 1e-12), key


def _encoder_frame(proto, counter=0, position=0.001, seq=0):
    data = proto.encoder.encode({"EncoderStatus": 0, "Position": position, "SampleTime": 100,
                                 "SampleSeq": seq}, counter)
    return can.Message(arbitration_id=proto.encoder.frame_id, data=data, is_extended_id=False)


def test_every_single_bit_flip_is_a_crc_rejection(proto):
    rx = FrameReceiver(proto, ("EHA_ENCODER",))
    good = _encoder_frame(proto)
    flips = 0
    for bit in range(64):
        data = bytearray(good.data)
        data[bit // 8] ^= 1 << (bit % 8)
        got = rx.classify(can.Message(arbitration_id=good.arbitration_id, data=data,
                                      is_extended_id=False))
        assert got == Rejection.E2E_CRC, bit
        flips += 1
    assert rx.rejected[("EHA_ENCODER", Rejection.E2E_CRC)] == flips == 64
    assert rx.rejected_total == 64 and not rx.accepted


def test_each_rejection_reason_is_named_and_counted(proto):
    rx = FrameReceiver(proto, ("EHA_ENCODER",), max_counter_delta=3)
    enc_id = proto.encoder.frame_id
    good0, good1 = _encoder_frame(proto, 0, seq=0), _encoder_frame(proto, 1, seq=1)
    cases = [
        (good0, None),                                             # accepted
        (good0, Rejection.E2E_REPEAT),                             # same counter again
        (good1, None),
        (_encoder_frame(proto, 6, seq=6), Rejection.E2E_JUMP),     # 5 ahead: beyond 3
        (_encoder_frame(proto, 7, seq=7), None),                   # judged against the jump
        (can.Message(arbitration_id=enc_id, data=good0.data[:7], is_extended_id=False),
         Rejection.WRONG_DLC),
        (can.Message(arbitration_id=enc_id, data=bytes(good0.data) + b"\0", is_extended_id=False),
         Rejection.WRONG_DLC),
        (can.Message(arbitration_id=0x555, data=good0.data, is_extended_id=False),
         Rejection.UNKNOWN_ID),
        (can.Message(arbitration_id=enc_id, data=good0.data, is_extended_id=True),
         Rejection.UNKNOWN_ID),
        (can.Message(arbitration_id=enc_id, is_remote_frame=True, dlc=8, is_extended_id=False),
         Rejection.REMOTE_FRAME),
        (can.Message(arbitration_id=0x20000080, is_error_frame=True), Rejection.ERROR_FRAME),
    ]
    for msg, expected in cases:
        got = rx.classify(msg)
        if expected is None:
            assert got is not None and not isinstance(got, Rejection)
        else:
            assert got == expected
    # a schema frame this node does not consume is ignored, not rejected
    cmd = proto.speed_cmd.frame({"Enable": 0, "MotorSpeedCmd": 0.0, "GwCycle": 0})
    assert rx.classify(cmd) is None and rx.ignored == 1
    rejections = sum(1 for _, e in cases if e is not None)
    assert rx.rejected_total == rejections
    assert sum(rx.accepted.values()) == len(cases) - rejections


def test_out_of_range_value_with_a_valid_crc_is_rejected(proto):
    """A sender that bypasses strict encoding: raw position beyond +-0.5 m, CRC recomputed."""
    data = bytearray(proto.encoder.encode({"EncoderStatus": 0, "Position": 0.5, "SampleTime": 0,
                                           "SampleSeq": 0}, 0))
    raw = 6_000_000                                  # 0.6 m in 0.1 um counts
    data[2:5] = raw.to_bytes(3, "little", signed=True)
    data[0] = proto.encoder.crc(data, 0)
    assert proto.encoder.decode(bytes(data)) == Rejection.OUT_OF_RANGE


def test_a_value_outside_the_value_table_is_rejected(proto):
    """DriveState has four named states; 9 fits the 4-bit signal but names nothing."""
    values = {"DriveState": 9, "DriveFault": 0, "MotorSpeed": 0.0, "PressureA": 0.0,
              "PressureB": 0.0}
    data = proto.drive_status.message.encode({**values, "E2E_CRC": 0, "E2E_Counter": 0},
                                             strict=False)
    data = bytearray(data)
    data[0] = proto.drive_status.crc(data, 0)
    assert proto.drive_status.decode(bytes(data)) == Rejection.OUT_OF_RANGE


def test_axis_offsets_identifiers():
    p0, p3 = Protocol(load_schema(axis=0)), Protocol(load_schema(axis=3))
    for name in p0.codecs:
        assert p3.codecs[name].frame_id == p0.codecs[name].frame_id + 3
    with pytest.raises(ConfigError, match="axis"):
        load_schema(axis=16)


def test_schema_that_disagrees_with_the_code_is_refused(tmp_path):
    text = Path(DBC).read_text().replace('9 "BUS_ERROR"', '9 "BUS_FAULT"')
    bad = tmp_path / "bad.dbc"
    bad.write_text(text)
    with pytest.raises(ConfigError, match="ActiveFault"):
        load_schema(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_schema(tmp_path / "missing.dbc")


def test_the_simulated_drive_refuses_a_schema_whose_frames_carry_other_signals():
    from sim_target.node import DriveConfig, DriveNode
    from sim_target.plant import PlantConfig

    def frames(protocol):
        sent = []
        drive = DriveNode(PlantConfig.preset("paper"), DriveConfig(), protocol, sent.append)
        drive.advance_to(0.0025)
        return sent

    schema = load_schema()
    plain = frames(Protocol(schema))
    # the node passes its values in signal order (no dict a frame): a schema that orders them
    # otherwise is given them in its own order, the same frames
    shuffled = Protocol(schema)
    shuffled.drive_status.fields = tuple(reversed(shuffled.drive_status.fields))
    shuffled.drive_status._layout = None       # (encoded by name through cantools)
    assert [(f.arbitration_id, f.data) for f in frames(shuffled)] == \
        [(f.arbitration_id, f.data) for f in plain]
    other = Protocol(schema)
    other.drive_status.fields = other.drive_status.fields[:-1] + ("PressureC",)
    with pytest.raises(ConfigError) as err:
        DriveNode(PlantConfig.preset("paper"), DriveConfig(), other, lambda msg: None)
    assert "EHA_DRIVE_STATUS" in str(err.value) and "PressureC" in str(err.value)


def test_a_send_the_drive_bus_refuses_is_counted_whether_it_raises_or_returns_false():
    from sim_target.node import DriveConfig, DriveNode
    from sim_target.plant import PlantConfig

    def raising(msg):
        raise can.CanError("bus off")

    for send in (lambda msg: False, raising):        # BusIO.send's way, python-can's way
        drive = DriveNode(PlantConfig.preset("paper"), DriveConfig(), Protocol(load_schema()),
                          send)
        drive.advance_to(0.0095)       # ten encoder and ten status frames
        assert drive.samples_sent == 10
        assert drive.send_failures == 20


def test_a_schema_is_parsed_once_until_its_file_changes(tmp_path):
    import os

    dbc = tmp_path / "eha.dbc"
    text = default_dbc_path().read_text()
    dbc.write_text(text)
    first = load_schema(dbc)
    assert load_schema(dbc) is first
    assert load_schema(dbc, axis=1) is not first and load_schema(dbc, axis=1).axis == 1
    # changed on disk: read and checked anew, even rewritten in place at the same size with
    # its time stamps put back (cp -p, rsync -t): a broken file is refused, never served
    stamps = dbc.stat()
    dbc.write_text(text.replace("EHA_RESET_REQ", "EHA_RESET_XXX"))
    os.utime(dbc, ns=(stamps.st_atime_ns, stamps.st_mtime_ns))
    with pytest.raises(ConfigError, match="lacks message EHA_RESET_REQ"):
        load_schema(dbc)
    other = text + "\n"            # a byte more, still valid
    dbc.write_text(other)
    again = load_schema(dbc)
    assert again is not first and again.specs.keys() == first.specs.keys()


def test_two_nodes_share_the_generated_codecs_but_not_their_counters():
    schema = load_schema()
    a, b = Protocol(schema), Protocol(schema)
    assert a.encoder.decode is b.encoder.decode          # one generated decoder
    assert a.encoder._layout is b.encoder._layout
    frame_a1 = a.encoder.frame_fields(0.0, 0, 0.001, 1, 1)
    frame_a2 = a.encoder.frame_fields(0.0, 0, 0.001, 1, 1)
    frame_b1 = b.encoder.frame_fields(0.0, 0, 0.001, 1, 1)
    counters = [f.data[1] & 0x0F for f in (frame_a1, frame_a2, frame_b1)]
    assert counters == [0, 1, 0]                          # each sender its own alive counter
    assert frame_a1.data == frame_b1.data
    assert a.encoder.decode(frame_a2.data)["Position"] == pytest.approx(0.001, abs=1e-6)
