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
  (:func:`~eha_hil.scheduler.run_fixed_rate` with the clock settings ``run`` uses: 1 ns timer
  slack, 0.1 ms time slice), ``ours_rt`` (the same under SCHED_FIFO, pinned to the last core,
  spinning the last ``RT_SPIN_S``; null where the kernel refuses SCHED_FIFO), taking turns in
  slices of ``SLICE_S`` so that all three see the same load (:func:`lateness`).
- ``lockstep_x_realtime``, ``simulate_x_realtime``: simulated seconds per wall second.
"""

from __future__ import annotations

import os
import platform
import statistics
import threading
import time
from collections.abc import Callable

import numpy as np

from eha_hil import realtime
from eha_hil.clock import MonotonicClock
from eha_hil.gateway import GatewayConfig
from eha_hil.scheduler import run_fixed_rate, short_slice, time_slice_ns, timer_slack_ns

RT_PRIORITY = 50
RT_SPIN_S = 0.0002
SLICE_S = 0.25           # the lateness loops take turns in slices this long


def machine() -> dict:
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = None
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {"cores": os.cpu_count(), "cores_usable": usable, "load_average_at_start": load,
            "python": platform.python_version(), "implementation": platform.python_implementation(),
            "platform": platform.platform(), "timer_slack_ns_default": timer_slack_ns()}


def _us(x: np.ndarray) -> dict:
    x = np.asarray(x) * 1e6
    return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)),
            "max": float(np.max(x)), "n": int(x.size)}


# -- the gateway cycle -------------------------------------------------------------------------
def lockstep(gw_cfg: GatewayConfig, duration: float) -> dict:
    from eha_hil.runner import run_lockstep
    from sim_target.node import DriveConfig
    from sim_target.plant import PlantConfig, load_kernel

    # numba's one-off start in a process is not the speed of a run: paid before the clock
    # starts, as the imports are
    load_kernel(PlantConfig.preset("realistic"))
    r = run_lockstep(gw_cfg, PlantConfig.preset("realistic"),
                     DriveConfig(period_s=gw_cfg.timing.period), duration)
    s = r.summary()
    cycle = _us(r.rows["compute"])
    del cycle["max"]
    return {"cycle_us": cycle, "lockstep_x_realtime": duration / r.wall_time_s,
            "lockstep_rms_error_m": s["rms_error_m"], "lockstep_faults": len(s["fault_events"])}


def _median_call_us(fn: Callable[[], object], n: int) -> float:
    """Median over batches of the time of one call."""
    batch = max(1, n // 20)
    times = []
    for _ in range(20):
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        times.append((time.perf_counter() - t0) / batch)
    return statistics.median(times) * 1e6


def cycle_parts(gw_cfg: GatewayConfig, n: int) -> dict:
    """The cycle's pieces alone, next to the cantools calls they replace."""
    import math

    import can
    from cantools.autosar import compute_profile2_crc

    from eha_hil.control.factory import make_controller
    from eha_hil.control.gains import preset_for
    from eha_hil.control.references import RefSample
    from eha_hil.protocol import Protocol, load_schema

    proto = Protocol(load_schema())
    cmd, enc = proto.speed_cmd, proto.encoder
    values = {"Enable": 1, "MotorSpeedCmd": 12.345, "GwCycle": 77}
    data = enc.encode({"EncoderStatus": 0, "Position": 0.0123, "SampleTime": 1234,
                       "SampleSeq": 5}, 4)
    data_id = enc.spec.data_ids[4]

    def cantools_encode():
        p = bytearray(cmd.message.encode({**values, "E2E_CRC": 0, "E2E_Counter": 3},
                                         strict=True))
        p[0] = compute_profile2_crc(p, cmd.spec.data_ids[3])
        return p

    def cantools_decode():
        if compute_profile2_crc(data, data_id) == data[0]:
            return enc.message.decode(data, decode_choices=False)

    # the controller as the gateway makes it
    ctl = make_controller(gw_cfg.controller, preset_for(gw_cfg.gains, gw_cfg.timing.rate_hz),
                          gw_cfg.timing.rate_hz, gw_cfg.plant.g0, gw_cfg.command_limits(),
                          gw_cfg.timing.transport_delay_s)
    ctl.reset(0.0, 0.0)
    ts = gw_cfg.timing.period
    state = {"k": 0}

    def control_step():
        k = state["k"] = state["k"] + 1
        t = k * ts
        w = 2 * math.pi * 0.5
        ref = RefSample(0.01 * math.sin(w * t), 0.01 * w * math.cos(w * t),
                        -0.01 * w * w * math.sin(w * t), -0.01 * w ** 3 * math.cos(w * t))
        return ctl.step(0.01 * math.sin(w * (t - ts)), ref, 0.0005)

    channel = f"eha-bench-{os.getpid()}"
    with can.Bus(interface="virtual", channel=channel) as a, \
            can.Bus(interface="virtual", channel=channel) as b:
        frame = cmd.frame(values)

        def send_and_drain():
            a.send(frame)
            while b.recv(0.0) is not None:
                pass

        parts = {
            "crc_table": _median_call_us(lambda: enc.crc(data, 4), n),
            "crc_cantools": _median_call_us(lambda: compute_profile2_crc(data, data_id), n),
            "encode_command": _median_call_us(lambda: cmd.frame(values), n),
            "encode_command_cantools_strict": _median_call_us(cantools_encode, n),
            "decode_encoder": _median_call_us(lambda: enc.decode(data), n),
            "decode_encoder_cantools": _median_call_us(cantools_decode, n),
            "virtual_bus_send_and_drain": _median_call_us(send_and_drain, n),
            f"control_step_{gw_cfg.controller}": _median_call_us(control_step, n),
        }
    return parts


