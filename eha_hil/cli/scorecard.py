"""``eha-hil scorecard``: a controller measured the way a rig will test it.

Every case (closed-loop frequency response at three amplitudes, steps of four sizes out and
back, load steps of +-1 kN at rest and during the sine, the hold, the sine, the loop's
sensitivity peaks) in every corner (nominal; bulk modulus x0.5 and x1.5; load 0 and 1000 N;
0.5 ms delay; 2 um encoder noise), on the offline loop, the controller as configured. The
figures are checked against limits (the defaults are what the shipped presets are designed
to; ``--limits FILE.toml`` overrides them, docs/control-design.md gives the format), so that
CI can gate a configuration change on the exit status.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

from eha_hil.config import ConfigError, load_toml
from eha_hil.control.factory import CONTROLLERS
from eha_hil.gateway.config import GatewayConfig
from eha_hil.records.junit import Check, write_junit
from eha_hil.scoring.card import Scorecard, scorecard
from eha_hil.scoring.cases import CASES
from eha_hil.scoring.corners import (
    CORNER_NAMES,
    CORNERS,
    NOMINAL_DELAY_S,
    Corner,
    Rig,
    corner,
)
from eha_hil.scoring.limits import load_limits, row_checks

from .common import (
    existing_file,
    format_metric,
    gain_preset,
    non_negative_float,
    offline_rate_hz,
    output_file,
    plant_config,
    positive_int,
    print_json,
)

EXIT_PASS, EXIT_FAIL, EXIT_BAD_INPUT = 0, 1, 2

EPILOG = """\
examples:
  eha-hil scorecard --quick                    the 1 kHz default, about a minute on 2 cores
  eha-hil scorecard --rate 2000 --json > card.json
  eha-hil scorecard --controller eso,pid --quick   the baseline beside it
  eha-hil scorecard --lockstep --quick          the same cases through the CAN path
  eha-hil scorecard --config gateway.toml --limits rig-limits.toml   gate a configuration
  eha-hil scorecard --quick --junit card.xml   the verdict as JUnit XML, a testcase per limit

