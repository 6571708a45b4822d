"""Extended state observer of paper eqs. 18-24, in a form for a sampled loop.

The observed model is the control-oriented one of equations.md section 2 extended by the lumped
disturbance: ``x = [x1, x2, x3, d]``, ``dx1 = x2, dx2 = x3, dx3 = g0*u + d, dd = 0``; only ``x1`` is
measured. Two realisations share one update,
``xhat[k] = F xhat[k-1] + G u_hist + H0 y[k-1] + H1 y[k]``:

``discrete``
    The "current observer" ESO of Miklosovic, Radke & Gao, "Discrete implementation and
    generalization of the extended state observer", ACC 2006: predict with the ZOH-exact model,
    correct with the newest measurement. All four poles of ``(I - L C) Phi`` sit at
    ``z = exp(-wo*Ts)``, the image of the continuous design's ``s = -wo``, so the error dynamics
    of the sampled observer match the continuous one at every rate, and the correction uses y[k]
    in the same cycle (no extra sample of delay). ``H0 = 0``.
``continuous``
    The paper's observer, eq. 21 with ``L = [4wo, 6wo^2, 4wo^3, wo^4]``, integrated exactly over
    each sample with u held (and delayed as configured) and y interpolated linearly between its
    last two samples (first-order hold). It equals the continuous design only when ``wo*Ts`` is
    small: used for the paper reproduction.

The model's input delay is the loop's transport delay: a command computed at sample k acts from
``k*Ts + delay`` on (see :mod:`eha_hil.control.discretise`). A missing measurement turns an update
into a pure prediction.
"""

from __future__ import annotations

import math

import numpy as np

from scipy.linalg import expm

from .discretise import integrator_chain, zoh_delayed

OBSERVER_FORMS = ("discrete", "continuous")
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
    c1 = C_OUT @ phi_s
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


class ExtendedStateObserver:
    """Fourth-order ESO on position only; ``xhat = [x1, x2, x3, d]``."""

    def __init__(self, g0: float, wo: float, ts: float, delay: float = 0.0,
                 form: str = "discrete"):
        if form not in OBSERVER_FORMS:
            raise ValueError(f"observer form must be one of {OBSERVER_FORMS}, got {form!r}")
        if not (wo > 0 and math.isfinite(wo)):
            raise ValueError(f"observer bandwidth wo must be > 0, got {wo}")
        self.g0, self.wo, self.ts, self.delay, self.form = g0, wo, ts, delay, form
        a, b = integrator_chain(4, 2)
        b = b * g0
        self.phi, gammas = zoh_delayed(a, b, ts, delay)
        self.gamma = np.hstack(gammas)            # columns act on u[k-1], u[k-2], ...
        if form == "discrete":
            self.gain = current_observer_gain(self.phi, math.exp(-wo * ts))
            correct = np.eye(4) - np.outer(self.gain, C_OUT[0])
            self.f = correct @ self.phi
            self.g = correct @ self.gamma
            self.h0 = np.zeros(4)
            self.h1 = self.gain.copy()
        else:
            self.gain = paper_gains(wo)
            a_cl = a - np.outer(self.gain, C_OUT[0])
            self.f, g_list = zoh_delayed(a_cl, b, ts, delay)
            self.g = np.hstack(g_list)
            if self.g.shape[1] < self.gamma.shape[1]:
                self.g = np.hstack([self.g, np.zeros((4, self.gamma.shape[1] - self.g.shape[1]))])
            self.h0, self.h1 = first_order_hold(a_cl, self.gain, ts)
        self.history_length = self.gamma.shape[1]
        self.xhat = np.zeros(4)
        self.u_hist = np.zeros(self.history_length)
        self.y_prev = 0.0

    def reset(self, y: float, u: float = 0.0) -> None:
        """Start at rest at the measured position, as if ``u`` had always been applied."""
        self.xhat = np.array([y, 0.0, 0.0, -self.g0 * u])
        self.u_hist[:] = u
        self.y_prev = y

    def update(self, y: float | None) -> np.ndarray:
        """Advance one sample; ``y`` is the newest position, or None if no sample arrived."""
        if y is None:
            self.xhat = self.phi @ self.xhat + self.gamma @ self.u_hist
            self.y_prev = float(self.xhat[0])
        else:
            self.xhat = (self.f @ self.xhat + self.g @ self.u_hist + self.h0 * self.y_prev
                         + self.h1 * y)
            self.y_prev = y
        return self.xhat

    def commit(self, u: float) -> None:
        """Record the command actually sent this sample (after saturation: no windup)."""
        self.u_hist[1:] = self.u_hist[:-1]
        self.u_hist[0] = u

    def error_poles(self) -> np.ndarray:
        """Eigenvalues of the estimation-error dynamics ``F`` (z-plane)."""
        return np.linalg.eigvals(self.f)

    # -- state as a vector, for the linearised stability check ---------------------------------
    def state_vector(self) -> np.ndarray:
        return np.concatenate([self.xhat, self.u_hist, [self.y_prev]])

    def load_state_vector(self, v: np.ndarray) -> None:
        self.xhat = np.array(v[:4], dtype=float)
        self.u_hist = np.array(v[4:-1], dtype=float)
        self.y_prev = float(v[-1])
