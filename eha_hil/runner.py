"""The imperative shell: clocks, threads and buses around the gateway and the drive node.

One code path, two clocks. The gateway and the drive node are the same objects in every run;
what differs is who supplies the time:

- :func:`run_lockstep`: one thread, simulated time. Each period the drive takes the commands
  that arrived (sent at the previous deadline, arriving ``transport_delay`` later), integrates
  to the deadline and publishes its sample; then the gateway runs its cycle. Deterministic.
- :func:`run_realtime_demo` (:mod:`eha_hil.realtime_demo`): gateway and drive each on its own
  :class:`~eha_hil.clock.MonotonicClock`, the drive in a process of its own over a socket-pair
  bus (or in a thread, over python-can's virtual bus); the drive measures its own lateness, so
  that a fault a drive stall caused says so.
- :func:`run_gateway` and :func:`run_drive`: one node on a real bus (SocketCAN, remote, ...)
  until a duration passes or ``stop`` is set; the other node is whatever is on the bus.
"""

from __future__ import annotations

import functools
import math
import threading
import time
import uuid
from collections.abc import Callable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from eha_hil.busio import BusConfig, BusIO, open_bus
from eha_hil.clock import MonotonicClock, SimClock
from eha_hil.config import ConfigError
from eha_hil.control.references import Reference
from eha_hil.control.stability import StabilityReport
from eha_hil.cpu_latency import cpu_latency_request
from eha_hil.gateway import Gateway, GatewayConfig
from eha_hil.metrics import rms, step_metrics, tracking_window
from eha_hil.protocol import Protocol, load_schema
from eha_hil.realtime import realtime_thread
from eha_hil.record import RecordSink
from eha_hil.recorder import CycleRecorder
from eha_hil.scheduler import realtime_gc, run_fixed_rate  # noqa: F401  (re-exported)
from eha_hil.states import GatewayState
from sim_target.faults import FaultInjector, FaultSpec, injection_report
from sim_target.node import DriveConfig, DriveNode
from sim_target.plant import PlantConfig, load_kernel

GATEWAY_RX = ("EHA_ENCODER", "EHA_DRIVE_STATUS", "EHA_RESET_REQ")
# A log's reader thread (python-can Notifier) polls every 50 ms: wait that long after the
# shutdown frames before stopping it, so that they are in the log.
LOG_SETTLE_S = 0.1
DRIVE_RX = ("EHA_SPEED_CMD",)


