"""Issue 12 options of the ESO controller: disturbance-rate state, friction feedforward,
command filter, the -plus presets, and the metrics that measure them."""

import dataclasses
import math

import numpy as np
import pytest

from eha_hil.config import ConfigError
from eha_hil.control.backstepping import ESOBacksteppingController
from eha_hil.control.discretise import zoh_delayed
from eha_hil.control.eso import DiscreteESO
from eha_hil.control.friction import FrictionFeedforward
from eha_hil.control.gains import (
    MOVING_DEADBAND_SLOPE,
    PLUS_FLOW_FEEDFORWARD,
    PRESETS,
    REST_DEADBAND_SLOPE,
    GainPreset,
    design_for_rate,
)
from eha_hil.control.limits import UNLIMITED
from eha_hil.control.references import RefSample, Sine
from eha_hil.records.metrics import command_hf_rms, position_peak_to_peak
from eha_hil.simulation import SimulationConfig, SimulationResult, simulate
from sim_target.plant import PlantConfig, friction

G0 = 24.69
TS = 1e-3


def test_command_hf_rms_keeps_what_lies_above_20_hz():
    t = np.arange(0.0, 4.0, TS)
    slow = 20.0 * np.sin(2 * math.pi * 0.25 * t)
    fast = 1.5 * np.sin(2 * math.pi * 150.0 * t)
    assert command_hf_rms(t, slow + fast, 1000.0) == pytest.approx(1.5 / math.sqrt(2), rel=0.02)
    assert command_hf_rms(t, slow, 1000.0) < 0.01   # the filter's end effects only
    assert math.isnan(command_hf_rms(t[:500], slow[:500], 1000.0))   # nothing after 1 s


def test_position_peak_to_peak_after_one_second():
    t = np.arange(0.0, 3.0, TS)
    x = np.where(t < 1.0, 5e-3, 2e-6 * np.sin(2 * math.pi * 3 * t))
    assert position_peak_to_peak(t, x) == pytest.approx(4e-6, rel=1e-3)


def _ramp_run(obs, rate, seconds=0.05):
    """The chain at rest under u = 0 with d ramping at ``rate``: final (truth, estimate)."""
    phi, _ = zoh_delayed(np.eye(4, k=1), np.zeros((4, 1)), TS, 0.0)
    x = np.zeros(4)
    obs.reset(0.0)
    for _ in range(int(seconds / TS)):
        x = phi @ x + np.array([TS**4 / 24, TS**3 / 6, TS**2 / 2, TS]) * rate
        xhat = obs.update(x[0])
        obs.commit(0.0)
    return x, np.array(xhat)


def test_rate_state_estimates_a_ramping_disturbance_without_lag():
    rate = 2e4   # m/s^4
    x, plain = _ramp_run(DiscreteESO(G0, 450.0, TS), rate)
    _, with_rate = _ramp_run(DiscreteESO(G0, 450.0, TS, disturbance_rate=True), rate)
    lag = x[3] - plain[3]
    assert lag > 0.5 * 5 * rate / 450.0 / 2      # the constant-d model lags (about 4.5/wo*rate)
    assert abs(x[3] - with_rate[3]) < 1e-3 * lag
    assert with_rate[4] == pytest.approx(rate, rel=1e-3)


def test_rate_observer_poles_and_its_four_state_mode_at_rest():
    obs = DiscreteESO(G0, 450.0, TS, disturbance_rate=True)
    assert np.allclose(np.poly(obs.f), np.poly([math.exp(-450.0 * TS)] * 5), atol=1e-9)
    plain = DiscreteESO(G0, 450.0, TS)
    obs.use_rate(False)
    for o in (obs, plain):
        o.reset(0.0, u=1.0)
    for k in range(30):      # the same samples: at rest the rate observer is the plain one
        y = 1e-6 * math.sin(0.3 * k)
        a, b = obs.update(y), plain.update(y)
        obs.commit(1.0)
        plain.commit(1.0)
    assert np.allclose(a[:4], b, rtol=1e-9, atol=1e-12) and a[4] == 0.0


