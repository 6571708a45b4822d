"""Safety: every injected fault detected, acted on and logged; resets, shutdown, bus faults."""

import errno
import json
import math
import signal
import subprocess
import sys
import time

import can
import numpy as np
import pytest
from conftest import wait_for_a_steady_drive

from eha_hil.cli import main
from eha_hil.gateway.config import GatewayConfig
from eha_hil.protocol import Protocol, Rejection, load_schema
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.safety.config import SafetyConfig
from eha_hil.safety.states import DriveFault, FaultCode, GatewayState
from sim_target.faults import parse_fault
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig

TS = 1e-3
T_INJECT = 1.5
N_TIMEOUT = SafetyConfig().encoder_timeout_periods
PROTO = Protocol(load_schema())


def run(faults=(), duration=2.5, safety=None, on_cycle=None, log=None, scenario="sine"):
    gw = GatewayConfig(scenario=scenario, safety=safety or SafetyConfig())
    return run_lockstep(gw, PlantConfig.preset("realistic"), DriveConfig(), duration,
                        faults=[parse_fault(f) for f in faults], on_cycle=on_cycle,
                        log_path=log)


def at(t0, action):
    """An on_cycle hook doing ``action(gateway, drive)`` once, at t0."""
    def hook(k, gateway, drive):
        if abs(k * TS - t0) < TS / 2:
            action(gateway, drive)
    return hook


def nan_in_observer(gateway, drive):
    gateway.controller.observer._xs = (math.nan, 0.0, 0.0, 0.0)


def bus_refuses_sends(gateway, drive):
    def refuse(msg, timeout=None):
        raise can.CanOperationError("Failed to transmit: No buffer space available",
                                    error_code=errno.ENOBUFS)
    gateway.io.bus.send = refuse


# Largest true piston travel from the injection until the simulated motor is at standstill
# after the fault [m] (the sine moves at 20 mm/s at 1.5 s: its own motion until the stop
# counts), for the faults of a lying encoder and a jam (from the simulated drive's true state,
# the "injections" report).
TRAVEL = {"jump@1.5,mm=5": 0.15e-3, "jump@1.5,mm=0.3": 0.25e-3, "stuck@1.5": 1.1e-3,
          "block@1.5": 1e-6}

MATRIX = [
    # (injection, expected fault, latest detection after the injection [s])
    ("silence@1.5", FaultCode.ENCODER_TIMEOUT, (N_TIMEOUT + 1) * TS),
    ("drop@1.5,n=20", FaultCode.ENCODER_TIMEOUT, (N_TIMEOUT + 1) * TS),
    ("delay@1.5,ms=20", FaultCode.ENCODER_TIMEOUT, (N_TIMEOUT + 1) * TS),
    ("crc@1.5,n=20", FaultCode.E2E_CRC, (N_TIMEOUT + 1) * TS),
    ("counter-freeze@1.5,n=20", FaultCode.E2E_COUNTER, (N_TIMEOUT + 1) * TS),
    ("counter-skip@1.5,n=20", FaultCode.E2E_COUNTER, (N_TIMEOUT + 1) * TS),
    ("dlc@1.5,len=7,n=20", FaultCode.BAD_FRAME, (N_TIMEOUT + 1) * TS),
    ("jump@1.5,mm=5", FaultCode.ENCODER_IMPLAUSIBLE, 3 * TS),
    ("jump@1.5,mm=0.3", FaultCode.ENCODER_IMPLAUSIBLE, 3 * TS),
    ("stuck@1.5", FaultCode.ENCODER_STUCK, 0.015),
    ("load@1.5,newtons=5000", FaultCode.OVERLOAD, 0.01),
    # a jam: the encoder is right. 24 ms since the force test takes the lesser of the model's
    # own oil level's reading and the charge level's (20 ms on its own level alone); the
    # piston held all along (TRAVEL: 1 um)
    ("block@1.5", FaultCode.OVERLOAD, 0.025),
    ("drive-fault@1.5", FaultCode.DRIVE_FAULT, 0.025),
    (nan_in_observer, FaultCode.CONTROLLER_NONFINITE, TS),
    (bus_refuses_sends, FaultCode.BUS_ERROR, 11 * TS),
]


@pytest.mark.parametrize("inject, expected, within", MATRIX,
                         ids=[m[0] if isinstance(m[0], str) else m[0].__name__ for m in MATRIX])
