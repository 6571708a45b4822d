"""``eha-hil log``: a passive logger of the bus, on any python-can interface.

It sends nothing (it never calls send; where the interface can, the bus is also put in
listen-only mode). Every frame goes to ``-o FILE`` as it came, in any python-can format by the
suffix (``.asc``, ``.blf``, ``.log`` candump, ``.trc``, ``.csv``, ...), and with
``--decoded FILE.csv`` to one row per frame: time, identifier, message name, the receive
verdict (``accepted``, or the rejection reason: ``e2e_crc``, ``e2e_repeat``, ``wrong_dlc``,
...; the gateway's own checks), and every signal of the bus's database with its unit in the
column name (empty where the frame is of another message). The database is the drive
profile's (``--config``): eha.dbc, the drive's DBC files, or a CiA 402 node's messages from its
PDO mapping (``--export-dbc`` writes it as a DBC). A line on stderr each second gives the
frames per second of each message and the rejections by reason. Ends after ``--duration``, or
on SIGINT/SIGTERM; the frames that came before the end but still waited to be read are logged
too (for at most 2 s more), and the files are complete either way.
"""

from __future__ import annotations

import argparse
import csv
import sys
import threading
import time
from pathlib import Path

import can
import cantools

from eha_hil.bus.io import BusConfig, open_bus
from eha_hil.bus.view import META_COLUMNS, BusView, RateMeter
from eha_hil.config import ConfigError
from eha_hil.protocol.schema import MESSAGES
from eha_hil.records.sink import check_output_path
from eha_hil.runs.common import FrameLog
from eha_hil.schemas import schema_id
from eha_hil.settings import RunSettings, load_settings, with_overrides

from .common import (
    add_bus_options,
    axis_number,
    existing_file,
    install_stop_signals,
    observed_protocol,
    positive_float,
    print_json,
)

EPILOG = """\
examples:
  eha-hil log --interface socketcan --channel can0 -o run.blf
  eha-hil log --interface remote --channel ws://127.0.0.1:54701/ --duration 3 \\
      -o x.asc --decoded x.csv
  eha-hil log --filter EHA_GW_STATUS --filter EHA_DRIVE_STATUS --decoded status.csv
"""


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("log", help="passive bus logger: raw frames and decoded signals",
                       description=__doc__, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=existing_file, metavar="FILE.toml",
                   help="bus settings as for 'eha-hil run'")
    add_bus_options(p)
    p.add_argument("--axis", type=axis_number, default=None)
    p.add_argument("--dbc", type=existing_file, metavar="FILE",
                   help="the schema (default: the installed eha.dbc)")
    p.add_argument("-o", "--output", action="append", default=[], metavar="FILE",
                   help="raw frames; the suffix picks the format (repeatable: -o x.asc -o "
                        "x.log, the candump format being what 'cantools decode' reads)")
    p.add_argument("--decoded", metavar="FILE.csv", help="one row per frame, decoded")
    p.add_argument("--export-dbc", metavar="FILE.dbc",
                   help="write the database the frames are decoded with as a DBC (the drive "
                        "profile's messages: a CiA 402 node's from its PDO mapping), for "
                        "'cantools decode' and other tools")
    p.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGINT)")
    p.add_argument("--filter", action="append", default=[], metavar="MESSAGE",
                   help=f"only this message (repeatable), of the drive profile's database "
                        f"(the eha profile: {', '.join(MESSAGES)})")
    p.add_argument("--force", action="store_true", help="overwrite existing files")
    p.add_argument("--json", action="store_true", help="print the counts as JSON at the end")
    p.add_argument("--quiet", action="store_true", help="no per-second summary line")
    p.set_defaults(func=run)


