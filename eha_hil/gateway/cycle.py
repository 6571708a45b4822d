"""The gateway: one control cycle over the bus, its state machine and its safety reactions.

States (``EHA_GW_STATUS.GwState``)::

    START -> WAIT_FEEDBACK -> ARMING -> RUNNING
                 ^              |         |
                 |              v         v
                 +--- reset --- FAULT <---+        (any state) -> STOPPED on shutdown

- WAIT_FEEDBACK: commands go out disabled at zero speed; ``feedback_samples`` consecutive valid
  encoder samples move on.
- ARMING: the observer starts at the measured position, the reference is the scenario joined
  from that position at rest (:class:`~eha_hil.control.references.Blended`) over ``blend_s``.
- RUNNING: the same law, the reference now the scenario itself.
- FAULT: from the cycle a fault is detected every command is zero speed with Enable off. The
  fault latches until a valid ``EHA_RESET_REQ`` (E2E-checked, so a stray frame cannot clear it)
  or, opt-in, until ``rearm_delay_s`` has passed; either way the gateway waits for feedback anew.
- STOPPED: shutdown; disabled zero-speed commands.

Each cycle: receive (drain the queue, every frame accepted or counted; the newest valid encoder
sample and its real age), supervise (:class:`~eha_hil.safety.supervisor.Supervisor`: every
detection, the model check included; the state machine), control (arming and running only),
send, record. Time comes in as an argument: the gateway reads no clock but a performance counter
for its own compute time.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

from cantools.database.errors import EncodeError

from eha_hil.bus.io import BusIO, wire_time_s
from eha_hil.config import (
    ConfigError,
)
from eha_hil.control.factory import make_controller, require_stable
from eha_hil.control.gains import preset_for
from eha_hil.control.margins import Margins, loop_margins, loop_plants
from eha_hil.control.references import (
    Blended,
    Reference,
    RefSample,
    scenario_reference,
)
from eha_hil.control.stability import StabilityReport, hydraulic_plant
from eha_hil.drives import profile_safety
from eha_hil.gateway.config import GatewayConfig
from eha_hil.gateway.samples import SampleSequence
from eha_hil.model import linearise
from eha_hil.protocol import FrameReceiver, Protocol, Received, Rejection
from eha_hil.protocol.schema import COMMAND_FIELDS, DRIVE_FAULT_IN_SAMPLE
from eha_hil.records.recorder import CycleRecorder
from eha_hil.safety.states import CONTROLLER_IDS, DriveState, FaultCode, GatewayState
from eha_hil.safety.supervisor import (
    Supervisor,
)

STAMP_WRAP_S = 65536e-6      # EHA_ENCODER SampleTime: microseconds in 16 bits

# The states and the fault the cycle tests every period, looked up once (an enum member
# looked up through its class costs 0.1-0.2 us, a dozen times a cycle).
_START, _WAIT_FEEDBACK, _ARMING, _RUNNING, _FAULT, _STOPPED = (
    GatewayState.START, GatewayState.WAIT_FEEDBACK, GatewayState.ARMING, GatewayState.RUNNING,
    GatewayState.FAULT, GatewayState.STOPPED)
_CONTROLLING = (_ARMING, _RUNNING)
_NO_FAULT = FaultCode.NONE
_perf_counter = time.perf_counter   # (the module attribute read twice a cycle)
# DriveState by its signal value: a lookup per status frame (the decode refuses any other value)
_DRIVE_STATES = {s.value: s for s in DriveState}


@dataclass
class FaultEvent:
    code: FaultCode
    t: float            # on the gateway's clock (the deadline of the cycle that latched it)
    detail: str
    t_run: float = math.nan   # since the run started (what summaries, JSON and logs show)

    def as_dict(self) -> dict:
        return {"code": self.code.name, "t": self.t_run, "detail": self.detail}


class Gateway:
    def __init__(self, cfg: GatewayConfig, protocol: Protocol, io: BusIO,
                 recorder: CycleRecorder | None = None, bitrate: float = 1e6,
                 reference: Reference | None = None):
        """``reference``, when given, is followed in place of ``cfg.scenario`` (the
        commissioning tests' excitations), through the same arming blend and safety."""
        self.cfg = cfg
        self.protocol = protocol
        self.io = io
        self.recorder = recorder or CycleRecorder()
        self.ts = cfg.timing.period
        self.g0 = cfg.plant.g0
        self._hydraulic = hydraulic_plant(*linearise(cfg.plant, 0.0))
        self.preset = preset_for(cfg.gains, cfg.timing.rate_hz)
        self.limits = cfg.command_limits()
        speed_max = protocol.speed_limit()
        if not self.limits.w_max <= speed_max:
            raise ConfigError("limits.w_max", f"{self.limits.w_max:g} rad/s is beyond what the "
                                              f"command {protocol.speed_cmd.name} carries "
                                              f"(+-{speed_max:g} rad/s)")
        if cfg.timing.age_source == "stamp" and not protocol.has_sample_stamp:
            raise ConfigError("timing.age_source", "\"stamp\", but the drive profile's "
                                                   "position frames carry no sample time: set "
                                                   "age_source = \"receive\"")
        self.controller = make_controller(cfg.controller, self.preset, cfg.timing.rate_hz,
                                          self.g0, self.limits, cfg.timing.transport_delay_s)
        self.receiver = FrameReceiver(protocol, ("EHA_ENCODER", "EHA_DRIVE_STATUS",
                                                 "EHA_RESET_REQ"),
                                      max_counter_delta=cfg.safety.max_counter_delta,
                                      node_sequenced=("EHA_ENCODER",))
        self.scenario = reference if reference is not None else scenario_reference(
            cfg.scenario, jerk_limited=cfg.jerk_limited, jerk_limits=cfg.jerk_limits,
            duration=math.inf)
        self._encoder_wire_s = wire_time_s(8, bitrate)
        self._status_every = max(1, round(cfg.status_period_s * cfg.timing.rate_hz))
        self._status_phase = self._status_every // 2
        self.state = GatewayState.START
        self.fault = FaultCode.NONE
        self.fault_events: list[FaultEvent] = []
        self.first_safe_command_t: float | None = None
        self.cycle_index = 0
        self.overruns = 0
        self._sequence = SampleSequence(self.ts, cfg.arming.feedback_samples)
        self._encoder_id = protocol.encoder.frame_id
        self._status_id = (protocol.drive_status.frame_id if protocol.drive_status is not None
                           else None)
        self._stop_frames_due = False      # a fault's: after the cycle's zero command
        # a drive profile's SYNC, sent before each command (None: the command is the SYNC)
        sync = getattr(protocol, "sync_frame", None)
        self._sync_frame = sync if sync is not None and protocol.samples_on_sync else None
        self._max_sample_age = (cfg.safety.encoder_timeout_periods + 1) * self.ts
        self._t_arm: float | None = None
        self._reference = None
        self._fault_since: float | None = None
        self.t_origin: float | None = None   # run start on the gateway clock (first cycle)
        # Ages from stamps are known to the stamp's microsecond; from receive times to about
        # one frame on the wire.
        age_resolution = 1e-6 if cfg.timing.age_source == "stamp" else self._encoder_wire_s
        self.supervisor = Supervisor(profile_safety(cfg.safety, protocol), cfg.plant, self.ts,
                                     cfg.timing.transport_delay_s, self.limits.slew_max,
                                     self.limits.w_max, age_resolution, self._trip,
                                     status_time_resolution=0.0 if cfg.timing.age_source == "stamp"
                                     else self._encoder_wire_s)
        self._reset_requested = False
        self._faulted_at_entry = False
        self._t_prev: float | None = None
        self.drive_state: DriveState | None = None
        self._age_from_stamp = cfg.timing.age_source == "stamp"
        self._estimates: tuple | None = None     # the controller's, as _control read them
        cmd = protocol.speed_cmd
        # _command_frame(t, Enable, MotorSpeedCmd, GwCycle): positional where the DBC orders
        # the signals so, by name otherwise
        self._command_frame = (cmd.frame_fields if cmd.fields == COMMAND_FIELDS else (
            lambda t, *v: cmd.frame(dict(zip(COMMAND_FIELDS, v)), timestamp=t)))

    # -- start-up ----------------------------------------------------------------------------
    def check_stability(self) -> StabilityReport:
        """The check every run starts with, at each sample age the timing allows (raises
        UnstableLoopError); the worst report is returned."""
        c = self.cfg
        reports = [require_stable(c.controller, self.preset, c.timing.rate_hz, self.g0,
                                  c.timing.transport_delay_s, self.limits, self._hydraulic,
                                  sample_age=age) for age in c.timing.sample_ages()]
        return max(reports, key=lambda r: r.spectral_radius)

    def margins(self) -> Margins:
        """Ms and Mt of the loop on the configured plant at the worst sample age the timing
        allows (eha_hil.control.margins)."""
        c = self.cfg
        plants = loop_plants(c.plant)
        return max((loop_margins(self.controller, plants, c.timing.transport_delay_s, age)
                    for age in c.timing.sample_ages()), key=lambda m: m.ms_db)

    # -- the cycle ---------------------------------------------------------------------------
    def cycle(self, t: float, lateness: float = 0.0, bus_now: float | None = None) -> None:
        """One period at deadline ``t`` (gateway clock), woken ``lateness`` after it;
        ``bus_now`` is the bus clock at the wake-up (for ages from receive timestamps)."""
        t_start = _perf_counter()
        if self.t_origin is None:
            self.t_origin = t
        if self.state == _START:
            self.state = _WAIT_FEEDBACK
        self._faulted_at_entry = self.state == _FAULT
        self._estimates = None
        t_prev = self._t_prev
        if t_prev is not None and (t - t_prev) / self.ts >= 1.5:   # a deadline was skipped
            self._count_skipped(t)
        self._t_prev = t
        # receive
        bus_deadline = (bus_now - lateness) if bus_now is not None else t
        sample = self._receive(t, bus_deadline)
        y = age = math.nan
        if sample is not None:
            y, age = sample
        # supervise
        self.supervisor.feedback(t, sample, self.state in _CONTROLLING, self.io)
        if self.state != _RUNNING or self._reset_requested:   # (running, it has nothing to do)
            self._advance_state(t, sample)
        # control
        command, enable, ref, ref_sample = 0.0, False, math.nan, math.nan
        if self.state in _CONTROLLING:
            command, enable, ref, ref_sample = self._control(t, sample, lateness)
        if not enable:
            command = 0.0
        # send (a command the bus did not take never reached the drive: the model holds the
        # last one, as the drive does; one that left late acts late)
        sent = self._send_command(t, command, enable)
        if sent:
            # (max(lateness, 0.0) without the builtin's call: 0.1 us)
            self.supervisor.commit(t + (0.0 if 0.0 > lateness else lateness), command)
        if (sent and not enable and self.fault != _NO_FAULT
                and self.first_safe_command_t is None):
            self.first_safe_command_t = t
        if self._stop_frames_due:
            self._stop_frames_due = False
            self._send_stop_frames(t)
        # Half a heartbeat out of phase with the drive's status (both start at t = 0): the two
        # extra frames never land in one cycle.
        if self.cycle_index % self._status_every == self._status_phase:
            self._send_status(t)
        compute = _perf_counter() - t_start
        self._record(t, lateness, compute, age, y, ref, ref_sample, command, enable)
        self.cycle_index += 1

    @property
    def _controlling(self) -> bool:
        return self.state in _CONTROLLING

    def _count_skipped(self, t: float) -> None:
        """Deadlines the loop missed since the last cycle: overruns, the controller told."""
        if self._t_prev is not None:
            skipped = max(0, round((t - self._t_prev) / self.ts) - 1)
            if skipped > 0:
                self.overruns += skipped
                if self._controlling:
                    self.controller.skip_periods(skipped)
                    self.supervisor.loop_stalled(t, skipped)
        self._t_prev = t

    def shutdown(self, t: float, frames: int = 3) -> None:
        """Stop: disabled zero-speed commands, sent even if the bus has been failing."""
        self.state = GatewayState.STOPPED
        for _ in range(frames):
            self._send_command(t, 0.0, False)
        self._send_stop_frames(t)
        self._send_status(t, essential=True)

    # -- receive -----------------------------------------------------------------------------
    def _receive(self, t: float, bus_now: float) -> tuple[float, float] | None:
        """Drain and classify everything; the newest valid encoder sample as (y, age).

        Every frame gets the E2E checks in the order it came; every encoder frame that passes
        them gets the freshness checks (the next sample numbers, not too old) at once, so that a
        replayed frame whose alive counter happens to fit never takes the place of the real one.
        Of the fresh samples the newest is used (a burst after a stall is superseded); it must
        also be plausible against the last one used.
        """
        candidate: tuple[float, float] | None = None
        classify = self.receiver.classify
        for msg in self.io.drain():
            got = classify(msg)
            if got is None:
                continue
            if type(got) is Rejection:       # (an Enum member's type is its class)
                frame_id = msg.arbitration_id
                self.supervisor.rejected(got, t, frame_id == self._encoder_id,
                                         status=frame_id == self._status_id)
                continue
            name = got.name
            if name == "EHA_ENCODER":
                fresh = self._fresh_sample(got, t, bus_now)
                if type(fresh) is Rejection:
                    self.receiver.count(name, fresh)
                    self.supervisor.rejected(fresh, t, True)
                elif fresh is not None:
                    candidate = fresh
            elif name == "EHA_DRIVE_STATUS":
                _, values, stamp, _ = got
                self.drive_state = _DRIVE_STATES[int(values["DriveState"])]
                if self.state in _CONTROLLING:    # (the supervisor takes it only then)
                    # taken when its bus timestamp says, on the gateway's clock (the
                    # witness's time_resolution)
                    self.supervisor.drive_status(t, values, True, t - (bus_now - stamp))
            elif name == "EHA_RESET_REQ" and int(got.values["Request"]) == 1:
                # Only a fault that was already latched when this cycle began is reset: a
                # request can never clear a fault detected in the same cycle.
                self._reset_requested = self._faulted_at_entry
        if candidate is None:
            return None
        y, age = candidate
        if not self.supervisor.plausible(y, t - age, t):
            self.receiver.count("EHA_ENCODER", Rejection.IMPLAUSIBLE)
            return None
        return y, age

    def _fresh_sample(self, got: Received, t: float, bus_now: float
                      ) -> tuple[float, float] | Rejection | None:
        """(y, age) of an encoder frame that is recent and continues the sample sequence.

        The sample is ``age`` old, within [-Ts, (timeout + 1)*Ts] (else it is stale: counted,
        not used, no trace left), and continues the :class:`SampleSequence`. That is the E2E
        alive-counter check for the encoder, made stronger by the 8-bit sample number and the
        time stamp: a replayed frame whose 4-bit counter happens to fit fails it, and a
        genuine burst after a stall passes it.
        """
        v = got.values
        if v["EncoderStatus"] != 0:
            if v["EncoderStatus"] == DRIVE_FAULT_IN_SAMPLE:   # the drive's own fault report
                self.supervisor.drive_status(t, {"DriveState": int(DriveState.FAULT),
                                                 "DriveFault": 0, **v},
                                             self.state in _CONTROLLING)
                return None
            return Rejection.ENCODER_STATUS
        if self._age_from_stamp:
            now_us = round(t * 1e6)
            age = (((now_us - int(v["SampleTime"])) + 32768) % 65536 - 32768) / 1e6
            # The stamp gives the age modulo its wrap; the frame's receive time bounds it from
            # below (taken before received). A frame that waited in a queue or a transport for
            # more than half a wrap is older than its stamp says by whole wraps: stale, not
            # fresh (taken as fresh, one that waited 66 ms reads 0.5 ms old and puts the sample
            # sequence 65.5 ms ahead: the genuine samples after it fail as replays). Receive
            # times not on the bus clock (an age from them beyond a second) are not used.
            received_age = bus_now - got.timestamp
            if age < received_age - 0.5 * STAMP_WRAP_S and received_age < 1.0:
                age += STAMP_WRAP_S * math.ceil((received_age - 0.5 * STAMP_WRAP_S - age)
                                                / STAMP_WRAP_S)
        else:
            age = (bus_now - got.timestamp) + self._encoder_wire_s + self.cfg.timing.drive_latency_s
        if not -self.ts <= age <= self._max_sample_age:
            self.receiver.count(got.name, Rejection.SAMPLE_STALE)
            return None
        seq, counter = int(v["SampleSeq"]), int(v["E2E_Counter"])
        sequence, taken = self._sequence, t - age
        last = sequence.last
        # the next sample of the stream, nearly every frame: SampleSequence.accept's first
        # case (its test and its update) without the call
        if (last is not None and (seq - last[0]) & 0xFF == 1 and taken > last[2]
                and (counter - last[1]) & 0x0F == 1):
            sequence.last, sequence._candidate = (seq, counter, taken), None
        else:
            verdict = sequence.accept(seq, counter, taken, self.state not in _CONTROLLING)
            if verdict is not None:
                return verdict
        return float(v["Position"]), age

    # -- states ------------------------------------------------------------------------------
    def _trip(self, code: FaultCode, t: float, detail: str) -> None:
        if self.state in (GatewayState.FAULT, GatewayState.STOPPED):
            return
        self.state = GatewayState.FAULT
        self.fault = code
        self._fault_since = t
        self._stop_frames_due = True
        self.supervisor.disarm()
        origin = t if self.t_origin is None else self.t_origin
        self.fault_events.append(FaultEvent(code, t, detail, t_run=t - origin))

    def _advance_state(self, t: float, sample: tuple[float, float] | None) -> None:
        s = self.state
        if s == _FAULT:
            rearm = (self.cfg.safety.auto_rearm and self._fault_since is not None
                     and t - self._fault_since >= self.cfg.safety.rearm_delay_s)
            if self._reset_requested or rearm:
                self._reset_requested = False
                self.fault = FaultCode.NONE
                self.supervisor.reset()
                self.receiver.resync()
                self._sequence.reset()
                self.state = _WAIT_FEEDBACK
            return
        self._reset_requested = False
        if s == _WAIT_FEEDBACK and self.supervisor.valid_streak >= self.cfg.arming.feedback_samples:
            lo, hi = self.cfg.safety.soft_limits_m
            # Never arm into a known fault: a drive that reports one, or a piston off limits.
            if self.drive_state != DriveState.FAULT and lo <= sample[0] <= hi:
                self._arm(t, sample)
        elif s == _ARMING and t - self._t_arm >= self.cfg.arming.blend_s:
            self.state = _RUNNING

    def _arm(self, t: float, sample: tuple[float, float]) -> None:
        y0, age = sample
        self.controller.reset(y0, 0.0)
        self._t_arm = t
        self._reference = Blended(self.scenario, y0, self.cfg.arming.blend_s)
        self.supervisor.arm(y0, t - age)
        self.state = GatewayState.ARMING
        # the drive profile's frames that arm the drive: before the first enabled command
        for frame in self.protocol.arm_frames(t):
            self.io.send(frame, essential=True)

    def _control(self, t: float, sample: tuple[float, float] | None, lateness: float = 0.0
                 ) -> tuple[float, bool, float, float]:
        """(command, enable, reference now, reference when the sample was taken)."""
        # running, the blend is over: its reference is the scenario's (Blended.sample's own
        # first case, without the call)
        ref: RefSample = (self.scenario if self.state == _RUNNING
                          else self._reference).sample(t - self._t_arm)
        y, age = (None, 0.0) if sample is None else sample
        r_then = math.nan if sample is None else (
            ref.x if age == 0.0 else self._reference.position(t - self._t_arm - age))
        if y is not None and age < 0.0:
            y = self._at_deadline(y, age)
            age = 0.0
        if lateness > 0.0:     # the command leaves late and acts late: the observer's model
            self.controller.sends_late(lateness)
        u = self.controller.step(y, ref, age)
        est = self._estimates = self.controller.estimates()
        isfinite = math.isfinite
        # one test where all are finite (a sum of finite floats is finite unless it overflows,
        # and inf or nan in any term makes it inf or nan); term by term only if the sum is not
        total = u if est is None else u + est[0] + est[1] + est[2] + est[3]
        if not isfinite(total) and (not isfinite(u) or (est is not None and not (
                isfinite(est[0]) and isfinite(est[1]) and isfinite(est[2]) and isfinite(est[3])))):
            self._trip(FaultCode.CONTROLLER_NONFINITE, t, f"controller output {u!r}")
            return 0.0, False, ref.x, r_then
        if self.supervisor.estimates(t, est):
            return 0.0, False, ref.x, r_then
        if self.state == _RUNNING and self.supervisor.tracking_lost(
                t, sample, r_then, self.controller.saturated):
            return 0.0, False, ref.x, r_then
        return u, True, ref.x, r_then

    def _at_deadline(self, y: float, age: float) -> float:
        """A sample taken ``-age`` after the deadline (the cycle woke late, the drive sampled
        meanwhile), taken back to the deadline along the estimated velocity: the controller's
        time runs on deadlines. Taken as it was, the observer would be corrected with a
        position up to a period newer than it assumes (12 um at the sine's peak speed), and
        its disturbance estimate, the damping gain and the command would swing with every late
        cycle. A controller without estimates (PID) takes the sample as it is."""
        est = self.controller.estimates()
        return y if est is None else y + est[1] * age

    # -- send and record ---------------------------------------------------------------------
    def _send_command(self, t: float, speed: float, enable: bool) -> bool:
        """Send this cycle's command; True if the bus took it."""
        cycle = self.cycle_index & 0xFFFF
        if self._sync_frame is not None:
            self.io.send(self._sync_frame(t), owned=True)
        try:
            # (Enable, MotorSpeedCmd, GwCycle): the order of the codec's fields
            frame = self._command_frame(t, 1 if enable else 0, speed if enable else 0.0, cycle)
        except (EncodeError, OverflowError, ValueError) as err:
            # The limits keep commands inside the schema; should one still not encode, stop.
            self._trip(FaultCode.CONTROLLER_NONFINITE, t, f"command does not encode: {err}")
            frame = self._command_frame(t, 0, 0.0, cycle)
        return self.io.send(frame, owned=True)

    def _send_stop_frames(self, t: float) -> None:
        """The drive profile's frames that stop the drive, after the zero command."""
        for frame in self.protocol.stop_frames(t):
            self.io.send(frame, essential=True)

    def _send_status(self, t: float, essential: bool = False) -> None:
        values = {"GwState": int(self.state), "ActiveFault": int(self.fault),
                  "Controller": CONTROLLER_IDS[self.cfg.controller],
                  "LoopOverruns": min(self.overruns, 65535),
                  "RejectedFrames": min(self.receiver.rejected_total, 65535)}
        self.io.send(self.protocol.gw_status.frame(values, timestamp=t), essential=essential)

    def _record(self, t, lateness, compute, age, y, ref, ref_sample, command, enable) -> None:
        # the estimates _control read this cycle, if it ran (nothing has moved them since)
        est = self._estimates
        if est is None and self._t_arm is not None:
            est = self.controller.estimates()
        x1, x2, x3, d = est if est is not None else (math.nan,) * 4
        t_scn = math.nan if self._t_arm is None else t - self._t_arm
        # One tuple into the preallocated row: the order of recorder.CYCLE_FIELDS.
        self.recorder.append((t, t_scn, lateness, compute, age, y, ref, ref_sample, command,
                              enable, int(self.state), int(self.fault), x1, x2, x3, d,
                              getattr(self.controller, "kd", math.nan),
                              self.receiver.rejected_total, self.io.send_failures))
