"""``eha-hil bench``: every figure present and consistent, on runs shortened twenty-fold.

Its speed figures are the benchmark's business, not the tests': nothing here is timed."""

import contextlib
import json

from eha_hil.bench.report import report, run_bench
from eha_hil.cli import main
from eha_hil.gateway.config import GatewayConfig
from eha_hil.schemas import validate
from eha_hil.timing.cpu_latency import MAX_US, NO_REQUEST, CpuLatencyGrant


def test_every_figure_is_measured_and_reported():
    seen = []
    r = run_bench(GatewayConfig(), quick=True, progress=seen.append, scale=0.05)
    validate("bench", r)                  # what --json prints (tests/test_schemas.py)
    assert len(seen) == 5
    c = r["cycle_us"]
    assert c["n"] == 250 and 0 < c["p50"] <= c["p99"]
    rt = r["cycle_us_realtime"]
    assert r["realtime_error"] is None and r["realtime_gateway_priority"]
    # a real-time run on a loaded host: a deadline it missed has no cycle, and a stall that
    # faults it ends the cycles counted
    missed = r["realtime_missed_cycles"]
    assert missed >= 0
    if r["realtime_faults"] == 0:
        assert 0 < rt["n"] and rt["n"] + missed <= 150
    if rt is not None:
        assert 0 < rt["p50"] <= rt["p99"] and "max" not in rt
        assert r["ratios"]["cycle_p50_realtime_over_lockstep"] == rt["p50"] / c["p50"]
    assert r["lockstep_faults"] == 0 and r["lockstep_x_realtime"] > 0
    assert r["simulate_x_realtime"] > 0 and "simulate_rms_error_m" in r
    parts = r["cycle_parts_us"]
    assert {"crc_table", "crc_cantools", "encode_command", "encode_command_cantools_strict",
            "decode_encoder", "decode_encoder_cantools", "virtual_bus_send_and_drain",
            "virtual_bus_send_and_drain_busio", "control_step_eso"} == set(parts)
    assert all(v > 0 for v in parts.values())
    lat = r["lateness_us"]
    for kind in ("naive", "ours"):
        assert lat[kind]["n"] == 150                 # every deadline, skipped ones included
        assert lat[kind]["p50"] <= lat[kind]["p99"] <= lat[kind]["max"]
    assert lat["ours_rt"] is None or lat["ours_rt"]["n"] == 150
    assert lat["settings"]["ours_rt"]                # what was granted, or why not
    assert lat["ours_spin"]["n"] == 150 and 0 < lat["ours_spin"]["cpu_share_pct"] < 100
    for name in ("host", "host_held"):
        host = lat[name]
        assert host["policy"] and 0.1 < host["seconds"] < 1.0
        assert host["floor_us"]["n"] == round(host["seconds"] * 1000)
        assert 0 <= host["host_share_of_gap_time_pct"] <= 100
    for name, req in lat["cpu_latency"].items():    # what was held, granted, in force
        assert req["held"] == (name in ("ours", "ours_rt", "host_held")) and req["slices"] == 1
        assert req["granted_slices"] == (1 if req["held"] and req["refused"] is None else 0)
        assert req["in_force_us"] and (req["granted_slices"] == 0 or req["in_force_us"] == [0])
    assert "cpu_latency_in_force_us_at_start" in r["machine"]
    q = r["ratios"]
    for p in (90, 95, 99):
        for kind in ("ours", "ours_spin"):
            assert (q[f"lateness_p{p}_{kind}_over_naive"]
                    == lat[kind][f"p{p}"] / lat["naive"][f"p{p}"])
    for p in (50, 90, 95, 99):        # what the CPU latency request buys, side by side
        assert (q[f"lateness_p{p}_ours_over_ours_released"]
                == lat["ours"][f"p{p}"] / lat["ours_released"][f"p{p}"])
    assert lat["ours_released"]["n"] == 150
    m = r["machine"]
    assert m["cores"] >= 1 and m["python"].startswith("3.")
    assert m["interpreter_reference_us"] > 0
    assert m["interpreter"]["executable"] and "libpython" in m["interpreter"]
    json.dumps(r)                                     # --json prints it as it is
    assert set(r["about"]) <= set(r)                  # every key it explains is there
    text = report(r)
    for words in ("gateway cycle", "in real time (the demo", "naive", "ours_rt", "lock-step",
                  "simulate", "load average",
                  "CPU latency request", "host_held", "interpreter reference", "interpreter: "):
        assert words in text


def test_a_bad_config_is_refused_with_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[timing]\nspin_s = -1\n")
    assert main(["bench", "--quick", "--config", str(bad)]) == 2
    assert "spin_s" in capsys.readouterr().err


