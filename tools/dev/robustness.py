#!/usr/bin/env python3
"""Robustness of a gain preset: sine RMS under plant and loop variations, so that a preset is
chosen on how it holds up off its nominal model, not on the nominal run alone.

Each variation changes the true plant or loop while the controller keeps its nominal model
(g0 from the nominal bulk modulus, observer assuming no transport delay). Printed as the ratio
to the nominal RMS of the same plant fidelity; a run that diverges or is refused shows as such.
Several presets (``--gains a,b,c``) print side by side, each variation marked ``!`` where it
is above ``--bound`` (40 um: every variation of a preset must stay under it) or diverged.

    python tools/dev/robustness.py --rate 1000
    python tools/dev/robustness.py --rate 1000 --gains 1khz-basic,1khz,1khz-plus
    python tools/dev/robustness.py --rate 2000 --gains 2khz --json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from multiprocessing import Pool

from eha_hil.simulation import SimulationConfig, simulate
from sim_target.plant import PlantConfig


def variations(rate: float) -> list[tuple[str, dict, dict]]:
    """(label, plant overrides, loop overrides)."""
    ts = 1.0 / rate
    out = [("nominal", {}, {})]
    out += [(f"beta x{s:g}", {"beta": s * 1.8e9}, {}) for s in (0.5, 0.75, 1.25, 1.5)]
    out += [(f"load {f:g} N", {"FL": f}, {}) for f in (0.0, 500.0, 1000.0)]
    out += [(f"noise {n * 1e6:g} um", {"encoder_noise": n}, {}) for n in (1e-6, 2e-6)]
    out += [(f"delay {d:g} Ts", {}, {"delay": d * ts, "model_delay": 0.0}) for d in (0.25, 0.5)]
    return out


def _run(job):
    fidelity, label, plant_kw, loop_kw, rate, gains, duration = job
    cfg = SimulationConfig(scenario="sine", rate_hz=rate, gains=gains, duration=duration,
                           plant=PlantConfig.preset(fidelity, **plant_kw), **loop_kw)
    r = simulate(dataclasses.replace(cfg, check=False))
    s = r.summary()
    return fidelity, label, s["rms_error_m"], s["diverged"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--gains", default="auto", help="preset, or presets separated by commas")
    ap.add_argument("--bound", type=float, default=40e-6, metavar="M",
                    help="RMS above which a variation is marked (default 40 um)")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    presets = [g.strip() for g in args.gains.split(",") if g.strip()]
    jobs = [(fid, label, pk, lk, args.rate, gains, args.duration) for gains in presets
            for fid in ("paper", "realistic") for label, pk, lk in variations(args.rate)]
    with Pool(args.jobs) as pool:
        results = pool.map(_run, jobs)
    per_preset = len(results) // len(presets)
    tables = {}
    for gains, chunk in zip(presets, (results[i:i + per_preset]
                                      for i in range(0, len(results), per_preset))):
        nominal = {fid: rms for fid, label, rms, _ in chunk if label == "nominal"}
        rows = []
        for fid, label, rms, diverged in chunk:
            ratio = None if rms is None or not nominal[fid] else rms / nominal[fid]
            rows.append({"plant": fid, "variation": label, "rms_error_m": rms,
                         "diverged": diverged, "ratio_to_nominal": ratio,
                         "within_bound": not diverged and rms is not None
                         and rms <= args.bound})
        tables[gains] = rows
    if args.json:
        json.dump(tables[presets[0]] if len(presets) == 1 else tables, sys.stdout, indent=2)
        print()
        return 0
    print(f"sine RMS after 1 s, {args.rate:g} Hz; ratio to nominal; "
          f"! above {args.bound * 1e6:g} um or diverged")
    print(f"  {'':9s} {'':14s}" + "".join(f" {g:>22s}" for g in presets))
    for i, row in enumerate(tables[presets[0]]):
        cells = []
        for gains in presets:
            r = tables[gains][i]
            rms = "diverged" if r["diverged"] else f"{r['rms_error_m'] * 1e6:.2f} um"
            ratio = "" if r["ratio_to_nominal"] is None else f"x{r['ratio_to_nominal']:.2f}"
            mark = " " if r["within_bound"] else "!"
            cells.append(f" {rms:>11s} {ratio:>8s} {mark}")
        print(f"  {row['plant']:9s} {row['variation']:14s}" + "".join(cells))
    for gains in presets:
        worst = max((r["ratio_to_nominal"] or float("inf")) for r in tables[gains])
        marked = sum(not r["within_bound"] for r in tables[gains])
        print(f"{gains}: worst ratio x{worst:.2f}, {marked} variation(s) marked")
    return 0


if __name__ == "__main__":
    sys.exit(main())
