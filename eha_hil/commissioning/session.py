"""Runs of an excitation through the gateway, on the three targets, with progress and a stop.

The imperative shell of commissioning: a :class:`Target` is where the drive is (the simulated
one in lock-step, the simulated one in real time, or the configured bus), and :func:`run` takes
a reference through the gateway there: same state machine, arming blend, limits and fault
checks as ``eha-hil run``. What comes back is bus data only: the gateway's per-cycle records and
the drive status frames the gateway accepted (:class:`StatusTap`).
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from eha_hil.bus.io import BusConfig
from eha_hil.control.references import Reference
from eha_hil.gateway.config import GatewayConfig
from eha_hil.gateway.cycle import Gateway
from eha_hil.records.sink import RecordSink
from eha_hil.runs.common import RunResult
from eha_hil.runs.live import run_gateway
from eha_hil.runs.lockstep import run_lockstep
from eha_hil.runs.realtime_demo import run_realtime_demo
from eha_hil.safety.states import GatewayState
from sim_target.faults import FaultSpec
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig

CONTROLLED = (GatewayState.ARMING, GatewayState.RUNNING)
# Beyond the excitation: arming takes a few samples in lock-step, longer on a live bus.
LOCKSTEP_MARGIN_S = 0.05
REALTIME_MARGIN_S = 5.0


@dataclass(frozen=True)
class Target:
    """``mode`` is ``lockstep`` or ``realtime`` (the simulated drive) or ``bus`` (a real one)."""

    mode: str
    plant: PlantConfig | None = None
    drive: DriveConfig | None = None
    faults: tuple[FaultSpec, ...] = ()
    bus: BusConfig | None = None
    dbc: str | None = None
    axis: int = 0


class StatusTap:
    """EHA_DRIVE_STATUS frames the gateway accepted, with the cycle that received them.

    Wraps the gateway's receiver: only frames that passed its E2E checks are kept; the gateway
    itself sees no difference. A pressure at the end of its signal's range is saturated (the
    DBC says so), not measured: it is kept as NaN."""

    def __init__(self) -> None:
        self.cycle: list[int] = []
        self.pressure_a: list[float] = []
        self.pressure_b: list[float] = []

    def install(self, gateway: Gateway) -> None:
        """(A drive profile without the chamber pressures leaves nothing to tap.)"""
        if not gateway.protocol.has_pressures or gateway.protocol.drive_status is None:
            return
        classify = gateway.receiver.classify
        message = gateway.protocol.drive_status.message
        ranges = {name: (message.get_signal_by_name(name).minimum,
                         message.get_signal_by_name(name).maximum)
                  for name in ("PressureA", "PressureB")}

        def measured(values: dict, name: str) -> float:
            lo, hi = ranges[name]
            p = float(values[name])
            return p if lo < p < hi else math.nan

        def tapped(msg):
            got = classify(msg)
            if getattr(got, "name", None) == "EHA_DRIVE_STATUS":
                self.cycle.append(gateway.cycle_index)
                self.pressure_a.append(measured(got.values, "PressureA"))
                self.pressure_b.append(measured(got.values, "PressureB"))
            return got

        gateway.receiver.classify = tapped

    def arrays(self) -> dict[str, np.ndarray]:
        return {"cycle": np.asarray(self.cycle, dtype=int),
                "PA": np.asarray(self.pressure_a), "PB": np.asarray(self.pressure_b)}


@dataclass
class Excitation:
    """One run's outcome: the records, the drive status frames, whether it ran to the end."""

    result: RunResult
    status: dict[str, np.ndarray]
    duration_s: float
    stopped: bool
    reached_s: float          # the latest excitation time the gateway followed

    @property
    def gateway(self) -> Gateway:
        return self.result.gateway

    @property
    def complete(self) -> bool:
        """Followed to its end, not stopped, no fault."""
        return (not self.stopped and not self.gateway.fault_events
                and self.reached_s >= self.duration_s)

    def samples(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(excitation time at each sample, position, reference there) while controlled."""
        return self.result.tracking()

    def controlled_rows(self) -> np.ndarray:
        r = self.result.rows
        return r[np.isin(r["state"], CONTROLLED) & ~np.isnan(r["y"])]

    def fault_events(self) -> list[dict]:
        return [e.as_dict() for e in self.gateway.fault_events]


class Progress:
    """One line on stderr, rewritten: what runs and how far (cycles against the plan)."""

    def __init__(self, label: str, cycles: int, enabled: bool = True,
                 stream=None, every_s: float = 0.5):
        self.label, self.cycles, self.enabled = label, max(1, cycles), enabled
        self.stream = stream or sys.stderr
        self.every_s = every_s
        self._last = 0.0

    def show(self, cycle: int, extra: str = "", force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self._last < self.every_s:
            return
        self._last = now
        pct = min(100.0, 100.0 * cycle / self.cycles)
        self.stream.write(f"\r{self.label}: {pct:5.1f} % {extra}".ljust(72))
        self.stream.flush()

    def done(self, text: str) -> None:
        if self.enabled:
            self.stream.write(f"\r{self.label}: {text}".ljust(72) + "\n")
            self.stream.flush()


class WatchedReference(Reference):
    """The excitation as the gateway follows it: the latest excitation time it asked for tells
    how far the run has come (the gateway joins it at arming, which on a live bus may wait)."""

    def __init__(self, inner: Reference):
        self.inner = inner
        self.duration = inner.duration
        self.latest = -1.0

    def sample(self, t: float):
        if t > self.latest:
            self.latest = t
        return self.inner.sample(t)

    def steps(self, t_final=None):
        return self.inner.steps(t_final)


def run(target: Target, cfg: GatewayConfig, reference: Reference, stop: threading.Event,
        progress: Progress | None = None, log_path: str | None = None,
        record: RecordSink | None = None) -> Excitation:
    """Take ``reference`` through the gateway on ``target``; returns when it is over, when the
    gateway latches a fault, or on ``stop`` (SIGINT/SIGTERM: the gateway's own shutdown).

    ``record`` streams every cycle of the run to disk, as ``--record`` does for ``run``.
    """
    duration = reference.duration
    watched = WatchedReference(reference)
    tap = StatusTap()
    end = threading.Event()
    period = cfg.timing.period

    def check(gateway: Gateway) -> None:
        if (stop.is_set() or gateway.state == GatewayState.FAULT
                or watched.latest >= duration + 2 * period):
            end.set()
        if progress is not None:
            progress.show(int(max(watched.latest, 0.0) / period), gateway.state.name)

    if target.mode == "lockstep":
        def on_cycle(k: int, gateway: Gateway, drive) -> None:
            if k == 0:
                tap.install(gateway)
            check(gateway)

        result = run_lockstep(cfg, target.plant, target.drive, duration + LOCKSTEP_MARGIN_S,
                              log_path=log_path, dbc=target.dbc, on_cycle=on_cycle, stop=end,
                              faults=list(target.faults), reference=watched, record=record)
    else:
        done = threading.Event()

        def watch(gateway: Gateway) -> None:
            while not done.wait(0.05):
                check(gateway)

        def on_start(gateway: Gateway) -> None:
            tap.install(gateway)
            threading.Thread(target=watch, args=(gateway,), daemon=True,
                             name="eha-commissioning-watch").start()

        # Bounded even if the drive never answers: the excitation plus the time to arm.
        run_s = duration + REALTIME_MARGIN_S
        try:
            if target.mode == "realtime":
                result = run_realtime_demo(cfg, target.plant, target.drive, run_s,
                                           log_path=log_path, dbc=target.dbc, stop=end,
                                           spin_s=cfg.timing.spin_s, faults=list(target.faults),
                                           reference=watched, on_start=on_start, record=record)
            else:
                result = run_gateway(cfg, target.bus, run_s, end, log_path=log_path,
                                     dbc=target.dbc, axis=target.axis, on_start=on_start,
                                     reference=watched, record=record)
        finally:
            done.set()
    if progress is not None:
        progress.show(int(duration / period), "", force=True)
    return Excitation(result, tap.arrays(), duration, stopped=stop.is_set(),
                      reached_s=watched.latest)
