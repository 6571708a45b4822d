"""The gateway cycle's plain-Python kernels against the numpy they replace."""

import numpy as np
import pytest

from eha_hil.model import PlantConfig
from eha_hil.safety.feedback_model import FeedbackModel, kalman_design

TS = 1e-3


def _model() -> FeedbackModel:
    plant = PlantConfig()
    design = kalman_design(plant, TS, noise=2e-6, resolution=1e-6, d_bound=1000.0)
    return FeedbackModel(plant, design[1], 2e-4)


@pytest.mark.parametrize("h_us", [1, 37, 200, 800, 1000, 1234, 12_345, 250_001])
def test_model_advance_equals_numpy_reference(h_us):
    model = _model()
    rng = np.random.default_rng(h_us)
    scale = np.array([0.05, 0.2, 5e6, 5e6, 300.0, 2000.0])
    for _ in range(20):
        x = rng.uniform(-1.0, 1.0, 6) * scale
        u = float(rng.uniform(-300.0, 300.0))
        got = np.array(model._advance(tuple(x.tolist()), u, h_us * 1e-6))
        want = model.advance_reference(x, u, h_us * 1e-6)
        assert np.allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())


def _reference_run(model: FeedbackModel, events):
    """The model's predict/correct sequence written in numpy, on the same transitions."""
    xs, t, u_before, schedule = np.array(model.estimate, dtype=float), model.t, 0.0, []
    gain = np.array(model._gain)
    out = []
    for kind, a, b in events:
        if kind == "commit":
            schedule.append((a + model.delay, b))
            continue
        y, ts = a, b
        u, tt, x = u_before, t, xs
        for t_act, u_next in schedule:
            if t_act <= tt:
                u = u_next
                continue
            if t_act >= ts:
                break
            x = model.advance_reference(x, u, t_act - tt)
            tt, u = t_act, u_next
        if ts > tt:
            x = model.advance_reference(x, u, ts - tt)
        out.append(x.copy())
        xs = x + gain * (y - x[0])
        t = ts
        while schedule and schedule[0][0] <= ts:
            u_before = schedule.pop(0)[1]
    return out, xs


def test_model_predict_and_correct_follow_the_numpy_reference():
    """A second of commands and samples with ages that vary by the microsecond (as real time
    gives them): every prediction and the final estimate as the numpy reference has them."""
    model = _model()
    model.reset(0.01, 0.0)
    rng = np.random.default_rng(7)
    events = []
    for k in range(1, 1000):
        events.append(("commit", (k - 1) * TS, float(100.0 * np.sin(k * 0.02))))
        taken = k * TS - float(rng.integers(0, 900)) * 1e-6
        events.append(("sample", 0.01 + 1e-4 * np.sin(k * 0.02) + rng.normal(0, 2e-6), taken))
    want, want_final = _reference_run(model.copy(), events)
    got = []
    for kind, a, b in events:
        if kind == "commit":
            model.commit(a, b)
        else:
            x = model.predict(b)
            got.append(np.array(x))
            model.correct(a, b, x)
    assert len(got) == len(want) == 999
    for g, w in zip(got, want):
        assert np.allclose(g, w, rtol=1e-12, atol=1e-12 * np.abs(w).max())
    assert np.allclose(model.estimate, want_final, rtol=1e-12,
                       atol=1e-12 * np.abs(want_final).max())
