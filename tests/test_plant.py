"""The simulated EHA: equilibrium, balances, natural frequency, valves and limits, integration."""

import dataclasses
import math

import numpy as np
import pytest

from eha_hil.config import ConfigError
from sim_target import compiled as compiled_kernels
from sim_target.plant import EHAPlant, PlantConfig, PlantState


def test_g0_matches_plant_spec():
    assert PlantConfig().g0 == pytest.approx(24.69, abs=0.005)


@pytest.mark.parametrize("fidelity, pb0", [("paper", 2.0e6), ("realistic", 1.0e6)])
def test_resting_state_is_an_equilibrium_under_the_holding_command(fidelity, pb0):
    # Realistic: the low chamber sits at the charge pressure, else the check valve moves it.
    plant = EHAPlant(PlantConfig.preset(fidelity, PB0=pb0, tau_w=0.0))
    s = plant.initial_state()
    w = plant.holding_command(s)
    assert w == pytest.approx(plant.config.Cp * (s.PA - s.PB) / plant.config.Dp)
    dx, dv, dpa, dpb, _ = plant.derivative(s, w)
    assert dx == 0.0 and abs(dv) < 1e-9
    # pressures of several MPa: a rate below 1 Pa/s is equilibrium
    assert abs(dpa) < 1.0 and abs(dpb) < 1.0
    after = plant.advance(s, w, 1.0)
    assert abs(after.xp) < 1e-9 and abs(after.PA - s.PA) < 10.0


def test_paper_initial_pressures_balance_the_load():
    s = EHAPlant(PlantConfig.preset("paper")).initial_state()
    assert s.PA == pytest.approx(3.886e6, rel=1e-3)
    assert s.PB == 2.0e6


@pytest.mark.parametrize("fidelity", ["paper", "realistic"])
def test_flow_and_force_balance_at_a_moving_state(fidelity):
    plant = EHAPlant(PlantConfig.preset(fidelity))
    c = plant.config
    s = PlantState(xp=0.012, xv=0.02, PA=4.1e6, PB=1.3e6, wm=25.0)
    w = 30.0
    diag = plant.diagnostics(s, w)
    w_pump = s.wm if fidelity == "realistic" else w
    # Force balance: m*a = SA*PA - SB*PB - k*xp - b*xv - FL - Ff
    ff = (c.a0 + c.a1 * math.exp(-(s.xv / c.v0) ** 2)) * math.tanh(s.xv / c.v_sign) + c.a2 * s.xv
    assert diag.friction == pytest.approx(ff)
    assert c.m * diag.accel == pytest.approx(
        c.SA * s.PA - c.SB * s.PB - c.k * s.xp - c.b * s.xv - c.FL - ff)
    # Continuity: V/beta * dP = sum of flows into the chamber
    assert diag.q_pump == pytest.approx(c.Dp * w_pump)
    into_a = diag.q_pump - c.SA * s.xv - diag.q_leak + diag.q_cv_a - diag.q_relief_a
    into_b = -diag.q_pump + c.SB * s.xv + diag.q_leak + diag.q_cv_b - diag.q_relief_b
    assert diag.VA / c.beta * diag.dPA == pytest.approx(into_a)
    assert diag.VB / c.beta * diag.dPB == pytest.approx(into_b)
    if fidelity == "realistic":
        # PB < PA: B is the low chamber, and it alone is joined to the accumulator.
        assert diag.q_cv_b == pytest.approx(c.Kcv * (c.Pc - s.PB), rel=1e-6)
        assert abs(diag.q_cv_a) < 1e-20
    else:
        assert diag.q_cv_a == diag.q_cv_b == 0.0


def test_disturbance_is_jerk_minus_nominal_input():
    plant = EHAPlant(PlantConfig.preset("paper"))
    s = PlantState(0.0, 0.01, 4.0e6, 1.5e6, 0.0)
    diag = plant.diagnostics(s, 10.0, g0=20.0)
    assert diag.disturbance == pytest.approx(diag.jerk - 200.0)
    # The analytic jerk agrees with a finite difference of the acceleration along the flow.
    h = 1e-7
    ahead = plant.step(s, 10.0, h)
    fd = (plant.diagnostics(ahead, 10.0).accel - diag.accel) / h
    assert fd == pytest.approx(diag.jerk, rel=1e-3)