def test_lateness_loops_take_turns_and_cover_every_deadline(monkeypatch):
    """The three loops run in turn, slice by slice with the order rotating, so that a burst of
    the host's load falls on each alike; together the slices are every deadline of each."""
    import numpy as np

    from eha_hil.bench import lateness as bench

    calls = []
    holding = []                  # the CPU latency request's value while a slice holds it

    @contextlib.contextmanager
    def held(us):
        assert not holding        # one slice at a time, released before the next
        if us != NO_REQUEST:
            holding.append(us)
        try:
            yield CpuLatencyGrant(None if us == NO_REQUEST else us, us != NO_REQUEST,
                                  us if us != NO_REQUEST else MAX_US)
        finally:
            holding.clear()

    monkeypatch.setattr(bench, "held", held)
    monkeypatch.setattr(bench, "in_force_us", lambda: holding[0] if holding else MAX_US)

    def fake(kind):
        def loop(period, n, t0, *spin):
            calls.append((kind, n, tuple(holding)))
            return np.full(n, 2e-3 if kind == "ours" else 1e-4)
        return loop

    monkeypatch.setattr(bench, "_naive_loop", fake("naive"))
    monkeypatch.setattr(bench, "_ours_loop", fake("ours"))

    def realtime(fn):
        calls.append(("rt", 0, ()))
        return fn(), "granted"

    monkeypatch.setattr(bench, "_realtime", realtime)

    def probe(seconds):
        calls.append(("host", round(seconds * 1000), tuple(holding)))
        # one 2.5 ms gap the thread was charged for (the host's), one of 0.5 ms it was not
        return np.array([[0.0, 2.5e-3, 2.5e-3], [0.1, 0.1005, 0.0]])

    monkeypatch.setattr(bench, "_host_probe", probe)
    monkeypatch.setattr(bench, "_pinned_probe", probe)
    lat = bench.lateness(GatewayConfig(), 1.0)
    assert lat["settings"]["slices_each"] == 4
    turns = " ".join(k for k, *_ in calls).replace("rt ours", "ours_rt").split()
    # ours_spin is _ours_loop too, spinning; host_held is the host probe too
    assert turns == ["naive", "ours", "ours_rt", "ours", "ours", "host", "host",
                     "ours", "ours_rt", "ours", "ours", "host", "host", "naive",
                     "ours_rt", "ours", "ours", "host", "host", "naive", "ours",
                     "ours", "ours", "host", "host", "naive", "ours", "ours_rt"]
    assert [n for k, n, _ in calls if k != "rt"] == [250] * 28
    # the request of run (0 us) held in the slices of ours, ours_rt and host_held only
    names = ["naive", "ours", "ours_rt", "ours_spin", "ours_released", "host", "host_held"]
    slices = [names[(i + j) % 7] for i in range(4) for j in range(7)]
    loops = [c for c in calls if c[0] != "rt"]
    assert [h for _, _, h in loops] == [(0,) if name in ("ours", "ours_rt", "host_held") else ()
                                        for name in slices]
    for name in names:
        req = lat["cpu_latency"][name]
        holds = name in ("ours", "ours_rt", "host_held")
        assert req == {"held": holds, "requested_us": 0 if holds else None,
                       "granted_slices": 4 if holds else 0, "slices": 4,
                       "in_force_us": [0 if holds else MAX_US], "refused": None}
    for name in ("naive", "ours", "ours_rt", "ours_spin", "ours_released"):
        assert lat[name]["n"] == 1000
    assert lat["host_held"] == lat["host"]        # the same probe data, told apart by name
    host = lat["host"]
    assert host["policy"].startswith("normal priority")
    assert host["gaps_over_period_per_s"] == 4 / host["seconds"]
    assert host["host_gaps_over_period_per_s"] == 4 / host["seconds"]
    assert host["host_share_of_gap_time_pct"] == 100 * 2.5 / 3.0
    # the deadlines inside the 2.5 ms gaps (at 0.5, 1.5 ms): 2 late by 2 and 1 ms, of 1000
    assert host["floor_us"]["beyond_period_pct"] == 100 * 4 / 1000
    assert host["floor_us"]["max"] == 2000.0
    assert lat["ours"]["beyond_period_pct"] == 100.0 and lat["naive"]["beyond_period_pct"] == 0.0


