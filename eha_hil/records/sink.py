"""Per-cycle records on disk: the :class:`~eha_hil.records.recorder.CycleRecorder` ring, streamed.

A :class:`RecordSink` is handed to a runner (``record=``); it takes the rows the gateway
appended since its last write (:meth:`CycleRecorder.since`) in batches, from the runner's own
loop in lock-step or from a writer thread in real time, so that no file write happens inside a
control cycle and the run never has to fit in RAM. Every field of ``CYCLE_FIELDS`` is written,
so fields added there flow through; ``state`` and ``fault`` are written by name.

The suffix picks the format:

- ``.csv``: the header (the field names of ``CYCLE_FIELDS``) as its first line, then one
  line per cycle, so that ``csv.DictReader``, pandas ``read_csv`` and a spreadsheet take the
  names as the header; the units are in the sidecar (``units``). A batch is written and
  flushed as a whole: a killed process loses at most the batch being written. Records written
  before the header came first start with a ``# ... units: ...`` line, which
  :func:`load_record` skips.
- ``.parquet`` (pyarrow, ``pip install 'eha-hil[record]'``): units as field metadata, the run's
  configuration in the file metadata. A Parquet file is readable only once its footer is
  written, so while it is being recorded the rows go to an Arrow IPC stream beside it,
  ``FILE.parquet.partial``, flushed per batch; closing the segment converts that to Parquet.
  After a kill the ``.partial`` is what remains: every complete batch in it is readable
  (:func:`load_record`, ``pyarrow.ipc.open_stream``, polars ``read_ipc_stream``).

Rotation (``max_mb``): when the segment being written reaches the size, it is closed and
renamed ``NAME.1.SUFFIX`` (older ones shift to ``.2``, ...), ``keep`` of them are kept, and
``NAME.SUFFIX`` starts anew: the newest cycles are always in the file named on the command line.
A sidecar ``FILE.json`` holds the units, the configuration, the stability verdict and, at the
end, the run summary and the row counts.
"""

from __future__ import annotations

import csv
import dataclasses
import itertools
import json
import math
import os
import threading
from collections.abc import Mapping
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from eha_hil.config import ConfigError
from eha_hil.records.recorder import UNITS, CycleRecorder
from eha_hil.safety.states import FaultCode, GatewayState

SUFFIXES = (".csv", ".parquet")
PARTIAL = ".partial"
# Integer fields written by name: the names the DBC's value tables use too.
ENUM_FIELDS = {"state": GatewayState, "fault": FaultCode}
PYARROW_HINT = "Parquet records need pyarrow: pip install 'eha-hil[record]'"


def _pyarrow():
    try:
        import pyarrow as pa
        import pyarrow.ipc  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        raise ConfigError("--record", PYARROW_HINT) from None
    return pa


