"""How late a 1 kHz loop wakes: the naive loop against the project's scheduler, with and
without real time and the CPU latency request, beside the host's own stalls."""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np

from eha_hil.bench.cycle import us_percentiles
from eha_hil.gateway.config import GatewayConfig
from eha_hil.timing import realtime
from eha_hil.timing.clock import MonotonicClock
from eha_hil.timing.cpu_latency import NO_REQUEST, held, in_force_us
from eha_hil.timing.scheduler import (
    run_fixed_rate,
    short_slice,
    time_slice_ns,
)

RT_PRIORITY = 50
RT_SPIN_S = 0.0002
SPIN_PROBE_S = 0.0001    # ours_spin: the scheduler spinning this long before each deadline
SLICE_S = 0.25           # the lateness loops take turns in slices this long (a SCHED_FIFO
#                          probe spinning this long stays clear of the kernel's RT throttling)
PROBE_GAP_S = 20e-6      # the host probe's resolution: gaps shorter than this are not stalls
PERCENTILES = (50, 90, 95, 99)
# the loops that hold the CPU latency request in their slices, as run does; the others (naive:
# what most people write) run with it released
HOLD_CPU_LATENCY = ("ours", "ours_rt", "host_held")


def _naive_loop(period: float, n: int, t0: float) -> np.ndarray:
    """What most people write: sleep to each absolute deadline, default everything."""
    late = np.empty(n)
    for k in range(n):
        deadline = t0 + k * period
        remaining = deadline - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
        late[k] = time.monotonic() - deadline
    return late


def _ours_loop(period: float, n: int, t0: float, clock: MonotonicClock,
               leads: list[float] | None = None) -> np.ndarray:
    """The project's scheduler on ``clock`` (its lead, learned or fixed, carried over from
    the loop's earlier slices as a run carries it from cycle to cycle; ``leads`` gets the
    lead each wait used). Lateness per deadline, as for the naive loop: a deadline the
    scheduler skipped (it woke more than a period late and did not burst) counts as late as
    the wake-up that superseded it."""
    late = np.empty(n)
    i = {"k": 0, "next": t0}

    def cycle(deadline, lateness):
        woke = deadline + lateness
        due, k = i["next"], i["k"]
        while due < deadline - 0.5 * period and k < n:      # the skipped ones
            late[k] = woke - due
            k += 1
            due += period
        if k < n:
            late[k] = lateness
            k += 1
        i["k"], i["next"] = k, deadline + period
        if leads is not None:
            leads.append(clock.lead_s)    # the lead of the next wait, after this one's sleep

    run_fixed_rate(clock, period, cycle, threading.Event(), cycles=n, t0=t0)
    return late[: i["k"]]


def _host_probe(seconds: float) -> np.ndarray:
    """The stalls of a thread that never sleeps (the caller's policy and core): a tight loop on
    the wall clock and on the thread's own CPU clock, every gap longer than ``PROBE_GAP_S`` as
    (start, end, CPU time the thread was charged over it) in seconds.

    A gap in which the thread was charged its whole length is the host's: the virtual CPU
    was taken away while the guest believed the thread ran (a Firecracker guest sees no steal
    time). A gap without CPU time is the guest's: the kernel ran something else (another
    thread, an interrupt's work, under the normal policy another process)."""
    wall, cpu = time.perf_counter_ns, time.thread_time_ns
    gap = int(PROBE_GAP_S * 1e9)
    out = []
    w0, c0 = wall(), cpu()
    end = w0 + int(seconds * 1e9)
    while w0 < end:
        w, c = wall(), cpu()
        if w - w0 > gap:
            out.append((w0, w, c - c0))
        w0, c0 = w, c
    return np.array(out, dtype=float).reshape(-1, 3) * 1e-9


def _in_thread(fn: Callable[[], object]) -> object:
    """Run ``fn`` in a fresh thread: scheduling policy, affinity and timer slack are per
    thread on Linux, so each loop starts from the defaults and leaves nothing behind."""
    out: dict = {}

    def target():
        try:
            out["value"] = fn()
        except BaseException as err:   # reported below, never lost with the thread
            out["error"] = err

    th = threading.Thread(target=target, name="eha-bench-loop")
    th.start()
    th.join()
    if "error" in out:
        raise out["error"]
    return out["value"]


def _realtime(fn: Callable[[], np.ndarray]) -> tuple[np.ndarray | None, str]:
    """``fn`` under SCHED_FIFO pinned to the last usable core, or (None, why not)."""
    if not hasattr(os, "sched_setscheduler"):
        return None, "no SCHED_FIFO on this platform"
    cpus = sorted(os.sched_getaffinity(0))
    with realtime.realtime_thread("auto", RT_PRIORITY, cpus[-1], False,
                                  who="the benchmark loop") as grant:
        if grant.policy != "fifo":
            return None, f"SCHED_FIFO refused: {'; '.join(grant.refused)}"
        return fn(), (f"SCHED_FIFO priority {grant.priority}, CPU "
                      f"{','.join(map(str, grant.cpu))}, spin {RT_SPIN_S * 1e6:.0f} us")