def test_friction_feedforward_is_the_jerk_of_the_plant_friction_along_the_reference():
    ff = FrictionFeedforward(lead=0.0)
    plant = PlantConfig()
    ref = Sine()
    for t in (0.98, 0.999, 1.0005, 1.3):
        h = 1e-6
        dff = (friction(plant, ref.sample(t + h).dx)
               - friction(plant, ref.sample(t - h).dx)) / (2 * h)
        assert ff.jerk(ref.sample(t)) == pytest.approx(-dff / plant.m, rel=1e-4, abs=1e-6)
    assert ff.jerk(RefSample(0.01, 0.0, 0.0, 0.0)) == 0.0   # nothing at rest
    # the jerk writes the slope out: bit for bit slope(v) * a / mass, with and without a lead
    for lead in (0.0, 2e-3):
        ff = FrictionFeedforward(lead=lead)
        for t in (0.98, 0.999, 1.0005, 1.3):
            r = ref.sample(t)
            v = r.dx + lead * r.ddx + 0.5 * lead * lead * r.dddx if lead else r.dx
            a = r.ddx + lead * r.dddx if lead else r.ddx
            assert ff.jerk(r) == -ff.slope(v) * a / ff.mass != 0.0


def test_observer_is_told_the_known_jerk_so_its_d_is_only_the_remainder():
    gains = dataclasses.replace(PRESETS["1khz"].eso, friction=FrictionFeedforward(lead=0.0))
    ctrl = ESOBacksteppingController(gains, G0, TS, UNLIMITED)
    ctrl.reset(0.0)
    ref = Sine().sample(1.0)               # at a reversal: a large known jerk
    known = gains.friction.jerk(ref)
    assert abs(known) > 100.0
    u = ctrl.step(0.0, ref)
    assert ctrl.observer.last_command == pytest.approx(u + known / G0)


def test_command_filter_is_a_first_order_lag_and_part_of_the_checked_state():
    gains = dataclasses.replace(PRESETS["1khz"].eso, command_filter_hz=100.0)
    ctrl = ESOBacksteppingController(gains, G0, TS, UNLIMITED)
    plain = ESOBacksteppingController(PRESETS["1khz"].eso, G0, TS, UNLIMITED)
    ctrl.reset(0.0)
    plain.reset(0.0)
    ref = RefSample(1e-4, 1e-3, 0.0, 0.0)          # moving: the filter acts
    alpha = 1 - math.exp(-2 * math.pi * 100.0 * TS)
    assert ctrl.step(0.0, ref) == pytest.approx(alpha * plain.step(0.0, ref), rel=1e-12)
    rest = RefSample(2e-4, 0.0, 0.0, 0.0)          # at rest: it does not
    before = ctrl.last_command
    assert ctrl.step(0.0, rest) != pytest.approx(before + alpha * (plain.step(0.0, rest) - before))
    n_plain = plain.state_vector().size
    assert ctrl.state_vector().size == n_plain + 1 and ctrl.state_vector()[-1] == ctrl.last_command


def test_plus_preset_is_checked_in_both_observer_modes_and_keeps_the_paper_preset_plain():
    plus = design_for_rate(1000.0, "plus")
    assert plus.name == "1khz-plus" and PRESETS["1khz-plus"] == plus
    ctrl = ESOBacksteppingController(plus.eso, G0, TS, UNLIMITED)
    labels = [label for label, _ in ctrl.linearisation_points()]
    assert any("moving" in s for s in labels) and any("at rest" in s for s in labels)
    paper = PRESETS["paper"].eso
    assert (paper.friction, paper.disturbance_rate, paper.command_filter_hz) == (None, False, 0.0)


