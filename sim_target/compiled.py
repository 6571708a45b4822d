"""The plant kernels compiled to machine code by numba, where numba is installed.

Optional (``pip install 'eha-hil[fast]'``): without numba, or with ``EHA_HIL_PURE_PYTHON=1`` in
the environment, the plant runs the pure-Python kernels of :mod:`sim_target.plant`, which stay
the reference. The compiled kernels are made from the very same source text (the RK4 loop and
stages of ``plant.py``), with one difference: the parameters come in as an array instead of as
constants of the function's namespace. A numba function cached on disk is keyed on its bytecode,
not on the values of its globals, so parameters in globals could be served stale from another
configuration's cache; as an argument they cannot. Compiled once per machine (numba's cache next
to this file), loaded in about 0.1 s per process.

The numbers are those of the reference to the last bit (tests/test_plant.py): without
``fastmath`` LLVM keeps every floating-point operation in the order written, and ``exp`` and
``tanh`` are the C library's, as in CPython.
"""

from __future__ import annotations

import functools
import importlib.util
import math
import os

import numpy as np

ENV_PURE_PYTHON = "EHA_HIL_PURE_PYTHON"
SIGNATURE = "UniTuple(f8, 5)(f8[::1], f8, f8, i8, f8, f8, f8, f8, f8, f8)"

# numba is imported when the first plant is made, not with this module: 0.3 s that a command
# which never integrates a plant (run, log, monitor) should not pay.
_INSTALLED = importlib.util.find_spec("numba") is not None
_compiled: dict[str, object] = {}


def available() -> bool:
    """numba is installed and not switched off by ``EHA_HIL_PURE_PYTHON``."""
    return _INSTALLED and os.environ.get(ENV_PURE_PYTHON, "") in ("", "0")


def kernel(name: str, loop_source: str, constants: dict):
    """``loop_source`` (a ``def kernel(fl, h, steps, x, v, pa, pb, wm, w):`` whose body reads
    the names of ``constants``) compiled, as a function of the same arguments.

    ``constants`` holds floats and the math functions the body calls; the floats are passed as
    one array, the functions stay globals (numba resolves ``math.tanh`` itself).
    """
    floats = sorted(k for k, v in constants.items() if not callable(v))
    fn = _compiled.get(name)
    if fn is None:
        fn = _compiled[name] = _compile(name, loop_source, floats, constants)
    # a partial, not a wrapper function: no Python frame between the caller and the dispatch
    return functools.partial(fn, np.array([float(constants[k]) for k in floats]))


def _compile(name: str, loop_source: str, floats: list[str], constants: dict):
    header = "def kernel(fl, h, steps, x, v, pa, pb, wm, w):"
    if header not in loop_source:
        raise ValueError(f"{name}: kernel source without {header!r}")
    unpack = "".join(f"    {k} = p[{i}]\n" for i, k in enumerate(floats))
    source = loop_source.replace(
        header, f"def {name}(p, fl, h, steps, x, v, pa, pb, wm, w):\n{unpack}", 1)
    namespace = {k: v for k, v in constants.items() if callable(v)}
    namespace.update(math=math, __name__=__name__)
    # Named after this file, so that numba's disk cache has a source file to sit next to; the
    # cache entry itself is keyed on the bytecode, which changes with any change to the text.
    exec(compile(source, __file__, "exec"), namespace)    # noqa: S102 (our own text)
    import numba

    return numba.njit(SIGNATURE, cache=True)(namespace[name])
