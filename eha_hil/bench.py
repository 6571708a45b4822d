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
  slack, 0.1 ms time slice, the wake-up lead of ``timing.spin_s``, by default learned from its
  own oversleeps and spun out: its CPU share beside), ``ours_rt`` (the same under SCHED_FIFO,
  pinned to the last core, spinning the last ``RT_SPIN_S``; null where the kernel refuses
  SCHED_FIFO), taking turns in slices of ``SLICE_S`` so that all three see the same load
  (:func:`lateness`). ``ours`` and
  ``ours_rt`` hold the CPU latency request ``run`` holds (:mod:`eha_hil.cpu_latency`) in their
  slices, the others run with it released; ``host`` and ``host_held`` probe the host's own
  stalls without and with it.
- ``lockstep_x_realtime``, ``simulate_x_realtime``: simulated seconds per wall second.
"""

from __future__ import annotations

import contextlib
import math
import os
import platform
import statistics
import sys
import threading
import time
from collections.abc import Callable, Iterator

import numpy as np

from eha_hil import realtime
from eha_hil.clock import MonotonicClock
from eha_hil.cpu_latency import MAX_US, NO_REQUEST, held, in_force_us
from eha_hil.gateway import GatewayConfig
from eha_hil.scheduler import run_fixed_rate, short_slice, time_slice_ns, timer_slack_ns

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


class _Axis:
    __slots__ = ("x", "v")

    def __init__(self) -> None:
        self.x = self.v = 0.0

    def step(self, u: float, h: float) -> float:
        self.v += h * (u - 0.1 * self.v)
        self.x += h * self.v
        return self.x


def _interpreter_workload(n: int = 500) -> float:
    """A fixed piece of plain Python of the kind a cycle is made of (a method call, slot
    reads and writes, float arithmetic, a tuple made and unpacked, a dict read, a libm call),
    none of it this project's code: its time is the machine's, whatever the commit."""
    axis, table, acc = _Axis(), {"gain": 0.5, "bias": 0.01}, 0.0
    tanh = math.tanh
    for k in range(n):
        x = axis.step(table["gain"] * tanh(0.001 * k) + table["bias"], 1e-3)
        a, b = (x * 2.0, x - acc)
        acc += a * 1e-6 - b * 1e-9
    return acc


def interpreter_reference_us(repeats: int = 31) -> float:
    """Median time of :func:`_interpreter_workload`: how fast the interpreter runs on this host
    at the start of the bench. Its working set fits the first-level caches, the cycle's does
    not: on one shared host it moved 227-365 us over a day while the cycle stayed at 60-64 us,
    so it tells a slow host from a busy one, not the cycle's time on another."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _interpreter_workload()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


# The configure options that make an interpreter fast on plain Python, where its build recorded
# them. Debian's and Ubuntu's python3 have both without recording them (Debian's changelog:
# "Don't propagate lto flags to the _sysconfigdata module"); pyenv's default build has neither.
SPEED_OPTIONS = ("--enable-optimizations", "--with-lto")


def interpreter_build(maps: str = "/proc/self/maps") -> dict:
    """Which interpreter ran, as far as it can tell: its executable, whether libpython is
    linked into it or a shared library (what the process has mapped, not what the build
    recorded: Debian records ``--enable-shared`` for its static executable too; None where
    ``maps`` cannot be read), and the speed options its build recorded. Why it matters:
    docs/speed.md, ninth round."""
    import sysconfig

    try:
        with open(maps) as fh:
            libpython = _mapped_libpython(fh)
    except OSError:
        libpython = None
    configured = sysconfig.get_config_var("CONFIG_ARGS") or ""
    return {"executable": os.path.realpath(sys.executable), "libpython": libpython,
            "speed_options_recorded": [o for o in SPEED_OPTIONS if o in configured]}


def _mapped_libpython(lines) -> str:
    """The shared libpython among the mappings of ``/proc/PID/maps`` lines, or "static"."""
    for line in lines:
        fields = line.split(maxsplit=5)   # address perms offset dev inode [path]
        if len(fields) == 6:
            path = fields[5].rstrip("\n").removesuffix(" (deleted)")
            if os.path.basename(path).startswith("libpython"):
                return path
    return "static"


def machine() -> dict:
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = None
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    try:
        with open("/sys/devices/system/cpu/cpuidle/current_driver") as fh:
            cpuidle = fh.read().strip()
    except OSError:
        cpuidle = None
    return {"cores": os.cpu_count(), "cores_usable": usable, "load_average_at_start": load,
            "python": platform.python_version(), "implementation": platform.python_implementation(),
            "platform": platform.platform(), "timer_slack_ns_default": timer_slack_ns(),
            "cpuidle_driver": cpuidle, "cpu_latency_in_force_us_at_start": in_force_us(),
            "interpreter": interpreter_build(),
            "interpreter_reference_us": interpreter_reference_us()}


