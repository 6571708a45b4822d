"""The supervisor's own model of the plant, and the bound on its innovation.

Frame checks (E2E, sequence, freshness) cannot see an encoder that sends well-formed frames of a
wrong position. This model can: an observer of the nominal plant, independent of the controller
(so it guards the PID as well as the ESO), driven by the commands actually sent, predicts where
the piston was at the instant each sample was taken. The *innovation* ``i = y - xp_pred`` of a
healthy encoder is bounded by numbers the design already fixes; a stuck, jumping or back-driven
reading leaves that bound and stays out.

Model: eq. 1 linearised, not the g0 chain
------------------------------------------
The chain ``x3' = g0*u + d`` the controller's ESO uses has no hydraulic steady state: at a
steady speed its lumped ``d`` is ``-g0*u`` (7400 m/s^3 at the 300 rad/s limit), so a bound on its
innovation or on its ``d`` would have to admit anything the commands can do. Eq. 1 linearised at
mid-stroke (:func:`eha_hil.model.linearise`) carries the pump flow into the chambers and the
oil's stiffness, plus the drive's speed loop (``tau_w``) and the nominal load ``FL``; what is
left unknown is a force ``F`` (friction, load change), the sixth state, modelled as a random walk.
States ``[xp, xv, PA, PB, wm, F]``; a command sent at deadline ``t`` acts from
``t + transport_delay``; between events the model is solved exactly (zero-order hold, matrix
exponential cached by interval). The estimate lives at the instant of the last trusted sample.

Gain and innovation bound
-------------------------
The gain is the steady-state Kalman gain (current form) of that model, and the innovation's
standard deviation ``s = sqrt(C P C' + R)`` comes with it. Both follow from the design's numbers:

- process: the gain design rides a lumped disturbance of ``D = DAMPING_D_AT_CAP`` (1000 m/s^3) in
  jerk, a force changing at ``m*D`` (80 kN/s): ``F`` changes by ``m*D*Ts`` per period (std);
- measurement: encoder noise ``sigma_n`` (the 2 um the gains are designed for) and quantisation
  ``q`` (uniform): ``R = sigma_n^2 + q^2/12``.

Two deterministic terms are added to ``k_sigma * s``:

- transport delay: the model places each command ``delay`` after its deadline; an error of up to
  ``delay_uncertainty`` shifts a command change of at most ``slew_max*Ts`` by as much, a position
  error of at most ``(Dp/SA) * slew_max*Ts * delay_uncertainty`` over the period;
- sample age: the instant a sample was taken is known to ``age_resolution`` (the 1 us stamp of
  ``EHA_ENCODER``; with ``age_source = "receive"``, one frame's wire time):
  ``v_max*age_resolution``.

Decision
--------
One outlier must not trip, a trend must. The statistic is the ``hits``-th largest of
``|i|/bound`` over the last ``window`` samples; it exceeds 1 only when ``hits`` samples of the
window were out. With Gaussian innovations at ``k_sigma = 5`` one sample is out with probability
p = 5.7e-7; three of eight, C(8,3) p^3 = 1e-17 per sample. A persistent fault keeps every sample
out: it trips on the ``hits``-th sample. A sample out of the bound is not trusted (the model
coasts on the commands), so a fault is never absorbed into the estimate.

Force bound
-----------
The innovation alone cannot see a reading that freezes while the piston moves slowly: within
the design's disturbance a real piston could be stopping, and the filter follows (the
prediction over the few milliseconds the test needs stays inside the bound). What it cannot
follow within physics is the force that holding the reading takes: with the pump still
turning, the model explains a frozen position by an unknown force ``F`` that grows with the
commanded flow. No load the relief valves hold exceeds ``P_relief*SA`` (1986 N) on the piston;
beyond it, with the reading within one count for ``window`` samples, the reading is stuck. (While
the reading moves the force is no test: in fast steps the valves and the cavitation floor the
linear model does not know put it past the chambers' whole range.)

The force is read at two oil levels, the model's own and the charge level. Both chambers'
pressures raised together by ``dp``, with ``F`` lowered by ``(SA - SB)*dp``, is a mode of the model
at ``z = 1`` that no position shows (the one the Riccati recursion above leaves alone): the model
cannot know its level, and where the valves and the cavitation floor move the real oil (a fast
step), its level drifts and ``F`` with it, 25 N per MPa. The real plant's lower chamber is
joined to the charge accumulator and sits at ``Pc``; a plant without a charge circuit (the
paper's) keeps its level as the model does. The test takes the lesser of the two readings,
the charge level's against what its higher chamber holds at the relief pressure
(:meth:`eha_hil.safety.model_check.ModelCheck.held_force`). With beta x0.5 and a
-1000 N load the model's chambers were left 28 MPa low after a step (-26.9 and -7.8 MPa against
the plant's 1.0 and 19.3), its force at 1962 N where 1261 N is the load off the nominal one and
friction; the raw force passed 1986 N holding the reading at rest, a false ``OVERLOAD``.

Gaps
----
A sample ``n`` periods after the last correction (samples lost or not trusted, a host stall) is
held against the ``n``-period bound: the covariance propagated ``n`` periods from the last
correction with the same process noise, ``P_n = Phi P_{n-1} Phi' + Q``, its ``k_sigma`` standard
deviations, plus the delay term ``n`` times (a delay off by a constant shifts the flow by
``(u_now - u_then)*delay``: at most the command's whole range ``2*w_max``) and the age term.
The correction uses that covariance's gain, and the covariance is carried on until the next
prediction is as certain as the steady one (4 to 23 samples). Through a long gap in a fast step
the linear model loses the plant by more than that (the valves and the cavitation it does not
know: 1.1 mm off after 16 periods, and the samples after it, the velocity still 0.1 m/s off,
leave even the widened bound): for as many periods after a gap as it lasted, a sample off even
its ``n``-period bound re-synchronises the model (``ModelCheck.resyncs``), evidence of the gap,
not of a lie. A rejected sample is no gap: it arrived. No threshold of its own: the bound is
the one above, carried ``n`` periods.

Stuck readings
--------------
On the sine at 4 s the piston passes mid-stroke at 23.5 mm/s; the reading freezes, the
controller slews 200 rad/s onto it within 2 ms and holds 100-155 rad/s. The force test latches
at 18 ms with the piston at 122 mm/s (1.1 mm travelled); after the latch (Enable off, zero
speed, the motor down within ``tau_w``) it runs 2.4 mm on: with the pump stopped chamber A falls
to the charge pressure and is refilled through its check valve, so only chamber B's oil
(``beta*SB^2/VB`` = 0.63 MN/m, 88 rad/s on the 80 kg) brakes it. A trip forced at 2, 4, 6, 8, 10,
12 ms leaves 0.37, 1.00, 1.18, 1.47, 1.86, 2.22 mm: 2 mm needs the fault named within 10 ms.
These numbers cannot name it that soon. Whether a velocity and an acceleration error within
``k_sigma`` of the filter's (9.7 mm/s, 8.1 m/s^2 at 1 kHz), a disturbance within ``D`` and a
friction change within ``2*(a0 + a1)`` can keep the piston within one count and ``k_sigma``
noise under the commands sent is a two-variable linear programme: it stays feasible, at 0.94 to
0.98 of its bound, over the first 10 ms. Holding this piston takes a force growing by about
80 N/ms, just the ``m*D`` the filter is designed to follow. A force-change test without the
acceleration's uncertainty named it in 6 ms (1.2 mm) and tripped on healthy 2 kHz step starts
(a piston accelerated from rest stays within a count for 2-4 ms while its force builds); it was
not kept. An independent witness decides it: :mod:`eha_hil.safety.pressure_witness` holds the frozen
reading against the drive's chamber pressures (``EHA_DRIVE_STATUS`` every 1 ms) and the pump's
flow, and names this one 8 ms after the freeze (0.5 mm of true travel to the motor's standstill).
The force test here stays as the model's own last word: on a piston that is really held (a
jam) the supervisor names it ``OVERLOAD`` when the pressures show the piston held.

Measured (``tests/test_safety.py``, ``tools/dev/supervisor_margin.py``): a 2 mm or 0.3 mm jump is
caught on its third sample (2 ms), a 5000 N load in 4 ms, a stuck reading during a step's
motion in 2-3 ms; the model alone takes 19 ms on the sine at 4 s (the witness 8 ms).
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np
from scipy.linalg import expm

from eha_hil.control.commands import CommandSchedule
from eha_hil.model import PlantConfig, linearise

# Scaling of the states for the Riccati equation: m, m/s, MPa, MPa, 100 rad/s, kN.
STATE_SCALE = np.array([1.0, 1.0, 1e-6, 1e-6, 1e-2, 1e-3])
RICCATI_STEPS = 20000     # periods; the slowest observable mode (-2.7/s) settles in 5000 at 1 kHz


def plant_matrices(c: PlantConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous ``(A, B, b_load)`` of the supervisor's model: eq. 1 linearised at mid-stroke,
    the speed loop and the unknown force; inputs the command and the constant nominal load."""
    a4, b4, _ = linearise(c, 0.0)
    a = np.zeros((6, 6))
    a[:4, :4] = a4
    a[1, 5] = 1.0 / c.m                 # the unknown force acts on the piston
    b = np.zeros(6)
    b_load = np.zeros(6)
    b_load[1] = -1.0 / c.m
    if c.tau_w > 0.0:
        a[2:4, 4] = b4[2:4, 0]          # the pump turns at wm
        a[4, 4] = -1.0 / c.tau_w
        b[4] = 1.0 / c.tau_w
    else:
        b[2:4] = b4[2:4, 0]
    return a, b, b_load