def test_fault_matrix(tmp_path, inject, expected, within):
    log = tmp_path / "run.log"
    if isinstance(inject, str):
        r = run([inject], log=log)
    else:
        r = run(on_cycle=at(T_INJECT, inject), log=log)
    s = r.summary()
    first = r.gateway.fault_events[0]
    assert first.code == expected, s["fault_events"]
    assert T_INJECT <= first.t <= T_INJECT + within + 1e-9
    # the safe command on the bus within 2 cycles of detection, and nothing but it afterwards
    # (on a bus that refuses every frame nothing gets out: the drive's watchdog takes over)
    if expected == FaultCode.BUS_ERROR:
        assert s["first_safe_command_after_fault_s"] is None
    else:
        assert s["first_safe_command_after_fault_s"] <= 2 * TS
    after = r.rows["t"] >= first.t
    assert np.all(r.rows["command"][after] == 0.0) and np.all(r.rows["enable"][after] == 0)
    assert s["max_abs_command_after_fault_rad_s"] == 0.0
    assert r.gateway.state == GatewayState.STOPPED and r.rows["state"][-1] == GatewayState.FAULT
    # the drive was commanded to stop: from one transport delay after detection on; with the
    # bus refusing every frame its own watchdog (50 ms) is what stops it
    rec = r.drive.record.arrays()
    reach = 0.05 + 2 * TS if expected == FaultCode.BUS_ERROR else 2 * TS
    stopped = rec["t"] > first.t + reach
    assert np.all(rec["command"][stopped] == 0.0)
    # the log is complete: every cycle's command is in it, the last ones disabled zero speed
    frames = list(can.LogReader(str(log)))
    cmds = [PROTO.speed_cmd.decode(f.data) for f in frames
            if f.arbitration_id == PROTO.speed_cmd.frame_id]
    fault_cycle = int(np.searchsorted(r.rows["t"], first.t))
    on_bus_after = [c for i, c in enumerate(cmds) if i >= fault_cycle]
    assert all(c["Enable"] == 0 and c["MotorSpeedCmd"] == 0.0 for c in on_bus_after)
    if expected != FaultCode.BUS_ERROR:     # (on a bus refusing every frame, nothing is on it)
        assert len(cmds) == r.rows.size + 3
        assert [c["GwCycle"] for c in cmds[:fault_cycle + 1]] == list(range(fault_cycle + 1))
        assert len(on_bus_after) == r.rows.size + 3 - fault_cycle
    assert r.rows.size == round(2.5 / TS)
    if inject in TRAVEL:
        (rep,) = s["injections"]
        assert rep["detected_code"] == expected.name
        assert rep["true_travel_m"] <= TRAVEL[inject]


def test_encoder_timeout_from_silence_within_n_plus_one_periods():
    r = run(["silence@1.5"])
    assert r.gateway.fault_events[0].t - T_INJECT <= (N_TIMEOUT + 1) * TS + 1e-9
    # ... and not a period earlier than the bound allows
    assert r.gateway.fault_events[0].t - T_INJECT >= N_TIMEOUT * TS - 1e-9


@pytest.mark.parametrize("spec", ["delay@0,ms=1,jitter=2", "delay@0,ms=3,for=0.01"])
def test_injected_delay_keeps_the_frames_in_order(spec):
    """A CAN bus keeps the order of one identifier's frames: jitter, or the end of a delay,
    holds later frames back behind earlier ones instead of letting them overtake."""
    from sim_target.faults import FaultInjector

    inj = FaultInjector([parse_fault(spec)])
    msg = can.Message(arbitration_id=0x101, data=bytes(8), is_extended_id=False)
    sends = [inj.encoder_frame(msg, k * TS, lambda data, counter: 0)[1] for k in range(40)]
    assert all(b >= a for a, b in zip(sends, sends[1:])), sends
    assert all(s >= k * TS + 1e-3 - 1e-12 for k, s in enumerate(sends[:10]))   # still late


def test_delay_with_jitter_and_an_end_is_no_sequence_fault():
    r = run(["delay@1.5,ms=1,jitter=2,for=0.5"], safety=SafetyConfig(encoder_timeout_periods=6))
    s = r.summary()
    assert s["fault_events"] == [], s["fault_events"]
    assert s["frames"]["gateway_rx"]["rejected_total"] == 0, s["frames"]["gateway_rx"]
    assert s["injected"]["delay"] == 500


def test_single_dropped_frames_below_the_bound_cause_no_fault():
    r = run(["drop@1.2,n=2", "drop@1.5,n=3", "crc@1.8,n=2", "dlc@2.0,n=1"])
    assert r.gateway.fault_events == []
    rej = r.gateway.receiver.rejected
    assert rej[("EHA_ENCODER", Rejection.E2E_CRC)] == 2
    assert rej[("EHA_ENCODER", Rejection.WRONG_DLC)] == 1


