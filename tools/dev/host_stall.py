#!/usr/bin/env python3
"""Stalls of the gateway's host in simulated time: the control loop after missed deadlines,
how long a stall it rides out and what the first cycles after it do to the command.

Lock-step sine runs on the realistic plant (the drive sampling half a period after the
gateway's deadlines, as in the real-time demo) in which the gateway is not scheduled for
``n`` deadlines at t_scn = 3.882 s (where a demo's record showed it), while the drive runs on
and holds the last command (``run_lockstep(host_stall=...)``); the cycle after the stall wakes
on time or 0.58 ms late (its sample taken after the deadline). Each row: the largest tracking
error, the largest command and the largest command step, and the damping-gain flips between
its bounds, over the 0.3 s from the stall's start; faults latched.

    python tools/dev/host_stall.py [--stalls 5 10 20 21] [--late 0 0.58] [--at 3.977]
        [--one-period-gain]
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from eha_hil.gateway.config import GatewayConfig
from eha_hil.runs.lockstep import run_lockstep
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig

STALL_AT_S = 3.882      # scenario time of the stall


def _one_period_gain(k, gateway, drive) -> None:
    """The observer's correction after a gap with the one-period gain, instead of
    ``DiscreteESO.gap_gain``'s (the comparison of docs/performance.md)."""
    if k == 0:
        gateway.controller.observer._gap_after = math.inf


def measure(stalled: int, late_ms: float, at_s: float = STALL_AT_S,
            one_period_gain: bool = False) -> dict:
    gw = GatewayConfig()
    drive = DriveConfig(sample_phase_s=0.5e-3)
    ts = gw.timing.period
    k0 = int(round(at_s / ts)) + 3   # the gateway arms three samples in
    r = run_lockstep(gw, PlantConfig.preset("realistic"), drive, at_s + 0.4,
                     host_stall=lambda k: k0 <= k < k0 + stalled,
                     late_wakeup=lambda k: late_ms * 1e-3 if k == k0 + stalled else 0.0,
                     on_cycle=_one_period_gain if one_period_gain else None)
    rows = r.rows
    window = (rows["t"] >= k0 * ts) & (rows["t"] < k0 * ts + 0.3)
    command, kd = rows["command"][window], rows["kd"][window]
    eso = r.gateway.preset.eso
    kd_span = eso.kd_max - eso.damping_gain(0.0, 0.0, True)
    err = np.abs(rows["y"] - rows["ref_sample"])[window]
    err = err[np.isfinite(err)]      # none once a fault stopped the motor
    return {"max_error_um": float(np.max(err)) * 1e6 if err.size else float("nan"),
            "command_peak": float(np.max(np.abs(command))),
            "command_step": float(np.max(np.abs(np.diff(command)))),
            "kd_flips": int(np.count_nonzero(np.abs(np.diff(kd)) > 0.5 * kd_span)),
            "d_peak": float(np.nanmax(np.abs(rows["d"][window]))),
            "faults": [e.code.name for e in r.gateway.fault_events]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--stalls", type=int, nargs="+", default=[0, 5, 10, 20, 21])
    ap.add_argument("--late", type=float, nargs="+", default=[0.0, 0.58],
                    help="lateness of the cycle after the stall [ms], < 1")
    ap.add_argument("--at", type=float, default=STALL_AT_S, metavar="S",
                    help=f"scenario time of the stall's start (default {STALL_AT_S} s; "
                         "3.977 s: just before the sine's reversal at 4 s)")
    ap.add_argument("--one-period-gain", action="store_true",
                    help="correct the first sample after a gap with the one-period gain "
                         "instead of DiscreteESO.gap_gain's (the comparison of "
                         "docs/performance.md)")
    args = ap.parse_args()
    print(f"{'stall':>5} {'late':>5} {'max |e| [um]':>12} {'|u| peak':>9} {'|du| max':>9} "
          f"{'kd flips':>8} {'|d| peak':>9}  faults")
    for stalled in args.stalls:
        for late in args.late if stalled else [0.0]:
            m = measure(stalled, late, args.at, args.one_period_gain)
            print(f"{stalled:5d} {late:5.2f} {m['max_error_um']:12.1f} {m['command_peak']:9.1f} "
                  f"{m['command_step']:9.1f} {m['kd_flips']:8d} {m['d_peak']:9.0f}  "
                  f"{', '.join(m['faults']) or '-'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
