"""Watching a rig from outside: the bus logger, plots of records and frame logs, the monitor."""

import asyncio
import csv
import itertools
import json
import re
import signal
import subprocess
import sys
import threading
import time

import can
import numpy as np
import pytest

from eha_hil.bus.view import BusView, frame_log_columns
from eha_hil.cli import main
from eha_hil.gateway.config import GatewayConfig
from eha_hil.monitor.model import MonitorModel
from eha_hil.protocol import Protocol, load_schema
from eha_hil.records.sink import RecordSink, load_record
from eha_hil.runs.common import virtual_channel
from eha_hil.runs.lockstep import run_lockstep
from sim_target.faults import parse_fault
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig

PROTO = Protocol(load_schema())
CLI = [sys.executable, "-m", "eha_hil.cli"]


@pytest.fixture(scope="module")
def faulted_run(tmp_path_factory):
    """A lock-step step run with a CRC burst at 2 s (E2E_CRC fault), recorded and logged."""
    d = tmp_path_factory.mktemp("run")
    result = run_lockstep(GatewayConfig(scenario="step"), PlantConfig.preset("realistic"),
                          DriveConfig(), 3.0, log_path=d / "r.blf",
                          faults=[parse_fault("crc@2,n=8")], record=RecordSink(d / "r.csv"))
    return d, result