class InnovationBound(NamedTuple):
    """The bound on |innovation| [m] and its terms (see the module docstring)."""

    innovation_std: float      # s = sqrt(C P C' + R) [m]
    k_sigma: float
    delay: float               # transport-delay term [m]
    age: float                 # sample-age term [m]

    @property
    def total(self) -> float:
        return self.k_sigma * self.innovation_std + self.delay + self.age


def kalman_design(plant: PlantConfig, ts: float, *, noise: float, resolution: float,
                  d_bound: float) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray]:
    """(Phi, gain, innovation std, corrected covariance, process noise) of the steady-state
    Kalman filter, in SI units."""
    a, _, _ = plant_matrices(plant)
    phi = expm(a * ts)
    s = np.diag(STATE_SCALE)
    s_inv = np.diag(1.0 / STATE_SCALE)
    phi_s = s @ phi @ s_inv
    c = np.zeros((1, 6))
    c[0, 0] = 1.0
    q = np.zeros((6, 6))
    force_step = plant.m * d_bound * ts
    q[5, 5] = (force_step * STATE_SCALE[5]) ** 2
    r = np.array([[noise**2 + resolution**2 / 12.0]])
    # The Riccati recursion run to its steady state (not solve_discrete_are): the closed oil
    # circuit and the unknown force share a mode at z = 1 that the position cannot tell apart;
    # no noise drives it, so its covariance just stays, and the rest converges.
    p_pred = np.diag([r[0, 0], 1e-6, 1e-4, 1e-4, 1e-2, 1e-2])
    k_prev = np.zeros((6, 1))
    for i in range(RICCATI_STEPS):
        k = p_pred @ c.T / float((c @ p_pred @ c.T + r)[0, 0])
        p_pred = phi_s @ (p_pred - k @ c @ p_pred) @ phi_s.T + q
        if i % 100 == 0:
            if np.max(np.abs(k - k_prev)) <= 1e-12 * np.max(np.abs(k)):
                break
            k_prev = k
    innov_var = float((c @ p_pred @ c.T + r)[0, 0])
    gain_s = (p_pred @ c.T / innov_var)[:, 0]
    p_corr = (np.eye(6) - np.outer(gain_s, c[0])) @ p_pred
    gain = s_inv @ gain_s
    # back to SI: P = S^-1 P_s S^-1
    return phi, gain, math.sqrt(innov_var), s_inv @ p_corr @ s_inv, s_inv @ q @ s_inv


