"""Backstepping law, nonlinear damping, PID, limits; closed-loop error bounds on short runs."""

import dataclasses
import math

import numpy as np
import pytest

from eha_hil.control.backstepping import ESOBacksteppingController, ESOGains
from eha_hil.control.gains import PRESETS, design_for_rate
from eha_hil.control.limits import UNLIMITED, CommandLimits
from eha_hil.control.pid import PIDController, PIDGains
from eha_hil.control.references import RefSample, Sine
from eha_hil.simulation import SimulationConfig, simulate
from sim_target.plant import PlantConfig

G0 = 24.69


def test_damping_readings_and_cap():
    g = ESOGains(kd1=100.0, kd2=100.0, nu1=1.0, nu2=1.0)
    assert g.damping_gain(0.0, 0.0) == pytest.approx(200.0)
    assert g.damping_gain(0.0, 300.0) == pytest.approx(100 + 100 * math.sqrt(300**2 + 1))
    q = dataclasses.replace(g, damping="quadratic")
    assert q.damping_gain(0.5, 2.0) == pytest.approx(100 * 1.25 + 100 * 5.0)
    assert dataclasses.replace(g, damping="none").damping_gain(1.0, 1e3) == 0.0
    assert dataclasses.replace(g, kd_max=500.0).damping_gain(0.0, 300.0) == 500.0


def test_backstepping_error_dynamics_with_exact_states():
    """With exact states and d known, e3 decays as exp(-(k3 + kd) t) (analytic derivatives)."""
    gains = ESOGains(observer="discrete", wo=400.0, k1=30.0, k2=40.0, k3=50.0, kd1=0.0, kd2=0.0,
                     nu1=1.0, nu2=1.0)
    ctrl = ESOBacksteppingController(gains, G0, 1e-3, UNLIMITED)
    ref = Sine(amplitude=0.01, omega=3.0)
    d = -150.0
    x = np.array([0.0, 0.0, 0.0])   # e3(0) != 0 because x2d(0) = r'(0) != 0
    h = 1e-6

    def e3_of(x, t):
        r = ref.sample(t)
        k1, k2 = gains.k1, gains.k2
        e1 = x[0] - r.x
        e2 = x[1] - (-k1 * e1 + r.dx)
        return x[2] - (-k2 * e2 + (-k1 * (x[1] - r.dx) + r.ddx))

    e3_0 = e3_of(x, 0.0)
    t = 0.0
    for _ in range(20000):  # 20 ms with the law evaluated continuously (every micro-step)
        u, _ = ctrl.law(np.array([*x, d]), ref.sample(t))
        x = x + h * np.array([x[1], x[2], G0 * u + d])
        t += h
    assert e3_of(x, t) == pytest.approx(e3_0 * math.exp(-gains.k3 * t), rel=2e-3)


def test_saturated_command_is_what_the_observer_sees():
    preset = PRESETS["1khz"]
    ctrl = ESOBacksteppingController(preset.eso, G0, 1e-3, CommandLimits(w_max=50.0))
    ctrl.reset(0.0)
    u = ctrl.step(0.0, RefSample(0.01, 0.0, 0.0, 0.0))   # 10 mm error: far beyond the limit
    assert abs(ctrl.unlimited_command) > 50.0
    assert u == 50.0 and ctrl.observer.last_command == 50.0


def test_slew_limit():
    lim = CommandLimits(w_max=300.0, slew_max=1e4)
    assert lim.apply(100.0, 0.0, 1e-3) == 10.0
    assert lim.apply(-100.0, 5.0, 1e-3) == -5.0
    assert lim.apply(400.0, 295.0, 1e-3) == 300.0


