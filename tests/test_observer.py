"""The extended state observer: pole locations, convergence, known steady-state errors."""

import math

import numpy as np
import pytest

from eha_hil.control.discretise import integrator_chain, zoh_delayed
from eha_hil.control.eso import DiscreteESO, make_observer, paper_gains

G0 = 24.69


def test_paper_gains_are_table_1():
    l1, l2, l3, l4 = paper_gains(400 * math.pi)
    assert l1 == pytest.approx(5.0265e3, rel=1e-4)
    assert l2 == pytest.approx(9.4748e6, rel=1e-4)
    assert l3 == pytest.approx(7.9376e9, rel=1e-4)
    assert l4 == pytest.approx(2.4937e12, rel=1e-4)


@pytest.mark.parametrize("form", ["discrete", "continuous"])
@pytest.mark.parametrize("rate, wo, delay_periods", [(1000, 450, 0.0), (1000, 450, 0.5),
                                                     (2000, 450, 1.0), (1000, 300, 0.25)])
def test_error_poles_sit_at_the_image_of_minus_wo(form, rate, wo, delay_periods):
    ts = 1.0 / rate
    obs = make_observer(G0, wo, ts, delay_periods * ts, form)
    # Repeated eigenvalues are ill-conditioned: compare the characteristic polynomial instead.
    target = np.poly([math.exp(-wo * ts)] * 4)
    assert np.allclose(np.poly(obs.f), target, atol=1e-9)


def _chain_truth(ts, n, u_of_k, d_of_t, delay=0.0, substeps=50):
    """True [x1, x2, x3] of dx3 = g0*u + d with u delayed and held, integrated finely."""
    x = np.zeros(3)
    out = []
    hist = []
    for k in range(n):
        out.append(x.copy())
        hist.append(u_of_k(k))
        h = ts / substeps
        for j in range(substeps):
            t = k * ts + j * h
            idx = math.floor((t - delay) / ts + 1e-9)
            u = hist[idx] if idx >= 0 else 0.0
            acc_rate = G0 * u + d_of_t(t + 0.5 * h)
            # exact for a constant jerk over the substep
            x = np.array([x[0] + h * x[1] + h * h / 2 * x[2] + h**3 / 6 * acc_rate,
                          x[1] + h * x[2] + h * h / 2 * acc_rate,
                          x[2] + h * acc_rate])
    return np.array(out), hist


@pytest.mark.parametrize("delay_periods", [0.0, 0.5, 1.0])
def test_discrete_observer_converges_to_states_and_a_constant_disturbance(delay_periods):
    ts, wo, d = 1e-3, 450.0, -300.0
    n = 200
    truth, hist = _chain_truth(ts, n, lambda k: 5.0 * math.sin(0.05 * k), lambda t: d,
                               delay=delay_periods * ts)
    obs = make_observer(G0, wo, ts, delay_periods * ts, "discrete")
    obs.reset(0.0)
    for k in range(n):
        xhat = obs.update(truth[k, 0])
        obs.commit(hist[k])
    assert xhat[0] == pytest.approx(truth[-1, 0], abs=1e-12)
    assert xhat[1] == pytest.approx(truth[-1, 1], abs=1e-8)
    assert xhat[2] == pytest.approx(truth[-1, 2], abs=1e-4)
    assert xhat[3] == pytest.approx(d, rel=1e-4)


def test_continuous_observer_shows_the_closed_form_ramp_lag():
    """For a ramp d, the error settles at x~1 = r/l4, x~3 = l2 r/l4, d~ = l3 r/l4."""
    ts, wo, rate = 1e-5, 400 * math.pi, 2000.0
    l1, l2, l3, l4 = paper_gains(wo)
    a, b = integrator_chain(4, 2)
    a[3, :] = 0.0
    obs = make_observer(G0, wo, ts, 0.0, "continuous")
    obs.reset(0.0)
    # true plant: x4 = d ramps; integrate the chain exactly with expm over each step
    aug_a = np.eye(4, k=1)
    phi, _ = zoh_delayed(aug_a, np.zeros((4, 1)), ts, 0.0)
    x = np.zeros(4)
    for _ in range(int(0.02 / ts)):
        x = phi @ x + np.array([ts**4 / 24, ts**3 / 6, ts**2 / 2, ts]) * rate
        xhat = obs.update(x[0])
        obs.commit(0.0)
    err = x - xhat
    assert err[0] == pytest.approx(rate / l4, rel=0.02)
    assert err[2] == pytest.approx(l2 * rate / l4, rel=0.02)
    assert err[3] == pytest.approx(l3 * rate / l4, rel=0.02)