def test_tracking_at_one_percent_random_encoder_loss():
    nominal = run(duration=6.0).summary()["rms_error_m"]
    lossy = run(["drop@0.0,p=0.01"], duration=6.0)
    s = lossy.summary()
    assert s["fault_events"] == [] and s["injected"]["drop"] > 30
    assert s["rms_error_m"] < 2 * nominal


def test_load_step_is_rejected_as_a_disturbance_not_a_fault():
    s = run(["load@1.5,newtons=800"]).summary()
    assert s["fault_events"] == [] and s["rms_error_m"] < 80e-6


def test_reset_request_frame_clears_a_latched_fault_and_rearms():
    def reset_frame(gateway, drive):
        gateway._test_tool.send(PROTO.reset_req.frame({"Request": 1}, timestamp=2.0))

    def bad_reset(gateway, drive):
        data = bytearray(PROTO.reset_req.encode({"Request": 1}, 5))
        data[0] ^= 0xFF                                 # a corrupted request must not reset
        gateway._test_tool.send(can.Message(arbitration_id=PROTO.reset_req.frame_id,
                                            data=data, is_extended_id=False, timestamp=1.8))

    def hooks(k, gateway, drive):
        if k == 0:
            gateway._test_tool = can.Bus(interface="virtual", channel=gateway.io.bus.channel_id,
                                         preserve_timestamps=True)
        if k == 1800:
            bad_reset(gateway, drive)
        if k == 2000:
            reset_frame(gateway, drive)
        if k == 3999:
            gateway._test_tool.shutdown()

    r = run(["silence@1.5,for=0.1"], duration=4.0, on_cycle=hooks)
    states = r.rows["state"]
    t = r.rows["t"]
    assert [e.code for e in r.gateway.fault_events] == [FaultCode.ENCODER_TIMEOUT]
    assert np.all(states[(t > 1.51) & (t < 2.0)] == GatewayState.FAULT)   # latched
    assert r.gateway.receiver.rejected[("EHA_RESET_REQ", Rejection.E2E_CRC)] == 1
    assert states[np.searchsorted(t, 2.001)] == GatewayState.WAIT_FEEDBACK
    assert states[-1] == GatewayState.RUNNING
    later = t > 3.0
    assert np.max(np.abs(r.rows["command"][later])) > 1.0      # controlling again


def test_a_reset_never_clears_the_fault_detected_in_its_own_cycle():
    detect = round((T_INJECT + N_TIMEOUT * TS) / TS)        # the cycle the timeout trips

    def hook(k, gateway, drive):
        if k == 0:
            gateway._tool = can.Bus(interface="virtual", channel=gateway.io.bus.channel_id,
                                    preserve_timestamps=True)
        if k == detect:
            gateway._tool.send(PROTO.reset_req.frame({"Request": 1}, timestamp=k * TS))
        if k == 2499:
            gateway._tool.shutdown()

    r = run(["silence@1.5,for=0.1"], on_cycle=hook)
    assert r.gateway.fault_events[0].t == pytest.approx(detect * TS)
    assert r.rows["state"][-1] == GatewayState.FAULT


def test_no_arming_into_a_drive_that_reports_a_fault():
    r = run(["drive-fault@1.5"], duration=3.5,
            safety=SafetyConfig(auto_rearm=True, rearm_delay_s=0.3))
    assert r.gateway.fault_events[0].code == FaultCode.DRIVE_FAULT
    after = r.rows["t"] >= r.gateway.fault_events[0].t
    assert np.all(r.rows["enable"][after] == 0)          # re-armed never, the drive is faulted
    assert GatewayState.WAIT_FEEDBACK in set(r.rows["state"][after])


def test_reset_from_the_cli_reaches_the_gateway():
    def hook(k, gateway, drive):
        if k == 2000:
            assert main(["reset", "--interface", "virtual",
                         "--channel", gateway.io.bus.channel_id]) == 0

    r = run(["silence@1.5,for=0.1"], duration=3.0, on_cycle=hook)
    assert r.rows["state"][-1] in (GatewayState.ARMING, GatewayState.RUNNING)


