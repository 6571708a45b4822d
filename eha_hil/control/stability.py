"""Stability check of a sampled loop: spectral radius of the linearised closed loop.

The loop is put together exactly as it runs: a continuous plant model sampled with a zero-order
hold and the loop's transport delay (:mod:`eha_hil.control.discretise`), the controller as the
discrete linear system its own ``step`` is about an operating point
(:meth:`PositionController.linear_models`). The closed loop is stable when every eigenvalue of
the transition matrix lies inside the unit circle.

Plant models:

``chain``
    The design model of the ESO controller: three integrators with the nominal gain ``g0``
    (docs/model.md section 2, disturbance zero). PID on this model is structurally unstable (its
    characteristic polynomial misses the s^3 term), so it is checked for the ESO controller only.
``hydraulic``
    Paper eq. 1 linearised at mid-stroke with the nominal parameters
    (:meth:`sim_target.plant.EHAPlant.linearise`). The ESO treats the oil stiffness as part of
    its lumped disturbance, so this model shows what the chain model cannot: whether the observer
    keeps up with the 22 Hz hydraulic mode at this sample rate.

The nonlinear damping gain is frozen at several values over its range and the worst point counts.
A frozen-gain check is a necessary condition for the time-varying loop, not a proof.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .base import DiscreteLinearModel, PositionController
from .discretise import integrator_chain, zoh_delayed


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
                       delay: float) -> np.ndarray:
    """Transition matrix of ``X[k] = [x_plant[k], xi[k-1], u[k-1], ..., u[k-N]]``."""
    phi, gammas = zoh_delayed(plant.a, plant.b, ts, delay)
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
class StabilityReport:
    rate_hz: float
    delay_s: float
    points: tuple[LoopPoint, ...] = field(default_factory=tuple)

    @property
    def worst(self) -> LoopPoint:
        return max(self.points, key=lambda p: p.spectral_radius)

    @property
    def spectral_radius(self) -> float:
        return self.worst.spectral_radius

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0

    def summary(self) -> str:
        w = self.worst
        verdict = "stable" if self.stable else "UNSTABLE"
        return (f"{verdict}: spectral radius {w.spectral_radius:.4f} (worst: {w.plant} plant, "
                f"{w.operating_point}) at {self.rate_hz:g} Hz, delay {self.delay_s * 1e3:.3g} ms")


def assess(controller: PositionController, plants: list[LinearPlant], delay: float,
           sample_age: float = 0.0) -> StabilityReport:
    """Worst spectral radius of the loop over the plants and the controller's operating points.

    ``delay`` runs from the deadline to the command acting; samples are ``sample_age`` older
    than the deadline, so the plant sees ``sample_age + delay`` from sample to command.
    """
    models = controller.linear_models(sample_age)
    points = []
    for plant in plants:
        for model in models:
            m = closed_loop_matrix(plant, model, controller.ts, delay + sample_age)
            points.append(LoopPoint(plant.label, model.label, spectral_radius(m)))
    return StabilityReport(1.0 / controller.ts, delay, tuple(points))
