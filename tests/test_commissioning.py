"""Commissioning: step-test, sweep, identify. Lock-step runs checked against numbers; the
analyses against signals of known content; refusals and a stop with partial results."""

import csv
import json
import math
import os
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest
from conftest import wait_for_a_steady_drive

from eha_hil.cli import main
from eha_hil.commissioning import frequency as fr
from eha_hil.commissioning import identification as ident
from eha_hil.commissioning.excitation import (
    Glide,
    Multisine,
    Windowed,
    parse_steps,
    step_reference,
    sweep_plan,
)
from eha_hil.commissioning.session import Progress, Target, run
from eha_hil.config import ConfigError
from eha_hil.control.factory import make_controller
from eha_hil.control.gains import preset_for
from eha_hil.control.limits import CommandLimits
from eha_hil.control.stability import closed_loop_matrix, hydraulic_plant
from eha_hil.gateway.config import GatewayConfig
from eha_hil.safety.states import DriveState, GatewayState
from eha_hil.schemas import validate
from sim_target.node import DriveConfig
from sim_target.plant import EHAPlant, PlantConfig


def cli_json(capsys, *argv):
    """The command's JSON, checked against its schema (tests/test_schemas.py)."""
    quiet = ["--quiet"] if argv[0] in ("step-test", "sweep", "identify") else []
    code = main(list(argv) + ["--json"] + quiet)
    out = capsys.readouterr().out
    assert code == 0, out
    payload = json.loads(out)
    validate(argv[0], payload)
    return payload


# -- excitations and refusals --------------------------------------------------------------------
def test_steps_parse_and_bad_lists_are_refused():
    assert parse_steps("1:+10,4:-10,7:0") == [(1.0, 0.01), (4.0, -0.01), (7.0, 0.0)]
    for bad in ("1:+10,1:0", "1+10", "x:3", "0:5"):
        with pytest.raises(ConfigError) as err:
            parse_steps(bad)
        assert err.value.field == "--steps"


@pytest.mark.parametrize("argv", [
    ["step-test", "--steps", "1:+92"],                               # beyond 95 mm less 5 mm
    ["step-test", "--steps", "0.2:+5"],                              # inside the arming blend
    ["sweep", "--amplitude-mm", "20", "--center-mm", "75"],
    ["identify", "--center-mm", "70"],                               # its glides reach 97 mm
    ["identify", "--noise", "1e-6", "--interface", "virtual"],      # drive option, no --demo
    ["sweep"],                                                       # no drive named at all
])
def test_excitations_beyond_the_soft_limits_are_refused_before_anything_moves(argv, capsys):
    demo = [] if "--interface" in argv or argv == ["sweep"] else [
        "--demo", "--lockstep"]
    assert main(argv + demo) == 2
    err = capsys.readouterr().err
    assert "configuration refused" in err and "Traceback" not in err


def test_the_soft_limit_check_counts_the_brake_zone():
    cfg = GatewayConfig()
    step_reference(cfg, [(1.0, 0.090)])                 # 90 mm: at the edge, allowed
    with pytest.raises(ConfigError, match="brake zone"):
        step_reference(cfg, [(1.0, 0.0901)])
    plan = sweep_plan(cfg, 1.0, 10.0, 3, 0.010, centre=0.080)
    assert plan.amplitudes[0] == 0.010
    with pytest.raises(ConfigError):
        sweep_plan(cfg, 1.0, 10.0, 3, 0.0101, centre=0.080)


def test_glide_and_window_are_smooth_and_travel_as_stated():
    g = Glide(-0.01, 0.05, 0.3, 0.4)
    t = np.arange(0.0, g.duration + 1e-9, 1e-4)
    x = np.array([g.sample(tt).x for tt in t])
    v = np.array([g.sample(tt).dx for tt in t])
    assert x[0] == pytest.approx(-0.01) and x[-1] == pytest.approx(-0.01 + g.travel, abs=1e-12)
    assert np.allclose(np.gradient(x, t), v, atol=2e-4)          # dx is the derivative of x
    assert v[0] == 0 and abs(v[-1]) < 1e-12 and v.max() == pytest.approx(0.05)
    ms = Windowed(Multisine(0.0, ((2 * math.pi * 4, 1e-4, 0.3),), 0.25), 0.1, 1.0)
    assert ms.sample(0.0).x == 0.0 and ms.sample(1.0).x == 0.0
    dx = [ms.sample(tt).dx for tt in (0.05, 0.5, 0.95)]
    num = [(ms.sample(tt + 1e-6).x - ms.sample(tt - 1e-6).x) / 2e-6 for tt in (0.05, 0.5, 0.95)]
    assert np.allclose(dx, num, rtol=1e-4, atol=1e-9)


