"""Drive profiles: a drive described by the user's DBC files (``profile = "dbc"``).

The mapping is refused key by key against its files; each role's codec is cross-checked against
cantools; the whole chain runs in lock-step against the simulated drive speaking the same
frames (the ODrive example of examples/dbc-drive), with its faults stopping the motor.
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
from pathlib import Path

import can
import cantools
import numpy as np
import pytest

from eha_hil.cli import main
from eha_hil.config import ConfigError
from eha_hil.drives import DbcMapping, DriveProfileConfig, protocol_for
from eha_hil.drives.dbc import mapping_problems
from eha_hil.gateway.config import GatewayConfig
from eha_hil.protocol import FrameReceiver, Rejection, load_schema
from eha_hil.protocol.schema import default_dbc_path
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.safety.states import FaultCode, GatewayState
from eha_hil.settings import load_settings
from eha_hil.timing.config import TimingConfig
from sim_target.faults import parse_fault
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig

ROOT = Path(__file__).resolve().parents[1]
ODRIVE = ROOT / "examples" / "dbc-drive"
SCHEMA = load_schema()
TS = 1e-3


def odrive_config(**changes) -> GatewayConfig:
    gw = load_settings(ODRIVE / "gateway.toml").gateway
    if changes:
        gw = dataclasses.replace(gw, drive=dataclasses.replace(
            gw.drive, dbc=dataclasses.replace(gw.drive.dbc, **changes)))
    return gw


def odrive_db() -> cantools.database.can.Database:
    db = cantools.database.can.Database(strict=True)
    for name in ("odrive-cansimple.dbc", "linear-encoder.dbc"):
        db.add_dbc_file(str(ODRIVE / name))
    return db


def lockstep(gw: GatewayConfig, duration: float = 2.5, faults=(), **kw):
    return run_lockstep(gw, PlantConfig.preset("realistic"), DriveConfig(), duration,
                        faults=[parse_fault(f) for f in faults], **kw)


# -- the configuration ---------------------------------------------------------------------------
def test_the_example_loads_with_its_files_relative_to_it():
    drive = odrive_config().drive
    assert drive.profile == "dbc"
    assert [Path(f) for f in drive.dbc.files] == [ODRIVE / "odrive-cansimple.dbc",
                                                  ODRIVE / "linear-encoder.dbc"]
    assert [f.message for f in drive.dbc.on_arm] == ["Set_Controller_Mode", "Set_Axis_State"]
    assert drive.dbc.on_arm[0].signals == (("Control_Mode", "VELOCITY_CONTROL"),
                                           ("Input_Mode", "PASSTHROUGH"))
    assert drive.dbc.on_stop[0].signals == (("Axis_Requested_State", "IDLE"),)


def test_check_config_names_every_problem_of_a_mapping_by_its_key(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(f'''
[drive]
profile = "dbc"
[drive.dbc]
files = ["{ODRIVE / 'odrive-cansimple.dbc'}", "{ODRIVE / 'linear-encoder.dbc'}"]
command = "Set_Input_Vel.No_Such_Signal"
command_per_rad_s = 0.159155
position = "No_Such_Message.Position"
position_m_per_unit = 1e-6
sequence = "Heartbeat.Axis_State"
heartbeat = "Heartbeat"
fault = ["Set_Axis_State.Axis_Requested_State"]
[[drive.dbc.on_arm]]
message = "Set_Axis_State"
signals = {{ Axis_Requested_State = "FULL_SPEED_AHEAD" }}
[timing]
age_source = "receive"
''')
    assert main(["check-config", str(path), "--json"]) == 2
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] is False
    by_key = {p["key"]: p["reason"] for p in out["problems"]}
    assert set(by_key) == {"drive.dbc.command", "drive.dbc.position", "drive.dbc.fault[0]",
                           "drive.dbc.on_arm[0].signals.Axis_Requested_State"}
    assert "no signal 'No_Such_Signal'" in by_key["drive.dbc.command"]
    assert "Input_Vel" in by_key["drive.dbc.command"]          # what the message has
    assert "no message 'No_Such_Message'" in by_key["drive.dbc.position"]
    assert "not in the heartbeat message Heartbeat" in by_key["drive.dbc.fault[0]"]
    assert "CLOSED_LOOP_CONTROL" in by_key["drive.dbc.on_arm[0].signals.Axis_Requested_State"]
    # the same file as text: one line per problem, each with its key
    assert main(["check-config", str(path)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 4 and all(f": {k}: " in "".join(lines) for k in by_key)


def test_a_mapping_that_cannot_run_is_refused_before_its_files_are_read():
    with pytest.raises(ConfigError) as err:
        DriveProfileConfig(profile="dbc", dbc=DbcMapping(files=("x.dbc",), command="A.B",
                                                         position="C.D",
                                                         position_m_per_unit=1e-6))
    assert err.value.field == "drive.dbc.command_per_rad_s"
    with pytest.raises(ConfigError) as err:
        DbcMapping(command="Set_Input_Vel")
    assert err.value.field == "drive.dbc.command" and "MESSAGE.SIGNAL" in err.value.reason
    with pytest.raises(ConfigError) as err:
        DriveProfileConfig(profile="dbc", dbc=dataclasses.replace(
            odrive_config().drive.dbc, heartbeat=""))
    assert err.value.field == "drive.dbc.fault" and "heartbeat" in err.value.reason
    with pytest.raises(ConfigError) as err:
        DbcMapping(command_per_rad_s=0.0)
    assert err.value.field == "drive.dbc.command_per_rad_s"


def test_a_command_too_narrow_for_the_speed_limit_and_an_identifier_of_ours_are_refused(
        tmp_path):
    dbc = tmp_path / "narrow.dbc"
    dbc.write_text('''VERSION ""
NS_ :
BS_:
BU_: A B
BO_ 16 Cmd: 2 A
 SG_ Speed : 0|16@1- (0.001,0) [-32.768|32.767] "rev/s" B
BO_ 800 Pos: 4 B
 SG_ X : 0|32@1- (1,0) [-100000|100000] "um" A
''')
    mapping = DbcMapping(files=(str(dbc),), command="Cmd.Speed", command_per_rad_s=0.159155,
                         position="Pos.X", position_m_per_unit=1e-6)
    problems = {p.field: p.reason for p in mapping_problems(mapping, SCHEMA, 300.0)}
    assert set(problems) == {"drive.dbc.command", "drive.dbc.position"}
    assert "+-205.881 rad/s" in problems["drive.dbc.command"]
    assert "limits.w_max = 300 rad/s" in problems["drive.dbc.command"]
    assert "EHA_GW_STATUS" in problems["drive.dbc.position"]
    assert mapping_problems(mapping, load_schema(axis=1), 200.0) == []   # axis 1: 0x321
    with pytest.raises(ConfigError) as err:     # what a run is refused with: the first
        protocol_for(SCHEMA, DriveProfileConfig("dbc", mapping), 300.0)
    assert err.value.field == "drive.dbc.command"


def test_the_dbc_profile_refuses_ages_from_stamps_it_does_not_have(tmp_path):
    gw = odrive_config()
    gw = dataclasses.replace(gw, timing=dataclasses.replace(gw.timing, age_source="stamp"))
    with pytest.raises(ConfigError) as err:
        lockstep(gw, 0.1)
    assert err.value.field == "timing.age_source" and "receive" in err.value.reason
    text = (ODRIVE / "gateway.toml").read_text().replace('age_source = "receive"', "")
    text = text.replace('"odrive-cansimple.dbc", "linear-encoder.dbc"',
                        f'"{ODRIVE / "odrive-cansimple.dbc"}", "{ODRIVE / "linear-encoder.dbc"}"')
    path = tmp_path / "stamp.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_settings(path)
    assert err.value.field == "timing.age_source"
    assert TimingConfig().age_source == "stamp"        # the default that a dbc file must set


def test_check_config_says_what_the_supervisor_cannot_watch(capsys):
    assert main(["check-config", str(ODRIVE / "gateway.toml"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["drive"]["profile"] == "dbc"
    notes = out["drive"]["notes"]
    assert any(n.startswith("pressure witness off: no pressure signals") for n in notes)
    assert any(n.startswith("end-to-end protection off") for n in notes)
    assert not any(n.startswith("replay check off") for n in notes)   # it has a counter
    bare = dataclasses.replace(odrive_config().drive.dbc, sequence="", heartbeat="", fault=())
    notes = protocol_for(SCHEMA, DriveProfileConfig("dbc", bare), 300.0).notes
    assert any(n.startswith("replay check off") for n in notes)
    assert any(n.startswith("drive status watch off") for n in notes)


# -- the codecs, against cantools ----------------------------------------------------------------
def test_the_codecs_of_the_roles_agree_with_cantools():
    db = odrive_db()
    proto = protocol_for(SCHEMA, odrive_config().drive, 300.0)
    # the setpoint: a float32 in rev/s, 0 unless enabled
    cmd = db.get_message_by_name("Set_Input_Vel")
    frame = proto.speed_cmd.frame_fields(0.0, 1, 100.0, 7)
    assert frame.arbitration_id == cmd.frame_id and not frame.is_extended_id
    assert cmd.decode(frame.data)["Input_Vel"] == pytest.approx(15.9155, rel=1e-6)
    assert cmd.decode(proto.speed_cmd.frame_fields(0.0, 0, 100.0, 8).data)["Input_Vel"] == 0.0
    assert proto.speed_cmd.decode(frame.data)["MotorSpeedCmd"] == pytest.approx(100.0, rel=1e-6)
    # the position: big-endian, signed, 0.1 um, an extended identifier
    pos = db.get_message_by_name("LinEnc_Position")
    frame = proto.encoder.frame_fields(0.0, 0, -0.0123456, 0, 300)
    assert frame.is_extended_id and frame.arbitration_id == 0x18FF1003
    raw = pos.decode(frame.data)
    assert raw["Position"] == pytest.approx(-12345.6) and raw["Sample_Counter"] == 300 % 256
    values = proto.encoder.decode(cantools_frame(pos, Position=2500.0, Sample_Counter=9,
                                                 Status=0))
    assert values["Position"] == pytest.approx(2.5e-3) and values["SampleTime"] == 0
    # the heartbeat: a fault named by its value table
    hb = db.get_message_by_name("Heartbeat")
    status = proto.drive_status.decode(cantools_frame(hb, Axis_Error=8192, Axis_State=8,
                                                      Procedure_Result=0,
                                                      Trajectory_Done_Flag=0))
    assert status["DriveState"] == 3 and status["DriveFaultName"] == (
        "Heartbeat.Axis_Error = MOTOR_OVER_TEMP")
    healthy = proto.drive_status.decode(cantools_frame(hb, Axis_Error=0, Axis_State=8,
                                                       Procedure_Result=0,
                                                       Trajectory_Done_Flag=0))
    assert healthy["DriveState"] == 1 and math.isnan(healthy["PressureA"])
    # an on_arm frame: value-table names resolved
    arm = proto.arm_frames(0.0)
    assert [db.get_message_by_frame_id(f.arbitration_id).decode(f.data)
            for f in arm] == [{"Control_Mode": "VELOCITY_CONTROL", "Input_Mode": "PASSTHROUGH"},
                              {"Axis_Requested_State": "CLOSED_LOOP_CONTROL"}]


def cantools_frame(message, **values) -> bytes:
    return message.encode(values, strict=True)


def test_the_compiled_layout_encodes_and_decodes_as_cantools_does():
    """A message of little-endian integer signals (eha.dbc's, mapped without E2E) runs on the
    compiled layout: every payload is cantools' to the byte, every decode its values."""
    mapping = DbcMapping(files=(str(default_dbc_path()),), command="EHA_SPEED_CMD.MotorSpeedCmd",
                         command_per_rad_s=1.0, position="EHA_ENCODER.Position",
                         position_m_per_unit=1.0, sequence="EHA_ENCODER.SampleSeq")
    proto = protocol_for(load_schema(axis=2), DriveProfileConfig("dbc", mapping), 300.0)
    assert proto.speed_cmd._layout is not None and proto.encoder._layout is not None
    db = cantools.database.load_file(str(default_dbc_path()))
    cmd, enc = db.get_message_by_name("EHA_SPEED_CMD"), db.get_message_by_name("EHA_ENCODER")
    rng = np.random.default_rng(1)
    for speed in [0.0, 299.9999, -300.0, 0.0005, -0.0015, *rng.uniform(-300, 300, 50)]:
        frame = proto.speed_cmd.frame_fields(0.0, 1, float(speed), 0)
        expected = cmd.encode({"E2E_CRC": 0, "E2E_Counter": 0, "Enable": 0, "GwCycle": 0,
                               "MotorSpeedCmd": float(speed)}, strict=True)
        assert frame.data == expected, speed
    for x in [0.0, 0.1234567, -0.4999999, *rng.uniform(-0.5, 0.5, 50)]:
        data = enc.encode({"E2E_CRC": 0, "E2E_Counter": 0, "EncoderStatus": 0,
                           "Position": float(x), "SampleTime": 0, "SampleSeq": 3}, strict=True)
        assert proto.encoder.decode(data)["Position"] == enc.decode(data)["Position"]


def test_whole_byte_signals_are_read_and_written_as_cantools_does():
    """The ODrive example's signals fill whole bytes (float32, big-endian int32 and uint8,
    uint32): read and written with struct, to the byte and the value cantools gives."""
    db = odrive_db()
    proto = protocol_for(SCHEMA, odrive_config().drive, 300.0)
    assert proto.speed_cmd.fast and proto.encoder.fast and proto.drive_status.fast
    cmd, pos = db.get_message_by_name("Set_Input_Vel"), db.get_message_by_name("LinEnc_Position")
    rng = np.random.default_rng(2)
    for speed in [0.0, 1e-7, -299.99, *rng.uniform(-300, 300, 100)]:
        data = proto.speed_cmd.frame_fields(0.0, 1, float(speed), 0).data
        assert data == cmd.encode({"Input_Vel": float(speed) * 0.159155, "Input_Torque_FF": 0.0})
    for x, seq in [(0.0, 0), (-0.19999, 255), (0.1234567, 17),
                   *zip(rng.uniform(-0.2, 0.2, 100), rng.integers(0, 256, 100))]:
        data = proto.encoder.frame_fields(0.0, 0, float(x), 0, int(seq)).data
        assert data == pos.encode({"Position": round((x * 1e6) / 0.1) * 0.1,
                                   "Sample_Counter": int(seq), "Status": 0})
        assert proto.encoder.decode(data)["Position"] == pytest.approx(
            pos.decode(data)["Position"] * 1e-6, abs=1e-12)
    with pytest.raises(ValueError, match="outside"):      # beyond the DBC's range, as strict
        proto.encoder._encode({"Position": 200000.2})
    bad = pos.encode({"Position": 0.0, "Sample_Counter": 0, "Status": 0}, strict=False)
    bad = (300000 * 10).to_bytes(4, "big", signed=True) + bad[4:]
    assert proto.encoder.decode(bad) is Rejection.OUT_OF_RANGE


def test_a_frame_that_fails_is_rejected_by_name_and_another_multiplexed_one_ignored(tmp_path):
    dbc = tmp_path / "mux.dbc"
    dbc.write_text('''VERSION ""
NS_ :
	SIG_VALTYPE_
BS_:
BU_: A B
BO_ 16 Cmd: 4 A
 SG_ Speed : 0|32@1- (1,0) [0|0] "" B
BO_ 32 Enc: 8 B
 SG_ Page M : 0|8@1+ (1,0) [0|255] "" A
 SG_ X m0 : 8|32@1- (1,0) [0|0] "" A
 SG_ Seq m0 : 40|4@1+ (1,0) [0|15] "" A
 SG_ Temperature m1 : 8|16@1- (0.1,0) [-50|150] "degC" A
SIG_VALTYPE_ 16 Speed : 1;
SIG_VALTYPE_ 32 X : 1;
''')
    mapping = DbcMapping(files=(str(dbc),), command="Cmd.Speed", command_per_rad_s=1.0,
                         position="Enc.X", position_m_per_unit=1e-3, sequence="Enc.Seq")
    proto = protocol_for(SCHEMA, DriveProfileConfig("dbc", mapping), 300.0)
    enc = cantools.database.load_file(str(dbc)).get_message_by_name("Enc")
    rx = FrameReceiver(proto, ("EHA_ENCODER",), node_sequenced=("EHA_ENCODER",))

    def frame(**values):
        return can.Message(arbitration_id=32, data=enc.encode(values), is_extended_id=False)

    seqs = [rx.classify(frame(Page=0, X=1.5, Seq=s)).values["SampleSeq"] for s in (14, 15, 0, 1)]
    assert seqs == [14, 15, 16, 17]           # a 4-bit counter unwrapped to the 8-bit sequence
    assert rx.classify(frame(Page=1, Temperature=25.0)) is None and rx.ignored == 1
    got = rx.classify(frame(Page=0, X=2.0, Seq=2))
    assert got.values["Position"] == pytest.approx(2e-3)
    nan = bytes([0]) + struct.pack("<f", math.nan) + bytes([3, 0, 0])
    def raw(arbitration_id, data):
        return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)

    assert rx.classify(raw(32, nan)) is Rejection.NON_FINITE
    assert rx.classify(raw(32, bytes(7))) is Rejection.WRONG_DLC
    assert rx.classify(raw(0x7FF, bytes(8))) is Rejection.UNKNOWN_ID
    assert rx.rejected[("EHA_ENCODER", Rejection.NON_FINITE)] == 1


