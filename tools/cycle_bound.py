#!/usr/bin/env python3
"""What a compiled controller or model check could save the gateway cycle, at most.

A lock-step run is deterministic, so the controller's outputs (its command, estimates, damping
gain and limit state) and the supervisor model check's verdicts can be recorded in one run and
handed back in the next one in place of the work: the cycle then costs what it would with that
piece free. Each mode is a default lock-step run of ``--duration`` seconds (realistic plant,
1 kHz), the modes in turn, ``--turns`` times:

- ``real``: the cycle as it runs;
- ``controller-free``: the controller's step replayed from the tape;
- ``model-check-free``: the model check's verdicts replayed;
- ``both-free``: both replayed;
- ``controller-numba``, ``both-numba`` (where numba is installed): as the ``-free`` modes,
  with one call of a numba kernel per replayed piece, of the shape a compiled piece would have
  (an array of state it owns, an array of results, eight floats in, a float out, its results
  read back as a tuple): the price of the call a compiled piece cannot avoid.

Every replayed run must record what the recorded run did, bit for bit, in every field of its
cycle record but the cycle's own time: commands, states, faults, estimates, damping gain,
samples and counters; and it must have replayed exactly the pieces its mode names. Otherwise
the tool stops. In the default run no command is cut by the limits and the model check has
no verdict to give (every one recorded is None): the bound is the healthy running cycle's.
A replayed piece still costs its replay, a Python call and a tuple, and the
modes take turns in a rotating order. Printed per mode: the median over its turns of the
cycle's p50 and p10 (``compute``, as the gateway times it) and the p50's saving against
``real``.

``--plain`` prints only the p50 of one default lock-step run, through the calls the project's
earliest trees have too, so that ``tools/ab_compare.py`` can set today's cycle beside an old
tree's on the same host::

    python tools/ab_compare.py /tmp/old . --runs 3 -- python "$PWD/tools/cycle_bound.py" --plain

    python tools/cycle_bound.py [--duration 4] [--turns 3] [--json]
        [--modes real,controller-free,model-check-free,both-free,controller-numba,both-numba]
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import statistics
import sys

import numpy as np

from eha_hil.gateway.config import GatewayConfig
from eha_hil.runs.lockstep import run_lockstep
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig

MODES = ("real", "controller-free", "model-check-free", "both-free", "controller-numba",
         "both-numba")
NUMBA_MODES = ("controller-numba", "both-numba")
REPLAYED = {"real": (), "controller-free": ("controller",), "model-check-free": ("model_check",),
            "both-free": ("controller", "model_check"), "controller-numba": ("controller",),
            "both-numba": ("controller", "model_check")}


def lockstep(duration: float, on_cycle=None):
    """The default lock-step run (through calls the project's first trees have too)."""
    return run_lockstep(GatewayConfig(), PlantConfig.preset("realistic"), DriveConfig(),
                        duration, on_cycle=on_cycle)


@functools.cache
def _kernel():
    """Compiled once per process, before any run that calls it."""
    import numba

    @numba.njit(cache=False)
    def kernel(state, out, y, age, r, r1, r2, r3, late, u):
        acc = state[0]
        for i in range(1, state.shape[0]):
            acc = 0.5 * acc + state[i] * y - age * r + r1 * r2 - r3 * late
        state[0] = acc * 1e-300
        out[0], out[1], out[2], out[3] = y, r1, r2, acc * 1e-300
        return u

    kernel(np.zeros(40), np.zeros(4), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    return kernel


def _numba_call():
    """A call of a compiled piece's shape: state and results in arrays, eight floats in."""
    kernel, state, out = _kernel(), np.zeros(40), np.zeros(4)

    def call(u: float, y: float, age: float) -> float:
        got = kernel(state, out, y, age, 0.0, 0.0, 0.0, 0.0, 0.0, u)
        tuple(out.tolist())
        return got

    return call


class Tape:
    """The controller's outputs and the model check's verdicts, cycle by cycle."""

    def __init__(self) -> None:
        self.controller: list[tuple] = []
        self.model_check: list[object] = []


def _installer(setup):
    """An ``on_cycle`` hook of ``run_lockstep`` that applies ``setup(gateway)`` before the
    first cycle (every mode runs with the hook, so that the runner's loop is the same)."""
    def on_cycle(k, gateway, drive):
        if k == 0 and setup is not None:
            setup(gateway)
    return on_cycle


def record(gw, tape: Tape) -> None:
    ctrl, mc = gw.controller, gw.supervisor.model_check
    step, sample = ctrl.step, mc.sample

    def recorded_step(y, ref, age=0.0):
        u = step(y, ref, age)
        tape.controller.append((u, ctrl.estimates(), ctrl.kd, ctrl.unlimited_command,
                                ctrl.saturated))
        return u

    def recorded_sample(*args):
        got = sample(*args)
        tape.model_check.append(got)
        return got

    ctrl.step, mc.sample = recorded_step, recorded_sample


def replay(gw, tape: Tape, mode: str, used: dict, verify: bool = False) -> None:
    """The pieces ``mode`` makes free handed back from ``tape`` (``used`` counts them).

    ``verify``: each replayed step also checks that the controller then reads as saturated
    exactly when it did (the supervisor's tracking check reads it; the rows do not show it).
    The model check's own state is left as it was at arming: with ``sample`` replayed, no
    sample corrects it, and the commands the supervisor commits pile up in its schedule,
    which nothing else reads."""
    call = _numba_call() if mode in NUMBA_MODES else None
    if "controller" in REPLAYED[mode]:
        ctrl, steps, now = gw.controller, iter(tape.controller), [None]

        def replayed_step(y, ref, age=0.0):
            u, estimates, kd, unlimited, saturated = now[0] = next(steps)
            if call is not None:
                u = call(u, 0.0 if y is None else y, age)
            ctrl.kd, ctrl.unlimited_command, ctrl.last_command = kd, unlimited, u
            used["controller"] += 1
            if verify and ctrl.saturated != saturated:
                raise SystemExit(f"{mode}: the replayed controller reads saturated "
                                 f"{ctrl.saturated} at step {used['controller']}")
            return u

        ctrl.step = replayed_step
        ctrl.estimates = lambda: now[0][1]   # read only after a step (the gateway's order)
    if "model_check" in REPLAYED[mode]:
        verdicts = iter(tape.model_check)

        def replayed_sample(y, t_sample, trusted):
            if call is not None:
                call(0.0, y, t_sample)
            used["model_check"] += 1
            return next(verdicts)

        gw.supervisor.model_check.sample = replayed_sample


def _same_cycles(rows: np.ndarray, recorded: np.ndarray) -> list[str]:
    """The fields of the cycle records that differ, the cycle's own time aside."""
    if rows.shape != recorded.shape:
        return ["the number of cycles"]
    return [name for name in rows.dtype.names if name != "compute"
            and not np.array_equal(rows[name], recorded[name], equal_nan=True)]


def measure(duration: float, turns: int, modes: list[str], verify: bool = False) -> dict:
    tape = Tape()
    recorded = lockstep(duration, _installer(lambda gw: record(gw, tape)))
    if recorded.summary()["fault_events"]:
        raise SystemExit("the recorded run faulted: its cycles are not the running ones")
    figures: dict[str, list[tuple[float, float]]] = {m: [] for m in modes}
    for turn in range(turns):
        for mode in modes[turn % len(modes):] + modes[:turn % len(modes)]:
            used = {"controller": 0, "model_check": 0}
            r = lockstep(duration, _installer(
                None if mode == "real" else lambda gw: replay(gw, tape, mode, used, verify)))
            differ = _same_cycles(r.rows, recorded.rows)
            if differ:
                raise SystemExit(f"{mode}: the run's cycles differ from the recorded run's "
                                 f"({', '.join(differ)}): the replay is not of the same cycles")
            for piece, recorded_count in (("controller", len(tape.controller)),
                                          ("model_check", len(tape.model_check))):
                expected = recorded_count if piece in REPLAYED[mode] else 0
                if used[piece] != expected:
                    raise SystemExit(f"{mode}: {used[piece]} of {piece} replayed, "
                                     f"{expected} expected")
            compute = r.rows["compute"] * 1e6
            figures[mode].append((float(np.percentile(compute, 50)),
                                  float(np.percentile(compute, 10))))
    out = {m: {"p50_us": statistics.median(p50 for p50, _ in f),
               "p10_us": statistics.median(p10 for _, p10 in f), "turns": len(f)}
           for m, f in figures.items()}
    if "real" in out:
        for m, f in out.items():
            f["saving_us"] = out["real"]["p50_us"] - f["p50_us"]
    tape_saturated = sum(1 for step in tape.controller if step[4])
    return {"duration_s": duration, "cycles_recorded": len(tape.controller),
            "model_check_samples": len(tape.model_check),
            "saturated_steps": tape_saturated,
            "model_check_verdicts": sum(1 for v in tape.model_check if v is not None),
            "modes": out}


def _modes(text: str) -> list[str]:
    modes = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in modes if m not in MODES]
    if unknown or not modes:
        raise argparse.ArgumentTypeError(f"unknown {', '.join(unknown) or 'empty list'}: "
                                         f"the modes are {', '.join(MODES)}")
    if importlib.util.find_spec("numba") is None and any(m in NUMBA_MODES for m in modes):
        raise argparse.ArgumentTypeError(f"{', '.join(NUMBA_MODES)} need numba: "
                                         f"pip install 'eha-hil[fast]'")
    return modes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--turns", type=int, default=3)
    default = ",".join(m for m in MODES if m not in NUMBA_MODES
                       or importlib.util.find_spec("numba") is not None)
    ap.add_argument("--modes", type=_modes, default=_modes(default))
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--plain", action="store_true",
                    help="only the cycle's p50 (us) of one default lock-step run")
    args = ap.parse_args()
    if args.plain:
        print(f"{np.percentile(lockstep(args.duration).rows['compute'] * 1e6, 50):.2f}")
        return
    r = measure(args.duration, args.turns, args.modes)
    if args.json:
        json.dump(r, sys.stdout, indent=2)
        print()
        return
    print(f"{r['cycles_recorded']} controller steps ({r['saturated_steps']} saturated) and "
          f"{r['model_check_samples']} model-check samples ({r['model_check_verdicts']} "
          f"verdicts) recorded; every replay recorded the same cycles bit for bit")
    for mode, f in r["modes"].items():
        saving = f"  saving {f['saving_us']:5.1f} us" if "saving_us" in f else ""
        print(f"{mode:18s} cycle p50 {f['p50_us']:6.1f} us  p10 {f['p10_us']:6.1f} us{saving}")


if __name__ == "__main__":
    main()
