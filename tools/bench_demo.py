#!/usr/bin/env python3
"""N consecutive ``eha-hil demo`` runs with default settings, each in its own process as a user
runs it: how many faulted, whether every fault carries its cause, and the RMS error of each run
without fault against the lock-step run (the same scenario in simulated time).

    python tools/bench_demo.py [--runs 20] [--json] [--keep DIR]

``--keep DIR`` writes each run's whole ``demo --json`` summary there (``run-NN.json``), for a
look at an odd run afterwards.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path


def demo(*extra: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "eha_hil.cli", "demo", "--json", *extra],
                         capture_output=True, text=True, check=True).stdout
    return json.loads(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--keep", type=Path, default=None, metavar="DIR",
                    help="write each run's demo --json summary into DIR")
    args = ap.parse_args()
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
    load = list(os.getloadavg())
    lockstep = demo("--lockstep")["rms_error_m"]
    runs = []
    for i in range(args.runs):
        s = demo()
        if args.keep is not None:
            (args.keep / f"run-{i + 1:02d}.json").write_text(json.dumps(s, indent=1) + "\n")
        own = s.get("drive", {}).get("own_timing", {})
        row = {"run": i + 1, "faults": [{k: e.get(k) for k in ("code", "detail", "cause")}
                                        for e in s["fault_events"]],
               "rms_error_m": s["rms_error_m"],
               "rms_over_lockstep": (s["rms_error_m"] / lockstep
                                     if s["rms_error_m"] and not s["fault_events"] else None),
               "drive_priority": own.get("priority"),
               "drive_longest_stall_s": own.get("longest_stall_s"),
               "gateway_lateness_p99_s": s["timing"]["lateness_p99_s"],
               "samples_after_deadline": s["timing"].get("samples_after_deadline")}
        runs.append(row)
        if not args.json:
            faults = "; ".join(f"{f['code']} ({f['cause']})" for f in row["faults"]) or "none"
            ratio = row["rms_over_lockstep"]
            after = row["samples_after_deadline"] or {"cycles": 0, "longest_stretch_s": 0.0}
            print(f"run {i + 1:2d}: faults {faults}; rms x"
                  + ("n/a" if ratio is None else f"{ratio:.2f}") + " lock-step; "
                  f"{after['cycles']} cycles used a sample taken after their deadline "
                  f"(longest stretch {after['longest_stretch_s']:.2f} s)", flush=True)
    clean = [r["rms_over_lockstep"] for r in runs if r["rms_over_lockstep"] is not None]
    result = {
        "runs": args.runs, "load_average_at_start": load, "lockstep_rms_error_m": lockstep,
        "runs_with_fault": sum(1 for r in runs if r["faults"]),
        "every_fault_has_a_cause": all(f["cause"] for r in runs for f in r["faults"]),
        "worst_rms_over_lockstep_without_fault": max(clean) if clean else None,
        "all_within_1_3x": all(x <= 1.3 for x in clean), "detail": runs}
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
    else:
        print(f"{result['runs_with_fault']} of {args.runs} runs faulted; every fault has a cause: "
              f"{result['every_fault_has_a_cause']}; worst rms without fault "
              f"x{result['worst_rms_over_lockstep_without_fault']:.2f} lock-step "
              f"(load average at start {' '.join(f'{x:.2f}' for x in load)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
