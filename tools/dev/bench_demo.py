#!/usr/bin/env python3
"""N consecutive ``eha-hil demo`` runs with default settings, each in its own process as a user
runs it: how many faulted, whether every fault carries its cause, and the RMS error of each run
without fault against the lock-step run (the same scenario in simulated time). One demo proves
little on a shared host: this tells whether the real-time demo holds up run after run here.

    python tools/dev/bench_demo.py [--runs 20] [--json] [--keep DIR] [--drive-in both]
                               [--config FILE]

``--keep DIR`` writes each run's whole ``demo --json`` summary there (``run-NN.json``), for a
look at an odd run afterwards. ``--drive-in both`` alternates the drive in its own process
(the default) and in a thread (``demo --drive-in thread``), run by run, so that both see the
same minutes of the host: ``--runs`` of each. ``--config FILE`` is passed to every demo (the
lock-step one too), e.g. a ``[timing] spin_s = 0`` beside the default ``"auto"``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from eha_hil.runs.realtime_demo import DRIVE_IN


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
    ap.add_argument("--drive-in", choices=(*DRIVE_IN, "both"), default="process",
                    help="where the simulated drive runs (both: alternating, run by run)")
    ap.add_argument("--config", type=Path, default=None, metavar="FILE",
                    help="settings passed to every demo (demo --config)")
    args = ap.parse_args()
    config = () if args.config is None else ("--config", str(args.config))
    if args.keep is not None:
        args.keep.mkdir(parents=True, exist_ok=True)
    load = list(os.getloadavg())
    lockstep = demo("--lockstep", *config)["rms_error_m"]
    runs = []
    modes = list(DRIVE_IN) if args.drive_in == "both" else [args.drive_in]
    for i, mode in ((i, m) for i in range(args.runs) for m in modes):
        s = demo("--drive-in", mode, *config)
        if args.keep is not None:
            (args.keep / f"run-{i + 1:02d}-{mode}.json").write_text(json.dumps(s, indent=1)
                                                                    + "\n")
        own = s.get("drive", {}).get("own_timing", {})
        row = {"run": i + 1, "drive_in": mode,
               "faults": [{k: e.get(k) for k in ("code", "detail", "cause")}
                          for e in s["fault_events"]],
               "rms_error_m": s["rms_error_m"],
               "rms_over_lockstep": (s["rms_error_m"] / lockstep
                                     if s["rms_error_m"] and not s["fault_events"] else None),
               "drive_priority": own.get("priority"),
               "drive_longest_stall_s": own.get("longest_stall_s"),
               "drive_lateness_p50_s": own.get("lateness_p50_s"),
               "gateway_lateness_p50_s": s["timing"].get("lateness_p50_s"),
               "gateway_lateness_p99_s": s["timing"]["lateness_p99_s"],
               "samples_after_deadline": s["timing"].get("samples_after_deadline")}
        runs.append(row)
        if not args.json:
            faults = "; ".join(f"{f['code']} ({f['cause']})" for f in row["faults"]) or "none"
            ratio = row["rms_over_lockstep"]
            after = row["samples_after_deadline"] or {"cycles": 0, "longest_stretch_s": 0.0}
            print(f"run {i + 1:2d} ({mode}): faults {faults}; rms x"
                  + ("n/a" if ratio is None else f"{ratio:.2f}") + " lock-step; "
                  f"{after['cycles']} cycles used a sample taken after their deadline "
                  f"(longest stretch {after['longest_stretch_s']:.2f} s)", flush=True)
    result = {"runs": args.runs, "load_average_at_start": load,
              "load_average_at_end": list(os.getloadavg()), "lockstep_rms_error_m": lockstep,
              "by_drive_in": {m: totals([r for r in runs if r["drive_in"] == m]) for m in modes},
              "detail": runs}
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
    else:
        for mode, t in result["by_drive_in"].items():
            worst = t["worst_rms_over_lockstep_without_fault"]
            print(f"drive in a {mode}: {t['runs_with_fault']} of {args.runs} runs faulted; every "
                  f"fault has a cause: {t['every_fault_has_a_cause']}; worst rms without fault "
                  + ("n/a" if worst is None else f"x{worst:.2f}") + " lock-step "
                  f"(load average at start {' '.join(f'{x:.2f}' for x in load)})")
    return 0


def totals(runs: list[dict]) -> dict:
    clean = [r["rms_over_lockstep"] for r in runs if r["rms_over_lockstep"] is not None]
    return {"runs_with_fault": sum(1 for r in runs if r["faults"]),
            "every_fault_has_a_cause": all(f["cause"] for r in runs for f in r["faults"]),
            "worst_rms_over_lockstep_without_fault": max(clean) if clean else None,
            "all_within_1_3x": all(x <= 1.3 for x in clean)}


if __name__ == "__main__":
    sys.exit(main())