@pytest.mark.parametrize("preset, rate", [("1khz-plus", 1000.0), ("2khz-plus", 2000.0)])
def test_plus_presets_are_accepted_by_the_check_at_their_rates(preset, rate):
    for delay_periods in (0.0, 0.5, 1.0):
        cfg = SimulationConfig(gains=preset, rate_hz=rate, delay=delay_periods / rate,
                               plant=PlantConfig.preset("paper", step_hz=max(rate, 1e4)))
        assert cfg.stability().stable


def test_plus_preset_sine_on_the_realistic_plant_halves_the_error():
    basic = simulate(SimulationConfig(scenario="sine", duration=3.5, gains="1khz-basic"))
    plus = simulate(SimulationConfig(scenario="sine", duration=3.5, gains="1khz-plus"))
    rms_b, max_b = basic.tracking()
    rms_p, max_p = plus.tracking()
    assert rms_p < 6e-6 and max_p < 25e-6          # the issue's bars (a reversal at 3 s)
    assert rms_p < 0.5 * rms_b and max_p < 0.5 * max_b


def test_hold_scenario_reports_the_peak_to_peak_position():
    s = simulate(SimulationConfig(scenario="hold", duration=2.0)).summary()
    assert s["scenario"] == "hold" and 0.0 < s["position_pp_m"] < 50e-6
    assert s["command_hf_rms_rad_s"] > 0.0


def test_innovation_deadband_ignores_what_the_quantum_hides_and_corrects_the_excess():
    def run(y, deadband):
        obs = DiscreteESO(G0, 450.0, TS, deadband=deadband)
        obs.reset(0.0)
        obs.commit(0.0)
        return np.array(obs.update(y))

    assert np.array_equal(run(0.4e-6, 0.5e-6), run(0.0, 0.0))        # inside: a prediction
    assert np.allclose(run(1.5e-6, 0.5e-6), run(1.0e-6, 0.0), rtol=1e-12, atol=1e-18)


def test_soft_deadband_corrects_a_share_inside_the_band_and_is_continuous_at_its_edge():
    def run(y, slope):
        obs = DiscreteESO(G0, 450.0, TS, deadband=0.5e-6)
        obs.deadband_slope = slope
        obs.reset(0.0)
        obs.commit(0.0)
        return np.array(obs.update(y))

    def exact(innovation):     # the plain observer corrected by this innovation
        obs = DiscreteESO(G0, 450.0, TS)
        obs.reset(0.0)
        obs.commit(0.0)
        return np.array(obs.update(innovation))

    close = dict(rtol=1e-12, atol=1e-18)
    assert np.array_equal(run(0.4e-6, 0.0), exact(0.0))                  # a hard band
    assert np.allclose(run(0.4e-6, 0.1), exact(0.04e-6), **close)       # a tenth inside
    assert np.allclose(run(-1.5e-6, 0.1), exact(-1.05e-6), **close)     # excess + a tenth
    for y in (0.5e-6 - 1e-15, 0.5e-6 + 1e-15):                          # no jump at the edge
        assert np.allclose(run(y, 0.1), exact(0.05e-6), rtol=1e-6)
    assert np.allclose(run(0.4e-6, 1.0), exact(0.4e-6), **close)        # slope 1: no band


def test_soft_deadband_moving_and_at_rest_and_named_when_invalid():
    g = PRESETS["1khz"].eso
    assert g.deadband_slope_moving == MOVING_DEADBAND_SLOPE > 0.0
    assert PRESETS["paper"].eso.deadband_slope_moving == 0.0
    assert PRESETS["1khz-basic"].eso.deadband_slope_moving == 0.0
    ctl = ESOBacksteppingController(g, G0, TS, UNLIMITED)
    ctl.reset(0.0)
    ctl.step(0.0, RefSample(0.0, 1e-3, 0.0, 0.0))
    assert ctl.observer.deadband_slope == MOVING_DEADBAND_SLOPE
    ctl.step(0.0, RefSample(0.0, 0.0, 0.0, 0.0))
    # at rest the sixth round's smaller share (a hard band before)
    assert ctl.observer.deadband_slope == REST_DEADBAND_SLOPE < MOVING_DEADBAND_SLOPE
    assert PRESETS["1khz-basic"].eso.deadband_slope_rest == 0.0
    assert PRESETS["paper"].eso.deadband_slope_rest == 0.0
    for name in ("deadband_slope_moving", "deadband_slope_rest"):
        for bad in (-0.1, 1.5):
            with pytest.raises(ConfigError, match=name):
                dataclasses.replace(g, **{name: bad})
        with pytest.raises(ConfigError, match="discrete observer"):
            dataclasses.replace(PRESETS["paper"].eso, **{name: 0.1})


