#!/usr/bin/env python3
"""No false alarm from the supervisor's model checks: the healthy sweep, and its margins.

Lock-step runs of ``--duration`` seconds (60 by default) over both plant fidelities, sine and
step, 1 kHz and 2 kHz, each under the variations of ``tools/dev/robustness.py`` (bulk modulus
x0.5..x1.5, load 0..1000 N, encoder noise, transport delay off the model), plus 1 % random
encoder drops and the PID controller, and the corners where two of them combine (bulk modulus
x0.5 and x1.5 with a load of -1000 N and +1000 N: the oil softest or stiffest under the largest
load either way). Every run must end without a fault; the margin of each model-based check is
its threshold over the largest healthy statistic of the run (innovation window test, the
model's unknown force on a frozen reading, the pressure witness on a frozen reading, the
controller's disturbance estimate), and the plausibility reach's its reach over the largest
step between two samples used. The table prints the smallest margin of each check per row.

    python tools/dev/supervisor_margin.py                    # the full sweep, 2 processes
    python tools/dev/supervisor_margin.py --duration 10 --json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from multiprocessing import Pool
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from robustness import variations  # noqa: E402  (the same variations, one place)

from eha_hil.gateway.config import GatewayConfig
from eha_hil.runs.lockstep import run_lockstep  # noqa: E402
from eha_hil.safety.config import SafetyConfig
from eha_hil.safety.supervisor import PLAUSIBLE_MARGIN_M  # noqa: E402
from eha_hil.timing.config import TimingConfig
from sim_target.faults import parse_fault  # noqa: E402
from sim_target.node import DriveConfig  # noqa: E402
from sim_target.plant import PlantConfig  # noqa: E402

# Two variations at once, each at the end of its range: the single-parameter sweep missed a
# false OVERLOAD (beta x0.5, -1000 N) and a piston at 0.52 m/s (beta x0.5, +1000 N).
# (and the load's other sign alone: a pulling load holds chamber B up, where a pushing one
# holds A)
COMBINED = [("load -1000 N", {"FL": -1000.0}, {})]
COMBINED += [(f"beta x{s:g} {f:+g} N", {"beta": s * 1.8e9, "FL": f}, {})
             for s in (0.5, 1.5) for f in (-1000.0, 1000.0)]


def jobs(duration: float, fidelities=("paper", "realistic"), scenarios=("sine", "step"),
         only: list[str] | None = None) -> list[tuple]:
    out = []
    for rate in (1000.0, 2000.0):
        cases = [(label, pk, lk, "eso", []) for label, pk, lk in variations(rate) + COMBINED]
        cases += [("drops 1 %", {}, {}, "eso", ["drop@0,p=0.01"]),
                  ("pid", {}, {}, "pid", [])]
        if only:
            cases = [c for c in cases if c[0] in only]
        for fidelity in fidelities:
            for scenario in scenarios:
                out += [(rate, fidelity, scenario, *case, duration) for case in cases]
    return out


def run(job: tuple) -> dict:
    rate, fidelity, scenario, label, plant_kw, loop_kw, controller, faults, duration = job
    timing = TimingConfig(rate_hz=rate, transport_delay_s=loop_kw.get("model_delay", 0.0002))
    # The PID over CAN leaves the 5 mm tracking band on these scenarios (TRACKING_ERROR):
    # widened here so that its runs last and the model checks see them.
    safety = SafetyConfig(tracking_error_m=0.05) if controller == "pid" else SafetyConfig()
    gw = GatewayConfig(controller=controller, scenario=scenario, timing=timing, safety=safety)
    r = run_lockstep(gw, PlantConfig.preset(fidelity, **plant_kw),
                     DriveConfig(period_s=1.0 / rate), duration,
                     transport_delay=loop_kw.get("delay"),
                     faults=[parse_fault(f) for f in faults])
    return {"rate_hz": rate, "fidelity": fidelity, "scenario": scenario, "variation": label,
            "faults": [e.as_dict() for e in r.gateway.fault_events],
            **r.gateway.supervisor.margins(), "reach": reach_margin(r, 1.0 / rate)}


def reach_margin(result, ts: float) -> float:
    """The plausibility reach over the largest step between two consecutive samples used (the
    rows' readings at the instants they were taken)."""
    rows = result.rows
    rejected_here = np.diff(rows["rejected"], prepend=rows["rejected"][:1]) > 0
    used = np.isfinite(rows["age"]) & ~rejected_here
    y, taken = rows["y"][used], (rows["t"] - rows["age"])[used]
    dt = np.diff(taken)
    new = dt > 1e-9
    dy, dt = np.abs(np.diff(y))[new], dt[new]
    if not dy.size or not np.any(dy > 0):
        return math.inf
    reach = result.gateway.supervisor.reach_speed * np.maximum(dt, ts) + PLAUSIBLE_MARGIN_M
    return float(np.min(reach[dy > 0] / dy[dy > 0]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--fidelity", action="append", choices=("paper", "realistic"))
    ap.add_argument("--scenario", action="append", choices=("sine", "step"))
    ap.add_argument("--variation", action="append", metavar="LABEL",
                    help="only this variation (its label in the table; repeatable)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    todo = jobs(args.duration, args.fidelity or ("paper", "realistic"),
                args.scenario or ("sine", "step"), args.variation)
    if not todo:
        ap.error(f"no variation called {', '.join(args.variation)}")
    with Pool(args.jobs) as pool:
        results = pool.map(run, todo, chunksize=1)
    if args.json:
        json.dump(results, sys.stdout, indent=2, default=lambda x: None)
        sys.stdout.write("\n")
    else:
        print(f"{'rate':>6} {'fidelity':<9} {'scenario':<6} {'variation':<18} "
              f"{'innovation':>10} {'force':>7} {'pressure':>8} {'estimate':>8} {'reach':>6}"
              "  faults")
        for r in results:
            print(f"{r['rate_hz']:>6g} {r['fidelity']:<9} {r['scenario']:<6} "
                  f"{r['variation']:<18} {_m(r['innovation']):>10} {_m(r['force']):>7} "
                  f"{_m(r['pressure']):>8} {_m(r['estimate']):>8} {_m(r['reach']):>6}  "
                  f"{', '.join(f['code'] for f in r['faults']) or '-'}")
        for key in ("innovation", "force", "pressure", "estimate", "reach"):
            worst = min(results, key=lambda r: r[key])
            print(f"smallest {key} margin: {_m(worst[key])} ({worst['rate_hz']:g} Hz "
                  f"{worst['fidelity']} {worst['scenario']} {worst['variation']})")
    alarms = [r for r in results if r["faults"]]
    print(f"{len(results)} runs of {args.duration:g} s, {len(alarms)} with a fault",
          file=sys.stderr)
    return 1 if alarms else 0


def _m(x: float) -> str:
    return "inf" if not math.isfinite(x) else f"{x:.2f}"


if __name__ == "__main__":
    sys.exit(main())
