"""``eha-hil plot``: a figure of a run, from its cycle record or from a raw frame log.

A record (``--record`` of ``demo``/``run``: ``.csv``, ``.parquet``, or the ``.parquet.partial``
a killed run leaves) has everything: position and reference, error, command, encoder age, the
gateway state as coloured bands, faults as red lines. A raw frame log (any python-can format:
``.asc``, ``.blf``, ``.log``, ``.trc``, python-can's ``.csv``, ...) is decoded with the DBC
(``--dbc``, default the installed ``eha.dbc``); it has no reference (the reference is not on
the bus), so the figure shows position, command, age (command frame time minus encoder frame
time), and the states and faults of the gateway's status frames.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import can

from eha_hil.bus.view import frame_log_columns
from eha_hil.config import ConfigError
from eha_hil.records.sink import PARTIAL, check_output_path, load_record
from eha_hil.settings import RunSettings, load_settings

from .common import axis_number, existing_file, finite_float, observed_protocol

EPILOG = """\
examples:
  eha-hil plot r.csv                         # writes r.png
  eha-hil plot r.blf --from 2 --to 4 -o zoom.png
  eha-hil plot --controller-compare eso.parquet pid.parquet -o eso-vs-pid.png
"""
RECORD_SUFFIXES = (".parquet", ".parquet" + PARTIAL)
PLOTTED = ("t", "y", "ref", "ref_sample", "command", "age", "state", "fault")


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plot", help="figure of a record or a raw frame log",
                       description=__doc__, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("file", nargs="?", help="record or frame log")
    p.add_argument("--controller-compare", nargs=2, metavar=("A", "B"),
                   help="overlay two runs (records or logs) instead of FILE")
    p.add_argument("--dbc", type=existing_file, metavar="FILE",
                   help="schema for frame logs (default: installed)")
    p.add_argument("--axis", type=axis_number, default=0)
    p.add_argument("--config", type=existing_file, metavar="FILE.toml",
                   help="the gateway configuration whose drive profile a frame log speaks "
                        "(default: the eha profile)")
    p.add_argument("--from", dest="t_from", type=finite_float, default=None, metavar="S",
                   help="from S seconds after the first row")
    p.add_argument("--to", dest="t_to", type=finite_float, default=None, metavar="S")
    p.add_argument("-o", "--output", metavar="FILE.png",
                   help="the figure (default: the input's name with .png)")
    p.add_argument("--force", action="store_true", help="overwrite an existing figure")
    p.set_defaults(func=run)


def is_record(path: Path) -> bool:
    """Our records against python-can's frame logs; a .csv can be either (sniffed)."""
    name = path.name.lower()
    if name.endswith(RECORD_SUFFIXES):
        return True
    if name.endswith(".csv"):
        with open(path, encoding="utf-8", errors="replace") as f:
            first = f.readline()
        return not first.startswith("timestamp,arbitration_id")
    return False


def load_run(path: str | Path, dbc: str | None, axis: int = 0, config: str | None = None
             ) -> tuple[dict, str]:
    """Columns of a record or a frame log, and a line describing it."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError("plot", f"{path}: no such file")
    if is_record(path):
        cols, meta = load_record(path)
        cfg = meta.get("config", {})
        what = (f"{cfg.get('controller', '?')} / {cfg.get('scenario', '?')}, record"
                if cfg else "record")
        return cols, what
    settings = load_settings(config) if config else RunSettings()
    protocol = observed_protocol(settings, dbc, axis)
    try:
        frames = list(can.LogReader(str(path)))
    except Exception as err:        # noqa: BLE001 - each reader fails in its own way
        raise ConfigError("plot", f"{path} is not a CAN frame log python-can reads "
                                  f"({type(err).__name__}: {err})") from None
    if not frames:
        raise ConfigError("plot", f"{path}: no CAN frames in it (not a frame log?)")
    cols, view = frame_log_columns(frames, protocol)
    if not sum(view.receiver.accepted.values()):
        rej = ", ".join(f"{k} {v}" for k, v in view.verdicts.most_common(3))
        what = (f"the {settings.gateway.drive.profile} profile of {config}" if config
                else protocol.schema.path)
        raise ConfigError("--config" if config else "--dbc",
                          f"{what} does not match the frames of {path}: none of "
                          f"{len(frames)} frames decodes ({rej})")
    return cols, f"frame log, {len(frames)} frames"


def run(args: argparse.Namespace) -> int:
    if args.controller_compare and args.file:
        raise ConfigError("plot", "give FILE or --controller-compare A B, not both")
    inputs = list(args.controller_compare or ([args.file] if args.file else []))
    if not inputs:
        raise ConfigError("plot", "give a FILE (record or frame log) or --controller-compare")
    out = Path(args.output) if args.output else Path(inputs[0]).with_suffix(".png")
    if out.suffix.lower() not in (".png", ".svg", ".pdf"):
        raise ConfigError("-o", f"{out}: a figure is .png, .svg or .pdf")
    check_output_path("-o", out, None, args.force)
    runs = {}
    descr = []
    for path in inputs:
        cols, what = load_run(path, args.dbc, args.axis, args.config)
        missing = [c for c in PLOTTED if c not in cols]
        if missing:
            raise ConfigError("plot", f"{path}: no column {', '.join(missing)} (not a record of "
                                      f"this version?)")
        if len(cols["t"]) == 0:
            raise ConfigError("plot", f"{path}: no rows")
        runs[Path(path).name] = cols
        descr.append(f"{Path(path).name} ({what})")
    from eha_hil.records.plotting import plot_record

    plot_record(out, runs, " vs ".join(descr), args.t_from, args.t_to)
    print(f"wrote {out}")
    return 0