def innovation_bound(plant: PlantConfig, ts: float, *, noise: float, resolution: float,
                     d_bound: float, slew_max: float, delay_uncertainty: float, v_max: float,
                     age_resolution: float, k_sigma: float,
                     design: tuple | None = None) -> InnovationBound:
    """The derivation of the module docstring, term by term (``design``: the
    :func:`kalman_design` of the same numbers, if already made)."""
    _, _, std, _, _ = design or kalman_design(plant, ts, noise=noise, resolution=resolution,
                                              d_bound=d_bound)
    step = slew_max * ts if math.isfinite(slew_max) else plant.w_max
    delay = plant.Dp / plant.SA * step * delay_uncertainty
    return InnovationBound(std, k_sigma, delay, v_max * age_resolution)


class Evidence(NamedTuple):
    t: float            # instant the sample was taken
    y: float            # reading
    innovation: float   # y - predicted position [m]
    ratio: float        # |innovation| / bound
    command: float      # command in force at that instant [rad/s]


def _kernels(n: int):
    """The model's two steps for ``n`` states written out in plain Python: on a 6-state model
    a third of the numpy they replace (each numpy call on so small an array costs more in
    dispatch than in arithmetic); the tests check them against it.

    - ``zoh(x, u, load, m)``: ``Phi x + Gamma [u, load]``, the transition ``m`` flattened as
      :meth:`_Transitions.flat` gives it, summed in the order of the numpy expression
      (:meth:`FeedbackModel.advance_reference`);
    - ``zoh2(x, u0, u1, load, m)``: two spans, ``u0`` then ``u1``, in one map ``m``
      (:meth:`_Transitions.pair`): a sample period crosses one command change;
    - ``correct(x, gain, y)``: ``x + gain*(y - x[0])``.
    """
    a = [f"a{i}{j}" for i in range(n) for j in range(n)]
    g = [f"g{i}{j}" for i in range(n) for j in range(2)]
    x = ", ".join(f"x{j}" for j in range(n))
    k = ", ".join(f"k{j}" for j in range(n))
    rows = [" + ".join(f"a{i}{j} * x{j}" for j in range(n)) + f" + g{i}0 * u + g{i}1 * load"
            for i in range(n)]
    c = [f"c{i}{j}" for i in range(n) for j in range(3)]
    rows2 = [" + ".join(f"a{i}{j} * x{j}" for j in range(n))
             + f" + c{i}0 * u0 + c{i}1 * u1 + c{i}2 * load" for i in range(n)]
    src = (f"def zoh(x, u, load, m):\n    {', '.join(a + g)} = m\n    {x}, = x\n"
           f"    return ({', '.join(f'({r})' for r in rows)},)\n\n"
           f"def zoh2(x, u0, u1, load, m):\n    {', '.join(a + c)} = m\n    {x}, = x\n"
           f"    return ({', '.join(f'({r})' for r in rows2)},)\n\n"
           f"def correct(x, gain, y):\n    {x}, = x\n    {k}, = gain\n    i = y - x0\n"
           f"    return ({', '.join(f'x{j} + k{j} * i' for j in range(n))},)\n")
    ns: dict = {}
    exec(compile(src, f"<model kernels, {n} states>", "exec"), ns)   # noqa: S102 (our text)
    return ns["zoh"], ns["zoh2"], ns["correct"]