def test_the_simulated_drive_holds_the_motor_until_every_on_arm_frame_came_in_order():
    proto = protocol_for(SCHEMA, odrive_config().drive, 300.0)
    gate = proto.drive_gate()
    mode, closed_loop = proto.arm_frames(0.0)
    (idle,) = proto.stop_frames(0.0)
    assert not gate.armed
    assert gate.take(closed_loop) == "step" and not gate.armed   # out of order: not counted
    assert gate.take(mode) == "step" and gate.take(closed_loop) == "arm" and gate.armed
    assert gate.take(idle) == "stop" and not gate.armed
    setpoint = can.Message(arbitration_id=0x6D, data=bytes(8), is_extended_id=False)
    assert gate.take(setpoint) is None


# -- the whole chain in lock-step ------------------------------------------------------------------
def test_the_odrive_example_tracks_as_the_eha_drive_does_and_arms_and_stops_it(tmp_path):
    log = tmp_path / "odrive.log"
    r = lockstep(odrive_config(), 3.0, log_path=log)
    s = r.summary()
    eha = lockstep(GatewayConfig(timing=TimingConfig(age_source="receive")), 3.0).summary()
    assert s["fault_events"] == [] and r.gateway.state == GatewayState.STOPPED
    assert s["rms_error_m"] < 1.2 * eha["rms_error_m"] and s["rms_error_m"] < 5e-6
    rx = s["frames"]["gateway_rx"]
    assert rx["rejected_total"] == 0 and rx["accepted"]["EHA_ENCODER"] == 3000
    assert 290 <= rx["accepted"]["EHA_DRIVE_STATUS"] <= 310       # the DBC's 10 ms heartbeat
    frames = list(can.LogReader(str(log)))
    db = odrive_db()
    sent = [(f.arbitration_id, db.get_message_by_frame_id(f.arbitration_id).decode(
                f.data, decode_choices=False))
            for f in frames if f.arbitration_id in (0x67, 0x6B, 0x6D)]
    moving = [i for i, (fid, v) in enumerate(sent) if fid == 0x6D and v["Input_Vel"] != 0.0]
    arm = [i for i, (fid, v) in enumerate(sent) if fid in (0x67, 0x6B)
           and v.get("Axis_Requested_State", 8) == 8]
    assert len(arm) == 2 and arm[1] < moving[0]          # armed before the first setpoint
    stops = [i for i, (fid, v) in enumerate(sent) if fid == 0x67
             and v["Axis_Requested_State"] == 1]
    assert len(stops) == 1 and stops[0] > moving[-1]     # and stopped after the last
    assert r.drive.drive_state.name == "READY" and not r.drive._gate.armed


