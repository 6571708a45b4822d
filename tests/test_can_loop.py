"""The gateway and the simulated drive over the bus: lock-step, real time, two processes."""

import json
import signal
import subprocess
import sys
import threading

import can
import numpy as np
import pytest
from conftest import requires_vcan, wait_for_a_steady_drive

from eha_hil.bus.io import BusConfig
from eha_hil.gateway.config import GatewayConfig
from eha_hil.runs.common import virtual_channel
from eha_hil.runs.live import run_gateway
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.runs.realtime_demo import run_realtime_demo
from eha_hil.safety.config import SafetyConfig
from eha_hil.safety.states import DriveFault, DriveState, GatewayState
from eha_hil.simulation import SimulationConfig, simulate
from eha_hil.timing.config import TimingConfig
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig


def lockstep(duration=3.0, scenario="sine", controller="eso", plant="realistic", timing="free",
             **kw):
    gw = GatewayConfig(scenario=scenario, controller=controller,
                       timing=TimingConfig(drive_timing=timing))
    return run_lockstep(gw, PlantConfig.preset(plant), DriveConfig(timing=timing), duration, **kw)


def test_lockstep_is_deterministic():
    a, b = lockstep(1.5), lockstep(1.5)
    for field in ("command", "y", "x1", "d", "state"):
        assert np.array_equal(a.rows[field], b.rows[field], equal_nan=True), field


@pytest.mark.parametrize("scenario", ["sine", "step"])
def test_lockstep_matches_the_offline_loop_with_the_same_transport_delay(scenario):
    """The CAN path adds nothing but frame quantisation (0.1 um, 0.001 rad/s)."""
    can_run = lockstep(10.0, scenario).summary()
    offline = simulate(SimulationConfig(scenario=scenario, delay=0.0002,
                                        plant=PlantConfig.preset("realistic"))).summary()
    assert can_run["fault_events"] == []
    assert can_run["rms_error_m"] == pytest.approx(offline["rms_error_m"], rel=0.05)


def test_a_late_wakeup_takes_the_newer_sample_back_to_its_deadline():
    """A cycle that wakes late (a loaded host) finds a sample the drive took after its
    deadline. Taken as if at the deadline it pulled the observer half a period off and tripled
    the RMS (48 against 15 um); taken back along the estimated velocity, tracking stays as on
    time. The drive samples half a period after the deadlines; every fifth cycle is 0.7 ms late."""
    gw = GatewayConfig()
    drive = DriveConfig(sample_phase_s=0.5e-3)
    on_time = run_lockstep(gw, PlantConfig.preset("realistic"), drive, 4.0).summary()
    late = run_lockstep(gw, PlantConfig.preset("realistic"), drive, 4.0,
                        late_wakeup=lambda k: 0.7e-3 if k % 5 == 0 else 0.0)
    s = late.summary()
    running = late.rows["state"] == GatewayState.RUNNING
    assert np.count_nonzero(running & (late.rows["age"] < 0.0)) > 500   # the case is exercised
    assert s["fault_events"] == [] and on_time["fault_events"] == []
    assert s["rms_error_m"] == pytest.approx(on_time["rms_error_m"], rel=0.1)
    assert s["max_error_m"] < 1.2 * on_time["max_error_m"]


def test_a_late_wakeup_of_a_period_or_more_is_refused():
    with pytest.raises(ValueError, match="late_wakeup"):
        lockstep(0.1, late_wakeup=lambda k: 1e-3)


@pytest.mark.parametrize("controller, bound", [("eso", 40e-6), ("pid", 10e-3)])
def test_closed_loop_over_the_bus_on_both_controllers(controller, bound):
    r = lockstep(3.0, controller=controller)
    s = r.summary()
    assert s["fault_events"] == [] and s["rms_error_m"] < bound
    if controller == "pid":
        assert s["rms_error_m"] > 1e-3      # the baseline, far behind the ESO
    assert r.drive.drive_state == DriveState.READY   # disabled by the shutdown
    rows = r.rows
    assert set(np.unique(rows["state"])) >= {GatewayState.WAIT_FEEDBACK, GatewayState.ARMING,
                                             GatewayState.RUNNING}
    # arming makes no jump: the first enabled commands are small
    first = np.flatnonzero(rows["enable"])[:5]
    assert np.max(np.abs(rows["command"][first])) < 5.0


def test_sync_timing_samples_when_the_command_arrives():
    r = lockstep(2.0, timing="sync")
    ages = r.rows["age"][~np.isnan(r.rows["age"])]
    # sampled at arrival (deadline + 0.2 ms), read at the next deadline
    assert np.allclose(ages[5:], 1e-3 - 2e-4, atol=2e-6)
    assert r.summary()["rms_error_m"] < 40e-6


