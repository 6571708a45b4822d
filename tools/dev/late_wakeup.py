#!/usr/bin/env python3
"""Late wake-ups of the gateway in simulated time: what a loaded host does to tracking.

Lock-step sine runs on the realistic plant with the drive sampling half a period after the
gateway's deadlines, so that a cycle woken more than that late finds a sample taken after its
deadline (``run_lockstep(late_wakeup=...)``; the drive runs on meanwhile, the command leaves
late). The gateway takes such a sample back to its deadline along the estimated velocity
(``Gateway._at_deadline``); the table shows tracking against the on-time run.

    python tools/dev/late_wakeup.py [--duration 6]
"""

from __future__ import annotations

import argparse

import numpy as np

from eha_hil.gateway.config import GatewayConfig
from eha_hil.records.metrics import SINE_SKIP_S
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.safety.states import GatewayState
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig

PATTERNS = [
    ("on time", None),
    ("every 5th cycle 0.7 ms late", lambda k: 0.7e-3 if k % 5 == 0 else 0.0),
    ("every 5th cycle 0.95 ms late", lambda k: 0.95e-3 if k % 5 == 0 else 0.0),
    ("every cycle 0.7 ms late", lambda k: 0.7e-3),
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=6.0)
    args = ap.parse_args()
    if args.duration <= SINE_SKIP_S + 0.5:
        # the sine's tracking error counts only after its first SINE_SKIP_S
        ap.error(f"--duration must exceed {SINE_SKIP_S + 0.5:g} s: the error counts from "
                 f"{SINE_SKIP_S:g} s on")
    drive = DriveConfig(sample_phase_s=0.5e-3)
    print(f"{'wake-ups':30} {'rms [um]':>9} {'max [um]':>9} {'late samples':>13}  faults")
    for name, late in PATTERNS:
        r = run_lockstep(GatewayConfig(), PlantConfig.preset("realistic"), drive, args.duration,
                         late_wakeup=late)
        s = r.summary()
        running = r.rows["state"] == GatewayState.RUNNING
        n_late = int(np.count_nonzero(running & (r.rows["age"] < 0.0)))
        print(f"{name:30} {s['rms_error_m'] * 1e6:9.2f} {s['max_error_m'] * 1e6:9.1f} "
              f"{n_late:13d}  {[e['code'] for e in s['fault_events']] or '-'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
