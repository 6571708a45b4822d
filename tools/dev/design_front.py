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

With ``--search N``, the second front: N designs drawn at random over the whole linear
structure (wo, k1, k2, k3 each on its own, and ``g0_scale``, the input gain the law and the
observer assume over the configured g0), each with Ms and Mt nominal and worst, and its
linear load step: a 1 kN force step on the realistic plant's linear models, the time until the
position error stays within 10 um. The front of the recovery time against the worst Mt, and
the designs that meet every margin limit of the scorecard. With ``--optimise GENERATIONS``,
the fastest of those recoveries inside every margin limit, searched for directly (scipy's
differential evolution over the same ranges).

    python tools/dev/design_front.py --rate 1000 [--measured] [--json] [--plot front.png]
    python tools/dev/design_front.py --rate 1000 --search 3000 [--seed 0]
    python tools/dev/design_front.py --rate 1000 --optimise 80 [--seed 0]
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
from eha_hil.scoring.corners import CORNERS, NOMINAL_DELAY_S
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


def _force_column(plant, ts: float, mass: float) -> np.ndarray:
    """A unit force (opposing +x) over one period with a zero-order hold, on the plant's
    state; the force enters the speed equation, the second state of every loop plant."""
    from scipy.linalg import expm

    n = plant.a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = plant.a
    m[1, n] = -1.0 / mass
    return expm(m * ts)[:n, n]


def load_recovery(model, plant, ts: float, delay: float, mass: float, newtons: float = 1000.0,
                  duration: float = 1.0) -> tuple[float, float]:
    """(peak, recovery time) of the linear loop after a force step: inf when not back within
    RECOVERY_BAND_M by the end of ``duration``."""
    from eha_hil.control.stability import closed_loop_matrix
    from eha_hil.scoring.cases import RECOVERY_BAND_M

    m = closed_loop_matrix(plant, model, ts, delay)
    n_p = plant.a.shape[0]
    kick = np.zeros(m.shape[0])
    kick[:n_p] = _force_column(plant, ts, mass) * newtons
    x = np.zeros(m.shape[0])
    y = np.zeros(int(round(duration / ts)))
    for k in range(y.size):
        x = m @ x + kick
        y[k] = plant.c[0] @ x[:n_p]
    if not np.all(np.isfinite(y)):
        return math.inf, math.inf
    outside = np.nonzero(np.abs(y) > RECOVERY_BAND_M)[0]
    if outside.size and outside[-1] == y.size - 1:
        return float(np.abs(y).max()), math.inf
    return float(np.abs(y).max()), (float(outside[-1] + 1) * ts if outside.size else 0.0)




def margin_limit(metric: str, corner: str) -> float:
    """The scorecard's default limit of ``metric`` (ms or mt) in ``corner``."""
    from eha_hil.scoring.limits import DEFAULT_LIMITS

    table = DEFAULT_LIMITS["margins"]
    return table.get(corner, {}).get(f"{metric}_db", table[f"{metric}_db"])


def _linear_corners(rate: float) -> tuple[PlantConfig, np.ndarray, list]:
    """The realistic plant, the frequency grid on the unit circle, and per linear corner its
    name, loop plants, delay and their frequency responses."""
    from eha_hil.control.margins import plant_frequency_response

    base = PlantConfig.preset("realistic")
    ts = 1.0 / rate
    freqs = np.geomspace(0.05, 0.99 * rate / 2, 250)
    z = np.exp(2j * np.pi * freqs * ts)
    corners = []
    for c in CORNERS:
        if c.name in LINEAR_CORNERS:
            delay = NOMINAL_DELAY_S if c.delay_s is None else c.delay_s
            plants = loop_plants(dataclasses.replace(base, beta=base.beta * c.beta_scale))
            corners.append((c.name, plants, delay,
                            [plant_frequency_response(p, ts, delay, z) for p in plants]))
    return base, z, corners


def linear_design(rate: float, wo: float, k1: float, k2: float, k3: float, g0_scale: float,
                  setup: tuple) -> dict:
    """One design of the whole linear structure: its Ms and Mt in every linear corner, nominal
    and worst, its linear 1 kN load step (peak, recovery) and whether it is inside every
    margin limit."""
    from eha_hil.control.margins import controller_response

    base, z, corners = setup
    ts = 1.0 / rate
    eso = ESOGains(observer="discrete", wo=wo, k1=k1, k2=k2, k3=k3, kd1=0.0, kd2=0.0,
                   damping="none", g0_scale=g0_scale)
    ctl = ESOBacksteppingController(eso, base.g0, ts, CommandLimits(), NOMINAL_DELAY_S)
    model = ctl.linear_models(0.0)[0]
    k = controller_response(model, z)
    row = {"wo": wo, "k1": k1, "k2": k2, "k3": k3, "g0_scale": g0_scale}
    for name, plants, delay, responses in corners:
        s = [1.0 / (1.0 - k * p) for p in responses]
        row[f"ms_{name}"] = max(20 * math.log10(np.abs(x).max()) for x in s)
        row[f"mt_{name}"] = max(20 * math.log10(np.abs(1.0 - x).max()) for x in s)
    row["ms_worst"] = max(row[f"ms_{c[0]}"] for c in corners)
    row["mt_worst"] = max(row[f"mt_{c[0]}"] for c in corners)
    peak, recovery = max(load_recovery(model, p, ts, NOMINAL_DELAY_S, base.m)
                         for p in corners[0][1])
    row["load_peak_m"], row["load_recovery_s"] = peak, recovery
    row["margin_excess_db"] = sum(
        max(0.0, row[f"{m}_{c[0]}"] - margin_limit(m, c[0]))
        for c in corners for m in ("ms", "mt"))
    row["within_margins"] = row["margin_excess_db"] == 0.0
    return row


