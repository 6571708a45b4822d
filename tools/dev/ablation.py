#!/usr/bin/env python3
"""Ablation of a gain preset on the scorecard: every option of the ESO controller switched off
one at a time, and the scorecard's headline figures for each (docs/scorecard.md).

    python tools/dev/ablation.py --rate 1000 [--gains 1khz] [--quick] [--json]

An option is switched off by setting its field to the value that disables it (the law, the
observer and the stability check's points all read the same field). Rows: the preset itself,
then one per option it has on. The headline figures are worsts over every corner unless named
nominal; ``failed`` counts the default limits that fail.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from eha_hil.control import gains as presets
from eha_hil.scoring.card import scorecard
from eha_hil.scoring.corners import Rig
from eha_hil.scoring.limits import DEFAULT_LIMITS

# option -> the ESOGains changes that switch it off
OPTIONS = {
    "nonlinear damping": {"damping": "none"},
    "damping while limited": {"limited_damping_rest": False},
    "innovation deadband": {"innovation_deadband": 0.0, "innovation_deadband_moving": None,
                            "deadband_slope_moving": 0.0, "deadband_slope_rest": 0.0},
    "soft deadband moving": {"deadband_slope_moving": 0.0},
    "soft deadband at rest": {"deadband_slope_rest": 0.0},
    "in-position window": {"in_position": None},
    "moving gains": {"k_moving": None},
    "moving damping": {"kd2_moving": None},
    "flow feedforward": {"flow_feedforward": 0.0},
    "friction feedforward": {"friction": None},
    "cruise bandwidth": {"cruise": None},
    "disturbance rate": {"disturbance_rate": False},
    "command filter": {"command_filter_hz": 0.0},
}


def _on(eso, changes: dict) -> bool:
    return any(getattr(eso, k) != v for k, v in changes.items())


def headline(card: dict) -> dict:
    def rows(case, corner=None, **kw):
        return [r for r in card[case] if (corner is None or r["corner"] == corner)
                and all(r.get(k) == v for k, v in kw.items())]

    def worst(values, floor=False):
        values = list(values)
        if any(v is None for v in values):
            return None if not floor else min((v for v in values if v is not None),
                                              default=None)
        return (min if floor else max)(values) if values else None

    never = sum(1 for r in card["steps"] if r["settling_time_s"] is None)
    unrecovered = sum(1 for r in card["load_steps"] if r["recovery_s"] is None)
    nominal_1mm = rows("frf", "nominal", amplitude_m=1e-3)
    sine = rows("sine", "nominal")[0]
    margins = rows("margins", "nominal")[0]
    return {
        "frf_peak_nominal_db": max(r["peak_db"] for r in rows("frf", "nominal")),
        "frf_peak_worst_db": max(r["peak_db"] for r in card["frf"]),
        "bandwidth_1mm_hz": nominal_1mm[0]["bandwidth_hz"] if nominal_1mm else None,
        "step_overshoot_worst_pct": worst(r["overshoot_pct"] for r in card["steps"]),
        "step_settling_worst_s": max((r["settling_time_s"] for r in card["steps"]
                                      if r["settling_time_s"] is not None), default=None),
        "steps_never_settled": never,
        "step_sse_worst_m": worst(r["steady_state_error_m"] for r in card["steps"]),
        "load_peak_worst_m": worst(r["peak_m"] for r in card["load_steps"]),
        "load_recovery_worst_s": max((r["recovery_s"] for r in card["load_steps"]
                                      if r["recovery_s"] is not None), default=None),
        "loads_never_recovered": unrecovered,
        "hold_pp_worst_m": worst(r["position_pp_m"] for r in card["hold"]),
        "hold_hf_worst_rad_s": worst(r["command_hf_rms_rad_s"] for r in card["hold"]),
        "sine_rms_nominal_m": sine["rms_error_m"],
        "sine_max_nominal_m": sine["max_error_m"],
        "sine_hf_nominal_rad_s": sine["command_hf_rms_rad_s"],
        "sine_rms_worst_m": worst(r["rms_error_m"] for r in card["sine"]),
        "ms_nominal_db": margins["ms_db"],
        "mt_nominal_db": margins["mt_db"],
        "ms_worst_db": max(r["ms_db"] for r in card["margins"]),
        "mt_worst_db": max(r["mt_db"] for r in card["margins"]),
        "failed": len(card["verdict"]["failures"]),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--gains", default=None, help="preset (default: the rate's)")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--jobs", type=int, default=None)
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    base = presets.preset_for(args.gains or "auto", args.rate)
    variants = [(base.name, base)]
    for option, changes in OPTIONS.items():
        if not _on(base.eso, changes):
            continue
        name = f"{base.name} without {option}"
        preset = dataclasses.replace(base, name=name,
                                     eso=dataclasses.replace(base.eso, **changes))
        variants.append((option, preset))
    out = []
    for label, preset in variants:
        presets.PRESETS[preset.name] = preset     # the worker processes inherit it (fork)
        card = scorecard(Rig(rate_hz=args.rate, gains=preset.name), DEFAULT_LIMITS,
                         quick=args.quick, jobs=args.jobs).as_dict()
        out.append({"without": None if label == base.name else label, **headline(card)})
        if not args.json:
            h = out[-1]
            print(f"{'(preset)' if h['without'] is None else 'without ' + h['without']:32s} "
                  + " ".join(f"{k}={_fmt(v)}" for k, v in h.items() if k != "without"),
                  flush=True)
    if args.json:
        json.dump({"rate_hz": args.rate, "preset": base.name, "quick": args.quick,
                   "rows": out}, sys.stdout, indent=2)
        print()
    return 0


def _fmt(v) -> str:
    if v is None:
        return "none"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


if __name__ == "__main__":
    sys.exit(main())
