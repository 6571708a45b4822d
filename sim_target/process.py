"""The simulated drive in a process of its own, on one end of a socket-pair bus.

The real-time demo (:mod:`eha_hil.runs.realtime_demo`) starts it with :class:`DriveProcess`: the
child imports and prepares everything (schema, protocol, the compiled plant kernel, its
real-time request), then waits; on :meth:`DriveProcess.start` it makes the drive, whose clock
starts there, and answers with that instant; on :meth:`DriveProcess.stop` it ends its loop
and sends back what the run's summary needs of the drive (:class:`DriveOutcome`).

The parent talks to the child over its stdin and stdout (pickles: both ends are this
package), the frames go over the socket pair (:mod:`eha_hil.bus.local`), the child's stderr
is the parent's. Both processes read CLOCK_MONOTONIC, one clock on one host: the drive's
sample stamps are on the gateway's clock, as with the drive in a thread.

    python -m sim_target.process FD     (started by DriveProcess, never by hand)
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eha_hil.drives.config import DriveProfileConfig
from sim_target.compiled import ENV_PURE_PYTHON
from sim_target.faults import FaultSpec
from sim_target.node import DriveConfig
from sim_target.plant import PlantConfig


@dataclass(frozen=True)
class DriveJob:
    plant: PlantConfig
    drive: DriveConfig
    dbc: str | None
    faults: tuple[FaultSpec, ...]
    spin_s: float | str          # [timing] spin_s: "auto" or seconds (eha_hil.timing.clock)
    real_time: bool
    priority: int
    core: int | None
    lateness_capacity: int
    pure_python_plant: bool = False
    profile: DriveProfileConfig | None = None    # the drive's protocol (None: eha)


@dataclass
class DriveOutcome:
    """What the run's summary reads of a drive (``RunResult.summary``, the demo's causes)."""

    samples_sent: int
    drive_state: Any
    fault: Any
    receiver_summary: dict
    record: dict[str, np.ndarray]
    t_origin: float
    injected: dict | None
    faults: list = field(default_factory=list)
    lateness: Any = None
    priority: str = ""
    error: str | None = None


class _Record:
    def __init__(self, arrays: dict[str, np.ndarray]):
        self._arrays = arrays

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: v.copy() for k, v in self._arrays.items()}


class _Receiver:
    def __init__(self, summary: dict):
        self._summary = summary

    def summary(self) -> dict:
        return dict(self._summary)


class _Injector:
    def __init__(self, injected: dict, faults: list):
        self.injected, self.faults = injected, faults


class DriveView:
    """A finished drive of another process, read as a :class:`~sim_target.node.DriveNode`."""

    def __init__(self, out: DriveOutcome):
        self.samples_sent = out.samples_sent
        self.drive_state = out.drive_state
        self.fault = out.fault
        self.receiver = _Receiver(out.receiver_summary)
        self.record = _Record(out.record)
        self.t_origin = out.t_origin
        self.injector = None if out.injected is None else _Injector(out.injected, out.faults)


def _child_environment(job: DriveJob) -> dict[str, str]:
    env = dict(os.environ)
    if job.pure_python_plant:
        env[ENV_PURE_PYTHON] = "1"
    return env


class DriveProcessError(RuntimeError):
    pass


class DriveProcess:
    """The child process (module docstring); ``gateway_end``: the parent's socket."""

    def __init__(self, job: DriveJob, drive_end):
        fd = drive_end.fileno()
        self.proc = subprocess.Popen([sys.executable, "-m", "sim_target.process", str(fd)],
                                     pass_fds=(fd,), stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, env=_child_environment(job))
        drive_end.close()         # the child has its copy
        self._send(job)

    def prepared(self) -> None:
        """Wait until the child has imported and prepared (meanwhile the parent does too)."""
        self._answer("prepared")

    @property
    def pid(self) -> int:
        return self.proc.pid

    def _send(self, obj: Any) -> None:
        try:
            pickle.dump(obj, self.proc.stdin)
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError) as err:
            raise DriveProcessError(f"the simulated drive's process is gone: {err}") from None

    def _answer(self, what: str) -> Any:
        try:
            kind, value = pickle.load(self.proc.stdout)
        except (EOFError, pickle.UnpicklingError, OSError):
            code = self.proc.wait(5.0)
            raise DriveProcessError(f"the simulated drive's process ended (exit code {code}) "
                                    f"before it was {what}; its error is above") from None
        if kind == "error":
            raise DriveProcessError(f"the simulated drive's process failed: {value}")
        return value

    def start(self) -> tuple[float, str]:  # after prepared()
        """Make the drive now: (its start on the shared clock, the priority it got)."""
        self._send("start")
        return self._answer("started")

    def stop(self) -> DriveOutcome:
        self._send("stop")
        out = self._answer("stopped")
        self.proc.stdin.close()
        self.proc.wait(10.0)
        return out

    def kill(self) -> None:
        """Every exit path: the child never outlives the run."""
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        for pipe in (self.proc.stdin, self.proc.stdout):
            if pipe is not None and not pipe.closed:
                pipe.close()