def test_drive_watchdog_stops_the_motor_without_commands():
    """The gateway goes silent (as if killed) mid-run: the drive itself must stop."""
    silent_from = 1500

    def go_silent(k, gateway, drive):
        if k == silent_from:
            gateway.io.bus.send = lambda *a, **kw: None
            watch["t"] = k * 1e-3

    watch = {}
    r = lockstep(2.0, on_cycle=go_silent)
    drive = r.drive
    assert drive.fault == DriveFault.CMD_TIMEOUT
    assert drive.motor_command == 0.0
    rec = drive.record.arrays()
    after = rec["t"] > watch["t"] + 0.05 + 2e-3
    assert np.all(rec["command"][after] == 0.0)
    before = (rec["t"] > 1.0) & (rec["t"] < watch["t"])
    assert np.max(np.abs(rec["command"][before])) > 1.0


def test_candump_log_decodes_and_reads_back_frame_for_frame(tmp_path):
    log = tmp_path / "run.log"
    r = lockstep(0.3, log_path=log)
    lines = log.read_text().splitlines()
    assert len(lines) == r.log.frames > 600
    frames = list(can.LogReader(str(log)))
    assert len(frames) == len(lines)
    ids = {f.arbitration_id for f in frames}
    assert ids == {0x100, 0x120, 0x300, 0x320}
    out = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                          "dbc/eha.dbc"], input=log.read_text(), capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert len(out) == len(lines)
    assert all(" :: EHA_" in line and "E2E_CRC" in line and "E2E_Counter" in line for line in out)


def test_realtime_threads_on_the_virtual_bus():
    """Mechanics of real time (two threads, two clocks); its figures come from the benchmark.

    The encoder timeout and the drive's watchdog are widened: this machine is shared and the
    process can stall for tens of milliseconds; the defaults (3 periods, 50 ms) are for a drive
    PC. Their own tests are in test_safety.py, in lock-step."""
    gw = GatewayConfig(safety=SafetyConfig(encoder_timeout_periods=25))
    r = run_realtime_demo(gw, PlantConfig.preset("realistic"), DriveConfig(watchdog_s=0.5), 2.0,
                          drive_in="thread")
    s = r.summary()
    # A loaded host may deschedule the loop for longer than any timeout, during arming too:
    # that is a fault the gateway must name as the host's and answer with a stop, never a
    # fault of the drive. Without one the gateway arms and tracks.
    for event in s["fault_events"]:
        assert event["cause"].startswith(("gateway loop not scheduled",
                                          "simulated drive not scheduled")), event
    if s["fault_events"]:
        assert s["max_abs_command_after_fault_rad_s"] == 0.0
    else:
        assert GatewayState.RUNNING in set(r.rows["state"])
        assert s["rms_error_m"] < 100e-6
    ages = r.rows["age"][~np.isnan(r.rows["age"])]
    assert 0 < np.median(ages) < 2e-3        # real ages, from the drive's stamps


def test_the_frame_log_holds_every_frame_the_gateway_sent_however_late_it_reads(
        tmp_path, monkeypatch):
    """A log whose reader falls behind (2 ms a frame here, as a relaying transport or a loaded
    host makes it; the gateway sends about one a millisecond, so that on a quiet host the
    reader is some 0.3 s behind when the run ends): its stop frames included, every frame the
    gateway sent is in the file, the last ones the stop. The wait for them is given any time
    a loaded host needs."""
    import time

    from eha_hil.protocol import Protocol, load_schema
    from eha_hil.runs import common
    from eha_hil.runs.common import FrameLog

    write = FrameLog.write

    def slow(self, msg):
        time.sleep(2e-3)
        write(self, msg)

    monkeypatch.setattr(FrameLog, "write", slow)
    monkeypatch.setattr(common, "LOG_CATCH_UP_S", 60.0)
    log = tmp_path / "run.log"
    bus = BusConfig(interface="virtual", channel=virtual_channel())
    r = run_gateway(GatewayConfig(), bus, 0.3, threading.Event(), log_path=log)
    proto = Protocol(load_schema())
    frames = list(can.LogReader(str(log)))
    assert r.log.frames == len(frames) == r.gateway.io.sent > 0
    cmds = [proto.speed_cmd.decode(f.data) for f in frames
            if f.arbitration_id == proto.speed_cmd.frame_id]
    assert all(c["Enable"] == 0 and c["MotorSpeedCmd"] == 0.0 for c in cmds[-3:])


