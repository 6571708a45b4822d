"""Real time on a bus, from Python: :class:`Rig` (the gateway of ``eha-hil run``, its loop in
a thread of this process) and :func:`simulated_drive` (the drive of ``eha-hil sim`` on a fresh
virtual bus, in a thread).

Both are the commands' own loops (:func:`eha_hil.runs.live.run_gateway`,
:func:`eha_hil.runs.live.run_drive`), started in a thread and stopped through their stop
event, so that leaving them, by an exception too, goes through the loop's own shutdown: the
gateway's disabled zero-speed commands, then every bus, log and record it opened closed.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from eha_hil.config import ConfigError

from ._config import Config, load_config
from .results import Fault, RigResult, json_payload

if TYPE_CHECKING:
    import can

    from eha_hil.bus.io import BusConfig
    from eha_hil.gateway.cycle import Gateway
    from eha_hil.runs.common import RunResult

__all__ = ["Rig", "simulated_drive"]

PathLike = str | os.PathLike[str]
#: How long start() waits for the gateway to be up (its stability check, a drive profile's
#: start-up) and stop() for the loop's shutdown, on a loaded host.
START_TIMEOUT_S = 60.0
STOP_TIMEOUT_S = 30.0
_POLL_S = 0.002


class Rig:
    """The gateway against whatever drive is on a bus, in real time, as ``eha-hil run`` runs
    it; its loop in a thread of this process, so that the caller's code watches and acts
    meanwhile::

        with Rig("gateway.toml", interface="socketcan", channel="can0") as rig:
            rig.start()
            rig.wait(30.0, until="RUNNING")
            rig.wait(10.0)
        rig.result.rms_error_m

    ``config``: the gateway's settings (a file, its dict, or None: the defaults). The bus is
    ``bus``, a python-can bus already open (the caller closes it; it keeps the caller's
    filters), or the configuration's ``[bus]`` with ``interface``, ``channel`` and ``bitrate``
    over it. ``duration`` [s]: stop by itself after that long (default: the file's
    ``duration_s``, else when stopped). ``log``: the raw frames to a file; ``record``: every
    cycle to a file (``force``: overwrite them).

    Leaving the ``with`` block stops it, however the block is left: the loop's shutdown sends
    the disabled zero-speed commands and closes what the rig opened.
    """

    def __init__(self, config: Config = None, *, bus: can.BusABC | None = None,
                 interface: str | None = None, channel: str | None = None,
                 bitrate: int | None = None, duration: float | None = None,
                 log: PathLike | None = None, record: PathLike | None = None,
                 force: bool = False):
        import dataclasses

        from eha_hil.settings import with_overrides

        if bus is not None and (interface or channel or bitrate):
            raise ConfigError("bus", "give a bus object or interface/channel/bitrate, not both")
        settings = with_overrides(load_config(config), interface=interface, channel=channel,
                                  bitrate=bitrate)
        if duration is not None:
            if not 0 < duration < float("inf"):
                raise ConfigError("duration", f"must be a finite number of seconds > 0, got "
                                              f"{duration!r}")
            settings = dataclasses.replace(settings, duration_s=duration)
        if log is not None:
            settings = dataclasses.replace(settings, log=os.fspath(log))
        self.settings = settings
        self._bus = bus
        # the bus as a configuration: what a second handle on it opens (reset, the frame log)
        self._bus_cfg: BusConfig | None = settings.bus if bus is None else _config_of(bus)
        if bus is not None and settings.log is not None and self._bus_cfg is None:
            raise ConfigError("log", f"a frame log opens a handle of its own on the bus, which "
                                     f"a {type(bus).__name__} object does not tell: give "
                                     f"interface= and channel= instead")
        self._record = _record_sink(settings.log, record, force)
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._gateway: Gateway | None = None
        self._run: RunResult | None = None
        self._error: BaseException | None = None
        self._result: RigResult | None = None
        self._reset_codec = None

    # -- the run -------------------------------------------------------------------------------
    def start(self) -> None:
        """Start the loop; returns once the gateway is up (its stability check passed, a
        drive profile's start-up done, its first cycle run) and raises what refused it
        (ConfigError, UnstableLoopError, a ``realtime = "required"`` the kernel refused)."""
        if self._thread is not None:
            raise RuntimeError("this rig has been started already (a Rig runs once)")
        self._thread = threading.Thread(target=self._loop, name="eha-rig", daemon=True)
        self._thread.start()
        end = time.monotonic() + START_TIMEOUT_S
        while not (self._done.is_set() or (self._gateway is not None
                                           and self._gateway.cycle_index > 0)):
            if time.monotonic() > end:
                self.stop()
                raise TimeoutError(f"the gateway was not up within {START_TIMEOUT_S:g} s")
            self._done.wait(_POLL_S)
        if self._error is not None:
            self._thread.join()
            raise self._error

    def _loop(self) -> None:
        from eha_hil.records.eventlog import EventLog
        from eha_hil.runs.live import run_gateway

        s = self.settings
        events = EventLog()
        try:
            self._run = run_gateway(s.gateway, self._bus_cfg or s.bus, s.duration_s, self._stop,
                                    log_path=s.log, dbc=s.dbc, axis=s.axis,
                                    on_start=self._started, after_cycle=events.observe,
                                    record=self._record, bus=self._bus)
            events.close(self._run.gateway)
        except BaseException as err:     # raised in the caller's thread (start, wait, stop)
            self._error = err
        finally:
            self._done.set()

    def _started(self, gateway: Gateway) -> None:
        self._gateway = gateway

    def wait(self, seconds: float | None = None, *,
             until: str | Callable[[Rig], bool] | None = None) -> bool:
        """Let the loop run: ``seconds`` long; or until ``until`` holds (a state's name,
        ``"RUNNING"``, or a function of the rig), at most ``seconds`` (None: no limit).
        Returns whether ``until`` held (True without one); raises what stopped the loop if it
        failed. A run whose ``duration`` ends meanwhile ends the wait."""
        if seconds is None and until is None:
            raise TypeError("wait() needs seconds, until=, or both")
        if self._thread is None:
            raise RuntimeError("start() the rig first")
        holds = _condition(until)
        end = None if seconds is None else time.monotonic() + seconds
        while True:
            if holds is not None and holds(self):
                return True
            if self._done.is_set():
                if self._error is not None:
                    raise self._error
                return holds is None or holds(self)
            left = None if end is None else end - time.monotonic()
            if left is not None and left <= 0:
                return holds is None
            self._done.wait(_POLL_S if left is None else min(_POLL_S, left))

    def reset(self) -> None:
        """Ask the gateway to clear its latched fault: one E2E-protected EHA_RESET_REQ from
        a second handle on the bus, as ``eha-hil reset`` sends it. The gateway then waits for
        fresh feedback and arms anew (``wait(5, until="RUNNING")``)."""
        from eha_hil.bus.io import open_bus
        from eha_hil.protocol import Protocol, load_schema

        if self._bus_cfg is None:
            raise ConfigError("bus", f"reset() sends from a handle of its own on the bus, "
                                     f"which a {type(self._bus).__name__} object does not "
                                     f"tell: give interface= and channel= instead")
        if self._reset_codec is None:     # one sender: its alive counter runs on
            self._reset_codec = Protocol(load_schema(self.settings.dbc,
                                                     self.settings.axis)).reset_req
        sender = open_bus(self._bus_cfg, [])
        try:
            sender.send(self._reset_codec.frame({"Request": 1}), timeout=0.1)
        finally:
            sender.shutdown()

    def stop(self) -> RigResult | None:
        """Stop the loop (its shutdown commands the motor to zero, disabled) and close what
        the rig opened; the run's result (None if it never started). Raises what stopped the
        loop if it failed. Stopping again returns the same result."""
        if self._thread is None:
            return None
        self._stop.set()
        self._thread.join(STOP_TIMEOUT_S)
        if self._thread.is_alive():
            raise RuntimeError(f"the gateway's loop did not stop within {STOP_TIMEOUT_S:g} s")
        if self._error is not None:
            raise self._error
        if self._result is None:
            self._result = RigResult.from_run(json_payload(self._run.summary()), self._run)
        return self._result

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.stop()
        except BaseException as err:
            if exc is None:
                raise
            exc.add_note(f"(stopping the rig failed too: {err!r})")

    # -- what it shows meanwhile -----------------------------------------------------------------
    @property
    def state(self) -> str:
        """The gateway's state: START, WAIT_FEEDBACK, ARMING, RUNNING, FAULT, STOPPED."""
        gw = self._gateway
        return "START" if gw is None else gw.state.name

    @property
    def faults(self) -> tuple[Fault, ...]:
        """Every fault latched so far."""
        gw = self._gateway
        return () if gw is None else tuple(Fault.from_json(e.as_dict())
                                           for e in list(gw.fault_events))

    @property
    def position(self) -> float | None:
        """The newest encoder sample the gateway used [m] (None before the first)."""
        gw = self._gateway
        if gw is None:
            return None
        import numpy as np

        y = gw.recorder.latest(64)["y"]
        y = y[~np.isnan(y)]               # (a cycle without a sample has NaN)
        return float(y[-1]) if y.size else None

    @property
    def result(self) -> RigResult | None:
        """The run's result, once stopped (:meth:`stop`); None before."""
        return self._result


def _condition(until: str | Callable[[Rig], bool] | None) -> Callable[[Rig], bool] | None:
    if until is None or callable(until):
        return until
    from eha_hil.safety.states import GatewayState

    if until not in GatewayState.__members__:
        raise ValueError(f"until={until!r}: a state is one of "
                         f"{', '.join(GatewayState.__members__)}, or give a function of the rig")
    return lambda rig: rig.state == until


def _config_of(bus: can.BusABC) -> BusConfig | None:
    """The configuration that opens another handle on ``bus`` (its interface and channel),
    where python-can's bus object tells them: a virtual bus, a SocketCAN one."""
    from can.interfaces.virtual import VirtualBus

    from eha_hil.bus.io import BusConfig

    if isinstance(bus, VirtualBus):
        return BusConfig(interface="virtual", channel=bus.channel_id)
    try:
        from can.interfaces.socketcan import SocketcanBus
    except ImportError:       # (not on every platform)
        return None
    if isinstance(bus, SocketcanBus):
        return BusConfig(interface="socketcan", channel=bus.channel)
    return None


def _record_sink(log: str | None, record: PathLike | None, force: bool):
    """``--record``'s sink, refusing a bad path (and an existing log) before the run."""
    import argparse

    from eha_hil.cli.recording import record_sink

    return record_sink(argparse.Namespace(log=log, force=force, record_max_mb=None,
                                          record_keep=5,
                                          record=None if record is None else os.fspath(record)))


@contextmanager
def simulated_drive(config: Config = None, *, plant: str = "realistic",
                    inject: Iterable[str] | str = (), seed: int = 0,
                    watchdog_s: float = 0.05, noise: float | None = None,
                    first_frame_timeout_s: float = START_TIMEOUT_S) -> Iterator[can.BusABC]:
    """The simulated drive, as ``eha-hil sim`` runs it, on a fresh python-can virtual bus in
    real time, in a thread of this process: yields an open handle on that bus once the drive's
    frames flow, for the caller's code (a :class:`Rig`, or frames of its own). On leaving,
    the drive stops and the handle is closed.

    ``config``: the gateway's settings the drive follows (its rate, drive timing, status
    period, drive profile, DBC and axis; a file, its dict, or None). ``plant``: its fidelity;
    ``inject``: faults as ``--inject`` writes them; ``watchdog_s``: no valid command for that
    long and the drive stops the motor; ``noise``: encoder noise [m].
    """
    import can

    from eha_hil.bus.io import BusConfig
    from eha_hil.runs.common import virtual_channel
    from eha_hil.runs.live import run_drive
    from eha_hil.timing.clock import MonotonicClock
    from sim_target.faults import parse_fault
    from sim_target.node import DriveConfig
    from sim_target.plant import PlantConfig

    s = load_config(config)
    gw = s.gateway
    try:
        plant_cfg = PlantConfig.preset(plant, **({} if noise is None else
                                                 {"encoder_noise": noise}))
    except ConfigError as err:
        raise ConfigError("noise" if err.field == "encoder_noise" else "plant",
                          err.reason) from None
    faults = [parse_fault(spec) for spec in ((inject,) if isinstance(inject, str) else inject)]
    drive_cfg = DriveConfig(period_s=gw.timing.period, timing=gw.timing.drive_timing,
                            watchdog_s=watchdog_s, seed=seed,
                            status_period_s=gw.safety.drive_status_period_s)
    bus_cfg = BusConfig(interface="virtual", channel=virtual_channel())
    stop = threading.Event()
    failed: list[BaseException] = []

    def drive() -> None:
        try:
            run_drive(plant_cfg, drive_cfg, bus_cfg, None, stop, dbc=s.dbc, axis=s.axis,
                      faults=faults, clock=MonotonicClock(gw.timing.spin_s), profile=gw.drive)
        except BaseException as err:     # raised in the caller's thread on leaving
            failed.append(err)

    sniffer = can.Bus(interface="virtual", channel=bus_cfg.channel)
    thread = threading.Thread(target=drive, name="eha-simulated-drive", daemon=True)
    thread.start()
    try:
        end = time.monotonic() + first_frame_timeout_s
        while sniffer.recv(0.05) is None:       # the drive's start-up (its plant kernel)
            if failed:
                raise failed[0]
            if time.monotonic() > end:
                raise TimeoutError(f"the simulated drive sent nothing in "
                                   f"{first_frame_timeout_s:g} s")
        bus = can.Bus(interface="virtual", channel=bus_cfg.channel)
    except BaseException:
        stop.set()
        thread.join(STOP_TIMEOUT_S)
        raise
    finally:
        sniffer.shutdown()
    try:
        yield bus
    finally:
        stop.set()
        thread.join(STOP_TIMEOUT_S)
        bus.shutdown()
    if failed:
        raise failed[0]