def test_a_drive_fault_in_the_heartbeat_stops_the_motor_and_the_drive():
    r = lockstep(odrive_config(), 2.5, faults=["drive-fault@1.5"])
    first = r.gateway.fault_events[0]
    assert first.code == FaultCode.DRIVE_FAULT
    assert first.detail == "drive reports fault Heartbeat.Axis_Error = 3"
    assert 1.5 <= first.t <= 1.5 + 0.010 + 2 * TS           # within one heartbeat
    assert r.summary()["max_abs_command_after_fault_rad_s"] == 0.0
    rec = r.drive.record.arrays()
    assert np.all(rec["command"][rec["t"] > first.t + 2 * TS] == 0.0)
    assert not r.drive._gate.armed                            # the on_stop frame came


def test_a_silent_heartbeat_or_encoder_stops_the_motor():
    def heartbeat_stops(k, gateway, drive):
        if k == 1500:
            drive._status_period = 1e9
    r = lockstep(odrive_config(), 2.0, on_cycle=heartbeat_stops)
    first = r.gateway.fault_events[0]
    assert first.code == FaultCode.DRIVE_STATUS_TIMEOUT
    assert 1.5 + 0.045 <= first.t <= 1.5 + 0.05 + 0.012    # the mapping's 50 ms, +1 heartbeat
    rec = r.drive.record.arrays()
    assert np.all(rec["command"][rec["t"] > first.t + 2 * TS] == 0.0)
    r = lockstep(odrive_config(), 2.0, faults=["silence@1.5"])
    first = r.gateway.fault_events[0]
    assert first.code == FaultCode.ENCODER_TIMEOUT and first.t <= 1.5 + 0.01
    rec = r.drive.record.arrays()
    assert np.all(rec["command"][rec["t"] > first.t + 2 * TS] == 0.0)


