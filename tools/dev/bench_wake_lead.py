#!/usr/bin/env python3
"""Which quantile the learned wake-up lead (``[timing] spin_s = "auto"``) takes, from this host's
own oversleeps.

Records how late ``time.sleep`` returns in a 1 kHz loop with the scheduler's settings (1 ns
timer slack, 0.1 ms time slice, the CPU latency request ``run`` holds), sleeping to each
absolute deadline, then replays that record through :class:`eha_hil.timing.clock.WakeLead` for each
quantile: a wake-up whose oversleep exceeds the lead comes late by the excess, one below it
spins the difference. The replay takes the oversleeps as independent of the lead (the sleep
is shorter by the lead, the wake-up path the same); ``eha-hil bench`` measures the real thing.

    python tools/dev/bench_wake_lead.py [--seconds 20] [--json]
"""

from __future__ import annotations

import argparse
import json
import threading
import time

import numpy as np

from eha_hil.bench.lateness import _naive_loop
from eha_hil.timing.clock import (
    LEAD_EVERY,
    LEAD_MARGIN_S,
    LEAD_QUANTILE,
    LEAD_WINDOW,
    MAX_LEAD_SHARE,
    WakeLead,
)
from eha_hil.timing.cpu_latency import held
from eha_hil.timing.scheduler import short_slice, tight_timer_slack

QUANTILES = (0.0, 0.90, 0.95, 0.98, 0.99, 0.995)   # 0.0: no lead learned, as a lead of 0 does


def record(seconds: float, period: float) -> np.ndarray:
    """Oversleeps of a 1 kHz loop sleeping to absolute deadlines, in seconds."""
    n = int(round(seconds / period))
    out = np.empty(n)

    def loop():
        tight_timer_slack()
        short_slice()
        with held(0):     # bench's naive loop, with run's slack, slice and latency request
            out[:] = _naive_loop(period, n, time.monotonic() + 0.01)

    th = threading.Thread(target=loop)
    th.start()
    th.join()
    return out


def replay(oversleeps: np.ndarray, period: float, quantile: float | None) -> dict:
    """Lateness and spin of a loop whose lead is learned at ``quantile`` (None: no lead)."""
    lead = WakeLead(MAX_LEAD_SHARE * period, quantile if quantile is not None else 0.0,
                    LEAD_WINDOW, LEAD_EVERY, LEAD_MARGIN_S)
    leads = np.empty(oversleeps.size)
    for i, x in enumerate(oversleeps):
        lead.refresh()                      # as the clock does, before each sleep
        leads[i] = 0.0 if quantile is None else lead.lead_s
        lead.observe(x)
    late = np.maximum(0.0, oversleeps - leads) * 1e6
    spin = np.maximum(0.0, leads - oversleeps)
    return {"quantile": quantile,
            **{f"late_p{q}_us": float(np.percentile(late, q)) for q in (50, 90, 99)},
            "spin_share_pct": float(spin.mean() / period * 100.0),
            "lead_p50_us": float(np.median(leads) * 1e6), "lead_max_us": float(leads.max() * 1e6)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    period = 1e-3
    over = record(args.seconds, period)
    rows = [replay(over, period, None)] + [replay(over, period, q) for q in QUANTILES[1:]]
    recorded = {f"p{q}_us": float(np.percentile(over, q) * 1e6) for q in (50, 90, 95, 99, 99.9)}
    if args.json:
        print(json.dumps({"oversleep": recorded, "replay": rows, "default": LEAD_QUANTILE}))
        return
    print(f"oversleep of {over.size} sleeps (us): "
          + ", ".join(f"{k[:-3]} {v:.1f}" for k, v in recorded.items()))
    print("quantile   late p50    p90    p99 (us)   spin (% of a core)  lead p50 / max (us)")
    for r in rows:
        name = "none" if r["quantile"] is None else f"{r['quantile']:.3f}"
        mark = " <- default" if r["quantile"] == LEAD_QUANTILE else ""
        print(f"{name:8s} {r['late_p50_us']:10.1f} {r['late_p90_us']:6.1f} {r['late_p99_us']:6.1f}"
              f" {r['spin_share_pct']:20.1f} {r['lead_p50_us']:12.1f} / {r['lead_max_us']:.0f}"
              + mark)


if __name__ == "__main__":
    main()
