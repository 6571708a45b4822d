"""The fixed-rate scheduler of every real-time loop: absolute deadlines, skips instead of bursts.

``run_fixed_rate`` is what the gateway, the simulated drive and ``eha-hil bench`` run on. Before
its first wait the loop's thread asks the kernel for two things, both unprivileged and per
thread (elsewhere no-ops):

- a timer slack of 1 ns (:func:`tight_timer_slack`): by default Linux may defer a sleeping
  thread's wake-up by up to 50 us to batch timers, which is, unasked, 5 % of a 1 kHz period of
  lateness on every cycle;
- a short time slice (:func:`short_slice`, Linux 6.12 and later, for a thread of the normal
  policy): the EEVDF scheduler lets a waking thread preempt the running one when its virtual
  deadline is earlier, and that deadline is a slice after its start: with the default slice
  (0.7-3 ms) a loop woken on a core that another process keeps busy can wait out that
  process's slice, a period or more late. The loop runs for tens of microseconds a period;
  0.1 ms is its real need.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import platform
import sys
import threading
from collections.abc import Callable

PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30
LOOP_SLICE_NS = 100_000        # the shortest slice the kernel takes (0.1 ms)
# sched_setattr / sched_getattr: not in Python's os module; numbers per architecture
_SCHED_ATTR_CALLS = {"x86_64": (314, 315), "aarch64": (274, 275)}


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


class _SchedAttr(ctypes.Structure):
    """``struct sched_attr`` up to ``sched_period`` (SCHED_ATTR_SIZE_VER0, 48 bytes)."""

    _fields_ = [("size", ctypes.c_uint32), ("sched_policy", ctypes.c_uint32),
                ("sched_flags", ctypes.c_uint64), ("sched_nice", ctypes.c_int32),
                ("sched_priority", ctypes.c_uint32), ("sched_runtime", ctypes.c_uint64),
                ("sched_deadline", ctypes.c_uint64), ("sched_period", ctypes.c_uint64)]


def _sched_attr() -> _SchedAttr | None:
    """The calling thread's scheduling attributes, or None where they cannot be read."""
    calls = _SCHED_ATTR_CALLS.get(platform.machine())
    if _LIBC is None or calls is None:
        return None
    attr = _SchedAttr()
    if _LIBC.syscall(calls[1], 0, ctypes.byref(attr), ctypes.sizeof(attr), 0) != 0:
        return None
    return attr


def time_slice_ns() -> int | None:
    """The calling thread's time slice request (0 or the default where it made none), or
    None where the kernel does not tell."""
    attr = _sched_attr()
    return None if attr is None else int(attr.sched_runtime)


def short_slice(ns: int = LOOP_SLICE_NS) -> bool:
    """Ask for a time slice of ``ns`` for the calling thread, if it runs under the normal
    policy (a real-time one, :mod:`eha_hil.timing.realtime`, is left alone: it preempts anyway); its
    nice value and everything else stay. True if the kernel took it."""
    attr = _sched_attr()
    if attr is None or attr.sched_policy != getattr(os, "SCHED_OTHER", 0):
        return False
    attr.size = ctypes.sizeof(attr)
    attr.sched_flags = 0
    attr.sched_runtime = int(ns)
    calls = _SCHED_ATTR_CALLS[platform.machine()]
    return _LIBC.syscall(calls[0], 0, ctypes.byref(attr), 0) == 0


def run_fixed_rate(clock, period: float, cycle: Callable[[float, float], None],
                   stop: threading.Event, cycles: int | None = None, t0: float | None = None,
                   timer_slack: bool = True) -> int:
    """Call ``cycle(deadline, lateness)`` at absolute deadlines ``t0 + k*period``.

    Never ``sleep(period)``: each wait is towards an absolute deadline, so lateness does not
    accumulate. A cycle that wakes more than a period late skips the deadlines already passed
    rather than bursting to catch up; the skipped deadlines are counted and returned.
    The clock is told the period (``clock.pace``): a real-time clock that learns how early to
    wake (:class:`~eha_hil.timing.clock.WakeLead`) keeps that lead within a share of it.
    ``timer_slack=False`` keeps the thread's default slack and slice.
    """
    if timer_slack:
        tight_timer_slack()
        short_slice()
    clock.pace(period)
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


@contextlib.contextmanager
def realtime_gc(bounded: bool = True):
    """Short garbage-collector pauses in the loop: what exists at start is frozen out of the
    collector's reach, and for a run of bounded length collection is off until it ends
    (per-cycle garbage is freed by reference counting). An unbounded run (the service) keeps
    collecting, over the few objects it makes."""
    gc.collect()
    gc.freeze()
    if bounded:
        gc.disable()
    try:
        yield
    finally:
        gc.enable()
        gc.unfreeze()