# -- analysis on signals of known content --------------------------------------------------------
def test_fundamental_by_correlation_gives_amplitude_phase_and_coherence():
    t = np.arange(0, 2.0, 1e-3)
    w = 2 * math.pi * 3.0
    x = 0.002 * np.sin(w * t + 0.4) + 1e-4 * t + 0.5
    amp, coherence = fr.fundamental(t, x, w)
    assert abs(amp) == pytest.approx(0.002, rel=1e-9)
    assert math.atan2(amp.imag, amp.real) == pytest.approx(0.4, abs=1e-9)
    assert coherence == pytest.approx(1.0, abs=1e-9)
    # a third harmonic of a third the amplitude: 1/(1 + 1/9) of the power at the fundamental
    amp, coherence = fr.fundamental(t, x + 0.002 / 3 * np.sin(3 * w * t), w)
    assert coherence == pytest.approx(0.9, rel=1e-3)   # the drift term takes a little


def test_bandwidth_interpolates_the_minus_3_db_crossing_in_log_frequency():
    assert fr.bandwidth([1.0, 10.0], [0.0, -6.0]) == pytest.approx(10 ** 0.5)
    assert fr.bandwidth([1.0, 2.0], [0.5, -1.0]) is None


def test_reference_path_closes_the_same_loop_as_the_stability_check():
    """The model's loop matrix is closed_loop_matrix itself; at low frequency the ESO loop
    follows its reference (0 dB), and the reference model steps like the controller does."""
    preset = preset_for("auto", 1000.0)
    c = make_controller("eso", preset, 1000.0, PlantConfig().g0, CommandLimits(), 2e-4)
    plant = hydraulic_plant(*EHAPlant(PlantConfig()).linearise(0.0))
    model = fr.reference_model(c, 0.0, 0.0)
    g = fr.closed_loop_response(plant, model, 1e-3, 2e-4, 0.0, [0.01, 0.5])
    assert abs(g[0]) == pytest.approx(1.0, abs=1e-4)
    assert abs(math.degrees(np.angle(g[0]))) < 0.05
    linear = c.linear_models(0.0)[0]                 # the kd point of zero disturbance
    assert np.allclose(model.a, linear.a) and np.allclose(model.c, linear.c)
    assert np.allclose(closed_loop_matrix(plant, linear, 1e-3, 2e-4),
                       closed_loop_matrix(plant, fr.DiscreteLinearModel(
                           model.a, model.b, model.c, model.d, "x"), 1e-3, 2e-4))


def test_dynamics_fit_recovers_the_model_it_is_given():
    truth = np.array([math.log(13.0), math.log(2 * math.pi * 17.0), math.log(0.1), 1.1e-3])
    f = np.arange(4.0, 41.0, 2.0)
    rng = np.random.default_rng(3)
    p = ident.model_response(truth, f, 1e-3) * (1 + 0.01 * rng.standard_normal(f.size))
    fit = ident.fit_dynamics(ident.PlantFRF(f, p, np.full(f.size, 0.01)), 1e-3)
    assert fit.g0.value == pytest.approx(13.0, rel=0.01)
    assert fit.hydraulic_hz.value == pytest.approx(17.0, rel=0.01)
    assert fit.zeta.value == pytest.approx(0.1, rel=0.05)
    assert fit.delay_s.value == pytest.approx(1.1e-3, abs=5e-5)
    assert 0 < fit.g0.std < 0.1 and fit.rms_db < 0.2


def test_force_map_regression():
    rng = np.random.default_rng(0)
    v = np.repeat([0.025, -0.025, 0.05, -0.05, 0.1, -0.1], 12)
    x = rng.uniform(-0.02, 0.02, v.size)
    force = 200 + 4000 * x + 30 * np.sign(v) + 150 * v + rng.normal(0, 1.0, v.size)
    fit = ident.fit_friction(force, x, v)
    assert fit.coulomb_n.value == pytest.approx(30, abs=3 * fit.coulomb_n.std + 0.5)
    assert fit.viscous_n_s_m.value == pytest.approx(150, abs=3 * fit.viscous_n_s_m.std + 1)
    assert fit.rms_n == pytest.approx(1.0, rel=0.3)


