"""The simulated EHA drive as a CAN node: owns the plant, speaks the DBC protocol.

Like a real drive it consumes ``EHA_SPEED_CMD``, publishes ``EHA_ENCODER`` and
``EHA_DRIVE_STATUS``, and guards itself with a command watchdog: once commands have come, no
valid command for ``watchdog_s`` (50 ms by default) brings the motor to zero speed with
``CMD_TIMEOUT`` reported (enabled or not: a lost gateway is a fault either way). The fault
clears on a valid command with Enable = 0; Enable = 1 then re-enables.

Timing of the encoder samples relative to the gateway:

``free``
    The drive samples on its own clock every ``period_s`` (at ``sample_phase_s`` + j*period).
    The gateway uses the newest sample and its age; from sample to command the delay is the
    age (0 to one period, drifting with the clocks) plus compute and bus time.
``sync``
    The command frame is the SYNC (as a CANopen drive does with synchronous PDOs): when a
    command takes effect the drive samples its encoder in the same instant and sends it. The
    gateway's next cycle uses that sample, so the delay from sample to the next command taking
    effect is exactly one period, with no jitter and no extra frame on the bus.

The node is clock-free: :meth:`advance_to` integrates the plant up to a time it is given, and
:meth:`on_frame` takes each received frame with its arrival time. A lock-step runner and a
real-time thread drive the same object; only who supplies the times differs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from eha_hil.config import (
    ConfigError,
    require_choice,
    require_non_negative,
    require_positive,
)
from eha_hil.drives.canopen_objects import state_of
from eha_hil.drives.cia402 import Cia402Protocol
from eha_hil.protocol import FrameReceiver, Protocol, Received
from eha_hil.protocol.schema import ENCODER_FIELDS, STATUS_FIELDS
from eha_hil.safety.states import DriveFault, DriveState
from sim_target.cia402 import Cia402Slave
from sim_target.encoder import Encoder
from sim_target.faults import FaultInjector, inapplicable
from sim_target.plant import EHAPlant, PlantConfig

TIMINGS = ("free", "sync")
POSITION_RANGE = 0.5     # the EHA_ENCODER Position signal covers +-0.5 m
PRESSURE_RANGE = (-40.96e6, 40.94e6)
# The two frames the node publishes each period take their values in the order of
# ENCODER_FIELDS and STATUS_FIELDS (frame_fields: no dict a frame); a schema with other signals
# is refused at start, one with them in another order is given them in its own.


def _signal_order(codec, fields: tuple[str, ...]) -> tuple[int, ...] | None:
    """None where the schema's signals are ``fields`` in this order, else the index into
    ``fields`` of each of the schema's; ConfigError where the schema has other signals."""
    if codec.fields == fields:
        return None
    if sorted(codec.fields) != sorted(fields):
        raise ConfigError("dbc", f"{codec.message.name}: the simulated drive sends the signals "
                                 f"{', '.join(fields)}, the schema has {', '.join(codec.fields)}")
    return tuple(fields.index(name) for name in codec.fields)


def _frame(codec, order: tuple[int, ...] | None, t: float, *values) -> can.Message:
    return codec.frame_fields(t, *(values if order is None else [values[i] for i in order]))


@dataclass(frozen=True)
class DriveConfig:
    period_s: float = 1e-3          # encoder sample period in free timing
    timing: str = "free"
    sample_phase_s: float = 0.0     # free timing: samples at phase + j*period on the drive clock
    watchdog_s: float = 0.05
    # EHA_DRIVE_STATUS: the pressures the gateway's witness needs (eha_hil.safety.pressure_witness)
    status_period_s: float = 0.001
    apply_latency_s: float = 0.0    # from a command's arrival to the motor acting on it
    max_counter_delta: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        require_positive("period_s", self.period_s)
        require_choice("timing", self.timing, TIMINGS)
        require_non_negative("sample_phase_s", self.sample_phase_s)
        require_positive("watchdog_s", self.watchdog_s)
        require_positive("status_period_s", self.status_period_s)
        require_non_negative("apply_latency_s", self.apply_latency_s)
        if not 1 <= self.max_counter_delta <= 14:
            raise ConfigError("max_counter_delta",
                              f"must lie in 1..14, got {self.max_counter_delta}")


