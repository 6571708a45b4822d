"""The real-time demo: gateway and simulated drive, each on its own clock.

On hardware the drive has a processor of its own. Here it runs in a process of its own by
default (``drive_in="process"``, :mod:`sim_target.process`), over a socket-pair bus
(:mod:`eha_hil.bus.local`: AF_UNIX SOCK_SEQPACKET, one datagram a frame), so that it never
waits for the gateway's interpreter lock: as a thread of the gateway's process (``"thread"``,
python-can's virtual bus) it did whenever the gateway held the lock, and a gateway preempted
while holding it stalled the drive too (measured: 18 ms stalls of a SCHED_FIFO drive behind a
normal-priority gateway). python-can offers no loopback transport across processes with
sub-millisecond latency here (python-can-remote: 0.5-5 ms at the p99; ``udp_multicast`` is
ruled out by the project; socketcand and SocketCAN need AF_CAN, which this kernel lacks);
``python tools/dev/bench_remote.py`` measures the socket pair beside python-can-remote. On a
shared host the drive can still be kept from running for milliseconds; then the gateway
rightly sees no feedback and stops the axis, and a newcomer reads "the product failed". So
the demo

- gives the drive what its hardware would have: SCHED_FIFO at a low real-time priority where
  the kernel grants it (``RT_PRIORITY``; it sleeps between its 1 ms ticks, a few percent of a
  core, and the kernel's real-time throttling bounds it anyway), else normal priority. The
  gateway gets the same for the run, as the README asks of a drive PC. Both run on one core:
  on a virtual machine whose virtual CPUs the hypervisor takes away for a few milliseconds
  (measured on the development VM: 5-9 ms, several a second under load, whatever the
  priority), a stall then stops the gateway with its drive, and the gateway counts it as a
  stall of its own loop (overruns; beyond ``max_stall_periods`` a fault that says so) instead
  of taking it for lost feedback (with the drive on the other core, 3 of 3 runs faulted on a
  drive stall of 4-10 ms; on one core none of 3);
- holds the CPU latency request ``run`` holds (``[timing] cpu_latency_us``,
  :mod:`eha_hil.timing.cpu_latency`) in the gateway's process: it is system-wide, so the drive's
  process has it too, and neither wakes from a deep idle state;
- and, granted or not, lets the drive measure its own lateness: every tick knows how long after
  its deadline it ran. A gateway fault that a drive stall explains gets a ``cause`` in the
  summary and the JSON: ``"simulated drive not scheduled for 4.6 ms"``. On hardware such a
  fault is real; in the demo it is the host.
"""

from __future__ import annotations

import math
import os
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from eha_hil.config import ConfigError, require_choice
from eha_hil.control.references import Reference
from eha_hil.drives import protocol_for
from eha_hil.gateway.config import GatewayConfig
from eha_hil.gateway.cycle import FaultEvent, Gateway
from eha_hil.protocol import load_schema
from eha_hil.records.recorder import CycleRecorder
from eha_hil.records.sink import RecordSink
from eha_hil.runs.common import (
    LOG_SETTLE_S,
    RunResult,
    drain,
    finished,
    injector,
    open_record,
    start_log,
    virtual_channel,
)
from eha_hil.runs.live import gateway_cycle
from eha_hil.safety.states import FaultCode, GatewayState
from eha_hil.timing import realtime
from eha_hil.timing.clock import MonotonicClock
from eha_hil.timing.cpu_latency import cpu_latency_request
from eha_hil.timing.drive_lateness import (  # noqa: F401
    STALL_PERIODS,
    DriveLateness,
    Stall,
    describe_grant,
)
from eha_hil.timing.scheduler import realtime_gc, run_fixed_rate
from sim_target.faults import FaultSpec, inapplicable
from sim_target.node import DriveConfig, DriveNode
from sim_target.plant import PlantConfig, load_kernel

RT_PRIORITY = 10
DRIVE_IN = ("process", "thread")

# Faults that missing or out-of-sequence samples raise: what a stalled drive looks like.
SAMPLE_FAULTS = (FaultCode.ENCODER_TIMEOUT, FaultCode.E2E_COUNTER)


