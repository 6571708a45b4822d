"""Per-cycle records on disk: one row per cycle, both formats, rotation, every exit path."""

import csv
import json
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pyarrow.parquet as pq
import pytest

from eha_hil.cli import main
from eha_hil.config import ConfigError
from eha_hil.gateway.config import GatewayConfig
from eha_hil.records.recorder import CycleRecorder
from eha_hil.records.sink import RecordSink, load_record
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.safety.states import FaultCode, GatewayState
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig


def lockstep(duration, record=None, **kw):
    return run_lockstep(GatewayConfig(), PlantConfig.preset("realistic"), DriveConfig(),
                        duration, record=record, **kw)


def test_demo_record_has_one_row_per_cycle_with_units_and_verdict(tmp_path, capsys):
    rec, log = tmp_path / "r.csv", tmp_path / "r.blf"
    assert main(["demo", "--lockstep", "--duration", "2", "--record", str(rec), "--log",
                 str(log), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    cols, meta = load_record(rec)
    assert len(cols["t"]) == summary["cycles"] == 2000
    assert {"t", "ref", "y", "command", "state", "fault", "age", "kd"} <= set(cols)
    assert np.allclose(np.diff(cols["t"]), 1e-3)
    assert GatewayState.RUNNING in set(cols["state"].tolist())
    # the header is the first line: csv.DictReader (and pandas, a spreadsheet) key the rows
    # by the field names; the units are the sidecar's
    with open(rec, newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2000 and list(rows[0]) == list(cols)
    assert rows[0]["state"] == "WAIT_FEEDBACK" and float(rows[1]["t"]) > float(rows[0]["t"])
    side = json.loads((tmp_path / "r.csv.json").read_text())
    assert side["units"]["command"] == "rad/s" and side["units"]["y"] == "m"
    assert set(side["units"]) == set(cols)
    assert side["stability"]["stable"] is True and side["stability"]["spectral_radius"] < 1
    assert side["config"]["controller"] == "eso" and side["units"]["ref"] == "m"
    assert side["summary"]["cycles"] == 2000 and side["complete"] is True
    assert side["rows_written"] == 2000 and side["rows_lost"] == 0


def test_parquet_round_trips_column_for_column_in_pyarrow(tmp_path):
    path = tmp_path / "r.parquet"
    result = lockstep(1.5, RecordSink(path))
    table = pq.read_table(path)
    rows = result.rows
    assert table.num_rows == rows.size == 1500
    for name in rows.dtype.names:
        col = table.column(name)
        if name in ("state", "fault"):
            enum = {"state": GatewayState, "fault": FaultCode}[name]
            assert col.to_pylist() == [enum(v).name for v in rows[name]], name
            continue
        assert np.array_equal(col.to_numpy(), rows[name], equal_nan=True), name
        assert col.type.to_pandas_dtype() == rows[name].dtype, name
    assert table.schema.field("command").metadata[b"unit"] == b"rad/s"
    meta = json.loads(table.schema.metadata[b"eha_hil"])
    assert meta["stability"]["stable"] is True and meta["config"]["timing"]["rate_hz"] == 1000
    assert not (tmp_path / "r.parquet.partial").exists()


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_rotation_keeps_n_readable_files_of_bounded_size_newest_in_the_named_one(tmp_path,
                                                                                 suffix):
    path = tmp_path / f"r{suffix}"
    sink = RecordSink(path, max_mb=0.05, keep=2, batch_rows=100)
    result = lockstep(1.5, sink)
    files = sorted(tmp_path.glob(f"r*{suffix}"))
    assert [f.name for f in files] == [f"r.1{suffix}", f"r.2{suffix}", f"r{suffix}"]
    assert sink.segments_rotated >= 3          # so one was dropped (keep = 2)
    parts = [load_record(tmp_path / f"r.{k}{suffix}")[0] for k in (2, 1)]
    parts.append(load_record(path)[0])
    t = np.concatenate([p["t"] for p in parts])
    assert np.allclose(np.diff(t), 1e-3)       # contiguous, oldest to newest, nothing lost
    assert t[-1] == result.rows["t"][-1]
    for f in files:       # Parquet is compressed below its journal's bound; CSV meets it
        assert f.stat().st_size < 0.05e6 + 100 * 400


def test_a_killed_recorder_leaves_every_complete_batch_readable(tmp_path):
    """A Parquet segment being written is an Arrow stream: cut anywhere, it reads to the last
    whole batch. (The process dies: the sink is never closed.)"""
    rec = CycleRecorder(5000)
    sink = RecordSink(tmp_path / "r.parquet", batch_rows=100)
    sink.open(rec, {})
    row = tuple([0.0] * 10 + [GatewayState.RUNNING, 0] + [0.0] * 5 + [0, 0])
    for k in range(1050):
        rec.append((k * 1e-3,) + row[1:])
        sink.poll()
    partial = tmp_path / "r.parquet.partial"
    assert partial.exists() and not (tmp_path / "r.parquet").exists()
    data = partial.read_bytes()
    cut = tmp_path / "cut.parquet.partial"
    cut.write_bytes(data[: len(data) - 50])     # torn in the middle of the last batch
    cols, _ = load_record(cut)
    assert len(cols["t"]) == 900 and cols["t"][-1] == pytest.approx(0.899)
    assert len(load_record(partial)[0]["t"]) == 1000


def test_an_exception_in_the_run_still_closes_the_record(tmp_path):
    def boom(k, gw, drive):
        if k == 1234:
            raise RuntimeError("test failure")

    sink = RecordSink(tmp_path / "r.parquet")
    with pytest.raises(RuntimeError):
        lockstep(3.0, sink, on_cycle=boom)
    cols, meta = load_record(tmp_path / "r.parquet")
    assert len(cols["t"]) == 1234 and meta["complete"] is True


def test_the_ring_reports_what_a_lagging_reader_lost():
    rec = CycleRecorder(100)
    row = tuple([0.0] * 10 + [0, 0] + [0.0] * 5 + [0, 0])
    for k in range(250):
        rec.append((float(k),) + row[1:])
    rows, lost = rec.since(120)
    assert lost == 30 and rows["t"][0] == 150.0 and rows["t"][-1] == 249.0
    rows, lost = rec.since(240)
    assert lost == 0 and rows["t"].tolist() == [float(k) for k in range(240, 250)]


@pytest.mark.parametrize("args, names", [
    (["--record", "{d}/missing/r.csv"], "missing/r.csv: directory"),
    (["--record", "{d}/r.mf4"], "r.mf4: unknown suffix '.mf4'"),
    (["--record", "{d}/old.csv"], "old.csv exists; add --force"),
    (["--log", "{d}/old.csv"], "old.csv exists; add --force"),
    (["--record", "{d}/r.csv", "--record-max-mb", "0"], "--record-max-mb"),
])
def test_bad_record_paths_are_refused_naming_the_file(tmp_path, capsys, args, names):
    (tmp_path / "old.csv").write_text("keep me\n")
    argv = ["demo", "--lockstep", "--duration", "0.1"] + [a.format(d=tmp_path) for a in args]
    assert main(argv) == 2
    assert names in capsys.readouterr().err
    assert (tmp_path / "old.csv").read_text() == "keep me\n"
    if "exists" in names:          # --force is what lets it through, and nothing else
        assert main(argv + ["--force"]) == 0


def test_sigterm_mid_run_leaves_a_complete_record(tmp_path):
    rec = tmp_path / "r.parquet"
    proc = subprocess.Popen([sys.executable, "-m", "eha_hil.cli", "demo", "--duration", "60",
                             "--record", str(rec), "--json"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    partial = tmp_path / "r.parquet.partial"
    t0 = time.monotonic()         # running and recording: a few batches in the journal
    while not partial.exists() or partial.stat().st_size < 1e5:
        if time.monotonic() - t0 > 60 or proc.poll() is not None:
            proc.kill()
            raise AssertionError(f"no journal of 100 kB in 60 s: {proc.communicate()[1]}")
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    summary = json.loads(out)
    cols, meta = load_record(rec)
    assert len(cols["t"]) == summary["cycles"] == summary["record"]["rows"] > 300
    assert not partial.exists()
    assert meta["summary"]["final_state"] == "STOPPED"


def test_a_record_of_an_older_version_with_its_units_line_still_reads(tmp_path):
    rec = tmp_path / "r.csv"
    lockstep(0.5, RecordSink(rec))
    old = tmp_path / "old.csv"
    old.write_text("# eha-hil cycle record; units: t=s y=m command=rad/s\n" + rec.read_text())
    new_cols, _ = load_record(rec)
    old_cols, _ = load_record(old)
    assert list(old_cols) == list(new_cols)
    for name, col in new_cols.items():
        assert np.array_equal(old_cols[name], col, equal_nan=True), name
    bad = tmp_path / "bad.csv"
    lines = rec.read_text().splitlines()
    bad.write_text("# units\n" + "\n".join(lines[:3] + [lines[3] + ",1"]) + "\n")
    with pytest.raises(ConfigError, match="row 5 has"):     # the file's own line number
        load_record(bad)


def test_copy_of_a_record_reads_without_its_sidecar(tmp_path):
    lockstep(0.5, RecordSink(tmp_path / "r.csv"))
    shutil.copy(tmp_path / "r.csv", tmp_path / "alone.csv")
    cols, meta = load_record(tmp_path / "alone.csv")
    assert len(cols["t"]) == 500 and "summary" not in meta