def lateness(gw_cfg: GatewayConfig, seconds: float) -> dict:
    """The three loops side by side: ``seconds`` each, run in turn in slices of ``SLICE_S``
    (the order rotating), so that each sees the same minutes of the host.

    On a shared machine the load changes from one second to the next; a p99 is the 1 % worst
    wake-ups, which one burst of another process's work decides. Run one after the other for
    whole seconds each, the same two loops give p99 ratios from 0.2 to 4.7; in turn, each loop
    sees the same bursts."""
    period = gw_cfg.timing.period
    n = int(round(seconds / period))
    slices = max(1, int(round(seconds / SLICE_S)))
    sizes = [n // slices + (i < n % slices) for i in range(slices)]
    spin = gw_cfg.timing.spin_s
    # one clock per loop for all its slices: a learned lead carries over, as in a run
    clocks = {"ours": MonotonicClock(spin), "ours_released": MonotonicClock(spin),
              "ours_rt": MonotonicClock(RT_SPIN_S), "ours_spin": MonotonicClock(SPIN_PROBE_S)}
    leads: dict[str, list[float]] = {"ours": [], "ours_released": []}
    cpu = dict.fromkeys(("naive", "ours", "ours_rt", "ours_spin", "ours_released"), 0.0)

    def charged(name, fn):
        """``fn()`` with the CPU time of its thread (the spin, mostly) added to ``name``'s."""
        c0 = time.thread_time()
        try:
            return fn()
        finally:
            cpu[name] += time.thread_time() - c0

    def naive(k):
        return charged("naive", lambda: _naive_loop(period, k, time.monotonic() + 0.01))

    def ours(name, k):
        return charged(name, lambda: _ours_loop(period, k, time.monotonic() + 0.01,
                                                clocks[name], leads[name]))

    def ours_rt(k):
        return _realtime(lambda: charged("ours_rt", lambda: _ours_loop(
            period, k, time.monotonic() + 0.01, clocks["ours_rt"])))

    def ours_spin(k):
        return charged("ours_spin", lambda: _ours_loop(period, k, time.monotonic() + 0.01,
                                                       clocks["ours_spin"]))

    def host(k):
        # Normal priority, on the core ours_rt uses: a SCHED_FIFO spinner would hold that
        # core from every real-time thread of lower priority (another run's demo) for the
        # slice. The guest's own preemptions show as gaps without CPU time, told apart.
        return _pinned_probe(k * period)

    got: dict[str, list[np.ndarray]] = {"naive": [], "ours": [], "ours_rt": [],
                                        "ours_spin": [], "ours_released": [], "host": [],
                                        "host_held": []}
    requests = {name: _RequestLog(name in HOLD_CPU_LATENCY, gw_cfg.timing.cpu_latency_us)
                for name in got}
    how, order = "", list(got)
    for i, k in enumerate(sizes):
        for name in order[i % len(order):] + order[:i % len(order)]:
            if name == "ours_rt" and i > 0 and not got["ours_rt"]:
                continue                             # once refused, not asked again
            with requests[name].slice():
                if name == "naive":
                    got[name].append(_in_thread(lambda: naive(k)))
                elif name in ("ours", "ours_released"):
                    got[name].append(_in_thread(lambda: ours(name, k)))
                elif name == "ours_spin":
                    got[name].append(_in_thread(lambda: ours_spin(k)))
                elif name in ("host", "host_held"):
                    got[name].append((_in_thread(lambda: host(k)), k * period))
                else:
                    late, how = _in_thread(lambda: ours_rt(k))
                    if late is not None:
                        got[name].append(late)
    host_slices = {name: got.pop(name) for name in ("host", "host_held")}
    out = {name: _late_figures(np.concatenate(v), period) if v else None
           for name, v in got.items()}
    for name, seconds_cpu in cpu.items():
        if out[name] is not None:       # the loop's thread's CPU time over its wall time
            out[name]["cpu_share_pct"] = 100.0 * seconds_cpu / (n * period)
    for name, used in leads.items():
        out[name]["lead_us"] = _lead_figures(used, clocks[name])
    for name, slices_of in host_slices.items():
        out[name] = host_figures(slices_of, period, _probe_core())
    out["cpu_latency"] = {name: log.figures() for name, log in requests.items()}
    out["settings"] = {"rate_hz": gw_cfg.timing.rate_hz, "seconds_each": seconds,
                       "slices_each": slices, "slice_s": seconds / slices,
                       "ours_spin_s": spin, "ours_timer_slack_ns": 1,
                       "ours_rt_spin_s": RT_SPIN_S, "ours_spin_spin_s": SPIN_PROBE_S,
                       "ours_time_slice_ns": _granted_slice(), "ours_rt": how,
                       "ours_released": "ours with the CPU latency request released: "
                                        "what the request buys, side by side",
                       "ours_spin": f"ours at normal priority, spinning the last "
                                    f"{SPIN_PROBE_S * 1e6:.0f} us before each deadline"}
    return out


class _RequestLog:
    """The CPU latency request of one loop's slices: held (``eha_hil.timing.cpu_latency.held``, as
    ``run`` holds it) or released, and the value in force (system-wide: another process's
    request shows too) read at the start and the end of each slice."""

    def __init__(self, hold: bool, us: int):
        self.us = us if hold else NO_REQUEST
        self.slices = self.granted = 0
        self.in_force: set[int | None] = set()
        self.refused = ""

    @contextlib.contextmanager
    def slice(self) -> Iterator[None]:
        with held(self.us) as grant:
            self.slices += 1
            self.granted += grant.granted
            self.refused = self.refused or grant.refused
            self.in_force.add(grant.in_force_us)
            yield
            self.in_force.add(in_force_us())

    def figures(self) -> dict:
        return {"held": self.us != NO_REQUEST,
                "requested_us": None if self.us == NO_REQUEST else self.us,
                "granted_slices": self.granted, "slices": self.slices,
                "in_force_us": sorted(self.in_force, key=lambda v: (v is None, v)),
                "refused": self.refused or None}


def host_figures(slices: list[tuple[np.ndarray, float]], period: float, how: str) -> dict:
    """What the host's stalls alone do to a 1 kHz loop (``_host_probe``'s gaps of each slice,
    with the slice's length).

    ``floor_us``: the lateness of a loop that did nothing but wait for its deadlines and were
    never late on its own account, a deadline every period of the probe's time: one that
    falls inside a gap of the host's (the virtual CPU away) is late by the rest of the gap.
    Its percentiles are what this host leaves to any scheduler of the guest, whatever its
    priority; where a loop's percentile lies at or below the floor's, it lies in the host's
    stalls and does not measure the loop."""
    gaps = np.concatenate([g for g, _ in slices]) if slices else np.zeros((0, 3))
    wall = sum(w for _, w in slices)
    length = gaps[:, 1] - gaps[:, 0]
    away = gaps[:, 2] >= 0.9 * length                 # charged the whole gap: the host's
    late = []
    for (start, end, _), n_in in zip(gaps[away], np.floor(length[away] / period).astype(int) + 1):
        # the deadlines inside the gap, on a grid of the period anchored anywhere
        d = start + (np.arange(n_in) + 0.5) * period
        late.append(end - d[d < end])
    n_deadlines = max(1, int(round(wall / period)))
    inside = np.concatenate(late) if late else np.zeros(0)
    floor = np.zeros(n_deadlines)
    floor[: min(inside.size, n_deadlines)] = np.sort(inside)[::-1][:n_deadlines]
    figures = us_percentiles(floor, PERCENTILES)
    figures["beyond_period_pct"] = float(np.mean(floor > period) * 100.0)
    return {"policy": how, "seconds": wall,
            "gaps_over_100us_per_s": float(np.sum(length > 100e-6) / wall) if wall else 0.0,
            "gaps_over_period_per_s": float(np.sum(length > period) / wall) if wall else 0.0,
            "host_gaps_over_period_per_s": (float(np.sum(away & (length > period)) / wall)
                                            if wall else 0.0),
            "longest_gap_us": float(length.max() * 1e6) if length.size else 0.0,
            "longest_host_gap_us": float(length[away].max() * 1e6) if away.any() else 0.0,
            "time_in_gaps_pct": float(length.sum() / wall * 100.0) if wall else 0.0,
            "host_share_of_gap_time_pct": (float(length[away].sum() / length.sum() * 100.0)
                                           if length.size else 0.0),
            "floor_us": figures}


def _probe_core() -> str:
    """Pins the calling thread (a fresh one: _in_thread) to the last usable core; says where."""
    try:
        core = max(os.sched_getaffinity(0))
        return f"normal priority, CPU {core}"
    except (AttributeError, OSError, ValueError):
        return "normal priority, any core"


def _pinned_probe(seconds: float) -> np.ndarray:
    try:
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
    except (AttributeError, OSError, ValueError):
        pass
    return _host_probe(seconds)


def _granted_slice() -> int | None:
    """The time slice the scheduler's thread gets (None: the kernel took no request)."""
    return _in_thread(lambda: time_slice_ns() if short_slice() else None)


def _lead_figures(used: list[float], clock: MonotonicClock) -> dict:
    """The lead the loop's waits used (us): learned (``spin_s = "auto"``) or fixed."""
    x = np.asarray(used) * 1e6 if used else np.zeros(1)
    return {"learned": clock.wake_lead is not None, "p50": float(np.median(x)),
            "p99": float(np.percentile(x, 99)), "max": float(x.max()),
            "settled": clock.lead_s * 1e6}


def _late_figures(late: np.ndarray, period: float) -> dict:
    out = us_percentiles(late, PERCENTILES)
    # the deadlines a host stall put beyond a whole period: where the p99 of a shared host lies
    out["beyond_period_pct"] = float(np.mean(late > period) * 100.0)
    return out


# -- offline simulation ------------------------------------------------------------------------
