"""The systemd unit and the example configuration in tools/."""

import configparser
import dataclasses
import errno
import io
import json
import logging
import os
import re
import resource
import shutil
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import types
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from eha_hil.bus.io import BusConfig
from eha_hil.cli import main
from eha_hil.gateway.config import GatewayConfig
from eha_hil.protocol import Protocol, load_schema
from eha_hil.records.eventlog import EventLog, _JournalFormatter, logging_to_stderr
from eha_hil.runs.live import run_drive, run_gateway
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.safety.config import SafetyConfig
from eha_hil.safety.states import DriveFault, DriveState, GatewayState
from eha_hil.service.notify import Notifier
from eha_hil.service.systemd import ServiceMonitor
from eha_hil.settings import RunSettings, load_settings
from eha_hil.timing import realtime
from eha_hil.timing.config import TimingConfig
from sim_target.faults import parse_fault
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ROOT / "tools"
UNIT = TOOLS / "systemd" / "eha-hil.service"
needs_systemd_analyze = pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                                           reason="systemd-analyze not installed")


def _unit() -> configparser.ConfigParser:
    unit = configparser.ConfigParser(strict=False, interpolation=None)
    unit.optionxform = str
    unit.read(UNIT)
    return unit


def _unit_here(tmp_path) -> Path:
    """The unit with its executable paths pointing at this venv (verify checks they exist)."""
    exe = Path(sys.executable).with_name("eha-hil")
    unit = tmp_path / "eha-hil.service"
    unit.write_text(UNIT.read_text().replace("/opt/eha-hil/bin/eha-hil", str(exe)))
    return unit


@needs_systemd_analyze
def test_unit_verifies_without_a_warning(tmp_path):
    out = subprocess.run(["systemd-analyze", "verify", str(_unit_here(tmp_path))],
                         capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout == "" and out.stderr == "", out.stderr


@needs_systemd_analyze
def test_unit_exposure_is_at_most_2_5(tmp_path):
    out = subprocess.run(["systemd-analyze", "security", "--offline=yes",
                          str(_unit_here(tmp_path))], capture_output=True, text=True)
    exposure = float(re.search(r"Overall exposure level for \S+: (\d+\.\d)", out.stdout)[1])
    assert exposure <= 2.5, out.stdout
    # ... without losing what the gateway needs
    assert re.search(r"✗ RestrictRealtime=", out.stdout)      # SCHED_FIFO stays allowed


def test_service_runs_unprivileged_and_stops_on_sigterm():
    svc = _unit()["Service"]
    assert svc["User"] not in ("", "root") and svc["NoNewPrivileges"] == "yes"
    assert svc["CapabilityBoundingSet"] == "" and svc["AmbientCapabilities"] == ""
    assert svc["KillSignal"] == "SIGTERM" and svc["Restart"] == "no"
    assert "AF_CAN" in svc["RestrictAddressFamilies"].split()
    assert svc["LogsDirectory"] == "eha-hil" and "RestrictRealtime" not in svc
    assert svc["ExecStart"].split()[1:3] == ["run", "--config"]


def test_service_is_supervised_and_checked_before_it_runs():
    svc = _unit()["Service"]
    assert (svc["Type"], svc["NotifyAccess"]) == ("notify", "main")
    assert svc["WatchdogSec"] == "1s"
    assert svc["LimitMEMLOCK"] == "infinity"
    assert int(svc["LimitRTPRIO"]) >= TimingConfig().priority
    config = svc["ExecStart"].split()[3]
    assert svc["ExecStartPre"].split()[1:] == ["check-config", config]


def test_the_service_may_hold_the_cpu_latency_request_in_its_private_dev():
    """PrivateDevices= stays; the one device is bound into the service's /dev, allowed to it,
    and a udev rule gives the unit's group write access (the device is root's 0600)."""
    svc = _unit()["Service"]
    assert svc["PrivateDevices"] == "yes" and "DevicePolicy" not in svc   # closed, implied
    assert svc["BindPaths"] == "-/dev/cpu_dma_latency"
    assert svc["DeviceAllow"] == "/dev/cpu_dma_latency rw"
    rules = [line for line in (TOOLS / "systemd" / "60-eha-hil-cpu-latency.rules").read_text()
             .splitlines() if line and not line.startswith("#")]
    assert rules == [f'SUBSYSTEM=="misc", KERNEL=="cpu_dma_latency", GROUP="{svc["Group"]}", '
                     f'MODE="0660"']
    assert "60-eha-hil-cpu-latency.rules" in (TOOLS / "install-service.sh").read_text()


def test_install_script_is_valid_bash():
    subprocess.run(["bash", "-n", str(TOOLS / "install-service.sh")], check=True)


def test_example_configuration_is_the_defaults():
    """tools/gateway.toml documents every key with its default: it must stay true."""
    s = load_settings(TOOLS / "gateway.toml")
    d = RunSettings()
    assert s.gateway == d.gateway
    assert dataclasses.replace(s.bus, interface="virtual", channel="eha0") == d.bus
    assert s.axis == 0 and s.duration_s is None


def test_vcan_setup_script_is_valid_bash():
    subprocess.run(["bash", "-n", str(TOOLS / "vcan-setup.sh")], check=True)


# -- sd_notify, watchdog, hung loop ---------------------------------------------------------
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)    # Linux's value; not in the module


