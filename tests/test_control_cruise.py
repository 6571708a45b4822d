"""Issue 12, sixth round: the observer's bandwidth scheduled on the reference (``cruise``)."""

import dataclasses
import math

import numpy as np
import pytest

from eha_hil.config import ConfigError
from eha_hil.control.backstepping import CruiseBandwidth, ESOBacksteppingController
from eha_hil.control.eso import DiscreteESO
from eha_hil.control.factory import make_controller
from eha_hil.control.gains import MOVING_CRUISE, PRESETS, GainPreset
from eha_hil.control.limits import UNLIMITED
from eha_hil.control.references import RefSample
from eha_hil.control.stability import (
    closed_loop_matrix,
    hydraulic_plant,
    spectral_radius,
)
from eha_hil.simulation import SimulationConfig, simulate
from sim_target.plant import EHAPlant, PlantConfig

G0 = 24.69
TS = 1e-3


def _variant(name: str, base: str = "1khz", **eso) -> GainPreset:
    p = PRESETS[base]
    return dataclasses.replace(p, name=name, eso=dataclasses.replace(p.eso, **eso))


def _summary(preset: GainPreset, **cfg) -> dict:
    PRESETS[preset.name] = preset
    try:
        return simulate(SimulationConfig(gains=preset.name, **cfg)).summary()
    finally:
        del PRESETS[preset.name]


def _char_poly(eso: DiscreteESO) -> np.ndarray:
    """Characteristic polynomial of the error dynamics with the gain in use."""
    f = (np.eye(eso.n) - np.outer(eso._l, np.eye(1, eso.n)[0])) @ eso.phi
    return np.poly(f)


def test_blend_changes_the_observer_gain_and_not_its_estimate():
    eso = DiscreteESO(G0, 450.0, TS, deadband=0.5e-6)
    eso.set_cruise_bandwidth(300.0)
    eso.reset(0.0, 4.0)
    for k in range(20):
        eso.update(1e-6 * (k % 3))
        eso.commit(4.0 + 0.1 * k)
    estimate, at_sample = eso.xhat, eso._xs
    full = _char_poly(eso)
    eso.use_blend(1.0)
    assert eso.xhat == estimate and eso._xs == at_sample      # no bump: only the gain moved
    cruise = _char_poly(eso)
    np.testing.assert_allclose(full, np.poly([math.exp(-450.0 * TS)] * 4), atol=1e-9)
    np.testing.assert_allclose(cruise, np.poly([math.exp(-300.0 * TS)] * 4), atol=1e-9)
    eso.use_blend(0.5)   # the polynomial is affine in the gain: half way between the two
    np.testing.assert_allclose(_char_poly(eso), 0.5 * (full + cruise), atol=1e-9)
    assert max(abs(np.roots(_char_poly(eso)))) < 1.0
    with pytest.raises(ValueError, match="four-state"):
        DiscreteESO(G0, 450.0, TS, disturbance_rate=True).set_cruise_bandwidth(300.0)


def test_cruise_share_needs_speed_and_a_small_error():
    c = MOVING_CRUISE
    assert c.share(0.0, 0.0) == 0.0 and c.share(c.speed_full, 0.0) == 0.0
    assert c.share(c.speed_cruise, 0.0) == 1.0 == c.share(-0.02, -c.error_cruise)
    assert c.share(0.5 * (c.speed_full + c.speed_cruise), 0.0) == pytest.approx(0.5)
    assert c.share(0.02, 0.5 * (c.error_cruise + c.error_full)) == pytest.approx(0.5)
    assert c.share(0.02, c.error_full) == 0.0 == c.share(-0.02, -1e-3)
    for bad in (dict(speed_full=7e-3), dict(error_cruise=20e-6), dict(wo=0.0),
                dict(dwell=-1.0)):
        with pytest.raises(ConfigError, match="cruise"):
            dataclasses.replace(c, **bad)
    with pytest.raises(ConfigError, match="cruise"):
        dataclasses.replace(PRESETS["1khz-plus"].eso, cruise=c)   # the rate state: not there
    assert PRESETS["paper"].eso.cruise is None and PRESETS["1khz-basic"].eso.cruise is None


