#!/usr/bin/env python3
"""Frame latency across processes at 1 kHz: python-can-remote on 127.0.0.1 beside the demo's
socket-pair bus (``eha_hil.bus.local``), in one run.

The question it answers: which transport can carry the demo's simulated drive in a process of
its own, off the gateway's interpreter lock? Two figures per transport:

- ``one_way_us`` (python-can-remote only): a frame from client A through the server (its own
  process, a thread per client) to client B, both clients in this process, one clock;
- ``round_trip_us``: a frame from this process to an echo in another process and back, the
  path of a command and the sample it brings (for python-can-remote: through the server twice).

``--nodelay`` sets TCP_NODELAY on every socket of python-can-remote, the server's too (it
leaves Nagle's algorithm on).

    python tools/dev/bench_remote.py [--frames 3000] [--nodelay] [--json]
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
            "one_way_us": _latency_us(got),
            "over_1ms": int((got > 1000).sum()), "load_average": list(os.getloadavg())}


# The echo of the round trip: every frame back as identifier 0x101, until 1 s without one.
ECHO = """
import sys, can
{open_bus}
first = True
while True:
    try:
        msg = bus.recv(5.0 if first else 1.0)
    except can.CanError:       # the other end closed
        break
    if msg is None:
        break
    first = False
    bus.send(can.Message(arbitration_id=0x101, is_extended_id=False, data=msg.data))
bus.shutdown()
"""


def round_trip(frames: int, transport: str, nodelay: bool = False) -> dict:
    """This process sends at 1 kHz; an echo in another process sends each frame back."""
    from eha_hil.bus.local import SocketPairBus, socket_pair

    server = None
    if transport == "remote":
        server, url = start_server(nodelay)
        echo = subprocess.Popen([sys.executable, "-c", ECHO.format(
            open_bus=f"bus = can.Bus(interface='remote', channel={url!r})")])
        bus = can.Bus(interface="remote", channel=url)
        if nodelay:
            bus.socket.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    else:
        mine, theirs = socket_pair()
        echo = subprocess.Popen([sys.executable, "-c", ECHO.format(
            open_bus="from eha_hil.bus.local import SocketPairBus\n"
                     f"bus = SocketPairBus({theirs.fileno()})")], pass_fds=(theirs.fileno(),))
        theirs.close()
        bus = SocketPairBus(mine)
    try:
        time.sleep(1.0 if transport == "remote" else 0.3)      # the echo up and connected
        sent = np.zeros(frames)
        rtt = np.full(frames, np.nan)
        t0 = time.perf_counter()
        for i in range(frames):
            while time.perf_counter() < t0 + i * 1e-3:
                msg = bus.recv(0.0002)
                now = time.perf_counter()
                while msg is not None:
                    if msg.arbitration_id == 0x101:
                        j = int.from_bytes(msg.data[:4], "little")
                        rtt[j] = now - sent[j]
                    msg = bus.recv(0.0)
                    now = time.perf_counter()
            sent[i] = time.perf_counter()
            bus.send(can.Message(arbitration_id=0x100, is_extended_id=False,
                                 data=i.to_bytes(4, "little") + bytes(4)))
        end = time.perf_counter() + 1.0
        while time.perf_counter() < end and np.isnan(rtt).any():
            msg = bus.recv(0.05)
            if msg is not None and msg.arbitration_id == 0x101:
                j = int.from_bytes(msg.data[:4], "little")
                rtt[j] = time.perf_counter() - sent[j]
    finally:
        bus.shutdown()
        echo.wait(10.0)
        if server is not None:
            server.terminate()
            server.wait(5.0)
    got = rtt[np.isfinite(rtt)] * 1e6
    return {"transport": transport, "frames": frames, "received": int(got.size),
            "round_trip_us": _latency_us(got),
            "over_1ms": int((got > 1000).sum())}


def _latency_us(got: np.ndarray) -> dict | None:
    """p50, p99, p99.9 and max of latencies in microseconds (None: nothing came)."""
    if got.size == 0:
        return None
    return {"p50": float(np.percentile(got, 50)), "p99": float(np.percentile(got, 99)),
            "p99.9": float(np.percentile(got, 99.9)), "max": float(got.max())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--nodelay", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.frames < 10:
        ap.error("--frames: at least 10")
    load = list(os.getloadavg())
    r = {"load_average_at_start": load, "remote_one_way": measure(args.frames, args.nodelay),
         "remote_round_trip": round_trip(args.frames, "remote", args.nodelay),
         "socketpair_round_trip": round_trip(args.frames, "socketpair")}
    if args.json:
        print(json.dumps(r, indent=2))
        return 0
    print(f"python-can-remote, TCP_NODELAY {'on' if args.nodelay else 'off'}, one way "
          f"(load average {load[0]:.2f}): {_described(r['remote_one_way']['one_way_us'])}; "
          f"{r['remote_one_way']['over_1ms']} of {args.frames} over 1 ms")
    for key, name in (("remote_round_trip", "python-can-remote"),
                      ("socketpair_round_trip", "socket pair (eha_hil.bus.local)")):
        x = r[key]
        print(f"{name}, round trip: {x['received']}/{x['frames']} back, "
              f"{_described(x['round_trip_us'])}; {x['over_1ms']} over 1 ms")
    return 0


def _described(q: dict | None) -> str:
    if q is None:
        return "nothing came back"
    return (f"p50 {q['p50']:.0f} us, p99 {q['p99']:.0f} us, p99.9 {q['p99.9']:.0f} us, "
            f"max {q['max']:.0f} us")


if __name__ == "__main__":
    sys.exit(main())