def _bounds(rate: float) -> list[tuple[float, float]]:
    """The search's ranges (log scale): wo up to 0.9/Ts, k1 k2 k3, g0_scale."""
    return [(math.log(200.0), math.log(0.9 * rate))] + [(math.log(5.0), math.log(800.0))] * 3 \
        + [(math.log(0.7), math.log(5.0))]


def search(rate: float, count: int, seed: int) -> list[dict]:
    """Random designs over the whole linear structure (see the module doc)."""
    setup = _linear_corners(rate)
    rng = np.random.default_rng(seed)
    return [linear_design(rate, *(float(np.exp(rng.uniform(lo, hi))) for lo, hi in _bounds(rate)),
                          setup=setup) for _ in range(count)]


def optimise(rate: float, generations: int, seed: int) -> dict:
    """The fastest linear load recovery inside every margin limit: differential evolution
    (scipy) over the search's ranges. A design outside a limit costs more than any inside
    (20 s, and 10 s per dB of excess: the search's slope towards the limits); one inside that
    never recovers 2 s plus its peak in mm (a slope there too)."""
    from scipy.optimize import differential_evolution

    setup = _linear_corners(rate)

    def cost(x: np.ndarray) -> float:
        row = linear_design(rate, *(float(v) for v in np.exp(x)), setup=setup)
        recovery = row["load_recovery_s"]
        if not math.isfinite(recovery):
            recovery = 2.0 + min(row["load_peak_m"] * 1e3, 10.0)
        excess = row["margin_excess_db"]
        return recovery if excess == 0.0 else 20.0 + 10.0 * excess

    result = differential_evolution(cost, _bounds(rate), seed=seed, maxiter=generations,
                                    popsize=15, tol=1e-6, polish=False)
    return linear_design(rate, *(float(v) for v in np.exp(result.x)), setup=setup)


def recovery_front(rows: list[dict]) -> list[dict]:
    """The designs no other beats on both: a faster linear load recovery, a lower worst Mt."""
    finite = [r for r in rows if math.isfinite(r["load_recovery_s"])]
    return sorted((r for r in finite if not any(
        o["load_recovery_s"] <= r["load_recovery_s"] and o["mt_worst"] <= r["mt_worst"]
        and (o["load_recovery_s"] < r["load_recovery_s"] or o["mt_worst"] < r["mt_worst"])
        for o in finite)), key=lambda r: r["load_recovery_s"])


def front(rows: list[dict]) -> list[dict]:
    """The designs no other beats on both: a wider nominal bandwidth and a lower worst peak."""
    def bw(r):
        return r["bandwidth_hz"] if r["bandwidth_hz"] is not None else FREQS[-1]

    return sorted((r for r in rows if not any(
        bw(o) >= bw(r) and o["worst_peak_db"] <= r["worst_peak_db"]
        and (bw(o) > bw(r) or o["worst_peak_db"] < r["worst_peak_db"]) for o in rows)),
        key=bw)


def measured(preset: str, rate: float) -> dict:
    from eha_hil.scoring.cases import frf
    from eha_hil.scoring.corners import Rig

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
    p.add_argument("--search", type=int, default=0, metavar="N",
                   help="the second front: N random designs of the whole linear structure")
    p.add_argument("--optimise", type=int, default=0, metavar="GENERATIONS",
                   help="the fastest linear load recovery inside every margin limit "
                        "(differential evolution over GENERATIONS generations)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.optimise:
        row = optimise(args.rate, args.optimise, args.seed)
        if args.json:
            json.dump({"rate_hz": args.rate, "optimum": row}, sys.stdout, indent=2,
                      default=str)
            print()
        else:
            print(f"fastest linear 1 kN recovery inside every margin limit at {args.rate:g} Hz:")
            print(_line(row))
        return 0
    if args.search:
        return print_search(search(args.rate, args.search, args.seed), args)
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


def _line(r: dict) -> str:
    rec = "never" if not math.isfinite(r["load_recovery_s"]) else f"{r['load_recovery_s']:.3f} s"
    return (f"  wo {r['wo']:6.0f}  k {r['k1']:5.1f} {r['k2']:5.1f} {r['k3']:5.1f}  "
            f"g0 x{r['g0_scale']:.2f}  recovery {rec:>8}  peak "
            f"{r['load_peak_m'] * 1e3:5.2f} mm  Ms/Mt nominal {r['ms_nominal']:+5.2f}/"
            f"{r['mt_nominal']:+5.2f}  worst {r['ms_worst']:+5.2f}/{r['mt_worst']:+5.2f} dB")


def print_search(rows: list[dict], args) -> int:
    best = recovery_front(rows)
    within = sorted((r for r in rows if r["within_margins"]),
                    key=lambda r: r["load_recovery_s"])
    if args.json:
        json.dump({"rate_hz": args.rate, "designs": rows, "front": best, "within_margins":
                   within}, sys.stdout, indent=2, default=str)
        print()
        return 0

    print(f"{len(rows)} random linear designs at {args.rate:g} Hz; front of the 1 kN load "
          f"step's recovery (linear, nominal) against the worst Mt:")
    for r in best:
        print(_line(r))
    print(f"{len(within)} within every margin limit (Ms/Mt nominal <= 6/1.5 dB, worst <= "
          f"8/3 dB), fastest first:")
    for r in within[:8]:
        print(_line(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