def _with_preset(preset: GainPreset, **cfg) -> tuple[SimulationResult, dict]:
    """simulate() and its summary with a preset of the test's own, registered for the run."""
    PRESETS[preset.name] = preset
    try:
        result = simulate(SimulationConfig(gains=preset.name, **cfg))
        return result, result.summary()
    finally:
        del PRESETS[preset.name]


def _variant(name: str, base: str = "1khz", **eso) -> GainPreset:
    p = PRESETS[base]
    return dataclasses.replace(p, name=name, eso=dataclasses.replace(p.eso, **eso))


def test_quantisation_aware_update_quiets_the_command_of_the_rate_preset():
    every_innovation = _variant("every-innovation", innovation_deadband=0.0)
    _, basic = _with_preset(every_innovation, scenario="sine", duration=2.5)
    quiet = simulate(SimulationConfig(scenario="sine", duration=2.5, gains="1khz")).summary()
    assert quiet["command_hf_rms_rad_s"] < 0.7 * basic["command_hf_rms_rad_s"]
    assert quiet["rms_error_m"] < 1.05 * basic["rms_error_m"]


def test_kd2_moving_applies_only_while_the_reference_moves():
    g = dataclasses.replace(PRESETS["1khz"].eso, kd2_moving=0.0)
    assert g.damping_gain(0.0, 500.0, moving=True) == pytest.approx(g.damping_gain(0.0, 0.0, True))
    assert g.damping_gain(0.0, 500.0) > g.damping_gain(0.0, 0.0) + 0.5 * g.kd2 * 500.0
    ctrl = ESOBacksteppingController(g, G0, TS, UNLIMITED)
    lo, hi = ctrl.kd_range(1e-3, 1000.0)
    assert lo == pytest.approx(g.damping_gain(0.0, 0.0, True)) and hi == g.kd_max


def test_plus_preset_over_the_bus_tracks_the_offline_loop():
    from eha_hil.gateway.config import GatewayConfig
    from eha_hil.runs.lockstep import run_lockstep
    from eha_hil.timing.config import TimingConfig
    from sim_target.node import DriveConfig

    gw = GatewayConfig(scenario="sine", gains="1khz-plus", timing=TimingConfig(drive_timing="free"))
    can = run_lockstep(gw, PlantConfig.preset("realistic"), DriveConfig(timing="free"), 3.5)
    offline = simulate(SimulationConfig(scenario="sine", gains="1khz-plus", duration=3.5,
                                        delay=0.0002))
    s = can.summary()
    assert s["gains"] == "1khz-plus" and s["fault_events"] == []
    assert s["rms_error_m"] == pytest.approx(offline.summary()["rms_error_m"], rel=0.05)


