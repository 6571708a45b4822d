"""Per-cycle records of the gateway: a preallocated ring buffer, no allocation per cycle.

The ring is what a run keeps in RAM; :mod:`eha_hil.records.sink` streams it to disk as it fills
(:meth:`CycleRecorder.since`), so that a service running for days keeps a bounded window here
and the whole run in its files. Units of each field: :data:`UNITS`.
"""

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


# Units of the fields above, for file headers and metadata ("" where there is none); a field
# added above without an entry here is recorded all the same, without a unit.
UNITS = {"t": "s", "t_scn": "s", "lateness": "s", "compute": "s", "age": "s", "y": "m",
         "ref": "m", "ref_sample": "m", "command": "rad/s", "x1": "m", "x2": "m/s",
         "x3": "m/s^2", "d": "m/s^3", "kd": "1/s", "rejected": "frames",
         "send_failures": "frames"}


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

    def since(self, start: int) -> tuple[np.ndarray, int]:
        """The cycles numbered ``start`` .. ``count - 1`` still in the ring, oldest first, and
        how many of those the ring had already overwritten (lost to a reader that lagged).

        Safe against one writer appending meanwhile (the gateway's thread): a row is complete
        once ``count`` covers it, and rows overwritten during the copy are dropped and counted.
        """
        end = self.count
        first = max(start, end - self.capacity)
        i, j = first % self.capacity, end % self.capacity
        if end - first == self.capacity or (j < i):
            out = np.concatenate([self._buf[i:], self._buf[:j]])
        else:
            out = self._buf[i:j].copy()
        overwritten = max(0, self.count - self.capacity - first)   # appended during the copy
        return out[overwritten:], first - start + overwritten

    def latest(self, n: int) -> np.ndarray:
        """The last ``n`` cycles (fewer at the start), oldest first: a copy of n rows only."""
        return self.since(self.count - min(n, self.count, self.capacity))[0]