def test_missing_sample_is_a_pure_prediction():
    """From a moving estimate, a cycle without a sample follows the model exactly."""
    ts = 1e-3
    obs = DiscreteESO(G0, 450.0, ts, 0.0)
    obs.reset(0.001, u=3.0)
    obs.update(0.001)
    obs.commit(3.0)
    obs.update(0.00102)        # a sample off the prediction: the estimate starts to move
    obs.commit(5.0)
    before = np.array(obs.xhat)
    assert abs(before[1]) > 1e-3 and abs(before[2]) > 0.1
    predicted = obs.phi @ before + obs.gamma[:, 0] * 5.0
    after = np.array(obs.update(None))
    assert np.allclose(after, predicted, rtol=1e-12, atol=1e-15)
    # ... which a correction with any sample would not have given
    other = DiscreteESO(G0, 450.0, ts, 0.0)
    other.reset(0.001, u=3.0)
    other.update(0.001)
    other.commit(3.0)
    other.update(0.00102)
    other.commit(5.0)
    assert not np.allclose(np.array(other.update(predicted[0] + 1e-6)), predicted)


def test_an_aged_sample_is_corrected_where_it_was_taken():
    """Two observers see the same trajectory; one gets every sample 0.6 periods late. Both
    converge to the same state at the loop instants."""
    ts, wo, d, age = 1e-3, 450.0, -200.0, 0.6e-3
    n = 300
    truth, hist = _chain_truth(ts, n + 1, lambda k: 4.0 * math.sin(0.03 * k), lambda t: d)
    fresh, aged = DiscreteESO(G0, wo, ts), DiscreteESO(G0, wo, ts)
    fresh.reset(0.0)
    aged.reset(0.0)
    grid = np.arange(n + 1) * ts
    for k in range(n):
        # the truth 0.6 periods before instant k (interpolated: error ~ a^2*x3/8, sub-nm here)
        y_aged = np.interp(k * ts - age, grid, truth[:, 0]) if k > 0 else 0.0
        a = fresh.update(truth[k, 0])
        b = aged.update(y_aged, age if k > 0 else 0.0)
        fresh.commit(hist[k])
        aged.commit(hist[k])
    assert b[3] == pytest.approx(d, rel=0.02)
    assert b[1] == pytest.approx(truth[n - 1, 1], rel=1e-3)
    assert a[1] == pytest.approx(truth[n - 1, 1], rel=1e-6)


def test_reset_starts_at_rest_with_the_command_in_force():
    obs = make_observer(G0, 450.0, 1e-3, 0.0, "discrete")
    obs.reset(0.004, u=2.0)
    assert list(obs.xhat) == [0.004, 0.0, 0.0, -G0 * 2.0]
    # a resting plant under that command keeps the estimate put
    for _ in range(50):
        obs.update(0.004)
        obs.commit(2.0)
    assert np.allclose(obs.xhat, [0.004, 0.0, 0.0, -G0 * 2.0], atol=1e-9)


@pytest.mark.parametrize("delay", [0.0, 1.5e-5, 2e-5])
def test_continuous_observer_update_is_its_matrices_in_plain_floats(delay):
    """The generated update and the numpy matrices it is written from agree to rounding, over
    corrected and open-loop periods and the delayed commands."""
    fast = make_observer(G0, 5000.0, 1e-5, delay, "continuous")
    reference = make_observer(G0, 5000.0, 1e-5, delay, "continuous")
    rng = np.random.default_rng(7)
    worst, scale = np.zeros(4), np.zeros(4)
    for k in range(2000):
        y = None if k % 50 == 7 else float(0.01 * np.sin(k * 1e-3) + 1e-6 * rng.normal())
        got, want = np.array(fast.update(y)), reference.update_reference(y)
        worst, scale = np.maximum(worst, np.abs(got - want)), np.maximum(scale, np.abs(want))
        u = float(rng.normal())
        fast.commit(u)
        reference.commit(u)
    assert np.all(scale > 0)
    assert np.all(worst <= 1e-12 * scale)


def test_integrate_chain_gives_the_very_numbers_of_integrate_over_chain_step():
    # the four-state observer's prediction written out: bit for bit what the generic walk
    # over the schedule with chain_step gives, for every way an interval meets the commands
    from eha_hil.control.commands import CommandSchedule
    from eha_hil.control.eso import chain_step, integrate_chain

    s = CommandSchedule(1.25, [(1e-3, -2.5), (2e-3, 3.75), (2.6e-3, 0.5)])
    x = (0.0123, -0.031, 1.7, -40.0)
    for t0, t1 in ((0.5e-3, 2.5e-3), (1e-3, 2e-3), (0.0, 1e-3), (1.5e-3, 1.5e-3),
                   (2.5e-3, 3e-3), (0.3e-3, 0.7e-3), (0.0, 5e-3), (2.7e-3, 4e-3)):
        got = integrate_chain(s, x, 850.0, t0, t1)
        assert got == s.integrate(chain_step, x, 850.0, t0, t1)
        assert got != x or t1 == t0
