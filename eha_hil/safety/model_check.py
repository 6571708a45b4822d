"""The model check: the supervisor's own model of the plant (:mod:`eha_hil.safety.feedback_model`)
run against every sample, its innovation tested, and a trip classified by what the readings
did: held (``ENCODER_STUCK``), against the command (``OVERLOAD``) or implausible
(``ENCODER_IMPLAUSIBLE``)."""


from __future__ import annotations

import math

import numpy as np

from eha_hil.control.gains import DAMPING_D_AT_CAP
from eha_hil.model import PlantConfig

# A rejection of a consumed message counts towards the fault of its class. An implausible
from eha_hil.safety.config import SafetyConfig
from eha_hil.safety.feedback_model import (
    Evidence,
    FeedbackModel,
    InnovationBound,
    WindowTest,
    innovation_bound,
    kalman_design,
)
from eha_hil.safety.states import FaultCode


class ModelCheck:
    """The innovation test of :mod:`eha_hil.safety.feedback_model` and the classification of its
    trips."""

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