class DecodedCsv:
    """One row per frame; flushed every second and closed on every exit path."""

    def __init__(self, path, view: BusView):
        self.view = view
        self.columns = view.signal_columns()
        self._file = open(path, "w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._file)
        self._csv.writerow(list(META_COLUMNS) + [c for c, _, _ in self.columns])
        self.rows = 0

    def write(self, f) -> None:
        signals = [_cell(self.view.choice_name(m, s, f.values[s]))
                   if m == f.message and s in f.values else "" for _, m, s in self.columns]
        self._csv.writerow([repr(f.t), f"0x{f.frame_id:03X}", f.dlc, f.message, f.verdict,
                            *signals])
        self.rows += 1

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def _cell(value) -> str:
    # 12 significant digits: the signals' resolution (0.1 um in 0.5 m) without float noise
    return f"{value:.12g}" if isinstance(value, float) else str(value)


def _summary_line(elapsed: float, rates: dict, view: BusView) -> str:
    short = {n: n.removeprefix("EHA_") for n in MESSAGES}
    r = "  ".join(f"{short.get(k, k)} {v:.0f}/s" for k, v in rates.items()) or "no frames"
    rej = ", ".join(f"{k} {v}" for k, v in sorted(view.verdicts.items())) or "none"
    return f"[{elapsed:6.1f} s] {r} | rejected: {rej}"


# The longest the logger goes on reading, after its end, the frames that came before it.
BACKLOG_S = 2.0


def _take_backlog(bus: can.BusABC, take) -> bool:
    """Frames that came before the end but were not read yet (a logger behind a burst, a loaded
    host) belong to the run: each is taken, up to the first stamped after the end or BACKLOG_S
    (a busy bus never runs dry). False if the bus failed meanwhile."""
    cutoff = time.time()            # the clock python-can stamps received frames with
    until = time.monotonic() + BACKLOG_S
    while (now := time.monotonic()) < until:
        try:
            msg = bus.recv(timeout=0.0)
        except (can.CanError, OSError) as err:
            print(f"eha-hil log: the bus failed: {err}", file=sys.stderr, flush=True)
            return False
        if msg is None or msg.timestamp > cutoff:
            break
        take(msg, now)
    return True


def dbc_text(messages: list) -> str:
    """``messages`` as one DBC, with the attribute definitions their attributes come from
    (eha.dbc's E2E attributes, a vendor's cycle times): a file cantools loads strictly."""
    from collections import OrderedDict

    from cantools.database.can.formats.dbc.dbc_specifics import DbcSpecifics

    definitions: OrderedDict = OrderedDict()
    for m in messages:
        for item in (m, *m.signals):
            for attr in (item.dbc.attributes.values() if item.dbc else ()):
                definitions.setdefault(attr.definition.name, attr.definition)
    db = cantools.database.Database(messages=messages,
                                    dbc_specifics=DbcSpecifics(
                                        attribute_definitions=definitions))
    return db.as_dbc_string()


def log_result(view: BusView, duration_s: float) -> dict:
    """What ``log --json`` prints: the frames ``view`` classified over ``duration_s``."""
    return {"schema": schema_id("log"), "duration_s": duration_s, "frames": dict(view.frames),
            "rejected": dict(view.verdicts), "accepted": dict(view.receiver.accepted)}


def run(args: argparse.Namespace) -> int:
    s = load_settings(args.config) if args.config else RunSettings(bus=BusConfig())
    s = with_overrides(s, interface=args.interface, channel=args.channel, bitrate=args.bitrate)
    axis = args.axis if args.axis is not None else s.axis
    protocol = observed_protocol(s, args.dbc, axis)
    messages = {m.name: m for m in protocol.decode_messages()}
    for name in args.filter:
        if name not in messages:
            raise ConfigError("--filter", f"unknown message {name!r}; the bus's database has "
                                          f"{', '.join(messages)}")
    wanted = sorted({(messages[n].frame_id, messages[n].is_extended_frame)
                     for n in args.filter})
    if args.export_dbc:
        check_output_path("--export-dbc", args.export_dbc, (".dbc",), args.force)
        Path(args.export_dbc).write_text(dbc_text(list(messages.values())), encoding="utf-8")
    for path in args.output:
        check_output_path("-o", path, None, args.force)
    if args.decoded:
        check_output_path("--decoded", args.decoded, (".csv",), args.force)
    if args.duration is not None and not args.duration > 0:
        raise ConfigError("--duration", f"must be > 0 s, got {args.duration}")
    stop = threading.Event()
    install_stop_signals(stop)
    view = BusView(protocol)
    meter = RateMeter()
    raws: list[FrameLog] = []
    decoded = None
    bus = None
    t0 = time.monotonic()
    failed = False
    try:
        for path in args.output:
            try:
                raws.append(FrameLog(path))
            except ConfigError as err:          # FrameLog speaks of --log; here it is -o
                raise ConfigError("-o", err.reason) from None
        decoded = DecodedCsv(args.decoded, view) if args.decoded else None
        bus = open_bus(s.bus, wanted)
        try:
            bus.state = can.BusState.PASSIVE
        except (NotImplementedError, can.CanError, AttributeError, ValueError):
            pass                    # most interfaces have no listen-only mode: we never send
        print(f"eha-hil log: listening on {s.bus.interface} {s.bus.channel}; this command "
              f"sends nothing", file=sys.stderr, flush=True)
        def take(msg: can.Message, now: float) -> None:
            if not wanted or (msg.arbitration_id, bool(msg.is_extended_id)) in wanted:
                frame = view.classify(msg)
                meter.add(frame.message, now)
                for raw in raws:
                    raw.write(msg)
                if decoded is not None:
                    decoded.write(frame)

        t0 = time.monotonic()
        next_line = t0 + 1.0
        end = None if args.duration is None else t0 + args.duration
        while not stop.is_set():
            now = time.monotonic()
            if end is not None and now >= end:
                break
            try:
                msg = bus.recv(timeout=min(0.05, max(0.0, (end or now + 1) - now)))
            except (can.CanError, OSError) as err:
                # the files are closed below, complete up to here
                print(f"eha-hil log: the bus failed: {err}", file=sys.stderr, flush=True)
                failed = True
                break
            if msg is not None:
                take(msg, now)
            if now >= next_line:
                next_line += 1.0
                if decoded is not None:
                    decoded.flush()
                if not args.quiet:
                    print(_summary_line(now - t0, meter.rates(now), view), file=sys.stderr,
                          flush=True)
        if not failed:
            failed = not _take_backlog(bus, take)
    finally:
        if bus is not None:
            bus.shutdown()
        for raw in raws:
            raw.close()
        if decoded is not None:
            decoded.close()
    counts = log_result(view, time.monotonic() - t0)
    if args.json:
        print_json(counts)
    else:
        total = sum(view.frames.values())
        print(f"logged {total} frames in {counts['duration_s']:.1f} s: "
              + ", ".join(f"{k} {v}" for k, v in sorted(view.frames.items())), flush=True)
    return 1 if failed else 0