def eha_dbc_mapping(e2e: str) -> DbcMapping:
    return DbcMapping(files=(str(default_dbc_path()),), command="EHA_SPEED_CMD.MotorSpeedCmd",
                      command_per_rad_s=1.0, position="EHA_ENCODER.Position",
                      position_m_per_unit=1.0, sequence="EHA_ENCODER.SampleSeq",
                      heartbeat="EHA_DRIVE_STATUS", fault=("EHA_DRIVE_STATUS.DriveFault",),
                      e2e=e2e)


@pytest.mark.parametrize("e2e", ["none", "dbc"])
def test_the_dbc_profile_on_eha_dbc_runs_the_eha_profile_to_the_last_bit(e2e):
    timing = TimingConfig(age_source="receive")
    eha = lockstep(GatewayConfig(timing=timing), 2.0)
    mapped = lockstep(GatewayConfig(timing=timing,
                                    drive=DriveProfileConfig("dbc", eha_dbc_mapping(e2e))), 2.0)
    for field in ("y", "command", "state"):
        assert np.array_equal(eha.rows[field], mapped.rows[field], equal_nan=True), field


def test_a_mapping_with_e2e_from_the_dbc_rejects_a_corrupted_frame():
    """eha.dbc's own messages mapped with e2e = "dbc": its CRCs and counters are checked."""
    gw = GatewayConfig(timing=TimingConfig(age_source="receive"),
                       drive=DriveProfileConfig("dbc", eha_dbc_mapping("dbc")))
    r = lockstep(gw, 2.5, faults=["crc@1.5,n=1"])
    s = r.summary()
    assert s["fault_events"] == [] and s["rms_error_m"] < 5e-6
    assert s["frames"]["gateway_rx"]["rejected"] == {"EHA_ENCODER:e2e_crc": 1}
    assert not any(n.startswith("end-to-end protection off") for n in r.gateway.protocol.notes)