# -- frame log -------------------------------------------------------------------------------
class FrameLog:
    """Raw frames of the bus to a file; the format follows the suffix as python-can's writers
    do (``.log`` candump, ``.asc``, ``.blf``, ``.csv``, ``.trc``, ...). Closed on every exit path."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.writer = can.Logger(str(self.path))
        except (ValueError, OSError) as err:
            raise ConfigError("--log", f"{self.path}: {err}") from None
        self.frames = 0

    def write(self, msg: can.Message) -> None:
        # A channel given by name (a virtual bus's "eha-1f3a...", a remote URL) is no channel
        # number: BLF's writer would fail on it. The log is of one bus anyway.
        if isinstance(msg.channel, str):
            msg.channel = None
        self.writer.on_message_received(msg)
        self.frames += 1

    def close(self) -> None:
        self.writer.stop()


# -- fixed-rate loop: eha_hil.scheduler.run_fixed_rate ------------------------------------
def drain(bus: can.BusABC, limit: int = 1024) -> list[can.Message]:
    out = []
    for _ in range(limit):
        msg = bus.recv(0.0)
        if msg is None:
            break
        out.append(msg)
    return out


def virtual_channel() -> str:
    """A fresh in-process channel, so that concurrent runs never hear each other."""
    return f"eha-{uuid.uuid4().hex[:12]}"


# -- results -----------------------------------------------------------------------------------
@dataclass
class RunResult:
    gateway: Gateway
    rows: np.ndarray
    stability: StabilityReport
    mode: str
    missed_cycles: int = 0
    wall_time_s: float = 0.0
    drive: DriveNode | None = None
    log: FrameLog | None = None
    extra: dict = field(default_factory=dict)
    record: RecordSink | None = None

    def tracking(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(scenario time at the sample, measured position, reference there) while controlled."""
        r = self.rows
        sel = np.isin(r["state"], (GatewayState.ARMING, GatewayState.RUNNING)) & ~np.isnan(r["y"])
        sel &= ~np.isnan(r["ref_sample"])
        return r["t_scn"][sel] - r["age"][sel], r["y"][sel], r["ref_sample"][sel]

    def summary(self) -> dict:
        gw = self.gateway
        cfg = gw.cfg
        t_scn, y, ref = self.tracking()
        window = tracking_window(t_scn, cfg.scenario)
        err = (y - ref)[window]
        rows = self.rows
        lat = rows["lateness"]
        comp = rows["compute"]
        faults = [e.as_dict() for e in gw.fault_events]
        out = {
            "mode": self.mode,
            "controller": cfg.controller,
            "scenario": cfg.scenario,
            "rate_hz": cfg.timing.rate_hz,
            "gains": gw.preset.name,
            "stable": self.stability.stable,
            "spectral_radius": self.stability.spectral_radius,
            "rms_error_m": rms(err) if err.size else None,
            "max_error_m": float(np.max(np.abs(err))) if err.size else None,
            "cycles": int(rows.size),
            "missed_cycles": int(self.missed_cycles),
            "final_state": gw.state.name,
            "fault_events": faults,
            "first_safe_command_after_fault_s": None,
            "max_abs_command_after_fault_rad_s": None,
            "timing": {
                "lateness_p50_s": _pct(lat, 50), "lateness_p99_s": _pct(lat, 99),
                "lateness_max_s": float(np.max(lat)) if lat.size else None,
                "compute_p50_s": _pct(comp, 50), "compute_p99_s": _pct(comp, 99),
                "encoder_age_p50_s": _pct(rows["age"][~np.isnan(rows["age"])], 50),
            },
            "frames": {"gateway_rx": gw.receiver.summary(), "sent": gw.io.sent,
                       "send_failures": gw.io.send_failures,
                       "heartbeats_backed_off": gw.io.backed_off},
            "wall_time_s": self.wall_time_s,
        }
        if faults:
            t_fault = gw.fault_events[0].t
            if gw.first_safe_command_t is not None:
                out["first_safe_command_after_fault_s"] = gw.first_safe_command_t - t_fault
            # from the fault until it is reset (a re-armed axis commands again, rightly)
            after = rows["t"] >= t_fault
            latched = np.isin(rows["state"], (GatewayState.FAULT, GatewayState.STOPPED))
            cleared = np.flatnonzero(after & ~latched)
            window = after & (rows["t"] < rows["t"][cleared[0]] if cleared.size else True)
            out["max_abs_command_after_fault_rad_s"] = (
                float(np.max(np.abs(rows["command"][window]))) if window.any() else 0.0)
        if cfg.scenario == "step" and t_scn.size:
            segs = gw.scenario.steps(float(t_scn[-1]))
            out["steps"] = [step_metrics(t_scn, y, s._replace(t_end=min(s.t_end, t_scn[-1])))
                            .as_dict() for s in segs if s.t_start < t_scn[-1] - 0.25]
        if self.drive is not None:
            inj = self.drive.injector
            out["injected"] = dict(inj.injected) if inj is not None else {}
            out["injections"] = injection_report(
                inj.faults if inj is not None else [],
                [(e.code.name, e.t_run) for e in gw.fault_events],
                self.drive.record.arrays(), self.drive.t_origin)
            out["drive"] = {"samples_sent": self.drive.samples_sent,
                            "final_state": self.drive.drive_state.name,
                            "fault": self.drive.fault.name,
                            "rx": self.drive.receiver.summary()}
        if self.log is not None:
            out["log"] = {"path": str(self.log.path), "frames": self.log.frames}
        if self.record is not None:
            out["record"] = self.record.summary()
        out.update(self.extra)
        return out


def _pct(x: np.ndarray, q: float) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if x.size else None


