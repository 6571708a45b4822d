"""The public Python API (eha_hil/api/, docs/api.md): each run is its command's, to the JSON;
a configuration dict is refused as the file is; the Rig stops the motor however it is left."""

import dataclasses
import doctest
import importlib
import json
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from eha_hil import (
    ConfigError,
    LockstepResult,
    Protocol,
    Rig,
    load_config,
    load_schema,
    lockstep,
    scorecard,
    simulate,
    simulated_drive,
)
from eha_hil.cli import main
from eha_hil.safety.states import GatewayState
from eha_hil.settings import load_settings

ROOT = Path(__file__).resolve().parents[1]
# A wide sample timeout: the real-time tests share a loaded 2-core host with the drive's
# thread (the default, 3 periods, is for a drive PC; its own tests are in test_safety.py).
REAL_TIME = {"safety": {"encoder_timeout_periods": 25}}


def cli_json(capsys, *argv: str) -> dict:
    capsys.readouterr()
    assert main([*argv, "--json"]) in (0, 1)
    return json.loads(capsys.readouterr().out)


def measured(payload: dict) -> dict:
    """Without what the host's speed decides (wall time, the compute time of a cycle)."""
    out = {k: v for k, v in payload.items() if k != "wall_time_s"}
    if "timing" in out:
        out["timing"] = {k: v for k, v in out["timing"].items() if not k.startswith("compute")}
    return out