class _Transitions:
    """Exact zero-order-hold transitions of the model over whole microseconds (the resolution
    of the sample ages), made once per length and kept: a length is split into whole
    ``COARSE_US`` blocks and a remainder, so at most ``MAX_BLOCKS + COARSE_US`` of them ever
    exist and a real-time cycle, whose intervals vary from cycle to cycle, finds them made
    (an exponential per cycle would cost more than the rest of the model check).

    :meth:`pieces` gives them as numpy arrays (the reference); :meth:`flat` the same numbers as
    plain tuples for the kernel the model runs on (:func:`_kernels`)."""

    COARSE_US = 100
    MAX_BLOCKS = 1000          # 0.1 s at most in one transition; longer ones are chained
    MAX_LENGTHS = 4096         # lengths whose flat pieces are kept (a real-time run's few)

    def __init__(self, a: np.ndarray, b: np.ndarray, b_load: float):
        self._a, self._b = a, np.column_stack([b, b_load])
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._flat: dict[int, tuple[tuple[float, ...], ...]] = {}
        self._pairs: dict[tuple[int, int], tuple[float, ...]] = {}
        self.zoh, self.zoh2, self.correct = _kernels(a.shape[0])

    def pieces(self, h: float) -> list[tuple[np.ndarray, np.ndarray]]:
        """The transitions that make up ``h`` seconds, in order (rounded to 1 us)."""
        blocks, rest = divmod(round(h * 1e6), self.COARSE_US)
        out = []
        while blocks > 0:
            n = min(blocks, self.MAX_BLOCKS)
            out.append(self._exact(n * self.COARSE_US))
            blocks -= n
        if rest:
            out.append(self._exact(rest))
        return out

    def flat(self, h: float) -> tuple[tuple[float, ...], ...]:
        """:meth:`pieces` of ``h``, each as one tuple: Phi row by row, then Gamma row by row."""
        us = round(h * 1e6)
        got = self._flat.get(us)
        if got is None:
            got = tuple(tuple(phi.ravel().tolist()) + tuple(gam.ravel().tolist())
                        for phi, gam in self.pieces(h))
            if len(self._flat) < self.MAX_LENGTHS:
                self._flat[us] = got
        return got

    def pair(self, h0: float, h1: float) -> tuple[float, ...]:
        """``h0`` seconds under one command then ``h1`` under the next, as one map flattened
        for ``zoh2``: Phi(h1) Phi(h0) row by row, then per row the columns of ``u0``, ``u1``
        and the load (the composition of :meth:`pieces` of both)."""
        key = (round(h0 * 1e6), round(h1 * 1e6))
        got = self._pairs.get(key)
        if got is None:
            n = self._a.shape[0]
            m, c = np.eye(n), np.zeros((n, 3))
            for col, h in ((0, h0), (1, h1)):
                for phi, gam in self.pieces(h):
                    m, c = phi @ m, phi @ c
                    c[:, col] += gam[:, 0]
                    c[:, 2] += gam[:, 1]
            got = tuple(m.ravel().tolist()) + tuple(c.ravel().tolist())
            if len(self._pairs) < self.MAX_LENGTHS:
                self._pairs[key] = got
        return got

    def _exact(self, us: int) -> tuple[np.ndarray, np.ndarray]:
        got = self._cache.get(us)
        if got is None:
            n = self._a.shape[0]
            h = us * 1e-6
            aug = np.zeros((n + 2, n + 2))
            aug[:n, :n] = self._a * h
            aug[:n, n:] = self._b * h
            e = expm(aug)
            got = self._cache[us] = (e[:n, :n], e[:n, n:])
        return got


