"""Lock-step: gateway and simulated drive in one thread, on simulated time. Deterministic.

Each period the drive takes the commands that arrived (sent at the previous deadline, arriving
``transport_delay`` later), integrates to the deadline and publishes its sample; then the
gateway runs its cycle.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path

import can

from eha_hil.bus.io import BusIO
from eha_hil.config import ConfigError
from eha_hil.control.references import Reference
from eha_hil.drives import protocol_for
from eha_hil.gateway.config import GatewayConfig
from eha_hil.gateway.cycle import Gateway
from eha_hil.protocol import load_schema
from eha_hil.records.recorder import CycleRecorder
from eha_hil.records.sink import RecordSink
from eha_hil.runs.common import (
    FrameLog,
    RunResult,
    finished,
    injector,
    open_record,
    virtual_channel,
)
from eha_hil.timing.clock import SimClock
from sim_target.faults import FaultSpec
from sim_target.node import DriveConfig, DriveNode
from sim_target.plant import PlantConfig


# -- lock-step ---------------------------------------------------------------------------------
def _protocol(schema, gw_cfg: GatewayConfig):
    """The configured drive profile's protocol: one for each node (its codecs keep the
    node's counters)."""
    return protocol_for(schema, gw_cfg.drive, gw_cfg.limits.w_max)


def start_up_beside(start: Callable[[], None], drive_io: BusIO, drive: DriveNode,
                    timeout: float = 60.0) -> None:
    """A drive profile's start-up (a CANopen master's SDO transfers, in real time, in a thread
    of its own) while this thread passes the drive the frames it sends, at the drive's time
    (simulated time stands still until the loop begins). Raises what the start-up raised."""
    done, failed = threading.Event(), []

    def run() -> None:
        try:
            start()
        except BaseException as err:     # re-raised in the caller's thread
            failed.append(err)
        finally:
            done.set()

    thread = threading.Thread(target=run, name="eha-drive-start-up", daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout
    while not done.wait(0.0002):
        for msg in drive_io.drain():
            drive.on_frame(msg, drive.t)
        if time.monotonic() > deadline:
            raise ConfigError("drive", f"the drive's start-up took over {timeout:g} s")
    thread.join()
    for msg in drive_io.drain():
        drive.on_frame(msg, drive.t)
    if failed:
        raise failed[0]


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
    (:class:`~eha_hil.gateway.cycle.Gateway`). ``late_wakeup(k)`` (< one period) makes cycle ``k``
    wake that late, as a loaded host does in real time: the drive runs on meanwhile (a sample
    it takes then is newer than the deadline) and the command leaves and acts that much later.
    ``host_stall(k)`` True: the gateway's host is not scheduled at deadline ``k`` (the cycle
    does not run, the drive runs on); the next cycle that runs counts the deadlines skipped,
    as :func:`~eha_hil.timing.scheduler.run_fixed_rate` does in real time.
    """
    ts = gw_cfg.timing.period
    delay = gw_cfg.timing.transport_delay_s if transport_delay is None else transport_delay
    if not 0 <= delay < ts:
        raise ConfigError("transport_delay",
                          f"lock-step needs 0 <= delay < one period, got {delay}")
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
        drive = DriveNode(plant_cfg, drive_cfg, _protocol(schema, gw_cfg),
                          functools.partial(drive_io.send, owned=True), start_time=0.0,
                          injector=injector(faults, drive_cfg))
        gateway = Gateway(gw_cfg, _protocol(schema, gw_cfg), BusIO(gw_bus), CycleRecorder(n + 16),
                          reference=reference)
        stability = gateway.check_stability()
        start = getattr(gateway.protocol, "start_up", None)
        if start is not None:
            start_up_beside(lambda: start(gw_bus), drive_io, drive)
            gateway.io.drain()    # the start-up's frames are history, not feedback
        open_record(stack, record, gateway, stability, "lockstep")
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
    return finished(RunResult(gateway, gateway.recorder.rows(), stability, "lockstep",
                               wall_time_s=time.perf_counter() - wall0, drive=drive, log=log,
                               extra={"transport_delay_s": delay,
                                      "drive_timing": drive_cfg.timing}), record)