def fault_cause(event: FaultEvent, stalls: list[Stall], period: float, timeout_periods: int,
                history_s: float) -> str:
    """Why the gateway faulted, as far as the timing of the demo tells.

    A sample fault (timeout, sample sequence) whose detection window a drive stall covers is
    the host's doing: the drive was not running, so no sample was taken in time. A loop stall
    is the gateway's own host. Another fault gets the drive's timing of the ``history_s``
    before it, for what it is worth; with the drive on time the detection's detail stands.
    """
    if event.code == FaultCode.ENCODER_TIMEOUT and "loop stalled" in event.detail:
        return "gateway loop not scheduled (host stall), not a drive fault"
    bound = timeout_periods * period

    def worst(since: float) -> Stall | None:
        return max((s for s in stalls if s.due < event.t and s.ran > since and s.late_s >= bound),
                   key=lambda s: s.late_s, default=None)

    recent = worst(event.t - (timeout_periods + 2) * period)
    if event.code in SAMPLE_FAULTS and recent is not None:
        return f"simulated drive not scheduled for {recent.late_s * 1e3:.1f} ms"
    before = worst(event.t - history_s)
    if before is not None:
        return (f"host load: the simulated drive was not scheduled for up to "
                f"{before.late_s * 1e3:.1f} ms in the {history_s:g} s before")
    return "the simulated drive ran on time"


def _shared_core() -> int | None:
    """The core both threads of the demo run on: the last one this process may use."""
    try:
        return max(os.sched_getaffinity(0))
    except (AttributeError, OSError, ValueError):
        return None


def samples_after_deadline(rows: dict[str, np.ndarray]) -> dict:
    """Cycles in RUNNING that woke so late that the newest sample was taken after their
    deadline (age < 0), and the longest stretch of such cycles within 10 periods of each other.

    The gateway takes such a sample back to its deadline along the estimated velocity
    (``Gateway._at_deadline``). Taken as if at the deadline, the observer would be corrected
    with a position up to half a period newer than it assumes, and over a stretch of late
    wake-ups the command chatters and the error grows past 0.1 mm without a fault (lock-step
    with every fifth cycle 0.7 ms late: 48 um RMS taken as at the deadline, 14 um taken back
    along the velocity, 15 um with every cycle on time).
    The count stays: it is the host's doing (the gateway was not scheduled on time), the
    command of such a cycle leaves late, and on a drive PC of its own it does not happen.
    """
    running = rows["state"] == int(GatewayState.RUNNING)
    late = np.flatnonzero(running & (rows["age"] < 0.0))
    if late.size == 0:
        return {"cycles": 0, "longest_stretch_s": 0.0}
    breaks = np.flatnonzero(np.diff(late) > 10)
    starts = np.r_[late[0], late[breaks + 1]]
    ends = np.r_[late[breaks], late[-1]]
    t = rows["t"]
    return {"cycles": int(late.size), "longest_stretch_s": float(np.max(t[ends] - t[starts]))}


class _DriveThread(threading.Thread):
    def __init__(self, drive_factory: Callable[[float], DriveNode], bus: can.BusABC,
                 clock: MonotonicClock, period: float, stop: threading.Event,
                 lateness: DriveLateness, real_time: bool):
        super().__init__(name="eha-drive", daemon=True)
        self.bus, self.clock, self.period, self.stop_event = bus, clock, period, stop
        self.drive = drive_factory(clock.now())
        self.lateness = lateness
        self.real_time = real_time
        self.core = _shared_core() if real_time else None
        self.priority = "other priority 0 (not asked)"
        self.error: BaseException | None = None

    def run(self) -> None:
        if self.real_time:
            # never undone: the thread ends with the run
            self.priority = describe_grant(realtime.request("auto", RT_PRIORITY, self.core, False,
                                                       who="the simulated drive"))

        def tick(deadline: float, late: float) -> None:
            now = self.clock.now()
            self.lateness.tick(deadline, now)
            for msg in drain(self.bus):
                self.drive.on_frame(msg, self.clock.to_local(msg.timestamp))
            self.drive.advance_to(now)

        try:
            run_fixed_rate(self.clock, self.period, tick, self.stop_event, t0=self.drive.t)
        except BaseException as err:  # reported by the caller, never lost with the thread
            self.error = err