def test_the_drive_in_its_own_process_speaks_the_profile_in_real_time():
    """The demo's drive process (the profile pickled into it): a real-time run on a loaded host
    may fault, but the frames flow both ways and the motor ends commanded to stop."""
    from eha_hil.runs.realtime_demo import run_realtime_demo

    r = run_realtime_demo(odrive_config(), PlantConfig.preset("realistic"),
                          DriveConfig(watchdog_s=0.5), 1.0, real_time=False)
    s = r.summary()
    assert s["frames"]["gateway_rx"]["accepted"]["EHA_ENCODER"] > 300, s["frames"]
    assert s["drive"]["rx"]["accepted"]["EHA_SPEED_CMD"] > 300, s["drive"]
    rec = r.drive.record.arrays()
    assert rec["command"][-1] == 0.0
    if not s["fault_events"]:      # armed by the on_arm frames (it moved), and stopped
        assert np.abs(rec["command"]).max() > 1.0 and s["drive"]["final_state"] == "READY"


@pytest.mark.parametrize("example, sample, signal, command", [
    ("dbc-drive", "LinEnc_Position", "Position", "Set_Input_Vel"),
    ("cia402", "TPDO1_node2", "PositionActualValue", "RPDO1_node2"),
])
def test_an_observer_decodes_each_profile_by_the_drives_own_names(example, sample, signal,
                                                                  command, tmp_path):
    """`log --decoded`, `monitor` and `plot` read the bus through the drive profile's database:
    the vendor's DBC files, or a CiA 402 node's messages from its PDO mapping, which
    `log --export-dbc` writes out for other tools."""
    from eha_hil.bus.view import ACCEPTED, BusView, frame_log_columns
    from eha_hil.cli.common import observed_protocol
    from eha_hil.cli.log import DecodedCsv

    config = ROOT / "examples" / example / "gateway.toml"
    settings = load_settings(config)
    log = tmp_path / "run.log"
    r = run_lockstep(settings.gateway, PlantConfig.preset("realistic"), DriveConfig(), 1.0,
                     log_path=log)
    assert r.gateway.fault_events == []
    frames = list(can.LogReader(str(log)))
    view = BusView(observed_protocol(settings, None, 0))
    decoded = [view.classify(f) for f in frames]
    samples = [f for f in decoded if f.message == sample]
    assert len(samples) >= 990 and {f.verdict for f in samples} == {ACCEPTED}
    assert {f.role for f in samples} == {"EHA_ENCODER"}
    # the signal in the drive's units, the gateway's reading in metres: the same position
    scale = 1e-6 if example == "dbc-drive" else 1.0
    assert max(abs(f.values[signal] * scale - f.role_values["Position"])
               for f in samples) < 1e-9
    assert view.frames[command] >= 990 and "-" not in view.frames
    csv_path = tmp_path / "decoded.csv"
    out = DecodedCsv(csv_path, view)
    for f in decoded[:50]:
        out.write(f)
    out.close()
    header = csv_path.read_text().splitlines()[0].split(",")
    assert any(c.startswith(f"{sample}.{signal}") for c in header)
    # plot's columns from the frame log, through the roles
    cols, _ = frame_log_columns(frames, observed_protocol(settings, None, 0))
    assert cols["t"].size >= 990 and np.nanmax(np.abs(cols["command"])) > 0.1
    # the database as a DBC other tools read
    dbc = tmp_path / "bus.dbc"
    assert main(["log", "--config", str(config), "--interface", "virtual", "--channel",
                 f"eha-export-{example}", "--duration", "0.05", "--quiet",
                 "--export-dbc", str(dbc)]) == 0
    db = cantools.database.load_file(str(dbc))
    raw = next(f for f in frames if f.arbitration_id == samples[-1].frame_id)
    assert db.decode_message(raw.arbitration_id, raw.data)[signal] == pytest.approx(
        view.messages[sample].decode(raw.data)[signal])