# -- the child ---------------------------------------------------------------------------------
_to_parent = None      # the child's real stdout; its sys.stdout goes to stderr


def _reply(kind: str, value: Any) -> None:
    pickle.dump((kind, value), _to_parent)
    _to_parent.flush()


def _child(fd: int) -> int:
    # what the drive needs and no more (not the gateway's modules): its start is the demo's
    from eha_hil.bus.local import SocketPairBus
    from eha_hil.drives import protocol_for
    from eha_hil.protocol import load_schema
    from eha_hil.timing import realtime
    from eha_hil.timing.clock import MonotonicClock
    from eha_hil.timing.drive_lateness import DriveLateness, describe_grant
    from eha_hil.timing.scheduler import realtime_gc, run_fixed_rate
    from sim_target.faults import FaultInjector
    from sim_target.node import DriveNode
    from sim_target.plant import load_kernel

    global _to_parent
    # The parent stops the drive (its stdin): a Ctrl-C in the terminal reaches the whole
    # process group, and a service manager's SIGTERM every process of the unit; the parent
    # acts on them and ends the child in order, with its figures.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # A stray print would break the answers: they get stdout to themselves.
    _to_parent = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    stdin = sys.stdin.buffer
    job: DriveJob = pickle.load(stdin)
    bus = SocketPairBus(fd, channel="drive")
    try:
        schema = load_schema(Path(job.dbc) if job.dbc else None)
        protocol = protocol_for(schema, job.profile)
        load_kernel(job.plant)
        clock = MonotonicClock(job.spin_s)
        lateness = DriveLateness(job.drive.period_s, job.lateness_capacity)
        priority = "other priority 0 (not asked)"
        if job.real_time:
            priority = describe_grant(realtime.request("auto", job.priority, job.core, False,
                                                       who="the simulated drive"))
    except Exception as err:     # told to the parent, which raises it
        _reply("error", f"{type(err).__name__}: {err}")
        return 1
    _reply("prepared", None)
    if pickle.load(stdin) != "start":
        return 1
    stop = threading.Event()
    # the parent's "stop" (or its end: EOF) ends the loop
    threading.Thread(target=lambda: (_read_quietly(stdin), stop.set()), daemon=True,
                     name="eha-drive-stop").start()
    error = None
    with realtime_gc():
        injector = FaultInjector(list(job.faults), job.drive.seed) if job.faults else None
        drive = DriveNode(job.plant, job.drive, protocol, bus.send,
                          start_time=clock.now(), injector=injector)
        _reply("started", (drive.t, priority))

        def tick(deadline: float, late: float) -> None:
            now = clock.now()
            lateness.tick(deadline, now)
            for msg in bus.drain_nowait(1024):
                drive.on_frame(msg, clock.to_local(msg.timestamp))
            drive.advance_to(now)

        try:
            run_fixed_rate(clock, job.drive.period_s, tick, stop, t0=drive.t)
        except Exception as err:   # reported by the parent, never lost with the process
            error = f"{type(err).__name__}: {err}"
    inj = drive.injector
    _reply("stopped", DriveOutcome(
        samples_sent=drive.samples_sent, drive_state=drive.drive_state, fault=drive.fault,
        receiver_summary=drive.receiver.summary(), record=drive.record.arrays(),
        t_origin=drive.t_origin, injected=None if inj is None else dict(inj.injected),
        faults=[] if inj is None else list(inj.faults), lateness=lateness, priority=priority,
        error=error))
    bus.shutdown()
    return 0


def _read_quietly(stdin) -> None:
    try:
        pickle.load(stdin)
    except (EOFError, pickle.UnpicklingError, OSError):
        pass


if __name__ == "__main__":
    # through the module's own name: what the child pickles must unpickle in the parent
    from sim_target.process import _child as child
    sys.exit(child(int(sys.argv[1])))