def test_auto_rearm_is_opt_in():
    latched = run(["silence@1.5,for=0.05"], duration=3.0)
    assert latched.rows["state"][-1] == GatewayState.FAULT
    rearmed = run(["silence@1.5,for=0.05"], duration=3.0,
                  safety=SafetyConfig(auto_rearm=True, rearm_delay_s=0.3))
    assert rearmed.rows["state"][-1] in (GatewayState.ARMING, GatewayState.RUNNING)
    t, states = rearmed.rows["t"], rearmed.rows["state"]
    assert np.all(states[(t > 1.51) & (t < 1.80)] == GatewayState.FAULT)
    # the safety figures speak of the time the fault was latched, not of the re-armed run
    s = rearmed.summary()
    assert s["max_abs_command_after_fault_rad_s"] == 0.0
    assert np.max(np.abs(rearmed.rows["command"][t > 2.5])) > 1.0


def test_soft_limits_brake_instead_of_driving_through():
    braked = run(duration=3.0, safety=SafetyConfig(soft_limits_m=(-0.010, 0.010),
                                                   brake_zone_m=0.005))
    rec = braked.drive.record.arrays()
    assert rec["xp"].max() < 0.010                     # the 15 mm sine is held inside
    assert braked.gateway.fault_events[0].code == FaultCode.TRACKING_ERROR
    short = run(duration=3.0, safety=SafetyConfig(soft_limits_m=(-0.012, 0.012),
                                                  brake_zone_m=0.002))
    assert short.gateway.fault_events[0].code == FaultCode.SOFT_LIMIT


def test_bus_failures_never_block_and_never_replay_stale_commands():
    """Sends fail for 5 cycles (below the bound), then recover: no fault, and every command
    the drive receives afterwards is the current cycle's."""
    failing = {"on": False}

    def hook(k, gateway, drive):
        if k == 0:
            real = gateway.io.bus.send

            def send(msg, timeout=None):
                if failing["on"]:
                    raise can.CanOperationError("Transmit buffer full", error_code=errno.ENOBUFS)
                return real(msg, timeout)
            gateway.io.bus.send = send
        failing["on"] = 1500 <= k < 1505

    r = run(on_cycle=hook)
    assert r.gateway.fault_events == []
    assert r.gateway.io.send_failures == 5
    # every cycle but the five failed ones reached the drive, and nothing more: no replay.
    # The drive's E2E check sees the gap as one alive-counter jump (5 > its tolerance of 3).
    rx = r.drive.receiver
    assert rx.accepted["EHA_SPEED_CMD"] + rx.rejected_total == r.rows.size + 3 - 5
    assert rx.rejected[("EHA_SPEED_CMD", Rejection.E2E_JUMP)] == rx.rejected_total == 1


def test_unknown_identifiers_are_counted_and_ignored():
    def flood(k, gateway, drive):
        if k == 0:
            gateway._flood = can.Bus(interface="virtual", channel=gateway.io.bus.channel_id)
        if 1000 <= k < 1200:
            for i in range(5):
                gateway._flood.send(can.Message(arbitration_id=0x7A0 + i, data=b"\xff" * 8,
                                                is_extended_id=False))
        if k == 2499:
            gateway._flood.shutdown()

    clean, flooded = run(), run(on_cycle=flood)
    assert flooded.gateway.fault_events == []
    assert flooded.gateway.receiver.rejected[("-", Rejection.UNKNOWN_ID)] == 1000
    assert np.array_equal(clean.rows["command"], flooded.rows["command"])