# The fault matrix in the two drive profiles for the injections that apply (a profile without
# E2E has no CRC or counter to corrupt: those are refused). Without a sample time or pressures
# some faults are seen by another check than with the EHA drive: a jam is a held reading
# (no pressure witness to tell it from a stuck encoder), a 5 kN load a runaway the model
# rejects, a frame of the wrong length a missing sample (no E2E counts it bad first).
PROFILE_MATRIX = [
    ("silence@1.5", {"ENCODER_TIMEOUT"}, 0.005),
    ("drop@1.5,n=20", {"ENCODER_TIMEOUT"}, 0.005),
    ("delay@1.5,ms=20", {"ENCODER_TIMEOUT"}, 0.005),
    ("dlc@1.5,len=5,n=20", {"ENCODER_TIMEOUT", "BAD_FRAME"}, 0.005),
    ("jump@1.5,mm=5", {"ENCODER_IMPLAUSIBLE"}, 0.004),
    ("stuck@1.5", {"ENCODER_STUCK"}, 0.035),
    ("block@1.5", {"ENCODER_STUCK"}, 0.035),
    ("load@1.5,newtons=5000", {"ENCODER_IMPLAUSIBLE"}, 0.035),
    ("drive-fault@1.5", {"DRIVE_FAULT"}, 0.002),
    ("sto@1.5", {"TRACKING_ERROR", "DRIVE_FAULT"}, 0.35),
]


