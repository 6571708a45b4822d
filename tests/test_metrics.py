"""Metric definitions of docs/control-design.md section 4 on responses whose metrics are known
in closed form."""

import math

import numpy as np
import pytest

from eha_hil.control.references import StepSegment
from eha_hil.records.metrics import step_metrics

TS = 1e-4
SEG = StepSegment(1.0, 3.0, 0.0, 0.010)


def _response(fn):
    t = np.arange(0.0, 3.0, TS)
    x = np.where(t < 1.0, 0.0, fn(np.maximum(t - 1.0, 0.0)))
    return t, x


def test_first_order_step_rise_and_settling_time():
    tau = 0.05
    t, x = _response(lambda s: 0.010 * (1 - np.exp(-s / tau)))
    m = step_metrics(t, x, SEG)
    assert m.rise_time_s == pytest.approx(tau * math.log(9), abs=2 * TS)
    assert m.settling_time_s == pytest.approx(tau * math.log(50), abs=2 * TS)
    assert m.overshoot_pct == 0.0
    assert m.steady_state_error_m < 1e-12


def test_second_order_overshoot():
    zeta, wn = 0.3, 60.0
    wd = wn * math.sqrt(1 - zeta**2)
    phi = math.acos(zeta)

    def resp(s):
        return 0.010 * (1 - np.exp(-zeta * wn * s) * np.sin(wd * s + phi) / math.sin(phi))

    t, x = _response(resp)
    m = step_metrics(t, x, SEG)
    assert m.overshoot_pct == pytest.approx(
        100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2)), rel=1e-3)


def test_a_step_that_never_settles_reports_none():
    t, x = _response(lambda s: 0.010 * (1 + 0.1 * np.sin(40 * s)))
    m = step_metrics(t, x, SEG)
    assert m.settling_time_s is None
    assert m.steady_state_error_m == pytest.approx(0.010 * 0.1 * 2 / math.pi, rel=0.05)


def test_steady_state_error_is_mean_abs_over_last_200_ms():
    t, x = _response(lambda s: 0.010 + 3e-6 + 0 * s)
    assert step_metrics(t, x, SEG).steady_state_error_m == pytest.approx(3e-6)
