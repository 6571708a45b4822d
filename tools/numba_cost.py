#!/usr/bin/env python3
"""Whether a numba kernel pays in the gateway cycle: its call cost, and the best candidate tried.

Prints, on this machine: the time of a numba call by its arguments (2, 10 and 30 floats; an
array and four floats) beside a Python call; the supervisor model's two-span transition
(``zoh2`` of ``eha_hil.safety.feedback_model``, 54 multiply-adds on six states: the most arithmetic per
argument in the cycle) in Python and compiled from the same generated rows, alone; then the
same inside the running lock-step cycle (``ModelCheck.sample`` timed, the Python and the
compiled transition taking turns in one process) and the extra start-up a gateway would pay
(numba's import; ``run`` imports no numba today). Compiled output is
checked equal, bit for bit, to the Python kernel's on the run's own maps. Needs numba.

    python tools/numba_cost.py [--rounds 3] [--duration 2]
"""

from __future__ import annotations

import argparse
import random
import statistics
import struct
import subprocess
import sys
import time
import timeit

import numpy as np


def _call_us(stmt: str, env: dict, number: int = 100_000) -> float:
    return statistics.median(timeit.timeit(stmt, globals=env, number=number) / number * 1e6
                             for _ in range(5))


def dispatch_costs() -> dict[str, float]:
    import numba

    out = {}
    for n in (2, 10, 30):
        args = ", ".join(f"a{i}" for i in range(n))
        ns: dict = {}
        exec(f"def f({args}):\n    return a0 + a1\n", ns)    # noqa: S102 (our text)
        compiled = numba.njit(f"f8({', '.join(['f8'] * n)})")(ns["f"])
        call = ", ".join(f"{i}.5" for i in range(n))
        env = {"py": ns["f"], "nb": compiled}
        out[f"python_{n}_floats"] = _call_us(f"py({call})", env)
        out[f"numba_{n}_floats"] = _call_us(f"nb({call})", env)

    @numba.njit("UniTuple(f8, 4)(f8[::1], f8, f8, f8, f8)")
    def with_array(st, a, b, c, d):
        return (st[0] + a, st[1] + b, st[2] + c, st[3] + d)

    out["numba_array_4_floats_4_out"] = _call_us("nb(st, 1.0, 2.0, 3.0, 4.0)",
                                                 {"nb": with_array, "st": np.zeros(8)})
    return out


def compiled_zoh2(n: int):
    """zoh2 from the Python kernel's own generated text, the map read as an array."""
    import numba

    from eha_hil.safety import feedback_model as model_check

    captured = []
    real_compile = compile

    def capture(src, filename, *a, **k):
        if "model kernels" in str(filename):
            captured.append(src)
        return real_compile(src, filename, *a, **k)

    model_check.compile = capture        # the module's builtin, for this one call
    try:
        model_check._kernels(n)
    finally:
        del model_check.compile
    src = captured[0]
    body = src[src.index("def zoh2("):src.index("def correct(")]
    unpack_line = body.splitlines()[1]           # "    a00, ..., c52 = m"
    names = [s.strip() for s in unpack_line.split("=")[0].split(",")]
    for k in sorted(range(len(names)), key=lambda k: -len(names[k])):
        body = body.replace(f"{names[k]} *", f"m[{k}] *")
    body = body.replace(unpack_line + "\n", "")
    ns: dict = {}
    exec(body, ns)    # noqa: S102 (the model's own text)
    return numba.njit(f"UniTuple(f8, {n})(UniTuple(f8, {n}), f8, f8, f8, f8[::1])")(ns["zoh2"])


def standalone(zoh2_nb) -> dict[str, float]:
    from eha_hil.safety.feedback_model import _kernels

    _, zoh2, _ = _kernels(6)
    m = tuple(random.random() for _ in range(54))
    env = {"py": zoh2, "nb": zoh2_nb, "x": tuple(random.random() for _ in range(6)), "m": m,
           "ma": np.array(m)}
    return {"zoh2_python_us": _call_us("py(x, 1.0, 2.0, 3.0, m)", env),
            "zoh2_numba_us": _call_us("nb(x, 1.0, 2.0, 3.0, ma)", env)}