@dataclass
class RealtimeDemoResult(RunResult):
    drive_lateness: DriveLateness | None = None
    drive_priority: str = ""
    gateway_priority: str = ""

    def summary(self) -> dict:
        out = super().summary()
        cfg = self.gateway.cfg
        lateness = self.drive_lateness
        for event, row in zip(self.gateway.fault_events, out["fault_events"]):
            row["cause"] = fault_cause(event, lateness.stalls, cfg.timing.period,
                                       cfg.safety.encoder_timeout_periods,
                                       cfg.safety.tracking_error_time_s)
        out["timing"]["gateway_priority"] = self.gateway_priority
        out["timing"]["samples_after_deadline"] = samples_after_deadline(self.rows)
        if "drive" in out:
            out["drive"]["own_timing"] = {"priority": self.drive_priority,
                                          **lateness.summary()}
        return out


def _start_drive(gateway: Gateway, bus, clock: MonotonicClock, t0: float,
                 period: float) -> float:
    """A drive profile's start-up (a CANopen master's), the drive already running; the
    gateway's first deadline, moved past it by whole drive periods (the two keep their
    interleave)."""
    start = getattr(gateway.protocol, "start_up", None)
    if start is None:
        return t0
    start(bus)
    gateway.io.drain()          # the start-up's frames are history, not feedback
    late = clock.now() + 0.01 - t0
    return t0 + max(0, math.ceil(late / period)) * period


def _checked_gateway(stack: ExitStack, gw_cfg: GatewayConfig, schema, gw_bus, n: int,
                     reference: Reference | None, record: RecordSink | None,
                     on_start: Callable[[Gateway], None] | None):
    """The demo's gateway on ``gw_bus``, its stability checked and its record open."""
    from eha_hil.bus.io import BusIO

    gateway = Gateway(gw_cfg, protocol_for(schema, gw_cfg.drive, gw_cfg.limits.w_max),
                      BusIO(gw_bus), CycleRecorder(n + 16),
                      reference=reference)
    stability = gateway.check_stability()
    open_record(stack, record, gateway, stability, "realtime")
    if on_start is not None:
        on_start(gateway)
    return gateway, stability


def _cpu_latency(gw_cfg: GatewayConfig):
    """The CPU latency request of ``run`` (``[timing] cpu_latency_us``), held by the gateway's
    process for the demo: it is system-wide, so the drive's process has it too. Never
    required: the demo runs without it and says so."""
    return cpu_latency_request(gw_cfg.timing.cpu_latency_us, "auto", who="the demo")


@contextmanager
def _gateway_thread(real_time: bool, record: RecordSink | None):
    """The calling thread as the demo's gateway: no collections, SCHED_FIFO on the shared
    core where granted; yields the grant's description. The record's writer starts here,
    after the thread's set-up (it is not real time)."""
    with realtime_gc(), realtime.realtime_thread(
            "auto" if real_time else "off", RT_PRIORITY,
            _shared_core() if real_time else None, False,
            who="the demo's gateway") as grant:
        if record is not None:
            record.start_writer()
        yield describe_grant(grant)


def _demo_result(gateway, stability, wall0: float, log, drive_cfg: DriveConfig, cpu_latency,
                 drive, drive_in: str, lateness: DriveLateness, drive_priority: str,
                 gateway_priority: str) -> RealtimeDemoResult:
    """The result of a real-time demo, whichever way its drive ran (``drive_in``)."""
    return RealtimeDemoResult(gateway, gateway.recorder.rows(), stability, "realtime",
                              missed_cycles=gateway.overruns,
                              wall_time_s=time.perf_counter() - wall0, drive=drive, log=log,
                              extra={"drive_timing": drive_cfg.timing, "drive_in": drive_in,
                                     "cpu_latency": cpu_latency.as_dict()},
                              drive_lateness=lateness, drive_priority=drive_priority,
                              gateway_priority=gateway_priority)


