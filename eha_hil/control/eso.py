"""Extended state observer of paper eqs. 18-24, in a form for a sampled loop.

The observed model is the control-oriented one of docs/control-design.md section 3 extended by
the lumped disturbance: ``x = [x1, x2, x3, d]``, ``dx1 = x2, dx2 = x3, dx3 = g0*u + d, dd = 0``;
only ``x1`` is measured. Both realisations are clocked by the loop (one ``update`` per period
``Ts``) and know the loop's transport delay: a command committed at step k acts from
``k*Ts + delay`` on.

``discrete`` (:class:`DiscreteESO`)
    The "current observer" ESO of Miklosovic, Radke & Gao, "Discrete implementation and
    generalization of the extended state observer", ACC 2006: predict with the exact model,
    correct with the newest measurement; all four poles of ``(I - L C) Phi(Ts)`` sit at
    ``z = exp(-wo*Ts)``, the image of the continuous design's ``s = -wo``. The estimate lives at
    the instant the last sample was *taken*: a sample ``age`` seconds old is corrected where it
    belongs, and the state handed to the controller is that estimate predicted to now along the
    known commands (a Smith predictor for the sample's age). Ages may vary from cycle to cycle
    (a drive on its own clock); the error dynamics are the designed ones while samples come one
    period apart, and a sample after a gap (samples lost, the loop's host stalled) is corrected
    with the gain of its own interval (:meth:`DiscreteESO.gap_gain`).
``continuous`` (:class:`ContinuousESO`)
    The paper's observer, eq. 21 with ``L = [4wo, 6wo^2, 4wo^3, wo^4]``, integrated exactly over
    each period with u held (and delayed) and y interpolated linearly between its last two
    samples (first-order hold). It equals the continuous design only when ``wo*Ts`` is small:
    the paper reproduction at 100 kHz. Samples must be fresh (age 0).

A missing measurement turns an update into a pure prediction.

Innovation deadband (option of the discrete form, ``deadband``)
    A quantisation-aware update: a sample only says the position lies within half a count of
    it, so an innovation inside ``+-deadband`` (half the count) is consistent with the
    prediction and corrects nothing; a larger one corrects by its excess over the band (the
    distance of the prediction to the interval the sample allows, as in set-membership
    estimation: Schweppe, "Recursive state estimation: unknown but bounded errors and system
    inputs", IEEE TAC 13(1), 1968). Why: with all four gains acting on every count, the 1 um
    quantum reached the command as about 2 rad/s RMS above 20 Hz. The stability check takes
    the linear part (innovations beyond the band, gain 1); inside it the observer predicts.
    ``deadband_slope`` (0 by default) lets a share of an innovation inside the band correct
    (and the band's edge is kept: beyond it the correction is the excess plus that share of
    the band), a continuous piecewise-linear update with a slope in [0, 1] inside the band.
    Why: with a hard band the estimate drifts unseen until it leaves the interval, and then
    jumps back by the excess: a relay, which itself put command content at 20-200 Hz (with an
    ideal encoder the hard band alone makes 0.8 of the 1.05 rad/s above 20 Hz away from the
    reversals). A small share of the innovation inside the band pulls the estimate to the
    sample's middle slowly instead (docs/control-design.md).

Two bandwidths (option of the four-state discrete form, :meth:`DiscreteESO.set_cruise_bandwidth`)
    A second gain, every pole at ``exp(-wo_cruise*Ts)``, and :meth:`DiscreteESO.use_blend` to
    correct with ``(1 - share)`` of the full gain and ``share`` of that one. The estimate is
    left as it is when the share changes: the gain changes, not the state, so there is no bump.
    The characteristic polynomial of the error dynamics is affine in the gain, so a blend's is
    the same blend of the two polynomials (not in general with every root where either has
    its: the check probes the half-way share besides both ends). The controller sets the share
    from the reference (docs/control-design.md).

Disturbance rate (option of the discrete form, ``disturbance_rate=True``)
    One state more, ``x = [x1, x2, x3, d, r]`` with ``dd = r, dr = 0``: the "generalized ESO" of
    Miklosovic & Gao (ACC 2006, the paper above, section 4) and the high-order ESO of Godbole,
    Kolhe & Talole, "Performance analysis of generalized extended state observer in tackling
    sinusoidal disturbances", IEEE TCST 21(6), 2013. Why: on the realistic plant the lumped
    disturbance of a sine is large (chamber B held by the charge circuit halves the real input
    gain, and the oil compression by the piston speed adds to it: several hundred m/s^3) and
    changes all the time; a constant-d model estimates a ramp with a lag of about ``5/wo``
    times its rate, which the loop turns into a tracking error in phase with it. With the rate
    state a ramp is estimated without lag. All five poles sit at ``z = exp(-wo*Ts)``.
    At rest the rate state is a second integral action against stiction: the oscillation in
    the stick band grows from about 12 to 44-64 um peak to peak. ``use_rate(False)`` (the controller
    calls it while the reference stands still) zeroes the rate and corrects with the gain of
    the four-state observer, with the same poles: at rest the observer is the plain one.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm

from .commands import CommandSchedule
from .discretise import integrator_chain, zoh_delayed

OBSERVER_FORMS = ("discrete", "continuous")
# A gap between samples of at least this many observer time constants (wo*h) is long: what the
# estimate knew at the last sample has decayed to exp(-4) = 2 % in the designed error dynamics,
# and the correction is the long gap's (DiscreteESO.gap_gain).
LONG_GAP_WO_TS = 4.0
C_OUT = np.array([[1.0, 0.0, 0.0, 0.0]])


def paper_gains(wo: float) -> np.ndarray:
    """Continuous ESO gains placing all four poles at -wo (Table 1: wo = 400*pi)."""
    return np.array([4.0 * wo, 6.0 * wo**2, 4.0 * wo**3, wo**4])


def current_observer_gain(phi: np.ndarray, pole: float) -> np.ndarray:
    """Gain L of the current observer with every pole of (I - L C) Phi at ``pole``.

    Ackermann's formula for the pair (Phi, C Phi), worked in states scaled by powers of the
    sample time so that the observability matrix is well conditioned.
    """
    n = phi.shape[0]
    ts = phi[0, 1]
    scale = np.diag([ts**i for i in range(n)])
    inv_scale = np.diag([ts**-i for i in range(n)])
    phi_s = scale @ phi @ inv_scale
    c1 = phi_s[:1, :]     # C Phi, C measuring the first state
    obs = np.vstack([c1 @ np.linalg.matrix_power(phi_s, i) for i in range(n)])
    coeffs = np.poly([pole] * n)
    char_phi = sum(c * np.linalg.matrix_power(phi_s, n - i) for i, c in enumerate(coeffs))
    e_last = np.zeros(n)
    e_last[-1] = 1.0
    gain_s = char_phi @ np.linalg.solve(obs, e_last)
    return inv_scale @ gain_s


def first_order_hold(a: np.ndarray, gain: np.ndarray, ts: float) -> tuple[np.ndarray, np.ndarray]:
    """(H0, H1) of ``x' = A x + gain*y`` with y linear from y[k-1] to y[k] over the sample.

    From one exponential of the system augmented by y and its (constant) slope.
    """
    n = a.shape[0]
    m = np.zeros((n + 2, n + 2))
    m[:n, :n] = a
    m[:n, n] = gain
    m[n, n + 1] = 1.0
    e = expm(m * ts)
    by_level, by_slope = e[:n, n], e[:n, n + 1] / ts
    return by_level - by_slope, by_slope


def chain_step(x1: float, x2: float, x3: float, d: float, u: float, g0: float, h: float
               ) -> tuple[float, float, float, float]:
    """Exact solution of the chain over ``h`` with ``u`` held: dx3 = g0*u + d, d constant."""
    j = g0 * u + d
    hh = h * h
    return (x1 + h * x2 + 0.5 * hh * x3 + hh * h / 6.0 * j,
            x2 + h * x3 + 0.5 * hh * j,
            x3 + h * j,
            d)


def integrate_chain(commands, x: tuple, g0: float, t0: float, t1: float
                    ) -> tuple[float, float, float, float]:
    """``commands.integrate(chain_step, x, g0, t0, t1)`` with :func:`chain_step` written out
    (the four-state observer's prediction, twice a period: a call fewer per piece); the tests
    check it against that."""
    x1, x2, x3, d = x
    u, t = commands.before, t0
    for t_act, u_next in commands.pending:
        if t_act <= t:
            u = u_next
            continue
        if t_act >= t1:
            break
        h = t_act - t
        j = g0 * u + d
        hh = h * h
        x1, x2, x3 = (x1 + h * x2 + 0.5 * hh * x3 + hh * h / 6.0 * j,
                      x2 + h * x3 + 0.5 * hh * j,
                      x3 + h * j)
        t, u = t_act, u_next
    if t1 > t:
        h = t1 - t
        j = g0 * u + d
        hh = h * h
        x1, x2, x3 = (x1 + h * x2 + 0.5 * hh * x3 + hh * h / 6.0 * j,
                      x2 + h * x3 + 0.5 * hh * j,
                      x3 + h * j)
    return x1, x2, x3, d


def chain_step_rate(x1: float, x2: float, x3: float, d: float, r: float, u: float, g0: float,
                    h: float) -> tuple[float, float, float, float, float]:
    """As :func:`chain_step` with the disturbance ramping at ``r``: dd = r, r constant."""
    j = g0 * u + d
    hh = h * h
    hhh = hh * h
    return (x1 + h * x2 + 0.5 * hh * x3 + hhh / 6.0 * j + hhh * h / 24.0 * r,
            x2 + h * x3 + 0.5 * hh * j + hhh / 6.0 * r,
            x3 + h * j + 0.5 * hh * r,
            d + h * r,
            r)


class DiscreteESO:
    """Current-observer ESO on the instants the samples were taken (see the module docstring)."""

    form = "discrete"
    # Commands kept for the linearised check: enough to span a sample age plus delay of up to
    # two periods.
    PROBE_COMMANDS = 3

    def __init__(self, g0: float, wo: float, ts: float, delay: float = 0.0,
                 disturbance_rate: bool = False, deadband: float = 0.0):
        _check_bandwidth(wo)
        self.g0, self.wo, self.ts, self.delay = g0, wo, ts, delay
        self.deadband = deadband
        self.deadband_slope = 0.0   # share of an innovation inside the band that corrects
        self.n = 5 if disturbance_rate else 4
        a, b = integrator_chain(self.n, 2)
        self.phi, gammas = zoh_delayed(a, b * g0, ts, delay)
        self.gamma = np.hstack(gammas)
        self.gain = current_observer_gain(self.phi, math.exp(-wo * ts))
        self._l = tuple(float(v) for v in self.gain)
        c_out = np.eye(1, self.n)[0]
        self.f = (np.eye(self.n) - np.outer(self.gain, c_out)) @ self.phi
        self._step = chain_step_rate if disturbance_rate else chain_step
        self._l_moving = self._l
        if disturbance_rate:   # the four-state gain, for use_rate(False)
            phi4, _ = zoh_delayed(*integrator_chain(4, 2), ts, 0.0)
            self._l_rest = tuple(float(v) for v in current_observer_gain(
                phi4, math.exp(-wo * ts))) + (0.0,)
        self.rate_active = disturbance_rate
        self._l_cruise: tuple[float, ...] | None = None
        self.blend = 0.0
        self.innovation_full = math.inf
        # Samples further apart than this are a gap (lost samples, a stall of the loop's host):
        # corrected with the gain of their own interval (gap_gain). Not 1.5: a sample taken
        # after a late deadline and brought back to it is followed by one 1.5 periods later.
        self._gap_after = 1.75 * ts
        self._gap_gains: dict[tuple[int, bool], tuple[float, ...]] = {}
        self.reset(0.0)

    def set_cruise_bandwidth(self, wo_cruise: float, innovation_full: float = math.inf) -> None:
        """The gain with every pole at ``exp(-wo_cruise*Ts)``, for :meth:`use_blend`; a sample
        ``innovation_full`` or more off the prediction is corrected with the full gain (and the
        blend is back at 0: a frozen or jumping reading, a blocked piston)."""
        if self.n != 4:
            raise ValueError("a cruise bandwidth is an option of the four-state observer")
        _check_bandwidth(wo_cruise)
        self.innovation_full = innovation_full
        self._l_full = self._l
        self._l_cruise = tuple(float(v) for v in current_observer_gain(
            self.phi, math.exp(-wo_cruise * self.ts)))

    def use_blend(self, share: float) -> None:
        """Correct with ``(1 - share)`` of the full bandwidth's gain and ``share`` of the
        cruise one's. Only the gain changes: the estimate carries on as it is (no bump)."""
        if share == self.blend or self._l_cruise is None:
            return
        self.blend = share
        self._l = tuple(f + share * (c - f) for f, c in zip(self._l_full, self._l_cruise))

    def gap_gain(self, periods: int) -> tuple[float, ...]:
        """The correction gain for a sample ``periods`` periods after the last one used.

        Up to ``LONG_GAP_WO_TS / (wo*Ts)`` periods (lost samples): the current-observer gain of
        that interval, every pole of its error dynamics at ``exp(-wo*periods*Ts)``, the design
        rule's image of ``s = -wo`` over the interval (one period: the gain itself). Beyond
        (a stall of the loop's host): the Kalman gain of a position sample after a gap ``h``
        whose prediction error is the drift of the lumped disturbance, ``d`` a Wiener process,
        with the estimate's own error at the last sample negligible beside it:
        ``[1, 7/(2h), 42/(5h^2), 21/(2h^3)]`` (the covariances of the integrated Wiener
        process, ``h^(i+j+1)/((i+j+1) i! j!)``, over the position's). Why: over a long gap a
        held command is not what the chain predicts (the plant's hydraulic stiffness turns it
        into a speed, not a jerk), and the one-period gain read the whole mismatch as if it had
        built up within one period: after 21 ms the disturbance estimate jumped by 700 m/s^3
        and the command chattered by +-100 rad/s (docs/performance.md)."""
        key = (periods, self.rate_active)
        gain = self._gap_gains.get(key)
        if gain is None:
            n = self.n if self.rate_active else 4
            h = periods * self.ts
            if self.wo * h >= LONG_GAP_WO_TS:
                core = (1.0, 3.5 / h, 8.4 / h**2, 10.5 / h**3) + (0.0,) * (n - 4)
            else:
                phi, _ = zoh_delayed(*integrator_chain(n, 2), h, 0.0)
                core = tuple(float(v) for v in current_observer_gain(phi, math.exp(-self.wo * h)))
            gain = self._gap_gains[key] = core + (0.0,) * (self.n - n)
        return gain

    def use_rate(self, active: bool) -> None:
        """Estimate the disturbance rate (True) or hold it at zero (False); see the module doc."""
        if self.n == 4 or active == self.rate_active:
            return
        self.rate_active = active
        self._l = self._l_moving if active else self._l_rest

    def reset(self, y: float, u: float = 0.0) -> None:
        """Start at rest at the measured position, as if ``u`` had always been applied."""
        # estimate at the last sample instant
        self._xs = (float(y), 0.0, 0.0, float(-self.g0 * u)) + (0.0,) * (self.n - 4)
        self._t_sample = 0.0
        self._now = 0.0
        self._commands = CommandSchedule(u)
        self._regular_pattern = False
        self.xhat = self._xs

    def update(self, y: float | None, age: float = 0.0) -> tuple[float, float, float, float]:
        """One period: correct with ``y`` taken ``age`` seconds ago (None: no sample), and
        return the estimate predicted to now."""
        if self._regular_pattern:
            self._rebuild_pattern(age)
        if self.n == 5 and not self.rate_active:
            self._xs = (*self._xs[:4], 0.0)
        t_sample = self._now - age
        # (_propagate as CommandSchedule.integrate, forget_before written out: fewer calls)
        g0, step, commands = self.g0, self._step, self._commands
        if y is not None and t_sample >= self._t_sample - 1e-12:
            x = (integrate_chain(commands, self._xs, g0, self._t_sample, t_sample)
                 if step is chain_step else
                 commands.integrate(step, self._xs, g0, self._t_sample, t_sample))
            innovation = y - x[0]
            if self.blend and abs(innovation) >= self.innovation_full:
                self.use_blend(0.0)
            if self.deadband:
                db = self.deadband
                edge = db * (1.0 - self.deadband_slope)
                innovation = innovation - edge if innovation > db else (
                    innovation + edge if innovation < -db else self.deadband_slope * innovation)
            gain = self._l if t_sample - self._t_sample < self._gap_after else self.gap_gain(
                round((t_sample - self._t_sample) / self.ts))
            if self.n == 4:     # written out: the generator cost as much as the arithmetic
                l1, l2, l3, l4 = gain
                self._xs = (x[0] + l1 * innovation, x[1] + l2 * innovation,
                            x[2] + l3 * innovation, x[3] + l4 * innovation)
            else:
                self._xs = tuple(xi + li * innovation for xi, li in zip(x, gain))
            self._t_sample = t_sample
            pending = commands.pending
            while pending and pending[0][0] <= t_sample:
                commands.before = pending.popleft()[1]
        x = self.xhat = (integrate_chain(commands, self._xs, g0, self._t_sample, self._now)
                         if step is chain_step else
                         commands.integrate(step, self._xs, g0, self._t_sample, self._now))
        return x

    def commit(self, u: float, late: float = 0.0) -> None:
        """Record the command sent this period (after the limits: no windup), ``late`` seconds
        after the deadline (a late wake-up: it acts that much later too); next period."""
        self._commands.pending.append((self._now + self.delay + late, u))   # (.add, no call)
        self._now += self.ts

    def skip(self, periods: int) -> None:
        """The loop missed ``periods`` deadlines: no command was sent, the last one held."""
        self._now += periods * self.ts

    @property
    def last_command(self) -> float:
        return self._commands.last

    def _propagate(self, x: tuple, t0: float, t1: float) -> tuple:
        """The chain from ``t0`` to ``t1`` under the commands in force on the way."""
        return self._commands.integrate(self._step, x, self.g0, t0, t1)

    def error_poles(self) -> np.ndarray:
        """Eigenvalues of the estimation-error dynamics ``(I - L C) Phi(Ts)`` (z-plane)."""
        return np.linalg.eigvals(self.f)

    # -- state as a vector, for the linearised stability check ---------------------------------
    # Layout: the estimate at the last sample, then the last PROBE_COMMANDS commands, newest
    # first. Times follow the regular pattern of a loop whose samples all have the same age:
    # last sample one period before this step's sample, commands at (now - j*Ts + delay).
    def state_vector(self) -> np.ndarray:
        commands = [u for _, u in reversed(self._commands.pending)][: self.PROBE_COMMANDS]
        commands += [self._commands.before] * (self.PROBE_COMMANDS - len(commands))
        return np.array([*self._xs, *commands])

    def load_state_vector(self, v: np.ndarray) -> None:
        self._xs = tuple(float(x) for x in v[:self.n])
        self._probe_commands = [float(u) for u in v[self.n:]]
        self._regular_pattern = True

    def _rebuild_pattern(self, age: float) -> None:
        self._regular_pattern = False
        self._now = 0.0
        self._t_sample = -self.ts - age
        n = len(self._probe_commands)
        self._commands = CommandSchedule(
            self._probe_commands[-1],
            ((-(j + 1) * self.ts + self.delay, self._probe_commands[j])
             for j in reversed(range(n))))


class ContinuousESO:
    """The paper's continuous ESO integrated exactly over each period (see the module docstring).

    ``xhat[k] = F xhat[k-1] + G u_hist + H0 y[k-1] + H1 y[k]``.
    """

    form = "continuous"
    deadband = 0.0      # no innovation deadband (an option of the discrete form)
    deadband_slope = 0.0
    innovation_full = math.inf   # nor a cruise bandwidth

    def __init__(self, g0: float, wo: float, ts: float, delay: float = 0.0):
        _check_bandwidth(wo)
        self.g0, self.wo, self.ts, self.delay = g0, wo, ts, delay
        a, b = integrator_chain(4, 2)
        b = b * g0
        self.phi, gammas = zoh_delayed(a, b, ts, delay)
        self.gamma = np.hstack(gammas)
        self.gain = paper_gains(wo)
        a_cl = a - np.outer(self.gain, C_OUT[0])
        self.f, g_list = zoh_delayed(a_cl, b, ts, delay)
        self.g = np.hstack(g_list + [np.zeros((4, 1))] * (len(gammas) - len(g_list)))
        self.h0, self.h1 = first_order_hold(a_cl, self.gain, ts)
        # The same matrices written out as plain-float products: at the paper's 100 kHz this
        # update runs a million times a simulated second, and numpy's per-call cost on 4x4
        # products is most of it. The numpy matrices stay the definition (update_reference).
        self._open = _products(np.hstack([self.phi, self.gamma]), "open loop")
        self._closed = _products(np.hstack([self.f, self.g, self.h0[:, None], self.h1[:, None]]),
                                 "corrected")
        self.reset(0.0)

    def reset(self, y: float, u: float = 0.0) -> None:
        self.xhat = (float(y), 0.0, 0.0, float(-self.g0 * u))
        self.u_hist = [float(u)] * self.gamma.shape[1]
        self.y_prev = y

    def update(self, y: float | None, age: float = 0.0) -> tuple[float, float, float, float]:
        if age != 0.0:
            raise ValueError("the continuous observer takes fresh samples only (age 0); "
                             "use the discrete observer for a loop with sample ages")
        if y is None:
            self.xhat = self._open(*self.xhat, *self.u_hist)
            self.y_prev = self.xhat[0]
        else:
            self.xhat = self._closed(*self.xhat, *self.u_hist, self.y_prev, y)
            self.y_prev = y
        return self.xhat

    def update_reference(self, y: float | None) -> np.ndarray:
        """:meth:`update` in numpy, from the matrices themselves (what the tests compare with)."""
        x, u = np.array(self.xhat), np.array(self.u_hist)
        if y is None:
            out = self.phi @ x + self.gamma @ u
            self.y_prev = float(out[0])
        else:
            out = self.f @ x + self.g @ u + self.h0 * self.y_prev + self.h1 * y
            self.y_prev = y
        self.xhat = tuple(map(float, out))
        return out

    def commit(self, u: float, late: float = 0.0) -> None:
        # fresh samples at a fixed rate (the paper's 100 kHz): no late wake-ups to model
        self.u_hist.pop()
        self.u_hist.insert(0, float(u))

    def skip(self, periods: int) -> None:
        raise ValueError("the continuous observer runs at a fixed rate and cannot skip periods")

    @property
    def last_command(self) -> float:
        return float(self.u_hist[0])

    def error_poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.f)

    def state_vector(self) -> np.ndarray:
        return np.concatenate([self.xhat, self.u_hist, [self.y_prev]])

    def load_state_vector(self, v: np.ndarray) -> None:
        self.xhat = tuple(float(x) for x in v[:4])
        self.u_hist = [float(x) for x in v[4:-1]]
        self.y_prev = float(v[-1])


