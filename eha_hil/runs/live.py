"""One node on a real bus (SocketCAN, remote, ...): the gateway (:func:`run_gateway`, what
``eha-hil run`` and the service run) or the simulated drive (:func:`run_drive`, ``eha-hil sim``),
until a duration passes or ``stop`` is set; the other node is whatever is on the bus.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path

import can

from eha_hil.bus.io import BusConfig, BusIO, open_bus
from eha_hil.control.references import Reference
from eha_hil.drives import DriveProfileConfig, protocol_for
from eha_hil.gateway.config import GatewayConfig
from eha_hil.gateway.cycle import Gateway
from eha_hil.protocol import load_schema
from eha_hil.records.recorder import CycleRecorder
from eha_hil.records.sink import RecordSink
from eha_hil.runs.common import (
    DRIVE_RX,
    GATEWAY_RX,
    GATEWAY_TX,
    RunResult,
    drain,
    finished,
    injector,
    open_record,
    start_log,
)
from eha_hil.timing.clock import MonotonicClock
from eha_hil.timing.cpu_latency import cpu_latency_request
from eha_hil.timing.realtime import realtime_thread
from eha_hil.timing.scheduler import realtime_gc, run_fixed_rate
from sim_target.faults import FaultSpec
from sim_target.node import DriveConfig, DriveNode
from sim_target.plant import PlantConfig, load_kernel


def run_gateway(gw_cfg: GatewayConfig, bus_cfg: BusConfig, duration: float | None,
                stop: threading.Event, log_path: str | Path | None = None,
                dbc: str | Path | None = None, axis: int = 0,
                on_start: Callable[[Gateway], None] | None = None,
                after_cycle: Callable[[Gateway], None] | None = None,
                before_shutdown: Callable[[Gateway], None] | None = None,
                reference: Reference | None = None,
                record: RecordSink | None = None,
                bus: can.BusABC | None = None) -> RunResult:
    """The gateway against whatever drive is on the configured bus, until ``stop``.

    The loop's thread gets the real time ``gw_cfg.timing`` asks for (:mod:`eha_hil.timing.realtime`,
    and the CPU latency request of :mod:`eha_hil.timing.cpu_latency` for the run; a ``required``
    request refused raises ConfigError before the first cycle).
    ``after_cycle(gateway)`` runs after each cycle in the loop's thread (watchdog, status,
    event log: eha_hil.service.systemd), ``before_shutdown(gateway)`` before the shutdown frames.
    ``reference`` replaces the configured scenario; ``record`` streams the cycles to disk.
    ``bus``: a bus already open to run on instead of ``bus_cfg``'s (the public API's
    :class:`eha_hil.Rig`); its owner closes it, and it has the filters its owner gave it.
    """
    schema = load_schema(dbc, axis)
    protocol = protocol_for(schema, gw_cfg.drive, gw_cfg.limits.w_max)
    rx_ids = protocol.receive_filters(GATEWAY_RX)
    n = None if duration is None else int(round(duration * gw_cfg.timing.rate_hz))
    capacity = n + 16 if n is not None else int(600 * gw_cfg.timing.rate_hz)
    clock = MonotonicClock(gw_cfg.timing.spin_s)
    wall0 = time.perf_counter()
    with ExitStack() as stack:
        log = start_log(stack, lambda: open_bus(bus_cfg, []), log_path)
        if bus is None:
            bus = open_bus(bus_cfg, rx_ids)
            stack.callback(bus.shutdown)
        gateway = Gateway(gw_cfg, protocol, BusIO(bus), CycleRecorder(capacity),
                          bitrate=bus_cfg.bitrate, reference=reference)
        stability = gateway.check_stability()
        open_record(stack, record, gateway, stability, "realtime")
        start = getattr(protocol, "start_up", None)
        if start is not None:      # a drive profile's start-up (a CANopen master's)
            start(bus)
        # Frames that queued while the check (and a start-up) ran are history, not feedback.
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
            if log is not None:              # the stop frames in the log, however late
                log.catch_up(protocol.ids_of(GATEWAY_TX), gateway.io.sent)
    return finished(RunResult(gateway, gateway.recorder.rows(), stability, "realtime",
                               missed_cycles=gateway.overruns,
                               wall_time_s=time.perf_counter() - wall0, log=log,
                               extra={"flushed_at_start": flushed, "realtime": rt.as_dict(),
                                      "cpu_latency": cpu_latency.as_dict(),
                                      "wake_lead": clock.wake_lead_report()},
                               command="run"),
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
              clock: MonotonicClock | None = None,
              profile: DriveProfileConfig | None = None) -> DriveNode:
    """The simulated drive alone on a bus, standing in for the hardware; its ticks wait on
    ``clock`` (default: a :class:`MonotonicClock` that only sleeps). ``profile``: the protocol
    it speaks (default: eha)."""
    schema = load_schema(dbc, axis)
    protocol = protocol_for(schema, profile)
    clock = MonotonicClock(0.0) if clock is None else clock
    cycles = None if duration is None else int(math.ceil(duration / drive_cfg.period_s))
    with ExitStack() as stack:
        bus = open_bus(bus_cfg, protocol.receive_filters(DRIVE_RX))
        stack.callback(bus.shutdown)
        load_kernel(plant_cfg)     # before the drive's clock starts (sim_target.plant)
        drive = DriveNode(plant_cfg, drive_cfg, protocol, bus.send, start_time=clock.now(),
                          injector=injector(faults, drive_cfg))

        def tick(deadline: float, late: float) -> None:
            now = clock.now()
            for msg in drain(bus):
                drive.on_frame(msg, clock.to_local(msg.timestamp))
            drive.advance_to(now)

        with realtime_gc(bounded=cycles is not None):
            run_fixed_rate(clock, drive_cfg.period_s, tick, stop, cycles=cycles, t0=drive.t)
    return drive
