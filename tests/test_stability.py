"""The stability check: its composition on known loops, its verdicts, agreement with simulation."""

import math

import numpy as np
import pytest

from eha_hil.control.base import DiscreteLinearModel
from eha_hil.control.factory import UnstableLoopError
from eha_hil.control.gains import PRESETS
from eha_hil.control.limits import UNLIMITED
from eha_hil.control.stability import LinearPlant, closed_loop_matrix, spectral_radius
from eha_hil.simulation import SimulationConfig, simulate
from sim_target.plant import PlantConfig


def _integrator():
    return LinearPlant(np.zeros((1, 1)), np.ones((1, 1)), np.ones((1, 1)), "integrator")


def _gain(k):
    # u[k] = -k*y[k]; one dummy controller state
    return DiscreteLinearModel(np.zeros((1, 1)), np.zeros(1), np.zeros(1), -k, "P")


def test_closed_loop_of_an_integrator_without_delay():
    ts, k = 1e-3, 300.0
    m = closed_loop_matrix(_integrator(), _gain(k), ts, 0.0)
    assert spectral_radius(m) == pytest.approx(abs(1 - k * ts))


def test_closed_loop_of_an_integrator_with_a_one_sample_delay():
    ts, k = 1e-3, 300.0
    m = closed_loop_matrix(_integrator(), _gain(k), ts, ts)
    # x[k+1] = x[k] - k*Ts*x[k-1]: roots of z^2 - z + k*Ts
    expected = max(abs(np.roots([1.0, -1.0, k * ts])))
    assert spectral_radius(m) == pytest.approx(expected)
    # half a sample: x[k+1] = x - kTs/2 x[k] - kTs/2 x[k-1]
    m = closed_loop_matrix(_integrator(), _gain(k), ts, ts / 2)
    expected = max(abs(np.roots([1.0, -(1 - k * ts / 2), k * ts / 2])))
    assert spectral_radius(m) == pytest.approx(expected)


def _cfg(**kw):
    kw.setdefault("plant", PlantConfig.preset("paper"))
    return SimulationConfig(**kw)


def test_refuses_paper_gains_at_1khz_and_names_a_preset_that_works():
    with pytest.raises(UnstableLoopError) as err:
        _cfg(gains="paper", rate_hz=1000.0).stability()
    msg = str(err.value)
    assert "spectral radius" in msg and "--gains 1khz" in msg
    assert err.value.report.spectral_radius > 1.5


@pytest.mark.slow      # 10 s: the check's points at 100 kHz
def test_paper_gains_even_at_100khz_need_the_delay_below_one_sample():
    # kd reaches 1e5 at |d| = 1000 m/s^3: kd*Ts = 1 with a one-sample delay is past the edge.
    with pytest.raises(UnstableLoopError):
        _cfg(gains="paper", rate_hz=1e5, delay=1e-5,
             plant=PlantConfig.preset("paper", step_hz=1e5)).stability()


@pytest.mark.parametrize("preset, rate, delay_periods", [
    ("1khz", 1000.0, 0.0), ("1khz", 1000.0, 0.5), ("1khz", 1000.0, 1.0),
    ("2khz", 2000.0, 0.0), ("2khz", 2000.0, 0.5), ("2khz", 2000.0, 1.0),
    ("paper", 1e5, 0.0), ("paper", 1e5, 0.5)])
def test_accepts_the_presets_at_their_rates(preset, rate, delay_periods):
    for controller in ("eso", "pid"):
        report = _cfg(gains=preset, rate_hz=rate, delay=delay_periods / rate,
                      controller=controller,
                      plant=PlantConfig.preset("paper", step_hz=max(rate, 1e4))).stability()
        assert report.stable


def test_refused_configuration_diverges_in_simulation_and_accepted_one_does_not():
    bad = _cfg(gains="paper", rate_hz=1000.0, check=False, limits=UNLIMITED, duration=0.5)
    r = simulate(bad)
    assert not r.stability.stable
    assert r.diverged_at is not None and r.diverged_at < 0.5
    good = simulate(_cfg(gains="1khz", rate_hz=1000.0, limits=UNLIMITED, duration=0.5))
    assert good.diverged_at is None


def test_check_covers_the_whole_range_of_the_damping_gain():
    from eha_hil.control.backstepping import ESOBacksteppingController

    eso = PRESETS["1khz"].eso
    ctrl = ESOBacksteppingController(eso, 24.69, 1e-3, UNLIMITED)
    labels = [label for label, _ in ctrl.linearisation_points()]
    kds = [float(label.split("=")[1].split(",")[0]) for label in labels]
    # the labels carry 4 significant digits
    assert min(kds) == pytest.approx(eso.damping_gain(0.0, 0.0), rel=1e-3)
    assert max(kds) == pytest.approx(eso.kd_max, rel=1e-3)
    assert not math.isinf(max(kds))


@pytest.mark.parametrize("preset, rate", [("1khz", 1000.0), ("2khz", 2000.0),
                                          ("2khz-basic", 2000.0)])
def test_rate_presets_come_to_rest_after_a_step_with_the_bulk_modulus_at_1_5(preset, rate):
    # The defect: kd2*|d| drove the damping to its cap while the command was at its limits, and
    # with the real input gain x1.5 the loop locked into +-300 rad/s, 730 um peak to peak.
    r = simulate(_cfg(gains=preset, rate_hz=rate, scenario="step", duration=2.5,
                      plant=PlantConfig.preset("paper", beta=1.5 * 1.8e9)))
    late = r.t >= 1.5
    assert np.ptp(r.xp[late]) < 50e-6         # 730 um before
    assert np.max(np.abs(r.command[late])) < 50.0