def _over_python_can_remote(remote_server, cfg):
    # The drive runs until the SIGTERM below, however long the gateway's start-up takes on a
    # loaded host (its 60 s only bound a test gone wrong): a drive whose own run ended first
    # would meet that SIGTERM on its way out.
    drive = subprocess.Popen([sys.executable, "-m", "eha_hil.cli", "sim", "--interface", "remote",
                              "--channel", remote_server, "--duration", "60", "--watchdog", "0.5"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_a_steady_drive(remote_server)
        gw = subprocess.run([sys.executable, "-m", "eha_hil.cli", "run", "--config", str(cfg),
                             "--duration", "3", "--json"], capture_output=True, text=True,
                            timeout=60)
        assert gw.returncode == 0, gw.stderr
        s = json.loads(gw.stdout)
        drive.send_signal(signal.SIGTERM)    # its run's end: the gateway's is over
        d_out, _ = drive.communicate(timeout=30)
    finally:
        if drive.poll() is None:
            drive.kill()
            drive.wait()
    assert drive.returncode == 0
    return s, d_out


def test_two_processes_over_python_can_remote(remote_server, tmp_path):
    cfg = tmp_path / "gateway.toml"
    cfg.write_text(f'[bus]\ninterface = "remote"\nchannel = "{remote_server}"\n'
                   # the processes stall on this shared host: a wide encoder timeout (the model
                   # check stays on: a gap re-synchronises its model, test_safety.py)
                   "[safety]\nencoder_timeout_periods = 20\n")
    # Three processes on a shared 2-core host: where the gateway missed more than 1 % of its
    # deadlines the host starved it (python-can-remote then delivers frames in bursts whose
    # stamps it gives when it forwards them, so a held-up sample can pass as fresh and the
    # genuine ones after it fail as replays). Try again then, at most three times.
    for _attempt in range(3):
        s, d_out = _over_python_can_remote(remote_server, cfg)
        if s["missed_cycles"] <= 30:
            break
    brief = {k: s.get(k) for k in ("fault_events", "final_state", "rms_error_m", "missed_cycles",
                                   "max_abs_command_after_fault_rad_s", "timing")}
    d = json.loads(d_out)
    assert s["final_state"] == "STOPPED", brief
    if s["missed_cycles"] > 30:
        # Starved three times over: tracking is not what a starved loop owes, a safe stop is.
        # Whatever it latched, from then on it commanded zero speed.
        assert d["rx"]["accepted"]["EHA_SPEED_CMD"] > 100, d["rx"]
        if s["fault_events"]:
            assert s["max_abs_command_after_fault_rad_s"] == 0.0, brief
        return
    assert s["fault_events"] == [], brief
    assert s["rms_error_m"] < 60e-6, brief
    assert d["rx"]["accepted"]["EHA_SPEED_CMD"] > 2500 and d["rx"]["rejected_total"] == 0


@requires_vcan
def test_gateway_on_vcan0_with_kernel_filters():
    stop = threading.Event()
    r = run_gateway(GatewayConfig(), BusConfig(interface="socketcan", channel="vcan0"), 0.2, stop)
    assert r.rows.size > 150


def test_a_sample_that_waited_longer_than_half_its_stamp_s_wrap_is_stale_not_fresh():
    """The 16-bit microsecond stamp wraps every 65.536 ms. A sample that waited 66 ms in a
    stalled transport reads 0.46 ms old from its stamp alone; its receive time says it waited
    66 ms, so it is stale, and the genuine samples after it continue the sequence (when it
    passed as fresh, it put the sequence 65.5 ms ahead and every genuine sample after it failed
    as a replay: E2E_COUNTER on python-can-remote under load)."""
    from eha_hil.bus.io import BusIO
    from eha_hil.gateway.cycle import Gateway
    from eha_hil.protocol import Protocol, Received, Rejection, load_schema

    proto = Protocol(load_schema())

    def sample(k, received):
        data = proto.encoder.encode({"EncoderStatus": 0, "Position": 1e-3,
                                     "SampleTime": k * 1000 & 0xFFFF, "SampleSeq": k}, k & 0x0F)
        msg = can.Message(arbitration_id=proto.encoder.frame_id, data=data,
                          is_extended_id=False, timestamp=received)
        return Received("EHA_ENCODER", proto.encoder.decode(data), received, msg)

    gw = Gateway(GatewayConfig(), proto, BusIO(None))
    for k in range(3):              # samples 0..2, each read in its own period
        assert gw._fresh_sample(sample(k, k * 1e-3), k * 1e-3, k * 1e-3) == (1e-3, 0.0)
    # sample 3, received at 3 ms, read 66 ms later with the sample taken then
    assert gw._fresh_sample(sample(3, 3e-3), 69e-3, 69e-3) is None
    assert gw.receiver.rejected[("EHA_ENCODER", Rejection.SAMPLE_STALE)] == 1
    assert gw._fresh_sample(sample(69, 69e-3), 69e-3, 69e-3) == (1e-3, 0.0)
    assert gw._fresh_sample(sample(70, 70e-3), 70e-3, 70e-3) == (1e-3, 0.0)
    # a receive time not on the bus clock (a device's own) leaves the stamp's age alone
    other = Gateway(GatewayConfig(), proto, BusIO(None))
    assert other._fresh_sample(sample(0, 5000.0), 0.0, 0.0) == (1e-3, 0.0)
