"""The feedback supervisor: every detection of the gateway, the model-based ones included.

The gateway's cycle is receive, supervise, control, send; this module is "supervise". It owns
the safety settings (:class:`SafetyConfig`) and decides every fault the gateway latches:

- frames: rejections of one class at the bad-frame rate (``E2E_CRC``, ``E2E_COUNTER``,
  ``BAD_FRAME``, ``BUS_ERROR``), consecutive failed sends or receives (``BUS_ERROR``);
- feedback lost: cycles without a valid sample (``ENCODER_TIMEOUT``, or the class of the frames
  that came and were rejected);
- feedback lying, from its own model (:mod:`eha_hil.safety.feedback_model`), independent of the
  controller: a reading within one count while the model moves (``ENCODER_STUCK``), readings or
  an offset the plant cannot have produced (``ENCODER_IMPLAUSIBLE``, implausible samples
  included: a rejected sample is evidence, not a gap), a piston moving against the command with
  a growing innovation (``OVERLOAD``); after a gap (samples lost, a host stall) the bound widens
  with the prediction's age, and a sample the linear model could not carry through the gap
  re-synchronises it rather than counting as a lie;
- a frozen reading against the drive's chamber pressures (:mod:`eha_hil.safety.pressure_witness`):
  the pump's flow the higher chamber did not take went into a moving piston
  (``ENCODER_STUCK``); a reading the model calls stuck while the oil shows the piston held too
  is a jam, a piston held against the pump (``OVERLOAD``); ``EHA_DRIVE_STATUS`` no longer
  coming at its expected period (``DRIVE_STATUS_TIMEOUT``);
- estimates: the controller's lumped disturbance (or, for a controller without one, the model's
  unknown force over the mass) beyond ``g0*w_max`` (what a steady speed puts into the chain's
  ``d``) plus ``estimate_bound_factor`` design bounds, for ``estimate_bound_time_s``
  (``MODEL_MISMATCH``);
- position: outside the soft limits (``SOFT_LIMIT``), off the reference or the command held at
  its limits for too long (``TRACKING_ERROR``); the drive's own fault (``DRIVE_FAULT``).

The supervisor reads no clock and sends nothing: times come in, faults go out through ``trip``.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Callable

from eha_hil.control.gains import DAMPING_D_AT_CAP
from eha_hil.model import PlantConfig
from eha_hil.protocol import Rejection

# A rejection of a consumed message counts towards the fault of its class. An implausible
from eha_hil.safety.config import SafetyConfig, oil_release_speed
from eha_hil.safety.model_check import ModelCheck
from eha_hil.safety.pressure_witness import PressureWitness
from eha_hil.safety.states import DriveState, FaultCode

# sample is not here: it is evidence for the model check, which names it.
REJECTION_FAULT = {
    Rejection.E2E_CRC: FaultCode.E2E_CRC,
    Rejection.E2E_REPEAT: FaultCode.E2E_COUNTER,
    Rejection.E2E_JUMP: FaultCode.E2E_COUNTER,
    Rejection.WRONG_DLC: FaultCode.BAD_FRAME,
    Rejection.OUT_OF_RANGE: FaultCode.BAD_FRAME,
    Rejection.NON_FINITE: FaultCode.BAD_FRAME,
    Rejection.DECODE_ERROR: FaultCode.BAD_FRAME,
    Rejection.REMOTE_FRAME: FaultCode.BAD_FRAME,
    Rejection.SAMPLE_SEQ: FaultCode.E2E_COUNTER,
    Rejection.ERROR_FRAME: FaultCode.BUS_ERROR,
}
_DRIVE_FAULT = DriveState.FAULT
# Position margin of the plausibility check beyond max_speed*dt: quantisation and noise.
PLAUSIBLE_MARGIN_M = 50e-6

class RejectionWindow:
    """Counts rejections per fault class over a sliding time window."""

    def __init__(self, window_s: float):
        self.window_s = window_s
        self._events: dict[FaultCode, deque] = {}

    def add(self, code: FaultCode, t: float, n: int = 1) -> int:
        q = self._events.setdefault(code, deque())
        for _ in range(n):
            q.append(t)
        while q and q[0] <= t - self.window_s:
            q.popleft()
        return len(q)

    def clear(self) -> None:
        self._events.clear()


class Supervisor:
    """Every detection of the gateway (module docstring); faults leave through ``trip``."""

    def __init__(self, safety: SafetyConfig, plant: PlantConfig, ts: float, delay: float,
                 slew_max: float, w_max: float, age_resolution: float,
                 trip: Callable[[FaultCode, float, str], None],
                 status_time_resolution: float = 0.0):
        self.cfg = safety
        w = w_max if math.isfinite(w_max) else plant.w_max
        self.estimate_limit = plant.g0 * w + safety.estimate_bound_factor * DAMPING_D_AT_CAP
        self.plant = plant
        self.ts = ts
        self.trip = trip
        self.rejections = RejectionWindow(safety.bad_frame_window_s)
        self.encoder_rejections: Counter = Counter()   # since the last valid sample
        self.missing = 0
        self.valid_streak = 0
        self.model_check = ModelCheck(safety, plant, ts, delay, slew_max, age_resolution)
        self.witness = PressureWitness(plant, safety.drive_status_period_s, delay,
                                       count=self.model_check.count,
                                       noise=safety.encoder_noise_m,
                                       k_sigma=safety.innovation_k_sigma,
                                       tolerance=safety.bulk_modulus_tolerance,
                                       time_resolution=status_time_resolution,
                                       span=safety.witness_span_periods)
        # Counted in cycles run, as the encoder's timeout is: a stall of the loop's host (the
        # frames wait in the queue) has its own bound. A drive gone silent altogether is the
        # encoder's timeout, named first.
        self._status_limit = max(math.ceil(safety.drive_status_timeout_periods
                                           * safety.drive_status_period_s / ts - 1e-9),
                                 safety.encoder_timeout_periods + 2)
        self._status_missing: int | None = None  # cycles since the last drive status (armed)
        # The reading's own repeats, every valid sample (the model check counts only the ones
        # it trusts): the witness's frozen reading, held since the instant of its first sample.
        self._still_at, self._still_since = math.nan, math.inf
        # drive status frames awaiting a sample; without samples for a while the newest matter
        self._status: deque[tuple[float, dict]] = deque(maxlen=8)
        self._tracking_over_since: float | None = None
        self._saturated_since: float | None = None
        self._estimate_over_since: float | None = None
        self._last_used: tuple[float, float] | None = None   # (y, time taken)
        self._reach_from = 0.0    # the time the reach of the next sample counts from
        self._last_arrival: float | None = None
        self.peak_estimate = 0.0   # largest |d_hat| seen (for the margin)
        # the settings every cycle reads, once
        self._witness_on = safety.pressure_witness
        self._encoder_timeout = safety.encoder_timeout_periods
        self._bus_error_cycles = safety.bus_error_cycles
        self._soft_limits = safety.soft_limits_m
        # the fastest piston the plausibility check admits: the pump's speed and the oil's
        self.reach_speed = safety.max_speed_m_s + oil_release_speed(safety, plant)
        self._tracking_band, self._tracking_time = (safety.tracking_error_m,
                                                    safety.tracking_error_time_s)
        self._still_band = self.model_check.count * 1.001

    # -- life cycle ----------------------------------------------------------------------------
    def reset(self) -> None:
        """After a fault is reset: counts and references anew, the model stopped."""
        self.rejections.clear()
        self.encoder_rejections.clear()
        self._last_used = self._last_arrival = None
        self.valid_streak = 0
        self._still_at, self._still_since = math.nan, math.inf
        self._status.clear()
        self.model_check.stop()

    def arm(self, y0: float, t_sample: float) -> None:
        self._tracking_over_since = self._saturated_since = self._estimate_over_since = None
        self._status_missing = 0
        self._status.clear()
        self.witness.reset()
        if self.cfg.model_check:
            self.model_check.start(y0, t_sample)

    def disarm(self) -> None:
        self.model_check.stop()
        self._status_missing = None

    # -- frames --------------------------------------------------------------------------------
    def rejected(self, reason: Rejection, t: float, encoder: bool, status: bool = False) -> None:
        if status:
            # A rejected status frame takes the witness's pending frames with it: a replayed
            # status whose counter passed E2E has the genuine one after it rejected, and which
            # of the two came first is not known.
            self._status.clear()
            self.witness.reset()
        code = REJECTION_FAULT.get(reason)
        if encoder:
            self.encoder_rejections[code or FaultCode.ENCODER_TIMEOUT] += 1
        if code is None:
            return
        n = self.rejections.add(code, t)
        if n >= self.cfg.bad_frame_limit:
            self.trip(code, t, f"{n} frames rejected ({reason.value}) within "
                               f"{self.cfg.bad_frame_window_s:g} s")

    def plausible(self, y: float, t_sample: float, t: float) -> bool:
        """A sample moved no faster than :attr:`reach_speed` from the last one used.

        The reach grows with the time since the last used sample only over samples that never
        arrived: a sample that came and was rejected as implausible is evidence (it goes to the
        model check), not a gap that lets the next one through.
        """
        last, previous = self._last_used, self._last_arrival
        self._last_arrival = t_sample
        if last is not None and previous is not None:
            span = t_sample - self._reach_from      # (at least one period)
            if abs(y - last[0]) > self.reach_speed * (span if span > self.ts else self.ts) \
                    + PLAUSIBLE_MARGIN_M:
                self._reach_from += t_sample - previous     # covered by a sample, not a gap
                self.encoder_rejections[FaultCode.ENCODER_IMPLAUSIBLE] += 1
                self._model_sample(y, t_sample, t, trusted=False)
                return False
        self._last_used = (y, t_sample)
        self._reach_from = t_sample
        return True

    def drive_status(self, t: float, values: dict, active: bool,
                     t_taken: float | None = None) -> None:
        """A drive status frame taken at ``t_taken`` (default: ``t``), read at ``t``."""
        if not active:
            return
        # The chamber pressures are not a fault of their own: braking from full speed touches
        # the relief pressure for tens of milliseconds (and the paper's plant has no valves).
        # An overload shows as the piston moving against the command (the model check), or as
        # a held reading whose pressures show the piston held too (the witness).
        if int(values["DriveState"]) == _DRIVE_FAULT:
            self.trip(FaultCode.DRIVE_FAULT, t, "drive reports fault "
                      + values.get("DriveFaultName", str(int(values["DriveFault"]))))
            return
        self._status_missing = 0
        if self._witness_on and self.model_check.active:
            # decided once a sample taken at or after it says whether the reading held
            self._status.append((t if t_taken is None else t_taken, values))

    def _witness(self, t: float, t_sample: float) -> None:
        """The status frames taken by ``t_sample`` before the pressure witness."""
        pending, witness = self._status, self.witness
        until, still_since = t_sample + 1e-9, self._still_since
        while pending and pending[0][0] <= until:
            taken, values = pending.popleft()
            if taken < still_since:
                witness.moving(taken)
                continue
            v = witness.status(taken, float(values["PressureA"]), float(values["PressureB"]),
                               float(values["MotorSpeed"]), self._still_at, still_since,
                               int(values["E2E_Counter"]))
            if v is not None and v.statistic > 1.0:
                self.trip(FaultCode.ENCODER_STUCK, t,
                          f"reading held at {self._still_at:.6f} m while the pump displaced "
                          f"{v.displacement * 1e3:.3f} mm of piston travel and chamber "
                          f"{v.chamber} took only {v.compression * 1e3:.3f} mm of it (pressure "
                          f"witness, statistic {v.statistic:.1f})")
                return

    def status_stale(self, t: float) -> bool:
        """DRIVE_STATUS_TIMEOUT: no drive status for ``drive_status_timeout_periods`` of its
        expected period while controlling (the witness and the drive's fault report blind),
        counted in cycles run."""
        missing = self._status_missing
        if missing is None or missing <= self._status_limit:
            return False
        self.trip(FaultCode.DRIVE_STATUS_TIMEOUT, t,
                  f"no EHA_DRIVE_STATUS for {missing} periods of {self.ts * 1e3:g} ms (expected "
                  f"every {self.cfg.drive_status_period_s:g} s: [safety] drive_status_period_s "
                  f"is the drive's status period)")
        return True

    # -- feedback ------------------------------------------------------------------------------
    def feedback(self, t: float, sample: tuple[float, float] | None, active: bool,
                 io) -> None:
        """Feedback lost (cycles run without a new sample), the bus, the soft limits, and the
        model check of the sample. (Deadlines the loop itself missed are not counted here: the
        samples kept coming and wait in the queue; a stall has its own bound.)"""
        if sample is None:
            self.missing += 1
            self.valid_streak = 0
        else:
            self.missing = 0
            self.valid_streak += 1
            if self.encoder_rejections:
                self.encoder_rejections.clear()
        if active and self.missing > self._encoder_timeout:
            # Frames that came but were rejected name the cause better than the timeout.
            cause = (self.encoder_rejections.most_common(1)[0][0] if self.encoder_rejections
                     else FaultCode.ENCODER_TIMEOUT)
            self.trip(cause, t, f"no valid encoder sample for {self.missing} periods"
                      + (f" ({sum(self.encoder_rejections.values())} encoder frames rejected)"
                         if self.encoder_rejections else ""))
        bound = self._bus_error_cycles
        if io.consecutive_failures >= bound:
            self.trip(FaultCode.BUS_ERROR, t, f"{io.consecutive_failures} sends failed "
                                              f"in a row: {io.last_error}")
        if io.consecutive_receive_failures >= bound:
            self.trip(FaultCode.BUS_ERROR, t, f"{io.consecutive_receive_failures} "
                                              f"receives failed in a row: {io.last_error}")
        if active and self._status_missing is not None:
            self._status_missing += 1
            if self._status_missing > self._status_limit:
                self.status_stale(t)
        if sample is not None:
            y, t_sample = sample[0], t - sample[1]
            if not abs(y - self._still_at) <= self._still_band:
                self._still_at, self._still_since = y, t_sample
            if self._status:
                self._witness(t, t_sample)
            if active:
                lo, hi = self._soft_limits
                if not lo <= y <= hi:
                    self.trip(FaultCode.SOFT_LIMIT, t, f"position {y:.6f} m outside [{lo}, {hi}]")
                got = self.model_check.sample(y, t_sample, True)   # _model_sample, inline
                if got is not None:
                    self._model_fault(got, t)

    def loop_stalled(self, t: float, skipped: int) -> None:
        """The loop itself stood still for ``skipped`` deadlines while controlling."""
        if skipped > self.cfg.max_stall_periods:
            # No feedback was acted on for as long.
            self.trip(FaultCode.ENCODER_TIMEOUT, t, f"the loop stalled for {skipped} periods")

    def _model_sample(self, y: float, t_sample: float, t: float, trusted: bool) -> None:
        got = self.model_check.sample(y, t_sample, trusted)
        if got is not None:
            self._model_fault(got, t)

    def _model_fault(self, got: tuple[FaultCode, str], t: float) -> None:
        """The model check's fault, named OVERLOAD where the oil shows the piston held."""
        code, detail = got
        held = self.witness.held() if code == FaultCode.ENCODER_STUCK else None
        if held is not None:
            # The reading is held and so is the piston: the oil shows it pushed against.
            how = (f"chamber {held.chamber} compressed {held.compression * 1e3:.3f} of the "
                   f"{held.displacement * 1e3:.3f} mm the pump displaced")
            code, detail = FaultCode.OVERLOAD, f"piston held against the pump ({how}): {detail}"
        self.trip(code, t, detail)

    def commit(self, t: float, command: float) -> None:
        """The command sent at deadline ``t`` (zero when disabled), for the models."""
        mc = self.model_check
        if mc.active:
            mc.model.commit(t, command)
        if self._witness_on:
            self.witness.commit(t, command)

    # -- control -------------------------------------------------------------------------------
    def estimates(self, t: float, est: tuple | None) -> bool:
        """MODEL_MISMATCH: the controller's lumped disturbance (the model's unknown force over
        the mass, for a controller without one) beyond its design bound for too long."""
        if est is not None:
            d, what = est[3], "controller's disturbance estimate"
        elif self.model_check.active:
            d, what = self.model_check.model.estimate[5] / self.plant.m, "model's unknown force/m"
        else:
            return False
        limit, size = self.estimate_limit, abs(d)
        if size > self.peak_estimate:
            self.peak_estimate = size
        if size <= limit:
            self._estimate_over_since = None
            return False
        if self._estimate_over_since is None:
            self._estimate_over_since = t
        if t - self._estimate_over_since >= self.cfg.estimate_bound_time_s:
            self.trip(FaultCode.MODEL_MISMATCH, t, f"{what} {d:.0f} beyond +-{limit:.0f} for "
                                                   f"{t - self._estimate_over_since:.3f} s")
            return True
        return False

    def tracking_lost(self, t: float, sample, r_then: float, saturated: bool) -> bool:
        """TRACKING_ERROR: out of the band, or cut by the limits, for too long (SafetyConfig)."""
        limit_t = self._tracking_time
        if sample is not None:
            if abs(sample[0] - r_then) <= self._tracking_band:
                self._tracking_over_since = None
            elif self._tracking_over_since is None:
                self._tracking_over_since = t
        if not saturated:
            self._saturated_since = None
        elif self._saturated_since is None:
            self._saturated_since = t
        over, held = self._tracking_over_since, self._saturated_since
        if over is None and held is None:       # (nearly every cycle: no tuples built)
            return False
        for since, what in ((over, "position outside the tracking band"),
                            (held, "command held at its limits")):
            if since is not None and t - since >= limit_t:
                self.trip(FaultCode.TRACKING_ERROR, t, f"{what} for {t - since:.3f} s")
                return True
        return False

    def margins(self) -> dict[str, float]:
        """Threshold over the largest healthy statistic seen, per model-based check."""
        mc = self.model_check
        return {"innovation": _ratio(1.0, mc.test.peak),
                "force": _ratio(mc.force_limit, mc.peak_force),
                "pressure": _ratio(1.0, self.witness.peak),
                "estimate": _ratio(self.estimate_limit, self.peak_estimate)}


def _ratio(threshold: float, peak: float) -> float:
    return threshold / peak if peak > 0 else math.inf