class FeedbackModel:
    """The supervisor's observer (see the module docstring) on the instants samples were taken."""

    def __init__(self, plant: PlantConfig, gain: np.ndarray, delay: float):
        self.plant, self.delay = plant, delay
        a, b, b_load = plant_matrices(plant)
        self._phi = _Transitions(a, b, b_load)
        self._zoh, self._zoh2, self._correct = self._phi.zoh, self._phi.zoh2, self._phi.correct
        self._gain = tuple(float(g) for g in gain)
        self._fl = plant.FL
        self.reset(0.0, 0.0)

    def reset(self, y: float, t: float) -> None:
        """At rest at ``y`` at instant ``t``, pressures in balance with the nominal load."""
        c = self.plant
        pb = c.PB0
        pa = (c.FL + c.SB * pb + c.k * y) / c.SA
        self._xs = (float(y), 0.0, pa, pb, 0.0, 0.0)
        self._t = t
        self._commands = CommandSchedule()

    def copy(self) -> "FeedbackModel":
        other = object.__new__(FeedbackModel)
        other.__dict__.update(self.__dict__)
        other._commands = self._commands.copy()
        return other

    @property
    def t(self) -> float:
        return self._t

    @property
    def estimate(self) -> tuple[float, ...]:
        """(xp, xv, PA, PB, wm, F) at the last trusted sample."""
        return self._xs

    def commit(self, t: float, u: float) -> None:
        """The command sent at deadline ``t`` (zero when disabled): it acts from t + delay."""
        self._commands.pending.append((t + self.delay, u))      # CommandSchedule.add

    def command_at(self, t: float) -> float:
        return self._commands.at(t)

    def predict(self, t: float) -> tuple[float, ...]:
        """The model from the last trusted sample to ``t`` under the commands on the way."""
        commands, t0 = self._commands, self._t
        pending = commands.pending
        if len(pending) == 1 and t0 < pending[0][0] < t:
            # the cycle's case: the last command acts between the last sample and this one,
            # the spans (before, t_act - t0), (u, t - t_act) without building them
            t_act, u1 = pending[0]
            return self._zoh2(self._xs, commands.before, u1, self._fl,
                              self._phi.pair(t_act - t0, t - t_act))
        spans = commands.spans(t0, t)
        if len(spans) == 2:     # a sample period that crosses one command change: one map
            (u0, h0), (u1, h1) = spans
            return self._zoh2(self._xs, u0, u1, self._fl, self._phi.pair(h0, h1))
        x = self._xs
        for u, h in spans:
            x = self._advance(x, u, h)
        return x

    def _advance(self, x: tuple[float, ...], u: float, h: float) -> tuple[float, ...]:
        zoh, load = self._zoh, self._fl
        for m in self._phi.flat(h):
            x = zoh(x, u, load, m)
        return x

    def advance_reference(self, x: np.ndarray, u: float, h: float) -> np.ndarray:
        """:meth:`_advance` in numpy, on the same transitions: the reference of the tests."""
        x = np.asarray(x, dtype=float)
        for phi, gam in self._phi.pieces(h):
            x = phi @ x + gam[:, 0] * u + gam[:, 1] * self._fl
        return x

    def correct(self, y: float, t: float, predicted: tuple[float, ...] | None = None,
                gain: np.ndarray | None = None) -> None:
        """Trust the sample ``y`` taken at ``t``: the Kalman correction there (``predicted``:
        :meth:`predict` at ``t``, where the caller has it already; ``gain``: in place of the
        steady one, after a gap)."""
        if t < self._t:
            return
        x = self.predict(t) if predicted is None else predicted
        self._xs = self._correct(x, self._gain if gain is None else tuple(map(float, gain)), y)
        self._t = t
        self._commands.forget_before(t)