@pytest.mark.parametrize("g0, wh_hz", [(24.69, 22.3), (12.3, 17.3), (15.0, 17.5)])
def test_effective_plant_carries_the_identified_g0_and_hydraulic_frequency(g0, wh_hz):
    p = ident.effective_plant(PlantConfig(), g0, 2 * math.pi * wh_hz)
    assert p.g0 == pytest.approx(g0, rel=1e-9)
    assert p.hydraulic_natural_frequency() / (2 * math.pi) == pytest.approx(wh_hz, rel=0.01)


# -- lock-step runs ------------------------------------------------------------------------------
def test_step_test_follows_a_custom_list_with_the_metrics_of_plant_spec(capsys, tmp_path):
    out = cli_json(capsys, "step-test", "--demo", "--lockstep", "--steps", "0.6:+5,1.4:-3",
                   "--hold", "0.8", "--plant", "paper", "--csv", str(tmp_path / "s.csv"))
    (r,) = out["runs"]
    assert r["controller"] == "eso" and r["gains"] == "1khz" and r["complete"]
    assert r["fault_events"] == []
    a, b = r["steps"]
    assert (a["t_start"], a["target_m"], b["t_start"], b["target_m"]) == (0.6, 0.005, 1.4, -0.003)
    for st in (a, b):
        assert 0.01 < st["rise_time_s"] < 0.08
        assert st["settling_time_s"] is not None and st["settling_time_s"] < 0.3
        assert st["overshoot_pct"] < 15 and st["steady_state_error_m"] < 20e-6
        assert 50 < st["peak_command_rad_s"] <= 300
    assert len((tmp_path / "s.csv").read_text().splitlines()) == 3


def test_step_test_records_every_cycle_of_each_controller(capsys, tmp_path):
    rec = tmp_path / "r.csv"
    out = cli_json(capsys, "step-test", "--demo", "--lockstep", "--steps", "0.6:+2",
                   "--hold", "0.4", "--plant", "paper", "--controller", "eso,pid",
                   "--record", str(rec))
    for run_summary in out["runs"]:
        path = tmp_path / f"r-{run_summary['controller']}.csv"
        with open(path, newline="") as f:          # the header is the first line
            rows = list(csv.DictReader(f))
        sidecar = json.loads((tmp_path / f"{path.name}.json").read_text())
        assert len(rows) == sidecar["summary"]["cycles"] > 900
        assert {"t", "ref", "y", "command", "state"} <= set(rows[0])
        assert sidecar["units"]["y"] == "m" and sidecar["units"]["command"] == "rad/s"
    assert not rec.exists()          # two runs: one file each, none under the bare name


def test_sweep_measures_the_model_up_to_the_bandwidth(capsys):
    out = cli_json(capsys, "sweep", "--demo", "--lockstep", "--plant", "paper", "--from", "2",
                   "--to", "12", "--points", "3")
    assert out["complete"] and out["fault_events"] == []
    pts, model = out["points"], out["model"]
    assert [p["f_hz"] for p in pts] == pytest.approx([2.0, 24 ** 0.5, 12.0])
    assert abs(pts[0]["gain_db"]) < 1.0
    for p, m in zip(pts, model):
        if out["bandwidth_hz"] is None or p["f_hz"] <= out["bandwidth_hz"]:
            assert abs(p["gain_db"] - m["gain_db"]) < 2.0
            assert abs(p["phase_deg"] - m["phase_deg"]) < 15.0
        assert p["coherence"] > 0.95
    # the default's flow feedforward keeps the reference path flat past the swept 12 Hz (about
    # 27 Hz on this plant; 6-12 Hz without it): every point is compared
    assert out["bandwidth_hz"] is None
    assert 0.5 < out["peak_db"] < 2.0
    # the plant estimate, command to position, beside the nominal model's
    for q in out["plant"]:
        assert abs(q["gain_db"] - q["model_gain_db"]) < 3.0


def test_sweep_model_is_the_realistic_loop_at_one_millimetre(capsys):
    """The model of the realistic plant as it moves (chamber B held, the drive's lag): within
    1.5 dB and 15 deg of the measurement up to the measured bandwidth, through the hydraulic
    mode where eq. 1 alone is 2-4 dB below it."""
    out = cli_json(capsys, "sweep", "--demo", "--lockstep", "--amplitude-mm", "1", "--from",
                   "1", "--to", "40", "--points", "10")
    assert out["complete"] and out["fault_events"] == []
    bw = out["bandwidth_hz"]
    assert bw is not None and bw > 15.0
    compared = [(p, m) for p, m in zip(out["points"], out["model"]) if p["f_hz"] <= bw]
    assert len(compared) >= 8 and compared[-1][0]["gain_db"] > 2.0    # the resonance is in
    for p, m in compared:
        assert abs(p["gain_db"] - m["gain_db"]) < 1.5, p["f_hz"]
        assert abs(p["phase_deg"] - m["phase_deg"]) < 15.0, p["f_hz"]


