#!/usr/bin/env python3
"""Benchmark of the offline closed loop (issue 2): wall time of ``eha-hil simulate`` runs.

Runs each case several times in this one process, one after the other, and reports the median
and the best wall time with the real-time factor (simulated seconds per wall second). The paper
case is the Table 1 design at 100 kHz, run once per repetition.

    python tools/bench_simulate.py              # 5 repetitions
    python tools/bench_simulate.py --repeat 3 --json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

from eha_hil.control.limits import CommandLimits
from eha_hil.simulation import SimulationConfig, simulate
from sim_target.plant import PlantConfig

CASES = {
    "sine 1 kHz, realistic plant at 10 kHz": SimulationConfig(
        scenario="sine", rate_hz=1000.0, plant=PlantConfig.preset("realistic")),
    "sine 1 kHz, paper plant at 10 kHz": SimulationConfig(
        scenario="sine", rate_hz=1000.0, plant=PlantConfig.preset("paper")),
    "sine 2 kHz, realistic plant at 10 kHz": SimulationConfig(
        scenario="sine", rate_hz=2000.0, plant=PlantConfig.preset("realistic")),
    "sine 100 kHz, paper gains, paper plant at 100 kHz": SimulationConfig(
        scenario="sine", rate_hz=100_000.0, gains="paper", limits=CommandLimits(),
        plant=PlantConfig.preset("paper", step_hz=100_000.0)),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--paper-repeat", type=int, default=1,
                    help="repetitions of the slow 100 kHz case")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rows = []
    for name, cfg in CASES.items():
        n = args.paper_repeat if cfg.rate_hz > 10_000 else args.repeat
        if n <= 0:
            continue
        walls = []
        for _ in range(n):
            t0 = time.perf_counter()
            r = simulate(cfg)
            walls.append(time.perf_counter() - t0)
        med = statistics.median(walls)
        rows.append({"case": name, "runs": n, "simulated_s": cfg.duration,
                     "median_wall_s": med, "best_wall_s": min(walls),
                     "real_time_factor": cfg.duration / med,
                     "rms_error_m": r.summary()["rms_error_m"]})
        if not args.json:
            print(f"{name:52s} median {med:6.2f} s  best {min(walls):6.2f} s  "
                  f"x{cfg.duration / med:5.1f} real time  (n={n})", flush=True)
    if args.json:
        json.dump(rows, sys.stdout, indent=2)
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