class WindowTest:
    """``hits`` of the last ``window`` samples out of the bound (the module docstring)."""

    def __init__(self, window: int, hits: int):
        self.hits = hits
        self._window: deque[Evidence | None] = deque(maxlen=window)   # None: within bound
        self._ratios: deque[float] = deque(maxlen=window)   # the same samples' ratios
        self.peak = 0.0        # largest statistic seen (for the margin)

    def reset(self) -> None:
        self._window.clear()
        self._ratios.clear()

    def add(self, ev: Evidence) -> float:
        """The statistic after ``ev``: > 1 trips."""
        return self._add(ev.ratio, ev)

    def add_within(self, ratio: float) -> float:
        """:meth:`add` for a sample within its bound (``ratio`` <= 1): it counts in the
        statistic but is no evidence to keep (the cycle's common case, made without one)."""
        return self._add(ratio, None)

    def within(self, ratio: float) -> bool:
        """:meth:`add_within`, True if the statistic after it exceeds 1 (then
        :meth:`statistic` gives it). The cycle's common case without the sort: a ratio no
        larger than the :attr:`peak` leaves the statistic at most the peak (one sample in, one
        out: the ``hits``-th largest rises only to the new one), so neither the peak nor, at a
        peak <= 1, the decision can change."""
        if ratio <= self.peak <= 1.0:
            self._window.append(None)
            self._ratios.append(ratio)
            return False
        return self._add(ratio, None) > 1.0

    def statistic(self) -> float:
        """The ``hits``-th largest ratio of the window (0 while it holds fewer)."""
        ratios = self._ratios
        return sorted(ratios)[-self.hits] if len(ratios) >= self.hits else 0.0

    def _add(self, ratio: float, ev: Evidence | None) -> float:
        self._window.append(ev)
        ratios = self._ratios
        ratios.append(ratio)
        if len(ratios) < self.hits:
            return 0.0
        s = sorted(ratios)[-self.hits]      # the hits-th largest
        if s > self.peak:
            self.peak = s
        return s

    def out_of_bound(self) -> list[Evidence]:
        return [e for e in self._window if e is not None and e.ratio > 1.0]
