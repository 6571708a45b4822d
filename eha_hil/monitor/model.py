"""What a running gateway shows of itself on the bus, kept for ``eha-hil monitor``.

Pure: frames in (as :class:`~eha_hil.bus.view.BusView` classifies them), a view out. The
gateway's ``EHA_GW_STATUS`` gives its state, active fault, controller, loop overruns and
rejected frames; ``EHA_DRIVE_STATUS`` the drive's state, fault, speed and chamber pressures;
``EHA_ENCODER`` and ``EHA_SPEED_CMD`` the position and the command, kept as short traces.
No access to the gateway's process is needed, nor wanted.
"""

from __future__ import annotations

import time
from collections import deque

from eha_hil.bus.view import ACCEPTED, BusView, DecodedFrame, RateMeter
from eha_hil.safety.states import (
    CONTROLLER_IDS,
    DriveFault,
    DriveState,
    FaultCode,
    GatewayState,
)

# A status frame is sent every 20 ms: this long without one, the gateway is reported silent.
STATUS_STALE_S = 0.5
CONTROLLER_NAMES = {v: k for k, v in CONTROLLER_IDS.items()}
SHORT = {"EHA_SPEED_CMD": "cmd", "EHA_ENCODER": "enc", "EHA_GW_STATUS": "gw",
         "EHA_DRIVE_STATUS": "drv", "EHA_RESET_REQ": "reset", "-": "other"}


class MonitorModel:
    def __init__(self, view: BusView, trace_s: float = 10.0, trace_points: int = 400,
                 stale_s: float = STATUS_STALE_S):
        self.view = view
        self.stale_s = stale_s
        self.rates = RateMeter()
        self.gw: dict | None = None
        self.drive: dict | None = None
        self.gw_seen: float | None = None        # arrival (monotonic) of the last status
        self.position: float | None = None
        self.command: float | None = None
        self.enabled = False
        # traces decimated to trace_points over trace_s: one point per step, the last value
        self._step = trace_s / trace_points
        self.position_trace: deque[float] = deque(maxlen=trace_points)
        self.command_trace: deque[float] = deque(maxlen=trace_points)
        self._next_point = 0.0

    def feed(self, frame: DecodedFrame, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self.rates.add(frame.message, now)
        if frame.verdict != ACCEPTED:
            return
        v, role = frame.role_values, frame.role      # the drive profile's frames as roles
        if role == "EHA_GW_STATUS":
            self.gw, self.gw_seen = v, now
        elif role == "EHA_DRIVE_STATUS":
            self.drive = v
        elif role == "EHA_ENCODER":
            self.position = v["Position"]
        elif role == "EHA_SPEED_CMD":
            self.command, self.enabled = v["MotorSpeedCmd"], bool(v["Enable"])
        if now >= self._next_point and self.position is not None:
            self._next_point = now + self._step
            self.position_trace.append(self.position * 1e3)
            self.command_trace.append(self.command or 0.0)

    # -- what is shown ---------------------------------------------------------------------
    def state(self, now: float | None = None) -> str:
        """The gateway's state by name; NO_STATUS before any, SILENT once its status stops."""
        now = time.monotonic() if now is None else now
        if self.gw is None:
            return "NO_STATUS"
        if now - self.gw_seen > self.stale_s:
            return "SILENT"
        return GatewayState(int(self.gw["GwState"])).name

    def fault(self) -> str:
        return FaultCode(int(self.gw["ActiveFault"])).name if self.gw else "-"

    def gateway_line(self, now: float | None = None) -> str:
        if self.gw is None:
            return f"gateway {self.state(now)}"
        g = self.gw
        ctrl = CONTROLLER_NAMES.get(int(g["Controller"]), str(int(g["Controller"])))
        return (f"gateway {self.state(now)} fault {self.fault()} controller {ctrl} "
                f"overruns {int(g['LoopOverruns'])} rejected {int(g['RejectedFrames'])}")

    def axis_line(self) -> str:
        y = "-" if self.position is None else f"{self.position * 1e3:+.3f} mm"
        w = "-" if self.command is None else f"{self.command:+.2f} rad/s"
        return f"position {y} command {w}{'' if self.enabled else ' (disabled)'}"

    def drive_line(self) -> str:
        if self.drive is None:
            return "drive -"
        d = self.drive
        return (f"drive {DriveState(int(d['DriveState'])).name} "
                f"fault {DriveFault(int(d['DriveFault'])).name} "
                f"speed {d['MotorSpeed']:+.1f} rad/s "
                f"pA {d['PressureA'] / 1e6:.2f} MPa pB {d['PressureB'] / 1e6:.2f} MPa")

    def rates_line(self, now: float | None = None) -> str:
        r = self.rates.rates(now)
        rej = self.view.verdicts
        rates = " ".join(f"{SHORT.get(k, k)} {v:.0f}/s" for k, v in r.items()) or "no frames"
        seen = ", ".join(f"{k} {n}" for k, n in sorted(rej.items())) or "none"
        return f"frames {rates} | rejected here: {seen}"

    def status_line(self, now: float | None = None) -> str:
        """One line for --plain: gateway, axis, drive, rates."""
        return " | ".join((self.gateway_line(now), self.axis_line(), self.drive_line(),
                           self.rates_line(now)))
