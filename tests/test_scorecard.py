"""``eha-hil scorecard``: its cases measure what they name, its limits gate, its margins are
the sensitivity peaks of the loop; Ms and Mt in ``simulate --json`` and ``check-config``."""

import dataclasses
import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from eha_hil import schemas
from eha_hil.cli import main
from eha_hil.config import ConfigError
from eha_hil.control.base import DiscreteLinearModel
from eha_hil.control.margins import model_margins
from eha_hil.control.references import StepSegment, StepSequence
from eha_hil.control.stability import LinearPlant
from eha_hil.records.metrics import step_metrics
from eha_hil.scoring import cases
from eha_hil.scoring.card import scorecard
from eha_hil.scoring.corners import CORNER_NAMES, Rig, corner
from eha_hil.scoring.limits import (
    DEFAULT_LIMITS,
    bounds_for,
    check_row,
    load_limits,
    validate,
)
from eha_hil.simulation import simulate
from sim_target.plant import PlantConfig

NOMINAL = corner("nominal")


# -- margins -------------------------------------------------------------------------------------
def _static_gain_loop(g: float, ts: float = 1e-3):
    """An integrator K/s sampled with a zero-order hold, under u = -kp*y, loop gain
    g = kp*K*Ts: S = (z - 1)/(z - 1 + g), whose peak is at the Nyquist frequency,
    |S| = 2/(2 - g); T = g/(z - 1 + g) peaks there too when g > 1 (g/(2 - g)), else at
    zero frequency (1)."""
    k_plant, kp = 50.0, g / (50.0 * ts)
    plant = LinearPlant(np.zeros((1, 1)), np.array([[k_plant]]), np.array([[1.0]]), "integrator")
    ctl = DiscreteLinearModel(np.zeros((0, 0)), np.zeros(0), np.zeros(0), -kp, "static")
    return model_margins([ctl], [plant], ts, 0.0)


@pytest.mark.parametrize("g", [0.5, 1.5])
def test_margins_of_a_loop_whose_sensitivity_is_known_in_closed_form(g):
    m = _static_gain_loop(g)
    # the grid ends at 0.99 of the Nyquist frequency: |S| there is within 1e-3 of its peak
    assert 20 * math.log10(2 / (2 - g)) - 0.01 < m.ms_db <= 20 * math.log10(2 / (2 - g))
    assert m.ms_hz > 0.95 * 500.0
    mt = g / (2 - g) if g > 1 else 1.0
    assert m.mt_db == pytest.approx(20 * math.log10(mt), abs=0.01)
    assert m.ms_at == "integrator plant, static"


def test_a_loop_closer_to_the_edge_has_the_larger_peaks():
    gentle, sharp = _static_gain_loop(0.5), _static_gain_loop(1.8)
    assert sharp.ms_db > gentle.ms_db + 10 and sharp.mt_db > gentle.mt_db + 10


def test_simulate_json_reports_the_margins_of_its_loop(capsys):
    assert main(["simulate", "--duration", "0.2", "--json"]) == 0
    m = json.loads(capsys.readouterr().out)["margins"]
    assert set(m) == {"ms_db", "mt_db", "ms_hz", "mt_hz", "ms_at", "mt_at"}
    assert 0.0 < m["ms_db"] < 40.0 and m["mt_db"] > -1.0
    assert m["ms_db"] == pytest.approx(cases.margins(
        Rig(gains="1khz", delay_s=0.0), NOMINAL)[0]["ms_db"], abs=1e-9)