def test_large_signal_probe_refuses_the_limit_cycle_the_linearisation_misses():
    import dataclasses

    from eha_hil.control.factory import check_loop
    from eha_hil.control.stability import hydraulic_plant
    from sim_target.plant import EHAPlant

    base = PRESETS["2khz"]
    old = dataclasses.replace(base, name="old", eso=dataclasses.replace(
        base.eso, limited_damping_rest=False, kd_max=0.65 * 2000.0 - 80.0, kd2=1.22))
    cfg = _cfg(rate_hz=2000.0)
    hydraulic = hydraulic_plant(*EHAPlant(cfg.plant).linearise(0.0))
    for preset, expected in ((old, False), (base, True)):
        report = check_loop("eso", preset, 2000.0, cfg.g0, 0.0, cfg.limits, hydraulic)
        assert report.spectral_radius < 1.0           # the linearisation sees no difference
        assert report.stable is expected, report.summary()
    assert "limit cycle" in check_loop("eso", old, 2000.0, cfg.g0, 0.0, cfg.limits,
                                       hydraulic).summary()


def test_probe_covers_input_gain_and_delay_together():
    # The first rounds' 1 kHz design (e1 part of the damping at 3e4, d part at the cap by 1000
    # m/s^3) limit-cycled with the input gain x1.5 at half a period of delay; the probe varied
    # one thing at a time and passed it.
    import dataclasses

    from eha_hil.control.factory import check_loop
    from eha_hil.control.gains import DAMPING_D_AT_CAP, DAMPING_KD1
    from eha_hil.control.stability import hydraulic_plant
    from sim_target.plant import EHAPlant

    base = PRESETS["1khz"]
    old = dataclasses.replace(base, name="old", eso=dataclasses.replace(
        base.eso, kd1=DAMPING_KD1, kd2=base.eso.kd_max / DAMPING_D_AT_CAP))
    cfg = _cfg(rate_hz=1000.0)
    hydraulic = hydraulic_plant(*EHAPlant(cfg.plant).linearise(0.0))
    report = check_loop("eso", old, 1000.0, cfg.g0, 0.5e-3, cfg.limits, hydraulic)
    assert not report.stable and "input gain x1.5, delay 0.5 ms" in report.summary()
    assert check_loop("eso", base, 1000.0, cfg.g0, 0.5e-3, cfg.limits, hydraulic).stable


def test_default_1khz_comes_to_rest_with_the_bulk_modulus_at_1_5_and_half_a_period_of_delay():
    # eha-hil simulate --rate 1000 --plant paper --beta-scale 1.5 --delay 0.0005 --scenario step
    # ended in +-300 rad/s between the limits (steady-state errors 1763 / 554 / 407 um).
    r = simulate(_cfg(gains="1khz", rate_hz=1000.0, scenario="step", duration=2.5, delay=0.5e-3,
                      plant=PlantConfig.preset("paper", beta=1.5 * 1.8e9)))
    late = r.t >= 1.5
    assert np.ptp(r.xp[late]) < 50e-6
    assert np.max(np.abs(r.command[late])) < 50.0


def test_the_check_is_computed_once_per_configuration_and_keyed_on_its_values(monkeypatch):
    import dataclasses

    from eha_hil.control import factory
    from eha_hil.control.stability import hydraulic_plant
    from sim_target.plant import EHAPlant

    cfg = _cfg(rate_hz=1000.0)
    preset = PRESETS["1khz"]
    hydraulic = hydraulic_plant(*EHAPlant(cfg.plant).linearise(0.0))
    args = (1000.0, cfg.g0, 0.2e-3, cfg.limits)
    first = factory.check_loop("eso", preset, *args, hydraulic)
    # equal values, new objects: the same report, not a new check
    copy = hydraulic._replace(a=hydraulic.a.copy(), b=hydraulic.b.copy(), c=hydraulic.c.copy())
    assert factory.check_loop("eso", dataclasses.replace(preset), *args, copy) is first
    # any value that differs is another configuration: a plant of another bulk modulus, a gain
    stiffer = hydraulic_plant(*EHAPlant(dataclasses.replace(
        cfg.plant, beta=1.5 * cfg.plant.beta)).linearise(0.0))
    other_plant = factory.check_loop("eso", preset, *args, stiffer)
    assert other_plant is not first
    assert other_plant != first           # (its hydraulic points differ)
    weaker = dataclasses.replace(preset, eso=dataclasses.replace(preset.eso, kd_max=10.0))
    assert factory.check_loop("eso", weaker, *args, hydraulic) is not first
    # a configuration that cannot be a key (a list where a name should be) is checked each time
    odd = dataclasses.replace(preset, name=["1khz"])
    once, twice = (factory.check_loop("eso", odd, *args, hydraulic) for _ in range(2))
    assert once is not twice and once == twice == first
    # the probe's own settings are part of the key: changed, it is another check
    from eha_hil.control import stability

    monkeypatch.setattr(stability, "PROBE_DURATION", 0.5)
    shorter = factory.check_loop("eso", preset, *args, hydraulic)
    assert shorter is not first
    monkeypatch.undo()
    assert factory.check_loop("eso", preset, *args, hydraulic) is first
    # bounded: beyond its size the oldest entry goes, and is checked anew when asked again
    from eha_hil.memo import Memo

    monkeypatch.setattr(factory, "_CHECKED", Memo(1))
    again = factory.check_loop("eso", preset, *args, hydraulic)
    assert again is not first and again == first
    factory.check_loop("eso", weaker, *args, hydraulic)
    assert len(factory._CHECKED) == 1
    assert factory.check_loop("eso", preset, *args, hydraulic) is not again