def _open_record(stack: ExitStack, record: RecordSink | None, gateway: Gateway,
                 stability: StabilityReport, mode: str) -> None:
    """Stream the gateway's cycles to ``record`` from now on; closed on every exit path."""
    if record is None:
        return
    record.open(gateway.recorder, {
        "mode": mode, "config": gateway.cfg, "gains": gateway.preset.name,
        "stability": {"stable": stability.stable, "spectral_radius": stability.spectral_radius,
                      "verdict": stability.summary()}})
    stack.callback(record.close)


def _finished(result: RunResult, record: RecordSink | None) -> RunResult:
    """The summary of a run that ended normally goes into the record's sidecar too."""
    if record is not None:
        result.record = record
        record.close(result.summary())
    return result


# -- lock-step ---------------------------------------------------------------------------------
def run_lockstep(gw_cfg: GatewayConfig, plant_cfg: PlantConfig, drive_cfg: DriveConfig,
                 duration: float, transport_delay: float | None = None,
                 log_path: str | Path | None = None, dbc: str | Path | None = None,
                 on_cycle: Callable[[int, Gateway, DriveNode], None] | None = None,
                 stop: threading.Event | None = None,
                 faults: list[FaultSpec] | None = None,
                 after_cycle: Callable[[Gateway], None] | None = None,
                 reference: Reference | None = None,
                 record: RecordSink | None = None,
                 late_wakeup: Callable[[int], float] | None = None,
                 host_stall: Callable[[int], bool] | None = None) -> RunResult:
    """Gateway and drive over the virtual bus in simulated time (see the module docstring).

    ``transport_delay`` (default: the gateway's model of it) is from a deadline to the command
    acting in the drive. ``on_cycle`` is called before each gateway cycle (fault injection),
    ``after_cycle`` after it (event log). ``reference`` replaces the configured scenario
    (:class:`~eha_hil.gateway.Gateway`). ``late_wakeup(k)`` (< one period) makes cycle ``k``
    wake that late, as a loaded host does in real time: the drive runs on meanwhile (a sample
    it takes then is newer than the deadline) and the command leaves and acts that much later.
    ``host_stall(k)`` True: the gateway's host is not scheduled at deadline ``k`` (the cycle
    does not run, the drive runs on); the next cycle that runs counts the deadlines skipped,
    as :func:`~eha_hil.scheduler.run_fixed_rate` does in real time.
    """
    ts = gw_cfg.timing.period
    delay = gw_cfg.timing.transport_delay_s if transport_delay is None else transport_delay
    if not 0 <= delay < ts:
        raise ConfigError("transport_delay", f"lock-step needs 0 <= delay < one period, got {delay}")
    schema = load_schema(dbc)
    clock = SimClock()
    channel = virtual_channel()
    n = int(round(duration * gw_cfg.timing.rate_hz))
    wall0 = time.perf_counter()
    with ExitStack() as stack:
        # preserve_timestamps: frames carry the sender's simulated time, not the wall clock.
        gw_bus = stack.enter_context(can.Bus(interface="virtual", channel=channel,
                                             preserve_timestamps=True))
        drive_bus = stack.enter_context(can.Bus(interface="virtual", channel=channel,
                                                preserve_timestamps=True))
        log = log_io = None
        if log_path is not None:
            log_io = BusIO(stack.enter_context(can.Bus(interface="virtual", channel=channel)),
                           max_drain=1024)
            log = FrameLog(log_path)
            stack.callback(log.close)
        # The drive's side through BusIO as the gateway's: the virtual bus's fast path, half
        # of what the drive costs a period otherwise. Every frame the node sends is made for
        # that send, so it hands it over (owned).
        drive_io = BusIO(drive_bus, max_drain=1024)
        drive = DriveNode(plant_cfg, drive_cfg, Protocol(schema),
                          functools.partial(drive_io.send, owned=True), start_time=0.0,
                          injector=_injector(faults, drive_cfg))
        gateway = Gateway(gw_cfg, Protocol(schema), BusIO(gw_bus), CycleRecorder(n + 16),
                          reference=reference)
        stability = gateway.check_stability()
        _open_record(stack, record, gateway, stability, "lockstep")
        t = late = 0.0
        try:
            for k in range(n):
                if stop is not None and stop.is_set():
                    break
                if host_stall is not None and host_stall(k):
                    continue
                t = k * ts
                for msg in drive_io.drain():    # sent ``late`` after their stamp, the deadline
                    drive.on_frame(msg, msg.timestamp + late + delay)
                late = 0.0 if late_wakeup is None else late_wakeup(k)
                if not 0.0 <= late < ts:
                    raise ValueError(f"late_wakeup({k}) must be in [0, {ts}) s, got {late}")
                clock.sleep_until(t + late)
                drive.advance_to(t + late)
                if on_cycle is not None:
                    on_cycle(k, gateway, drive)
                gateway.cycle(t, late, clock.bus_time())
                if after_cycle is not None:
                    after_cycle(gateway)
                if log is not None:
                    for msg in log_io.drain():
                        log.write(msg)
                if record is not None:
                    record.poll()
        finally:
            t_end = t + ts
            gateway.shutdown(t_end)
            for msg in drive_io.drain():
                drive.on_frame(msg, msg.timestamp + late + delay)
            drive.advance_to(t_end + ts)
            if log is not None:
                for msg in log_io.drain():
                    log.write(msg)
    return _finished(RunResult(gateway, gateway.recorder.rows(), stability, "lockstep",
                               wall_time_s=time.perf_counter() - wall0, drive=drive, log=log,
                               extra={"transport_delay_s": delay,
                                      "drive_timing": drive_cfg.timing}), record)


