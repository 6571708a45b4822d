"""The command schedule both observers integrate over (eha_hil.control.commands)."""

import pytest

from eha_hil.control.commands import CommandSchedule


def _schedule():
    # 1.0 before; 2.0 from 1 ms, 3.0 from 2 ms
    return CommandSchedule(1.0, [(1e-3, 2.0), (2e-3, 3.0)])


def test_spans_cut_an_interval_where_the_commands_change():
    got = _schedule().spans(0.5e-3, 2.5e-3)
    assert [u for u, _ in got] == [1.0, 2.0, 3.0]
    assert [h for _, h in got] == pytest.approx([0.5e-3, 1e-3, 0.5e-3])


def test_a_command_acting_at_an_end_of_the_interval():
    s = _schedule()
    # acting at the start: in force over the whole piece; acting at the end: not yet
    assert s.spans(1e-3, 2e-3) == [(2.0, pytest.approx(1e-3))]
    assert s.spans(0.0, 1e-3) == [(1.0, pytest.approx(1e-3))]
    assert s.spans(1.5e-3, 1.5e-3) == []


def test_the_command_in_force_and_forgetting_history():
    s = _schedule()
    assert [s.at(t) for t in (0.0, 1e-3, 1.9e-3, 5e-3)] == [1.0, 2.0, 2.0, 3.0]
    copy = s.copy()
    s.forget_before(1.5e-3)
    assert s.before == 2.0 and list(s.pending) == [(2e-3, 3.0)] and s.last == 3.0
    assert s.spans(1.5e-3, 2.5e-3) == [(2.0, pytest.approx(0.5e-3)), (3.0, pytest.approx(0.5e-3))]
    assert len(copy.pending) == 2      # a copy keeps its own history


def test_integrate_carries_the_state_over_each_piece_in_order():
    # a step that records its pieces and threads the state: the observer's numbers depend on
    # the very lengths and on the order (spans, above, is made of the same pieces)
    def step(*args):
        *x, u, g0, h = args
        return (*x, (u, g0, round(h * 1e6, 9)))

    s = _schedule()
    expected = {(0.5e-3, 2.5e-3): ((1.0, 7.0, 500.0), (2.0, 7.0, 1000.0), (3.0, 7.0, 500.0)),
                (1e-3, 2e-3): ((2.0, 7.0, 1000.0),),
                (0.0, 1e-3): ((1.0, 7.0, 1000.0),),
                (1.5e-3, 1.5e-3): (),
                (2.5e-3, 3e-3): ((3.0, 7.0, 500.0),),
                (0.3e-3, 0.7e-3): ((1.0, 7.0, 400.0),)}
    for (t0, t1), pieces in expected.items():
        assert s.integrate(step, ("x0",), 7.0, t0, t1) == ("x0", *pieces)
