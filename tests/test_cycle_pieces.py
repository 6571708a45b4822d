"""tools/dev/cycle_pieces.py --unspecialised: which of the running cycle's bytecodes CPython's
adaptive interpreter leaves generic. The control kernels' float arithmetic must stay
specialised: a numpy scalar or an int among its operands makes every operation after it
generic, a few times slower, and nothing else would show it."""

import dis
import sys

import numpy as np
import pytest
from conftest import load_tool

pytestmark = [
    pytest.mark.skipif(sys.version_info[:2] != (3, 11),
                       reason="reads the quickened instructions of CPython 3.11 (their names "
                              "change in 3.12)"),
    pytest.mark.skipif(sys.gettrace() is not None,
                       reason="a tracer (coverage, a debugger) keeps the code from specialising"),
]

KERNELS = {"zoh2", "correct", "integrate_chain", "DiscreteESO.update",
           "ESOBacksteppingController.law", "ESOBacksteppingController.step",
           "FrictionFeedforward.jerk", "CommandLimits.apply"}


def _product(a, b):
    return a * b + a


def test_a_numpy_scalar_leaves_the_arithmetic_generic():
    """The classifier itself: the same function specialised for floats, generic for numpy
    scalars (each code object quickened by its own calls)."""
    tool = load_tool("cycle_pieces")
    floats = _product.__code__.replace()
    scalars = _product.__code__.replace()
    f = type(_product)(floats, globals())
    g = type(_product)(scalars, globals())
    for _ in range(200):
        f(1.5, 2.5)
        g(np.float64(1.5), 2.5)

    def generic_ops(code):
        ins = list(dis.get_instructions(code, adaptive=True))
        return [i.argrepr for i, prev in zip(ins, [None] + ins) if i.opname.startswith(
            "BINARY_OP") and tool._generic(i, prev)]

    assert generic_ops(floats) == []
    assert generic_ops(scalars) == ["*", "+"]


def test_the_control_kernels_float_arithmetic_is_specialised():
    tool = load_tool("cycle_pieces")
    r = tool.unspecialised(1.2, 300)
    assert r["cycles"] >= 200 and r["bytecodes"] > 2000
    assert r["generic"] < 0.1 * r["bytecodes"]
    generic_float_ops = [s for s in r["sites"] if s[0] in KERNELS
                         and s[2].startswith("BINARY_OP") and s[3] in ("+", "-", "*")]
    assert generic_float_ops == []
    # the kernels ran and were counted
    assert all(r["by_function"].get(name, 0) >= 1 for name in
               ("zoh2", "integrate_chain", "ESOBacksteppingController.law"))
