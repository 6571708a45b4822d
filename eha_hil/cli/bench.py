"""``eha-hil bench``: the speed and timing figures to quote, all measured in one run.

The gateway cycle on the virtual bus and its pieces next to cantools, the lateness of a 1 kHz
loop (naive sleep, the project's scheduler, the same with SCHED_FIFO where granted, and with
a short spin) beside the stalls the host itself makes (a thread that never sleeps), lock-step
and offline simulation speed, and the machine they were measured on. On a shared machine the
absolute figures move with the load; the ratios measured side by side do not.
"""

from __future__ import annotations

import argparse
import sys

from eha_hil.gateway.config import GatewayConfig
from eha_hil.settings import load_settings

from .common import print_json

EPILOG = """\
examples:
  eha-hil bench --quick               # about a minute
  eha-hil bench --json > bench.json   # the full run, about two minutes
  eha-hil bench --config tools/gateway.toml   # 'ours' with the timing settings of that file

keys of --json: schema (eha-hil/bench/1); cycle_us {p50, p99, n}; cycle_parts_us;
lateness_us {naive, ours, ours_rt, ours_spin: {p50, p90, p95, p99, max, n, beyond_period_pct}
or null; host: {gaps per second, host_share_of_gap_time_pct, floor_us {...}}; settings};
lockstep_x_realtime; simulate_x_realtime; machine {cores, cores_usable, load_average_at_start,
python, ...}; ratios; wall_time_s
"""


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="speed and timing figures, side by side in one run",
                       description=__doc__, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="shorter runs (3 s loops instead of 10 s): under 2 minutes")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.add_argument("--config", metavar="FILE.toml",
                   help="gateway settings as for 'eha-hil run' (rate, timing.spin_s, ...)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from eha_hil.bench.report import report, run_bench

    gw = load_settings(args.config).gateway if args.config else GatewayConfig()

    def progress(what: str) -> None:
        sys.stderr.write(f"bench: {what} ...\n")
        sys.stderr.flush()

    result = run_bench(gw, args.quick, progress)
    if args.json:
        print_json(result)
    else:
        sys.stdout.write(report(result))
    return 0