def test_in_position_window_enters_at_rest_near_the_target_and_leaves_with_hysteresis():
    eso = PRESETS["1khz"].eso
    ip = eso.in_position
    ctl = ESOBacksteppingController(eso, G0, TS, UNLIMITED)
    ctl.reset(0.0)
    at = RefSample(0.0, 0.0, 0.0, 0.0)
    ctl.law((0.5 * ip.window, 0.0, 0.0, 0.0), at)
    assert ctl.in_position
    ctl.law((1.5 * ip.window, 0.0, 0.0, 0.0), at)        # within twice the window: stays
    assert ctl.in_position
    ctl.law((2.5 * ip.window, 0.0, 0.0, 0.0), at)        # beyond: leaves
    assert not ctl.in_position
    ctl.law((1.5 * ip.window, 0.0, 0.0, 0.0), at)        # and re-enters only within the window
    assert not ctl.in_position
    ctl.law((0.0, 2.0 * ip.speed_window, 0.0, 0.0), at)  # passing through the target
    assert not ctl.in_position
    ctl.law((0.0, 0.0, 0.0, 0.0), RefSample(0.0, 1e-3, 0.0, 0.0))  # the reference moves
    assert not ctl.in_position
    # the window's gains act: the same small error gives another command
    ctl.law((0.5 * ip.window, 0.0, 0.0, 0.0), at)
    w_in, _ = ctl.law((0.5 * ip.window, 0.0, 0.0, 0.0), at)
    plain = ESOBacksteppingController(dataclasses.replace(eso, in_position=None), G0, TS,
                                      UNLIMITED)
    w_out, _ = plain.law((0.5 * ip.window, 0.0, 0.0, 0.0), at)
    assert ctl.in_position and w_in != pytest.approx(w_out, rel=0.1)


def test_in_position_window_stops_the_hunting_at_rest():
    runs = {g: simulate(SimulationConfig(scenario="hold", duration=4.0, gains=g))
            for g in ("1khz-basic", "1khz")}
    pp = {g: position_peak_to_peak(r.t, r.xp) for g, r in runs.items()}
    assert pp["1khz"] < 3e-6 and 2.0 * pp["1khz"] < pp["1khz-basic"]


def test_stability_check_probes_the_in_position_gains():
    ctl = ESOBacksteppingController(PRESETS["2khz"].eso, G0, 5e-4, UNLIMITED)
    labels = [label for label, _ in ctl.check_points()]
    assert any("in position" in label for label in labels)
    models = {m.label: m for m in ctl.linear_models()}
    inside = next(m for label, m in models.items() if "in position" in label)
    outside = next(m for label, m in models.items() if "in position" not in label)
    assert not np.allclose(inside.c, outside.c)   # another law, not a relabelled copy


def test_flow_feedforward_takes_the_piston_speed_out_of_the_disturbance():
    # the third round's default (no moving options), without and with the flow feedforward
    third = dict(k_moving=None, kd2_moving=None, friction=None)
    runs = [_with_preset(_variant(name, **third, flow_feedforward=ff), scenario="sine",
                         duration=3.5)[0]
            for name, ff in (("no-flow", 0.0), ("flow", PLUS_FLOW_FEEDFORWARD))]
    (rms_b, _), (rms_f, _) = runs[0].tracking(), runs[1].tracking()
    assert rms_f < 0.55 * rms_b     # (10 s, docs/control-design.md: 11.4 -> 4.9 um)
    late = runs[0].t >= 1.0
    d_b, d_f = (np.sqrt(np.mean(r.xhat[late, 3] ** 2)) for r in runs)
    assert d_f < 0.5 * d_b        # the ESO no longer carries the flow as its disturbance


def test_disturbance_rate_state_is_unstable_on_the_held_chamber_plant_at_half_the_bulk_modulus():
    # Why 1khz-plus oscillates on the realistic plant at beta x0.5 (1366 um RMS) while the
    # check on eq. 1 at nominal beta accepts it.
    from eha_hil.control.factory import make_controller
    from eha_hil.control.stability import (
        closed_loop_matrix,
        held_chamber_plant,
        spectral_radius,
    )

    plant_cfg = PlantConfig.preset("realistic")
    cfg = SimulationConfig(plant=plant_cfg)

    def worst_moving(preset, beta_scale):
        ctl = make_controller("eso", PRESETS[preset], 1000.0, cfg.g0, cfg.limits)
        plant = held_chamber_plant(plant_cfg, beta_scale)
        return max(spectral_radius(closed_loop_matrix(plant, m, TS, 0.0))
                   for m in ctl.linear_models() if "at rest" not in m.label)

    assert worst_moving("1khz-plus", 0.5) > 1.0
    assert worst_moving("1khz-plus", 1.0) < 1.0
    assert all(worst_moving("1khz", s) < 1.0 for s in (0.5, 1.0, 1.5))