def test_a_stop_keeps_partial_results_and_stops_the_motor():
    cfg = GatewayConfig()
    stop = threading.Event()

    class StopAt(Progress):
        def show(self, cycle, extra="", force=False):
            if cycle >= 1400:
                stop.set()

    ex = run(Target("lockstep", PlantConfig.preset("paper"), DriveConfig()), cfg,
             step_reference(cfg, [(0.6, 0.005), (1.2, 0.0), (2.5, 0.004)]), stop,
             StopAt("t", 1, enabled=False))
    assert not ex.complete and ex.stopped
    rows = ex.result.rows
    assert rows["t"][-1] < 1.5
    assert ex.gateway.state == GatewayState.STOPPED
    assert ex.result.drive.drive_state == DriveState.READY     # disabled by the shutdown
    from eha_hil.cli.step_test import summary

    steps = summary(ex, step_reference(cfg, [(0.6, 0.005), (1.2, 0.0), (2.5, 0.004)]))["steps"]
    assert [s["t_start"] for s in steps] == [0.6]                # the second ran only 0.2 s


def test_sigint_during_a_sweep_gives_partial_json(capsys, monkeypatch):
    """SIGINT (the real signal, through the CLI's handler) once 40 % of the sweep has run."""
    from eha_hil.commissioning.session import Progress

    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    show, sent = Progress.show, []

    def interrupt_part_way(self, cycle, extra="", force=False):
        if not sent and cycle >= 0.4 * self.cycles:
            sent.append(cycle)
            os.kill(os.getpid(), signal.SIGINT)
        show(self, cycle, extra, force)

    monkeypatch.setattr(Progress, "show", interrupt_part_way)
    try:
        code = main(["sweep", "--demo", "--lockstep", "--plant", "paper", "--from", "0.5",
                     "--to", "5", "--points", "3", "--json", "--quiet"])
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
    assert sent
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and out["complete"] is False
    validate("sweep", out)                     # partial results keep the schema
    assert len(out["points"]) < 3


# -- identify: long runs -------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("beta_scale", [0.6, 1.0, 1.4])
def test_identify_on_the_paper_plant_and_the_fragment_runs(beta_scale, tmp_path, capsys):
    plant = tmp_path / "plant.toml"
    plant.write_text(f"[plant]\nbeta = {1.8e9 * beta_scale}\n")
    frag = tmp_path / "id.toml"
    out = cli_json(capsys, "identify", "--demo", "--lockstep", "--plant", "paper",
                   "--plant-config", str(plant), "--out", str(frag))
    truth = PlantConfig.preset("paper", beta=1.8e9 * beta_scale)
    assert out["complete"] and out["g0"]["value"] == pytest.approx(truth.g0, rel=0.1)
    assert out["hydraulic_hz"]["value"] == pytest.approx(
        truth.hydraulic_natural_frequency() / (2 * math.pi), rel=0.1)
    assert out["coulomb_n"]["value"] == pytest.approx(truth.a0, rel=0.2)
    assert out["configuration"]["stable"]
    run_out = cli_json(capsys, "demo", "--lockstep", "--plant", "paper", "--plant-config",
                       str(plant), "--config", str(frag), "--duration", "3")
    assert run_out["fault_events"] == [] and run_out["rms_error_m"] < 60e-6
    sim = cli_json(capsys, "simulate", "--plant-config", str(frag), "--duration", "2")
    assert not sim["diverged"]


def test_identify_out_names_the_fidelity_that_ran(tmp_path, capsys):
    """--plant-config's fidelity overrides --plant (default realistic): the fragment's header
    names the plant that ran, not the option's default."""
    plant = tmp_path / "plant.toml"
    plant.write_text('[plant]\nfidelity = "paper"\n')
    frag = tmp_path / "id.toml"
    out = cli_json(capsys, "identify", "--demo", "--lockstep", "--plant-config", str(plant),
                   "--out", str(frag))
    assert out["complete"] and out["out"] == str(frag)
    header = frag.read_text().splitlines()[0]
    assert header == "# eha-hil identify: lockstep run, 1000 Hz, paper plant", header


