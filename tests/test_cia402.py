"""A CANopen drive (``profile = "cia402"``): the gateway as the CANopen master, through the
canopen library, against the simulated drive as a CiA 402 node built from the same EDS.

The start-up maps the PDOs by index, starts the node and walks the state machine, each step
failing by name; the loop sends SYNC and RPDO1, the drive answers with TPDO1; its faults (the
statusword, EMCY, the heartbeat) stop the motor.
"""

from __future__ import annotations

import dataclasses
import struct
from pathlib import Path

import can
import numpy as np
import pytest

from eha_hil.cli import main
from eha_hil.drives.canopen_master import StartUpError, start_up
from eha_hil.drives.canopen_objects import TPDO1, state_of
from eha_hil.gateway.config import GatewayConfig
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.safety.states import FaultCode, GatewayState
from eha_hil.settings import load_settings
from sim_target.faults import parse_fault
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "cia402"
TS = 1e-3


def cia402_config(**changes) -> GatewayConfig:
    gw = load_settings(EXAMPLE / "gateway.toml").gateway
    if changes:
        gw = dataclasses.replace(gw, drive=dataclasses.replace(
            gw.drive, cia402=dataclasses.replace(gw.drive.cia402, **changes)))
    return gw


def lockstep(gw: GatewayConfig, duration: float = 2.5, faults=(), **kw):
    return run_lockstep(gw, PlantConfig.preset("realistic"), DriveConfig(), duration,
                        faults=[parse_fault(f) for f in faults], **kw)


def test_the_master_maps_starts_and_enables_the_drive_and_the_loop_tracks(tmp_path):
    log = tmp_path / "run.log"
    r = lockstep(cia402_config(), 3.0, log_path=log)
    s = r.summary()
    assert s["fault_events"] == [] and r.gateway.state == GatewayState.STOPPED
    assert s["rms_error_m"] < 5e-6                  # a sample a period old: 3.9 um
    rx = s["frames"]["gateway_rx"]
    assert rx["rejected_total"] == 0 and rx["accepted"]["EHA_ENCODER"] >= 2998
    assert 240 <= rx["accepted"]["EHA_DRIVE_STATUS"] <= 260     # the 12 ms heartbeat
    slave = r.drive._gate
    # what the start-up wrote by SDO, by index, into the drive's object dictionary
    node = slave.node
    mapped = [node.sdo[0x1A00][i].raw for i in (1, 2)]
    assert mapped == [(i << 16) | (sub << 8) | bits for i, sub, bits in TPDO1]
    assert node.sdo[0x1600][1].raw == 0x60400010 and node.sdo[0x1600][2].raw == 0x60FF0020
    assert node.sdo[0x1400][2].raw == 1 and node.sdo[0x1800][2].raw == 1     # synchronous
    assert node.sdo[0x1017].raw == 12 and slave.mode == 9
    # stopped: zero velocity, then disable operation
    assert state_of(slave.statusword()) == "SWITCHED ON" and slave.nmt_state() == 0x05
    assert s["drive"]["cia402_state"] == "SWITCHED ON"       # as the JSON says it
    frames = list(can.LogReader(str(log)))
    syncs = [f for f in frames if f.arbitration_id == 0x080]
    rpdos = [f for f in frames if f.arbitration_id == 0x202]
    assert len(syncs) == r.rows.size + 3 and len(rpdos) == r.rows.size + 3 + 4 + 1
    # each SYNC right before its RPDO, and the drive's TPDO after the SYNC
    order = [f.arbitration_id for f in frames if f.arbitration_id in (0x080, 0x202, 0x182)]
    k = order.index(0x080, 100)
    assert order[k:k + 3] == [0x080, 0x202, 0x182]
    words = [struct.unpack_from("<H", f.data)[0] for f in rpdos]
    arm = words.index(0x80)             # armed: fault reset, shutdown, switch on, enable
    assert words[arm:arm + 4] == [0x80, 0x06, 0x07, 0x0F] and set(words[:arm]) == {0x07}
    assert words[-4:] == [0x07] * 4     # the shutdown's disabled commands, then the stop
    assert all(struct.unpack_from("<i", f.data, 2)[0] == 0 for f in rpdos[arm:arm + 4])


