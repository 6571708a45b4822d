#!/usr/bin/env python3
"""What the gateway's cycle costs after a sleep: lock-step and real-time demo side by side.

``eha-hil bench`` gives ``cycle_us`` (lock-step: each cycle follows the drive's work in the
same process) and ``cycle_us_realtime`` (the demo: each cycle follows a sleep). This tool takes
the difference apart (docs/speed.md, ninth round), each mode a run of ``--duration`` seconds,
the modes in turn, ``--turns`` times:

- ``back-to-back``: lock-step as the bench runs it;
- ``sleep``: lock-step, the thread sleeping 0.9 ms before each gateway cycle (a virtual CPU
  with nothing to run halts meanwhile);
- ``spin``: lock-step, the thread spinning 0.9 ms instead (it never halts);
- ``shared``: the real-time demo as ``eha-hil demo`` runs it, its drive process on the
  gateway's core;
- ``other-core``: the demo with its drive process pinned to another core;
- ``idle-spinner``: the demo with a SCHED_IDLE process spinning on the gateway's core, so that
  the core never halts (this tool starts it and stops it).

Printed per mode: the median over its turns of the cycle's p50 and p99 as the gateway times it
(``compute``), and with ``--pieces`` the median of the receive, the supervisor's feedback, the
control and the send, each wrapped in a timer (which adds to every figure). First, what the
two buses cost the cycle alone (``bus``): through ``BusIO``, a period's two frames drained
and one command sent, on python-can's virtual bus (lock-step's) and on the socket-pair bus
(the demo's), back to back.

    python tools/realtime_cycle.py [--duration 5] [--turns 3] [--pieces] [--json]
        [--modes back-to-back,sleep,spin,shared,other-core,idle-spinner]
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import os
import statistics
import subprocess
import sys
import time
from collections import defaultdict

import numpy as np

from eha_hil.gateway import cycle as gateway_module
from eha_hil.gateway.config import GatewayConfig
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.runs.realtime_demo import run_realtime_demo
from eha_hil.safety import supervisor as supervisor_module
from sim_target import process as drive_process
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig, load_kernel

MODES = ("back-to-back", "sleep", "spin", "shared", "other-core", "idle-spinner")
PAUSE_S = 0.0009
PIECES = ((gateway_module.Gateway, "_receive", "receive"),
          (supervisor_module.Supervisor, "feedback", "supervisor.feedback"),
          (gateway_module.Gateway, "_control", "control"),
          (gateway_module.Gateway, "_send_command", "send"))


def _spin(seconds: float) -> None:
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


@contextlib.contextmanager
def _timed_pieces(times: dict[str, list[float]]):
    """Each piece wrapped in a timer for the run, put back after."""
    saved = [(cls, name, getattr(cls, name)) for cls, name, _ in PIECES]
    for (cls, name, label), (_, _, method) in zip(PIECES, saved):
        def timed(*args, _method=method, _label=label, **kwargs):
            t0 = time.perf_counter()
            try:
                return _method(*args, **kwargs)
            finally:
                times[_label].append(time.perf_counter() - t0)
        setattr(cls, name, functools.wraps(method)(timed))
    try:
        yield
    finally:
        for cls, name, method in saved:
            setattr(cls, name, method)


@contextlib.contextmanager
def _drive_on(core: int):
    """The demo's drive process pinned to ``core`` instead of the gateway's."""
    init = drive_process.DriveProcess.__init__

    def pinned(self, job, *args, **kwargs):
        init(self, dataclasses.replace(job, core=core), *args, **kwargs)

    drive_process.DriveProcess.__init__ = pinned
    try:
        yield
    finally:
        drive_process.DriveProcess.__init__ = init


@contextlib.contextmanager
def _idle_spinner(core: int):
    """A process at SCHED_IDLE spinning on ``core``: it runs only when nothing else would."""
    def setup() -> None:
        os.sched_setaffinity(0, {core})
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))

    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=setup)
    try:
        yield
    finally:
        spinner.kill()
        spinner.wait()


def bus_costs(n: int = 5000) -> dict:
    """Median us of draining two frames and of sending one through BusIO, on each bus."""
    import can

    from eha_hil.bus.io import BusIO
    from eha_hil.bus.local import SocketPairBus, socket_pair
    from eha_hil.protocol import Protocol, load_schema

    proto = Protocol(load_schema())
    encoder = proto.encoder.frame({"EncoderStatus": 0, "Position": 0.01, "SampleTime": 1,
                                   "SampleSeq": 1}, timestamp=0.0)
    status = proto.drive_status.frame({"DriveState": 2, "DriveFault": 0, "MotorSpeed": 1.0,
                                       "PressureA": 2e6, "PressureB": 2e6}, timestamp=0.0)
    command = proto.speed_cmd.frame({"Enable": 1, "MotorSpeedCmd": 1.0, "GwCycle": 1},
                                    timestamp=0.0)
    out = {}
    with contextlib.ExitStack() as stack:
        channel = f"realtime-cycle-{os.getpid()}"
        virtual = [stack.enter_context(can.Bus(interface="virtual", channel=channel))
                   for _ in range(2)]
        ends = socket_pair()
        pair = [stack.enter_context(SocketPairBus(end)) for end in ends]
        for name, (gw_bus, drive_bus) in (("virtual", virtual), ("socket_pair", pair)):
            io, drive_io = BusIO(gw_bus), BusIO(drive_bus)
            drains, sends = [], []
            for _ in range(n):
                drive_io.send(encoder)
                drive_io.send(status)
                t0 = time.perf_counter()
                got = io.drain()
                t1 = time.perf_counter()
                io.send(command)
                t2 = time.perf_counter()
                drive_io.drain()
                if len(got) != 2:
                    raise RuntimeError(f"{name}: {len(got)} frames drained, not 2")
                drains.append(t1 - t0)
                sends.append(t2 - t1)
            out[name] = {"drain_two_us": statistics.median(drains) * 1e6,
                         "send_one_us": statistics.median(sends) * 1e6}
    return out


def _cores() -> tuple[int, int | None]:
    """The gateway's core in the demo (the last one this process may use) and another."""
    usable = sorted(os.sched_getaffinity(0))
    return usable[-1], (usable[0] if len(usable) > 1 else None)


