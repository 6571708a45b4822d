#!/usr/bin/env python3
"""Where the gateway cycle's time goes: its pieces timed inside the running cycle.

Runs the default lock-step sine (realistic plant, 1 kHz) with each listed method wrapped in a
timer, counted only while the gateway's cycle runs (the controller's start-up probes are not
cycles), and prints the median of each. A wrapper adds its own 0.15-0.3 us to every timed call
and to the calls around it: read the figures against each other and against the untimed cycle
(`tools/status_cost.py`, `eha-hil bench`), not as absolute costs. Compare two trees with
``PYTHONPATH=<tree> python tools/cycle_pieces.py``.

    python tools/cycle_pieces.py [--duration 3]
"""

from __future__ import annotations

import argparse
import collections
import statistics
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
    args = ap.parse_args()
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
    cfg = GatewayConfig()
    plant = PlantConfig.preset("realistic")
    load_kernel(plant)
    r = run_lockstep(cfg, plant, DriveConfig(period_s=cfg.timing.period,
                                             status_period_s=cfg.safety.drive_status_period_s),
                     args.duration)
    if r.summary()["fault_events"]:
        raise SystemExit("the run faulted: its cycle times are not comparable")
    for label, values in sorted(times.items(), key=lambda kv: -statistics.median(kv[1])):
        median_us = statistics.median(values) / 1e3
        print(f"{label:40s} {len(values):6d} calls  median {median_us:6.2f} us")


if __name__ == "__main__":
    main()