def in_cycle(zoh2_nb, rounds: int, duration: float) -> dict[str, float]:
    from eha_hil.gateway.config import GatewayConfig
    from eha_hil.runs.lockstep import run_lockstep
    from eha_hil.safety import supervisor
    from sim_target.node import DriveConfig
    from sim_target.plant import PlantConfig, load_kernel

    cfg, plant = GatewayConfig(), PlantConfig.preset("realistic")
    load_kernel(plant)
    clock, spent = time.perf_counter_ns, []
    real_sample, real_init = supervisor.ModelCheck.sample, supervisor.ModelCheck.__init__
    use_numba, mismatches, made = [False], [0], []

    def timed(self, *a):
        t0 = clock()
        try:
            return real_sample(self, *a)
        finally:
            spent.append(clock() - t0)

    def init(self, *a, **k):
        real_init(self, *a, **k)
        if use_numba[0]:
            phi, model = self.model._phi, self.model
            python_zoh2, python_pair = model._zoh2, phi.pair

            def pair(h0, h1):
                key = (round(h0 * 1e6), round(h1 * 1e6))
                got = phi._pairs.get(key)
                if got is None:
                    got = phi._pairs[key] = np.array(python_pair(h0, h1))
                return got

            phi.pair, model._zoh2 = pair, zoh2_nb
            made.append((model, python_zoh2))

    supervisor.ModelCheck.sample, supervisor.ModelCheck.__init__ = timed, init
    medians: dict[bool, list[float]] = {False: [], True: []}
    for _ in range(rounds):
        for numba_on in (False, True):
            use_numba[0] = numba_on
            spent.clear()
            r = run_lockstep(cfg, plant, DriveConfig(period_s=cfg.timing.period), duration)
            medians[numba_on].append(statistics.median(spent) / 1e3)
            for model, python_zoh2 in made:     # the run's own maps, at its last estimate
                for m in model._phi._pairs.values():
                    u0, u1 = random.uniform(-300, 300), random.uniform(-300, 300)
                    ref = python_zoh2(model._xs, u0, u1, model._fl, tuple(m.tolist()))
                    out = zoh2_nb(model._xs, u0, u1, model._fl, m)
                    mismatches[0] += struct.pack("6d", *ref) != struct.pack("6d", *out)
            made.clear()
            medians.setdefault(f"cycle_{numba_on}", []).append(
                float(np.median(r.rows["compute"])) * 1e6)
    supervisor.ModelCheck.sample, supervisor.ModelCheck.__init__ = real_sample, real_init
    return {"model_check_sample_python_us": statistics.median(medians[False]),
            "model_check_sample_numba_us": statistics.median(medians[True]),
            "cycle_python_us": statistics.median(medians["cycle_False"]),
            "cycle_numba_us": statistics.median(medians["cycle_True"]),
            "bit_mismatches": mismatches[0]}


def start_up_s() -> float:
    """numba's import, in a fresh process that has the gateway's imports already (a kernel
    loaded from numba's disk cache adds a little to it)."""
    probe = ("import time, eha_hil.gateway\nt0 = time.perf_counter()\nimport numba\n"
             "print(time.perf_counter() - t0)\n")
    runs = [float(subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                                 check=True).stdout) for _ in range(3)]
    return statistics.median(runs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=2.0)
    args = ap.parse_args()
    for key, value in dispatch_costs().items():
        print(f"{key:34s} {value:6.2f} us")
    kernel = compiled_zoh2(6)
    for key, value in standalone(kernel).items():
        print(f"{key:34s} {value:6.2f} us")
    for key, value in in_cycle(kernel, args.rounds, args.duration).items():
        print(f"{key:34s} {value:6.2f}" + ("" if key == "bit_mismatches" else " us"))
    print(f"{'start_up_numba_s':34s} {start_up_s():6.3f} s")


if __name__ == "__main__":
    main()