def test_hydraulic_natural_frequency_against_closed_form():
    cfg = PlantConfig.preset("paper")
    plant = EHAPlant(cfg)
    a, _, _ = plant.linearise()
    eig = np.linalg.eigvals(a)
    oscillatory = eig[np.abs(eig.imag) > 1.0]
    assert oscillatory.size == 2
    # the closed form: sqrt((beta*(SA^2/VA0 + SB^2/VB0) + k)/m) = 140.3 rad/s
    wn = math.sqrt((cfg.beta * (cfg.SA**2 / cfg.VA0 + cfg.SB**2 / cfg.VB0) + cfg.k) / cfg.m)
    assert cfg.hydraulic_natural_frequency() == pytest.approx(wn)
    assert wn == pytest.approx(140.3, abs=0.1)
    assert abs(oscillatory[0]) == pytest.approx(wn, rel=0.01)
    # and the nonlinear integration rings at the linearised damped frequency
    quiet = dataclasses.replace(cfg, a0=0.0, a1=0.0, Cp=0.0, b=0.0, a2=0.0)
    ringing = EHAPlant(quiet)
    s = ringing.initial_state()
    s = s._replace(PA=s.PA + 2e4)
    xs = []
    for _ in range(4000):                     # 0.4 s: about nine periods
        s = ringing.step(s, 0.0, 1e-4)
        xs.append(s.xv)
    xs = np.array(xs)
    crossings = np.nonzero(np.diff(np.sign(xs[1:])) != 0)[0]
    assert crossings.size > 10
    period = 2 * np.mean(np.diff(crossings)) * 1e-4
    wn_quiet = quiet.hydraulic_natural_frequency()
    assert 2 * math.pi / period == pytest.approx(wn_quiet, rel=0.01)


def test_check_valve_brings_the_low_chamber_to_charge_pressure():
    plant = EHAPlant(PlantConfig.preset("realistic"))
    s = plant.initial_state()                 # PB = 2 MPa, above Pc = 1 MPa
    s = plant.advance(s, 0.0, 0.01)
    assert s.PB == pytest.approx(plant.config.Pc, rel=0.01)


@pytest.mark.parametrize("relief, bound", [(25e6, 25.5e6), (1e9, None)])
def test_relief_valves_cap_the_pressure_against_the_end_stop(relief, bound):
    plant = EHAPlant(PlantConfig.preset("realistic", P_relief=relief))
    s = plant.initial_state()._replace(xp=0.0999)
    peak = 0.0
    for _ in range(500):                      # 50 ms at full speed into the end stop
        s = plant.advance(s, 300.0, 1e-4)
        peak = max(peak, s.PA)
    assert s.xp < plant.config.xp_lim + 0.001    # the end stop holds the piston
    if bound is None:
        assert peak > 40e6                    # without relief the pump keeps pressing
    else:
        assert 24e6 < peak < bound


def test_no_chamber_below_vacuum_in_the_realistic_plant_but_in_the_paper_one():
    mins = {}
    for fidelity in ("realistic", "paper"):
        plant = EHAPlant(PlantConfig.preset(fidelity, Kcv=1e-13))  # a weak charge circuit
        s = plant.initial_state()
        low = math.inf
        for _ in range(1000):
            s = plant.advance(s, 200.0, 1e-4)
            low = min(low, s.PA, s.PB)
        mins[fidelity] = low
    assert mins["realistic"] >= 0.0
    assert mins["paper"] < -1e6


def test_motor_limit_and_lag_in_the_realistic_drive():
    plant = EHAPlant(PlantConfig.preset("realistic"))
    s = plant.initial_state()
    s = plant.advance(s, 1000.0, 0.001)                # one time constant
    assert s.wm == pytest.approx(300.0 * (1 - math.exp(-1)), rel=1e-3)
    s = plant.advance(s, 1000.0, 0.02)
    assert s.wm == pytest.approx(300.0, rel=1e-6)


def test_rk4_at_10khz_agrees_with_100khz():
    plant = EHAPlant(PlantConfig.preset("realistic"))
    coarse = fine = plant.initial_state()
    for k in range(500):
        w = 40.0 * math.sin(2 * math.pi * 2.0 * k * 1e-3)
        coarse = plant.advance(coarse, w, 1e-3)
        fine = EHAPlant(dataclasses.replace(plant.config, step_hz=100_000)).advance(fine, w, 1e-3)
    assert abs(coarse.xp - fine.xp) < 1e-7
    assert abs(coarse.PA - fine.PA) < 1e3


def test_config_refuses_bad_values_by_name():
    with pytest.raises(ConfigError, match="^beta: must be a finite number > 0"):
        PlantConfig(beta=-1.0)
    with pytest.raises(ConfigError, match="^fidelity:"):
        PlantConfig(fidelity="ideal")
    with pytest.raises(ConfigError, match="^VA0: chamber A empties"):
        PlantConfig(VA0=1e-6)
    with pytest.raises(ConfigError, match=r"^plant\.bta: unknown key"):
        PlantConfig.from_mapping({"bta": 1.0})
    with pytest.raises(ConfigError, match=r"^plant\.m: must be a number"):
        PlantConfig.from_mapping({"m": "heavy"})
    cfg = PlantConfig.from_mapping({"fidelity": "paper", "beta": 1.5e9})
    assert cfg.beta == 1.5e9 and cfg.encoder_resolution == 0.0


