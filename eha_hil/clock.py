"""Clocks of the loop: real time with absolute deadlines, or simulated time for lock-step.

The controller, observer and codecs never read a clock; the loop asks its clock for the time and
hands it down. ``now()`` is the time base of deadlines and of the sample stamps the drive puts in
``EHA_ENCODER`` (CLOCK_MONOTONIC is one clock for every process of a host); ``bus_time()`` is
the time base of the timestamps python-can puts on received frames.
"""

from __future__ import annotations

import time


class MonotonicClock:
    """Real time. ``sleep_until`` sleeps towards an absolute deadline, then spins the rest.

    Sleeping is relative in Python, so the remaining time is recomputed from the absolute
    deadline each time: lateness never accumulates from cycle to cycle. ``spin_s`` trades CPU
    for precision: the last part before the deadline is spent polling rather than sleeping.
    """

    def __init__(self, spin_s: float = 0.0002):
        self.spin_s = spin_s
        self._bus_offset = time.time() - time.monotonic()

    def now(self) -> float:
        return time.monotonic()

    def bus_time(self) -> float:
        return time.time()

    def to_local(self, bus_timestamp: float) -> float:
        """A python-can frame timestamp (time.time base) on this clock."""
        return bus_timestamp - self._bus_offset

    def sleep_until(self, deadline: float) -> float:
        remaining = deadline - time.monotonic()
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.monotonic() < deadline:
            pass
        return time.monotonic()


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

    def sleep_until(self, deadline: float) -> float:
        self.t = max(self.t, deadline)
        return self.t
