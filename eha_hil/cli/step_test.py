"""``eha-hil step-test``: position steps on a rig, the plant-spec metrics of each, controllers
side by side.

The steps (``--steps "T:TARGET_MM,..."``: from T seconds on, the reference is TARGET_MM) run from
rest at the start level; ``--controller eso,pid`` runs the controllers one after the other on the
same rig, each from rest, and overlays them in one figure (reference, position, error, command).
The metrics are those of ``simulate`` (one code path: eha_hil.records.metrics.step_metrics),
taken on the encoder samples at the instants they were taken.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from eha_hil.commissioning import session
from eha_hil.commissioning.excitation import DEFAULT_STEPS, parse_steps, step_reference
from eha_hil.commissioning.steps import analyse_steps
from eha_hil.config import ConfigError
from eha_hil.control.factory import CONTROLLERS
from eha_hil.schemas import schema_id

from . import commission
from .common import positive_float, print_json

EPILOG = """\
examples:
  eha-hil step-test --demo --lockstep --controller eso,pid --plot steps.png
  eha-hil step-test --demo --lockstep --steps "1:+5,2.5:-5,4:0" --jerk-limited --json
  eha-hil step-test --config rig.toml --steps "1:+2,3:0"

JSON: {"schema": "eha-hil/step-test/1",
       "runs": [{"controller", "gains", "complete", "fault_events",
                 "steps": [{"t_start", "target_m", "rise_time_s", "overshoot_pct",
                            "settling_time_s", "steady_state_error_m",
                            "peak_command_rad_s"}]}]}

""" + commission.TARGETS_EPILOG


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("step-test", help="position steps on a rig: metrics, controllers compared",
                       description=__doc__, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", default=DEFAULT_STEPS, metavar="T:MM,...",
                   help=f"step times [s] and targets [mm] (default {DEFAULT_STEPS!r})")
    p.add_argument("--jerk-limited", action="store_true",
                   help="each step as a time-optimal jerk-limited move")
    p.add_argument("--controller", default="eso", metavar="LIST",
                   help=f"comma-separated, run one after the other ({', '.join(CONTROLLERS)})")
    p.add_argument("--hold", type=positive_float, default=3.0, metavar="S",
                   help="time after the last step")
    commission.add_target_options(p)
    p.set_defaults(func=run)


def controllers(text: str) -> list[str]:
    names = [c.strip() for c in text.split(",") if c.strip()]
    bad = [c for c in names if c not in CONTROLLERS]
    if not names or bad:
        raise ConfigError("--controller", f"must list {', '.join(CONTROLLERS)}; got {text!r}")
    return names


def run(args: argparse.Namespace) -> int:
    s = commission.settings(args)
    target = commission.target(args, s)
    steps = parse_steps(args.steps)
    if not args.hold > 0:
        raise ConfigError("--hold", f"must be > 0, got {args.hold}")
    names = controllers(args.controller)
    plans = []
    for name in names:
        cfg = commission.with_controller(s.gateway, name)
        plans.append((cfg, step_reference(cfg, steps, jerk_limited=args.jerk_limited,
                                          hold_s=args.hold)))
    # every record path checked before anything moves
    records = [commission.record_for(args, name, len(names)) for name in names]
    stop = commission.stop_event()
    runs, traces = [], []
    for (cfg, reference), record in zip(plans, records):
        if stop.is_set():
            break
        progress = commission.progress(args, f"step-test {cfg.controller}", cfg,
                                       reference.duration)
        ex = session.run(target, cfg, reference, stop, progress,
                         log_path=commission.run_file(args.log, cfg.controller, len(names)),
                         record=record)
        runs.append(summary(ex, reference))
        progress.done("complete" if ex.complete else "INCOMPLETE")
        traces.append((cfg.controller, ex))
    result = step_test_result(runs)
    if args.plot:
        plot(args.plot, traces)
    if args.csv:
        commission.write_csv(args.csv, ["controller"] + STEP_KEYS,
                             [[r["controller"]] + [st[k] for k in STEP_KEYS]
                              for r in runs for st in r["steps"]])
    if args.json:
        print_json(result)
    else:
        print_table(result)
    return 0


STEP_KEYS = ["t_start", "target_m", "rise_time_s", "overshoot_pct", "settling_time_s",
             "steady_state_error_m", "peak_command_rad_s"]


def step_test_result(runs: list[dict]) -> dict:
    """What ``step-test --json`` prints: the :func:`summary` of each controller's run."""
    return {"schema": schema_id("step-test"), "runs": runs}


def summary(ex: session.Excitation, reference) -> dict:
    t, y, _ = ex.samples()
    all_rows = ex.result.rows
    ctl = np.isfinite(all_rows["t_scn"])
    steps = analyse_steps(t, y, all_rows["t_scn"][ctl], all_rows["command"][ctl],
                          reference.steps())
    return {"controller": ex.gateway.cfg.controller, "gains": ex.gateway.preset.name,
            "rate_hz": ex.gateway.cfg.timing.rate_hz, "complete": ex.complete,
            "fault_events": ex.fault_events(), "steps": steps}


def print_table(result: dict) -> None:
    out = sys.stdout
    out.write(f"{'controller':10} {'step at':>8} {'target':>9} {'rise':>8} {'overshoot':>9} "
              f"{'settling':>9} {'ss error':>9} {'peak cmd':>9}\n")
    for r in result["runs"]:
        for st in r["steps"]:
            f = commission.fmt
            out.write(f"{r['controller']:10} {st['t_start']:7.3f}s {st['target_m'] * 1e3:+7.2f}mm "
                      f"{f(st['rise_time_s'], '7.3f', 's')} {st['overshoot_pct']:8.1f}% "
                      f"{f(st['settling_time_s'], '8.3f', 's')} "
                      f"{st['steady_state_error_m'] * 1e6:7.1f}um "
                      f"{f(st['peak_command_rad_s'], '6.1f', 'r/s')}\n")
        state = "complete" if r["complete"] else "INCOMPLETE"
        out.write(f"{r['controller']:10} gains {r['gains']}, {state}\n")
        for ev in r["fault_events"]:
            out.write(f"{'':10} FAULT {ev['code']} at t = {ev['t']:.4f} s: {ev['detail']}\n")


def plot(path: str, traces: list[tuple[str, session.Excitation]]) -> None:
    from eha_hil.records.plotting import plot_step_test

    series = []
    for name, ex in traces:
        rows = ex.controlled_rows()
        t = rows["t_scn"] - rows["age"]
        series.append((name, t, rows["ref_sample"], rows["y"], rows["t_scn"], rows["command"]))
    plot_step_test(path, series, "step test over CAN: " + ", ".join(n for n, _ in traces))
