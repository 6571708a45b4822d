"""The fixed-rate scheduler of every real-time loop: absolute deadlines, skips instead of bursts.

``run_fixed_rate`` is what the gateway, the simulated drive and ``eha-hil bench`` run on
(``from eha_hil.runner import run_fixed_rate`` still works). Before its first wait the loop's
thread asks the kernel for a timer slack of 1 ns (:func:`tight_timer_slack`): by default Linux
may defer a sleeping thread's wake-up by up to 50 us to batch timers, which is, unasked, 5 % of
a 1 kHz period of lateness on every cycle. Unprivileged and per thread; elsewhere a no-op.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import sys
import threading
from collections.abc import Callable

PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30


def _libc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    except OSError:
        return None


_LIBC = _libc()


def timer_slack_ns() -> int | None:
    """The calling thread's timer slack, or None where it cannot be read."""
    if _LIBC is None:
        return None
    value = _LIBC.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    return None if value < 0 else int(value)


def tight_timer_slack(ns: int = 1) -> bool:
    """Timer slack of the calling thread to ``ns``; True if the kernel took it."""
    if _LIBC is None:
        return False
    return _LIBC.prctl(PR_SET_TIMERSLACK, int(ns), 0, 0, 0) == 0


def run_fixed_rate(clock, period: float, cycle: Callable[[float, float], None],
                   stop: threading.Event, cycles: int | None = None, t0: float | None = None,
                   timer_slack: bool = True) -> int:
    """Call ``cycle(deadline, lateness)`` at absolute deadlines ``t0 + k*period``.

    Never ``sleep(period)``: each wait is towards an absolute deadline, so lateness does not
    accumulate. A cycle that wakes more than a period late skips the deadlines already passed
    rather than bursting to catch up; the skipped deadlines are counted and returned.
    ``timer_slack=False`` keeps the thread's default slack (the naive loop of the benchmark).
    """
    if timer_slack:
        tight_timer_slack()
    t0 = clock.now() if t0 is None else t0
    k = 0
    missed = 0
    while not stop.is_set() and (cycles is None or k < cycles):
        deadline = t0 + k * period
        woke = clock.sleep_until(deadline)
        late = woke - deadline
        if late >= period:
            skipped = int(late // period)
            missed += skipped
            k += skipped
            deadline = t0 + k * period
            late = woke - deadline
        cycle(deadline, late)
        k += 1
    return missed