exit status: 0 every limit holds, 1 a limit failed (listed), 2 bad input
"""


def controllers(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in CONTROLLERS]
    if not names or bad:
        raise argparse.ArgumentTypeError(
            f"{text!r}: a comma-separated list of {', '.join(CONTROLLERS)}")
    return tuple(dict.fromkeys(names))


def corner_list(text: str) -> tuple[Corner, ...]:
    names = tuple(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    bad = [n for n in names if n not in CORNER_NAMES]
    if not names or bad:
        raise argparse.ArgumentTypeError(
            f"{text!r}: a comma-separated list of {', '.join(CORNER_NAMES)}")
    return tuple(corner(n) for n in names)


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("scorecard", help="every case a rig tests, in every corner, "
                                         "against limits",
                       description=__doc__, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", type=controllers, default=None, metavar="LIST",
                   help="controllers to score side by side, e.g. eso,pid (default eso, or the "
                        "configuration's)")
    p.add_argument("--rate", type=offline_rate_hz, default=None, metavar="HZ",
                   help="loop rate (default 1000, or the configuration's)")
    p.add_argument("--gains", type=gain_preset, default=None, metavar="PRESET",
                   help="gain preset (default auto: the one designed for --rate, or the "
                        "configuration's)")
    p.add_argument("--plant", choices=("paper", "realistic"), default="realistic",
                   help="fidelity of the simulated EHA (default realistic)")
    p.add_argument("--plant-config", type=existing_file, metavar="FILE.toml",
                   help="TOML file with a [plant] table overriding the fidelity's defaults")
    p.add_argument("--config", type=existing_file, metavar="FILE.toml",
                   help="a gateway configuration (eha-hil run --config), scored as it would "
                        "run: its controller, rate, gains, limits, delay and plant")
    p.add_argument("--delay", type=non_negative_float, default=None, metavar="S",
                   help=f"nominal transport delay (default {NOMINAL_DELAY_S * 1e3:g} ms, or "
                        "the configuration's)")
    p.add_argument("--limits", type=existing_file, metavar="FILE.toml",
                   help="limits overriding the defaults, a table per case")
    p.add_argument("--jobs", type=positive_int, default=None, metavar="N",
                   help="processes (default: the cores)")
    p.add_argument("--quick", action="store_true",
                   help="fewer frequencies, shorter holds and sines; every corner")
    p.add_argument("--lockstep", action="store_true",
                   help="run every case through the gateway, the CAN frames and the simulated "
                        "drive in simulated time (about 4x the offline run's time)")
    p.add_argument("--corners", type=corner_list, default=CORNERS, metavar="LIST",
                   help="only these corners (default all; the verdict covers only those run)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--junit", type=output_file, metavar="FILE.xml",
                   help="JUnit XML for CI: a testcase per limit and row, failing ones naming "
                        "the value, the limit and the row")
    p.add_argument("--plot", type=output_file, metavar="FILE.png",
                   help="one page: frequency responses, steps, load steps")
    p.set_defaults(func=run)


def rig_from_args(args: argparse.Namespace, gateway: GatewayConfig | None = None
                  ) -> tuple[Rig, tuple[str, ...]]:
    """What is scored: ``--config``'s gateway (or ``gateway``, a configuration already read:
    the public API's dict), else the plant options; then the command line's changes."""
    if gateway is None and args.config:
        from eha_hil.settings import settings_from_mapping

        # paths in it (a drive profile's files) relative to the file, as `run` reads them
        gateway = settings_from_mapping(load_toml(args.config),
                                        Path(args.config).resolve().parent).gateway
    if gateway is not None:
        rig = Rig(controller=gateway.controller, rate_hz=gateway.timing.rate_hz,
                  gains=gateway.gains, plant=gateway.plant,
                  delay_s=gateway.timing.transport_delay_s, limits=gateway.command_limits(),
                  gateway=gateway)
        names = args.controller or (gateway.controller,)
    else:
        rig = Rig(plant=plant_config(args))
        names = args.controller or ("eso",)
    changes = {k: v for k, v in (("rate_hz", args.rate), ("gains", args.gains),
                                 ("delay_s", args.delay)) if v is not None}
    rig = dataclasses.replace(rig, lockstep=args.lockstep, **changes)
    rig.simulation(CORNERS[0])      # refused here, with its field, as SimulationConfig checks
    return rig, names


def run(args: argparse.Namespace) -> int:
    try:
        limits = load_limits(args.limits)
        rig, names = rig_from_args(args)
    except ConfigError as err:
        print(f"eha-hil scorecard: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    def progress(done: int, total: int) -> None:
        if sys.stderr.isatty():
            print(f"\r{done}/{total} cases", end="" if done < total else "\n",
                  file=sys.stderr, flush=True)

    card = scorecard(rig, limits, names, quick=args.quick, jobs=args.jobs, progress=progress,
                     corners=args.corners)
    out = card.as_dict()
    if args.junit:
        write_junit(args.junit, "eha-hil scorecard", junit_checks(card), out["wall_time_s"],
                    {k: out[k] for k in ("controllers", "rate_hz", "gains", "plant", "delay_s",
                                         "quick", "lockstep", "corners")})
    if args.plot:
        from eha_hil.records.plotting import plot_scorecard

        plot_scorecard(args.plot, out)
    if args.json:
        print_json(out)
    else:
        print_human(out)
    return EXIT_PASS if out["verdict"]["pass"] else EXIT_FAIL


def print_human(out: dict) -> None:
    w = sys.stdout.write
    w(f"scorecard: {', '.join(out['controllers'])} at {out['rate_hz']:g} Hz, gains "
      f"{out['gains']}, {out['plant']} plant, delay {out['delay_s'] * 1e3:g} ms"
      f"{', quick' if out['quick'] else ''}{', lock-step' if out['lockstep'] else ''}; "
      f"corners {', '.join(out['corners'])}\n")
    for controller, cases in out["worst"].items():
        w(f"worst of every corner, {controller}:\n")
        for case, metrics in cases.items():
            parts = []
            for metric, slot in metrics.items():
                row = {k: v for k, v in slot["row"].items() if k != "controller"}
                where = ", ".join(format_metric(k, v) if isinstance(v, float) else str(v)
                                  for k, v in row.items())
                parts.append(f"{metric} {format_metric(metric, slot['value'])} ({where})")
            w(f"  {case:11s} " + "; ".join(parts) + "\n")
    failures = out["verdict"]["failures"]
    if failures:
        w(f"FAIL: {len(failures)} limit(s)\n")
        for f in failures:
            w(f"  {limit_text(f)} ({_row_text(f['row'])})\n")
    else:
        w("PASS: every limit holds\n")
    w(f"wall time {out['wall_time_s']:.1f} s\n")


def _row_text(row: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in row.items())


def limit_text(f: dict) -> str:
    """``case.metric = value, needs <= limit`` of a failure of the verdict, for a person."""
    sign = ">=" if f["kind"] == "min" else "<="
    return (f"{f['case']}.{f['metric']} = {format_metric(f['metric'], f['value'])}, needs {sign} "
            f"{format_metric(f['metric'], f['limit'])}")


def junit_checks(card: Scorecard) -> list[Check]:
    """A testcase per limit held against a row: classname ``scorecard.CASE``, named by the
    metric and the row; a failing one's message gives the value and the limit (SI units, as in
    the JSON), the row, and why a row that diverged or faulted fails every limit of its case."""
    checks = []
    for case in CASES:
        for row in card.rows[case]:
            for c in row_checks(card.limits, case, row):
                where = _row_text(c["row"])
                failure = None
                if not c["ok"]:
                    sign = ">=" if c["kind"] == "min" else "<="
                    value = "none" if c["value"] is None else f"{c['value']:.6g}"
                    why = (f"; the run faulted ({row['fault']})" if row.get("fault") else
                           "; the run diverged" if row.get("diverged") else "")
                    failure = (f"{case}.{c['metric']} = {value}, needs {sign} "
                               f"{c['limit']:.6g} ({where}){why}")
                checks.append(Check(f"scorecard.{case}", f"{c['metric']} ({where})", failure))
    return checks
