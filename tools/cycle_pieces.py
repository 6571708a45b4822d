#!/usr/bin/env python3
"""Where the gateway cycle's time goes: its pieces timed inside the running cycle.

Runs the default lock-step sine (realistic plant, 1 kHz) with each listed method wrapped in a
timer, counted only while the gateway's cycle runs (the controller's start-up probes are not
cycles), and prints the median of each. A wrapper adds its own 0.15-0.3 us to every timed call
and to the calls around it: read the figures against each other and against the untimed cycle
(`tools/status_cost.py`, `eha-hil bench`), not as absolute costs. Compare two trees with
``PYTHONPATH=<tree> python tools/cycle_pieces.py``.

``--bytecodes`` counts instead of timing: the Python bytecodes each function executes per
cycle (``sys.settrace`` opcode events; Python functions only, C calls are one bytecode of
their caller). The count does not move with the machine's load, so two trees compare on a
busy shared host where their times do not; it is a proxy, not a time (a bytecode costs
5-50 ns by kind: ``LOAD_FAST`` the least, a call or an attribute miss the most).

    python tools/cycle_pieces.py [--duration 3] [--bytecodes]
"""

from __future__ import annotations

import argparse
import collections
import statistics
import sys
import time

from eha_hil import gateway, supervisor
from eha_hil.busio import BusIO
from eha_hil.control import backstepping, eso, friction, limits, references
from eha_hil.gateway import GatewayConfig
from eha_hil.runner import run_lockstep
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
    args = ap.parse_args()
    if args.bytecodes:
        count_bytecodes(args.duration)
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


if __name__ == "__main__":
    main()
