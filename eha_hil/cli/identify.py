"""``eha-hil identify``: measure the numbers the controller and the stability check need.

A closed-loop test through the gateway (the ESO controller with the nominal g0, and if its
fit is poor once more with half of it; every safety check on): two glides at ``--speed``
with a multisine on top, then glides at 25, 50 and 100 mm/s for the force map. It reports,
each with its standard deviation (one sigma) and the residual of its fit:

- g0, the input gain as the ESO sees it: jerk per rad/s of command, at high frequency;
- the hydraulic natural frequency and its damping;
- Coulomb and viscous friction (and load and spring), from the chamber pressures;
- the delay from a command leaving the gateway to the encoder responding.

``--out FILE.toml`` writes a fragment that ``run --config``, ``demo --config`` and
``simulate --plant-config`` accept: the nominal plant with these values and the gain preset
of the design rule, with the stability check's verdict.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
from pathlib import Path

import numpy as np

from eha_hil.commissioning import session
from eha_hil.commissioning.identification import (
    GLIDE_SPEED,
    LINE_ACCEL,
    identification_plan,
    identify,
    model_response,
)
from eha_hil.config import ConfigError
from eha_hil.schemas import schema_id

from . import commission
from .common import finite_float, output_file, positive_float, print_json

EPILOG = """\
examples:
  eha-hil identify --demo --lockstep --out rig.toml && eha-hil demo --lockstep --config rig.toml
  eha-hil identify --demo --lockstep --plant paper --plant-config beta06.toml --json
  eha-hil identify --config rig.toml --out identified.toml

JSON: {"complete", "fault_events", "g0", "hydraulic_hz", "damping", "transport_delay_s",
       "coulomb_n", "viscous_n_s_m", "load_n", "spring_n_m"  (each {"value", "std", "rel_std"}),
       "fit": {"dynamics_rms_db", "dynamics_rms_deg", "dynamics_lines", "friction_rms_n",
               "friction_points"},
       "configuration": {"gains", "stable", "spectral_radius", "plant": {...}},
       "plant_frf": [{"f_hz", "gain_db", "phase_deg", "spread"}]}