# -- real time (the demo's two threads: eha_hil.realtime_demo) -------------------------------
def _start_log(stack: ExitStack, bus_factory: Callable[[], can.BusABC],
               log_path: str | Path | None) -> FrameLog | None:
    if log_path is None:
        return None
    log = FrameLog(log_path)
    stack.callback(log.close)
    bus = bus_factory()
    stack.callback(bus.shutdown)
    notifier = can.Notifier(bus, [log.write], timeout=LOG_SETTLE_S / 2)
    stack.callback(notifier.stop)      # runs before bus.shutdown: the thread must stop first
    return log


def _injector(faults: list[FaultSpec] | None, drive_cfg: DriveConfig) -> FaultInjector | None:
    return FaultInjector(faults, drive_cfg.seed) if faults else None


def run_gateway(gw_cfg: GatewayConfig, bus_cfg: BusConfig, duration: float | None,
                stop: threading.Event, log_path: str | Path | None = None,
                dbc: str | Path | None = None, axis: int = 0,
                on_start: Callable[[Gateway], None] | None = None,
                after_cycle: Callable[[Gateway], None] | None = None,
                before_shutdown: Callable[[Gateway], None] | None = None,
                reference: Reference | None = None,
                record: RecordSink | None = None) -> RunResult:
    """The gateway against whatever drive is on the configured bus, until ``stop``.

    The loop's thread gets the real time ``gw_cfg.timing`` asks for (:mod:`eha_hil.realtime`,
    and the CPU latency request of :mod:`eha_hil.cpu_latency` for the run; a ``required``
    request refused raises ConfigError before the first cycle).
    ``after_cycle(gateway)`` runs after each cycle in the loop's thread (watchdog, status,
    event log: eha_hil.service), ``before_shutdown(gateway)`` before the shutdown frames.
    ``reference`` replaces the configured scenario; ``record`` streams the cycles to disk.
    """
    schema = load_schema(dbc, axis)
    protocol = Protocol(schema)
    rx_ids = protocol.ids_of(GATEWAY_RX)
    n = None if duration is None else int(round(duration * gw_cfg.timing.rate_hz))
    capacity = n + 16 if n is not None else int(600 * gw_cfg.timing.rate_hz)
    clock = MonotonicClock(gw_cfg.timing.spin_s)
    wall0 = time.perf_counter()
    with ExitStack() as stack:
        log = _start_log(stack, lambda: open_bus(bus_cfg, []), log_path)
        bus = open_bus(bus_cfg, rx_ids)
        stack.callback(bus.shutdown)
        gateway = Gateway(gw_cfg, protocol, BusIO(bus), CycleRecorder(capacity),
                          bitrate=bus_cfg.bitrate, reference=reference)
        stability = gateway.check_stability()
        _open_record(stack, record, gateway, stability, "realtime")
        # Frames that queued while the check ran are history, not feedback.
        flushed = len(drain(bus, limit=1_000_000))
        if on_start is not None:
            on_start(gateway)
        tm = gw_cfg.timing
        rt = stack.enter_context(realtime_thread(tm.realtime, tm.priority, tm.cpu,
                                                 tm.lock_memory))
        cpu_latency = stack.enter_context(cpu_latency_request(tm.cpu_latency_us, tm.realtime))
        if record is not None:
            record.start_writer()
        try:
            with realtime_gc(bounded=n is not None):
                run_fixed_rate(clock, tm.period, gateway_cycle(gateway, clock, after_cycle),
                               stop, cycles=n)
        finally:
            try:
                if before_shutdown is not None:
                    before_shutdown(gateway)
            finally:                         # the stop frames go out whatever the hook did
                gateway.shutdown(clock.now())
            if log is not None:
                time.sleep(LOG_SETTLE_S)     # the log's reader thread sees the last frames
    return _finished(RunResult(gateway, gateway.recorder.rows(), stability, "realtime",
                               missed_cycles=gateway.overruns,
                               wall_time_s=time.perf_counter() - wall0, log=log,
                               extra={"flushed_at_start": flushed, "realtime": rt.as_dict(),
                                      "cpu_latency": cpu_latency.as_dict(),
                                      "wake_lead": clock.wake_lead_report()}),
                     record)


