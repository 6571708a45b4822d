"""What every kind of run shares: its result, the raw frame log, the record's opening and
closing, and the bus helpers of the loops.

The runs themselves: :mod:`eha_hil.runs.lockstep` (one thread, simulated time),
:mod:`eha_hil.runs.live` (one node on a real bus) and :mod:`eha_hil.runs.realtime_demo` (gateway
and simulated drive, each on its own clock).
"""

from __future__ import annotations

import time
import uuid
from collections import Counter
from collections.abc import Callable, Iterable
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from eha_hil.config import ConfigError
from eha_hil.control.stability import StabilityReport
from eha_hil.gateway.cycle import Gateway
from eha_hil.records.metrics import rms, step_metrics, tracking_window
from eha_hil.records.sink import RecordSink
from eha_hil.safety.states import GatewayState
from eha_hil.schemas import schema_id
from sim_target.faults import FaultInjector, FaultSpec, injection_report
from sim_target.node import DriveConfig, DriveNode

GATEWAY_RX = ("EHA_ENCODER", "EHA_DRIVE_STATUS", "EHA_RESET_REQ")
GATEWAY_TX = ("EHA_SPEED_CMD", "EHA_GW_STATUS")
# A log's reader thread (python-can Notifier) polls every 50 ms.
LOG_SETTLE_S = 0.1
# After the shutdown frames, how long a log may take to receive every frame its node sent: a
# relaying transport (python-can-remote) or a reader thread a loaded host holds up delivers
# them late. Reached only when a frame never comes.
LOG_CATCH_UP_S = 2.0
DRIVE_RX = ("EHA_SPEED_CMD",)


# -- frame log -------------------------------------------------------------------------------
class FrameLog:
    """Raw frames of the bus to a file; the format follows the suffix as python-can's writers
    do (``.log`` candump, ``.asc``, ``.blf``, ``.csv``, ``.trc``, ...). Closed on every exit
    path."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.writer = can.Logger(str(self.path))
        except (ValueError, OSError) as err:
            raise ConfigError("--log", f"{self.path}: {err}") from None
        self.frames = 0
        self._by_id: Counter[int] = Counter()

    def write(self, msg: can.Message) -> None:
        # A channel given by name (a virtual bus's "eha-1f3a...", a remote URL) is no channel
        # number: BLF's writer would fail on it. The log is of one bus anyway.
        if isinstance(msg.channel, str):
            msg.channel = None
        self.writer.on_message_received(msg)
        self.frames += 1
        self._by_id[msg.arbitration_id] += 1

    def catch_up(self, ids: Iterable[int], sent: int, timeout: float | None = None) -> bool:
        """Until the log holds ``sent`` frames of ``ids`` (all a node sent, its last among them),
        or ``timeout`` (default LOG_CATCH_UP_S); False if they did not all come."""
        ids = tuple(ids)
        end = time.monotonic() + (LOG_CATCH_UP_S if timeout is None else timeout)
        while sum(self._by_id[i] for i in ids) < sent:
            if time.monotonic() >= end:
                return False
            time.sleep(0.005)
        return True

    def close(self) -> None:
        self.writer.stop()


# -- bus ---------------------------------------------------------------------------------------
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
    command: str = "demo"             # whose JSON the summary is: demo, or run (a live bus)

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
            "schema": schema_id(self.command),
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
            cia402_state = getattr(self.drive, "cia402_state", None)
            if cia402_state is not None:
                out["drive"]["cia402_state"] = cia402_state
        if self.log is not None:
            out["log"] = {"path": str(self.log.path), "frames": self.log.frames}
        if self.record is not None:
            out["record"] = self.record.summary()
        out.update(self.extra)
        return out


def _pct(x: np.ndarray, q: float) -> float | None:
    x = x[np.isfinite(x)]
    return float(np.percentile(x, q)) if x.size else None


def open_record(stack: ExitStack, record: RecordSink | None, gateway: Gateway,
                 stability: StabilityReport, mode: str) -> None:
    """Stream the gateway's cycles to ``record`` from now on; closed on every exit path."""
    if record is None:
        return
    record.open(gateway.recorder, {
        "mode": mode, "config": gateway.cfg, "gains": gateway.preset.name,
        "stability": {"stable": stability.stable, "spectral_radius": stability.spectral_radius,
                      "verdict": stability.summary()}})
    stack.callback(record.close)


def finished(result: RunResult, record: RecordSink | None) -> RunResult:
    """The summary of a run that ended normally goes into the record's sidecar too."""
    if record is not None:
        result.record = record
        record.close(result.summary())
    return result


def start_log(stack: ExitStack, bus_factory: Callable[[], can.BusABC],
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


def injector(faults: list[FaultSpec] | None, drive_cfg: DriveConfig) -> FaultInjector | None:
    return FaultInjector(faults, drive_cfg.seed) if faults else None