@dataclass
class DriveRecord:
    """True plant state at each encoder sample (for validation and metrics, not on the bus)."""

    capacity: int
    t: np.ndarray = field(init=False)
    xp: np.ndarray = field(init=False)
    xv: np.ndarray = field(init=False)
    command: np.ndarray = field(init=False)
    wm: np.ndarray = field(init=False)      # the motor's true speed [rad/s]
    n: int = 0

    FIELDS = ("t", "xp", "xv", "command", "wm")

    def __post_init__(self) -> None:
        self.t = np.zeros(self.capacity)
        self.xp = np.zeros(self.capacity)
        self.xv = np.zeros(self.capacity)
        self.command = np.zeros(self.capacity)
        self.wm = np.zeros(self.capacity)

    def add(self, t: float, xp: float, xv: float, command: float, wm: float = 0.0) -> None:
        i = self.n % self.capacity
        self.t[i], self.xp[i], self.xv[i], self.command[i], self.wm[i] = t, xp, xv, command, wm
        self.n += 1

    def arrays(self) -> dict[str, np.ndarray]:
        if self.n <= self.capacity:
            sl = slice(0, self.n)
            return {k: getattr(self, k)[sl].copy() for k in self.FIELDS}
        i = self.n % self.capacity
        return {k: np.roll(getattr(self, k), -i) for k in self.FIELDS}


