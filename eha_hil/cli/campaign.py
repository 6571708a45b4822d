"""``eha-hil campaign``: plant and controller parameters sampled across scenarios.

A campaign file (TOML) names the nominal rig (a gateway configuration, or the defaults, and the
plant preset), the scenarios, the run duration, the parameters to vary with their
distributions (uniform, normal, lognormal, choice; grid for a cartesian product), the number of
Monte-Carlo samples and the seed, and optional limits per metric. Every sample x scenario is
one run, on a local process pool or a Dask cluster, the same rows either way; the rows go to
Parquet, the summary (percentiles, failures, the worst runs, each with the command that
reproduces it alone) to stdout. docs/campaign.md gives the format.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from eha_hil.config import ConfigError
from eha_hil.control.references import SCENARIOS

from .common import (
    existing_file,
    format_metric,
    non_negative_int,
    output_file,
    positive_int,
    print_json,
    validator,
)

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130
EXECUTORS = ("local", "dask")

EPILOG = """\
examples:
  eha-hil campaign examples/campaign/robustness.toml
  eha-hil campaign examples/campaign/robustness.toml --samples 20 --jobs 2
  eha-hil campaign examples/campaign/robustness.toml --executor dask --json > summary.json
  eha-hil campaign examples/campaign/robustness.toml --executor dask --scheduler tcp://host:8786
  eha-hil campaign examples/campaign/robustness.toml --only 17:sine --json   (one run alone)

results: --out FILE.parquet, default ./<campaign name>.parquet in the working directory
(none with --only unless --out is given); the finished rows are kept on Ctrl-C.