def _wait_for_bytes(path, size, timeout=60.0):
    """Until ``path`` holds ``size`` bytes: a process's start-up varies with the host's load
    (seconds under two busy loops), so the bound is generous, and reaching it is a failure
    named as such rather than a kill before the run began."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if path.exists() and path.stat().st_size >= size:
            return
        time.sleep(0.05)
    got = path.stat().st_size if path.exists() else 0
    raise AssertionError(f"{path} held {got} of {size} bytes after {timeout:g} s")


def _wait_for(path, text, timeout=20.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if path.exists() and text in path.read_text():
            return
        time.sleep(0.1)
    raise AssertionError(f"{text!r} never appeared in {path}")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_mid_run_stops_safely_and_closes_the_log(tmp_path, sig):
    log = tmp_path / "run.log"
    proc = subprocess.Popen([sys.executable, "-m", "eha_hil.cli", "demo", "--duration", "60",
                             "--log", str(log), "--json"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    # armed and running (real time): over a thousand frames logged, whatever the start-up took
    # on this host (about 3 s on a slow one: imports, the stability check, the drive's process)
    _wait_for_bytes(log, 75_000)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    summary = json.loads(out)
    assert summary["final_state"] == "STOPPED" and summary["cycles"] < 30_000
    lines = log.read_text().splitlines()
    frames = list(can.LogReader(str(log)))
    assert len(frames) == len(lines) > 1000            # readable to its end, no torn line
    cmds = [PROTO.speed_cmd.decode(f.data) for f in frames
            if f.arbitration_id == PROTO.speed_cmd.frame_id]
    assert any(c["Enable"] == 1 for c in cmds)
    assert all(c["Enable"] == 0 and c["MotorSpeedCmd"] == 0.0 for c in cmds[-3:])


def test_sigterm_to_the_service_leaves_a_complete_log(remote_server, tmp_path):
    """`eha-hil run` (the systemd path) against a drive process; SIGTERM; read the log."""
    cfg = tmp_path / "gw.toml"
    cfg.write_text("[safety]\nencoder_timeout_periods = 20\n")
    log = tmp_path / "frames.log"
    drive = subprocess.Popen([sys.executable, "-m", "eha_hil.cli", "sim", "--interface",
                              "remote", "--channel", remote_server, "--duration", "60",
                              "--watchdog", "0.5"], stdout=subprocess.PIPE, text=True)
    gw = subprocess.Popen([sys.executable, "-m", "eha_hil.cli", "run", "--config", str(cfg),
                           "--interface", "remote", "--channel", remote_server, "--log",
                           str(log), "--json"], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)
    try:
        # ~1500 candump lines of ~50 bytes, however long the start-ups take on a loaded host;
        # the drive outlives the gateway, which must stop it by its own last frames
        _wait_for_bytes(log, 75_000)
        gw.send_signal(signal.SIGTERM)
        out, err = gw.communicate(timeout=20)
        drive.send_signal(signal.SIGTERM)
        drive.communicate(timeout=30)
    finally:
        for p in (gw, drive):
            if p.poll() is None:
                p.kill()
                p.wait()
    assert gw.returncode == 0, err
    summary = json.loads(out)
    assert summary["final_state"] == "STOPPED"
    frames = list(can.LogReader(str(log)))
    # complete: every frame the gateway counted into its log is in the file, whole lines
    assert len(frames) == len(log.read_text().splitlines()) == summary["log"]["frames"] > 1000
    cmds = [PROTO.speed_cmd.decode(f.data) for f in frames
            if f.arbitration_id == PROTO.speed_cmd.frame_id]
    assert all(c["Enable"] == 0 and c["MotorSpeedCmd"] == 0.0 for c in cmds[-3:])


def test_killed_gateway_is_caught_by_the_drive_watchdog(remote_server, tmp_path):
    cfg = tmp_path / "gw.toml"     # the loopback transport's jitter (see test_can_loop)
    cfg.write_text("[safety]\nencoder_timeout_periods = 20\n")
    log = tmp_path / "frames.log"
    drive = subprocess.Popen([sys.executable, "-m", "eha_hil.cli", "sim", "--interface",
                              "remote", "--channel", remote_server, "--duration", "120"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    gw = None
    try:
        # the drive on the bus first: its watchdog arms on the first command it receives, and
        # a gateway alone logs 50 kB of its own frames in a second
        wait_for_a_steady_drive(remote_server)
        gw = subprocess.Popen([sys.executable, "-m", "eha_hil.cli", "run", "--config", str(cfg),
                               "--interface", "remote", "--channel", remote_server,
                               "--duration", "30", "--log", str(log)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        # the gateway commanding the drive (frames logged both ways), however long its
        # start-up took on this host; then killed with no chance to send a last frame
        _wait_for_bytes(log, 50_000)
        gw.send_signal(signal.SIGKILL)
        gw.wait(5)
        time.sleep(0.5)              # ten times the drive's 50 ms command watchdog
        drive.send_signal(signal.SIGTERM)
        out, _ = drive.communicate(timeout=30)
    finally:
        for p in (gw, drive):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    d = json.loads(out)
    assert d["fault"] == DriveFault.CMD_TIMEOUT.name and d["final_state"] == "FAULT", d
    assert d["motor_command_rad_s"] == 0.0


@pytest.mark.parametrize("toml, field", [
    ("[timing]\nrate_hz = -1000.0\n", "timing.rate_hz"),
    ("[safety]\nsoft_limits_m = [0.05, -0.05]\n", "safety.soft_limits_m"),
    ('[bus]\ninterface = "can-over-carrier-pigeon"\n', "bus.interface"),
    ("[safety]\nencoder_timeout = 3\n", "safety.encoder_timeout"),
    ('[gateway]\ngains = "paper"\n', "gateway.gains"),
    ("[limits]\nw_max = 600.0\n", "limits.w_max"),
    ("[arming]\nblend_s = 0.0\n", "arming.blend_s"),
])
def test_bad_configuration_refuses_to_start_naming_the_field(tmp_path, capsys, toml, field):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(toml)
    assert main(["run", "--config", str(cfg), "--duration", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "configuration refused" in err and field in err


def test_bad_injection_spec_is_refused(capsys):
    assert main(["demo", "--lockstep", "--inject", "drop@1"]) == 2
    assert "drop takes either p=PROBABILITY or n=FRAMES" in capsys.readouterr().err


# The per-injection report (demo --json "injections"): latency and true travel bounds of the
# model-based checks, with the travel measured on the simulated drive's true state.
INJECTION_BOUNDS = [
    # (scenario, duration, injection, code, latest detection [s], largest true travel [m])
    ("sine", 4.3, "stuck@4,for=1", "ENCODER_STUCK", 0.010, 0.65e-3),     # the pressure witness
    ("sine", 5.2, "jump@5,mm=2", "ENCODER_IMPLAUSIBLE", 0.003, 0.05e-3),
    ("sine", 5.2, "jump@5,mm=0.3", "ENCODER_IMPLAUSIBLE", 0.003, 0.1e-3),
    ("step", 4.5, "jump@4.3,mm=-2", "ENCODER_IMPLAUSIBLE", 0.003, 0.05e-3),
    # at rest, revealed by the next step: for its first 10 ms the piston really is nearly held
    # while the pressure builds (0.03 of the 0.39 mm the pump displaced per ms went into it),
    # which the oil cannot tell from a jam within the bulk modulus tolerance: named OVERLOAD
    ("step", 4.3, "stuck@3.5,for=1", "OVERLOAD", 0.520, 1.0e-3),
    ("step", 4.3, "stuck@4.05,for=1", "ENCODER_STUCK", 0.003, 2.2e-3),   # the step moving
    ("step", 4.3, "stuck@4.02,for=1", "ENCODER_STUCK", 0.004, 3.5e-3),   # ... at full speed
    ("sine", 3.2, "load@3,newtons=5000", "OVERLOAD", 0.010, None),
    # a jam is no lie; on the sine the witness waits for the chambers to part: 19 ms with the
    # first defaults, 21 ms with the feedforward while moving
    ("sine", 4.2, "block@4", "OVERLOAD", 0.025, 1e-6),
    ("step", 4.2, "block@4.05", "OVERLOAD", 0.004, 1e-6),
]


@pytest.mark.slow
@pytest.mark.parametrize("scenario, duration, inject, code, within, travel", INJECTION_BOUNDS,
                         ids=[b[2] for b in INJECTION_BOUNDS])
def test_lying_encoder_caught_by_the_model(scenario, duration, inject, code, within, travel):
    s = run([inject], duration=duration, scenario=scenario).summary()
    (rep,) = s["injections"]
    assert rep["spec"] == inject and rep["kind"] == inject.split("@")[0]
    assert rep["detected_code"] == code, s["fault_events"]
    assert 0.0 <= rep["detected_after_s"] <= within + 1e-9
    if travel is not None:
        assert rep["true_travel_m"] <= travel
    assert s["max_abs_command_after_fault_rad_s"] == 0.0


def test_no_false_alarm_from_the_model_check_short_sweep():
    """Representative healthy runs (tools/dev/supervisor_margin.py runs the 60 s sweep)."""
    for scenario, plant, faults, kw in (
            ("step", {"encoder_noise": 2e-6}, ["drop@0,p=0.01"], {}),
            ("sine", {"beta": 0.9e9, "FL": 1000.0}, [], {}),
            # (the PID leaves the 5 mm band on steps, as it did before: band widened)
            ("step", {}, [], {"controller": "pid",
                              "safety": SafetyConfig(tracking_error_m=0.05)})):
        gw = GatewayConfig(scenario=scenario, **kw)
        r = run_lockstep(gw, PlantConfig.preset("realistic", **plant), DriveConfig(), 4.2,
                         faults=[parse_fault(f) for f in faults])
        assert r.gateway.fault_events == [], (scenario, plant, r.summary()["fault_events"])
        assert r.gateway.supervisor.model_check.test.peak < 1.0


def _stall(k0, periods):
    """An on_cycle hook: the gateway's host stands still for ``periods`` deadlines from k0 (the
    drive runs on, holding the last command; the samples wait in the queue)."""
    def hook(k, gateway, drive):
        if k == k0:
            gateway.cycle = lambda *args, **kwargs: None
        elif k == k0 + periods:
            del gateway.cycle
    return hook


@pytest.mark.parametrize("stalled, inject, timeout", [(5, [], 3), (10, [], 3),
                                                     (0, ["drop@4.01,n=10"], 15)],
                         ids=["stall-5", "stall-10", "drop-burst-10"])
def test_a_gap_in_a_fast_step_is_no_lying_encoder(stalled, inject, timeout):
    """A gap of several periods in the middle of a step (the host stalled, a burst lost) is no
    ENCODER_IMPLAUSIBLE: the bound follows the prediction's age, and a sample after the gap
    that the linear model cannot explain re-synchronises it (it tripped at 5 periods before)."""
    gw = GatewayConfig(scenario="step", safety=SafetyConfig(encoder_timeout_periods=timeout))
    r = run_lockstep(gw, PlantConfig.preset("realistic"), DriveConfig(), 4.2,
                     on_cycle=_stall(4010, stalled) if stalled else None,
                     faults=[parse_fault(f) for f in inject])
    assert r.gateway.fault_events == [], r.summary()["fault_events"]
    assert r.gateway.overruns == stalled
    assert r.summary()["rms_error_m"] < 3e-3


def test_a_lying_encoder_is_still_caught_among_random_drops():
    for inject, code in (("jump@3,mm=0.3", "ENCODER_IMPLAUSIBLE"), ("stuck@3", "ENCODER_STUCK")):
        s = run(["drop@0,p=0.01", inject], duration=3.2).summary()
        rep = s["injections"][1]
        assert rep["detected_code"] == code, s["fault_events"]
        assert rep["detected_after_s"] <= 0.11


def test_innovation_bound_after_a_gap_against_numbers():
    from eha_hil.safety.feedback_model import kalman_design
    from eha_hil.safety.model_check import ModelCheck

    plant = PlantConfig()
    mc = ModelCheck(SafetyConfig(), plant, TS, 2e-4, 1e5, 1e-6)
    b = mc.bound
    assert mc.horizon(1) == (b.total, None, None)        # the steady state: one period
    phi, _, _, p_steady, q = kalman_design(plant, TS, noise=2e-6, resolution=1e-6,
                                           d_bound=1000.0)
    r = 2e-6**2 + 1e-6**2 / 12
    for n in (2, 3, 6):
        p = p_steady
        for _ in range(n):
            p = phi @ p @ phi.T + q
        total, gain, _ = mc.horizon(n)
        # k_sigma std of the n-period prediction, the delay term n times, the stamp's age term
        assert total == pytest.approx(5 * math.sqrt(p[0, 0] + r) + n * b.delay + b.age,
                                      rel=1e-9)
        assert gain[0] == pytest.approx(p[0, 0] / (p[0, 0] + r), rel=1e-9)
    assert mc.horizon(2)[0] == pytest.approx(146.1e-6, rel=2e-3)     # 1.9x the steady bound
    assert mc.horizon(6)[0] == pytest.approx(515.5e-6, rel=2e-3)
    # the delay term stops at the command's whole range, 2*w_max, over the delay's uncertainty
    cap = 2 * 300.0 * plant.Dp / plant.SA * 0.5 * TS
    grown = mc.horizon(40)[0] - mc.horizon(39)[0]
    p = p_steady
    for _ in range(39):
        p = phi @ p @ phi.T + q
    std39 = math.sqrt(p[0, 0] + r)
    p = phi @ p @ phi.T + q
    assert grown == pytest.approx(5 * (math.sqrt(p[0, 0] + r) - std39), rel=1e-6)
    assert 40 * b.delay > cap


def test_innovation_bound_derivation_against_numbers():
    from eha_hil.safety.feedback_model import innovation_bound, kalman_design
    plant = PlantConfig()
    b = innovation_bound(plant, TS, noise=2e-6, resolution=1e-6, d_bound=1000.0, slew_max=1e5,
                         delay_uncertainty=0.5 * TS, v_max=0.5, age_resolution=1e-6,
                         k_sigma=5.0)
    # transport delay: (Dp/SA) * slew_max*Ts * 0.5 Ts = 8.43521e-8/7.94226e-5 * 100 * 5e-4
    assert b.delay == pytest.approx(8.43521e-8 / 7.94226e-5 * 100.0 * 5e-4, rel=1e-12)
    assert b.age == pytest.approx(0.5e-6)
    # the innovation std is at least the measurement's own (2 um noise, 1 um quantum) ...
    sigma = math.sqrt(2e-6**2 + 1e-6**2 / 12)
    assert sigma < b.innovation_std < 3 * sigma
    assert b.innovation_std == pytest.approx(4.41e-6, rel=0.01)
    assert b.total == pytest.approx(5 * b.innovation_std + b.delay + b.age, rel=1e-12)
    assert b.total == pytest.approx(75.7e-6, rel=0.01)
    # ... and no process noise leaves only the measurement: std -> sigma, sqrt(1 + CPC'/R)
    _, _, quiet, _, _ = kalman_design(plant, TS, noise=2e-6, resolution=1e-6, d_bound=1e-9)
    assert quiet == pytest.approx(sigma, rel=1e-3)
    # a faster loop: less force change per period, a tighter bound
    b2 = innovation_bound(plant, TS / 2, noise=2e-6, resolution=1e-6, d_bound=1000.0,
                          slew_max=1e5, delay_uncertainty=0.25 * TS, v_max=0.5,
                          age_resolution=1e-6, k_sigma=5.0)
    assert b2.total < b.total


def test_one_outlier_does_not_trip_the_window_test():
    from eha_hil.safety.feedback_model import Evidence, WindowTest
    w = WindowTest(8, 3)
    ratios = [0.1, 50.0, 0.2, 40.0, 0.1, 0.3, 0.1, 0.1, 0.1, 0.1, 30.0]   # never 3 in 8
    assert all(w.add(Evidence(i, 0.0, 0.0, r, 0.0)) <= 1.0 for i, r in enumerate(ratios))
    w.reset()
    assert [w.add(Evidence(i, 0.0, 0.0, 2.0, 0.0)) > 1.0 for i in range(3)] == [False, False, True]


def test_new_safety_thresholds_are_refused_out_of_range():
    from eha_hil.config import ConfigError
    for bad in ({"innovation_hits": 1}, {"innovation_hits": 9, "innovation_window": 8},
                {"innovation_k_sigma": 1.0}, {"estimate_bound_factor": 0.5},
                {"delay_uncertainty_periods": 25.0}):
        with pytest.raises(ConfigError) as err:
            SafetyConfig(**bad)
        assert err.value.field.startswith("safety.")


def test_realtime_fault_times_are_run_relative():
    """Real time: fault times count from the run's start (the drive's, whose clock the
    injections use), not from the host's monotonic clock (hundreds of seconds)."""
    from eha_hil.runs.realtime_demo import run_realtime_demo

    gw = GatewayConfig(safety=SafetyConfig(encoder_timeout_periods=10))
    r = run_realtime_demo(gw, PlantConfig.preset("realistic"), DriveConfig(watchdog_s=0.5), 2.3,
                          faults=[parse_fault("silence@2")])
    s = r.summary()
    assert s["fault_events"], "the silence must be detected"
    assert all(0.0 <= e["t"] <= 2.4 for e in s["fault_events"]), s["fault_events"]
    (rep,) = s["injections"]
    if rep["detected_code"] is not None:        # (a host stall before 2 s trips earlier)
        assert rep["detected_code"] == "ENCODER_TIMEOUT"
        # 10 periods after the last sample, which the drive took up to a period before the
        # silence began; then up to a cycle more, and jitter, and what the host took from the
        # gateway's loop then (its missed deadlines)
        stalled_s = s["missed_cycles"] / s["rate_hz"]
        assert 0.009 <= rep["detected_after_s"] <= 0.030 + stalled_s, (rep, stalled_s)


