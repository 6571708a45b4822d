#!/usr/bin/env python3
"""One-way frame latency across processes over python-can-remote on 127.0.0.1, at 1 kHz.

The question it answers: could the demo's simulated drive run in a process of its own, off the
gateway's interpreter lock, over the one cross-process transport python-can has here? A frame
goes from client A through the server (its own process, a thread per client) to client B;
both clients live in this process, so one clock times the trip. ``--nodelay`` sets
TCP_NODELAY on every socket, the server's too (python-can-remote leaves Nagle's algorithm on).

    python tools/bench_remote.py [--frames 3000] [--nodelay] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import subprocess
import sys
import threading
import time

import can
import numpy as np

# The server started as python -m can_remote does, with TCP_NODELAY set on each accepted
# socket when asked (the handler's setup is where the socket is first at hand).
SERVER = """
import runpy, socket, socketserver, sys
if {nodelay}:
    setup = socketserver.StreamRequestHandler.setup
    def nodelay_setup(self):
        self.request.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        setup(self)
    socketserver.StreamRequestHandler.setup = nodelay_setup
sys.argv = ["can_remote", "-i", "virtual", "-c", "bench", "-H", "127.0.0.1", "-p", "0"]
runpy.run_module("can_remote", run_name="__main__")
"""


def start_server(nodelay: bool) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([sys.executable, "-c", SERVER.format(nodelay=nodelay)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            bufsize=1)
    for line in proc.stderr:
        m = re.search(r"ws://localhost:(\d+)/", line)
        if m:
            threading.Thread(target=lambda: [None for _ in proc.stderr], daemon=True).start()
            return proc, f"ws://127.0.0.1:{m.group(1)}/"
    proc.kill()
    raise SystemExit(f"python-can-remote did not start (exit {proc.wait()})")


def measure(frames: int, nodelay: bool) -> dict:
    proc, url = start_server(nodelay)
    try:
        tx, rx = (can.Bus(interface="remote", channel=url) for _ in range(2))
        if nodelay:
            for bus in (tx, rx):
                bus.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sent = np.zeros(frames)
        latency = np.full(frames, np.nan)

        def receive() -> None:
            for _ in range(frames):
                msg = rx.recv(1.0)
                if msg is None:
                    return
                i = int.from_bytes(msg.data[:4], "little")
                latency[i] = time.perf_counter() - sent[i]

        receiver = threading.Thread(target=receive)
        receiver.start()
        t0 = time.perf_counter()
        for i in range(frames):
            while time.perf_counter() < t0 + i * 1e-3:
                time.sleep(0.0002)
            sent[i] = time.perf_counter()
            tx.send(can.Message(arbitration_id=0x100, is_extended_id=False,
                                data=i.to_bytes(4, "little") + bytes(4)))
        receiver.join(5.0)
        tx.shutdown()
        rx.shutdown()
    finally:
        proc.terminate()
        proc.wait(5.0)
    got = latency[np.isfinite(latency)] * 1e6
    return {"nodelay": nodelay, "frames": frames, "received": int(got.size),
            "one_way_us": {"p50": float(np.percentile(got, 50)),
                           "p99": float(np.percentile(got, 99)),
                           "p99.9": float(np.percentile(got, 99.9)), "max": float(got.max())},
            "over_1ms": int((got > 1000).sum()), "load_average": list(os.getloadavg())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--nodelay", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.frames < 10:
        ap.error("--frames: at least 10")
    r = measure(args.frames, args.nodelay)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        q = r["one_way_us"]
        print(f"python-can-remote, TCP_NODELAY {'on' if r['nodelay'] else 'off'}: "
              f"{r['received']}/{r['frames']} frames, one way p50 {q['p50']:.0f} us, p99 "
              f"{q['p99']:.0f} us, p99.9 {q['p99.9']:.0f} us, max {q['max']:.0f} us; "
              f"{r['over_1ms']} over 1 ms (load average {r['load_average'][0]:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
