"""Real time by request: SCHED_FIFO, CPU affinity and locked memory for the loop's thread.

``[timing] realtime`` says how hard to ask:

- ``off``: ask for nothing (what a development machine wants); the grant still reports what
  the thread has, e.g. a policy the service manager set.
- ``auto``: ask for all of it, log once what was granted and what was not, run either way.
- ``required``: refuse to start (:class:`~eha_hil.config.ConfigError`, exit 2) unless all of it
  is granted, naming what was refused and the limit to raise.

The CPU latency request (``[timing] cpu_latency_us``, :mod:`eha_hil.timing.cpu_latency`) is held
beside it for the run; with ``required`` it is required too.

Scheduling policy and affinity are per thread on Linux: they are asked for in the thread that
runs the loop, after the helper threads (log writer, frame log) exist, which keep the default
policy. The report is read back from the kernel, not taken from the request.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass

from eha_hil.config import ConfigError

REALTIME_MODES = ("off", "auto", "required")
_MCL_CURRENT, _MCL_FUTURE = 1, 2
_POLICY_NAMES = {getattr(os, f"SCHED_{name.upper()}"): name
                 for name in ("other", "fifo", "rr", "batch", "idle")
                 if hasattr(os, f"SCHED_{name.upper()}")}

log = logging.getLogger("eha_hil.timing.realtime")


@dataclass(frozen=True)
class RealtimeGrant:
    """What the loop's thread has (read back after the request), and what was refused."""

    mode: str
    policy: str
    priority: int
    cpu: tuple[int, ...]
    memory_locked: bool
    refused: tuple[str, ...] = ()

    def as_dict(self) -> dict:
        return {"mode": self.mode, "policy": self.policy, "priority": self.priority,
                "cpu": list(self.cpu), "memory_locked": self.memory_locked,
                "refused": list(self.refused)}

    def describe(self) -> str:
        cpus = ",".join(map(str, self.cpu))
        return (f"policy {self.policy} priority {self.priority}, CPU {cpus}, memory "
                f"{'locked' if self.memory_locked else 'not locked'}")


# -- the system calls (module functions, so that a test can deny them) ------------------------
def _set_fifo(priority: int) -> None:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


def _set_affinity(cpu: int) -> None:
    os.sched_setaffinity(0, {cpu})


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


def _mlockall() -> None:
    if _libc().mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def _munlockall() -> None:
    _libc().munlockall()


def _memory_locked() -> bool:
    """VmLck of this process (Linux); False where /proc does not tell."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmLck:"):
                    return int(line.split()[1]) > 0
    except OSError:
        pass
    return False


def current(mode: str = "off", refused: tuple[str, ...] = ()) -> RealtimeGrant:
    """What the calling thread has now."""
    policy = os.sched_getscheduler(0)
    return RealtimeGrant(mode, _POLICY_NAMES.get(policy, str(policy)),
                         os.sched_getparam(0).sched_priority,
                         tuple(sorted(os.sched_getaffinity(0))), _memory_locked(), refused)


# -- the request ---------------------------------------------------------------------------
def request(mode: str, priority: int, cpu: int | None, lock_memory: bool,
            who: str = "the loop") -> RealtimeGrant:
    """Ask for what ``mode`` says (see the module docstring) for the calling thread, ``who``
    in the log; the grant, read back."""
    if mode == "off":
        return current(mode)
    refused = []
    try:
        _set_fifo(priority)
    except OSError as err:
        refused.append(f"SCHED_FIFO at priority {priority} ({err.strerror}): raise RLIMIT_RTPRIO "
                       f"to >= {priority} (LimitRTPRIO= in the unit, rtprio in limits.conf) or "
                       f"grant CAP_SYS_NICE; with RT group scheduling, the cgroup needs "
                       f"cpu.rt_runtime_us > 0")
    if cpu is not None:
        try:
            _set_affinity(cpu)
        except OSError as err:
            refused.append(f"affinity to CPU {cpu} ({err.strerror}): the thread may use CPUs "
                           f"{sorted(os.sched_getaffinity(0))} (a cpuset, or CPUAffinity= of the "
                           f"unit, limits them)")
    if lock_memory:
        try:
            _mlockall()
        except OSError as err:
            refused.append(f"mlockall ({err.strerror}): raise RLIMIT_MEMLOCK (LimitMEMLOCK="
                           f"infinity in the unit, memlock in limits.conf) or grant CAP_IPC_LOCK")
    grant = current(mode, tuple(refused))
    if refused and mode == "required":
        raise ConfigError("timing.realtime", "required, but refused: " + "; ".join(refused))
    if refused:
        log.warning("real time for %s partly granted: %s; refused: %s", who, grant.describe(),
                    "; ".join(refused))
    else:
        log.info("real time for %s granted: %s", who, grant.describe())
    return grant


@contextlib.contextmanager
def realtime_thread(mode: str, priority: int, cpu: int | None, lock_memory: bool,
                    who: str = "the loop") -> Iterator[RealtimeGrant]:
    """:func:`request` for the calling thread; what was changed is undone on exit, so that a
    run inside a longer-lived process (a test, a tool) leaves it as it was."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    affinity = os.sched_getaffinity(0)
    locked_before = _memory_locked()
    try:
        yield request(mode, priority, cpu, lock_memory, who)
    finally:
        # also after a refusal: "required" may have been granted part of what it asked for
        if mode != "off":
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, policy, param)
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, affinity)
            if lock_memory and not locked_before:
                _munlockall()
