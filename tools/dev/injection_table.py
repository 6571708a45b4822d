#!/usr/bin/env python3
"""The fault-injection table the notes and docs quote: ten lying-encoder and overload cases in
lock-step, each with the fault it was named as, after how long, and how far the piston really
travelled meanwhile. Deterministic: two trees compare line by line
(``PYTHONPATH=<tree> python tools/dev/injection_table.py``).

    python tools/dev/injection_table.py [--json]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CASES = (("sine", "stuck@4,for=1"), ("step", "stuck@4.05,for=1"), ("step", "stuck@4.02,for=1"),
         ("step", "stuck@3.5,for=1"), ("sine", "jump@5,mm=2"), ("sine", "jump@5,mm=0.3"),
         ("step", "jump@4.3,mm=-2"), ("sine", "load@3,newtons=5000"), ("sine", "block@4"),
         ("step", "block@4.05"))


def row(scenario: str, spec: str) -> dict:
    """One case through ``eha-hil demo --lockstep --duration 8 --json``."""
    out = subprocess.run([sys.executable, "-m", "eha_hil.cli", "demo", "--lockstep",
                          "--duration", "8", "--scenario", scenario, "--inject", spec,
                          "--json"], capture_output=True, text=True, check=True).stdout
    s = json.loads(out)
    inj = s["injections"][0]
    return {"scenario": scenario, "inject": spec, "code": inj["detected_code"],
            "after_s": inj["detected_after_s"], "true_travel_m": inj["true_travel_m"],
            "rms_error_m": s["rms_error_m"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="one JSON list on stdout")
    args = ap.parse_args()
    rows = [row(*case) for case in CASES]
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    print(f"{'case':28s} {'named as':20s} {'after':>8s} {'true travel':>12s}")
    for r in rows:
        after = "never" if r["after_s"] is None else f"{r['after_s'] * 1e3:.0f} ms"
        travel = "n/a" if r["true_travel_m"] is None else f"{r['true_travel_m'] * 1e3:.3f} mm"
        print(f"{r['scenario'] + ' ' + r['inject']:28s} {str(r['code']):20s} {after:>8s} "
              f"{travel:>12s}")


if __name__ == "__main__":
    main()