def test_a_start_up_step_that_fails_names_the_node_the_object_and_the_abort_code(tmp_path):
    eds = (EXAMPLE / "eha-cia402-drive.eds").read_text()
    # a drive whose mode of operation cannot be written
    readonly = tmp_path / "readonly.eds"
    readonly.write_text(eds.replace("[6060]\nParameterName=Modes of operation\n"
                                    "ObjectType=0x7\nDataType=0x0002\nAccessType=rw",
                                    "[6060]\nParameterName=Modes of operation\n"
                                    "ObjectType=0x7\nDataType=0x0002\nAccessType=ro"))
    with pytest.raises(StartUpError) as err:
        lockstep(cia402_config(eds=str(readonly)), 0.2)
    assert err.value.field == "drive.cia402"
    assert "node 2" in err.value.reason and "0x6060sub0" in err.value.reason
    assert "0x06010002" in err.value.reason          # attempt to write a read only object
    # no drive at all: the boot-up never comes
    bus = can.Bus(interface="virtual", channel="eha-cia402-alone")
    try:
        with pytest.raises(StartUpError, match="no boot-up message within 0.05 s"):
            start_up(bus, cia402_config(sdo_timeout_s=0.05).drive.cia402, 12)
    finally:
        bus.shutdown()


def test_the_configuration_is_refused_for_an_eds_without_the_objects_it_needs(tmp_path,
                                                                              capsys):
    eds = (EXAMPLE / "eha-cia402-drive.eds").read_text().replace("7=0x60FF\n", "")
    start = eds.index("[60FF]")
    lacking = tmp_path / "lacking.eds"
    lacking.write_text(eds[:start] + eds[eds.index("[6502]"):])
    cfg = tmp_path / "gw.toml"
    cfg.write_text((EXAMPLE / "gateway.toml").read_text()
                   .replace('eds = "eha-cia402-drive.eds"', f'eds = "{lacking}"')
                   .replace('age_source = "receive"', 'age_source = "stamp"'))
    assert main(["check-config", str(cfg), "--json"]) == 2
    import json
    problems = json.loads(capsys.readouterr().out)["problems"]
    keys = {p["key"]: p["reason"] for p in problems}
    assert "0x60FF (target velocity)" in keys["drive.cia402.eds"]
    assert "timing.age_source" in keys


@pytest.mark.parametrize("inject, detail", [
    ("drive-fault@1.5", "EMCY of node 2: error code 0x1000, error register 0x01"),
    ("emcy@1.5,code=0x7500", "EMCY of node 2: error code 0x7500, error register 0x01"),
])
def test_a_drive_fault_is_reported_by_emcy_and_the_statusword_and_stops_the_motor(inject,
                                                                                  detail):
    r = lockstep(cia402_config(), 2.5, faults=[inject])
    first = r.gateway.fault_events[0]
    assert first.code == FaultCode.DRIVE_FAULT and first.detail == f"drive reports fault {detail}"
    assert 1.5 <= first.t <= 1.5 + 2 * TS
    assert r.summary()["max_abs_command_after_fault_rad_s"] == 0.0
    rec = r.drive.record.arrays()
    assert np.all(rec["command"][rec["t"] > first.t + 2 * TS] == 0.0)
    assert state_of(r.drive._gate.statusword()) == "FAULT"


def test_a_drive_that_never_reaches_operation_enabled_refuses_the_run_with_its_statusword(
        tmp_path, capsys):
    """Safe torque off open: the drive stays Switched On at Enable Operation. The start-up
    gives up after its timeout, with the statusword, and the loop never starts: no RPDO."""
    import time

    log = tmp_path / "frames.log"
    start = time.monotonic()
    code = main(["demo", "--lockstep", "--config", str(EXAMPLE / "gateway.toml"),
                 "--inject", "sto@0", "--duration", "2", "--log", str(log), "--json"])
    elapsed = time.monotonic() - start
    assert code == 2
    err = capsys.readouterr().err
    assert ("drive.cia402: node 2: 0x6041 (statusword) 0x0233 (SWITCHED ON) 0.5 s after "
            "controlword 0x0F: not OPERATION ENABLED") in err
    assert elapsed >= 0.5                  # it waited its timeout (and no more than a run)
    frames = list(can.LogReader(str(log))) if log.exists() else []
    assert not [f for f in frames if f.arbitration_id == 0x202]


@pytest.mark.parametrize("profile", ["cia402", "eha"])
def test_safe_torque_off_while_running_stops_the_motor(profile):
    """A CiA 402 drive shows it in its statusword (it left Operation Enabled): a fault at the
    next sample. The EHA drive says nothing: the piston stops following, and the supervisor
    sees it."""
    gw = cia402_config() if profile == "cia402" else GatewayConfig()
    r = lockstep(gw, 2.5, faults=["sto@1.0"])
    first = r.gateway.fault_events[0]
    if profile == "cia402":
        assert first.code == FaultCode.DRIVE_FAULT and 1.0 <= first.t <= 1.0 + 3 * TS
        assert "0x0233: the drive left Operation Enabled (SWITCHED ON)" in first.detail
    else:
        assert first.code == FaultCode.TRACKING_ERROR and first.t < 2.0
    assert r.summary()["max_abs_command_after_fault_rad_s"] == 0.0
    rec = r.drive.record.arrays()
    assert np.all(rec["command"][rec["t"] > first.t + 2 * TS] == 0.0)