def jsonable(x: Any) -> Any:
    """Configuration objects (dataclasses, enums, paths, numpy scalars) as plain JSON values."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, Enum):
        return x.name
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, str | int | float | bool) or x is None:
        return x
    if hasattr(x, "item") and callable(x.item):
        return jsonable(x.item())
    return str(x)


def check_output_path(option: str, path: str | Path, suffixes: tuple[str, ...] | None,
                      force: bool) -> Path:
    """Refuse, naming the file, an output in a missing directory, of an unknown suffix, or one
    that exists (unless ``force``)."""
    path = Path(path)
    if suffixes is not None and path.suffix.lower() not in suffixes:
        raise ConfigError(option, f"{path}: unknown suffix {path.suffix or '(none)'!r}; "
                                  f"use one of {', '.join(suffixes)}")
    if not path.parent.is_dir():
        raise ConfigError(option, f"{path}: directory {path.parent} does not exist")
    if path.exists() and not force:
        raise ConfigError(option, f"{path} exists; add --force to overwrite it")
    return path


def _columns(rows: np.ndarray) -> dict[str, np.ndarray]:
    cols = {}
    for name in rows.dtype.names:
        col = rows[name]
        enum = ENUM_FIELDS.get(name)
        if enum is not None:
            col = np.array([m.name for m in enum], dtype=object)[col.astype(np.intp)]
        cols[name] = col
    return cols


class _CsvSegment:
    def __init__(self, path: Path, fields: tuple[str, ...]):
        self.path = path
        self._file = open(path, "w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._file)
        # the header first, nothing before it: readers take the first line as the names
        self._csv.writerow(fields)
        self._file.flush()

    def write(self, cols: dict[str, np.ndarray]) -> None:
        self._csv.writerows(zip(*(c.tolist() for c in cols.values())))
        self._file.flush()

    def size(self) -> int:
        return self._file.tell()

    def close(self, meta: dict) -> None:
        self._file.close()


class _ParquetSegment:
    def __init__(self, path: Path, fields: tuple[str, ...], dtypes: dict[str, np.dtype]):
        pa = _pyarrow()
        self.pa = pa
        self.path = path
        self.journal = path.with_name(path.name + PARTIAL)
        self.schema = pa.schema([
            pa.field(f, pa.string() if f in ENUM_FIELDS else pa.from_numpy_dtype(dtypes[f]),
                     metadata={"unit": UNITS.get(f, "")}) for f in fields])
        self._file = open(self.journal, "wb")
        self._writer = pa.ipc.new_stream(self._file, self.schema)

    def write(self, cols: dict[str, np.ndarray]) -> None:
        self._writer.write_batch(self.pa.record_batch(list(cols.values()), schema=self.schema))
        self._file.flush()

    def size(self) -> int:
        return self._file.tell()

    def close(self, meta: dict) -> None:
        """The journal converted to Parquet in row groups of about 64k rows (bounded memory)."""
        import pyarrow.parquet as pq

        self._writer.close()
        self._file.close()
        schema = self.schema.with_metadata({"eha_hil": json.dumps(meta)})
        tmp = self.path.with_name(self.path.name + ".tmp")
        with self.pa.memory_map(str(self.journal)) as source, \
                pq.ParquetWriter(str(tmp), schema) as out:
            pending, n = [], 0
            for batch in self.pa.ipc.open_stream(source):
                pending.append(batch)
                n += batch.num_rows
                if n >= 65536:
                    out.write_table(self.pa.Table.from_batches(pending, schema))
                    pending, n = [], 0
            if pending:
                out.write_table(self.pa.Table.from_batches(pending, schema))
        os.replace(tmp, self.path)
        self.journal.unlink()


class RecordSink:
    """Streams a run's cycle records to ``path`` (see the module docstring).

    Checked when built (missing directory, unknown suffix, existing file without ``force``,
    pyarrow missing), so that a command refuses before anything starts. Then a runner calls
    :meth:`open` with the gateway's recorder and what the sidecar should say, :meth:`poll`
    (or :meth:`start_writer`) while it runs, and :meth:`close` on every exit path.
    """

    def __init__(self, path: str | Path, max_mb: float | None = None, keep: int = 5,
                 force: bool = False, batch_rows: int = 500):
        self.path = check_output_path("--record", path, SUFFIXES, force)
        self.format = self.path.suffix.lower()[1:]
        if self.format == "parquet":
            _pyarrow()
        if max_mb is not None and not (max_mb > 0 and math.isfinite(max_mb)):
            raise ConfigError("--record-max-mb", f"must be a size in MB > 0, got {max_mb}")
        if keep < 0:
            raise ConfigError("--record-keep", f"must be >= 0, got {keep}")
        if batch_rows <= 0:
            raise ConfigError("record batch_rows", f"must be > 0, got {batch_rows}")
        self.max_bytes = None if max_mb is None else int(max_mb * 1e6)
        self.keep = keep
        others = [self.sidecar, self.path.with_name(self.path.name + PARTIAL)]
        if self.max_bytes is not None:          # rotation would shift or drop these
            others += [self.rotated_path(k) for k in range(1, keep + 2)]
        for old in others:
            if old.exists() and not force:
                raise ConfigError("--record", f"{old} exists; add --force to overwrite it")
        self.batch_rows = batch_rows
        self._chunk_rows = batch_rows          # rows per write call (and flush)
        self.recorder: CycleRecorder | None = None
        self.meta: dict = {}
        self.rows_written = 0
        self.rows_lost = 0
        self.segments_rotated = 0
        self._next = 0
        self._segment = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    @property
    def sidecar(self) -> Path:
        return self.path.with_name(self.path.name + ".json")

    # -- life cycle ----------------------------------------------------------------------
    def open(self, recorder: CycleRecorder, meta: dict | None = None) -> None:
        """Start recording ``recorder``'s cycles from its next one; ``meta`` goes to the
        sidecar and the Parquet metadata (configuration, stability verdict)."""
        self.recorder = recorder
        self._next = recorder.count
        dtypes = recorder.rows()[:0].dtype
        self._fields = dtypes.names
        self._dtypes = {n: dtypes[n] for n in self._fields}
        self.meta = {"format": self.format, "units": {f: UNITS.get(f, "") for f in self._fields},
                     "enums": {f: {m.value: m.name for m in e} for f, e in ENUM_FIELDS.items()},
                     **jsonable(meta or {})}
        self._segment = self._new_segment()
        self._write_sidecar()

    def poll(self, final: bool = False) -> int:
        """Write the cycles appended since the last write, if a batch is due (or ``final``)."""
        if self.recorder is None or self._segment is None:
            return 0
        with self._lock:
            if not final and self.recorder.count - self._next < self.batch_rows:
                return 0
            rows, lost = self.recorder.since(self._next)
            self._next += lost + rows.size
            self.rows_lost += lost
            for k in range(0, rows.size, self._chunk_rows):
                self._segment.write(_columns(rows[k:k + self._chunk_rows]))
                if self.max_bytes is not None and self._segment.size() >= self.max_bytes:
                    self._rotate()
            self.rows_written += rows.size
            return rows.size

    def start_writer(self, interval_s: float = 0.05) -> None:
        """Write from a thread of its own every ``interval_s`` (real-time runs): the control
        thread only appends to the ring. Writes of 10 rows, each flushed: a write holds the
        interpreter lock for about 0.2 ms (CSV, 20 us a row) and the flush's system call lets
        the control thread take it, so a deadline waits for one such chunk at most, never for
        a whole batch."""
        self._chunk_rows = min(self.batch_rows, 10)

        def loop() -> None:
            try:
                while not self._stop.wait(interval_s):
                    self.poll(final=True)
            except BaseException as err:      # reported at close, never lost with the thread
                self.error = err

        self._thread = threading.Thread(target=loop, name="eha-record", daemon=True)
        self._thread.start()

    def close(self, summary: dict | None = None) -> None:
        """Write what is left, close the segment, finish the sidecar (with ``summary``, the
        run's, when given). Safe to call again: the runner closes on every exit path, then
        once more with the summary of a run that ended normally."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join()
            self._thread = None
        if self._segment is not None:
            try:
                self.poll(final=True)
            finally:
                segment, self._segment = self._segment, None
                segment.close(self.meta)
        if summary is not None:
            self.meta["summary"] = jsonable(summary)
        if self.recorder is not None:
            self._write_sidecar()
        error, self.error = self.error, None
        if error is not None:
            raise error

    def summary(self) -> dict:
        return {"path": str(self.path), "format": self.format, "rows": self.rows_written,
                "rows_lost": self.rows_lost, "segments_rotated": self.segments_rotated}

    # -- segments ------------------------------------------------------------------------
    def _new_segment(self):
        if self.format == "csv":
            return _CsvSegment(self.path, self._fields)
        return _ParquetSegment(self.path, self._fields, self._dtypes)

    def rotated_path(self, k: int) -> Path:
        return self.path.with_name(f"{self.path.stem}.{k}{self.path.suffix}")

    def _rotate(self) -> None:
        self._segment.close(self.meta)
        self.segments_rotated += 1
        if self.keep == 0:
            self.path.unlink()
        else:
            self.rotated_path(self.keep).unlink(missing_ok=True)
            for k in range(self.keep - 1, 0, -1):
                if self.rotated_path(k).exists():
                    os.replace(self.rotated_path(k), self.rotated_path(k + 1))
            os.replace(self.path, self.rotated_path(1))
        self._segment = self._new_segment()

    def _write_sidecar(self) -> None:
        self.meta.update(rows_written=self.rows_written, rows_lost=self.rows_lost,
                         segments_rotated=self.segments_rotated, complete=self._segment is None)
        tmp = self.sidecar.with_name(self.sidecar.name + ".tmp")
        tmp.write_text(json.dumps(self.meta, indent=1, allow_nan=False) + "\n")
        os.replace(tmp, self.sidecar)


# -- reading ---------------------------------------------------------------------------------
def load_record(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """A record's columns (``state``/``fault`` back to integers) and its metadata.

    Reads ``.csv``, ``.parquet`` and the ``.parquet.partial`` a killed recorder leaves (every
    complete batch). Raises :class:`ConfigError` naming the file if it is none of these.
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError("record", f"{path}: no such file")
    name = path.name.lower()
    try:
        if name.endswith(".csv"):
            cols, meta = _load_csv(path)
        elif name.endswith(".parquet") or name.endswith(".parquet" + PARTIAL):
            cols, meta = _load_arrow(path, partial=name.endswith(PARTIAL))
        else:
            raise ConfigError("record", f"{path}: not a record (.csv, .parquet)")
    except (ValueError, KeyError, OSError) as err:
        raise ConfigError("record", f"{path} is not a readable eha-hil record: {err}") from None
    sidecar = path.with_name(path.name + ".json")
    if sidecar.is_file():
        meta = {**meta, **json.loads(sidecar.read_text())}    # the sidecar is written last
    for f, enum in ENUM_FIELDS.items():         # Parquet's are names still
        if f in cols and cols[f].dtype == object:
            lookup = {m.name: int(m) for m in enum}
            cols[f] = np.array([lookup[v] for v in cols[f]], dtype=np.int8)
    return cols, meta


def _load_csv(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """Column by column as the lines come (a day's record does not fit as lists of strings)."""
    from array import array

    with open(path, newline="", encoding="utf-8") as f:
        first = f.readline()
        # a record of an older version: its units on a comment line before the header
        skipped = 1 if first.startswith("#") else 0
        lines = itertools.chain([] if skipped else [first], f)
        reader = csv.reader(lines)
        header = next(reader, None)
        if not header or "t" not in header:
            raise ValueError("no header with a 't' column")
        lookups = {i: {m.name: int(m) for m in ENUM_FIELDS[h]}
                   for i, h in enumerate(header) if h in ENUM_FIELDS}
        cols = [array("b") if i in lookups else array("d") for i in range(len(header))]
        for line_no, row in enumerate(reader, start=2 + skipped):
            if len(row) != len(header):
                raise ValueError(f"row {line_no} has {len(row)} fields, the header {len(header)}")
            for i, value in enumerate(row):
                cols[i].append(lookups[i][value] if i in lookups else float(value))
    return {h: np.frombuffer(c, dtype=np.int8 if i in lookups else np.float64).copy()
            for i, (h, c) in enumerate(zip(header, cols))}, {}


def _load_arrow(path: Path, partial: bool) -> tuple[dict[str, np.ndarray], dict]:
    pa = _pyarrow()
    if partial:
        batches = []
        with open(path, "rb") as f:
            try:
                reader = pa.ipc.open_stream(f)
                for batch in reader:
                    batches.append(batch)
            except (pa.ArrowInvalid, OSError):
                pass                # the batch being written when the process died
        if not batches:
            raise ValueError("no complete batch")
        table = pa.Table.from_batches(batches)
        meta = {}
    else:
        import pyarrow.parquet as pq

        table = pq.read_table(str(path))
        raw = (table.schema.metadata or {}).get(b"eha_hil")
        meta = json.loads(raw) if raw else {}
    cols = {}
    for name in table.column_names:
        col = table.column(name)
        cols[name] = (np.array(col.to_pylist(), dtype=object) if name in ENUM_FIELDS
                      else col.to_numpy())
    return cols, meta
