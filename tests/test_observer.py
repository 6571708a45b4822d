"""The extended state observer: pole locations, convergence, known steady-state errors."""

import math

import numpy as np
import pytest

from eha_hil.control.discretise import integrator_chain, zoh_delayed
from eha_hil.control.eso import ExtendedStateObserver, paper_gains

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
    obs = ExtendedStateObserver(G0, wo, ts, delay_periods * ts, form)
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
    obs = ExtendedStateObserver(G0, wo, ts, delay_periods * ts, "discrete")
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
    obs = ExtendedStateObserver(G0, wo, ts, 0.0, "continuous")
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
    ts = 1e-3
    obs = ExtendedStateObserver(G0, 450.0, ts, 0.0, "discrete")
    obs.load_state_vector(np.array([0.001, 0.01, 0.1, -2.0, 3.0, 0.001]))  # xhat, u[k-1], y[k-1]
    predicted = obs.phi @ obs.xhat + obs.gamma @ obs.u_hist
    assert np.allclose(obs.update(None), predicted)
    # x3 integrates g0*u + d over the sample
    assert predicted[2] == pytest.approx(0.1 + ts * (G0 * 3.0 - 2.0))


def test_reset_starts_at_rest_with_the_command_in_force():
    obs = ExtendedStateObserver(G0, 450.0, 1e-3, 0.0, "discrete")
    obs.reset(0.004, u=2.0)
    assert list(obs.xhat) == [0.004, 0.0, 0.0, -G0 * 2.0]
    # a resting plant under that command keeps the estimate put
    for _ in range(50):
        obs.update(0.004)
        obs.commit(2.0)
    assert np.allclose(obs.xhat, [0.004, 0.0, 0.0, -G0 * 2.0], atol=1e-9)