def _products(m: np.ndarray, what: str):
    """``v -> m @ v`` for a fixed matrix, generated as plain-float arithmetic (the constants
    written with ``repr``, which round-trips a float exactly)."""
    args = [f"v{j}" for j in range(m.shape[1])]
    rows = [" + ".join(f"{float(c)!r} * {a}" for c, a in zip(row, args)) for row in m]
    src = f"def products({', '.join(args)}):\n    return ({', '.join(rows)},)\n"
    ns: dict = {}
    exec(compile(src, f"<continuous ESO, {what}>", "exec"), ns)   # noqa: S102 (our text)
    return ns["products"]


def make_observer(g0: float, wo: float, ts: float, delay: float = 0.0,
                  form: str = "discrete", disturbance_rate: bool = False,
                  deadband: float = 0.0) -> DiscreteESO | ContinuousESO:
    if form == "discrete":
        return DiscreteESO(g0, wo, ts, delay, disturbance_rate, deadband)
    if disturbance_rate or deadband:
        raise ValueError("the disturbance-rate state and the innovation deadband are options "
                         "of the discrete observer")
    if form == "continuous":
        return ContinuousESO(g0, wo, ts, delay)
    raise ValueError(f"observer form must be one of {OBSERVER_FORMS}, got {form!r}")


def _check_bandwidth(wo: float) -> None:
    if not (wo > 0 and math.isfinite(wo)):
        raise ValueError(f"observer bandwidth wo must be > 0, got {wo}")
