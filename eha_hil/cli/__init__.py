"""The ``eha-hil`` command line: one module per subcommand, no protocol or control logic here."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from eha_hil.config import ConfigError
from eha_hil.control.factory import UnstableLoopError
from eha_hil.records.eventlog import logging_to_stderr

from . import (
    bench,
    campaign,
    check_config,
    demo,
    identify,
    log,
    monitor,
    paper,
    plot,
    reset,
    run,
    scorecard,
    sim,
    simulate,
    step_test,
    sweep,
)

# Exit codes shared by every subcommand.
EXIT_OK = 0                # (an error of ours escaping as a traceback exits 1)
EXIT_BAD_CONFIG = 2      # also argparse's code for a bad command line
EXIT_UNSTABLE = 3        # refused by the stability check

SUBCOMMANDS = (demo, run, sim, reset, simulate, paper, step_test, sweep, identify, scorecard,
               campaign, log, plot, monitor, check_config, bench)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="eha-hil",
        description="Hardware-in-the-loop EHA position control over CAN: ESO + backstepping.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in SUBCOMMANDS:
        module.add_subparser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as done:    # --help (0), or a bad command line: the message is out (2)
        return done.code if isinstance(done.code, int) else EXIT_BAD_CONFIG
    try:
        # events of the run on stderr as they happen (queue and writer thread, drained on exit)
        with logging_to_stderr(getattr(args, "log_level", "warning")):
            return int(args.func(args) or EXIT_OK)
    except ConfigError as err:
        print(f"eha-hil: configuration refused: {err}", file=sys.stderr)
        return EXIT_BAD_CONFIG
    except UnstableLoopError as err:
        print(f"eha-hil: {err}", file=sys.stderr)
        return EXIT_UNSTABLE
    except BrokenPipeError:
        # stdout closed by a pager or `head`: not an error of ours, and nothing left to say
        sys.stderr.close()
        return EXIT_OK