def write_toml(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# -- the runs are the commands' ----------------------------------------------------------------
def test_lockstep_with_a_dict_is_demo_lockstep_with_the_file(tmp_path, capsys):
    doc = {"gateway": {"scenario": "step"}, "safety": {"encoder_timeout_periods": 5}}
    toml = write_toml(tmp_path / "gw.toml",
                      '[gateway]\nscenario = "step"\n[safety]\nencoder_timeout_periods = 5\n')
    r = lockstep(doc, duration=1.5, inject=["silence@1.2"], transport_delay=3e-4)
    cli = cli_json(capsys, "demo", "--lockstep", "--config", str(toml), "--duration", "1.5",
                   "--inject", "silence@1.2", "--transport-delay", "0.0003")
    assert measured(r.to_json()) == measured(cli)
    assert isinstance(r, LockstepResult) and r.scenario == "step"
    assert [f.code for f in r.fault_events] == ["ENCODER_TIMEOUT"]
    assert r.fault_events[0].t == pytest.approx(1.2 + 5e-3, abs=2e-3)   # five periods later
    assert r.max_abs_command_after_fault_rad_s == 0.0
    assert r.injections[0].detected_code == "ENCODER_TIMEOUT"
    assert r.cycles == r.time.size == r.command.size == 1500
    after = r.time > r.fault_events[0].t
    assert not r.enable[after].any() and np.all(r.command[after] == 0.0)


def test_simulate_takes_the_loop_from_the_config_as_the_options_give_it(capsys):
    r = simulate({"gateway": {"controller": "pid"}, "timing": {"rate_hz": 2000.0}},
                 duration=1.5, delay=2e-4)
    cli = cli_json(capsys, "simulate", "--controller", "pid", "--rate", "2000", "--duration",
                   "1.5", "--delay", "0.0002")
    assert measured(r.to_json()) == measured(cli)
    assert (r.controller, r.rate_hz, r.time.size) == ("pid", 2000.0, 3000)
    # the default configuration is the command's defaults
    assert measured(simulate({}, duration=1.5).to_json()) == measured(
        simulate(duration=1.5).to_json()) == measured(cli_json(capsys, "simulate",
                                                               "--duration", "1.5"))


def stub_rows(case, rig, corner, quick):
    """A case's row without running it: figures that show the rig the scorecard was given."""
    from eha_hil.scoring.limits import METRICS, ROW_KEYS

    row = {"controller": rig.controller, "corner": corner.name}
    row.update({k: ("out" if k == "direction" else 0.001) for k in ROW_KEYS[case]})
    row.update({m: 0.0 for m in METRICS[case]})
    row.update(bandwidth_hz=100.0, rms_error_m=rig.delay_s, ms_db=rig.rate_hz / 1000.0)
    return [row]


def test_scorecard_with_a_dict_is_the_command_with_the_file(tmp_path, capsys, monkeypatch):
    """The plumbing (configuration, limits, verdict, JSON) with the cases stubbed: the cases
    themselves are test_scorecard.py's."""
    card = importlib.import_module("eha_hil.scoring.card")
    monkeypatch.setattr(card, "run_case", stub_rows)
    doc = {"timing": {"rate_hz": 2000.0, "transport_delay_s": 3e-4}}
    toml = write_toml(tmp_path / "gw.toml", "[timing]\nrate_hz = 2000.0\n"
                                           "transport_delay_s = 0.0003\n")
    limits = write_toml(tmp_path / "limits.toml", "[sine]\nrms_error_m = 2e-4\n")
    r = scorecard(doc, quick=True, jobs=1, limits={"sine": {"rms_error_m": 2e-4}},
                  corners=["nominal", "delay_0.5ms"])
    cli = cli_json(capsys, "scorecard", "--config", str(toml), "--quick", "--jobs", "1",
                   "--limits", str(limits), "--corners", "nominal,delay_0.5ms")
    assert measured(r.to_json()) == measured(cli)
    assert (r.rate_hz, r.delay_s, r.passed) == (2000.0, 3e-4, False)
    assert r.corners == ("nominal", "delay_0.5ms")
    assert {(f.case, f.metric, f.row["corner"]) for f in r.failures} == {
        ("sine", "rms_error_m", "nominal"), ("sine", "rms_error_m", "delay_0.5ms")}
    assert r.worst()["margins"]["ms_db"]["value"] == 2.0
    assert scorecard(doc, jobs=1, limits={"sine": {"rms_error_m": 1e-3}},
                     corners=["nominal"]).passed


# -- refusals --------------------------------------------------------------------------------
@pytest.mark.parametrize("doc, text", [
    ({"timing": {"rate_hz": -5.0}}, "[timing]\nrate_hz = -5.0\n"),
    ({"gateway": {"controller": "xyz"}}, '[gateway]\ncontroller = "xyz"\n'),
    ({"safety": {"encoder_timeout": 3}}, "[safety]\nencoder_timeout = 3\n"),
    ({"timng": {}}, "[timng]\n"),
    ({"limits": {"w_max": "fast"}}, '[limits]\nw_max = "fast"\n'),
])
def test_a_bad_dict_is_refused_as_the_file_is(tmp_path, doc, text):
    with pytest.raises(ConfigError) as from_file:
        load_settings(write_toml(tmp_path / "gw.toml", text))
    for run in (load_config, lambda c: lockstep(c, duration=0.1),
                lambda c: simulate(c, duration=0.1)):
        with pytest.raises(ConfigError) as from_dict:
            run(doc)
        assert (from_dict.value.field, from_dict.value.reason) == (
            from_file.value.field, from_file.value.reason)


@pytest.mark.parametrize("call, field", [
    (lambda: lockstep(rate=0), "rate"),
    (lambda: lockstep(duration=float("nan")), "duration"),
    (lambda: lockstep(inject=["xyz@1"]), "inject"),
    (lambda: lockstep(scenario="nope"), "scenario"),
    (lambda: simulate(check=False, plant="nope"), "plant"),
    (lambda: scorecard(controller=["eso", "lqr"]), "controller"),
    (lambda: Rig(duration=-1), "duration"),
])
def test_a_bad_keyword_is_refused_naming_it_as_the_option_is(call, field):
    with pytest.raises(ConfigError) as err:
        call()
    assert err.value.field == field


def test_results_are_frozen_and_their_arrays_read_only():
    r = simulate(duration=1.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.rms_error_m = 0.0
    with pytest.raises(ValueError):
        r.position[0] = 1.0
    payload = r.to_json()
    payload["controller"] = "changed"
    assert r.to_json()["controller"] == "eso"


# -- the package -----------------------------------------------------------------------------
def test_import_eha_hil_imports_none_of_the_api_and_scorecard_is_the_function():
    code = ("import sys, eha_hil; heavy = sorted(m for m in sys.modules if m.split('.')[0] in "
            "('numpy', 'can', 'scipy') or m.startswith('eha_hil.') and m != 'eha_hil._blas'); "
            "print(heavy); import eha_hil.scoring.card; from eha_hil import scorecard; "
            "print(callable(scorecard) and scorecard.__module__)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert out == ["[]", "eha_hil.api.runs"]


def test_the_api_documentation_runs():
    """docs/api.md's examples and the functions' own, as doctests."""
    from eha_hil.api import runs

    flags = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE
    failures, tried = doctest.testfile(str(ROOT / "docs" / "api.md"), module_relative=False,
                                       optionflags=flags)
    assert tried > 10 and failures == 0
    failures, tried = doctest.testmod(runs, optionflags=flags)
    assert tried > 2 and failures == 0


# -- the rig ---------------------------------------------------------------------------------
def speed_commands(listener: can.BusABC) -> list[dict]:
    protocol = Protocol(load_schema())
    return [protocol.speed_cmd.decode(m.data) for m in iter(lambda: listener.recv(0.0), None)
            if m.arbitration_id == protocol.speed_cmd.frame_id]


def test_the_rig_tracks_resets_and_stops_the_motor_with_its_last_frame():
    encoder_id = Protocol(load_schema()).encoder.frame_id
    with simulated_drive(REAL_TIME, watchdog_s=0.5) as bus:
        listener = can.Bus(interface="virtual", channel=bus.channel_id)
        try:
            with Rig(REAL_TIME, bus=bus) as rig:
                assert rig.state == "START" and rig.result is None
                rig.start()
                assert rig.wait(60.0, until="RUNNING")
                assert rig.wait(1.0)
                assert rig.position is not None
                # encoder frames failing their CRC, five within 0.1 s: E2E_CRC (or a stall of
                # this host latched a fault first); the reset clears it and the gateway re-arms
                for _ in range(10):
                    listener.send(can.Message(arbitration_id=encoder_id, data=bytes(8),
                                              is_extended_id=False))
                assert rig.wait(30.0, until="FAULT") and rig.faults
                rig.reset()
                assert rig.wait(30.0, until="RUNNING")
            commands = speed_commands(listener)
        finally:
            listener.shutdown()
    r = rig.result
    assert rig.state == r.final_state == "STOPPED" and r.mode == "realtime"
    assert r.to_json()["frames"]["sent"] > 0 and r.cycles == r.time.size > 500
    # tracking while it ran, whatever a stall of this host latched afterwards
    rows = r.rows
    running = (rows["state"] == GatewayState.RUNNING) & ~np.isnan(rows["y"])
    assert np.count_nonzero(running) > 300
    error = rows["y"][running] - rows["ref_sample"][running]
    # The sine is 15 mm: a loop that does not follow it is centimetres off. 4-8 um RMS on a
    # quiet host; a loaded one that does not run this process for 20 ms (the sine moves at up
    # to 24 mm/s) costs half a millimetre at those samples.
    assert np.median(np.abs(error)) < 0.1e-3
    assert np.sqrt(np.mean(error ** 2)) < 1.5e-3
    last = commands[-1]
    assert (last["Enable"], last["MotorSpeedCmd"]) == (0, 0.0)
    assert any(c["Enable"] for c in commands)


def test_an_exception_in_the_with_block_still_stops_the_motor_and_closes_the_bus():
    from can.interfaces.virtual import channels

    with simulated_drive(REAL_TIME, watchdog_s=0.5) as bus:
        channel = bus.channel_id
        listener = can.Bus(interface="virtual", channel=channel)
        handles = len(channels[channel])
        try:
            with pytest.raises(RuntimeError, match="the test's own code failed"):
                with Rig(REAL_TIME, interface="virtual", channel=channel) as rig:
                    rig.start()
                    assert rig.wait(60.0, until=lambda rig: rig.state in ("ARMING", "RUNNING"))
                    raise RuntimeError("the test's own code failed")
            commands = speed_commands(listener)
            assert len(channels[channel]) == handles        # the rig's own handle closed
        finally:
            listener.shutdown()
    assert rig.state == "STOPPED" and rig.result is not None
    assert any(c["Enable"] for c in commands)
    last = commands[-1]
    assert (last["Enable"], last["MotorSpeedCmd"]) == (0, 0.0)