def run_realtime_demo(gw_cfg: GatewayConfig, plant_cfg: PlantConfig, drive_cfg: DriveConfig,
                      duration: float, log_path: str | Path | None = None,
                      dbc: str | Path | None = None, stop: threading.Event | None = None,
                      spin_s: float | str = 0.0, faults: list[FaultSpec] | None = None,
                      real_time: bool = True,
                      after_cycle: Callable[[Gateway], None] | None = None,
                      reference: Reference | None = None,
                      on_start: Callable[[Gateway], None] | None = None,
                      record: RecordSink | None = None,
                      drive_in: str = "process") -> RealtimeDemoResult:
    """Gateway and simulated drive, each on its own clock: the drive in a process of its own
    over a socket-pair bus (``drive_in="process"``), or in a thread beside the gateway on
    python-can's virtual bus (``"thread"``); ``real_time``: both SCHED_FIFO where granted
    (see the module docstring);
    ``after_cycle(gateway)`` after each gateway cycle (the event log); ``reference`` replaces
    the configured scenario; ``on_start(gateway)`` once the stability check has passed;
    ``record`` streams the cycles to disk from a writer thread."""
    require_choice("drive_in", drive_in, DRIVE_IN)
    why = inapplicable(faults or (), protocol_for(load_schema(dbc), gw_cfg.drive))
    if why is not None:             # refused here, not in the drive's process
        raise ConfigError("--inject", why)
    if drive_in == "process":
        return _run_with_drive_process(gw_cfg, plant_cfg, drive_cfg, duration, log_path, dbc,
                                       stop, spin_s, faults, real_time, after_cycle, reference,
                                       on_start, record)
    schema = load_schema(dbc)
    channel = virtual_channel()
    stop = stop or threading.Event()
    drive_stop = threading.Event()
    n = int(round(duration * gw_cfg.timing.rate_hz))
    wall0 = time.perf_counter()
    lateness = DriveLateness(drive_cfg.period_s, int(duration / drive_cfg.period_s) + 1024)
    with ExitStack() as stack:
        log = start_log(stack, lambda: can.Bus(interface="virtual", channel=channel), log_path)
        gw_bus = stack.enter_context(can.Bus(interface="virtual", channel=channel))
        drive_bus = stack.enter_context(can.Bus(interface="virtual", channel=channel))
        gateway, stability = _checked_gateway(stack, gw_cfg, schema, gw_bus, n, reference,
                                              record, on_start)
        drive_clock, gw_clock = MonotonicClock(spin_s), MonotonicClock(spin_s)
        # The drive's clock starts when it is made, and its first tick catches up from there:
        # it is made last, after every slow set-up (the first plant, numba's 0.2 s; the
        # collection realtime_gc makes, 0.1 s in a big process), or it would begin that far
        # behind, with a burst of stale samples (an E2E_COUNTER fault).
        load_kernel(plant_cfg)
        cpu_latency = stack.enter_context(_cpu_latency(gw_cfg))
        with _gateway_thread(real_time, record) as gateway_priority:
            drive_thread = _DriveThread(
                lambda t0: DriveNode(plant_cfg, drive_cfg, protocol_for(schema, gw_cfg.drive),
                                     drive_bus.send,
                                     start_time=t0, injector=injector(faults, drive_cfg)),
                drive_bus, drive_clock, drive_cfg.period_s, drive_stop, lateness, real_time)
            # The two threads share one interpreter: start the gateway's deadlines half a drive
            # period after the drive's, so that their cycles interleave instead of contending.
            t0 = drive_thread.drive.t + 0.5 * drive_cfg.period_s + 0.01
            # Fault times count from the drive's start, the instant its injection times count
            # from.
            gateway.t_origin = drive_thread.drive.t
            drive_thread.start()
            stack.callback(drive_thread.join, 2.0)
            stack.callback(drive_stop.set)
            t0 = _start_drive(gateway, gw_bus, gw_clock, t0, drive_cfg.period_s)
            try:
                run_fixed_rate(gw_clock, gw_cfg.timing.period,
                               gateway_cycle(gateway, gw_clock, after_cycle), stop, cycles=n,
                               t0=t0)
            finally:
                gateway.shutdown(gw_clock.now())
                # let the drive act on the stop and the log see the last frames
                time.sleep(max(LOG_SETTLE_S, 3 * drive_cfg.period_s))
        if drive_thread.error is not None:
            raise drive_thread.error
    return finished(_demo_result(gateway, stability, wall0, log, drive_cfg, cpu_latency,
                                  drive_thread.drive, "thread (virtual bus)", lateness,
                                  drive_thread.priority, gateway_priority), record)