def _reference_advance(plant, state, w, duration, load=None):
    n = max(1, math.ceil(duration / plant.h_max - 1e-9))
    for _ in range(n):
        state = plant.step_reference(state, w, duration / n, load)
    return state


@pytest.mark.parametrize("compiled", [False, pytest.param(True, marks=pytest.mark.skipif(
    not compiled_kernels.available(), reason="numba not installed (pip install 'eha-hil[fast]')"))],
    ids=["python", "numba"])
@pytest.mark.parametrize("fidelity", ["realistic", "paper"])
def test_compiled_kernel_equals_the_readable_rk4_to_the_last_bit(fidelity, compiled):
    """Random states across the stroke, pressures from cavitation to relief, end stops, loads:
    the kernel behind step/advance, generated Python or numba, gives exactly the numbers of
    _derivative_*/_rk4."""
    rng = np.random.Generator(np.random.PCG64(7))
    variants = [PlantConfig.preset(fidelity)]
    if fidelity == "realistic":
        variants.append(PlantConfig.preset(fidelity, tau_w=0.0))
    compared = 0
    for cfg in variants:
        plant = EHAPlant(cfg, compiled=compiled)
        assert plant.compiled is compiled
        for _ in range(150):
            state = PlantState(rng.uniform(-0.104, 0.104), rng.uniform(-0.3, 0.3),
                               rng.uniform(-1e5, 27e6), rng.uniform(-1e5, 27e6),
                               rng.uniform(-300, 300))
            w = float(rng.uniform(-400, 400))
            load = None if rng.random() < 0.5 else float(rng.uniform(-2000, 2000))
            h = float(rng.choice([1e-5, 1e-4, 3.3e-4]))
            assert plant.step(state, w, h, load) == plant.step_reference(state, w, h, load)
            assert plant.advance(state, w, 1e-3, load) == _reference_advance(plant, state, w,
                                                                             1e-3, load)
            compared += 1
    assert compared == 150 * len(variants)


needs_numba = pytest.mark.skipif(not compiled_kernels.available(),
                                 reason="numba not installed (pip install 'eha-hil[fast]')")


@needs_numba
def test_numba_and_python_plants_give_the_same_trajectory_with_the_same_arguments():
    """A drive-like sequence: whole milliseconds and fractions, integer commands and loads (the
    compiled kernel has one signature: ints are converted, not refused)."""
    cfg = PlantConfig.preset("realistic")
    fast, ref = EHAPlant(cfg, compiled=True), EHAPlant(cfg, compiled=False)
    a = b = fast.initial_state()
    for k in range(400):
        w = 0 if k % 50 == 0 else 120.0 * math.sin(k * 0.03)
        load = 500 if k > 200 else None
        a, b = fast.advance(a, w, 1e-3, load), ref.advance(b, w, 1e-3, load)
        a, b = fast.advance(a, w, 3.7e-4), ref.advance(b, w, 3.7e-4)
    assert a == b and a.xp != cfg.xp0


def test_pure_python_is_chosen_by_the_environment(monkeypatch):
    monkeypatch.setenv(compiled_kernels.ENV_PURE_PYTHON, "1")
    assert not compiled_kernels.available()
    assert EHAPlant(PlantConfig.preset("paper")).compiled is False


@pytest.mark.parametrize("cfg", [PlantConfig.preset("paper"), PlantConfig.preset("realistic"),
                                 PlantConfig.preset("realistic", tau_w=0.0)],
                         ids=["paper", "realistic", "realistic-ideal-motor"])
def test_truth_over_a_record_equals_diagnostics_at_each_state(cfg):
    """Across the stroke and beyond the end stops, cavitation to relief, commands beyond the
    motor limit: the vectorised truth gives diagnostics' numbers (numpy's exp and tanh may
    differ from math's in the last bit)."""
    rng = np.random.Generator(np.random.PCG64(11))
    plant = EHAPlant(cfg)
    n = 400
    xp, xv = rng.uniform(-0.104, 0.104, n), rng.uniform(-0.3, 0.3, n)
    pa, pb = rng.uniform(-1e5, 27e6, n), rng.uniform(-1e5, 27e6, n)
    wm, w = rng.uniform(-300, 300, n), rng.uniform(-400, 400, n)
    accel, dist = plant.truth(xp, xv, pa, pb, wm, w, g0=20.0)
    for k in range(n):
        d = plant.diagnostics(PlantState(xp[k], xv[k], pa[k], pb[k], wm[k]), float(w[k]), g0=20.0)
        assert accel[k] == pytest.approx(d.accel, rel=1e-12, abs=1e-9)
        assert dist[k] == pytest.approx(d.disturbance, rel=1e-12, abs=1e-6)
    assert np.ptp(dist) > 1.0