class NotifySocket:
    """A fake systemd: an AF_UNIX datagram socket, every datagram kept with the time it was
    sent. That is the kernel's stamp (SO_TIMESTAMPNS, taken as the sender queues it), on
    time.monotonic()'s scale: this thread's own stalls on a loaded host delay when a datagram
    is read, not when the gateway sent it."""

    def __init__(self, address: str):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.sock.bind(address.replace("@", "\0", 1) if address.startswith("@") else address)
        self.sock.settimeout(0.05)
        self._realtime_minus_monotonic = time.time() - time.monotonic()
        self.received: list[tuple[float, list[str]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                data, ancillary, _, _ = self.sock.recvmsg(4096, socket.CMSG_SPACE(16))
            except TimeoutError:
                continue
            (sec, ns), = [struct.unpack("qq", d) for level, kind, d in ancillary
                          if (level, kind) == (socket.SOL_SOCKET, SO_TIMESTAMPNS)]
            sent = sec + ns * 1e-9 - self._realtime_minus_monotonic
            self.received.append((sent, data.decode().split("\n")))

    def times_of(self, assignment: str) -> list[float]:
        return [t for t, lines in list(self.received) if assignment in lines]

    def values_of(self, key: str) -> list[str]:
        return [line[len(key) + 1:] for _, lines in list(self.received) for line in lines
                if line.startswith(key + "=")]

    def wait_for(self, assignment: str, timeout: float) -> float:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if times := self.times_of(assignment):
                return times[0]
            time.sleep(0.02)
        raise AssertionError(f"no {assignment} within {timeout} s; got {self.received}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.sock.close()


@pytest.fixture
def notify_socket(tmp_path):
    fake = NotifySocket(str(tmp_path / "notify"))
    yield str(tmp_path / "notify"), fake
    fake.close()


def test_notifier_is_off_without_notify_socket_and_honours_watchdog_pid():
    assert not Notifier.from_environment({}).enabled
    assert Notifier.from_environment({}).send("READY=1") is False
    other = Notifier.from_environment({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "200000",
                                       "WATCHDOG_PID": str(os.getpid() + 1)})
    mine = Notifier.from_environment({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "200000",
                                      "WATCHDOG_PID": str(os.getpid())})
    assert other.watchdog_s is None and mine.watchdog_s == pytest.approx(0.2)
    other.close()
    mine.close()


def test_notifier_reaches_an_abstract_socket():
    address = f"@eha-hil-test-{uuid.uuid4().hex}"
    fake = NotifySocket(address)
    try:
        n = Notifier.from_environment({"NOTIFY_SOCKET": address})
        assert n.send("READY=1", "STATUS=up")
        fake.wait_for("READY=1", 30.0)
        assert fake.values_of("STATUS") == ["up"]
        n.close()
    finally:
        fake.close()


def test_run_under_systemd_notify_watchdog_and_sigterm(notify_socket, tmp_path):
    """`eha-hil run` with nothing on the bus, under a fake NOTIFY_SOCKET and a 200 ms watchdog:
    READY=1, a STATUS naming WAIT_FEEDBACK, WATCHDOG=1 every 50 ms over 3 s with no gap
    above 100 ms but what the host took from the loop (its missed deadlines), STOPPING=1 on
    SIGTERM, exit 0."""
    address, fake = notify_socket
    env = {**os.environ, "NOTIFY_SOCKET": address, "WATCHDOG_USEC": "200000"}
    exe = Path(sys.executable).with_name("eha-hil")
    proc = subprocess.Popen([str(exe), "run", "--interface", "virtual", "--channel",
                             f"eha-{uuid.uuid4().hex}", "--json"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready = fake.wait_for("READY=1", 60.0)     # a start-up on a loaded host
        time.sleep(3.2)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert any(s.startswith("WAIT_FEEDBACK, fault none") for s in fake.values_of("STATUS"))
    summary = json.loads(out)
    pings = [t for t in fake.times_of("WATCHDOG=1") if ready <= t <= ready + 3.0]
    gaps = np.diff(pings)
    # the loop pings on the first cycle 50 ms after the last ping: a gap beyond 100 ms is a
    # loop that did not run, which its scheduler counts as missed deadlines
    stalled_s = summary["missed_cycles"] / summary["rate_hz"]
    assert len(pings) >= (3.0 - stalled_s) / 0.1, (len(pings), stalled_s)
    assert gaps.max() <= 0.1 + stalled_s, f"max gap {gaps.max():.3f} s, stalls {stalled_s} s"
    assert np.median(gaps) == pytest.approx(0.05, abs=0.005)
    stopping = fake.times_of("STOPPING=1")
    assert stopping and stopping[0] > pings[-1]
    assert summary["final_state"] == "STOPPED" and summary["realtime"]["mode"] == "off"
    assert "state START -> WAIT_FEEDBACK" in err


def test_hung_loop_stops_the_watchdog_and_the_drive_stops_the_motor(notify_socket):
    """The chain behind WatchdogSec: a cycle that blocks stops the pings (systemd would kill
    the process), and the simulated drive's 50 ms command watchdog stops the motor."""
    address, fake = notify_socket
    channel = f"eha-{uuid.uuid4().hex}"
    bus_cfg = BusConfig(interface="virtual", channel=channel)
    # The drive thread shares this interpreter on a loaded 2-core machine: a wide sample
    # timeout, and a fault of its stalls re-armed soon, so that the hang comes while armed.
    gw_cfg = GatewayConfig(safety=SafetyConfig(encoder_timeout_periods=25, auto_rearm=True,
                                               rearm_delay_s=0.1))
    drive_stop, gw_stop, hang, hung = (threading.Event() for _ in range(4))
    drive = threading.Thread(target=run_drive, args=(PlantConfig(), DriveConfig(), bus_cfg, None,
                                                     drive_stop), daemon=True)
    monitor = ServiceMonitor(Notifier(address, watchdog_usec=200_000))
    at_hang = {}

    def after_cycle(gw):
        monitor.after_cycle(gw)
        armed = gw.recorder.latest(100)
        if hung.is_set():
            return
        if armed.size == 100 and (armed["state"] == GatewayState.ARMING).all():
            at_hang["enable"] = int(armed["enable"][-1])
            at_hang["t"] = time.monotonic()
            hung.set()
            hang.wait(10.0)          # the test hook: this cycle never ends until released

    gw = threading.Thread(target=run_gateway, args=(gw_cfg, bus_cfg, None, gw_stop),
                          kwargs={"after_cycle": after_cycle}, daemon=True)
    protocol = Protocol(load_schema())
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        drive.start()
        gw.start()
        assert hung.wait(60.0), "the gateway never armed"    # re-armed after host stalls
        time.sleep(0.4)
        statuses = [protocol.codecs["EHA_DRIVE_STATUS"].decode(m.data)
                    for m in iter(lambda: listener.recv(0.0), None)
                    if m.arbitration_id == protocol.ids_of(("EHA_DRIVE_STATUS",))[0]]
    finally:
        gw_stop.set()
        hang.set()
        gw.join(5.0)
        drive_stop.set()
        drive.join(5.0)
        listener.shutdown()
    assert at_hang["enable"] == 1                      # the motor was under control, enabled
    pings = fake.times_of("WATCHDOG=1")
    assert pings and max(t for t in pings if t < at_hang["t"] + 0.35) <= at_hang["t"] + 0.01
    last = statuses[-1]
    assert DriveState(int(last["DriveState"])) == DriveState.FAULT
    assert DriveFault(int(last["DriveFault"])) == DriveFault.CMD_TIMEOUT
    assert abs(last["MotorSpeed"]) < 0.5


# -- real time -------------------------------------------------------------------------------
def _config(tmp_path, text: str) -> Path:
    path = tmp_path / "gateway.toml"
    path.write_text(text)
    return path


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no SCHED_FIFO on this OS")
def test_realtime_required_is_granted_here_and_reported(tmp_path, capsys):
    if os.geteuid() != 0 and resource.getrlimit(resource.RLIMIT_RTPRIO)[0] < 10:
        pytest.skip("needs root or RLIMIT_RTPRIO >= 10 to be granted SCHED_FIFO")
    cfg = _config(tmp_path, '[timing]\nrealtime = "required"\npriority = 10\ncpu = 0\n')
    before = realtime.current()
    assert main(["run", "--config", str(cfg), "--interface", "virtual", "--channel",
                 f"eha-{uuid.uuid4().hex}", "--duration", "0.3", "--json"]) == 0
    out = capsys.readouterr()
    rt = json.loads(out.out)["realtime"]
    assert rt == {"mode": "required", "policy": "fifo", "priority": 10, "cpu": [0],
                  "memory_locked": True, "refused": []}
    assert "real time for the loop granted: policy fifo priority 10" in out.err
    assert realtime.current() == before          # given back when the run ends


def _deny(*args):
    raise PermissionError(errno.EPERM, "Operation not permitted")


def test_realtime_required_refused_names_the_limit(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(realtime, "_set_fifo", _deny)
    monkeypatch.setattr(realtime, "_mlockall", _deny)
    cfg = _config(tmp_path, '[timing]\nrealtime = "required"\n')
    before = realtime.current()
    assert main(["run", "--config", str(cfg), "--interface", "virtual", "--channel",
                 f"eha-{uuid.uuid4().hex}", "--duration", "0.2"]) == 2
    err = capsys.readouterr().err
    assert "timing.realtime: required, but refused" in err
    assert "RLIMIT_RTPRIO" in err and "LimitRTPRIO=" in err and "RLIMIT_MEMLOCK" in err
    assert "Traceback" not in err
    assert realtime.current() == before


def test_realtime_auto_runs_with_what_it_gets(monkeypatch, caplog):
    monkeypatch.setattr(realtime, "_set_fifo", _deny)
    monkeypatch.setattr(realtime, "_mlockall", _deny)
    with caplog.at_level(logging.INFO, logger="eha_hil"):
        with realtime.realtime_thread("auto", 50, None, True) as grant:
            pass
    assert grant.policy == "other" and not grant.memory_locked and len(grant.refused) == 2
    assert "real time for the loop partly granted" in caplog.text


# -- check-config ----------------------------------------------------------------------------
def test_check_config_accepts_the_example(capsys):
    assert main(["check-config", str(TOOLS / "gateway.toml")]) == 0


def test_check_config_lists_every_mistake_by_dotted_key(tmp_path, capsys):
    cfg = _config(tmp_path, '[timing]\nrate_hz = -5\n[safety]\nbad_frame_window_s = "x"\n'
                            '[gateway]\ncontroler = "eso"\n')
    assert main(["check-config", str(cfg)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert [line.split(": ")[1] for line in lines] == [
        "timing.rate_hz", "safety.bad_frame_window_s", "gateway.controler"]
    assert main(["check-config", str(cfg), "--json"]) == 2
    doc = json.loads(capsys.readouterr().out)
    assert doc["exit"] == 2 and not doc["ok"] and len(doc["problems"]) == 3


def test_check_config_runs_the_stability_check(tmp_path, capsys):
    cfg = _config(tmp_path, '[timing]\nrate_hz = 500.0\n[gateway]\ngains = "2khz"\n')
    assert main(["check-config", str(cfg), "--json"]) == 3
    (problem,) = json.loads(capsys.readouterr().out)["problems"]
    assert problem["key"] == "stability" and "spectral radius" in problem["reason"]


def test_a_value_refused_only_against_a_default_is_no_problem(tmp_path, capsys):
    """brake_zone_m = 0.1 overlaps the default soft limits, not the configured ones."""
    cfg = _config(tmp_path, "[safety]\nsoft_limits_m = [-0.3, 0.3]\nbrake_zone_m = 0.1\n"
                            "tracking_error_m = 0\n")
    assert main(["check-config", str(cfg), "--json"]) == 2
    assert [p["key"] for p in json.loads(capsys.readouterr().out)["problems"]] == [
        "safety.tracking_error_m"]


# -- event log -------------------------------------------------------------------------------
def test_a_fault_is_logged_in_the_cycle_it_happens(caplog):
    """In the demo's loop (lock-step here): the fault line is made in the cycle of the fault,
    with its code and detail, and the reset is logged as one."""
    events = EventLog()
    gw_cfg = GatewayConfig()
    faults = [parse_fault("crc@1.0,n=8")]
    logged_at = {}

    def after_cycle(gw):
        n = len(caplog.records)
        events.observe(gw)
        for rec in caplog.records[n:]:
            logged_at[rec.getMessage()] = gw.cycle_index - 1

    with caplog.at_level(logging.INFO, logger="eha_hil"):
        result = run_lockstep(gw_cfg, PlantConfig(), DriveConfig(), 1.2, faults=faults,
                              after_cycle=after_cycle)
    rows = result.rows
    fault_cycle = int(np.flatnonzero(rows["state"] == GatewayState.FAULT)[0])
    (fault_line,) = [m for m in logged_at if m.startswith("fault E2E_CRC")]
    assert logged_at[fault_line] == fault_cycle
    assert result.gateway.fault_events[0].detail in fault_line
    assert logged_at["state RUNNING -> FAULT (E2E_CRC)"] == fault_cycle
    assert any(r.levelno == logging.ERROR and r.fault == "E2E_CRC" for r in caplog.records)


def test_overrun_bursts_are_rate_limited(caplog):
    clock = iter(np.arange(0.0, 10.0, 0.01))
    events = EventLog(overrun_interval_s=1.0, clock=lambda: next(clock))
    gw = types.SimpleNamespace(state=GatewayState.RUNNING, fault_events=[], overruns=0,
                               cycle_index=1, fault=0)
    with caplog.at_level(logging.WARNING, logger="eha_hil"):
        for k in range(300):                # 3 s, an overrun every 10 ms
            gw.overruns += 1
            gw.cycle_index += 1
            events.observe(gw)
        events.close(gw)
    lines = [r.getMessage() for r in caplog.records if "deadline" in r.getMessage()]
    assert 3 <= len(lines) <= 5
    assert sum(int(m.split()[0]) for m in lines) == 300


def test_journal_lines_carry_the_syslog_priority(monkeypatch, tmp_path):
    stream = io.StringIO()
    with logging_to_stderr("info", stream=stream):
        logging.getLogger("eha_hil.events").error("fault X")
    assert stream.getvalue().rstrip().endswith("ERROR eha_hil.events: fault X")
    formatter = _JournalFormatter("%(name)s: %(message)s")
    record = logging.LogRecord("eha_hil.events", logging.ERROR, "", 0, "fault X", None, None)
    assert formatter.format(record) == "<3>eha_hil.events: fault X"


def test_demo_logs_the_injected_fault_on_stderr_and_keeps_the_summary(capsys):
    assert main(["demo", "--lockstep", "--duration", "1.2", "--inject", "crc@1.0,n=8"]) == 0
    out = capsys.readouterr()
    (line,) = [x for x in out.err.splitlines() if "fault E2E_CRC" in x]
    assert " ERROR eha_hil.events: fault E2E_CRC at t = 1.0" in line
    assert "state RUNNING -> FAULT (E2E_CRC)" in out.err
    assert "FAULT E2E_CRC at t = 1.0" in out.out          # the human summary at the end


def test_a_refused_run_says_why_in_the_service_status(notify_socket, tmp_path, monkeypatch):
    address, fake = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", address)
    cfg = _config(tmp_path, "[timing]\nrate_hz = 500.0\n[gateway]\ngains = \"2khz\"\n")
    assert main(["run", "--config", str(cfg), "--interface", "virtual", "--channel",
                 f"eha-{uuid.uuid4().hex}", "--duration", "0.1"]) == 3
    end = time.monotonic() + 30.0       # the datagram was sent; this reader may lag behind
    while not fake.values_of("STATUS") and time.monotonic() < end:
        time.sleep(0.02)
    (status,) = fake.values_of("STATUS")
    assert status.startswith("refused: ") and "spectral radius" in status
    assert not fake.times_of("READY=1")


@pytest.mark.slow
def test_install_script_is_idempotent(tmp_path):
    """Two runs into a scratch prefix (a venv and the package from PyPI: slow, needs network)."""
    env = {**os.environ, "PREFIX": str(tmp_path / "opt"), "CONFIG_DIR": str(tmp_path / "etc"),
           "UNIT_DIR": str(tmp_path / "units"), "UDEV_DIR": str(tmp_path / "udev"),
           "SERVICE_USER": "nobody",
           "PYTHON": sys.executable}
    script = str(TOOLS / "install-service.sh")
    first = subprocess.run(["bash", script], env=env, capture_output=True, text=True, timeout=900)
    assert first.returncode == 0, first.stderr
    config = tmp_path / "etc" / "gateway.toml"
    assert 'realtime = "required"' in config.read_text()
    config.write_text(config.read_text() + "# edited by the operator\n")
    second = subprocess.run(["bash", script], env=env, capture_output=True, text=True,
                            timeout=900)
    assert second.returncode == 0, second.stderr
    assert f"kept {config}" in second.stdout and "user nobody exists" in second.stdout
    assert config.read_text().endswith("# edited by the operator\n")
    unit = (tmp_path / "units" / "eha-hil.service").read_text()
    assert f"ExecStartPre={tmp_path}/opt/bin/eha-hil check-config {config}" in unit
    assert "User=nobody" in unit
    rule = (tmp_path / "udev" / "60-eha-hil-cpu-latency.rules").read_text()
    assert 'KERNEL=="cpu_dma_latency", GROUP="nobody", MODE="0660"' in rule


def test_a_held_back_overrun_burst_is_logged_when_the_interval_has_passed(caplog):
    now = {"t": 0.0}
    events = EventLog(overrun_interval_s=1.0, clock=lambda: now["t"])
    gw = types.SimpleNamespace(state=GatewayState.RUNNING, fault_events=[], overruns=0,
                               cycle_index=1, fault=0)
    with caplog.at_level(logging.WARNING, logger="eha_hil"):
        for t, overruns in ((0.0, 2), (0.5, 5), (0.9, 5), (1.1, 5)):
            now["t"] = t
            gw.overruns = overruns
            events.observe(gw)
    lines = [r.getMessage() for r in caplog.records if "deadline" in r.getMessage()]
    assert lines == ["2 deadline(s) missed (2 in all)",
                     "3 deadline(s) missed over the last 0.6 s (5 in all)"]
