#!/usr/bin/env python3
"""Benchmark of the CAN loop (issue 3), all measured side by side in this one run.

1. One gateway cycle on the virtual bus (receive, decode, E2E check, observer, controller,
   encode, send, record), timed inside the cycle over a 10 s lock-step run: median and p99,
   against the wire time of one 8-byte frame at 1 Mbit/s (111 bits bare, 135 with stuffing).
2. A 10 s lock-step run: wall time and real-time factor (median of --repeat runs).
3. A 10 s real-time run on the virtual bus (two threads, two clocks) against lock-step.
4. A 10 s run with gateway and drive as two processes over python-can-remote on 127.0.0.1,
   once with the default encoder timeout (3 periods) and once widened to 20.

    python tools/bench_can.py [--repeat 3] [--json]

``eha-hil bench`` is the reference for 1 and 2 (and the loop lateness); this tool adds the real
-time and two-process runs against lock-step (3 and 4). ``tools/bench_demo.py`` repeats the
real-time demo as a user runs it.
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from eha_hil.bus.io import wire_time_s
from eha_hil.gateway.config import GatewayConfig
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.runs.realtime_demo import run_realtime_demo
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig

PLANT = PlantConfig.preset("realistic")


def lockstep_figures(repeat: int) -> dict:
    walls, runs = [], []
    for _ in range(repeat):
        r = run_lockstep(GatewayConfig(), PLANT, DriveConfig(), 10.0)
        walls.append(r.wall_time_s)
        runs.append(r)
    comp = np.concatenate([r.rows["compute"] for r in runs])
    s = runs[0].summary()
    return {"rms_error_m": s["rms_error_m"], "wall_s_median": statistics.median(walls),
            "real_time_factor": 10.0 / statistics.median(walls),
            "cycle_p50_s": float(np.percentile(comp, 50)),
            "cycle_p99_s": float(np.percentile(comp, 99)), "cycles": int(comp.size)}


def two_processes(timeout_periods: int) -> dict:
    server = subprocess.Popen([sys.executable, "-m", "can_remote", "-i", "virtual", "-c", "eha",
                               "-H", "127.0.0.1", "-p", "0"], stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True, bufsize=1)
    try:
        url = None
        for line in server.stderr:
            m = re.search(r"ws://localhost:(\d+)/", line)
            if m:
                url = f"ws://127.0.0.1:{m.group(1)}/"
                break
        with tempfile.TemporaryDirectory() as tmp:
            cfg = Path(tmp) / "gw.toml"
            cfg.write_text(f'[bus]\ninterface = "remote"\nchannel = "{url}"\n'
                           f"[safety]\nencoder_timeout_periods = {timeout_periods}\n")
            drive = subprocess.Popen([sys.executable, "-m", "eha_hil.cli", "sim", "--interface",
                                      "remote", "--channel", url, "--duration", "12"],
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
            time.sleep(0.5)
            gw = subprocess.run([sys.executable, "-m", "eha_hil.cli", "run", "--config", str(cfg),
                                 "--duration", "10", "--json"], capture_output=True, text=True)
            drive.communicate(timeout=30)
        s = json.loads(gw.stdout)
        return {"encoder_timeout_periods": timeout_periods, "rms_error_m": s["rms_error_m"],
                "faults": [e["code"] for e in s["fault_events"]],
                "missed_cycles": s["missed_cycles"], "timing": s["timing"]}
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(5)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    wire = (111 / 1e6, wire_time_s(8, 1e6))
    ls = lockstep_figures(args.repeat)
    rt = run_realtime_demo(GatewayConfig(), PLANT, DriveConfig(), 10.0).summary()
    remote = [two_processes(3), two_processes(20)]
    out = {"wire_time_8_bytes_1Mbit_s": wire, "lockstep": ls,
           "realtime_virtual": {"rms_error_m": rt["rms_error_m"],
                                "ratio_to_lockstep": (rt["rms_error_m"] or np.inf)
                                / ls["rms_error_m"],
                                "faults": [(e["code"], e["detail"]) for e in rt["fault_events"]],
                                "missed_cycles": rt["missed_cycles"], "timing": rt["timing"]},
           "two_processes_remote": remote}
    for r in remote:
        r["ratio_to_lockstep"] = (r["rms_error_m"] or np.inf) / ls["rms_error_m"]
    if args.json:
        json.dump(out, sys.stdout, indent=2)
        print()
        return 0
    us = 1e6
    print(f"gateway cycle on the virtual bus: median {ls['cycle_p50_s'] * us:.0f} us, "
          f"p99 {ls['cycle_p99_s'] * us:.0f} us over {ls['cycles']} cycles; one 8-byte frame "
          f"on the wire at 1 Mbit/s: {wire[0] * us:.0f}-{wire[1] * us:.0f} us "
          f"(cycle median / frame = {ls['cycle_p50_s'] / wire[1]:.2f})")
    print(f"lock-step 10 s: {ls['wall_s_median']:.2f} s wall (median of {args.repeat}), "
          f"x{ls['real_time_factor']:.1f} real time, rms {ls['rms_error_m'] * us:.2f} um")
    rv = out["realtime_virtual"]
    rms_rt = "n/a" if rv["rms_error_m"] is None else f"{rv['rms_error_m'] * us:.2f} um"
    print(f"real time, virtual bus, 10 s: rms {rms_rt} "
          f"(x{rv['ratio_to_lockstep']:.2f} lock-step), faults {rv['faults'] or 'none'}, "
          f"missed {rv['missed_cycles']}, lateness p50/p99/max "
          f"{rv['timing']['lateness_p50_s'] * us:.0f}/{rv['timing']['lateness_p99_s'] * us:.0f}/"
          f"{rv['timing']['lateness_max_s'] * us:.0f} us, compute p50/p99 "
          f"{rv['timing']['compute_p50_s'] * us:.0f}/{rv['timing']['compute_p99_s'] * us:.0f} us")
    for r in remote:
        rms = "n/a" if r["rms_error_m"] is None else f"{r['rms_error_m'] * us:.2f} um"
        print(f"two processes over python-can-remote, 10 s, encoder timeout "
              f"{r['encoder_timeout_periods']} periods: rms {rms} (x{r['ratio_to_lockstep']:.2f}"
              f" lock-step), faults {r['faults'] or 'none'}, missed {r['missed_cycles']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