exit status: 0 no run failed, 1 a run faulted, diverged or broke a limit (listed), 2 bad
campaign file or option, 130 interrupted (the finished rows written)
"""


@validator("x", "1", "-1:sine", "1:nope", "1.5:sine")
def run_id(text: str) -> tuple[int, str]:
    """SAMPLE:SCENARIO, one run of the campaign."""
    sample, _, scenario = text.partition(":")
    if not (sample.isdigit() and scenario in SCENARIOS):
        raise argparse.ArgumentTypeError(f"{text!r}: must be SAMPLE:SCENARIO, a sample number "
                                         f">= 0 and one of {', '.join(SCENARIOS)}")
    return int(sample), scenario


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("campaign", help="plant and controller parameters sampled across "
                                        "scenarios: Parquet rows, percentiles, worst runs",
                       description=__doc__, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", type=existing_file, metavar="FILE.toml", help="the campaign file")
    p.add_argument("--samples", type=positive_int, default=None, metavar="N",
                   help="Monte-Carlo samples (default: the file's)")
    p.add_argument("--seed", type=non_negative_int, default=None,
                   help="the seed of every draw (default: the file's)")
    p.add_argument("--out", type=output_file, default=None, metavar="FILE.parquet",
                   help="the rows (default ./<campaign name>.parquet)")
    p.add_argument("--executor", choices=EXECUTORS, default="local",
                   help="local: a process pool (default); dask: a Dask cluster")
    p.add_argument("--jobs", type=positive_int, default=None, metavar="N",
                   help="processes or Dask workers (default: the cores)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="with --executor dask: a running scheduler (default: a local cluster "
                        "of --jobs workers on 127.0.0.1, closed at the end)")
    p.add_argument("--only", type=run_id, action="append", default=None,
                   metavar="SAMPLE:SCENARIO",
                   help="run only this one (repeatable): what a worst run's command does")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.add_argument("--no-progress", dest="progress", action="store_false",
                   help="no progress bar (there is none when stderr is not a terminal)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from eha_hil.campaign.executors import run_tasks
    from eha_hil.campaign.results import ResultsFile, campaign_prefix, summarise
    from eha_hil.campaign.runs import plan, resolve_base
    from eha_hil.campaign.spec import load_campaign

    if args.scheduler and args.executor != "dask":
        raise ConfigError("--scheduler", "is a Dask scheduler's address: give --executor dask")
    spec = load_campaign(args.file).with_overrides(args.samples, args.seed)
    base = resolve_base(spec)
    tasks = plan(spec, base, args.only)
    out = args.out
    if out is None and args.only is None:
        out = str(Path.cwd() / f"{Path(args.file).stem}.parquet")
    missing = _missing_extras(out is not None, args.executor == "dask")
    if missing:
        print(f"eha-hil campaign: needs {', '.join(missing)}: pip install 'eha-hil[campaign]'",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    executor = {"name": args.executor, "scheduler": args.scheduler,
                "jobs": None if args.scheduler else _jobs(args)}
    about = {"seed": spec.seed, "samples": spec.samples, "executor": executor}
    results = ResultsFile(out, spec, about) if out is not None else None
    bar = _progress_bar(args, len(tasks))
    rows: list[dict] = []
    interrupted = False
    t0 = time.perf_counter()
    finished = run_tasks(tasks, args.executor, executor["jobs"], args.scheduler)
    try:
        for row in finished:
            rows.append(row)
            if results is not None:
                results.add(row)
            if bar is not None:
                bar.update()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if bar is not None:
            bar.close()
        # the rows first (releasing a cluster takes seconds); no file when nothing ran
        if results is not None:
            if rows or interrupted or len(tasks) == 0:
                results.close()
            else:
                results.discard()
        finished.close()
    wall = time.perf_counter() - t0
    summary = summarise(spec, rows, prefix=campaign_prefix(args.file, args.seed, args.samples),
                        planned=len(tasks), interrupted=interrupted, executor=executor,
                        out=out, wall_time_s=wall, base=_base_dict(base),
                        include_rows=args.only is not None)
    if args.json:
        print_json(summary)
    else:
        print_human(summary)
    if interrupted:
        print(f"eha-hil campaign: interrupted: {len(rows)} of {len(tasks)} runs done"
              + (f", written to {out}" if out else ""), file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_FAILED if summary["failures"] else EXIT_OK


def _jobs(args: argparse.Namespace) -> int:
    from eha_hil.campaign.executors import default_jobs

    return args.jobs or default_jobs()


def _missing_extras(parquet: bool, dask: bool) -> list[str]:
    import importlib.util

    wanted = (["pyarrow"] if parquet else []) + (["distributed"] if dask else [])
    return [name for name in wanted if importlib.util.find_spec(name) is None]


def _progress_bar(args: argparse.Namespace, total: int):
    if not (args.progress and sys.stderr.isatty()):
        return None
    try:
        from tqdm import tqdm
    except ImportError:      # a convenience, never a reason not to run
        return None
    return tqdm(total=total, unit="run", file=sys.stderr, dynamic_ncols=True)


def _base_dict(base) -> dict:
    gw = base.gateway
    return {"config": base.config, "controller": base.controller, "gains": base.gains,
            "rate_hz": gw.timing.rate_hz, "plant": base.plant.fidelity,
            "delay_s": base.delay_s, "w_max_rad_s": base.limits.w_max}


# -- the human summary ---------------------------------------------------------------------------
def _fmt(metric: str, value) -> str:
    return format_metric(metric, value,
                         "inf" if metric == "settling_time_max_s" else "n/a")


def _values(parameters: dict) -> str:
    return ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                     for k, v in parameters.items()) or "no parameters"


def print_human(s: dict) -> None:
    w = sys.stdout.write
    b, r = s["base"], s["runs"]
    grid = f" x {s['grid_points']} grid points" if s["grid_points"] > 1 else ""
    w(f"campaign {s['campaign']}: {s['samples']} samples{grid} x {len(s['scenarios'])} "
      f"scenarios = {r['planned']} runs of {s['duration_s']:g} s, {s['mode']}, seed "
      f"{s['seed']}\n")
    w(f"  base: {b['controller']}, gains {b['gains']}, {b['rate_hz']:g} Hz, {b['plant']} plant, "
      f"delay {b['delay_s'] * 1e3:g} ms ({b['config'] or 'the defaults'})\n")
    ex = s["executor"]
    where = ex["scheduler"] or f"{ex['jobs']} {'workers' if ex['name'] == 'dask' else 'jobs'}"
    per_run = s["wall_time_s"] / r["done"] if r["done"] else math.nan
    w(f"  {r['done']} of {r['planned']} runs in {s['wall_time_s']:.1f} s ({ex['name']}, "
      f"{where}): {per_run:.3f} s per run, {s['run_wall_time_s']['mean'] or 0:.3f} s of a "
      f"worker\n")
    if s["out"]:
        w(f"  rows: {s['out']}\n")
    for scenario, sc in s["per_scenario"].items():
        f = sc["failures"]
        above = sum(f["limits"].values())
        plural = "" if sc["runs"] == 1 else "s"
        w(f"{scenario}: {sc['runs']} run{plural}, {f['runs']} failed (faults {f['faults']}, "
          f"diverged {f['diverged']}, above a limit {above}); refused by the stability check "
          f"{sc['refused_by_check']}\n")
        w(f"  {'metric':26s} {'p50':>12s} {'p90':>12s} {'p99':>12s} {'max':>12s}\n")
        for metric, st in sc["metrics"].items():
            cells = "".join(f" {_fmt(metric, st[k]):>12s}" for k in ("p50", "p90", "p99", "max"))
            limit = sc["limits"].get(metric)
            note = "" if limit is None else f"  limit {_fmt(metric, limit)}"
            w(f"  {metric:26s}{cells}{note}\n")
        headline = ["rms_error_m", "max_error_m", *sc["limits"]]
        by_sample: dict[int, list[str]] = {}
        for metric in dict.fromkeys(m for m in headline if m in sc["worst"]):
            by_sample.setdefault(sc["worst"][metric]["sample"], []).append(metric)
        for sample, metrics in by_sample.items():
            worst = sc["worst"][metrics[0]]
            figures = ", ".join(f"{m} {_fmt(m, sc['worst'][m]['value'])}" for m in metrics)
            w(f"  worst {figures}: sample {sample} ({_values(worst['parameters'])})\n"
              f"      {worst['reproduce']}\n")
    failures = s["failures"]
    for failure in failures[:10]:
        w(f"FAIL sample {failure['sample']} {failure['scenario']}: "
          f"{'; '.join(x['detail'] for x in failure['reasons'])}\n      {failure['reproduce']}\n")
    if len(failures) > 10:
        w(f"  ... and {len(failures) - 10} more failed runs (--json lists every one)\n")
