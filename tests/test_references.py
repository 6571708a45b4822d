"""Reference profiles: derivatives, jerk limits, segments."""

import math

import numpy as np
import pytest

from eha_hil.control.references import (
    JerkLimits,
    RampHold,
    Sine,
    StepSequence,
    scenario_reference,
)


def _check_derivatives(ref, times, h=1e-6, rel=1e-4, abs_=1e-9):
    for t in times:
        lo, hi = ref.sample(t - h), ref.sample(t + h)
        mid = ref.sample(t)
        assert (hi.x - lo.x) / (2 * h) == pytest.approx(mid.dx, rel=rel, abs=abs_)
        assert (hi.dx - lo.dx) / (2 * h) == pytest.approx(mid.ddx, rel=rel, abs=abs_)
        assert (hi.ddx - lo.ddx) / (2 * h) == pytest.approx(mid.dddx, rel=rel, abs=abs_)


def test_sine_is_the_papers_figure_3_with_consistent_derivatives():
    ref = scenario_reference("sine")
    assert ref.sample(1.0).x == pytest.approx(0.015)
    assert ref.sample(0.0).dx == pytest.approx(0.015 * 0.5 * math.pi)
    _check_derivatives(ref, [0.1, 0.7, 2.3, 3.9])


def test_step_scenario_levels_and_segments():
    ref = scenario_reference("step")
    assert [ref.sample(t).x for t in (0.5, 1.0, 3.9, 4.0, 6.9, 7.5)] == \
        [0.0, 0.010, 0.010, -0.010, -0.010, 0.0]
    segs = ref.steps()
    assert [(s.t_start, s.t_end, s.start, s.target) for s in segs] == [
        (1.0, 4.0, 0.0, 0.010), (4.0, 7.0, 0.010, -0.010), (7.0, 10.0, -0.010, 0.0)]


def test_jerk_limited_step_respects_its_limits_and_arrives():
    limits = JerkLimits(v_max=0.1, a_max=3.0, j_max=300.0)
    ref = scenario_reference("step", jerk_limited=True, jerk_limits=limits)
    t = np.arange(0.9, 4.0, 1e-4)
    samples = np.array([ref.sample(x) for x in t])
    assert np.max(np.abs(samples[:, 1])) <= limits.v_max * (1 + 1e-9)
    assert np.max(np.abs(samples[:, 2])) <= limits.a_max * (1 + 1e-9)
    assert np.max(np.abs(samples[:, 3])) <= limits.j_max * (1 + 1e-9)
    assert samples[-1, 0] == pytest.approx(0.010)
    # the move is continuous in position and velocity (no jump at the step)
    assert np.max(np.abs(np.diff(samples[:, 0]))) < limits.v_max * 1e-4 * 1.01
    # derivatives agree away from the jerk switching instants
    _check_derivatives(ref, [1.005, 1.05, 4.013], h=1e-7, rel=1e-3, abs_=1e-6)


def test_jerk_limited_move_longer_than_its_gap_is_refused():
    with pytest.raises(ValueError, match="longer than the gap"):
        StepSequence([(0.0, 0.0), (1.0, 0.05), (1.1, 0.0)],
                     jerk_limits=JerkLimits(v_max=0.01, a_max=1.0, j_max=10.0))


def test_ramp_hold_interpolates_and_holds():
    ref = RampHold([(0.0, 0.0), (1.0, 0.01), (2.0, 0.01), (3.0, -0.005)])
    assert ref.sample(0.5) == (0.005, 0.01, 0.0, 0.0)
    assert ref.sample(1.5).x == 0.01 and ref.sample(1.5).dx == 0.0
    assert ref.sample(2.5).dx == pytest.approx(-0.015)
    assert ref.sample(9.0).x == -0.005
    with pytest.raises(ValueError, match="increase strictly"):
        RampHold([(0.0, 0.0), (0.0, 1.0)])


def test_offset_reference_moves_levels_and_segments():
    ref = Sine().offset_by(0.002)
    assert ref.sample(1.0).x == pytest.approx(0.017)
    steps = scenario_reference("step").offset_by(0.002).steps()
    assert steps[0].start == pytest.approx(0.002) and steps[0].target == pytest.approx(0.012)
