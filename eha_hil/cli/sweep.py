"""``eha-hil sweep``: the closed-loop frequency response of a rig, reference to position,
measured against the model the stability check builds.

A stepped sine around ``--center-mm`` (mid-stroke by default), log-spaced frequencies from
``--from`` to ``--to``: at each the transient settles first, then the fundamental of position
and reference is taken by correlation over whole periods (gain, phase, coherence: the share of
the response's variance at the fundamental). The amplitude is ``--amplitude-mm`` up to the
frequency where the peak acceleration reaches ``--max-accel``, and falls as 1/f^2 above, so
that the chamber pressures swing by a bounded amount. From the same data the plant's response,
command to position (indirect closed-loop estimate), beside the nominal plant's.
"""

from __future__ import annotations

import argparse
import sys

from eha_hil.commissioning import session
from eha_hil.commissioning.excitation import sweep_plan
from eha_hil.commissioning.frequency import analyse_sweep
from eha_hil.control.factory import CONTROLLERS
from eha_hil.control.margins import loop_plants
from eha_hil.gateway.config import GatewayConfig
from eha_hil.schemas import schema_id
from sim_target.plant import PlantConfig

from . import commission
from .common import finite_float, positive_float, positive_int, print_json

EPILOG = """\
examples:
  eha-hil sweep --demo --lockstep --from 0.5 --to 40 --plot bode.png
  eha-hil sweep --demo --lockstep --rate 2000 --plant paper --json
  eha-hil sweep --config rig.toml --from 1 --to 20 --points 8 --amplitude-mm 0.5

JSON: {"schema": "eha-hil/sweep/1",
       "points": [{"f_hz", "gain_db", "phase_deg", "coherence", "amplitude_m"}],
       "model": [{"f_hz", "gain_db", "phase_deg"}], "bandwidth_hz", "peak_db",
       "model_bandwidth_hz", "model_peak_db",
       "plant": [{"f_hz", "gain_db", "phase_deg", "model_gain_db", "model_phase_deg"}],
       "controller", "gains", "rate_hz", "complete", "fault_events"}
bandwidth_hz: the -3 dB crossing, interpolated in log f (null if none in the range).

""" + commission.TARGETS_EPILOG


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sweep", help="closed-loop Bode plot of a rig, measured against the model",
                       description=__doc__, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--from", dest="f_from", type=positive_float, default=0.5, metavar="HZ")
    p.add_argument("--to", dest="f_to", type=positive_float, default=40.0, metavar="HZ")
    p.add_argument("--points", type=positive_int, default=12, metavar="N")
    p.add_argument("--amplitude-mm", type=positive_float, default=1.0, metavar="MM")
    p.add_argument("--center-mm", type=finite_float, default=0.0, metavar="MM")
    p.add_argument("--max-accel", type=positive_float, default=3.0, metavar="M_S2",
                   help="peak acceleration of the excitation (default 3 m/s^2)")
    p.add_argument("--controller", choices=CONTROLLERS, default=None,
                   help="default: the config file's (eso)")
    commission.add_target_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    s = commission.settings(args)
    target = commission.target(args, s)
    cfg = s.gateway if args.controller is None else commission.with_controller(s.gateway,
                                                                               args.controller)
    plan = sweep_plan(cfg, args.f_from, args.f_to, args.points, args.amplitude_mm * 1e-3,
                      centre=args.center_mm * 1e-3, max_accel=args.max_accel)
    record = commission.record_for(args, "sweep", 1)
    stop = commission.stop_event()
    progress = commission.progress(args, f"sweep {cfg.controller}", cfg, plan.reference.duration)
    ex = session.run(target, cfg, plan.reference, stop, progress, log_path=args.log,
                     record=record)
    progress.done("complete" if ex.complete else "INCOMPLETE")
    result = sweep_result(ex, plan, cfg, target.plant or cfg.plant)
    if args.plot:
        plot(args.plot, result)
    if args.csv:
        commission.write_csv(args.csv, ["f_hz", "gain_db", "phase_deg", "coherence",
                                        "model_gain_db", "model_phase_deg", "plant_gain_db",
                                        "plant_phase_deg"],
                             [[p["f_hz"], p["gain_db"], p["phase_deg"], p["coherence"],
                               m["gain_db"], m["phase_deg"], q["gain_db"], q["phase_deg"]]
                              for p, m, q in zip(result["points"], result["model"],
                                                 result["plant"])])
    if args.json:
        print_json(result)
    else:
        print_table(result)
    return 0


def sweep_result(ex: session.Excitation, plan, cfg: GatewayConfig, plant: PlantConfig) -> dict:
    """What ``sweep --json`` prints of the run ``ex`` of ``plan`` with ``cfg``; the model is
    ``plant`` (the simulated drive's own with --demo, else the configuration's)."""
    gw = ex.gateway
    # the plant as it moves about the centre: on the realistic plant chamber B held by the
    # charge circuit and the drive's speed lag (eq. 1 alone puts the hydraulic mode at 22 Hz
    # instead of 17, and the model 2-4 dB below the measurement there)
    linear = loop_plants(plant, plan.centre)[-1]
    result = analyse_sweep(ex.controlled_rows(), plan, gw.controller, linear,
                           cfg.timing.transport_delay_s)
    return {"schema": schema_id("sweep"), **result, "controller": cfg.controller,
            "gains": gw.preset.name, "rate_hz": cfg.timing.rate_hz, "complete": ex.complete,
            "fault_events": ex.fault_events()}


def print_table(r: dict) -> None:
    out = sys.stdout
    out.write(f"sweep: {r['controller']}, gains {r['gains']}, {r['rate_hz']:g} Hz, "
              f"{'complete' if r['complete'] else 'INCOMPLETE'}\n")
    out.write(f"{'f [Hz]':>8} {'gain':>8} {'phase':>8} {'coher.':>7} | {'model':>8} {'phase':>8}"
              f" | {'plant':>9} {'phase':>8}\n")
    for p, m, q in zip(r["points"], r["model"], r["plant"]):
        out.write(f"{p['f_hz']:8.3f} {p['gain_db']:6.2f}dB {p['phase_deg']:7.1f}d "
                  f"{p['coherence']:7.3f} | {m['gain_db']:6.2f}dB {m['phase_deg']:7.1f}d | "
                  f"{q['gain_db']:7.2f}dB {q['phase_deg']:7.1f}d\n")
    f = commission.fmt
    out.write(f"bandwidth (-3 dB) {f(r['bandwidth_hz'], '.2f')} Hz (model "
              f"{f(r['model_bandwidth_hz'], '.2f')} Hz), peak {f(r['peak_db'], '.2f')} dB "
              f"(model {f(r['model_peak_db'], '.2f')} dB)\n")
    for ev in r["fault_events"]:
        out.write(f"FAULT {ev['code']} at t = {ev['t']:.4f} s: {ev['detail']}\n")


def plot(path: str, r: dict) -> None:
    """Measured points against the model at the same frequencies, each evaluated at the
    operating point of its own measurement."""
    from eha_hil.records.plotting import plot_bode

    pts, model = r["points"], r["model"]
    plot_bode(path, [p["f_hz"] for p in pts], [p["gain_db"] for p in pts],
              [p["phase_deg"] for p in pts], [m["f_hz"] for m in model],
              [m["gain_db"] for m in model], [m["phase_deg"] for m in model],
              f"{r['controller']} closed loop, gains {r['gains']}, {r['rate_hz']:g} Hz",
              r["bandwidth_hz"])