def run_mode(mode: str, duration: float, pieces: bool) -> dict:
    cfg = GatewayConfig()
    plant = PlantConfig.preset("realistic")
    drive = DriveConfig(period_s=cfg.timing.period)
    times: dict[str, list[float]] = defaultdict(list)
    hooks = {"back-to-back": None, "sleep": lambda *_: time.sleep(PAUSE_S),
             "spin": lambda *_: _spin(PAUSE_S)}
    gateway_core, other = _cores()
    with contextlib.ExitStack() as stack:
        if pieces:
            stack.enter_context(_timed_pieces(times))
        if mode in hooks:
            r = run_lockstep(cfg, plant, drive, duration, on_cycle=hooks[mode])
        else:
            if mode == "other-core":
                if other is None:
                    return {"skipped": "one core only"}
                stack.enter_context(_drive_on(other))
            elif mode == "idle-spinner":
                stack.enter_context(_idle_spinner(gateway_core))
            r = run_realtime_demo(cfg, plant, drive, duration, spin_s=cfg.timing.spin_s)
    compute = r.rows["compute"] * 1e6
    out = {"p50_us": float(np.percentile(compute, 50)), "p99_us": float(np.percentile(compute, 99)),
           "n": int(compute.size), "faults": len(r.gateway.fault_events)}
    if pieces:
        out["pieces_p50_us"] = {k: statistics.median(v) * 1e6 for k, v in times.items()}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=5.0, help="seconds a run (default 5)")
    ap.add_argument("--turns", type=int, default=3, help="runs of each mode (default 3)")
    ap.add_argument("--modes", default=",".join(MODES), help="comma-separated, of: "
                    + ", ".join(MODES))
    ap.add_argument("--pieces", action="store_true", help="time the cycle's pieces too")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    unknown = sorted(set(modes) - set(MODES))
    if unknown:
        ap.error(f"--modes: unknown {', '.join(unknown)} (known: {', '.join(MODES)})")
    if not (args.duration > 0 and args.turns >= 1):
        ap.error("--duration must be > 0 and --turns >= 1")
    load_kernel(PlantConfig.preset("realistic"))   # numba's start is not a run's
    bus = bus_costs()
    runs: dict[str, list[dict]] = {m: [] for m in modes}
    for turn in range(args.turns):
        for mode in modes:
            runs[mode].append(run_mode(mode, args.duration, args.pieces))
            sys.stderr.write(f"\rturn {turn + 1}/{args.turns}: {mode:13s}")
    sys.stderr.write("\n")
    summary = {}
    for mode, got in runs.items():
        done = [g for g in got if "skipped" not in g]
        if not done:
            summary[mode] = got[0]
            continue
        summary[mode] = {"p50_us": statistics.median(g["p50_us"] for g in done),
                         "p99_us": statistics.median(g["p99_us"] for g in done),
                         "p50_us_each": [g["p50_us"] for g in done],
                         "faults": sum(g["faults"] for g in done), "turns": len(done)}
        if args.pieces:
            summary[mode]["pieces_p50_us"] = {
                k: statistics.median(g["pieces_p50_us"][k] for g in done)
                for k in done[0]["pieces_p50_us"]}
    if args.json:
        print(json.dumps({"bus": bus, "modes": summary}, indent=2))
        return 0
    for name, b in bus.items():
        print(f"bus {name:11s}  drain of two frames {b['drain_two_us']:5.2f} us, send of one "
              f"{b['send_one_us']:5.2f} us")
    for mode, s in summary.items():
        if "skipped" in s:
            print(f"{mode:13s} skipped: {s['skipped']}")
            continue
        line = (f"{mode:13s} cycle p50 {s['p50_us']:6.1f} us (each "
                f"{', '.join(f'{x:.1f}' for x in s['p50_us_each'])}), p99 {s['p99_us']:6.1f} us, "
                f"{s['faults']} faults")
        if args.pieces:
            line += "; " + ", ".join(f"{k} {v:.1f}" for k, v in s["pieces_p50_us"].items())
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