# -- across processes ----------------------------------------------------------------------------
def test_step_test_and_sweep_against_a_drive_in_another_process(remote_server, tmp_path):
    """Both commands run against a drive in another process and leave it stopped. Their
    figures are the lock-step tests': real time on a shared 2-core host stalls either process
    for tens of milliseconds (the timeouts are widened as in test_can_loop), and a stall can
    rightly end a run with a fault (a lost feedback, or the estimate a stall throws off), which
    then must be reported and the motor stopped, the drive's last command zero."""
    cfg = tmp_path / "rig.toml"
    cfg.write_text(f'[bus]\ninterface = "remote"\nchannel = "{remote_server}"\n'
                   "[safety]\nencoder_timeout_periods = 29\nmax_stall_periods = 40\n"
                   "bad_frame_limit = 50\n")
    drive = subprocess.Popen([sys.executable, "-m", "eha_hil.cli", "sim", "--interface", "remote",
                              "--channel", remote_server, "--duration", "120", "--watchdog", "0.5"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:                        # the drive outlives both runs, however long they start up
        wait_for_a_steady_drive(remote_server)    # (the step test waits 5 s for feedback)
        outs = []
        for argv in (["step-test", "--steps", "0.6:+2,1.4:0", "--hold", "0.6", "--jerk-limited"],
                     ["sweep", "--from", "2", "--to", "4", "--points", "2"]):
            p = subprocess.run([sys.executable, "-m", "eha_hil.cli", *argv, "--config", str(cfg),
                                "--json", "--quiet"], capture_output=True, text=True, timeout=60)
            assert p.returncode == 0, p.stderr
            outs.append(json.loads(p.stdout))
    finally:
        drive.send_signal(signal.SIGTERM)
        try:
            d_out, _ = drive.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            drive.kill()
            d_out, _ = drive.communicate()
    step, sweep = outs
    (r,) = step["runs"]
    if r["complete"]:
        assert [s["target_m"] for s in r["steps"]] == [0.002, 0.0]
        assert r["steps"][0]["rise_time_s"] is not None
    else:
        assert r["fault_events"], r
    if sweep["complete"]:
        assert [round(p["f_hz"]) for p in sweep["points"]] == [2, 4]
        assert all(math.isfinite(p["gain_db"]) and 0 <= p["coherence"] <= 1
                   for p in sweep["points"])
    else:
        assert sweep["fault_events"], sweep
    d = json.loads(d_out)
    # Both runs whole: ~2 s of steps and ~3 s of sweep at 1 kHz. A run cut short by a fault
    # commanded less, but the link carried commands and not one of them was bad: the
    # transport loses and reorders nothing, and each gateway process starts a new counter
    # sequence after a silence the drive resynchronises on.
    both = r["complete"] and sweep["complete"]
    assert d["rx"]["accepted"]["EHA_SPEED_CMD"] > (2000 if both else 100), d["rx"]
    assert d["rx"]["rejected_total"] == 0, d["rx"]
    assert d["motor_command_rad_s"] == 0.0


@pytest.mark.parametrize("zeta, delay", [(0.1, 0.0), (0.3, 1.2e-3), (1.5, 3e-4)])
def test_fit_model_in_the_eigenbasis_equals_the_zero_order_hold_of_the_check(zeta, delay):
    params = np.array([math.log(20.0), math.log(120.0), math.log(zeta), delay])
    f = np.array([0.5, 7.0, 19.0, 40.0])
    reference = fr.plant_response(ident.model_plant(20.0, 120.0, zeta), 1e-3, delay, f)
    assert np.allclose(ident.model_response(params, f, 1e-3), reference, rtol=1e-8)


@pytest.mark.slow
def test_step_test_agrees_with_simulate_on_the_plant_spec_steps(capsys):
    out = cli_json(capsys, "step-test", "--demo", "--lockstep")
    offline = cli_json(capsys, "simulate", "--scenario", "step", "--delay", "0.0002")
    (run,) = out["runs"]
    assert run["complete"] and [s["t_start"] for s in run["steps"]] == [1.0, 4.0, 7.0]
    for ours, theirs in zip(run["steps"], offline["steps"]):
        assert ours["settling_time_s"] == pytest.approx(theirs["settling_time_s"], rel=0.1)
        assert ours["overshoot_pct"] == pytest.approx(theirs["overshoot_pct"], abs=1.0)