def test_pid_velocity_filter_and_anti_windup():
    ts = 1e-3
    pid = PIDController(PIDGains(kP=0.0, kI=0.0, kD=1.0, kff=0.0, velocity_cutoff_hz=50.0), ts,
                        UNLIMITED)
    pid.reset(0.0)
    for k in range(1, 200):                     # ramp at 0.02 m/s
        u = pid.step(0.02 * k * ts, RefSample(0.0, 0.0, 0.0, 0.0))
    assert pid.velocity == pytest.approx(0.02, rel=1e-6)
    assert u == pytest.approx(-0.02, rel=1e-6)
    # Anti-windup: a large error held while saturated does not charge the integrator.
    pid = PIDController(PIDGains(), ts, CommandLimits(w_max=10.0))
    pid.reset(0.0)
    for _ in range(1000):
        assert pid.step(0.0, RefSample(0.05, 0.0, 0.0, 0.0)) == 10.0
    assert pid.integral == 0.0
    # ... so the command leaves saturation as soon as the error allows it
    assert pid.step(0.0, RefSample(0.001, 0.0, 0.0, 0.0)) == pytest.approx(5.0, rel=1e-3)


def test_design_rule():
    p1, p2 = design_for_rate(1000.0), design_for_rate(2000.0)
    for p, fs in ((p1, 1000.0), (p2, 2000.0)):
        assert p.eso.wo == 450.0 and p.eso.k1 == p.eso.k2 == p.eso.k3 == pytest.approx(80.0)
        assert p.eso.observer == "discrete" and p.eso.limited_damping_rest
    # the e3 loop at the cap: 0.65 of the rate, and no more than 1080/s (the command limits)
    assert (p1.eso.k3 + p1.eso.kd_max) / 1000.0 == pytest.approx(0.65)
    assert p2.eso.k3 + p2.eso.kd_max == pytest.approx(1080.0)
    assert design_for_rate(500.0).eso.wo == pytest.approx(225.0)   # wo*Ts capped at 0.45


def _run(**kw):
    plant = kw.pop("plant", "realistic")
    return simulate(SimulationConfig(plant=PlantConfig.preset(plant), **kw))


@pytest.mark.parametrize("plant, bound", [("paper", 25e-6), ("realistic", 40e-6)])
def test_1khz_sine_error_bound_and_pid_far_behind(plant, bound):
    eso = _run(plant=plant, scenario="sine", duration=3.0)
    pid = _run(plant=plant, scenario="sine", duration=3.0, controller="pid")
    rms_eso, _ = eso.tracking()
    rms_pid, _ = pid.tracking()
    assert rms_eso < bound
    assert rms_pid > 50 * rms_eso


@pytest.mark.parametrize("plant", ["paper", "realistic"])
def test_1khz_step_settles_without_limit_cycle(plant):
    r = _run(plant=plant, scenario="step")
    steps = r.steps()
    assert len(steps) == 3
    for step in steps:
        assert step.settling_time_s is not None and step.settling_time_s <= 0.3
        assert step.overshoot_pct <= 20.0
        assert step.steady_state_error_m <= 5e-6
        settled = (r.t > step.t_start + step.settling_time_s) & (r.t < step.t_start + 3.0)
        assert np.max(np.abs(r.command[settled])) < 0.1 * r.config.limits.w_max


@pytest.mark.parametrize("plant", ["paper", "realistic"])
def test_jerk_limited_step_overshoots_less(plant):
    plain = _run(plant=plant, scenario="step", duration=2.5).steps()[0]
    shaped = _run(plant=plant, scenario="step", duration=2.5, jerk_limited=True).steps()[0]
    assert shaped.overshoot_pct < 0.8 * plain.overshoot_pct
    assert shaped.settling_time_s is not None and shaped.settling_time_s <= 0.3


def test_runs_are_deterministic_with_noise():
    a = _run(duration=1.0, plant="realistic")
    cfg = dataclasses.replace(a.config, plant=dataclasses.replace(a.config.plant,
                                                                  encoder_noise=1e-6))
    b1, b2 = simulate(cfg), simulate(cfg)
    assert np.array_equal(b1.command, b2.command)
    assert not np.array_equal(a.command, b1.command)
