"""Stability check of a sampled loop: spectral radius of the linearised closed loop.

The loop is put together exactly as it runs: a continuous plant model sampled with a zero-order
hold and the loop's transport delay (:mod:`eha_hil.control.discretise`), the controller as the
discrete linear system its own ``step`` is about an operating point
(:meth:`PositionController.linear_models`). The closed loop is stable when every eigenvalue of
the transition matrix lies inside the unit circle.

Plant models:

``chain``
    The design model of the ESO controller: three integrators with the nominal gain ``g0``
    (docs/control-design.md section 3, disturbance zero). PID on this model is structurally
    unstable (its characteristic polynomial misses the s^3 term), so it is checked for the ESO
    controller only.
``hydraulic``
    Paper eq. 1 linearised at mid-stroke with the nominal parameters
    (:meth:`sim_target.plant.EHAPlant.linearise`). The ESO treats the oil stiffness as part of
    its lumped disturbance, so this model shows what the chain model cannot: whether the observer
    keeps up with the 22 Hz hydraulic mode at this sample rate.

The nonlinear damping gain is frozen at several values over its range and the worst point counts.
A frozen-gain check is a necessary condition for the time-varying loop, not a proof.

Large-signal probe (:func:`large_signal_probe`, the rate presets' ESO loops). The linearisation
opens the command limits, and a loop can be stable about rest yet lock into a limit cycle
between the limits once a large step drives it there: the nonlinear damping gain rises with the
disturbance estimate, which is large while the command is cut, and a real input gain above
``g0`` does the rest. Found so on the 1 and 2 kHz presets with the bulk modulus at x1.5 (+-300
rad/s, 730 um peak to peak after a 10 mm step; the frozen-gain radius stayed 0.99). The probe
runs the controller itself, limits on, against the sampled plant model, steps it by
``PROBE_STEP`` and requires the second half of ``PROBE_DURATION`` to be at rest: no command at
a limit and the position within ``PROBE_RESIDUAL`` of the step. Like tools/dev/robustness.py it
varies one thing at a time: the input gain over ``INPUT_GAIN_RANGE`` (what the bulk modulus, a
held chamber or a drive's gain changes) without delay, and the loop's own delay and sample age
at the nominal gain, and the input-gain range at the loop's delay up to half a period
(``COMBINED_DELAY_MAX_TS``; gain and delay together: a 1 kHz design with the damping's e1
part limit-cycles with the input gain x1.5 at half a period of delay, which a probe varying
one thing at a time passes; docs/control-design.md).
It is a test at points, not a proof; a loop it passes may still limit-cycle elsewhere.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .base import DiscreteLinearModel, PositionController
from .discretise import integrator_chain, zoh_delayed
from .references import RefSample


class LinearPlant(NamedTuple):
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    label: str


def chain_plant(g0: float) -> LinearPlant:
    a, b = integrator_chain(3, 2)
    return LinearPlant(a, b * g0, np.array([[1.0, 0.0, 0.0]]), "chain")


def hydraulic_plant(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> LinearPlant:
    """The controllable part of a linearised plant, labelled ``hydraulic``.

    Eq. 1 conserves a combination of the chamber pressures and the position (the oil in the
    closed circuit): a mode at s = 0 that no input moves. Left in, it would sit on the unit
    circle whatever the controller does; the check is about the modes the loop can move.
    """
    a_r, b_r, c_r = controllable_part(a, b, c)
    return LinearPlant(a_r, b_r, c_r, "hydraulic")


def held_chamber_plant(c, beta_scale: float = 1.0, xp: float = 0.0) -> LinearPlant:
    """Eq. 1 about ``xp`` while the piston moves on the realistic plant: chamber B on the
    charge circuit (its check valve's conductance ``Kcv``), the drive's speed lag ``tau_w``,
    viscous friction only, the bulk modulus scaled by ``beta_scale``. States [xp, xv, PA, PB,
    motor speed]; ``c`` is a :class:`eha_hil.model.PlantConfig`.

    Why: with chamber B held only chamber A is a spring, so the real input gain is about half
    of g0, a quarter at beta x0.5 (the hydraulic mode at 12 Hz): the plant the ``-plus``
    presets' disturbance-rate state oscillates on (spectral radius 1.01 at beta x0.5, 0.996
    for ``1khz``; docs/control-design.md). The paper's eq. 1, which the run's check uses,
    has neither the held chamber nor the lag."""
    beta = c.beta * beta_scale
    va, vb = c.VA0 + c.SA * xp, c.VB0 - c.SB * xp
    a = np.array([
        [0.0, 1.0, 0.0, 0.0, 0.0],
        [-c.k / c.m, -(c.b + c.a2) / c.m, c.SA / c.m, -c.SB / c.m, 0.0],
        [0.0, -beta * c.SA / va, -beta * c.Cp / va, beta * c.Cp / va, beta * c.Dp / va],
        [0.0, beta * c.SB / vb, beta * c.Cp / vb, -beta * (c.Cp + c.Kcv) / vb, -beta * c.Dp / vb],
        [0.0, 0.0, 0.0, 0.0, -1.0 / c.tau_w]])
    b = np.array([[0.0], [0.0], [0.0], [0.0], [1.0 / c.tau_w]])
    return LinearPlant(a, b, np.array([[1.0, 0.0, 0.0, 0.0, 0.0]]),
                       f"held chamber, beta x{beta_scale:g}")


def controllable_part(a: np.ndarray, b: np.ndarray, c: np.ndarray, rtol: float = 1e-9
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Project (A, B, C) on its controllable subspace (Kalman decomposition, orthonormal basis).

    States are first scaled to unit input response and time to the fastest mode, so that the
    rank decision does not depend on units (pressures in Pa beside positions in m).
    """
    n = a.shape[0]
    omega = max(float(np.max(np.abs(np.linalg.eigvals(a)))), 1e-12)
    scale = np.abs(b[:, 0]) + np.abs(a @ b[:, 0]) / omega
    scale[scale == 0] = 1.0
    d = np.diag(scale)
    d_inv = np.diag(1.0 / scale)
    a_s, b_s = d_inv @ a @ d / omega, d_inv @ b
    ctrb = np.hstack([np.linalg.matrix_power(a_s, i) @ b_s for i in range(n)])
    u, sv, _ = np.linalg.svd(ctrb)
    rank = int(np.sum(sv > rtol * sv[0]))
    basis = d @ u[:, :rank]
    left = np.linalg.pinv(basis)
    return left @ a @ basis, left @ b, c @ basis


