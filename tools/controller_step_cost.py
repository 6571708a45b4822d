#!/usr/bin/env python3
"""What options of the ESO controller cost its step: a preset against itself without them.

Runs the controller's ``step`` along the sine (the samples on the reference, no plant: the
cost of the law and the observer, not of a loop) for ``--steps`` periods, each variant in turn,
``--repeat`` times, and prints the median microseconds per step of each and their ratio (side
by side in one process: the machine's load moves both alike).

    python tools/controller_step_cost.py                      # 1khz against it without the
                                                               # sixth round's two options
    python tools/controller_step_cost.py --gains 2khz --without cruise
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time

from eha_hil.control.backstepping import ESOGains
from eha_hil.control.factory import make_controller
from eha_hil.control.gains import preset_for
from eha_hil.control.limits import CommandLimits
from eha_hil.control.references import Sine
from sim_target.plant import PlantConfig


def step_cost_us(preset, rate: float, steps: int) -> float:
    ctl = make_controller("eso", preset, rate, PlantConfig.preset("realistic").g0,
                          CommandLimits())
    ctl.reset(0.0, 4.0)
    ref = Sine()
    samples = [ref.sample(k / rate) for k in range(steps)]
    step = ctl.step
    t0 = time.perf_counter()
    for s in samples:
        step(s.x, s)
    return (time.perf_counter() - t0) / steps * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--gains", default="1khz")
    ap.add_argument("--rate", type=float, default=None, help="default: the preset's")
    ap.add_argument("--without", default="cruise,deadband_slope_rest",
                    help="options of ESOGains set back to their defaults, separated by commas")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args()
    preset = preset_for(args.gains, args.rate or 1000.0)
    rate = args.rate or preset.rate_hz or 1000.0
    fields = {f.name: f.default for f in dataclasses.fields(ESOGains)}
    names = [n.strip() for n in args.without.split(",") if n.strip()]
    unknown = [n for n in names if n not in fields]
    if unknown:
        print(f"--without: not options of ESOGains: {', '.join(unknown)}", file=sys.stderr)
        return 2
    bare = dataclasses.replace(preset, eso=dataclasses.replace(
        preset.eso, **{n: fields[n] for n in names}))
    runs: dict[str, list[float]] = {preset.name: [], f"without {', '.join(names)}": []}
    for _ in range(args.repeat):
        for (label, times), p in zip(runs.items(), (preset, bare)):
            times.append(step_cost_us(p, rate, args.steps))
    medians = {label: statistics.median(t) for label, t in runs.items()}
    for label, m in medians.items():
        print(f"{label:45s} {m:6.2f} us per step (median of {args.repeat})")
    a, b = medians.values()
    print(f"ratio {a / b:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