""" + commission.TARGETS_EPILOG


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("identify", help="identify g0, hydraulic mode, friction and delay",
                       description=__doc__, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=output_file, metavar="FILE.toml",
                   help="write the configuration fragment")
    p.add_argument("--speed", type=positive_float, default=GLIDE_SPEED, metavar="M_S",
                   help=f"speed of the glides carrying the multisine (default {GLIDE_SPEED:g} "
                        f"m/s)")
    p.add_argument("--line-accel", type=positive_float, default=LINE_ACCEL, metavar="M_S2",
                   help=f"acceleration amplitude of each multisine line (default "
                        f"{LINE_ACCEL:g} m/s^2)")
    p.add_argument("--center-mm", type=finite_float, default=0.0, metavar="MM")
    commission.add_target_options(p)
    p.set_defaults(func=run)


# The test loop's g0, as factors of the nominal, tried in turn while the fit is poor: the
# nominal, then half of it (an EHA whose chamber B is held by its charge circuit has about
# half the nominal gain, and the ESO loop misbehaves when its g0 is several times too high).
TEST_G0_FACTORS = (1.0, 0.5)
GOOD_FIT_DB = 2.0


def run(args: argparse.Namespace) -> int:
    s = commission.settings(args)
    target = commission.target(args, s)
    cfg = commission.with_controller(s.gateway, "eso")
    plan = identification_plan(cfg, centre=args.center_mm * 1e-3, speed=args.speed,
                               line_accel=args.line_accel)
    if args.out:
        _writable(args.out)
    # every record path checked before anything moves
    records = [commission.record_for(args, f"pass{i + 1}", len(TEST_G0_FACTORS))
               for i in range(len(TEST_G0_FACTORS))]
    stop = commission.stop_event()
    passes, best = [], None
    for factor, record in zip(TEST_G0_FACTORS, records):
        test_cfg = dataclasses.replace(cfg, plant=dataclasses.replace(
            cfg.plant, beta=cfg.plant.beta * factor))
        progress = commission.progress(args, f"identify (test g0 {test_cfg.plant.g0:.3g})",
                                       test_cfg, plan.reference.duration)
        ex = session.run(target, test_cfg, plan.reference, stop, progress,
                         log_path=args.log if factor == TEST_G0_FACTORS[0] else None,
                         record=record)
        progress.done("complete" if ex.complete else "INCOMPLETE")
        record = {"test_g0": test_cfg.plant.g0, "complete": ex.complete,
                  "fault_events": ex.fault_events()}
        ident = None
        if ex.complete:
            try:
                ident = _identify(ex, plan, cfg)
                record["fit_rms_db"] = ident.dynamics.rms_db
            except ValueError as err:
                record["error"] = str(err)
        else:
            record["error"] = "the test did not run to its end"
        passes.append(record)
        if ident is not None and (best is None or ident.dynamics.rms_db < best[0].dynamics.rms_db):
            best = (ident, record)
        if stop.is_set() or (best is not None and best[0].dynamics.rms_db <= GOOD_FIT_DB):
            break
    result = identify_result(passes, best, stop.is_set())
    if best is not None:
        ident = best[0]
        if args.out:
            # the fidelity the simulated drive ran: --plant-config's own, where it names one,
            # overrides --plant
            source = (f"{target.mode} run, {cfg.timing.rate_hz:g} Hz"
                      + (f", {target.plant.fidelity} plant" if target.plant is not None
                         else ""))
            with open(args.out, "w") as fh:
                fh.write(ident.fragment(source))
            result["out"] = args.out
        if args.plot:
            from eha_hil.records.plotting import plot_identification

            frf, d = ident.frf, ident.dynamics
            params = np.array([math.log(d.g0.value), math.log(d.wh.value),
                               math.log(d.zeta.value), d.delay_s.value])
            plot_identification(args.plot, frf.f_hz, frf.response,
                                model_response(params, frf.f_hz, cfg.timing.period),
                                "plant, command to position: measured and identified")
        if args.csv:
            commission.write_csv(args.csv, ["f_hz", "gain_db", "phase_deg", "spread"],
                                 [[p["f_hz"], p["gain_db"], p["phase_deg"], p["spread"]]
                                  for p in result["plant_frf"]])
    if args.json:
        print_json(result)
    else:
        print_table(result)
    return 0


def identify_result(passes: list[dict], best: tuple | None, stopped: bool) -> dict:
    """What ``identify --json`` prints (before ``out``, the fragment's path, where one was
    written): ``passes``, one record per test loop run; ``best``, (identification, its pass)
    of the best fit, None if none; ``stopped``: by a signal."""
    result = {"schema": schema_id("identify"), "complete": best is not None and not stopped,
              "fault_events": [ev for p in passes for ev in p["fault_events"]],
              "passes": passes}
    if best is None:
        result["error"] = passes[-1].get("error", "nothing identified")
    else:
        result["test_g0"] = best[1]["test_g0"]
        result.update(best[0].summary())
    return result


def _identify(ex: session.Excitation, plan, cfg):
    """The bus data of one run into :func:`identify` (the nominal ``cfg`` for the geometry)."""
    rows = ex.result.rows
    controlled = np.isfinite(rows["t_scn"])
    sampled = controlled & np.isfinite(rows["y"])
    return identify((rows["t_scn"][sampled] - rows["age"][sampled], rows["y"][sampled]),
                    (rows["t_scn"][controlled], rows["command"][controlled]),
                    ex.status, rows, plan, cfg)


def _writable(path: str) -> None:
    """Refuse before the test an --out that cannot be written (nothing is created)."""
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    if target.is_dir() or not folder.is_dir() or not os.access(folder, os.W_OK) or (
            target.exists() and not os.access(target, os.W_OK)):
        raise ConfigError("--out", f"{path}: cannot be written")


ROWS = (("g0", "g0 (as the ESO sees it)", 1.0, "1/s^3 per rad/s"),
        ("hydraulic_hz", "hydraulic natural frequency", 1.0, "Hz"),
        ("damping", "hydraulic damping", 1.0, ""),
        ("transport_delay_s", "delay command -> encoder", 1e3, "ms"),
        ("coulomb_n", "Coulomb friction", 1.0, "N"),
        ("viscous_n_s_m", "viscous friction", 1.0, "N s/m"),
        ("load_n", "load force", 1.0, "N"),
        ("spring_n_m", "load spring", 1.0, "N/m"))


def print_table(r: dict) -> None:
    out = sys.stdout
    out.write(f"identify: {'complete' if r['complete'] else 'INCOMPLETE'}\n")
    for p in r["passes"]:
        how = (f"fit {p['fit_rms_db']:.2f} dB rms" if "fit_rms_db" in p
               else p.get("error", ""))
        out.write(f"  test loop with g0 = {p['test_g0']:.4g}: {how}\n")
    for ev in r["fault_events"]:
        out.write(f"  FAULT {ev['code']} at t = {ev['t']:.4f} s: {ev['detail']}\n")
    if "error" in r:
        out.write(f"  {r['error']}\n")
        return
    for key, label, scale, unit in ROWS:
        e = r.get(key)
        if e is None:
            out.write(f"  {label:30} n/a\n")
            continue
        out.write(f"  {label:30} {e['value'] * scale:10.4g} {unit:16} +- {e['std'] * scale:.2g}\n")
    fit = r["fit"]
    out.write(f"  fit: dynamics {fit['dynamics_rms_db']:.2f} dB / "
              f"{fit['dynamics_rms_deg']:.1f} deg "
              f"rms over {fit['dynamics_lines']} lines; force map "
              f"{commission.fmt(fit['friction_rms_n'], '.2f', ' N')} rms over "
              f"{fit['friction_points']} pressure frames\n")
    c = r["configuration"]
    out.write(f"  configuration: gains {c['gains']}, stability check "
              f"{'stable' if c['stable'] else 'UNSTABLE'} (spectral radius "
              f"{c['spectral_radius']:.4f})" + (f", written to {r['out']}" if "out" in r else "")
              + "\n")