@pytest.mark.parametrize("h_us", [37, 200, 800, 1234, 12_345, 250_001])
def test_model_transitions_from_cached_pieces_equal_one_exponential(h_us):
    """The model check chains cached whole-microsecond transitions; over any whole number of
    microseconds that is the exact zero-order hold of the interval."""
    from scipy.linalg import expm

    from eha_hil.model import PlantConfig
    from eha_hil.safety.feedback_model import _Transitions, plant_matrices

    a, b, b_load = plant_matrices(PlantConfig())
    pieces = _Transitions(a, b, b_load).pieces(h_us * 1e-6)
    assert len(pieces) == (h_us // 100 + 999) // 1000 + (h_us % 100 > 0)
    x, u = np.array([1e-3, 0.01, 4e6, 2e6, 5.0, 10.0]), np.array([3.0, 200.0])
    for phi, gam in pieces:
        x = phi @ x + gam @ u
    n, h = a.shape[0], h_us * 1e-6
    aug = np.zeros((n + 2, n + 2))
    aug[:n, :n], aug[:n, n:] = a * h, np.column_stack([b, b_load]) * h
    e = expm(aug)
    expected = e[:n, :n] @ np.array([1e-3, 0.01, 4e6, 2e6, 5.0, 10.0]) + e[:n, n:] @ u
    assert np.allclose(x, expected, rtol=1e-9, atol=1e-12)