def closed_loop_matrix(plant: LinearPlant, controller: DiscreteLinearModel, ts: float,
                       delay: float, sampled: tuple | None = None) -> np.ndarray:
    """Transition matrix of ``X[k] = [x_plant[k], xi[k-1], u[k-1], ..., u[k-N]]``;
    ``sampled``: the plant's ``zoh_delayed(a, b, ts, delay)`` where the caller has it."""
    phi, gammas = zoh_delayed(plant.a, plant.b, ts, delay) if sampled is None else sampled
    n_p = phi.shape[0]
    n_c = controller.b.size
    n_u = len(gammas) - 1
    c_out = plant.c[0]

    def advance(x: np.ndarray) -> np.ndarray:
        xp, xi, u_hist = x[:n_p], x[n_p:n_p + n_c], x[n_p + n_c:]
        y = c_out @ xp
        u = controller.c @ xi + controller.d * y
        xi_next = controller.a @ xi + controller.b * y
        commands = np.concatenate([[u], u_hist])          # u[k], u[k-1], ...
        xp_next = phi @ xp + sum(g[:, 0] * commands[j] for j, g in enumerate(gammas))
        return np.concatenate([xp_next, xi_next, commands[:n_u]])

    n = n_p + n_c + n_u
    return np.column_stack([advance(col) for col in np.eye(n)])


def spectral_radius(m: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(m)))) if m.size else 0.0


@dataclass(frozen=True)
class LoopPoint:
    plant: str
    operating_point: str
    spectral_radius: float


@dataclass(frozen=True)
class LargeSignalPoint:
    plant: str
    input_gain: float           # real input gain over the model's
    delay_s: float              # from the sample to the command acting
    residual_pp: float          # position peak to peak over the second half [m]
    limited: bool               # a command at a limit in the second half

    @property
    def settled(self) -> bool:
        return not self.limited and self.residual_pp <= PROBE_RESIDUAL * PROBE_STEP


@dataclass(frozen=True)
class StabilityReport:
    rate_hz: float
    delay_s: float
    points: tuple[LoopPoint, ...] = field(default_factory=tuple)
    large_signal: tuple[LargeSignalPoint, ...] = field(default_factory=tuple)

    @property
    def worst(self) -> LoopPoint:
        return max(self.points, key=lambda p: p.spectral_radius)

    @property
    def spectral_radius(self) -> float:
        return self.worst.spectral_radius

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0 and all(p.settled for p in self.large_signal)

    def summary(self) -> str:
        w = self.worst
        verdict = "stable" if self.stable else "UNSTABLE"
        text = (f"{verdict}: spectral radius {w.spectral_radius:.4f} (worst: {w.plant} plant, "
                f"{w.operating_point}) at {self.rate_hz:g} Hz, delay {self.delay_s * 1e3:.3g} ms")
        failed = [p for p in self.large_signal if not p.settled]
        if failed:
            f = max(failed, key=lambda p: p.residual_pp)
            text += (f"; limit cycle after a {PROBE_STEP * 1e3:g} mm step with the input gain "
                     f"x{f.input_gain:g}, delay {f.delay_s * 1e3:.3g} ms ({f.plant} plant): "
                     f"{f.residual_pp * 1e6:.0f} um peak "
                     f"to peak{', command at its limit' if f.limited else ''}")
        return text


