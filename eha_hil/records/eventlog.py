"""Events of a run as log lines, as they happen, for journald or a terminal.

:class:`EventLog` watches the gateway from the loop, after each cycle: a changed state, a new
fault event (code and detail), a reset (FAULT -> WAIT_FEEDBACK), missed deadlines (bursts
summed and logged at most once per ``overrun_interval_s``). Comparing three values per cycle is
all it costs the loop; the line itself goes through a :class:`logging.handlers.QueueHandler` to
a writer thread (:func:`logging_to_stderr`), so no write ever blocks a cycle.

Under systemd, stderr is the journal (``$JOURNAL_STREAM`` names it): lines then carry the
syslog priority prefix (``<3>``) that journald turns into the entry's level, and no time stamp
(the journal has its own).
"""

from __future__ import annotations

import contextlib
import logging
import logging.handlers
import os
import queue
import sys
import time
from collections.abc import Callable, Iterator

from eha_hil.safety.states import FaultCode, GatewayState

LOG_LEVELS = ("debug", "info", "warning", "error")
LOGGER = "eha_hil"
_SYSLOG_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
                    logging.CRITICAL: 2}

log = logging.getLogger("eha_hil.events")


class EventLog:
    def __init__(self, logger: logging.Logger = log, overrun_interval_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        self.log = logger
        self.overrun_interval_s = overrun_interval_s
        self.clock = clock
        self._state = GatewayState.START
        self._faults = 0
        self._overruns = 0
        self._pending_overruns = 0
        self._pending_since: float | None = None
        self._last_overrun_log = -float("inf")

    def observe(self, gw) -> None:
        """After a cycle of ``gw`` (a :class:`~eha_hil.gateway.cycle.Gateway`)."""
        if gw.state != self._state or len(gw.fault_events) != self._faults:
            self._state_and_faults(gw)
        if gw.overruns != self._overruns:
            self._pending_overruns += gw.overruns - self._overruns
            self._overruns = gw.overruns
            if self._pending_since is None:
                self._pending_since = self.clock()
        if self._pending_overruns:
            # held back by the rate limit until the interval has passed, burst or not
            now = self.clock()
            if now - self._last_overrun_log >= self.overrun_interval_s:
                self._log_overruns(gw, now)

    def close(self, gw=None) -> None:
        """At the end of the run: overruns still held back by the rate limit."""
        if self._pending_overruns:
            self._log_overruns(gw, self.clock())

    def _state_and_faults(self, gw) -> None:
        where = {"cycle": gw.cycle_index - 1}
        for ev in gw.fault_events[self._faults:]:
            self.log.error("fault %s at t = %.4f s: %s", ev.code.name, ev.t_run, ev.detail,
                           extra={**where, "fault": ev.code.name})
        self._faults = len(gw.fault_events)
        previous, self._state = self._state, gw.state
        if previous == gw.state:
            return
        if previous == GatewayState.FAULT and gw.state == GatewayState.WAIT_FEEDBACK:
            self.log.warning("reset: fault cleared, waiting for feedback", extra=where)
        level = logging.WARNING if gw.state == GatewayState.FAULT else logging.INFO
        fault = f" ({FaultCode(gw.fault).name})" if gw.state == GatewayState.FAULT else ""
        self.log.log(level, "state %s -> %s%s", previous.name,
                     gw.state.name, fault, extra={**where, "state": gw.state.name})

    def _log_overruns(self, gw, now: float) -> None:
        span = now - (self._pending_since if self._pending_since is not None else now)
        self.log.warning("%d deadline(s) missed%s (%d in all)", self._pending_overruns,
                         f" over the last {span:.1f} s" if span > 0 else "", self._overruns,
                         extra={"cycle": gw.cycle_index - 1 if gw is not None else -1})
        self._pending_overruns = 0
        self._pending_since = None
        self._last_overrun_log = now


class _JournalFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        prio = _SYSLOG_PRIORITY.get(record.levelno, 6)
        return "\n".join(f"<{prio}>{line}" for line in super().format(record).splitlines())


def stderr_is_journal() -> bool:
    """``$JOURNAL_STREAM`` is ``DEVICE:INODE`` of the journal's socket when systemd connected
    stderr to it (systemd.exec(5)); a redirected stderr no longer matches."""
    try:
        dev, ino = (int(x) for x in os.environ.get("JOURNAL_STREAM", "").split(":"))
        st = os.fstat(sys.stderr.fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return (st.st_dev, st.st_ino) == (dev, ino)


@contextlib.contextmanager
def logging_to_stderr(level: str = "info", stream=None) -> Iterator[logging.Logger]:
    """The ``eha_hil`` loggers to stderr through a queue and a writer thread; on exit the queue
    is drained and the thread stopped (every exit path, so no line is lost)."""
    if level not in LOG_LEVELS:
        raise ValueError(f"log level must be one of {', '.join(LOG_LEVELS)}, got {level!r}")
    stream = sys.stderr if stream is None else stream
    handler = logging.StreamHandler(stream)
    if stream is sys.stderr and stderr_is_journal():
        handler.setFormatter(_JournalFormatter("%(name)s: %(message)s"))
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    q: queue.SimpleQueue = queue.SimpleQueue()
    queue_handler = logging.handlers.QueueHandler(q)
    listener = logging.handlers.QueueListener(q, handler)
    root = logging.getLogger(LOGGER)
    old_level, old_propagate = root.level, root.propagate
    root.setLevel(level.upper())
    root.propagate = False
    root.addHandler(queue_handler)
    listener.start()
    try:
        yield root
    finally:
        root.removeHandler(queue_handler)
        listener.stop()
        handler.flush()
        root.setLevel(old_level)
        root.propagate = old_propagate