def gateway_cycle(gateway: Gateway, clock: MonotonicClock,
                  after_cycle: Callable[[Gateway], None] | None
                  ) -> Callable[[float, float], None]:
    if after_cycle is None:
        return lambda deadline, late: gateway.cycle(deadline, late, clock.bus_time())

    def cycle(deadline: float, late: float) -> None:
        gateway.cycle(deadline, late, clock.bus_time())
        after_cycle(gateway)

    return cycle


def run_drive(plant_cfg: PlantConfig, drive_cfg: DriveConfig, bus_cfg: BusConfig,
              duration: float | None, stop: threading.Event, dbc: str | Path | None = None,
              axis: int = 0, faults: list[FaultSpec] | None = None,
              clock: MonotonicClock | None = None) -> DriveNode:
    """The simulated drive alone on a bus, standing in for the hardware; its ticks wait on
    ``clock`` (default: a :class:`MonotonicClock` that only sleeps)."""
    schema = load_schema(dbc, axis)
    protocol = Protocol(schema)
    clock = MonotonicClock(0.0) if clock is None else clock
    cycles = None if duration is None else int(math.ceil(duration / drive_cfg.period_s))
    with ExitStack() as stack:
        bus = open_bus(bus_cfg, protocol.ids_of(DRIVE_RX))
        stack.callback(bus.shutdown)
        load_kernel(plant_cfg)     # before the drive's clock starts (sim_target.plant)
        drive = DriveNode(plant_cfg, drive_cfg, protocol, bus.send, start_time=clock.now(),
                          injector=_injector(faults, drive_cfg))

        def tick(deadline: float, late: float) -> None:
            now = clock.now()
            for msg in drain(bus):
                drive.on_frame(msg, clock.to_local(msg.timestamp))
            drive.advance_to(now)

        with realtime_gc(bounded=cycles is not None):
            run_fixed_rate(clock, drive_cfg.period_s, tick, stop, cycles=cycles, t0=drive.t)
    return drive


def run_realtime_demo(*args, **kwargs):
    """:func:`eha_hil.realtime_demo.run_realtime_demo` (its own module, which uses the helpers
    above)."""
    from eha_hil.realtime_demo import run_realtime_demo as run

    return run(*args, **kwargs)
