"""What the drive status at loop rate costs the gateway cycle, side by side in one run.

The pressure witness (issue 7) needs ``EHA_DRIVE_STATUS`` every period; before it the status came
every 20 ms. This runs the default lock-step sine (realistic plant, 1 kHz) with the status every
1 ms with and without the witness, and every 20 ms, in turns, and prints the median gateway cycle
(the ``compute`` column, as ``eha-hil bench`` reports ``cycle_us``) of each.

    python tools/status_cost.py [--rounds 3] [--duration 4]
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics

import numpy as np

from eha_hil.gateway.config import GatewayConfig
from eha_hil.runs.lockstep import run_lockstep
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig, load_kernel

CASES = (("status 1 ms, witness on", 0.001, True),
         ("status 1 ms, witness off", 0.001, False),
         ("status 20 ms", 0.02, True))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--duration", type=float, default=4.0)
    args = ap.parse_args()
    base = GatewayConfig()
    plant = PlantConfig.preset("realistic")
    load_kernel(plant)
    medians: dict[str, list[float]] = {name: [] for name, _, _ in CASES}
    for _ in range(args.rounds):
        for name, period, witness in CASES:
            cfg = dataclasses.replace(base, safety=dataclasses.replace(
                base.safety, drive_status_period_s=period, pressure_witness=witness))
            r = run_lockstep(cfg, plant, DriveConfig(period_s=cfg.timing.period,
                                                     status_period_s=period), args.duration)
            if r.summary()["fault_events"]:
                raise SystemExit(f"{name}: the run faulted, its cycle times are not comparable")
            medians[name].append(float(np.median(r.rows["compute"])) * 1e6)
    for name, values in medians.items():
        print(f"{name:26s} cycle p50 {statistics.median(values):5.1f} us  "
              f"(rounds: {', '.join(f'{v:.1f}' for v in values)})")


if __name__ == "__main__":
    main()