def assess(controller: PositionController, plants: list[LinearPlant], delay: float,
           sample_age: float = 0.0) -> StabilityReport:
    """Worst spectral radius of the loop over the plants and the controller's operating points.

    ``delay`` runs from the deadline to the command acting; samples are ``sample_age`` older
    than the deadline, so the plant sees ``sample_age + delay`` from sample to command.
    """
    models = controller.linear_models(sample_age)
    points = []
    for plant in plants:
        # the plant sampled once for all the controller's operating points
        sampled = zoh_delayed(plant.a, plant.b, controller.ts, delay + sample_age)
        for model in models:
            m = closed_loop_matrix(plant, model, controller.ts, delay + sample_age, sampled)
            points.append(LoopPoint(plant.label, model.label, spectral_radius(m)))
    return StabilityReport(1.0 / controller.ts, delay, tuple(points))


# The large-signal probe (see the module docstring).
INPUT_GAIN_RANGE = (0.5, 1.5)   # real input gain over g0: robustness's bulk modulus range
PROBE_STEP = 0.010              # m: the step scenario's size
PROBE_DURATION = 1.0            # s: steps settle within 0.15 s; a limit cycle is there by 0.5 s
PROBE_RESIDUAL = 0.01           # peak to peak over the second half, share of the step


def large_signal_probe(controller: PositionController, plant: LinearPlant, delay: float,
                       input_gain: float, sample_age: float = 0.0) -> LargeSignalPoint:
    """A step of ``PROBE_STEP`` of a copy of ``controller`` (limits on, its real nonlinear gains)
    on ``plant`` sampled with the loop's delay, the plant's input gain scaled by ``input_gain``."""
    ctl = copy.deepcopy(controller)
    # Speed and slew limits only: the soft position limits' brake is a stop, not a loop
    # dynamic, and the probe's step may end within its zone.
    ctl.limits = dataclasses.replace(ctl.limits, soft_min=-math.inf, soft_max=math.inf,
                                     brake_zone=0.0)
    ctl.reset(0.0, 0.0)
    ts = ctl.ts
    phi, gammas = zoh_delayed(plant.a, plant.b * input_gain, ts, delay + sample_age)
    # x[k+1] = phi x[k] + sum_j gamma_j u[k-j]: the gammas side by side, one product a step
    gamma = np.column_stack([g[:, 0] for g in gammas])
    c_out = plant.c[0]
    w_max = ctl.limits.w_max
    n = int(round(PROBE_DURATION / ts))
    ref = RefSample(PROBE_STEP, 0.0, 0.0, 0.0)
    x = np.zeros(phi.shape[0])
    commands = np.zeros(len(gammas))             # u[k], u[k-1], ...
    lo, hi, limited = math.inf, -math.inf, False
    for k in range(n):
        y = float(c_out @ x)
        u = ctl.step(y, ref, sample_age)
        commands[1:] = commands[:-1]
        commands[0] = u
        x = phi @ x + gamma @ commands
        if k >= n // 2:
            lo, hi = min(lo, y), max(hi, y)
            limited = limited or abs(u) >= w_max or ctl.saturated
        if not math.isfinite(y):
            return LargeSignalPoint(plant.label, input_gain, delay + sample_age, math.inf, True)
    return LargeSignalPoint(plant.label, input_gain, delay + sample_age, hi - lo, limited)


# Gain and delay together: the input-gain range is probed at the loop's delay up to this share
# of a period (tools/dev/robustness.py's delay of 0.5 Ts beside its bulk modulus x1.5: where a
# 1 kHz design with the damping's e1 part limit-cycles), beyond it at the nominal gain. With a
# whole period of delay the 1 kHz design still limit-cycles at x1.5 (docs/control-design.md).
COMBINED_DELAY_MAX_TS = 0.5


def combined_delay(delay: float, sample_age: float, ts: float) -> float:
    """The delay at which the input-gain range is probed (see COMBINED_DELAY_MAX_TS)."""
    return min(delay + sample_age, COMBINED_DELAY_MAX_TS * ts)


def undelayed_probes(undelayed: PositionController, plant: LinearPlant
                     ) -> tuple[LargeSignalPoint, ...]:
    """The probe over the input-gain range with ``undelayed``, the design for a loop without
    delay: the same for every delay and sample age of a loop."""
    return tuple(large_signal_probe(undelayed, plant, 0.0, g) for g in INPUT_GAIN_RANGE)


def assess_large_signal(controller: PositionController,
                        undelayed: tuple[LargeSignalPoint, ...], plant: LinearPlant,
                        delay: float, sample_age: float = 0.0,
                        combined: PositionController | None = None
                        ) -> tuple[LargeSignalPoint, ...]:
    """The points of :func:`undelayed_probes` (``undelayed``), the probe at the loop's delay
    and sample age with ``controller``, and over the input-gain range again with
    ``combined`` (the design for :func:`combined_delay`; None: the loop's own delay is within
    it, ``controller`` serves)."""
    points = list(undelayed)
    if delay + sample_age > 0.0:
        points.append(large_signal_probe(controller, plant, delay, 1.0, sample_age))
        if combined is None:
            points += [large_signal_probe(controller, plant, delay, g, sample_age)
                       for g in INPUT_GAIN_RANGE]
        else:
            both = combined_delay(delay, sample_age, controller.ts)
            points += [large_signal_probe(combined, plant, both, g) for g in INPUT_GAIN_RANGE]
    return tuple(points)
