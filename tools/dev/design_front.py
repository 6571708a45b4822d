#!/usr/bin/env python3
"""The front of the linear ESO + backstepping design: nominal bandwidth against the worst
corner's resonance, across the design's main weights (docs/control-design.md, "Scorecard").

Each design is the paper's structure made linear: the discrete ESO at bandwidth ``wo``, the
backstepping gains k1 = k2 = k3 = k, no nonlinear damping, with and without the flow
feedforward of the default presets (geometry: it changes the reference path, not the feedback
loop). For each,
on the realistic plant's linear models (eq. 1 with the drive's lag, and with chamber B held,
eha_hil.control.margins.loop_plants) in the scorecard's corners that change the linear loop
(nominal, bulk modulus x0.5 and x1.5, 0.5 ms delay):

- the reference-to-position response (eha_hil.commissioning.frequency.closed_loop_response):
  its nominal -3 dB bandwidth and its worst peak over the corners;
- Ms and Mt of the feedback loop, nominal and worst.

The shipped presets are evaluated the same way (their moving mode, where a sweep's reference
puts them) and, with ``--measured``, beside their measured scorecard points (the ``frf`` case
of ``eha-hil scorecard --quick``: bandwidth at 1 mm nominal, the worst peak of every corner
and amplitude).

    python tools/dev/design_front.py --rate 1000 [--measured] [--json] [--plot front.png]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys

import numpy as np

from eha_hil.commissioning.frequency import bandwidth, closed_loop_response, reference_model
from eha_hil.control.backstepping import ESOBacksteppingController, ESOGains
from eha_hil.control.gains import MOVING_FLOW_FEEDFORWARD, preset_for
from eha_hil.control.limits import CommandLimits
from eha_hil.control.margins import loop_margins, loop_plants
from eha_hil.scorecard.corners import CORNERS, NOMINAL_DELAY_S
from sim_target.plant import PlantConfig

LINEAR_CORNERS = ("nominal", "beta_x0.5", "beta_x1.5", "delay_0.5ms")
WO = (250.0, 350.0, 450.0, 600.0, 800.0, 1100.0, 1500.0)
K = (10.0, 15.0, 20.0, 30.0, 45.0, 60.0, 80.0, 100.0, 130.0)
FLOW_FEEDFORWARD = (0.0, MOVING_FLOW_FEEDFORWARD)
FREQS = np.geomspace(0.5, 100.0, 120)


def evaluate(eso: ESOGains, rate: float) -> dict:
    base = PlantConfig.preset("realistic")
    g0 = base.g0
    out = {"peaks_db": {}, "ms_db": {}, "mt_db": {}}
    for c in CORNERS:
        if c.name not in LINEAR_CORNERS:
            continue
        plant = dataclasses.replace(base, beta=base.beta * c.beta_scale)
        delay = NOMINAL_DELAY_S if c.delay_s is None else c.delay_s
        ctl = ESOBacksteppingController(eso, g0, 1.0 / rate, CommandLimits(), NOMINAL_DELAY_S)
        plants = loop_plants(plant)
        model = reference_model(ctl, 0.0)
        # the reference path on the held-chamber model: the realistic plant as it moves
        h = closed_loop_response(plants[-1], model, ctl.ts, delay, 0.0, FREQS)
        gains = [20 * math.log10(abs(x)) for x in h]
        out["peaks_db"][c.name] = max(gains)
        if c.name == "nominal":
            out["bandwidth_hz"] = bandwidth(list(FREQS), gains)
        m = loop_margins(ctl, plants, delay)
        out["ms_db"][c.name], out["mt_db"][c.name] = m.ms_db, m.mt_db
    out["worst_peak_db"] = max(out["peaks_db"].values())
    out["worst_ms_db"] = max(out["ms_db"].values())
    out["worst_mt_db"] = max(out["mt_db"].values())
    return out


def front(rows: list[dict]) -> list[dict]:
    """The designs no other beats on both: a wider nominal bandwidth and a lower worst peak."""
    def bw(r):
        return r["bandwidth_hz"] if r["bandwidth_hz"] is not None else FREQS[-1]

    return sorted((r for r in rows if not any(
        bw(o) >= bw(r) and o["worst_peak_db"] <= r["worst_peak_db"]
        and (bw(o) > bw(r) or o["worst_peak_db"] < r["worst_peak_db"]) for o in rows)),
        key=bw)


def measured(preset: str, rate: float) -> dict:
    from eha_hil.scorecard.cases import frf
    from eha_hil.scorecard.corners import Rig

    rig = Rig(rate_hz=rate, gains=preset)
    rows = [r for c in CORNERS for r in frf(rig, c, quick=True)]
    nominal_1mm = next(r for r in rows if r["corner"] == "nominal" and r["amplitude_m"] == 1e-3)
    return {"bandwidth_hz": nominal_1mm["bandwidth_hz"],
            "worst_peak_db": max(r["peak_db"] for r in rows)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--measured", action="store_true",
                   help="also the presets' measured frf points (about 10 s)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plot", metavar="FILE.png")
    args = p.parse_args(argv)
    rows = []
    for wo in WO:
        if wo / args.rate > 0.9:      # beyond it the discrete observer's poles near z = 0.4
            continue
        for k in K:
            for ff in FLOW_FEEDFORWARD:
                eso = ESOGains(observer="discrete", wo=wo, k1=k, k2=k, k3=k, kd1=0.0, kd2=0.0,
                               damping="none", flow_feedforward=ff)
                rows.append({"wo": wo, "k": k, "flow_feedforward": ff > 0,
                             **evaluate(eso, args.rate)})
    presets = {}
    for name in (f"{args.rate / 1000:g}khz",):
        presets[name] = {"linear": evaluate(preset_for(name, args.rate).eso, args.rate)}
        if args.measured:
            presets[name]["measured"] = measured(name, args.rate)
    best = front(rows)
    if args.json:
        json.dump({"rate_hz": args.rate, "designs": rows, "front": best, "presets": presets},
                  sys.stdout, indent=2)
        print()
    else:
        print(f"front at {args.rate:g} Hz: nominal bandwidth against the worst corner's peak")
        print("   wo     k  flow ff   bw_nom   worst_peak  Ms_nom  Mt_nom  worst_Ms  worst_Mt")
        for r in best:
            bw = "above" if r["bandwidth_hz"] is None else f"{r['bandwidth_hz']:5.1f}"
            print(f"{r['wo']:5.0f} {r['k']:5.0f}  {'on ' if r['flow_feedforward'] else 'off'}"
                  f"     {bw:>6} Hz {r['worst_peak_db']:+6.2f} dB "
                  f"{r['ms_db']['nominal']:+6.2f}  {r['mt_db']['nominal']:+6.2f}  "
                  f"{r['worst_ms_db']:+7.2f}  {r['worst_mt_db']:+7.2f}")
        for name, p_ in presets.items():
            lin = p_["linear"]
            bw = "above" if lin["bandwidth_hz"] is None else f"{lin['bandwidth_hz']:.1f} Hz"
            text = (f"preset {name} (linear, moving mode): bandwidth {bw}, worst peak "
                    f"{lin['worst_peak_db']:+.2f} dB, Ms {lin['ms_db']['nominal']:+.2f} / "
                    f"worst {lin['worst_ms_db']:+.2f} dB")
            if "measured" in p_:
                m = p_["measured"]
                mbw = "above" if m["bandwidth_hz"] is None else f"{m['bandwidth_hz']:.1f} Hz"
                text += f"; measured: bandwidth {mbw}, worst peak {m['worst_peak_db']:+.2f} dB"
            print(text)
    if args.plot:
        from eha_hil.records.plotting import plot_design_front

        plot_design_front(args.plot, rows, best, presets, args.rate)
    return 0


if __name__ == "__main__":
    sys.exit(main())