class DriveNode:
    def __init__(self, plant_config: PlantConfig, config: DriveConfig, protocol: Protocol,
                 send: Callable[[can.Message], None], start_time: float = 0.0,
                 record_capacity: int = 120_000, injector: FaultInjector | None = None):
        why = None if injector is None else inapplicable(injector.faults, protocol)
        if why is not None:
            raise ConfigError("--inject", why)
        self.config = config
        self.plant = EHAPlant(plant_config)
        self.encoder = Encoder(plant_config.encoder_resolution, plant_config.encoder_noise,
                               config.seed)
        self._encoder_order = _signal_order(protocol.encoder, ENCODER_FIELDS)
        self._status_order = (_signal_order(protocol.drive_status, STATUS_FIELDS)
                              if protocol.drive_status is not None else None)
        # a drive profile's frames that arm and stop the drive (None: the command's Enable),
        # and its status message's own period (the DBC's cycle time; None: the configured)
        self._gate = (Cia402Slave(protocol, self._emit) if isinstance(protocol, Cia402Protocol)
                      else protocol.drive_gate(self._emit))
        self._status_period = protocol.drive_status_period_s or config.status_period_s
        # a CANopen drive samples on each SYNC (the times they came), not on its own clock
        self._on_sync = protocol.samples_on_sync
        self._syncs: list[float] = []
        self.protocol = protocol
        self.receiver = FrameReceiver(protocol, ("EHA_SPEED_CMD",),
                                      max_counter_delta=config.max_counter_delta)
        self._send = send
        self.t = start_time
        self.state = self.plant.initial_state()
        self.load = plant_config.FL
        self.drive_state = DriveState.READY
        self.fault = DriveFault.NONE
        self.speed_setpoint = 0.0
        self.last_valid_command: float | None = None
        self._pending: list[tuple[float, float, bool]] = []   # (apply time, speed, enable)
        self._seq = 0
        self._t0 = start_time
        self._sample_index = 0      # schedules by index, not by accumulation: no drift
        self._status_index = 0
        self.samples_sent = 0
        self.send_failures = 0
        self.record = DriveRecord(record_capacity)
        self.injector = injector
        self._fault_times = [start_time + t for t in injector.times()] if injector else []
        self._delayed: list[tuple[float, can.Message]] = []   # frames held back by a fault
        if injector is not None and isinstance(self._gate, Cia402Slave):
            self._gate.torque_off = lambda: injector.torque_off(self.t - self._t0)

    @property
    def cia402_state(self) -> str | None:
        """The CiA 402 state machine's state, where the drive plays a CiA 402 node."""
        if isinstance(self._gate, Cia402Slave):
            return state_of(self._gate.statusword())
        return None

    @property
    def t_origin(self) -> float:
        """The run's start on the drive clock: injection times count from it."""
        return self._t0

    # -- inputs ------------------------------------------------------------------------------
    def on_frame(self, msg: can.Message, arrival: float) -> None:
        """A frame from the bus, arrived at ``arrival`` on the drive clock."""
        gate = self._gate
        if gate is not None:
            taken = gate.take(msg)
            if taken == "stop":     # at once to zero, as a drive's stop request does
                self._schedule(arrival, 0.0, False)
            elif taken == "sync":
                self._syncs.append(max(arrival, self.t))
            if taken is not None:
                return
        got = self.receiver.classify(msg)
        if not isinstance(got, Received):
            return
        speed = float(got.values["MotorSpeedCmd"])
        enable = bool(got.values["Enable"]) and (gate is None or gate.armed)
        if enable and self.injector is not None:
            enable = not self.injector.torque_off(max(arrival, self.t) - self._t0)
        self._schedule(arrival, speed, enable)

    def _schedule(self, arrival: float, speed: float, enable: bool) -> None:
        pending = self._pending
        pending.append((max(arrival, self.t) + self.config.apply_latency_s, speed, enable))
        # in apply-time order (stable: equal times keep their arrival order); frames nearly
        # always arrive in it
        if len(pending) > 1 and pending[-2][0] > pending[-1][0]:
            pending.sort(key=lambda p: p[0])

    # -- time --------------------------------------------------------------------------------
    def advance_to(self, t_end: float) -> None:
        """Integrate the plant to ``t_end``, acting on every event on the way, in time order.

        An event scheduled within a nanosecond of ``t_end`` belongs to this call: a sample due
        at the deadline a lock-step gateway reads is never lost to rounding.
        """
        while True:
            t_event, kind = self._next_event()
            if t_event > t_end + 1e-9:
                break
            self._integrate_to(t_event)
            if kind == "command":
                self._apply_command()
            elif kind == "sample":
                self._sample()
                self._sample_index += 1
            elif kind == "status":
                self._send_status()
                self._status_index += 1
            elif kind == "watchdog":
                self._watchdog_trip()
            elif kind == "tx":
                self._emit(self._delayed.pop(0)[1])
            elif kind == "sync":
                self._syncs.pop(0)
                self._sample()
            else:
                self._fault_times.pop(0)
            self._injected_faults()
        self._integrate_to(t_end)

    def _next_event(self) -> tuple[float, str]:
        """The earliest event; at equal times the first by name, as ``min`` of the tuples."""
        c = self.config
        event = (self._t0 + self._status_index * self._status_period, "status")
        # three calls a period in every run: compared one by one, no list built
        if self._pending:
            other = (self._pending[0][0], "command")
            if other < event:
                event = other
        if c.timing == "free" and not self._on_sync:
            other = (self._t0 + c.sample_phase_s + self._sample_index * c.period_s, "sample")
            if other < event:
                event = other
        if self._syncs:
            other = (self._syncs[0], "sync")
            if other < event:
                event = other
        if self.drive_state != DriveState.FAULT and self.last_valid_command is not None:
            other = (self.last_valid_command + c.watchdog_s, "watchdog")
            if other < event:
                event = other
        if self._delayed:
            other = (self._delayed[0][0], "tx")
            if other < event:
                event = other
        if self._fault_times:
            other = (self._fault_times[0], "fault")
            if other < event:
                event = other
        return event

    def _injected_faults(self) -> None:
        inj = self.injector
        if inj is None:
            return
        t = self.t - self._t0
        self.load = inj.load(t, self.plant.config.FL)
        if inj.drive_fault(t) and self.fault != DriveFault.INJECTED:
            self.drive_state = DriveState.FAULT
            self.fault = DriveFault.INJECTED
            self.speed_setpoint = 0.0
            code = inj.emcy_code(t)
            if self._gate is not None and hasattr(self._gate, "on_drive_fault"):
                # a CANopen drive reports it: Fault in the statusword, and an EMCY frame
                # (generic error 0x1000 unless the injection names the code)
                for frame in self._gate.on_drive_fault(code or 0x1000, 0x01, self.t):
                    self._emit(frame)

    def _integrate_to(self, t: float) -> None:
        if t > self.t:
            held = (None if self.injector is None
                    else self.injector.blocked(self.t - self._t0, self.state.xp))
            if held is not None:
                self._integrate_blocked(t, held)
                return
            self.state = self.plant.advance(self.state, self.motor_command, t - self.t, self.load)
            self.t = t

    def _integrate_blocked(self, t: float, held: float) -> None:
        """A jammed piston (injected ``block``): held still, one integration step at a time
        (the oil is compressed by the pump as it would be against a rigid stop)."""
        h = 1.0 / self.plant.config.step_hz
        while self.t < t:
            dt = min(h, t - self.t)
            self.state = self.plant.advance(self.state._replace(xp=held, xv=0.0),
                                            self.motor_command, dt, self.load)
            self.t += dt
        self.state = self.state._replace(xp=held, xv=0.0)

    @property
    def motor_command(self) -> float:
        """What the drive's speed loop aims for: zero unless enabled and healthy."""
        return self.speed_setpoint if self.drive_state == DriveState.ENABLED else 0.0

    # -- events ------------------------------------------------------------------------------
    def _apply_command(self) -> None:
        t_apply, speed, enable = self._pending.pop(0)
        self.last_valid_command = t_apply
        self.speed_setpoint = speed
        if self.fault == DriveFault.INJECTED:
            pass   # a drive's own fault is not cleared from the bus
        elif not enable:
            self.drive_state = DriveState.READY
            self.fault = DriveFault.NONE
        elif self.drive_state == DriveState.READY:
            self.drive_state = DriveState.ENABLED
        if self.config.timing == "sync":
            self._sample()

    def _watchdog_trip(self) -> None:
        self.drive_state = DriveState.FAULT
        self.fault = DriveFault.CMD_TIMEOUT
        self.speed_setpoint = 0.0

    def _sample(self) -> None:
        xp = self.state.xp
        reading = self.encoder.read(xp)
        if self.injector is not None:
            reading = self.injector.reading(self.t - self._t0, reading)
        position = min(POSITION_RANGE, max(-POSITION_RANGE, reading))
        # the motor's true speed: the speed loop's state, or the command of an ideal source
        self.record.add(self.t, xp, self.state.xv, self.motor_command,
                        self.state.wm if self.plant.realistic else self.motor_command)
        frame = _frame(self.protocol.encoder, self._encoder_order,   # ENCODER_FIELDS
                       self.t, 0, position, int(round(self.t * 1e6)) & 0xFFFF, self._seq & 0xFF)
        self._seq += 1
        self.samples_sent += 1
        if self._gate is not None and hasattr(self._gate, "sample_companions"):
            for companion in self._gate.sample_companions(position, self.t):
                self._emit(companion)
        if self.injector is None:
            self._emit(frame)
            return
        out = self.injector.encoder_frame(frame, self.t - self._t0, self.protocol.encoder.crc)
        if out is None:
            return
        frame, send_rel = out
        send_at = self._t0 + send_rel
        if send_at > self.t:
            self._delayed.append((send_at, frame))
            self._delayed.sort(key=lambda d: d[0])
        else:
            self._emit(frame)

    def _send_status(self) -> None:
        if self.protocol.drive_status is None:    # a profile without a heartbeat
            return
        s = self.state
        lo, hi = PRESSURE_RANGE
        self._emit(_frame(
            self.protocol.drive_status, self._status_order,   # STATUS_FIELDS
            self.t, int(self.drive_state), int(self.fault),
            min(655.34, max(-655.36, s.wm if self.plant.realistic else self.motor_command)),
            min(hi, max(lo, s.PA)), min(hi, max(lo, s.PB))))

    def _emit(self, msg: can.Message) -> None:
        if self.injector is not None and self.injector.silent(self.t - self._t0):
            return
        msg.timestamp = self.t
        try:
            # python-can's send returns None or raises; BusIO's returns False for a failure
            if self._send(msg) is False:
                self.send_failures += 1
        except (can.CanError, OSError):
            self.send_failures += 1