def test_plot_of_a_record_and_of_its_frame_log(faulted_run, capsys):
    d, _ = faulted_run
    assert main(["plot", str(d / "r.csv")]) == 0
    assert main(["plot", str(d / "r.blf"), "-o", str(d / "blf.png"), "--from", "0.5"]) == 0
    assert main(["plot", "--controller-compare", str(d / "r.csv"), str(d / "r.blf"),
                 "-o", str(d / "cmp.png")]) == 0
    for png in ("r.png", "blf.png", "cmp.png"):
        assert (d / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert (d / png).stat().st_size > 20_000          # drawn, not an empty canvas
    assert main(["plot", str(d / "r.csv")]) == 2            # exists: not overwritten
    assert "add --force" in capsys.readouterr().err


def test_a_frame_log_gives_the_same_position_command_and_fault_as_the_record(faulted_run):
    d, result = faulted_run
    cols, view = frame_log_columns(can.LogReader(str(d / "r.blf")), PROTO)
    rec, _ = load_record(d / "r.csv")
    n = len(rec["t"])
    assert len(cols["t"]) == n + 3            # one per command frame, plus the 3 at shutdown
    assert np.allclose(cols["command"][:n], rec["command"], atol=1e-3)   # 0.001 rad/s
    fault_at = cols["t"][np.flatnonzero(cols["fault"])[0]] - cols["t"][0]
    assert fault_at == pytest.approx(result.gateway.fault_events[0].t, abs=0.025)
    assert view.verdicts["e2e_crc"] == 8        # the injected burst, seen by the logger too


@pytest.mark.parametrize("make, message", [
    (lambda d: d.joinpath("junk.asc").write_text("this is no log\n" * 10), "no CAN frames"),
    (lambda d: d.joinpath("junk.blf").write_bytes(b"\x00" * 300), "not a CAN frame log"),
    (lambda d: d.joinpath("notes.txt").write_text("hello"), "not a CAN frame log"),
])
def test_plot_refuses_what_is_not_a_can_log_naming_the_file(tmp_path, capsys, make, message):
    make(tmp_path)
    name = next(tmp_path.iterdir())
    assert main(["plot", str(name), "-o", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert message in err and name.name in err
    assert not (tmp_path / "x.png").exists()


def test_plot_refuses_a_dbc_that_does_not_match_the_frames(faulted_run, tmp_path, capsys):
    """Another version of the schema: same identifiers, other E2E data IDs. Every frame
    fails its CRC under it, and the plot says so rather than drawing nothing."""
    d, _ = faulted_run
    other = tmp_path / "other.dbc"
    other.write_text(re.sub(
        r'(BA_ "E2E_DataIDs" BO_ \d+ ")([\d,]+)"',
        lambda m: m.group(1) + ",".join(str((int(x) + 100) % 256)
                                        for x in m.group(2).split(",")) + '"',
        load_schema().path.read_text()))
    assert main(["plot", str(d / "r.blf"), "--dbc", str(other), "-o",
                 str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert "other.dbc does not match the frames of" in err and "r.blf" in err
    assert "e2e_crc" in err


def test_monitor_model_reads_state_fault_and_drive_from_status_frames(faulted_run):
    d, _ = faulted_run
    model = MonitorModel(BusView(PROTO))
    states = []
    for k, msg in enumerate(can.LogReader(str(d / "r.blf"))):
        model.feed(model.view.classify(msg), now=msg.timestamp)
        if msg.arbitration_id == PROTO.gw_status.frame_id:
            states.append(model.state(now=msg.timestamp))
    assert "RUNNING" in states and states[-1] == "STOPPED"
    assert states.index("FAULT") > states.index("RUNNING")
    line = model.status_line(now=msg.timestamp)
    assert "fault E2E_CRC" in line and "controller eso" in line and "drive READY" in line
    assert model.state(now=msg.timestamp + 1.0) == "SILENT"


def test_monitor_tui_shows_the_state_change_and_sends_a_confirmed_reset(faulted_run):
    """The textual app, headless: frames of a run that faults are put on a virtual bus in
    two halves; the state widget follows. Then r, y: one valid reset request on the bus."""
    from eha_hil.monitor.tui import ConfirmReset, MonitorApp

    d, result = faulted_run
    t_fault = result.gateway.fault_events[0].t
    frames = list(can.LogReader(str(d / "r.blf")))
    t0 = frames[0].timestamp
    before = [f for f in frames if f.timestamp - t0 < t_fault - 0.1]
    after = [f for f in frames if f.timestamp - t0 >= t_fault - 0.1]
    channel = virtual_channel()
    feeder = can.Bus(interface="virtual", channel=channel)
    mon_bus = can.Bus(interface="virtual", channel=channel)
    listener = can.Bus(interface="virtual", channel=channel)
    view = BusView(PROTO)
    model = MonitorModel(view, stale_s=60.0)    # a loaded test machine may pause for long

    def poll():
        while (msg := mon_bus.recv(0.0)) is not None:
            msg.timestamp = time.monotonic()       # live arrival, as on a bus
            model.feed(view.classify(msg))

    def send_reset():
        mon_bus.send(Protocol(load_schema()).reset_req.frame({"Request": 1}))

    app = MonitorApp(model, poll, send_reset, "virtual test")

    async def scenario():
        async with app.run_test() as pilot:
            seen = []
            # without the shutdown's heartbeat (STOPPED), the last gateway status of the log
            stop = max(i for i, f in enumerate(after)
                       if f.arbitration_id == PROTO.gw_status.frame_id)
            for part in (before, after[:stop]):
                for f in part:
                    feeder.send(f)
                await pilot.pause(0.2)
                app.refresh_view()
                seen.append(str(app.banner.content))
            await pilot.press("r")
            await until(lambda: isinstance(app.screen, ConfirmReset))
            await pilot.press("y")
            await until(lambda: app.resets_sent > 0)
            return seen

    async def until(condition, timeout=10.0):
        t0 = time.monotonic()
        while not condition() and time.monotonic() - t0 < timeout:
            await asyncio.sleep(0.05)

    try:
        seen = asyncio.run(scenario())
        got = listener.recv(1.0)
        while got is not None and got.arbitration_id != PROTO.reset_req.frame_id:
            got = listener.recv(0.2)
    finally:
        for b in (feeder, mon_bus, listener):
            b.shutdown()
    assert seen == ["RUNNING", "FAULT E2E_CRC"]
    assert app.resets_sent == 1
    assert got is not None and PROTO.reset_req.decode(got.data)["Request"] == 1


def _replay_when_listening(channel, frames, listeners=2):
    """Put ``frames`` on a virtual channel once the command under test has opened it."""
    from can.interfaces import virtual

    def feed():
        t0 = time.monotonic()
        while len(virtual.channels.get(channel, ())) < listeners and time.monotonic() - t0 < 20:
            time.sleep(0.01)
        for f in frames:
            feeder.send(f)

    feeder = can.Bus(interface="virtual", channel=channel)
    thread = threading.Thread(target=feed, daemon=True)
    thread.start()
    return feeder, thread


def _backlog_unbounded(monkeypatch):
    """The logger's wait for the frames stamped before its end, long enough for any host:
    the replay is fed at once, and a loaded host reads it slower than it came."""
    import importlib
    monkeypatch.setattr(importlib.import_module("eha_hil.cli.log"), "BACKLOG_S", 60.0)


def test_log_on_a_virtual_bus_decodes_every_frame_with_its_verdict(faulted_run, tmp_path,
                                                                   capsys, monkeypatch):
    d, _ = faulted_run
    _backlog_unbounded(monkeypatch)
    frames = list(can.LogReader(str(d / "r.blf")))
    channel = virtual_channel()
    feeder, thread = _replay_when_listening(channel, frames)
    try:
        assert main(["log", "--interface", "virtual", "--channel", channel, "--duration", "2.5",
                     "-o", str(tmp_path / "x.log"), "--decoded", str(tmp_path / "x.csv"),
                     "--json", "--quiet"]) == 0
    finally:
        thread.join(5)
        feeder.shutdown()
    out = capsys.readouterr()
    assert "this command sends nothing" in out.err
    counts = json.loads(out.out)
    assert sum(counts["frames"].values()) == len(frames)
    # the injected burst, and the good frame after it: its alive counter is 9 past the last
    # accepted one (E2E profile 2 calls that a jump; the frame after it continues and passes)
    assert counts["rejected"] == {"e2e_crc": 8, "e2e_jump": 1}
    with open(tmp_path / "x.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(frames) == len(list(can.LogReader(str(tmp_path / "x.log"))))
    bad = [r for r in rows if r["verdict"] != "accepted"]
    assert len(bad) == 9 and {r["message"] for r in bad} == {"EHA_ENCODER"}
    enc = [r for r in rows if r["message"] == "EHA_ENCODER" and r["verdict"] == "accepted"]
    pos = np.array([float(r["EHA_ENCODER.Position[m]"]) for r in enc])
    assert 0.009 < pos.max() < 0.011                  # the +10 mm step, in metres
    status = [r for r in rows if r["message"] == "EHA_GW_STATUS"]
    assert {r["EHA_GW_STATUS.GwState"] for r in status} >= {"RUNNING", "FAULT", "STOPPED"}


def test_log_takes_the_frames_that_came_before_its_end(faulted_run, tmp_path, capsys,
                                                       monkeypatch):
    """A logger behind a burst when its duration ends (each frame takes at least 1 ms here, as
    on a loaded host) still logs every frame that came before the end: 800 frames at once, of
    which at most 500 could be read within the 0.5 s."""
    d, _ = faulted_run
    frames = list(can.LogReader(str(d / "r.blf")))[:800]
    classify = BusView.classify

    def slow(self, msg):
        time.sleep(1e-3)
        return classify(self, msg)

    monkeypatch.setattr(BusView, "classify", slow)
    _backlog_unbounded(monkeypatch)
    channel = virtual_channel()
    feeder, thread = _replay_when_listening(channel, frames)
    try:
        assert main(["log", "--interface", "virtual", "--channel", channel, "--duration", "0.5",
                     "--decoded", str(tmp_path / "x.csv"), "--json", "--quiet"]) == 0
    finally:
        thread.join(5)
        feeder.shutdown()
    counts = json.loads(capsys.readouterr().out)
    assert sum(counts["frames"].values()) == len(frames), counts
    with open(tmp_path / "x.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == len(frames)


def test_monitor_plain_on_a_virtual_bus(faulted_run, capsys):
    d, _ = faulted_run
    frames = list(can.LogReader(str(d / "r.blf")))
    frames = [f for f in frames if f.timestamp - frames[0].timestamp < 0.75]    # while running
    channel = virtual_channel()
    feeder, thread = _replay_when_listening(channel, frames)
    try:
        assert main(["monitor", "--plain", "--interface", "virtual", "--channel", channel,
                     "--duration", "3", "--interval", "0.5"]) == 0
    finally:
        thread.join(5)
        feeder.shutdown()
    lines = capsys.readouterr().out.splitlines()
    assert "sends nothing" in lines[0]
    states = [re.search(r"gateway (\w+)", line).group(1) for line in lines[1:]]
    # a line at once on each change of state (ARMING lasts 30 ms of the replay: a periodic
    # line would miss it); the replay is over in a moment, and half a second without a status
    # frame the gateway is reported silent. Lines before the replay came say NO_STATUS.
    changes = [k for k, _ in itertools.groupby(x for x in states if x != "NO_STATUS")]
    assert changes[:2] == ["ARMING", "RUNNING"] and changes[-1] == "SILENT", lines
    running = lines[1 + states.index("RUNNING")]
    assert "gateway RUNNING fault NONE controller eso" in running
    assert "drive ENABLED" in running and "rejected here: none" in running


def _wait_line(stream, pattern, timeout):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        line = stream.readline()
        if re.search(pattern, line):
            return line, time.monotonic()
    raise AssertionError(f"{pattern!r} never came")


@pytest.mark.slow                 # five processes, about 25 s on two cores
def test_logger_and_monitor_across_processes(remote_server, tmp_path):
    """hub + sim + run in their own processes; log and monitor --plain watch from outside.
    The log catches every frame the gateway sent (its own counter)."""
    cfg = tmp_path / "gw.toml"
    cfg.write_text("[safety]\nencoder_timeout_periods = 20\n")
    bus = ["--interface", "remote", "--channel", remote_server]
    procs = []
    try:
        drive = subprocess.Popen(CLI + ["sim", *bus, "--duration", "14"],
                                 stdout=subprocess.PIPE, text=True)
        log = subprocess.Popen(CLI + ["log", *bus, "--duration", "12", "-o",
                                      str(tmp_path / "x.asc"), "-o", str(tmp_path / "x.log"),
                                      "--decoded", str(tmp_path / "x.csv"), "--json"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        monitor = subprocess.Popen(CLI + ["monitor", "--plain", *bus, "--duration", "12",
                                          "--interval", "0.25"],
                                   stdout=subprocess.PIPE, text=True)
        stopped = subprocess.Popen(CLI + ["log", *bus, "-o", str(tmp_path / "int.blf"),
                                          "--decoded", str(tmp_path / "int.csv"), "--json",
                                          "--quiet"],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        procs = [drive, log, monitor, stopped]
        _wait_line(stopped.stderr, "sends nothing", 20)
        _wait_line(log.stderr, "sends nothing", 20)
        _wait_line(monitor.stdout, "sends nothing", 20)
        gw = subprocess.Popen(CLI + ["run", "--config", str(cfg), *bus, "--duration", "3",
                                     "--json"], stdout=subprocess.PIPE, text=True)
        procs.append(gw)
        _, t_running = _wait_line(monitor.stdout, "gateway RUNNING", 20)
        gw_out, _ = gw.communicate(timeout=30)
        stopped.send_signal(signal.SIGINT)              # a logger stopped by hand
        stopped_out, _ = stopped.communicate(timeout=30)
        log_out, _ = log.communicate(timeout=30)
        monitor.communicate(timeout=30)
        drive.communicate(timeout=30)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert gw.returncode == 0 and log.returncode == 0 and monitor.returncode == 0
    summary, counts = json.loads(gw_out), json.loads(log_out)
    assert summary["final_state"] == "STOPPED"
    sent = counts["frames"]["EHA_SPEED_CMD"] + counts["frames"]["EHA_GW_STATUS"]
    assert sent == summary["frames"]["sent"] > 2000
    frames = list(can.LogReader(str(tmp_path / "x.asc")))
    assert len(frames) == sum(counts["frames"].values())
    decoded = subprocess.run(["cantools", "decode", "-s", str(load_schema().path)],
                             stdin=open(tmp_path / "x.log"), capture_output=True, text=True)
    assert decoded.stdout.count("EHA_ENCODER(") == counts["frames"]["EHA_ENCODER"]
    with open(tmp_path / "x.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(frames)
    enc = [r for r in rows if r["message"] == "EHA_ENCODER"]
    assert {r["verdict"] for r in rows} == {"accepted"}
    assert all(abs(float(r["EHA_ENCODER.Position[m]"])) < 0.1 for r in enc)
    # SIGINT: both files complete, every frame of the count in each
    assert stopped.returncode == 0
    n = sum(json.loads(stopped_out)["frames"].values())
    assert len(list(can.LogReader(str(tmp_path / "int.blf")))) == n > 2000
    with open(tmp_path / "int.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == n
