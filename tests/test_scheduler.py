"""The fixed-rate scheduler's requests to the kernel, made for the loop's thread only."""

import os
import threading

import pytest

from eha_hil.timing.clock import SimClock
from eha_hil.timing.scheduler import (
    LOOP_SLICE_NS,
    run_fixed_rate,
    short_slice,
    time_slice_ns,
    timer_slack_ns,
)


def _in_thread(fn):
    out = {}
    th = threading.Thread(target=lambda: out.update(fn()))
    th.start()
    th.join()
    return out


def _kernel_takes_slices() -> bool:
    return _in_thread(lambda: {"ok": short_slice()}).get("ok", False)


def test_the_loop_thread_gets_a_tight_timer_slack_and_a_short_slice():
    if timer_slack_ns() is None or not _kernel_takes_slices():
        pytest.skip("no prctl timer slack or no sched_setattr slice (Linux >= 6.12) here")

    def loop():
        before = (timer_slack_ns(), time_slice_ns())
        run_fixed_rate(SimClock(), 1e-3, lambda d, late: None, threading.Event(), cycles=3)
        return {"before": before, "after": (timer_slack_ns(), time_slice_ns())}

    got = _in_thread(loop)
    assert got["after"] == (1, LOOP_SLICE_NS) and got["before"] != got["after"]


def test_a_short_slice_keeps_the_threads_nice_value():
    if not _kernel_takes_slices():
        pytest.skip("no sched_setattr slice (Linux >= 6.12) here")

    def niced():
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, 7)
        ok = short_slice(200_000)
        return {"ok": ok, "nice": os.getpriority(os.PRIO_PROCESS, tid), "slice": time_slice_ns()}

    assert _in_thread(niced) == {"ok": True, "nice": 7, "slice": 200_000}


def test_a_real_time_thread_is_left_as_it_is():
    def fifo():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except (OSError, AttributeError):
            return {"granted": False}
        ok = short_slice()
        return {"granted": True, "ok": ok, "policy": os.sched_getscheduler(0)}

    got = _in_thread(fifo)
    if not got["granted"]:
        pytest.skip("SCHED_FIFO refused here")
    assert got == {"granted": True, "ok": False, "policy": os.SCHED_FIFO}
