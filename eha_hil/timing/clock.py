"""Clocks of the loop: real time with absolute deadlines, or simulated time for lock-step.

The controller, observer and codecs never read a clock; the loop asks its clock for the time and
hands it down. ``now()`` is the time base of deadlines and of the sample stamps the drive puts in
``EHA_ENCODER`` (CLOCK_MONOTONIC is one clock for every process of a host); ``bus_time()`` is
the time base of the timestamps python-can puts on received frames.

A real-time wait (:meth:`MonotonicClock.sleep_until`) sleeps to ``deadline - lead`` and spins
the rest. ``[timing] spin_s`` is that lead: a fixed number of seconds, or ``"auto"``, the
:class:`WakeLead` the clock learns from its own sleeps: how late ``time.sleep`` returns on this
host (a halted virtual CPU's wake-up through the hypervisor, a C-state's exit, the timer's
slack), a high quantile of it over the last second, so that nearly every wake-up ends before
the deadline and only the rest is spun.
"""

from __future__ import annotations

import math
import time

import numpy as np

from eha_hil.config import ConfigError

AUTO = "auto"                 # [timing] spin_s: the lead learned by WakeLead
# The lead's quantile of the recent oversleeps: the 1 % of wake-ups beyond it come late by the
# excess, and every one below it costs the difference in spinning. tools/dev/bench_wake_lead.py
# replays this host's recorded oversleeps through the choices: the p99 leaves a p99 lateness
# of 1-13 us for 3-6 % of a core, the p95 22-33 us for 2 %, a fixed 100 us spin 9-10 %.
LEAD_QUANTILE = 0.99
LEAD_WINDOW = 1000            # oversleeps the quantile is over: the last second at 1 kHz
LEAD_EVERY = 100              # the quantile recomputed every this many sleeps (not per cycle)
LEAD_MARGIN_S = 5e-6          # on top: the quantile of a window is an estimate
# The lead never exceeds this share of the loop's period: a host stall that fills the window
# with milliseconds of oversleep must not make the loop spin most of each period.
MAX_LEAD_SHARE = 0.3
DEFAULT_MAX_LEAD_S = 3e-4     # until the loop says its period (pace): 0.3 of 1 kHz's


def check_spin_s(field: str, value: float | str, period: float | None = None,
                 period_of: str = "a period") -> None:
    """A value of ``[timing] spin_s``: ``"auto"`` or a finite number of seconds >= 0, and
    shorter than the ``period`` of the loop that waits with it (``period_of`` names it in the
    message), or that loop would never sleep."""
    if value == AUTO:
        return
    if isinstance(value, str):
        raise ConfigError(field, f'must be "{AUTO}" (the lead learned from how late this '
                                 f"host's sleeps end) or a number of seconds >= 0; got {value!r}")
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
            math.isfinite(value) and value >= 0):
        raise ConfigError(field, f'must be a finite number of seconds >= 0 or "{AUTO}"; got '
                                 f"{value!r}")
    if period is not None and value >= period:
        raise ConfigError(field, f"{value:g} s is {period_of} ({period:g} s) or more: the loop "
                                 f"would never sleep")