@pytest.mark.parametrize("example", ["dbc-drive", "cia402"])
@pytest.mark.parametrize("inject, expected, within", PROFILE_MATRIX,
                         ids=[m[0] for m in PROFILE_MATRIX])
def test_the_fault_matrix_in_each_profile_stops_the_motor(example, inject, expected, within):
    gw = load_settings(ROOT / "examples" / example / "gateway.toml").gateway
    r = run_lockstep(gw, PlantConfig.preset("realistic"), DriveConfig(), 1.9,
                     faults=[parse_fault(inject)])
    s = r.summary()
    first = r.gateway.fault_events[0]
    assert first.code.name in expected, s["fault_events"]
    assert 1.5 <= first.t <= 1.5 + within + 1e-9
    assert s["first_safe_command_after_fault_s"] <= 2e-3
    assert s["max_abs_command_after_fault_rad_s"] == 0.0
    assert r.gateway.state == GatewayState.STOPPED
    rec = r.drive.record.arrays()
    assert np.all(rec["command"][rec["t"] > first.t + 2e-3] == 0.0)


@pytest.mark.parametrize("example", ["dbc-drive", "cia402"])
def test_an_injection_the_profile_cannot_play_is_refused(example, capsys):
    config = str(ROOT / "examples" / example / "gateway.toml")
    assert main(["demo", "--lockstep", "--config", config, "--inject", "crc@1,n=3"]) == 2
    assert "crc@1,n=3: this drive profile's frames carry no CRC" in capsys.readouterr().err


