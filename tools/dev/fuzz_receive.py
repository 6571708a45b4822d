#!/usr/bin/env python3
"""Long fuzz run of the gateway's receive path, beside the seeded test in tests/: no garbage
on the bus may raise, change a command or leave a frame uncounted.

Runs the gateway in lock-step against the simulated drive and mixes PER_CYCLE (50) random
and mutated frames into every cycle's receive queue (tests/test_fuzz.py does the same with
100 000 frames). Reports per-kind and per-reason counts, frames per second, whether any
exception escaped, whether the command differed from the clean run, and whether the counters
add up.

    python tools/dev/fuzz_receive.py --frames 1000000 --seed 1
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from eha_hil.gateway.config import GatewayConfig
from eha_hil.protocol.fuzz import run_fuzzed_lockstep
from eha_hil.safety.config import SafetyConfig

PER_CYCLE = 50


def run(duration: float, seed: int | None):
    r, fuzzer, drained = run_fuzzed_lockstep(
        duration, seed, PER_CYCLE, GatewayConfig(safety=SafetyConfig(bad_frame_limit=10**9)))
    return r, {"fuzzer": fuzzer, "drained": drained}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    duration = args.frames / PER_CYCLE / 1000.0
    clean, _ = run(duration, None)
    t0 = time.perf_counter()
    error = None
    try:
        fuzzed, state = run(duration, args.seed)
    except Exception as err:          # reported, not hidden: an escape is a finding
        error = repr(err)
    wall = time.perf_counter() - t0
    if error is not None:
        print(json.dumps({"exception": error}))
        return 1
    rx = fuzzed.gateway.receiver
    n = sum(state["fuzzer"].made.values())
    out = {
        "fuzz_frames": n, "made": state["fuzzer"].made, "wall_s": wall,
        "frames_per_s": state["drained"] / wall,
        "command_identical": bool(np.array_equal(clean.rows["command"], fuzzed.rows["command"])),
        "encoder_accepted_fuzzed_vs_clean": [rx.accepted["EHA_ENCODER"],
                                             clean.gateway.receiver.accepted["EHA_ENCODER"]],
        "status_accepted_fuzzed_vs_clean": [rx.accepted["EHA_DRIVE_STATUS"],
                                            clean.gateway.receiver.accepted["EHA_DRIVE_STATUS"]],
        "counters_add_up": sum(rx.accepted.values()) + rx.ignored + rx.rejected_total
        == state["drained"],
        "ignored": rx.ignored, "rejected": rx.summary()["rejected"],
        "faults": [e.as_dict() for e in fuzzed.gateway.fault_events],
    }
    json.dump(out, sys.stdout, indent=2)
    print()
    return 0 if out["command_identical"] and out["counters_add_up"] else 1


if __name__ == "__main__":
    sys.exit(main())