def _cycle_us(compute: np.ndarray) -> dict:
    """A cycle's figures: p50, p99 (us) and n; no max, which one host stall decides."""
    out = _us(compute)
    del out["max"]
    return out


def _us(x: np.ndarray, percentiles=(50, 99)) -> dict:
    x = np.asarray(x) * 1e6
    return {**{f"p{q}": float(np.percentile(x, q)) for q in percentiles},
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
    return {"cycle_us": _cycle_us(r.rows["compute"]),
            "lockstep_x_realtime": duration / r.wall_time_s,
            "lockstep_rms_error_m": s["rms_error_m"], "lockstep_faults": len(s["fault_events"])}


def realtime_cycle(gw_cfg: GatewayConfig, duration: float) -> dict:
    """The same cycle in real time: the demo as ``eha-hil demo`` runs it (the drive in a
    process of its own over the socket-pair bus, both on their own clocks, SCHED_FIFO where
    granted), its cycles up to a fault timed as the lock-step ones are. In lock-step each cycle
    follows the drive's work in the same process; here it follows a sleep, its frames come
    through the socket-pair bus, and the drive's process shares its core (what each costs:
    ``python tools/realtime_cycle.py``). A demo that cannot run gives null and the reason: the
    other figures stand without it."""
    from eha_hil.realtime_demo import run_realtime_demo
    from sim_target.node import DriveConfig
    from sim_target.plant import PlantConfig

    try:
        r = run_realtime_demo(gw_cfg, PlantConfig.preset("realistic"),
                              DriveConfig(period_s=gw_cfg.timing.period), duration,
                              spin_s=gw_cfg.timing.spin_s)
    except Exception as err:    # noqa: BLE001 (any failure of the demo: reported, not raised)
        return {"cycle_us_realtime": None, "realtime_faults": None,
                "realtime_gateway_priority": None, "realtime_error": f"{err}"}
    s = r.summary()
    compute = r.rows["compute"]
    if r.gateway.fault_events:    # a faulted gateway's cycles no longer control
        compute = compute[r.rows["t"] < r.gateway.fault_events[0].t]
    return {"cycle_us_realtime": _cycle_us(compute) if compute.size else None,
            "realtime_faults": len(s["fault_events"]),
            "realtime_gateway_priority": s["timing"]["gateway_priority"], "realtime_error": None}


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

    from eha_hil.busio import BusIO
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

        io_a, io_b = BusIO(a), BusIO(b)

        def send_and_drain_busio():
            io_a.send(frame)
            io_b.drain()

        parts = {
            "crc_table": _median_call_us(lambda: enc.crc(data, 4), n),
            "crc_cantools": _median_call_us(lambda: compute_profile2_crc(data, data_id), n),
            "encode_command": _median_call_us(lambda: cmd.frame(values), n),
            "encode_command_cantools_strict": _median_call_us(cantools_encode, n),
            "decode_encoder": _median_call_us(lambda: enc.decode(data), n),
            "decode_encoder_cantools": _median_call_us(cantools_decode, n),
            "virtual_bus_send_and_drain": _median_call_us(send_and_drain, n),
            "virtual_bus_send_and_drain_busio": _median_call_us(send_and_drain_busio, n),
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
    the wall clock and on the thread's own CPU clock, every gap longer than ``PROBE_GAP_S`` as (start, end, CPU time
    the thread was charged over it) in seconds.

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
    whole seconds each, the same two loops gave p99 ratios from 0.2 to 4.7 (the ratio 1.96 the
    bench printed twice was of that kind); in turn, each loop sees the same bursts."""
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
    """The CPU latency request of one loop's slices: held (``eha_hil.cpu_latency.held``, as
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
    figures = _us(floor, PERCENTILES)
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
    out = _us(late, PERCENTILES)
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
    "cycle_us_realtime": "the same cycle timed the same way in a real-time demo (the drive in a "
                         "process of its own, socket-pair bus, SCHED_FIFO where granted: "
                         "realtime_gateway_priority), its cycles up to a fault, each of "
                         "which starts after a sleep; realtime_faults: the faults of that "
                         "run; null where the demo did not run (realtime_error: why)",
    "cycle_parts_us": "median time of one call of each piece alone, next to the cantools call "
                      "it replaces; virtual_bus_send_and_drain: python-can's send and recv(0), "
                      "*_busio: the gateway's (BusIO's direct path on the virtual bus); "
                      "control_step_*: the observer and control law alone",
    "lateness_us": "1 kHz loop doing nothing, wake-up minus deadline per deadline: naive = "
                   "time.sleep to absolute deadlines; ours = eha_hil.scheduler with the "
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
    out: dict = {"quick": quick, "machine": machine()}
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