@pytest.mark.parametrize("example", ["dbc-drive", "cia402"])
def test_fuzzing_the_mapped_messages_ends_in_a_safe_stop(example):
    """Random, bit-flipped, replayed and cut frames on the profile's own identifiers (in
    their format: the linear encoder's is extended). Without E2E a forged frame cannot be told
    from a genuine one; what holds is that none raises, every frame is counted once, and a
    forged fault report is a fault with the motor at zero, not a drive left running."""
    from eha_hil.protocol.fuzz import run_fuzzed_lockstep

    gw = load_settings(ROOT / "examples" / example / "gateway.toml").gateway
    gw = dataclasses.replace(gw, safety=dataclasses.replace(gw.safety, bad_frame_limit=10**9))
    r, fuzzer, drained = run_fuzzed_lockstep(0.5, 2026, 3, gw)
    protocol = r.gateway.protocol
    mapped = {(protocol.encoder.frame_id, bool(getattr(protocol.encoder, "is_extended", False))),
              (protocol.drive_status.frame_id, False)}
    assert mapped <= set(fuzzer.ids)
    assert r.rows.size == 500                     # every cycle ran: nothing raised
    rx = r.gateway.receiver
    assert sum(rx.accepted.values()) + rx.ignored + rx.rejected_total == drained
    reasons = {reason for (_, reason) in rx.rejected}
    assert {Rejection.WRONG_DLC, Rejection.REMOTE_FRAME, Rejection.UNKNOWN_ID} <= reasons
    if example == "dbc-drive":                    # its sample counter rejects the replays
        assert Rejection.SAMPLE_SEQ in reasons
    first = r.gateway.fault_events[0]
    assert first.code == FaultCode.DRIVE_FAULT and first.t < 0.1
    s = r.summary()
    assert s["max_abs_command_after_fault_rad_s"] == 0.0
    rec = r.drive.record.arrays()
    assert np.all(rec["command"][rec["t"] > first.t + 2e-3] == 0.0)


@pytest.mark.parametrize("example", ["dbc-drive", "cia402"])
def test_commissioning_runs_against_the_simulated_drive_of_each_profile(example, capsys):
    """step-test and sweep with --demo --lockstep speak the configured profile: the same
    controller, the same figures within what a sample a period old costs."""
    config = str(ROOT / "examples" / example / "gateway.toml")
    assert main(["step-test", "--demo", "--lockstep", "--config", config, "--steps", "0.5:+1",
                 "--hold", "0.8", "--json"]) == 0
    run = json.loads(capsys.readouterr().out)["runs"][0]
    assert run["complete"] and run["fault_events"] == []
    (step,) = run["steps"]
    assert step["target_m"] == pytest.approx(1e-3)
    assert step["rise_time_s"] < 0.08 and step["overshoot_pct"] < 20
    assert abs(step["steady_state_error_m"]) < 20e-6
    assert main(["sweep", "--demo", "--lockstep", "--config", config, "--from", "1", "--to",
                 "10", "--points", "2", "--json"]) == 0
    sweep = json.loads(capsys.readouterr().out)
    assert sweep["complete"] and sweep["fault_events"] == []
    gains = [p["gain_db"] for p in sweep["points"]]
    assert len(gains) == 2 and abs(gains[0]) < 0.5 and abs(gains[1]) < 3.0


@pytest.mark.parametrize("example", ["dbc-drive", "cia402"])
def test_the_scorecard_in_lock_step_scores_the_configured_profile(example, monkeypatch):
    """`scorecard --config FILE --lockstep` runs each case through the file's drive profile
    (its files found beside it, as `run` finds them), not the eha drive's frames."""
    import argparse

    from eha_hil.cli.scorecard import rig_from_args
    from eha_hil.scoring import cases
    from eha_hil.scoring.corners import CORNERS

    seen = []
    real = cases.run_lockstep

    def spy(gw, *args, **kw):
        seen.append(gw)
        return real(gw, *args, **kw)

    monkeypatch.setattr(cases, "run_lockstep", spy)
    args = argparse.Namespace(config=str(ROOT / "examples" / example / "gateway.toml"),
                              controller=None, rate=None, gains=None, delay=None,
                              lockstep=True)
    rig, names = rig_from_args(args)
    run = cases.run_loop(rig, rig.simulation(CORNERS[0], "hold", 0.3))
    (gw,) = seen
    assert gw.drive.profile == ("dbc" if example == "dbc-drive" else "cia402")
    assert gw.timing.age_source == "receive" and names == ("eso",)
    assert not run.diverged and run.t.size > 250
    assert np.max(np.abs(run.xp - run.ref)) < 0.1e-3       # held, from arming on