def test_plus_preset_at_rest_is_its_rate_preset_and_drops_the_deadband_while_moving():
    plus, base = PRESETS["1khz-plus"].eso, PRESETS["1khz"].eso
    assert plus.in_position == base.in_position
    assert plus.innovation_deadband == base.innovation_deadband > 0.0
    ctl = ESOBacksteppingController(plus, G0, TS, UNLIMITED)
    ctl.reset(0.0)
    ctl.step(0.0, RefSample(0.0, 1e-3, 0.0, 0.0))
    assert ctl.observer.deadband == 0.0 and ctl.observer.rate_active
    ctl.step(0.0, RefSample(0.0, 0.0, 0.0, 0.0))
    assert ctl.observer.deadband == base.innovation_deadband and not ctl.observer.rate_active
    # the linearisation opens the band in either mode
    for _, frozen in ctl.check_points():
        with frozen:
            ctl.step(0.0, RefSample(0.0, 0.0, 0.0, 0.0))
            assert ctl.observer.deadband == 0.0


def test_default_preset_sine_meets_the_issue_bars_on_the_realistic_plant():
    # fourth round: flow and friction feedforward with the moving gains (a reversal at 3 s)
    third = _variant("third-round", k_moving=None, kd2_moving=None, friction=None,
                     flow_feedforward=0.0, deadband_slope_moving=0.0, cruise=None)
    before, _ = _with_preset(third, scenario="sine", duration=3.5)
    now = simulate(SimulationConfig(scenario="sine", duration=3.5, gains="1khz"))
    (rms_b, max_b), (rms, max_e) = before.tracking(), now.tracking()
    assert rms < 6e-6 and max_e < 25e-6
    assert rms < 0.4 * rms_b and max_e < 0.6 * max_b


def test_moving_gains_apply_only_while_the_reference_moves():
    g = PRESETS["1khz"].eso
    assert g.k_moving is not None and g.k_moving < g.k1
    assert PRESETS["paper"].eso.k_moving is None and PRESETS["1khz-basic"].eso.k_moving is None
    xhat = (1e-4, 0.0, 0.0, 0.0)          # 100 um off: outside the in-position window

    def command(gains, ref):
        ctl = ESOBacksteppingController(gains, G0, TS, UNLIMITED)
        ctl.reset(0.0)
        return ctl.law(xhat, ref)[0]

    plain = dataclasses.replace(g, k_moving=None)
    at_rest = RefSample(0.0, 0.0, 0.0, 0.0)
    moving = RefSample(0.0, 1e-9, 0.0, 0.0)   # a crawl: the gains switch, the law hardly moves
    assert command(g, at_rest) == pytest.approx(command(plain, at_rest))
    assert abs(command(g, moving)) < 0.9 * abs(command(plain, moving))


def test_fifth_round_quiets_the_sine_command_at_equal_tracking():
    # the fourth round's default: plant-spec's friction band at twice its force, a hard band
    fourth = _variant("fourth-round", friction=FrictionFeedforward(a0=60.0, a1=40.0),
                      deadband_slope_moving=0.0, cruise=None)
    _, before = _with_preset(fourth, scenario="sine", duration=3.5)
    # the fifth round's default (the sixth's cruise bandwidth: tests/test_control_cruise.py)
    _, now = _with_preset(_variant("fifth-round", cruise=None), scenario="sine", duration=3.5)
    assert now["command_hf_rms_rad_s"] < 0.9 * before["command_hf_rms_rad_s"]
    assert now["max_error_m"] < 25e-6 and now["rms_error_m"] < 1.1 * before["rms_error_m"]
