"""How late the simulated drive's ticks ran, in the real-time demo: the figures the drive keeps
of itself (in its thread or its own process) so that a fault its stall caused says so
(:func:`eha_hil.runs.realtime_demo.fault_cause`). Light on imports: the drive's process loads it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eha_hil.timing import realtime

# A tick later than this many periods is a stall worth naming (shorter ones the gateway's
# sample-age handling absorbs).
STALL_PERIODS = 1.0


@dataclass(frozen=True)
class Stall:
    """The drive's tick due at ``due`` ran at ``ran`` (drive clock = gateway clock here)."""

    due: float
    ran: float

    @property
    def late_s(self) -> float:
        return self.ran - self.due


class DriveLateness:
    """How late each tick of the simulated drive ran, and the stalls among them.

    Lateness is measured from the tick's deadline on the drive's own schedule: a tick that
    skipped deadlines (woke more than a period late) counts from the first one it missed.
    """

    def __init__(self, period: float, capacity: int):
        self.period = period
        self.late = np.zeros(capacity)   # preallocated: ring of the last ``capacity`` ticks
        self.count = 0
        self.stalls: list[Stall] = []
        self._next_due: float | None = None

    def tick(self, deadline: float, now: float) -> None:
        due = deadline if self._next_due is None else min(deadline, self._next_due)
        late = now - due
        self.late[self.count % self.late.size] = late
        self.count += 1
        if late > STALL_PERIODS * self.period:
            self.stalls.append(Stall(due, now))
        self._next_due = deadline + self.period

    def summary(self) -> dict:
        late = self.late[: min(self.count, self.late.size)]
        if not late.size:
            return {"ticks": 0}
        longest = max(self.stalls, key=lambda s: s.late_s, default=None)
        return {"ticks": self.count,
                "lateness_p50_s": float(np.percentile(late, 50)),
                "lateness_p99_s": float(np.percentile(late, 99)),
                "lateness_max_s": float(np.max(late)),
                "stalls": len(self.stalls),
                "longest_stall_s": None if longest is None else longest.late_s}


def describe_grant(grant: realtime.RealtimeGrant) -> str:
    refused = f" (refused: {'; '.join(grant.refused)})" if grant.refused else ""
    return f"{grant.policy} priority {grant.priority}, CPU {','.join(map(str, grant.cpu))}{refused}"