class WakeLead:
    """How much earlier than its deadline a loop asks to wake: a high quantile of its recent
    oversleeps (wake-up minus the time asked for) that a lead within ``[0, max_s]`` can meet,
    plus a margin, within ``[0, max_s]``.

    Pure: fed oversleeps (:meth:`observe`), it gives the lead. Each sleep costs an assignment
    into a ring of the last ``window``; :meth:`refresh` recomputes the quantile over it once
    ``every`` sleeps have been seen since the last time (a partition of ``window`` numbers,
    10-30 us; the clock calls it before a sleep, where the time is the sleep's, never between
    a wake-up and its deadline), and does nothing otherwise. Until the first estimate the lead
    is ``max_s``: on time from the first cycle, at the price of a spin. A
    burst of longer oversleeps raises the lead for as long as it is in the window (``window``
    sleeps), then the lead falls back.
    """

    def __init__(self, max_s: float = DEFAULT_MAX_LEAD_S, quantile: float = LEAD_QUANTILE,
                 window: int = LEAD_WINDOW, every: int = LEAD_EVERY,
                 margin_s: float = LEAD_MARGIN_S):
        if not 0.0 <= quantile <= 1.0:
            raise ValueError(f"quantile must be in [0, 1], got {quantile!r}")
        if window < 1 or every < 1:
            raise ValueError(f"window and every must be >= 1, got {window!r}, {every!r}")
        if not (margin_s >= 0 and max_s >= 0):
            raise ValueError(f"margin_s and max_s must be >= 0, got {margin_s!r}, {max_s!r}")
        self.quantile, self.window, self.every, self.margin_s = quantile, window, every, margin_s
        self.max_s = max_s
        self.lead_s = max_s
        self.observed = 0                # sleeps seen, in all
        self._ring = np.zeros(window)
        self._i = 0
        self._due = every

    def limit(self, max_s: float) -> None:
        """The lead's upper bound from now on (the loop's :data:`MAX_LEAD_SHARE` of a period)."""
        if not max_s >= 0:
            raise ValueError(f"max_s must be >= 0, got {max_s!r}")
        self.max_s = max_s
        # before any sleep the lead is its bound (on time from the first cycle), then within it
        self.lead_s = max_s if self.observed == 0 else min(self.lead_s, max_s)

    def observe(self, oversleep_s: float) -> None:
        """One sleep's oversleep (an early return, which sleeps do not make, counts as 0)."""
        self._ring[self._i] = oversleep_s if oversleep_s > 0.0 else 0.0
        self._i = self._i + 1 if self._i + 1 < self.window else 0
        self.observed += 1

    def refresh(self) -> None:
        """The lead recomputed if ``every`` sleeps were seen since it last was."""
        if self.observed < self._due:
            return
        self._due = self.observed + self.every
        seen = self._ring if self.observed >= self.window else self._ring[: self.observed]
        # Oversleeps beyond the bound (a host stall of milliseconds) are late whatever lead
        # the loop takes: counted, they would set the lead to the bound, a spin of a third of
        # each period that buys nothing. The quantile is of the others, those a lead can meet.
        coverable = seen[seen <= self.max_s]
        if coverable.size == 0:
            self.lead_s = self.max_s
            return
        k = int(self.quantile * (coverable.size - 1) + 0.5)
        q = float(np.partition(coverable, k)[k])
        self.lead_s = min(self.max_s, q + self.margin_s)


class MonotonicClock:
    """Real time. ``sleep_until`` sleeps to ``deadline - lead``, then spins to the deadline.

    Sleeping is relative in Python, so the sleep is recomputed from the absolute deadline each
    time: lateness never accumulates from cycle to cycle. The lead (``spin_s``) trades CPU for
    precision: a fixed number of seconds, or ``"auto"``, a :class:`WakeLead` of this clock's
    own sleeps, bounded by the loop's period (:meth:`pace`). ``now`` and ``sleep`` are the
    time source and the sleep (a fake in tests).
    """

    def __init__(self, spin_s: float | str = 0.0, *, now=time.monotonic, sleep=time.sleep):
        check_spin_s("spin_s", spin_s)
        self.spin_s = spin_s
        self.wake_lead = WakeLead() if spin_s == AUTO else None
        self._fixed_lead = 0.0 if spin_s == AUTO else float(spin_s)
        self._now, self._sleep = now, sleep
        self._bus_offset = time.time() - time.monotonic()

    def pace(self, period: float) -> None:
        """The loop's period (``run_fixed_rate`` tells it): the learned lead stays within
        :data:`MAX_LEAD_SHARE` of it."""
        if self.wake_lead is not None:
            self.wake_lead.limit(MAX_LEAD_SHARE * period)

    @property
    def lead_s(self) -> float:
        """How long before a deadline the next wait stops sleeping."""
        return self._fixed_lead if self.wake_lead is None else self.wake_lead.lead_s

    def wake_lead_report(self) -> dict:
        """What a run reports of its waits: the setting and the lead in force at the end."""
        return {"spin_s": self.spin_s, "learned": self.wake_lead is not None,
                "lead_us": self.lead_s * 1e6}

    def now(self) -> float:
        return self._now()

    def bus_time(self) -> float:
        return time.time()

    def to_local(self, bus_timestamp: float) -> float:
        """A python-can frame timestamp (time.time base) on this clock."""
        return bus_timestamp - self._bus_offset

    def sleep_until(self, deadline: float) -> float:
        now, learned = self._now, self.wake_lead
        if learned is None:
            wake = deadline - self._fixed_lead
        else:
            learned.refresh()               # now, out of the sleep's time
            wake = deadline - learned.lead_s
        remaining = wake - now()
        if remaining > 0.0:
            self._sleep(remaining)
            if learned is not None:
                learned.observe(now() - wake)
        while now() < deadline:
            pass
        return now()


class SimClock:
    """Simulated time for lock-step runs: advances only when told to."""

    def __init__(self, t0: float = 0.0):
        self.t = t0

    def now(self) -> float:
        return self.t

    def bus_time(self) -> float:
        return self.t

    def to_local(self, bus_timestamp: float) -> float:
        return bus_timestamp

    def pace(self, period: float) -> None:
        """Nothing to learn: simulated time is never late."""

    def sleep_until(self, deadline: float) -> float:
        self.t = max(self.t, deadline)
        return self.t
