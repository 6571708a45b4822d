#!/usr/bin/env python3
"""Where the gateway cycle's time goes: its pieces timed inside the running cycle.

Runs the default lock-step sine (realistic plant, 1 kHz) with each listed method wrapped in a
timer, counted only while the gateway's cycle runs (the controller's start-up probes are not
cycles), and prints the median of each. A wrapper adds its own 0.15-0.3 us to every timed call
and to the calls around it: read the figures against each other and against the untimed cycle
(``eha-hil bench``'s ``cycle_us``), not as absolute costs. Compare two trees with
``PYTHONPATH=<tree> python tools/dev/cycle_pieces.py``.

``--unspecialised`` asks which of those bytecodes CPython 3.11's adaptive interpreter left
generic: the running cycles after the first ``--warm`` of them are counted by instruction,
and each instruction is read in its quickened form (``dis``, ``adaptive=True``) at the end
(the calls and jumps a specialised instruction makes itself are left out of the count). A
generic instruction costs a few times its specialised form: a numpy scalar in the float
arithmetic, an attribute of an object whose layout changed, a call of a class. Integer bit
operations, ``/`` and ``for`` have no specialised form in 3.11.

``--bytecodes`` counts instead of timing: the Python bytecodes each function executes per
cycle (``sys.settrace`` opcode events; Python functions only, C calls are one bytecode of
their caller). The count does not move with the machine's load, so two trees compare on a
busy shared host where their times do not; it is a proxy, not a time (a bytecode costs
5-50 ns by kind: ``LOAD_FAST`` the least, a call or an attribute miss the most), and it
includes the calls and jumps that specialised instructions make themselves when the cycle runs
untraced (about 5 % of the count: ``--unspecialised`` leaves them out).

    python tools/dev/cycle_pieces.py [--duration 3] [--bytecodes | --unspecialised [--warm 2000]]
"""

from __future__ import annotations

import argparse
import collections
import dis
import statistics
import sys
import time

from eha_hil.bus.io import BusIO
from eha_hil.control import backstepping, eso, friction, limits, references
from eha_hil.gateway import cycle as gateway
from eha_hil.gateway.config import GatewayConfig
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.safety import supervisor
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig, load_kernel

PIECES = (
    (gateway.Gateway, ("cycle", "_receive", "_control", "_send_command", "_fresh_sample")),
    (supervisor.Supervisor, ("feedback", "plausible", "drive_status", "commit", "estimates",
                             "tracking_lost")),
    (BusIO, ("drain", "send")),
    (references.Sine, ("sample",)),
    (backstepping.ESOBacksteppingController, ("step", "law", "estimates")),
    (eso.DiscreteESO, ("update", "commit")),
    (friction.FrictionFeedforward, ("jerk",)),
    (limits.CommandLimits, ("apply",)),
    (backstepping.CruiseBandwidth, ("share",)),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--bytecodes", action="store_true",
                    help="count bytecodes per cycle by function instead of timing pieces")
    ap.add_argument("--unspecialised", action="store_true",
                    help="the bytecodes per cycle the adaptive interpreter left generic")
    ap.add_argument("--warm", type=int, default=2000,
                    help="running cycles before the count (--unspecialised)")
    args = ap.parse_args()
    if args.bytecodes:
        count_bytecodes(args.duration)
        return
    if args.unspecialised:
        report_unspecialised(unspecialised(args.duration, args.warm))
        return
    times: dict[str, list[int]] = collections.defaultdict(list)
    clock = time.perf_counter_ns
    in_cycle = [False]

    def timed(cls, name):
        f, label = getattr(cls, name), f"{cls.__name__}.{name}"
        is_cycle = cls is gateway.Gateway and name == "cycle"

        def wrapper(*a, **k):
            if not (in_cycle[0] or is_cycle):
                return f(*a, **k)
            in_cycle[0] = True
            t0 = clock()
            try:
                return f(*a, **k)
            finally:
                times[label].append(clock() - t0)
                if is_cycle:
                    in_cycle[0] = False
        setattr(cls, name, wrapper)

    for cls, names in PIECES:
        for name in names:
            timed(cls, name)
    _run(args.duration)
    for label, values in sorted(times.items(), key=lambda kv: -statistics.median(kv[1])):
        median_us = statistics.median(values) / 1e3
        print(f"{label:40s} {len(values):6d} calls  median {median_us:6.2f} us")


def _run(duration: float) -> None:
    cfg = GatewayConfig()
    plant = PlantConfig.preset("realistic")
    load_kernel(plant)
    r = run_lockstep(cfg, plant, DriveConfig(period_s=cfg.timing.period,
                                             status_period_s=cfg.safety.drive_status_period_s),
                     duration)
    if r.summary()["fault_events"]:
        raise SystemExit("the run faulted: its cycles are not comparable")


