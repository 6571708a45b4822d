"""Where and how a bench ran: the machine, its load, and the interpreter's build and speed."""

from __future__ import annotations

import math
import os
import platform
import statistics
import sys
import time

from eha_hil.timing.cpu_latency import in_force_us
from eha_hil.timing.scheduler import (
    timer_slack_ns,
)


class _Axis:
    __slots__ = ("x", "v")

    def __init__(self) -> None:
        self.x = self.v = 0.0

    def step(self, u: float, h: float) -> float:
        self.v += h * (u - 0.1 * self.v)
        self.x += h * self.v
        return self.x


def _interpreter_workload(n: int = 500) -> float:
    """A fixed piece of plain Python of the kind a cycle is made of (a method call, slot
    reads and writes, float arithmetic, a tuple made and unpacked, a dict read, a libm call),
    none of it this project's code: its time is the machine's, whatever the commit."""
    axis, table, acc = _Axis(), {"gain": 0.5, "bias": 0.01}, 0.0
    tanh = math.tanh
    for k in range(n):
        x = axis.step(table["gain"] * tanh(0.001 * k) + table["bias"], 1e-3)
        a, b = (x * 2.0, x - acc)
        acc += a * 1e-6 - b * 1e-9
    return acc


def interpreter_reference_us(repeats: int = 31) -> float:
    """Median time of :func:`_interpreter_workload`: how fast the interpreter runs on this host
    at the start of the bench. Its working set fits the first-level caches, the cycle's does
    not: on one shared host it moved 227-365 us over a day while the cycle stayed at 60-64 us,
    so it tells a slow host from a busy one, not the cycle's time on another."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _interpreter_workload()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e6


# The configure options that make an interpreter fast on plain Python, where its build recorded
# them. Debian's and Ubuntu's python3 have both without recording them (Debian's changelog:
# "Don't propagate lto flags to the _sysconfigdata module"); pyenv's default build has neither.
SPEED_OPTIONS = ("--enable-optimizations", "--with-lto")


def interpreter_build(maps: str = "/proc/self/maps") -> dict:
    """Which interpreter ran, as far as it can tell: its executable, whether libpython is
    linked into it or a shared library (what the process has mapped, not what the build
    recorded: Debian records ``--enable-shared`` for its static executable too; None where
    ``maps`` cannot be read), and the speed options its build recorded. Why it matters: on one
    host the gateway's cycle measured 44.7 us p50 under a PGO/LTO interpreter with libpython
    linked in, 52.7 us under pyenv's default build (docs/performance.md)."""
    import sysconfig

    try:
        with open(maps) as fh:
            libpython = _mapped_libpython(fh)
    except OSError:
        libpython = None
    configured = sysconfig.get_config_var("CONFIG_ARGS") or ""
    return {"executable": os.path.realpath(sys.executable), "libpython": libpython,
            "speed_options_recorded": [o for o in SPEED_OPTIONS if o in configured]}


def _mapped_libpython(lines) -> str:
    """The shared libpython among the mappings of ``/proc/PID/maps`` lines, or "static"."""
    for line in lines:
        fields = line.split(maxsplit=5)   # address perms offset dev inode [path]
        if len(fields) == 6:
            path = fields[5].rstrip("\n").removesuffix(" (deleted)")
            if os.path.basename(path).startswith("libpython"):
                return path
    return "static"


def machine() -> dict:
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = None
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    try:
        with open("/sys/devices/system/cpu/cpuidle/current_driver") as fh:
            cpuidle = fh.read().strip()
    except OSError:
        cpuidle = None
    return {"cores": os.cpu_count(), "cores_usable": usable, "load_average_at_start": load,
            "python": platform.python_version(), "implementation": platform.python_implementation(),
            "platform": platform.platform(), "timer_slack_ns_default": timer_slack_ns(),
            "cpuidle_driver": cpuidle, "cpu_latency_in_force_us_at_start": in_force_us(),
            "interpreter": interpreter_build(),
            "interpreter_reference_us": interpreter_reference_us()}
