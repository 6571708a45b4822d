"""``--record`` and its options, shared by every command that runs the gateway.

A command adds them with :func:`add_record_options` and hands :func:`record_sink`'s result to
its runner (``record=``); see :mod:`eha_hil.records.sink` for what is written and how.
"""

from __future__ import annotations

import argparse

from eha_hil.records.sink import RecordSink, check_output_path

from .common import positive_float, positive_int


def add_record_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("per-cycle record")
    g.add_argument("--record", metavar="FILE",
                   help="every cycle's record streamed to FILE: .csv, or .parquet "
                        "(pip install 'eha-hil[record]'); a sidecar FILE.json holds units, "
                        "configuration, stability verdict and summary")
    g.add_argument("--record-max-mb", type=positive_float, default=None, metavar="MB",
                   help="rotate when the file reaches MB: FILE becomes NAME.1.SUFFIX, ...")
    g.add_argument("--record-keep", type=positive_int, default=5, metavar="N",
                   help="rotated files kept (default 5)")
    g.add_argument("--force", action="store_true",
                   help="overwrite existing record and log files")


def record_sink(args: argparse.Namespace) -> RecordSink | None:
    """The sink for ``--record`` (refusing a bad path before anything starts), or None.
    Also refuses to overwrite an existing ``--log`` file without ``--force``."""
    log = getattr(args, "log", None)
    if log:
        check_output_path("--log", log, None, args.force)
    if not args.record:
        return None
    return RecordSink(args.record, max_mb=args.record_max_mb, keep=args.record_keep,
                      force=args.force)