def test_controller_blends_no_faster_than_the_dwell_and_back_at_once():
    gains = PRESETS["1khz"].eso
    ctl = ESOBacksteppingController(gains, G0, TS, UNLIMITED)
    ctl.reset(0.0)
    gate = ctl.observer.innovation_full
    assert gate == gains.cruise.innovation_full
    # a reference at speed, the piston on it (the observer's prediction does not know the
    # plant: the gate off for this part)
    ctl.observer.innovation_full = math.inf
    k = 0

    def on_the_reference(speed):
        nonlocal k
        k += 1
        x = 0.02 * k * TS
        ctl.step(x, RefSample(x, speed, 0.0, 0.0))
        return ctl.observer.blend

    periods = round(gains.cruise.dwell / TS)
    blends = [on_the_reference(0.02) for _ in range(periods + 3)]
    np.testing.assert_allclose(blends[:periods], np.arange(1, periods + 1) / periods)
    assert blends[-1] == 1.0
    assert on_the_reference(0.0) == 0.0             # the reference stops: the full gain at once
    assert [on_the_reference(0.02) for _ in range(periods)][-1] == pytest.approx(1.0)
    ctl.observer.innovation_full = gate
    # a sample 50 um off (a frozen reading on the move, a blocked piston): the full gain for
    # that very update, and the share starts again from 0
    estimate = np.array(ctl.observer.xhat)
    ctl.observer.update(float(estimate[0]) + 50e-6)
    assert ctl.observer.blend == 0.0
    ctl.reset(0.0)
    assert ctl.observer.blend == 0.0


def test_check_probes_the_loop_at_the_cruise_bandwidth_and_half_way():
    cfg = SimulationConfig(plant=PlantConfig.preset("realistic"))
    plant = hydraulic_plant(*EHAPlant(cfg.plant).linearise(0.0))

    def moving_radii(preset, share):
        ctl = make_controller("eso", preset, 1000.0, cfg.g0, cfg.limits)
        label = ", moving" if share in (None, 0) else f", moving, cruise share {share:g}"
        return [spectral_radius(closed_loop_matrix(plant, m, TS, 0.0))
                for m in ctl.linear_models() if m.label.endswith(label)]

    default = PRESETS["1khz"]
    no_cruise = _variant("no-cruise", cruise=None)
    at_cruise_wo = _variant("at-300", wo=MOVING_CRUISE.wo, cruise=None)
    np.testing.assert_allclose(moving_radii(default, 0), moving_radii(no_cruise, None))
    np.testing.assert_allclose(moving_radii(default, 1), moving_radii(at_cruise_wo, None))
    assert len(moving_radii(default, 0.5)) == len(moving_radii(default, 1)) > 0
    assert moving_radii(default, 0.5) != moving_radii(default, 1)


def test_cruise_quiets_the_sine_command_and_keeps_the_reversal():
    # a reversal at 3 s; the fifth round's default is the same without the cruise bandwidth
    fifth = _summary(_variant("fifth-round", cruise=None), scenario="sine", duration=3.5)
    now = simulate(SimulationConfig(scenario="sine", duration=3.5, gains="1khz")).summary()
    assert now["command_hf_rms_rad_s"] < 0.7 and fifth["command_hf_rms_rad_s"] > 1.0
    assert now["max_error_m"] < 25e-6 and now["rms_error_m"] < 1.15 * fifth["rms_error_m"]


def test_the_estimated_error_keeps_the_full_bandwidth_in_the_unloaded_stick_slip():
    # keyed on the speed alone the unloaded plant's stick-slip after each reversal doubles
    unloaded = dict(scenario="sine", duration=3.5, plant=PlantConfig.preset("realistic", FL=0.0))
    speed_only = dataclasses.replace(MOVING_CRUISE, error_cruise=1.0, error_full=2.0,
                                     innovation_full=1.0)
    blind = _summary(_variant("speed-only", cruise=speed_only), **unloaded)
    now = simulate(SimulationConfig(gains="1khz", **unloaded)).summary()
    assert now["rms_error_m"] < 30e-6 and blind["rms_error_m"] > 1.5 * now["rms_error_m"]


@pytest.mark.parametrize("rate", [1000.0, 2000.0])
def test_cruise_is_in_both_rate_presets_with_the_same_schedule(rate):
    g = PRESETS[f"{rate / 1000:g}khz"].eso
    assert g.cruise == MOVING_CRUISE and g.cruise.wo < g.wo
    assert isinstance(g.cruise, CruiseBandwidth)


def test_soft_band_at_rest_ends_the_start_transient_of_the_hold():
    # the realistic plant's start (chamber B from 2 MPa to the 1 MPa charge pressure) is what
    # the hold's figure is made of: started at the charge pressure there is nothing to hold
    # (the window's damping at the rule's cap: the sixth round's figures; the seventh round's
    # cap in tests/test_control_noload.py)
    ip = dataclasses.replace(PRESETS["1khz"].eso.in_position, kd_max=None)
    hard = _summary(_variant("hard-band-at-rest", deadband_slope_rest=0.0, in_position=ip),
                    scenario="hold", duration=4.0)
    now = _summary(_variant("rule-kd-cap", in_position=ip), scenario="hold", duration=4.0)
    settled = _summary(_variant("rule-kd-cap", in_position=ip), scenario="hold", duration=4.0,
                       plant=PlantConfig.preset("realistic", PB0=1.0e6))
    assert hard["position_pp_m"] > 2e-6 > 1e-6 > now["position_pp_m"]
    assert settled["position_pp_m"] < 0.1e-6