def test_a_silent_heartbeat_stops_the_motor():
    def heartbeat_stops(k, gateway, drive):
        if k == 1500:
            drive._status_period = 1e9
    r = lockstep(cia402_config(), 2.0, on_cycle=heartbeat_stops)
    first = r.gateway.fault_events[0]
    assert first.code == FaultCode.DRIVE_STATUS_TIMEOUT
    assert 1.5 + 0.04 <= first.t <= 1.5 + 0.05 + 0.014    # 50 ms after the last of 12 ms
    rec = r.drive.record.arrays()
    assert np.all(rec["command"][rec["t"] > first.t + 2 * TS] == 0.0)
    assert state_of(r.drive._gate.statusword()) == "SWITCHED ON"   # disable operation came


def test_a_node_that_leaves_operational_stops_the_motor_at_once():
    def stop_node(k, gateway, drive):
        if k == 1500:
            gateway.io.send(can.Message(arbitration_id=0x000, data=[0x80, 2],
                                        is_extended_id=False, timestamp=1.5))
    r = lockstep(cia402_config(), 2.0, on_cycle=stop_node)
    first = r.gateway.fault_events[0]
    assert first.code == FaultCode.DRIVE_FAULT and "pre-operational" in first.detail
    rec = r.drive.record.arrays()
    assert np.all(rec["command"][rec["t"] > 1.5 + 2 * TS] == 0.0)


