"""The feedback supervisor: every detection of the gateway, the model-based ones included.

The gateway's cycle is receive, supervise, control, send; this module is "supervise". It owns
the safety settings (:class:`SafetyConfig`) and decides every fault the gateway latches:

- frames: rejections of one class at the bad-frame rate (``E2E_CRC``, ``E2E_COUNTER``,
  ``BAD_FRAME``, ``BUS_ERROR``), consecutive failed sends or receives (``BUS_ERROR``);
- feedback lost: cycles without a valid sample (``ENCODER_TIMEOUT``, or the class of the frames
  that came and were rejected);
- feedback lying, from its own model (:mod:`eha_hil.model_check`), independent of the controller:
  a reading within one count while the model moves (``ENCODER_STUCK``), readings or an offset
  the plant cannot have produced (``ENCODER_IMPLAUSIBLE``, implausible samples included: a
  rejected sample is evidence, not a gap), a piston moving against the command with a
  growing innovation (``OVERLOAD``); after a gap (samples lost, a host stall) the bound widens
  with the prediction's age, and a sample the linear model could not carry through the gap
  re-synchronises it rather than counting as a lie;
- a frozen reading against the drive's chamber pressures (:mod:`eha_hil.pressure_witness`):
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
from dataclasses import dataclass

import numpy as np

from eha_hil.config import ConfigError, require_positive
from eha_hil.control.gains import DAMPING_D_AT_CAP
from eha_hil.model import PlantConfig
from eha_hil.model_check import (Evidence, FeedbackModel, InnovationBound, WindowTest,
                                 innovation_bound, kalman_design)
from eha_hil.pressure_witness import PressureWitness
from eha_hil.protocol import Rejection
from eha_hil.states import DriveState, FaultCode

# A rejection of a consumed message counts towards the fault of its class. An implausible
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


@dataclass(frozen=True)
class SafetyConfig:
    encoder_timeout_periods: int = 3     # ENCODER_TIMEOUT after this many periods without sample
    # ... and after the loop itself misses this many deadlines in a row (its host stalled);
    # shorter stalls only count as overruns. Below the drive's 50 ms command watchdog.
    max_stall_periods: int = 20
    bad_frame_limit: int = 5             # rejections of one class within the window trip it
    bad_frame_window_s: float = 0.1
    # Alive-counter advance accepted (frames lost in between) for EHA_DRIVE_STATUS and
    # EHA_RESET_REQ; the encoder's counter is checked against its sample sequence instead.
    max_counter_delta: int = 4
    soft_limits_m: tuple[float, float] = (-0.095, 0.095)
    brake_zone_m: float = 0.005          # commands towards a soft limit taper to 0 over this
    # TRACKING_ERROR: |position - reference| beyond tracking_error_m, or the command cut by
    # its limits, continuously for tracking_error_time_s. A 20 mm step leaves the band and
    # rides the speed limit for about 40 ms; a stuck encoder does both for good.
    tracking_error_m: float = 0.005
    tracking_error_time_s: float = 0.2
    # The piston's speed under the pump alone (Dp*w_max/SB = 0.466 m/s at 300 rad/s); the
    # plausibility reach adds what the oil can release on top of it (oil_release_speed): a
    # sample implying a faster piston is implausible.
    max_speed_m_s: float = 0.5
    bus_error_cycles: int = 10           # consecutive failed sends (or receives) before BUS_ERROR
    auto_rearm: bool = False
    rearm_delay_s: float = 1.0
    # The model check (eha_hil.model_check): the innovation bound is derived from the design's
    # numbers; these are its inputs and the decision's window.
    model_check: bool = True
    innovation_k_sigma: float = 5.0      # standard deviations of the innovation in the bound
    encoder_noise_m: float = 2e-6        # the encoder noise the gains are designed for
    delay_uncertainty_periods: float = 0.5   # error of the transport-delay model, in periods
    innovation_window: int = 8           # samples in the window ...
    innovation_hits: int = 3             # ... of which this many out of the bound trip
    # MODEL_MISMATCH: |d_hat| beyond g0*w_max (the chain's lumped d at a steady speed is
    # -g0*u) plus this many times the design bound DAMPING_D_AT_CAP ...
    estimate_bound_factor: float = 3.0
    estimate_bound_time_s: float = 0.05  # ... for this long
    # The pressure witness (eha_hil.pressure_witness): EHA_DRIVE_STATUS is expected every
    # drive_status_period_s (the drive's status PDO period); none for drive_status_timeout_periods
    # of them while controlling is DRIVE_STATUS_TIMEOUT. The bulk modulus is known to
    # +-bulk_modulus_tolerance (the design's robustness range). The witness decides over the
    # last witness_span_periods status periods of a frozen reading, in one oil.
    pressure_witness: bool = True
    drive_status_period_s: float = 0.001
    drive_status_timeout_periods: int = 10
    bulk_modulus_tolerance: float = 0.5
    witness_span_periods: int = 4

    def __post_init__(self) -> None:
        if self.encoder_timeout_periods < 1:
            raise ConfigError("safety.encoder_timeout_periods", "must be >= 1")
        if self.max_stall_periods < 1:
            raise ConfigError("safety.max_stall_periods", "must be >= 1")
        if self.bad_frame_limit < 1:
            raise ConfigError("safety.bad_frame_limit", "must be >= 1")
        require_positive("safety.bad_frame_window_s", self.bad_frame_window_s)
        if not 1 <= self.max_counter_delta <= 14:
            raise ConfigError("safety.max_counter_delta", "must lie in 1..14")
        lo, hi = self.soft_limits_m
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ConfigError("safety.soft_limits_m", f"limits out of order or not finite: "
                                                      f"[{lo}, {hi}]")
        if not 0 <= self.brake_zone_m:
            raise ConfigError("safety.brake_zone_m", "must be >= 0")
        if 2 * self.brake_zone_m >= hi - lo:
            raise ConfigError("safety.brake_zone_m", "the two brake zones overlap")
        require_positive("safety.tracking_error_m", self.tracking_error_m)
        require_positive("safety.tracking_error_time_s", self.tracking_error_time_s)
        require_positive("safety.max_speed_m_s", self.max_speed_m_s)
        if self.bus_error_cycles < 1:
            raise ConfigError("safety.bus_error_cycles", "must be >= 1")
        require_positive("safety.rearm_delay_s", self.rearm_delay_s)
        _require_range("safety.innovation_k_sigma", self.innovation_k_sigma, 3.0, 20.0)
        _require_range("safety.encoder_noise_m", self.encoder_noise_m, 0.0, 1e-4)
        _require_range("safety.delay_uncertainty_periods", self.delay_uncertainty_periods,
                       0.0, 20.0)
        if not 2 <= self.innovation_hits <= self.innovation_window <= 64:
            raise ConfigError("safety.innovation_hits", f"need 2 <= innovation_hits <= "
                                                        f"innovation_window <= 64 (one outlier "
                                                        f"must not trip), got "
                                                        f"{self.innovation_hits} of "
                                                        f"{self.innovation_window}")
        _require_range("safety.estimate_bound_factor", self.estimate_bound_factor, 1.0, 20.0)
        _require_range("safety.estimate_bound_time_s", self.estimate_bound_time_s, 0.001, 1.0)
        _require_range("safety.drive_status_period_s", self.drive_status_period_s, 0.0005, 0.1)
        if not (isinstance(self.drive_status_timeout_periods, int)
                and 2 <= self.drive_status_timeout_periods <= 1000):
            raise ConfigError("safety.drive_status_timeout_periods",
                              f"must be an integer in 2..1000, got "
                              f"{self.drive_status_timeout_periods!r}")
        if self.drive_status_timeout_periods * self.drive_status_period_s > 1.0:
            raise ConfigError("safety.drive_status_timeout_periods",
                              f"{self.drive_status_timeout_periods} x "
                              f"{self.drive_status_period_s:g} s: a drive silent for over a "
                              f"second is no longer watched")
        _require_range("safety.bulk_modulus_tolerance", self.bulk_modulus_tolerance, 0.0, 0.9)
        if not (isinstance(self.witness_span_periods, int)
                and 1 <= self.witness_span_periods <= 64):
            raise ConfigError("safety.witness_span_periods",
                              f"must be an integer in 1..64, got {self.witness_span_periods!r}")


def oil_release_speed(safety: SafetyConfig, plant: PlantConfig) -> float:
    """The speed [m/s] the oil can add to the pump's: the rod-side chamber, at its largest
    within the soft limits and in the softest oil the design tolerates, an undamped spring on
    the piston, letting go of its whole range, from the relief pressure to none. (Beta
    x0.5 and +1000 N drove the piston at 0.52 m/s after the 20 mm step, chamber B letting go
    of 17 MPa as the pump slowed: 0.52 mm in one period against the 0.55 mm of the pump's
    0.5 m/s alone.)"""
    stroke = max(abs(x) for x in safety.soft_limits_m)
    volume = plant.VB0 + plant.SB * stroke
    beta = (1.0 - safety.bulk_modulus_tolerance) * plant.beta
    return plant.P_relief * math.sqrt(volume / (beta * plant.m))


def _require_range(name: str, value: float, lo: float, hi: float) -> None:
    if not (isinstance(value, int | float) and lo <= value <= hi):
        raise ConfigError(name, f"must lie in [{lo:g}, {hi:g}], got {value!r}")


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


class ModelCheck:
    """The innovation test of :mod:`eha_hil.model_check` and the classification of its trips."""

    def __init__(self, safety: SafetyConfig, plant: PlantConfig, ts: float, delay: float,
                 slew_max: float, age_resolution: float):
        self.safety = safety
        noise = safety.encoder_noise_m
        resolution = plant.encoder_resolution
        self.count = max(resolution, 1e-7)        # one count of the encoder
        design = kalman_design(plant, ts, noise=noise, resolution=resolution,
                               d_bound=DAMPING_D_AT_CAP)
        self.bound: InnovationBound = innovation_bound(
            plant, ts, noise=noise, resolution=resolution, d_bound=DAMPING_D_AT_CAP,
            slew_max=slew_max, delay_uncertainty=safety.delay_uncertainty_periods * ts,
            # the pump's speed, not the plausibility reach: the oil's release is a transient
            # of a few periods, which that reach covers; here (114 um instead of 68 with
            # age_source = "receive") it let a 0.3 mm jump on the sine pass unnamed
            v_max=safety.max_speed_m_s, age_resolution=age_resolution,
            k_sigma=safety.innovation_k_sigma, design=design)
        self._steady_bound = self.bound.total
        gain = design[1]
        self.model = FeedbackModel(plant, gain, delay)
        self.ts = ts
        # Beyond one period (samples that never arrived, or were not trusted) the prediction
        # is n periods old: its covariance is propagated from the last correction, the bound
        # and the gain follow it (ModelCheck.horizon), back to the steady ones once converged.
        self._phi, self._p_steady, self._q = design[0], design[3], design[4]
        self._r = noise**2 + resolution**2 / 12.0
        self._cov: np.ndarray | None = None       # None: the steady state
        self._delay_cap = (2.0 * plant.w_max * plant.Dp / plant.SA
                           * safety.delay_uncertainty_periods * ts)
        self._last_arrival: float | None = None
        self._blind_until = -math.inf
        self.resyncs = 0           # samples after a gap taken as the new start (not evidence)
        self.test = WindowTest(safety.innovation_window, safety.innovation_hits)
        self._window = safety.innovation_window
        self.active = False
        # The largest force the hydraulics can oppose: relief pressure on the piston.
        self.force_limit = plant.P_relief * plant.SA
        # The oil's level, both chambers' pressures together, is a mode the position cannot
        # see: raised by dp with the unknown force lowered by (SA - SB)*dp, the model predicts
        # the same positions (model_check, "Force bound"). The real plant's charge circuit
        # holds its lower chamber at Pc; the model, without it, lets the level drift where the
        # valves and the cavitation floor move the real oil, and its force with it. The force
        # test takes the lesser of the model's own level's reading and the charge level's
        # (held_force).
        self._charge = plant.Pc if plant.fidelity == "realistic" else None
        self._area_excess = plant.SA - plant.SB
        # At the charge level the higher chamber alone holds the piston, up to the relief
        # pressure: a force pushing out (B high) up to SB*P_relief - SA*Pc + FL, one pushing
        # in (A high) up to SA*P_relief - SB*Pc - FL (1479 and 1731 N), as fractions of the
        # force_limit the test compares with.
        self._charge_scale = (self.force_limit / (plant.SB * plant.P_relief - plant.SA * plant.Pc
                                                  + plant.FL),
                              self.force_limit / (plant.SA * plant.P_relief - plant.SB * plant.Pc
                                                  - plant.FL))
        self._frozen, self._frozen_at = 0, math.nan
        self.peak_force = 0.0      # largest held_force seen on a frozen reading

    def start(self, y: float, t_sample: float) -> None:
        self.model.reset(y, t_sample)
        self.test.reset()
        self._cov, self._last_arrival, self._blind_until = None, t_sample, -math.inf
        self._frozen, self._frozen_at = 0, y
        self.active = True

    def stop(self) -> None:
        self.active = False

    def commit(self, t: float, u: float) -> None:
        if self.active:
            self.model.commit(t, u)

    def sample(self, y: float, t_sample: float, trusted: bool
               ) -> tuple[FaultCode, str] | None:
        """One sample taken at ``t_sample`` (``trusted``: passed the frame checks); a fault if
        the window test trips."""
        model = self.model
        t_model = model._t          # (model.t and model.estimate without the property calls)
        if not self.active or t_sample < t_model:
            return None
        pending = model._commands.pending
        if len(pending) == 1 and t_model < pending[0][0] < t_sample:
            # FeedbackModel.predict's first case (the cycle's) without the call
            # (and the transition's cache read without _Transitions.pair's call where it holds it)
            t_act, u1 = pending[0]
            h0, h1, phi = t_act - t_model, t_sample - t_act, model._phi
            m = phi._pairs.get((round(h0 * 1e6), round(h1 * 1e6)))
            x = model._zoh2(model._xs, model._commands.before, u1, model._fl,
                            m if m is not None else phi.pair(h0, h1))
        else:
            x = model.predict(t_sample)
        innovation = y - x[0]
        n = round((t_sample - t_model) / self.ts)
        # the steady state, nearly every sample: horizon(1) without the call
        if n <= 1 and self._cov is None:
            bound, gain, cov = self._steady_bound, None, None
        else:
            bound, gain, cov = self.horizon(max(1, n))
        ratio = abs(innovation) / bound
        # Samples that never arrived (a host stall, drops) leave a prediction the linear model
        # cannot carry through a fast step (its valves and cavitation are beyond the derived
        # bound): for as many periods after a gap as the gap lasted, a sample off even its
        # n-period bound re-synchronises the model (counted): it is evidence of the gap, not
        # of a lie. (A rejected sample is no gap: it arrived.)
        last_arrival = self._last_arrival
        # (round(x) >= 2 exactly where x >= 1.5: the rounding only where it counts)
        if last_arrival is not None and (t_sample - last_arrival) / self.ts >= 1.5:
            missed = round((t_sample - last_arrival) / self.ts)
            if missed >= 2:
                self._blind_until = t_sample + missed * self.ts
        self._last_arrival = t_sample
        resync = trusted and ratio > 1.0 and t_sample <= self._blind_until + 1e-9
        stat = 0.0
        if resync:
            self.resyncs += 1
        elif ratio > 1.0:
            stat = self.test.add(Evidence(t_sample, y, innovation, ratio,
                                          self.model.command_at(t_sample)))
        elif self.test.within(ratio):
            stat = self.test.statistic()
        if trusted and (ratio <= 1.0 or resync):
            if gain is None:
                # FeedbackModel.correct's steady case (t_sample is not before the model's, as
                # tested above) and its forget_before, without the two calls
                model._xs = model._correct(x, model._gain, y)
                model._t = t_sample
                commands = model._commands
                pending = commands.pending
                while pending and pending[0][0] <= t_sample:
                    commands.before = pending.popleft()[1]
            else:
                model.correct(y, t_sample, x, gain)
                self._corrected(gain, cov)
            self._frozen = self._frozen + 1 if abs(y - self._frozen_at) <= self.count * 1.001 else 0
            if not self._frozen or resync:
                self._frozen, self._frozen_at = 0, y
        if stat > 1.0:
            return self._classify()
        # Frozen for a whole window: a healthy piston turning round sits within a count for a
        # few samples, with the model's force high where the plant is off the nominal one.
        if self._frozen < self._window:
            return None
        force = self.held_force(model._xs)
        if force > self.peak_force:
            self.peak_force = force
        if force > self.force_limit:
            # No load the relief valves hold pushes this hard: the reading is held while the
            # piston moves. (While the reading moves, the model's force is no test: in a fast
            # step the valves and the cavitation floor it does not know put it past the
            # chambers' whole range; a back-driven piston is the innovation test's.)
            return FaultCode.ENCODER_STUCK, (f"reading held at {y:.6f} m for {self._frozen} "
                                             f"samples while commanded: unknown force "
                                             f"{force:.0f} N on the model, beyond the "
                                             f"{self.force_limit:.0f} N of the relief valves")
        return None

    def held_force(self, xs: tuple[float, ...]) -> float:
        """The force holding the estimate ``xs`` takes, on the scale of ``force_limit``: the
        lesser of |unknown force| at the model's own oil level and at the one the charge
        circuit holds (the lower chamber at ``Pc``), the latter scaled by what the higher
        chamber alone holds at the relief pressure (``_charge_scale``).

        The model's own level is the one a closed circuit keeps (the paper's plant, without a
        charge circuit: its pressures go below zero, and the charge level read it 2339 N at
        the sine's turning point with beta x1.5 and +1000 N); the charge level is the
        realistic plant's, where the model's drifts in a step's valve and cavitation phases:
        beta x0.5 and -1000 N (the -45 rad/s that makes up chamber B's leakage at 19 MPa) left
        the model's chambers at -27 and -8 MPa, the level 28 MPa low and the force 1991 N, a
        false OVERLOAD; at the charge level, 1260 N (the 1200 N off the nominal load, and
        friction) of the 1479 N chamber B holds. Neither level is excluded, so the lesser
        counts; zero where a level between them balances the piston by itself."""
        own = xs[5]
        if self._charge is None:
            return abs(own)
        at_charge = own - self._area_excess * (self._charge - min(xs[2], xs[3]))
        if (own > 0.0) != (at_charge > 0.0):
            return 0.0          # a level between them needs no force at all
        scale = self._charge_scale[0] if at_charge > 0.0 else self._charge_scale[1]
        return min(abs(own), abs(at_charge) * scale)

    def horizon(self, n: int) -> tuple[float, np.ndarray | None, np.ndarray | None]:
        """(innovation bound, gain, predicted covariance) of a sample ``n`` periods after the
        last correction; gain and covariance None in the steady state (one period)."""
        if n == 1 and self._cov is None:
            return self._steady_bound, None, None
        p = self._p_steady if self._cov is None else self._cov
        for _ in range(n):
            p = self._phi @ p @ self._phi.T + self._q
        var = p[0, 0] + self._r
        b = self.bound
        # A delay off by a constant shifts the flow by (u_now - u_then)*delay: it adds up
        # over the periods to at most the command's whole range.
        delay = min(n * b.delay, self._delay_cap)
        return b.k_sigma * math.sqrt(var) + delay + b.age, p[:, 0] / var, p

    def _corrected(self, gain: np.ndarray | None, cov: np.ndarray | None) -> None:
        if gain is None:
            return
        p = cov - np.outer(gain, cov[0])
        nxt = self._phi @ p @ self._phi.T + self._q
        # back to the steady state once the next prediction is as certain as the steady one
        self._cov = None if nxt[0, 0] + self._r <= 1.0001 * self.bound.innovation_std**2 else p

    def _classify(self) -> tuple[FaultCode, str]:
        out = self.test.out_of_bound()
        first, last = out[0], out[-1]
        ys = [e.y for e in out]
        detail = (f"{len(out)} samples off the model by up to "
                  f"{max(abs(e.innovation) for e in out) * 1e3:.3f} mm "
                  f"(bound {self.bound.total * 1e3:.3f} mm)")
        growth = abs(last.innovation) - abs(first.innovation)
        if (max(ys) - min(ys) <= self.count * 1.001
                and growth > self.bound.k_sigma * self.bound.innovation_std):
            return FaultCode.ENCODER_STUCK, f"reading held at {ys[-1]:.6f} m while the model " \
                                            f"moves: {detail}"
        moved = last.y - first.y
        if growth > self.bound.total and moved * last.command < 0 and abs(moved) > self.bound.total:
            return FaultCode.OVERLOAD, f"piston moving against the command " \
                                       f"({last.command:.0f} rad/s): {detail}"
        return FaultCode.ENCODER_IMPLAUSIBLE, detail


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
            self.trip(FaultCode.DRIVE_FAULT, t, f"drive reports fault {int(values['DriveFault'])}")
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
