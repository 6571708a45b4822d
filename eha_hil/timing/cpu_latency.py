"""A PM QoS CPU-latency request, held for the lifetime of a real-time loop.

A loop that sleeps between its deadlines leaves its core idle, and an idle core enters an idle
state whose exit takes time: a deep C-state on a drive PC (tens to hundreds of microseconds),
the halt of a virtual CPU on a VM (its wake-up goes through the hypervisor: on the development
VM, cpuidle driver ``haltpoll``, most of what a sleeping loop's p99 is). Linux's interface to
bound that is the PM QoS CPU-latency request (the kernel's
``Documentation/power/pm_qos_interface.rst``): a process opens ``/dev/cpu_dma_latency``,
writes a 32-bit latency in microseconds and keeps the file open; the cpuidle governor then
picks no idle state slower to leave than the lowest request any process holds; the request
ends when the file is closed (also when the process dies). ``cyclictest`` holds 0 by default,
as does tuned's ``latency-performance`` profile (``force_latency``).

0 us keeps idle cores in the polling idle state: wake-ups cost almost nothing, and every core
the kernel would have let idle stays busy polling (power and heat; on a VM, host CPU). The
request is system-wide, one process's is every core's.

:func:`cpu_latency_request` is the request of ``run``, the service and the demo (``[timing]
cpu_latency_us``, ``NO_REQUEST`` to ask for nothing), logged and reported like the other
real-time grants; :func:`held` is the bare request (``eha-hil bench`` takes and gives it back
slice by slice). Where the device is missing or not writable, the loop runs as before and the
grant says why; with ``[timing] realtime = "required"`` the run refuses to start instead.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass

from eha_hil.config import ConfigError

DEVICE = "/dev/cpu_dma_latency"
NO_REQUEST = -1                   # [timing] cpu_latency_us: ask for nothing
MAX_US = 2_000_000_000            # the kernel's largest value, also what it reads back when
#                                   no process holds a request (no constraint)
_VALUE = struct.Struct("=i")      # the device's value: a native 32-bit signed integer

log = logging.getLogger("eha_hil.timing.cpu_latency")


@dataclass(frozen=True)
class CpuLatencyGrant:
    """What was asked for, whether the kernel took it, and the value in force (read back from
    the device: the lowest request of any process on the machine, ours or not)."""

    requested_us: int | None          # None: nothing asked (NO_REQUEST)
    granted: bool
    in_force_us: int | None           # None: the device could not be read
    refused: str = ""                 # why not granted

    def as_dict(self) -> dict:
        return {"requested_us": self.requested_us, "granted": self.granted,
                "in_force_us": self.in_force_us, "refused": self.refused or None}

    @classmethod
    def from_dict(cls, d: dict) -> CpuLatencyGrant:
        """The grant of a summary's ``cpu_latency`` (:meth:`as_dict`)."""
        return cls(d["requested_us"], d["granted"], d["in_force_us"], d["refused"] or "")

    def describe(self) -> str:
        force = ("unknown" if self.in_force_us is None else "none" if self.in_force_us >= MAX_US
                 else f"{self.in_force_us} us")
        if self.requested_us is None:
            return f"not requested (in force: {force})"
        if self.granted:
            return f"{self.requested_us} us held (in force: {force})"
        return f"{self.requested_us} us not granted: {self.refused}"


def check_cpu_latency_us(field: str, value: int) -> None:
    """A value of ``[timing] cpu_latency_us``: NO_REQUEST, or 0..MAX_US microseconds."""
    if isinstance(value, bool) or not isinstance(value, int) or not (
            value == NO_REQUEST or 0 <= value <= MAX_US):
        raise ConfigError(field, f"must be an integer number of microseconds in 0..{MAX_US}, "
                                 f"or {NO_REQUEST} for no request; got {value!r}")


# -- the device (module functions, so that a test can deny them) ----------------------------
def _open(path: str, flags: int) -> int:
    return os.open(path, flags | os.O_CLOEXEC)


def _read(fd: int) -> int:
    return _VALUE.unpack(os.pread(fd, _VALUE.size, 0))[0]


def in_force_us(path: str = DEVICE) -> int | None:
    """The value in force now (MAX_US: no request), or None where the device cannot be read.

    Opening the device is itself a request of the default value (no constraint) while it is
    open: reading changes nothing."""
    try:
        fd = _open(path, os.O_RDONLY)
    except OSError:
        return None
    try:
        return _read(fd)
    except OSError:
        return None
    finally:
        os.close(fd)


def _why(err: OSError, path: str) -> str:
    name = errno.errorcode.get(err.errno, str(err.errno))
    if err.errno == errno.ENOENT:
        hint = ("no such device: a kernel without PM QoS, or a sandbox without it (the unit's "
                "PrivateDevices= needs BindPaths= for it, docs/service.md)")
    elif err.errno in (errno.EACCES, errno.EPERM):
        hint = ("the device is root's (mode 0600): give the service's group write access "
                "(a udev rule, docs/service.md), or run as root")
    else:
        hint = err.strerror or "refused"
    return f"{path}: {name}, {hint}"


@contextlib.contextmanager
def held(us: int, path: str = DEVICE) -> Iterator[CpuLatencyGrant]:
    """Hold a request of ``us`` microseconds while the block runs (``NO_REQUEST``: none); the
    grant, read back. Nothing is raised where the kernel refuses: the grant says why."""
    if us == NO_REQUEST:
        yield CpuLatencyGrant(None, False, in_force_us(path))
        return
    try:
        fd = _open(path, os.O_RDWR)
    except OSError as err:
        yield CpuLatencyGrant(us, False, in_force_us(path), _why(err, path))
        return
    try:
        try:
            os.write(fd, _VALUE.pack(us))
        except OSError as err:
            grant = CpuLatencyGrant(us, False, None, _why(err, path))
        else:
            try:
                grant = CpuLatencyGrant(us, True, _read(fd))
            except OSError:
                grant = CpuLatencyGrant(us, True, None)
        yield grant
    finally:
        os.close(fd)            # the kernel drops the request with the file


@contextlib.contextmanager
def cpu_latency_request(us: int, realtime_mode: str = "auto", who: str = "the loop",
                        path: str = DEVICE) -> Iterator[CpuLatencyGrant]:
    """:func:`held`, logged once as the other real-time grants are. With ``realtime_mode``
    ``"required"`` (``[timing] realtime``) a refused request is a refusal to start
    (:class:`~eha_hil.config.ConfigError` naming ``timing.cpu_latency_us``); otherwise the loop
    runs without it and the log says why."""
    with held(us, path) as grant:
        if grant.requested_us is not None and not grant.granted:
            if realtime_mode == "required":
                raise ConfigError("timing.cpu_latency_us",
                                  f"realtime = \"required\", but the CPU latency request of "
                                  f"{us} us was refused: {grant.refused} (or set "
                                  f"cpu_latency_us = {NO_REQUEST} to run without it)")
            log.warning("CPU latency for %s: %s; the loop runs without it", who,
                        grant.describe())
        elif grant.requested_us is not None:
            log.info("CPU latency for %s: %s", who, grant.describe())
        yield grant
