"""Per-cycle records of the gateway: a preallocated ring buffer, no allocation per cycle."""

from __future__ import annotations

import numpy as np

CYCLE_FIELDS = (
    ("t", "f8"),            # cycle deadline [s] on the gateway clock
    ("t_scn", "f8"),        # scenario time at the deadline [s] (NaN before arming)
    ("lateness", "f8"),     # wake-up time minus deadline [s]
    ("compute", "f8"),      # receive to send, measured [s]
    ("age", "f8"),          # age of the encoder sample used (NaN: none this cycle) [s]
    ("y", "f8"),            # position sample used [m] (NaN: none)
    ("ref", "f8"),          # reference at the deadline [m] (NaN outside arming/running)
    ("ref_sample", "f8"),   # reference at the instant the sample was taken (for the error)
    ("command", "f8"),      # speed sent [rad/s]
    ("enable", "i1"),
    ("state", "i1"),
    ("fault", "i1"),
    ("x1", "f8"), ("x2", "f8"), ("x3", "f8"), ("d", "f8"),   # observer estimates
    ("kd", "f8"),
    ("rejected", "i8"),     # received frames rejected so far
    ("send_failures", "i8"),
)


class CycleRecorder:
    """Keeps the last ``capacity`` cycles; :meth:`rows` returns them oldest first."""

    def __init__(self, capacity: int = 600_000):
        if capacity <= 0:
            raise ValueError(f"recorder capacity must be > 0, got {capacity}")
        self.capacity = capacity
        self._buf = np.zeros(capacity, dtype=list(CYCLE_FIELDS))
        self._buf["ref"] = np.nan
        self._buf["ref_sample"] = np.nan
        self._buf["t_scn"] = np.nan
        self.count = 0

    def append(self, row: tuple) -> None:
        """One cycle, its values in the order of ``CYCLE_FIELDS``."""
        self._buf[self.count % self.capacity] = row
        self.count += 1

    def rows(self) -> np.ndarray:
        if self.count <= self.capacity:
            return self._buf[: self.count].copy()
        i = self.count % self.capacity
        return np.concatenate([self._buf[i:], self._buf[:i]])

    def latest(self, n: int) -> np.ndarray:
        """The last ``n`` cycles (fewer at the start), oldest first: a copy of n rows only."""
        n = min(n, self.count, self.capacity)
        end = self.count % self.capacity
        if n <= end:
            return self._buf[end - n:end].copy()
        return np.concatenate([self._buf[self.capacity - (n - end):], self._buf[:end]])