def test_ab_compare_alternates_the_trees_and_reports_the_paired_ratio(tmp_path):
    """tools/dev/ab_compare.py: each run in its own tree (working directory and PYTHONPATH), the
    first number of the output or a JSON field, the median of the paired ratios."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    for name, factor in (("a", 2.0), ("b", 3.0)):
        tree = tmp_path / name
        (tree / "eha_hil").mkdir(parents=True)
        (tree / "figure.py").write_text(f"import json\n"
                                        f"print(json.dumps({{'x': {{'y': {factor}}}}}))\n")
    out = subprocess.run([sys.executable, str(root / "tools" / "dev" / "ab_compare.py"),
                          str(tmp_path / "a"), str(tmp_path / "b"), "--runs", "3",
                          "--key", "x.y", "--", sys.executable, "figure.py"],
                         capture_output=True, text=True, check=True).stdout
    assert "median A 2, B 3, median of B/A 1.500 (3 alternating pairs)" in out
    first = subprocess.run([sys.executable, str(root / "tools" / "dev" / "ab_compare.py"),
                            str(tmp_path / "a"), str(tmp_path / "b"), "--runs", "1", "--",
                            sys.executable, "-c", "print('took 4.5e-3 s')"],
                           capture_output=True, text=True, check=True).stdout
    assert "median A 0.0045, B 0.0045, median of B/A 1.000" in first
    bad = subprocess.run([sys.executable, str(root / "tools" / "dev" / "ab_compare.py"),
                          str(tmp_path), str(tmp_path / "b"), "--", "true"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "is not a source tree" in bad.stderr


def test_ab_compare_runs_under_two_interpreters(tmp_path):
    """--python-a/--python-b: the command's leading ``python`` is each side's interpreter, a
    relative path taken from where the tool runs (not from each tree); a bad one is refused
    before any run."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    for tree in ("ta", "tb"):
        (tmp_path / tree / "eha_hil").mkdir(parents=True)
    for name, factor in (("pa", 5.0), ("pb", 4.0)):
        # a stand-in interpreter: prints its own figure, whatever it is asked to run
        wrapper = tmp_path / name
        wrapper.write_text(f"#!/bin/sh\necho {factor}\n")
        wrapper.chmod(0o755)
    tool = [sys.executable, str(root / "tools" / "dev" / "ab_compare.py"), "ta", "tb"]
    out = subprocess.run([*tool, "--runs", "2", "--python-a", "./pa", "--python-b", "./pb",
                          "--", "python3.11", "-c", "print(1)"], cwd=tmp_path,
                         capture_output=True, text=True, check=True).stdout
    assert "median A 5, B 4, median of B/A 0.800 (2 alternating pairs)" in out
    assert f"({tmp_path / 'pa'})" in out and f"({tmp_path / 'pb'})" in out
    for extra, words in ((["--python-b", "./missing", "--", "python", "-V"],
                          "'./missing' is not an executable interpreter"),
                         (["--python-a", "./pa", "--", "eha-hil", "bench"],
                          "need a command that starts with python")):
        bad = subprocess.run([*tool, *extra], cwd=tmp_path, capture_output=True, text=True)
        assert bad.returncode == 2 and words in bad.stderr


def test_libpython_is_read_from_the_mappings():
    """bench's machine.interpreter: libpython as the process has it mapped (a static executable
    says 'static'; a shared one names its library), the executable that runs; unreadable
    mappings give None, and the report says so."""
    import os
    import sys

    from eha_hil.bench.machine import SPEED_OPTIONS, _mapped_libpython, interpreter_build
    from eha_hil.bench.report import _interpreter_line

    lib = "/usr/lib/libpython3.11.so.1.0"
    numpy_so = "/opt/libpython-venv/lib/python3.11/site-packages/numpy/core/_multiarray.so"
    line = "7f1c2a000000-7f1c2a100000 r-xp 00000000 08:01 1234        {}\n"
    assert _mapped_libpython([line.format("/usr/bin/python3.11"),
                              "7ffd1000-7ffd2000 rw-p 00000000 00:00 0 \n",
                              line.format(numpy_so)]) == "static"
    assert _mapped_libpython([line.format(numpy_so), line.format(lib)]) == lib
    assert _mapped_libpython([line.format(lib + " (deleted)")]) == lib
    assert _mapped_libpython([line.format("/opt/my libs/libpython3.11.so")]) == \
        "/opt/my libs/libpython3.11.so"
    b = interpreter_build()
    assert b["executable"] == os.path.realpath(sys.executable)
    assert set(b["speed_options_recorded"]) <= set(SPEED_OPTIONS)
    assert ("libpython linked in" if b["libpython"] == "static" else "libpython shared") \
        in _interpreter_line(b)
    def line(libpython, options):
        return _interpreter_line({"executable": "/x/python3", "libpython": libpython,
                                  "speed_options_recorded": options})

    assert "without PGO and LTO" in line(lib, [])
    assert "without PGO" not in line(lib, ["--enable-optimizations"])
    assert "without PGO" not in line("static", []) and "without PGO" not in line(None, [])
    unread = interpreter_build(maps="/nonexistent/maps")
    assert unread["libpython"] is None and "libpython not known" in _interpreter_line(unread)


def test_a_demo_that_cannot_run_leaves_the_other_figures(monkeypatch):
    """The real-time cycle is null with the reason where the demo fails; ratio and report
    carry on without it."""
    import eha_hil.runs.realtime_demo
    from eha_hil.bench.cycle import realtime_cycle
    from eha_hil.bench.report import _realtime_line

    def fails(*args, **kwargs):
        raise RuntimeError("the simulated drive failed: boom")

    monkeypatch.setattr(eha_hil.runs.realtime_demo, "run_realtime_demo", fails)
    r = realtime_cycle(GatewayConfig(), 0.1)
    assert r == {"cycle_us_realtime": None, "realtime_faults": None,
                 "realtime_missed_cycles": None, "realtime_gateway_priority": None,
                 "realtime_error": "the simulated drive failed: boom"}
    assert _realtime_line(r, None) == "it did not run: the simulated drive failed: boom)"