def count_bytecodes(duration: float) -> None:
    """Bytecodes per cycle (all, and by function), Python calls per cycle: medians over the
    cycles after arming's blend (the running cycle's path)."""
    by_function: dict[str, int] = collections.defaultdict(int)
    per_cycle: list[tuple[int, int]] = []
    count = [0, 0]
    running = [False]

    def tracer(frame, event, arg):
        if event == "opcode":
            count[0] += 1
            if running[0]:
                by_function[frame.f_code.co_qualname] += 1
        elif event == "call":
            count[1] += 1
            frame.f_trace_opcodes, frame.f_trace_lines = True, False
        return tracer

    cycle = gateway.Gateway.cycle

    def counted(self, *a, **k):
        count[0] = count[1] = 0
        running[0] = self.state == gateway.GatewayState.RUNNING
        sys.settrace(tracer)
        try:
            return cycle(self, *a, **k)
        finally:
            sys.settrace(None)
            if running[0]:
                per_cycle.append((count[0], count[1]))

    gateway.Gateway.cycle = counted
    _run(duration)
    n = len(per_cycle)
    print(f"running cycles {n}: bytecodes per cycle median "
          f"{statistics.median(c for c, _ in per_cycle):.0f}, mean "
          f"{statistics.mean(c for c, _ in per_cycle):.1f}; Python calls per cycle median "
          f"{statistics.median(c for _, c in per_cycle):.0f}")
    total = sum(by_function.values())
    for name, k in sorted(by_function.items(), key=lambda kv: -kv[1])[:30]:
        print(f"{name:44s} {k / n:8.1f} per cycle  {100 * k / total:5.1f} %")


def _skipped(instr: dis.Instruction, previous: dis.Instruction | None) -> bool:
    """Never reached untraced: a ``CALL`` after a ``PRECALL`` specialised for a builtin or a C
    method (that ``PRECALL`` makes the call), a jump after a ``COMPARE_OP_*_JUMP`` (which
    jumps itself). A traced frame runs both, so the trace counts them."""
    if previous is None:
        return False
    before = previous.opname
    if instr.opname.startswith("CALL"):
        return before.startswith("PRECALL_") and before not in (
            "PRECALL_ADAPTIVE", "PRECALL_PYFUNC", "PRECALL_BOUND_METHOD")
    return (instr.opname.startswith("POP_JUMP") and before.startswith("COMPARE_OP_")
            and before.endswith("_JUMP"))


def _generic(instr: dis.Instruction, previous: dis.Instruction | None) -> bool:
    """Left in its generic or adaptive form, and reached untraced."""
    name = instr.opname
    if _skipped(instr, previous):
        return False
    return name.endswith("_ADAPTIVE") or name in dis.opmap and dis.opmap[name] in _SPECIALISABLE


# the instructions 3.11 has specialised forms of (dis.opmap holds the generic names only)
_SPECIALISABLE = {dis.opmap[n] for n in (
    "LOAD_ATTR", "STORE_ATTR", "LOAD_GLOBAL", "LOAD_METHOD", "BINARY_OP", "COMPARE_OP",
    "BINARY_SUBSCR", "STORE_SUBSCR", "UNPACK_SEQUENCE", "PRECALL", "CALL") if n in dis.opmap}


def unspecialised(duration: float, warm: int) -> dict:
    """Bytecodes per running cycle after the first ``warm`` running cycles (all, and by
    function, as the cycle runs them untraced), and those left generic: per cycle, by
    instruction, and by site (function, line, instruction)."""
    counts: collections.Counter = collections.Counter()
    cycles, running = [0], [0]

    def tracer(frame, event, arg):
        if event == "opcode":
            counts[frame.f_code, frame.f_lasti] += 1
        elif event == "call":
            frame.f_trace_opcodes, frame.f_trace_lines = True, False
        return tracer

    cycle = gateway.Gateway.cycle

    def counted(self, *a, **k):
        # Only counted cycles are traced: a traced frame runs the generic instructions, so the
        # untraced running cycles before are what specialises the running path's code.
        if self.state != gateway.GatewayState.RUNNING:
            return cycle(self, *a, **k)
        running[0] += 1
        if running[0] <= warm:
            return cycle(self, *a, **k)
        cycles[0] += 1
        sys.settrace(tracer)
        try:
            return cycle(self, *a, **k)
        finally:
            sys.settrace(None)

    gateway.Gateway.cycle = counted
    try:
        _run(duration)
    finally:
        gateway.Gateway.cycle = cycle
    n = cycles[0]
    if n == 0:
        raise SystemExit(f"no running cycle after the first {warm} of them: give a longer "
                         f"--duration")
    total, by_name, sites = 0, collections.Counter(), collections.Counter()
    by_function: collections.Counter = collections.Counter()
    for code in {c for c, _ in counts}:
        instructions = list(dis.get_instructions(code, adaptive=True))
        previous = dict(zip((i.offset for i in instructions[1:]), instructions))
        for instr in instructions:
            k = counts.get((code, instr.offset), 0)
            before = previous.get(instr.offset)
            if not k or _skipped(instr, before):
                continue
            total += k
            by_function[code.co_qualname] += k
            if _generic(instr, before):
                by_name[instr.opname] += k
                sites[code.co_qualname, instr.positions.lineno, instr.opname, instr.argrepr] += k
    return {"cycles": n, "bytecodes": total / n,
            "by_function": {name: k / n for name, k in by_function.most_common()},
            "generic": sum(by_name.values()) / n,
            "by_instruction": {name: k / n for name, k in by_name.most_common()},
            "sites": [(*site, k / n) for site, k in sites.most_common()]}


def report_unspecialised(r: dict) -> None:
    print(f"running cycles {r['cycles']}: {r['bytecodes']:.0f} bytecodes a cycle, "
          f"{r['generic']:.0f} of them generic ({100 * r['generic'] / r['bytecodes']:.1f} %)")
    for name, k in r["by_instruction"].items():
        print(f"  {name:28s} {k:7.1f} per cycle")
    print("sites:")
    for function, line, name, arg, k in r["sites"][:25]:
        print(f"  {k:5.2f}  {function}:{line}  {name} {arg}")


if __name__ == "__main__":
    main()