# -- lateness of a 1 kHz loop ------------------------------------------------------------------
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


def _ours_loop(period: float, n: int, t0: float, spin_s: float) -> np.ndarray:
    """The project's scheduler. Lateness per deadline, as for the naive loop: a deadline the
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

    clock = MonotonicClock(spin_s)
    run_fixed_rate(clock, period, cycle, threading.Event(), cycles=n, t0=t0)
    return late[: i["k"]]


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
    whole seconds each, the same two loops gave p99 ratios from 0.2 to 4.7 (the ratio 1.96 the
    bench printed twice was of that kind); in turn, each loop sees the same bursts."""
    period = gw_cfg.timing.period
    n = int(round(seconds / period))
    slices = max(1, int(round(seconds / SLICE_S)))
    sizes = [n // slices + (i < n % slices) for i in range(slices)]
    spin = gw_cfg.timing.spin_s

    def naive(k):
        return _naive_loop(period, k, time.monotonic() + 0.01)

    def ours(k):
        return _ours_loop(period, k, time.monotonic() + 0.01, spin)

    def ours_rt(k):
        return _realtime(lambda: _ours_loop(period, k, time.monotonic() + 0.01, RT_SPIN_S))

    got: dict[str, list[np.ndarray]] = {"naive": [], "ours": [], "ours_rt": []}
    how, order = "", ["naive", "ours", "ours_rt"]
    for i, k in enumerate(sizes):
        for name in order[i % 3:] + order[:i % 3]:
            if name == "naive":
                got[name].append(_in_thread(lambda: naive(k)))
            elif name == "ours":
                got[name].append(_in_thread(lambda: ours(k)))
            elif i == 0 or got["ours_rt"]:           # once refused, not asked again
                late, how = _in_thread(lambda: ours_rt(k))
                if late is not None:
                    got[name].append(late)
    out = {name: _late_figures(np.concatenate(v), period) if v else None
           for name, v in got.items()}
    out["settings"] = {"rate_hz": gw_cfg.timing.rate_hz, "seconds_each": seconds,
                       "slices_each": slices, "slice_s": seconds / slices,
                       "ours_spin_s": spin, "ours_timer_slack_ns": 1,
                       "ours_time_slice_ns": _granted_slice(), "ours_rt": how}
    return out


def _granted_slice() -> int | None:
    """The time slice the scheduler's thread gets (None: the kernel took no request)."""
    return _in_thread(lambda: time_slice_ns() if short_slice() else None)


def _late_figures(late: np.ndarray, period: float) -> dict:
    out = _us(late)
    # the deadlines a host stall put beyond a whole period: where the p99 of a shared host lies
    out["beyond_period_pct"] = float(np.mean(late > period) * 100.0)
    return out


# -- offline simulation ------------------------------------------------------------------------
def simulate_speed(duration: float) -> dict:
    from eha_hil.simulation import SimulationConfig, simulate
    from sim_target.plant import EHAPlant, PlantConfig

    cfg = SimulationConfig(scenario="sine", rate_hz=1000.0, duration=duration,
                           plant=PlantConfig.preset("realistic"))
    t0 = time.perf_counter()
    r = simulate(cfg)
    wall = time.perf_counter() - t0
    return {"simulate_x_realtime": duration / wall,
            "simulate_case": "sine, 1 kHz ESO, realistic plant at 10 kHz",
            "simulate_rms_error_m": r.summary()["rms_error_m"],
            "plant_kernel": "numba" if EHAPlant(cfg.plant).compiled else "python"}


ABOUT = {
    "cycle_us": "gateway cycle as the gateway times it (drain .. send; the record after it is "
                "not in it), lock-step run on the virtual bus; p50/p99 over n cycles",
    "cycle_parts_us": "median time of one call of each piece alone, next to the cantools call "
                      "it replaces; control_step_*: the observer and control law alone",
    "lateness_us": "1 kHz loop doing nothing, wake-up minus deadline per deadline: naive = "
                   "time.sleep to absolute deadlines; ours = eha_hil.scheduler with the "
                   "settings run uses (settings: timer slack, time slice); ours_rt = the same "
                   "with SCHED_FIFO, one core and spin "
                   "(null where refused); a deadline ours skipped counts as late as the wake-up; "
                   "the three take turns in slices (settings.slices_each), so that each sees "
                   "the same load; beyond_period_pct: deadlines more than a period late",
    "lockstep_x_realtime": "simulated seconds per wall second of a lock-step run, start-up "
                           "(schema, stability check) included",
    "simulate_x_realtime": "simulated seconds per wall second of eha-hil simulate (see "
                           "simulate_case)",
    "plant_kernel": "the plant integration of both: numba-compiled, or pure Python where numba "
                    "is not installed (pip install 'eha-hil[fast]') or EHA_HIL_PURE_PYTHON=1",
    "ratios": "the comparisons side by side, from the figures of this run",
    "machine": "where and under what load this ran: absolute figures move with the load",
}


def run_bench(gw_cfg: GatewayConfig, quick: bool, progress: Callable[[str], None],
              scale: float = 1.0) -> dict:
    """Every figure; ``scale`` shortens every run (the tests' 0.05)."""
    out: dict = {"quick": quick, "machine": machine()}
    wall0 = time.perf_counter()
    progress("gateway cycle, lock-step on the virtual bus")
    out.update(lockstep(gw_cfg, (5.0 if quick else 10.0) * scale))
    progress("pieces of the cycle alone")
    out["cycle_parts_us"] = cycle_parts(gw_cfg, max(20, int((5000 if quick else 20000) * scale)))
    progress("1 kHz loop lateness: naive, ours, ours_rt")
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


def ratios(r: dict) -> dict:
    parts, lat = r["cycle_parts_us"], r["lateness_us"]
    step = next(v for k, v in parts.items() if k.startswith("control_step"))
    return {
        "crc_cantools_over_table": parts["crc_cantools"] / parts["crc_table"],
        "encode_cantools_over_ours": parts["encode_command_cantools_strict"]
        / parts["encode_command"],
        "decode_cantools_over_ours": parts["decode_encoder_cantools"] / parts["decode_encoder"],
        "control_step_share_of_cycle": step / r["cycle_us"]["p50"],
        "lateness_p99_ours_over_naive": lat["ours"]["p99"] / lat["naive"]["p99"],
        "lateness_p99_ours_rt_over_naive": (None if lat["ours_rt"] is None
                                            else lat["ours_rt"]["p99"] / lat["naive"]["p99"]),
    }


def report(r: dict) -> str:
    m, c, lat, p, q = r["machine"], r["cycle_us"], r["lateness_us"], r["cycle_parts_us"], \
        r["ratios"]
    load = m["load_average_at_start"]
    lines = [
        f"machine: {m['cores']} cores ({m['cores_usable']} usable), load average at start "
        f"{' '.join(f'{x:.2f}' for x in load) if load else 'n/a'}, Python {m['python']}"
        + ("  [--quick]" if r["quick"] else ""),
        "",
        f"gateway cycle (lock-step, virtual bus): p50 {c['p50']:.1f} us, p99 {c['p99']:.1f} us "
        f"over {c['n']} cycles",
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
        f"{lat['settings']['slices_each']} turns (p50 / p99 / max us, % beyond a period):",
    ]
    for k in ("naive", "ours", "ours_rt"):
        v = lat[k]
        lines.append(f"    {k:8s} " + ("null: " + lat["settings"]["ours_rt"] if v is None else
                                       f"{v['p50']:8.1f} {v['p99']:8.1f} {v['max']:8.1f} "
                                       f"{v['beyond_period_pct']:6.2f} %"))
    lines += [
        f"  ours_rt: {lat['settings']['ours_rt']}",
        f"  p99 ours/naive = {q['lateness_p99_ours_over_naive']:.2f}"
        + ("" if q["lateness_p99_ours_rt_over_naive"] is None else
           f", ours_rt/naive = {q['lateness_p99_ours_rt_over_naive']:.2f}"),
        "",
        f"lock-step x{r['lockstep_x_realtime']:.1f} real time; simulate "
        f"x{r['simulate_x_realtime']:.1f} real time ({r['simulate_case']})",
        f"bench took {r['wall_time_s']:.0f} s",
    ]
    return "\n".join(lines) + "\n"
