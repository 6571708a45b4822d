"""The gateway as a systemd service: readiness, watchdog and status, fed from the loop.

:class:`ServiceMonitor` runs after each cycle of the gateway, in the loop's own thread (never a
side thread: a loop that hangs must stop feeding the watchdog, so that systemd kills it and the
drive's command watchdog stops the motor):

- ``READY=1`` after the first cycle: the configuration was valid, the DBC checked, the
  stability check passed, the bus is open, the real-time request answered, and the loop runs
  (state ``WAIT_FEEDBACK`` or later).
- ``WATCHDOG=1`` every quarter of ``$WATCHDOG_USEC``, so that no gap reaches half of it even
  when a cycle is late.
- ``STATUS=`` once a second: state, active fault, RMS tracking error of the last second,
  overruns, rejected frames (``systemctl status`` is the dashboard).
- ``STOPPING=1`` at shutdown, before the disabled zero-speed frames.

It also drives the :class:`~eha_hil.records.eventlog.EventLog`. Every notification is one
non-blocking datagram (:mod:`eha_hil.service.notify`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from eha_hil.records.eventlog import EventLog
from eha_hil.safety.states import FaultCode, GatewayState
from eha_hil.service.notify import Notifier

STATUS_PERIOD_S = 1.0
_CONTROLLED = (GatewayState.ARMING, GatewayState.RUNNING)


def _fault(gw) -> str:
    return FaultCode(gw.fault).name if gw.fault != FaultCode.NONE else "none"


def status_line(gw, rms_error_m: float | None) -> str:
    fault = _fault(gw)
    rms = "n/a" if rms_error_m is None else f"{rms_error_m * 1e6:.1f} um"
    return (f"{gw.state.name}, fault {fault}, rms error {rms} (last 1 s), overruns "
            f"{gw.overruns}, rejected frames {gw.receiver.rejected_total}")


def recent_rms_error(gw, cycles: int) -> float | None:
    """RMS of sample minus reference over the last ``cycles`` cycles while controlled."""
    rows = gw.recorder.latest(cycles)
    sel = np.isin(rows["state"], _CONTROLLED) & np.isfinite(rows["y"]) & np.isfinite(
        rows["ref_sample"])
    if not sel.any():
        return None
    return float(np.sqrt(np.mean((rows["y"][sel] - rows["ref_sample"][sel]) ** 2)))


class ServiceMonitor:
    def __init__(self, notifier: Notifier, events: EventLog | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 status_period_s: float = STATUS_PERIOD_S):
        self.notifier = notifier
        self.events = events
        self.clock = clock
        self.status_period_s = status_period_s
        self.ping_every_s = notifier.watchdog_s / 4 if notifier.watchdog_s else math.inf
        self.ready = False
        self._last_ping = -math.inf
        self._last_status = -math.inf

    def after_cycle(self, gw) -> None:
        if self.events is not None:
            self.events.observe(gw)
        if not self.notifier.enabled:
            return
        now = self.clock()
        out = []
        if not self.ready:
            out.append("READY=1")
            self.ready = True
        if now - self._last_ping >= self.ping_every_s:
            out.append("WATCHDOG=1")
            self._last_ping = now
        if now - self._last_status >= self.status_period_s:
            rms = recent_rms_error(gw, max(1, round(self.status_period_s * gw.cfg.timing.rate_hz)))
            out.append("STATUS=" + status_line(gw, rms))
            self._last_status = now
        if out:
            self.notifier.send(*out)

    def stopping(self, gw) -> None:
        """Before the shutdown frames."""
        if self.events is not None:
            self.events.close(gw)
        self.notifier.send("STOPPING=1", f"STATUS=stopping: {gw.state.name}, fault {_fault(gw)}")

    def refused(self, reason: str) -> None:
        """The run refused to start: say why where ``systemctl status`` shows it."""
        self.notifier.send("STATUS=refused: " + " ".join(reason.split()))
