"""The figures of ``eha-hil bench``, measured one after the other in one process.

Absolute figures on a shared machine move by tens of percent from one minute to the next; what
is compared (the fast codec against cantools, our scheduler against the naive loop) is measured
side by side in the same run, and the machine's load at the start is part of the result.

- ``cycle_us``: the gateway cycle (drain, decode, E2E and sample checks, supervisor and its
  model, observer, controller, encode, send; the record after it is not in it) as the gateway
  times it itself, over a lock-step run on the virtual bus.
- ``cycle_parts_us``: pieces of that cycle alone, each the median of many calls, next to what
  they replace (cantools' CRC, strict encode and decode) and the controller step (ESO and
  backstepping, ``eha_hil.control``) alone.
- ``lateness_us``: 1 kHz loops doing nothing, how late each wakes: ``naive`` (``time.sleep`` to
  absolute deadlines, default timer slack and time slice), ``ours``
  (:func:`~eha_hil.timing.scheduler.run_fixed_rate` with the clock settings ``run`` uses: 1 ns timer
  slack, 0.1 ms time slice, the wake-up lead of ``timing.spin_s``, by default learned from its
  own oversleeps and spun out: its CPU share beside), ``ours_rt`` (the same under SCHED_FIFO,
  pinned to the last core, spinning the last ``RT_SPIN_S``; null where the kernel refuses
  SCHED_FIFO), taking turns in slices of ``SLICE_S`` so that all three see the same load
  (:func:`lateness`). ``ours`` and ``ours_rt`` hold the CPU latency request ``run`` holds
  (:mod:`eha_hil.timing.cpu_latency`) in their slices, the others run with it released; ``host``
  and ``host_held`` probe the host's own stalls without and with it.
- ``lockstep_x_realtime``, ``simulate_x_realtime``: simulated seconds per wall second.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

from eha_hil.bench.cycle import cycle_parts, lockstep, realtime_cycle, simulate_speed
from eha_hil.bench.lateness import PERCENTILES, lateness
from eha_hil.bench.machine import machine
from eha_hil.gateway.config import GatewayConfig
from eha_hil.schemas import schema_id
from eha_hil.timing.cpu_latency import MAX_US

ABOUT = {
    "cycle_us": "gateway cycle as the gateway times it (drain .. send; the record after it is "
                "not in it), lock-step run on the virtual bus; p50/p99 over n cycles",
    "cycle_us_realtime": "the same cycle timed the same way in a real-time demo (the drive in a "
                         "process of its own, socket-pair bus, SCHED_FIFO where granted: "
                         "realtime_gateway_priority), its cycles up to a fault, each of "
                         "which starts after a sleep; realtime_faults: the faults of that "
                         "run, realtime_missed_cycles: the deadlines it missed (a deadline "
                         "missed has no cycle); null where the demo did not run "
                         "(realtime_error: why)",
    "cycle_parts_us": "median time of one call of each piece alone, next to the cantools call "
                      "it replaces; virtual_bus_send_and_drain: python-can's send and recv(0), "
                      "*_busio: the gateway's (BusIO's direct path on the virtual bus); "
                      "control_step_*: the observer and control law alone",
    "lateness_us": "1 kHz loop doing nothing, wake-up minus deadline per deadline: naive = "
                   "time.sleep to absolute deadlines; ours = eha_hil.timing.scheduler with the "
                   "settings run uses (settings: timer slack, time slice, the wake-up lead of "
                   "timing.spin_s, by default learned from its own oversleeps: lead_us, the "
                   "lead its waits used, and where it settled; the CPU latency request held); "
                   "ours_rt = the same with SCHED_FIFO, one core and a fixed spin "
                   "(null where refused); ours_spin = ours spinning a fixed 100 us before "
                   "each deadline at normal priority, the request released; ours_released = "
                   "ours (its lead learned as well) with the request released, what the "
                   "request buys side by side; cpu_share_pct: CPU time of the loop's thread "
                   "over its wall time (a spin is CPU time); a deadline ours skipped counts as "
                   "late as the "
                   "wake-up; the loops take turns in slices (settings.slices_each), so that "
                   "each sees the same load; beyond_period_pct: deadlines more than a period "
                   "late; cpu_latency: per loop, whether its slices held the PM QoS CPU "
                   "latency request run holds ([timing] cpu_latency_us on "
                   "/dev/cpu_dma_latency: ours, ours_rt and host_held do, the others run with "
                   "it released), in how many slices the kernel granted it, and the values in "
                   "force at the start and end of its slices (system-wide, any process's: "
                   "2000000000 = no request in force); host, host_held: the stalls of a "
                   "thread that never sleeps (normal priority, the core of ours_rt), in the "
                   "same turns, without and with the request: gaps per second, those the "
                   "virtual CPU was away (charged to the thread: the hypervisor's, not the "
                   "guest's scheduler's) and their share of gap time, and floor_us, the "
                   "lateness the host's gaps alone give a loop that is never late on its own: "
                   "a loop's percentile at or below the floor's lies in the host's stalls",
    "lockstep_x_realtime": "simulated seconds per wall second of a lock-step run, start-up "
                           "(schema, stability check) included",
    "simulate_x_realtime": "simulated seconds per wall second of eha-hil simulate (see "
                           "simulate_case)",
    "plant_kernel": "the plant integration of both: numba-compiled, or pure Python where numba "
                    "is not installed (pip install 'eha-hil[fast]') or EHA_HIL_PURE_PYTHON=1",
    "ratios": "the comparisons side by side, from the figures of this run; lateness at p90 "
              "and p95 beside p99: the percentiles a host's stalls (lateness_us.host) leave "
              "to the scheduler",
    "machine": "where and under what load this ran: absolute figures move with the load; "
               "interpreter_reference_us: the median time of a fixed piece of plain Python "
               "(none of this project's code) at the start: the interpreter's speed on this "
               "host, small enough for the first-level caches (it does not scale the cycle); "
               "interpreter: its executable, libpython linked in ('static') or the shared "
               "library mapped, and the speed options its build recorded (Debian's python3 "
               "records none but is built with PGO and LTO)",
}


def run_bench(gw_cfg: GatewayConfig, quick: bool, progress: Callable[[str], None],
              scale: float = 1.0) -> dict:
    """Every figure; ``scale`` shortens every run (the tests' 0.05)."""
    out: dict = {"schema": schema_id("bench"), "quick": quick, "machine": machine()}
    wall0 = time.perf_counter()
    progress("gateway cycle, lock-step on the virtual bus")
    out.update(lockstep(gw_cfg, (5.0 if quick else 10.0) * scale))
    progress("the same cycle in real time: the demo, its drive in a process of its own")
    out.update(realtime_cycle(gw_cfg, (3.0 if quick else 5.0) * scale))
    progress("pieces of the cycle alone")
    out["cycle_parts_us"] = cycle_parts(gw_cfg, max(20, int((5000 if quick else 20000) * scale)))
    progress("1 kHz loop lateness: naive, ours, ours_rt, ours_spin, ours_released; the host's "
             "own stalls")
    out["lateness_us"] = lateness(gw_cfg, (3.0 if quick else 10.0) * scale)
    progress("offline simulation")
    out.update(simulate_speed((5.0 if quick else 10.0) * scale))
    try:
        out["machine"]["load_average_at_end"] = list(os.getloadavg())
    except OSError:
        pass
    out["wall_time_s"] = time.perf_counter() - wall0
    out["ratios"] = ratios(out)
    out["about"] = ABOUT
    return out


def _request_line(requests: dict) -> str:
    """Who held the CPU latency request and what was in force in each loop's slices."""
    def value(v):
        return "?" if v is None else "none" if v >= MAX_US else f"{v}"

    held_by = [k for k, v in requests.items() if v["held"]]
    first = requests[held_by[0]] if held_by else None
    head = ("held by none" if first is None else
            f"{first['requested_us']} us held by {', '.join(held_by)}, granted in "
            f"{sum(requests[k]['granted_slices'] for k in held_by)} of "
            f"{sum(requests[k]['slices'] for k in held_by)} slices"
            + (f": {first['refused']}" if first["refused"] else ""))
    return head + "; in force (us): " + ", ".join(
        f"{k} {'/'.join(map(value, v['in_force_us']))}" for k, v in requests.items())


def ratios(r: dict) -> dict:
    parts, lat = r["cycle_parts_us"], r["lateness_us"]
    step = next(v for k, v in parts.items() if k.startswith("control_step"))
    return {
        "crc_cantools_over_table": parts["crc_cantools"] / parts["crc_table"],
        "encode_cantools_over_ours": parts["encode_command_cantools_strict"]
        / parts["encode_command"],
        "decode_cantools_over_ours": parts["decode_encoder_cantools"] / parts["decode_encoder"],
        "control_step_share_of_cycle": step / r["cycle_us"]["p50"],
        "cycle_p50_realtime_over_lockstep": (
            None if r["cycle_us_realtime"] is None
            else r["cycle_us_realtime"]["p50"] / r["cycle_us"]["p50"]),
        **{f"lateness_p{q}_{name}_over_naive": (None if lat[name] is None else
                                               lat[name][f"p{q}"] / lat["naive"][f"p{q}"])
           for q in PERCENTILES[1:] for name in ("ours", "ours_rt", "ours_spin")},
        **{f"lateness_p{q}_ours_over_ours_released": (lat["ours"][f"p{q}"]
                                                      / lat["ours_released"][f"p{q}"])
           for q in PERCENTILES},
    }


def _realtime_line(r: dict, ratio: float | None) -> str:
    rt = r["cycle_us_realtime"]
    if r["realtime_error"] is not None:
        return f"it did not run: {r['realtime_error']})"
    head = f"{r['realtime_gateway_priority']}; {r['realtime_faults']} faults)"
    if rt is None:
        return f"{head}: no cycle before the first fault"
    return (f"{head}: p50 {rt['p50']:.1f} us, p99 {rt['p99']:.1f} us, x{ratio:.2f} the "
            f"lock-step p50")


def _interpreter_line(build: dict) -> str:
    lib = build["libpython"]
    linked = ("libpython linked in" if lib == "static" else
              "libpython not known" if lib is None else f"libpython shared ({lib})")
    options = " ".join(build["speed_options_recorded"]) or "no speed options recorded"
    # shared and nothing recorded: pyenv's or a plain ./configure's build (a distribution's
    # PGO/LTO executable links libpython in)
    hint = ("; likely a build without PGO and LTO, slower on plain Python (README, \"Which "
            "interpreter\")" if lib not in ("static", None)
            and not build["speed_options_recorded"] else "")
    return f"{build['executable']}, {linked}, {options}{hint}"


def report(r: dict) -> str:
    m, c, lat, p, q = r["machine"], r["cycle_us"], r["lateness_us"], r["cycle_parts_us"], \
        r["ratios"]
    load = m["load_average_at_start"]
    lines = [
        f"machine: {m['cores']} cores ({m['cores_usable']} usable), load average at start "
        f"{' '.join(f'{x:.2f}' for x in load) if load else 'n/a'}, Python {m['python']}"
        + ("  [--quick]" if r["quick"] else ""),
        f"  interpreter reference (a fixed piece of plain Python: the interpreter's speed at "
        f"the start): {m['interpreter_reference_us']:.0f} us",
        f"  interpreter: {_interpreter_line(m['interpreter'])}",
        "",
        f"gateway cycle (lock-step, virtual bus): p50 {c['p50']:.1f} us, p99 {c['p99']:.1f} us "
        f"over {c['n']} cycles",
        "  in real time (the demo, its drive in a process of its own; "
        + _realtime_line(r, q["cycle_p50_realtime_over_lockstep"]),
        "  pieces alone (median of one call):",
    ]
    for k, v in p.items():
        lines.append(f"    {k:34s} {v:7.2f} us")
    lines += [
        f"  cantools/ours: CRC x{q['crc_cantools_over_table']:.1f}, encode "
        f"x{q['encode_cantools_over_ours']:.1f}, decode x{q['decode_cantools_over_ours']:.1f}; "
        f"control step = {q['control_step_share_of_cycle'] * 100:.0f} % of the cycle",
        "",
        f"1 kHz loop lateness, {lat['settings']['seconds_each']:g} s each in "
        f"{lat['settings']['slices_each']} turns (us; % of deadlines beyond a period):",
    ]
    lines.append("                 p50      p90      p95      p99      max  beyond     CPU")
    for k in ("naive", "ours", "ours_rt", "ours_spin", "ours_released"):
        v = lat[k]
        lines.append(f"    {k:13s}" + ("null: " + lat["settings"]["ours_rt"] if v is None else
                                       " ".join(f"{v[f'p{p}']:8.1f}" for p in PERCENTILES)
                                       + f" {v['max']:8.1f} {v['beyond_period_pct']:6.2f} %"
                                       + f" {v['cpu_share_pct']:5.1f} %"))
    for name in ("host", "host_held"):
        f = lat[name]["floor_us"]
        lines.append(f"    {name:13s}" + " ".join(f"{f[f'p{p}']:8.1f}" for p in PERCENTILES)
                     + f" {f['max']:8.1f} {f['beyond_period_pct']:6.2f} %   (the floor its "
                       f"stalls leave)")
    lead = lat["ours"]["lead_us"]
    lines += [
        f"  ours: timing.spin_s = {lat['settings']['ours_spin_s']!r}, the lead of its waits "
        f"{'learned' if lead['learned'] else 'fixed'}: p50 {lead['p50']:.1f} us, max "
        f"{lead['max']:.1f} us, settled at {lead['settled']:.1f} us; CPU: the loop's thread "
        f"(its spin, mostly)",
        f"  ours_rt: {lat['settings']['ours_rt']}; ours_spin: the last "
        f"{lat['settings']['ours_spin_spin_s'] * 1e6:.0f} us spun, fixed",
        "  CPU latency request (" + _request_line(lat["cpu_latency"]) + ")",
    ]
    for name in ("host", "host_held"):
        h = lat[name]
        lines.append(
            f"  {name} ({h['policy']}): {h['gaps_over_100us_per_s']:.1f} gaps > 100 us and "
            f"{h['gaps_over_period_per_s']:.1f} > a period per second, longest "
            f"{h['longest_gap_us']:.0f} us; the virtual CPU away in "
            f"{h['host_share_of_gap_time_pct']:.0f} % of the gap time "
            f"({h['host_gaps_over_period_per_s']:.1f} gaps > a period per second, longest "
            f"{h['longest_host_gap_us']:.0f} us)")
    lines += [
        "  ours/naive at p90 / p95 / p99 = " + " / ".join(
            f"{q[f'lateness_p{p}_ours_over_naive']:.2f}" for p in PERCENTILES[1:])
        + ("" if q["lateness_p99_ours_rt_over_naive"] is None else
           "; ours_rt/naive = " + " / ".join(
               f"{q[f'lateness_p{p}_ours_rt_over_naive']:.2f}" for p in PERCENTILES[1:]))
        + "; ours_spin/naive = " + " / ".join(
            f"{q[f'lateness_p{p}_ours_spin_over_naive']:.2f}" for p in PERCENTILES[1:]),
        "  ours/ours_released at p50 / p90 / p95 / p99 (what the CPU latency request buys) = "
        + " / ".join(f"{q[f'lateness_p{p}_ours_over_ours_released']:.2f}" for p in PERCENTILES),
        "",
        f"lock-step x{r['lockstep_x_realtime']:.1f} real time; simulate "
        f"x{r['simulate_x_realtime']:.1f} real time ({r['simulate_case']})",
        f"bench took {r['wall_time_s']:.0f} s",
    ]
    return "\n".join(lines) + "\n"