def test_check_config_reports_the_margins(capsys, tmp_path):
    path = tmp_path / "gw.toml"
    path.write_text("[gateway]\n")
    assert main(["check-config", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] is True and out["margins"]["ms_db"] > 0.0
    assert main(["check-config", str(path)]) == 0
    assert "loop margins: Ms" in capsys.readouterr().out


# -- the cases' measurements -----------------------------------------------------------------
def test_a_load_step_moves_the_chamber_pressure_by_the_force_over_the_area():
    cfg = Rig(gains="1khz").simulation(NOMINAL, scenario="hold", duration=2.0)
    r = simulate(cfg, load_steps=[(1.0, cfg.plant.FL + 1000.0)])
    before, after = r.pa[(r.t > 0.8) & (r.t < 1.0)].mean(), r.pa[r.t > 1.8].mean()
    # chamber B stays on the charge circuit: chamber A alone carries the extra 1 kN
    assert (after - before) * cfg.plant.SA == pytest.approx(1000.0, rel=0.03)
    assert r.pa[(r.t > 0.5) & (r.t < 1.0)].std() < 0.01 * (after - before)   # not before


def test_recovery_is_the_time_until_the_error_stays_in_the_band():
    t = np.arange(0.0, 1.0, 1e-3)
    e = np.where(t >= 0.2, 500e-6 * np.exp(-(t - 0.2) / 0.02), 0.0)
    peak, recovery = cases._recovery(t, e, 0.2)
    assert peak == pytest.approx(500e-6)
    assert recovery == pytest.approx(0.02 * math.log(50.0), abs=1.5e-3)
    never, none = cases._recovery(t, np.full_like(t, 20e-6), 0.2)
    assert never == pytest.approx(20e-6) and none is None


def test_settling_band_has_a_floor_for_small_steps():
    t = np.arange(0.0, 1.0, 1e-3)
    x = np.where(t < 0.1, 0.0, 100e-6 + 4e-6 * np.cos(2 * np.pi * 5 * t))   # 4 um ripple
    seg = StepSegment(0.1, 1.0, 0.0, 100e-6)
    assert step_metrics(t, x, seg).settling_time_s is None     # 2 % of 0.1 mm is 2 um
    assert step_metrics(t, x, seg, band_floor=5e-6).settling_time_s == 0.0


def test_the_steps_case_measures_what_simulate_measures():
    rig = Rig(gains="1khz")
    rows = cases.steps(rig, NOMINAL)
    assert [(r["size_m"], r["direction"]) for r in rows] == [
        (s, d) for s in cases.STEP_SIZES_M for d in ("out", "back")]
    ten_out = next(r for r in rows if r["size_m"] == 10e-3 and r["direction"] == "out")
    ref = StepSequence([(0.0, 0.0), (1.0, 10e-3), (2.0, 0.0)], duration=3.0)
    r = simulate(rig.simulation(NOMINAL, duration=3.0), reference=ref)
    m = step_metrics(r.t, r.xp, StepSegment(1.0, 2.0, 0.0, 10e-3), 5e-6)
    assert ten_out["overshoot_pct"] == pytest.approx(m.overshoot_pct)
    assert ten_out["settling_time_s"] == pytest.approx(m.settling_time_s)


def test_frf_tracks_at_one_hertz_and_reports_every_point():
    rows = cases.frf(Rig(gains="1khz"), NOMINAL, quick=True)
    assert [r["amplitude_m"] for r in rows] == list(cases.FRF_AMPLITUDES_M)
    row = rows[-1]    # 1 mm: beyond the friction's stick band
    assert len(row["points"]) == cases.FRF_POINTS[True]
    first = row["points"][0]
    assert first["f_hz"] == 1.0 and abs(first["gain_db"]) < 0.5 and abs(first["phase_deg"]) < 10
    assert row["peak_db"] == max(p["gain_db"] for p in row["points"])


def test_corners_change_the_plant_not_the_controller():
    rig = Rig(gains="1khz")
    nominal, soft = rig.simulation(NOMINAL), rig.simulation(corner("beta_x0.5"))
    assert soft.plant.beta == 0.5 * nominal.plant.beta and soft.g0 == nominal.g0
    late = rig.simulation(corner("delay_0.5ms"))
    assert late.delay == 0.5e-3 and late.model_delay == nominal.delay == 0.2e-3
    assert rig.simulation(corner("noise_2um")).plant.encoder_noise == 2e-6
    assert rig.simulation(corner("load_1000")).plant.FL == 1000.0


# -- limits ------------------------------------------------------------------------------------
def test_the_most_specific_bound_applies():
    small = {"controller": "eso", "corner": "nominal", "size_m": 0.0001, "direction": "out"}
    assert bounds_for(DEFAULT_LIMITS, "steps", small)["overshoot_pct"] == 10.0
    assert bounds_for(DEFAULT_LIMITS, "steps", {**small, "size_m": 0.001})["overshoot_pct"] == 5.0
    other = {**small, "corner": "beta_x0.5"}
    assert bounds_for(DEFAULT_LIMITS, "steps", other)["overshoot_pct"] == 15.0
    assert bounds_for(DEFAULT_LIMITS, "steps", {**other, "size_m": 0.01})["overshoot_pct"] == 10.0
    one_mm = {"controller": "eso", "corner": "nominal", "amplitude_m": 0.001}
    assert bounds_for(DEFAULT_LIMITS, "frf", one_mm) == {"peak_db": 1.5, "bandwidth_hz": 15.0}
    assert "bandwidth_hz" not in bounds_for(DEFAULT_LIMITS, "frf",
                                            {**one_mm, "amplitude_m": 0.0002})


def test_a_bandwidth_is_a_floor_and_beyond_the_band_meets_it():
    row = {"controller": "eso", "corner": "nominal", "amplitude_m": 0.001, "peak_db": 0.5}
    limits = {"frf": {"bandwidth_hz": 15.0}}
    assert check_row(limits, "frf", {**row, "bandwidth_hz": 20.0}) == []
    (low,) = check_row(limits, "frf", {**row, "bandwidth_hz": 9.0})
    assert (low["metric"], low["kind"], low["value"]) == ("bandwidth_hz", "min", 9.0)
    assert check_row(limits, "frf", {**row, "bandwidth_hz": None,
                                     "bandwidth_above_band": True}) == []
    assert check_row(limits, "frf", {**row, "bandwidth_hz": None,
                                     "bandwidth_above_band": False}) != []


def test_a_diverged_row_or_a_missing_figure_fails():
    row = {"controller": "eso", "corner": "load_0", "diverged": False, "rms_error_m": 1e-6}
    limits = {"sine": {"rms_error_m": 40e-6}}
    assert check_row(limits, "sine", row) == []
    assert check_row(limits, "sine", {**row, "diverged": True}) != []
    assert check_row(limits, "sine", {**row, "rms_error_m": None}) != []


@pytest.mark.parametrize("table, key", [
    ({"stepz": {"overshoot_pct": 1}}, "stepz"),
    ({"steps": {"overshot_pct": 1}}, "steps.overshot_pct"),
    ({"steps": {"nominal": {"overshoot_pct": "5"}}}, "steps.nominal.overshoot_pct"),
    ({"steps": {"beta_x2": {"overshoot_pct": 5}}}, "steps.beta_x2"),
    ({"steps": {"amplitude_m=1": {"overshoot_pct": 5}}}, "steps.amplitude_m=1"),
    ({"steps": {"nominal": {"load_0": {"overshoot_pct": 5}}}}, "steps.nominal.load_0"),
])
def test_a_bad_limits_table_is_refused_naming_the_key(table, key):
    with pytest.raises(ConfigError) as err:
        validate(table, "f.toml")
    assert err.value.field == f"f.toml: {key}"


def test_a_limits_file_replaces_the_cases_it_names(tmp_path):
    path = tmp_path / "limits.toml"
    path.write_text('[steps]\novershoot_pct = 3.0\n')
    limits = load_limits(str(path))
    nominal = {"controller": "eso", "corner": "nominal", "size_m": 0.0001}
    # the file's bound for every corner: no default corner or size table shadows it
    assert bounds_for(limits, "steps", nominal) == {"overshoot_pct": 3.0}
    assert limits["hold"] == DEFAULT_LIMITS["hold"]


# -- the whole card ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def nominal_card():
    return scorecard(Rig(gains="1khz"), DEFAULT_LIMITS, ("eso",), quick=True, jobs=1,
                     corners=(NOMINAL,))


def test_the_card_has_every_case_and_its_worst_rows(nominal_card):
    out = nominal_card.as_dict()
    assert out["corners"] == ["nominal"]
    assert [len(out[c]) for c in cases.CASES] == [3, 8, 4, 2, 1, 1]
    worst = out["worst"]["eso"]["load_steps"]["peak_m"]
    assert worst["value"] == max(r["peak_m"] for r in out["load_steps"])
    assert worst["row"]["corner"] == "nominal" and worst["row"]["newtons"] in (1000.0, -1000.0)


def test_lenient_limits_pass_and_an_impossible_one_fails(nominal_card):
    lenient = {case: {} for case in DEFAULT_LIMITS}
    assert dataclasses.replace(nominal_card, limits=lenient).as_dict()["verdict"] == {
        "pass": True, "failures": []}
    impossible = {"sine": {"rms_error_m": 1e-12}}
    verdict = dataclasses.replace(nominal_card, limits=impossible).as_dict()["verdict"]
    assert verdict["pass"] is False
    assert [(f["case"], f["metric"], f["limit"]) for f in verdict["failures"]] == [
        ("sine", "rms_error_m", 1e-12)]


def test_a_process_pool_gives_the_same_rows(nominal_card):
    pooled = scorecard(Rig(gains="1khz"), DEFAULT_LIMITS, ("eso",), quick=True, jobs=2,
                       corners=(NOMINAL,))
    assert pooled.rows == nominal_card.rows


def test_cli_exit_status_gates_on_the_limits(capsys, tmp_path):
    impossible = tmp_path / "impossible.toml"
    impossible.write_text("[margins]\nms_db = -100.0\n[sine]\nrms_error_m = 1e-12\n")
    junit = tmp_path / "card.xml"
    argv = ["scorecard", "--quick", "--corners", "nominal", "--jobs", "1", "--json",
            "--limits", str(impossible), "--junit", str(junit)]
    assert main(argv) == 1
    out = json.loads(capsys.readouterr().out)
    schemas.validate("scorecard", out)
    assert out["verdict"]["pass"] is False
    (failure,) = [f for f in out["verdict"]["failures"] if f["case"] == "margins"]
    assert (failure["metric"], failure["limit"], failure["row"]["corner"]) == (
        "ms_db", -100.0, "nominal")
    # JUnit: a testcase per limit and row, the failing ones those of the verdict
    suite = ET.parse(junit).getroot()
    cases = list(suite.iter("testcase"))
    failed = [c for c in cases if c.find("failure") is not None]
    assert suite.get("name") == "eha-hil scorecard"
    assert int(suite.get("tests")) == len(cases) > len(failed) > 0
    assert int(suite.get("failures")) == len(failed) == len(out["verdict"]["failures"])
    by_name = {(c.get("classname"), c.get("name")): c for c in cases}
    margin = by_name[("scorecard.margins", "ms_db (controller=eso, corner=nominal)")]
    assert margin.find("failure").get("message") == (
        f"margins.ms_db = {failure['value']:.6g}, needs <= -100 (controller=eso, "
        "corner=nominal)")
    sine = by_name[("scorecard.sine", "rms_error_m (controller=eso, corner=nominal)")]
    assert "needs <= 1e-12" in sine.find("failure").get("message")
    # the limits the file leaves (hold's defaults) are testcases too
    assert any(c.get("classname") == "scorecard.hold" for c in cases)
    bad = tmp_path / "bad.toml"
    bad.write_text("[margins]\nms = 6.0\n")
    assert main(["scorecard", "--limits", str(bad)]) == 2
    assert "margins.ms: no such metric" in capsys.readouterr().err
    assert main(["scorecard", "--corners", "nominal,beta_x2"]) == 2


def test_every_corner_is_known_by_name():
    assert CORNER_NAMES == ("nominal", "beta_x0.5", "beta_x1.5", "load_0", "load_1000",
                            "delay_0.5ms", "noise_2um")
    with pytest.raises(ValueError, match="known: nominal"):
        corner("beta_x2")
    assert PlantConfig.preset("realistic").FL == 200.0    # load_0 and load_1000 differ from it


# -- lock-step -----------------------------------------------------------------------------------
def test_lockstep_cases_measure_what_the_offline_loop_measures():
    offline, lockstep = Rig(gains="1khz"), Rig(gains="1khz", lockstep=True)
    (s_off,), (s_lock,) = cases.sine(offline, NOMINAL, True), cases.sine(lockstep, NOMINAL, True)
    assert s_lock["fault"] is None and not s_lock["diverged"]
    assert s_lock["rms_error_m"] == pytest.approx(s_off["rms_error_m"], rel=0.15)
    for off, lock in zip(cases.load_steps(offline, NOMINAL), cases.load_steps(lockstep, NOMINAL)):
        assert (lock["newtons"], lock["during"]) == (off["newtons"], off["during"])
        # the same plant and law; lock-step adds the frames' sample age and starts from 0
        assert lock["peak_m"] == pytest.approx(off["peak_m"], rel=0.1)


def test_a_lockstep_run_the_gateway_faulted_counts_as_diverged_with_the_motor_stopped():
    rig = Rig(gains="1khz", lockstep=True)
    cfg = rig.simulation(NOMINAL, scenario="hold", duration=3.0)
    # 3 kN is beyond what the relief valve lets chamber A hold (25 MPa x SA = 1.99 kN)
    r = cases.run_loop(rig, cfg, load_steps=((1.0, 3000.0),))
    assert r.diverged and r.fault is not None
    assert r.command[-1] == 0.0 and r.t_command[-1] < 2.0
    row = {"controller": "eso", "corner": "nominal", "diverged": r.diverged, "fault": r.fault,
           "position_pp_m": 1e-7, "command_hf_rms_rad_s": 0.0}
    assert {f["metric"] for f in check_row(DEFAULT_LIMITS, "hold", row)} == {
        "position_pp_m", "command_hf_rms_rad_s"}


# -- the design tools ----------------------------------------------------------------------------
def test_the_fronts_keep_only_the_designs_no_other_beats():
    from conftest import load_tool

    front_tool = load_tool("design_front")
    rows = [{"bandwidth_hz": 30.0, "worst_peak_db": 2.0}, {"bandwidth_hz": 20.0,
                                                          "worst_peak_db": 3.0},
            {"bandwidth_hz": 40.0, "worst_peak_db": 5.0}, {"bandwidth_hz": None,
                                                          "worst_peak_db": 9.0}]
    # beyond the band (None) is the widest bandwidth there is
    assert front_tool.front(rows) == [rows[0], rows[2], rows[3]]
    designs = [{"load_recovery_s": 0.1, "mt_worst": 20.0}, {"load_recovery_s": 0.5,
                                                          "mt_worst": 3.0},
               {"load_recovery_s": 0.6, "mt_worst": 4.0},
               {"load_recovery_s": math.inf, "mt_worst": 1.0}]
    assert front_tool.recovery_front(designs) == designs[:2]


def test_the_linear_load_step_of_a_stiff_loop_recovers_and_of_an_open_one_never():
    from conftest import load_tool

    from eha_hil.control.margins import loop_plants

    front_tool = load_tool("design_front")
    plant = loop_plants(PlantConfig.preset("realistic"))[-1]
    n = 0
    open_loop = DiscreteLinearModel(np.zeros((n, n)), np.zeros(n), np.zeros(n), 0.0, "open")
    peak, recovery = front_tool.load_recovery(open_loop, plant, 1e-3, 0.0, 80.0, duration=0.5)
    assert recovery == math.inf and peak > 1e-3        # the oil's compliance alone: > 1 mm
    from eha_hil.control.backstepping import ESOBacksteppingController, ESOGains
    from eha_hil.control.limits import CommandLimits

    eso = ESOGains(wo=450.0, k1=60.0, k2=60.0, k3=60.0, kd1=0.0, kd2=0.0, damping="none")
    ctl = ESOBacksteppingController(eso, PlantConfig.preset("realistic").g0, 1e-3,
                                    CommandLimits(), 0.2e-3)
    peak, recovery = front_tool.load_recovery(ctl.linear_models(0.0)[0], plant, 1e-3, 0.2e-3,
                                              80.0)
    assert 0.0 < recovery < 1.0 and peak < 2e-3


def test_a_linear_design_is_inside_the_margins_only_where_every_corner_is():
    from conftest import load_tool

    front_tool = load_tool("design_front")
    assert front_tool.margin_limit("mt", "nominal") == DEFAULT_LIMITS["margins"]["nominal"][
        "mt_db"] and front_tool.margin_limit("ms", "beta_x0.5") == DEFAULT_LIMITS["margins"][
        "ms_db"]
    setup = front_tool._linear_corners(1000.0)
    # the optimiser's design at 1 kHz (docs/scorecard.md): inside, and slow to recover
    slow = front_tool.linear_design(1000.0, 831.3, 58.6, 69.7, 6.01, 1.501, setup)
    assert slow["within_margins"] and slow["margin_excess_db"] == 0.0
    assert slow["mt_worst"] <= 3.0 and slow["ms_nominal"] <= 6.0
    assert 0.3 < slow["load_recovery_s"] < 1.5
    # the rate rule's gains made linear: a faster recovery, far outside in the corners
    fast = front_tool.linear_design(1000.0, 450.0, 80.0, 80.0, 80.0, 1.0, setup)
    assert not fast["within_margins"] and fast["mt_worst"] > 6.0
    assert fast["margin_excess_db"] >= fast["mt_worst"] - 3.0
    assert fast["load_recovery_s"] < slow["load_recovery_s"]


def test_a_configuration_is_scored_as_it_would_run(tmp_path):
    from eha_hil.cli import build_parser
    from eha_hil.cli.scorecard import rig_from_args

    path = tmp_path / "gw.toml"
    path.write_text('[gateway]\ncontroller = "pid"\n[timing]\nrate_hz = 2000.0\n'
                    'transport_delay_s = 0.0003\n[plant]\nbeta = 1.5e9\n')
    rig, names = rig_from_args(build_parser().parse_args(["scorecard", "--config", str(path)]))
    assert names == ("pid",) and rig.rate_hz == 2000.0 and rig.delay_s == 0.0003
    assert rig.plant.beta == 1.5e9 and rig.simulation(NOMINAL).g0 == rig.plant.g0
    rig, names = rig_from_args(build_parser().parse_args(
        ["scorecard", "--config", str(path), "--controller", "eso,pid", "--rate", "1000"]))
    assert names == ("eso", "pid") and rig.rate_hz == 1000.0