def _run_with_drive_process(gw_cfg, plant_cfg, drive_cfg, duration, log_path, dbc, stop,
                            spin_s, faults, real_time, after_cycle, reference, on_start,
                            record) -> RealtimeDemoResult:
    """:func:`run_realtime_demo` with the drive in a process of its own (module docstring)."""
    from eha_hil.bus.local import SocketPairBus, socket_pair
    from sim_target.process import DriveJob, DriveProcess, DriveView

    schema = load_schema(dbc)
    stop = stop or threading.Event()
    n = int(round(duration * gw_cfg.timing.rate_hz))
    wall0 = time.perf_counter()
    capacity = int(duration / drive_cfg.period_s) + 1024
    with ExitStack() as stack:
        channel = virtual_channel()      # the frame log's: a copy of every frame
        log = start_log(stack, lambda: can.Bus(interface="virtual", channel=channel), log_path)
        mirror = (stack.enter_context(can.Bus(interface="virtual", channel=channel,
                                              preserve_timestamps=True))
                  if log is not None else None)
        gw_end, drive_end = socket_pair()
        gw_bus = stack.enter_context(SocketPairBus(gw_end, channel="gateway", mirror=mirror))
        # started first: it imports and prepares while the gateway checks its stability
        # The plant in pure Python there: numba's start (its import and the cached kernel's
        # load, 1 s) would be the demo's start, and the pure kernel gives the same numbers to
        # the last bit (tests/test_plant.py) at 38 us a 1 ms tick, 4 % of the core.
        drive = DriveProcess(DriveJob(plant_cfg, drive_cfg, None if dbc is None else str(dbc),
                                      tuple(faults or ()), spin_s, real_time, RT_PRIORITY,
                                      _shared_core() if real_time else None, capacity,
                                      pure_python_plant=True, profile=gw_cfg.drive),
                             drive_end)
        stack.callback(drive.kill)
        gateway, stability = _checked_gateway(stack, gw_cfg, schema, gw_bus, n, reference,
                                              record, on_start)
        gw_clock = MonotonicClock(spin_s)
        drive.prepared()
        cpu_latency = stack.enter_context(_cpu_latency(gw_cfg))
        with _gateway_thread(real_time, record) as gateway_priority:
            # The drive's clock starts when it is made (made last, as in the thread mode); the
            # gateway's deadlines half a drive period after the drive's.
            t_drive, drive_priority = drive.start()
            t0 = t_drive + 0.5 * drive_cfg.period_s + 0.01
            gateway.t_origin = t_drive
            t0 = _start_drive(gateway, gw_bus, gw_clock, t0, drive_cfg.period_s)
            try:
                run_fixed_rate(gw_clock, gw_cfg.timing.period,
                               gateway_cycle(gateway, gw_clock, after_cycle), stop, cycles=n,
                               t0=t0)
            finally:
                gateway.shutdown(gw_clock.now())
                time.sleep(max(LOG_SETTLE_S, 3 * drive_cfg.period_s))
                outcome = drive.stop()
                # what the drive sent after the gateway's last cycle, into the log
                gateway.io.drain()
        if outcome.error is not None:
            raise RuntimeError(f"the simulated drive failed: {outcome.error}")
    return finished(_demo_result(gateway, stability, wall0, log, drive_cfg, cpu_latency,
                                  DriveView(outcome), "process (socket-pair bus)",
                                  outcome.lateness, drive_priority, gateway_priority), record)
