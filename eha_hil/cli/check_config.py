"""``eha-hil check-config FILE``: everything ``run`` would check before opening the bus.

The keys and values (every problem, one line each, with its dotted key), the DBC and its value
tables, the stability check for the configured rate and timing, and a ``required`` real-time
request. Exit status as for ``run``: 0 fine, 2 configuration refused, 3 refused by the stability
check. The systemd unit runs it as ``ExecStartPre=``.
"""

from __future__ import annotations

import argparse
import sys

from eha_hil.schemas import schema_id
from eha_hil.service.preflight import STABILITY, Preflight, check

from .common import existing_file, print_json

EXIT_OK, EXIT_BAD_CONFIG, EXIT_UNSTABLE = 0, 2, 3   # those of eha_hil.cli (no import cycle)


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check-config", help="check a configuration file as 'run' would",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", type=existing_file, metavar="FILE.toml",
                   help="settings as for 'eha-hil run --config'")
    p.add_argument("--json", action="store_true",
                   help='one JSON object: {"file", "ok", "exit", "problems": [{"key", "reason"}], '
                        '"margins": {"ms_db", "mt_db", ...} or null, "drive": {"profile", '
                        '"notes": [what the supervisor cannot watch with it]}}')
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    result = check(args.file)
    problems, margins = result.problems, result.margins
    code = exit_status(result)
    if args.json:
        print_json(check_config_result(args.file, result))
    else:
        for p in problems:
            print(f"{args.file}: {p.key}: {p.reason}", file=sys.stderr)
        if margins is not None:
            print(f"{args.file}: loop margins: Ms {margins.ms_db:+.2f} dB at "
                  f"{margins.ms_hz:.1f} Hz ({margins.ms_at}), Mt {margins.mt_db:+.2f} dB at "
                  f"{margins.mt_hz:.1f} Hz ({margins.mt_at})")
        for note in result.notes:
            print(f"{args.file}: drive profile {result.profile}: {note}")
        if result.bus_load is not None:
            print(f"{args.file}: {result.bus_load.summary()}")
        if not problems:
            print(f"{args.file}: ok")
    return code


def exit_status(result: Preflight) -> int:
    """The status ``run`` would exit with: 0 fine, 3 refused by the stability check alone, 2
    any other problem."""
    if not result.problems:
        return EXIT_OK
    if all(p.key == STABILITY for p in result.problems):
        return EXIT_UNSTABLE
    return EXIT_BAD_CONFIG


def check_config_result(path: str, result: Preflight) -> dict:
    """What ``check-config --json`` prints of the preflight ``result`` of the file ``path``."""
    margins = result.margins
    return {"schema": schema_id("check-config"), "file": path, "ok": not result.problems,
            "exit": exit_status(result), "problems": [p.as_dict() for p in result.problems],
            "margins": None if margins is None else margins.as_dict(),
            "drive": {"profile": result.profile, "notes": list(result.notes)},
            "bus_load": None if result.bus_load is None else result.bus_load.as_dict()}