def test_the_master_starts_the_drive_of_another_process_over_python_can_remote(remote_server,
                                                                               tmp_path):
    """`eha-hil sim` plays the node in its own process, `eha-hil run` is the master: the
    start-up's SDO transfers cross the transport, then the loop runs. Three processes on a
    shared host may starve the loop: a safe stop is what that owes, not tracking."""
    import json
    import signal
    import subprocess
    import sys

    from conftest import wait_for_a_steady_drive

    cfg = tmp_path / "cia402.toml"
    cfg.write_text((EXAMPLE / "gateway.toml").read_text()
                   .replace('eds = "eha-cia402-drive.eds"',
                            f'eds = "{EXAMPLE / "eha-cia402-drive.eds"}"')
                   .replace('interface = "socketcan"', 'interface = "remote"')
                   .replace('channel = "can0"', f'channel = "{remote_server}"')
                   + "[safety]\nencoder_timeout_periods = 20\n")
    drive = subprocess.Popen([sys.executable, "-m", "eha_hil.cli", "sim", "--config", str(cfg),
                              "--duration", "60", "--watchdog", "0.5"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_a_steady_drive(remote_server)
        gw = subprocess.run([sys.executable, "-m", "eha_hil.cli", "run", "--config", str(cfg),
                             "--duration", "2", "--json"], capture_output=True, text=True,
                            timeout=120)
        drive.send_signal(signal.SIGTERM)
        d_out, _ = drive.communicate(timeout=30)
    finally:
        if drive.poll() is None:
            drive.kill()
            drive.wait()
    assert gw.returncode == 0, gw.stderr[-2000:]        # the start-up went through
    s, d = json.loads(gw.stdout), json.loads(d_out)
    assert s["final_state"] == "STOPPED"
    assert s["frames"]["gateway_rx"]["accepted"]["EHA_ENCODER"] > 100, s["frames"]
    assert d["rx"]["accepted"]["EHA_SPEED_CMD"] > 100, d["rx"]
    if s["fault_events"]:
        assert s["max_abs_command_after_fault_rad_s"] == 0.0, s["fault_events"]
    assert d["motor_command_rad_s"] == 0.0


def test_a_reset_re_arms_through_the_fault_reset_and_the_state_machine():
    """After a fault the drive is left Switched On (disable operation); `eha-hil reset`'s
    request re-arms the gateway, whose arming frames walk the drive back to Operation Enabled
    (a fault reset first), and the loop controls again."""
    from eha_hil.protocol import Protocol, load_schema

    tool_codec = Protocol(load_schema()).reset_req
    seen = {}

    def hook(k, gateway, drive):
        if k == 0:
            gateway._tool = can.Bus(interface="virtual", channel=gateway.io.bus.channel_id,
                                    preserve_timestamps=True)
        if k == 1300:
            seen["after_fault"] = state_of(drive._gate.statusword())
            gateway._tool.send(tool_codec.frame({"Request": 1}, timestamp=k * TS))
        if k == 2999:
            seen["end"] = state_of(drive._gate.statusword())
            gateway._tool.shutdown()

    r = lockstep(cia402_config(), 3.0, faults=["silence@1.0,for=0.05"], on_cycle=hook)
    assert r.gateway.fault_events[0].code == FaultCode.ENCODER_TIMEOUT
    assert seen == {"after_fault": "SWITCHED ON", "end": "OPERATION ENABLED"}
    t = r.rows["t"]
    assert np.all(r.rows["command"][(t > 1.01) & (t < 1.3)] == 0.0)
    assert np.max(np.abs(r.rows["command"][t > 2.0])) > 1.0       # controlling again


def encoder_config() -> GatewayConfig:
    return load_settings(EXAMPLE / "with-encoder.toml").gateway


def test_the_position_from_a_cia406_encoder_node_is_started_mapped_and_sampled(tmp_path):
    """position = "encoder": the master resets and maps the encoder node too (TPDO1 = the
    position value 0x6004, by index) and starts it; the sample is its TPDO1, the drive's TPDO1
    its statusword."""
    from eha_hil.bus.view import BusView

    log = tmp_path / "run.log"
    r = lockstep(encoder_config(), 2.0, log_path=log)
    s = r.summary()
    assert s["fault_events"] == [] and s["rms_error_m"] < 6e-6     # 5.2 um over 2 s
    enc = r.drive._gate.encoder_node
    assert enc.sdo[0x1A00][0].raw == 1 and enc.sdo[0x1A00][1].raw == 0x60040020
    assert enc.sdo[0x1800][1].raw == 0x183 and enc.sdo[0x1800][2].raw == 1
    assert enc.nmt._state == 0x05
    frames = list(can.LogReader(str(log)))
    samples = [f for f in frames if f.arbitration_id == 0x183]
    assert len(samples) >= 1999 and all(len(f.data) == 4 for f in samples)
    # the reading counts from the retracted end: mid-stroke is 100 000 um
    units = [struct.unpack("<I", f.data)[0] for f in samples]
    assert 85_000 < min(units) and max(units) < 115_000
    view = BusView(r.gateway.protocol)
    decoded = [view.classify(f) for f in frames[-200:]]
    pos = [f for f in decoded if f.message == "TPDO1_node3"]
    assert pos and all(abs(f.values["PositionValue"] - f.role_values["Position"]) < 1e-9
                       for f in pos)


@pytest.mark.parametrize("inject, code, detail", [
    ("drop@1.5,n=20", FaultCode.ENCODER_TIMEOUT, "no valid encoder sample"),
    ("sto@1.5", FaultCode.DRIVE_FAULT, "the drive left Operation Enabled (SWITCHED ON)"),
])
def test_with_an_encoder_node_its_silence_and_the_drives_statusword_stop_the_motor(
        inject, code, detail):
    r = lockstep(encoder_config(), 2.0, faults=[inject])
    first = r.gateway.fault_events[0]
    assert first.code == code and detail in first.detail
    assert 1.5 <= first.t <= 1.5 + 5 * TS
    rec = r.drive.record.arrays()
    assert np.all(rec["command"][rec["t"] > first.t + 2 * TS] == 0.0)


def test_an_encoder_eds_without_the_position_value_is_refused(tmp_path, capsys):
    eds = (EXAMPLE / "eha-cia406-encoder.eds").read_text()
    lacking = tmp_path / "encoder.eds"
    lacking.write_text(eds[:eds.index("[6004]")].replace("4=0x6004\n", "")
                       .replace("SupportedObjects=4", "SupportedObjects=3"))
    cfg = tmp_path / "gw.toml"
    cfg.write_text((EXAMPLE / "with-encoder.toml").read_text()
                   .replace('eds = "eha-cia402-drive.eds"',
                            f'eds = "{EXAMPLE / "eha-cia402-drive.eds"}"')
                   .replace('eds = "eha-cia406-encoder.eds"', f'eds = "{lacking}"'))
    assert main(["check-config", str(cfg)]) == 2
    assert "drive.encoder.eds" in capsys.readouterr().err
    same = tmp_path / "same.toml"
    same.write_text(cfg.read_text().replace("node_id = 3", "node_id = 2"))
    assert main(["check-config", str(same)]) == 2
    assert "drive.encoder.node_id: 2 is the drive's node ID too" in capsys.readouterr().err
